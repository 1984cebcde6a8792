"""Rotations between body FRD and world NED, as the runtime needs them (numpy only).

The simulator has its own batched rotation helpers; the runtime may not import it, and
these are the few it needs, for one vehicle. Quaternions are w-x-y-z, body -> world.
"""
from __future__ import annotations

import numpy as np


def quat_to_rotmat(q_wxyz) -> np.ndarray:
    """Rotation matrix R_wb [3, 3] (body FRD -> world NED) of a quaternion (normalised here).

    A non-finite or zero quaternion raises ``ValueError``: an attitude the runtime cannot
    trust must not turn into a silent identity.
    """
    q = np.asarray(q_wxyz, dtype=np.float64).reshape(4)
    n = float(np.sqrt(q @ q))
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion {q.tolist()} is not a rotation")
    w, x, y, z = q / n
    return np.array([
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ])


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Quaternion w-x-y-z of ZYX Euler angles (yaw, then pitch, then roll)."""
    cr, sr = np.cos(roll_rad / 2), np.sin(roll_rad / 2)
    cp, sp = np.cos(pitch_rad / 2), np.sin(pitch_rad / 2)
    cy, sy = np.cos(yaw_rad / 2), np.sin(yaw_rad / 2)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


__all__ = ["quat_to_rotmat", "quat_from_euler"]
