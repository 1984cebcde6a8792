"""The task's left-right mirror symmetry, for training policies that respect it.

Reflect the world in the vertical plane through the wall's normal (y -> -y of the un-rolled wall
frame). The quadrotor, the wall and the start-state distribution are symmetric under it; a gap
with roll r becomes its mirror image with roll -r (the same shape for every shipped geometry but
the parallelogram). In the body frame (FRD) the reflection is y -> -y, so a policy that is right
for a task is right for its mirror when

    pi(mirror_obs(o)) == mirror_action(pi(o)).

Signs per field of the contract's observation (``gaprt.contract.PROPRIO_LAYOUT``): roll changes
sign, pitch does not; vectors (body velocity, accelerometer, gap points) flip their y; rates flip p
and r (rotations about x and z are pseudo-vectors, reflected in y), the thrust and q do not.

Measured on the shipped point_hard teacher (docs/teacher-experiments.md, session 8): it passes
72.9% of `hard` tasks with roll < 0 and 53.6% with roll > 0 on seed 1, and flying each
symmetric-shape task with roll > 0 as its mirror image raises its 45-75 deg bins by 4 points:
nothing in training made it learn one side from the other.
"""
from __future__ import annotations

import numpy as np

from gaprt.contract import ACTION_DIM, PROPRIO_DIM, PROPRIO_SLICES

ACTION_SIGN = np.array([1.0, -1.0, 1.0, -1.0], np.float32)  # thrust, p, q, r
GAP_POINT_SIGN = np.array([1.0, -1.0, 1.0], np.float32)  # body x, y, z
_FIELD_SIGN = {"roll": [-1.0], "pitch": [1.0], "velocity_body": [1.0, -1.0, 1.0],
               "accelerometer": [1.0, -1.0, 1.0], "last_action": list(ACTION_SIGN)}


def _proprio_sign() -> np.ndarray:
    sign = np.zeros(PROPRIO_DIM, np.float32)
    for name, sl in PROPRIO_SLICES.items():
        sign[sl] = _FIELD_SIGN[name]  # a KeyError here means the contract grew a field: give it a sign
    return sign


PROPRIO_SIGN = _proprio_sign()
assert len(ACTION_SIGN) == ACTION_DIM and np.all(np.abs(PROPRIO_SIGN) == 1.0)


def mirror_obs(gap_points, proprio):
    """Mirror images of a point observation: ``gap_points`` [..., 32, 3] (body FRD, m) and
    ``proprio`` [..., PROPRIO_DIM]; NumPy arrays or torch tensors (returned as the same type)."""
    return gap_points * _like(GAP_POINT_SIGN, gap_points), proprio * _like(PROPRIO_SIGN, proprio)


def mirror_action(action):
    """Mirror image of actions [..., 4] (normalised, or commands: the map is linear and odd in p, r)."""
    return action * _like(ACTION_SIGN, action)


def act_mirrored(act, gap_points: np.ndarray, proprio: np.ndarray, flip: np.ndarray) -> np.ndarray:
    """A point policy's actions [n, 4] (``act(obs) -> [n, 4]``, one call), its mirror image's on the rows
    ``flip`` [n] (bool): asked about the reflected observation, the action reflected back."""
    if flip.any():
        gap_points, proprio = gap_points.copy(), proprio.copy()
        gap_points[flip], proprio[flip] = mirror_obs(gap_points[flip], proprio[flip])
    a = np.array(act({"gap_points": gap_points, "proprio": proprio}), dtype=np.float64)
    a[flip] = mirror_action(a[flip])
    return a


def _like(sign: np.ndarray, x):
    if isinstance(x, np.ndarray):
        return sign.astype(x.dtype, copy=False)
    import torch

    return torch.as_tensor(sign, dtype=x.dtype, device=x.device)


def mirror_loss(actor, gap_points, proprio, mean=None):
    """Mean squared violation of the symmetry by ``actor``'s pre-squash mean on a batch (torch):
    ``|actor(mirror(o)) - mirror(actor(o))|^2``, averaged over samples and actions (``mean``:
    ``actor(o)`` if already computed). Gradients flow through both terms (Yu et al. 2018,
    "Learning symmetric and low-energy locomotion")."""
    if mean is None:
        mean = actor(gap_points, proprio)
    mean_m = actor(*mirror_obs(gap_points, proprio))
    return ((mean_m - mirror_action(mean)) ** 2).mean()
