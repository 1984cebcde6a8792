"""The velocity estimator: exact cases, delayed-measurement equivalence, resets, bad inputs,
and against the simulated autopilot's own telemetry (it must beat holding the last message)."""
from __future__ import annotations

import numpy as np
import pytest

from gaprt.contract import GRAVITY_NED
from gaprt.estimator import EstimatorConfig, VelocityEstimator, odometry_velocity_ned
from gaprt.frames import quat_from_euler, quat_to_rotmat

LEVEL = np.array([1.0, 0.0, 0.0, 0.0])
IMU_US = 20_000  # 50 Hz


def specific_force(a_ned, q=LEVEL):
    """What an accelerometer reads (body FRD) for a kinematic acceleration a_ned."""
    return quat_to_rotmat(q).T @ (np.asarray(a_ned) - GRAVITY_NED)


def test_constant_acceleration_is_tracked_exactly():
    a = np.array([1.0, 0.5, -0.2])
    v0 = np.array([0.3, -0.1, 0.0])
    est = VelocityEstimator()
    assert not est.ready and est.v_ned is None and est.velocity_body(LEVEL) is None
    assert est.velocity(0, v0) == "init"
    for k in range(1, 60):
        t = k * IMU_US
        assert est.imu(t, specific_force(a), LEVEL)
        if k % 5 == 0:  # a measurement every 100 ms, on an IMU stamp
            assert est.velocity(t, v0 + a * t * 1e-6) == "applied"
        np.testing.assert_allclose(est.v_ned, v0 + a * t * 1e-6, atol=1e-9)
    assert est.t_us == 59 * IMU_US and est.updates == 11


def test_velocity_body_rotates_with_the_attitude():
    est = VelocityEstimator()
    est.velocity(0, [1.0, 0.0, 0.0])
    q = quat_from_euler(0.0, 0.0, np.pi / 2)  # facing east: north is to the left (-y)
    est.imu(IMU_US, specific_force([0, 0, 0], q), q)
    np.testing.assert_allclose(est.velocity_body(q), [0.0, -1.0, 0.0], atol=1e-12)


def _run(order: str, seed: int = 3):
    """Random accelerations; one measurement at t=7 periods (on a stamp) and one between
    samples; ``order`` 'on_time' feeds them when their time comes, 'late' three samples later."""
    rng = np.random.default_rng(seed)
    accs = rng.normal(0, 2.0, (20, 3))
    qs = [quat_from_euler(*rng.normal(0, 0.3, 3)) for _ in range(20)]
    meas = [(7 * IMU_US, np.array([0.5, 0.2, -0.1])), (11 * IMU_US + 7000, np.array([0.6, 0.1, 0.0]))]
    est = VelocityEstimator()
    est.velocity(0, np.zeros(3))
    statuses = []
    late = {m[0]: m for m in meas}
    pending = []
    for k in range(1, 20):
        t = k * IMU_US
        if order == "on_time":
            for tm, z in meas:
                if t - IMU_US < tm <= t:
                    statuses.append(est.velocity(tm, z))
        est.imu(t, specific_force(accs[k], qs[k]), qs[k])
        if order == "late":
            for tm in list(late):
                if tm <= t - 3 * IMU_US:
                    pending.append(late.pop(tm))
            for tm, z in pending:
                statuses.append(est.velocity(tm, z))
            pending.clear()
    return est, statuses


def test_late_measurement_gives_the_same_estimate_as_on_time():
    on_time, s1 = _run("on_time")
    late, s2 = _run("late")
    assert s1 == ["pending", "pending"] and s2 == ["delayed", "delayed"]
    np.testing.assert_allclose(late.v_ned, on_time.v_ned, atol=1e-12)
    np.testing.assert_allclose(late.std_m_s, on_time.std_m_s, atol=1e-12)
    assert late.delayed_updates == 2 and on_time.updates == 2


def test_measurement_pulls_the_state_by_the_kalman_gain():
    cfg = EstimatorConfig(accel_noise_m_s2=1.0, velocity_noise_m_s=0.1)
    est = VelocityEstimator(cfg)
    est.velocity(0, np.zeros(3))  # P = 0.01 I
    est.imu(IMU_US, specific_force([0, 0, 0]), LEVEL)  # P += (1.0 * 0.02)^2
    p = 0.01 + 0.02 ** 2
    k = p / (p + 0.01)
    assert est.velocity(IMU_US, [1.0, 0.0, 0.0]) == "applied"
    np.testing.assert_allclose(est.v_ned, [k, 0.0, 0.0], atol=1e-12)


def test_old_and_out_of_order_measurements_are_dropped():
    est = VelocityEstimator(EstimatorConfig(history_s=0.1))
    est.velocity(0, np.zeros(3))
    for k in range(1, 20):
        est.imu(k * IMU_US, specific_force([0, 0, 0]), LEVEL)
    assert est.velocity(18 * IMU_US, [0.1, 0, 0]) in ("applied", "delayed")
    assert est.velocity(17 * IMU_US, [0.1, 0, 0]) == "dropped"  # older than the last applied
    assert est.velocity(2 * IMU_US, [0.1, 0, 0]) == "dropped"  # before the history
    assert est.velocity(19 * IMU_US, [np.nan, 0, 0]) == "dropped"
    assert est.dropped == 3


def test_reset_counter_and_large_innovation_reinitialise():
    est = VelocityEstimator()
    est.velocity(0, np.zeros(3), reset_counter=4)
    est.imu(IMU_US, specific_force([0, 0, 0]), LEVEL)
    assert est.velocity(IMU_US, [2.0, 0.0, 0.0], reset_counter=5) == "reinit"
    np.testing.assert_allclose(est.v_ned, [2.0, 0.0, 0.0])
    est.imu(2 * IMU_US, specific_force([0, 0, 0]), LEVEL)
    assert est.velocity(2 * IMU_US, [-2.0, 0.0, 0.0], reset_counter=5) == "reinit"  # 4 m/s innovation
    np.testing.assert_allclose(est.v_ned, [-2.0, 0.0, 0.0])
    assert est.reinits == 2
    est.reset()
    assert not est.ready and est.t_us is None


def test_imu_time_must_advance_and_values_be_finite():
    est = VelocityEstimator()
    est.velocity(0, np.zeros(3))
    assert est.imu(IMU_US, specific_force([0, 0, 0]), LEVEL)
    assert not est.imu(IMU_US, specific_force([0, 0, 0]), LEVEL)
    assert not est.imu(2 * IMU_US, [np.nan, 0, 0], LEVEL)
    assert est.imu_rejected == 2
    assert est.imu(10 * IMU_US, specific_force([1, 0, 0]), LEVEL)  # a 180 ms gap: integrated over 100 ms
    assert est.imu_gaps == 1
    np.testing.assert_allclose(est.v_ned, [0.05, 0, 0], atol=1e-12)  # trapezoid 0 -> 1 m/s^2
    with pytest.raises(ValueError, match="not a rotation"):
        est.imu(11 * IMU_US, specific_force([0, 0, 0]), [0, 0, 0, 0])


def test_bad_settings_refused():
    with pytest.raises(ValueError, match="must be > 0"):
        VelocityEstimator(EstimatorConfig(velocity_noise_m_s=0.0))


def test_odometry_body_velocity_rotated_to_ned():
    q = quat_from_euler(0.0, 0.0, np.pi / 2)
    np.testing.assert_allclose(odometry_velocity_ned(q, [1.0, 0, 0], True), [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(odometry_velocity_ned(q, [1.0, 0, 0], False), [1.0, 0.0, 0.0])


def test_against_the_simulated_autopilot_beats_holding_the_last_message():
    """The bridge's own streams (ODOMETRY 30 Hz, HIGHRES_IMU 50 Hz) through the runtime's
    parser: the filtered body velocity stays within 1 cm/s of the truth and is several
    times closer than the last ODOMETRY held."""
    pytest.importorskip("numba")
    from gaprt.link import mavlink_dialect
    from gaprt.vehicle_link import VehicleLink
    from sim_bridge.autopilot import Autopilot, AutopilotConfig

    mav = mavlink_dialect()
    gcs, dec = mav.MAVLink(None, 255, 190), mav.MAVLink(None, 0, 0)

    def wire(msg, enc):
        return dec.decode(bytearray(msg.pack(enc)))

    ap = Autopilot(AutopilotConfig(seed=1))
    hover = ap.hover_thrust

    def setpoint(thrust, p=0.0, q=0.0, r=0.0):
        return wire(gcs.set_attitude_target_encode(0, 1, 1, 128, [1, 0, 0, 0], p, q, r, thrust), gcs)

    for _ in range(3):
        ap.handle(setpoint(hover))
        ap.advance()
    ap.handle(wire(gcs.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0), gcs))
    ap.handle(wire(gcs.command_long_encode(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0), gcs))
    ap.take_outbox()
    link = VehicleLink(None)
    est = VelocityEstimator()
    rng = np.random.default_rng(0)
    att = held = None
    err, err_held = [], []
    cmd = None
    for k in range(70):
        if k % 10 == 0:
            cmd = [hover * rng.uniform(0.85, 1.3), *rng.uniform(-1, 1, 3)]
        ap.handle(setpoint(*cmd))
        ap.advance()
        if not ap.flying:
            break
        events = []
        for m in ap.take_outbox() + ap.collect_streams():
            link._handle(wire(m, ap._enc), 0, events)
        for kind, v in events:
            if kind == "attitude":
                att = v
            elif kind == "velocity" and v.source == "ODOMETRY":
                est.velocity(v.t_us, v.v_ned, v.std_m_s, v.reset_counter)
                held = v.v_ned
            elif kind == "imu":
                est.imu(v.t_us, v.accel_body, att.q_wxyz)
                truth = ap.env.R_wb[0].T @ ap.env.v[0]
                err.append(est.velocity_body(att.q_wxyz) - truth)
                err_held.append(quat_to_rotmat(att.q_wxyz).T @ held - truth)
    err, err_held = np.array(err), np.array(err_held)
    assert len(err) >= 40
    rms, rms_held = np.sqrt((err ** 2).mean()), np.sqrt((err_held ** 2).mean())
    assert np.abs(err).max() < 0.01, np.abs(err).max()
    assert rms < rms_held / 5, (rms, rms_held)
