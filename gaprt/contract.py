"""The gaprt contract: the one definition of frames, units, action mapping,
observation layouts, camera model and ONNX metadata.

The simulator (`sim_bridge`), training (`training`) and the deployment runtime
(`gaprt`) all import these names; nothing re-declares them.

Conventions
-----------
* World frame NED (x north, y east, z down); body frame FRD (x forward, y right,
  z down), as MAVLink and PX4 use. The camera looks along body +x.
* SI units (m, s, rad, N); quaternions are w-x-y-z; MAVLink time stamps in µs.
* The policy's raw output is squashed to [-1, 1]^4 ("normalised action") and mapped
  to a command: collective thrust-to-weight ratio in [0.56, 2.8] and body rates
  (FRD, rad/s) in [-5, 5] per axis.
* MAVLink thrust (SET_ATTITUDE_TARGET, attitude ignored) is normalised 0..1 with
  one vehicle parameter, ``hover_thrust`` (PX4's MPC_THR_HOVER):
  ``thrust = clip(twr * hover_thrust, 0, 1)``.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

import numpy as np

CONTRACT_VERSION = "1.0"

# --- frames and physical constants -------------------------------------------------
WORLD_FRAME = "NED"
BODY_FRAME = "FRD"
GRAVITY_M_S2 = 9.81
GRAVITY_NED = np.array([0.0, 0.0, GRAVITY_M_S2])  # m/s^2, world NED (down is +z)

# --- vehicle geometry shared by every package -------------------------------------
COLLIDER_SIZE_M = (0.30, 0.30, 0.10)  # cuboid x, y, z in body FRD, m
WALL_THICKNESS_M = 0.10  # default wall (slab) thickness, m

# --- action mapping ----------------------------------------------------------------
ACTION_DIM = 4
TWR_MIN = 0.56  # collective thrust / weight at normalised action -1
TWR_MAX = 2.8  # collective thrust / weight at normalised action +1
BODY_RATE_MAX_RAD_S = 5.0  # |p|, |q|, |r| limit, rad/s FRD
CONTROL_RATE_HZ = 50.0  # policy rate
CONTROL_DT_S = 1.0 / CONTROL_RATE_HZ

COMMAND_NAMES = ("thrust_to_weight", "roll_rate_rad_s", "pitch_rate_rad_s", "yaw_rate_rad_s")
COMMAND_LOW = np.array([TWR_MIN, -BODY_RATE_MAX_RAD_S, -BODY_RATE_MAX_RAD_S, -BODY_RATE_MAX_RAD_S])
COMMAND_HIGH = np.array([TWR_MAX, BODY_RATE_MAX_RAD_S, BODY_RATE_MAX_RAD_S, BODY_RATE_MAX_RAD_S])
_CMD_MID = 0.5 * (COMMAND_HIGH + COMMAND_LOW)
_CMD_HALF = 0.5 * (COMMAND_HIGH - COMMAND_LOW)


def action_to_command(action: np.ndarray) -> np.ndarray:
    """Map normalised actions [..., 4] in [-1, 1] to commands [..., 4].

    Output: ``[thrust_to_weight, p, q, r]`` with body rates in rad/s (FRD). Inputs
    outside [-1, 1] are clipped first, so the command is always inside the contract.
    """
    a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    return _CMD_MID + _CMD_HALF * a


def command_to_action(command: np.ndarray) -> np.ndarray:
    """Inverse of :func:`action_to_command` (clipped to [-1, 1])."""
    c = np.asarray(command, dtype=np.float64)
    return np.clip((c - _CMD_MID) / _CMD_HALF, -1.0, 1.0)


HOVER_ACTION = command_to_action(np.array([1.0, 0.0, 0.0, 0.0]))  # normalised action of hover


def twr_to_mavlink_thrust(twr: np.ndarray | float, hover_thrust: float) -> np.ndarray:
    """Thrust-to-weight ratio -> MAVLink normalised thrust 0..1 (PX4 MPC_THR_HOVER scaling)."""
    return np.clip(np.asarray(twr, dtype=np.float64) * hover_thrust, 0.0, 1.0)


def mavlink_thrust_to_twr(thrust: np.ndarray | float, hover_thrust: float) -> np.ndarray:
    """MAVLink normalised thrust 0..1 -> thrust-to-weight ratio (clipped to 0..1 first)."""
    return np.clip(np.asarray(thrust, dtype=np.float64), 0.0, 1.0) / hover_thrust


# --- observation layouts -----------------------------------------------------------
N_GAP_POINTS = 32  # points on the gap edge, body FRD, metres

# Proprioception vector shared by the point (teacher) and pixel (student) policies.
# (name, size, unit / meaning)
PROPRIO_LAYOUT: tuple[tuple[str, int, str], ...] = (
    ("roll", 1, "rad, ZYX Euler roll of body FRD w.r.t. world NED"),
    ("pitch", 1, "rad, ZYX Euler pitch"),
    ("velocity_body", 3, "m/s, linear velocity expressed in body FRD"),
    ("accelerometer", 3, "m/s^2, specific force in body FRD (reads [0, 0, -g] in hover)"),
    ("last_action", 4, "normalised action [-1, 1] applied at the previous step"),
)
PROPRIO_DIM = sum(n for _, n, _ in PROPRIO_LAYOUT)


def _slices(layout):
    out, i = {}, 0
    for name, n, _ in layout:
        out[name] = slice(i, i + n)
        i += n
    return out


PROPRIO_SLICES: dict[str, slice] = _slices(PROPRIO_LAYOUT)


def quat_to_roll_pitch(q_wxyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ZYX Euler roll and pitch (rad) of body FRD w.r.t. world NED, from quaternions [..., 4]."""
    w, x, y, z = (q_wxyz[..., i] for i in range(4))
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    return roll, pitch


def assemble_proprio(
    q_wxyz: np.ndarray,
    velocity_body: np.ndarray,
    accel_body: np.ndarray,
    last_action: np.ndarray,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Build the proprioception vector [..., PROPRIO_DIM] (float32).

    This is the single code path used by the simulator (training) and the runtime.
    ``q_wxyz`` attitude body->world; velocity/accel in body FRD; last action normalised.
    """
    q_wxyz = np.asarray(q_wxyz)
    shape = q_wxyz.shape[:-1] + (PROPRIO_DIM,)
    if out is None:
        out = np.empty(shape, dtype=np.float32)
    roll, pitch = quat_to_roll_pitch(q_wxyz)
    out[..., PROPRIO_SLICES["roll"]] = roll[..., None]
    out[..., PROPRIO_SLICES["pitch"]] = pitch[..., None]
    out[..., PROPRIO_SLICES["velocity_body"]] = velocity_body
    out[..., PROPRIO_SLICES["accelerometer"]] = accel_body
    out[..., PROPRIO_SLICES["last_action"]] = last_action
    return out


# --- camera model --------------------------------------------------------------------
@dataclass(frozen=True)
class CameraModel:
    """Equidistant fisheye looking along body +x, mounted at the body origin.

    Pixel (u, v): u grows to the right (body +y), v grows down (body +z). A ray at
    angle ``theta`` from the optical axis lands at radius ``r = f * theta`` pixels
    from the principal point, with ``f = (width / 2) / (fov / 2)``. Depth is the
    Euclidean range along the ray in metres, clipped at ``max_depth_m``; pixels with
    no hit (or outside the image circle) read ``max_depth_m``. The mask is 1 on
    obstacle (wall) pixels, 0 elsewhere.
    """

    width: int = 128
    height: int = 128
    fov_deg: float = 120.0
    model: str = "equidistant"
    max_depth_m: float = 10.0
    depth_scale_m: float = 0.001  # wire encoding: uint16 depth in mm
    channels: tuple[str, ...] = ("depth_m", "mask")

    @property
    def focal_px(self) -> float:
        return (self.width / 2.0) / np.deg2rad(self.fov_deg / 2.0)

    @property
    def principal_px(self) -> tuple[float, float]:
        return ((self.width - 1) / 2.0, (self.height - 1) / 2.0)

    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit ray directions in body FRD [H, W, 3] (float64) and a validity mask [H, W]
        (False outside the image circle, i.e. beyond fov/2)."""
        cu, cv = self.principal_px
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        du, dv = u - cu, v - cv
        r = np.hypot(du, dv)
        theta = r / self.focal_px
        phi = np.arctan2(dv, du)
        rays = np.stack(
            [np.cos(theta), np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi)], axis=-1
        )
        valid = theta <= np.deg2rad(self.fov_deg / 2.0) + 1e-9
        return rays, valid

    def project(self, p_body: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Project body-frame points [..., 3] to pixels: (u, v, in_fov)."""
        x, y, z = p_body[..., 0], p_body[..., 1], p_body[..., 2]
        rho = np.hypot(y, z)
        theta = np.arctan2(rho, x)
        r = self.focal_px * theta
        phi = np.arctan2(z, y)
        cu, cv = self.principal_px
        return cu + r * np.cos(phi), cv + r * np.sin(phi), theta <= np.deg2rad(self.fov_deg / 2.0)

    def to_dict(self) -> dict:
        return asdict(self)


CAMERA = CameraModel()
IMAGE_SHAPE = (len(CAMERA.channels), CAMERA.height, CAMERA.width)  # C, H, W


def in_fov(p_body: np.ndarray, fov_deg: float = CAMERA.fov_deg) -> np.ndarray:
    """True where body-frame points [..., 3] lie inside the camera's cone (angle from +x)."""
    x = p_body[..., 0]
    n = np.linalg.norm(p_body, axis=-1)
    return x >= n * np.cos(np.deg2rad(fov_deg / 2.0))


# --- ONNX metadata schema ------------------------------------------------------------
ONNX_METADATA_KEY = "gaprt"

POINT_POLICY_INPUTS = {
    "gap_points": {"shape": ["batch", N_GAP_POINTS, 3], "unit": "m", "frame": BODY_FRAME,
                   "meaning": "points on the gap edge (mid-plane of the wall)"},
    "proprio": {"shape": ["batch", PROPRIO_DIM], "layout": [list(x) for x in PROPRIO_LAYOUT]},
}
PIXEL_POLICY_INPUTS = {
    "image": {"shape": ["batch", *IMAGE_SHAPE], "channels": list(CAMERA.channels),
              "unit": "depth m, mask 0/1"},
    "proprio": POINT_POLICY_INPUTS["proprio"],
    "h_in": {"shape": [1, "batch", "hidden"], "meaning": "GRU state; zeros at episode start"},
}
POLICY_OUTPUTS = {
    "action": {"shape": ["batch", ACTION_DIM], "unit": "normalised [-1, 1]",
               "meaning": "squashed policy output; fed back as last_action"},
    "command": {"shape": ["batch", ACTION_DIM], "names": list(COMMAND_NAMES),
                "unit": "thrust-to-weight, rad/s FRD",
                "low": COMMAND_LOW.tolist(), "high": COMMAND_HIGH.tolist()},
}


@dataclass
class ModelMetadata:
    """The JSON stored under metadata key ``gaprt`` in every exported ONNX policy."""

    kind: str  # "point" or "pixel"
    contract_version: str = CONTRACT_VERSION
    control_rate_hz: float = CONTROL_RATE_HZ
    frames: dict = field(default_factory=lambda: {"world": WORLD_FRAME, "body": BODY_FRAME})
    inputs: dict = field(default_factory=dict)
    outputs: dict = field(default_factory=lambda: dict(POLICY_OUTPUTS))
    action_low: list = field(default_factory=lambda: COMMAND_LOW.tolist())
    action_high: list = field(default_factory=lambda: COMMAND_HIGH.tolist())
    camera: dict | None = None
    recurrent_state: dict | None = None  # {"inputs": ["h_in"], "outputs": ["h_out"], "shape": [...]}
    training: dict = field(default_factory=dict)  # how the model was trained

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def for_kind(cls, kind: str, hidden: int | None = None, training: dict | None = None):
        if kind == "point":
            return cls(kind="point", inputs=dict(POINT_POLICY_INPUTS), training=training or {})
        if kind == "pixel":
            if hidden is None:
                raise ValueError("a pixel policy needs its GRU hidden size")
            return cls(kind="pixel", inputs=dict(PIXEL_POLICY_INPUTS), camera=CAMERA.to_dict(),
                       recurrent_state={"inputs": ["h_in"], "outputs": ["h_out"],
                                        "shape": [1, "batch", hidden]},
                       training=training or {})
        raise ValueError(f"unknown policy kind {kind!r} (expected 'point' or 'pixel')")


def validate_metadata(meta: dict) -> list[str]:
    """Compare a model's metadata with this contract; return the differences (empty = ok)."""
    problems = []
    if meta.get("contract_version", "").split(".")[0] != CONTRACT_VERSION.split(".")[0]:
        problems.append(f"contract_version {meta.get('contract_version')!r} != {CONTRACT_VERSION!r}")
    kind = meta.get("kind")
    if kind not in ("point", "pixel"):
        problems.append(f"kind {kind!r} is neither 'point' nor 'pixel'")
        return problems
    expected = ModelMetadata.for_kind(kind, hidden=1)
    if abs(float(meta.get("control_rate_hz", -1)) - CONTROL_RATE_HZ) > 1e-6:
        problems.append(f"control_rate_hz {meta.get('control_rate_hz')} != {CONTROL_RATE_HZ}")
    if meta.get("frames") != expected.frames:
        problems.append(f"frames {meta.get('frames')} != {expected.frames}")
    for key in ("action_low", "action_high"):
        got = np.asarray(meta.get(key, []), dtype=float)
        want = np.asarray(getattr(expected, key))
        if got.shape != want.shape or not np.allclose(got, want):
            problems.append(f"{key} {got.tolist()} != {want.tolist()}")
    inputs = meta.get("inputs", {})
    for name, spec in expected.inputs.items():
        if name not in inputs:
            problems.append(f"input {name!r} missing")
            continue
        if name == "h_in":
            continue
        if inputs[name].get("shape") != spec["shape"]:
            problems.append(f"input {name!r} shape {inputs[name].get('shape')} != {spec['shape']}")
        if "layout" in spec and inputs[name].get("layout") != spec["layout"]:
            problems.append(f"input {name!r} layout differs from the contract's PROPRIO_LAYOUT")
    for name in POLICY_OUTPUTS:
        if name not in meta.get("outputs", {}):
            problems.append(f"output {name!r} missing")
    if kind == "pixel":
        cam = meta.get("camera") or {}
        for k, v in CAMERA.to_dict().items():
            if k == "channels":
                v = list(v)
                cam_v = list(cam.get(k, []))
            else:
                cam_v = cam.get(k)
            if cam_v != v:
                problems.append(f"camera.{k} {cam_v!r} != {v!r}")
        rs = meta.get("recurrent_state") or {}
        if rs.get("inputs") != ["h_in"] or rs.get("outputs") != ["h_out"]:
            problems.append(f"recurrent_state {rs} must name inputs ['h_in'] and outputs ['h_out']")
    return problems
