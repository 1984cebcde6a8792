"""Safety: the monitor that decides when the policy may not fly, and the failsafe controller.

Pure parts only (no clock reads, no I/O): the loop passes in the times it measured.

Faults (:class:`Fault`), each checked on every flying tick:

=================  ==========================================================================
``stale_imu``      no HIGHRES_IMU received for ``imu_timeout_ms`` (wall clock)
``stale_camera``   the newest valid camera frame is older than ``camera_max_age_ms`` (sensor
                   time: exposure stamp vs the newest IMU stamp, plus the wall time since
                   that IMU sample in real time), or there is none
``heartbeat_lost`` no autopilot HEARTBEAT for ``heartbeat_timeout_ms`` (wall clock)
``inference``      the policy raised, or returned a non-finite action
``overrun``        a tick started more than ``max_late_ms`` after its deadline, or
                   ``max_consecutive_misses`` ticks in a row missed theirs
``estimator``      no velocity estimate (the autopilot's velocity stream stopped or was reset
                   and nothing re-initialised it)
=================  ==========================================================================

The failsafe (the loop's FAILSAFE phase): :func:`level_hold_command` -- body rates from an
attitude P controller that levels the vehicle (yaw rate 0) at hover thrust
(thrust-to-weight 1, compensated for tilt up to 45 deg) -- streamed for
``failsafe_level_s``, then control is handed back to the autopilot (AUTO.LOITER, else
AUTO.LAND; see :mod:`gaprt.runtime`). Every command still goes through
:func:`gaprt.setpoint.sanitize_command`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from .contract import COMMAND_HIGH, COMMAND_LOW
from .frames import quat_to_rotmat


class Fault(str, Enum):
    STALE_IMU = "stale_imu"
    STALE_CAMERA = "stale_camera"
    HEARTBEAT_LOST = "heartbeat_lost"
    INFERENCE = "inference"
    OVERRUN = "overrun"
    ESTIMATOR = "estimator"

    @property
    def code(self) -> int:
        """Small integer for the flight log (0 = no fault)."""
        return list(Fault).index(self) + 1


@dataclass(frozen=True)
class SafetyConfig:
    """Thresholds of the safety monitor and settings of the failsafe."""

    imu_timeout_ms: float = 100.0  # 5 control periods without an IMU sample
    camera_max_age_ms: float = 100.0  # newest valid frame older than this: stale
    heartbeat_timeout_ms: float = 1500.0  # PX4 declares a link lost after ~1.5 missed 1 Hz heartbeats
    max_late_ms: float = 50.0  # a tick starting this late is an overrun at once
    max_consecutive_misses: int = 5  # ... or this many missed deadlines in a row
    failsafe_level_s: float = 0.5  # level the vehicle this long before handing back
    k_att_per_s: float = 4.0  # attitude P gain of the failsafe controller, rad/s per rad
    failsafe_rate_max_rad_s: float = 2.0  # body-rate limit of the failsafe controller
    tilt_comp_max_deg: float = 45.0  # thrust compensates tilt up to this angle

    def __post_init__(self):
        for name in ("imu_timeout_ms", "camera_max_age_ms", "heartbeat_timeout_ms", "max_late_ms",
                     "failsafe_level_s", "k_att_per_s", "failsafe_rate_max_rad_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"safety setting {name} must be > 0, got {v}")
        if self.max_consecutive_misses < 1:
            raise ValueError(f"max_consecutive_misses must be >= 1, got {self.max_consecutive_misses}")


@dataclass
class TickHealth:
    """What the loop measured this tick (ns: time.monotonic_ns(); None: never seen)."""

    now_ns: int
    imu_recv_ns: int | None
    heartbeat_recv_ns: int | None
    frame_age_us: float | None  # newest valid frame, sensor time; None: no valid frame
    late_ns: int = 0  # tick start - its deadline (0 in lockstep)
    missed_deadline: bool = False
    inference_error: str | None = None
    estimator_ready: bool = True


class SafetyMonitor:
    """Checks one :class:`TickHealth` per flying tick; :meth:`check` returns the first fault
    (in the order of :class:`Fault`) with a reason, or ``(None, "")``. The only state is the
    count of consecutive missed deadlines; :meth:`reset` clears it (episode start)."""

    def __init__(self, config: SafetyConfig | None = None):
        self.cfg = config or SafetyConfig()
        self.consecutive_misses = 0

    def reset(self) -> None:
        self.consecutive_misses = 0

    def check(self, h: TickHealth) -> tuple[Fault | None, str]:
        c = self.cfg
        self.consecutive_misses = self.consecutive_misses + 1 if h.missed_deadline else 0
        if h.imu_recv_ns is None:
            return Fault.STALE_IMU, "no IMU sample received"
        imu_age_ms = (h.now_ns - h.imu_recv_ns) / 1e6
        if imu_age_ms > c.imu_timeout_ms:
            return Fault.STALE_IMU, f"last IMU sample {imu_age_ms:.0f} ms ago (limit {c.imu_timeout_ms:g} ms)"
        if h.frame_age_us is None:
            return Fault.STALE_CAMERA, "no valid camera frame"
        if not math.isfinite(h.frame_age_us) or h.frame_age_us / 1e3 > c.camera_max_age_ms:
            return Fault.STALE_CAMERA, (f"newest camera frame is {h.frame_age_us / 1e3:.0f} ms old "
                                        f"(limit {c.camera_max_age_ms:g} ms)")
        if h.heartbeat_recv_ns is None:
            return Fault.HEARTBEAT_LOST, "no heartbeat received"
        hb_age_ms = (h.now_ns - h.heartbeat_recv_ns) / 1e6
        if hb_age_ms > c.heartbeat_timeout_ms:
            return Fault.HEARTBEAT_LOST, f"last heartbeat {hb_age_ms:.0f} ms ago (limit {c.heartbeat_timeout_ms:g} ms)"
        if h.inference_error is not None:
            return Fault.INFERENCE, h.inference_error
        if h.late_ns / 1e6 > c.max_late_ms:
            return Fault.OVERRUN, f"tick started {h.late_ns / 1e6:.0f} ms late (limit {c.max_late_ms:g} ms)"
        if self.consecutive_misses >= c.max_consecutive_misses:
            return Fault.OVERRUN, f"{self.consecutive_misses} deadlines missed in a row"
        if not h.estimator_ready:
            return Fault.ESTIMATOR, "no velocity estimate"
        return None, ""


def level_hold_command(q_wxyz, config: SafetyConfig | None = None) -> np.ndarray:
    """The failsafe command ``[twr, p, q, r]``: level the vehicle, hold hover thrust.

    Body rates ``k_att * R^T (z_b x z_down)`` -- the rotation vector that takes the body z
    axis onto the world's down axis, in body FRD, clipped to the failsafe rate limit; yaw
    rate 0. Thrust-to-weight ``1 / cos(tilt)`` (tilt capped at ``tilt_comp_max_deg``), so
    the vertical thrust stays at hover. Inside the contract's ranges; an attitude that is
    not a rotation gives the neutral command (hover thrust, zero rates).
    """
    c = config or SafetyConfig()
    try:
        R_wb = quat_to_rotmat(q_wxyz)
    except ValueError:
        return np.array([1.0, 0.0, 0.0, 0.0])
    z_b = R_wb[:, 2]
    axis_w = np.cross(z_b, np.array([0.0, 0.0, 1.0]))
    # past 90 deg the cross product shrinks again: push with the full limit about the same axis
    rates = c.k_att_per_s * (R_wb.T @ axis_w)
    if z_b[2] < 0.0:
        n = float(np.linalg.norm(rates))
        rates = rates / n * c.failsafe_rate_max_rad_s if n > 1e-9 else np.array([c.failsafe_rate_max_rad_s, 0.0, 0.0])
    rates = np.clip(rates, -c.failsafe_rate_max_rad_s, c.failsafe_rate_max_rad_s)
    rates[2] = 0.0
    cos_tilt = max(float(z_b[2]), math.cos(math.radians(c.tilt_comp_max_deg)))
    cmd = np.array([1.0 / cos_tilt, rates[0], rates[1], rates[2]])
    return np.clip(cmd, COMMAND_LOW, COMMAND_HIGH)


__all__ = ["Fault", "SafetyConfig", "SafetyMonitor", "TickHealth", "level_hold_command"]
