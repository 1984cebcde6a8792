"""The task distribution: gap geometry x gap pose (roll) x start state, and its subspaces.

Informed reset divides the distribution into ``i x j x k`` subspaces: every geometry
(i), ``j`` equal bins of the gap-roll range, and ``k`` start-state cells. Start cells
form a grid over (lateral, vertical, distance) whose shape :func:`start_grid` derives
from ``k`` (its prime factors dealt round-robin to lateral, vertical, distance).
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from .gapset import GapSet
from .rotations import quat_from_yaw, rot_x, rot_z


@dataclass
class TaskBatch:
    """A batch of sampled tasks (world NED). All arrays have leading size N."""

    gap_index: np.ndarray  # [N] int, index into gapset.gaps
    roll_rad: np.ndarray  # [N] gap roll about its normal
    yaw_rad: np.ndarray  # [N] heading of the wall normal
    center_m: np.ndarray  # [N, 3] gap centre, NED
    p0_m: np.ndarray  # [N, 3] start position, NED
    v0_m_s: np.ndarray  # [N, 3] start velocity, NED
    q0_wxyz: np.ndarray  # [N, 4] start attitude, body FRD -> world NED
    subspace: np.ndarray  # [N] int, flat subspace index (-1 if unknown)

    def __len__(self) -> int:
        return len(self.gap_index)

    def take(self, idx: np.ndarray) -> "TaskBatch":
        """The tasks at ``idx``, as a new batch."""
        return TaskBatch(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    @property
    def R_wg(self) -> np.ndarray:
        """Gap frame -> world rotation [N, 3, 3]; column 0 is the wall normal (travel direction)."""
        return gap_rotation(self.yaw_rad, self.roll_rad)


def gap_rotation(yaw_rad: np.ndarray, roll_rad: np.ndarray) -> np.ndarray:
    """R_wg = Rz(yaw) @ Rx(roll): gap frame (x^g normal, y^g, z^g down) to world NED."""
    return rot_z(yaw_rad) @ rot_x(roll_rad)


def wall_frame_offsets(d: np.ndarray, yaw_rad) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Offsets ``d`` [N, 3] (world NED, m) from a gap centre in the un-rolled wall frame: (along the
    wall normal, lateral, vertical down) [N] each, m; ``yaw_rad`` the normal's heading ([N] or scalar)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]


def _prime_factors(n: int) -> list[int]:
    out, f = [], 2
    while n > 1:
        while n % f == 0:
            out.append(f)
            n //= f
        f += 1
    return out


def start_grid(k: int) -> tuple[int, int, int]:
    """Cells along (lateral, vertical, distance) for ``k`` start bins; product == k."""
    if k < 1:
        raise ValueError(f"start bins must be >= 1, got {k}")
    dims = [1, 1, 1]
    for i, f in enumerate(sorted(_prime_factors(k), reverse=True)):
        dims[i % 3] *= f
    return dims[0], dims[1], dims[2]


class TaskDistribution:
    """Samples tasks from a gap set, optionally restricted to subspaces."""

    def __init__(self, gapset: GapSet, roll_bins: int = 1, start_bins: int = 1):
        if roll_bins < 1:
            raise ValueError(f"roll bins must be >= 1, got {roll_bins}")
        self.gapset = gapset
        self.roll_bins = int(roll_bins)
        self.start_bins = int(start_bins)
        self.grid = start_grid(start_bins)

    @property
    def n_subspaces(self) -> int:
        return len(self.gapset.gaps) * self.roll_bins * self.start_bins

    def split(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Flat subspace index -> (geometry i, roll bin j, start bin k)."""
        idx = np.asarray(idx)
        i, rest = np.divmod(idx, self.roll_bins * self.start_bins)
        j, k = np.divmod(rest, self.start_bins)
        return i, j, k

    def join(self, i, j, k) -> np.ndarray:
        return (np.asarray(i) * self.roll_bins + np.asarray(j)) * self.start_bins + np.asarray(k)

    def sample(self, rng: np.random.Generator, n: int, subspace: np.ndarray | None = None) -> TaskBatch:
        """Sample ``n`` tasks; uniform over everything, or inside the given subspaces [n]."""
        pose, start = self.gapset.pose, self.gapset.start
        if subspace is None:
            subspace = rng.integers(0, self.n_subspaces, size=n)
        subspace = np.asarray(subspace, dtype=np.int64)
        gi, rj, sk = self.split(subspace)
        lo, hi = np.deg2rad(pose.roll_deg)
        roll = lo + (rj + rng.random(n)) * (hi - lo) / self.roll_bins
        yaw = np.deg2rad(rng.uniform(*pose.yaw_deg, size=n))
        center = np.broadcast_to(np.asarray(pose.center_m, dtype=np.float64), (n, 3)).copy()
        kl, kv, kd = self.grid
        cl, rem = np.divmod(sk, kv * kd)
        cv, cd = np.divmod(rem, kd)

        def cell(rng_, c, cells, low_high):
            lo_, hi_ = low_high
            return lo_ + (c + rng_.random(n)) * (hi_ - lo_) / cells

        lateral = cell(rng, cl, kl, start.lateral_m)
        vertical = cell(rng, cv, kv, start.vertical_m)
        distance = cell(rng, cd, kd, start.distance_m)
        offset_wall = np.stack([-distance, lateral, vertical], axis=1)  # un-rolled wall frame
        Rz = rot_z(yaw)
        p0 = center + np.einsum("nij,nj->ni", Rz, offset_wall)
        to_gap = center - p0
        heading = np.arctan2(to_gap[:, 1], to_gap[:, 0]) + np.deg2rad(rng.uniform(*start.yaw_noise_deg, size=n))
        q0 = quat_from_yaw(heading)
        speed = rng.uniform(*start.speed_m_s, size=n)
        v0 = speed[:, None] * to_gap / np.linalg.norm(to_gap, axis=1, keepdims=True)
        return TaskBatch(gap_index=gi, roll_rad=roll, yaw_rad=yaw, center_m=center, p0_m=p0,
                         v0_m_s=v0, q0_wxyz=q0, subspace=subspace)

    def locate(self, gap_index: np.ndarray, roll_rad: np.ndarray, p_rel_wall: np.ndarray) -> np.ndarray:
        """Subspace index of tasks given geometry, roll and the start offset
        ``[-distance, lateral, vertical]`` in the un-rolled wall frame [N, 3]."""
        pose, start = self.gapset.pose, self.gapset.start
        lo, hi = np.deg2rad(pose.roll_deg)

        def bin_of(x, low_high, cells):
            lo_, hi_ = low_high
            if hi_ <= lo_:
                return np.zeros(np.shape(x), dtype=np.int64)
            return np.clip(((x - lo_) / (hi_ - lo_) * cells).astype(np.int64), 0, cells - 1)

        j = bin_of(roll_rad, (lo, hi), self.roll_bins)
        kl, kv, kd = self.grid
        cl = bin_of(p_rel_wall[:, 1], start.lateral_m, kl)
        cv = bin_of(p_rel_wall[:, 2], start.vertical_m, kv)
        cd = bin_of(-p_rel_wall[:, 0], start.distance_m, kd)
        k = (cl * kv + cv) * kd + cd
        return self.join(gap_index, j, k)
