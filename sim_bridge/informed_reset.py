"""Informed reset: a bank of states along model-based trajectories, per task subspace.

Written by ``gaprt-train trajopt`` (one trajectory per subspace), read by the vector
env's reset. A reset from the bank puts the env into the trajectory's own task (gap
geometry, roll, centre) at a random state along it, never inside the traversing zone.

File format (``.npz``, compact float32):
  gapset            str    name of the gap set the trajectories were solved for
  gap_names         [G]    geometry names, in the gap set's order
  traj_gap_index    [T]    int
  traj_roll_rad     [T], traj_yaw_rad [T], traj_center_m [T, 3]
  traj_subspace     [T]    flat subspace index (TaskDistribution.join)
  traj_offset       [T+1]  states of trajectory i are rows offset[i]:offset[i+1]
  p_m [S,3], v_m_s [S,3], a_m_s2 [S,3], q_wxyz [S,4], omega_rad_s [S,3], twr [S]
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

_STATE_KEYS = ("p_m", "v_m_s", "a_m_s2", "q_wxyz", "omega_rad_s", "twr")
_TRAJ_KEYS = ("traj_gap_index", "traj_roll_rad", "traj_yaw_rad", "traj_center_m", "traj_subspace", "traj_offset")


@dataclass
class StateBank:
    gapset: str
    gap_names: list[str]
    traj_gap_index: np.ndarray
    traj_roll_rad: np.ndarray
    traj_yaw_rad: np.ndarray
    traj_center_m: np.ndarray
    traj_subspace: np.ndarray
    traj_offset: np.ndarray
    p_m: np.ndarray
    v_m_s: np.ndarray
    a_m_s2: np.ndarray
    q_wxyz: np.ndarray
    omega_rad_s: np.ndarray
    twr: np.ndarray
    eligible: np.ndarray | None = None  # [S] bool, set by ``restrict``
    time_to_zone_s: np.ndarray | None = None  # [S] time until the trajectory enters the zone, set by ``restrict``

    @property
    def n_trajectories(self) -> int:
        return len(self.traj_gap_index)

    @property
    def n_states(self) -> int:
        return len(self.p_m)

    def save(self, path: str | Path) -> None:
        arrays = {k: getattr(self, k) for k in _TRAJ_KEYS + _STATE_KEYS}
        np.savez_compressed(path, gapset=np.array(self.gapset), gap_names=np.array(self.gap_names), **arrays)

    @classmethod
    def load(cls, path: str | Path) -> "StateBank":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no informed-reset dataset here (make one with `gaprt-train trajopt`)")
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in _TRAJ_KEYS + _STATE_KEYS + ("gapset", "gap_names") if k not in z]
            if missing:
                raise ValueError(f"{path}: not an informed-reset dataset, missing {missing}")
            kw = {k: z[k] for k in _TRAJ_KEYS + _STATE_KEYS}
            bank = cls(gapset=str(z["gapset"]), gap_names=[str(x) for x in z["gap_names"]], **kw)
        if bank.n_trajectories == 0:
            raise ValueError(f"{path}: the dataset holds no trajectories")
        return bank

    @classmethod
    def merge(cls, banks: list["StateBank"], repeats: list[int] | None = None) -> "StateBank":
        """One bank holding every trajectory of ``banks`` (the same gap set), bank i's ``repeats[i]``
        times: reset draws a trajectory uniformly, so repeating a small bank weights it up."""
        repeats = repeats or [1] * len(banks)
        if len(repeats) != len(banks) or min(repeats) < 1:
            raise ValueError("merge needs one repeat count >= 1 per bank")
        if len({(b.gapset, tuple(b.gap_names)) for b in banks}) != 1:
            raise ValueError("merge: the banks are for different gap sets")
        tasks, states = [], []
        for b, r in zip(banks, repeats):
            for _ in range(r):
                for t in range(b.n_trajectories):
                    rows = slice(b.traj_offset[t], b.traj_offset[t + 1])
                    tasks.append({"gap_index": b.traj_gap_index[t], "roll_rad": b.traj_roll_rad[t],
                                  "yaw_rad": b.traj_yaw_rad[t], "center_m": b.traj_center_m[t],
                                  "subspace": b.traj_subspace[t]})
                    states.append({k: getattr(b, k)[rows] for k in _STATE_KEYS})
        return cls.from_trajectories(banks[0].gapset, banks[0].gap_names, tasks, states)

    @classmethod
    def from_trajectories(cls, gapset: str, gap_names: list[str], tasks: list[dict], states: list[dict]) -> "StateBank":
        """Build from per-trajectory task dicts (gap_index, roll_rad, yaw_rad, center_m, subspace)
        and state dicts with the arrays named in ``_STATE_KEYS``."""
        lengths = [len(s["p_m"]) for s in states]
        offset = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        cat = {k: np.concatenate([np.asarray(s[k], dtype=np.float32).reshape(len(s["p_m"]), -1) for s in states])
               for k in _STATE_KEYS}
        cat["twr"] = cat["twr"][:, 0]
        return cls(gapset=gapset, gap_names=list(gap_names),
                   traj_gap_index=np.array([t["gap_index"] for t in tasks], dtype=np.int64),
                   traj_roll_rad=np.array([t["roll_rad"] for t in tasks], dtype=np.float32),
                   traj_yaw_rad=np.array([t["yaw_rad"] for t in tasks], dtype=np.float32),
                   traj_center_m=np.array([t["center_m"] for t in tasks], dtype=np.float32).reshape(-1, 3),
                   traj_subspace=np.array([t["subspace"] for t in tasks], dtype=np.int64),
                   traj_offset=offset, **cat)

    def restrict(self, zone_half_length_m: float, zone_radius_m: float) -> None:
        """Mark states eligible for reset: not inside the traversing zone (paper: states that
        satisfy the traversing reward's condition are not sampled), and not past the wall."""
        traj = np.repeat(np.arange(self.n_trajectories), np.diff(self.traj_offset))
        from .tasks import gap_rotation

        R = gap_rotation(self.traj_yaw_rad[traj].astype(np.float64), self.traj_roll_rad[traj].astype(np.float64))
        d = self.p_m.astype(np.float64) - self.traj_center_m[traj]
        xg = np.einsum("ni,ni->n", R[:, :, 0], d)
        in_zone = (np.abs(xg) <= zone_half_length_m) & (np.linalg.norm(d, axis=1) <= zone_radius_m)
        self.eligible = ~in_zone & (xg < 0.0)
        # time (control periods of 20 ms) until each trajectory first reaches x^g >= -l
        from gaprt.contract import CONTROL_DT_S

        reached = xg >= -zone_half_length_m
        idx = np.arange(self.n_states)
        hit = np.flatnonzero(reached)
        first_hit = np.full(self.n_trajectories, np.iinfo(np.int64).max)
        np.minimum.at(first_hit, traj[hit], hit)
        first = np.where(first_hit == np.iinfo(np.int64).max, self.traj_offset[1:], first_hit)
        self.time_to_zone_s = np.maximum(first[traj] - idx, 0) * CONTROL_DT_S
        if not self.eligible.any():
            raise ValueError("no informed-reset state lies outside the traversing zone")

    def sample(self, rng: np.random.Generator, n: int, focus_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Pick ``n`` (trajectory index, state row) pairs: a uniformly chosen trajectory, then
        a uniformly chosen eligible state on it (the paper). With ``focus_s``, states are
        instead weighted by exp(-time_to_zone / focus_s): more starts close to the gap."""
        if self.eligible is None:
            raise RuntimeError("call restrict() before sample()")
        if focus_s:
            rows = np.flatnonzero(self.eligible)
            w = np.exp(-self.time_to_zone_s[rows] / focus_s)
            pick = rows[rng.choice(len(rows), size=n, p=w / w.sum())]
            traj = np.searchsorted(self.traj_offset, pick, side="right") - 1
            return traj, pick
        rows = np.flatnonzero(self.eligible)
        traj_of_row = np.repeat(np.arange(self.n_trajectories), np.diff(self.traj_offset))[rows]
        counts = np.bincount(traj_of_row, minlength=self.n_trajectories)
        usable = np.flatnonzero(counts)
        t = usable[rng.integers(0, len(usable), size=n)]
        starts = np.concatenate([[0], np.cumsum(counts)])[t]
        pick = starts + (rng.random(n) * counts[t]).astype(np.int64)
        return t, rows[np.minimum(pick, len(rows) - 1)]
