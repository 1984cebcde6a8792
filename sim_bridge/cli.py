"""`gaprt-sim`: the simulated world and the simulated PX4-style autopilot.

Subcommands:
  show    draw a gap set with the collider's cross-section to scale (PNG)
  render  render one depth + mask frame from the body-mounted fisheye (PNG)
  bench   measure the simulator: env-steps/s of the full step, or frames/s of the renderer
  serve   run the simulated autopilot over MAVLink with a camera stream
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def _add_gaps(p: argparse.ArgumentParser) -> None:
    p.add_argument("--gaps", default="hard",
                   help="gap set: a shipped name (simple, hard) or a path to a TOML gap-set file (default: hard)")


def cmd_show(args) -> int:
    from .gapset import load_gapset
    from .pictures import draw_gapset

    gs = load_gapset(args.gaps)
    draw_gapset(gs, args.out, roll_deg=args.roll)
    print(f"wrote {args.out} ({len(gs.gaps)} gaps from {gs.source})")
    return 0


def cmd_render(args) -> int:
    from .env import GapVecEnv
    from .render import save_frame_png
    from .tasks import TaskDistribution

    env = GapVecEnv(1, args.gaps, pixels=True, autoreset=False)
    rng = np.random.default_rng(args.seed)
    tasks = TaskDistribution(env.gapset).sample(rng, 1)
    if args.distance is not None:  # place the camera on the gap's axis, facing it
        tasks.p0_m[:] = tasks.center_m - args.distance * tasks.R_wg[:, :, 0]
        from .rotations import quat_from_yaw

        tasks.q0_wxyz[:] = quat_from_yaw(tasks.yaw_rad)
    obs, _ = env.reset(seed=args.seed, options={"tasks": tasks})
    g = env.gapset.gaps[int(env.gap_index[0])]
    title = (f"{env.gapset.name}/{g.name}, roll {np.rad2deg(env.roll[0]):.0f}°, "
             f"{env.dist[0]:.2f} m from the gap centre")
    save_frame_png(obs["image"][0], args.out, title=title)
    print(f"wrote {args.out} ({title})")
    return 0


def bench_step(n_envs: int, seconds: float, gaps: str, seed: int = 0) -> dict:
    """Full env step (physics substeps, collision, observation, reward, autoreset) with a
    hovering, jittered action and no policy. Returns measured figures."""
    from gaprt.contract import HOVER_ACTION

    from .env import GapVecEnv

    env = GapVecEnv(n_envs, gaps)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    actions = np.clip(HOVER_ACTION + rng.normal(0.0, 0.15, (64, n_envs, 4)), -1, 1)
    for i in range(5):  # warm up (numba compile is cached after the first run)
        env.step(actions[i])
    steps, episodes, t0 = 0, 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        _, _, term, trunc, _ = env.step(actions[steps % 64])
        episodes += int(np.count_nonzero(term | trunc))
        steps += 1
    dt = time.perf_counter() - t0
    return {"env_steps_per_s": steps * n_envs / dt, "n_envs": n_envs, "steps": steps,
            "seconds": dt, "episodes_finished": episodes, "physics_substeps": env.n_sub,
            "numba_threads": _numba_threads()}


def _numba_threads() -> int:
    import numba

    return int(numba.get_num_threads())


def cmd_bench(args) -> int:
    if args.render:
        from .render import bench_render

        res = bench_render(n_envs=args.envs, seconds=args.seconds)
    else:
        res = bench_step(args.envs, args.seconds, args.gaps)
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:>20}: {v:,.1f}" if isinstance(v, float) else f"{k:>20}: {v}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gaprt-sim", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("show", help="draw a gap set with the collider to scale",
                       description="Draw every gap of a gap set, as seen from the start side, with the "
                                   "collider's 30 x 10 cm cross-section (level) and the 32 gap points.")
    _add_gaps(p)
    p.add_argument("--roll", type=float, default=0.0, help="gap roll to draw, degrees (default 0)")
    p.add_argument("--out", default="gaps.png", help="output PNG (default gaps.png)")
    p.set_defaults(func=cmd_show)

    p = sub.add_parser("render", help="render a depth + mask frame",
                       description="Render one 128 x 128 depth + mask frame from the 120° fisheye on a random "
                                   "start state of the task distribution (or on the gap's axis with --distance).")
    _add_gaps(p)
    p.add_argument("--seed", type=int, default=0, help="task seed (default 0)")
    p.add_argument("--distance", type=float, default=None,
                   help="put the camera this many metres in front of the gap centre, on its axis")
    p.add_argument("--out", default="frame.png", help="output PNG (default frame.png)")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("bench", help="measure env-steps/s or frames/s",
                       description="Time the full vectorised env step (dynamics with substeps, collision, "
                                   "observation, reward, autoreset; no policy), or the renderer with --render.")
    _add_gaps(p)
    p.add_argument("--envs", type=int, default=2048, help="parallel environments (default 2048)")
    p.add_argument("--render", action="store_true", help="benchmark the renderer (frames/s) instead")
    p.add_argument("--seconds", type=float, default=5.0, help="measurement time (default 5 s)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_bench)

    from . import serve

    serve.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from .gapset import GapSetError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except GapSetError as e:
        print(f"gaprt-sim: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
