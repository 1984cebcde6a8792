"""The batched environment: spaces, seeding, same-step autoreset, terminations, success,
reward terms, the normalised return, sensor noise and latency, informed reset."""
from __future__ import annotations

import numpy as np
import pytest

from gaprt.contract import (
    ACTION_DIM,
    GRAVITY_M_S2,
    HOVER_ACTION,
    N_GAP_POINTS,
    PROPRIO_DIM,
    PROPRIO_SLICES,
    command_to_action,
)
from sim_bridge.env import (
    COLLISION,
    OUT_OF_BOX,
    SUCCESS,
    TIMEOUT,
    EnvConfig,
    GapVecEnv,
    NoiseConfig,
)
from sim_bridge.gapset import GapSet, load_gapset
from sim_bridge.informed_reset import StateBank
from sim_bridge.rewards import TERMS, RewardConfig, compute_terms, ideal_task_return
from sim_bridge.rotations import quat_from_euler
from sim_bridge.tasks import TaskBatch, gap_rotation

HARD = load_gapset("hard")
CENTER = np.array([0.0, 0.0, -2.0])
RECT = HARD.names.index("rectangle")
T = {name: i for i, name in enumerate(TERMS)}


def tasks_at(pos_g, vel_g=None, gap_index=RECT, roll=0.0, yaw=0.0, body_rpy=None):
    """Tasks with the body at ``pos_g`` [n, 3] in the gap frame (rolled gap), moving at
    ``vel_g`` (gap frame), attitude ZYX ``body_rpy`` [n, 3] in the world (default level,
    facing the wall)."""
    pos_g = np.atleast_2d(np.asarray(pos_g, dtype=np.float64))
    n = len(pos_g)
    vel_g = np.zeros((n, 3)) if vel_g is None else np.broadcast_to(np.asarray(vel_g, dtype=np.float64), (n, 3))
    roll_a = np.full(n, roll, dtype=np.float64)
    yaw_a = np.full(n, yaw, dtype=np.float64)
    R = gap_rotation(yaw_a, roll_a)
    c = np.tile(CENTER, (n, 1))
    if body_rpy is None:
        body_rpy = np.stack([np.zeros(n), np.zeros(n), yaw_a], axis=1)
    body_rpy = np.broadcast_to(np.asarray(body_rpy, dtype=np.float64), (n, 3))
    return TaskBatch(gap_index=np.full(n, gap_index, dtype=np.int64), roll_rad=roll_a, yaw_rad=yaw_a, center_m=c,
                     p0_m=c + np.einsum("nij,nj->ni", R, pos_g), v0_m_s=np.einsum("nij,nj->ni", R, vel_g),
                     q0_wxyz=quat_from_euler(body_rpy[:, 0], body_rpy[:, 1], body_rpy[:, 2]),
                     subspace=np.full(n, -1, dtype=np.int64))


def hover(n):
    return np.tile(HOVER_ACTION, (n, 1))


def _obs_equal(a, b):
    return all(np.array_equal(a[k], b[k]) for k in a)


# --- spaces ------------------------------------------------------------------------------------
def test_observation_and_action_spaces():
    n = 3
    env = GapVecEnv(n, "hard")
    obs, info = env.reset(seed=0)
    assert set(obs) == {"gap_points", "proprio"}
    assert obs["gap_points"].shape == (n, N_GAP_POINTS, 3) and obs["gap_points"].dtype == np.float32
    assert obs["proprio"].shape == (n, PROPRIO_DIM) and obs["proprio"].dtype == np.float32
    assert env.observation_space.contains(obs)
    for i in range(n):
        assert env.single_observation_space.contains({k: v[i] for k, v in obs.items()})
    assert env.action_space.shape == (n, ACTION_DIM) and env.single_action_space.shape == (ACTION_DIM,)
    assert env.action_space.dtype == np.float32
    assert np.all(env.single_action_space.low == -1) and np.all(env.single_action_space.high == 1)
    assert env.metadata["autoreset_mode"] == "same_step"
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    assert r.shape == (n,) and r.dtype == np.float32
    assert term.shape == (n,) and term.dtype == bool
    assert trunc.shape == (n,) and trunc.dtype == bool
    assert info["outcome"].shape == (n,)
    assert env.privileged().shape == (n, GapVecEnv.PRIVILEGED_DIM)


def test_reset_obs_content():
    """At reset the proprio holds the hover action, [0, 0, -g] and the start velocity."""
    env = GapVecEnv(2, "hard")
    obs, _ = env.reset(seed=0, options={"tasks": tasks_at([[-2.0, 0.0, 0.0], [-1.5, 0.3, 0.1]],
                                                          vel_g=[0.5, 0.0, 0.0])})
    pro = obs["proprio"]
    assert np.allclose(pro[:, PROPRIO_SLICES["last_action"]], HOVER_ACTION, atol=1e-7)
    assert np.allclose(pro[:, PROPRIO_SLICES["accelerometer"]], [0, 0, -GRAVITY_M_S2], atol=1e-5)
    assert np.allclose(pro[:, PROPRIO_SLICES["velocity_body"]], [0.5, 0, 0], atol=1e-6)
    # gap points in body FRD: in front of the body, at the distance of the wall
    assert np.allclose(obs["gap_points"][0, :, 0], 2.0, atol=1e-6)
    assert np.allclose(obs["gap_points"][1, :, 0], 1.5, atol=1e-6)


def test_bad_actions_refused():
    env = GapVecEnv(2, "hard")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.full((2, 4), np.nan))


# --- seeding --------------------------------------------------------------------------------------
def _rollout(seed, steps=20, n=4, cfg=None, action_seed=123):
    env = GapVecEnv(n, "hard", config=cfg)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(action_seed)
    out_obs, out_r, tasks = [obs], [], [(env.gap_index.copy(), env.roll.copy())]
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, (n, 4)))
        out_obs.append(obs)
        out_r.append(r)
        tasks.append((env.gap_index.copy(), env.roll.copy()))
    return out_obs, out_r, tasks


def test_same_seed_reproduces():
    o1, r1, _ = _rollout(7)
    o2, r2, _ = _rollout(7)
    assert all(_obs_equal(a, b) for a, b in zip(o1, o2))
    assert all(np.array_equal(a, b) for a, b in zip(r1, r2))


def test_different_seeds_differ():
    o1, r1, _ = _rollout(7)
    o2, r2, _ = _rollout(8)
    assert not _obs_equal(o1[0], o2[0])
    assert not all(np.array_equal(a, b) for a, b in zip(r1, r2))


# --- same-step autoreset ----------------------------------------------------------------------------
def test_autoreset_on_time_limit():
    n = 3
    env = GapVecEnv(n, "hard", config=EnvConfig(max_episode_steps=3))
    obs, _ = env.reset(seed=5)
    prev = obs
    for k in range(1, 3):
        prev, r, term, trunc, info = env.step(hover(n))
        assert not term.any() and not trunc.any() and "_final" not in info
        assert np.all(env.steps == k)
    first_tasks = env.p.copy()
    obs, r, term, trunc, info = env.step(hover(n))
    assert np.all(trunc) and not term.any()
    assert np.all(info["_final"])
    assert np.all(info["outcome"] == TIMEOUT)
    assert np.all(info["episode"]["length"] == 3)
    assert np.all(info["episode"]["outcome"] == TIMEOUT)
    final = info["final_obs"]
    assert set(final) == set(obs)
    for k in obs:
        assert final[k].shape == obs[k].shape
        for i in range(n):
            assert not np.array_equal(final[k][i], obs[k][i])  # new episode's first obs
    # the final obs continues the old episode (close to the previous step's), the returned
    # obs is the new episode's first: the steps restart and the state is a fresh start
    assert np.allclose(final["gap_points"], prev["gap_points"], atol=0.1)
    assert np.all(env.steps == 0)
    assert not np.allclose(env.p, first_tasks)
    # next step: step 1 of the new episode
    obs, r, term, trunc, info = env.step(hover(n))
    assert np.all(env.steps == 1) and "_final" not in info


def test_autoreset_single_env_out_of_box_and_final_obs_matches_no_autoreset():
    """Env 0 flies out of the box sideways on the first step; envs 1, 2 go on."""
    pos = [[-2.0, 2.48, 0.0], [-2.0, 0.0, 0.0], [-1.8, 0.2, 0.0]]
    vel = [[0.0, 2.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    tasks = tasks_at(pos, vel_g=vel)
    action = np.tile(command_to_action(np.array([1.0, 0.3, 0.0, 0.0])), (3, 1))

    ref = GapVecEnv(3, "hard", autoreset=False)
    ref.reset(seed=11, options={"tasks": tasks})
    ref_obs, *_ = ref.step(action)

    env = GapVecEnv(3, "hard")
    env.reset(seed=11, options={"tasks": tasks})
    obs, r, term, trunc, info = env.step(action)
    assert term.tolist() == [True, False, False] and not trunc.any()
    assert info["outcome"].tolist() == [OUT_OF_BOX, 0, 0]
    assert info["_final"].tolist() == [True, False, False]
    assert info["episode"]["length"].tolist() == [1, 0, 0]
    # final_obs of env 0 is exactly what the env without autoreset observes
    for k in obs:
        assert np.array_equal(info["final_obs"][k][0], ref_obs[k][0])
        # the others are not reset: same as the non-autoreset env
        assert np.array_equal(obs[k][1:], ref_obs[k][1:])
        assert not np.array_equal(obs[k][0], ref_obs[k][0])
    la = PROPRIO_SLICES["last_action"]
    assert np.allclose(info["final_obs"]["proprio"][0, la], action[0], atol=1e-7)
    assert np.allclose(obs["proprio"][0, la], HOVER_ACTION, atol=1e-7)  # new episode
    vb = PROPRIO_SLICES["velocity_body"]
    assert info["final_obs"]["proprio"][0, vb][1] > 1.5  # still flying sideways
    assert env.steps.tolist() == [0, 1, 1]
    # the new episode's first obs is the one a reset of that env gives
    assert np.array_equal(obs["proprio"][0], env._observe(np.array([0]))["proprio"][0])


# --- truncation vs termination ---------------------------------------------------------------------
def test_timeout_truncates_only():
    env = GapVecEnv(2, "hard", config=EnvConfig(max_episode_steps=5))
    env.reset(seed=0, options={"tasks": tasks_at([[-2.0, 0, 0], [-2.5, 0.2, 0]])})
    for _ in range(4):
        _, _, term, trunc, _ = env.step(hover(2))
    _, _, term, trunc, info = env.step(hover(2))
    assert trunc.all() and not term.any()
    assert np.all(info["outcome"] == TIMEOUT)
    # hovering in place earns nothing of the task
    assert np.allclose(info["episode"]["normalized_return"], 0.0, atol=1e-9)


def _collider_env(max_steps=250):
    # off the gap laterally, 0.3 m in front of the wall, flying at it at 3 m/s
    env = GapVecEnv(1, "hard", config=EnvConfig(max_episode_steps=max_steps))
    env.reset(seed=0, options={"tasks": tasks_at([[-0.3, 0.5, 0.0]], vel_g=[3.0, 0.0, 0.0])})
    return env


def test_collision_terminates_only():
    env = _collider_env()
    for k in range(1, 10):
        _, r, term, trunc, info = env.step(hover(1))
        if term[0]:
            break
    assert term[0] and not trunc[0]
    assert info["outcome"][0] == COLLISION
    assert info["episode"]["terms"]["collision"][0] == pytest.approx(-1.0)
    assert r[0] < -0.5
    n_hit = k
    # collision on the very step the time limit runs out: termination wins
    env = _collider_env(max_steps=n_hit)
    for _ in range(n_hit):
        _, _, term, trunc, info = env.step(hover(1))
    assert term[0] and not trunc[0] and info["outcome"][0] == COLLISION


# --- success ----------------------------------------------------------------------------------------
def test_success_through_gap():
    """Level, aligned, just before the wall (nose 5 cm in front of the slab), through the
    hard rectangle at 2 m/s with the hover action (no drag: straight, level flight)."""
    env = GapVecEnv(1, "hard", autoreset=False)
    env.reset(seed=0, options={"tasks": tasks_at([[-0.25, 0.0, 0.0]], vel_g=[2.0, 0.0, 0.0])})
    rewards = []
    for k in range(1, 20):
        _, r, term, trunc, info = env.step(hover(1))
        rewards.append(r[0])
        if term[0] or trunc[0]:
            break
    assert term[0] and not trunc[0]
    assert info["outcome"][0] == SUCCESS
    assert k <= 15  # 0.45 m at 4 cm per step
    ep = info["episode"]
    assert ep["terms"]["traverse"][0] > 0
    assert ep["terms"]["traverse"][0] == pytest.approx(10.0 * 0.40, abs=0.41)
    assert ep["terms"]["collision"][0] == 0.0
    assert max(rewards) > 0.3  # a traversing step earns 10 * 0.04 m
    assert ep["normalized_return"][0] == pytest.approx(1.0, abs=0.05)


def test_success_through_rolled_gap_with_rolled_body():
    """Hard rectangle rolled 90° (16 cm wide, 44 cm tall): the body rolled 90° too, with the
    collective at the contract's minimum and zero rates, coasts through at 6 m/s before the
    sideways thrust (< 1 g: 3 cm clearance) and gravity (7 cm clearance) move it far:
    0.41 m take ~0.07 s, drift < g (0.07 s)^2 / 2 = 2.4 cm."""
    roll = np.pi / 2
    env = GapVecEnv(1, "hard", autoreset=False)
    env.reset(seed=0, options={"tasks": tasks_at([[-0.21, 0.0, 0.0]], vel_g=[6.0, 0.0, 0.0], roll=roll,
                                                 body_rpy=[[roll, 0.0, 0.0]])})
    a = command_to_action(np.array([[0.56, 0.0, 0.0, 0.0]]))
    for _ in range(10):
        _, _, term, trunc, info = env.step(a)
        if term[0]:
            break
    assert info["outcome"][0] == SUCCESS


# --- reward terms --------------------------------------------------------------------------------
def _terms(**kw):
    n = 1
    base = dict(xg=np.array([-1.0]), xg_prev=np.array([-1.0]), dist=np.array([1.0]), dist_prev=np.array([1.0]),
                action=hover(n), action_prev=hover(n), hover_action=HOVER_ACTION, speed=np.array([1.0]),
                n_visible=np.array([16]), n_points=N_GAP_POINTS, nu_x=np.array([[1.0, 0, 0]]),
                nu_g=np.array([[1.0, 0, 0]]), n_g=np.array([[1.0, 0, 0]]), collided=np.array([False]))
    cfg = kw.pop("cfg", RewardConfig())
    for k, v in kw.items():
        base[k] = np.atleast_1d(np.asarray(v)) if k not in ("n_points",) else v
        if k in ("action", "action_prev", "nu_x", "nu_g", "n_g", "nu_y", "gap_axis"):
            base[k] = np.atleast_2d(np.asarray(v, dtype=np.float64))
    return compute_terms(cfg, **base)[0]


def test_reward_traverse_positive_moving_forward_in_zone():
    t = _terms(xg=0.02, xg_prev=-0.02, dist=0.02, dist_prev=0.02)
    assert t[T["traverse"]] == pytest.approx(10.0 * 0.04)
    assert t[T["shaping"]] == 0.0  # shaping is off in the zone
    # backwards: negative; outside the zone radius or colliding: nothing
    assert _terms(xg=-0.02, xg_prev=0.02, dist=0.02, dist_prev=0.02)[T["traverse"]] < 0
    assert _terms(xg=0.02, xg_prev=-0.02, dist=0.6, dist_prev=0.6)[T["traverse"]] == 0.0
    t = _terms(xg=0.02, xg_prev=-0.02, dist=0.02, dist_prev=0.02, collided=True)
    assert t[T["traverse"]] == 0.0 and t[T["collision"]] == pytest.approx(-1.0)
    # outside the zone: no traverse reward
    assert _terms(xg=-0.5, xg_prev=-0.54, dist=0.5, dist_prev=0.54)[T["traverse"]] == 0.0


def test_reward_shaping_positive_when_approaching():
    assert _terms(xg=-1.0, xg_prev=-1.04, dist=1.0, dist_prev=1.04)[T["shaping"]] == pytest.approx(0.04)
    assert _terms(xg=-1.04, xg_prev=-1.0, dist=1.04, dist_prev=1.0)[T["shaping"]] < 0


def test_reward_jerk_penalty():
    assert _terms()[T["jerk"]] == 0.0  # hovering is free
    a = HOVER_ACTION + np.array([0.2, 0.1, 0.0, -0.1])
    assert _terms(action=a, action_prev=a)[T["jerk"]] < 0  # magnitude term alone
    assert _terms(action=HOVER_ACTION, action_prev=a)[T["jerk"]] < 0  # variation term alone
    both = _terms(action=a, action_prev=HOVER_ACTION)[T["jerk"]]
    cfg = RewardConfig()
    d = np.linalg.norm(a - HOVER_ACTION)
    assert both == pytest.approx(-(cfg.lambda_mag + cfg.lambda_var) * d)


def test_reward_aggressive():
    cfg = RewardConfig()
    assert _terms(speed=cfg.v_max_m_s - 0.5)[T["aggressive"]] == 0.0
    assert _terms(speed=0.0)[T["aggressive"]] == 0.0
    assert _terms(speed=cfg.v_max_m_s)[T["aggressive"]] == 0.0
    assert _terms(speed=cfg.v_max_m_s + 0.5)[T["aggressive"]] < 0
    assert _terms(speed=cfg.v_max_m_s + 1.0)[T["aggressive"]] < _terms(speed=cfg.v_max_m_s + 0.5)[T["aggressive"]]
    assert np.isfinite(_terms(speed=1e6)[T["aggressive"]])


def test_reward_awareness():
    few = _terms(n_visible=4)[T["awareness"]]
    many = _terms(n_visible=32)[T["awareness"]]
    assert many > few
    assert many == pytest.approx(RewardConfig().lambda_vis)  # all in view, heading at the gap
    c, s = np.cos(0.5), np.sin(0.5)
    misaligned = _terms(n_visible=32, nu_x=[c, s, 0.0])[T["awareness"]]
    assert misaligned < many
    # in the zone: the alignment with the normal
    aligned_zone = _terms(xg=0.0, xg_prev=-0.04, dist=0.0, dist_prev=0.04)[T["awareness"]]
    tilted_zone = _terms(xg=0.0, xg_prev=-0.04, dist=0.0, dist_prev=0.04, nu_x=[c, s, 0.0])[T["awareness"]]
    assert aligned_zone == 0.0 and tilted_zone < 0
    # switched off for the ablation
    assert _terms(n_visible=32, cfg=RewardConfig(awareness=False))[T["awareness"]] == 0.0


def test_reward_collision_term():
    assert _terms(collided=True)[T["collision"]] == pytest.approx(-1.0)
    assert _terms(collided=False)[T["collision"]] == 0.0


# --- normalised return ---------------------------------------------------------------------------
def test_ideal_accounting_normalised_return_is_one():
    """A straight flight along the normal through the gap centre, in fine steps, from
    distance D: the task terms sum to ideal_task_return."""
    cfg = RewardConfig()
    l = cfg.zone_half_length_m
    for D in (0.5, 1.0, 2.7):
        xs = np.linspace(-D, l + 1e-4, 20001)  # ends just past the zone, as a success does
        xg, xg_prev = xs[1:], xs[:-1]
        n = len(xg)
        t = compute_terms(cfg, xg, xg_prev, np.abs(xg), np.abs(xg_prev), hover(n), hover(n), HOVER_ACTION,
                          np.full(n, 2.0), np.zeros(n), N_GAP_POINTS, np.tile([1.0, 0, 0], (n, 1)),
                          np.tile([1.0, 0, 0], (n, 1)), np.tile([1.0, 0, 0], (n, 1)), np.zeros(n, bool))
        task = t[:, T["traverse"]].sum() + t[:, T["shaping"]].sum()
        ideal = float(ideal_task_return(cfg, D))
        assert ideal == pytest.approx(cfg.w_shaping * (D - l) + cfg.w_traverse * 2 * l)
        assert task / ideal == pytest.approx(1.0, abs=2e-3)
    # hovering in place: 0
    n = 50
    x = np.full(n, -1.5)
    t = compute_terms(cfg, x, x, np.abs(x), np.abs(x), hover(n), hover(n), HOVER_ACTION, np.zeros(n),
                      np.zeros(n), N_GAP_POINTS, np.tile([1.0, 0, 0], (n, 1)), np.tile([1.0, 0, 0], (n, 1)),
                      np.tile([1.0, 0, 0], (n, 1)), np.zeros(n, bool))
    assert (t[:, T["traverse"]].sum() + t[:, T["shaping"]].sum()) / ideal_task_return(cfg, 1.5) == 0.0


@pytest.mark.parametrize("D", [1.0, 2.0])
def test_straight_flight_in_env_normalised_return_about_one(D):
    env = GapVecEnv(1, "hard", autoreset=False)
    env.reset(seed=0, options={"tasks": tasks_at([[-D, 0.0, 0.0]], vel_g=[2.0, 0.0, 0.0])})
    for _ in range(100):
        _, _, term, trunc, info = env.step(hover(1))
        if term[0] or trunc[0]:
            break
    assert info["outcome"][0] == SUCCESS
    assert info["episode"]["normalized_return"][0] == pytest.approx(1.0, abs=0.05)


def test_hover_in_place_normalised_return_zero():
    env = GapVecEnv(2, "hard", config=EnvConfig(max_episode_steps=20))
    env.reset(seed=0, options={"tasks": tasks_at([[-2.0, 0.0, 0.0], [-1.6, -0.4, 0.3]])})
    for _ in range(20):
        _, _, term, trunc, info = env.step(hover(2))
    assert trunc.all()
    assert np.allclose(info["episode"]["normalized_return"], 0.0, atol=1e-9)
    assert np.allclose(info["episode"]["terms"]["jerk"], 0.0)


# --- noise and latency -----------------------------------------------------------------------------
NOISE = NoiseConfig(gap_points_m=0.01, attitude_rad=0.01, velocity_m_s=0.05, accel_m_s2=0.1)


def test_noise_changes_obs_not_tasks():
    cfg_clean = EnvConfig(max_episode_steps=4)
    cfg_noisy = EnvConfig(max_episode_steps=4, noise=NOISE)
    o1, r1, t1 = _rollout(3, steps=13, cfg=cfg_clean, action_seed=5)
    o2, r2, t2 = _rollout(3, steps=13, cfg=cfg_noisy, action_seed=5)
    # several resets happened (every 4 steps); the task sequence is the same
    for (g1, ro1), (g2, ro2) in zip(t1, t2):
        assert np.array_equal(g1, g2) and np.array_equal(ro1, ro2)
    assert not np.array_equal(t1[0][1], t1[-1][1])  # the tasks did change over the resets
    # the observations differ, by about the noise level
    for a, b in zip(o1, o2):
        assert not np.array_equal(a["gap_points"], b["gap_points"])
        assert not np.array_equal(a["proprio"], b["proprio"])
        assert np.abs(a["gap_points"] - b["gap_points"]).max() < 0.1
        # ... and the noisy run also carries the clean readings, equal to the noise-free run's
        assert "proprio_clean" not in a
        np.testing.assert_array_equal(b["gap_points_clean"], a["gap_points"])
        np.testing.assert_array_equal(b["proprio_clean"], a["proprio"])
    # the dynamics and rewards do not see the noise
    assert all(np.array_equal(a, b) for a, b in zip(r1, r2))


def test_latency_delays_proprio_by_two_steps():
    n, steps = 3, 12
    clean = GapVecEnv(n, "hard")
    late = GapVecEnv(n, "hard", config=EnvConfig(noise=NoiseConfig(latency_steps=(2, 2))))
    oc, _ = clean.reset(seed=9)
    ol, _ = late.reset(seed=9)
    assert np.array_equal(clean.p, late.p)
    assert np.all(late.latency == 2)
    clean_hist = [oc]
    late_hist = [ol]
    rng = np.random.default_rng(0)
    for _ in range(steps):
        a = np.clip(HOVER_ACTION + rng.normal(0, 0.1, (n, 4)), -1, 1)
        oc, rc, tc, trc, _ = clean.step(a)
        ol, rl, tl, trl, _ = late.step(a)
        assert not (tc.any() or trc.any() or tl.any() or trl.any())
        assert np.array_equal(rc, rl)  # the same flight
        clean_hist.append(oc)
        late_hist.append(ol)
    assert np.array_equal(late_hist[0]["proprio"], clean_hist[0]["proprio"])
    sensors = np.ones(PROPRIO_DIM, bool)
    sensors[PROPRIO_SLICES["last_action"]] = False
    for t in range(1, steps + 1):
        src = max(t - 2, 0)
        # the sensors read two steps late; the last action is the one just sent, as in `gaprt fly`
        assert np.array_equal(late_hist[t]["proprio"][:, sensors], clean_hist[src]["proprio"][:, sensors]), t
        assert np.array_equal(late_hist[t]["proprio"][:, ~sensors], clean_hist[t]["proprio"][:, ~sensors]), t
        assert np.array_equal(late_hist[t]["gap_points"], clean_hist[src]["gap_points"]), t
        if t >= 3:
            assert not np.array_equal(late_hist[t]["proprio"][:, sensors], clean_hist[t]["proprio"][:, sensors])
            assert not np.array_equal(late_hist[t]["proprio"][:, ~sensors], clean_hist[src]["proprio"][:, ~sensors])


def test_latency_delays_the_image_too():
    n, steps = 2, 6
    clean = GapVecEnv(n, "hard", pixels=True)
    late = GapVecEnv(n, "hard", pixels=True, config=EnvConfig(noise=NoiseConfig(latency_steps=(2, 2))))
    hist = [(clean.reset(seed=3)[0]["image"], late.reset(seed=3)[0]["image"])]
    for _ in range(steps):
        a = np.tile(HOVER_ACTION, (n, 1))
        a[:, 2] = 0.3  # pitch forward: the view changes from step to step
        hist.append((clean.step(a)[0]["image"], late.step(a)[0]["image"]))
    for t in range(1, steps + 1):
        want, got = hist[max(t - 2, 0)][0], hist[t][1]
        assert np.abs(got[:, 0] - want[:, 0]).max() <= 0.0005 + 1e-6  # kept in mm
        np.testing.assert_array_equal(got[:, 1], want[:, 1])
    assert not np.array_equal(hist[steps][0][:, 1], hist[steps - 2][0][:, 1])  # the scene did move


def test_latency_restarts_with_the_episode():
    """After an autoreset the delayed observation is the new episode's first, not the
    previous episode's history."""
    n = 2
    cfg = EnvConfig(max_episode_steps=4, noise=NoiseConfig(latency_steps=(2, 2)))
    env = GapVecEnv(n, "hard", config=cfg)
    ref = GapVecEnv(n, "hard", config=EnvConfig(max_episode_steps=4))
    env.reset(seed=2)
    ref.reset(seed=2)
    a = np.clip(HOVER_ACTION + 0.1, -1, 1) * np.ones((n, 1))
    for _ in range(4):
        o, *_ = env.step(a)
        ro, *_ = ref.step(a)
    # the step that finished the episode returns the new episode's first obs, undelayed
    assert np.array_equal(o["proprio"], ro["proprio"])


# --- informed reset ---------------------------------------------------------------------------------
def _line_bank(n_states=60, roll=0.0):
    """One synthetic trajectory: a straight line along the normal through the rectangle's
    centre, x^g from -2 m to +0.5 m at 2 m/s, level, hovering thrust."""
    states, task, xs = _line_trajectory(n_states, roll)
    return StateBank.from_trajectories("hard", HARD.names, [task], [states]), xs


def _line_trajectory(n_states=60, roll=0.0, subspace=0):
    """(states, task, x^g) of :func:`_line_bank`'s trajectory."""
    xs = np.linspace(-2.0, 0.5, n_states)
    R = gap_rotation(np.array(0.0), np.array(roll))
    p = CENTER + (R @ np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], axis=0)).T
    states = {
        "p_m": p,
        "v_m_s": np.tile(R @ np.array([2.0, 0.0, 0.0]), (n_states, 1)),
        "a_m_s2": np.zeros((n_states, 3)),
        "q_wxyz": np.tile([1.0, 0.0, 0.0, 0.0], (n_states, 1)),
        "omega_rad_s": np.zeros((n_states, 3)),
        "twr": np.linspace(0.9, 1.3, n_states),
    }
    task = {"gap_index": RECT, "roll_rad": roll, "yaw_rad": 0.0, "center_m": CENTER, "subspace": subspace}
    return states, task, xs


def test_informed_reset_from_bank():
    bank, xs = _line_bank()
    assert bank.n_trajectories == 1 and bank.n_states == 60
    n = 16
    env = GapVecEnv(n, "hard", informed_reset=bank, config=EnvConfig(informed_reset_prob=1.0))
    obs, _ = env.reset(seed=4)
    assert env.from_bank.all()
    assert np.all(env.gap_index == RECT) and np.allclose(env.roll, 0.0)
    cfg = env.cfg.reward
    # every reset state is a bank state
    bank_p = bank.p_m.astype(np.float64)
    rows = np.array([int(np.argmin(np.linalg.norm(bank_p - p, axis=1))) for p in env.p])
    assert np.array_equal(env.p, bank_p[rows])
    assert np.allclose(env.v, bank.v_m_s[rows])
    assert np.allclose(env.f, (bank.twr[rows] * env.params.weight_n / 4.0)[:, None])
    # never inside the traversing zone, never past the wall
    d = env.p - env.center
    xg = d[:, 0]
    in_zone = (np.abs(xg) <= cfg.zone_half_length_m) & (np.linalg.norm(d, axis=1) <= cfg.zone_radius_m)
    assert not in_zone.any() and np.all(xg < 0)
    assert np.array_equal(env.xg, xg)
    # the bank's eligible states are exactly those
    elig_x = xs[bank.eligible]
    assert np.all(elig_x < -cfg.zone_half_length_m)
    assert np.sum(~bank.eligible) == np.sum(xs >= -cfg.zone_half_length_m)
    # the recorded thrust shows in the accelerometer and the last action
    pro = obs["proprio"]
    assert np.allclose(pro[:, PROPRIO_SLICES["accelerometer"]][:, 2], -bank.twr[rows] * GRAVITY_M_S2, atol=1e-4)
    assert np.allclose(pro[:, PROPRIO_SLICES["last_action"]][:, 0],
                       command_to_action(np.column_stack([bank.twr[rows], np.zeros((n, 3))]))[:, 0], atol=1e-6)
    # different rows get sampled
    assert len(np.unique(rows)) > 4


def test_informed_reset_on_autoreset_and_stats():
    bank, _ = _line_bank()
    env = GapVecEnv(4, "hard", informed_reset=bank,
                    config=EnvConfig(informed_reset_prob=1.0, max_episode_steps=2))
    env.reset(seed=0)
    env.step(hover(4))
    _, _, _, trunc, info = env.step(hover(4))
    assert trunc.all()
    assert info["episode"]["from_bank"].all()
    assert env.from_bank.all()


def test_informed_reset_off_and_given_tasks():
    bank, _ = _line_bank()
    env = GapVecEnv(8, "hard", informed_reset=bank, config=EnvConfig(informed_reset_prob=0.0))
    env.reset(seed=0)
    assert not env.from_bank.any()
    env = GapVecEnv(2, "hard", informed_reset=bank, config=EnvConfig(informed_reset_prob=1.0))
    env.reset(seed=0, options={"tasks": tasks_at([[-2.0, 0, 0], [-1.5, 0, 0]])})
    assert not env.from_bank.any()  # given tasks are placed as given
    assert np.allclose(env.p[:, 0], [-2.0, -1.5])


def test_informed_reset_bank_gap_names_must_match():
    bank, _ = _line_bank()
    with pytest.raises(ValueError, match="informed-reset dataset is for gaps"):
        GapVecEnv(2, GapSet(name="two", source="<two>", gaps=HARD.gaps[:2]), informed_reset=bank)


def test_informed_reset_bank_roundtrip(tmp_path):
    bank, _ = _line_bank()
    path = tmp_path / "bank.npz"
    bank.save(path)
    loaded = StateBank.load(path)
    assert loaded.gap_names == HARD.names and loaded.n_states == bank.n_states
    env = GapVecEnv(4, "hard", informed_reset=str(path), config=EnvConfig(informed_reset_prob=1.0))
    env.reset(seed=1)
    assert env.from_bank.all()


# --- gap-size curriculum -------------------------------------------------------------------------
def test_scaled_gap_lets_an_offset_flight_through_and_scales_the_points():
    """8 cm off the hard rectangle's centre line (half height 8 cm, body half height 5 cm)
    a straight flight collides at real size and passes when the gaps are scaled 2x (half
    height 16 cm); the observed gap points are scaled with the polygon the collision
    uses, and the critic sees log 2."""
    start = [[-0.25, 0.0, 0.08]]
    outcomes, spans = [], []
    for probs in ([1.0, 0.0], [0.0, 1.0]):
        env = GapVecEnv(1, "hard", config=EnvConfig(gap_scales=(1.0, 2.0)), autoreset=False)
        env.set_scale_probs(probs)
        obs, _ = env.reset(seed=0, options={"tasks": tasks_at(start, vel_g=[2.0, 0.0, 0.0])})
        pts = obs["gap_points"][0]
        spans.append(pts[:, 1].max() - pts[:, 1].min())
        assert env.privileged()[0, -1] == pytest.approx(np.log(2.0) if probs[1] else 0.0)
        for _ in range(20):
            _, _, term, trunc, info = env.step(hover(1))
            if term[0] or trunc[0]:
                break
        outcomes.append(info["outcome"][0])
        assert info["episode"]["gap_scale"][0] == (2.0 if probs[1] else 1.0)
    assert outcomes == [COLLISION, SUCCESS]
    assert spans[1] == pytest.approx(2.0 * spans[0], rel=1e-5)


def test_scale_config_and_probabilities_are_checked():
    with pytest.raises(ValueError, match="gap_scales"):
        GapVecEnv(1, "hard", config=EnvConfig(gap_scales=(2.0, 1.0)))
    env = GapVecEnv(1, "hard", config=EnvConfig(gap_scales=(1.0, 1.5)))
    with pytest.raises(ValueError, match="probabilities"):
        env.set_scale_probs([0.5, 0.6])
    with pytest.raises(ValueError, match="probabilities"):
        env.set_scale_probs([1.0])


def test_roll_align_term_near_the_gap_only():
    """The body y axis along the gap's long axis (either way) costs nothing, across it the
    full weight; only between align_zone_m in front of the wall and the zone's end."""
    cfg = RewardConfig(lambda_roll_align=0.05)
    axis = np.array([[0.0, 1.0, 0.0]])
    for nu_y, xg, want in (([0, 1, 0], -0.5, 0.0), ([0, -1, 0], -0.5, 0.0), ([0, 0, 1], -0.5, -0.05),
                           ([0, 0, 1], -1.5, 0.0), ([0, 0, 1], 0.1, -0.05), ([0, 0, 1], 0.3, 0.0)):
        t = _terms(cfg=cfg, xg=xg, xg_prev=xg, nu_y=np.array([nu_y], dtype=float), gap_axis=axis)
        assert t[T["roll_align"]] == pytest.approx(want)
    assert _terms(xg=-0.5, nu_y=np.array([[0.0, 0, 1]]), gap_axis=axis)[T["roll_align"]] == 0.0  # paper default


def test_thrust_drift_term_on_the_approach_only():
    """Drift towards the thrust side costs lambda per m/s between drift_zone_m in front of the
    wall's centre plane and the traversing zone; drift away from it, and the paper default, nothing."""
    cfg = RewardConfig(lambda_thrust_drift=0.2)
    for v_t, xg, want in ((0.5, -0.4, -0.1), (-0.5, -0.4, 0.0), (0.5, -0.8, 0.0), (0.5, -0.1, 0.0)):
        t = _terms(cfg=cfg, xg=xg, xg_prev=xg, v_thrust_side=np.array([v_t]))
        assert t[T["thrust_drift"]] == pytest.approx(want)
    assert _terms(xg=-0.4, v_thrust_side=np.array([0.5]))[T["thrust_drift"]] == 0.0


def test_pass_speed_bonus_once_at_the_centre_plane():
    """w_pass_speed pays per m/s of speed (capped) on the step the centre crosses the wall's centre
    plane inside the gap; not before or after, not through the wall, not by default."""
    cfg = RewardConfig(w_pass_speed=0.25, pass_speed_cap_m_s=6.0)
    crossing = dict(xg=0.03, xg_prev=-0.05, dist=0.03, dist_prev=0.05)
    assert _terms(cfg=cfg, speed=4.0, **crossing)[T["pass_speed"]] == pytest.approx(1.0)
    assert _terms(cfg=cfg, speed=9.0, **crossing)[T["pass_speed"]] == pytest.approx(1.5)  # the cap
    assert _terms(cfg=cfg, speed=4.0, xg=-0.02, xg_prev=-0.1, dist=0.02, dist_prev=0.1)[T["pass_speed"]] == 0.0
    assert _terms(cfg=cfg, speed=4.0, xg=0.1, xg_prev=0.02, dist=0.1, dist_prev=0.02)[T["pass_speed"]] == 0.0
    assert _terms(cfg=cfg, speed=4.0, collided=True, **crossing)[T["pass_speed"]] == 0.0
    assert _terms(cfg=cfg, speed=4.0, xg=0.03, xg_prev=-0.05, dist=0.8, dist_prev=0.8)[T["pass_speed"]] == 0.0
    assert _terms(speed=4.0, **crossing)[T["pass_speed"]] == 0.0  # the paper's reward: off


def test_thrust_side_speed_on_steep_gaps():
    """A body banked 80 deg with a rectangle rolled 80 deg, moving across the narrow side: the
    speed is signed by the side the thrust points to, and gaps needing < 56 deg of bank give 0."""
    env = GapVecEnv(3, "hard", config=EnvConfig(reward=RewardConfig(lambda_thrust_drift=0.2)), autoreset=False)
    assert GapVecEnv(1, "hard")._thrust_side_speed() is None  # off by default
    r = np.radians(80.0)
    # gap frame (normal, y^g, z^g): the rectangle's narrow side is along z^g
    tasks = [tasks_at([[-0.4, 0.0, 0.0]], vel_g=[2.0, 0.0, vz], roll=roll, yaw=0.0, body_rpy=[[roll, 0.0, 0.0]])
             for vz, roll in ((0.3, r), (-0.3, r), (0.3, np.radians(30.0)))]
    both = tasks[0].take(np.array([0, 0, 0]))
    for i in (1, 2):
        for k in ("roll_rad", "p0_m", "v0_m_s", "q0_wxyz"):
            getattr(both, k)[i] = getattr(tasks[i], k)[0]
    env.reset(seed=0, options={"tasks": both})
    v = env._thrust_side_speed()
    assert abs(v[0]) == pytest.approx(0.3, abs=1e-6) and v[1] == pytest.approx(-v[0]) and v[2] == 0.0
    # z^g is "down" in the rolled gap plane and the thrust points body-up, so +z^g is away from it
    assert v[0] < 0


def test_principal_axis_is_the_long_side():
    rect = HARD.gaps[RECT]
    assert abs(rect.principal_axis()[0]) == pytest.approx(1.0, abs=1e-4)  # 44 cm wide, 16 cm tall


@pytest.mark.parametrize("roll_deg", [0.0, 30.0, -60.0, 90.0, 150.0])
def test_gap_tilt_is_the_bank_a_rectangle_needs(roll_deg):
    """A rectangle's long side is horizontal at roll 0: the bank it needs is |roll| folded to 0..90°."""
    env = GapVecEnv(1, "hard", autoreset=False)
    env.reset(seed=0, options={"tasks": tasks_at([[-2.0, 0.0, 0.0]], roll=np.radians(roll_deg), yaw=0.7)})
    want = abs((roll_deg + 90.0) % 180.0 - 90.0)
    assert np.degrees(env.gap_tilt_rad()[0]) == pytest.approx(want, abs=0.01)  # the axis is fitted to edge points


# --- task weighting by the bank angle a gap needs ------------------------------------------------
def test_tilt_bin_agrees_with_gap_tilt():
    env = GapVecEnv(512, "hard")
    env.reset(seed=3)
    want = np.minimum((np.degrees(env.gap_tilt_rad()) / 15.0).astype(int), 5)
    assert np.array_equal(env.tilt_bin, want)
    assert np.bincount(env.tilt_bin, minlength=6).min() > 40  # uniform rolls reach every bin


def test_tilt_weights_reshape_random_and_informed_resets():
    """Weights on the steep bins (>= 45 deg) make most episodes steep, the IR ones too; None
    restores the task distribution as it is."""
    trajs = [_line_trajectory(roll=np.radians(r), subspace=i) for i, r in enumerate((0.0, 10.0, 60.0, 80.0))]
    bank = StateBank.from_trajectories("hard", HARD.names, [t[1] for t in trajs], [t[0] for t in trajs])
    n = 2000
    env = GapVecEnv(n, "hard", informed_reset=bank, config=EnvConfig(informed_reset_prob=0.5))
    env.reset(seed=1)
    steep_before = np.mean(env.tilt_bin >= 3)
    assert 0.35 < steep_before < 0.65
    env.set_tilt_weights([0.01, 0.01, 0.01, 1.0, 1.0, 1.0])
    env.reset(seed=2)
    assert np.mean(env.tilt_bin[~env.from_bank] >= 3) > 0.9
    assert np.mean(env.tilt_bin[env.from_bank] >= 3) > 0.9
    assert set(np.round(np.degrees(env.roll[env.from_bank]))) <= {0.0, 10.0, 60.0, 80.0}
    env.set_tilt_weights(None)
    env.reset(seed=3)
    assert abs(np.mean(env.tilt_bin >= 3) - steep_before) < 0.08


@pytest.mark.parametrize("bad", [[1, 1, 1], [1, 1, 1, 1, 1, -1], [0, 0, 0, 0, 0, 0], [1, 1, 1, 1, 1, np.nan]])
def test_tilt_weights_reject_bad_input(bad):
    env = GapVecEnv(2, "hard")
    with pytest.raises(ValueError):
        env.set_tilt_weights(bad)


def test_pose_in_gap_measures_bank_error_and_offsets():
    """A level body before a gap rolled 40 deg is 40 deg off its axis; one banked 40 deg is
    aligned; offsets come back along the gap's axis / across it and the normal, and the drift is
    the velocity's angle towards the gap's narrow side."""
    roll = np.radians(40.0)
    pos = [[-0.5, 0.06, -0.02], [-0.3, 0.0, 0.0]]  # gap frame: normal, y^g (the rectangle's long axis), z^g
    # the gap's roll is about the wall normal (north); a body facing north banks by the same angle
    body = [[0.0, 0.0, 0.0], [roll, 0.0, 0.0]]
    env = GapVecEnv(2, "hard", autoreset=False)
    vel = [[1.0, 0.0, 1.0], [2.0, 0.5, 0.0]]  # 45 deg towards the narrow side; along the long axis only
    env.reset(seed=0, options={"tasks": tasks_at(pos, vel_g=vel, roll=roll, yaw=0.0, body_rpy=body)})
    pose = env.pose_in_gap()
    assert pose["drift_deg"] == pytest.approx([45.0, 0.0], abs=1e-3)  # the axis is an eigenvector (~1e-4 deg)
    assert pose["align_deg"][0] == pytest.approx(40.0, abs=0.5)
    assert pose["align_deg"][1] == pytest.approx(0.0, abs=0.5)
    assert np.allclose(pose["nose_deg"], 0.0, atol=1e-6)
    assert abs(pose["long_m"][0]) == pytest.approx(0.06, abs=1e-3)
    assert abs(pose["short_m"][0]) == pytest.approx(0.02, abs=1e-3)
    assert pose["xg_m"] == pytest.approx([-0.5, -0.3])
    assert pose["speed_m_s"] == pytest.approx([1.0, 2.0])  # along the normal only
    sub = env.pose_in_gap(np.array([1]))
    assert sub["align_deg"].shape == (1,) and sub["xg_m"][0] == pytest.approx(-0.3)


def test_shaping_distance_weights_the_offset_across_the_narrow_side():
    """With shaping_across_weight the shaping distance counts the offset across the gap's narrow
    side with its own weight; without it, every lateral offset has the lateral weight."""
    roll = np.radians(30.0)
    pos = [[-1.0, 0.05, 0.0], [-1.0, 0.0, 0.05]]  # 5 cm along the rectangle's long axis / across it
    tasks = tasks_at(pos, roll=roll, yaw=0.0)
    shaped = {}
    for kc in (None, 100.0):
        reward = RewardConfig(shaping_lateral_weight=4.0, shaping_across_weight=kc)
        env = GapVecEnv(2, "hard", config=EnvConfig(reward=reward), autoreset=False)
        env.reset(seed=0, options={"tasks": tasks})
        shaped[kc] = env.shape_dist.copy()
    assert shaped[None] == pytest.approx(np.sqrt(1.0 + 4.0 * 0.05 ** 2), abs=1e-6)  # both offsets alike
    assert shaped[100.0][0] == pytest.approx(np.sqrt(1.0 + 4.0 * 0.05 ** 2), abs=1e-6)
    assert shaped[100.0][1] == pytest.approx(np.sqrt(1.0 + 100.0 * 0.05 ** 2), abs=1e-6)
