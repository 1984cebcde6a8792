"""Batched, fused physics kernels (numba): rate controller, motor lag, RK4 rigid body,
exact collider-vs-wall collision at every physics step, region classification.

Same scheme as :mod:`sim_bridge.reference` (the tests hold them equal); this module
only makes it fast: one compiled loop over environments (``prange``), no temporaries.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from gaprt.contract import COLLIDER_SIZE_M, GRAVITY_M_S2

from .reference import CUBOID_EDGES, collider_corners_body
from .vehicle import QuadrotorParams

CORNERS_BODY = collider_corners_body(COLLIDER_SIZE_M)
EDGES = np.array(CUBOID_EDGES, dtype=np.int64)
HALF_DIAGONAL_M = 0.5 * float(np.linalg.norm(COLLIDER_SIZE_M))  # broad-phase radius
MAX_SECTION_POINTS = 8 + 2 * len(CUBOID_EDGES)
NO_SECTION = 1e30  # clearance where no part of the collider is inside the wall's slab, m

_jit = dict(cache=True, fastmath=False)


def params_array(P: QuadrotorParams) -> np.ndarray:
    """Pack the parameters the kernel needs into one float64 vector (see ``_unpack``)."""
    return np.concatenate([
        P.allocation_inv.ravel(),  # 0:16
        P.allocation.ravel(),  # 16:32
        np.asarray(P.inertia_kg_m2), np.asarray(P.rate_gain_per_s), np.asarray(P.drag_coeff_n_s_m),  # 32:41
        [P.mass_kg, P.min_motor_thrust_n, P.max_motor_thrust_n,
         1.0 - math.exp(-P.physics_dt_s / P.motor_tau_s), P.physics_dt_s],  # 41:46
    ]).astype(np.float64)


@nb.njit(**_jit)
def _deriv(v0, v1, v2, q0, q1, q2, q3, w0, w1, w2, T, tx, ty, tz, Jx, Jy, Jz, m, d0, d1, d2):
    # rotation body -> world
    r00 = 1 - 2 * (q2 * q2 + q3 * q3); r01 = 2 * (q1 * q2 - q0 * q3); r02 = 2 * (q1 * q3 + q0 * q2)
    r10 = 2 * (q1 * q2 + q0 * q3); r11 = 1 - 2 * (q1 * q1 + q3 * q3); r12 = 2 * (q2 * q3 - q0 * q1)
    r20 = 2 * (q1 * q3 - q0 * q2); r21 = 2 * (q2 * q3 + q0 * q1); r22 = 1 - 2 * (q1 * q1 + q2 * q2)
    # body velocity and force (thrust along -z, linear drag)
    vb0 = r00 * v0 + r10 * v1 + r20 * v2
    vb1 = r01 * v0 + r11 * v1 + r21 * v2
    vb2 = r02 * v0 + r12 * v1 + r22 * v2
    fb0 = -d0 * vb0
    fb1 = -d1 * vb1
    fb2 = -T - d2 * vb2
    a0 = (r00 * fb0 + r01 * fb1 + r02 * fb2) / m
    a1 = (r10 * fb0 + r11 * fb1 + r12 * fb2) / m
    a2 = (r20 * fb0 + r21 * fb1 + r22 * fb2) / m + GRAVITY_M_S2
    # q_dot = 0.5 q ⊗ (0, w)
    dq0 = 0.5 * (-q1 * w0 - q2 * w1 - q3 * w2)
    dq1 = 0.5 * (q0 * w0 + q2 * w2 - q3 * w1)
    dq2 = 0.5 * (q0 * w1 - q1 * w2 + q3 * w0)
    dq3 = 0.5 * (q0 * w2 + q1 * w1 - q2 * w0)
    # Euler's equation, diagonal inertia
    dw0 = (tx - (w1 * Jz * w2 - w2 * Jy * w1)) / Jx
    dw1 = (ty - (w2 * Jx * w0 - w0 * Jz * w2)) / Jy
    dw2 = (tz - (w0 * Jy * w1 - w1 * Jx * w0)) / Jz
    return a0, a1, a2, dq0, dq1, dq2, dq3, dw0, dw1, dw2


@nb.njit(**_jit)
def _collide_one(p, q, center, Rg, poly, nv, thickness, corners, pts):
    """Exact collision test, region and clearance for one env. Returns (collided, region,
    clearance): clearance is the smallest signed distance (m, positive inside) of the collider's
    cross-section inside the slab to the gap's edge lines, NO_SECTION where nothing is in the
    slab; collided is clearance <= 0 (exact for convex gaps)."""
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    r00 = 1 - 2 * (q2 * q2 + q3 * q3); r01 = 2 * (q1 * q2 - q0 * q3); r02 = 2 * (q1 * q3 + q0 * q2)
    r10 = 2 * (q1 * q2 + q0 * q3); r11 = 1 - 2 * (q1 * q1 + q3 * q3); r12 = 2 * (q2 * q3 - q0 * q1)
    r20 = 2 * (q1 * q3 - q0 * q2); r21 = 2 * (q2 * q3 + q0 * q1); r22 = 1 - 2 * (q1 * q1 + q2 * q2)
    h = 0.5 * thickness
    dx, dy, dz = p[0] - center[0], p[1] - center[1], p[2] - center[2]
    xg = Rg[0, 0] * dx + Rg[1, 0] * dy + Rg[2, 0] * dz
    # broad phase: the whole collider is on one side of the slab
    if xg < -h - HALF_DIAGONAL_M:
        return False, 0, NO_SECTION
    if xg > h + HALF_DIAGONAL_M:
        return False, 2, NO_SECTION
    xmin, xmax = 1e30, -1e30
    for c in range(8):
        bx, by, bz = CORNERS_BODY[c, 0], CORNERS_BODY[c, 1], CORNERS_BODY[c, 2]
        wx = dx + r00 * bx + r01 * by + r02 * bz
        wy = dy + r10 * bx + r11 * by + r12 * bz
        wz = dz + r20 * bx + r21 * by + r22 * bz
        for k in range(3):
            corners[c, k] = Rg[0, k] * wx + Rg[1, k] * wy + Rg[2, k] * wz
        xmin = min(xmin, corners[c, 0])
        xmax = max(xmax, corners[c, 0])
    if xmax < -h:
        return False, 0, NO_SECTION
    if xmin > h:
        return False, 2, NO_SECTION
    n = 0
    for c in range(8):
        if abs(corners[c, 0]) <= h:
            pts[n, 0] = corners[c, 1]
            pts[n, 1] = corners[c, 2]
            n += 1
    for e in range(EDGES.shape[0]):
        a, b = EDGES[e, 0], EDGES[e, 1]
        xa, xb = corners[a, 0], corners[b, 0]
        for face in (-h, h):
            if (xa - face) * (xb - face) < 0.0:
                t = (face - xa) / (xb - xa)
                pts[n, 0] = corners[a, 1] + t * (corners[b, 1] - corners[a, 1])
                pts[n, 1] = corners[a, 2] + t * (corners[b, 2] - corners[a, 2])
                n += 1
    clearance = NO_SECTION
    for j in range(nv):
        ay, az = poly[j, 0], poly[j, 1]
        k = j + 1 if j + 1 < nv else 0
        ey, ez = poly[k, 0] - ay, poly[k, 1] - az
        inv_len = 1.0 / math.sqrt(ey * ey + ez * ez)
        for i in range(n):
            sd = (ey * (pts[i, 1] - az) - ez * (pts[i, 0] - ay)) * inv_len
            clearance = min(clearance, sd)
    return clearance <= 0.0, 1, clearance


@nb.njit(parallel=True, **_jit)
def step_kernel(p, v, q, w, f, cmd, active, prm, n_sub, gap_index, polys, nverts, thickness,
                center, R_wg, scratch_c, scratch_p, collided, region, accel_body, R_wb, min_clearance, ghost):
    """Advance every active env by ``n_sub`` physics steps under the command
    ``cmd = [twr, p, q, r]``. Stops an env at the physics step where it collides, unless
    ``ghost``: then the body flies on through the wall and no collision is reported.

    In place: p, v (world NED), q (w-x-y-z), w (body FRD), f (motor N), min_clearance [N]
    (running minimum of the clearance over the physics steps, m; see ``_collide_one``).
    Out: collided [N] bool, region [N] (0 F^0, 1 F^g, 2 F^1), accel_body [N, 3] specific
    force at the end (body FRD, m/s^2), R_wb [N, 3, 3] attitude at the end.
    """
    N = p.shape[0]
    Jx, Jy, Jz = prm[32], prm[33], prm[34]
    Kx, Ky, Kz = prm[35], prm[36], prm[37]
    d0, d1, d2 = prm[38], prm[39], prm[40]
    m, fmin, fmax, alpha, dt = prm[41], prm[42], prm[43], prm[44], prm[45]
    g = GRAVITY_M_S2
    for i in nb.prange(N):
        collided[i] = False
        if not active[i]:
            continue
        twr, wc0, wc1, wc2 = cmd[i, 0], cmd[i, 1], cmd[i, 2], cmd[i, 3]
        gi = gap_index[i]
        for _ in range(n_sub):
            w0, w1, w2 = w[i, 0], w[i, 1], w[i, 2]
            # rate controller: tau = J K (w_cmd - w) + w x J w
            t0 = Jx * Kx * (wc0 - w0) + (w1 * Jz * w2 - w2 * Jy * w1)
            t1 = Jy * Ky * (wc1 - w1) + (w2 * Jx * w0 - w0 * Jz * w2)
            t2 = Jz * Kz * (wc2 - w2) + (w0 * Jy * w1 - w1 * Jx * w0)
            T = twr * m * g
            for k in range(4):
                fc = prm[4 * k] * T + prm[4 * k + 1] * t0 + prm[4 * k + 2] * t1 + prm[4 * k + 3] * t2
                fc = min(max(fc, fmin), fmax)
                f[i, k] += alpha * (fc - f[i, k])
            # wrench from motor thrusts
            Tm = 0.0
            tx = 0.0
            ty = 0.0
            tz = 0.0
            for k in range(4):
                Tm += prm[16 + k] * f[i, k]
                tx += prm[20 + k] * f[i, k]
                ty += prm[24 + k] * f[i, k]
                tz += prm[28 + k] * f[i, k]
            # RK4 over (p, v, q, w)
            p0, p1, p2 = p[i, 0], p[i, 1], p[i, 2]
            v0, v1, v2 = v[i, 0], v[i, 1], v[i, 2]
            q0, q1, q2, q3 = q[i, 0], q[i, 1], q[i, 2], q[i, 3]
            k1 = _deriv(v0, v1, v2, q0, q1, q2, q3, w0, w1, w2, Tm, tx, ty, tz, Jx, Jy, Jz, m, d0, d1, d2)
            h2 = 0.5 * dt
            k2 = _deriv(v0 + h2 * k1[0], v1 + h2 * k1[1], v2 + h2 * k1[2],
                        q0 + h2 * k1[3], q1 + h2 * k1[4], q2 + h2 * k1[5], q3 + h2 * k1[6],
                        w0 + h2 * k1[7], w1 + h2 * k1[8], w2 + h2 * k1[9], Tm, tx, ty, tz, Jx, Jy, Jz, m, d0, d1, d2)
            k3 = _deriv(v0 + h2 * k2[0], v1 + h2 * k2[1], v2 + h2 * k2[2],
                        q0 + h2 * k2[3], q1 + h2 * k2[4], q2 + h2 * k2[5], q3 + h2 * k2[6],
                        w0 + h2 * k2[7], w1 + h2 * k2[8], w2 + h2 * k2[9], Tm, tx, ty, tz, Jx, Jy, Jz, m, d0, d1, d2)
            k4 = _deriv(v0 + dt * k3[0], v1 + dt * k3[1], v2 + dt * k3[2],
                        q0 + dt * k3[3], q1 + dt * k3[4], q2 + dt * k3[5], q3 + dt * k3[6],
                        w0 + dt * k3[7], w1 + dt * k3[8], w2 + dt * k3[9], Tm, tx, ty, tz, Jx, Jy, Jz, m, d0, d1, d2)
            s6 = dt / 6.0
            # position: p' = v, so the RK4 stages of p are the stage velocities
            pv1 = (v0, v1, v2)
            pv2 = (v0 + h2 * k1[0], v1 + h2 * k1[1], v2 + h2 * k1[2])
            pv3 = (v0 + h2 * k2[0], v1 + h2 * k2[1], v2 + h2 * k2[2])
            pv4 = (v0 + dt * k3[0], v1 + dt * k3[1], v2 + dt * k3[2])
            p[i, 0] = p0 + s6 * (pv1[0] + 2 * pv2[0] + 2 * pv3[0] + pv4[0])
            p[i, 1] = p1 + s6 * (pv1[1] + 2 * pv2[1] + 2 * pv3[1] + pv4[1])
            p[i, 2] = p2 + s6 * (pv1[2] + 2 * pv2[2] + 2 * pv3[2] + pv4[2])
            v[i, 0] = v0 + s6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            v[i, 1] = v1 + s6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
            v[i, 2] = v2 + s6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
            nq0 = q0 + s6 * (k1[3] + 2 * k2[3] + 2 * k3[3] + k4[3])
            nq1 = q1 + s6 * (k1[4] + 2 * k2[4] + 2 * k3[4] + k4[4])
            nq2 = q2 + s6 * (k1[5] + 2 * k2[5] + 2 * k3[5] + k4[5])
            nq3 = q3 + s6 * (k1[6] + 2 * k2[6] + 2 * k3[6] + k4[6])
            qn = math.sqrt(nq0 * nq0 + nq1 * nq1 + nq2 * nq2 + nq3 * nq3)
            q[i, 0] = nq0 / qn
            q[i, 1] = nq1 / qn
            q[i, 2] = nq2 / qn
            q[i, 3] = nq3 / qn
            w[i, 0] = w0 + s6 * (k1[7] + 2 * k2[7] + 2 * k3[7] + k4[7])
            w[i, 1] = w1 + s6 * (k1[8] + 2 * k2[8] + 2 * k3[8] + k4[8])
            w[i, 2] = w2 + s6 * (k1[9] + 2 * k2[9] + 2 * k3[9] + k4[9])
            c, r, cl = _collide_one(p[i], q[i], center[i], R_wg[i], polys[gi], nverts[gi], thickness[gi],
                                    scratch_c[i], scratch_p[i])
            region[i] = r
            min_clearance[i] = min(min_clearance[i], cl)
            if c and not ghost:
                collided[i] = True
                break
        # outputs at the end of the control period
        q0, q1, q2, q3 = q[i, 0], q[i, 1], q[i, 2], q[i, 3]
        R_wb[i, 0, 0] = 1 - 2 * (q2 * q2 + q3 * q3); R_wb[i, 0, 1] = 2 * (q1 * q2 - q0 * q3); R_wb[i, 0, 2] = 2 * (q1 * q3 + q0 * q2)
        R_wb[i, 1, 0] = 2 * (q1 * q2 + q0 * q3); R_wb[i, 1, 1] = 1 - 2 * (q1 * q1 + q3 * q3); R_wb[i, 1, 2] = 2 * (q2 * q3 - q0 * q1)
        R_wb[i, 2, 0] = 2 * (q1 * q3 - q0 * q2); R_wb[i, 2, 1] = 2 * (q2 * q3 + q0 * q1); R_wb[i, 2, 2] = 1 - 2 * (q1 * q1 + q2 * q2)
        Tm = f[i, 0] + f[i, 1] + f[i, 2] + f[i, 3]
        vb0 = R_wb[i, 0, 0] * v[i, 0] + R_wb[i, 1, 0] * v[i, 1] + R_wb[i, 2, 0] * v[i, 2]
        vb1 = R_wb[i, 0, 1] * v[i, 0] + R_wb[i, 1, 1] * v[i, 1] + R_wb[i, 2, 1] * v[i, 2]
        vb2 = R_wb[i, 0, 2] * v[i, 0] + R_wb[i, 1, 2] * v[i, 1] + R_wb[i, 2, 2] * v[i, 2]
        accel_body[i, 0] = -d0 * vb0 / m
        accel_body[i, 1] = -d1 * vb1 / m
        accel_body[i, 2] = (-Tm - d2 * vb2) / m


@nb.njit(parallel=True, **_jit)
def collide_kernel(p, q, gap_index, polys, nverts, thickness, center, R_wg, scratch_c, scratch_p,
                   collided, region, clearance):
    """Collision test, region and clearance (m, see ``_collide_one``) for every env at its current
    pose (no dynamics)."""
    for i in nb.prange(p.shape[0]):
        gi = gap_index[i]
        c, r, cl = _collide_one(p[i], q[i], center[i], R_wg[i], polys[gi], nverts[gi], thickness[gi],
                                scratch_c[i], scratch_p[i])
        collided[i] = c
        region[i] = r
        clearance[i] = cl


@nb.njit(parallel=True, **_jit)
def observe_kernel(gap_pts_w, p, v, R_wb, cos_half_fov, pts_out, v_body_out, n_visible_out):
    """Gap points in body FRD (float32 [N, 32, 3]), body velocity [N, 3], and the number
    of gap points inside the camera cone (angle from body +x <= fov/2) [N]."""
    for i in nb.prange(p.shape[0]):
        for k in range(3):
            v_body_out[i, k] = R_wb[i, 0, k] * v[i, 0] + R_wb[i, 1, k] * v[i, 1] + R_wb[i, 2, k] * v[i, 2]
        nvis = 0
        for j in range(gap_pts_w.shape[1]):
            d0 = gap_pts_w[i, j, 0] - p[i, 0]
            d1 = gap_pts_w[i, j, 1] - p[i, 1]
            d2 = gap_pts_w[i, j, 2] - p[i, 2]
            b0 = R_wb[i, 0, 0] * d0 + R_wb[i, 1, 0] * d1 + R_wb[i, 2, 0] * d2
            b1 = R_wb[i, 0, 1] * d0 + R_wb[i, 1, 1] * d1 + R_wb[i, 2, 1] * d2
            b2 = R_wb[i, 0, 2] * d0 + R_wb[i, 1, 2] * d1 + R_wb[i, 2, 2] * d2
            pts_out[i, j, 0] = b0
            pts_out[i, j, 1] = b1
            pts_out[i, j, 2] = b2
            if b0 >= cos_half_fov * math.sqrt(b0 * b0 + b1 * b1 + b2 * b2):
                nvis += 1
        n_visible_out[i] = nvis
