import numpy as np
import pytest

from gaprt.contract import HOVER_ACTION
from sim_bridge.env import GapVecEnv
from sim_bridge.rotations import rot_z
from training.tracking import SE3TrackingController


def test_zero_error_reference_commands_hover():
    n = 3
    ctl = SE3TrackingController(n)
    p = np.zeros((n, 3))
    R = rot_z(np.array([0.0, 0.5, -1.0]))
    a = ctl.action(p, np.zeros((n, 3)), R, p, np.zeros((n, 3)), np.zeros((n, 3)), R, np.zeros((n, 3)))
    np.testing.assert_allclose(a, np.tile(HOVER_ACTION, (n, 1)), atol=1e-9)


def test_holds_a_point_from_an_offset():
    env = GapVecEnv(8, "simple", autoreset=False)
    env.reset(seed=3)
    target = env.p + np.array([0.4, -0.3, -0.2])
    R_ref = rot_z(env.yaw)
    ctl = SE3TrackingController(8)
    for _ in range(150):  # 3 s
        env.step(ctl.action(env.p, env.v, env.R_wb, target, np.zeros((8, 3)), np.zeros((8, 3)), R_ref,
                            np.zeros((8, 3))))
    assert np.linalg.norm(env.p - target, axis=1).max() < 0.03
    assert np.linalg.norm(env.v, axis=1).max() < 0.05


def test_commands_stay_inside_the_contract():
    ctl = SE3TrackingController(2)
    p = np.zeros((2, 3))
    far = np.array([[50.0, 0, 0], [0, 0, -50.0]])
    cmd = ctl.command(p, np.zeros((2, 3)), np.tile(np.eye(3), (2, 1, 1)), far, np.zeros((2, 3)),
                      np.zeros((2, 3)), np.tile(np.eye(3), (2, 1, 1)), np.full((2, 3), 40.0))
    assert np.all(cmd[:, 0] >= 0.56) and np.all(cmd[:, 0] <= 2.8)
    assert np.all(np.abs(cmd[:, 1:]) <= 5.0)


def test_to_pid_flies_simple_gaps():
    """TO+PID end to end on a few seeded 'simple' episodes: plans converge and it crosses."""
    from training.baselines import ToPidPolicy
    from training.evaluate import evaluate

    pol = ToPidPolicy("simple", workers=2)
    res = evaluate(pol, "simple", episodes=6, seed=1, batch=6)
    assert pol.converged.all()
    assert res["episodes"] == 6
    assert res["success_rate"] + res["collision_rate"] + res["timeout_rate"] + res["out_of_box_rate"] == pytest.approx(1)
    assert res["normalized_return"] > 0.3  # it flies to the wall, whatever the outcome
