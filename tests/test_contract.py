import json

import numpy as np
import pytest

from gaprt import contract as C


def test_action_mapping_endpoints_and_inverse():
    cmd = C.action_to_command(np.array([[-1, -1, -1, -1], [1, 1, 1, 1], [0, 0, 0, 0]]))
    np.testing.assert_allclose(cmd[0], [0.56, -5, -5, -5])
    np.testing.assert_allclose(cmd[1], [2.8, 5, 5, 5])
    np.testing.assert_allclose(cmd[2], [(0.56 + 2.8) / 2, 0, 0, 0])
    a = np.random.default_rng(0).uniform(-1, 1, (100, 4))
    np.testing.assert_allclose(C.command_to_action(C.action_to_command(a)), a, atol=1e-12)


def test_action_mapping_clips_out_of_range():
    cmd = C.action_to_command(np.array([5.0, -7.0, 0.0, 2.0]))
    np.testing.assert_allclose(cmd, [2.8, -5.0, 0.0, 5.0])


def test_hover_action_maps_to_twr_one():
    np.testing.assert_allclose(C.action_to_command(C.HOVER_ACTION), [1, 0, 0, 0], atol=1e-12)


def test_mavlink_thrust_conversion():
    h = 0.25
    assert C.twr_to_mavlink_thrust(1.0, h) == pytest.approx(0.25)
    assert C.twr_to_mavlink_thrust(10.0, h) == 1.0  # clipped
    assert C.mavlink_thrust_to_twr(0.5, h) == pytest.approx(2.0)
    assert C.mavlink_thrust_to_twr(-1.0, h) == 0.0


def test_proprio_layout_and_assembly():
    assert C.PROPRIO_DIM == 12
    q = np.array([[1.0, 0, 0, 0]])
    out = C.assemble_proprio(q, np.array([[1.0, 2, 3]]), np.array([[0, 0, -9.81]]), np.array([[0.1, 0.2, 0.3, 0.4]]))
    assert out.dtype == np.float32 and out.shape == (1, 12)
    np.testing.assert_allclose(out[0, C.PROPRIO_SLICES["velocity_body"]], [1, 2, 3])
    np.testing.assert_allclose(out[0, C.PROPRIO_SLICES["last_action"]], [0.1, 0.2, 0.3, 0.4], rtol=1e-6)
    np.testing.assert_allclose(out[0, :2], [0, 0])


def test_roll_pitch_from_quaternion():
    from sim_bridge.rotations import quat_from_euler

    q = quat_from_euler(np.array([0.3]), np.array([-0.2]), np.array([1.0]))
    r, p = C.quat_to_roll_pitch(q)
    assert r[0] == pytest.approx(0.3) and p[0] == pytest.approx(-0.2)


def test_camera_projection_axes():
    cam = C.CAMERA
    u, v, ok = cam.project(np.array([[1.0, 0.0, 0.0], [1.0, 0.5, 0.0], [1.0, 0.0, 0.5], [-1.0, 0, 0]]))
    cu, cv = cam.principal_px
    assert u[0] == pytest.approx(cu) and v[0] == pytest.approx(cv)
    assert u[1] > cu and v[1] == pytest.approx(cv)  # body +y -> right
    assert v[2] > cv and u[2] == pytest.approx(cu)  # body +z -> down
    assert list(ok) == [True, True, True, False]
    # the rays of the pixel grid project back onto their pixels
    rays, valid = cam.pixel_rays()
    uu, vv, _ = cam.project(rays[valid])
    gu, gv = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    np.testing.assert_allclose(uu, gu[valid], atol=1e-9)
    np.testing.assert_allclose(vv, gv[valid], atol=1e-9)


def test_metadata_roundtrip_and_mismatch_messages():
    meta = json.loads(C.ModelMetadata.for_kind("pixel", hidden=64).to_json())
    assert C.validate_metadata(meta) == []
    bad = json.loads(json.dumps(meta))
    bad["control_rate_hz"] = 100.0
    bad["camera"]["fov_deg"] = 90.0
    bad["action_high"][0] = 3.0
    problems = C.validate_metadata(bad)
    assert any("control_rate_hz 100.0 != 50.0" in p for p in problems)
    assert any(p.startswith("camera.fov_deg 90.0") for p in problems)
    assert any(p.startswith("action_high") for p in problems)
    bad2 = json.loads(C.ModelMetadata.for_kind("point").to_json())
    bad2["contract_version"] = "2.0"
    del bad2["inputs"]["proprio"]
    problems = C.validate_metadata(bad2)
    assert any("contract_version" in p for p in problems)
    assert "input 'proprio' missing" in problems
    with pytest.raises(ValueError, match="GRU hidden size"):
        C.ModelMetadata.for_kind("pixel")
