"""The PPO teacher's gap-size curriculum: its scale ladder, when it advances, what it
asks the env for, and that a run resumes at the level it reached."""
import numpy as np
import pytest

pytest.importorskip("torch")

from sim_bridge.env import COLLISION, SUCCESS, EnvConfig, GapVecEnv  # noqa: E402
from training.ppo import GapCurriculum, PPOArgs, TiltPriority, curriculum_scales  # noqa: E402


def test_scale_ladder():
    assert curriculum_scales(PPOArgs()) == (1.0,)
    s = curriculum_scales(PPOArgs(curriculum_start=1.5, curriculum_step=0.2))
    assert s == pytest.approx((1.0, 1.2, 1.4, 1.5))
    with pytest.raises(ValueError):
        curriculum_scales(PPOArgs(curriculum_start=0.5))


def _env(scales):
    return GapVecEnv(4, "simple", config=EnvConfig(gap_scales=scales))


def test_advances_only_on_enough_successes_at_the_current_scale():
    env = _env((1.0, 1.5, 2.0))
    cur = GapCurriculum(env, threshold=0.8, full_prob=0.2, min_episodes=10)
    assert cur.scale == 2.0 and env.scale_probs == pytest.approx([0.2, 0.0, 0.8])
    ok = np.full(20, SUCCESS)
    assert not cur.update(ok[:5], np.full(5, 2.0))  # too few episodes
    assert not cur.update(ok, np.full(20, 1.0))  # successes at another scale do not count
    mixed = np.array([SUCCESS] * 15 + [COLLISION] * 5)
    assert not cur.update(mixed, np.full(20, 2.0))  # 75% < 80%
    assert cur.update(ok, np.full(20, 2.0)) and cur.scale == 1.5
    assert env.scale_probs == pytest.approx([0.2, 0.8, 0.0])
    assert cur.update(ok, np.full(20, 1.5)) and cur.scale == 1.0
    assert env.scale_probs == pytest.approx([1.0, 0.0, 0.0])  # the end: only the real gaps
    assert not cur.update(ok, np.full(20, 1.0))


def test_resumed_level_is_kept():
    env = _env((1.0, 1.5, 2.0))
    cur = GapCurriculum(env, threshold=0.8, full_prob=0.25, level=1)
    assert cur.scale == 1.5 and env.scale_probs == pytest.approx([0.25, 0.75, 0.0])


def test_tilt_priority_weights_follow_the_failure_rate():
    """Bins the policy passes get less weight; the first iteration that sees a bin sets its
    rate, later ones move it by 1 - decay; the env gets the weights."""
    env = GapVecEnv(4, "hard")
    pr = TiltPriority(env, alpha=1.0, decay=0.5)
    assert np.allclose(env.tilt_weights, 1.0)  # nothing seen yet: uniform
    bins = np.repeat(np.arange(6), 10)
    out = np.where(bins < 3, SUCCESS, COLLISION)
    pr.update(out, bins)
    assert pr.success == pytest.approx([1, 1, 1, 0, 0, 0])
    assert env.tilt_weights == pytest.approx(np.array([0.05, 0.05, 0.05, 1.05, 1.05, 1.05]) / 1.05)
    pr.update(np.full(10, COLLISION), np.zeros(10, dtype=int))  # only bin 0 seen this time
    assert pr.success == pytest.approx([0.5, 1, 1, 0, 0, 0])
    pr2 = TiltPriority(GapVecEnv(4, "hard"), alpha=2.0)
    pr2.update(out, bins)
    assert pr2.weights == pytest.approx([0.05 ** 2] * 3 + [1.05 ** 2] * 3)
