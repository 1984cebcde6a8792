"""The simulated PX4-style autopilot: state machine unit tests, then pymavlink end to end
(server in a thread or the CLI in a subprocess), fault injection, signing and the camera
stream. Everything on 127.0.0.1 with ephemeral ports and bounded waits."""
from __future__ import annotations

import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from gaprt.contract import CONTROL_DT_S, HOVER_ACTION, command_to_action
from gaprt.link import local_port, mavlink_dialect, open_mavlink
from sim_bridge.autopilot import (
    ABORTED,
    PARAM_RANGES,
    Autopilot,
    AutopilotConfig,
    AutopilotServer,
    Px4Mode,
    episode_seed,
    level_hold_command,
)
from sim_bridge.env import OUTCOMES
from sim_bridge.rotations import quat_to_rotmat
from sim_bridge.vehicle import DEFAULT_PARAMS

mavlink = mavlink_dialect()
ROOT = Path(__file__).resolve().parents[1]
HOVER = DEFAULT_PARAMS.hover_thrust
KEY = bytes(range(100, 132))
ACK = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED


# --- message factory: what a client (system 255, component 190) puts on the wire -------------------
class Gcs:
    def __init__(self, sysid: int = 255, compid: int = 190):
        self.enc = mavlink.MAVLink(None, sysid, compid)
        self.dec = mavlink.MAVLink(None, 0, 0)

    def rt(self, msg):
        """Pack and decode (so headers carry the source ids, as received)."""
        return self.dec.decode(bytearray(msg.pack(self.enc)))

    def setpoint(self, thrust=HOVER, p=0.0, q=0.0, r=0.0, mask=128, target=1, comp=1, att=(1.0, 0, 0, 0)):
        return self.rt(self.enc.set_attitude_target_encode(0, target, comp, mask, list(att), p, q, r, thrust))

    def command(self, cmd, *params, target=1, comp=1, as_int=False):
        ps = list(params) + [float("nan")] * (7 - len(params))
        if as_int:
            return self.rt(self.enc.command_int_encode(target, comp, 0, cmd, 0, 0, *ps[:4], 0, 0, 0.0))
        return self.rt(self.enc.command_long_encode(target, comp, cmd, 0, *ps))

    def set_offboard(self, base=mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, **kw):
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, base, 6, 0, **kw)

    def arm(self, on=True, **kw):
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if on else 0.0, 0.0, **kw)


def acks(ap: Autopilot) -> list:
    return [m for m in ap.take_outbox() if m.get_type() == "COMMAND_ACK"]


def texts(msgs) -> list[str]:
    return [m.text for m in msgs if m.get_type() == "STATUSTEXT"]


def stream_setpoints(ap: Autopilot, gcs: Gcs, n: int, periods_between: int = 1, **kw) -> None:
    for _ in range(n):
        assert ap.handle(gcs.setpoint(**kw)) is True
        for _ in range(periods_between):
            ap.advance()


def fly(ap: Autopilot, gcs: Gcs) -> None:
    """Stream, arm, offboard, first period: the episode is running."""
    stream_setpoints(ap, gcs, 3)
    ap.handle(gcs.arm())
    ap.handle(gcs.set_offboard())
    assert [a.result for a in acks(ap)] == [ACK, ACK]
    ap.handle(gcs.setpoint())
    ap.advance()
    assert ap.flying and ap.mode is Px4Mode.OFFBOARD


@pytest.fixture
def ap():
    a = Autopilot(AutopilotConfig(gaps="hard", seed=0))
    assert texts(a.take_outbox()) == [f"Episode 0 ready: {a.gap_name}, roll {a.roll_deg:.1f} deg"]
    return a


@pytest.fixture
def gcs():
    return Gcs()


# --- state machine ----------------------------------------------------------------------------------
def test_heartbeat_standby(ap):
    hb = ap.heartbeat()
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == 3 << 16  # POSCTL
    assert hb.system_status == mavlink.MAV_STATE_STANDBY


def test_px4_custom_modes():
    assert Px4Mode.OFFBOARD.custom_mode == 6 << 16
    assert Px4Mode.AUTO_LOITER.custom_mode == (4 << 16) | (3 << 24)
    assert Px4Mode.AUTO_LAND.custom_mode == (4 << 16) | (6 << 24)
    assert Px4Mode.from_custom_mode((4 << 16) | (3 << 24)) is Px4Mode.AUTO_LOITER
    assert Px4Mode.from_main_sub(4, 4) is None  # AUTO.MISSION is not simulated


def test_offboard_denied_without_setpoint_stream(ap, gcs):
    ap.handle(gcs.set_offboard())
    out = ap.take_outbox()
    assert [m.result for m in out if m.get_type() == "COMMAND_ACK"] == [DENIED]
    assert any("Offboard denied" in t for t in texts(out))
    assert ap.mode is Px4Mode.POSCTL


def test_offboard_denied_with_slow_stream(ap, gcs):
    stream_setpoints(ap, gcs, 4, periods_between=int(0.7 / CONTROL_DT_S))  # ~1.4 Hz
    ap.handle(gcs.set_offboard())
    assert [a.result for a in acks(ap)] == [DENIED]


def test_offboard_denied_with_two_setpoints_allowed_with_three(ap, gcs):
    stream_setpoints(ap, gcs, 2)
    ap.handle(gcs.set_offboard())
    assert [a.result for a in acks(ap)] == [DENIED]
    stream_setpoints(ap, gcs, 1)
    ap.handle(gcs.set_offboard())
    out = ap.take_outbox()
    assert [m.result for m in out if m.get_type() == "COMMAND_ACK"] == [ACK]
    assert ap.mode is Px4Mode.OFFBOARD
    hbs = [m for m in out if m.get_type() == "HEARTBEAT"]
    assert hbs and hbs[-1].custom_mode == 6 << 16  # heartbeat at once on the mode change


def test_offboard_stream_gate_expires(ap, gcs):
    stream_setpoints(ap, gcs, 5)
    for _ in range(int(1.2 / CONTROL_DT_S)):
        ap.advance()
    ap.handle(gcs.set_offboard())
    assert [a.result for a in acks(ap)] == [DENIED]


def test_arming_bits_in_base_mode_are_ignored(ap, gcs):
    stream_setpoints(ap, gcs, 3)
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    ap.handle(gcs.set_offboard(base=base))
    assert [a.result for a in acks(ap)] == [ACK]
    assert ap.mode is Px4Mode.OFFBOARD and not ap.armed


def test_set_mode_without_custom_flag_denied(ap, gcs):
    stream_setpoints(ap, gcs, 3)
    ap.handle(gcs.set_offboard(base=0))
    assert [a.result for a in acks(ap)] == [DENIED]


def test_set_mode_message(ap, gcs):
    stream_setpoints(ap, gcs, 3)
    ap.handle(gcs.rt(gcs.enc.set_mode_encode(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6 << 16)))
    a = acks(ap)
    assert [(x.command, x.result) for x in a] == [(mavlink.MAV_CMD_DO_SET_MODE, ACK)]
    assert ap.mode is Px4Mode.OFFBOARD


def test_arm_disarm(ap, gcs):
    ap.handle(gcs.arm())
    out = ap.take_outbox()
    ack = [m for m in out if m.get_type() == "COMMAND_ACK"]
    assert [(a.command, a.result, a.target_system, a.target_component) for a in ack] == \
        [(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, ACK, 255, 190)]
    assert ap.armed
    hb = ap.heartbeat()
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == mavlink.MAV_STATE_ACTIVE
    ap.handle(gcs.arm(False, as_int=True))  # COMMAND_INT works the same
    assert [a.result for a in acks(ap)] == [ACK]
    assert not ap.armed
    ap.handle(gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM))  # param1 NaN
    assert [a.result for a in acks(ap)] == [DENIED]


def test_arming_in_offboard_needs_a_stream(ap, gcs):
    stream_setpoints(ap, gcs, 3)
    ap.handle(gcs.set_offboard())
    for _ in range(60):  # the stream stops: offboard falls back to POSCTL while disarmed
        ap.advance()
    assert ap.mode is Px4Mode.POSCTL
    ap.take_outbox()


def test_vehicle_held_while_disarmed(ap, gcs):
    p0, q0, steps0 = ap.env.p.copy(), ap.env.q.copy(), int(ap.env.steps[0])
    stream_setpoints(ap, gcs, 20)
    np.testing.assert_array_equal(ap.env.p, p0)
    np.testing.assert_array_equal(ap.env.q, q0)
    assert int(ap.env.steps[0]) == steps0 and ap.sim_us == 20 * 20_000


def test_armed_but_not_offboard_is_held(ap, gcs):
    ap.handle(gcs.arm())
    p0 = ap.env.p.copy()
    stream_setpoints(ap, gcs, 10)
    np.testing.assert_array_equal(ap.env.p, p0)
    assert not ap.flying


def test_flying_steps_the_world(ap, gcs):
    fly(ap, gcs)
    p0 = ap.env.p.copy()
    stream_setpoints(ap, gcs, 10)
    assert ap.ep_steps == 11 and not np.allclose(ap.env.p, p0)


def test_thrust_and_rates_map_to_the_contract(ap, gcs):
    assert ap.handle(gcs.setpoint(thrust=1.5 * HOVER, p=0.5, q=-1.0, r=2.0))
    np.testing.assert_allclose(ap.setpoint_action, command_to_action(np.array([1.5, 0.5, -1.0, 2.0])), atol=1e-6)
    assert ap.counters.setpoints_clipped == 0
    assert ap.handle(gcs.setpoint(thrust=0.0, p=9.0))  # below TWR_MIN and above the rate limit: clipped
    np.testing.assert_allclose(ap.setpoint_action[:2], [-1.0, 1.0])
    assert ap.counters.setpoints_clipped == 1
    assert ap.handle(gcs.setpoint(att=(float("nan"),) * 4))  # the ignored attitude may be NaN
    assert ap.counters.setpoints_valid == 3


def test_bad_type_mask_refused_with_rate_limited_statustext(ap, gcs):
    before = ap.setpoint_action.copy()
    for mask in (0, 128 | 1, 128 | 64, 128 | 32, 7):
        assert ap.handle(gcs.setpoint(mask=mask, thrust=0.5)) is False
    out = texts(ap.take_outbox())
    assert out == ["SET_ATTITUDE_TARGET mask 0x00: need 0x80"]  # one, then suppressed
    assert ap.counters.setpoints_bad_mask == 5 and ap.counters.statustext_suppressed == 4
    np.testing.assert_array_equal(ap.setpoint_action, before)
    for _ in range(60):
        ap.advance()
    ap.handle(gcs.setpoint(mask=0))
    assert texts(ap.take_outbox()) == ["SET_ATTITUDE_TARGET mask 0x00: need 0x80 (+4 more)"]
    assert ap.handle(gcs.setpoint(mask=128 | 8 | 16))  # bits 3 and 4 are unused by MAVLink


def test_nan_setpoint_dropped_and_counted(ap, gcs):
    fly(ap, gcs)
    held = ap.setpoint_action.copy()
    assert ap.handle(gcs.setpoint(thrust=float("nan"))) is False
    assert ap.handle(gcs.setpoint(p=float("inf"))) is False
    assert ap.counters.setpoints_nonfinite == 2
    np.testing.assert_array_equal(ap.setpoint_action, held)
    ap.advance()
    assert np.all(np.isfinite(ap.env.p))


def test_foreign_target_system_ignored(ap, gcs):
    assert ap.handle(gcs.setpoint(target=2)) is False
    assert ap.handle(gcs.setpoint(target=0)) is False  # setpoints must name the vehicle
    assert ap.handle(gcs.setpoint(comp=50)) is False
    ap.handle(gcs.arm(target=42))
    assert ap.take_outbox() == [] and not ap.armed
    assert ap.counters.foreign_target == 4 and ap.counters.setpoints_valid == 0
    ap.handle(gcs.arm(target=0))  # broadcast commands are accepted
    assert [a.result for a in acks(ap)] == [ACK] and ap.armed


def test_offboard_loss_enters_failsafe_then_lands(ap, gcs):
    ap.env.v[:] = 0.0  # start at rest so the hold keeps away from the wall
    fly(ap, gcs)
    ap.take_outbox()
    n_loss = int(round(1.0 / CONTROL_DT_S))
    for _ in range(n_loss + 1):
        ap.advance()
    out = ap.take_outbox()
    assert ap.mode is Px4Mode.AUTO_LOITER and ap.failsafe
    assert any(t.startswith("Failsafe: offboard setpoints lost") for t in texts(out))
    hb = ap.heartbeat()
    assert hb.system_status == mavlink.MAV_STATE_CRITICAL and hb.custom_mode == Px4Mode.AUTO_LOITER.custom_mode
    for _ in range(int(round(1.0 / CONTROL_DT_S)) + 1):
        ap.advance()
    assert ap.mode is Px4Mode.AUTO_LAND
    assert "Failsafe: landing" in texts(ap.take_outbox())
    for _ in range(40):
        ap.advance()
    if not ap.results:  # still flying: level and descending at the land speed
        R = ap.env.R_wb[0]
        assert R[2, 2] > math.cos(math.radians(3.0))
        assert ap.env.v[0, 2] == pytest.approx(ap.cfg.land_speed_m_s, abs=0.15)
        assert ap._msg_extended_sys_state().landed_state == mavlink.MAV_LANDED_STATE_LANDING


def test_failsafe_episode_is_reported(ap, gcs):
    ap.env.v[:] = 0.0
    fly(ap, gcs)
    for _ in range(300):
        ap.advance()
        if ap.results:
            break
    r = ap.results[0]
    assert r["failsafe"] is True and r["outcome"] in OUTCOMES[1:]


def test_level_hold_command_zero_case_and_signs():
    np.testing.assert_allclose(level_hold_command(np.eye(3), np.zeros(3)), [1.0, 0.0, 0.0, 0.0])
    roll = 0.3
    R = quat_to_rotmat(np.array([math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0]))
    cmd = level_hold_command(R, np.zeros(3))
    assert cmd[1] < 0 and cmd[2] == pytest.approx(0.0, abs=1e-12) and cmd[3] == 0.0
    assert cmd[0] == pytest.approx(1.0 / math.cos(roll), rel=1e-6)  # hover thrust through the tilt
    pitch = -0.2
    R = quat_to_rotmat(np.array([math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0]))
    assert level_hold_command(R, np.zeros(3))[2] > 0
    assert level_hold_command(np.eye(3), np.array([0, 0, 1.0]))[0] > 1.0  # sinking: more thrust
    big = level_hold_command(R, np.array([0, 0, -100.0]), rate_max_rad_s=0.1)
    assert big[0] >= 0.56 and abs(big[2]) <= 0.1


def test_collision_ends_episode_disarms_and_places_next(ap, gcs):
    seed0 = ap.ep_seed
    fly(ap, gcs)
    e = ap.env
    e.p[0] = e.center[0] + e.R_wg[0][:, 1] * 1.5  # inside the wall, far from the gap
    ap.handle(gcs.setpoint())
    ap.advance()
    assert len(ap.results) == 1
    r = ap.results[0]
    assert r["outcome"] == "collision" and r["episode"] == 0 and r["seed"] == seed0 == episode_seed(0, 0)
    assert set(r) >= {"episode", "seed", "gap", "roll_deg", "outcome", "steps", "time_s", "normalized_return"}
    assert r["gap"] in ap.env.gapset.names and r["steps"] == ap.results[0]["steps"]
    assert not ap.armed and not ap.flying and ap.mode is Px4Mode.POSCTL
    assert ap.episode == 1 and ap.ep_seed == episode_seed(0, 1) != seed0
    out = texts(ap.take_outbox())
    assert any(t.startswith("Episode 0: collision") for t in out) and any("Episode 1 ready" in t for t in out)
    assert ap.take_results() == [r] and ap.take_results() == []


def test_disarm_in_flight_aborts(ap, gcs):
    fly(ap, gcs)
    ap.handle(gcs.arm(False))
    assert ap.results[0]["outcome"] == ABORTED and not ap.armed and ap.episode == 1


def test_episode_limit_sets_done():
    ap = Autopilot(AutopilotConfig(episodes=1))
    gcs = Gcs()
    fly(ap, gcs)
    ap.handle(gcs.arm(False))
    assert ap.done and [a.result for a in acks(ap)] == [ACK]
    ap.handle(gcs.arm())
    assert [a.result for a in acks(ap)] == [DENIED]


def test_episode_seed_is_deterministic_and_distinct():
    assert episode_seed(3, 5) == episode_seed(3, 5)
    assert len({episode_seed(s, k) for s in range(3) for k in range(10)}) == 30


def test_params(ap, gcs):
    ap.handle(gcs.rt(gcs.enc.param_request_list_encode(1, 1)))
    vals = {m.param_id: m for m in ap.take_outbox()}
    assert set(vals) == {"MPC_THR_HOVER", "COM_OF_LOSS_T"}
    assert all(m.param_type == mavlink.MAV_PARAM_TYPE_REAL32 and m.param_count == 2 for m in vals.values())
    assert vals["MPC_THR_HOVER"].param_value == pytest.approx(HOVER, rel=1e-6)
    assert vals["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
    ap.handle(gcs.rt(gcs.enc.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1)))
    ap.handle(gcs.rt(gcs.enc.param_request_read_encode(1, 1, b"", 0)))
    assert [m.param_id for m in ap.take_outbox()] == ["COM_OF_LOSS_T", "MPC_THR_HOVER"]
    ap.handle(gcs.rt(gcs.enc.param_set_encode(1, 1, b"MPC_THR_HOVER", 0.4, mavlink.MAV_PARAM_TYPE_REAL32)))
    out = ap.take_outbox()
    assert [(m.param_id, round(m.param_value, 6)) for m in out] == [("MPC_THR_HOVER", 0.4)]
    ap.handle(gcs.setpoint(thrust=0.4))
    np.testing.assert_allclose(ap.setpoint_action, HOVER_ACTION, atol=1e-6)  # hover at the new MPC_THR_HOVER
    ap.handle(gcs.rt(gcs.enc.param_set_encode(1, 1, b"MPC_THR_HOVER", 5.0, mavlink.MAV_PARAM_TYPE_REAL32)))
    out = ap.take_outbox()
    assert [round(m.param_value, 6) for m in out if m.get_type() == "PARAM_VALUE"] == [0.4]
    lo, hi = PARAM_RANGES["MPC_THR_HOVER"]
    assert f"PARAM_SET MPC_THR_HOVER=5 refused ({lo:g}..{hi:g})" in texts(out)
    ap.handle(gcs.rt(gcs.enc.param_set_encode(1, 1, b"COM_OF_LOSS_T", 0.5, mavlink.MAV_PARAM_TYPE_REAL32)))
    assert ap.offboard_loss_timeout_us == 500_000
    ap.take_outbox()
    ap.handle(gcs.rt(gcs.enc.param_request_read_encode(1, 1, b"NOPE", -1)))
    ap.handle(gcs.rt(gcs.enc.param_request_read_encode(1, 1, b"", 7)))
    assert ap.take_outbox() == [] and ap.counters.param_unknown == 2 and ap.counters.param_rejected == 1


def test_commands_unsupported_and_intervals(ap, gcs):
    ap.handle(gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF))
    ap.handle(gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 200_000))
    ap.handle(gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ODOMETRY, -1))
    ap.handle(gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 24, 100_000))  # GPS_RAW_INT: not streamed
    assert [a.result for a in acks(ap)] == [UNSUPPORTED, ACK, ACK, DENIED]
    counts = {}
    for _ in range(50):
        ap.advance()
        for m in ap.collect_streams():
            counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    assert counts["ATTITUDE"] == 6 and "ODOMETRY" not in counts  # at 0.02, 0.2, 0.4, ..., 1.0 s
    ap.handle(gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 0))
    ap.handle(gcs.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_HIGHRES_IMU))
    ap.handle(gcs.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE))
    out = ap.take_outbox()
    assert [(m.message_id, m.interval_us) for m in out if m.get_type() == "MESSAGE_INTERVAL"] == \
        [(mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 20_000), (mavlink.MAVLINK_MSG_ID_ATTITUDE, 10_000)]


def test_request_message(ap, gcs):
    ap.handle(gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
    ap.handle(gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION))
    ap.handle(gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 397))  # COMPONENT_METADATA
    ap.handle(gcs.command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1))
    out = ap.take_outbox()
    kinds = [m.get_type() for m in out]
    assert kinds == ["AUTOPILOT_VERSION", "COMMAND_ACK", "HOME_POSITION", "COMMAND_ACK", "COMMAND_ACK",
                     "AUTOPILOT_VERSION", "COMMAND_ACK"]
    assert [m.result for m in out if m.get_type() == "COMMAND_ACK"] == [ACK, ACK, UNSUPPORTED, ACK]
    caps = out[0].capabilities
    for bit in (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2, mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET,
                mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT):
        assert caps & bit
    home = out[2]
    assert (home.x, home.y, home.z) == pytest.approx(tuple(ap.env.p[0]), abs=1e-5)


def test_timesync_answered(ap, gcs):
    for _ in range(3):
        ap.advance()
    ap.handle(gcs.rt(gcs.enc.timesync_encode(0, 123456789)))
    ap.handle(gcs.rt(gcs.enc.timesync_encode(5, 6)))  # a reply to our request: not answered
    out = ap.take_outbox()
    assert [(m.tc1, m.ts1) for m in out] == [(60_000_000, 123456789)]


def test_stream_rates_and_order(ap):
    counts, last = {}, []
    for _ in range(500):  # ten seconds of simulation time
        ap.advance()
        msgs = ap.collect_streams()
        last.append(msgs[-1].get_type())
        for m in msgs:
            counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    expected_hz = {"HIGHRES_IMU": 50, "ATTITUDE": 50, "ATTITUDE_QUATERNION": 50, "GLOBAL_POSITION_INT": 50,
                   "LOCAL_POSITION_NED": 30, "ODOMETRY": 30, "ATTITUDE_TARGET": 10, "TIMESYNC": 10,
                   "SYS_STATUS": 5, "EXTENDED_SYS_STATE": 5, "HOME_POSITION": 0.5}  # ATTITUDE's 100 Hz: 1/period
    assert set(counts) == set(expected_hz)
    for kind, hz in expected_hz.items():
        assert abs(counts[kind] - 10 * hz) <= 1, (kind, counts[kind])
    assert set(last) == {"HIGHRES_IMU"}  # the end-of-period marker


def test_telemetry_fields_follow_the_state(ap, gcs):
    fly(ap, gcs)
    e = ap.env
    odo, imu, lpn, att = (ap._msg_odometry(), ap._msg_highres_imu(), ap._msg_local_position_ned(),
                          ap._msg_attitude_quaternion())
    assert (odo.frame_id, odo.child_frame_id) == (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD)
    np.testing.assert_allclose([odo.vx, odo.vy, odo.vz], e.R_wb[0].T @ e.v[0], atol=1e-5)
    np.testing.assert_allclose([odo.x, odo.y, odo.z], e.p[0], atol=1e-5)
    np.testing.assert_allclose([imu.xacc, imu.yacc, imu.zacc], e.accel_body[0], atol=1e-5)
    np.testing.assert_allclose([imu.xgyro, imu.ygyro, imu.zgyro], e.w[0], atol=1e-6)
    np.testing.assert_allclose([lpn.vx, lpn.vy, lpn.vz], e.v[0], atol=1e-5)
    np.testing.assert_allclose([att.q1, att.q2, att.q3, att.q4], e.q[0], atol=1e-6)
    assert imu.time_usec == ap.sim_us and odo.time_usec == ap.sim_us and lpn.time_boot_ms == ap.sim_us // 1000
    tgt = ap._msg_attitude_target()
    assert tgt.type_mask == 128 and tgt.thrust == pytest.approx(HOVER, rel=1e-5)


def test_bad_data_is_classified(ap):
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    good = Gcs().enc.heartbeat_encode(6, 8, 0, 0, 0).pack(Gcs().enc)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    unknown = bytes([0xFD, 2, 0, 0, 0, 9, 9, 0xDE, 0xBC, 0x0A, 1, 2, 0, 0])
    for data in (b"\x01\x02\x03", bytes(bad_crc), unknown):
        for m in parser.parse_buffer(bytearray(data)) or []:
            ap.handle(m)
    c = ap.counters
    assert (c.bad_prefix, c.bad_crc, c.unknown_msgid) == (1, 1, 1)


# --- server, end to end --------------------------------------------------------------------------------
class Client:
    """A pymavlink client on udpin:127.0.0.1:0 (system 255, component 190)."""

    def __init__(self, signing_key: bytes | None = None):
        self.conn = open_mavlink("udpin:127.0.0.1:0", 255, 190, signing_key=signing_key)
        self.port = local_port(self.conn)
        self.seen: list = []
        self.last_imu_us = -1

    def recv(self, timeout_s: float = 0.05):
        m = self.conn.recv_match(blocking=True, timeout=timeout_s)
        if m is not None:
            self.seen.append(m)
            if m.get_type() == "HIGHRES_IMU":
                self.last_imu_us = max(self.last_imu_us, m.time_usec)
        return m

    def wait(self, kind: str, timeout_s: float = 5.0, cond=lambda m: True):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = self.recv(0.05)
            if m is not None and m.get_type() == kind and cond(m):
                return m
        return None

    def setpoint(self, thrust=HOVER, p=0.0, q=0.0, r=0.0, mask=128, target=1):
        self.conn.mav.set_attitude_target_send(0, target, 1, mask, [1.0, 0, 0, 0], p, q, r, thrust)

    def command(self, cmd, *params):
        ps = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(1, 1, cmd, 0, *ps)

    def ack(self, cmd, timeout_s=3.0):
        return self.wait("COMMAND_ACK", timeout_s, lambda m: m.command == cmd)

    def tick(self, timeout_s=3.0, **kw) -> bool:
        """Lockstep: one setpoint, then wait for the HIGHRES_IMU of the new period."""
        before = self.last_imu_us
        self.setpoint(**kw)
        return self.wait("HIGHRES_IMU", timeout_s, lambda m: m.time_usec > before) is not None

    def server_address(self) -> tuple[str, int]:
        deadline = time.monotonic() + 5
        while not self.conn.clients and time.monotonic() < deadline:
            self.recv(0.05)
        return next(iter(self.conn.clients))

    def close(self):
        self.conn.close()


@contextmanager
def serving(lockstep=False, signing_key=None, client_key=None, cfg=None, camera=None, **kw):
    client = Client(client_key)
    ap = Autopilot(cfg or AutopilotConfig())
    server = AutopilotServer(ap, f"udpout:127.0.0.1:{client.port}", camera, lockstep=lockstep,
                             signing_key=signing_key, log=None, **kw)
    out = {}
    t = threading.Thread(target=lambda: out.update(summary=server.run()), daemon=True)
    t.start()
    try:
        assert client.wait("HEARTBEAT", 5.0) is not None, "no heartbeat from the bridge"
        yield client, server, out
    finally:
        server.stop()
        t.join(5.0)
        client.close()
        assert not t.is_alive(), "server thread did not stop"


EVERY_MESSAGE = {"HEARTBEAT", "HIGHRES_IMU", "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ODOMETRY",
                 "ATTITUDE_TARGET", "SYS_STATUS", "EXTENDED_SYS_STATE", "GLOBAL_POSITION_INT", "HOME_POSITION",
                 "TIMESYNC", "AUTOPILOT_VERSION", "PARAM_VALUE", "COMMAND_ACK", "STATUSTEXT", "MESSAGE_INTERVAL"}


def test_pymavlink_reads_every_message_realtime():
    with serving() as (c, server, out):
        c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
        c.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ODOMETRY)
        c.conn.mav.param_request_list_send(1, 1)
        c.conn.mav.timesync_send(0, 42)
        c.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)  # no stream
        c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:
            c.recv(0.05)
        kinds = {m.get_type() for m in c.seen}
        assert EVERY_MESSAGE <= kinds, f"missing {EVERY_MESSAGE - kinds}"
        for m in c.seen:
            assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 1)
            assert m.get_msgbuf()[0] == 0xFD  # MAVLink 2
        by = {}
        for m in c.seen:
            by.setdefault(m.get_type(), []).append(m)
        assert {(a.command, a.result) for a in by["COMMAND_ACK"]} >= {
            (mavlink.MAV_CMD_REQUEST_MESSAGE, ACK), (mavlink.MAV_CMD_DO_SET_MODE, DENIED),
            (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, ACK)}
        assert any(t.tc1 > 0 and t.ts1 == 42 for t in by["TIMESYNC"])
        assert {p.param_id for p in by["PARAM_VALUE"]} == {"MPC_THR_HOVER", "COM_OF_LOSS_T"}
        assert by["HIGHRES_IMU"][-1].zacc == pytest.approx(-9.81, abs=1e-3)
        assert by["HEARTBEAT"][-1].base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        assert by["MESSAGE_INTERVAL"][0].interval_us == int(round(1e6 / 30))
        assert 40 <= len(by["HIGHRES_IMU"]) <= 110  # ~50 Hz for ~1.5-2 s (loose: behaviour, not timing)
    s = out["summary"]
    assert s["mode"] == "realtime" and s["counters"]["handler_errors"] == 0
    assert s["realtime"]["period_jitter_us"]["n"] > 50


def test_lockstep_advances_one_period_per_setpoint():
    with serving(lockstep=True) as (c, server, out):
        ap = server.ap
        t0 = ap.sim_us
        time.sleep(0.2)
        assert ap.sim_us == t0  # nothing moves without setpoints
        for _ in range(5):
            assert c.tick()
        assert ap.sim_us == t0 + 5 * 20_000 and c.last_imu_us == ap.sim_us
        c.setpoint(mask=0)  # invalid setpoints do not advance
        c.setpoint(thrust=float("nan"))
        c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert c.ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM).result == ACK
        assert ap.sim_us == t0 + 5 * 20_000


def test_lockstep_watchdog_failsafe_runs_on_the_clock():
    with serving(lockstep=True) as (c, server, out):
        ap = server.ap
        for _ in range(4):
            assert c.tick()
        c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        c.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
        assert c.ack(mavlink.MAV_CMD_DO_SET_MODE).result == ACK
        assert c.tick()
        assert ap.flying
        hb = c.wait("HEARTBEAT", 4.0, lambda m: m.system_status == mavlink.MAV_STATE_CRITICAL)
        assert hb is not None and hb.custom_mode == Px4Mode.AUTO_LOITER.custom_mode
        t = ap.sim_us
        time.sleep(0.3)
        assert ap.sim_us > t  # the failsafe free-runs in lockstep


def _lockstep_client_episode(c: Client, push_after: int = 15, max_ticks: int = 400) -> int:
    """Hover, then push forward (pitch down, more thrust), until the episode ends."""
    for _ in range(5):
        assert c.tick()
    c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    c.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    for n in range(max_ticks):
        if n < push_after:
            ok = c.tick()
        elif n < push_after + 10:
            ok = c.tick(q=-1.0, thrust=1.3 * HOVER)
        else:
            ok = c.tick(thrust=1.1 * HOVER)
        if not ok:
            return n
        if any(m.get_type() == "STATUSTEXT" and m.text.startswith("Episode 0: ") and "flying" not in m.text
               for m in c.seen[-20:]):
            return n
    return max_ticks


def test_lockstep_episode_cli_reports_json(tmp_path):
    c = Client()
    results = tmp_path / "results.jsonl"
    cmd = [sys.executable, "-m", "sim_bridge.serve", "--mavlink", f"udpout:127.0.0.1:{c.port}", "--lockstep",
           "--episodes", "1", "--results", str(results), "--json", "--seed", "3", "--quiet"]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert c.wait("HEARTBEAT", 20.0) is not None
        _lockstep_client_episode(c)
        stdout, stderr = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        c.close()
    assert proc.returncode == 0, stderr
    lines = results.read_text().splitlines()
    assert len(lines) == 1
    r = json.loads(lines[0])
    assert r["episode"] == 0 and r["seed"] == episode_seed(3, 0)
    assert r["outcome"] in OUTCOMES[1:] and r["steps"] > 15 and r["time_s"] == pytest.approx(r["steps"] * 0.02)
    assert isinstance(r["gap"], str) and -90 <= r["roll_deg"] <= 90 and math.isfinite(r["normalized_return"])
    summary = json.loads(stdout.strip().splitlines()[-1])["summary"]
    assert summary["episodes"] == 1 and summary["outcomes"] == {r["outcome"]: 1}
    assert summary["mode"] == "lockstep" and summary["control_periods"] >= r["steps"]
    assert summary["control_periods_per_s"] > 0 and summary["counters"]["dropped_total"] == 0


def test_fault_injection_keeps_flying_and_counts():
    with serving() as (c, server, out):
        addr = c.server_address()
        fuzz = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        enc = mavlink.MAVLink(None, 77, 1)
        rng = random.Random(1)
        try:
            for _ in range(60):  # random datagrams
                fuzz.sendto(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))), addr)
            good = bytearray(enc.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(enc))
            bad_crc = bytearray(good)
            bad_crc[-2] ^= 0x55
            fuzz.sendto(bytes(bad_crc), addr)
            fuzz.sendto(bytes(good[:9]), addr)  # truncated
            fuzz.sendto(bytes([0xFD, 3, 0, 0, 0, 77, 1, 0x34, 0x12, 0x0F, 1, 2, 3, 0xAA, 0xBB]), addr)  # unknown id
            fuzz.sendto(bytes([0xFD, 0, 0x80, 0, 0, 77, 1, 0, 0, 0, 0, 0]), addr)  # bad incompat flags
            nan_sp = enc.set_attitude_target_encode(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, float("nan")).pack(enc)
            fuzz.sendto(bytes(nan_sp), addr)
            foreign = enc.command_long_encode(42, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(enc)
            fuzz.sendto(bytes(foreign), addr)
            t_flood = time.monotonic()
            n_seen = len(c.seen)
            burst = b"".join(bytes(enc.set_attitude_target_encode(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, HOVER)
                                   .pack(enc)) for _ in range(10))
            while time.monotonic() - t_flood < 1.6:  # setpoint flood, ten per datagram
                try:
                    fuzz.sendto(burst, addr)
                except BlockingIOError:
                    pass
                while (m := c.conn.recv_match(blocking=False)) is not None:
                    c.seen.append(m)
            hbs = [m for m in c.seen[n_seen:] if m.get_type() == "HEARTBEAT"]
            assert len(hbs) >= 1, "no heartbeat during the flood"
            assert c.wait("HEARTBEAT", 2.5) is not None
            c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            ack = c.ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 3.0)
            assert ack is not None and ack.result == ACK
        finally:
            fuzz.close()
        k = server.ap.counters
        assert k.bad_prefix > 0 and k.bad_crc >= 1 and k.truncated >= 1 and k.unknown_msgid >= 1
        assert k.bad_other >= 1 and k.setpoints_nonfinite >= 1 and k.foreign_target >= 1
        assert k.setpoints_valid > 100 and k.handler_errors == 0 and k.parser_errors == 0
    s = out["summary"]
    assert s["counters"]["dropped_total"] >= s["counters"]["bad_prefix"] > 0


def test_signing_refuses_unsigned_and_accepts_signed():
    with serving(signing_key=KEY, client_key=KEY) as (c, server, out):
        addr = c.server_address()
        hb = c.wait("HEARTBEAT", 3.0)
        assert hb is not None and hb._signed  # the bridge signs what it sends
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            plain = mavlink.MAVLink(None, 254, 190)
            raw.sendto(bytes(plain.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(plain)), addr)
            raw.sendto(bytes(plain.set_attitude_target_encode(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, HOVER)
                             .pack(plain)), addr)
            wrong = mavlink.MAVLink(None, 253, 190)
            wrong.signing.secret_key = bytes(32)
            wrong.signing.sign_outgoing = True
            wrong.signing.link_id = 1
            wrong.signing.timestamp = int((time.time() - 1420070400) * 1e5)
            raw.sendto(bytes(wrong.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(wrong)), addr)
            deadline = time.monotonic() + 2
            k = server.ap.counters
            while (k.unsigned_refused < 2 or k.bad_signature < 1) and time.monotonic() < deadline:
                c.recv(0.05)
            assert k.unsigned_refused == 2 and k.bad_signature == 1
            assert not server.ap.armed and k.setpoints_valid == 0
            c.setpoint()
            c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            ack = c.ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
            assert ack is not None and ack.result == ACK and ack._signed
            assert server.ap.armed and k.setpoints_valid == 1
        finally:
            raw.close()


def test_camera_stream_from_the_bridge():
    from gaprt.camera_stream import CameraReceiver

    with CameraReceiver("udpin:127.0.0.1:0") as rx:
        cfg = AutopilotConfig(camera_rate_hz=50.0, gap_points=True)
        with serving(lockstep=True, cfg=cfg, camera=f"udpout:127.0.0.1:{rx.port}") as (c, server, out):
            frames = []
            for _ in range(3):
                assert c.tick()
                f = rx.wait(2.0)
                assert f is not None
                frames.append(f)
            assert [f.seq for f in frames] == [0, 1, 2]
            assert [f.time_usec for f in frames] == [20_000, 40_000, 60_000]
            f = frames[-1]
            assert f.depth_m.shape == (128, 128) and f.gap_points.shape == (32, 3)
            assert f.mask.sum() > 0 and f.depth_m.min() > 0.5  # the wall ahead, metres away
            ref = server.ap.env.render()[0]
            assert np.max(np.abs(f.depth_m - ref[0])) <= 0.0006
            np.testing.assert_array_equal(f.mask, ref[1].astype(np.uint8))
            np.testing.assert_allclose(f.gap_points, server.ap.obs["gap_points"][0])


def test_camera_latency_and_drops_lockstep():
    from gaprt.camera_stream import CameraReceiver

    with CameraReceiver("udpin:127.0.0.1:0") as rx:
        with serving(lockstep=True, cfg=AutopilotConfig(camera_rate_hz=50.0), camera=f"udpout:127.0.0.1:{rx.port}",
                     camera_latency_ms=40.0) as (c, server, out):
            assert c.tick() and c.tick()
            assert rx.wait(0.2) is None  # exposed at 20 and 40 ms, due at 60 and 80 ms
            assert c.tick()
            f = rx.wait(2.0)
            assert f is not None and (f.seq, f.time_usec) == (0, 20_000)
    with CameraReceiver("udpin:127.0.0.1:0") as rx:
        with serving(lockstep=True, cfg=AutopilotConfig(camera_rate_hz=25.0), camera=f"udpout:127.0.0.1:{rx.port}",
                     camera_drop=1.0) as (c, server, out):
            for _ in range(4):
                assert c.tick()
            assert rx.wait(0.2) is None
            k = server.ap.counters
            assert k.camera_frames == k.camera_dropped == 3 and k.camera_sent == 0  # at 20, 40 and 80 ms


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_cli_stops_cleanly_on_signals(sig):
    c = Client()
    cmd = [sys.executable, "-m", "sim_bridge.serve", "--mavlink", f"udpout:127.0.0.1:{c.port}", "--json", "--quiet"]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert c.wait("HEARTBEAT", 20.0) is not None
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        c.close()
    assert proc.returncode == 0, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])["summary"]
    assert summary["mode"] == "realtime" and summary["episodes"] == 0
    assert {"p50", "p99", "max"} <= set(summary["realtime"]["period_jitter_us"])


def test_cli_help_and_bad_arguments(capsys):
    from sim_bridge import serve

    with pytest.raises(SystemExit) as e:
        serve.main(["--help"])
    assert e.value.code == 0
    help_text = capsys.readouterr().out
    for flag in ("--mavlink", "--camera", "--gaps", "--seed", "--lockstep", "--episodes", "--results",
                 "--signing-key", "--json", "--duration", "--camera-rate", "--camera-latency-ms",
                 "--camera-drop", "--gap-points", "udpout:127.0.0.1:14540"):
        assert flag in help_text
    with pytest.raises(SystemExit) as e:
        serve.main(["--mavlink", "bogus:1.2.3.4:5"])
    assert e.value.code == 2
    assert "unknown scheme 'bogus'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        serve.main(["--camera", "udpin:127.0.0.1:5600"])
    assert "not usable here" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        serve.main(["--camera-rate", "60"])
    assert "camera rate (Hz) must be in (0, 50]" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        serve.main(["--system-id", "300"])
    assert "a MAVLink system id is 1..255, got 300" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        serve.main(["--episodes", "0"])
    assert "must be >= 1, got 0" in capsys.readouterr().err


def test_cli_bad_signing_key(tmp_path, capsys):
    from sim_bridge import serve

    key = tmp_path / "k"
    key.write_text("nothex")
    assert serve.main(["--signing-key", str(key), "--duration", "0.1", "--quiet"]) == 2
    assert "expected exactly 32 raw bytes or 64 hex digits" in capsys.readouterr().err


def test_serve_compiles_the_kernels_before_it_talks(monkeypatch):
    """On a fresh install numba compiles for tens of seconds; inside the first episode that
    stalled the heartbeats and the runtime gave the link up. serve warms up first."""
    from sim_bridge import autopilot, serve

    order = []
    monkeypatch.setattr(autopilot, "warm_up_kernels", lambda gaps: order.append(("warm", gaps)) or 0.0)

    class FakeServer:
        def __init__(self, *a, **k):
            order.append(("server",))

        def run(self):
            order.append(("run",))
            return {"episodes": 0, "outcomes": {}, "control_periods": 0, "counters": {"dropped_total": 0}}

        def stop(self):
            pass

    monkeypatch.setattr(autopilot, "AutopilotServer", FakeServer)
    assert serve.main(["--mavlink", "udpout:127.0.0.1:14999", "--gaps", "simple", "--quiet"]) == 0
    assert order == [("warm", "simple"), ("server",), ("run",)]


def test_warm_up_leaves_the_physics_and_observation_kernels_compiled():
    from sim_bridge import kernels
    from sim_bridge.autopilot import warm_up_kernels

    warm_up_kernels("hard")
    assert kernels.step_kernel.signatures and kernels.observe_kernel.signatures
