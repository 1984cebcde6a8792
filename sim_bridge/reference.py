"""A slow, obviously-correct scalar reference of the dynamics and the collision test.

One environment at a time, written with NumPy matrices in the textbook form. Tests
compare the batched kernels (:mod:`sim_bridge.kernels`) to this. Not used on any hot path.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaprt.contract import COLLIDER_SIZE_M, GRAVITY_NED

from .rotations import quat_mul, quat_to_rotmat
from .vehicle import QuadrotorParams


@dataclass
class RefState:
    p: np.ndarray  # m, world NED
    v: np.ndarray  # m/s, world NED
    q: np.ndarray  # w-x-y-z, body FRD -> world NED
    w: np.ndarray  # rad/s, body FRD
    f: np.ndarray  # N, the four motor thrusts

    def copy(self) -> "RefState":
        return RefState(self.p.copy(), self.v.copy(), self.q.copy(), self.w.copy(), self.f.copy())


def rate_controller(w: np.ndarray, w_cmd: np.ndarray, twr: float, P: QuadrotorParams) -> np.ndarray:
    """Collective thrust-to-weight + body-rate command -> motor thrust commands [4], N.

    Torque = J K (w_cmd - w) + w x J w; [T, tau] -> motors by the inverse allocation,
    each clipped to its thrust limits.
    """
    J = P.inertia
    K = np.asarray(P.rate_gain_per_s)
    tau = J @ (K * (w_cmd - w)) + np.cross(w, J @ w)
    wrench = np.concatenate([[twr * P.weight_n], tau])
    return np.clip(P.allocation_inv @ wrench, P.min_motor_thrust_n, P.max_motor_thrust_n)


def derivatives(p, v, q, w, f, P: QuadrotorParams):
    """Rigid-body derivatives (pdot, vdot, qdot, wdot) for motor thrusts f held constant."""
    R = quat_to_rotmat(q)
    wrench = P.allocation @ f
    v_body = R.T @ v
    force_body = np.array([0.0, 0.0, -wrench[0]]) - np.asarray(P.drag_coeff_n_s_m) * v_body
    vdot = GRAVITY_NED + R @ force_body / P.mass_kg
    qdot = 0.5 * quat_mul(q, np.array([0.0, *w]))
    J = P.inertia
    wdot = np.linalg.solve(J, wrench[1:] - np.cross(w, J @ w))
    return v, vdot, qdot, wdot


def specific_force_body(s: RefState, P: QuadrotorParams) -> np.ndarray:
    """Accelerometer reading: (thrust + drag) / m in body FRD, m/s^2."""
    R = quat_to_rotmat(s.q)
    T = np.sum(s.f)
    return (np.array([0.0, 0.0, -T]) - np.asarray(P.drag_coeff_n_s_m) * (R.T @ s.v)) / P.mass_kg


def physics_step(s: RefState, twr: float, w_cmd: np.ndarray, P: QuadrotorParams) -> RefState:
    """One physics step of ``P.physics_dt_s``: rate controller, motor lag (exact first
    order, zero-order hold), then classic RK4 of the rigid body with those thrusts."""
    dt = P.physics_dt_s
    f_cmd = rate_controller(s.w, w_cmd, twr, P)
    alpha = 1.0 - np.exp(-dt / P.motor_tau_s)
    f = s.f + alpha * (f_cmd - s.f)
    y = [s.p, s.v, s.q, s.w]
    k1 = derivatives(*y, f, P)
    k2 = derivatives(*[a + 0.5 * dt * b for a, b in zip(y, k1)], f, P)
    k3 = derivatives(*[a + 0.5 * dt * b for a, b in zip(y, k2)], f, P)
    k4 = derivatives(*[a + dt * b for a, b in zip(y, k3)], f, P)
    out = [a + dt / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4)]
    out[2] = out[2] / np.linalg.norm(out[2])
    return RefState(out[0], out[1], out[2], out[3], f)


# --- collision ------------------------------------------------------------------------------
def collider_corners_body(size=COLLIDER_SIZE_M) -> np.ndarray:
    """The collider cuboid's 8 corners in body FRD [8, 3], m (bit i of the index -> +/- axis i)."""
    h = 0.5 * np.asarray(size)
    return np.array([[h[0] * (1 if i & 1 else -1), h[1] * (1 if i & 2 else -1), h[2] * (1 if i & 4 else -1)]
                     for i in range(8)])


CUBOID_EDGES = [(a, b) for a in range(8) for b in range(8) if a < b and bin(a ^ b).count("1") == 1]


def corners_gap_frame(p, q, center, R_wg) -> np.ndarray:
    """Collider corners in the gap frame [8, 3] (x^g along the wall normal)."""
    R = quat_to_rotmat(q)
    world = p + collider_corners_body() @ R.T
    return (world - center) @ R_wg


def slab_section(corners_g: np.ndarray, thickness: float) -> np.ndarray:
    """Vertices (y^g, z^g) of the part of the cuboid inside the slab |x^g| <= t/2: corners
    inside it and crossings of its edges with the two faces. The part is their convex hull."""
    h = 0.5 * thickness
    pts = [c[1:] for c in corners_g if abs(c[0]) <= h]
    for a, b in CUBOID_EDGES:
        ca, cb = corners_g[a], corners_g[b]
        for face in (-h, h):
            if (ca[0] - face) * (cb[0] - face) < 0:
                t = (face - ca[0]) / (cb[0] - ca[0])
                pts.append((ca + t * (cb - ca))[1:])
    return np.array(pts).reshape(-1, 2)


def collides(corners_g: np.ndarray, polygon: np.ndarray, thickness: float) -> bool:
    """Exact test: the slab minus the convex gap prism intersects the cuboid, touching counts.

    The cuboid's part inside the slab is convex, so it lies inside the (convex) prism iff
    every one of its vertices does: strictly inside every edge of the CCW polygon.
    """
    for pt in slab_section(corners_g, thickness):
        for i in range(len(polygon)):
            a, b = polygon[i], polygon[(i + 1) % len(polygon)]
            e = b - a
            if e[0] * (pt[1] - a[1]) - e[1] * (pt[0] - a[0]) <= 0.0:
                return True
    return False


def region(corners_g: np.ndarray, thickness: float) -> int:
    """0: F^0 (wholly before the wall), 1: F^g (any part in the slab), 2: F^1 (wholly past it)."""
    h = 0.5 * thickness
    if np.max(corners_g[:, 0]) < -h:
        return 0
    if np.min(corners_g[:, 0]) > h:
        return 2
    return 1
