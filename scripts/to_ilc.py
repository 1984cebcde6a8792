#!/usr/bin/env python
"""TO+PID with iterative learning control (ILC) of its reference, in ghost-wall copies (session 20).

TO+PID plans once per episode and tracks the plan; its tracker lags the plan and the plan grazes
the gap's edges. Because the simulator is deterministic, the same flight can be flown again in
copies of the env: each ILC iteration flies the tracked reference from the episode's start state
in ghost-wall copies, measures the position and velocity error against the plan at every step,
and moves the reference used SHIFT steps earlier by GAIN x that error. The real episode then
tracks the reference of the iteration that scored best (a pass with clearance, else the largest
clearance), so the score is the share of episodes where some iteration passed.

usage: scripts/to_ilc.py [--episodes 100] [--seed 0] [--iterations 6] [--gain 0.3] [--shift 3] [--json]

Measured in session 20 (100 seed-0 `hard` episodes; TO+PID on them 36%, and iteration 0 in the
copies 36% too: the copies fly what the episode flies): the defaults (gain 0.3, shift 3, 6
iterations) 56%; shift 1 / 0: 50% / 46%; gain 0.7, shift 1, 8 iterations: 42%; gain 0.15, 10
iterations: 57% (by bank bin 55 / 71 / 75 / 77 / 88 / 12%), ~35 s each. The iterations diverge
after the first one to three (the copies' pass rate falls to 0-17% by the last), so the gain is
the best-of; the 22% that leave the box never improve and the 75-90 deg bin stays at 0-12%. On
1000 seed-0 episodes (gain 0.15, 10 iterations, 321 s): 62.3% against TO+PID's 32.0%, 75-90 deg
21% (TO+PID 3%). Not the expert the student needs (the one-step search around the teacher passes
89-91%).
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from gaprt.contract import CONTROL_DT_S
from sim_bridge.env import EnvConfig, GapVecEnv
from training.baselines import ToPidPolicy
from training.evaluate import run_episodes
from training.lookahead import clearance_margin, settle_episodes
from training.tracking import SE3TrackingController


class ToIlc(ToPidPolicy):
    """TO+PID whose reference is corrected by ILC in ghost-wall copies before the episode flies it."""

    def __init__(self, gaps, iters: int = 6, gain: float = 0.3, shift: int = 3, **kw):
        super().__init__(gaps, **kw)
        if abs(self.lookahead_s - CONTROL_DT_S) > 1e-12:
            raise ValueError("ToIlc reads the plan one control step behind the reference: lookahead_s must be "
                             f"{CONTROL_DT_S} s")
        self.iters, self.gain, self.shift = iters, gain, shift
        self.log = []  # (iteration, the copies' pass rate, the best-so-far pass rate), per planning

    def _plan(self, env):
        super()._plan(env)
        if self.iters <= 0:
            return
        n = env.num_envs
        S = len(self._ref["p"])
        # the plan itself at each step's time k * dt: ToPidPolicy sampled the reference one step
        # ahead (its default lookahead_s = 0.02 s), so the plan at step k is the reference at k - 1
        target_p = np.roll(self._ref["p"], 1, axis=0)
        target_v = np.roll(self._ref["v"], 1, axis=0)
        target_p[0], target_v[0] = env.p, env.v
        best = {k: v.copy() for k, v in self._ref.items()}
        best_score = np.full(n, -np.inf)
        ref = {k: v.copy() for k, v in self._ref.items()}
        cfg = EnvConfig(**{**env.cfg.__dict__, "ghost_wall": True, "informed_reset_prob": 0.0})
        for it in range(self.iters + 1):
            cp = GapVecEnv(n, env.gapset, config=cfg, params=env.params, autoreset=False)
            cp.copy_state_from(env, np.arange(n))
            ctl = SE3TrackingController(n, self.gains)
            P, V = np.repeat(env.p[None], S, axis=0), np.repeat(env.v[None], S, axis=0)  # flown states [S, n, 3]
            flying = np.ones((S, n), bool)  # the copy still flew at that step (no error to learn from after)
            ok, done = np.zeros(n, bool), ~cp._active.copy()
            for k in range(S - 1):
                act = ctl.action(cp.p, cp.v, cp.R_wb, ref["p"][k], ref["v"][k], ref["a"][k], ref["R"][k], ref["omega"][k])
                _, _, term, trunc, info = cp.step(act)
                alive = ~done
                P[k + 1][alive], V[k + 1][alive] = cp.p[alive], cp.v[alive]
                flying[k + 1] = alive
                if settle_episodes(cp, term, trunc, info, ok, done):
                    flying[k + 2:] = False
                    break
            c = cp.min_clearance
            score = (ok & (c > 0)) + 0.5 * clearance_margin(c, 0.02)
            better = score > best_score
            for key in ref:
                best[key][:, better] = ref[key][:, better]
            best_score = np.maximum(best_score, score)
            self.log.append((it, float(np.mean(ok & (c > 0))), float(np.mean(best_score >= 1.0))))
            if it == self.iters:
                break
            # P-type ILC: correct the reference used at step k by the error at step k + shift
            for key, target, flown in (("p", target_p, P), ("v", target_v, V)):
                e = np.where(flying[..., None], target - flown, 0.0)
                e = np.concatenate([e[self.shift:], np.repeat(e[-1:], self.shift, axis=0)])
                ref[key] = ref[key] + self.gain * e
        self._ref = best
        self._ctl = SE3TrackingController(n, self.gains)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--gaps", default="hard")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--iterations", type=int, default=6)
    p.add_argument("--gain", type=float, default=0.3)
    p.add_argument("--shift", type=int, default=3, help="control steps between a reference point and the error it corrects")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if a.episodes < 1 or a.iterations < 0 or a.shift < 0 or not 0.0 < a.gain <= 1.0:
        p.error("--episodes >= 1, --iterations >= 0, --shift >= 0 and 0 < --gain <= 1")
    pol = ToIlc(a.gaps, iters=a.iterations, gain=a.gain, shift=a.shift, workers=a.workers)
    t0 = time.perf_counter()
    s = run_episodes(pol, a.gaps, episodes=a.episodes, seed=a.seed, batch=a.episodes).summary()
    res = {"gaps": a.gaps, "episodes": a.episodes, "seed": a.seed, "iterations": a.iterations, "gain": a.gain,
           "shift": a.shift, "success_rate": s["success_rate"], "out_of_box_rate": s.get("out_of_box_rate"),
           "per_tilt_deg": {k: v["success_rate"] for k, v in s["per_tilt_deg"].items()},
           "copies_pass_rate": [r[1] for r in pol.log], "best_so_far": [r[2] for r in pol.log],
           "wall_s": round(time.perf_counter() - t0, 1)}
    if a.json:
        print(json.dumps(res))
    else:
        print(f"TO+ILC on {a.episodes} seed-{a.seed} {a.gaps} episodes: {100 * res['success_rate']:.1f}% "
              f"(copies per iteration: {' / '.join(f'{100 * x:.0f}' for x in res['copies_pass_rate'])}%; "
              f"{res['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
