"""training.compare and training.stats: paired comparison of policies on the same seeded episodes."""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim_bridge.env import COLLISION, SUCCESS
from training.compare import compare
from training.evaluate import EpisodeRecord
from training.stats import mcnemar_p, paired_delta_interval, wilson_interval


def test_wilson_interval_matches_the_textbook_values():
    lo, hi = wilson_interval(670, 1000)  # 67% of 1000: about +-2.9 points
    assert lo == pytest.approx(0.6403, abs=2e-4) and hi == pytest.approx(0.6985, abs=2e-4)
    assert wilson_interval(0, 10)[0] == 0.0 and 0.25 < wilson_interval(0, 10)[1] < 0.32
    assert wilson_interval(10, 10)[1] == pytest.approx(1.0) and wilson_interval(10, 10)[0] == pytest.approx(1 - 0.27753, abs=1e-4)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))


def test_mcnemar_exact_p_values():
    assert mcnemar_p(0, 6) == pytest.approx(2 / 64)  # all six discordant episodes one way
    assert mcnemar_p(6, 0) == mcnemar_p(0, 6)  # two-sided
    assert mcnemar_p(5, 5) == 1.0 and mcnemar_p(0, 0) == 1.0
    assert mcnemar_p(13, 45) < 1e-4 < mcnemar_p(20, 30) < 1.0  # more lopsided, smaller p
    # the binomial tail by hand: P(X <= 2 | n = 10, 1/2) = (1 + 10 + 45) / 1024
    assert mcnemar_p(2, 8) == pytest.approx(2 * 56 / 1024)


def test_paired_interval_is_centred_on_the_difference_and_narrows_with_fewer_disagreements():
    lo, hi = paired_delta_interval(10, 40, 1000)
    assert lo < 0.03 < hi and (lo + hi) / 2 == pytest.approx(0.03)
    lo2, hi2 = paired_delta_interval(110, 140, 1000)  # same difference, many more disagreements
    assert hi2 - lo2 > hi - lo
    assert paired_delta_interval(19, 0, 20)[0] == -1.0  # 95% of episodes only a passes: not below -100 points
    assert paired_delta_interval(1, 19, 20)[1] == 1.0  # the approximation alone: +105 points


def _record(ok, tilt, gap_index):
    n = len(ok)
    return EpisodeRecord(outcome=np.where(ok, SUCCESS, COLLISION), normalized_return=np.asarray(ok, float),
                         length=np.full(n, 40), gap_index=np.asarray(gap_index), names=["a", "b"],
                         tilt_deg=np.asarray(tilt, float), approach={}, view={}, roll_sign=np.zeros(n))


def test_compare_counts_the_discordant_episodes_per_policy_and_bin():
    tilt = [5, 5, 20, 20, 80, 80]
    gi = [0, 1, 0, 1, 0, 1]
    ref = _record([1, 1, 1, 0, 0, 0], tilt, gi)
    new = _record([1, 1, 0, 1, 1, 1], tilt, gi)
    res = compare({"ref": ref, "new": new})
    d = res["vs_reference"]["new"]
    assert (d["both"], d["only_reference"], d["only_this"], d["neither"]) == (2, 1, 3, 0)
    assert d["delta"] == pytest.approx(2 / 6) and d["mcnemar_p"] == pytest.approx(mcnemar_p(1, 3))
    assert d["per_tilt_deg_delta"]["75-90"] == pytest.approx(1.0) and d["per_tilt_deg_delta"]["0-15"] == 0.0
    assert d["per_tilt_deg_delta"]["30-45"] is None  # no episode in the bin
    assert res["policies"]["ref"]["success_rate"] == pytest.approx(0.5)
    assert res["policies"]["new"]["per_geometry"] == {"a": pytest.approx(2 / 3), "b": 1.0}
    with pytest.raises(ValueError, match="did not fly"):
        compare({"ref": ref, "other": _record([1] * 6, [5, 5, 20, 20, 80, 10], gi)})
    with pytest.raises(ValueError, match="at least two"):
        compare({"ref": ref})


def test_compare_seeds_pools_the_discordant_episodes_of_every_seed():
    from training.compare import compare_seeds, concat_records, format_pooled

    gi = [0, 1, 0, 1]
    seed1 = {"ref": _record([1, 0, 0, 1], [5, 20, 80, 80], gi), "new": _record([1, 1, 1, 0], [5, 20, 80, 80], gi)}
    seed2 = {"ref": _record([1, 1, 0, 0], [5, 5, 50, 80], gi), "new": _record([1, 1, 0, 1], [5, 5, 50, 80], gi)}
    res = compare_seeds({1: seed1, 2: seed2})
    assert res["seeds"] == [1, 2] and [r["seed"] for r in res["per_seed"]] == [1, 2]
    assert [r["vs_reference"]["new"]["delta"] for r in res["per_seed"]] == [pytest.approx(1 / 4), pytest.approx(1 / 4)]
    pooled = res["pooled"]
    d = pooled["vs_reference"]["new"]
    assert pooled["episodes"] == 8 and (d["only_this"], d["only_reference"], d["both"]) == (3, 1, 3)
    assert d["mcnemar_p"] == pytest.approx(mcnemar_p(1, 3))
    assert pooled["policies"]["new"]["success_rate"] == pytest.approx(6 / 8)
    assert pooled["policies"]["ref"]["per_tilt_deg"]["75-90"] == pytest.approx(1 / 3)  # the bins of both seeds
    text = format_pooled(res, "hard")
    assert "seeds 1, 2: 8 episodes in all" in text and "per seed +25.0 +25.0; pooled +25.0" in text
    with pytest.raises(ValueError, match="same policies"):
        compare_seeds({1: seed1, 2: {"ref": seed2["ref"]}})
    other = _record([1], [5], [0])
    other.names = ["c", "d"]
    with pytest.raises(ValueError, match="different gap sets"):
        concat_records([seed1["ref"], other])


SHIPPED = str(Path(__file__).resolve().parents[1] / "models" / "point_hard.onnx")


def test_compare_cli_flies_the_same_episodes(point_model, tmp_path):
    # the same model twice under two names: identical episodes, so no discordant episode at all
    copy = tmp_path / "copy.onnx"
    copy.write_bytes(open(point_model, "rb").read())
    out = subprocess.run([sys.executable, "-m", "training.cli", "compare", point_model, str(copy), "hover",
                          "--gaps", "simple", "--episodes", "12", "--seed", "3", "--threads", "1", "--json"],
                         capture_output=True, text=True, timeout=300, env={**__import__("os").environ,
                                                                            "GAPRT_NO_REEXEC": "1"})
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["episodes"] == 12 and res["reference"] == point_model and set(res["policies"]) == {
        point_model, str(copy), "hover"}
    same = res["vs_reference"][str(copy)]
    assert same["only_this"] == same["only_reference"] == 0 and same["mcnemar_p"] == 1.0
    # several seeds, with the shipped teacher (it passes most simple gaps, hover none) as the reference
    two = subprocess.run([sys.executable, "-m", "training.cli", "compare", SHIPPED, "hover", "--gaps", "simple",
                          "--episodes", "6", "--seeds", "3", "4", "--threads", "1", "--json"],
                         capture_output=True, text=True, timeout=300, env={**__import__("os").environ,
                                                                            "GAPRT_NO_REEXEC": "1"})
    assert two.returncode == 0, two.stderr
    res2 = json.loads(two.stdout)
    first = res2["per_seed"][0]
    assert res2["seeds"] == [3, 4] and res2["pooled"]["episodes"] == 12
    assert first["seed"] == 3 and first["episodes"] == 6
    per = [r["vs_reference"]["hover"] for r in res2["per_seed"]]
    pooled = res2["pooled"]["vs_reference"]["hover"]
    assert pooled["only_reference"] == sum(d["only_reference"] for d in per) > 0  # the model passes, hover never
    assert pooled["mcnemar_p"] == pytest.approx(mcnemar_p(pooled["only_reference"], pooled["only_this"]))
    text = subprocess.run([sys.executable, "-m", "training.cli", "compare", SHIPPED, "hover", "--gaps", "simple",
                           "--episodes", "6", "--seeds", "3", "4", "--threads", "1"],
                          capture_output=True, text=True, timeout=300, env={**__import__("os").environ,
                                                                             "GAPRT_NO_REEXEC": "1"})
    assert text.returncode == 0, text.stderr
    assert "seed 3 (the same tasks" in text.stdout and "seed 4 (the same tasks" in text.stdout
    assert "simple, seeds 3, 4: 12 episodes in all" in text.stdout and "flew hover, seed 4" in text.stderr
    for flags, why in ((["--seed", "0", "--seeds", "2", "3"], "not both"), (["--seeds", "2", "5", "2"], "lists 2 twice")):
        bad = subprocess.run([sys.executable, "-m", "training.cli", "compare", point_model, "hover", *flags],
                             capture_output=True, text=True, timeout=120)
        assert bad.returncode == 2 and why in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "training.cli", "compare", point_model, "no-such.onnx"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "neither a model file nor a baseline" in bad.stderr
