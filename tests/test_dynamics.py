"""Dynamics of the simulated quadrotor: hover, free fall, body-rate loop, motor limits,
the batched numba kernel against the scalar reference, the accelerometer and the
control allocation."""
from __future__ import annotations

import numpy as np
import pytest

from gaprt.contract import (
    CONTROL_DT_S,
    GRAVITY_M_S2,
    HOVER_ACTION,
    PROPRIO_SLICES,
    action_to_command,
)
from sim_bridge import kernels, reference
from sim_bridge.env import GapVecEnv
from sim_bridge.gapset import load_gapset
from sim_bridge.rotations import quat_from_euler, quat_to_rotmat
from sim_bridge.tasks import TaskBatch, gap_rotation
from sim_bridge.vehicle import DEFAULT_PARAMS, QuadrotorParams

P = DEFAULT_PARAMS
DT = P.physics_dt_s
N_SUB = int(round(CONTROL_DT_S / DT))
G = GRAVITY_M_S2
HARD = load_gapset("hard")
POLYS, NVERTS = HARD.padded_polygons()
THICK = np.array([g.thickness_m for g in HARD.gaps])
CENTER = np.array([0.0, 0.0, -2.0])


# --- helpers ---------------------------------------------------------------------------
class KernelBatch:
    """Arrays for calling ``kernels.step_kernel`` directly (by default far from any wall)."""

    def __init__(self, n, p=None, v=None, q=None, w=None, f=None, center=None, R_wg=None,
                 gap_index=None, params: QuadrotorParams = P):
        self.n = n
        self.p = np.zeros((n, 3)) if p is None else np.array(p, dtype=np.float64).reshape(n, 3)
        self.v = np.zeros((n, 3)) if v is None else np.array(v, dtype=np.float64).reshape(n, 3)
        if q is None:
            self.q = np.zeros((n, 4))
            self.q[:, 0] = 1.0
        else:
            self.q = np.array(q, dtype=np.float64).reshape(n, 4)
        self.w = np.zeros((n, 3)) if w is None else np.array(w, dtype=np.float64).reshape(n, 3)
        self.f = (np.full((n, 4), params.weight_n / 4.0) if f is None
                  else np.array(f, dtype=np.float64).reshape(n, 4))
        # the wall 1 km away: no collision, region F^0
        self.center = (np.tile([1000.0, 0.0, 0.0], (n, 1)) if center is None
                       else np.array(center, dtype=np.float64).reshape(n, 3))
        self.R_wg = np.tile(np.eye(3), (n, 1, 1)) if R_wg is None else np.array(R_wg).reshape(n, 3, 3)
        self.gap_index = np.zeros(n, np.int64) if gap_index is None else np.asarray(gap_index, np.int64)
        self.prm = kernels.params_array(params)
        self.active = np.ones(n, dtype=bool)
        self.scratch_c = np.zeros((n, 8, 3))
        self.scratch_p = np.zeros((n, kernels.MAX_SECTION_POINTS, 2))
        self.collided = np.zeros(n, dtype=bool)
        self.region = np.zeros(n, dtype=np.int64)
        self.accel_body = np.zeros((n, 3))
        self.R_wb = np.zeros((n, 3, 3))
        self.min_clearance = np.full(n, kernels.NO_SECTION)

    def step(self, cmd, n_sub=N_SUB):
        cmd = np.ascontiguousarray(np.broadcast_to(np.asarray(cmd, dtype=np.float64), (self.n, 4)))
        kernels.step_kernel(self.p, self.v, self.q, self.w, self.f, cmd, self.active, self.prm, n_sub,
                            self.gap_index, POLYS, NVERTS, THICK, self.center, self.R_wg,
                            self.scratch_c, self.scratch_p, self.collided, self.region,
                            self.accel_body, self.R_wb, self.min_clearance, False)
        return self.collided.copy()


def hover_tasks(n, distance=3.0):
    """Level bodies at rest, ``distance`` m in front of a hard-rectangle gap at zero roll."""
    c = np.tile(CENTER, (n, 1))
    p0 = c + np.array([-distance, 0.0, 0.0]) + np.linspace(-0.3, 0.3, n)[:, None] * np.array([0, 1.0, 0])
    q0 = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    return TaskBatch(gap_index=np.zeros(n, np.int64), roll_rad=np.zeros(n), yaw_rad=np.zeros(n), center_m=c,
                     p0_m=p0, v0_m_s=np.zeros((n, 3)), q0_wxyz=q0, subspace=np.full(n, -1))


# --- hover -----------------------------------------------------------------------------
def test_hover_holds_altitude_and_attitude():
    env = GapVecEnv(3, "hard")
    obs, _ = env.reset(seed=1, options={"tasks": hover_tasks(3)})
    p0, q0 = env.p.copy(), env.q.copy()
    a = np.tile(HOVER_ACTION, (3, 1))
    for _ in range(int(round(2.0 / CONTROL_DT_S))):  # 2 s
        obs, r, term, trunc, info = env.step(a)
        assert not term.any() and not trunc.any()
    assert np.all(np.abs(env.p[:, 2] - p0[:, 2]) < 0.01)
    assert np.all(np.abs(env.p - p0) < 1e-6)  # in fact it does not move at all
    assert np.allclose(env.q, q0, atol=1e-9)
    assert np.allclose(env.w, 0.0, atol=1e-9)
    assert np.allclose(env.f, P.weight_n / 4.0, atol=1e-9)


def test_hover_action_maps_to_unit_twr():
    cmd = action_to_command(HOVER_ACTION)
    assert cmd[0] == pytest.approx(1.0, abs=1e-12)
    assert np.allclose(cmd[1:], 0.0, atol=1e-12)


# --- free fall -------------------------------------------------------------------------
def test_free_fall_motors_off():
    """twr = 0 (below the contract's 0.56, so via the kernel) with motors already at 0 N:
    pure ballistic fall, z(t) = z0 + g t^2 / 2."""
    z0 = -5.0
    kb = KernelBatch(2, p=[[0, 0, z0], [3.0, 1.0, z0]], f=np.zeros((2, 4)))
    for k in range(1, 51):  # 1 s
        kb.step([0.0, 0.0, 0.0, 0.0])
        t = k * CONTROL_DT_S
        assert np.all(np.abs(kb.p[:, 2] - (z0 + 0.5 * G * t * t)) < 1e-3)
        assert np.allclose(kb.v[:, 2], G * t, atol=1e-9)
    assert np.allclose(kb.p[:, :2], [[0, 0], [3.0, 1.0]], atol=1e-12)
    assert np.allclose(kb.accel_body, 0.0, atol=1e-12)  # the accelerometer reads zero in free fall
    assert np.allclose(kb.f, 0.0)


def test_free_fall_from_hover_motor_spin_down():
    """Motors at hover thrust, then commanded to zero: thrust decays as the exact first-order
    lag f(t) = f0 exp(-t / tau) (sampled at physics steps and held over each step), and the
    fall follows that thrust: after spin-down z(t) = z0 + g t^2 / 2 - (velocity lost to the
    decaying thrust) * (t - t_c)."""
    z0 = -5.0
    kb = KernelBatch(1, p=[[0, 0, z0]])
    f0 = P.weight_n / 4.0
    alpha = 1.0 - np.exp(-DT / P.motor_tau_s)
    # model: thrust used over physics step n (0-based) is f0 (1 - alpha)^(n + 1)
    z_model, v_model = z0, 0.0
    n_phys = 0
    for k in range(1, 51):  # 1 s
        kb.step([0.0, 0.0, 0.0, 0.0])
        for _ in range(N_SUB):
            f_n = f0 * (1.0 - alpha) ** (n_phys + 1)
            a = G - 4.0 * f_n / P.mass_kg
            z_model += v_model * DT + 0.5 * a * DT * DT
            v_model += a * DT
            n_phys += 1
        t = k * CONTROL_DT_S
        # motor thrust is exactly the analytic first-order decay at the sample times
        assert np.allclose(kb.f, f0 * np.exp(-t / P.motor_tau_s), rtol=1e-9, atol=1e-15)
        assert abs(kb.p[0, 2] - z_model) < 1e-3
        assert abs(kb.p[0, 2] - z_model) < 1e-9  # RK4 is exact for piecewise-constant force
    # after spin-down (t >> tau) the fall is ballistic with a constant lag offset
    t = 1.0
    dv_lag = G * DT * (1.0 - alpha) / alpha  # = sum of the thrust accelerations * dt
    assert kb.v[0, 2] == pytest.approx(G * t - dv_lag, abs=1e-6)
    assert dv_lag == pytest.approx(G * P.motor_tau_s, rel=0.1)  # the continuous lag loses g tau
    # ballistic from here: z(t) - (z0 + g t^2/2) is linear in t with slope -dv_lag
    z1, v1 = kb.p[0, 2], kb.v[0, 2]
    for _ in range(10):
        kb.step([0.0, 0.0, 0.0, 0.0])
    t2 = 10 * CONTROL_DT_S
    assert kb.p[0, 2] == pytest.approx(z1 + v1 * t2 + 0.5 * G * t2 * t2, abs=1e-3)


# --- body-rate loop --------------------------------------------------------------------
def _rate_loop_constants(P=P):
    """Closed loop of the roll-rate P controller (gain K) through first-order motors (tau):
    J dw/dt = tau_m, tau dtau_m/dt = J K (w_cmd - w) - tau_m  =>
    tau w'' + w' + K w = K w_cmd: wn = sqrt(K / tau), zeta = 1 / (2 sqrt(K tau))."""
    K, tau = P.rate_gain_per_s[0], P.motor_tau_s
    wn = np.sqrt(K / tau)
    zeta = 1.0 / (2.0 * np.sqrt(K * tau))
    return K, tau, wn, zeta


def _second_order_step(t, wn, zeta):
    wd = wn * np.sqrt(1 - zeta * zeta)
    return 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / np.sqrt(1 - zeta * zeta) * np.sin(wd * t))


def test_body_rate_step_response():
    K, tau, wn, zeta = _rate_loop_constants()
    assert 0.6 < zeta < 0.63  # underdamped: ~8.6 % overshoot
    t_fine = np.linspace(0.0, 1.0, 200001)
    y = _second_order_step(t_fine, wn, zeta)
    t63_model = t_fine[np.argmax(y >= 1 - np.exp(-1))]
    # without the motor lag the loop is first order with time constant 1/K = 50 ms; the
    # lag slows it, but by less than its own time constant
    assert 1.0 / K < t63_model < 1.0 / K + tau

    w_cmd = 2.0
    kb = KernelBatch(1, p=[[0, 0, -5.0]])
    ts, ws = [], []
    for n in range(1, 201):  # 1 s in physics steps
        kb.step([1.0, w_cmd, 0.0, 0.0], n_sub=1)
        ts.append(n * DT)
        ws.append(kb.w[0].copy())
    ts, ws = np.array(ts), np.array(ws)
    p_rate = ws[:, 0]
    t63 = ts[np.argmax(p_rate >= (1 - np.exp(-1)) * w_cmd)]
    # the simulation reaches 63 % within two physics steps of the continuous model
    assert abs(t63 - t63_model) <= 2 * DT + 1e-12
    assert 1.0 / K < t63 < 1.0 / K + tau
    # overshoot as the model predicts (8.6 %), bounded
    overshoot = p_rate.max() / w_cmd - 1.0
    assert 0.05 < overshoot < 0.12
    # settled within 2 % by 0.5 s and from then on
    assert np.all(np.abs(p_rate[ts >= 0.5] - w_cmd) <= 0.02 * w_cmd)
    # the other axes stay at rest
    assert np.allclose(ws[:, 1:], 0.0, atol=1e-9)
    # the whole trajectory follows the linear model closely
    model = w_cmd * _second_order_step(ts, wn, zeta)
    assert np.max(np.abs(p_rate - model)) < 0.1 * w_cmd


def test_body_rate_step_reference_agrees():
    s = reference.RefState(np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3),
                           np.full(4, P.weight_n / 4.0))
    kb = KernelBatch(1, p=[[0, 0, 0.0]])
    for _ in range(100):
        s = reference.physics_step(s, 1.0, np.array([2.0, 0.0, 0.0]), P)
        kb.step([1.0, 2.0, 0.0, 0.0], n_sub=1)
    assert np.allclose(kb.w[0], s.w, atol=1e-9)


# --- motor limits ----------------------------------------------------------------------
def test_thrust_within_motor_limits_at_full_command():
    env = GapVecEnv(4, "hard")
    env.reset(seed=3, options={"tasks": hover_tasks(4)})
    actions = np.array([[1.0, 1.0, 1.0, 1.0], [1.0, -1.0, 1.0, -1.0],
                        [1.0, 1.0, -1.0, 1.0], [-1.0, -1.0, -1.0, -1.0]])
    assert np.allclose(action_to_command(actions[0]), [2.8, 5.0, 5.0, 5.0])
    for _ in range(10):
        env.step(actions)
        assert np.all(env.f >= P.min_motor_thrust_n - 1e-12)
        assert np.all(env.f <= P.max_motor_thrust_n + 1e-12)

    # direct kernel, large rates and a big collective: each motor stays clipped
    kb = KernelBatch(3)
    for _ in range(20):
        kb.step([[2.8, 50.0, -50.0, 50.0], [2.8, -50.0, 50.0, -50.0], [0.0, 50.0, 50.0, 50.0]])
        assert np.all(kb.f >= P.min_motor_thrust_n - 1e-12)
        assert np.all(kb.f <= P.max_motor_thrust_n + 1e-12)
    # the motors converge (first-order lag) onto the limits they are clipped to
    assert np.any(np.isclose(kb.f, P.max_motor_thrust_n, rtol=1e-4))
    assert np.any(np.isclose(kb.f, P.min_motor_thrust_n, atol=1e-4))


def test_total_thrust_saturates_at_max_twr():
    kb = KernelBatch(2)
    for _ in range(50):  # 1 s >> motor tau
        kb.step([[6.0, 0, 0, 0], [4.6 * 1.5, 0, 0, 0]])
    total = kb.f.sum(axis=1)
    assert np.allclose(total, P.max_twr * P.weight_n, rtol=1e-9)
    assert np.allclose(kb.f, P.max_motor_thrust_n, rtol=1e-9)
    # specific force = -max_twr g along body z
    assert np.allclose(kb.accel_body[:, 2], -P.max_twr * G, rtol=1e-9)


# --- batched kernel == scalar reference --------------------------------------------------
def _random_kernel_case(rng, n):
    gi = rng.integers(0, len(HARD.gaps), size=n)
    roll = rng.uniform(-np.pi / 2, np.pi / 2, size=n)
    yaw = rng.uniform(-0.3, 0.3, size=n)
    R_wg = gap_rotation(yaw, roll)
    center = np.tile(CENTER, (n, 1))
    # start in front of the wall, near it, heading towards it: some collide, some do not
    pg = np.stack([rng.uniform(-0.9, -0.25, n), rng.uniform(-0.25, 0.25, n), rng.uniform(-0.15, 0.15, n)], 1)
    p = center + np.einsum("nij,nj->ni", R_wg, pg)
    v = np.einsum("nij,nj->ni", R_wg, np.stack([rng.uniform(0.0, 6.0, n), rng.normal(0, 0.5, n),
                                                 rng.normal(0, 0.5, n)], 1))
    q = quat_from_euler(rng.uniform(-1.5, 1.5, n), rng.uniform(-0.4, 0.4, n), yaw + rng.uniform(-0.3, 0.3, n))
    w = rng.normal(0.0, 2.0, (n, 3))
    f = rng.uniform(0.0, P.max_motor_thrust_n, (n, 4))
    lo = np.array([0.56, -5, -5, -5])
    hi = np.array([2.8, 5, 5, 5])
    return gi, R_wg, center, p, v, q, w, f, lo, hi


def test_kernel_matches_reference():
    rng = np.random.default_rng(1234)
    n, periods = 50, 8
    gi, R_wg, center, p, v, q, w, f, lo, hi = _random_kernel_case(rng, n)
    cmds = rng.uniform(lo, hi, size=(periods, n, 4))
    cmds[:, :5, 0] = rng.uniform(0.0, 6.0, size=(periods, 5))  # a few commands beyond the contract

    # kernel, one control period (N_SUB physics steps) per call
    kb = KernelBatch(n, p=p, v=v, q=q, w=w, f=f, center=center, R_wg=R_wg, gap_index=gi)
    # kernel, one physics step per call (to know the exact colliding step)
    k1 = KernelBatch(n, p=p, v=v, q=q, w=w, f=f, center=center, R_wg=R_wg, gap_index=gi)
    ref = [reference.RefState(p[i].copy(), v[i].copy(), q[i].copy(), w[i].copy(), f[i].copy()) for i in range(n)]
    ref_hit = np.full(n, -1)
    k1_hit = np.full(n, -1)
    kb_hit = np.full(n, -1)
    for t in range(periods):
        kb.active = kb_hit < 0
        collided = kb.step(cmds[t])
        kb_hit[collided & (kb_hit < 0)] = t
        for s in range(N_SUB):
            k1.active = k1_hit < 0
            c1 = k1.step(cmds[t], n_sub=1)
            k1_hit[c1 & (k1_hit < 0)] = t * N_SUB + s
        for i in range(n):
            if ref_hit[i] >= 0:
                continue
            for s in range(N_SUB):
                ref[i] = reference.physics_step(ref[i], cmds[t, i, 0], cmds[t, i, 1:], P)
                cg = reference.corners_gap_frame(ref[i].p, ref[i].q, center[i], R_wg[i])
                if reference.collides(cg, HARD.gaps[gi[i]].polygon_m, HARD.gaps[gi[i]].thickness_m):
                    ref_hit[i] = t * N_SUB + s
                    break
        for i in range(n):
            for kk in (kb, k1):
                assert np.allclose(kk.p[i], ref[i].p, rtol=0, atol=1e-9), (t, i)
                assert np.allclose(kk.v[i], ref[i].v, rtol=0, atol=1e-9), (t, i)
                assert np.allclose(kk.q[i], ref[i].q, rtol=0, atol=1e-9), (t, i)
                assert np.allclose(kk.w[i], ref[i].w, rtol=0, atol=1e-9), (t, i)
                assert np.allclose(kk.f[i], ref[i].f, rtol=0, atol=1e-9), (t, i)
    assert np.array_equal(k1_hit, ref_hit)
    assert np.array_equal(kb_hit, np.where(ref_hit >= 0, ref_hit // N_SUB, -1))
    # the sample exercises both outcomes, and collisions inside a control period
    assert (ref_hit >= 0).sum() >= 5 and (ref_hit < 0).sum() >= 5
    assert np.any((ref_hit >= 0) & (ref_hit % N_SUB != N_SUB - 1))


def test_kernel_outputs_match_reference_specific_force_and_attitude():
    rng = np.random.default_rng(7)
    n = 20
    q = quat_from_euler(rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(-3, 3, n))
    v = rng.normal(0, 2, (n, 3))
    f = rng.uniform(0.0, P.max_motor_thrust_n, (n, 4))
    params = QuadrotorParams(drag_coeff_n_s_m=(0.1, 0.2, 0.3))
    kb = KernelBatch(n, p=np.zeros((n, 3)), v=v, q=q, f=f, params=params)
    cmd = np.column_stack([rng.uniform(0.56, 2.8, n), rng.uniform(-5, 5, (n, 3))])
    kb.step(cmd)
    for i in range(n):
        s = reference.RefState(p=np.zeros(3), v=v[i].copy(), q=q[i].copy(), w=np.zeros(3), f=f[i].copy())
        for _ in range(N_SUB):
            s = reference.physics_step(s, cmd[i, 0], cmd[i, 1:], params)
        assert np.allclose(kb.p[i], s.p, atol=1e-9)
        assert np.allclose(kb.v[i], s.v, atol=1e-9)
        assert np.allclose(kb.accel_body[i], reference.specific_force_body(s, params), atol=1e-9)
        assert np.allclose(kb.R_wb[i], quat_to_rotmat(s.q), atol=1e-12)


# --- accelerometer -----------------------------------------------------------------------
def test_specific_force_in_hover():
    kb = KernelBatch(2, q=quat_from_euler(np.zeros(2), np.zeros(2), np.array([0.0, 1.0])))
    kb.step([1.0, 0, 0, 0])
    assert np.allclose(kb.accel_body, [0.0, 0.0, -G], atol=1e-12)
    s = reference.RefState(np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3),
                           np.full(4, P.weight_n / 4.0))
    assert np.allclose(reference.specific_force_body(s, P), [0.0, 0.0, -G], atol=1e-12)
    # and through the environment's proprioception, at reset and while hovering
    env = GapVecEnv(2, "hard")
    obs, _ = env.reset(seed=0, options={"tasks": hover_tasks(2)})
    acc = PROPRIO_SLICES["accelerometer"]
    assert np.allclose(obs["proprio"][:, acc], [0.0, 0.0, -G], atol=1e-5)
    for _ in range(5):
        obs, *_ = env.step(np.tile(HOVER_ACTION, (2, 1)))
    assert np.allclose(obs["proprio"][:, acc], [0.0, 0.0, -G], atol=1e-5)
    assert np.allclose(obs["proprio"][:, PROPRIO_SLICES["velocity_body"]], 0.0, atol=1e-6)
    assert np.allclose(obs["proprio"][:, PROPRIO_SLICES["roll"]], 0.0, atol=1e-7)


# --- allocation --------------------------------------------------------------------------
def test_allocation_inverse():
    B, Binv = P.allocation, P.allocation_inv
    assert np.allclose(B @ Binv, np.eye(4), atol=1e-12)
    assert np.allclose(Binv @ B, np.eye(4), atol=1e-12)
    # rows: total thrust, roll, pitch, yaw torque
    assert np.allclose(B[0], 1.0)
    assert np.allclose(B[1], [-P.arm_y_m, P.arm_y_m, P.arm_y_m, -P.arm_y_m])
    assert np.allclose(B[2], [P.arm_x_m, -P.arm_x_m, P.arm_x_m, -P.arm_x_m])
    assert np.allclose(B[3], P.torque_coeff_m * np.array([1, 1, -1, -1]))


def test_pure_roll_torque_motor_pattern():
    tau = 0.1  # N m, positive roll (right side down in FRD)
    df = P.allocation_inv @ np.array([0.0, tau, 0.0, 0.0])
    # rotors on the left (-y: 1 rear-left, 2 front-left) push more, those on the right less
    expected = tau / (4 * P.arm_y_m) * np.array([-1.0, 1.0, 1.0, -1.0])
    assert np.allclose(df, expected, atol=1e-12)
    assert df.sum() == pytest.approx(0.0, abs=1e-12)
    # on top of hover: still the hover thrust, no pitch or yaw torque
    f = P.allocation_inv @ np.array([P.weight_n, tau, 0.0, 0.0])
    wrench = P.allocation @ f
    assert np.allclose(wrench, [P.weight_n, tau, 0.0, 0.0], atol=1e-12)
    # pure pitch and yaw torques, for completeness
    dp = P.allocation_inv @ np.array([0.0, 0.0, tau, 0.0])
    assert np.allclose(dp, tau / (4 * P.arm_x_m) * np.array([1.0, -1.0, 1.0, -1.0]))
    dy = P.allocation_inv @ np.array([0.0, 0.0, 0.0, tau])
    assert np.allclose(dy, tau / (4 * P.torque_coeff_m) * np.array([1.0, 1.0, -1.0, -1.0]))


def test_roll_rate_command_rolls_right():
    """A positive roll-rate command rolls the body right (FRD +x rotation): +roll angle and
    the thrust tilts the body towards +y (east at zero yaw)."""
    kb = KernelBatch(1)
    for _ in range(10):
        kb.step([1.0, 1.0, 0.0, 0.0])
    R = quat_to_rotmat(kb.q[0])
    roll = np.arctan2(R[2, 1], R[2, 2])
    assert roll > 0.1
    assert kb.v[0, 1] > 0.0
