"""Quadrotor differential flatness in NED / FRD, vectorised, with a hand-written adjoint.

Model: ``a = g e_3 - (T/m) z_b`` (world NED, gravity down = +z, collective thrust along
body -z). Given the flat outputs' acceleration ``a`` and jerk ``j`` (world NED, m/s^2,
m/s^3) and a constant yaw ``psi`` (rad, heading of body +x, 0 = north):

* thrust direction ``z_b = (g e_3 - a) / |g e_3 - a|`` and thrust-to-weight
  ``twr = |g e_3 - a| / g``;
* heading vector ``x_c = (cos psi, sin psi, 0)``, ``y_b = (z_b x x_c) / |z_b x x_c|``,
  ``x_b = y_b x z_b``; ``R = [x_b y_b z_b]`` (body FRD -> world NED). Hover at yaw 0 gives
  the identity. Singular only at +/-90 deg pitch (z_b parallel to x_c);
* body rates (FRD, rad/s), from ``R' = R [w]_x`` with constant yaw (x_c' = 0):
  ``w_x = y_b . j / F``, ``w_y = -x_b . j / F``, ``w_z = w_x (x_c . z_b) / (x_c . x_b)``,
  ``F = |g e_3 - a|``.

:func:`flat_forward` returns the outputs and a cache; :func:`flat_backward` maps
gradients w.r.t. (R, twr, w) back to gradients w.r.t. (a, j).
"""
from __future__ import annotations

import numpy as np

from gaprt.contract import GRAVITY_M_S2, GRAVITY_NED

_EPS = 1e-9


def _dot(a, b):
    return np.einsum("...i,...i->...", a, b)


def flat_forward(a: np.ndarray, j: np.ndarray, yaw: float):
    """Flatness map for samples ``a, j`` ``[S, 3]`` (world NED) at constant ``yaw`` (rad).

    Returns ``(R [S, 3, 3], twr [S], omega [S, 3], cache)``; ``R`` body FRD -> world NED,
    ``omega`` body rates in FRD (rad/s).
    """
    a = np.asarray(a, dtype=np.float64)
    j = np.asarray(j, dtype=np.float64)
    xc = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    f = GRAVITY_NED - a
    F = np.sqrt(np.maximum(_dot(f, f), _EPS))
    z = f / F[:, None]
    u = np.cross(z, xc)
    nu = np.sqrt(np.maximum(_dot(u, u), _EPS))
    y = u / nu[:, None]
    x = np.cross(y, z)
    twr = F / GRAVITY_M_S2
    alpha = x @ xc
    alpha = np.where(np.abs(alpha) < 1e-6, np.where(alpha < 0, -1e-6, 1e-6), alpha)  # ~90 deg pitch guard
    beta = z @ xc
    yj, xj = _dot(y, j), _dot(x, j)
    wx = yj / F
    wy = -xj / F
    wz = wx * beta / alpha
    R = np.stack([x, y, z], axis=-1)
    omega = np.stack([wx, wy, wz], axis=-1)
    cache = dict(xc=xc, F=F, z=z, nu=nu, y=y, x=x, alpha=alpha, beta=beta, j=j, wx=wx, wy=wy)
    return R, twr, omega, cache


def flat_backward(cache: dict, g_R: np.ndarray | None, g_twr: np.ndarray | None, g_w: np.ndarray | None):
    """Adjoint of :func:`flat_forward`: dL/dR ``[S,3,3]``, dL/dtwr ``[S]``, dL/domega ``[S,3]``
    (any may be None) -> ``(dL/da [S, 3], dL/dj [S, 3])``."""
    xc, F, z, nu, y, x = (cache[k] for k in ("xc", "F", "z", "nu", "y", "x"))
    alpha, beta, j, wx, wy = (cache[k] for k in ("alpha", "beta", "j", "wx", "wy"))
    S = len(F)
    g_x = np.zeros((S, 3))
    g_y = np.zeros((S, 3))
    g_z = np.zeros((S, 3))
    g_F = np.zeros(S)
    g_j = np.zeros((S, 3))
    if g_w is not None:
        g_wz = g_w[:, 2]
        # wz = wx * beta / alpha
        g_wx = g_w[:, 0] + g_wz * beta / alpha
        g_beta = g_wz * wx / alpha
        g_alpha = -g_wz * wx * beta / (alpha * alpha)
        g_z += g_beta[:, None] * xc
        g_x += g_alpha[:, None] * xc
        # wx = y.j / F
        s = (g_wx / F)[:, None]
        g_y += s * j
        g_j += s * y
        g_F -= g_wx * wx / F
        # wy = -x.j / F
        s = (g_w[:, 1] / F)[:, None]
        g_x -= s * j
        g_j -= s * x
        g_F -= g_w[:, 1] * wy / F
    if g_twr is not None:
        g_F += g_twr / GRAVITY_M_S2
    if g_R is not None:
        g_x += g_R[:, :, 0]
        g_y += g_R[:, :, 1]
        g_z += g_R[:, :, 2]
    # x = y cross z
    g_y += np.cross(z, g_x)
    g_z += np.cross(g_x, y)
    # y = u / |u|
    g_u = (g_y - y * _dot(y, g_y)[:, None]) / nu[:, None]
    # u = z cross xc
    g_z += np.cross(xc, g_u)
    # z = f / F, F = |f|
    g_f = (g_z - z * _dot(z, g_z)[:, None]) / F[:, None] + g_F[:, None] * z
    return -g_f, g_j
