"""The differentiable copy of the physics flies what the simulator flies, and has useful gradients."""
import numpy as np
import pytest
import torch

from sim_bridge.env import EnvConfig, GapVecEnv
from training.diffsim import DiffWorld


def _env(n=64, seed=3, gaps="hard"):
    env = GapVecEnv(n, gaps, config=EnvConfig(informed_reset_prob=0.0), autoreset=False)
    obs, _ = env.reset(seed=seed)
    return env, obs


def _flown_actions(policy, obs, rng):
    """The shipped teacher's actions plus noise: some episodes pass, some collide, some saturate."""
    return policy(obs)[0] + rng.normal(0.0, 0.1, (len(obs["proprio"]), 4))


def test_trajectories_observations_and_collisions_match_the_kernel():
    from gaprt.policy import OnnxPolicy

    policy = OnnxPolicy("models/point_hard.onnx", threads=1)
    env, obs = _env()
    world = DiffWorld(env)
    s, acc, last = world.initial, world.accel_body0, world.last_action0
    rng = np.random.default_rng(0)
    first_np = np.full(env.num_envs, -1)
    first_t = np.full(env.num_envs, -1)
    ended = np.zeros(env.num_envs, dtype=bool)  # the kernel freezes an episode that ended
    end_step = np.full(env.num_envs, 10**6)
    for t in range(60):
        pts, pro = world.observe(s, acc, last)
        alive = ~ended
        np.testing.assert_allclose(pts.numpy()[alive], obs["gap_points"][alive], atol=2e-6)
        np.testing.assert_allclose(pro.numpy()[alive], obs["proprio"][alive], atol=2e-6)
        a = _flown_actions(policy, obs, rng)
        cmd = world.command(torch.from_numpy(a))
        for _ in range(world.n_sub):
            s = world.substep(s, cmd[:, 0], cmd[:, 1:])
            clear, _ = world.clearance(s)
            hit = (clear <= 0).numpy() & (first_t < 0)
            first_t[hit] = t
        acc, last = world.accel_body(s), torch.from_numpy(np.clip(a, -1, 1))
        obs, _, term, trunc, _ = env.step(a)
        first_np[env.collided & (first_np < 0)] = t
        alive = ~ended & ~env.collided  # the kernel stops a colliding episode at the physics step of contact
        for name in ("p", "v", "q", "w", "f"):
            np.testing.assert_allclose(getattr(s, name).numpy()[alive], getattr(env, name)[alive], atol=1e-9, err_msg=name)
        end_step[(term | trunc) & ~ended] = t
        ended |= term | trunc
        env.freeze(term | trunc)
    assert (first_np >= 0).sum() >= 5, "the test should see collisions"
    # a collision ends the episode in the kernel; the copy flies on, so compare the first ones
    np.testing.assert_array_equal(first_t[first_np >= 0], first_np[first_np >= 0])
    other = first_np < 0
    assert np.all((first_t[other] < 0) | (first_t[other] > end_step[other]))


def test_ghost_wall_flies_on_and_keeps_the_minimum_clearance_the_copy_computes():
    """With ``ghost_wall`` the kernel flies on through the wall as the copy does (no episode ends in
    a collision), and its per-episode minimum clearance over the physics steps is the copy's."""
    from gaprt.policy import OnnxPolicy
    from sim_bridge.env import COLLISION, SUCCESS

    policy = OnnxPolicy("models/point_hard.onnx", threads=1)
    env = GapVecEnv(64, "hard", config=EnvConfig(informed_reset_prob=0.0, ghost_wall=True), autoreset=False)
    obs, _ = env.reset(seed=3)
    world = DiffWorld(env)
    s = world.initial
    rng = np.random.default_rng(0)
    ended = np.zeros(env.num_envs, dtype=bool)
    low = np.full(env.num_envs, np.inf)
    outcome = np.zeros(env.num_envs, dtype=np.int64)
    for t in range(60):
        a = _flown_actions(policy, obs, rng)
        cmd = world.command(torch.from_numpy(a))
        for _ in range(world.n_sub):
            s = world.substep(s, cmd[:, 0], cmd[:, 1:])
            low = np.where(ended, low, np.minimum(low, world.clearance(s)[0].numpy()))
        obs, _, term, trunc, info = env.step(a)
        alive = ~ended
        for name in ("p", "v", "q", "w"):
            np.testing.assert_allclose(getattr(s, name).numpy()[alive], getattr(env, name)[alive], atol=1e-9, err_msg=name)
        seen = alive & (low < 1e29)
        np.testing.assert_allclose(env.min_clearance[seen], low[seen], atol=1e-9)
        assert not env.collided.any()
        outcome[(term | trunc) & alive] = info["outcome"][(term | trunc) & alive]
        ended |= term | trunc
        env.freeze(term | trunc)
    assert not (outcome == COLLISION).any()
    touched = env.min_clearance <= 0.0
    assert touched.sum() >= 5 and (outcome[touched] == SUCCESS).sum() >= 1, "some fly on through the wall"
    assert (~touched & (outcome == SUCCESS)).sum() >= 5


def test_clearance_is_the_distance_to_the_nearest_edge_at_the_gap_centre():
    """A level body at the centre of the hard rectangle (44 x 16 cm, roll 0) clears its long
    edges by (16 - 10) / 2 = 3 cm and the short ones by (44 - 30) / 2 = 7 cm: 3 cm."""
    from sim_bridge.gapset import load_gapset
    from sim_bridge.tasks import TaskDistribution

    gs = load_gapset("hard")
    tasks = TaskDistribution(gs).sample(np.random.default_rng(0), 4)
    tasks.gap_index[:] = gs.names.index("rectangle")
    tasks.roll_rad[:] = 0.0
    tasks.yaw_rad[:] = 0.0
    env = GapVecEnv(4, gs, config=EnvConfig(informed_reset_prob=0.0), autoreset=False)
    env.reset(options={"tasks": tasks})
    world = DiffWorld(env)
    s = world.initial
    s.p = world.center.clone()
    s.q = torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 4, dtype=torch.float64)
    clear, xc = world.clearance(s)
    np.testing.assert_allclose(clear.numpy(), 0.03, atol=1e-9)
    np.testing.assert_allclose(xc.numpy(), 0.0, atol=1e-9)
    s.p = world.center + 5.0 * world.R_wg[:, :, 0]  # 5 m behind the wall: nothing in the slab
    assert torch.isinf(world.clearance(s)[0]).all()


def test_gradient_of_the_clearance_reaches_the_first_action():
    env, obs = _env(n=32, seed=5)
    world = DiffWorld(env)
    a0 = torch.zeros(32, 4, dtype=torch.float64, requires_grad=True)
    s = world.initial
    total = torch.zeros((), dtype=torch.float64)
    for t in range(50):
        a = a0 if t == 0 else torch.zeros(32, 4, dtype=torch.float64)
        a = a + torch.tensor([-0.45, 0.0, 0.0, 0.0], dtype=torch.float64)
        cmd = world.command(a)
        for _ in range(world.n_sub):
            s = world.substep(s, cmd[:, 0], cmd[:, 1:])
        total = total + s.p.square().sum()
    total.backward()
    g = a0.grad
    assert torch.isfinite(g).all() and g.abs().sum() > 0


def test_no_gradient_flows_from_an_episode_into_another():
    env, _ = _env(n=4, seed=7)
    world = DiffWorld(env)
    a0 = torch.zeros(4, 4, dtype=torch.float64, requires_grad=True)
    cmd = world.command(a0)
    s = world.initial
    for _ in range(world.n_sub * 10):
        s = world.substep(s, cmd[:, 0], cmd[:, 1:])
    s.p[0].sum().backward()
    assert a0.grad[0].abs().sum() > 0
    assert a0.grad[1:].abs().sum() == pytest.approx(0.0)
