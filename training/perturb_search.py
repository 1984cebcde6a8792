"""How far are a policy's failures from a pass? A search through the true simulator.

For each chosen failed episode of a point policy (the same seeded tasks as ``evaluate``), the
cross-entropy method searches for a sequence of additive action offsets, applied on top of the
policy in closed loop, that turns the episode into a pass: K samples of the offsets per task and
iteration (temporally smoothed Gaussian noise of std ``sigma`` in normalised action units,
about the running mean), scored by the episode's return plus a bonus for a pass; the best tenth
sets the next mean and std. The simulator is deterministic, so a pass found is a pass that
exists, a few centimetres and milliseconds from what the policy does. Finding none after many
thousand rollouts says the failure is not a near miss.

The same sampling about zero offsets, on the policy's *passes*, measures how robust they are:
the fraction of perturbed rollouts that still pass.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from gaprt.contract import CONTROL_DT_S
from sim_bridge.env import SUCCESS, EnvConfig, GapVecEnv
from sim_bridge.gapset import GapSet, load_gapset
from sim_bridge.informed_reset import StateBank

from .evaluate import Policy, run_episodes, sample_episodes, tilt_bins


@dataclass
class SearchConfig:
    tasks: int = 60  # failed episodes searched (the first ones of the chosen bins and geometries)
    samples: int = 256  # K rollouts per task and iteration
    iterations: int = 8
    sigma: float = 0.1  # initial std of the offsets, normalised action units (1 = half the range)
    horizon: int = 80  # control steps per rollout (the policy's episodes take 40-60)
    elite_fraction: float = 0.1
    pass_bonus: float = 10.0  # added to the return of a pass, so any pass outranks any failure
    seed: int = 0


def _smooth_noise(rng: np.random.Generator, shape: tuple) -> np.ndarray:
    """Standard normal noise averaged over 3 consecutive steps (axis -2, circularly), rescaled to unit std."""
    e = rng.standard_normal(shape)
    return (e + np.roll(e, 1, -2) + np.roll(e, 2, -2)) / np.sqrt(3.0)


def fly(env: GapVecEnv, obs: dict, act, horizon: int, after_step=None):
    """Step ``env`` (without autoreset) with ``act(obs, t)`` until every episode has ended (each is
    frozen when it ends) or for ``horizon`` steps; ``after_step()`` runs after each step. Returns
    (the return, passed, length in steps, normalised return) per env; an episode still flying at
    the horizon has not passed and a normalised return of 0."""
    n = env.num_envs
    ret, done, ok, nret = np.zeros(n), np.zeros(n, dtype=bool), np.zeros(n, dtype=bool), np.zeros(n)
    length = np.full(n, horizon)
    for t in range(horizon):
        obs, r, term, trunc, info = env.step(act(obs, t))
        ret += np.where(done, 0.0, r)
        new = (term | trunc) & ~done
        if new.any():
            ok[new] = info["episode"]["outcome"][new] == SUCCESS
            nret[new] = info["episode"]["normalized_return"][new]
            length[new] = t + 1
            done |= new
            env.freeze(new)
        if after_step:
            after_step()
        if done.all():
            break
    return ret, ok, length, nret


def _offset_env(make_policy, gapset, tasks, offsets):
    """The env reset onto ``tasks``, its first observation, and the policy-plus-offsets action."""
    n, horizon = offsets.shape[:2]
    env = GapVecEnv(n, gapset, config=EnvConfig(max_episode_steps=horizon, informed_reset_prob=0.0), autoreset=False)
    obs, _ = env.reset(seed=0, options={"tasks": tasks})
    policy = make_policy()
    policy.reset(n)
    return env, obs, lambda o, t: np.clip(policy(o, env) + offsets[:, t], -1.0, 1.0)


def rollout_with_offsets(make_policy, gapset: GapSet, tasks, offsets: np.ndarray, pass_bonus: float):
    """Fly ``tasks`` (one per row of ``offsets`` [N, T, 4]) with the policy's action plus the
    offsets, clipped to [-1, 1]; return (return + bonus on a pass, passed) per rollout."""
    env, obs, act = _offset_env(make_policy, gapset, tasks, offsets)
    ret, ok, _, _ = fly(env, obs, act, offsets.shape[1])
    return ret + pass_bonus * ok, ok


def record_states(make_policy, gapset: GapSet, tasks, offsets: np.ndarray) -> tuple[list[dict], np.ndarray]:
    """Fly ``tasks`` with the policy plus ``offsets`` [N, T, 4] as :func:`rollout_with_offsets`
    does and record each rollout's states, from the start to its last step, in the informed-reset
    dataset's fields (sim_bridge.informed_reset: world NED, the thrust as thrust-to-weight, the
    acceleration by finite differences). Returns (per-rollout state dicts, passed [N])."""
    n = len(offsets)
    env, obs, act = _offset_env(make_policy, gapset, tasks, offsets)
    weight = env.params.weight_n
    log = {k: [] for k in ("p_m", "v_m_s", "q_wxyz", "omega_rad_s", "twr")}

    def snap():
        for k, v in (("p_m", env.p), ("v_m_s", env.v), ("q_wxyz", env.q), ("omega_rad_s", env.w),
                     ("twr", env.f.sum(axis=1) / weight)):
            log[k].append(np.array(v, dtype=np.float32))

    snap()
    _, ok, length, _ = fly(env, obs, act, offsets.shape[1], after_step=snap)  # states 0..length: the last is terminal
    arr = {k: np.stack(v, axis=1) for k, v in log.items()}  # [N, steps + 1, ...]
    out = []
    for i in range(n):
        m = int(length[i])
        st = {k: v[i, :m] for k, v in arr.items()}
        st["a_m_s2"] = np.diff(arr["v_m_s"][i, :m + 1], axis=0) / CONTROL_DT_S
        out.append(st)
    return out, ok


def perturb_search(make_policy, gaps: str | GapSet = "hard", seed: int = 1, min_bank_deg: float = 60.0,
                   geometries: list[str] | None = None, cfg: SearchConfig = SearchConfig(),
                   passes: bool = False, progress=None, save_bank: str | None = None) -> dict:
    """Evaluate the policy on 1000 seeded episodes, take the failed ones (``passes``: the passed
    ones) needing at least ``min_bank_deg`` of bank (of ``geometries``, default all) and search
    (``passes``: sample once about zero) for offsets that make them pass. ``make_policy()``
    returns a fresh evaluation policy (training.evaluate.Policy) each time. ``save_bank``: write the
    best pass found for each task, flown again and recorded, as an informed-reset dataset (.npz)."""
    gapset = load_gapset(gaps) if isinstance(gaps, str) else gaps
    t0 = time.perf_counter()
    rec = run_episodes(make_policy(), gapset, 1000, seed=seed)
    names = list(gapset.names)
    if geometries:
        unknown = sorted(set(geometries) - set(names))
        if unknown:
            raise ValueError(f"unknown geometries {unknown}; the set has {names}")
    want = np.isin(rec.gap_index, [names.index(g) for g in (geometries or names)])
    passed = rec.outcome == SUCCESS
    pick = np.flatnonzero(want & (rec.tilt_deg >= min_bank_deg) & (passed if passes else ~passed))[:cfg.tasks]
    if len(pick) == 0:
        raise ValueError("no episode matches (bank, geometry, outcome)")
    tasks = sample_episodes(gapset, 1000, seed).take(pick)
    m, k = len(pick), cfg.samples
    rep = tasks.take(np.repeat(np.arange(m), k))
    rng = np.random.default_rng(cfg.seed)
    mu = np.zeros((m, cfg.horizon, 4))
    sig = np.full_like(mu, cfg.sigma)
    found = np.zeros(m, dtype=bool)
    best_score, best_offsets = np.full(m, -np.inf), np.zeros_like(mu)  # the best pass found per task
    n_elite = max(int(round(k * cfg.elite_fraction)), 2)
    history = []
    for it in range(1 if passes else cfg.iterations):
        a = mu[:, None] + sig[:, None] * _smooth_noise(rng, (m, k, cfg.horizon, 4))
        score, ok = rollout_with_offsets(make_policy, gapset, rep, a.reshape(m * k, cfg.horizon, 4), cfg.pass_bonus)
        score, ok = score.reshape(m, k), ok.reshape(m, k)
        found |= ok.any(axis=1)
        best_pass = np.where(ok, score, -np.inf)
        j = np.argmax(best_pass, axis=1)
        better = ok.any(axis=1) & (best_pass[np.arange(m), j] > best_score)
        best_score[better] = best_pass[better, j[better]]
        best_offsets[better] = a[better, j[better]]
        history.append({"iteration": it, "tasks_with_a_pass": int(found.sum()), "sample_pass_rate": float(ok.mean())})
        if progress:
            progress(history[-1], time.perf_counter() - t0)
        elite = np.take_along_axis(a, np.argsort(-score, axis=1)[:, :n_elite, None, None], axis=1)
        mu, sig = elite.mean(axis=1), np.maximum(elite.std(axis=1), 0.02)
    bins, labels = tilt_bins(rec.tilt_deg[pick])
    gi = rec.gap_index[pick]

    def split(mask_of):  # per group: tasks, those with a pass found, the last iteration's pass rate
        return {key: {"tasks": int(m_.sum()), "with_a_pass": int(found[m_].sum()),
                      "sample_pass_rate": round(float(ok[m_].mean()), 4)}
                for key, m_ in mask_of if m_.any()}

    res = {"mode": "robustness of passes" if passes else "search on failures", "seed": seed,
           "min_bank_deg": min_bank_deg, "tasks": m, "samples_per_iteration": k, "sigma": cfg.sigma,
           "rollouts": int(m * k * len(history)), "tasks_with_a_pass": int(found.sum()),
           "per_tilt_deg": split((lab, bins == i) for i, lab in enumerate(labels)),
           "per_geometry": split((name, gi == g) for g, name in enumerate(names)),
           "history": history, "wall_s": round(time.perf_counter() - t0, 1)}
    if passes:
        res["perturbed_pass_rate"] = history[0]["sample_pass_rate"]
    if save_bank:
        keep = np.flatnonzero(found)
        if len(keep) == 0:
            raise ValueError("no pass found: nothing to save")
        states, ok_again = record_states(make_policy, gapset, tasks.take(keep), best_offsets[keep])
        if not ok_again.all():  # the simulator is deterministic: a found pass flies again
            raise RuntimeError(f"{int((~ok_again).sum())} of the found passes did not fly again")
        tk = tasks.take(keep)
        bank = StateBank.from_trajectories(
            gapset.name, names,
            [{"gap_index": tk.gap_index[i], "roll_rad": tk.roll_rad[i], "yaw_rad": tk.yaw_rad[i],
              "center_m": tk.center_m[i], "subspace": tk.subspace[i]} for i in range(len(keep))], states)
        bank.save(save_bank)
        res["saved_bank"] = {"path": str(save_bank), "trajectories": bank.n_trajectories, "states": bank.n_states}
    return res
