"""training.sequence_cem: the CEM over action-offset sequences around a point teacher."""
import numpy as np
import pytest

from gaprt.policy import OnnxPolicy
from sim_bridge.env import EnvConfig, GapVecEnv
from training.sequence_cem import CEMConfig, SequenceCEM, SequenceCEMTeacher

MODEL = "models/point_hard.onnx"


@pytest.fixture(scope="module")
def teacher():
    return OnnxPolicy(MODEL)


def test_a_self_driven_replan_never_scores_worse_than_the_plan_it_continues(teacher):
    """Flown by its own actions, the copies of a warm re-plan fly the rest of the last plan exactly
    (a candidate of every re-plan), so an episode's best score cannot fall from one re-plan to the next."""
    # a margin scale of 10 m keeps every score under the stop threshold: no episode stops optimising
    cfg = CEMConfig(population=6, elites=2, iterations=2, knots=6, knot_steps=2, replan_every=2,
                    replan_iterations=1, horizon=120, margin_scale_m=10.0, stop_clearance_m=10.0)
    pol = SequenceCEM(lambda o: teacher(o)[0], cfg)
    env = GapVecEnv(3, "hard", config=EnvConfig(informed_reset_prob=0.0), autoreset=False)
    obs, _ = env.reset(seed=11)
    pol.reset(3)
    last = np.full(3, -np.inf)
    for _ in range(8):
        live = env._active.copy()
        act = pol(obs, env)
        np.testing.assert_array_equal(pol.t0[live], env.steps[live])  # re-planned from now, every 2 steps...
        assert np.all(pol.scores[live] >= last[live] - 1e-12)
        last = pol.scores.copy()
        obs, _, term, trunc, _ = env.step(act)
        env.freeze(term | trunc)
        live = env._active.copy()
        act = pol(obs, env)
        np.testing.assert_array_equal(pol.t0[live], env.steps[live] - 1)  # ... and not in between
        obs, _, term, trunc, _ = env.step(act)
        env.freeze(term | trunc)
    assert pol.rounds.min() > 0 and pol.searched > 3


def test_the_teacher_labels_every_env_and_plans_an_episode_afresh_after_its_reset(teacher):
    env = GapVecEnv(2, "hard", config=EnvConfig(informed_reset_prob=0.0), autoreset=True)
    obs, _ = env.reset(seed=2)
    cem = SequenceCEMTeacher(teacher, env, CEMConfig(population=3, elites=1, iterations=1, knots=2, knot_steps=1,
                                                     replan_every=1, replan_iterations=1, horizon=5))
    label, _ = cem(obs)
    assert label.shape == (2, 4) and label.dtype == np.float32 and np.all(np.abs(label) <= 1.0)
    assert cem.search.planned.all() and np.all(cem.search.t0 == 0)
    for _ in range(3):
        obs, *_ = env.step(label)
        label, _ = cem(obs)
    np.testing.assert_array_equal(cem.search.t0, env.steps)
    obs, _ = env.reset(seed=3)  # both episodes start again at step 0: planned afresh
    cem(obs)
    np.testing.assert_array_equal(cem.search.t0, [0, 0])
    with pytest.raises(ValueError):
        SequenceCEMTeacher(teacher, env, CEMConfig(replan_every=0))
    with pytest.raises(ValueError):
        SequenceCEM(lambda o: o, CEMConfig(knot_steps=5, replan_every=-1))


def test_a_replan_between_two_knots_reanchors_the_plan_at_now(teacher):
    """Few long knots re-planned more often than a knot lasts (session 23): every re-plan starts its
    plan now, the knot flown then held knot_steps more steps."""
    cfg = CEMConfig(population=4, elites=2, iterations=1, knots=1, knot_steps=80, replan_every=3,
                    replan_iterations=1, horizon=40)
    pol = SequenceCEM(lambda o: teacher(o)[0], cfg)
    env = GapVecEnv(2, "hard", config=EnvConfig(informed_reset_prob=0.0), autoreset=False)
    obs, _ = env.reset(seed=5)
    pol.reset(2)
    for _ in range(7):
        live = env._active.copy()
        act = pol(obs, env)
        np.testing.assert_array_equal(pol.t0[live], env.steps[live] // 3 * 3)
        assert np.all(np.abs(act) <= 1.0)
        obs, _, term, trunc, _ = env.step(act)
        env.freeze(term | trunc)
    assert pol.searched >= 2 * 3


def test_the_effort_penalty_picks_the_smallest_of_tied_passes_and_reports_the_raw_score(teacher):
    seen = []

    class Tied(SequenceCEM):  # every correction passes equally well, the teacher alone fails
        def _scores(self, env, idx, t0, seq):
            seen.append(seq.copy())
            return np.where(np.abs(seq).sum(axis=(-2, -1)) > 0, 1.2, 0.0)

    env = GapVecEnv(2, "hard", config=EnvConfig(informed_reset_prob=0.0), autoreset=False)
    obs, _ = env.reset(seed=5)
    pol = Tied(lambda o: teacher(o)[0], CEMConfig(population=8, elites=2, iterations=1, knots=3, knot_steps=1,
                                                  w_effort=1.0))
    pol.reset(2)
    pol(obs, env)
    cand = seen[1]  # the round's population [2, 8, 3, 4]; seen[0] is the incumbent alone
    effort = np.where(np.abs(cand).sum(axis=(-2, -1)) > 0, (cand ** 2).mean(axis=(-2, -1)), np.inf)
    for e in range(2):
        np.testing.assert_array_equal(pol.plan[e], cand[e, np.argmin(effort[e])])
    np.testing.assert_array_equal(pol.scores, [1.2, 1.2])  # the flight's score, not the penalised one
