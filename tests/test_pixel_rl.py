"""The pixel-RL baseline: a tiny run trains, resumes, exports a pixel policy that the runtime
loads, and its recurrent update replays the chunks it collected."""
import csv
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from training.cli import main  # noqa: E402


def _run(capsys, *argv):
    rc = main(list(argv))
    return rc, capsys.readouterr().out


def test_pixel_rl_trains_resumes_and_exports(tmp_path, capsys):
    run = tmp_path / "prl"
    base = ["pixel-rl", "--gaps", "hard", "--num-envs", "8", "--num-steps", "4", "--minibatches", "2",
            "--epochs", "1", "--out", str(run), "--checkpoint-every", "1", "--threads", "1", "--json"]
    rc, o = _run(capsys, *base, "--steps", str(8 * 4 * 2))
    assert rc == 0 and json.loads(o)["env_steps"] == 64
    ck0 = torch.load(run / "checkpoint.pt", weights_only=False)
    rc, o = _run(capsys, *base, "--steps", str(8 * 4 * 3))
    assert rc == 0 and json.loads(o)["env_steps"] == 96  # resumed: one more iteration
    rows = list(csv.DictReader(open(run / "progress.csv")))
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3]
    assert all(float(r["frames_per_s"]) > 0 for r in rows)
    ck1 = torch.load(run / "checkpoint.pt", weights_only=False)
    moved = [k for k, v in ck0["pixel_rl"].items() if v.dtype.is_floating_point and not torch.equal(v, ck1["pixel_rl"][k])]
    assert any(k.startswith("policy.gru") for k in moved) and any(k.startswith("policy.encoder") for k in moved)
    rc, _ = _run(capsys, "export", str(run), "--out", str(tmp_path / "prl.onnx"))
    assert rc == 0
    from gaprt.policy import OnnxPolicy

    pol = OnnxPolicy(str(tmp_path / "prl.onnx"))
    assert pol.kind == "pixel" and pol.meta["training"]["algorithm"].startswith("PPO from pixels")
    a, c = pol({"image": np.zeros((1, 2, 128, 128), np.float32), "proprio": np.zeros((1, 12), np.float32)})
    assert a.shape == (1, 4) and np.all(np.isfinite(c))


def test_recurrent_replay_matches_the_rollout():
    """The update's chunk replay (state zeroed at episode starts) gives the rollout's means."""
    from training.pixel_ppo import PixelActor

    torch.manual_seed(0)
    pol = PixelActor(16, -1.6).policy
    B, T = 3, 5
    img, pro = torch.rand(B, T, 2, 128, 128), torch.randn(B, T, 12)
    starts = torch.zeros(B, T, dtype=torch.bool)
    starts[0, 2] = starts[2, 0] = True
    h = torch.randn(1, B, 16)
    h0, step_means = h.clone(), []
    with torch.no_grad():
        for t in range(T):
            h = h * (~starts[:, t]).float().view(1, B, 1)
            m, h = pol.sequence(img[:, t:t + 1], pro[:, t:t + 1], h)
            step_means.append(m[:, 0])
        replay, _ = pol.sequence(img, pro, h0, starts)
    torch.testing.assert_close(replay, torch.stack(step_means, 1), atol=1e-5, rtol=1e-5)
