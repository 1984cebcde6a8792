"""Weight averaging of a run's snapshots (stochastic weight averaging, done after the run).

A PPO teacher's deterministic policy moves by a few points of success from one evaluation to
the next around its plateau (session 5: 54.5-58.0% on the same 1000 seed-2 'hard' episodes for
five snapshots of one run), and a DAgger student by more. The snapshots of one run, or of runs
forked from one checkpoint, lie in one basin: the mean of their weights is itself a policy and
flies better than the snapshots it averages (docs/teacher-experiments.md, session 6).

:func:`average_checkpoints` takes the element-wise mean of every floating-point tensor of the
networks (``actor``/``critic`` of a teacher, ``student`` of a distillation), observation
statistics included, and keeps the rest (arguments, step counts) from the last file; the
optimizer state is dropped (a mean of Adam moments is no optimizer state). The result is a
checkpoint that ``gaprt-train export`` (and, for a teacher, ``teacher --init-from``) accepts,
with ``averaged_from`` naming its sources; it does not resume a run.
"""
from __future__ import annotations

from pathlib import Path

import torch

NETWORK_KEYS = ("actor", "critic", "student", "pixel_rl")


def snapshot_iteration(path: Path) -> int | None:
    """NN of a snapshot file ``iter_NN.pt``; None for a file not named by an iteration number."""
    digits = Path(path).stem[len("iter_"):]
    return int(digits) if Path(path).stem.startswith("iter_") and digits.isdigit() else None


def snapshot_files(run_dir: str | Path, first: int = 0, last: int | None = None) -> list[Path]:
    """``RUN/snapshots/iter_NN.pt`` with ``first <= NN <= last`` (``last`` None: no bound), in
    iteration order; files there not named by an iteration number are left out."""
    numbered = [(n, p) for p in Path(run_dir).glob("snapshots/iter_*.pt") if (n := snapshot_iteration(p)) is not None]
    return [p for n, p in sorted(numbered) if n >= first and (last is None or n <= last)]


def average_checkpoints(paths: list[str | Path]) -> dict:
    """The checkpoint whose network weights are the mean of ``paths``' (same architecture).

    Raises ``ValueError`` for no files, the same file twice, checkpoints of different kinds or
    networks whose tensors differ in name or shape; ``FileNotFoundError`` for a missing file."""
    paths = [Path(p) for p in paths]
    if not paths:
        raise ValueError("nothing to average: no checkpoint files given")
    seen = [p.resolve() for p in paths]
    twice = sorted({str(p) for p in seen if seen.count(p) > 1})
    if twice:
        raise ValueError(f"the same checkpoint given twice: {twice}")
    cks = []
    for p in paths:
        if not p.is_file():
            raise FileNotFoundError(f"no checkpoint at {p}")
        cks.append(torch.load(p, weights_only=False))
    nets = [k for k in NETWORK_KEYS if k in cks[0]]
    if not nets:
        raise ValueError(f"{paths[0]} holds none of the networks {NETWORK_KEYS}")
    for p, ck in zip(paths[1:], cks[1:]):
        if [k for k in NETWORK_KEYS if k in ck] != nets:
            raise ValueError(f"{p} is not the same kind of checkpoint as {paths[0]}")
        for net in nets:
            a, b = cks[0][net], ck[net]
            if a.keys() != b.keys() or any(a[k].shape != b[k].shape for k in a):
                raise ValueError(f"{p}: its {net} differs in architecture from {paths[0]}'s")
    out = {k: v for k, v in cks[-1].items() if k != "opt"}
    for net in nets:
        avg = {}
        for k, v in cks[-1][net].items():
            if torch.is_floating_point(v):
                avg[k] = (sum(ck[net][k].double() for ck in cks) / len(cks)).to(v.dtype)
            else:
                avg[k] = v.clone()
        out[net] = avg
    out["averaged_from"] = [str(p) for p in paths]
    return out


def average_to_file(paths: list[str | Path], out: str | Path) -> Path:
    """Average ``paths`` and save the checkpoint to ``out`` (its folders made)."""
    ck = average_checkpoints(paths)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(ck, out)
    return out


class WeightEMA:
    """An exponential moving average of a module's floating-point parameters, updated after every
    optimizer step (``ema <- decay * ema + (1 - decay) * param``), kept during training where
    :func:`average_checkpoints` averages snapshots after it. It starts at the module's weights.
    :meth:`module_state` is the module's ``state_dict`` with the averaged parameters and the
    module's own buffers (observation statistics), so it loads, averages and exports like a
    snapshot. ``decay`` in [0, 1): 1 / (1 - decay) optimizer steps is its horizon."""

    def __init__(self, module: torch.nn.Module, decay: float):
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"EMA decay must be in [0, 1), got {decay}")
        self.decay = float(decay)
        self.names = [n for n, p in module.named_parameters() if torch.is_floating_point(p)]
        params = dict(module.named_parameters())
        self.shadow = [params[n].detach().clone() for n in self.names]
        self.updates = 0

    @torch.no_grad()
    def update(self, module: torch.nn.Module) -> None:
        """One step towards ``module``'s current parameters."""
        params = dict(module.named_parameters())
        for s, name in zip(self.shadow, self.names):
            s.lerp_(params[name], 1.0 - self.decay)
        self.updates += 1

    def module_state(self, module: torch.nn.Module) -> dict:
        """``module.state_dict()`` with the averaged parameters in place of its own."""
        state = {k: v.clone() for k, v in module.state_dict().items()}
        for n, t in zip(self.names, self.shadow):
            state[n] = t.clone()
        return state

    def state_dict(self) -> dict:
        return {"decay": self.decay, "updates": self.updates, "shadow": dict(zip(self.names, self.shadow))}

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict` (same parameter names); the decay stays this object's."""
        if list(state["shadow"]) != self.names:
            raise ValueError("the EMA state is of a different network")
        self.shadow = [state["shadow"][n].detach().clone() for n in self.names]
        self.updates = int(state["updates"])
