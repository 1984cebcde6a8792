#!/usr/bin/env python3
"""How far more training lowers a pixel student's label loss on chunks it has not trained on.

Reads a distillation run's kept sample buffer (``RUN/buffer/``, `gaprt-train distill`), holds out
a random share of its chunks, trains a student on the rest for ``--epochs`` passes (Adam, the
run's batch size and gradient clip, the run's label weights) and after each pass prints the
weighted label loss (the loss distillation minimises, normalised actions) on the held-out chunks
and on as many training chunks. If the held-out loss does not fall, more epochs or a smaller step
will not make the student fit its labels better: what is left is not learnable from these samples.

    python scripts/buffer_fit.py runs/student_s25t3 --init-from runs/pixel_s25.onnx --epochs 3 --lr 3e-5 --json

With ``--probe`` only an auxiliary head on the frozen student's GRU output is trained, to predict
the gap's centre and covariance in the body frame (:func:`training.student.gap_moments`); the
held-out R^2 of each of the nine moments says how much of where the gap is the student's state holds.

    python scripts/buffer_fit.py runs/student_s27c28 --init-from runs/pixel_s26.onnx --probe --epochs 4 --lr 1e-3 --json

Session 26 (docs/teacher-experiments.md), on runs/student_s25t3's buffer: the held-out loss of session
25's student rose from 0.000894 to 0.001003 after one pass at the runs' lr 1.5e-4 and went 0.000894 ->
0.000925 over three at 3e-5, while its loss on the training chunks fell 5-10%. Split by chunk (the
neighbours of a held-out chunk, from the same flight, are trained on); Adam starts cold.
"""
from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from pathlib import Path

import numpy as np
import torch

from training.distill import ChunkBuffer, buffer_losses, load_student_weights, make_student, train_aux_head, train_on_buffer
from training.student import GAP_CENTRE_SCALE_M, count_parameters, grow_student
from training.onnx_import import pixel_student_from_onnx


MOMENTS = ("cx", "cy", "cz", "xx", "xy", "xz", "yy", "yz", "zz")
DISTANCE_BINS_M = ((0.3, 1.0), (1.0, 2.0), (2.0, 4.0))  # of the gap's centre ahead of the vehicle (body x; starts: 1.5-3 m)


@torch.no_grad()
def aux_r2(student, buffer: ChunkBuffer, chunks: np.ndarray, batch: int = 16) -> dict:
    """R^2 of the auxiliary head's prediction of each gap moment over the valid samples of ``chunks``
    whose targets are known: all of them ("all") and by the gap centre's distance ahead (m)."""
    student.eval()
    pred, tgt = [], []
    for i in range(0, len(chunks), batch):
        b = buffer.get(chunks[i:i + batch])
        _, _, y = student.sequence(b["image"], b["proprio"], b["h0"], b["start"], outputs=True)
        known = b["valid"].bool() & torch.isfinite(b["aux"]).all(-1)
        pred.append(student.aux_head(y[known]).numpy())
        tgt.append(b["aux"][known].numpy())
    pred, tgt = np.concatenate(pred), np.concatenate(tgt)
    ahead = tgt[:, 0] * GAP_CENTRE_SCALE_M

    def r2(m):  # NaN where the moment does not vary over the samples
        var = tgt[m].var(0)
        err = ((pred[m] - tgt[m]) ** 2).mean(0)
        return {k: round(float(1 - e / v), 3) if v > 0 else float("nan") for k, e, v in zip(MOMENTS, err, var)}

    out = {"all": {"samples": int(len(tgt)), **r2(slice(None))}}
    for lo, hi in DISTANCE_BINS_M:
        m = (ahead >= lo) & (ahead < hi)
        if m.sum() >= 50:
            out[f"{lo:g}-{hi:g} m"] = {"samples": int(m.sum()), **r2(m)}
    return out


def fit(run: str | Path, init_from: str | Path | None = None, epochs: int = 3, lr: float = 3e-5,
        held_out: float = 0.2, seed: int = 0, aux_weight: float | None = None, probe: bool = False,
        grow: dict | None = None, log=print) -> dict:
    """Train on the run's buffer less a held-out share of its chunks; the losses before and after each epoch.
    ``aux_weight``: the auxiliary gap-moment loss's weight (None: the run's own; > 0 needs a buffer
    with the gap moments, i.e. one written since they are kept). ``probe``: train only an auxiliary
    head on the frozen student (weight 1 unless given) and report its held-out R^2 per moment.
    ``grow``: {"channels", "feature_dim", "hidden"} (None: as the source's) of a wider student grown
    from the loaded one with its function kept (:func:`training.student.grow_student`), which trains instead."""
    run = Path(run)
    ck = torch.load(run / "checkpoint.pt", weights_only=False, map_location="cpu")
    a = ck["args"]
    if ck.get("buffer") is None or not (run / "buffer").is_dir():
        raise FileNotFoundError(f"{run}: no kept buffer (the run was started with --buffer-in-ram)")
    if not 0.0 < held_out < 1.0:
        raise ValueError(f"--held-out must be in (0, 1), got {held_out}")
    buffer = ChunkBuffer.reopen(run / "buffer", ck["buffer"], a["hidden"], add_aux_file=False)  # only read
    rng = np.random.default_rng(seed)
    chunks = rng.permutation(buffer.held())
    n_val = max(1, int(round(len(chunks) * held_out)))
    if n_val >= len(chunks):
        raise ValueError(f"{run}: {len(chunks)} chunk(s) in the buffer, too few to hold some out")
    val, train = chunks[:n_val], chunks[n_val:]
    train_sample = train[:n_val]  # as many training chunks as held-out ones (where there are), for a like-for-like loss
    aux_weight = (1.0 if probe else float(a.get("aux_weight") or 0.0)) if aux_weight is None else float(aux_weight)
    if probe and not aux_weight > 0:
        raise ValueError("--probe trains the auxiliary head: it needs --aux-weight > 0")
    if probe and grow:
        raise ValueError("--probe reads the student as it is: not with --channels / --feature-dim / --hidden")
    if not aux_weight >= 0:
        raise ValueError(f"--aux-weight must be >= 0, got {aux_weight}")
    if aux_weight > 0 and not np.isfinite(buffer.aux[train]).all(-1)[buffer.valid[train]].any():
        raise ValueError(f"{run}: its buffer holds no gap moments (written before they were kept): "
                         "no auxiliary loss to train on")
    student = make_student({**a, "aux_weight": aux_weight})
    try:
        if init_from is None:
            load_student_weights(student, ck["student"])
            source = f"{run}/checkpoint.pt"
            log("note: the run's own student has trained on every chunk of its buffer, the held-out ones too; "
                "pass --init-from the student the run started from for a held-out test")
        elif str(init_from).endswith(".onnx"):
            load_student_weights(student, pixel_student_from_onnx(init_from)[0].state_dict())
            source = str(init_from)
        else:
            load_student_weights(student, torch.load(init_from, weights_only=False, map_location="cpu")["student"])
            source = str(init_from)
    except (KeyError, RuntimeError, EOFError, pickle.UnpicklingError) as e:
        raise ValueError(f"--init-from {init_from}: not a student of this run's network ({type(e).__name__}: {e})"
                         ) from None
    if grow:
        n0 = count_parameters(student)
        student = grow_student(student, grow.get("channels"), grow.get("feature_dim"), grow.get("hidden"))
        log(f"grown from {n0:,} to {count_parameters(student):,} parameters, its function kept")
        if student.hidden > buffer.h0.shape[1]:  # the chunks' stored states, in RAM, padded: the new units at rest
            buffer.h0 = np.pad(buffer.h0, ((0, 0), (0, student.hidden - buffer.h0.shape[1])))
    if probe:  # a fresh head, also where the source has one of its own: what the state holds, not what a head learnt
        student.aux_head = make_student({**a, "aux_weight": 1.0}).aux_head
    opt = torch.optim.Adam(student.aux_head.parameters() if probe else student.parameters(), lr=lr)

    def row(ep: int, wall: float) -> dict:
        tr, ho = buffer_losses(student, buffer, chunks=train_sample), buffer_losses(student, buffer, chunks=val)
        r = {"epoch": ep, "train": tr["label"], "held_out": ho["label"], "wall_s": round(wall, 1)}
        if aux_weight > 0:
            r.update(train_aux=tr["aux"], held_out_aux=ho["aux"])
        aux = f" (aux: train {r['train_aux']:.5f} held-out {r['held_out_aux']:.5f})" if aux_weight > 0 else ""
        log(f"epoch {ep}: train {r['train']:.6f} held-out {r['held_out']:.6f}{aux}" + (f" ({wall:.0f} s)" if ep else ""))
        return r

    log(f"{len(chunks)} chunks of {a['chunk_len']} steps: {len(train)} to train on, {n_val} held out; "
        f"student from {source}" + ("; a probe: only the auxiliary head trains" if probe else
                                    f"; auxiliary loss weight {aux_weight:g}" if aux_weight > 0 else ""))
    rows = [row(0, 0.0)]
    for ep in range(1, epochs + 1):
        t0 = time.perf_counter()
        if probe:  # only the head learns; the student's own network stays as it came
            train_aux_head(student, buffer, 1, a["batch"], rng, max_grad_norm=a.get("max_grad_norm", 1.0), chunks=train,
                           opt=opt)
        else:
            train_on_buffer(student, opt, buffer, 1, a["batch"], rng, a.get("max_grad_norm", 1.0), chunks=train,
                            aux_weight=aux_weight)
        rows.append(row(ep, time.perf_counter() - t0))
    r2 = aux_r2(student, buffer, np.sort(val)) if aux_weight > 0 else None
    if r2 is not None:
        for k, v in r2.items():
            log(f"held-out R^2 ({k}, {v['samples']} samples): " + " ".join(f"{m} {v[m]:.2f}" for m in MOMENTS))
    return {"run": str(run), "init_from": source, "lr": lr, "aux_weight": aux_weight, "probe": probe,
            "parameters": count_parameters(student), **({"grow": grow} if grow else {}),
            **({"held_out_r2": r2} if r2 is not None else {}),
            "chunks": int(len(chunks)), "held_out_chunks": int(n_val),
            "chunk_len": int(a["chunk_len"]), "epochs": rows,
            "split": {"train": sorted(int(c) for c in train), "held_out": sorted(int(c) for c in val)}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                epilog="The buffer's files are only read, but a run still writing to them changes chunks under the check: "
                                       "use a finished (or stopped) run.")
    p.add_argument("run", help="a distillation run directory with a kept buffer (RUN/buffer/, RUN/checkpoint.pt)")
    p.add_argument("--init-from", default=None, help="student to start from: .onnx or a checkpoint / snapshot (.pt); "
                                                     "default: the run's own, at its checkpoint")
    p.add_argument("--epochs", type=int, default=3, help="passes over the training chunks (default 3)")
    p.add_argument("--lr", type=float, default=3e-5, help="Adam's step size (default 3e-5)")
    p.add_argument("--held-out", type=float, default=0.2, help="share of the chunks held out (default 0.2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the split and the batch order (default 0)")
    p.add_argument("--aux-weight", type=float, default=None,
                   help="weight of the auxiliary gap-moment loss to train with (default: the run's own --aux-weight); "
                        "needs a buffer that holds the gap moments")
    p.add_argument("--probe", action="store_true",
                   help="train only an auxiliary head on the frozen student and report its held-out R^2 per gap "
                        "moment: how much of the gap's pose the student's state holds")
    p.add_argument("--channels", type=int, nargs="+", default=None, metavar="C",
                   help="grow the student to these CNN channels per layer (as many layers, each >= the source's), "
                        "its function kept, and train that instead (capacity: does a wider network fit held-out "
                        "chunks better?)")
    p.add_argument("--feature-dim", type=int, default=None, help="grow the encoder's features to this many")
    p.add_argument("--hidden", type=int, default=None, help="grow the GRU to this many units")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--json", action="store_true", help="print one JSON object at the end")
    args = p.parse_args(argv)
    if args.epochs < 0:
        p.error(f"--epochs must be >= 0, got {args.epochs}")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    try:
        res = fit(args.run, args.init_from, args.epochs, args.lr, args.held_out, args.seed, args.aux_weight, args.probe,
                  {"channels": args.channels, "feature_dim": args.feature_dim, "hidden": args.hidden}
                  if (args.channels or args.feature_dim or args.hidden) else None,
                  log=(lambda m: print(m, file=sys.stderr, flush=True)) if args.json else print)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
