"""The pixel student: ONNX == torch step by step with carried GRU state, the runtime wrapper's
state reset, sequence == single steps, and the chunk loss's episode resets and masks."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")


@pytest.fixture(autouse=True)
def _one_thread(one_torch_thread):
    """Every test here runs with one torch thread (conftest.one_torch_thread)."""


from gaprt.contract import CAMERA, HOVER_ACTION, IMAGE_SHAPE, validate_metadata  # noqa: E402
from gaprt.policy import OnnxPolicy  # noqa: E402
from training.export import export_pixel_policy, torch_pixel_reference  # noqa: E402
from training.student import PixelPolicy, chunk_loss  # noqa: E402

H = 32  # small GRU for fast tests


def _student(seed=0, hidden=H):
    torch.manual_seed(seed)
    s = PixelPolicy(hidden=hidden, channels=(8, 16, 16, 16), feature_dim=32, head=(32,),
                    init_action=torch.tensor(HOVER_ACTION, dtype=torch.float32))
    for p in s.head.parameters():  # leave the near-zero init so outputs vary with the input
        p.data.normal_(0, 0.3)
    rng = np.random.default_rng(seed)
    s.update_norms(torch.from_numpy(rng.normal(0, 2.0, (64, 12)).astype(np.float32)))
    return s.eval()


def _frames(rng, *lead):
    depth = rng.uniform(0.3, CAMERA.max_depth_m, (*lead, 1, *IMAGE_SHAPE[1:]))
    mask = (rng.random((*lead, 1, *IMAGE_SHAPE[1:])) < 0.4).astype(np.float64)
    return np.concatenate([depth, mask], axis=-3).astype(np.float32)


def test_onnx_matches_torch_step_by_step(tmp_path):
    s = _student()
    path = export_pixel_policy(s, tmp_path / "pix.onnx", training={"test": True})
    pol = OnnxPolicy(str(path), threads=1)
    assert pol.kind == "pixel" and pol.recurrent and pol.hidden == H
    assert validate_metadata(pol.meta) == []
    assert pol.meta["training"] == {"test": True}
    assert pol.meta["recurrent_state"]["shape"] == [1, "batch", H]
    assert pol.meta["camera"]["max_depth_m"] == CAMERA.max_depth_m
    rng = np.random.default_rng(1)
    B = 3
    pol.reset(B)
    h = np.zeros((1, B, H), np.float32)
    for _ in range(6):
        img, pro = _frames(rng, B), rng.normal(0, 1.0, (B, 12)).astype(np.float32)
        a_o, c_o = pol({"image": img, "proprio": pro})
        a_t, c_t, h = torch_pixel_reference(s, img, pro, h)
        np.testing.assert_allclose(a_o, a_t, atol=1e-4)
        np.testing.assert_allclose(c_o, c_t, atol=1e-4)
        np.testing.assert_allclose(pol._h, h, atol=1e-4)
    assert np.abs(h).max() > 1e-2  # the state is carried, not trivially zero
    assert np.all(np.abs(a_o) <= 1) and np.ptp(a_o[:, 0]) > 1e-3


def test_runtime_reset_zeroes_only_masked_envs(tmp_path):
    pol = OnnxPolicy(str(export_pixel_policy(_student(), tmp_path / "pix.onnx", training={})), threads=1)
    rng = np.random.default_rng(2)
    pol.reset(3)
    for _ in range(3):
        pol({"image": _frames(rng, 3), "proprio": rng.normal(0, 1, (3, 12)).astype(np.float32)})
    before = pol._h.copy()
    pol.reset(3, np.array([False, True, False]))
    assert np.all(pol._h[:, 1] == 0)
    np.testing.assert_array_equal(pol._h[:, [0, 2]], before[:, [0, 2]])
    assert np.abs(before[:, 1]).max() > 0


def test_gaprt_inspect_accepts_the_export(tmp_path, capsys):
    from gaprt.cli import main

    path = export_pixel_policy(_student(), tmp_path / "pix.onnx", training={"algorithm": "test"})
    assert main(["inspect", str(path)]) == 0
    assert "contract check: ok" in capsys.readouterr().out


def test_sequence_equals_repeated_steps_with_resets():
    s = _student(3)
    rng = np.random.default_rng(3)
    B, T = 3, 7
    img = torch.from_numpy(_frames(rng, B, T))
    pro = torch.from_numpy(rng.normal(0, 1, (B, T, 12)).astype(np.float32))
    h0 = torch.from_numpy(rng.normal(0, 0.5, (1, B, H)).astype(np.float32))
    starts = torch.zeros(B, T, dtype=torch.bool)
    starts[0, 3] = starts[2, 0] = starts[2, 5] = True
    with torch.no_grad():
        pre, hT = s.sequence(img, pro, h0, starts)
        h = h0.clone()
        for t in range(T):
            h = h * (~starts[:, t]).float().view(1, B, 1)
            a, c, h = s.step(img[:, t], pro[:, t], h)
            torch.testing.assert_close(torch.tanh(pre[:, t]), a, atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(s.to_command(torch.tanh(pre[:, t])), c, atol=1e-4, rtol=1e-5)
        torch.testing.assert_close(hT, h, atol=1e-5, rtol=1e-5)
        # without resets, the sequence is one GRU pass: same as stepping without zeroing
        pre2, _ = s.sequence(img, pro, h0)
        h = h0.clone()
        for t in range(T):
            a, _, h = s.step(img[:, t], pro[:, t], h)
        torch.testing.assert_close(torch.tanh(pre2[:, -1]), a, atol=1e-5, rtol=1e-5)


def test_chunk_loss_resets_the_state_at_an_episode_start():
    s = _student(4)
    rng = np.random.default_rng(4)
    T, k = 8, 4  # the second episode starts at step k
    img = torch.from_numpy(_frames(rng, 1, T))
    pro = torch.from_numpy(rng.normal(0, 1, (1, T, 12)).astype(np.float32))
    label = torch.from_numpy(rng.uniform(-1, 1, (1, T, 4)).astype(np.float32))
    h0 = torch.from_numpy(rng.normal(0, 1.0, (1, 1, H)).astype(np.float32))
    valid = torch.ones(1, T, dtype=torch.bool)
    starts = torch.zeros(1, T, dtype=torch.bool)
    starts[0, k] = True
    with torch.no_grad():
        loss = chunk_loss(s, img, pro, label, starts, valid, h0)
        # the same chunk as two pieces: the first from h0, the second from zeros
        no = torch.zeros(1, k, dtype=torch.bool)
        pa, _ = s.sequence(img[:, :k], pro[:, :k], h0, no)
        pb, _ = s.sequence(img[:, k:], pro[:, k:], torch.zeros(1, 1, H), no)
        se = (torch.tanh(torch.cat([pa, pb], 1)) - label).pow(2).mean(-1)
        torch.testing.assert_close(loss, se.mean(), atol=1e-6, rtol=1e-5)
        # and the reset matters: carrying the state over the boundary gives another loss
        carried = chunk_loss(s, img, pro, label, torch.zeros_like(starts), valid, h0)
        assert abs(float(carried - loss)) > 1e-4


def test_chunk_loss_ignores_masked_steps():
    s = _student(5)
    rng = np.random.default_rng(5)
    B, T, k = 2, 6, 4
    img = torch.from_numpy(_frames(rng, B, T))
    pro = torch.from_numpy(rng.normal(0, 1, (B, T, 12)).astype(np.float32))
    label = torch.from_numpy(rng.uniform(-1, 1, (B, T, 4)).astype(np.float32))
    starts = torch.zeros(B, T, dtype=torch.bool)
    valid = torch.ones(B, T, dtype=torch.bool)
    valid[1, k:] = False
    with torch.no_grad():
        loss = chunk_loss(s, img, pro, label, starts, valid)
        label2 = label.clone()
        label2[1, k:] = 5.0  # garbage where masked
        assert float(chunk_loss(s, img, pro, label2, starts, valid)) == pytest.approx(float(loss), abs=1e-7)
        pre, _ = s.sequence(img, pro, None, starts)
        se = (torch.tanh(pre) - label).pow(2).mean(-1)
        want = (se[0].sum() + se[1, :k].sum()) / (T + k)
        torch.testing.assert_close(loss, want, atol=1e-6, rtol=1e-5)
        # per-step weights: a weighted mean over the valid steps
        w = torch.from_numpy(rng.uniform(1, 4, (B, T)).astype(np.float32))
        wv = w * valid
        torch.testing.assert_close(chunk_loss(s, img, pro, label, starts, valid, weight=w), (se * wv).sum() / wv.sum(),
                                   atol=1e-6, rtol=1e-5)


def test_initial_student_hovers():
    s = PixelPolicy(hidden=16, init_action=torch.tensor(HOVER_ACTION, dtype=torch.float32))
    rng = np.random.default_rng(6)
    with torch.no_grad():
        a, c, h = s(torch.from_numpy(_frames(rng, 4)), torch.zeros(4, 12), s.initial_state(4))
    assert h.shape == (1, 4, 16)
    np.testing.assert_allclose(a.numpy(), np.tile(HOVER_ACTION, (4, 1)), atol=0.05)
    assert np.all(np.abs(c[:, 0].numpy() - 1.0) < 0.1)  # thrust-to-weight about 1
