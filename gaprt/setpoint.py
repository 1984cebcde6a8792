"""The output boundary: a command becomes a SET_ATTITUDE_TARGET, finite and inside the contract.

Pure functions; the loop calls :func:`sanitize_command` on everything it sends (policy,
neutral and failsafe commands alike) and :func:`attitude_target` to get the fields of the
message. Nothing that leaves the runtime can be NaN or outside the contract's ranges.

SET_ATTITUDE_TARGET as the runtime sends it (PX4 offboard, "body rates + thrust"):

* ``type_mask = 128`` (ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE): the quaternion field
  is ignored (sent as identity); body roll/pitch/yaw rates (bits 1, 2, 4 clear) and thrust
  (bit 64 clear) are used; ``thrust_body`` (bit 32) is not used.
* body rates in rad/s, body FRD: the command's ``p, q, r``.
* ``thrust`` normalised 0..1: ``twr_to_mavlink_thrust(twr, hover_thrust)``, with
  ``hover_thrust`` the autopilot's MPC_THR_HOVER.
"""
from __future__ import annotations

import math

import numpy as np

from .contract import COMMAND_HIGH, COMMAND_LOW, twr_to_mavlink_thrust

TYPE_MASK_ATTITUDE_IGNORE = 128  # ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
IDENTITY_Q = (1.0, 0.0, 0.0, 0.0)

NEUTRAL_COMMAND = np.array([1.0, 0.0, 0.0, 0.0])  # hover thrust-to-weight, zero body rates

# sanitise flags (bit field, logged per step)
FLAG_NONFINITE = 1  # the command had NaN/inf: replaced by the fallback
FLAG_CLIPPED = 2  # a component was outside the contract: clipped
FLAG_BAD_SHAPE = 4  # not 4 numbers: replaced by the fallback

HOVER_THRUST_RANGE = (0.05, 0.95)  # a hover thrust outside this is not a multicopter's MPC_THR_HOVER


def sanitize_command(command, fallback=NEUTRAL_COMMAND) -> tuple[np.ndarray, int]:
    """Return ``(command [4] float64 inside [COMMAND_LOW, COMMAND_HIGH], flags)``.

    Non-finite or mis-shaped input is replaced by ``fallback`` (itself sanitised; the
    neutral hover command by default); out-of-range components are clipped.
    """
    flags = 0
    try:
        c = np.asarray(command, dtype=np.float64).reshape(4)
    except (TypeError, ValueError):
        c, flags = None, FLAG_BAD_SHAPE
    if c is not None and not np.all(np.isfinite(c)):
        c, flags = None, FLAG_NONFINITE
    if c is None:
        fb = np.asarray(fallback, dtype=np.float64).reshape(4)
        c = fb if np.all(np.isfinite(fb)) else NEUTRAL_COMMAND.copy()
    clipped = np.clip(c, COMMAND_LOW, COMMAND_HIGH)
    if np.any(clipped != c):
        flags |= FLAG_CLIPPED
    return clipped, flags


def check_hover_thrust(value) -> float:
    """Validate MPC_THR_HOVER as read from the autopilot; raise ``ValueError`` saying why."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"MPC_THR_HOVER {value!r} is not a number") from None
    lo, hi = HOVER_THRUST_RANGE
    if not math.isfinite(v) or not lo <= v <= hi:
        raise ValueError(f"MPC_THR_HOVER {v!r} is outside {lo}..{hi}; refusing to convert thrust with it")
    return v


def attitude_target(command: np.ndarray, hover_thrust: float) -> tuple[int, tuple, float, float, float, float]:
    """Fields of SET_ATTITUDE_TARGET for a sanitised command ``[twr, p, q, r]``:
    ``(type_mask, q, roll_rate, pitch_rate, yaw_rate, thrust)``."""
    thrust = float(twr_to_mavlink_thrust(command[0], hover_thrust))
    return (TYPE_MASK_ATTITUDE_IGNORE, IDENTITY_Q, float(command[1]), float(command[2]), float(command[3]),
            thrust)


__all__ = ["sanitize_command", "attitude_target", "check_hover_thrust", "NEUTRAL_COMMAND",
           "TYPE_MASK_ATTITUDE_IGNORE", "FLAG_NONFINITE", "FLAG_CLIPPED", "FLAG_BAD_SHAPE"]
