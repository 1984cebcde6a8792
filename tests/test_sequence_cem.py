"""training.sequence_cem: the CEM over action-offset sequences around a point teacher."""
import numpy as np
import pytest

from gaprt.policy import OnnxPolicy
from sim_bridge.env import EnvConfig, GapVecEnv
from training.sequence_cem import CEMConfig, SequenceCEM, SequenceCEMTeacher


@pytest.fixture(scope="module")
def teacher(plain_teacher):
    """The shipped teacher without its mirror-side wrapper: the tasks below were picked for it."""
    return OnnxPolicy(plain_teacher)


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
        def _scores(self, env, idx, t0, seq, mirrored):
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


def test_the_mirror_base_is_the_teacher_asked_about_the_reflected_task(teacher):
    from training.symmetry import mirror_action, mirror_obs

    env = GapVecEnv(4, "hard", config=EnvConfig(informed_reset_prob=0.0), autoreset=False)
    obs, _ = env.reset(seed=5)
    pol = SequenceCEM(lambda o: teacher(o)[0], CEMConfig(mirror="stuck"))
    side = np.array([False, True, False, True])
    before = {k: v.copy() for k, v in obs.items()}
    got = pol.base_actions(obs, env, side)
    for k in obs:
        np.testing.assert_array_equal(obs[k], before[k])  # the caller's observation is left as it was
    own = teacher(obs)[0]
    gp, pr = mirror_obs(obs["gap_points"], obs["proprio"])
    other = mirror_action(teacher({"gap_points": gp, "proprio": pr})[0])
    np.testing.assert_allclose(got[~side], own[~side], atol=1e-6)
    np.testing.assert_allclose(got[side], other[side], atol=1e-6)
    assert np.abs(other - own).max() > 1e-3  # the two sides are different policies
    env.freeze(np.array([False, False, False, True]))  # a frozen row costs nothing and gets zeros
    got = pol.base_actions(obs, env, side)
    np.testing.assert_array_equal(got[3], 0.0)
    np.testing.assert_allclose(got[1], other[1], atol=1e-6)


def test_an_episode_changes_side_only_where_its_own_finds_no_pass_and_the_other_does(teacher):
    """The side rule, with the search stubbed: scores per (env, side)."""
    own = np.array([1.2, 0.6, 0.6, 0.6])  # env 0 passes on the teacher's side
    other = np.array([1.4, 1.3, 0.8, 1.1])  # env 2's other side is a closer miss, not a pass
    calls = []

    class Stubbed(SequenceCEM):
        def _search(self, env, idx, warm_start, mirrored):
            calls.append((idx.tolist(), mirrored.tolist()))
            raw = np.where(mirrored, other[idx], own[idx])
            return (np.zeros((len(idx), 1, 4)), raw, np.ones(len(idx), np.int64), env.steps[idx].copy(),
                    np.zeros(len(idx), bool))

    env = GapVecEnv(4, "hard", config=EnvConfig(informed_reset_prob=0.0), autoreset=False)
    obs, _ = env.reset(seed=5)
    pol = Stubbed(lambda o: teacher(o)[0], CEMConfig(mirror="stuck", knots=1, knot_steps=80, replan_every=5))
    act = pol(obs, env)
    np.testing.assert_array_equal(pol.mirrored, [False, True, False, True])
    assert pol.switched == 2 and calls == [([0, 1, 2, 3], [False] * 4), ([1, 2, 3], [True] * 3)]
    assert (pol.searched, pol.changed) == (4, 2)  # the other side's tries are not searches of their own
    np.testing.assert_allclose(act, pol.base_actions(obs, env, pol.mirrored), atol=1e-12)  # zero offsets
    np.testing.assert_allclose(pol.scores, [1.2, 1.3, 0.6, 1.1])
    for _ in range(5):
        obs, *_ = env.step(act)
        calls.clear()
        act = pol(obs, env)
    # the re-plan searches each env on its side; env 2, still stuck, tries the other side again
    assert calls == [([0, 1, 2, 3], [False, True, False, True]), ([2], [True])]
    assert pol.switched == 2
    obs, _ = env.reset(seed=6)  # new episodes start on the teacher's side
    calls.clear()
    pol(obs, env)
    assert calls[0] == ([0, 1, 2, 3], [False] * 4)
    # "start": the side is chosen at the first plan only; a stuck re-plan stays where it is
    pol = Stubbed(lambda o: teacher(o)[0], CEMConfig(mirror="start", knots=1, knot_steps=80, replan_every=5))
    obs, _ = env.reset(seed=5)
    act = pol(obs, env)
    np.testing.assert_array_equal(pol.mirrored, [False, True, False, True])
    for _ in range(5):
        obs, *_ = env.step(act)
        calls.clear()
        act = pol(obs, env)
    assert calls == [([0, 1, 2, 3], [False, True, False, True])] and pol.switched == 2
    with pytest.raises(ValueError, match="mirror must be one of"):
        SequenceCEM(lambda o: teacher(o)[0], CEMConfig(mirror="yes"))


def test_the_mirror_passes_a_steep_task_that_only_the_teachers_mirror_image_flies_through(teacher):
    """Two `hard` tasks needing >= 75 deg of bank (seed 1): the teacher alone fails the first and its mirror image
    passes it; the second is the other way round. With sigma ~0 the search is the base alone."""
    from sim_bridge.env import SUCCESS
    from sim_bridge.gapset import load_gapset
    from training.evaluate import run_episodes, sample_episodes

    tasks = sample_episodes(load_gapset("hard"), 2000, 1).take(np.array([18, 31]))  # of this pool's tasks needing >= 75 deg, the 6th and 8th
    results = {}
    for mirror in ("", "start", "stuck"):
        cfg = CEMConfig(population=3, elites=1, iterations=1, sigma=1e-9, sigma_min=1e-9, knots=1, knot_steps=80,
                        replan_every=5, replan_iterations=1, replan_sigma=1e-9, mirror=mirror)
        pol = SequenceCEM(lambda o: teacher(o)[0], cfg)
        rec = run_episodes(pol, "hard", episodes=2, seed=1, batch=2, tasks=tasks)
        results[mirror] = (rec.outcome == SUCCESS, pol.mirrored.copy(), pol.switched)
    np.testing.assert_array_equal(results[""][0], [False, True])
    assert results[""][2] == 0
    for mirror in ("start", "stuck"):
        np.testing.assert_array_equal(results[mirror][0], [True, True])
        np.testing.assert_array_equal(results[mirror][1], [True, False])
        assert results[mirror][2] == 1


def test_the_roll_rule_fixes_each_episodes_side_by_its_gap_and_never_switches(teacher):
    """``mirror="roll"``: the mirror image where the gap is mirror-symmetric and rolled by > 0, the
    teacher elsewhere (an asymmetric parallelogram too), chosen at the first plan and kept through
    re-plans that find no pass; a new episode takes its own task's side. The search is stubbed to fail."""
    from sim_bridge.gapset import load_gapset
    from training.evaluate import sample_episodes

    gs = load_gapset("hard")
    tasks = sample_episodes(gs, 6, 1)
    names = ["rectangle", "rectangle", "parallelogram", "ellipse", "ellipse", "triangle"]
    tasks.gap_index = np.array([gs.names.index(n) for n in names])
    tasks.roll_rad = np.array([0.5, -0.5, 0.5, 1.4, -1.4, 0.3])
    assert not gs.gaps[gs.names.index("parallelogram")].mirror_symmetric
    calls = []

    class Stubbed(SequenceCEM):
        def _search(self, env, idx, warm_start, mirrored):
            calls.append((idx.tolist(), mirrored.tolist()))
            return (np.zeros((len(idx), 1, 4)), np.full(len(idx), 0.5), np.ones(len(idx), np.int64),
                    env.steps[idx].copy(), np.zeros(len(idx), bool))

    env = GapVecEnv(6, gs, config=EnvConfig(informed_reset_prob=0.0), autoreset=False)
    obs, _ = env.reset(seed=1, options={"tasks": tasks})
    pol = Stubbed(lambda o: teacher(o)[0], CEMConfig(mirror="roll", knots=1, knot_steps=80, replan_every=5))
    act = pol(obs, env)
    side = [True, False, False, True, False, True]
    assert calls == [(list(range(6)), side)]  # one search per env on its side, no try of the other
    np.testing.assert_array_equal(pol.mirrored, side)
    np.testing.assert_allclose(act, pol.base_actions(obs, env, pol.mirrored), atol=1e-12)
    for _ in range(5):
        obs, *_ = env.step(act)
        calls.clear()
        act = pol(obs, env)
    assert calls == [(list(range(6)), side)] and pol.switched == 0
    flipped = tasks.take(np.arange(6))
    flipped.roll_rad = -tasks.roll_rad
    obs, _ = env.reset(seed=2, options={"tasks": flipped})
    calls.clear()
    pol(obs, env)
    assert calls == [(list(range(6)), [False, True, False, False, True, False])]
