"""An exported point policy reads back into the torch actor it came from, and a teacher run
can start from the ONNX file (fresh critic trained alone first); an exported pixel student reads
back into its PixelPolicy."""
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from training.cli import main  # noqa: E402
from training.export import export_point_policy  # noqa: E402
from training.networks import PointPolicy  # noqa: E402
from training.onnx_import import OBS_COUNT, pixel_student_from_onnx, point_actor_from_onnx  # noqa: E402


def _random_actor(widths=(16, 32), hidden=(128, 128)) -> PointPolicy:
    torch.manual_seed(3)
    actor = PointPolicy(widths, hidden, -3.5)
    with torch.no_grad():
        for name, p in actor.named_parameters():
            if name.endswith("bias"):
                p.normal_(0.0, 0.3)  # the exported init has zero biases: make them tell layers apart
        actor.point_norm.mean.copy_(torch.tensor([2.0, 0.1, -0.2]))
        actor.point_norm.var.copy_(torch.tensor([0.5, 0.15, 0.25]))
        actor.proprio_norm.mean.normal_()
        var = torch.rand(12) + 0.05
        var[5] = 0.0  # a feature that never varied: the graph zeroes it
        actor.proprio_norm.var.copy_(var)
        actor.mean_bias.copy_(torch.tensor([0.3, 0.0, -0.1, 0.05]))
    return actor.eval()


def test_export_then_import_gives_back_the_actor(tmp_path):
    src = _random_actor()
    path = export_point_policy(src, tmp_path / "p.onnx", training={"env_steps": 123})
    got, training = point_actor_from_onnx(path, log_std=-3.5)
    assert training == {"env_steps": 123}
    want = src.state_dict()
    for k, v in got.state_dict().items():
        if k.endswith("count"):
            assert float(v) == OBS_COUNT
        elif k.endswith("var"):  # rebuilt from the folded rsqrt: relative error of float32
            assert torch.allclose(v, want[k], rtol=1e-5, atol=1e-7), k
        else:
            assert torch.equal(v, want[k].float()), k
    assert tuple(got.head[0].weight.shape) == (128, 55)


def test_pixel_export_then_import_gives_back_the_student(tmp_path):
    from training.export import export_pixel_policy
    from training.student import PixelPolicy

    torch.manual_seed(5)
    src = PixelPolicy(hidden=24, channels=(8, 16, 16, 16), feature_dim=32, head=(32, 16),
                      init_action=torch.tensor([0.1, 0.0, 0.2, -0.3]))
    with torch.no_grad():
        for name, p in src.named_parameters():
            if name.endswith("bias"):
                p.normal_(0.0, 0.3)  # zero-initialised biases would hide a mixed-up GRU gate order
        src.proprio_norm.mean.normal_()
        var = torch.rand(12) + 0.05
        var[4] = 0.0
        src.proprio_norm.var.copy_(var)
    path = export_pixel_policy(src.eval(), tmp_path / "s.onnx", training={"iterations": 7})
    got, training = pixel_student_from_onnx(path)  # also checked against the graph over 3 steps
    assert training == {"iterations": 7}
    assert (got.hidden, got.encoder.out_dim) == (24, 32)
    want = src.state_dict()
    assert set(got.state_dict()) == set(want)
    for k, v in got.state_dict().items():
        if k.endswith("count"):
            assert float(v) == OBS_COUNT
        elif k.endswith("var"):
            assert torch.allclose(v, want[k], rtol=1e-5, atol=1e-7), k
        else:
            assert torch.equal(v, want[k].float()), k
    shipped, tr = pixel_student_from_onnx("models/pixel.onnx")
    assert shipped.hidden == 128 and tr["teachers"]
    with pytest.raises(ValueError, match="point policy"):
        pixel_student_from_onnx("models/point_hard.onnx")


def test_the_shipped_teachers_import(tmp_path):
    for name in ("point_hard", "point_simple"):
        actor, training = point_actor_from_onnx(f"models/{name}.onnx", log_std=-3.5)  # checked against the graph
        assert training["gaps"] in ("hard", "simple")
        assert torch.allclose(actor.log_std, torch.full((4,), -3.5))
    with pytest.raises(ValueError, match="pixel policy"):
        point_actor_from_onnx("models/pixel.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(open("models/point_hard.onnx", "rb").read())
    import onnx

    m = onnx.load(str(bad))
    del m.metadata_props[:]
    onnx.save(m, str(bad))
    with pytest.raises(ValueError, match="no gaprt metadata"):
        point_actor_from_onnx(bad)


def test_teacher_starts_from_an_onnx_file_with_a_critic_warmup(tmp_path, capsys):
    src = _random_actor()
    onnx_path = export_point_policy(src, tmp_path / "p.onnx", training={"env_steps": 5})
    imported, _ = point_actor_from_onnx(onnx_path, log_std=-3.5)
    base = ["teacher", "--gaps", "hard", "--num-envs", "64", "--num-steps", "8", "--minibatches", "2", "--epochs", "1",
            "--lr", "1e-3", "--init-from", str(onnx_path), "--init-log-std", "-3.5", "--eval-every", "0", "--gae-lambda", "1", "--json"]
    warm = tmp_path / "warm"  # two iterations, both inside the warm-up: only the critic moves
    assert main([*base, "--out", str(warm), "--steps", str(2 * 64 * 8), "--critic-warmup", "2"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["env_steps"] == 2 * 64 * 8
    ck = torch.load(warm / "checkpoint.pt", weights_only=False)
    assert ck["args"]["gae_lambda"] == 1.0
    for k, v in imported.state_dict().items():
        assert torch.equal(ck["actor"][k], v), k  # weights, std and observation statistics untouched
    log = (warm / "train.log").read_text()
    assert "critic warm-up: iterations 1-2" in log and "checked against the graph" in log
    from training.ppo import PPOArgs, make_networks, train

    torch.manual_seed(0)  # the run's seed: its critic as initialised
    _, critic0 = make_networks(PPOArgs(), 5)  # the hard set's five geometries
    assert any(not torch.equal(critic0.state_dict()[k], ck["critic"][k]) for k in ck["critic"] if "norm" not in k)
    learn = tmp_path / "learn"  # the default warm-up for an ONNX source is 100 iterations; 1 here
    assert main([*base, "--out", str(learn), "--steps", str(2 * 64 * 8), "--critic-warmup", "1"]) == 0
    capsys.readouterr()
    ck2 = torch.load(learn / "checkpoint.pt", weights_only=False)
    assert not torch.equal(ck2["actor"]["head.0.weight"], imported.state_dict()["head.0.weight"])
    for k in ("point_norm.mean", "point_norm.var", "proprio_norm.mean", "proprio_norm.var"):
        assert torch.equal(ck2["actor"][k], imported.state_dict()[k]), k  # the graph's statistics, kept
    # the critic's second iteration saw the same data in both runs (the actor had not moved before
    # that rollout), and the policy loss does not reach it: it is the warm run's critic exactly
    assert all(torch.equal(ck["critic"][k], ck2["critic"][k]) for k in ck["critic"])
    ramp = tmp_path / "ramp"  # an --lr-warmup ramp starts when the actor starts to learn
    assert main([*base, "--out", str(ramp), "--steps", str(3 * 64 * 8), "--critic-warmup", "1", "--lr-warmup", "2"]) == 0
    capsys.readouterr()
    import csv

    with open(ramp / "progress.csv") as f:  # 1e-3 * (0.1 + 0.9 * (1 - i/3)) * ramp: 1, 1/2, 2/2
        assert [float(r["lr"]) for r in csv.DictReader(f)] == pytest.approx([1e-3, 0.5 * 7e-4, 4e-4])
    with pytest.raises(ValueError, match="other sizes"):
        train(PPOArgs(gaps="hard", num_envs=8, num_steps=4, steps=32, out=str(tmp_path / "x"),
                      init_from=str(onnx_path), hidden=(64, 64)), log=lambda *a, **k: None)
    assert main(["teacher", "--out", str(tmp_path / "y"), "--steps", "1", "--critic-warmup", "-1"]) == 2
    assert "--critic-warmup" in capsys.readouterr().err
