#!/usr/bin/env python
"""How much room does a steep pass leave? Idealised traversals in the built-in simulator.

The body starts 45 cm in front of the wall's centre plane, already aligned with a gap of one
geometry rolled to BANK degrees (body x along the normal, body y along the gap's long axis),
at the thrust floor (thrust-to-weight 0.56, motors settled there), with zero body rates, and
flies on with that command: a ballistic pass, the least a vehicle at the floor can do. A grid
of entry states (offset and velocity across the gap's narrow side, offset and velocity along
its long axis) is flown for each approach SPEED along the normal; the script prints how many
of them pass, and the range each passing coordinate spans. The count measures how precisely
a policy must arrive: the passing set of a thin gap banked past 56 degrees is small, and it
grows with speed (the time inside the wall shrinks, and with it the arcs of gravity and of
the floor thrust).

usage: scripts/ballistic_entry.py GEOMETRY BANK_DEG SPEEDS [--gaps hard] [--json]
  e.g. scripts/ballistic_entry.py rhombus 90 3,4,5,6
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from gaprt.contract import TWR_MIN
from sim_bridge.env import EnvConfig, GapVecEnv
from sim_bridge.gapset import load_gapset
from sim_bridge.rotations import rotmat_to_quat
from training.evaluate import sample_episodes
from training.perturb_search import fly

START_XG_M = -0.45  # the centre's start along the normal: the body's nose 30 cm before the wall's face
GRID = {"across_m": np.linspace(-0.05, 0.05, 21), "across_m_s": np.linspace(-1.0, 1.0, 21),
        "along_m": np.linspace(-0.04, 0.04, 17), "along_m_s": np.linspace(-1.5, 1.5, 31)}


def ballistic_passes(gaps: str, geometry: str, bank_deg: float, speed_m_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Fly every grid entry state once; return (the grid [N, 4] in GRID's order, passed [N])."""
    gapset = load_gapset(gaps)
    if geometry not in gapset.names:
        raise SystemExit(f"unknown geometry {geometry!r}; {gaps} has {', '.join(gapset.names)}")
    g = gapset.names.index(geometry)
    grid = np.stack(np.meshgrid(*GRID.values(), indexing="ij"), -1).reshape(-1, 4)
    n = len(grid)
    tasks = sample_episodes(gapset, 1, 0).take(np.zeros(n, dtype=int))
    tasks.gap_index[:] = g
    tasks.yaw_rad[:] = 0.0
    env = GapVecEnv(n, gapset, config=EnvConfig(max_episode_steps=40, informed_reset_prob=0.0), autoreset=False)
    # the roll that banks the gap's long axis by bank_deg: the axis in the gap plane (y^g, z^g) at roll 0
    a = env._axis_g[g]
    tasks.roll_rad[:] = np.radians(bank_deg) + np.arctan2(-a[2], a[1])  # sin(roll - phi) = sin(bank)
    env.reset(seed=0, options={"tasks": tasks})
    # body frame aligned: x = normal, y = the long axis, z = across (the thrust's line)
    long_g = a / np.linalg.norm(a)
    across_g = np.cross([1.0, 0.0, 0.0], long_g)
    R_gb = np.stack([[1.0, 0.0, 0.0], long_g, across_g], axis=1)  # columns: body axes in the gap frame
    R_wb = env.R_wg @ R_gb
    loc = np.stack([np.full(n, START_XG_M), grid[:, 2], grid[:, 0]], 1)  # (normal, along, across) in body axes
    vel = np.stack([np.full(n, speed_m_s), grid[:, 3], grid[:, 1]], 1)
    env.p[:] = env.center + np.einsum("nij,nj->ni", R_wb, loc)
    env.v[:] = np.einsum("nij,nj->ni", R_wb, vel)
    env.q[:] = rotmat_to_quat(R_wb)
    env.w[:] = 0.0
    env.f[:] = TWR_MIN * env.params.weight_n / 4.0
    d = env.p - env.center
    env.xg = np.einsum("ni,ni->n", env.R_wg[:, :, 0], d)
    env.dist = np.linalg.norm(d, axis=1)
    floor = np.tile(np.array([-1.0, 0.0, 0.0, 0.0]), (n, 1))  # normalised: thrust floor, zero rates
    _, ok, _, _ = fly(env, None, lambda obs, t: floor, 40)
    return grid, ok


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("geometry")
    p.add_argument("bank_deg", type=float)
    p.add_argument("speeds", help="comma-separated approach speeds along the normal, m/s")
    p.add_argument("--gaps", default="hard")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    out = []
    for v in (float(s) for s in args.speeds.split(",")):
        grid, ok = ballistic_passes(args.gaps, args.geometry, args.bank_deg, v)
        row = {"geometry": args.geometry, "bank_deg": args.bank_deg, "speed_m_s": v, "entries": len(ok),
               "passing": int(ok.sum())}
        if ok.any():
            row["ranges"] = {k: [float(grid[ok, i].min()), float(grid[ok, i].max())] for i, k in enumerate(GRID)}
        out.append(row)
        if not args.json:
            msg = f"{args.geometry}, bank {args.bank_deg:g} deg, {v:g} m/s: {row['passing']} of {len(ok)} entry states pass"
            if ok.any():
                msg += "; " + ", ".join(f"{k} {lo:+.2f}..{hi:+.2f}" for k, (lo, hi) in row["ranges"].items())
            print(msg, flush=True)
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
