"""Built-in baseline policies for `gaprt-train evaluate --policy NAME`."""
from __future__ import annotations

import sys
import time

import numpy as np

from gaprt.contract import HOVER_ACTION


class HoverPolicy:
    """Holds the hover action: the floor every learned policy must beat (it never crosses)."""

    pixels = False

    def reset(self, n: int, mask=None) -> None:
        pass

    def __call__(self, obs: dict, env) -> np.ndarray:
        return np.tile(HOVER_ACTION, (len(obs["proprio"]), 1))


def solve_job(args):
    """One plan in a worker process: ``(TaskSpec, Gap, overrides[, warm_start])`` ->
    ``(trajectory, converged, solve seconds)`` (the optimizer limits its BLAS to one thread)."""
    from .trajopt import solve

    spec, gap, overrides, *warm = args
    t0 = time.perf_counter()
    res = solve(spec, gap, warm_start=warm[0] if warm else None, **overrides)
    return res.trajectory, bool(res.converged), time.perf_counter() - t0


class ToPidPolicy:
    """The paper's model-based baseline "TO+PID": at the start of each episode the
    whole-body trajectory optimizer plans from the actual start state to past the wall
    (solved in parallel over episodes), then the SE(3) tracking controller follows the
    plan with the policy's commands and limits. The reference is read ahead of time to
    compensate the lags: ``lookahead_s`` for position/velocity/acceleration/attitude (the
    control period's zero-order hold and the motors), ``rate_lookahead_s`` for the body-rate
    feed-forward (the rate loop, ~2ζ/ωn = 50 ms, plus the hold). Tuned on 200 seeded 'hard'
    episodes over lookaheads {0.02, 0.04} x {0.05, 0.07} s and gains kr {5, 8, 12},
    kp {4, 8}, kv/kp {0.6, 0.9}: the defaults were best (19.5% success there).

    ``stay_in_box``: plan inside the env's world box (``TrajOptConfig.box_m``); measured on 100
    seed-0 'hard' episodes: 34% against 36%, none out of the box against 22% (they collide instead).

    ``margin_m``: the planner's clearance inside every gap edge. The optimizer minimises
    time, so its plans graze the edge by exactly this much and the tracker's error decides
    the outcome: on 200 seeded episodes, 'simple' succeeded 30% / 52% / 55% with 0.5 / 2 /
    3.5 cm and 'hard' 16% / 31% with 0.5 / 1.5 cm (the hard rectangle leaves 3 cm a side
    when the body is aligned, so 1.5 cm is about the most it allows)."""

    pixels = False

    def __init__(self, gaps, workers: int | None = None, lookahead_s: float = 0.02, rate_lookahead_s: float = 0.07,
                 gains=None, progress: bool = False, margin_m: float = 0.015, stay_in_box: bool = False):
        import os

        from sim_bridge.gapset import load_gapset

        self.gapset = load_gapset(gaps) if isinstance(gaps, str) else gaps
        self.workers = workers or os.cpu_count() or 1
        self.lookahead_s = lookahead_s
        self.rate_lookahead_s = rate_lookahead_s
        self.progress = progress
        self.margin_m = float(margin_m)
        self.stay_in_box = bool(stay_in_box)
        from .tracking import TrackingGains

        self.gains = gains or TrackingGains()
        self.converged = np.zeros(0, dtype=bool)

    def reset(self, n: int, mask=None) -> None:
        self._ref = None
        self._k = 0

    def _plan(self, env) -> None:
        import multiprocessing as mp

        from gaprt.contract import CONTROL_DT_S

        from .tracking import SE3TrackingController
        from .trajopt import TaskSpec

        n = env.num_envs
        over = dict(margin_m=self.margin_m)
        if self.stay_in_box:  # plan inside the env's world box (an episode whose centre leaves it ends)
            b = env.cfg.box
            over["box_m"] = (b.behind_m, b.past_m, b.lateral_m, b.vertical_m)
        jobs = [(TaskSpec(p0=env.p[i].copy(), v0=env.v[i].copy(), center=env.center[i].copy(),
                          roll_rad=float(env.roll[i]), yaw_rad=float(env.yaw[i])),
                 self.gapset.gaps[int(env.gap_index[i])], over) for i in range(n)]
        out = []
        t0 = time.perf_counter()
        with mp.get_context("fork").Pool(self.workers) as pool:
            for res in pool.imap(solve_job, jobs, chunksize=4):
                out.append(res)
                if self.progress and (len(out) % max(n // 10, 1) == 0 or len(out) == n):
                    print(f"  TO+PID: planned {len(out)}/{n} trajectories ({time.perf_counter() - t0:.0f} s)",
                          file=sys.stderr, flush=True)
        self.converged = np.array([c for _, c, _ in out])
        S = env.cfg.max_episode_steps + 1
        ts = np.arange(S) * CONTROL_DT_S + self.lookahead_s
        keys = ("p", "v", "a", "R", "omega")
        ref = {k: np.zeros((S, n) + ((3, 3) if k == "R" else (3,))) for k in keys}
        for i, (traj, _, _) in enumerate(out):
            smp = traj.sample(ts)
            smp["omega"] = traj.sample(ts - self.lookahead_s + self.rate_lookahead_s)["omega"]
            past = ts > traj.duration  # after the plan ends: coast along its final velocity
            for k in keys:
                ref[k][:, i] = smp[k]
            ref["p"][past, i] = smp["p"][past] + (ts[past] - traj.duration)[:, None] * smp["v"][past]
            ref["a"][past, i] = 0.0
            ref["omega"][past, i] = 0.0
        self._ref = ref
        self._ctl = SE3TrackingController(n, self.gains)

    def __call__(self, obs: dict, env) -> np.ndarray:
        if self._ref is None:
            self._plan(env)
        k = min(self._k, len(self._ref["p"]) - 1)
        r = self._ref
        act = self._ctl.action(env.p, env.v, env.R_wb, r["p"][k], r["v"][k], r["a"][k], r["R"][k], r["omega"][k])
        self._k += 1
        return act


def _to_mpc(gaps):
    from .replan import ReplanPolicy

    return ReplanPolicy(gaps)


BASELINES = {"hover": lambda gaps: HoverPolicy(), "to-pid": lambda gaps: ToPidPolicy(gaps, progress=True),
             "to-pid-box": lambda gaps: ToPidPolicy(gaps, progress=True, stay_in_box=True), "to-mpc": _to_mpc}


def make_baseline(name: str, gaps: str):
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; choose from {', '.join(sorted(BASELINES))}")
    return BASELINES[name](gaps)
