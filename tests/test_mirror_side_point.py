"""training.mirror_side for point policies: the teacher or its mirror image, at each step, by its gap points."""
import json

import numpy as np
import pytest
import torch

from gaprt.policy import OnnxPolicy
from sim_bridge.env import EnvConfig, GapVecEnv
from training.mirror_side import (MIN_ELONGATION, SYMMETRY_TOL, VERTICAL_BAND_DEG, GapPointAxis, MirrorSidePoint,
                                  unwrap_onnx)
from training.networks import DeterministicPointPolicy
from training.onnx_import import point_actor_from_onnx
from training.symmetry import mirror_action, mirror_obs

MODEL = "models/point_hard.onnx"


@pytest.fixture(scope="module")
def plain(plain_teacher):
    return plain_teacher


def _flight(gaps: str, n: int, seed: int, steps: int, policy=None):
    """Observations of ``n`` seeded episodes over ``steps`` steps of ``policy`` (or hover), with the tasks."""
    env = GapVecEnv(n, gaps, config=EnvConfig(informed_reset_prob=0.0), autoreset=False)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        act = policy(obs)[0] if policy else np.tile([0.0, 0.0, 0.3, 0.0], (n, 1)).astype(np.float32)
        obs = env.step(act)[0]
        out.append(obs)
    sym = np.array([g.mirror_symmetric for g in env.gapset.gaps])[env.gap_index]
    return out, env.roll.copy(), sym


def _axis(obs):
    a, s, _ = GapPointAxis()(torch.from_numpy(obs["gap_points"]), torch.from_numpy(obs["proprio"]))
    return a.numpy(), s.numpy()


@pytest.mark.parametrize("gaps", ["hard", "simple"])
def test_the_points_give_the_gap_roll_and_tell_the_parallelogram(gaps):
    (obs,), roll, sym = _flight(gaps, 400, 7, 0)
    angle, skew = _axis(obs)
    err = np.abs(np.angle(np.exp(2j * (angle - roll)))) / 2  # the axis is a line: modulo 180 deg
    assert np.degrees(np.median(err[sym])) < 0.5
    away = sym & (np.abs(np.abs(roll) - np.pi / 2) > np.radians(5)) & (np.abs(roll) > np.radians(2))
    assert np.all(np.sign(angle[away]) == np.sign(roll[away]))
    assert np.all(skew[sym] < SYMMETRY_TOL / 3) and np.all(skew[~sym] > 2 * SYMMETRY_TOL) and (~sym).any()


def test_the_roll_from_the_points_holds_through_a_banked_flight(plain):
    """The side is taken at every step, so it must not change as the body pitches and banks."""
    obs_seq, roll, sym = _flight("hard", 200, 2, 30, OnnxPolicy(plain, threads=1))
    first, _ = _axis(obs_seq[0])
    banked = 0.0
    for obs in obs_seq[1:]:
        angle, _ = _axis(obs)
        d = np.abs(np.angle(np.exp(2j * (angle - first)))) / 2
        assert np.degrees(d.max()) < 0.01
        banked = max(banked, float(np.abs(obs["proprio"][:, 0]).max()))
    assert banked > np.radians(30)  # the flights did bank


def test_the_wrapper_flies_the_mirror_image_on_the_symmetric_gaps_rolled_one_way(plain):
    actor, _ = point_actor_from_onnx(plain)
    inner = DeterministicPointPolicy(actor).eval()
    (obs,), roll, sym = _flight("hard", 300, 4, 0)
    pts, pro = torch.from_numpy(obs["gap_points"]), torch.from_numpy(obs["proprio"])
    for mirror, sign in (("positive", 1.0), ("negative", -1.0)):
        w = MirrorSidePoint(inner, mirror).eval()
        with torch.no_grad():
            flip = w.sides(pts, pro).numpy()
            act, cmd = w(pts, pro)
            own, _ = inner(pts, pro)
            mpts, mpro = mirror_obs(pts, pro)
            mir = mirror_action(inner(mpts, mpro)[0])
        clear = np.abs(np.abs(roll) - np.pi / 2) > np.radians(5)
        np.testing.assert_array_equal(flip[clear], (sym & (sign * roll > 0))[clear])
        assert 0 < flip.sum() < len(flip)
        np.testing.assert_allclose(act[flip], mir[flip], atol=1e-6)
        np.testing.assert_allclose(act[~flip], own[~flip], atol=1e-6)
        np.testing.assert_allclose(cmd, inner.cmd_mid + inner.cmd_half * act, atol=1e-5)
    with pytest.raises(ValueError, match="symmetry_tol"):
        MirrorSidePoint(inner, "positive", 0.0)
    # a band near vertical: the policy itself flies there
    w = MirrorSidePoint(inner, "positive", vertical_band_deg=20.0).eval()
    with torch.no_grad():
        flip = w.sides(pts, pro).numpy()
    off_vertical = np.abs(np.abs(roll) - np.pi / 2)
    near, far = off_vertical < np.radians(19), off_vertical > np.radians(21)
    assert near.any() and not flip[near].any()
    np.testing.assert_array_equal(flip[far], (sym & (roll > 0))[far])


def _shape(yz: np.ndarray, roll: float, n: int = 32) -> torch.Tensor:
    """Edge points [1, n, 3] of the polygon ``yz`` [V, 2] (m) rolled by ``roll`` rad, 2 m ahead of a level body."""
    from sim_bridge.gapset import sample_perimeter

    pts = sample_perimeter(np.asarray(yz, float), n)
    c, s = np.cos(roll), np.sin(roll)
    y, z = pts[:, 0] * c - pts[:, 1] * s, pts[:, 0] * s + pts[:, 1] * c
    return torch.from_numpy(np.stack([np.full(n, 2.0), y, z], -1)[None].astype(np.float32))


def test_the_symmetry_tests_pass_symmetric_shapes_and_refuse_lopsided_and_round_ones():
    level = torch.zeros(1, 12)
    axis = GapPointAxis()
    for yz in ([(-0.4, -0.1), (0.4, -0.1), (0.4, 0.1), (-0.4, 0.1)],      # rectangle
               [(-0.4, 0.15), (0.4, 0.15), (0.0, -0.15)],                 # isosceles triangle
               [(-0.45, 0.0), (0.0, -0.12), (0.45, 0.0), (0.0, 0.12)]):   # rhombus
        for roll in (0.3, -1.0):
            angle, asym, elong = (x.item() for x in axis(_shape(yz, roll), level))
            assert asym < SYMMETRY_TOL / 3 and elong > 0.5 and abs(angle - roll) < np.radians(1.0)
    for yz in ([(-0.4, -0.15), (0.4, -0.15), (-0.4, 0.15)],               # a right triangle
               [(-0.4, -0.1), (0.4, -0.1), (0.2, 0.1), (-0.35, 0.1)],     # a lopsided trapezoid
               [(-0.4, -0.1), (0.3, -0.1), (0.4, 0.1), (-0.3, 0.1)]):     # a parallelogram
        assert axis(_shape(yz, 0.3), level)[1].item() > SYMMETRY_TOL
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    square = np.stack([0.3 * np.cos(ang), 0.3 * np.sin(ang)], 1)  # a regular 12-gon: no long axis
    assert axis(_shape(square, 0.3), level)[2].item() < MIN_ELONGATION


def test_the_cli_defaults_are_the_modules():
    from training.cli import build_parser

    a = build_parser().parse_args(["mirror-side", "x.onnx", "--out", "y.onnx"])
    assert (a.symmetry_tol, a.vertical_band_deg) == (SYMMETRY_TOL, VERTICAL_BAND_DEG)


def test_mirror_options_refuse_a_teacher_that_already_flies_its_mirror_image(tmp_path, capsys):
    """With a mirror-side teacher the mirror image is the teacher itself on the symmetric gaps."""
    from training.distill import DistillArgs, distill

    with pytest.raises(ValueError, match="mirror-side --unwrap"):
        distill(DistillArgs(teacher=MODEL, teacher_cem=8, cem_mirror="stuck", out=str(tmp_path / "d")),
                log=lambda m: None)
    assert not (tmp_path / "d").exists()
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("sequence_cem_script",
                                                  Path(__file__).resolve().parents[1] / "scripts" / "sequence_cem.py")
    m = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m)
    with pytest.raises(SystemExit):
        m.main(["--model", MODEL, "--mirror", "stuck", "--episodes", "1"])
    assert "mirror-side --unwrap" in capsys.readouterr().err


def test_the_cli_writes_a_point_graph_the_runtime_flies(plain, tmp_path, capsys):
    from training.cli import main
    from training.ppo import load_point_actor

    out = tmp_path / "ms.onnx"
    assert main(["mirror-side", plain, "--out", str(out)]) == 0
    assert "pass the symmetry tests and are rolled > 0" in capsys.readouterr().out
    pol = OnnxPolicy(str(out), threads=1)  # the runtime's contract check
    assert pol.kind == "point" and not pol.recurrent
    assert pol.meta["training"]["mirror_side"] == {"mirror": "positive", "symmetry_tol": SYMMETRY_TOL, "source": plain,
                                                   "vertical_band_deg": VERTICAL_BAND_DEG,
                                                   "min_elongation": MIN_ELONGATION}
    # the graph against the torch wrapper on a flight's observations, mirrored rows among them
    actor, training = point_actor_from_onnx(str(out))  # the actor inside, checked against the wrapper
    w = MirrorSidePoint(DeterministicPointPolicy(actor), "positive").eval()
    obs_seq, _, _ = _flight("hard", 64, 5, 10, pol)
    for obs in obs_seq[::5]:
        with torch.no_grad():
            want = w(torch.from_numpy(obs["gap_points"]), torch.from_numpy(obs["proprio"]))
            flip = w.sides(torch.from_numpy(obs["gap_points"]), torch.from_numpy(obs["proprio"])).numpy()
        got = pol(obs)
        assert flip.any()
        np.testing.assert_allclose(got[0], want[0].numpy(), atol=1e-5)
        np.testing.assert_allclose(got[1], want[1].numpy(), atol=1e-5)
    # training from it gets the plain actor, without the wrapper's record
    inside = load_point_actor(str(out))[1]
    assert "mirror_side" not in inside and inside["unwrapped_from"] == str(out) and "mirror_side" in training
    capsys.readouterr()
    assert main(["mirror-side", str(out), "--out", str(tmp_path / "twice.onnx")]) != 0
    assert "already a mirror-side policy" in capsys.readouterr().err and not (tmp_path / "twice.onnx").exists()
    # --unwrap gives the plain policy back, the same actions
    back = tmp_path / "back.onnx"
    assert main(["mirror-side", str(out), "--unwrap", "--out", str(back)]) == 0
    b, p = OnnxPolicy(str(back), threads=1), OnnxPolicy(plain, threads=1)
    np.testing.assert_array_equal(b(obs_seq[0])[0], p(obs_seq[0])[0])
    assert "mirror_side" not in b.meta["training"]
    with pytest.raises(ValueError, match="nothing to unwrap"):
        unwrap_onnx(str(back), str(tmp_path / "x.onnx"))


def test_the_card_names_the_point_rule(plain, tmp_path):
    from training.cli import main

    out = tmp_path / "ms.onnx"
    assert main(["mirror-side", plain, "--out", str(out)]) == 0
    assert main(["card", str(out)]) == 0
    text = (tmp_path / "ms.md").read_text()
    assert "pass the symmetry tests (asymmetry < 0.02) and are rolled > 0, at each step" in text
    assert main(["mirror-side", plain, "--out", str(out), "--vertical-band-deg", "12"]) == 0
    assert main(["card", str(out)]) == 0
    assert "rolled > 0, not within 12 deg of vertical, at each step" in (tmp_path / "ms.md").read_text()


def test_the_shipped_teacher_is_the_plain_one_wrapped(plain):
    meta = json.loads(OnnxPolicy(MODEL, threads=1).session.get_modelmeta().custom_metadata_map["gaprt"])
    ms = meta["training"].get("mirror_side")
    if ms is None:
        pytest.skip("the shipped teacher is not wrapped")
    assert (ms["mirror"], ms["symmetry_tol"]) == ("positive", SYMMETRY_TOL)
    (obs,), roll, sym = _flight("hard", 200, 9, 0)
    shipped, own = OnnxPolicy(MODEL, threads=1)(obs)[0], OnnxPolicy(plain, threads=1)(obs)[0]
    flip = sym & (roll > 0) & (np.abs(np.abs(roll) - np.pi / 2) > np.radians(5))
    np.testing.assert_allclose(shipped[~(sym & (roll > 0))], own[~(sym & (roll > 0))], atol=1e-6)
    assert np.abs(shipped[flip] - own[flip]).max() > 1e-3
