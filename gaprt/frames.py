"""Rotations between body FRD and world NED, as the runtime needs them (numpy only).

The one definition of the quaternion -> rotation and Euler -> quaternion maps; the
simulator's batched helpers (``sim_bridge.rotations``) import them from here. Quaternions
are w-x-y-z, body -> world.
"""
from __future__ import annotations

import math

import numpy as np


def quat_to_rotmat_batch(q: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] (body FRD -> world NED) of unit quaternions [..., 4].

    The one definition of this map: the simulator's batched code uses it too.
    """
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = (q[..., i] for i in range(4))
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def quat_to_rotmat(q_wxyz) -> np.ndarray:
    """Rotation matrix R_wb [3, 3] (body FRD -> world NED) of one quaternion (normalised here).

    A non-finite or zero quaternion raises ``ValueError``: an attitude the runtime cannot
    trust must not turn into a silent identity. The same map as :func:`quat_to_rotmat_batch`,
    in scalar arithmetic: the runtime calls it several times per tick, where the batched
    form's array overhead costs ~20x more.
    """
    w, x, y, z = np.asarray(q_wxyz, dtype=np.float64).reshape(4).tolist()
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion {[w, x, y, z]} is not a rotation")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quat_from_euler(roll_rad, pitch_rad, yaw_rad) -> np.ndarray:
    """Quaternion(s) w-x-y-z [..., 4] of ZYX Euler angles (yaw, then pitch, then roll), rad."""
    cr, sr = np.cos(np.asarray(roll_rad) / 2), np.sin(np.asarray(roll_rad) / 2)
    cp, sp = np.cos(np.asarray(pitch_rad) / 2), np.sin(np.asarray(pitch_rad) / 2)
    cy, sy = np.cos(np.asarray(yaw_rad) / 2), np.sin(np.asarray(yaw_rad) / 2)
    return np.stack([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ], -1)


__all__ = ["quat_to_rotmat", "quat_to_rotmat_batch", "quat_from_euler"]
