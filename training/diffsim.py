"""A differentiable copy of the simulator's physics, in torch: gradients of a flight through the gap.

:mod:`sim_bridge.kernels` steps the quadrotor in compiled NumPy; nothing there has a gradient.
This module re-states the same scheme with torch tensors (float64), batched over episodes:
the body-rate P controller, the clipped and lagged motors, RK4 over (p, v, q, w) at the physics
step, the gap-point observation and the proprioception of the contract. A test holds its
trajectories equal to the kernel's. On top it measures, at every physics step, how far the
collider's cross-section inside the wall's slab is from the gap's edges (the quantity the
kernel's collision test thresholds at zero), so that a loss on that clearance can be
back-propagated through the dynamics into the policy (:mod:`training.apg`).

Frames and units as everywhere: world NED, body FRD, SI, quaternions w-x-y-z.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from gaprt.contract import COMMAND_HIGH, COMMAND_LOW, GRAVITY_M_S2
from sim_bridge.env import GapVecEnv
from sim_bridge.kernels import CORNERS_BODY, EDGES, HALF_DIAGONAL_M

_F64 = torch.float64


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """Body -> world rotation matrices [B, 3, 3] from unit quaternions [B, 4] (w-x-y-z)."""
    q0, q1, q2, q3 = q.unbind(-1)
    return torch.stack([
        1 - 2 * (q2 * q2 + q3 * q3), 2 * (q1 * q2 - q0 * q3), 2 * (q1 * q3 + q0 * q2),
        2 * (q1 * q2 + q0 * q3), 1 - 2 * (q1 * q1 + q3 * q3), 2 * (q2 * q3 - q0 * q1),
        2 * (q1 * q3 - q0 * q2), 2 * (q2 * q3 + q0 * q1), 1 - 2 * (q1 * q1 + q2 * q2),
    ], dim=-1).reshape(*q.shape[:-1], 3, 3)


@dataclass
class State:
    """Vehicle state, world NED: p (m), v (m/s), q (w-x-y-z), w body rates (rad/s FRD), f motor thrusts (N)."""

    p: torch.Tensor
    v: torch.Tensor
    q: torch.Tensor
    w: torch.Tensor
    f: torch.Tensor


class DiffWorld:
    """The episodes an env was just reset onto, as tensors: their walls and gaps and the initial state.

    ``DiffWorld(env)`` copies the state and geometry of every env of ``env`` (a
    :class:`sim_bridge.env.GapVecEnv` after ``reset``); :meth:`command` maps normalised actions to
    commands and :meth:`substep` advances a :class:`State` by one physics step under them,
    differentiably (``n_sub`` substeps make a control period)."""

    def __init__(self, env: GapVecEnv):
        t = lambda a: torch.as_tensor(np.asarray(a), dtype=_F64)  # noqa: E731
        P = env.params
        self.n_sub = env.n_sub
        self.dt = P.physics_dt_s
        self.mass = P.mass_kg
        self.J = t(P.inertia_kg_m2)
        self.K = t(P.rate_gain_per_s)
        self.drag = t(P.drag_coeff_n_s_m)
        self.has_drag = bool(np.any(np.asarray(P.drag_coeff_n_s_m) != 0.0))
        self.A = t(P.allocation)
        self.A_inv = t(P.allocation_inv)
        self.fmin, self.fmax = P.min_motor_thrust_n, P.max_motor_thrust_n
        self.alpha = 1.0 - float(np.exp(-P.physics_dt_s / P.motor_tau_s))
        self.cmd_mid = t(0.5 * (COMMAND_HIGH + COMMAND_LOW))
        self.cmd_half = t(0.5 * (COMMAND_HIGH - COMMAND_LOW))
        self.g = t([0.0, 0.0, GRAVITY_M_S2])
        # geometry, per episode
        self.center = t(env.center)
        self.R_wg = t(env.R_wg)
        self.gap_pts_w = t(env.gap_pts_w)
        polys = t(env._polys[env._kgi])  # [B, V, 2] padded with zeros past nverts
        nv = torch.as_tensor(env._nverts[env._kgi])
        V = polys.shape[1]
        idx = torch.arange(V)
        nxt = torch.where(idx[None] + 1 < nv[:, None], idx[None] + 1, torch.zeros_like(idx)[None])
        edge_d = torch.gather(polys, 1, nxt[..., None].expand(-1, -1, 2)) - polys
        edge_ok = idx[None] < nv[:, None]  # [B, V]
        edge_len = edge_d.norm(dim=-1).clamp_min(1e-12)
        # inward normals [B, 2, V] and offsets [B, V] of the edge lines; padding edges never bind
        normal = torch.stack([-edge_d[..., 1], edge_d[..., 0]], dim=1) / edge_len[:, None]
        offset = (normal * polys.transpose(1, 2)).sum(1)
        self.edge_normal = torch.where(edge_ok[:, None], normal, torch.zeros_like(normal))
        self.edge_offset = torch.where(edge_ok, offset, torch.full_like(offset, -1e9))
        self.half_thickness = t(env._thickness[env._kgi]) / 2.0
        self.corners_b = t(CORNERS_BODY)  # [8, 3]
        self.edges = torch.as_tensor(EDGES)
        self.initial = State(t(env.p), t(env.v), t(env.q), t(env.w), t(env.f))
        self.accel_body0 = t(env.accel_body)
        self.last_action0 = t(env.last_action)

    # --- dynamics -------------------------------------------------------------------
    def _deriv(self, v, q, w, T, tau):
        q0, q1, q2, q3 = q.unbind(-1)
        # thrust along body -z: the third column of the body -> world rotation
        z_b = torch.stack([2 * (q1 * q3 + q0 * q2), 2 * (q2 * q3 - q0 * q1), 1 - 2 * (q1 * q1 + q2 * q2)], dim=-1)
        a = self.g - (T / self.mass)[:, None] * z_b
        if self.has_drag:
            R = quat_to_rotmat(q)
            vb = torch.einsum("bji,bj->bi", R, v)
            a = a - torch.einsum("bij,bj->bi", R, self.drag * vb) / self.mass
        w0, w1, w2 = w.unbind(-1)
        dq = 0.5 * torch.stack([-q1 * w0 - q2 * w1 - q3 * w2, q0 * w0 + q2 * w2 - q3 * w1,
                                q0 * w1 - q1 * w2 + q3 * w0, q0 * w2 + q1 * w1 - q2 * w0], dim=-1)
        dw = (tau - torch.linalg.cross(w, self.J * w)) / self.J
        return a, dq, dw

    def substep(self, s: State, twr: torch.Tensor, w_cmd: torch.Tensor) -> State:
        """One physics step (``dt``) under thrust-to-weight [B] and body-rate commands [B, 3]."""
        tau_c = self.J * self.K * (w_cmd - s.w) + torch.linalg.cross(s.w, self.J * s.w)
        T = twr * self.mass * GRAVITY_M_S2
        fc = torch.einsum("ij,bj->bi", self.A_inv, torch.cat([T[:, None], tau_c], dim=-1))
        f = s.f + self.alpha * (fc.clamp(self.fmin, self.fmax) - s.f)
        wrench = torch.einsum("ij,bj->bi", self.A, f)
        Tm, tau = wrench[:, 0], wrench[:, 1:]
        dt, h2 = self.dt, 0.5 * self.dt
        p, v, q, w = s.p, s.v, s.q, s.w
        a1, dq1, dw1 = self._deriv(v, q, w, Tm, tau)
        v2, q2_, w2 = v + h2 * a1, q + h2 * dq1, w + h2 * dw1
        a2, dq2, dw2 = self._deriv(v2, q2_, w2, Tm, tau)
        v3, q3_, w3 = v + h2 * a2, q + h2 * dq2, w + h2 * dw2
        a3, dq3, dw3 = self._deriv(v3, q3_, w3, Tm, tau)
        v4, q4_, w4 = v + dt * a3, q + dt * dq3, w + dt * dw3
        a4, dq4, dw4 = self._deriv(v4, q4_, w4, Tm, tau)
        s6 = dt / 6.0
        p = p + s6 * (v + 2 * v2 + 2 * v3 + v4)
        v = v + s6 * (a1 + 2 * a2 + 2 * a3 + a4)
        q = q + s6 * (dq1 + 2 * dq2 + 2 * dq3 + dq4)
        q = q / q.norm(dim=-1, keepdim=True)
        w = w + s6 * (dw1 + 2 * dw2 + 2 * dw3 + dw4)
        return State(p, v, q, w, f)

    def command(self, action: torch.Tensor) -> torch.Tensor:
        """Normalised actions [B, 4] (clipped to [-1, 1]) -> [twr, p, q, r] (the contract's mapping)."""
        return self.cmd_mid + self.cmd_half * action.clamp(-1.0, 1.0)

    # --- observation ----------------------------------------------------------------
    def observe(self, s: State, accel_body: torch.Tensor, last_action: torch.Tensor):
        """(gap points body FRD [B, 32, 3], proprio [B, 12]) as :meth:`GapVecEnv._observe` builds them
        without noise or latency (float64; the policy casts)."""
        R = quat_to_rotmat(s.q)
        pts = torch.einsum("bji,bkj->bki", R, self.gap_pts_w - s.p[:, None])
        vb = torch.einsum("bji,bj->bi", R, s.v)
        q0, q1, q2, q3 = s.q.unbind(-1)
        roll = torch.atan2(2.0 * (q0 * q1 + q2 * q3), 1.0 - 2.0 * (q1 * q1 + q2 * q2))
        pitch = torch.asin((2.0 * (q0 * q2 - q3 * q1)).clamp(-1.0, 1.0))
        pro = torch.cat([roll[:, None], pitch[:, None], vb, accel_body, last_action], dim=-1)
        return pts, pro

    def accel_body(self, s: State) -> torch.Tensor:
        """Specific force in body FRD (m/s^2), as the kernel reports it at the end of a control period."""
        R = quat_to_rotmat(s.q)
        vb = torch.einsum("bji,bj->bi", R, s.v)
        a = -self.drag * vb / self.mass
        return torch.stack([a[:, 0], a[:, 1], a[:, 2] - s.f.sum(-1) / self.mass], dim=-1)

    # --- clearance to the gap's edges --------------------------------------------------
    def clearance(self, s: State):
        """The collider's cross-section inside the wall's slab against the gap polygon.

        Returns (clearance [B] in m: the smallest signed distance, positive inside, of any point of
        the section (corners inside the slab, edges crossing its faces) to the polygon's edge lines,
        +inf where nothing is inside the slab; the x of the collider's centre in the gap frame [B],
        m). The kernel's collision test is clearance <= 0 (exact for the convex gaps: a point is
        inside iff it is inside every edge's half-plane). Only the episodes whose collider can
        reach the slab (centre within half the thickness plus the half-diagonal) are computed."""
        B = s.p.shape[0]
        xc = ((s.p - self.center) * self.R_wg[:, :, 0]).sum(-1)  # along the wall's normal
        near = torch.nonzero(xc.detach().abs() <= self.half_thickness + HALF_DIAGONAL_M).squeeze(-1)
        out = torch.full((B,), float("inf"), dtype=_F64)
        if len(near) == 0:
            return out, xc
        R = quat_to_rotmat(s.q[near])
        Rg = self.R_wg[near]
        cw = (s.p[near] - self.center[near])[:, None] + torch.matmul(self.corners_b, R.transpose(1, 2))  # [n, 8, 3]
        cg = torch.bmm(cw, Rg)  # gap frame: cg[k] = Rg^T cw[k]
        h = self.half_thickness[near][:, None]
        x = cg[..., 0]
        a, b = cg[:, self.edges[:, 0]], cg[:, self.edges[:, 1]]  # [n, 12, 3]
        pts, ok = [cg[..., 1:]], [x.abs() <= h]
        for face in (-1.0, 1.0):
            fx = face * h
            xa, xb = a[..., 0], b[..., 0]
            cross = (xa - fx) * (xb - fx) < 0.0
            tt = ((fx - xa) / torch.where(cross, xb - xa, torch.ones_like(xa)))[..., None]
            pts.append(a[..., 1:] + tt * (b[..., 1:] - a[..., 1:]))
            ok.append(cross)
        pts, ok = torch.cat(pts, dim=1), torch.cat(ok, dim=1)  # [n, 32, 2], [n, 32]
        # signed distance to every edge line: (d x (pt - a)) / |d| = pt . normal - offset
        sd = torch.bmm(pts, self.edge_normal[near]) - self.edge_offset[near][:, None]  # [n, 32, V]
        per_point = sd.amin(dim=-1)
        per_point = torch.where(ok, per_point, torch.full_like(per_point, float("inf")))
        return out.index_put((near,), per_point.amin(dim=-1)), xc


__all__ = ["DiffWorld", "State", "quat_to_rotmat"]
