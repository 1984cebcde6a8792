"""Whole-body trajectory optimiser: MINCO, flatness, gradients, solve/replay."""
from __future__ import annotations

import numpy as np
import pytest

from gaprt.contract import GRAVITY_M_S2, quat_to_roll_pitch
from sim_bridge import reference
from sim_bridge.gapset import load_gapset
from sim_bridge.rotations import quat_from_euler, quat_to_rotmat, rot_z, rotmat_to_quat
from sim_bridge.tasks import TaskDistribution
from training.flatness import flat_backward, flat_forward
from training.minco import Minco, basis, jerk_energy, tau_to_T, T_to_tau
from training.trajopt import (SolveResult, TaskSpec, Trajectory, TrajOptConfig, _Problem, plot_solution,
                              replay_ok, replay_report, section_clearance, solve)


@pytest.fixture(scope="module")
def hard():
    return load_gapset("hard")


def _gap(gs, name):
    return next(g for g in gs.gaps if g.name == name)


# --- MINCO --------------------------------------------------------------------------------------
def test_minco_boundary_conditions_and_continuity():
    rng = np.random.default_rng(0)
    M = 5
    head, tail = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    q = rng.normal(size=(M - 1, 3))
    T = rng.uniform(0.2, 1.5, size=M)
    c = Minco(M).build(head, tail, q, T)
    D0 = np.einsum("dn,mnj->mdj", basis(np.array(0.0)), c)  # [M, 6, 3] at the piece starts
    DT = np.einsum("mdn,mnj->mdj", basis(T), c)  # at the piece ends
    np.testing.assert_allclose(D0[0, :3], head, atol=1e-9)
    np.testing.assert_allclose(DT[-1, :3], tail, atol=1e-9)
    np.testing.assert_allclose(DT[:-1, 0], q, atol=1e-9)
    np.testing.assert_allclose(D0[1:, 0], q, atol=1e-9)
    np.testing.assert_allclose(DT[:-1, 1:5], D0[1:, 1:5], atol=1e-7)  # v, a, jerk, snap continuous


def test_minco_adjoint_and_energy_gradient():
    """d(E + <W, c>)/d(q, T, tail) through the MINCO map vs. central differences."""
    rng = np.random.default_rng(1)
    M = 4
    head, tail = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    q, T = rng.normal(size=(M - 1, 3)), rng.uniform(0.3, 1.2, size=M)
    W = rng.normal(size=(M, 6, 3))

    def f(q, T, tail):
        m = Minco(M)
        c = m.build(head, tail, q, T)
        E, gcE, gTE = jerk_energy(c, T)
        return E + np.sum(W * c), m, gcE + W, gTE

    _, m, g_c, g_T = f(q, T, tail)
    g_q, g_Tt, _, g_tail = m.backward(g_c, g_T)
    h = 1e-6
    for name, arr, g in (("q", q, g_q), ("T", T, g_Tt), ("tail", tail, g_tail)):
        num = np.zeros_like(arr)
        for idx in np.ndindex(arr.shape):
            ap, am = arr.copy(), arr.copy()
            ap[idx] += h
            am[idx] -= h
            args_p = {**dict(q=q, T=T, tail=tail), name: ap}
            args_m = {**dict(q=q, T=T, tail=tail), name: am}
            num[idx] = (f(**args_p)[0] - f(**args_m)[0]) / (2 * h)
        assert np.max(np.abs(num - g)) <= 1e-5 * np.max(np.abs(num)), name


def test_time_map_roundtrip():
    tau = np.linspace(-3, 3, 13)
    T, dT = tau_to_T(tau)
    assert np.all(T > 0)
    np.testing.assert_allclose(T_to_tau(T), tau, atol=1e-9)
    h = 1e-6
    np.testing.assert_allclose(dT, (tau_to_T(tau + h)[0] - tau_to_T(tau - h)[0]) / (2 * h), rtol=1e-6)


# --- flatness ----------------------------------------------------------------------------------
def test_flatness_hover_and_yaw():
    R, twr, w, _ = flat_forward(np.zeros((1, 3)), np.zeros((1, 3)), 0.0)
    np.testing.assert_allclose(R[0], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(twr, [1.0])
    np.testing.assert_allclose(w, 0.0, atol=1e-12)
    R, _, _, _ = flat_forward(np.zeros((1, 3)), np.zeros((1, 3)), 0.7)
    np.testing.assert_allclose(R[0], rot_z(0.7), atol=1e-12)


def test_flatness_constant_lateral_acceleration_gives_roll():
    ay = 5.0  # m/s^2 east
    R, twr, w, _ = flat_forward(np.array([[0.0, ay, 0.0]]), np.zeros((1, 3)), 0.0)
    roll, pitch = quat_to_roll_pitch(rotmat_to_quat(R))
    assert roll[0] == pytest.approx(np.arctan2(ay, GRAVITY_M_S2), abs=1e-12)  # roll right to go right
    assert pitch[0] == pytest.approx(0.0, abs=1e-12)
    assert twr[0] == pytest.approx(np.hypot(ay, GRAVITY_M_S2) / GRAVITY_M_S2)
    # accelerating forward pitches the nose down
    R, _, _, _ = flat_forward(np.array([[3.0, 0.0, 0.0]]), np.zeros((1, 3)), 0.0)
    _, pitch = quat_to_roll_pitch(rotmat_to_quat(R))
    assert pitch[0] == pytest.approx(-np.arctan2(3.0, GRAVITY_M_S2), abs=1e-12)


def test_flatness_body_rates_match_attitude_differences():
    rng = np.random.default_rng(2)
    c = rng.normal(size=(6, 3)) * np.array([1, 1, 2, 1.5, 0.8, 0.3])[:, None]
    yaw = 0.4
    ts = np.linspace(0.05, 0.95, 19)
    h = 1e-5

    def att(t):
        D = basis(t) @ c
        return flat_forward(D[:, 2], D[:, 3], yaw)

    R, _, w, _ = att(ts)
    dR = (att(ts + h)[0] - att(ts - h)[0]) / (2 * h)
    W = np.einsum("sji,sjk->sik", R, dR)  # R^T R' = [w]x
    w_fd = np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], axis=1)
    np.testing.assert_allclose(w, w_fd, atol=1e-6)


def test_flatness_adjoint():
    rng = np.random.default_rng(3)
    a, j = rng.normal(size=(7, 3)) * 4, rng.normal(size=(7, 3)) * 10
    gR, gt, gw = rng.normal(size=(7, 3, 3)), rng.normal(size=7), rng.normal(size=(7, 3))

    def L(a, j):
        R, twr, w, _ = flat_forward(a, j, 0.3)
        return np.sum(gR * R) + np.sum(gt * twr) + np.sum(gw * w)

    _, _, _, cache = flat_forward(a, j, 0.3)
    ga, gj = flat_backward(cache, gR, gt, gw)
    h = 1e-6
    for arr, g, which in ((a, ga, 0), (j, gj, 1)):
        num = np.zeros_like(arr)
        for idx in np.ndindex(arr.shape):
            ap, am = arr.copy(), arr.copy()
            ap[idx] += h
            am[idx] -= h
            num[idx] = (L(ap, j) - L(am, j)) / (2 * h) if which == 0 else (L(a, ap) - L(a, am)) / (2 * h)
        np.testing.assert_allclose(g, num, rtol=1e-5, atol=1e-6)


# --- total cost gradient -----------------------------------------------------------------------------
@pytest.mark.parametrize("gap_name,roll_deg", [("rectangle", 60.0), ("ellipse", -30.0)])
def test_total_cost_gradient_matches_finite_differences(hard, gap_name, roll_deg):
    gap = _gap(hard, gap_name)
    task = TaskSpec(p0=np.array([-2.0, 0.3, -2.2]), v0=np.array([0.3, 0.0, 0.0]), center=np.array([0.0, 0.0, -2.0]),
                    roll_rad=np.deg2rad(roll_deg), yaw_rad=0.2)
    prob = _Problem(task, gap, TrajOptConfig())
    rng = np.random.default_rng(4)
    x = prob.initial_guess(2.0, gap) + rng.normal(0.0, 0.02, size=prob.initial_guess(2.0, gap).shape)
    terms: dict = {}
    f, g = prob.fun(x, terms)
    assert terms["collision"] > 0 and terms["rate"] > 0  # the penalties under test are active
    num = np.zeros_like(x)
    for k in range(len(x)):
        h = 1e-6 * max(1.0, abs(x[k]))
        e = np.zeros_like(x)
        e[k] = h
        num[k] = (prob.fun(x + e)[0] - prob.fun(x - e)[0]) / (2 * h)
    M = prob.M
    groups = {"waypoints": slice(0, 3 * (M - 1)), "time": slice(3 * (M - 1), 4 * M - 3),
              "end": slice(4 * M - 3, len(x))}
    for name, sl in groups.items():
        err = np.max(np.abs(num[sl] - g[sl])) / np.max(np.abs(num[sl]))
        assert err < 1e-4, (name, err)


# --- exact geometry ----------------------------------------------------------------------------------
def test_section_clearance_agrees_with_reference(hard):
    rng = np.random.default_rng(5)
    for gap in hard.gaps:
        cg = []
        for _ in range(150):
            q = quat_from_euler(*rng.uniform(-1.6, 1.6, 3) * np.array([1.0, 0.3, 0.3]))
            p = np.array([rng.uniform(-0.25, 0.25), rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1)])
            cg.append(reference.corners_gap_frame(p, q, np.zeros(3), np.eye(3)))
        cg = np.array(cg)
        clr = section_clearance(cg, gap.polygon_m, gap.thickness_m)
        ref = np.array([reference.collides(c, gap.polygon_m, gap.thickness_m) for c in cg])
        assert np.array_equal(clr >= 0.0, ref), gap.name
        assert ref.any() and (~ref).any()


# --- solve ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def rolled_rectangle(hard):
    gap = _gap(hard, "rectangle")
    task = TaskSpec(p0=np.array([-2.0, 0.2, -2.1]), v0=np.array([0.2, 0.0, 0.0]), center=np.array([0.0, 0.0, -2.0]),
                    roll_rad=np.deg2rad(60.0), yaw_rad=0.0)
    return task, gap, solve(task, gap)


def test_solve_rolled_rectangle_replays_into_F1_with_roll_aligned(rolled_rectangle, tmp_path):
    task, gap, res = rolled_rectangle
    assert isinstance(res, SolveResult) and isinstance(res.trajectory, Trajectory)
    assert res.converged and res.max_violation_m == 0.0 and res.end_region == 2
    rep = replay_report(res, gap, task.center, task.R_wg)
    assert rep["ok"] and rep["collisions"] == 0 and rep["end_region"] == 2
    assert replay_ok(res, gap, task.center, task.R_wg)
    lo, hi = res.twr_range
    assert 0.56 <= lo and hi <= 2.8 and res.max_rate_rad_s <= 5.0
    # body roll at the wall crossing, modulo the box's 180 deg symmetry
    traj = res.trajectory
    ts = np.arange(0.0, traj.duration, 0.002)
    s = traj.sample(ts)
    xg = (s["p"] - task.center) @ task.R_wg[:, 0]
    k = int(np.argmax(xg >= 0.0))
    roll, _ = quat_to_roll_pitch(s["q"][k])
    d = (np.rad2deg(roll) - 60.0 + 90.0) % 180.0 - 90.0
    assert abs(d) < 25.0, np.rad2deg(roll)
    # trajectory sampling: start state, yaw faces the wall normal, quaternion matches R
    s0 = traj.sample([0.0])
    np.testing.assert_allclose(s0["p"][0], task.p0, atol=1e-9)
    np.testing.assert_allclose(s0["v"][0], task.v0, atol=1e-9)
    np.testing.assert_allclose(s0["a"][0], 0.0, atol=1e-9)
    np.testing.assert_allclose(quat_to_rotmat(s["q"][::50]), s["R"][::50], atol=1e-9)
    out = tmp_path / "sol.png"
    plot_solution(res, gap, task.center, task.R_wg, out)
    assert out.stat().st_size > 10_000


def test_replay_detects_collisions(rolled_rectangle):
    """The same trajectory through a gap rolled the other way must collide."""
    task, gap, res = rolled_rectangle
    other = TaskSpec(p0=task.p0, v0=task.v0, center=task.center, roll_rad=-task.roll_rad, yaw_rad=0.0)
    assert not replay_ok(res, gap, other.center, other.R_wg)


def test_solve_random_hard_tasks(hard):
    batch = TaskDistribution(hard).sample(np.random.default_rng(7), 4)
    for i in range(len(batch)):
        gap = hard.gaps[batch.gap_index[i]]
        res = solve(batch, gap, index=i)
        assert res.converged, (gap.name, np.rad2deg(batch.roll_rad[i]))
        assert replay_ok(res, gap, batch.center_m[i], batch.R_wg[i])


# --- re-planning: a moving start, warm starts, the rest of a plan ------------------------------------------
def test_shift_plan_samples_the_rest_of_the_plan(rolled_rectangle):
    from training.trajopt import shift_plan

    traj = rolled_rectangle[2].trajectory
    starts = np.concatenate([[0.0], np.cumsum(traj.durations)])
    for elapsed in (0.0, 0.5 * traj.durations[0], starts[1] + 0.3 * traj.durations[1]):
        rest = shift_plan(traj, elapsed)
        assert rest.n_pieces == traj.n_pieces - int(np.searchsorted(starts, elapsed, side="right") - 1)
        assert rest.duration == pytest.approx(traj.duration - elapsed, abs=1e-12)
        ts = np.linspace(0.0, rest.duration, 23)
        a, b = rest.sample(ts), traj.sample(ts + elapsed)
        for k in ("p", "v", "a", "j", "omega", "twr"):
            np.testing.assert_allclose(a[k], b[k], atol=1e-9, err_msg=k)
    # nearly at a waypoint: that piece is dropped, the next one extended back over the 10 ms left;
    # the waypoints, the end and the remaining duration stay exact
    rest = shift_plan(traj, starts[1] - 0.01, min_piece_s=0.05)
    assert rest.n_pieces == traj.n_pieces - 1
    assert rest.duration == pytest.approx(traj.duration - starts[1] + 0.01, abs=1e-12)
    np.testing.assert_allclose(rest.waypoints[1:], traj.waypoints[2:], atol=1e-9)
    ts = np.linspace(0.01, rest.duration, 9)
    np.testing.assert_allclose(rest.sample(ts)["p"], traj.sample(ts + starts[1] - 0.01)["p"], atol=1e-9)


def test_replanning_from_a_moving_state_with_a_warm_start(hard, rolled_rectangle):
    """A start with the acceleration it has (a0) and the rest of the earlier plan as the warm
    start: the new plan begins exactly in that state, passes the checks, and the warm start
    needs far fewer iterations than the cold guesses."""
    from training.trajopt import shift_plan

    task, gap, res = rolled_rectangle
    t = 0.4
    s = res.trajectory.sample(np.array([t]))
    moved = TaskSpec(p0=s["p"][0] + np.array([0.0, 0.02, -0.01]), v0=s["v"][0], center=task.center,
                     roll_rad=task.roll_rad, yaw_rad=task.yaw_rad, a0=s["a"][0])
    warm = shift_plan(res.trajectory, t)
    n_before = warm.n_pieces - 3
    hot = solve(moved, gap, warm_start=warm, n_before=n_before, nominal_speeds_m_s=())
    cold = solve(moved, gap, n_before=n_before)
    assert hot.converged and hot.tries == 1
    assert hot.iterations < cold.iterations
    h = hot.trajectory.sample(np.array([0.0]))
    np.testing.assert_allclose(h["p"][0], moved.p0, atol=1e-9)
    np.testing.assert_allclose(h["v"][0], moved.v0, atol=1e-9)
    np.testing.assert_allclose(h["a"][0], moved.a0, atol=1e-9)
    assert replay_ok(hot, gap, task.center, task.R_wg)
    with pytest.raises(ValueError, match="pieces"):
        solve(moved, gap, warm_start=warm, n_before=n_before + 1, nominal_speeds_m_s=())


def test_crossing_replan_problem_gradient_and_guess(hard, rolled_rectangle):
    """n_before = 0 (re-planning inside the crossing: the start is the pre-gap point): the cost's
    gradient still matches finite differences, and the nominal guess refuses (it needs a q_pre)."""
    from training.trajopt import shift_plan

    task, gap, res = rolled_rectangle
    starts = np.concatenate([[0.0], np.cumsum(res.trajectory.durations)])
    t = starts[2] + 0.3 * res.trajectory.durations[2]  # inside the first crossing piece
    warm = shift_plan(res.trajectory, t)
    assert warm.n_pieces == 3
    s = res.trajectory.sample(np.array([t]))
    moved = TaskSpec(p0=s["p"][0], v0=s["v"][0], center=task.center, roll_rad=task.roll_rad,
                     yaw_rad=task.yaw_rad, a0=s["a"][0])
    prob = _Problem(moved, gap, TrajOptConfig(n_before=0))
    x = prob.warm_guess(warm) + np.random.default_rng(2).normal(0.0, 0.01, size=prob.warm_guess(warm).shape)
    q = x[:3 * (prob.M - 1)].reshape(prob.M - 1, 3)  # a view: move q_post to 5 cm short of x_clear
    q[1] += (prob.x_clear - 0.05 - (q[1] - prob.center) @ prob.normal) * prob.normal
    terms: dict = {}
    f, g = prob.fun(x, terms)
    assert terms["end"] > 0  # the q_post penalty is active
    num = np.array([(prob.fun(x + e)[0] - prob.fun(x - e)[0]) / 2e-6 for e in np.eye(len(x)) * 1e-6])
    assert np.max(np.abs(num - g)) / np.max(np.abs(num)) < 1e-4
    with pytest.raises(ValueError, match="n_before >= 1"):
        prob.initial_guess(2.0, gap)
    hot = solve(moved, gap, warm_start=warm, n_before=0, nominal_speeds_m_s=())
    assert hot.converged and replay_ok(hot, gap, task.center, task.R_wg)


def test_world_box_penalty_gradient_and_check(hard, rolled_rectangle):
    """box_m: sample positions near the world's bounds are penalised (gradient checked) and a plan
    that leaves the bounds fails the exact checks."""
    from training.trajopt import _check

    task, gap, res = rolled_rectangle
    tight = (1.0, 1.5, 0.15, 0.1)  # behind, past, lateral, vertical (m): the start lies 2 m behind
    near = (2.1, 1.5, 0.4, 0.5)  # the start inside, within the 0.25 m margin behind: a mild penalty
    prob = _Problem(task, gap, TrajOptConfig(box_m=near))
    x = prob.initial_guess(2.0, gap)
    terms: dict = {}
    f, g = prob.fun(x, terms)
    assert terms["box"] > 0
    num = np.array([(prob.fun(x + e)[0] - prob.fun(x - e)[0]) / 2e-6 for e in np.eye(len(x)) * 1e-6])
    assert np.max(np.abs(num - g)) / np.max(np.abs(num)) < 1e-4
    assert _check(res.trajectory, gap, task.center, task.R_wg, TrajOptConfig())["ok"]
    out = _check(res.trajectory, gap, task.center, task.R_wg, TrajOptConfig(box_m=tight))
    assert not out["in_box"] and not out["ok"]
    assert _check(res.trajectory, gap, task.center, task.R_wg, TrajOptConfig(box_m=(4.5, 1.5, 2.5, 2.0)))["in_box"]
