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
