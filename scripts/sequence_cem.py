#!/usr/bin/env python
"""Does a pass exist? The cross-entropy method over a whole flight's action offsets (session 21).

Every search tried so far around the teacher (one-step offsets, persistent aim shifts, TO+ILC,
TO-MPC) saturates at 89-91% of `hard`, with the gaps that need 75-90 deg of bank at 40-57%. This
script asks a different question: from an episode's start state, is there a flight at all that
passes, and how often does a strong optimiser with the simulator as its model find one?

At an episode's first step the flight is planned once, open-loop in its offsets and closed-loop
in the teacher: the teacher flies each copy of the episode (``GapVecEnv.copy_state_from``, a
ghost wall) with its action plus a piecewise-constant offset sequence (KNOTS values of 4
normalised offsets, each held KNOT_STEPS control steps; after them the teacher alone). The
cross-entropy method draws POPULATION sequences per episode from a Gaussian, keeps the ELITES
best by the lookahead's score (pass + W_MARGIN x clip(clearance / 2 cm, -1, 1)), refits the
Gaussian to them and repeats for ITERATIONS rounds; the teacher alone (all offsets zero) and the
best sequence so far are always in the population, so the result passes every episode the teacher
passes. An episode stops being optimised once its best flight passes with STOP_CLEARANCE of
clearance. The real episode then flies the teacher plus the best sequence: the simulator is
deterministic, so it flies exactly what the copy flew (``replay_mismatches`` counts otherwise).

It uses the simulator as a model, so it is an existence test and an upper reference, not a policy
that ships; its passing flights are candidates for informed-reset data and demonstrations.

usage: scripts/sequence_cem.py [--episodes 300] [--seed 1] [--population 128] [--iterations 8]
           [--knots 16] [--knot-steps 5] [--sigma 0.1] [--json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass

import numpy as np

from sim_bridge.env import SUCCESS, EnvConfig, GapVecEnv
from training.lookahead import flight_scores


@dataclass
class CEMConfig:
    population: int = 128  # offset sequences flown per episode and round (the teacher's and the best included)
    iterations: int = 8  # rounds
    elites: int = 16  # sequences the Gaussian is refitted to
    knots: int = 16  # offset values per sequence (4 each, normalised action units)
    knot_steps: int = 5  # control steps each value is held
    sigma: float = 0.1  # the Gaussian's initial std (normalised action units; the action is in [-1, 1])
    sigma_min: float = 0.01  # floor of the refitted std
    smoothing: float = 0.2  # new = (1 - smoothing) x refit + smoothing x old, for mean and std
    horizon: int = 200  # control steps a copy flies at most
    w_margin: float = 0.5
    margin_scale_m: float = 0.02
    stop_clearance_m: float = 0.01  # an episode whose best flight passes with this clearance is done
    max_copies: int = 16384  # copies flown at once (memory)
    seed: int = 0


class SequenceCEM:
    """A point teacher ``act(obs) -> actions [n, 4]`` (normalised) plus, per episode, the offset
    sequence the cross-entropy method found from its first step; for ``training.evaluate.run_episodes``.
    ``scores`` holds each planned episode's best score (``flight_scores``: > 1 is a pass),
    ``rounds`` the rounds it was optimised."""

    pixels = False

    def __init__(self, act, config: CEMConfig | None = None, env_config: EnvConfig | None = None):
        self.act = act
        self.cfg = config or CEMConfig()
        c = self.cfg
        if c.population < 3 or not 1 <= c.elites <= c.population or c.knots < 1 or c.knot_steps < 1 or c.sigma <= 0:
            raise ValueError("CEM needs population >= 3, 1 <= elites <= population, knots >= 1, "
                             "knot_steps >= 1 and sigma > 0")
        self.env_config = env_config or EnvConfig()
        self.rng = np.random.default_rng(c.seed)
        self.plan = np.zeros((0, c.knots, 4))
        self.planned = np.zeros(0, dtype=bool)
        self.scores = np.zeros(0)
        self.rounds = np.zeros(0, dtype=np.int64)

    def reset(self, n: int, mask=None) -> None:
        if mask is None or len(self.planned) != n:
            self.plan = np.zeros((n, self.cfg.knots, 4))
            self.planned = np.zeros(n, dtype=bool)
            self.scores = np.full(n, np.nan)
            self.rounds = np.zeros(n, dtype=np.int64)
        else:
            self.plan[mask], self.planned[mask], self.scores[mask], self.rounds[mask] = 0.0, False, np.nan, 0

    def offsets_at(self, plan: np.ndarray, steps: np.ndarray) -> np.ndarray:
        """The offsets [n, 4] that ``plan`` [n, knots, 4] holds at episode step ``steps`` [n] (zero after it)."""
        k = steps // self.cfg.knot_steps
        inside = k < self.cfg.knots
        out = np.zeros((len(steps), 4))
        out[inside] = plan[np.flatnonzero(inside), k[inside]]
        return out

    def __call__(self, obs: dict, env: GapVecEnv) -> np.ndarray:
        todo = np.flatnonzero(env._active & ~self.planned)
        per = max(1, self.cfg.max_copies // self.cfg.population)
        for s in range(0, len(todo), per):
            self._optimise(env, todo[s:s + per])
        act = np.asarray(self.act(obs), dtype=np.float64)
        return np.clip(act + self.offsets_at(self.plan, env.steps), -1.0, 1.0)

    def _optimise(self, env: GapVecEnv, idx: np.ndarray) -> None:
        c, m, P = self.cfg, len(idx), self.cfg.population
        cfg = EnvConfig(**{**self.env_config.__dict__, "ghost_wall": True, "informed_reset_prob": 0.0,
                           "max_episode_steps": env.cfg.max_episode_steps})
        copies = GapVecEnv(m * P, env.gapset, config=cfg, params=env.params, autoreset=False)
        src = np.repeat(idx, P)
        mean = np.zeros((m, c.knots, 4))
        std = np.full((m, c.knots, 4), c.sigma)
        best = np.zeros((m, c.knots, 4))
        best_score = np.full(m, -np.inf)
        live = np.ones(m, dtype=bool)
        rounds = np.zeros(m, dtype=np.int64)
        stop = 1.0 + c.w_margin * min(1.0, c.stop_clearance_m / c.margin_scale_m)
        for it in range(c.iterations):
            seq = mean[:, None] + std[:, None] * self.rng.normal(size=(m, P, c.knots, 4))
            seq[:, 0] = 0.0 if it == 0 else mean  # the teacher alone first, then the mean
            seq[:, 1] = best
            seq = np.clip(seq, -2.0, 2.0)
            flat = seq.reshape(m * P, c.knots, 4)
            cobs = copies.copy_state_from(env, src)
            copies.freeze(np.repeat(~live, P))

            def base(o, e, flat=flat):
                a = np.asarray(self.act(o), dtype=np.float64)
                return np.clip(a + self.offsets_at(flat, e.steps), -1.0, 1.0)

            score = flight_scores(copies, cobs, base, np.zeros((m * P, 4)), 0, c.horizon,
                                  c.w_margin, c.margin_scale_m).reshape(m, P)
            rounds[live] += 1
            top = np.argsort(-score, axis=1)[:, :c.elites]
            b = top[:, 0]
            better = live & (score[np.arange(m), b] > best_score)
            best[better] = seq[better, b[better]]
            best_score[better] = score[better, b[better]]
            el = np.take_along_axis(seq, top[:, :, None, None], axis=1)
            mean = np.where(live[:, None, None], (1 - c.smoothing) * el.mean(1) + c.smoothing * mean, mean)
            std = np.where(live[:, None, None], np.maximum((1 - c.smoothing) * el.std(1) + c.smoothing * std,
                                                           c.sigma_min), std)
            live &= best_score < stop
            if not live.any():
                break
        self.plan[idx], self.scores[idx], self.rounds[idx], self.planned[idx] = best, best_score, rounds, True


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="models/point_hard.onnx", help="point teacher (ONNX)")
    p.add_argument("--gaps", default="hard")
    p.add_argument("--episodes", type=int, default=300)
    p.add_argument("--seed", type=int, default=1)
    d = CEMConfig()
    p.add_argument("--population", type=int, default=d.population)
    p.add_argument("--iterations", type=int, default=d.iterations)
    p.add_argument("--elites", type=int, default=d.elites)
    p.add_argument("--knots", type=int, default=d.knots)
    p.add_argument("--knot-steps", type=int, default=d.knot_steps)
    p.add_argument("--sigma", type=float, default=d.sigma)
    p.add_argument("--batch", type=int, default=300, help="episodes flown at once")
    p.add_argument("--min-tilt-deg", type=float, default=0.0,
                   help="fly only the seed's episodes whose gap needs at least this bank angle (deg)")
    p.add_argument("--smoothing", type=float, default=d.smoothing)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if a.episodes < 1 or a.batch < 1:
        p.error("--episodes and --batch must be >= 1")

    from gaprt.policy import OnnxPolicy
    from sim_bridge.gapset import load_gapset
    from training.evaluate import run_episodes, sample_episodes

    teacher = OnnxPolicy(a.model)
    gs = load_gapset(a.gaps)
    cfg = CEMConfig(population=a.population, iterations=a.iterations, elites=a.elites, knots=a.knots,
                    knot_steps=a.knot_steps, sigma=a.sigma, smoothing=a.smoothing)
    try:
        pol = SequenceCEM(lambda obs: teacher(obs)[0], cfg)
    except ValueError as e:
        p.error(str(e))
    t0 = time.perf_counter()
    scores, rounds = [], []

    def progress(done, total):
        print(f"  {done}/{total} episodes, {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)

    orig_reset = pol.reset

    def reset(n, mask=None):  # keep each batch's plan records before the next batch clears them
        if len(pol.planned):
            scores.append(pol.scores.copy())
            rounds.append(pol.rounds.copy())
        orig_reset(n, mask)

    pol.reset = reset
    tasks = None
    if a.min_tilt_deg > 0:  # the first EPISODES of the seed's tasks that need at least this bank
        pool = sample_episodes(gs, 20 * a.episodes, a.seed)
        tilt = np.degrees(GapVecEnv(1, gs).task_tilt_rad(pool.gap_index, pool.roll_rad))
        tasks = pool.take(np.flatnonzero(tilt >= a.min_tilt_deg)[:a.episodes])
    rec = run_episodes(pol, gs, episodes=a.episodes, seed=a.seed, batch=a.batch, tasks=tasks)
    scores.append(pol.scores.copy())
    rounds.append(pol.rounds.copy())
    s = rec.summary()
    sc, rd = np.concatenate(scores), np.concatenate(rounds)
    ok = rec.outcome == SUCCESS
    planned_pass = sc > 1.0
    res = {"model": a.model, "gaps": a.gaps, "episodes": len(rec.outcome), "seed": a.seed,
           "min_tilt_deg": a.min_tilt_deg,
           "config": cfg.__dict__, "success_rate": s["success_rate"],
           "per_tilt_deg": {k: v["success_rate"] for k, v in s["per_tilt_deg"].items() if v["episodes"]},
           "per_geometry_tilt": s["per_geometry_tilt"],
           "planned_pass_rate": float(planned_pass.mean()),
           "replay_mismatches": int((planned_pass != ok).sum()),
           "mean_rounds": float(rd.mean()), "wall_s": round(time.perf_counter() - t0, 1)}
    if a.json:
        print(json.dumps(res))
    else:
        bins = ", ".join(f"{k}: {100 * v:.0f}%" for k, v in res["per_tilt_deg"].items())
        print(f"sequence CEM on {res['episodes']} seed-{a.seed} {a.gaps} episodes: {100 * res['success_rate']:.1f}% "
              f"(by bank bin {bins}; planned passes {100 * res['planned_pass_rate']:.1f}%, "
              f"replay mismatches {res['replay_mismatches']}; {res['mean_rounds']:.1f} rounds on average; "
              f"{res['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
