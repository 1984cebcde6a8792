"""How far does the analytic gradient of a flight through the gap point the right way?

Flies one fixed batch of seeded `hard` tasks with a point policy in the differentiable copy of
the simulator (training.diffsim), back-propagates the margin loss of training.apg (the worst
clearance of each flight to the gap's edges) into the actor's weights, then flies the same batch
again with the weights moved a distance eps along the negative gradient, and along a random
direction for comparison. A gradient that is right to first order lowers the loss by about
eps * |g| at small eps; the question is up to what eps. ``--window K`` truncates the
back-propagation to K control steps.

usage: python scripts/apg_gradient_check.py [--model models/point_hard.onnx] [--window 0 5 10] [--json]
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch

from sim_bridge.env import EnvConfig, GapVecEnv
from training.apg import APGArgs, rollout_loss
from training.ppo import load_point_actor
from training.diffsim import DiffWorld


def check(model: str, windows: list[int], eps_list: list[float], tasks: int, seed: int) -> list[dict]:
    torch.set_num_threads(1)
    actor = load_point_actor(model)[0]
    env = GapVecEnv(tasks, "hard", config=EnvConfig(informed_reset_prob=0.0), autoreset=False)
    env.reset(options={"tasks": env.tasks.sample(np.random.default_rng(seed), tasks)})
    world = DiffWorld(env)
    full = APGArgs(source=model, out="", anchor_coef=0.0)
    params = [p for n, p in actor.named_parameters() if n != "log_std"]
    base = [p.detach().clone() for p in params]
    rng = torch.Generator().manual_seed(seed)
    rand = [torch.randn(p.shape, generator=rng) for p in params]
    rn = torch.sqrt(sum((r ** 2).sum() for r in rand))

    def fly_at(direction, eps):
        with torch.no_grad():
            for p, b, d in zip(params, base, direction):
                p.copy_(b + eps * d)
            return rollout_loss(actor, None, world, full)[1]

    out = []
    for window in windows:
        with torch.no_grad():
            for p, b in zip(params, base):
                p.copy_(b)
        actor.zero_grad()
        loss, parts = rollout_loss(actor, None, world, APGArgs(source=model, out="", anchor_coef=0.0, window=window))
        loss.backward()
        g = [p.grad.clone() for p in params]
        gn = float(torch.sqrt(sum((x ** 2).sum() for x in g)))
        row = {"window": window, "grad_norm": round(gn, 3), "loss": round(parts["loss"], 6),
               "passes": parts["through_frac"], "steps": []}
        for eps in eps_list:
            a = fly_at([-x / gn for x in g], eps)
            r = fly_at([x / rn for x in rand], eps)
            row["steps"].append({"eps": eps, "predicted_loss": round(parts["loss"] - eps * gn, 6),
                                 "loss_along_gradient": round(a["loss"], 6), "passes_along_gradient": a["through_frac"],
                                 "loss_random": round(r["loss"], 6), "passes_random": r["through_frac"]})
        out.append(row)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="models/point_hard.onnx")
    ap.add_argument("--window", type=int, nargs="+", default=[0, 10], help="0: back-propagate through the whole flight")
    ap.add_argument("--eps", type=float, nargs="+", default=[1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2])
    ap.add_argument("--tasks", type=int, default=256)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    rows = check(a.model, a.window, a.eps, a.tasks, a.seed)
    if a.json:
        print(json.dumps(rows, indent=1))
        return 0
    for r in rows:
        print(f"window {r['window']}: |g| {r['grad_norm']:.3g}, loss {r['loss']:.5f}, passes {r['passes']:.3f}")
        for s in r["steps"]:
            print(f"  eps {s['eps']:g}: first-order {s['predicted_loss']:.5f} | along -g {s['loss_along_gradient']:.5f} "
                  f"(passes {s['passes_along_gradient']:.3f}) | random {s['loss_random']:.5f} (passes {s['passes_random']:.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
