"""Where do two policies' actions differ? Along the flights of one of them (the driver), every other
model is asked for its action on the same observations (a pixel model sees the same frames and keeps
its memory along the driver's flight), and the mean square difference to the driver's action is
reported per normalised action (thrust, roll, pitch, yaw rate), by distance in front of the wall's
centre plane, with the share of it in a --smooth-steps centred moving average over each flight
(the rest: step-to-step jitter), and how much each model's actions change from step to step. Session 24: the student (pixels) against the point teacher it came from.

    python scripts/action_gap.py --driver models/pixel.onnx --models models/point_hard.onnx --episodes 300 --json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_bridge.env import EnvConfig, GapVecEnv  # noqa: E402
from sim_bridge.gapset import load_gapset  # noqa: E402
from training.evaluate import OnnxEvalPolicy  # noqa: E402
from training.lookahead import settle_episodes  # noqa: E402

EDGES_M = (-np.inf, -2.0, -1.0, -0.5, -0.25, 0.0, np.inf)  # signed distance along the wall normal, m (< 0: in front)


def fly(driver: OnnxEvalPolicy, others: dict[str, OnnxEvalPolicy], env: GapVecEnv, tasks) -> dict:
    """Fly ``tasks`` with the driver; return per step [T, N] the alive mask and wall distance, the
    driver's actions and each other model's [T, N, 4], and the per-episode success."""
    n = len(tasks)
    obs, _ = env.reset(options={"tasks": tasks})
    for p in (driver, *others.values()):
        p.reset(n)
    ok, done = np.zeros(n, bool), np.zeros(n, bool)
    alive, xg, acts = [], [], {k: [] for k in ("driver", *others)}
    for _ in range(env.cfg.max_episode_steps):
        alive.append(env._active.copy())
        xg.append(env.xg.copy())
        a = driver(obs, env)
        acts["driver"].append(a)
        for k, p in others.items():
            acts[k].append(p(obs, env))
        obs, _, term, trunc, info = env.step(a)
        if settle_episodes(env, term, trunc, info, ok, done):
            break
    return {"alive": np.stack(alive), "xg": np.stack(xg), "ok": ok, **{k: np.stack(v) for k, v in acts.items()}}


def moving_average(x: np.ndarray, k: int) -> np.ndarray:
    """Centred k-step moving average over axis 0 of [T, N, 4] (zeros outside, as np.convolve 'same')."""
    c = np.cumsum(np.pad(x, [(k // 2 + 1, k - k // 2 - 1)] + [(0, 0)] * (x.ndim - 1)), axis=0)
    return (c[k:] - c[:-k]) / k


def step_to_step(f: dict, name: str) -> list[float]:
    """Mean square change of model ``name``'s actions from one step to the next, per action."""
    both = f["alive"][1:] & f["alive"][:-1]
    return [round(float(v), 6) for v in ((f[name][1:] - f[name][:-1]) ** 2)[both].mean(0)]


def gap_summary(f: dict, name: str, smooth: int) -> dict:
    """The mean square difference of model ``name`` to the driver, over the alive steps."""
    d = np.where(f["alive"][..., None], f[name] - f["driver"], 0.0)
    m = f["alive"]
    sm = moving_average(d, smooth)
    bins = {}
    for lo, hi in zip(EDGES_M[:-1], EDGES_M[1:]):
        sel = m & (f["xg"] >= lo) & (f["xg"] < hi)
        bins[f"[{lo:g}, {hi:g}) m"] = round(float((d[sel] ** 2).sum(-1).mean()), 6) if sel.any() else None
    return {"msd_sum": round(float((d[m] ** 2).sum(-1).mean()), 6),
            "msd_per_action": [round(float(v), 7) for v in (d[m] ** 2).mean(0)],
            "by_wall_distance": bins,
            "smooth_share": round(float((sm[m] ** 2).sum() / max((d[m] ** 2).sum(), 1e-30)), 3),
            "step_to_step": step_to_step(f, name)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--driver", required=True, help="the model that flies (ONNX)")
    ap.add_argument("--models", nargs="+", required=True, help="models asked along its flights (ONNX)")
    ap.add_argument("--gaps", default="hard")
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--seed", type=int, default=77, help="of the tasks (default 77: none of the evaluations' seeds)")
    ap.add_argument("--smooth-steps", type=int, default=5, help="the moving average's width (default 5)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.episodes < 1 or a.smooth_steps < 1:
        ap.error("--episodes and --smooth-steps must be >= 1")
    driver = OnnxEvalPolicy(a.driver, a.threads)
    others = {m: OnnxEvalPolicy(m, a.threads) for m in a.models}
    pixels = driver.pixels or any(p.pixels for p in others.values())
    env = GapVecEnv(a.episodes, load_gapset(a.gaps), config=EnvConfig(informed_reset_prob=0.0), autoreset=False,
                    pixels=pixels)
    f = fly(driver, others, env, env.tasks.sample(np.random.default_rng(a.seed), a.episodes))
    res = {"driver": a.driver, "driver_success": round(float(f["ok"].mean()), 4),
           "driver_step_to_step": step_to_step(f, "driver"), "episodes": a.episodes,
           "seed": a.seed, "models": {m: gap_summary(f, m, a.smooth_steps) for m in a.models}}
    if a.json:
        print(json.dumps(res))
    else:
        print(f"{a.driver} flew {a.episodes} episodes ({res['driver_success']:.1%} passed)")
        for m, r in res["models"].items():
            print(f"  {m}: mean square difference {r['msd_sum']:.5f} (per action {r['msd_per_action']}), "
                  f"{r['smooth_share']:.0%} of it smooth; by wall distance {r['by_wall_distance']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
