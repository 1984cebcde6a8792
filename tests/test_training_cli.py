"""CLI smoke runs with tiny budgets: trajopt dataset -> teacher with IR (and resume) ->
export -> evaluate -> report; each step checks what the previous one wrote."""
import csv
import json

import numpy as np
import pytest

pytest.importorskip("torch")

from training.cli import main  # noqa: E402


def _run(capsys, *argv):
    rc = main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("train")


def test_trajopt_builds_a_resumable_dataset(workdir, capsys):
    out = workdir / "ir.npz"
    rc, o, _ = _run(capsys, "trajopt", "--gaps", "hard", "--roll-bins", "2", "--start-bins", "1",
                    "--out", str(out), "--limit", "2", "--workers", "2", "--json")
    assert rc == 0
    rep = json.loads(o)
    assert rep["subspaces"] == 2 and rep["solved_fraction"] == 1.0 and rep["worst_violation_m"] == 0.0
    rc, o, _ = _run(capsys, "trajopt", "--gaps", "hard", "--roll-bins", "2", "--start-bins", "1",
                    "--out", str(out), "--limit", "3", "--workers", "2", "--json")
    rep = json.loads(o)
    assert rep["subspaces"] == 3  # two were resumed from OUT.parts, one solved now
    from sim_bridge.informed_reset import StateBank

    bank = StateBank.load(out)
    assert bank.n_trajectories == 3 and bank.gapset == "hard"
    assert set(bank.traj_subspace.tolist()) == {0, 1, 2}
    assert bank.n_states > 50 and np.all(np.isfinite(bank.p_m))


def test_teacher_trains_resumes_and_exports(workdir, capsys):
    run = workdir / "run"
    base = ["teacher", "--gaps", "hard", "--ir", str(workdir / "ir.npz"), "--num-envs", "64", "--num-steps", "8",
            "--minibatches", "2", "--out", str(run), "--checkpoint-every", "1", "--json"]
    rc, o, _ = _run(capsys, *base, "--steps", str(64 * 8 * 2))
    assert rc == 0 and json.loads(o)["env_steps"] == 64 * 8 * 2
    rc, o, _ = _run(capsys, *base, "--steps", str(64 * 8 * 3))
    assert json.loads(o)["env_steps"] == 64 * 8 * 3  # resumed: one more iteration only
    rows = list(csv.DictReader(open(run / "progress.csv")))
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3]
    assert float(rows[-1]["from_bank_frac"]) > 0 or rows[-1]["from_bank_frac"] == "nan"
    assert "resumed from" in (run / "train.log").read_text()
    rc, o, _ = _run(capsys, "export", str(run), "--out", str(workdir / "p.onnx"))
    assert rc == 0 and (workdir / "p.onnx").is_file()
    rc, _, err = _run(capsys, "export", str(workdir / "no_run"), "--out", str(workdir / "x.onnx"))
    assert rc == 2 and "no checkpoint" in err and not (workdir / "x.onnx").exists()


def test_teacher_fine_tunes_from_another_run_with_noise(workdir, capsys):
    import torch

    src = torch.load(workdir / "run" / "checkpoint.pt", weights_only=False)
    ft = workdir / "ft"
    rc, o, _ = _run(capsys, "teacher", "--gaps", "simple", "--num-envs", "64", "--num-steps", "8", "--minibatches",
                    "2", "--epochs", "1", "--lr", "1e-9", "--out", str(ft), "--steps", str(64 * 8),
                    "--init-from", str(workdir / "run"), "--noise", "accel_m_s2=0.2", "--json")
    assert rc == 0 and json.loads(o)["env_steps"] == 64 * 8  # fresh step count, not the source's
    ck = torch.load(ft / "checkpoint.pt", weights_only=False)
    assert ck["args"]["noise"] == {"accel_m_s2": 0.2} and ck["args"]["init_from"] == str(workdir / "run")
    # started from the source's weights: one update at lr 1e-9 leaves them (almost) where they were;
    # the observation statistics carry on accumulating
    for k, v in src["actor"].items():
        if "norm" in k:
            continue
        assert torch.allclose(ck["actor"][k].float(), v.float(), atol=1e-5), k
    counts = [k for k in src["actor"] if k.endswith("count")]
    assert counts and all(ck["actor"][k] > src["actor"][k] for k in counts)
    assert "initialised from" in (ft / "train.log").read_text()
    ftf = workdir / "ft_frozen"  # the same fine-tune with the source's observation statistics kept
    rc, o, _ = _run(capsys, "teacher", "--gaps", "simple", "--num-envs", "64", "--num-steps", "8", "--minibatches",
                    "2", "--epochs", "1", "--lr", "1e-9", "--out", str(ftf), "--steps", str(2 * 64 * 8),
                    "--init-from", str(workdir / "run"), "--noise", "accel_m_s2=0.2", "--freeze-obs-norm", "--json")
    assert rc == 0
    ckf = torch.load(ftf / "checkpoint.pt", weights_only=False)
    norm_keys = [k for k in src["actor"] if "norm" in k]
    assert norm_keys and all(torch.equal(ckf["actor"][k], src["actor"][k]) for k in norm_keys)
    assert not all(torch.equal(ck["actor"][k], src["actor"][k]) for k in norm_keys)  # without the flag they move
    stop = workdir / "stop"  # --stop-at ends part-way through the schedule of --steps, resumably
    cmd = ["teacher", "--gaps", "simple", "--num-envs", "64", "--num-steps", "8", "--minibatches", "2", "--epochs",
           "1", "--lr", "1e-3", "--out", str(stop), "--steps", str(4 * 64 * 8), "--eval-every", "0"]
    for _ in range(2):  # the second call finds the run already at its stop and trains nothing
        rc, o, _ = _run(capsys, *cmd, "--stop-at", str(2 * 64 * 8 - 1), "--json")
        assert rc == 0 and json.loads(o)["env_steps"] == 2 * 64 * 8
    assert "stopped at 1,024 env steps" in (stop / "train.log").read_text()
    rc, o, _ = _run(capsys, *cmd, "--json")
    assert rc == 0 and json.loads(o)["env_steps"] == 4 * 64 * 8
    with open(stop / "progress.csv") as f:  # one schedule over the 4 iterations: 1e-3 * (0.1 + 0.9 * (1 - i/4))
        assert [float(r["lr"]) for r in csv.DictReader(f)] == pytest.approx([1e-3, 7.75e-4, 5.5e-4, 3.25e-4])
    rc, _, err = _run(capsys, "teacher", "--out", str(workdir / "ft2"), "--steps", "1", "--stop-at", "0")
    assert rc == 2 and "--stop-at" in err
    rc, _, err = _run(capsys, "teacher", "--out", str(workdir / "ft2"), "--steps", "1", "--freeze-obs-norm")
    assert rc == 2 and "--freeze-obs-norm" in err
    ft3 = workdir / "ft3"
    rc, o, _ = _run(capsys, "teacher", "--gaps", "hard", "--num-envs", "64", "--num-steps", "8", "--minibatches",
                    "2", "--epochs", "1", "--lr", "1e-9", "--out", str(ft3), "--steps", str(64 * 8),
                    "--init-from", str(workdir / "run"), "--reset-std", "--init-log-std", "-1.0", "--json")
    ls = torch.load(ft3 / "checkpoint.pt", weights_only=False)["actor"]["log_std"]
    assert rc == 0 and torch.allclose(ls, torch.full_like(ls, -1.0), atol=1e-4)
    ft4 = workdir / "ft4"  # a wider actor and critic grown from the source
    rc, o, _ = _run(capsys, "teacher", "--gaps", "simple", "--num-envs", "64", "--num-steps", "8", "--minibatches",
                    "2", "--epochs", "1", "--out", str(ft4), "--steps", str(2 * 64 * 8), "--init-from",
                    str(workdir / "run"), "--hidden", "160", "128", "--critic-hidden", "128", "144",
                    "--lr", "1e-3", "--lr-warmup", "2", "--json")
    assert rc == 0
    with open(ft4 / "progress.csv") as f:  # warm-up x the linear decay: 1e-3 * 1.0 * 1/2, then 1e-3 * 0.55 * 2/2
        lrs = [float(r["lr"]) for r in csv.DictReader(f)]
    assert lrs == pytest.approx([5e-4, 5.5e-4])
    ck4 = torch.load(ft4 / "checkpoint.pt", weights_only=False)
    assert ck4["actor"]["head.0.weight"].shape[0] == 160 and list(ck4["args"]["hidden"]) == [160, 128]
    log4 = (ft4 / "train.log").read_text()
    assert "actor grown" in log4 and "critic grown" in log4
    from training.ppo import PPOArgs, train

    with pytest.raises(ValueError, match="point encoder"):
        train(PPOArgs(gaps="simple", num_envs=8, num_steps=4, steps=32, out=str(workdir / "ft5"),
                      init_from=str(workdir / "run"), point_widths=(8, 16)), log=lambda *a, **k: None)
    rc, _, err = _run(capsys, "teacher", "--out", str(workdir / "ft2"), "--steps", "1", "--hidden", "0")
    assert rc == 2 and "--hidden" in err
    rc, _, err = _run(capsys, "teacher", "--out", str(workdir / "ft2"), "--steps", "1", "--lr-warmup", "-1")
    assert rc == 2 and "--lr-warmup" in err
    rc, _, err = _run(capsys, "teacher", "--out", str(workdir / "ft2"), "--steps", "1",
                      "--init-from", str(workdir / "missing"))
    assert rc == 2 and "no such run" in err
    rc, _, err = _run(capsys, "teacher", "--out", str(workdir / "ft2"), "--steps", "1", "--noise", "fog=1")
    assert rc == 2 and "unknown noise setting" in err
    rc, _, err = _run(capsys, "teacher", "--out", str(workdir / "ft2"), "--steps", "1", "--tilt-priority", "-1")
    assert rc == 2 and "--tilt-priority" in err


def test_teacher_with_tilt_priority_and_std_floor(workdir, capsys):
    """--tilt-priority draws more of the gaps the policy fails (steep ones, at first) and the
    std floor holds the exploration noise up while the loss pulls it down."""
    import torch

    run = workdir / "tp"
    rc, o, _ = _run(capsys, "teacher", "--gaps", "hard", "--num-envs", "128", "--num-steps", "16", "--minibatches",
                    "2", "--out", str(run), "--steps", str(128 * 16 * 3), "--tilt-priority", "2",
                    "--init-log-std", "-3.0", "--min-log-std", "-3.0", "--lr", "0.05", "--eval-every", "2",
                    "--eval-episodes", "20", "--json")
    assert rc == 0
    # the in-run evaluation: logged at iteration 2, the checkpoint kept, and select picks among them
    assert sorted(p.name for p in (run / "snapshots").iterdir()) == ["iter_0002.pt"]
    assert "eval at" in (run / "train.log").read_text()
    rc, o, _ = _run(capsys, "select", str(run), "--gaps", "hard", "--episodes", "20", "--out",
                    str(workdir / "tp_best.onnx"), "--json")
    sel = json.loads(o)
    assert rc == 0 and sel["best"]["snapshot"] == "iter_0002.pt" and (workdir / "tp_best.onnx").is_file()
    ls = torch.load(run / "checkpoint.pt", weights_only=False)["actor"]["log_std"]
    assert torch.all(ls >= -3.0 - 1e-6) and not torch.allclose(ls, torch.full_like(ls, -3.0))  # moved, not below
    rows = list(csv.DictReader(open(run / "progress.csv")))
    # an untrained policy fails everywhere, so the weights stay near uniform; the column is logged
    assert all(0.0 <= float(r["steep_frac"]) <= 1.0 for r in rows if r["steep_frac"] != "nan")
    assert [r["eval_success_rate"] != "" for r in rows] == [False, True, False]
    # the same 20 seed-1 episodes, flown by the exported snapshot: the same success rate
    assert sel["snapshots"][0]["success_rate"]["hard"] == pytest.approx(float(rows[1]["eval_success_rate"]))
    rc, _, err = _run(capsys, "pixel-rl", "--out", str(workdir / "prl"), "--steps", "1", "--tilt-priority", "1")
    assert rc == 2 and "point teacher" in err


def test_teacher_with_the_symmetry_loss(workdir, capsys):
    """--mirror-coef adds the symmetry loss: logged per iteration, and it falls as it trains."""
    run = workdir / "mirror"
    rc, _, _ = _run(capsys, "teacher", "--gaps", "simple", "--num-envs", "64", "--num-steps", "8", "--minibatches",
                    "2", "--out", str(run), "--steps", str(64 * 8 * 4), "--mirror-coef", "50", "--lr", "0.003",
                    "--eval-every", "0", "--json")
    assert rc == 0
    loss = [float(r["mirror_loss"]) for r in csv.DictReader(open(run / "progress.csv"))]
    assert len(loss) == 4 and all(np.isfinite(loss)) and loss[-1] < 0.5 * loss[0]
    assert "mirror" in (run / "train.log").read_text()
    rc, _, err = _run(capsys, "teacher", "--out", str(workdir / "m2"), "--steps", "1", "--mirror-coef", "-1")
    assert rc == 2 and "--mirror-coef" in err
    rc, _, err = _run(capsys, "pixel-rl", "--out", str(workdir / "prl"), "--steps", "1", "--mirror-coef", "1")
    assert rc == 2 and "point teacher" in err


def test_evaluate_model_and_report(workdir, capsys):
    rc, o, _ = _run(capsys, "evaluate", "--model", str(workdir / "p.onnx"), "--gaps", "hard", "--episodes", "20",
                    "--seed", "4", "--json")
    assert rc == 0
    res = json.loads(o)
    assert res["episodes"] == 20 and set(res["per_geometry"]) == {"rectangle", "rhombus", "triangle", "ellipse",
                                                                   "parallelogram"}
    assert sum(r["episodes"] for r in res["per_geometry"].values()) == 20
    assert list(res["per_tilt_deg"]) == ["0-15", "15-30", "30-45", "45-60", "60-75", "75-90"]
    assert sum(r["episodes"] for r in res["per_tilt_deg"].values()) == 20
    rc2, o2, _ = _run(capsys, "evaluate", "--model", str(workdir / "p.onnx"), "--gaps", "hard", "--episodes", "20",
                      "--seed", "4", "--batch", "7", "--json")
    r2 = json.loads(o2)
    assert r2["success_rate"] == res["success_rate"] and r2["normalized_return"] == pytest.approx(res["normalized_return"])
    rc3, o3, _ = _run(capsys, "evaluate", "--model", str(workdir / "p.onnx"), "--gaps", "hard", "--episodes", "20",
                      "--seed", "4", "--noise", "velocity_m_s=0.5", "latency_steps=1,2", "--json")
    r3 = json.loads(o3)
    assert rc3 == 0 and r3["noise"] == {"velocity_m_s": 0.5, "latency_steps": [1, 2]} and r3["episodes"] == 20
    assert res["noise"] == {}
    (workdir / "ev.json").write_text(o)
    rc, o, _ = _run(capsys, "report", "--runs", str(workdir / "run"), "--eval", f"teacher={workdir / 'ev.json'}",
                    "--out", str(workdir / "report"))
    assert rc == 0
    assert (workdir / "report" / "curves.png").stat().st_size > 10_000
    md = (workdir / "report" / "README.md").read_text()
    assert "| run |" in md and "teacher" in md
    assert f"Made by `gaprt-train report --runs {workdir / 'run'} --eval teacher={workdir / 'ev.json'}" in md
    assert (workdir / "report" / "by_bank_angle.png").stat().st_size > 5_000 and "| teacher | hard | " in md


def test_bad_inputs_fail_clearly(workdir, capsys):
    rc, _, err = _run(capsys, "evaluate", "--model", str(workdir / "missing.onnx"), "--episodes", "2")
    assert rc == 2 and "missing.onnx" in err
    rc, _, err = _run(capsys, "teacher", "--ir", str(workdir / "nope.npz"), "--out", str(workdir / "x"), "--steps", "1")
    assert rc == 2 and "no informed-reset dataset" in err
    rc, _, err = _run(capsys, "evaluate", "--policy", "warp-drive", "--episodes", "2")
    assert rc == 2 and "unknown baseline 'warp-drive'" in err
    rc, _, err = _run(capsys, "evaluate", "--policy", "hover", "--episodes", "2", "--noise", "fog=1")
    assert rc == 2 and "unknown noise setting" in err


def test_anchor_keeps_a_fine_tune_near_its_source_and_resumes(workdir, capsys):
    import torch

    src = torch.load(workdir / "run" / "checkpoint.pt", weights_only=False)["actor"]

    def fine_tune(name, coef, iters):
        rc, o, _ = _run(capsys, "teacher", "--gaps", "hard", "--num-envs", "64", "--num-steps", "8",
                        "--minibatches", "2", "--lr", "3e-3", "--out", str(workdir / name), "--steps",
                        str(4 * 64 * 8), "--stop-at", str(iters * 64 * 8), "--init-from", str(workdir / "run"),
                        "--anchor-coef", str(coef), "--eval-every", "0", "--json")
        assert rc == 0
        return torch.load(workdir / name / "checkpoint.pt", weights_only=False)

    from sim_bridge.env import GapVecEnv
    from training.ppo import load_actor

    env = GapVecEnv(256, "hard")
    obs, _ = env.reset(seed=3)
    pts, pro = torch.from_numpy(obs["gap_points"]), torch.from_numpy(obs["proprio"])
    with torch.no_grad():
        mean0 = load_actor(workdir / "run")[0](pts, pro)

    def distance(run):  # how far the actor's mean action moved from the source's, on 256 start states
        with torch.no_grad():
            return float(((load_actor(workdir / run)[0](pts, pro) - mean0) ** 2).sum(-1).mean())

    free, held = fine_tune("anc0", 0, 3), fine_tune("anc", 1e4, 2)
    assert "anchor" not in free and "anchor" in held
    assert all(torch.equal(held["anchor"][k], v) for k, v in src.items())  # the anchor is the source
    rows = list(csv.DictReader(open(workdir / "anc" / "progress.csv")))
    assert all(float(r["anchor_kl"]) >= 0 for r in rows)
    resumed = fine_tune("anc", 1e4, 3)  # resumed: the anchor is still the source, not the resumed actor
    assert all(torch.equal(resumed["anchor"][k], v) for k, v in src.items())
    assert distance("anc") < 0.5 * distance("anc0")  # the PPO updates alone move it further
    rc, _, err = _run(capsys, "teacher", "--out", str(workdir / "anc2"), "--steps", "1", "--anchor-coef", "1")
    assert rc == 2 and "--init-from" in err
    rc, _, err = _run(capsys, "teacher", "--out", str(workdir / "anc2"), "--steps", "1", "--anchor-coef", "-1",
                      "--init-from", str(workdir / "run"))
    assert rc == 2 and "--anchor-coef" in err


def test_model_card_from_metadata_and_eval(workdir, capsys):
    rc, o, _ = _run(capsys, "card", str(workdir / "p.onnx"), "--eval", f"hard={workdir / 'ev.json'}",
                    "--command", "gaprt-train teacher --gaps hard")
    assert rc == 0
    md = (workdir / "p.md").read_text()
    ev = json.loads((workdir / "ev.json").read_text())
    assert "gaprt-train teacher --gaps hard" in md
    assert f"| hard | 20 | 4 | {ev['success_rate']:.3f} |" in md
    assert "| env steps | 1,536 |" in md
    saved = json.loads((workdir / "p.json").read_text())
    assert saved["card"] == "p.md" and saved["evaluations"]["hard"] == ev
    t = ev["per_tilt_deg"]
    assert "| hard | " + " | ".join(f"{t[b]['success_rate']:.2f}" for b in t) + " |" in md
    # a repeated --eval / --command adds to the earlier ones (session 10's card lost two of three)
    rc, _, _ = _run(capsys, "card", str(workdir / "p.onnx"), "--eval", f"hard={workdir / 'ev.json'}",
                    "--eval", f"again={workdir / 'ev.json'}", "--command", "first", "--command", "second")
    assert rc == 0
    md = (workdir / "p.md").read_text()
    assert f"| hard | 20 | 4 | {ev['success_rate']:.3f} |" in md and f"| again | 20 | 4 |" in md
    assert "first" in md and "second" in md
    assert set(json.loads((workdir / "p.json").read_text())["evaluations"]) == {"hard", "again"}


def test_repeated_list_options_accumulate():
    from training.cli import build_parser
    a = build_parser().parse_args(["teacher", "--reward", "w_pass_speed=1", "--reward", "v_max_m_s=8",
                                   "--noise", "depth_m=0.02", "--noise", "latency_steps=1,2"])
    assert a.reward_kv == ["w_pass_speed=1", "v_max_m_s=8"]
    assert a.noise_kv == ["depth_m=0.02", "latency_steps=1,2"]


def test_ir_merge_weights_a_dataset_up(workdir, capsys):
    import numpy as np

    from sim_bridge.informed_reset import StateBank

    src = workdir / "ir.npz"  # from test_trajopt_builds_a_resumable_dataset: 3 trajectories
    if not src.exists():
        rc, _, _ = _run(capsys, "trajopt", "--gaps", "hard", "--roll-bins", "2", "--start-bins", "1",
                        "--out", str(src), "--limit", "2", "--workers", "2", "--json")
        assert rc == 0
    n = StateBank.load(src).n_trajectories
    out = workdir / "merged.npz"
    rc, o, _ = _run(capsys, "ir-merge", str(src), str(src), "--repeat", "1", "2", "--out", str(out))
    assert rc == 0 and f"{3 * n} trajectories" in o
    m = StateBank.load(out)
    assert m.n_trajectories == 3 * n and np.array_equal(m.traj_gap_index[:n], m.traj_gap_index[n:2 * n])
    rc, _, err = _run(capsys, "ir-merge", str(src), "--repeat", "1", "2", "--out", str(out))
    assert rc == 2 and "one count per dataset" in err


def test_es_fine_tunes_an_onnx_policy_and_refuses_bad_inputs(workdir, capsys):
    out = workdir / "es"
    rc, stdout, _ = _run(capsys, "es", "--source", "models/point_hard.onnx", "--out", str(out), "--pairs", "2",
                         "--tasks", "4", "--updates", "2", "--eval-every", "1", "--eval-episodes", "8", "--json")
    assert rc == 0
    res = json.loads(stdout)
    assert [h["iteration"] for h in res["history"]] == [0, 1, 2]
    assert (out / "es_00002.onnx").exists()
    rc, stdout, _ = _run(capsys, "evaluate", "--model", str(out / "es_00002.onnx"), "--episodes", "4", "--json")
    assert rc == 0 and 0.0 <= json.loads(stdout)["success_rate"] <= 1.0
    rc, _, err = _run(capsys, "es", "--source", "models/pixel.onnx", "--out", str(workdir / "es_pix"))
    assert rc == 2 and "pixel policy" in err
    rc, _, err = _run(capsys, "es", "--source", "models/point_hard.onnx", "--out", str(workdir / "es_bad"), "--pairs", "1")
    assert rc == 2 and "--pairs >= 2" in err
    assert not (workdir / "es_bad").exists()


def test_es_snapshots_average_and_export_like_a_teacher_run(workdir, capsys):
    """`average` takes ES snapshots, `export` writes the mean as a model with its lineage, and `es` resumes
    from a snapshot file as a source."""
    import torch

    out = workdir / "es"  # written by the test above
    files = [str(out / "es_00001.pt"), str(out / "es_00002.pt")]
    rc, _, _ = _run(capsys, "average", *files, "--out", str(workdir / "avg" / "es_mean.pt"))
    assert rc == 0
    rc, _, _ = _run(capsys, "export", str(workdir / "avg" / "es_mean.pt"), "--out", str(workdir / "es_mean.onnx"))
    assert rc == 0
    from training.onnx_import import point_actor_from_onnx

    actor, training = point_actor_from_onnx(workdir / "es_mean.onnx")
    assert training["fine_tune"]["averaged_from"] == files
    assert training["algorithm"].startswith("PPO")  # the source's lineage is kept
    w = [torch.load(f, weights_only=False)["actor"]["head.4.weight"] for f in files]
    torch.testing.assert_close(actor.state_dict()["head.4.weight"], (w[0] + w[1]) / 2, atol=1e-6, rtol=0)
    rc, _, _ = _run(capsys, "es", "--source", files[1], "--out", str(workdir / "es_from_pt"), "--pairs", "2",
                    "--tasks", "2", "--updates", "1", "--eval-every", "1", "--eval-episodes", "4", "--json")
    assert rc == 0
    _, training2 = point_actor_from_onnx(workdir / "es_from_pt" / "es_00001.onnx")
    assert training2["fine_tune"]["source"] == files[1]
    assert training2["fine_tune"]["source_fine_tune"]["updates"] == 2  # the first fine-tune's record travels on
    rc, _, _ = _run(capsys, "card", str(workdir / "es_from_pt" / "es_00001.onnx"))
    card = (workdir / "es_from_pt" / "es_00001.md").read_text()
    assert rc == 0 and "| fine-tune 1 | evolution strategies" in card and "| fine-tune 2 |" in card
    assert "from models/point_hard.onnx" in card and f"from {files[1]}" in card
