"""Paired comparison of policies on the same seeded episodes.

Two models evaluated on the same ``--seed`` fly identical tasks (training/evaluate.py), so
their difference is best judged episode by episode: the episodes only one of them passes
carry all the information (McNemar's test). A difference of 2 points on 1000 episodes, which
is inside both models' own 95% intervals (about +-3 points at 65%), can still be clear when the
two disagree on few episodes, and a 'better' model on one seed can be noise.
"""
from __future__ import annotations

import numpy as np

from sim_bridge.env import SUCCESS

from .evaluate import EpisodeRecord, tilt_bins
from .stats import mcnemar_p, paired_delta_interval, wilson_interval


def compare(records: dict[str, EpisodeRecord]) -> dict:
    """Summarise ``records`` (label -> the same seeded episodes flown by each policy; the first
    is the reference): each policy's success rate with its 95% interval and per bank bin, and
    for every other policy the paired difference to the reference with McNemar's p-value."""
    labels = list(records)
    if len(labels) < 2:
        raise ValueError("compare needs at least two policies")
    ref = records[labels[0]]
    n = len(ref.outcome)
    for lab in labels[1:]:
        r = records[lab]
        if len(r.outcome) != n or not np.array_equal(r.gap_index, ref.gap_index) \
                or not np.allclose(r.tilt_deg, ref.tilt_deg):
            raise ValueError(f"{lab} did not fly the reference's episodes")
    bins, bin_labels = tilt_bins(ref.tilt_deg)
    ok = {lab: records[lab].outcome == SUCCESS for lab in labels}
    out = {"episodes": n, "reference": labels[0], "policies": {}, "vs_reference": {}}
    for lab in labels:
        s = int(ok[lab].sum())
        out["policies"][lab] = {
            "success_rate": s / n,
            "success_ci95": [round(v, 4) for v in wilson_interval(s, n)],
            "normalized_return": float(records[lab].normalized_return.mean()),
            "per_tilt_deg": {b: float(ok[lab][bins == i].mean()) if (bins == i).any() else None
                             for i, b in enumerate(bin_labels)},
            "per_geometry": {name: float(ok[lab][ref.gap_index == g].mean()) if (ref.gap_index == g).any() else None
                             for g, name in enumerate(ref.names)},
        }
    a = ok[labels[0]]
    for lab in labels[1:]:
        b = ok[lab]
        only_ref, only_new = int((a & ~b).sum()), int((~a & b).sum())
        out["vs_reference"][lab] = {
            "delta": (only_new - only_ref) / n,
            "delta_ci95": [round(v, 4) for v in paired_delta_interval(only_ref, only_new, n)],
            "both": int((a & b).sum()), "only_reference": only_ref, "only_this": only_new,
            "neither": int((~a & ~b).sum()),
            "mcnemar_p": mcnemar_p(only_ref, only_new),
            "per_tilt_deg_delta": {bl: float(b[bins == i].mean() - a[bins == i].mean()) if (bins == i).any()
                                   else None for i, bl in enumerate(bin_labels)},
        }
    return out


def concat_records(records: list[EpisodeRecord]) -> EpisodeRecord:
    """One record of several runs' episodes in order (e.g. one per seed), for pooled statistics."""
    if not records:
        raise ValueError("no records to concatenate")
    names = records[0].names
    if any(list(r.names) != list(names) for r in records):
        raise ValueError("the records fly different gap sets")
    cat = lambda xs: np.concatenate([np.asarray(x) for x in xs])  # noqa: E731
    return EpisodeRecord(
        outcome=cat(r.outcome for r in records), normalized_return=cat(r.normalized_return for r in records),
        length=cat(r.length for r in records), gap_index=cat(r.gap_index for r in records), names=names,
        tilt_deg=cat(r.tilt_deg for r in records),
        approach={k: cat(r.approach[k] for r in records) for k in records[0].approach},
        view={k: cat(r.view[k] for r in records) for k in records[0].view},
        roll_sign=cat(r.roll_sign for r in records))


def compare_seeds(records: dict[int, dict[str, EpisodeRecord]]) -> dict:
    """:func:`compare` per seed (seed -> label -> record, the same labels for every seed) and over all
    seeds' episodes pooled: ``{"seeds", "per_seed": [{"seed", ...compare}], "pooled": compare}``.
    A pooled p-value is honest only for seeds not used to choose among the policies."""
    seeds = list(records)
    labels = list(records[seeds[0]])
    if any(list(records[s]) != labels for s in seeds):
        raise ValueError("every seed must fly the same policies")
    return {"seeds": seeds, "per_seed": [{"seed": s, **compare(records[s])} for s in seeds],
            "pooled": compare({lab: concat_records([records[s][lab] for s in seeds]) for lab in labels})}


def format_pooled(res: dict, gaps: str) -> str:
    """The text ``gaprt-train compare --seeds`` prints after each seed's table: each policy's difference
    to the reference per seed, then pooled."""
    seeds, pooled = res["seeds"], res["pooled"]
    lines = [f"{gaps}, seeds {', '.join(map(str, seeds))}: {pooled['episodes']} episodes in all, the difference "
             f"to {pooled['reference']} in points per seed, then pooled"]
    for lab, d in pooled["vs_reference"].items():
        per = " ".join(f"{100 * r['vs_reference'][lab]['delta']:+.1f}" for r in res["per_seed"])
        lo, hi = d["delta_ci95"]
        lines.append(f"  {lab}: {pooled['policies'][lab]['success_rate']:.3f} pooled; per seed {per}; pooled "
                     f"{100 * d['delta']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}], {d['only_this']} / "
                     f"{d['only_reference']} episodes only it / only the reference passes, McNemar p = "
                     f"{d['mcnemar_p']:.3g}")
    return "\n".join(lines)


def format_comparison(res: dict, gaps: str, seed: int) -> str:
    """The text table ``gaprt-train compare`` prints."""
    labels = list(res["policies"])
    w = max(len(lab) for lab in labels)
    lines = [f"{gaps}, {res['episodes']} episodes, seed {seed} (the same tasks for every policy)",
             f"  {'':<{w}}  success  95% interval     return"]
    for lab, r in res["policies"].items():
        lo, hi = r["success_ci95"]
        lines.append(f"  {lab:<{w}}  {r['success_rate']:.3f}    [{lo:.3f}, {hi:.3f}]   {r['normalized_return']:.3f}")
    bins = list(next(iter(res["policies"].values()))["per_tilt_deg"])
    lines.append("  success by the bank angle the gap needs (deg):")
    lines.append(f"  {'':<{w}}  " + " ".join(f"{b:>6}" for b in bins))
    for lab, r in res["policies"].items():
        lines.append(f"  {lab:<{w}}  " + " ".join("     -" if v is None else f"{v:6.2f}" for v in r["per_tilt_deg"].values()))
    for lab, d in res["vs_reference"].items():
        lo, hi = d["delta_ci95"]
        verdict = "a real difference" if d["mcnemar_p"] < 0.05 else "not distinguishable from noise"
        lines.append(f"  {lab} - {res['reference']}: {100 * d['delta']:+.1f} points [{100 * lo:+.1f}, {100 * hi:+.1f}]; "
                     f"{d['only_this']} episodes only it passes, {d['only_reference']} only the reference; "
                     f"McNemar p = {d['mcnemar_p']:.3g} ({verdict} at 5%)")
    return "\n".join(lines)
