"""A geometric SE(3) tracking controller with the policy's commands and limits.

It turns a reference (position, velocity, acceleration, attitude, body rates, all from
the flatness map of a trajectory) and the vehicle state into the same command a policy
gives: collective thrust-to-weight + body rates (FRD), clipped to the contract, at 50 Hz.

  a_cmd  = a_ref + Kp (p_ref - p) + Kv (v_ref - v) + Ki ∫(p_ref - p)       (world NED)
  f_des  = a_cmd - g                                 (desired specific force, NED)
  z_des  = -f_des / |f_des|   (thrust acts along body -z);  x_des from the reference yaw
  twr    = -f_des · z_body / g                       (collective, projected on the body axis)
  ω_cmd  = ω_ref - K_R e_R,   e_R = ½ vee(R_desᵀ R - Rᵀ R_des)                (body FRD)

Gains (tuned with the TO+PID baseline on seeded 'hard' episodes, see
:class:`training.baselines.ToPidPolicy`): Kp = 8 /s², Kv = 7.2 /s, Ki = 1 /s³ (with an
anti-windup clamp and integration only within 5 cm), K_R = 8 /s. Batched over envs, NumPy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaprt.contract import BODY_RATE_MAX_RAD_S, GRAVITY_NED, GRAVITY_M_S2, TWR_MAX, TWR_MIN, command_to_action


@dataclass(frozen=True)
class TrackingGains:
    kp: float = 8.0  # position, 1/s^2
    kv: float = 7.2  # velocity, 1/s
    ki: float = 1.0  # integral of position error, 1/s^3
    i_limit_m_s: float = 1.0  # anti-windup: |ki * integral| <= this, m/s^2
    i_zone_m: float = 0.05  # integrate only while the position error is inside this, m (per axis)
    kr: float = 8.0  # attitude, 1/s


def _vee(M: np.ndarray) -> np.ndarray:
    return np.stack([M[..., 2, 1], M[..., 0, 2], M[..., 1, 0]], axis=-1)


class SE3TrackingController:
    """Batched tracking controller (state per env: the position-error integral)."""

    def __init__(self, n: int, gains: TrackingGains = TrackingGains(), dt: float = 0.02):
        self.g = gains
        self.dt = dt
        self.integral = np.zeros((n, 3))

    def reset(self, mask: np.ndarray | None = None) -> None:
        if mask is None:
            self.integral[:] = 0.0
        else:
            self.integral[mask] = 0.0

    def command(self, p, v, R, p_ref, v_ref, a_ref, R_ref, w_ref) -> np.ndarray:
        """Commands [n, 4] = [twr, p, q, r] (clipped to the contract) for states p, v (NED),
        R (body->world) and the reference; R_ref gives the desired heading and, where the
        thrust direction is ambiguous, the attitude."""
        g = self.g
        e_p = p_ref - p
        self.integral += np.where(np.abs(e_p) < g.i_zone_m, e_p, 0.0) * self.dt  # conditional integration
        lim = g.i_limit_m_s / max(g.ki, 1e-9)
        np.clip(self.integral, -lim, lim, out=self.integral)
        a_cmd = a_ref + g.kp * e_p + g.kv * (v_ref - v) + g.ki * self.integral
        f_des = a_cmd - GRAVITY_NED
        norm = np.linalg.norm(f_des, axis=1, keepdims=True)
        z_des = np.where(norm > 1e-6, -f_des / np.maximum(norm, 1e-9), -R_ref[:, :, 2])
        # heading from the reference attitude's x axis, made orthogonal to z_des
        x_ref = R_ref[:, :, 0]
        y_des = np.cross(z_des, x_ref)
        yn = np.linalg.norm(y_des, axis=1, keepdims=True)
        y_des = np.where(yn > 1e-6, y_des / np.maximum(yn, 1e-9), R_ref[:, :, 1])
        x_des = np.cross(y_des, z_des)
        R_des = np.stack([x_des, y_des, z_des], axis=2)
        twr = -np.einsum("ni,ni->n", f_des, R[:, :, 2]) / GRAVITY_M_S2
        E = np.matmul(np.transpose(R_des, (0, 2, 1)), R) - np.matmul(np.transpose(R, (0, 2, 1)), R_des)
        e_R = 0.5 * _vee(E)
        # feed-forward rates are expressed in the reference body frame; rotate into ours
        w_ff = np.einsum("nji,njk,nk->ni", R, R_ref, w_ref)
        w_cmd = w_ff - g.kr * e_R
        cmd = np.empty((len(p), 4))
        cmd[:, 0] = np.clip(twr, TWR_MIN, TWR_MAX)
        cmd[:, 1:] = np.clip(w_cmd, -BODY_RATE_MAX_RAD_S, BODY_RATE_MAX_RAD_S)
        return cmd

    def action(self, *args) -> np.ndarray:
        """Same as :meth:`command`, as the policy's normalised action."""
        return command_to_action(self.command(*args))
