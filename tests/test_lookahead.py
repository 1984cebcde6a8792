"""Env copies fly what their source flies; the lookahead never loses a pass of its base policy."""
import numpy as np
import pytest

from gaprt.contract import HOVER_ACTION
from sim_bridge.env import SUCCESS, EnvConfig, GapVecEnv, NoiseConfig
from training.evaluate import run_episodes
from training.lookahead import LookaheadConfig, LookaheadPolicy
from training.ppo import TorchEvalPolicy, load_point_actor


@pytest.fixture(scope="module")
def base():
    return TorchEvalPolicy(load_point_actor("models/point_hard.onnx")[0].eval())


def test_a_copy_flies_what_its_source_flies(base):
    src = GapVecEnv(24, "hard", config=EnvConfig(informed_reset_prob=0.0), autoreset=False)
    obs, _ = src.reset(seed=5)
    for _ in range(15):
        obs, *_ = src.step(base(obs, src))
    cp = GapVecEnv(48, "hard", config=EnvConfig(informed_reset_prob=0.0), autoreset=False)
    cobs = cp.copy_state_from(src, np.repeat(np.arange(24), 2))
    for k in obs:
        np.testing.assert_array_equal(cobs[k][::2], obs[k])
        np.testing.assert_array_equal(cobs[k][1::2], obs[k])
    ended = 0
    for _ in range(40):
        a = base(obs, src)
        obs, r, te, tr, info = src.step(a)
        cobs, cr, cte, ctr, cinfo = cp.step(np.repeat(a, 2, axis=0))
        for name in ("p", "v", "q", "w", "f", "min_clearance"):
            np.testing.assert_array_equal(getattr(cp, name)[::2], getattr(src, name))
        np.testing.assert_array_equal(cinfo["outcome"][1::2], info["outcome"])
        np.testing.assert_array_equal(cr[::2], r)
        ended += int((te | tr).sum())
        src.freeze(te | tr)
        cp.freeze(np.repeat(te | tr, 2))
    assert ended >= 12, "the flights should reach the wall and end"


def test_copy_refuses_other_gaps_or_noisy_envs():
    src = GapVecEnv(4, "hard", config=EnvConfig(informed_reset_prob=0.0), autoreset=False)
    src.reset(seed=0)
    with pytest.raises(ValueError, match="same gap set"):
        GapVecEnv(4, "simple", autoreset=False).copy_state_from(src, np.arange(4))
    noisy = GapVecEnv(4, "hard", config=EnvConfig(noise=NoiseConfig(latency_steps=(1, 2))), autoreset=False)
    with pytest.raises(ValueError, match="latency"):
        noisy.copy_state_from(src, np.arange(4))
    with pytest.raises(ValueError, match="indices"):
        GapVecEnv(3, "hard", autoreset=False).copy_state_from(src, np.arange(4))


def test_a_copy_of_a_noisy_env_is_of_its_true_state():
    """A noisy, late source is copied exactly: the copy reads the source's clean observation."""
    cfg = EnvConfig(informed_reset_prob=0.0, noise=NoiseConfig(attitude_rad=0.05, latency_steps=(2, 2)))
    src = GapVecEnv(4, "hard", config=cfg, autoreset=False)
    src.reset(seed=0)
    for _ in range(3):
        o = src.step(np.tile(HOVER_ACTION, (4, 1)))[0]
    copy = GapVecEnv(4, "hard", autoreset=False)
    c = copy.copy_state_from(src, np.arange(4))
    np.testing.assert_array_equal(copy.p, src.p)
    np.testing.assert_array_equal(c["proprio"], o["proprio_clean"])
    np.testing.assert_array_equal(c["gap_points"], o["gap_points_clean"])
    assert not np.array_equal(c["proprio"], o["proprio"])


def test_lookahead_keeps_every_pass_of_its_base_and_adds_some(base):
    r0 = run_episodes(base, "hard", 60, seed=1)
    la = LookaheadPolicy(base, "hard", LookaheadConfig(candidates=8, sigma=0.1))
    r1 = run_episodes(la, "hard", 60, seed=1, batch=60)
    a, b = r0.outcome == SUCCESS, r1.outcome == SUCCESS
    assert not (a & ~b).any(), "a pass of the base policy was lost"
    assert (b & ~a).sum() >= 2 and la.changed > 0 and la.searched > la.changed


def test_lookahead_teacher_labels_near_the_wall_and_keeps_the_teacher_elsewhere():
    from gaprt.policy import OnnxPolicy
    from training.distill import DistillArgs, make_groups
    from training.lookahead import LookaheadTeacher

    pol = OnnxPolicy("models/point_hard.onnx", threads=1)
    env = GapVecEnv(32, "hard", config=EnvConfig(informed_reset_prob=0.0), autoreset=False)
    obs, _ = env.reset(seed=2)
    teacher = LookaheadTeacher(pol, env, LookaheadConfig(candidates=8, sigma=0.1))
    near_seen = differ = 0
    for _ in range(45):
        own = pol(obs)[0]
        label, _ = teacher(obs)
        far = env._active & (env.xg < -teacher.search.cfg.near_m)
        np.testing.assert_array_equal(label[far], own[far])
        near = env._active & ~far
        near_seen += int(near.sum())
        differ += int((np.abs(label - own).max(axis=1) > 1e-6)[near].sum())
        obs, _, te, tr, _ = env.step(own)
        env.freeze(te | tr)
    assert near_seen > 50 and differ > 0
    # distill wraps each group's teacher; with noise it refuses
    args = DistillArgs(teacher="models/point_hard.onnx", num_envs=2, teacher_lookahead=4)
    assert isinstance(make_groups(args)[0].teacher, LookaheadTeacher)
    with pytest.raises(ValueError, match="noise"):
        make_groups(DistillArgs(teacher="models/point_hard.onnx", num_envs=2, teacher_lookahead=4,
                                noise={"accel_m_s2": 0.2}))


def test_a_restored_snapshot_flies_on_as_the_source_did(base):
    """GapVecEnv.snapshot / restore: rows of one env's episode states put into other envs (of another
    env on the same gap set) observe what the source saw and fly on as it flew, step count and
    outcome included; the envs not restored are left alone."""
    cfg = EnvConfig(informed_reset_prob=0.0)
    src = GapVecEnv(12, "hard", config=cfg, autoreset=False, pixels=True)
    obs, _ = src.reset(seed=3)
    for _ in range(15):
        obs, *_ = src.step(base(obs, src))
    rows = np.array([3, 7, 10])
    snap = src.snapshot(rows)
    seen = {k: v[rows].copy() for k, v in obs.items()}
    dst = GapVecEnv(5, "hard", config=cfg, autoreset=False, pixels=True)
    dst.reset(seed=9)
    p_other = dst.p[[1, 3]].copy()
    into = np.array([4, 0, 2])
    robs = dst.restore(into, snap)
    for k in seen:
        np.testing.assert_array_equal(robs[k], seen[k])
    np.testing.assert_array_equal(dst.p[[1, 3]], p_other)
    np.testing.assert_array_equal(dst.steps[into], 15)
    act = np.tile(HOVER_ACTION, (5, 1))
    done_src = np.zeros(12, bool)
    for _ in range(150):
        a = base(obs, src)
        act[into] = a[rows]
        obs, _, te, tr, info = src.step(a)
        _, _, dte, dtr, dinfo = dst.step(act)
        for name in ("p", "v", "q", "steps"):
            np.testing.assert_array_equal(getattr(dst, name)[into], getattr(src, name)[rows])
        np.testing.assert_array_equal(dinfo["outcome"][into], info["outcome"][rows])
        done_src |= te | tr
        src.freeze(te | tr)
        dst.freeze(dte | dtr)
    assert done_src[rows].all(), "the restored flights should reach the wall and end"
    with pytest.raises(ValueError, match="rows"):
        dst.restore(np.array([0, 1]), snap)
