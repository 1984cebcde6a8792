"""Pick the best of a run's snapshots by evaluating each one.

A distillation's student changes from one DAgger iteration to the next by more than it
improves (in-training success 11-25% over the last ten iterations of the shipped unified
student), and a PPO teacher's deterministic policy by a few points from one evaluation to the
next, so the last iteration is not necessarily the best. Distillations keep a snapshot per
iteration, teachers one per ``--eval-every``. ``gaprt-train select`` exports
every ``RUN/snapshots/iter_NN.pt``, flies each on the same seeded episodes of one or more gap
sets, and exports the one with the highest mean success rate. ``--averages F ...`` adds, as
candidates, the means of the snapshots' weights from iteration F on (`gaprt-train average`),
which usually beat every single snapshot; ``--no-singles`` scores only those.

Select on a seed other than the one the model is then reported on (the default selection
seed is 1; ``gaprt-train evaluate`` defaults to 0): the best of twenty on the same episodes is
an optimistic estimate of itself.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Callable

from .averaging import average_to_file, snapshot_files, snapshot_iteration
from .evaluate import OnnxEvalPolicy, evaluate
from .export import export_run


def snapshots(run_dir: str | Path) -> list[Path]:
    """The run's snapshot files, in iteration order (``RUN/snapshots/iter_NN.pt``)."""
    return snapshot_files(run_dir)


def select_snapshot(run_dir: str | Path, gaps: list[str], out: str | Path, episodes: int = 300, seed: int = 1,
                    first: int = 1, threads: int = 1, averages: list[int] | None = None, singles: bool = True,
                    log: Callable[[str], None] = print) -> dict:
    """Evaluate snapshots ``iter_NN`` with NN >= ``first`` on ``episodes`` seeded episodes of each
    gap set (``singles``), and for each F in ``averages`` the mean of the weights of the
    snapshots from iteration F on (:mod:`training.averaging`); export the best candidate (mean
    success over the gap sets; ties go to the later one) to ``out``; returns the table and the
    choice."""
    snaps = snapshot_files(run_dir, first)
    if not snaps:
        raise FileNotFoundError(f"{run_dir}: no snapshots/iter_NN.pt (NN >= {first})")
    if not singles and not averages:
        raise ValueError("nothing to select from: no single snapshots and no averages")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        candidates = [(p.name, snapshot_iteration(p), p) for p in snaps] if singles else []
        for f in averages or []:
            members = [p for p in snaps if snapshot_iteration(p) >= f]
            if not members:
                raise ValueError(f"--averages {f}: no snapshot from iteration {f} on")
            ck = average_to_file(members, Path(tmp) / f"mean_from_{f}.pt")
            last = snapshot_iteration(members[-1])
            candidates.append((f"mean of iterations {f}-{last} ({len(members)})", last, ck))
        for name, iteration, src in candidates:
            t0 = time.perf_counter()
            model = export_run(src, Path(tmp) / "candidate.onnx")
            policy = OnnxEvalPolicy(str(model), threads=threads)
            rates = {g: evaluate(policy, g, episodes=episodes, seed=seed)["success_rate"] for g in gaps}
            row = {"snapshot": name, "iteration": iteration, "success_rate": rates,
                   "mean_success_rate": sum(rates.values()) / len(rates), "wall_s": round(time.perf_counter() - t0, 1)}
            rows.append(row)
            log(f"{name}: " + "  ".join(f"{g} {r:.3f}" for g, r in rates.items())
                + f"  mean {row['mean_success_rate']:.3f}  ({row['wall_s']} s)")
        best_i = max(range(len(rows)), key=lambda i: (rows[i]["mean_success_rate"], rows[i]["iteration"]))
        best = rows[best_i]
        export_run(candidates[best_i][2], out)
    log(f"best: {best['snapshot']} (mean success {best['mean_success_rate']:.3f} on seed {seed}); wrote {out}")
    return {"run": str(run_dir), "gaps": gaps, "episodes": episodes, "seed": seed, "snapshots": rows,
            "best": best, "out": str(out)}
