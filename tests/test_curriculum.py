"""The PPO teacher's gap-size curriculum: its scale ladder, when it advances, what it
asks the env for, and that a run resumes at the level it reached."""
import numpy as np
import pytest

pytest.importorskip("torch")

from sim_bridge.env import COLLISION, SUCCESS, EnvConfig, GapVecEnv  # noqa: E402
from training.ppo import GapCurriculum, PPOArgs, curriculum_scales  # noqa: E402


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
