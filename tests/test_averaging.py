"""`gaprt-train average`: the mean of snapshot weights as one exportable checkpoint."""
import json
from dataclasses import asdict

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from training.averaging import average_checkpoints  # noqa: E402
from training.cli import main  # noqa: E402
from training.networks import PointPolicy  # noqa: E402
from training.ppo import PPOArgs  # noqa: E402


def _teacher_snapshot(path, seed, hidden=(32, 32), step=1000):
    torch.manual_seed(seed)
    actor = PointPolicy((8, 16), hidden, -2.0)
    with torch.no_grad():
        for p in actor.parameters():
            p.normal_(0.0, 0.2)
        actor.proprio_norm.mean.normal_()
    args = asdict(PPOArgs(point_widths=(8, 16), hidden=hidden, init_log_std=-2.0))
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"actor": actor.state_dict(), "critic": {"w": torch.full((2, 2), float(seed))}, "opt": {"x": 1},
                "args": args, "iteration": seed, "global_step": step * seed, "wall_s": 1.0}, path)
    return actor


def test_average_is_the_elementwise_mean_and_exports(tmp_path, capsys):
    run = tmp_path / "run"
    a = _teacher_snapshot(run / "snapshots" / "iter_0010.pt", 1)
    b = _teacher_snapshot(run / "snapshots" / "iter_0020.pt", 2)
    _teacher_snapshot(run / "snapshots" / "iter_0030.pt", 3)
    ck = average_checkpoints([run / "snapshots" / "iter_0010.pt", run / "snapshots" / "iter_0020.pt"])
    w = "head.0.weight"
    torch.testing.assert_close(ck["actor"][w], (a.state_dict()[w] + b.state_dict()[w]) / 2)
    torch.testing.assert_close(ck["critic"]["w"], torch.full((2, 2), 1.5))
    m = "proprio_norm.mean"  # the observation statistics are averaged too, not taken from one file
    torch.testing.assert_close(ck["actor"][m], (a.state_dict()[m] + b.state_dict()[m]) / 2)
    assert "opt" not in ck and ck["global_step"] == 2000  # the rest comes from the last file

    out = tmp_path / "avg.pt"
    assert main(["average", str(run), "--first", "15", "--out", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert [p.rsplit("/", 1)[1] for p in res["averaged_from"]] == ["iter_0020.pt", "iter_0030.pt"]
    onnx_path = tmp_path / "avg.onnx"
    assert main(["export", str(out), "--out", str(onnx_path)]) == 0
    import onnx

    meta = json.loads({p.key: p.value for p in onnx.load(str(onnx_path)).metadata_props}["gaprt"])
    assert meta["training"]["averaged_from"] == res["averaged_from"]
    assert main(["card", str(onnx_path)]) == 0
    assert "the mean of 2 checkpoints" in (tmp_path / "avg.md").read_text()
    # the exported network is the averaged one
    import onnxruntime as ort

    avg = PointPolicy((8, 16), (32, 32), -2.0)
    avg.load_state_dict(torch.load(out, weights_only=False)["actor"])
    pts = np.random.default_rng(0).normal(size=(3, 32, 3)).astype(np.float32)
    pro = np.random.default_rng(1).normal(size=(3, 12)).astype(np.float32)
    got = ort.InferenceSession(str(onnx_path)).run(["action"], {"gap_points": pts, "proprio": pro})[0]
    want = torch.tanh(avg(torch.from_numpy(pts), torch.from_numpy(pro))).detach().numpy()
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_average_refuses_what_does_not_match(tmp_path, capsys):
    _teacher_snapshot(tmp_path / "a.pt", 1)
    _teacher_snapshot(tmp_path / "b.pt", 2, hidden=(64, 32))
    with pytest.raises(ValueError, match="architecture"):
        average_checkpoints([tmp_path / "a.pt", tmp_path / "b.pt"])
    torch.save({"student": {}, "args": {}}, tmp_path / "s.pt")
    with pytest.raises(ValueError, match="same kind"):
        average_checkpoints([tmp_path / "a.pt", tmp_path / "s.pt"])
    assert main(["average", str(tmp_path / "missing.pt"), "--out", str(tmp_path / "o.pt")]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    with pytest.raises(ValueError, match="twice"):
        average_checkpoints([tmp_path / "a.pt", tmp_path / "a.pt"])
    assert main(["average", str(tmp_path / "a.pt"), "--out", str(tmp_path / "run" / "checkpoint.pt")]) == 2
    assert "no optimizer state" in capsys.readouterr().err
    assert main(["average", str(tmp_path), "--first", "5", "--last", "2", "--out", str(tmp_path / "o.pt")]) == 2
    assert "--first" in capsys.readouterr().err
    # an averaged checkpoint does not resume a run: it says so instead of failing on a missing key
    from training.ppo import resume_checkpoint

    (tmp_path / "res").mkdir()
    torch.save(average_checkpoints([tmp_path / "a.pt"]), tmp_path / "res" / "checkpoint.pt")
    with pytest.raises(ValueError, match="init-from"):
        resume_checkpoint(tmp_path / "res" / "checkpoint.pt", None, None, None)
    (tmp_path / "empty_run").mkdir()
    assert main(["average", str(tmp_path / "empty_run"), "--out", str(tmp_path / "o.pt")]) == 2
    assert "no snapshots" in capsys.readouterr().err


def test_the_weight_ema_follows_every_step_and_keeps_the_modules_buffers():
    from training.averaging import WeightEMA

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))
    start = {k: v.clone() for k, v in net.state_dict().items()}
    ema = WeightEMA(net, 0.75)
    history = []
    for _ in range(3):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p))
            net[1].running_mean.add_(1.0)  # a buffer: not averaged, taken from the module
        ema.update(net)
        history.append({k: v.clone() for k, v in net.state_dict().items()})
    state = ema.module_state(net)
    for name, _ in net.named_parameters():
        want = start[name]
        for h in history:
            want = 0.75 * want + 0.25 * h[name]
        assert torch.allclose(state[name], want, atol=1e-6), name
        assert not torch.allclose(state[name], history[-1][name])
    assert torch.equal(state["1.running_mean"], net[1].running_mean)
    assert ema.updates == 3

    again = WeightEMA(net, 0.75)  # resuming: the saved average, not the module's weights
    again.load_state_dict(ema.state_dict())
    assert again.updates == 3
    assert all(torch.equal(again.module_state(net)[k], v) for k, v in state.items())
    with pytest.raises(ValueError, match="different network"):
        WeightEMA(torch.nn.Linear(2, 2), 0.5).load_state_dict(ema.state_dict())
    for bad in (1.0, -0.1):
        with pytest.raises(ValueError, match="decay"):
            WeightEMA(net, bad)
