"""Safety monitor (each fault, its order, the miss counter) and the failsafe controller."""
from __future__ import annotations

import math

import numpy as np
import pytest

from gaprt.contract import COMMAND_HIGH, COMMAND_LOW
from gaprt.frames import quat_from_euler
from gaprt.safety import Fault, SafetyConfig, SafetyMonitor, TickHealth, level_hold_command

MS = 1_000_000
NOW = 10_000 * MS


def healthy(**kw) -> TickHealth:
    base = dict(now_ns=NOW, imu_recv_ns=NOW - 5 * MS, heartbeat_recv_ns=NOW - 300 * MS, frame_age_us=15_000.0,
                late_ns=100_000, missed_deadline=False, inference_error=None, estimator_ready=True)
    base.update(kw)
    return TickHealth(**base)


def test_healthy_tick_has_no_fault():
    assert SafetyMonitor().check(healthy()) == (None, "")


@pytest.mark.parametrize("kw, fault, text", [
    ({"imu_recv_ns": None}, Fault.STALE_IMU, "no IMU sample received"),
    ({"imu_recv_ns": NOW - 101 * MS}, Fault.STALE_IMU, "last IMU sample 101 ms ago (limit 100 ms)"),
    ({"frame_age_us": None}, Fault.STALE_CAMERA, "no valid camera frame"),
    ({"frame_age_us": 120_000.0}, Fault.STALE_CAMERA, "newest camera frame is 120 ms old (limit 100 ms)"),
    ({"frame_age_us": math.nan}, Fault.STALE_CAMERA, "newest camera frame is nan ms old (limit 100 ms)"),
    ({"heartbeat_recv_ns": None}, Fault.HEARTBEAT_LOST, "no heartbeat received"),
    ({"heartbeat_recv_ns": NOW - 1600 * MS}, Fault.HEARTBEAT_LOST, "last heartbeat 1600 ms ago (limit 1500 ms)"),
    ({"inference_error": "boom"}, Fault.INFERENCE, "boom"),
    ({"late_ns": 51 * MS}, Fault.OVERRUN, "tick started 51 ms late (limit 50 ms)"),
    ({"estimator_ready": False}, Fault.ESTIMATOR, "no velocity estimate"),
])
def test_each_fault_with_its_reason(kw, fault, text):
    assert SafetyMonitor().check(healthy(**kw)) == (fault, text)


def test_limits_are_inclusive():
    m = SafetyMonitor()
    assert m.check(healthy(imu_recv_ns=NOW - 100 * MS, frame_age_us=100_000.0, late_ns=50 * MS,
                           heartbeat_recv_ns=NOW - 1500 * MS)) == (None, "")


def test_first_fault_in_order_wins():
    f, _ = SafetyMonitor().check(healthy(imu_recv_ns=None, frame_age_us=None, inference_error="x"))
    assert f is Fault.STALE_IMU
    f, _ = SafetyMonitor().check(healthy(frame_age_us=None, heartbeat_recv_ns=None))
    assert f is Fault.STALE_CAMERA


def test_consecutive_misses_trip_and_reset():
    m = SafetyMonitor(SafetyConfig(max_consecutive_misses=3))
    seq = [m.check(healthy(missed_deadline=x))[0] for x in (True, True, False, True, True, True)]
    assert seq == [None, None, None, None, None, Fault.OVERRUN]
    assert m.check(healthy(missed_deadline=True)) == (Fault.OVERRUN, "4 deadlines missed in a row")
    m.reset()
    assert m.consecutive_misses == 0 and m.check(healthy(missed_deadline=True))[0] is None


def test_fault_codes_are_distinct_and_nonzero():
    codes = [f.code for f in Fault]
    assert sorted(codes) == list(range(1, len(Fault) + 1))


def test_bad_config_refused():
    with pytest.raises(ValueError, match="imu_timeout_ms must be > 0"):
        SafetyConfig(imu_timeout_ms=0)
    with pytest.raises(ValueError, match="max_consecutive_misses must be >= 1"):
        SafetyConfig(max_consecutive_misses=0)


# --- failsafe controller ------------------------------------------------------------------------------
def test_level_hold_zero_case():
    np.testing.assert_allclose(level_hold_command([1, 0, 0, 0]), [1.0, 0.0, 0.0, 0.0], atol=1e-12)


def test_level_hold_signs_and_tilt_compensation():
    cmd = level_hold_command(quat_from_euler(0.2, 0.0, 0.7))  # rolled right, any yaw
    assert cmd[1] < 0 and abs(cmd[2]) < 1e-9 and cmd[3] == 0.0
    assert cmd[1] == pytest.approx(-4.0 * math.sin(0.2), rel=1e-9)
    assert cmd[0] == pytest.approx(1.0 / math.cos(0.2), rel=1e-9)
    cmd = level_hold_command(quat_from_euler(0.0, -0.3, 0.0))  # pitched down (nose down)
    assert cmd[2] > 0 and abs(cmd[1]) < 1e-9


def test_level_hold_limits_and_range():
    rng = np.random.default_rng(0)
    cfg = SafetyConfig()
    for _ in range(200):
        q = rng.normal(size=4)
        cmd = level_hold_command(q / np.linalg.norm(q), cfg)
        assert np.all(np.isfinite(cmd)) and np.all(cmd >= COMMAND_LOW) and np.all(cmd <= COMMAND_HIGH)
        assert np.all(np.abs(cmd[1:3]) <= cfg.failsafe_rate_max_rad_s + 1e-12) and cmd[3] == 0.0
        assert cmd[0] <= 1.0 / math.cos(math.radians(45.0)) + 1e-9
    upside_down = level_hold_command(quat_from_euler(math.pi, 0.0, 0.0))
    assert abs(upside_down[1]) == pytest.approx(cfg.failsafe_rate_max_rad_s)


def test_level_hold_with_a_bad_attitude_is_neutral():
    np.testing.assert_array_equal(level_hold_command([np.nan, 0, 0, 0]), [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(level_hold_command([0, 0, 0, 0]), [1.0, 0.0, 0.0, 0.0])
