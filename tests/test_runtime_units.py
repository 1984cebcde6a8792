"""Pure parts of the runtime: the output sanitiser and SET_ATTITUDE_TARGET fields, the
observation builder and frame checks, the MAVLink parser of the vehicle link, model lookup."""
from __future__ import annotations

import time

import numpy as np
import pytest

from gaprt.camera_stream import CameraFrame, FrameError
from gaprt.contract import COMMAND_HIGH, COMMAND_LOW, HOVER_ACTION, PROPRIO_DIM, assemble_proprio
from gaprt.frames import quat_from_euler, quat_to_rotmat
from gaprt.link import mavlink_dialect, open_mavlink
from gaprt.observation import ObservationBuilder, check_frame
from gaprt.setpoint import (
    FLAG_BAD_SHAPE,
    FLAG_CLIPPED,
    FLAG_NONFINITE,
    NEUTRAL_COMMAND,
    attitude_target,
    check_hover_thrust,
    sanitize_command,
)
from gaprt.vehicle_link import PX4_AUTO_LOITER, PX4_OFFBOARD, VehicleLink, mode_name, px4_main_sub

mav = mavlink_dialect()


# --- setpoint ---------------------------------------------------------------------------------------------
def test_sanitize_passes_a_good_command():
    cmd, flags = sanitize_command([1.2, 0.5, -0.5, 0.1])
    np.testing.assert_array_equal(cmd, [1.2, 0.5, -0.5, 0.1])
    assert flags == 0


def test_sanitize_clips_and_flags():
    cmd, flags = sanitize_command([9.0, -7.0, 0.0, 5.5])
    np.testing.assert_array_equal(cmd, [COMMAND_HIGH[0], COMMAND_LOW[1], 0.0, 5.0])
    assert flags == FLAG_CLIPPED


@pytest.mark.parametrize("bad", [[np.nan, 0, 0, 0], [1.0, np.inf, 0, 0], [1.0, 0, -np.inf, 0]])
def test_sanitize_replaces_nonfinite_by_the_fallback(bad):
    cmd, flags = sanitize_command(bad, fallback=[1.1, 0.2, 0.0, 0.0])
    np.testing.assert_array_equal(cmd, [1.1, 0.2, 0.0, 0.0])
    assert flags == FLAG_NONFINITE


def test_sanitize_bad_shape_and_bad_fallback():
    cmd, flags = sanitize_command([1.0, 2.0], fallback=[np.nan] * 4)
    np.testing.assert_array_equal(cmd, NEUTRAL_COMMAND)
    assert flags == FLAG_BAD_SHAPE
    cmd, flags = sanitize_command(None)
    np.testing.assert_array_equal(cmd, NEUTRAL_COMMAND)
    cmd, flags = sanitize_command([np.nan] * 4, fallback=[0.0, 9.0, 0.0, 0.0])  # fallback is clipped too
    np.testing.assert_array_equal(cmd, [COMMAND_LOW[0], 5.0, 0.0, 0.0])
    assert flags == FLAG_NONFINITE | FLAG_CLIPPED


def test_attitude_target_fields():
    mask, q, p, qq, r, thrust = attitude_target(np.array([1.0, 0.1, -0.2, 0.3]), 0.25)
    assert mask == 128 and q == (1.0, 0.0, 0.0, 0.0)
    assert (p, qq, r) == (0.1, -0.2, 0.3) and thrust == pytest.approx(0.25)
    assert attitude_target(np.array([2.8, 0, 0, 0]), 0.5)[5] == 1.0  # clipped to 0..1


@pytest.mark.parametrize("value, message", [
    ("x", "MPC_THR_HOVER 'x' is not a number"),
    (float("nan"), "MPC_THR_HOVER nan is outside 0.05..0.95"),
    (0.0, "MPC_THR_HOVER 0.0 is outside 0.05..0.95"),
    (1.2, "MPC_THR_HOVER 1.2 is outside 0.05..0.95"),
])
def test_hover_thrust_checked(value, message):
    with pytest.raises(ValueError, match="^" + message.replace(".", r"\.")):
        check_hover_thrust(value)
    assert check_hover_thrust(0.2174) == pytest.approx(0.2174)


# --- observation ------------------------------------------------------------------------------------------
def frame(points=True, shape=(128, 128), **kw) -> CameraFrame:
    rng = np.random.default_rng(0)
    pts = rng.normal(0, 1, (32, 3)).astype(np.float32) if points else None
    f = CameraFrame(seq=3, time_usec=100, depth_m=np.full(shape, 5.0, np.float32),
                    mask=np.zeros(shape, np.uint8), gap_points=pts, recv_ns=1)
    for k, v in kw.items():
        setattr(f, k, v)
    return f


def test_builder_uses_the_contract_and_the_frame():
    b = ObservationBuilder("point")
    q = quat_from_euler(0.1, -0.2, 1.0)
    f = frame()
    obs = b.build(q, [1.0, 0.2, -0.1], [0.0, 0.1, -9.7], HOVER_ACTION, f)
    assert set(obs) == {"proprio", "gap_points"} and obs["proprio"].shape == (1, PROPRIO_DIM)
    want = assemble_proprio(q[None], np.array([[1.0, 0.2, -0.1]]), np.array([[0.0, 0.1, -9.7]]), HOVER_ACTION[None])
    np.testing.assert_array_equal(obs["proprio"], want)
    np.testing.assert_array_equal(obs["gap_points"][0], f.gap_points)
    cx, cy, cz, dmin, mfrac = b.summary(f)
    assert (cx, cy, cz) == pytest.approx(tuple(f.gap_points.mean(axis=0))) and dmin == 5.0 and mfrac == 0.0
    pix = ObservationBuilder("pixel")
    f.mask[:10] = 1
    img = pix.build(q, np.zeros(3), np.zeros(3), HOVER_ACTION, f)["image"]
    assert img.shape == (1, 2, 128, 128) and img[0, 0, 0, 0] == 5.0 and img[0, 1].sum() == 10 * 128


def test_frame_checks():
    check_frame(frame(), "point")
    check_frame(frame(points=False), "pixel")
    with pytest.raises(FrameError, match="a point policy needs the frame's gap points"):
        check_frame(frame(points=False), "point")
    with pytest.raises(FrameError, match="frame is 64x128, the camera model is 128x128"):
        check_frame(frame(shape=(128, 64)), "point")
    bad = frame()
    bad.gap_points[3, 1] = np.nan
    with pytest.raises(FrameError, match="are not 32 finite 3-D points"):
        check_frame(bad, "point")
    deep = frame(points=False)
    deep.depth_m[0, 0] = 11.0
    with pytest.raises(FrameError, match=r"depth 5\.000\.\.11\.000 m outside 0\.\.10 m"):
        check_frame(deep, "pixel")
    with pytest.raises(ValueError, match="unknown policy kind"):
        check_frame(frame(), "teacher")


# --- the vehicle link's parser ----------------------------------------------------------------------------
class Sender:
    """Pack messages as some system/component and decode them as the runtime's parser would."""

    def __init__(self, sysid=1, compid=1):
        self.enc = mav.MAVLink(None, sysid, compid)
        self.dec = mav.MAVLink(None, 0, 0)

    def __call__(self, msg):
        return self.dec.decode(bytearray(msg.pack(self.enc)))


def feed(link, *msgs):
    ev = []
    for m in msgs:
        link._handle(m, 123, ev)
    return ev


def test_link_parses_telemetry_and_ignores_other_systems():
    link = VehicleLink(None, target_system=1)
    ap, other, gcs_comp = Sender(1, 1), Sender(2, 1), Sender(1, 191)
    q = quat_from_euler(0.0, 0.0, np.pi / 2)
    ev = feed(link,
              ap(ap.enc.heartbeat_encode(2, 12, 128 | 1, PX4_OFFBOARD[0] << 16, 4, 3)),
              ap(ap.enc.highres_imu_encode(40_000, 0.1, 0.2, -9.8, 0.01, 0.02, 0.03, 0, 0, 0, 0, 0, 0, 0, 0)),
              ap(ap.enc.attitude_quaternion_encode(40, *q, 0.1, 0.2, 0.3, [0, 0, 0, 0])),
              ap(ap.enc.odometry_encode(40_000, 1, 12, 0, 0, 0, list(q), 1.0, 0.0, 0.0, 0, 0, 0,
                                        [float("nan")] * 21, [0.0] + [float("nan")] * 20, 7, 0, 100)),
              ap(ap.enc.local_position_ned_encode(40, 0, 0, 0, 0.5, 0.0, 0.1)),
              other(other.enc.heartbeat_encode(2, 12, 0, 0, 3, 3)),
              other(other.enc.highres_imu_encode(1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)),
              gcs_comp(gcs_comp.enc.highres_imu_encode(1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)),
              ap(ap.enc.statustext_encode(4, b"Episode 3: collision after 42 steps")),
              ap(ap.enc.command_ack_encode(400, 0, 0, 0, 0, 0)),
              ap(ap.enc.param_value_encode(b"MPC_THR_HOVER", 0.25, 9, 2, 0)))
    kinds = [k for k, _ in ev]
    assert kinds == ["heartbeat", "imu", "attitude", "velocity", "velocity", "text", "episode_end", "ack", "param"]
    s = link.state
    assert s.armed and s.mode == PX4_OFFBOARD and link.in_offboard and s.params["MPC_THR_HOVER"] == 0.25
    imu = ev[1][1]
    assert imu.t_us == 40_000 and imu.recv_ns == 123
    np.testing.assert_allclose(imu.accel_body, [0.1, 0.2, -9.8], rtol=1e-6)
    assert ev[2][1].t_us == 40_000
    odo = ev[3][1]  # body-frame velocity rotated to NED with the message's quaternion (facing east)
    np.testing.assert_allclose(odo.v_ned, [0.0, 1.0, 0.0], atol=1e-6)
    assert odo.reset_counter == 7 and odo.source == "ODOMETRY" and odo.std_m_s is None  # NaN covariance
    assert ev[4][1].source == "LOCAL_POSITION_NED" and ev[4][1].t_us == 40_000
    end = ev[6][1]
    assert (end.episode, end.outcome, end.steps) == (3, "collision", 42)
    assert ev[7][1] == (400, 0)
    c = link.counters
    assert c.other_system == 2 and c.other_component == 1 and c.messages == 8


def test_link_drops_bad_values():
    link = VehicleLink(None)
    ap = Sender()
    ev = feed(link, ap(ap.enc.highres_imu_encode(1, float("nan"), 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)),
              ap(ap.enc.attitude_quaternion_encode(1, 0.5, 0, 0, 0, 0, 0, 0, [0, 0, 0, 0])),
              ap(ap.enc.odometry_encode(1, 1, 99, 0, 0, 0, [1, 0, 0, 0], 1.0, 0, 0, 0, 0, 0,
                                        [0.0] * 21, [0.0] * 21, 0, 0, 100)))
    assert ev == [] and link.counters.bad_values == 2 and link.counters.odometry_frame_unknown == 1


def test_px4_modes():
    assert px4_main_sub(PX4_OFFBOARD[0] << 16) == PX4_OFFBOARD
    assert px4_main_sub((4 << 16) | (3 << 24)) == PX4_AUTO_LOITER
    assert mode_name(PX4_AUTO_LOITER) == "AUTO.LOITER" and mode_name(None) == "unknown" and mode_name((9, 0)) == "9/0"


def test_signed_link_refuses_unsigned_messages(tmp_path):
    key = bytes(range(32))
    (tmp_path / "k").write_bytes(key)
    rx = VehicleLink.open("udpin:127.0.0.1:0", signing_key_file=str(tmp_path / "k"))
    unsigned = open_mavlink(f"udpout:127.0.0.1:{rx.local_port}", 1, 1)
    signed = open_mavlink(f"udpout:127.0.0.1:{rx.local_port}", 1, 1, signing_key=key)
    try:
        assert rx.signing
        unsigned.mav.heartbeat_send(2, 12, 0, 0, 3, 3)
        signed.mav.heartbeat_send(2, 12, 128, 0, 3, 3)
        kinds, deadline = [], time.monotonic() + 2.0
        while time.monotonic() < deadline and not kinds:
            kinds = [k for k, _ in rx.poll()]
            time.sleep(0.01)
        assert kinds == ["heartbeat"] and rx.state.armed
        assert rx.counters.unsigned_refused == 1
    finally:
        for c in (unsigned, signed):
            c.close()
        rx.close()


def test_setpoint_on_the_wire():
    """What send_setpoint puts on the wire, decoded by a plain pymavlink peer."""
    peer = open_mavlink("udpin:127.0.0.1:0", 1, 1)
    port = peer.port.getsockname()[1]
    link = VehicleLink.open(f"udpout:127.0.0.1:{port}")
    try:
        t0 = time.monotonic_ns()
        t_sent = link.send_setpoint(np.array([1.5, 0.1, -0.2, 0.3]), 0.2)
        assert t0 <= t_sent <= time.monotonic_ns()
        link.arm(True)
        link.set_mode(PX4_OFFBOARD)
        got = []
        deadline = time.monotonic() + 2.0
        while len(got) < 3 and time.monotonic() < deadline:
            m = peer.recv_match(blocking=True, timeout=0.1)
            if m is not None:
                got.append(m)
        sp, arm, mode = got
        assert sp.get_type() == "SET_ATTITUDE_TARGET" and sp.type_mask == 128 and sp.target_system == 1
        assert sp.thrust == pytest.approx(0.3) and sp.body_roll_rate == pytest.approx(0.1)
        assert sp.body_pitch_rate == pytest.approx(-0.2) and sp.body_yaw_rate == pytest.approx(0.3)
        assert sp.get_srcSystem() == 1 and sp.get_srcComponent() == 191 and sp.get_msgbuf()[0] == 0xFD
        assert arm.command == mav.MAV_CMD_COMPONENT_ARM_DISARM and arm.param1 == 1.0
        assert mode.command == mav.MAV_CMD_DO_SET_MODE and (mode.param1, mode.param2) == (1.0, 6.0)
        assert link.counters.setpoints_sent == 1 and link.counters.commands_sent == 2
    finally:
        link.close()
        peer.close()


# --- model lookup -----------------------------------------------------------------------------------------
def test_default_model_order(tmp_path, monkeypatch):
    from gaprt import models

    monkeypatch.setattr(models, "models_dirs", lambda: [tmp_path / "a", tmp_path / "b"])
    with pytest.raises(FileNotFoundError, match=r"no shipped model \(pixel\.onnx or point_hard\.onnx\) in .*a, .*b; "
                                                r"pass --model"):
        models.default_model()
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    (tmp_path / "a" / "point_hard.onnx").write_bytes(b"x")
    assert models.default_model() == tmp_path / "a" / "point_hard.onnx"
    (tmp_path / "b" / "pixel.onnx").write_bytes(b"x")
    assert models.default_model() == tmp_path / "b" / "pixel.onnx"  # a pixel model anywhere wins


def test_models_dirs_honour_the_environment(tmp_path, monkeypatch):
    from gaprt import models

    monkeypatch.setenv("GAPRT_MODELS_DIR", str(tmp_path))
    dirs = models.models_dirs()
    assert dirs[0] == tmp_path and dirs[1].name == "models" and (dirs[1].parent / "gaprt").is_dir()


def test_rotation_helper_matches_euler():
    R = quat_to_rotmat(quat_from_euler(0.0, 0.0, np.pi / 2))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # body forward = east


def test_frame_trigger_ticks_after_the_frames_imu_sample_or_its_timeout():
    """The frame-triggered tick: at once when the IMU sample of the frame's instant (autopilot
    time) has arrived, before or after the frame, else 2 ms after the frame; never a frame
    twice; never within half a period of the last frame-triggered tick."""
    from types import SimpleNamespace

    from gaprt.runtime import Runtime

    P = 20_000_000
    st = SimpleNamespace(frame=SimpleNamespace(seq=7, recv_ns=100_000_000, time_usec=5_000_000), _last_used_seq=6,
                         _last_frame_tick_ns=85_000_000, period_ns=P, imu=SimpleNamespace(recv_ns=99_000_000, t_us=4_980_000),
                         FRAME_IMU_WAIT_NS=Runtime.FRAME_IMU_WAIT_NS)
    at = Runtime._frame_tick_at
    assert at(st) == 102_000_000  # the newest IMU sample is a period older than the frame: wait, 2 ms at most
    st.imu.t_us = 5_000_000
    assert at(st) == 95_000_000  # the frame's own sample (received before it): tick now
    st.imu.recv_ns = 100_050_000
    assert at(st) == 95_000_000  # ... or after it
    st._last_frame_tick_ns = 99_000_000
    assert at(st) == 109_000_000  # a frame tick 1 ms ago: not before half a period
    st._last_used_seq = 7
    assert at(st) is None  # this frame was used already
    st.frame = None
    assert at(st) is None


def test_realtime_priority_is_entered_and_undone_or_refused_with_a_reason():
    import os
    from types import SimpleNamespace

    from gaprt.runtime import Runtime

    events = []
    st = SimpleNamespace(cfg=SimpleNamespace(rt_priority=1), _event=lambda kind, text: events.append((kind, text)))
    before = os.sched_getscheduler(0)
    restore = Runtime._enter_realtime(st)
    try:
        if restore is None:  # no permission here: the run goes on at normal priority, and says so
            assert events and events[0][0] == "realtime" and "refused" in events[0][1]
            assert os.sched_getscheduler(0) == before
        else:
            assert os.sched_getscheduler(0) == os.SCHED_FIFO and events == [("realtime", "SCHED_FIFO priority 1")]
    finally:
        if restore is not None:
            restore()
    assert os.sched_getscheduler(0) == before
    st.cfg.rt_priority = None
    assert Runtime._enter_realtime(st) is None
