"""Exported ONNX teacher == torch policy, carries the contract, and runs in the runtime wrapper."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from gaprt.contract import HOVER_ACTION  # noqa: E402
from gaprt.policy import ContractMismatch, OnnxPolicy  # noqa: E402
from training.export import export_point_policy, torch_point_reference  # noqa: E402
from training.networks import PointPolicy  # noqa: E402


def _trained_looking_actor():
    torch.manual_seed(0)
    actor = PointPolicy(init_action=torch.tensor(HOVER_ACTION, dtype=torch.float32))
    for p in actor.head.parameters():  # leave the near-zero init so outputs vary
        p.data.normal_(0, 0.1)
    rng = np.random.default_rng(0)
    actor.update_norms(torch.from_numpy(rng.normal(0, 1.5, (64, 32, 3)).astype(np.float32)),
                       torch.from_numpy(rng.normal(0, 2.0, (64, 12)).astype(np.float32)))
    return actor


def test_onnx_matches_torch(tmp_path):
    actor = _trained_looking_actor()
    path = export_point_policy(actor, tmp_path / "p.onnx", training={"test": True})
    pol = OnnxPolicy(str(path))
    rng = np.random.default_rng(1)
    pts = rng.normal(0, 0.3, (17, 32, 3)).astype(np.float32)  # gap points: tens of cm
    pro = rng.normal(0, 1.0, (17, 12)).astype(np.float32)
    a_onnx, c_onnx = pol({"gap_points": pts, "proprio": pro})
    a_t, c_t = torch_point_reference(actor, pts, pro)
    np.testing.assert_allclose(a_onnx, a_t, atol=1e-5)
    np.testing.assert_allclose(c_onnx, c_t, atol=1e-4)
    assert np.all(np.abs(a_onnx) <= 1) and np.ptp(a_onnx[:, 0]) > 1e-3
    assert pol.meta["training"] == {"test": True}


def test_runtime_refuses_model_without_metadata(tmp_path):
    import onnx

    path = export_point_policy(_trained_looking_actor(), tmp_path / "p.onnx", training={})
    m = onnx.load(str(path))
    del m.metadata_props[:]
    onnx.save(m, str(tmp_path / "bare.onnx"))
    with pytest.raises(ContractMismatch, match="no 'gaprt' metadata"):
        OnnxPolicy(str(tmp_path / "bare.onnx"))


def test_runtime_refuses_mismatched_rate(tmp_path):
    import json

    import onnx

    path = export_point_policy(_trained_looking_actor(), tmp_path / "p.onnx", training={})
    m = onnx.load(str(path))
    meta = json.loads(m.metadata_props[0].value)
    meta["control_rate_hz"] = 25.0
    m.metadata_props[0].value = json.dumps(meta)
    onnx.save(m, str(tmp_path / "bad.onnx"))
    with pytest.raises(ContractMismatch, match="control_rate_hz 25.0 != 50.0"):
        OnnxPolicy(str(tmp_path / "bad.onnx"))


def test_point_summaries_read_the_gap_roll_relative_to_the_body():
    """A 50 x 20 cm rectangle 2 m ahead, rolled by θ about the body x axis: the orientation
    summary is (cos 2θ, sin 2θ) * eccentricity, the mean is the centre, order does not matter."""
    from training.networks import PointEncoder

    u = np.linspace(0, 1, 8, endpoint=False)
    edge = np.concatenate([np.stack([-0.25 + 0.5 * u, np.full(8, 0.1)], 1), np.stack([np.full(8, 0.25), 0.1 - 0.2 * u], 1),
                           np.stack([0.25 - 0.5 * u, np.full(8, -0.1)], 1), np.stack([np.full(8, -0.25), -0.1 + 0.2 * u], 1)])
    for theta in (0.0, 0.4, -0.9, np.pi / 2):
        c, s = np.cos(theta), np.sin(theta)
        yz = edge @ np.array([[c, s], [-s, c]])
        pts = np.concatenate([np.full((32, 1), 2.0), yz + [0.1, -0.05]], axis=1).astype(np.float32)
        f = PointEncoder.summaries(torch.from_numpy(pts)[None])[0].numpy()
        np.testing.assert_allclose(f[:3], [2.0, 0.1, -0.05], atol=1e-5)
        ang = 0.5 * np.arctan2(f[10], f[9])
        assert np.isclose(np.cos(2 * (ang - theta)), 1.0, atol=1e-4)
        assert np.hypot(f[9], f[10]) > 0.5  # elongated: a clear axis
        perm = PointEncoder.summaries(torch.from_numpy(pts[::-1].copy())[None])[0].numpy()
        np.testing.assert_allclose(perm, f, atol=1e-5)
