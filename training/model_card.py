"""Model cards: a Markdown page per shipped model, written from what really ran.

``gaprt-train card models/point_hard.onnx --eval hard=runs/eval_hard.json [--eval simple=...]
--command "gaprt-train teacher ..."`` reads the model's own metadata (how it was trained:
algorithm, gap set, env steps, wall time, seed, arguments) and the evaluation JSON files
(``gaprt-train evaluate --json``) and writes ``models/point_hard.md`` next to the model, with
the evaluations themselves in ``models/point_hard.json``.
"""
from __future__ import annotations

import json
from pathlib import Path


def _meta(model: str) -> dict:
    import onnx

    from gaprt.contract import ONNX_METADATA_KEY

    m = onnx.load(model, load_external_data=False)
    for p in m.metadata_props:
        if p.key == ONNX_METADATA_KEY:
            return json.loads(p.value)
    raise ValueError(f"{model}: no gaprt metadata")


def _teacher_name(t: dict) -> str:
    """``PATH (sha256 PREFIX) on GAPS`` for a distillation's teacher entry (the hash when recorded)."""
    sha = f" (sha256 {t['sha256'][:12]})" if t.get("sha256") else ""
    return f"{t.get('path', '?')}{sha} on {t.get('gaps', '?')}"


def write_card(model: str, evals: dict[str, str], commands: list[str], notes: str = "") -> Path:
    meta = _meta(model)
    tr = meta.get("training", {})
    size_kb = Path(model).stat().st_size / 1024
    lines = [f"# {Path(model).name}", "",
             f"A {meta['kind']} policy ({'gap points + proprioception' if meta['kind'] == 'point' else 'depth + mask image + proprioception, GRU'}) "
             f"for the gaprt contract {meta['contract_version']}, {meta['control_rate_hz']:.0f} Hz, outputs thrust-to-weight "
             f"in [{meta['action_low'][0]}, {meta['action_high'][0]}] and body rates in ±{meta['action_high'][1]} rad/s. "
             f"{size_kb:.0f} KiB.", "", "## How it was trained", ""]
    if commands:  # one script: the commands in order
        lines += ["```bash", *commands, "```"]
    lines += ["", "| | |", "|---|---|"]
    for k in ("algorithm", "gaps", "env_steps", "wall_s", "seed", "awareness_reward", "run"):
        if k in tr:
            v = tr[k]
            if k == "wall_s":
                v = f"{v:.0f} s ({v / 60:.1f} min) on this machine (2 vCPU)"
            elif k == "env_steps":
                v = f"{v:,}"
            lines.append(f"| {k.replace('_', ' ')} | {v} |")
    if tr.get("averaged_from"):  # `gaprt-train average`
        src = tr["averaged_from"]
        lines.append(f"| weights | the mean of {len(src)} checkpoints: {', '.join(src)} |")
    if tr.get("ema"):  # `distill --ema-decay`: snapshots/ema_NN.pt
        lines.append(f"| weights | the exponential moving average of the weights over {tr['ema']['updates']:,} "
                     f"optimizer steps (decay {tr['ema']['decay']:g}) |")
    chain, ft = [], tr.get("fine_tune")
    while isinstance(ft, dict):  # `gaprt-train es` / `point-dagger` runs, the latest outermost
        chain.append(ft)
        ft = ft.get("source_fine_tune")
    for i, ft in enumerate(reversed(chain), 1):
        if "iterations_done" in ft:  # gaprt-train point-dagger
            from .point_dagger import method_name

            row = f"{method_name(ft)}: {ft['iterations_done']} iterations"
            if ft.get("expert_model"):
                row += f" of {ft['expert_model']}'s labels"
        else:  # gaprt-train es
            row = f"{ft.get('method', 'fine-tune')}: {ft.get('updates', '?')} updates"
        if "wall_s" in ft:
            row += f" ({ft['wall_s']:.0f} s)"
        row += f" from {ft.get('source', '?')}"
        if ft.get("averaged_from"):
            row += f"; the mean of {len(ft['averaged_from'])} snapshots: {', '.join(ft['averaged_from'])}"
        lines.append(f"| fine-tune {i} | {row} |")
    if tr.get("mirror_side"):  # `gaprt-train mirror-side`
        from .mirror_side import rolled

        ms = tr["mirror_side"]
        band = f", not within {ms['vertical_band_deg']:g} deg of vertical" if ms.get("vertical_band_deg") else ""
        where = (f"the gap's edge points pass the symmetry tests (asymmetry < {ms['symmetry_tol']:g}) and are rolled "
                 f"{rolled(ms['mirror'])}{band}, at each step" if "symmetry_tol" in ms else
                 f"the gap's axis at first sight (at least {ms['min_pixels']} gap pixels) is rolled {rolled(ms['mirror'])}")
        lines.append(f"| side | {ms['source']}, or its mirror image where {where} "
                     "(`gaprt-train mirror-side`, training/mirror_side.py) |")
    starts, src = [], tr.get("init_from")
    while isinstance(src, dict):  # `gaprt-train distill --init-from`, the latest outermost
        starts.append(src)
        src = src.get("init_from")
    for i, src in enumerate(reversed(starts), 1):
        teachers = ", ".join(_teacher_name(t) for t in src.get("teachers", []))
        row = (f"{src.get('path', '?')}: {src.get('iterations', '?')} iterations, {src.get('env_steps', 0):,} env "
               f"steps, {src.get('wall_s', 0):.0f} s, taught by {teachers or '?'}")
        if src.get("averaged_from"):
            row += f"; the mean of {len(src['averaged_from'])} snapshots"
        lines.append(f"| started from {i} | {row} |")
    if evals:
        lines += ["", "## Scores (deterministic policy, seeded episodes of the built-in simulator)", "",
                  "| gap set | episodes | seed | success | collision | timeout | normalized return |",
                  "|---|---|---|---|---|---|---|"]
        per = []
        for name, path in evals.items():
            e = json.loads(Path(path).read_text())
            lines.append(f"| {name} | {e['episodes']} | {e.get('seed')} | {e['success_rate']:.3f} | "
                         f"{e['collision_rate']:.3f} | {e['timeout_rate']:.3f} | {e['normalized_return']:.3f} |")
            per.append((name, e))
        for name, e in per:
            lines += ["", f"Per geometry on `{name}`:", "", "| geometry | episodes | success | collision |",
                      "|---|---|---|---|"]
            for g, r in e.get("per_geometry", {}).items():
                lines.append(f"| {g} | {r['episodes']} | {r['success_rate']:.3f} | {r['collision_rate']:.3f} |")
        tilted = [(n, e) for n, e in per if "per_tilt_deg" in e]
        if tilted:
            bins = list(tilted[0][1]["per_tilt_deg"])
            lines += ["", "Success by the bank angle the gap needs (its long axis from the horizontal):", "",
                      "| evaluation | " + " | ".join(f"{b}°" for b in bins) + " |", "|---|" + "---|" * len(bins)]
            for n, e in tilted:
                lines.append(f"| {n} | " + " | ".join(f"{e['per_tilt_deg'][b]['success_rate']:.2f}" for b in bins)
                             + " |")
    if notes:
        lines += ["", "## Notes", "", notes]
    out = Path(model).with_suffix(".md")
    out.write_text("\n".join(lines) + "\n")
    if evals:  # the evaluations themselves, next to the card (NAME.json)
        Path(model).with_suffix(".json").write_text(json.dumps(
            {"model": Path(model).name, "card": out.name,
             "evaluations": {name: json.loads(Path(p).read_text()) for name, p in evals.items()}}, indent=1) + "\n")
    return out
