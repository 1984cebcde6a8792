"""Build the informed-reset dataset: one optimised trajectory per task subspace.

For every subspace (geometry i, roll bin j, start bin k) one task is drawn inside it
(seeded by ``(seed, subspace)``, so a resumed or re-run build draws the same task), the
whole-body trajectory optimizer solves it, the solution is replayed kinematically with the
exact collision test, and the states along solved trajectories (every control period) go
into a :class:`sim_bridge.informed_reset.StateBank`.

Parallel over processes (one solver per core), resumable: finished subspaces are written to
shard files in ``OUT.parts/`` as they complete; a re-run skips them.
"""
from __future__ import annotations

import multiprocessing as mp
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gaprt.contract import CONTROL_DT_S
from sim_bridge.gapset import load_gapset
from sim_bridge.informed_reset import StateBank
from sim_bridge.tasks import TaskDistribution

_W: dict = {}


def _init_worker(gaps: str, roll_bins: int, start_bins: int, seed: int) -> None:
    import os

    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    _W["gs"] = load_gapset(gaps)
    _W["td"] = TaskDistribution(_W["gs"], roll_bins, start_bins)
    _W["seed"] = seed


def subspace_task(td: TaskDistribution, seed: int, subspace: int):
    """The task drawn for ``subspace`` (deterministic in ``seed`` and ``subspace``)."""
    return td.sample(np.random.default_rng([seed, subspace]), 1, subspace=np.array([subspace]))


def solve_subspace(subspace: int) -> dict:
    """Solve one subspace in a worker; return the task, stats and (if solved) its states."""
    from .trajopt import TaskSpec, replay_ok, solve

    gs, td = _W["gs"], _W["td"]
    tb = subspace_task(td, _W["seed"], subspace)
    gap = gs.gaps[int(tb.gap_index[0])]
    t0 = time.perf_counter()
    res = solve(TaskSpec.from_batch(tb, 0), gap)
    spec = TaskSpec.from_batch(tb, 0)
    ok = bool(res.converged and replay_ok(res, gap, spec.center, spec.R_wg))
    out = {"subspace": subspace, "gap_index": int(tb.gap_index[0]), "roll_rad": float(tb.roll_rad[0]),
           "yaw_rad": float(tb.yaw_rad[0]), "center_m": tb.center_m[0].tolist(), "solved": ok,
           "max_violation_m": float(res.max_violation_m), "duration_s": float(res.duration_s),
           "iterations": int(res.iterations), "solve_s": time.perf_counter() - t0}
    if ok:
        ts = np.arange(0.0, res.trajectory.duration, CONTROL_DT_S)
        s = res.trajectory.sample(ts)
        out["states"] = {"p_m": s["p"], "v_m_s": s["v"], "a_m_s2": s["a"], "q_wxyz": s["q"],
                         "omega_rad_s": s["omega"], "twr": s["twr"]}
    return out


@dataclass
class BuildReport:
    subspaces: int
    solved: int
    solved_fraction: float
    trajectories_per_s: float
    worst_violation_m: float
    states: int
    wall_s: float
    out: str

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def _load_parts(parts: Path) -> dict[int, dict]:
    done: dict[int, dict] = {}
    for f in sorted(parts.glob("shard_*.npy")):
        for r in np.load(f, allow_pickle=True):
            done[int(r["subspace"])] = r
    return done


def _write_shard(parts: Path, results: list[dict]) -> None:
    n = len(list(parts.glob("shard_*.npy")))
    tmp = parts / f"shard_{n:05d}.tmp.npy"
    np.save(tmp, np.array(results, dtype=object), allow_pickle=True)
    tmp.rename(parts / f"shard_{n:05d}.npy")


def build(gaps: str, roll_bins: int, start_bins: int, out: str | Path, seed: int = 0, workers: int = 2,
          progress: bool = True, limit: int | None = None) -> BuildReport:
    """Solve every subspace (or the first ``limit``), write the bank to ``out`` (.npz)."""
    gs = load_gapset(gaps)
    td = TaskDistribution(gs, roll_bins, start_bins)
    out = Path(out)
    parts = out.with_name(out.name + ".parts")
    parts.mkdir(parents=True, exist_ok=True)
    done = _load_parts(parts)
    todo = [s for s in range(td.n_subspaces if limit is None else min(limit, td.n_subspaces)) if s not in done]
    total = len(todo) + len(done)
    if progress and done:
        print(f"resuming: {len(done)} subspaces already solved in {parts}", file=sys.stderr)
    t0 = time.perf_counter()
    pending: list[dict] = []
    last_flush = time.perf_counter()
    n_new = 0
    if todo:
        ctx = mp.get_context("fork")
        with ctx.Pool(workers, initializer=_init_worker, initargs=(gaps, roll_bins, start_bins, seed)) as pool:
            for r in pool.imap_unordered(solve_subspace, todo, chunksize=1):
                done[r["subspace"]] = r
                pending.append(r)
                n_new += 1
                now = time.perf_counter()
                if now - last_flush > 20 or len(pending) >= 200:
                    _write_shard(parts, pending)
                    pending, last_flush = [], now
                if progress and (n_new % max(1, len(todo) // 100) == 0 or n_new == len(todo)):
                    rate = n_new / (now - t0)
                    solved = sum(1 for d in done.values() if d["solved"])
                    eta = (len(todo) - n_new) / max(rate, 1e-9)
                    bar = "#" * int(30 * len(done) / total)
                    print(f"\r[{bar:<30}] {len(done)}/{total} solved {solved} ({solved / len(done):.1%}) "
                          f"{rate:.1f} traj/s ETA {eta:.0f} s ", end="", file=sys.stderr, flush=True)
        if pending:
            _write_shard(parts, pending)
        if progress:
            print(file=sys.stderr)
    wall = time.perf_counter() - t0
    results = [done[s] for s in sorted(done)]
    solved = [r for r in results if r["solved"]]
    if not solved:
        raise RuntimeError("no subspace was solved; nothing to write")
    bank = StateBank.from_trajectories(gs.name, gs.names, solved, [r["states"] for r in solved])
    out.parent.mkdir(parents=True, exist_ok=True)
    bank.save(out)
    return BuildReport(subspaces=len(results), solved=len(solved), solved_fraction=len(solved) / len(results),
                       trajectories_per_s=(n_new / wall) if n_new else float("nan"),
                       worst_violation_m=float(max(r["max_violation_m"] for r in results)),
                       states=bank.n_states, wall_s=wall, out=str(out))


def plot_example(gaps: str, path: str, seed: int = 0, min_roll_deg: float = 45.0) -> dict:
    """Solve one task through a gap rolled by at least ``min_roll_deg`` and draw it."""
    from .trajopt import TaskSpec, plot_solution, solve

    gs = load_gapset(gaps)
    td = TaskDistribution(gs)
    rng = np.random.default_rng(seed)
    for _ in range(1000):
        tb = td.sample(rng, 1)
        if abs(np.rad2deg(tb.roll_rad[0])) >= min_roll_deg:
            break
    spec = TaskSpec.from_batch(tb, 0)
    gap = gs.gaps[int(tb.gap_index[0])]
    res = solve(spec, gap)
    plot_solution(res, gap, spec.center, spec.R_wg, path)
    return {"gap": gap.name, "roll_deg": float(np.rad2deg(spec.roll_rad)), "converged": res.converged,
            "duration_s": res.duration_s, "iterations": res.iterations, "plot": path}
