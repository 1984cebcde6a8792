"""Learning curves and tables from training runs, like the paper's results figure.

``gaprt-train report --runs runs/a runs/b ... --out report/`` reads each run's
``progress.csv`` (written during training) and ``args.json``, and optionally evaluation
results (``--eval NAME=FILE.json``, from ``gaprt-train evaluate --json``; a file whose
``policy`` is ``to-pid`` is drawn as the TO+PID level). It writes ``curves.png`` (success
rate and normalized return vs env steps, one column per gap set) and ``README.md`` (a table).
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np


def read_run(run: str | Path) -> dict:
    run = Path(run)
    prog = run / "progress.csv"
    if not prog.is_file():
        raise FileNotFoundError(f"{run}: no progress.csv (is this a training run directory?)")
    with open(prog) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{prog}: empty")
    if "iteration" in rows[0]:  # a resumed run repeats the iterations after its last checkpoint: keep the rerun
        last = {r["iteration"]: i for i, r in enumerate(rows)}
        rows = [r for i, r in enumerate(rows) if last[r["iteration"]] == i]
    args = json.loads((run / "args.json").read_text()) if (run / "args.json").is_file() else {}
    cols = {k: np.array([float(r[k]) if r[k] not in ("", "nan") else np.nan for r in rows]) for k in rows[0]}
    # a curriculum run's headline columns are its real-size episodes (the rest fly scaled gaps)
    curriculum = float(args.get("curriculum_start", 1.0)) > 1.0
    mixed = set()  # columns of a curriculum run that count every gap size (logged before the split existed)
    for key in ("success_rate", "normalized_return"):
        if key + "_full" in cols:
            cols[key + "_all_scales"] = cols[key]
            cols[key] = cols[key + "_full"]
        elif curriculum:
            mixed.add(key)
    label = args.get("extra", {}).get("label") or (("pixel " if "hidden_gru" in args else "")  # a pixel-rl run
                                                   + ("PPO+IR" if args.get("ir") else "PPO")
                                                   + (" +curriculum" if curriculum else "")
                                                   + ("" if args.get("awareness", True) else " w/o DA")
                                                   + (f" (fine-tuned from {Path(args['init_from']).name})"
                                                      if args.get("init_from") else ""))
    return {"name": run.name, "label": label, "gaps": args.get("gaps", "?"), "cols": cols, "args": args,
            "mixed": mixed}


def _smooth(y: np.ndarray, k: int = 5) -> np.ndarray:
    if len(y) < k:
        return y
    yy = np.where(np.isnan(y), np.nanmean(y) if np.isfinite(y).any() else 0.0, y)
    return np.convolve(np.pad(yy, (k - 1, 0), mode="edge"), np.ones(k) / k, mode="valid")


def write_report(runs: list[str], out: str | Path, evals: dict[str, str] | None = None,
                 command: str | None = None) -> Path:
    """Write ``out/curves.png``, ``out/by_bank_angle.png`` (with evaluations) and ``out/README.md``;
    ``command``, the command line that made it, heads the README so the report can be regenerated."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data = [read_run(r) for r in runs]
    ev = {name: json.loads(Path(p).read_text()) for name, p in (evals or {}).items()}
    gapsets = sorted({d["gaps"] for d in data} | {e.get("gaps", "?") for e in ev.values()})
    fig, axes = plt.subplots(2, len(gapsets), figsize=(5.5 * len(gapsets), 7), squeeze=False)
    for c, gs in enumerate(gapsets):
        for r, (key, title) in enumerate([("success_rate", "success rate"), ("normalized_return", "normalized return")]):
            ax = axes[r, c]
            for d in (d for d in data if d["gaps"] == gs):
                x = d["cols"]["global_step"] / 1e6
                tag = ", all gap sizes" if key in d["mixed"] else ""
                ax.plot(x, _smooth(d["cols"][key]), label=f"{d['label']} ({d['name']}{tag})")
            topid = [e for e in ev.values() if e.get("gaps") == gs and e.get("policy") == "to-pid"]
            if topid:  # the evaluation with the most episodes
                e = max(topid, key=lambda e: e.get("episodes", 0))
                ax.axhline(e[key], color="k", ls="--", lw=1, label=f"TO+PID ({e.get('episodes')} episodes)")
            ax.set_title(f"{gs}: {title} (training episodes, real gap size)")
            ax.set_xlabel("env steps (millions)")
            ax.grid(alpha=0.3)
            if key == "success_rate":
                ax.set_ylim(-0.02, 1.02)
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=110)
    plt.close(fig)

    lines = ["# Training report", ""]
    if command:
        lines += [f"Made by `{command}`.", ""]
    lines += ["![learning curves](curves.png)", "",
             "## Runs (last iteration, stochastic training episodes)", "",
             "| run | method | gaps | env steps | wall (min) | success | normalized return | 97% success reached at |",
             "|---|---|---|---|---|---|---|---|"]
    for d in data:
        c = d["cols"]
        hit = np.flatnonzero(_smooth(c["success_rate"]) >= 0.97)
        reached = (f"{int(c['global_step'][hit[0]]):,} steps, {c['wall_s'][hit[0]] / 60:.1f} min" if len(hit)
                   else "not reached")
        lines.append(f"| {d['name']} | {d['label']} | {d['gaps']} | {int(c['global_step'][-1]):,} | "
                     f"{c['wall_s'][-1] / 60:.1f} | {c['success_rate'][-1]:.3f} | {c['normalized_return'][-1]:.3f} "
                     f"| {reached} |")
    if ev:
        lines += ["", "## Evaluations (deterministic policy, seeded episodes)", "",
                  "| name | policy | gaps | episodes | success | collision | timeout | normalized return |",
                  "|---|---|---|---|---|---|---|---|"]
        for name, e in ev.items():
            lines.append(f"| {name} | {e.get('policy')} | {e.get('gaps')} | {e.get('episodes')} | "
                         f"{e['success_rate']:.3f} | {e['collision_rate']:.3f} | {e['timeout_rate']:.3f} | "
                         f"{e['normalized_return']:.3f} |")
    tilted = {n: e for n, e in ev.items() if "per_tilt_deg" in e and not e.get("noise")}
    if tilted:
        _plot_tilt(plt, tilted, out / "by_bank_angle.png")
        bins = list(next(iter(tilted.values()))["per_tilt_deg"])
        lines += ["", "## Success by the bank angle the gap needs", "",
                  "The angle between the gap's long axis and the horizontal: 0° is a level pass, 90° a "
                  "knife-edge one (`gaprt-train evaluate`'s `per_tilt_deg`).", "",
                  "![success by bank angle](by_bank_angle.png)", "",
                  "| name | gaps | " + " | ".join(f"{b}°" for b in bins) + " |",
                  "|---|---|" + "---|" * len(bins)]
        for name, e in tilted.items():
            lines.append(f"| {name} | {e.get('gaps')} | "
                         + " | ".join(f"{e['per_tilt_deg'][b]['success_rate']:.2f}" for b in bins) + " |")
        posed = {n: e for n, e in tilted.items() if any("approach" in r for r in e["per_tilt_deg"].values())}
        if posed:
            lines += ["", "## How the failures meet the wall", "",
                      "Where the centre first comes within 25 cm of the wall's centre plane "
                      "(`per_tilt_deg[...]['approach']`), passes / failures: the median offset across the gap's "
                      "narrow side (cm) and, where recorded, the velocity's angle towards that side (°) and its "
                      "component along the wall's normal (m/s). Banked "
                      "past 56° the thrust floor pushes the vehicle across the narrow side "
                      "(docs/teacher-experiments.md, session 7).", "",
                      "| name | gaps | " + " | ".join(f"{b}°" for b in bins) + " |",
                      "|---|---|" + "---|" * len(bins)]

            def side(ap):
                drift = f" {ap['drift_deg']:.0f}°" if "drift_deg" in ap else ""
                speed = f" {ap['speed_m_s']:.1f} m/s" if "speed_m_s" in ap else ""
                return f"{ap['short_cm']:.1f} cm{drift}{speed}"

            def cell(r):
                ap = r.get("approach", {})
                return " / ".join(side(ap[k]) if k in ap else "–" for k in ("success", "failure"))

            for name, e in posed.items():
                lines.append(f"| {name} | {e.get('gaps')} | "
                             + " | ".join(cell(e["per_tilt_deg"][b]) for b in bins) + " |")
        shaped = {n: e for n, e in tilted.items() if "per_geometry_tilt" in e}
        if shaped:
            lines += ["", "## Success by geometry and bank angle", "",
                      "(`per_geometry_tilt`; the thin rhombus, triangle and parallelogram fail first as the bank grows)", "",
                      "| name | gaps | geometry | " + " | ".join(f"{b}°" for b in bins) + " |",
                      "|---|---|---|" + "---|" * len(bins)]
            for name, e in shaped.items():
                for i, (geo, row) in enumerate(e["per_geometry_tilt"].items()):
                    head = f"{name} | {e.get('gaps')}" if i == 0 else " | "
                    lines.append(f"| {head} | {geo} | "
                                 + " | ".join("–" if row.get(b) is None else f"{row[b]:.2f}" for b in bins) + " |")
    mirrored = {n: e for n, e in ev.items() if "per_roll_sign" in e}
    if mirrored:
        lines += ["", "## Left-right symmetry", "",
                  "(`per_roll_sign`) The gaps that are their own mirror image (all but the parallelogram), by the "
                  "sign of their roll. The task is symmetric, so a policy that has learned it scores the same on "
                  "both (training/symmetry.py).", "",
                  "| name | gaps | roll > 0 | roll < 0 | episodes |", "|---|---|---|---|---|"]
        for name, e in mirrored.items():
            pos, neg = e["per_roll_sign"]["positive"], e["per_roll_sign"]["negative"]
            lines.append(f"| {name} | {e.get('gaps')} | {pos['success_rate']:.3f} | {neg['success_rate']:.3f} | "
                         f"{pos['episodes']} / {neg['episodes']} |")
    (out / "README.md").write_text("\n".join(lines) + "\n")
    return out


def _plot_tilt(plt, evals: dict, path: Path) -> None:
    """Grouped bars: success rate per bank-angle bin, one panel per gap set, one bar per evaluation."""
    bins = list(next(iter(evals.values()))["per_tilt_deg"])
    sets = sorted({e.get("gaps", "?") for e in evals.values()})
    fig, axes = plt.subplots(1, len(sets), figsize=(6.5 * len(sets), 3.8), squeeze=False)
    for ax, gs in zip(axes[0], sets):
        mine = [(n, e) for n, e in evals.items() if e.get("gaps", "?") == gs]
        w = 0.8 / len(mine)
        colours = plt.get_cmap("tab10" if len(mine) <= 10 else "tab20")
        for i, (name, e) in enumerate(mine):
            ys = [e["per_tilt_deg"][b]["success_rate"] for b in bins]
            ax.bar(np.arange(len(bins)) + (i - (len(mine) - 1) / 2) * w, ys, w, label=name, color=colours(i))
        ax.set_xticks(np.arange(len(bins)), [f"{b}°" for b in bins])
        ax.set_xlabel("bank angle the gap needs")
        ax.set_ylabel("success rate")
        ax.set_title(f"{gs}: success by the bank the gap needs")
        ax.set_ylim(0, 1)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
