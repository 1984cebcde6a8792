#!/usr/bin/env python
"""Does a persistent "aim shift" search label better than the one-step lookahead? (session 20)

The one-step search (training/lookahead.py) perturbs the teacher's action for one step and lets
the teacher fly the rest; it saturates near 89% of `hard` from 1.5 m (91% from 3 m). This script
searches a different, persistent perturbation: the teacher flies each copy with its gap points
moved (DY, DZ along the gap's axes, m; a roll DROLL about the gap's normal, rad) and its body
velocity scaled by (1 - DV), all held for the whole flight ahead, an MPC over four parameters with
the simulator as the model and the teacher as the low-level controller. The shift chosen at one
step is kept as a candidate at the next (and the candidates are drawn around it), so the search
can always continue the plan it chose; the teacher unshifted is always a candidate too. With
``--mix M`` the last M of the K candidates are the one-step action offsets (sigma 0.1) at the
current shift instead.

usage: scripts/aim_shift_search.py [--episodes 300] [--seed 1] [--candidates 32]
           [--sigma DY DZ DROLL DV] [--mix M] [--near-m 1.5] [--horizon 60] [--json]

Measured in session 20 (300 seed-1 `hard` episodes around models/point_hard.onnx; the one-step
search on the same episodes: 89.3% from 1.5 m, 91.0% from 3 m with horizon 90): this script with
the defaults 84.3%, with --mix 16 89.3%. A first version of it (other random draws: repeats differ
by 1-1.5 points) measured shifts only 85.7% (sigma 0.02 0.02 0.05 0), 84.3% (0.05 0.05 0.1 0), 85.3%
(0.01 0.01 0.02 0); with --mix 16 88.3%; the velocity scale alone (0 0 0 0.1) 80.0%, with --mix 16
88.0%; all four with --mix 16 from 3 m (horizon 90) 90.7%. The persistent shift does not beat the
one-step search: both saturate at 89-91%.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from sim_bridge.env import GapVecEnv
from training.lookahead import LookaheadConfig, LookaheadPolicy, flight_scores, ghost_copies


def shift_points(pts: np.ndarray, frames, shift: np.ndarray) -> np.ndarray:
    """Gap points ``pts`` [n, 32, 3] (body FRD, m) moved by ``shift`` [n, 3] = (dy, dz along the
    gap's y / z axes, m; droll about the gap's normal through its centre, rad). ``frames`` has
    ``R_wb``, ``R_wg``, ``center`` and ``p`` for the same n envs (a GapVecEnv or a slice of one)."""
    A = np.einsum("nji,njk->nik", frames.R_wb, frames.R_wg)  # the gap's axes in body coordinates
    ey, ez, k = A[:, :, 1], A[:, :, 2], A[:, None, :, 0]
    c = np.einsum("nji,nj->ni", frames.R_wb, frames.center - frames.p)[:, None]  # gap centre, body
    r = pts.astype(np.float64) - c
    th = shift[:, 2][:, None, None]
    r = r * np.cos(th) + np.cross(k, r) * np.sin(th) + k * np.sum(k * r, -1, keepdims=True) * (1.0 - np.cos(th))
    out = r + c + shift[:, 0, None, None] * ey[:, None] + shift[:, 1, None, None] * ez[:, None]
    return out.astype(np.float32)


def shifted_obs(obs: dict, frames, shift: np.ndarray) -> dict:
    """``obs`` with the gap points moved by ``shift[:, :3]`` and the body velocity (proprio 2:5)
    scaled by ``1 - shift[:, 3]``."""
    out = dict(obs)
    out["gap_points"] = shift_points(obs["gap_points"], frames, shift[:, :3])
    pro = obs["proprio"].copy()
    pro[:, 2:5] *= (1.0 - shift[:, 3:4]).astype(np.float32)
    out["proprio"] = pro
    return out


class _Rows:
    """The frames of some envs of a GapVecEnv, for :func:`shift_points`."""

    def __init__(self, env: GapVecEnv, idx: np.ndarray):
        self.R_wb, self.R_wg, self.center, self.p = env.R_wb[idx], env.R_wg[idx], env.center[idx], env.p[idx]


class AimShiftSearch(LookaheadPolicy):
    """The teacher ``act(obs) -> actions [n, 4]`` (normalised) with the persistent-shift search
    near the wall; the shift chosen per episode is state (``reset`` clears it)."""

    def __init__(self, act, gapset, config: LookaheadConfig, sigma=(0.02, 0.02, 0.05, 0.0), mix: int = 0):
        super().__init__(lambda obs, env: act(obs), gapset, config)
        self.act = act
        self.sigma = np.asarray(sigma, dtype=np.float64)
        if self.sigma.shape != (4,) or np.any(self.sigma < 0):
            raise ValueError("sigma needs four values >= 0: dy dz droll dv")
        if not 0 <= mix <= config.candidates - 2:
            raise ValueError(f"mix must be in [0, candidates - 2], got {mix}")
        self.mix = int(mix)
        self.shift = np.zeros((0, 4))

    def reset(self, n: int, mask=None) -> None:
        if mask is None or len(self.shift) != n:
            self.shift = np.zeros((n, 4))
        else:
            self.shift[mask] = 0.0

    def act_and_label(self, obs: dict, env: GapVecEnv):
        act = np.asarray(self.act(shifted_obs(obs, env, self.shift)), dtype=np.float64)
        near = np.flatnonzero(env._active & (env.xg >= -self.cfg.near_m))
        per = max(1, self.cfg.max_copies // self.cfg.candidates)  # copies flown at once (memory)
        for s in range(0, len(near), per):
            idx = near[s:s + per]
            act[idx] = self._search_shift(obs, env, idx)
        return act, act.copy()

    def _search_shift(self, obs, env, idx):
        K, m = self.cfg.candidates, len(idx)
        copies, cobs = ghost_copies(env, np.repeat(idx, K), self.env_config)
        cur = self.shift[idx]
        sh = cur[:, None] + self.rng.normal(0.0, 1.0, (m, K, 4)) * self.sigma
        sh[:, 0] = cur  # continue the plan chosen at the last step
        sh[:, 1] = 0.0  # the teacher as it is
        off = np.zeros((m, K, 4))
        if self.mix:
            sh[:, K - self.mix:] = cur[:, None]
            off[:, K - self.mix:] = self.rng.normal(0.0, self.cfg.sigma, (m, self.mix, 4))
        shf, offf = sh.reshape(m * K, 4), off.reshape(m * K, 4)
        first = [True]

        def base(o, e):
            a = np.asarray(self.act(shifted_obs(o, e, shf)), dtype=np.float64)
            if first[0]:  # the one-step offsets, on the first step only
                first[0] = False
                a = np.clip(a + offf, -1.0, 1.0)
            return a

        score = flight_scores(copies, cobs, base, np.zeros((m * K, 4)), 0, self.cfg.horizon,
                              self.cfg.w_margin, self.cfg.margin_scale_m).reshape(m, K)
        best = score.argmax(axis=1)
        self.searched += m
        self.changed += int((best > 0).sum())
        self.shift[idx] = sh[np.arange(m), best]
        o = {k: v[idx] for k, v in obs.items()}
        a = np.asarray(self.act(shifted_obs(o, _Rows(env, idx), self.shift[idx])), dtype=np.float64)
        return np.clip(a + off[np.arange(m), best], -1.0, 1.0)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="models/point_hard.onnx", help="point teacher (ONNX)")
    p.add_argument("--gaps", default="hard")
    p.add_argument("--episodes", type=int, default=300)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--candidates", type=int, default=32)
    p.add_argument("--sigma", type=float, nargs=4, default=(0.02, 0.02, 0.05, 0.0), metavar=("DY", "DZ", "DROLL", "DV"))
    p.add_argument("--mix", type=int, default=0)
    p.add_argument("--near-m", type=float, default=1.5)
    p.add_argument("--horizon", type=int, default=60)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if a.episodes < 1 or a.candidates < 2:
        p.error("--episodes must be >= 1 and --candidates >= 2")

    from gaprt.policy import OnnxPolicy
    from sim_bridge.gapset import load_gapset
    from training.evaluate import run_episodes

    teacher = OnnxPolicy(a.model)
    gs = load_gapset(a.gaps)
    la = LookaheadConfig(candidates=a.candidates, near_m=a.near_m, horizon=a.horizon)
    try:
        pol = AimShiftSearch(lambda obs: teacher(obs)[0], gs, la, sigma=a.sigma, mix=a.mix)
    except ValueError as e:
        p.error(str(e))
    t0 = time.perf_counter()
    s = run_episodes(pol, gs, episodes=a.episodes, seed=a.seed, batch=a.episodes).summary()
    res = {"model": a.model, "gaps": a.gaps, "episodes": a.episodes, "seed": a.seed, "candidates": a.candidates,
           "sigma": list(a.sigma), "mix": a.mix, "near_m": a.near_m, "horizon": a.horizon,
           "success_rate": s["success_rate"],
           "per_tilt_deg": {k: v["success_rate"] for k, v in s["per_tilt_deg"].items()},
           "changed": pol.changed, "searched": pol.searched, "wall_s": round(time.perf_counter() - t0, 1)}
    if a.json:
        print(json.dumps(res))
    else:
        bins = " / ".join(f"{100 * v:.0f}" for v in res["per_tilt_deg"].values())
        print(f"aim-shift search on {a.episodes} seed-{a.seed} {a.gaps} episodes: {100 * res['success_rate']:.1f}% "
              f"(by bank bin {bins}%; a candidate other than the current shift won {pol.changed} of {pol.searched} "
              f"searches; "
              f"{res['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
