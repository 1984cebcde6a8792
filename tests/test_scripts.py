"""scripts/: the argument checks of the training chain (the chain itself is hours of training)."""
import subprocess
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "point_hard_chain.sh"


def _run(*args):
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=30)


def test_chain_without_a_prefix_prints_its_usage():
    r = _run()
    assert r.returncode == 2 and "usage: scripts/point_hard_chain.sh PREFIX" in r.stdout
    assert "set -euo" not in r.stdout  # the header only


def test_chain_refuses_a_reward_override_before_training():
    r = _run("runs/never", "--no-awareness", "--reward", "w_traverse=50")
    assert r.returncode == 2 and "set --reward themselves" in r.stderr


def test_chain_check_parses_every_stage_and_runs_nothing(tmp_path):
    """GAPRT_CHAIN_CHECK=1: each of the 29 gaprt-train calls (every stage, average and dataset, made
    or not) goes through gaprt-train's own parser; a flag it does not know fails the check."""
    import os
    import sys

    env = {**os.environ, "GAPRT_CHAIN_CHECK": "1", "PYTHON": sys.executable}
    run = lambda *a: subprocess.run(["bash", str(SCRIPT), str(tmp_path / "chain"), *a], capture_output=True,  # noqa: E731
                                    text=True, timeout=60, env=env, cwd=tmp_path)
    r = run()
    assert r.returncode == 0, r.stderr
    assert "checked 29 gaprt-train command lines: each one parses" in r.stdout
    assert list(tmp_path.iterdir()) == []  # nothing trained, averaged or written
    r = run("--no-such-flag")
    assert r.returncode == 2 and "unrecognized arguments: --no-such-flag" in r.stderr
    assert "command 4 of 29 does not parse: gaprt-train teacher --gaps simple" in r.stderr  # stage 1, named


def _script(name: str):
    """scripts/NAME.py imported as a module (the scripts are not a package)."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location(name, SCRIPT.parent / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def test_ballistic_entry_room_grows_with_the_gap_and_the_speed():
    import numpy as np

    be = _script("ballistic_entry")
    be.GRID = {"across_m": np.linspace(-0.02, 0.02, 5), "across_m_s": np.linspace(0.0, 0.8, 5),
               "along_m": np.zeros(1), "along_m_s": np.linspace(-1.2, 0.0, 5)}  # 125 entries, not 232k
    count = {(g, v): int(be.ballistic_passes("hard", g, 90.0, v)[1].sum())
             for g, v in (("rectangle", 6.0), ("rhombus", 3.0), ("rhombus", 6.0))}
    assert count[("rhombus", 3.0)] == 0 < count[("rhombus", 6.0)] < count[("rectangle", 6.0)]
    with pytest.raises(SystemExit, match="unknown geometry"):
        be.ballistic_passes("hard", "hexagon", 90.0, 4.0)


def test_aim_shift_moves_the_gap_points_as_a_rigid_shift_in_the_gap_frame():
    import numpy as np

    from sim_bridge.env import EnvConfig, GapVecEnv

    m = _script("aim_shift_search")
    env = GapVecEnv(3, "hard", config=EnvConfig(informed_reset_prob=0.0))
    obs, _ = env.reset(seed=0)
    pts = obs["gap_points"]
    np.testing.assert_allclose(m.shift_points(pts, env, np.zeros((3, 3))), pts, atol=1e-6)
    A = np.einsum("nji,njk->nik", env.R_wb, env.R_wg)  # gap axes in body coordinates
    moved = m.shift_points(pts, env, np.tile([0.02, -0.01, 0.0], (3, 1))) - pts
    np.testing.assert_allclose(np.einsum("npj,nj->np", moved, A[:, :, 1]), 0.02, atol=1e-5)
    np.testing.assert_allclose(np.einsum("npj,nj->np", moved, A[:, :, 2]), -0.01, atol=1e-5)
    np.testing.assert_allclose(np.einsum("npj,nj->np", moved, A[:, :, 0]), 0.0, atol=1e-5)
    c = np.einsum("nji,nj->ni", env.R_wb, env.center - env.p)[:, None]
    rolled = m.shift_points(pts, env, np.tile([0.0, 0.0, 0.3], (3, 1)))
    np.testing.assert_allclose(np.linalg.norm(rolled - c, axis=-1), np.linalg.norm(pts - c, axis=-1), atol=1e-5)
    # about the gap's normal: the normal components stay, the in-plane ones turn by 0.3 rad
    r0, r1 = pts - c, rolled - c
    np.testing.assert_allclose(np.einsum("npj,nj->np", r1, A[:, :, 0]), np.einsum("npj,nj->np", r0, A[:, :, 0]),
                               atol=1e-5)
    ang0 = np.arctan2(np.einsum("npj,nj->np", r0, A[:, :, 2]), np.einsum("npj,nj->np", r0, A[:, :, 1]))
    ang1 = np.arctan2(np.einsum("npj,nj->np", r1, A[:, :, 2]), np.einsum("npj,nj->np", r1, A[:, :, 1]))
    np.testing.assert_allclose(np.angle(np.exp(1j * (ang1 - ang0))), 0.3, atol=1e-4)
    o = m.shifted_obs(obs, env, np.tile([0.0, 0.0, 0.0, 0.5], (3, 1)))
    np.testing.assert_allclose(o["proprio"][:, 2:5], 0.5 * obs["proprio"][:, 2:5], rtol=1e-6)
    np.testing.assert_array_equal(o["proprio"][:, 5:], obs["proprio"][:, 5:])


def test_aim_shift_search_flies_episodes_and_reports_them(capsys):
    import json

    import numpy as np

    m = _script("aim_shift_search")
    assert m.main(["--episodes", "3", "--candidates", "4", "--horizon", "15", "--near-m", "3.0", "--mix", "1",
                   "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert 0.0 <= res["success_rate"] <= 1.0 and res["searched"] > 0
    # the shift is per-episode state: kept between steps, cleared by reset (all, or the envs in a mask)
    from sim_bridge.env import EnvConfig, GapVecEnv
    from training.lookahead import LookaheadConfig

    env = GapVecEnv(2, "hard", config=EnvConfig(informed_reset_prob=0.0), autoreset=False)
    obs, _ = env.reset(seed=5)
    pol = m.AimShiftSearch(lambda o: np.zeros((len(o["proprio"]), 4)), env.gapset,
                           LookaheadConfig(candidates=4, near_m=10.0, horizon=5))
    pol.reset(2)
    pol.act_and_label(obs, env)
    assert pol.searched == 2
    pol.shift[:] = 0.01
    pol.reset(2, mask=np.array([True, False]))
    np.testing.assert_array_equal(pol.shift, [[0.0] * 4, [0.01] * 4])
    with pytest.raises(SystemExit):
        m.main(["--mix", "31"])  # leaves no room for the current shift and the teacher


def test_to_ilc_copies_fly_what_the_episode_flies():
    """Iteration 0 in the ghost-wall copies is TO+PID itself, and the episode then flies the best
    iteration's reference: its success is exactly the best-so-far of the copies."""
    from training.baselines import ToPidPolicy
    from training.evaluate import run_episodes

    m = _script("to_ilc")
    pol = m.ToIlc("simple", iters=2, workers=2)
    ilc = run_episodes(pol, "simple", episodes=8, seed=4, batch=8).summary()["success_rate"]
    pid = run_episodes(ToPidPolicy("simple", workers=2), "simple", episodes=8, seed=4, batch=8).summary()["success_rate"]
    assert [r[0] for r in pol.log] == [0, 1, 2]
    assert pol.log[0][1] == pid
    assert ilc == pol.log[-1][2] >= pid


def test_sequence_cem_holds_each_knot_and_then_flies_the_teacher_alone():
    import numpy as np

    m = _script("sequence_cem")
    pol = m.SequenceCEM(lambda o: np.zeros((len(o["proprio"]), 4)), m.CEMConfig(knots=3, knot_steps=2))
    plan = np.arange(2 * 3 * 4, dtype=float).reshape(2, 3, 4)
    off = pol.offsets_at(plan, np.array([0, 5]))
    np.testing.assert_array_equal(off, [plan[0, 0], plan[1, 2]])
    np.testing.assert_array_equal(pol.offsets_at(plan, np.array([1, 6])), [plan[0, 0], np.zeros(4)])
    pol.reset(2)
    pol.planned[:] = True
    pol.reset(2, mask=np.array([False, True]))
    np.testing.assert_array_equal(pol.planned, [True, False])
    with pytest.raises(ValueError):
        m.SequenceCEM(lambda o: o, m.CEMConfig(population=8, elites=9))


def test_sequence_cem_replays_its_plans_and_passes_what_the_teacher_passes(capsys, tmp_path):
    """The teacher alone is in the first round's population, so the planned flights pass at least
    the episodes the teacher passes; the real episodes fly exactly what the copies flew."""
    import json

    from gaprt.policy import OnnxPolicy
    from training.evaluate import run_episodes

    m = _script("sequence_cem")
    assert m.main(["--episodes", "6", "--seed", "3", "--population", "4", "--elites", "2", "--iterations", "2",
                   "--w-effort", "0.1", "--save-plans", str(tmp_path / "plans.npz"), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["replay_mismatches"] == 0 and res["planned_pass_rate"] == res["success_rate"]
    saved = np.load(tmp_path / "plans.npz")
    assert saved["plans"].shape == (6, 16, 4) and saved["success"].mean() == res["success_rate"]
    assert res["plan_rms_offset"] == pytest.approx(float(np.sqrt(np.mean(saved["plans"] ** 2))))
    assert res["config"]["w_effort"] == 0.1
    teacher = OnnxPolicy("models/point_hard.onnx")

    class Teacher:
        pixels = False

        def reset(self, n, mask=None):
            pass

        def __call__(self, obs, env):
            return teacher(obs)[0]

    alone = run_episodes(Teacher(), "hard", episodes=6, seed=3, batch=6).summary()["success_rate"]
    assert res["success_rate"] >= alone
    assert m.main(["--episodes", "2", "--min-tilt-deg", "75", "--population", "3", "--elites", "1",
                   "--iterations", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["episodes"] == 2 and list(res["per_tilt_deg"]) == ["75-90"]
    with pytest.raises(SystemExit):  # no gap needs more than 90 deg of bank
        m.main(["--episodes", "2", "--min-tilt-deg", "91"])


def test_label_noise_fit_grows_the_head_and_reports_a_curve_per_width(tmp_path, capsys):
    import json

    from training.point_dagger import save_buffer

    rng = np.random.default_rng(0)
    chunk = lambda n: {"pts": rng.normal(size=(n, 32, 3)).astype(np.float32),  # noqa: E731
                       "pro": rng.normal(size=(n, 12)).astype(np.float32),
                       "y": rng.uniform(-0.9, 0.9, (n, 4)).astype(np.float32), "w": np.ones(n, np.float32)}
    parts = [chunk(300), chunk(100)]
    save_buffer(tmp_path / "buffer_002.npz", {k: [c[k] for c in parts] for k in parts[0]})
    m = _script("label_noise")
    assert m.main(["fit", str(tmp_path / "buffer_002.npz"), "--widths", "128,128", "160,128", "--epochs", "2",
                   "--batch", "128", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert (res["train_samples"], res["test_samples"]) == (300, 100)
    a, b = res["rows"]
    assert a["curve"][0] == pytest.approx(b["curve"][0], rel=1e-5)  # grown with the function kept: the same losses
    assert len(a["curve"]) == 3 and b["params"] > a["params"]
    assert a["curve"][-1][1] < a["curve"][0][1]  # random labels, but the network moves towards them


def test_label_noise_repeat_compares_two_seeds_plans(capsys):
    import json

    m = _script("label_noise")
    assert m.main(["repeat", "--episodes", "3", "--population", "4", "--iterations", "1", "--elites", "2",
                   "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert len(res["success_rate"]) == 2 and 0 <= res["changed_episodes"] <= 3
    assert res["cem_seeds"] == [0, 1] and len(res["best_plan_rms_offset"]) == 2
    assert res["knots"] == 16 and res["knot_steps"] == 5


def test_label_noise_repeat_searches_fewer_longer_knots(capsys):
    import json

    m = _script("label_noise")
    assert m.main(["repeat", "--episodes", "3", "--population", "4", "--iterations", "1", "--elites", "2",
                   "--knots", "4", "--knot-steps", "20", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["knots"] == 4 and res["knot_steps"] == 20 and len(res["success_rate"]) == 2
    with pytest.raises(SystemExit):
        m.main(["repeat", "--knots", "0"])


def test_recurrent_point_starts_as_its_source_and_the_control_forgets():
    import torch

    from training.ppo import TorchEvalPolicy, load_point_actor

    rp = _script("recurrent_point")
    source, _ = load_point_actor("models/point_hard.onnx")
    rng = np.random.default_rng(0)
    pts = torch.from_numpy(rng.normal(0.0, 0.3, (5, 32, 3)).astype(np.float32) + np.float32([2.0, 0.0, 0.0]))
    pro = torch.from_numpy(rng.normal(0.0, 0.3, (5, 12)).astype(np.float32))
    want = TorchEvalPolicy(source)({"gap_points": pts.numpy(), "proprio": pro.numpy()}, None)
    for memory in (True, False):
        net = rp.RecurrentPointPolicy(source, hidden=16, memory=memory)
        pre, h = net.step(pts, pro, torch.zeros(1, 5, 16))
        np.testing.assert_allclose(torch.tanh(pre).detach().numpy(), want, atol=1e-6)  # the branch adds 0 at first
        torch.nn.init.normal_(net.head[-1].weight, std=0.5)  # a trained branch: the state now matters, with memory
        a1, _ = net.step(pts, pro, torch.zeros(1, 5, 16))
        a2, _ = net.step(pts, pro, h + 1.0)
        assert torch.allclose(a1, a2) != memory
        # a sequence is the steps one after another from a zero state
        seq = net.sequence(pts.unsqueeze(1).repeat(1, 3, 1, 1), pro.unsqueeze(1).repeat(1, 3, 1))
        h = torch.zeros(1, 5, 16)
        for t in range(3):
            step, h = net.step(pts, pro, h)
            torch.testing.assert_close(seq[:, t], step, atol=1e-5, rtol=0)


def test_recurrent_point_runs_resumes_and_reports_the_mean(tmp_path, capsys):
    import json

    rp = _script("recurrent_point")
    common = ["--source", "models/point_hard.onnx", "--expert", "models/point_hard.onnx", "--out", str(tmp_path / "r"),
              "--episodes", "8", "--eval-episodes", "8", "--epochs", "1", "--average-from", "1", "--final-seeds", "1",
              "--json"]
    assert rp.main(["--iterations", "1", *common]) == 0
    first = json.loads(capsys.readouterr().out)
    assert [h["iteration"] for h in first["history"]] == [0, 1] and first["memory"] is True
    assert rp.main(["--iterations", "2", *common]) == 0
    cap = capsys.readouterr()
    res = json.loads(cap.out)
    assert "resuming" in cap.err and [h["iteration"] for h in res["history"]] == [0, 1, 2]
    assert res["mean_of"] == [1, 2] and 0.0 <= res["mean_success_by_seed"]["1"] <= 1.0
    assert len((tmp_path / "r" / "progress.csv").read_text().splitlines()) == 4  # the header, iterations 0-2
    with pytest.raises(SystemExit):  # resumed as the control: another experiment, refused
        rp.main(["--iterations", "3", "--no-memory", *common])
    assert "other settings (no_memory)" in capsys.readouterr().err


def test_action_gap_is_zero_for_the_driver_itself_and_not_for_another_model(capsys):
    import json

    ag = _script("action_gap")
    assert ag.main(["--driver", "models/point_hard.onnx", "--models", "models/point_hard.onnx", "models/pixel.onnx",
                    "--episodes", "4", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    same, pixel = res["models"]["models/point_hard.onnx"], res["models"]["models/pixel.onnx"]
    assert same["msd_sum"] == 0.0 and same["msd_per_action"] == [0.0] * 4
    assert pixel["msd_sum"] > 0.0 and 0.0 < pixel["smooth_share"] <= 1.0 and len(pixel["by_wall_distance"]) == 6
    x = np.random.default_rng(0).normal(size=(20, 3, 4))
    for k in (1, 4, 5):  # the moving average is np.convolve's 'same' along each flight
        want = np.apply_along_axis(lambda v: np.convolve(v, np.ones(k) / k, mode="same"), 0, x)
        np.testing.assert_allclose(ag.moving_average(x, k), want, atol=1e-12)


def test_sequence_cem_stop_clearance_passes_through_and_a_higher_one_searches_longer(capsys):
    """At 2 cm (where the score saturates) a search goes on past the flights that pass with 1 cm, so on
    these episodes it runs more rounds; beyond 2 cm, or below 0, it is refused."""
    import json

    m = _script("sequence_cem")
    common = ["--episodes", "6", "--seed", "3", "--population", "4", "--elites", "2", "--iterations", "3",
              "--knots", "1", "--knot-steps", "80", "--json"]
    rounds = {}
    for sc in ("0.01", "0.02"):
        assert m.main([*common, "--stop-clearance", sc]) == 0
        res = json.loads(capsys.readouterr().out)
        assert res["config"]["stop_clearance_m"] == float(sc)
        rounds[sc] = res["mean_rounds"]
    assert rounds["0.02"] > rounds["0.01"]
    for bad in ("-0.01", "0.03", "nan"):
        with pytest.raises(SystemExit):
            m.main([*common, "--stop-clearance", bad])


def test_failure_anatomy_finds_where_each_failed_flight_was_lost():
    """The point of loss is the last re-plan from the driver's state that passed; a failed episode
    with none counts as 'never'; the label gap is split by outcome, a lost flight's only up to its
    point of loss."""
    m = _script("failure_anatomy")
    T, n = 6, 3
    alive = np.ones((T, n), bool)
    alive[4:, 2] = False  # episode 2 ends at step 3
    xg = np.tile(np.linspace(-2.5, -0.1, T)[:, None], (1, n))  # [-2.5, -2.02, -1.54, -1.06, -0.58, -0.1]
    xg[2, 1] = -2.0  # on a bin edge: [-2, -1)
    fresh = np.zeros((T, n), bool)
    fresh[::2] = True  # re-planned at steps 0, 2, 4
    score = np.full((T, n), 1.3)
    score[3:, 1] = 0.5  # episode 1: the plans at steps 0 and 2 pass, from step 3 on none does
    score[:4, 2] = 0.2  # episode 2: no plan passes while it flies (a stale pass after its end is ignored)
    score[3, 0] = 0.1  # not a re-plan step: ignored
    driver = np.zeros((T, n, 4))
    label = np.zeros((T, n, 4))
    label[:, 1, 0] = 0.1  # episode 1's driver is 0.1 off in thrust at every step
    label[:, 2, 1] = 0.2  # episode 2's 0.2 off in roll rate
    f = {"alive": alive, "xg": xg, "score": score, "fresh": fresh, "driver": driver, "label": label,
         "ok": np.array([True, False, False])}
    last, lost_xg = m.episode_losses(f)
    np.testing.assert_array_equal(last, [4, 2, -1])
    assert lost_xg[1] == -2.0 and np.isnan(lost_xg[2])
    r = m.summarise(f, np.array([10.0, 50.0, 80.0]))
    assert r["failed"] == 2 and r["success_rate"] == pytest.approx(1 / 3, abs=1e-4)
    assert r["failed_by_tilt_deg"] == {"0-15": 0, "15-30": 0, "30-45": 0, "45-60": 1, "60-75": 0, "75-90": 1}
    assert r["never_by_tilt_deg"]["75-90"] == 1 and sum(r["never_by_tilt_deg"].values()) == 1
    assert r["failed_lost_at"]["never"] == 1 and r["failed_lost_at"]["[-2, -1) m"] == 1
    assert sum(r["failed_lost_at"].values()) == 2
    assert r["failed_lost_at_median_m"] == pytest.approx(-2.0)
    assert r["lost_steps_after_loss_mean"] == pytest.approx(3.0)  # episode 1: steps 3-5
    assert r["passed_plans_passing_share"] == 1.0  # episode 0: its re-plans at steps 0, 2 and 4 pass
    gap = r["label_gap_by_wall_distance"]
    assert gap["passed"]["[-1, -0.5) m"] == 0.0
    lost = gap["lost, before the point of loss"]
    assert lost["[-inf, -2) m"] == pytest.approx(0.01) and lost["[-2, -1) m"] == pytest.approx(0.01)
    assert lost["[-1, -0.5) m"] is None  # after the point of loss
    assert gap["never passable"]["[-inf, -2) m"] == pytest.approx(0.04)
    assert gap["never passable"]["[-1, -0.5) m"] is None  # episode 2 had ended


def test_failure_anatomy_flies_and_records_each_re_plan(capsys):
    """With the teacher as the driver, a plan from the start includes the teacher alone, i.e. the
    driver's own flight: every episode it passes scores a pass there. Re-plans come every
    --replan-every steps while an episode flies."""
    import json

    from gaprt.policy import OnnxPolicy
    from sim_bridge.env import EnvConfig, GapVecEnv
    from sim_bridge.gapset import load_gapset
    from training.evaluate import OnnxEvalPolicy

    m = _script("failure_anatomy")
    teacher = OnnxPolicy("models/point_hard.onnx")
    expert = m.SequenceCEM(lambda obs: np.asarray(teacher(obs)[0], dtype=np.float64), m.CEMConfig(
        population=4, elites=2, sigma=0.05, replan_every=5, knots=1, knot_steps=80, iterations=1,
        replan_iterations=1))
    env = GapVecEnv(6, load_gapset("hard"), config=EnvConfig(informed_reset_prob=0.0), autoreset=False)
    f = m.fly(OnnxEvalPolicy("models/point_hard.onnx", 1), expert, env,
              env.tasks.sample(np.random.default_rng(3), 6))
    steps = np.arange(len(f["alive"]))[:, None]
    np.testing.assert_array_equal(f["fresh"] & f["alive"], f["alive"] & (steps % 5 == 0))
    assert np.all(f["score"][0][f["ok"]] > 1.0)
    assert m.main(["--driver", "models/point_hard.onnx", "--teacher", "models/point_hard.onnx", "--episodes", "6",
                   "--seed", "3", "--population", "4", "--rounds", "1", "--replan-rounds", "1", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["success_rate"] == pytest.approx(f["ok"].mean(), abs=1e-4)  # the same flights, run again
    assert sum(r["failed_by_tilt_deg"].values()) == r["failed"] == sum(r["failed_lost_at"].values())
    for bad in (["--population", "2"], ["--stop-clearance", "0.03"]):
        with pytest.raises(SystemExit):
            m.main(["--driver", "models/point_hard.onnx", *bad])


def test_sequence_cem_flies_either_side_and_the_mirror_rule_passes_where_one_of_them_does(capsys, tmp_path,
                                                                                         plain_teacher):
    """With sigma ~0 the search is its base alone: --mirror passes the tasks that the teacher or its
    mirror image passes (first 8 seed-1 `hard` tasks needing >= 75 deg), and flies those that only
    the mirror image passes on its side from the start; --mirror roll passes what its side's base does."""
    import json

    m = _script("sequence_cem")
    tiny = ["--episodes", "8", "--seed", "1", "--min-tilt-deg", "75", "--population", "3", "--elites", "1",
            "--iterations", "1", "--knots", "1", "--knot-steps", "80", "--sigma", "1e-9", "--replan-every", "5",
            "--replan-iterations", "1", "--replan-sigma", "1e-9", "--json", "--model", plain_teacher]
    runs = {}
    for extra in ([], ["--base", "mirror-image"], ["--mirror", "stuck"], ["--mirror", "roll"]):
        assert m.main(tiny + extra + ["--save-plans", str(tmp_path / "p.npz")]) == 0
        res = json.loads(capsys.readouterr().out)
        saved = np.load(tmp_path / "p.npz")
        runs[" ".join(extra)] = (saved["success"], saved["mirrored"], res["switched_sides"])
    own, other, both = runs[""][0], runs["--base mirror-image"][0], runs["--mirror stuck"]
    assert (own != other).any()  # the two sides pass different tasks
    assert not runs[""][1].any() and not runs["--base mirror-image"][1].any() and runs[""][2] == 0
    assert np.all(both[0] >= (own | other))  # (more: a flight can change side after its start, too)
    assert not np.any(both[1] & own)  # where the teacher's side passes, its plans always do: never switched
    assert np.all(both[1] >= (other & ~own))  # switched at the first plan, and kept
    assert both[2] >= int(both[1].sum()) >= 1
    ok, side, switched = runs["--mirror roll"]  # each task flown on the side its gap's roll fixes, from the start
    assert side.any() and not side.all() and switched == 0
    np.testing.assert_array_equal(ok, np.where(side, other, own))
