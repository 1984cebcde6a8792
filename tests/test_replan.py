"""Receding-horizon TO-MPC baseline (training.replan): it re-plans from where the vehicle is."""
from __future__ import annotations

import numpy as np
import pytest

from gaprt.contract import GRAVITY_NED
from sim_bridge.env import EnvConfig, GapVecEnv
from training.evaluate import sample_episodes
from training.replan import ReplanPolicy


def test_replan_policy_plans_from_the_current_state_every_step():
    n, steps = 2, 12
    env = GapVecEnv(n, "simple", config=EnvConfig(informed_reset_prob=0.0), autoreset=False)
    obs, _ = env.reset(seed=3, options={"tasks": sample_episodes(env.gapset, n, 3)})
    pol = ReplanPolicy(env.gapset, workers=1, every=1)
    pol.reset(n)
    for k in range(steps):
        act = pol(obs, env)
        assert act.shape == (n, 4) and np.all(np.abs(act) <= 1.0)
        # the plan in use starts where the vehicle is now, with the acceleration its thrust gives
        a_now = np.einsum("nij,nj->ni", env.R_wb, env.accel_body) + GRAVITY_NED
        for i in range(n):
            if pol.age[i] == 1:  # re-planned this step
                s = pol.trajs[i].sample(np.array([0.0]))
                np.testing.assert_allclose(s["p"][0], env.p[i], atol=1e-9)
                np.testing.assert_allclose(s["v"][0], env.v[i], atol=1e-9)
                np.testing.assert_allclose(s["a"][0], a_now[i], atol=1e-9)
        obs, *_ = env.step(act)
    assert pol.stats["solves"] == n * steps  # far from the wall: every env, every step
    assert pol.stats["converged"] >= 0.8 * pol.stats["solves"]
    pol.close()


def test_replan_policy_rejects_a_zero_period():
    with pytest.raises(ValueError, match="every"):
        ReplanPolicy("simple", every=0)


def test_to_mpc_is_a_named_baseline_and_solve_needs_a_start():
    from sim_bridge.gapset import load_gapset
    from training.baselines import make_baseline
    from training.trajopt import TaskSpec, solve

    pol = make_baseline("to-mpc", "simple")
    assert isinstance(pol, ReplanPolicy) and pol.every == 1
    gap = load_gapset("simple").gaps[0]
    task = TaskSpec(p0=np.array([-2.0, 0.0, -2.0]), v0=np.zeros(3), center=np.array([0.0, 0.0, -2.0]),
                    roll_rad=0.0, yaw_rad=0.0)
    with pytest.raises(ValueError, match="nothing to start from"):
        solve(task, gap, nominal_speeds_m_s=())


def test_to_pid_box_plans_inside_the_world_box():
    from training.baselines import make_baseline

    pol = make_baseline("to-pid-box", "simple")
    assert pol.stay_in_box and not make_baseline("to-pid", "simple").stay_in_box
