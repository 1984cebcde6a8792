"""The paper's reward terms, each weighted in :class:`RewardConfig` and reported per episode.

Notation (paper, Sec. "Reward Function"): x^g is the coordinate along the gap normal,
origin at the centre of the wall's thickness; p^g the gap centre; l the half-length
of the traversing zone; nu^x the body x axis; nu^g the unit vector body -> gap centre;
n^g the gap normal; g_vis the gap points inside the camera's 120° field of view.

Terms, per control step (all "before weighting" values are in the units shown):
  traverse   I[|x^g| <= l and |p - p^g| <= d and no collision] * (x^g_t - x^g_{t-1})   [m]
  shaping    I[|x^g| > l] * (D_{t-1} - D_t),  D = sqrt(x_g^2 + k (y_g^2 + z_g^2))     [m]
             (k = 1: the paper's |p - p^g|; k > 1 pays more for closing the lateral offset;
             with shaping_across_weight k_c, D = sqrt(x_g^2 + k along^2 + k_c across^2), along /
             across the gap's principal axis in its plane)
  jerk       -(lambda_mag |a_t - a_hover| + lambda_var |a_t - a_{t-1}|)   (a normalised)
  aggressive I[|v| > v_max] * (1 - exp(min(|v| - v_max, cap)))    (<= 0; see note)
  awareness  lambda_vis I[|x^g| > l] |g_vis|/n  - lambda_head I[|x^g| > l] |nu^x - nu^g|
             - lambda_normal I[|x^g| <= l] |nu^x - n^g|
  collision  -1 on the step that collides (an addition to the paper's five terms)
  roll_align -lambda_roll_align I[-align_zone <= x^g <= l] (1 - (nu^y . a^g)^2): the body y axis
             nu^y against the gap's principal axis a^g (a line: 180° apart is aligned); 0 by
             default (the paper has no such term; see docs/teacher-experiments.md)
  thrust_drift -lambda_thrust_drift I[-drift_zone <= x^g < -l] max(0, v_T): v_T the velocity
             across the gap's narrow side towards the side the thrust points to (m/s), on gaps
             that need more bank than arccos(TWR_MIN) = 56°, where the thrust floor pushes that way
             and nothing can slow that motion without leaving the alignment; 0 by default
  pass_speed w_pass_speed I[traversing, x^g_{t-1} < 0 <= x^g_t] min(|v|, pass_speed_cap): paid once,
             on the step the centre crosses the wall's centre plane inside the gap [m/s]. The set of
             entry states from which a ballistic steep pass clears a thin gap grows 3-6x from 4 to
             6 m/s (docs/teacher-experiments.md, session 9); nothing else pays for speed. 0 by default

Notes where we read the paper:
* The paper prints the aggressiveness indicator as |v| <= v_max, which would pay a
  bonus for standing still and nothing above the limit; we read it as |v| > v_max,
  which makes it the constraint its name says: zero inside the limit, growing
  negative above it. The exponent is capped (``aggressive_cap_m_s``) so that a vehicle
  falling out of the world does not produce rewards of -1e3 that swamp the critic.
* The action-magnitude penalty is measured from the hover action, so hovering is free.
* The visibility count is divided by the number of gap points (so lambda_vis is per
  fully visible gap).

Normalised return (the paper's "Ret", 1.0 = an ideal traversal): the episode's sum of
the weighted task terms (traverse + shaping, the latter always with the paper's Euclidean
distance, :func:`task_progress`) divided by what a straight, ideal flight
from the start state earns: ``w_shaping * max(|p_0 - p^g| - l, 0) + w_traverse * 2 l``.
Penalties are reported separately and do not enter it. A success that flies straight
in scores about 1; hovering scores 0; a crash keeps what it earned on the way in.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TERMS = ("traverse", "shaping", "jerk", "aggressive", "awareness", "collision", "roll_align", "thrust_drift",
         "pass_speed")


@dataclass(frozen=True)
class RewardConfig:
    w_traverse: float = 10.0  # weight of the traversing reward (per m along the normal)
    w_shaping: float = 1.0  # weight of the shaping reward (per m of approach)
    lambda_mag: float = 0.005  # action-magnitude penalty (per unit of normalised action)
    lambda_var: float = 0.01  # action-variation penalty
    w_aggressive: float = 0.1  # weight of the aggressiveness constraint
    v_max_m_s: float = 4.0  # speed limit of the aggressiveness constraint, m/s
    aggressive_cap_m_s: float = 3.0  # the exponent saturates this far above v_max (bounded penalty)
    lambda_vis: float = 0.005  # visibility reward per step with all gap points in view
    lambda_heading: float = 0.01  # heading-towards-gap penalty
    lambda_normal: float = 0.05  # alignment-with-normal penalty while traversing
    w_collision: float = 1.0  # penalty on the colliding step
    zone_half_length_m: float = 0.20  # l: |x^g| <= l is the traversing zone (t/2 + 0.15 m)
    zone_radius_m: float = 0.50  # d: |p - p^g| <= d for the traversing reward
    shaping_lateral_weight: float = 1.0  # k: shaping distance sqrt(x_g^2 + k (y_g^2 + z_g^2)); 1 = paper
    shaping_across_weight: float | None = None  # k_c: the weight of the offset across the gap's narrow side
    # instead of k (sqrt(x_g^2 + k along^2 + k_c across^2)); None = k. The steep thin gaps fail by 1-3 cm there
    awareness: bool = True  # False: the distillation-awareness terms are off (ablation)
    lambda_roll_align: float = 0.0  # roll-alignment penalty per step near the gap (0 = paper)
    align_zone_m: float = 1.0  # ... applied from this far in front of the wall's centre plane
    lambda_thrust_drift: float = 0.0  # penalty per m/s of steep-gap drift towards the thrust side (0 = paper)
    drift_zone_m: float = 0.6  # ... applied from this far in front of the wall's centre plane to the zone
    w_pass_speed: float = 0.0  # bonus per m/s of speed when crossing the wall's centre plane in the gap (0 = paper)
    pass_speed_cap_m_s: float = 8.0  # ... counted up to this speed


def compute_terms(cfg: RewardConfig, xg, xg_prev, dist, dist_prev, action, action_prev, hover_action,
                  speed, n_visible, n_points, nu_x, nu_g, n_g, collided, shape_dist=None,
                  shape_dist_prev=None, nu_y=None, gap_axis=None, v_thrust_side=None) -> np.ndarray:
    """Weighted reward terms [N, len(TERMS)] for one control step (see module docstring).

    xg, dist: [N] at t; *_prev at t-1. action, action_prev: [N, 4] normalised.
    nu_x, nu_g, n_g: [N, 3] unit vectors (world). collided: [N] bool. shape_dist(_prev): the
    shaping distance (``shaping_lateral_weight``); defaults to ``dist`` (the paper's).
    nu_y, gap_axis: [N, 3] unit vectors (world), the body y axis and the gap's principal
    axis, for the roll-alignment term (ignored when ``lambda_roll_align`` is 0).
    v_thrust_side: [N] m/s, the thrust-drift term's v_T (0 where it does not apply; ignored when
    ``lambda_thrust_drift`` is 0).
    """
    l = cfg.zone_half_length_m
    in_zone = np.abs(xg) <= l
    out = np.empty((len(xg), len(TERMS)), dtype=np.float64)
    traversing = in_zone & (dist <= cfg.zone_radius_m) & ~collided
    out[:, 0] = cfg.w_traverse * np.where(traversing, xg - xg_prev, 0.0)
    if shape_dist is None:
        shape_dist, shape_dist_prev = dist, dist_prev
    out[:, 1] = cfg.w_shaping * np.where(~in_zone, shape_dist_prev - shape_dist, 0.0)
    out[:, 2] = -(cfg.lambda_mag * np.linalg.norm(action - hover_action, axis=1)
                  + cfg.lambda_var * np.linalg.norm(action - action_prev, axis=1))
    over = speed > cfg.v_max_m_s
    out[:, 3] = cfg.w_aggressive * np.where(over, 1.0 - np.exp(np.minimum(speed - cfg.v_max_m_s, cfg.aggressive_cap_m_s)), 0.0)
    if cfg.awareness:
        vis = cfg.lambda_vis * n_visible / n_points
        head = cfg.lambda_heading * np.linalg.norm(nu_x - nu_g, axis=1)
        normal = cfg.lambda_normal * np.linalg.norm(nu_x - n_g, axis=1)
        out[:, 4] = np.where(in_zone, -normal, vis - head)
    else:
        out[:, 4] = 0.0
    out[:, 5] = -cfg.w_collision * collided
    if cfg.lambda_roll_align > 0 and nu_y is not None:
        near = (xg >= -cfg.align_zone_m) & (xg <= l)
        c = np.einsum("ni,ni->n", nu_y, gap_axis)
        out[:, 6] = -cfg.lambda_roll_align * np.where(near, 1.0 - c * c, 0.0)
    else:
        out[:, 6] = 0.0
    if cfg.lambda_thrust_drift > 0 and v_thrust_side is not None:
        approach = (xg >= -cfg.drift_zone_m) & (xg < -l)
        out[:, 7] = -cfg.lambda_thrust_drift * np.where(approach, np.maximum(v_thrust_side, 0.0), 0.0)
    else:
        out[:, 7] = 0.0
    crossed = traversing & (xg_prev < 0.0) & (xg >= 0.0)
    out[:, 8] = cfg.w_pass_speed * np.where(crossed, np.minimum(speed, cfg.pass_speed_cap_m_s), 0.0)
    return out


def task_progress(cfg: RewardConfig, xg, xg_prev, dist, dist_prev, collided) -> np.ndarray:
    """The paper's task terms (traverse + shaping with the Euclidean distance), weighted:
    what the normalised return counts, whatever the shaping variant used for training."""
    l = cfg.zone_half_length_m
    in_zone = np.abs(xg) <= l
    traversing = in_zone & (dist <= cfg.zone_radius_m) & ~collided
    return (cfg.w_traverse * np.where(traversing, xg - xg_prev, 0.0)
            + cfg.w_shaping * np.where(~in_zone, dist_prev - dist, 0.0))


def ideal_task_return(cfg: RewardConfig, start_dist) -> np.ndarray:
    """Task return (traverse + shaping) of an ideal straight traversal from ``start_dist`` m."""
    l = cfg.zone_half_length_m
    return cfg.w_shaping * np.maximum(np.asarray(start_dist) - l, 0.0) + cfg.w_traverse * 2.0 * l
