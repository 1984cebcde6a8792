"""Receding-horizon "TO-MPC" (``gaprt-train evaluate --policy to-mpc``): the whole-body trajectory
optimizer re-planned from the vehicle's current state every ``every`` control steps (default every
step), the SE(3) tracking controller following the newest plan in between.

TO+PID (:class:`training.baselines.ToPidPolicy`) plans once per episode and tracks the plan open
loop. Here each re-plan starts where the vehicle is (position, velocity and the acceleration it
has now: thrust, drag and gravity) and is warm-started from the rest of the last plan
(:func:`training.trajopt.shift_plan`), up to the first crossing piece; from the second crossing
piece on the last plan is tracked. Measured (docs/teacher-experiments.md, session 20): 14% of 100
seed-0 `hard` episodes against TO+PID's 36%: the time-optimal plans leave the tracker no
authority, each new plan starts with body rates the lagging vehicle does not have, and about half
the re-plans fail the optimizer's checks. Kept as a reproducible baseline, not as an expert.
"""
from __future__ import annotations

import multiprocessing as mp
import os

import numpy as np

from gaprt.contract import CONTROL_DT_S, GRAVITY_NED


class ReplanPolicy:
    """Batched receding-horizon planner + tracker over a :class:`sim_bridge.env.GapVecEnv`
    (world NED, SI units). ``every``: control steps (20 ms) between re-plans of an env;
    ``workers``: solver processes (fork). A plan that fails the optimizer's exact checks replaces
    the current one only when there is none."""

    pixels = False

    def __init__(self, gaps, workers: int | None = None, every: int = 1, replan_until_xg_m: float = 0.0,
                 lookahead_s: float = 0.02, rate_lookahead_s: float = 0.07, margin_m: float = 0.015,
                 gains=None, solver: dict | None = None, warm_solver: dict | None = None):
        from sim_bridge.gapset import load_gapset

        from .tracking import TrackingGains

        if every < 1:
            raise ValueError("every must be >= 1 control step")
        self.gapset = load_gapset(gaps) if isinstance(gaps, str) else gaps
        self.workers = workers or os.cpu_count() or 1
        self.every = int(every)
        self.replan_until_xg_m = float(replan_until_xg_m)
        self.lookahead_s = float(lookahead_s)
        self.rate_lookahead_s = float(rate_lookahead_s)
        self.overrides = dict(margin_m=float(margin_m), **(solver or {}))
        from .trajopt import TrajOptConfig

        self.n_after = int(self.overrides.get("n_after", TrajOptConfig.n_after))  # exit pieces of every plan
        # re-plans: the vehicle may already fly a little faster than the planning speed limit
        self.warm_overrides = dict(max_iter=100, speed_max_m_s=4.5) if warm_solver is None else dict(warm_solver)
        self.gains = gains or TrackingGains()
        self._pool = None
        self.stats = dict(solves=0, converged=0, solve_s=0.0)

    # --- lifecycle -----------------------------------------------------------------------------
    def _ensure_pool(self):
        if self._pool is None and self.workers > 1:
            self._pool = mp.get_context("fork").Pool(self.workers)
        return self._pool

    def close(self) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    def reset(self, n: int, mask=None) -> None:
        from .tracking import SE3TrackingController

        if mask is None or not hasattr(self, "trajs") or len(self.trajs) != n:
            self.trajs = [None] * n
            self.age = np.zeros(n, dtype=np.int64)
            self.since = np.full(n, 1 << 30, dtype=np.int64)
            self.ctl = SE3TrackingController(n, self.gains)
            return
        for i in np.flatnonzero(mask):
            self.trajs[i] = None
        self.age[mask] = 0
        self.since[mask] = 1 << 30
        self.ctl.reset(mask)

    # --- planning --------------------------------------------------------------------------------
    def _replan(self, env, idx: np.ndarray) -> None:
        from .trajopt import TaskSpec, shift_plan

        a_now = np.einsum("nij,nj->ni", env.R_wb[idx], env.accel_body[idx]) + GRAVITY_NED
        jobs, keep = [], []
        for k, i in enumerate(idx):
            spec = TaskSpec(p0=env.p[i].copy(), v0=env.v[i].copy(), center=env.center[i].copy(),
                            roll_rad=float(env.roll[i]), yaw_rad=float(env.yaw[i]), a0=a_now[k])
            over = dict(self.overrides)
            warm = None
            if self.trajs[i] is not None:
                warm = shift_plan(self.trajs[i], self.age[i] * CONTROL_DT_S)
                n_before = warm.n_pieces - 2 - self.n_after
                if n_before < 0:  # into the second crossing piece: keep tracking the plan
                    self.since[i] = 0
                    continue
                over.update(n_before=n_before, nominal_speeds_m_s=(), **self.warm_overrides)
            jobs.append((spec, self.gapset.gaps[int(env.gap_index[i])], over, warm))
            keep.append(i)
        idx = np.asarray(keep, dtype=np.int64)
        if not jobs:
            return
        from .baselines import solve_job

        pool = self._ensure_pool()
        out = pool.map(solve_job, jobs, chunksize=max(1, len(jobs) // (4 * self.workers))) if pool else \
            [solve_job(j) for j in jobs]
        for i, (traj, ok, dt) in zip(idx, out):
            self.stats["solves"] += 1
            self.stats["converged"] += ok
            self.stats["solve_s"] += dt
            if ok or self.trajs[i] is None:
                self.trajs[i] = traj
                self.age[i] = 0
            self.since[i] = 0

    def __call__(self, obs: dict, env) -> np.ndarray:
        n = env.num_envs
        active = env._active
        want = active & (env.xg < self.replan_until_xg_m) & (self.since >= self.every)
        want |= active & np.array([t is None for t in self.trajs])
        idx = np.flatnonzero(want)
        if idx.size:
            self._replan(env, idx)
        # finished envs (not active) get their own state as the reference: their action is unused
        p_ref, v_ref, a_ref, R_ref, w_ref = env.p.copy(), env.v.copy(), np.zeros((n, 3)), env.R_wb.copy(), np.zeros((n, 3))
        for i in np.flatnonzero(active):
            traj = self.trajs[i]
            t = self.age[i] * CONTROL_DT_S
            s = traj.sample(np.array([t + self.lookahead_s, t + self.rate_lookahead_s]))
            T = traj.duration
            tq = t + self.lookahead_s
            p_ref[i], v_ref[i], a_ref[i], R_ref[i] = s["p"][0], s["v"][0], s["a"][0], s["R"][0]
            w_ref[i] = s["omega"][1]
            if tq > T:  # past the plan's end: coast along its final velocity
                p_ref[i] = s["p"][0] + (tq - T) * s["v"][0]
                a_ref[i] = 0.0
                w_ref[i] = 0.0
        act = self.ctl.action(env.p, env.v, env.R_wb, p_ref, v_ref, a_ref, R_ref, w_ref)
        self.age += 1
        self.since += 1
        return act
