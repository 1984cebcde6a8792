"""The student's own informed reset: a pool of mid-flight states the student went on to fail from.

Distillation (training.distill) snapshots each student-driven episode once it is a set distance in
front of the wall, or (last-pass) at each state from which the CEM teacher's plan passes: the env's episode state (``GapVecEnv.snapshot``) and the student's GRU state
entering that step. When the episode then fails, the snapshot joins this pool. Later collections
put envs back into pool states (``GapVecEnv.restore``) for the student of then to fly again, so the
part of a flight the student loses (session 28: mostly 0.5-2 m out) is labelled again, from the
student's own states, as often as ``uses`` allows.

Entries are kept per env group (a gap set: a state only makes sense on its own gap set), oldest
dropped beyond ``capacity``, and handed out only to collections after the one that made them
(within one collection the student has not changed, and a flight without noise would fly the same).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PoolEntry:
    state: dict  # name -> one env's row of GapVecEnv.snapshot
    h: np.ndarray  # [hidden] the student's GRU state entering the snapshot's step
    made: int  # the collection that added it
    uses: int  # times it has been flown again


class StatePool:
    """Per-group FIFO of :class:`PoolEntry` (``capacity`` per group)."""

    def __init__(self, groups: int, capacity: int):
        if capacity < 1:
            raise ValueError(f"pool capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self.entries: list[list[PoolEntry]] = [[] for _ in range(groups)]

    def __len__(self) -> int:
        return sum(len(e) for e in self.entries)

    def add(self, group: int, entry: PoolEntry) -> None:
        pool = self.entries[group]
        pool.append(entry)
        if len(pool) > self.capacity:
            del pool[0]

    def take(self, group: int, n: int, before: int, rng: np.random.Generator) -> list[PoolEntry]:
        """Remove and return up to ``n`` random entries of ``group`` made before collection ``before``."""
        pool = self.entries[group]
        ok = [i for i, e in enumerate(pool) if e.made < before]
        if not ok or n <= 0:
            return []
        pick = set(rng.choice(ok, size=min(n, len(ok)), replace=False).tolist())
        out = [e for i, e in enumerate(pool) if i in pick]
        self.entries[group] = [e for i, e in enumerate(pool) if i not in pick]
        return out


def stack_states(entries: list[PoolEntry]) -> tuple[dict, np.ndarray]:
    """The entries' states as one ``GapVecEnv.restore`` batch and their GRU states [m, hidden]."""
    state = {k: np.stack([e.state[k] for e in entries]) for k in entries[0].state}
    return state, np.stack([e.h for e in entries])
