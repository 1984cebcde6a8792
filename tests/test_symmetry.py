"""training.symmetry: the mirror map agrees with the simulator, and the symmetry loss trains."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from gaprt.contract import N_GAP_POINTS, PROPRIO_DIM
from sim_bridge.env import GapVecEnv
from sim_bridge.rewards import RewardConfig
from training.networks import PointPolicy
from training.symmetry import ACTION_SIGN, PROPRIO_SIGN, mirror_action, mirror_loss, mirror_obs

from test_env import RECT, tasks_at  # tests/ is on sys.path (no package)

RECT_HALF_M = (0.22, 0.08)  # hard.toml's rectangle: 44 x 16 cm


def _gap_frame_points(env: GapVecEnv, pts_body: np.ndarray) -> np.ndarray:
    """Body-frame gap points [N, 32, 3] in each env's gap frame (normal, y^g, z^g)."""
    w = env.p[:, None, :] + np.einsum("nij,nkj->nki", env.R_wb, pts_body.astype(np.float64))
    return np.einsum("nji,nkj->nki", env.R_wg, w - env.center[:, None, :])


def test_mirror_maps_are_involutions():
    rng = np.random.default_rng(0)
    pts, pro, act = rng.normal(size=(5, 32, 3)), rng.normal(size=(5, PROPRIO_DIM)), rng.normal(size=(5, 4))
    p2, q2 = mirror_obs(*mirror_obs(pts, pro))
    assert np.allclose(p2, pts) and np.allclose(q2, pro) and np.allclose(mirror_action(mirror_action(act)), act)
    t_pts, t_pro = mirror_obs(torch.from_numpy(pts).float(), torch.from_numpy(pro).float())
    assert isinstance(t_pts, torch.Tensor) and torch.allclose(t_pro, torch.from_numpy(pro * PROPRIO_SIGN).float())
    assert list(ACTION_SIGN) == [1, -1, 1, -1]  # thrust and pitch rate keep their sign, roll and yaw rate flip


def test_mirrored_task_flies_as_the_mirror_image():
    """A rectangle task and its mirror image (world y -> -y: gap roll, lateral offset and velocity,
    body roll and yaw negated), flown with mirrored actions, give mirrored observations and equal
    rewards and outcomes at every step: the sign map matches the simulator's physics and frames."""
    # (without drag the accelerometer reads no body-x/y force, so its y sign goes unexercised here)
    pos, vel, roll, rpy = np.array([-1.2, 0.15, -0.1]), np.array([1.5, 0.4, 0.2]), 0.6, np.array([0.3, -0.1, 0.25])
    S = np.array([1.0, -1.0, 1.0])
    env = GapVecEnv(2, "hard", autoreset=False)
    plain = tasks_at([pos], vel_g=vel, gap_index=RECT, roll=roll, body_rpy=[rpy])
    mirrored = tasks_at([pos * S], vel_g=vel * S, gap_index=RECT, roll=-roll, body_rpy=[rpy * [-1.0, 1.0, -1.0]])
    both = plain.take(np.array([0, 0]))
    for k in ("roll_rad", "p0_m", "v0_m_s", "q0_wxyz"):
        getattr(both, k)[1] = getattr(mirrored, k)[0]
    obs, _ = env.reset(seed=0, options={"tasks": both})
    rng = np.random.default_rng(1)
    for step in range(40):
        a = np.clip(rng.normal(0.0, 0.4, size=4) + [0.1, 0.3, 0.2, -0.4], -1, 1)
        pts_m, pro_m = mirror_obs(obs["gap_points"][0], obs["proprio"][0])
        assert np.allclose(obs["proprio"][1], pro_m, atol=1e-5), step
        # the edge samples are not mirror images of each other, but mirrored points lie on the other gap's edge
        g = _gap_frame_points(env, np.stack([obs["gap_points"][0], pts_m]))
        yz = np.abs(g[1, :, 1:]) / RECT_HALF_M
        assert np.allclose(np.max(yz, axis=1), 1.0, atol=1e-4) and np.allclose(g[1, :, 0], g[0, :, 0], atol=1e-5)
        obs, rew, term, trunc, info = env.step(np.stack([a, mirror_action(a)]))
        # equal but for the visibility reward: the two edge samples can have one point fewer in view
        assert rew[0] == pytest.approx(rew[1], abs=RewardConfig().lambda_vis / N_GAP_POINTS + 1e-7)
        assert term[0] == term[1]
        if term[0]:
            break
    assert step > 10  # it flew for a while before any termination


def test_mirror_loss_is_zero_for_a_symmetric_policy_and_training_reduces_it():
    torch.manual_seed(0)
    actor = PointPolicy(point_widths=(8, 16), hidden=(32,))
    pts, pro = torch.randn(256, 32, 3), torch.randn(256, PROPRIO_DIM)

    class Symmetrised(torch.nn.Module):  # (pi(o) + M pi(M o)) / 2 is equivariant by construction
        def forward(self, p, q):
            return 0.5 * (actor(p, q) + mirror_action(actor(*mirror_obs(p, q))))

    assert mirror_loss(Symmetrised(), pts, pro).item() < 1e-10
    before = mirror_loss(actor, pts, pro).item()
    assert before > 1e-4
    opt = torch.optim.Adam(actor.parameters(), lr=3e-3)
    for _ in range(50):
        opt.zero_grad()
        mirror_loss(actor, pts, pro).backward()
        opt.step()
    assert mirror_loss(actor, pts, pro).item() < 0.1 * before
