#!/usr/bin/env python
"""How much of an expert's labels can a point policy learn? Two probes (session 22).

``fit BUFFER``: regress the point teacher (``--source``), and copies of it with wider MLP heads
grown with the function kept (``--widths``), onto a point-dagger sample buffer
(``runs/NAME/buffer_NNN.npz``), all but its newest chunk, and report the weighted MSE on the
squashed action (point-dagger's loss) on those samples and on the newest chunk, held out from the
fit (the run's own last iterate trained on it; the fitted networks start from ``--source``, which
had not, so point the probe at a buffer the source did not collect). A wider head that fits no better says the residual is the labels', not the
network's.

``repeat``: plan once, with the CEM around the teacher, from the same seeded start states with two
CEM seeds, and report how well the two plans agree (the correlation of their offsets over the
episodes where either changed anything): a label that is a function of the state agrees with
itself; the best of a random population need not. Also the mean of every passing candidate flown.

usage: scripts/label_noise.py fit runs/pd_cem2/buffer_020.npz [--widths 128,128 256,256] [--epochs 8]
       scripts/label_noise.py repeat [--episodes 100] [--population 64] [--w-effort 0.1] [--json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def weighted_loss(actor, P, R, Y, W, batch: int = 16384) -> float:
    """Point-dagger's loss (weighted MSE on the squashed action) of ``actor`` on the samples, no grad."""
    import torch

    from training.point_dagger import _actions

    tot = 0.0
    with torch.no_grad():
        for s in range(0, len(Y), batch):
            e = ((_actions(actor, P[s:s + batch].numpy(), R[s:s + batch].numpy()) - Y[s:s + batch]) ** 2).sum(-1)
            tot += float((W[s:s + batch] * e).sum())
    return tot / float(W.sum())


def fit(a) -> dict:
    import torch

    from training.networks import PointPolicy, grow_state_dict
    from training.point_dagger import BUFFER_KEYS, load_buffer, regress
    from training.ppo import load_point_actor

    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    buf = load_buffer(Path(a.buffer))
    if buf is None:
        raise SystemExit(f"error: {a.buffer}: no such buffer")
    if len(buf["y"]) < 2:
        raise SystemExit(f"error: {a.buffer} holds one chunk; the probe needs one to hold out and one to fit")
    train = [torch.from_numpy(np.concatenate(buf[k][:-1])) for k in BUFFER_KEYS]
    test = [torch.from_numpy(buf[k][-1]) for k in BUFFER_KEYS]
    src, _ = load_point_actor(a.source)
    point_widths = tuple(m.out_features for m in src.encoder.net if isinstance(m, torch.nn.Linear))
    rows = []
    for hidden in a.widths:
        actor = PointPolicy(point_widths, hidden)
        actor.load_state_dict(grow_state_dict(src.state_dict(), actor)[0])
        opt = torch.optim.Adam([p for n, p in actor.named_parameters() if n != "log_std"], lr=a.lr)
        P, R, Y, W = train
        row = {"hidden": list(hidden), "params": sum(p.numel() for p in actor.parameters()),
               "curve": [[0, weighted_loss(actor, *train), weighted_loss(actor, *test)]]}
        t0 = time.perf_counter()
        for ep in range(1, a.epochs + 1):
            regress(actor, opt, P, R, Y, W, 1, a.batch)
            row["curve"].append([ep, weighted_loss(actor, *train), weighted_loss(actor, *test)])
        row["train_s"] = round(time.perf_counter() - t0, 1)
        rows.append(row)
        if not a.json:
            c0, c1 = row["curve"][0], row["curve"][-1]
            print(f"head {'x'.join(map(str, hidden))} ({row['params']:,} parameters): train {c0[1]:.6f} -> {c1[1]:.6f}, "
                  f"held out {c0[2]:.6f} -> {c1[2]:.6f} after {a.epochs} epochs ({row['train_s']} s)", flush=True)
    return {"buffer": a.buffer, "source": a.source, "train_samples": len(train[2]), "test_samples": len(test[2]),
            "rows": rows}


def _agreement(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.corrcoef(x.ravel(), y.ravel())[0, 1]) if x.size and x.std() > 0 and y.std() > 0 else float("nan")


def repeat(a) -> dict:
    from gaprt.policy import OnnxPolicy
    from sim_bridge.env import SUCCESS
    from training.evaluate import run_episodes
    from training.sequence_cem import CEMConfig, SequenceCEM

    class Recorded(SequenceCEM):
        """Keeps each batch's last plans and the mean of the passing candidates it flew."""

        def _scores(self, env, idx, t0, seq, mirrored):
            raw = super()._scores(env, idx, t0, seq, mirrored)
            ok = raw > 1.0
            if seq.shape[1] > 1 and ok.any():
                np.add.at(self.pass_sum, idx, np.einsum("mk,mkjd->mjd", ok.astype(float), seq))
                np.add.at(self.pass_n, idx, ok.sum(1))
            return raw

        def reset(self, n, mask=None):
            if mask is None and len(getattr(self, "planned", ())):
                self.kept.append((self.plan.copy(), self.pass_sum / np.maximum(self.pass_n, 1)[:, None, None],
                                  self.pass_n.copy()))
            elif not hasattr(self, "kept"):
                self.kept = []
            super().reset(n, mask)
            if mask is None:
                self.pass_sum, self.pass_n = np.zeros((n, self.cfg.knots, 4)), np.zeros(n)

    teacher = OnnxPolicy(a.model)
    runs = []
    t0 = time.perf_counter()
    for cem_seed in a.cem_seeds:
        cfg = CEMConfig(population=a.population, iterations=a.iterations, elites=a.elites, sigma=a.sigma,
                        w_effort=a.w_effort, seed=cem_seed, knots=a.knots, knot_steps=a.knot_steps,
                        stop_clearance_m=1e9 if a.all_rounds else CEMConfig.stop_clearance_m)
        pol = Recorded(lambda obs: teacher(obs)[0], cfg)
        rec = run_episodes(pol, a.gaps, episodes=a.episodes, seed=a.seed, batch=a.episodes)
        pol.reset(0)
        best, pmean, pn = (np.concatenate(x) for x in zip(*pol.kept))
        runs.append({"best": best, "pass_mean": pmean, "pass_n": pn, "success": rec.outcome == SUCCESS})
    r0, r1 = runs
    steps = min(50, a.knots * a.knot_steps)  # the plans' first second, per control step (comparable across knot sizes)
    per_step = [np.repeat(r["best"], a.knot_steps, axis=1)[:, :steps] for r in runs]
    changed = (np.abs(r0["best"]).sum((1, 2)) > 0) | (np.abs(r1["best"]).sum((1, 2)) > 0)
    both = changed & (r0["pass_n"] > 0) & (r1["pass_n"] > 0)
    return {"model": a.model, "gaps": a.gaps, "seed": a.seed, "episodes": a.episodes, "cem_seeds": a.cem_seeds,
            "population": a.population, "iterations": a.iterations, "sigma": a.sigma, "w_effort": a.w_effort,
            "all_rounds": a.all_rounds,
            "success_rate": [float(r["success"].mean()) for r in runs],
            "changed_episodes": int(changed.sum()),
            "best_plan_correlation": _agreement(r0["best"][changed], r1["best"][changed]),
            "best_plan_first4_correlation": _agreement(r0["best"][changed, :4], r1["best"][changed, :4]),
            "knots": a.knots, "knot_steps": a.knot_steps,
            "best_plan_first_second_correlation": _agreement(per_step[0][changed], per_step[1][changed]),
            "best_plan_rms_offset": [float(np.sqrt(np.mean(r["best"] ** 2))) for r in runs],
            "pass_mean_episodes": int(both.sum()),
            "pass_mean_correlation": _agreement(r0["pass_mean"][both], r1["pass_mean"][both]),
            "wall_s": round(time.perf_counter() - t0, 1)}


def main(argv=None) -> int:
    from training.sequence_cem import CEMConfig

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("fit", help="fit the teacher and wider copies to a point-dagger buffer")
    f.add_argument("buffer", help="runs/NAME/buffer_NNN.npz of gaprt-train point-dagger")
    f.add_argument("--source", default="models/point_hard.onnx", help="the point policy to start from")
    f.add_argument("--widths", nargs="+", default=["128,128", "256,256", "512,512"],
                   help="head widths to try, each as W1,W2 (grown from the source; default 128,128 256,256 512,512)")
    f.add_argument("--epochs", type=int, default=8)
    f.add_argument("--batch", type=int, default=4096)
    f.add_argument("--lr", type=float, default=2e-4)
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--threads", type=int, default=1)
    f.add_argument("--json", action="store_true")
    r = sub.add_parser("repeat", help="two CEM seeds' plans from the same start states")
    r.add_argument("--model", default="models/point_hard.onnx")
    r.add_argument("--gaps", default="hard")
    r.add_argument("--episodes", type=int, default=100)
    r.add_argument("--seed", type=int, default=1, help="seed of the episodes (default 1)")
    r.add_argument("--cem-seeds", type=int, nargs=2, default=[0, 1])
    r.add_argument("--population", type=int, default=64)
    r.add_argument("--iterations", type=int, default=8)
    r.add_argument("--elites", type=int, default=8)
    r.add_argument("--sigma", type=float, default=0.05)
    r.add_argument("--w-effort", type=float, default=0.0)
    r.add_argument("--knots", type=int, default=CEMConfig.knots,
                   help=f"offset values per plan (default {CEMConfig.knots}); fewer, longer knots search fewer dimensions")
    r.add_argument("--knot-steps", type=int, default=CEMConfig.knot_steps,
                   help=f"control steps each knot is held (default {CEMConfig.knot_steps})")
    r.add_argument("--all-rounds", action="store_true",
                   help="no early stop at 1 cm of clearance: an episode stops only once its best flight has the "
                        "maximum score (a pass with 2 cm)")
    r.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if a.cmd == "fit":
        try:
            a.widths = [tuple(int(v) for v in w.split(",")) for w in a.widths]
        except ValueError:
            p.error(f"--widths: each is W1,W2,... of integers, got {a.widths}")
        if a.epochs < 1:
            p.error("--epochs must be >= 1")
        res = fit(a)
    else:
        if a.episodes < 1:
            p.error("--episodes must be >= 1")
        if a.knots < 1 or a.knot_steps < 1:
            p.error("--knots and --knot-steps must be >= 1")
        res = repeat(a)
        if not a.json:
            print(f"{res['changed_episodes']} of {a.episodes} episodes changed by either plan; the two CEM seeds' best "
                  f"plans correlate {res['best_plan_correlation']:.3f} (first four knots "
                  f"{res['best_plan_first4_correlation']:.3f}, first second "
                  f"{res['best_plan_first_second_correlation']:.3f}), the means of their passing candidates "
                  f"{res['pass_mean_correlation']:.3f} over {res['pass_mean_episodes']}; success "
                  f"{', '.join(f'{100 * s:.0f}%' for s in res['success_rate'])} ({res['wall_s']} s)")
    if a.json:
        print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
