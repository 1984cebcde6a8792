"""training.evaluate: the approach-pose breakdown of an evaluation."""
import numpy as np
import pytest

from training.baselines import make_baseline
from training.evaluate import APPROACH_KEYS, approach_summary, evaluate


def test_approach_pose_is_recorded_for_every_episode_that_reaches_the_wall():
    res = evaluate(make_baseline("to-pid", "simple"), "simple", episodes=6, seed=2, batch=6)
    ap = res["approach"]
    n_succ = round(res["success_rate"] * 6)
    assert n_succ > 0 and ap["success"]["episodes"] == n_succ  # a pass goes through the approach
    for side in ap.values():
        assert 0.0 <= side["align_deg"] <= 90.0 and 0.0 <= side["nose_deg"] <= 180.0
        assert side["long_cm"] < 40.0 and side["short_cm"] < 40.0  # within the simple gaps' extent
        assert 0.0 <= side["drift_deg"] <= 90.0
        assert 0.3 < side["speed_m_s"] < 6.0  # towards the wall, below the speeds the planner allows
    cells = res["per_geometry_tilt"]  # per geometry and bin: the success rate of the episodes in the cell
    assert set(cells) == set(res["per_geometry"]) and all(list(c) == list(res["per_tilt_deg"]) for c in cells.values())
    filled = [v for c in cells.values() for v in c.values() if v is not None]
    assert filled and all(0.0 <= v <= 1.0 for v in filled)
    # the mirror-symmetric geometries (all but the parallelogram) split by the sign of the gap roll
    signs = res["per_roll_sign"]
    n_sym = sum(r["episodes"] for name, r in res["per_geometry"].items() if name != "parallelogram")
    assert signs["positive"]["episodes"] + signs["negative"]["episodes"] == n_sym
    per_bin = sum(r["approach"].get(k, {}).get("episodes", 0) for r in res["per_tilt_deg"].values()
                  for k in ("success", "failure"))
    assert per_bin == sum(s["episodes"] for s in ap.values())


def test_approach_summary_splits_and_skips_unreached():
    a = {k: np.array([10.0, 20.0, np.nan, 40.0]) for k in APPROACH_KEYS}
    a["long_m"] = np.array([-0.02, 0.04, np.nan, 0.1])
    out = approach_summary(a, np.array([True, True, False, False]))
    assert out["success"]["episodes"] == 2 and out["success"]["align_deg"] == pytest.approx(15.0)
    assert out["success"]["long_cm"] == pytest.approx(3.0)  # median of |offsets|, in cm
    assert out["failure"]["episodes"] == 1 and out["failure"]["align_deg"] == pytest.approx(40.0)
    assert approach_summary({k: np.full(2, np.nan) for k in APPROACH_KEYS}, np.array([True, False])) == {}


def test_report_tables_the_approach_pose(tmp_path):
    pytest.importorskip("matplotlib")
    import json

    from training.report import write_report

    run = tmp_path / "run"
    run.mkdir()
    (run / "progress.csv").write_text("iteration,global_step,wall_s,success_rate,normalized_return\n"
                                      "1,1000,1.0,0.1,0.2\n2,2000,2.0,0.2,0.3\n")
    (run / "args.json").write_text(json.dumps({"gaps": "simple"}))
    res = evaluate(make_baseline("to-pid", "simple"), "simple", episodes=6, seed=2, batch=6)
    (tmp_path / "ev.json").write_text(json.dumps({"policy": "to-pid", "gaps": "simple", **res}))
    md = (write_report([str(run)], tmp_path / "rep", {"topid": str(tmp_path / "ev.json")}, command="gaprt-train x")
          / "README.md").read_text()
    assert md.startswith("# Training report\n\nMade by `gaprt-train x`.")
    assert "## How the failures meet the wall" in md
    row = next(line for line in md.splitlines() if line.startswith("| topid | simple |") and " cm" in line)
    first = res["per_tilt_deg"]["0-15"]["approach"]["success"]
    assert f"{first['short_cm']:.1f} cm {first['drift_deg']:.0f}° {first['speed_m_s']:.1f} m/s / " in row
    assert "## Success by geometry and bank angle" in md
    sym = next(line for line in md.splitlines() if line.startswith("| topid | simple |") and "/" in line
               and line.count("|") == 6)
    assert f"| {res['per_roll_sign']['positive']['success_rate']:.3f} |" in sym
    rect = next(line for line in md.splitlines() if line.startswith("| topid | simple | rectangle |"))
    cells = rect.strip("|").split("|")[3:]
    assert len(cells) == len(res["per_tilt_deg"])
    assert [c.strip() for c in cells] == ["–" if v is None else f"{v:.2f}"
                                          for v in res["per_geometry_tilt"]["rectangle"].values()]


class _Spin:
    """Hover thrust, yawing at 3 rad/s: the gap leaves the camera's view for most of each turn."""

    pixels = False

    def reset(self, n, mask=None):
        pass

    def __call__(self, obs, env):
        from gaprt.contract import HOVER_ACTION

        a = np.tile(HOVER_ACTION, (env.num_envs, 1))
        a[:, 3] = 0.6
        return a


def test_view_of_the_gap_over_the_approach():
    hover = evaluate(make_baseline("hover", "simple"), "simple", episodes=8, seed=0, batch=8)
    spin = evaluate(_Spin(), "simple", episodes=8, seed=0, batch=8)
    assert hover["visible_fraction"] > 0.9 and hover["heading_deg"] < 45.0  # starts facing the gap, stays so
    assert spin["visible_fraction"] < 0.7 and spin["heading_deg"] > 60.0
    for res in (hover, spin):
        for g in res["per_geometry"].values():
            assert 0.0 <= g["visible_fraction"] <= 1.0 and 0.0 <= g["heading_deg"] <= 180.0
