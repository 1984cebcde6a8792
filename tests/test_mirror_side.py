"""training.mirror_side: the pixel student or its mirror image, per episode, by the gap's axis at first sight."""
from pathlib import Path

import numpy as np
import pytest
import torch

from sim_bridge.env import EnvConfig, GapVecEnv
from training.mirror_side import GapAxis, MirrorSideStudent
from training.onnx_import import pixel_student_from_onnx
from training.symmetry import ACTION_SIGN, PROPRIO_SIGN

MODEL = "models/pixel.onnx"  # itself a mirror-side graph since session 31


@pytest.fixture(scope="module")
def student():
    s, _ = pixel_student_from_onnx(MODEL)  # the student inside
    return s


@pytest.fixture(scope="module")
def plain(student, tmp_path_factory):
    """The student inside the shipped file, exported plain (a source for ``mirror-side``)."""
    from training.export import export_pixel_policy

    return str(export_pixel_policy(student, tmp_path_factory.mktemp("plain") / "plain.onnx", {"source": MODEL}))


@pytest.fixture(scope="module")
def frames():
    """First frames of 64 seeded `hard` episodes: (obs, gap roll deg, mirror-symmetric gap)."""
    env = GapVecEnv(64, "hard", config=EnvConfig(informed_reset_prob=0.0), pixels=True, autoreset=False)
    obs, _ = env.reset(seed=3)
    sym = np.array([g.mirror_symmetric for g in env.gapset.gaps])[env.gap_index]
    return obs, np.degrees(env.roll), sym


def _t(x):
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))


def test_the_gap_axis_in_a_first_frame_follows_the_gap_roll(student, frames):
    obs, roll, sym = frames
    angle, n = GapAxis()(_t(obs["image"]))
    angle = np.degrees(angle.numpy())
    assert n.min() >= 8  # every start state shows the gap
    m = sym & (np.abs(roll) > 10) & (np.abs(roll) < 80)
    assert m.sum() >= 20
    np.testing.assert_array_less(np.abs(angle[m] - roll[m]), 5.0)


def test_the_side_is_latched_at_first_sight_and_the_mirror_image_flies_the_reflected_input(student, frames):
    obs, roll, sym = frames
    i_pos, i_neg = np.flatnonzero(sym & (roll > 20) & (roll < 70))[0], np.flatnonzero(sym & (roll < -20) & (roll > -70))[0]
    blind = obs["image"][i_pos].copy()
    blind[1] = 1.0  # all wall: no gap pixel in view
    img = _t(np.stack([obs["image"][i_pos], obs["image"][i_neg], blind]))
    pro = _t(obs["proprio"][[i_pos, i_neg, i_pos]])
    H = student.hidden
    for mirror, flipped in (("positive", [True, False]), ("negative", [False, True])):
        w = MirrorSideStudent(student, mirror).eval()
        with torch.no_grad():
            a, c, h = w(img, pro, torch.zeros(1, 3, H + 2))
            plain = student.step(img, pro, torch.zeros(1, 3, H))
            mir = student.step(img.flip(-1), pro * torch.as_tensor(PROPRIO_SIGN), torch.zeros(1, 3, H))
        for row, f in enumerate(flipped + [False]):  # the blind row flies the student, unlatched
            want_a = mir[0][row] * torch.as_tensor(ACTION_SIGN) if f else plain[0][row]
            want_h = mir[2][0, row] if f else plain[2][0, row]
            torch.testing.assert_close(a[row], want_a, atol=1e-5, rtol=0)
            torch.testing.assert_close(c[row], student.to_command(want_a), atol=1e-5, rtol=0)
            torch.testing.assert_close(h[0, row, :H], want_h, atol=1e-5, rtol=0)
        np.testing.assert_array_equal(h[0, :, H].numpy(), flipped + [False])  # side
        np.testing.assert_array_equal(h[0, :, H + 1].numpy(), [1.0, 1.0, 0.0])  # latched
        # a latched side stays whatever the next frames show; the blind row latches once it sees the gap
        swapped = img[[1, 0, 0]]
        with torch.no_grad():
            _, _, h2 = w(swapped, pro, h)
        np.testing.assert_array_equal(h2[0, :2, H].numpy(), flipped)
        assert h2[0, 2, H].item() == float(flipped[0]) and h2[0, 2, H + 1].item() == 1.0
    with pytest.raises(ValueError, match="mirror must be one of"):
        MirrorSideStudent(student, "left")


def test_the_cli_writes_a_graph_the_runtime_flies_and_a_distillation_can_start_from(student, plain, frames, tmp_path,
                                                                                     capsys):
    from gaprt.policy import OnnxPolicy
    from training.cli import main

    out = tmp_path / "ms.onnx"
    assert main(["mirror-side", plain, "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    pol = OnnxPolicy(str(out))
    assert pol.kind == "pixel" and pol.hidden == student.hidden + 2
    inner, training = pixel_student_from_onnx(out)  # checked against the graph, wrapped
    assert inner.hidden == student.hidden and training["mirror_side"]["mirror"] == "positive"
    w = MirrorSideStudent(inner).eval()
    obs, _, _ = frames
    pol.reset(8)
    h = torch.zeros(1, 8, w.hidden)
    for _ in range(3):  # the rendered frames, fed back with the graph's own state
        a_onnx, _ = pol({"image": obs["image"][:8], "proprio": obs["proprio"][:8]})
        with torch.no_grad():
            a_t, _, h = w(_t(obs["image"][:8]), _t(obs["proprio"][:8]), h)
        np.testing.assert_allclose(a_onnx, a_t.numpy(), atol=1e-4)
    np.testing.assert_allclose(pol._h, h.numpy(), atol=1e-4)
    from training.model_card import write_card

    card = write_card(str(out), {}, []).read_text()
    assert f"| side | {plain}, or its mirror image where the gap's axis at first sight (at least 8 gap pixels) " \
           "is rolled > 0" in card
    assert main(["mirror-side", str(out), "--out", str(tmp_path / "twice.onnx")]) == 2
    assert "already a mirror-side policy" in capsys.readouterr().err
    # --unwrap: the plain student back, the same actions as the source
    back = tmp_path / "back.onnx"
    assert main(["mirror-side", str(out), "--unwrap", "--out", str(back)]) == 0
    b, p = OnnxPolicy(str(back)), OnnxPolicy(plain)
    assert b.hidden == student.hidden and "mirror_side" not in b.meta["training"]
    o = {"image": obs["image"][:8], "proprio": obs["proprio"][:8]}
    np.testing.assert_allclose(b(o)[0], p(o)[0], atol=1e-6)


def test_the_shipped_file_is_its_student_flown_on_the_side_it_was_wrapped_for(student):
    """models/pixel.onnx (session 31) holds the student and the rule: the mirror image where the axis is rolled > 0."""
    from gaprt.policy import OnnxPolicy
    from training.onnx_import import _load_graph

    from training.onnx_import import _check_pixel_against_graph

    meta, _, _ = _load_graph(Path(MODEL), "pixel")
    assert meta["training"]["mirror_side"]["mirror"] == "positive"
    assert OnnxPolicy(MODEL).hidden == student.hidden + 2
    _check_pixel_against_graph(MirrorSideStudent(student, "positive"), Path(MODEL))  # raises where they differ
    with pytest.raises(ValueError, match="differs from the graph"):
        _check_pixel_against_graph(MirrorSideStudent(student, "negative"), Path(MODEL))
