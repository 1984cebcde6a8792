"""training.perturb_search: the search for action offsets that turn a failure into a pass."""
from pathlib import Path

import numpy as np
import pytest

from sim_bridge.env import SUCCESS
from sim_bridge.gapset import load_gapset
from training.evaluate import OnnxEvalPolicy, run_episodes, sample_episodes
from training.perturb_search import SearchConfig, perturb_search, rollout_with_offsets

SHIPPED = Path(__file__).resolve().parents[1] / "models" / "point_hard.onnx"


class _LowThrust(OnnxEvalPolicy):
    """The shipped teacher with its thrust action lowered by 0.2 (of the [-1, 1] range): it
    sinks into the bottom of every gap, a failure a constant offset undoes."""

    def __call__(self, obs, env):
        a = super().__call__(obs, env).copy()
        a[:, 0] -= 0.2
        return a


def _make():
    return _LowThrust(str(SHIPPED), threads=1)


def test_zero_offsets_fly_the_policy_as_evaluate_does():
    tasks = sample_episodes(load_gapset("hard"), 12, 1)  # what run_episodes flies for 12 episodes
    rec = run_episodes(OnnxEvalPolicy(str(SHIPPED), threads=1), "hard", 12, seed=1, batch=12)
    _, ok = rollout_with_offsets(lambda: OnnxEvalPolicy(str(SHIPPED), threads=1), "hard",
                                 tasks.take(np.arange(12)), np.zeros((12, 250, 4)), pass_bonus=10.0)
    assert np.array_equal(ok, rec.outcome == SUCCESS) and 0 < ok.sum() < 12  # passes and failures alike


def test_the_search_undoes_a_constant_thrust_error():
    assert (run_episodes(_make(), "hard", 200, seed=1, batch=200).outcome == SUCCESS).mean() < 0.02
    res = perturb_search(_make, "hard", seed=1, min_bank_deg=0.0, geometries=["rectangle"],
                         cfg=SearchConfig(tasks=4, samples=64, iterations=3, sigma=0.1))
    assert res["tasks"] == 4 and res["rollouts"] == 4 * 64 * 3
    assert res["tasks_with_a_pass"] >= 2  # passes the biased policy never flies
    rates = [h["sample_pass_rate"] for h in res["history"]]
    assert rates[-1] > rates[0]  # the mean offset moves towards the fix
    assert sum(v["tasks"] for v in res["per_tilt_deg"].values()) == 4
    assert set(res["per_geometry"]) == {"rectangle"}


def test_robustness_mode_and_bad_inputs():
    res = perturb_search(lambda: OnnxEvalPolicy(str(SHIPPED), threads=1), "hard", seed=1, min_bank_deg=0.0,
                         geometries=["ellipse"], cfg=SearchConfig(tasks=3, samples=8, sigma=0.0), passes=True)
    assert res["mode"] == "robustness of passes" and res["rollouts"] == 24
    assert res["perturbed_pass_rate"] == 1.0  # no perturbation: the passes pass again
    with pytest.raises(ValueError, match="unknown geometries"):
        perturb_search(_make, "hard", geometries=["hexagon"], cfg=SearchConfig(tasks=1, samples=2, iterations=1))
    with pytest.raises(ValueError, match="no episode matches"):
        perturb_search(_make, "hard", min_bank_deg=95.0, cfg=SearchConfig(tasks=1, samples=2, iterations=1))


def test_found_passes_are_saved_as_an_informed_reset_dataset_that_resets_onto_them(tmp_path):
    from sim_bridge.env import EnvConfig, GapVecEnv
    from sim_bridge.informed_reset import StateBank

    path = tmp_path / "found.npz"
    res = perturb_search(_make, "hard", seed=1, min_bank_deg=0.0, geometries=["rectangle"],
                         cfg=SearchConfig(tasks=4, samples=64, iterations=3, sigma=0.1), save_bank=str(path))
    bank = StateBank.load(path)
    assert bank.n_trajectories == res["tasks_with_a_pass"] == res["saved_bank"]["trajectories"] >= 2
    assert set(bank.traj_gap_index) == {load_gapset("hard").names.index("rectangle")}
    assert np.all(np.abs(bank.twr - 1.0) < 2.0) and np.allclose(np.linalg.norm(bank.q_wxyz, axis=1), 1.0, atol=1e-5)
    # each trajectory starts at its task's start state and moves towards the wall
    tasks = sample_episodes(load_gapset("hard"), 1000, 1)
    starts = bank.p_m[bank.traj_offset[:-1]]
    assert all(np.min(np.linalg.norm(tasks.p0_m - s, axis=1)) < 1e-5 for s in starts)
    env = GapVecEnv(8, "hard", config=EnvConfig(informed_reset_prob=1.0), informed_reset=str(path))
    env.reset(seed=0)
    assert env.from_bank.all() and np.all(np.isin(env.gap_index, bank.traj_gap_index))
    # merged with a copy of itself three times over: four times the trajectories
    merged = StateBank.merge([bank, bank], [1, 3])
    assert merged.n_trajectories == 4 * bank.n_trajectories and merged.n_states == 4 * bank.n_states
    with pytest.raises(ValueError, match="repeat"):
        StateBank.merge([bank], [0])
