"""Expert iteration for the point policy: a tiny run learns, snapshots, resumes and refuses other settings."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from training.onnx_import import point_actor_from_onnx
from training.point_dagger import PointDaggerArgs, train
from training.ppo import load_point_actor


def test_a_tiny_run_moves_the_learner_snapshots_and_resumes(tmp_path):
    args = PointDaggerArgs(source="models/point_hard.onnx", out=str(tmp_path / "pd"), iterations=2, episodes=12,
                           candidates=4, eval_episodes=10, epochs=1, batch=256, lr=1e-3)
    res = train(args, log=lambda *_: None)
    assert [h["iteration"] for h in res["history"]] == [0, 1, 2]
    row = res["history"][-1]
    assert row["samples"] > 12 * 10 and 0.0 <= row["changed_share"] <= 1.0 and row["loss"] >= 0.0
    before = load_point_actor(args.source)[0].state_dict()
    ck = torch.load(tmp_path / "pd" / "it_002.pt", weights_only=False)
    moved = [k for k in before if "norm" not in k and k != "log_std" and not torch.equal(before[k], ck["actor"][k])]
    assert moved, "the learner should have moved"
    for k in before:  # the normalisation stays the source's
        if "norm" in k:
            assert torch.equal(before[k], ck["actor"][k])
    actor, training = point_actor_from_onnx(tmp_path / "pd" / "it_002.onnx")
    assert all(torch.allclose(actor.state_dict()[k], ck["actor"][k], atol=1e-6) for k in moved)
    assert training["fine_tune"]["iterations_done"] == 2
    lines = (tmp_path / "pd" / "progress.csv").read_text().splitlines()
    assert len(lines) == 3 and lines[0].startswith("iteration,success_rate")
    # the mean of two iterations exports as a point policy that flies the mean weights
    from training.averaging import average_to_file
    from training.export import export_run

    avg = average_to_file([tmp_path / "pd" / "it_001.pt", tmp_path / "pd" / "it_002.pt"], tmp_path / "avg.pt")
    mean_actor, meta = point_actor_from_onnx(export_run(avg, tmp_path / "avg.onnx"))
    one = torch.load(tmp_path / "pd" / "it_001.pt", weights_only=False)["actor"]
    for k in moved:
        torch.testing.assert_close(mean_actor.state_dict()[k], (one[k] + ck["actor"][k]) / 2, atol=1e-6, rtol=0)
    assert len(meta["fine_tune"]["averaged_from"]) == 2
    res3 = train(PointDaggerArgs(**{**args.__dict__, "iterations": 3}), log=lambda *_: None)
    assert [h["iteration"] for h in res3["history"]] == [0, 1, 2, 3]
    assert len((tmp_path / "pd" / "progress.csv").read_text().splitlines()) == 4
    # the resumed iteration 3 is the one an uninterrupted run flies: same samples, same weights
    whole = train(PointDaggerArgs(**{**args.__dict__, "iterations": 3, "out": str(tmp_path / "whole")}),
                  log=lambda *_: None)
    assert whole["history"][-1]["samples"] == res3["history"][-1]["samples"]
    a = torch.load(tmp_path / "pd" / "it_003.pt", weights_only=False)["actor"]
    b = torch.load(tmp_path / "whole" / "it_003.pt", weights_only=False)["actor"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert sorted(p.name for p in (tmp_path / "pd").glob("buffer_*.npz")) == ["buffer_003.npz"]  # the last one only
    with pytest.raises(ValueError, match="other settings"):
        train(PointDaggerArgs(**{**args.__dict__, "sigma": 0.3}), log=lambda *_: None)


def test_the_cem_expert_labels_a_tiny_run(tmp_path):
    args = PointDaggerArgs(source="models/point_hard.onnx", out=str(tmp_path / "pd"), iterations=1, episodes=6,
                           expert="cem", candidates=4, sigma=0.05, eval_episodes=6, epochs=1, batch=256)
    row = train(args, log=lambda *_: None)["history"][-1]
    assert row["iteration"] == 1 and row["samples"] > 6 * 10 and 0.0 <= row["changed_share"] <= 1.0
    assert json.loads(json.dumps(torch.load(tmp_path / "pd" / "it_001.pt", weights_only=False)["args"]))["expert"] == "cem"
    from training.model_card import write_card
    from training.point_dagger import method_name

    card = write_card(str(tmp_path / "pd" / "it_001.onnx"), {}, []).read_text()
    assert "DAgger from the CEM-MPC over action-offset sequences" in card and "1 iterations" in card
    # a record that predates the expert field was the lookahead's; one whose method string lags its expert follows the expert
    assert "lookahead search" in method_name({"method": "x"})
    assert "CEM-MPC" in method_name({"method": "expert iteration: DAgger from the lookahead search", "expert": "cem"})
    with pytest.raises(ValueError, match="unknown expert"):
        train(PointDaggerArgs(**{**args.__dict__, "expert": "oracle", "out": str(tmp_path / "x")}), log=lambda *_: None)


def test_the_cem_expert_plans_with_the_knots_asked_for_and_an_old_run_resumes(tmp_path, monkeypatch):
    import training.sequence_cem as sc

    seen = []
    init = sc.SequenceCEM.__init__

    def spy(self, act, config=None, env_config=None):
        seen.append(config)
        init(self, act, config, env_config)

    monkeypatch.setattr(sc.SequenceCEM, "__init__", spy)
    args = PointDaggerArgs(source="models/point_hard.onnx", out=str(tmp_path / "pd"), iterations=1, episodes=4,
                           expert="cem", candidates=4, sigma=0.05, eval_episodes=4, epochs=1, batch=256,
                           cem_knots=1, cem_knot_steps=80)
    train(args, log=lambda *_: None)
    assert (seen[-1].knots, seen[-1].knot_steps, seen[-1].replan_every) == (1, 80, 5)
    ck_path = tmp_path / "pd" / "it_001.pt"
    ck = torch.load(ck_path, weights_only=False)
    assert (ck["args"]["cem_knots"], ck["args"]["cem_knot_steps"]) == (1, 80)
    # a run from before the knot fields resumes with the knots it had (16 x 5)
    old = tmp_path / "old"
    old.mkdir()
    for f in (tmp_path / "pd").iterdir():
        (old / f.name).write_bytes(f.read_bytes())
    ck["args"] = {**{k: v for k, v in ck["args"].items() if k not in ("cem_knots", "cem_knot_steps")}, "out": str(old)}
    torch.save(ck, old / "it_001.pt")
    with pytest.raises(ValueError, match="cem_knot"):  # resumed with other knots than it had: refused
        train(PointDaggerArgs(**{**args.__dict__, "out": str(old), "iterations": 2}), log=lambda *_: None)
    res = train(PointDaggerArgs(**{**args.__dict__, "out": str(old), "iterations": 2, "cem_knots": 16,
                                   "cem_knot_steps": 5}), log=lambda *_: None)
    assert res["history"][-1]["iteration"] == 2


def test_cli_refuses_a_search_without_candidates(capsys):
    from training.cli import main

    assert main(["point-dagger", "--source", "models/point_hard.onnx", "--out", "/tmp/x", "--candidates", "1"]) == 2
    assert "candidates" in capsys.readouterr().err
    assert main(["point-dagger", "--source", "models/point_hard.onnx", "--out", "/tmp/x", "--expert", "cem",
                 "--candidates", "2"]) == 2
    assert "--expert cem needs" in capsys.readouterr().err
    assert main(["point-dagger", "--source", "models/point_hard.onnx", "--out", "/tmp/x", "--expert", "cem",
                 "--cem-knots", "0"]) == 2
    assert "--cem-knots" in capsys.readouterr().err
    assert main(["point-dagger", "--source", "models/point_hard.onnx", "--out", "/tmp/x", "--cem-mirror", "start"]) == 2
    assert "--cem-mirror goes with --expert cem" in capsys.readouterr().err


def test_sample_tasks_draws_the_steep_share_and_refuses_an_impossible_one():
    from sim_bridge.env import EnvConfig, GapVecEnv
    from sim_bridge.gapset import load_gapset
    from training.es import sample_tasks

    env = GapVecEnv(4, load_gapset("hard"), config=EnvConfig(informed_reset_prob=0.0), autoreset=False)
    rng = np.random.default_rng(0)
    t = sample_tasks(env, rng, 40, 0.75, 60.0)
    bank = np.rad2deg(env.task_tilt_rad(t.gap_index, t.roll_rad))
    assert len(bank) == 40 and int((bank >= 60.0).sum()) >= 30  # 30 drawn steep, the other 10 from the rest
    u = sample_tasks(env, rng, 40, 0.0, 60.0)
    assert int((np.rad2deg(env.task_tilt_rad(u.gap_index, u.roll_rad)) >= 60.0).sum()) < 30  # uniform: about a third
    with pytest.raises(ValueError, match="too few tasks with >= 89.9 deg"):
        sample_tasks(env, rng, 40, 1.0, 89.9)


def test_point_dagger_refuses_an_impossible_steep_share_before_it_evaluates(tmp_path):
    args = PointDaggerArgs(source="models/point_hard.onnx", out=str(tmp_path / "pd"), iterations=1, episodes=8,
                           candidates=3, eval_episodes=4, steep_fraction=1.0, steep_deg=89.9)
    with pytest.raises(ValueError, match="lower --steep-fraction"):
        train(args, log=lambda *_: None)
    assert not (tmp_path / "pd" / "progress.csv").exists()


def test_a_steep_run_flies_steep_tasks_and_resumes_a_run_from_before_the_field(tmp_path, monkeypatch):
    import training.point_dagger as pd

    drawn = []
    real = pd.sample_tasks

    def spy(env, rng, n, fraction, deg):
        t = real(env, rng, n, fraction, deg)
        drawn.append(np.rad2deg(env.task_tilt_rad(t.gap_index, t.roll_rad)))
        return t

    monkeypatch.setattr(pd, "sample_tasks", spy)
    args = PointDaggerArgs(source="models/point_hard.onnx", out=str(tmp_path / "pd"), iterations=1, episodes=8,
                           candidates=3, eval_episodes=4, epochs=1, batch=256, steep_fraction=1.0, steep_deg=60.0)
    train(args, log=lambda *_: None)
    assert len(drawn) == 2 and all(len(d) == 8 and np.all(d >= 60.0) for d in drawn)  # the up-front check, iteration 1
    # a checkpoint written before the steep fields existed resumes with them at their defaults ...
    ck_path = tmp_path / "pd" / "it_001.pt"
    ck = torch.load(ck_path, weights_only=False)
    for k in ("steep_fraction", "steep_deg"):
        ck["args"].pop(k)
    torch.save(ck, ck_path)
    with pytest.raises(ValueError, match="steep_deg, steep_fraction"):  # ... so this run's settings differ
        train(PointDaggerArgs(**{**args.__dict__, "iterations": 2}), log=lambda *_: None)
    res = train(PointDaggerArgs(**{**args.__dict__, "iterations": 2, "steep_fraction": 0.0, "steep_deg": 45.0}),
                log=lambda *_: None)
    assert [h["iteration"] for h in res["history"]] == [0, 1, 2] and len(drawn) == 4


def test_cli_refuses_a_steep_share_outside_0_1(capsys):
    from training.cli import main

    assert main(["point-dagger", "--source", "models/point_hard.onnx", "--out", "/tmp/x", "--steep-fraction", "1.5"]) == 2
    assert "--steep-fraction must be in [0, 1]" in capsys.readouterr().err


def test_a_fixed_pixel_model_labels_with_its_own_actions_and_memory_along_the_flight():
    from sim_bridge.env import EnvConfig, GapVecEnv
    from sim_bridge.gapset import load_gapset
    from training.evaluate import OnnxEvalPolicy
    from training.lookahead import settle_episodes
    from training.point_dagger import PolicyExpert, collect

    expert = PolicyExpert("models/pixel.onnx")
    assert expert.pixels
    env = GapVecEnv(4, load_gapset("hard"), config=EnvConfig(informed_reset_prob=0.0), autoreset=False, pixels=True)
    tasks = env.tasks.sample(np.random.default_rng(3), 4)
    hover = lambda obs, env: np.zeros((env.num_envs, 4), np.float32)  # noqa: E731  the learner: not the expert
    runs = [collect(hover, expert, env, tasks, 1.0, np.random.default_rng(0), 40, 1.5) for _ in range(2)]
    # the expert flew every episode: its labels are what the model alone does on them, step by step
    ref = OnnxEvalPolicy("models/pixel.onnx")
    obs, _ = env.reset(options={"tasks": tasks})
    ref.reset(4)
    want, ok, done = [], np.zeros(4, bool), np.zeros(4, bool)
    for _ in range(40):
        a = ref(obs, env)
        want.append(a[np.flatnonzero(env._active)])
        obs, _, term, trunc, info = env.step(a)
        if settle_episodes(env, term, trunc, info, ok, done):
            break
    want = np.concatenate(want)
    for pts, pro, y, near, ok, by_exp in runs:  # the second collection starts from a zero state again
        assert by_exp.all() and len(y) == len(want)
        np.testing.assert_allclose(y, want, atol=1e-5)
    # flown by the learner instead, the labels are what the model says along the learner's flight, its
    # memory kept from step to step (not a model reset at every step)
    pts, pro, y, *_ = collect(hover, expert, env, tasks, 0.0, np.random.default_rng(0), 40, 1.5)
    obs, _ = env.reset(options={"tasks": tasks})
    ref.reset(4)
    once = OnnxEvalPolicy("models/pixel.onnx")  # the same model with its state zeroed before every step
    kept, fresh, ok, done = [], [], np.zeros(4, bool), np.zeros(4, bool)
    for _ in range(40):
        alive = np.flatnonzero(env._active)
        kept.append(ref(obs, env)[alive])
        once.reset(4)
        fresh.append(once(obs, env)[alive])
        obs, _, term, trunc, info = env.step(hover(obs, env))
        if settle_episodes(env, term, trunc, info, ok, done):
            break
    np.testing.assert_allclose(y, np.concatenate(kept), atol=1e-5)
    assert not np.allclose(y, np.concatenate(fresh), atol=1e-3)


def test_a_tiny_run_learns_from_a_fixed_model_and_says_so(tmp_path, capsys):
    from training.cli import main
    from training.model_card import write_card

    args = PointDaggerArgs(source="models/point_hard.onnx", out=str(tmp_path / "pd"), iterations=1, episodes=6,
                           expert="policy", expert_model="models/pixel.onnx", eval_episodes=6, epochs=1, batch=256)
    row = train(args, log=lambda *_: None)["history"][-1]
    assert row["samples"] > 6 * 10 and row["changed_share"] == 1.0 and row["collect_success_expert"] is not None
    card = write_card(str(tmp_path / "pd" / "it_001.onnx"), {}, []).read_text()
    assert "DAgger from a fixed policy's actions" in card and "pixel.onnx" in card
    with pytest.raises(ValueError, match="another --expert-model"):  # resumed with another expert model: refused
        train(PointDaggerArgs(**{**args.__dict__, "iterations": 2, "expert_model": "models/point_hard.onnx"}),
              log=lambda *_: None)
    moved = tmp_path / "same_model_elsewhere.onnx"  # the same file under another path resumes
    moved.write_bytes(Path("models/pixel.onnx").read_bytes())
    row2 = train(PointDaggerArgs(**{**args.__dict__, "iterations": 2, "expert_model": str(moved)}),
                 log=lambda *_: None)["history"][-1]
    assert row2["iteration"] == 2
    snap = tmp_path / "pd" / "it_002.pt"  # a snapshot from before the hash: the path decides, as it did
    ck = torch.load(snap, weights_only=False)
    del ck["expert_sha256"]
    torch.save(ck, snap)
    with pytest.raises(ValueError, match=r"other settings \(expert_model\)"):
        train(PointDaggerArgs(**{**args.__dict__, "iterations": 3}), log=lambda *_: None)
    for extra, msg in ((["--expert", "policy"], "needs --expert-model"),
                       (["--expert-model", "models/pixel.onnx"], "only goes with --expert policy"),
                       (["--expert", "policy", "--expert-model", "models/pixel.onnx", "--rebase-every", "2"],
                        "--rebase-every"),
                       (["--expert", "policy", "--expert-model", str(tmp_path / "none.onnx")], "no such file")):
        assert main(["point-dagger", "--source", "models/point_hard.onnx", "--out", str(tmp_path / "x"), *extra]) == 2
        assert msg in capsys.readouterr().err
