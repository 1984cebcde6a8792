"""The policy's observation, assembled through the contract from telemetry and a camera frame.

Pure: :func:`check_frame` validates a decoded frame against the camera model and the
policy's needs; :class:`ObservationBuilder` fills preallocated input arrays with a leading
batch axis of 1:

* ``proprio`` [1, 12]: :func:`gaprt.contract.assemble_proprio` -- the code path training
  uses -- from the attitude (ATTITUDE_QUATERNION), the body velocity (the estimator), the
  accelerometer (HIGHRES_IMU) and the last normalised action sent.
* point policies: ``gap_points`` [1, 32, 3] from the frame's privileged gap-point field.
* pixel policies: ``image`` [1, 2, 128, 128] (depth m, mask 0/1) from the frame.
"""
from __future__ import annotations

import numpy as np

from .camera_stream import CameraFrame, FrameError, check_contract
from .contract import CAMERA, IMAGE_SHAPE, N_GAP_POINTS, PROPRIO_DIM, CameraModel, assemble_proprio


def check_frame(frame: CameraFrame, kind: str, camera: CameraModel = CAMERA) -> None:
    """Raise :class:`FrameError` if ``frame`` cannot feed a ``kind`` ("point"/"pixel") policy:
    wrong size, non-finite or out-of-range depth, a mask that is not 0/1, or (point
    policies) no or non-finite gap points."""
    check_contract(frame, camera)
    if kind == "point":
        if frame.gap_points is None:
            raise FrameError("a point policy needs the frame's gap points; this frame has none "
                             "(start the simulated autopilot with --gap-points)")
        if frame.gap_points.shape != (N_GAP_POINTS, 3) or not np.all(np.isfinite(frame.gap_points)):
            raise FrameError(f"gap points {frame.gap_points.shape} are not {N_GAP_POINTS} finite 3-D points")
    elif kind == "pixel":
        d = frame.depth_m
        if frame.depth_range_m is not None:  # decoded from integer units: finite, range known
            lo, hi = frame.depth_range_m
        elif not np.all(np.isfinite(d)):
            raise FrameError(f"non-finite depth in frame seq {frame.seq}")
        else:
            lo, hi = float(d.min()), float(d.max())
        if lo < 0.0 or hi > camera.max_depth_m + 1e-3:
            raise FrameError(f"depth {lo:.3f}..{hi:.3f} m outside 0..{camera.max_depth_m:g} m in frame seq {frame.seq}")
        if frame.mask.shape != d.shape or int(frame.mask.max(initial=0)) > 1:
            raise FrameError(f"mask of frame seq {frame.seq} is not 0/1 of the depth's size")
    else:
        raise ValueError(f"unknown policy kind {kind!r}")


class ObservationBuilder:
    """Fills the policy's inputs in place (no allocation per tick); :meth:`build` returns
    the feed dict (the same arrays each call: copy them to keep one)."""

    def __init__(self, kind: str, camera: CameraModel = CAMERA):
        if kind not in ("point", "pixel"):
            raise ValueError(f"unknown policy kind {kind!r}")
        self.kind = kind
        self.camera = camera
        self.proprio = np.zeros((1, PROPRIO_DIM), np.float32)
        self.obs: dict[str, np.ndarray] = {"proprio": self.proprio}
        if kind == "point":
            self.gap_points = np.zeros((1, N_GAP_POINTS, 3), np.float32)
            self.obs["gap_points"] = self.gap_points
        else:
            self.image = np.zeros((1, *IMAGE_SHAPE), np.float32)
            self.obs["image"] = self.image

    def build(self, q_wxyz, velocity_body, accel_body, last_action, frame: CameraFrame) -> dict:
        """The observation from one consistent snapshot (all body FRD, SI units)."""
        assemble_proprio(np.asarray(q_wxyz, dtype=np.float64)[None], np.asarray(velocity_body)[None],
                         np.asarray(accel_body)[None], np.asarray(last_action)[None], out=self.proprio)
        if self.kind == "point":
            self.gap_points[0] = frame.gap_points
        else:
            self.image[0, 0] = frame.depth_m
            self.image[0, 1] = frame.mask
        return self.obs

    def summary(self, frame: CameraFrame) -> tuple[float, float, float, float, float]:
        """Per-step log summary of the exteroceptive input: gap-point centroid (body FRD, m;
        NaN without points), minimum depth (m) and obstacle-pixel fraction of the frame."""
        if frame.gap_points is not None:
            c = frame.gap_points.mean(axis=0)
            cx, cy, cz = float(c[0]), float(c[1]), float(c[2])
        else:
            cx = cy = cz = float("nan")
        return cx, cy, cz, float(frame.depth_m.min()), float(frame.mask.mean())


__all__ = ["check_frame", "ObservationBuilder"]
