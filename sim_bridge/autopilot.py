"""A simulated PX4-style MAVLink autopilot on top of the gap-flight simulator.

Two parts, as PX4's modules are split:

* :class:`Autopilot` -- the state machine and the world, with no sockets: feed it decoded
  pymavlink messages (:meth:`Autopilot.handle`), advance it one control period
  (:meth:`Autopilot.advance`), and read what it would send (:meth:`Autopilot.take_outbox`,
  :meth:`Autopilot.collect_streams`, :meth:`Autopilot.heartbeat`). Unit tests drive it
  directly.
* :class:`AutopilotServer` -- the I/O loop: a pymavlink link (:func:`gaprt.link.open_mavlink`),
  the camera stream (:mod:`gaprt.camera_stream`), the clock (real time or lockstep), fault
  counters and timing statistics.

Behaviour (as PX4 does it, MAVLink 2, system 1 component 1 by default)
---------------------------------------------------------------------
* HEARTBEAT at 1 Hz of wall-clock time (and at once on every arming or mode change):
  MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, base_mode with CUSTOM_MODE_ENABLED (+ SAFETY_ARMED
  when armed), PX4 custom_mode ``main << 16 | sub << 24``: POSCTL (3) while standing by,
  OFFBOARD (6), AUTO.LOITER (4/3) and AUTO.LAND (4/6) in the failsafe, MANUAL (1) on
  request; system_status STANDBY (disarmed), ACTIVE (armed), CRITICAL (failsafe).
* Streams, PX4's onboard-link defaults (``MAVLINK_MODE_ONBOARD``), in Hz: HIGHRES_IMU 50,
  ATTITUDE 100, ATTITUDE_QUATERNION 50, GLOBAL_POSITION_INT 50, LOCAL_POSITION_NED 30,
  ODOMETRY 30, ATTITUDE_TARGET 10, TIMESYNC 10 (requests), SYS_STATUS 5,
  EXTENDED_SYS_STATE 5, HOME_POSITION 0.5. The state changes once per 20 ms control
  period, so a stream is sent at most once per period (ATTITUDE's 100 Hz reads as 50 Hz).
  MAV_CMD_SET_MESSAGE_INTERVAL changes them (-1 off, 0 default), MAV_CMD_GET_MESSAGE_INTERVAL
  reports them; HIGHRES_IMU is sent last in each period, so a client can tick on it.
  A camera frame goes out before the period's streams in lockstep (the IMU sample ends the
  period) and after them in real time (as on a vehicle, an instant's sensors are out before
  its frame has been rendered and sent).
  Time stamps (time_usec, time_boot_ms, TIMESYNC) are simulation time since the start.
* ODOMETRY: frame_id MAV_FRAME_LOCAL_NED, child_frame_id MAV_FRAME_BODY_FRD with the linear
  velocity in body FRD (PX4's convention up to v1.13, and what child_frame_id declares;
  PX4 main sends the EKF's NED velocity with child_frame_id LOCAL_NED -- read
  child_frame_id), reset_counter = episode index (each episode teleports the vehicle).
* HIGHRES_IMU: accelerometer = specific force in body FRD (reads [0, 0, -g] in hover), gyro
  = body rates FRD; magnetometer, pressure and temperature are plausible constants.
* Commands (COMMAND_LONG and COMMAND_INT, each answered with COMMAND_ACK): ARM_DISARM,
  DO_SET_MODE (OFFBOARD only with a setpoint stream of > 2 Hz over the last second, i.e.
  >= 3 valid setpoints in it, else DENIED; arming bits in base_mode are ignored), NAV_LAND,
  SET/GET_MESSAGE_INTERVAL, REQUEST_MESSAGE (AUTOPILOT_VERSION, HOME_POSITION, any stream),
  REQUEST_AUTOPILOT_CAPABILITIES; everything else UNSUPPORTED. SET_MODE (message 11) works
  like DO_SET_MODE. Targets: system 1 or 0 (broadcast), component 1 or 0; others ignored.
* Parameters (REAL32): MPC_THR_HOVER (hover thrust, 0.1..0.8, the vehicle's 1/max_twr by
  default) and COM_OF_LOSS_T (offboard loss timeout, s, 0..60, default 1.0), read by name
  or index, listed, and set with PARAM_SET (answered with PARAM_VALUE; out-of-range values
  are refused with a STATUSTEXT and the unchanged value).
* Setpoints: SET_ATTITUDE_TARGET with the attitude ignored (type_mask bit 128 set) and body
  rates and thrust used (bits 1, 2, 4 and 64 clear; bit 32, thrust_body, clear): body rates
  rad/s FRD and thrust 0..1 -> thrust-to-weight ``thrust / MPC_THR_HOVER`` -> the contract's
  normalised action (``gaprt.contract.command_to_action``, clipped to the contract; clipping
  is counted). Other masks are refused with a rate-limited STATUSTEXT; NaN/inf setpoints are
  dropped; setpoints for another system (target_system must be 1) are ignored. All counted.
* Offboard loss: no valid setpoint for COM_OF_LOSS_T while flying in OFFBOARD -> failsafe:
  AUTO.LOITER (level attitude at hover thrust by an attitude P controller, vertical speed
  held at 0) for 1 s, then AUTO.LAND (level, descending at 0.5 m/s), HEARTBEAT CRITICAL and
  STATUSTEXT. OFFBOARD can be requested again (with a stream) to take back control.
* Episodes: the vehicle waits at a start state of the task distribution
  (``env.reset(seed=episode_seed(seed, k))``), held there (no physics) until it is armed and
  in OFFBOARD; the episode then runs until the simulator's outcome (success, collision,
  out_of_box, timeout -- :data:`sim_bridge.env.OUTCOMES`, the simulator's rules), or until
  the client disarms (outcome ``aborted``; unlike PX4, disarming in the air is allowed and
  ends the episode). The bridge then reports it (STATUSTEXT and a result dict), disarms,
  switches to POSCTL and places the next episode's start.

Time: in real time the world advances one 20 ms control period per period of the monotonic
clock (absolute deadlines), holding the latest setpoint; in lockstep it advances exactly one
period per valid setpoint (also before offboard and while disarmed, so the start-up gates
see a stream), and runs on the wall clock only while the vehicle flies without a client
driving it (failsafe, or a LOITER/LAND requested mid-flight); in lockstep a flying OFFBOARD
vehicle whose client stays silent for COM_OF_LOSS_T of wall time enters the failsafe.
"""
from __future__ import annotations

import json
import math
import random
import select
import socket
import sys
import threading
import time
from array import array
from collections import Counter as _Counter
from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass, fields
from enum import Enum
from typing import Callable, TextIO

import numba
import numpy as np

from gaprt import __version__ as GAPRT_VERSION
from gaprt.camera_stream import CameraSender, encode_frame
from gaprt.contract import (
    CAMERA,
    COMMAND_HIGH,
    COMMAND_LOW,
    CONTROL_DT_S,
    GRAVITY_M_S2,
    HOVER_ACTION,
    action_to_command,
    command_to_action,
    mavlink_thrust_to_twr,
    twr_to_mavlink_thrust,
)
from gaprt.link import LinkSpec, local_port, mavlink_dialect, open_mavlink, parse_link

from .env import OUTCOMES, GapVecEnv
from .vehicle import DEFAULT_PARAMS, QuadrotorParams

mavlink = mavlink_dialect()

PERIOD_US = int(round(CONTROL_DT_S * 1e6))  # 20 000 µs
PERIOD_NS = PERIOD_US * 1000
OFFBOARD_MIN_SETPOINTS = 3  # valid setpoints in the last second: "> 2 Hz"
OFFBOARD_RATE_WINDOW_US = 1_000_000
HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M = 47.397742, 8.545594, 488.0  # PX4 SITL's default home
_EARTH_RADIUS_M = 6_378_137.0
_MAG_NED_GAUSS = np.array([0.21, 0.0, 0.43])  # a plausible local magnetic field
ABORTED = "aborted"  # bridge outcome: the client disarmed before the simulator decided


# --- PX4 modes -------------------------------------------------------------------------------
class Px4Mode(Enum):
    """PX4 flight modes the bridge reports: value = (main_mode, sub_mode)."""

    MANUAL = (1, 0)
    POSCTL = (3, 0)
    AUTO_LOITER = (4, 3)
    AUTO_LAND = (4, 6)
    OFFBOARD = (6, 0)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @classmethod
    def from_main_sub(cls, main: int, sub: int) -> "Px4Mode | None":
        for m in cls:
            if m.value[0] == main and (m.value[0] != 4 or m.value[1] == sub):
                return m
        return None

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> "Px4Mode | None":
        return cls.from_main_sub((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)

    @property
    def label(self) -> str:
        return self.name.replace("_", ".")


_BASE_FLAGS = {  # as PX4's get_mavlink_mode_state sets them for a multicopter
    Px4Mode.MANUAL: mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED,
    Px4Mode.POSCTL: (mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
                     | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED),
    Px4Mode.AUTO_LOITER: (mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
                          | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED),
    Px4Mode.AUTO_LAND: (mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
                        | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED),
    Px4Mode.OFFBOARD: (mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
                       | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED),
}

# type_mask of SET_ATTITUDE_TARGET: attitude ignored, rates and thrust used, no thrust_body
_MASK_ATTITUDE_IGNORE = 128
_MASK_MUST_BE_CLEAR = 1 | 2 | 4 | 32 | 64

# --- streams: (message id, PX4 onboard-link default rate Hz) in sending order ------------------
STREAM_DEFAULT_HZ: dict[str, float] = {
    "ODOMETRY": 30.0,
    "LOCAL_POSITION_NED": 30.0,
    "GLOBAL_POSITION_INT": 50.0,
    "ATTITUDE": 100.0,
    "ATTITUDE_QUATERNION": 50.0,
    "ATTITUDE_TARGET": 10.0,
    "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0,
    "HOME_POSITION": 0.5,
    "TIMESYNC": 10.0,
    "HIGHRES_IMU": 50.0,  # last: the end-of-period marker a lockstep client can tick on
}
STREAM_IDS: dict[str, int] = {name: getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in STREAM_DEFAULT_HZ}

PARAM_RANGES = {"MPC_THR_HOVER": (0.1, 0.8), "COM_OF_LOSS_T": (0.0, 60.0)}  # PX4's ranges


@dataclass
class AutopilotConfig:
    """Settings of the simulated autopilot (the CLI fills these)."""

    gaps: str = "hard"  # gap set name or file
    seed: int = 0  # base seed; episode k uses episode_seed(seed, k)
    episodes: int | None = None  # stop after this many episodes (None: run on)
    system_id: int = 1  # MAVLink system id of the vehicle
    component_id: int = 1  # MAV_COMP_ID_AUTOPILOT1
    hover_thrust: float | None = None  # MPC_THR_HOVER; None: the vehicle's 1 / max_twr
    offboard_loss_timeout_s: float = 1.0  # COM_OF_LOSS_T, s
    failsafe_hold_s: float = 1.0  # failsafe: seconds of level hold before landing
    land_speed_m_s: float = 0.5  # AUTO.LAND descent speed, m/s
    camera_rate_hz: float = 0.0  # camera frames per second (0: no camera); <= control rate
    gap_points: bool = False  # include the privileged gap points in camera frames
    statustext_interval_s: float = 1.0  # rate limit of repeated warnings, s (simulation time)


@dataclass
class Counters:
    """What the bridge received, refused and sent. Everything dropped is counted here."""

    rx_datagrams: int = 0
    rx_bytes: int = 0
    rx_messages: int = 0  # decoded, valid messages
    bad_prefix: int = 0  # garbage bytes between frames (runs)
    bad_crc: int = 0
    bad_length: int = 0
    bad_other: int = 0  # other undecodable frames (bad incompat flags, payload)
    truncated: int = 0  # datagrams ending inside a frame
    unknown_msgid: int = 0  # well-formed frames of message ids this dialect lacks
    bad_signature: int = 0  # signed frames whose signature or timestamp failed
    unsigned_refused: int = 0  # unsigned frames refused because signing is on
    parser_errors: int = 0  # exceptions from the parser (should stay 0)
    handler_errors: int = 0  # exceptions from a message handler (should stay 0)
    foreign_target: int = 0  # commands/setpoints for another system or component
    ignored_messages: int = 0  # valid messages the autopilot does not act on
    heartbeats_rx: int = 0
    setpoints_valid: int = 0
    setpoints_nonfinite: int = 0
    setpoints_bad_mask: int = 0
    setpoints_unsupported: int = 0  # other setpoint messages (position, velocity, actuators)
    setpoints_clipped: int = 0  # valid setpoints outside the contract's ranges (clipped)
    commands: int = 0
    commands_unsupported: int = 0
    commands_denied: int = 0
    param_unknown: int = 0
    param_rejected: int = 0
    statustext_suppressed: int = 0
    tx_messages: int = 0
    tx_errors: int = 0
    camera_frames: int = 0  # frames exposed
    camera_sent: int = 0
    camera_dropped: int = 0  # dropped on purpose (--camera-drop)
    camera_send_errors: int = 0
    deadline_misses: int = 0  # real time: control periods skipped because the loop was late

    DROP_FIELDS = ("bad_prefix", "bad_crc", "bad_length", "bad_other", "truncated", "unknown_msgid",
                   "bad_signature", "unsigned_refused", "parser_errors", "foreign_target",
                   "setpoints_nonfinite", "setpoints_bad_mask", "setpoints_unsupported")

    @property
    def dropped(self) -> int:
        return sum(getattr(self, f) for f in self.DROP_FIELDS)

    def as_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["dropped_total"] = self.dropped
        return d


def episode_seed(seed: int, episode: int) -> int:
    """The env seed of episode ``episode`` (0-based) under base seed ``seed``."""
    return int(np.random.SeedSequence([int(seed), int(episode)]).generate_state(1, np.uint32)[0])


def level_hold_command(R_wb: np.ndarray, v_ned: np.ndarray, vz_target_m_s: float = 0.0,
                       k_att_per_s: float = 4.0, k_vz_per_s: float = 1.5, rate_max_rad_s: float = 2.0,
                       ) -> np.ndarray:
    """The failsafe controller: body rates that level the vehicle (attitude P control, yaw
    rate 0) and a thrust-to-weight that holds the vertical speed ``vz_target_m_s`` (NED,
    down positive). Returns the command ``[twr, p, q, r]`` inside the contract's ranges.

    The rate is ``k_att * R_wb^T (z_b x z_world)``, the rotation vector taking the body z
    axis onto the world's down axis, expressed in body FRD.
    """
    R_wb = np.asarray(R_wb, dtype=np.float64)
    z_b = R_wb[:, 2]
    axis_w = np.cross(z_b, np.array([0.0, 0.0, 1.0]))
    rates = np.clip(k_att_per_s * (R_wb.T @ axis_w), -rate_max_rad_s, rate_max_rad_s)
    rates[2] = 0.0
    a_down = k_vz_per_s * (vz_target_m_s - float(v_ned[2]))  # wanted acceleration, down +
    cos_tilt = max(float(z_b[2]), 0.5)
    twr = (1.0 - a_down / GRAVITY_M_S2) / cos_tilt
    cmd = np.array([twr, rates[0], rates[1], rates[2]])
    return np.clip(cmd, COMMAND_LOW, COMMAND_HIGH)


@contextmanager
def single_thread_numba():
    """Run numba's parallel kernels on the calling thread: for one vehicle, waking worker
    threads costs more than it saves (milliseconds per step on a loaded machine)."""
    n = numba.get_num_threads()
    if n != 1:
        numba.set_num_threads(1)
    try:
        yield
    finally:
        if n != 1:
            numba.set_num_threads(n)


def _euler(q: np.ndarray) -> tuple[float, float, float]:
    """ZYX roll, pitch, yaw (rad) of body FRD w.r.t. world NED from w-x-y-z (the contract's
    quat_to_roll_pitch, scalar, plus yaw)."""
    w, x, y, z = (float(v) for v in q)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def _yaw(q: np.ndarray) -> float:
    return _euler(q)[2]


def _finite(*vals) -> bool:
    return all(math.isfinite(v) for v in vals)


def warm_up_kernels(gaps) -> float:
    """Compile (or load from numba's on-disk cache) the physics, observation and rendering
    kernels on a throw-away one-env simulator; returns the seconds it took. On a fresh install
    the first compile takes tens of seconds: done lazily inside the first episode, it stalls
    the autopilot's heartbeats and the runtime gives the link up (measured on a fresh clone:
    `gaprt demo` aborted with "link lost"). ``gaprt-sim serve`` calls this before it talks."""
    t0 = time.perf_counter()
    env = GapVecEnv(1, gaps, autoreset=False)
    env.reset(seed=0)
    env.step(HOVER_ACTION[None])
    env.render()
    return time.perf_counter() - t0


class Autopilot:
    """The simulated autopilot's logic and world, without I/O (see the module docstring).

    Inputs: :meth:`handle` (a decoded pymavlink message; returns True for a valid setpoint),
    :meth:`advance` (one control period), :meth:`offboard_lost` (the lockstep watchdog).
    Outputs: :meth:`take_outbox` (replies and events), :meth:`collect_streams` (telemetry
    due now), :meth:`heartbeat`, :meth:`camera_frame` (an encoded frame when one is due),
    ``results`` / :meth:`take_results` (finished episodes), ``counters``.
    """

    def __init__(self, config: AutopilotConfig | None = None, params: QuadrotorParams = DEFAULT_PARAMS,
                 env: GapVecEnv | None = None):
        self.cfg = cfg = config or AutopilotConfig()
        if cfg.camera_rate_hz < 0 or cfg.camera_rate_hz > 1.0 / CONTROL_DT_S + 1e-9:
            raise ValueError(f"camera rate {cfg.camera_rate_hz} Hz must be in 0..{1.0 / CONTROL_DT_S:g} "
                             "(frames are exposed at control-period boundaries)")
        if cfg.episodes is not None and cfg.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {cfg.episodes}")
        self.params_vehicle = params
        self.env = env if env is not None else GapVecEnv(1, cfg.gaps, params=params, autoreset=False)
        if self.env.num_envs != 1 or self.env.autoreset:
            raise ValueError("the autopilot needs GapVecEnv(1, ..., autoreset=False)")
        self.sysid, self.compid = int(cfg.system_id), int(cfg.component_id)
        self._enc = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        hover = params.hover_thrust if cfg.hover_thrust is None else float(cfg.hover_thrust)
        self.param_values: dict[str, float] = {"MPC_THR_HOVER": float(np.float32(hover)),
                                               "COM_OF_LOSS_T": float(cfg.offboard_loss_timeout_s)}
        self.counters = Counters()
        self.sim_us = 0
        self.armed = False
        self.mode = Px4Mode.POSCTL
        self.flying = False  # the episode's physics is running
        self.failsafe: str | None = None  # reason, while in the failsafe
        self._failsafe_start_us = 0
        self.done = False  # the last requested episode has finished
        self.episode = 0
        self.results: list[dict] = []
        self._new_results: list[dict] = []
        self._outbox: list = []
        self._sp_times_us: deque[int] = deque(maxlen=32)
        self.last_setpoint_us: int | None = None
        self.setpoint_action = HOVER_ACTION.copy()
        self.applied_action = HOVER_ACTION.copy()
        self._text_last_us: dict[str, int] = {}
        self._text_suppressed: dict[str, int] = {}
        self.stream_interval_us = {mid: self._default_interval(name) for name, mid in STREAM_IDS.items()}
        self._stream_next_us = {mid: 0 for mid in STREAM_IDS.values()}
        self._stream_builders = {STREAM_IDS[n]: getattr(self, f"_msg_{n.lower()}") for n in STREAM_DEFAULT_HZ}
        self._cam_interval_us = int(round(1e6 / cfg.camera_rate_hz)) if cfg.camera_rate_hz > 0 else 0
        self._cam_next_us = 0
        self.camera_seq = 0
        self.load_permille = 0  # set by the server
        self.obs: dict = {}
        self._place_episode()

    # --- small helpers -------------------------------------------------------------------
    @staticmethod
    def _default_interval(name: str) -> int:
        return int(round(1e6 / STREAM_DEFAULT_HZ[name]))

    @property
    def hover_thrust(self) -> float:
        return self.param_values["MPC_THR_HOVER"]

    @property
    def offboard_loss_timeout_us(self) -> int:
        return int(round(self.param_values["COM_OF_LOSS_T"] * 1e6))

    @property
    def free_running(self) -> bool:
        """True while the vehicle flies without a client driving it (lockstep runs on the clock)."""
        return self.armed and self.flying and self.mode is not Px4Mode.OFFBOARD and not self.done

    @property
    def awaiting_setpoints(self) -> bool:
        """True while a client is expected to drive the world (flying in OFFBOARD)."""
        return self.armed and self.flying and self.mode is Px4Mode.OFFBOARD and not self.done

    def _send(self, msg) -> None:
        self._outbox.append(msg)

    def queue(self, msgs) -> None:
        """Append messages (e.g. streams, a heartbeat) to the outbox, after what is queued."""
        self._outbox.extend(msgs)

    def take_outbox(self) -> list:
        out, self._outbox = self._outbox, []
        return out

    def take_results(self) -> list[dict]:
        out, self._new_results = self._new_results, []
        return out

    def statustext(self, severity: int, text: str, key: str | None = None) -> None:
        """Queue a STATUSTEXT; with ``key``, at most one per statustext_interval_s (the
        suppressed count is appended to the next one)."""
        if key is not None:
            last = self._text_last_us.get(key)
            if last is not None and self.sim_us - last < self.cfg.statustext_interval_s * 1e6:
                self._text_suppressed[key] = self._text_suppressed.get(key, 0) + 1
                self.counters.statustext_suppressed += 1
                return
            self._text_last_us[key] = self.sim_us
            n = self._text_suppressed.pop(key, 0)
            if n:
                text = f"{text} (+{n} more)"
        data = text.encode("ascii", "replace")[:50]
        self._send(self._enc.statustext_encode(severity, data))

    def _ack(self, msg, command: int, result: int) -> None:
        if result == mavlink.MAV_RESULT_UNSUPPORTED:
            self.counters.commands_unsupported += 1
        elif result == mavlink.MAV_RESULT_DENIED:
            self.counters.commands_denied += 1
        self._send(self._enc.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                                msg.get_srcComponent()))

    def _targets_us(self, target_system: int, target_component: int | None, broadcast_ok: bool) -> bool:
        ok_sys = target_system == self.sysid or (broadcast_ok and target_system == 0)
        ok_comp = target_component is None or target_component in (0, self.compid)
        if ok_sys and ok_comp:
            return True
        self.counters.foreign_target += 1
        return False

    # --- episodes ----------------------------------------------------------------------------
    def _place_episode(self) -> None:
        self.ep_seed = episode_seed(self.cfg.seed, self.episode)
        with single_thread_numba():
            self.obs, _ = self.env.reset(seed=self.ep_seed)
        self.ep_steps = 0
        self.ep_failsafe = False
        self.ep_start_us: int | None = None
        self.home_ned = self.env.p[0].copy()
        self.applied_action = HOVER_ACTION.copy()
        self.statustext(mavlink.MAV_SEVERITY_INFO,
                        f"Episode {self.episode} ready: {self.gap_name}, roll {self.roll_deg:.1f} deg")

    @property
    def gap_name(self) -> str:
        return self.env.gapset.gaps[int(self.env.gap_index[0])].name

    @property
    def roll_deg(self) -> float:
        return float(np.rad2deg(self.env.roll[0]))

    def _finish_episode(self, outcome: str, info: dict | None) -> None:
        ep = info.get("episode") if info else None
        result = {
            "episode": self.episode,
            "seed": self.ep_seed,
            "gap": self.gap_name,
            "roll_deg": round(self.roll_deg, 3),
            "outcome": outcome,
            "steps": int(self.ep_steps),
            "time_s": round(self.ep_steps * CONTROL_DT_S, 3),
            "normalized_return": None if ep is None else round(float(ep["normalized_return"][0]), 6),
            "return": None if ep is None else round(float(ep["return"][0]), 6),
            "failsafe": self.ep_failsafe,
            "sim_time_s": round(self.sim_us * 1e-6, 3),
        }
        self.results.append(result)
        self._new_results.append(result)
        sev = mavlink.MAV_SEVERITY_INFO if outcome == "success" else mavlink.MAV_SEVERITY_WARNING
        self.statustext(sev, f"Episode {self.episode}: {outcome} after {self.ep_steps} steps")
        self.armed = False
        self.flying = False
        self.failsafe = None
        self.mode = Px4Mode.POSCTL
        self.episode += 1
        if self.cfg.episodes is not None and self.episode >= self.cfg.episodes:
            self.done = True
        else:
            self._place_episode()
        self._send(self.heartbeat())

    # --- the control period ------------------------------------------------------------------
    def _signal_recent(self) -> bool:
        return self.last_setpoint_us is not None and \
            self.sim_us - self.last_setpoint_us <= self.offboard_loss_timeout_us

    def offboard_signal_ok(self) -> bool:
        """A setpoint stream of more than 2 Hz over the last second (>= 3 valid setpoints)."""
        if not self._signal_recent():
            return False
        since = self.sim_us - OFFBOARD_RATE_WINDOW_US
        return sum(1 for t in self._sp_times_us if t > since) >= OFFBOARD_MIN_SETPOINTS

    def offboard_lost(self) -> None:
        """The offboard signal is gone (sim-time check, or the lockstep wall-clock watchdog)."""
        if self.mode is not Px4Mode.OFFBOARD:
            return
        if self.armed and self.flying:
            self._enter_failsafe("offboard setpoints lost")
        else:
            self.mode = Px4Mode.POSCTL
            self.statustext(mavlink.MAV_SEVERITY_WARNING, "Offboard signal lost: POSCTL")
            self._send(self.heartbeat())

    def _enter_failsafe(self, reason: str) -> None:
        self.failsafe = reason
        self.ep_failsafe = True
        self._failsafe_start_us = self.sim_us
        self.mode = Px4Mode.AUTO_LOITER
        self.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Failsafe: {reason}, holding level")
        self._send(self.heartbeat())

    def advance(self) -> None:
        """One control period: simulation time += 20 ms; physics if armed and flying."""
        if self.done:
            return
        self.sim_us += PERIOD_US
        if self.mode is Px4Mode.OFFBOARD and not self._signal_recent():
            self.offboard_lost()
        if self.armed and not self.flying and self.mode is Px4Mode.OFFBOARD:
            self.flying = True
            self.ep_start_us = self.sim_us
            self.statustext(mavlink.MAV_SEVERITY_INFO, f"Episode {self.episode}: offboard, flying")
        if not (self.armed and self.flying):
            return
        if self.failsafe and self.mode is Px4Mode.AUTO_LOITER and \
                self.sim_us - self._failsafe_start_us >= self.cfg.failsafe_hold_s * 1e6:
            self.mode = Px4Mode.AUTO_LAND
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: landing")
            self._send(self.heartbeat())
        action = self._control_action()
        self.applied_action = action
        with single_thread_numba():
            obs, _, _, _, info = self.env.step(action[None])
        self.obs = obs
        self.ep_steps += 1
        outcome = int(info["outcome"][0])
        if outcome:
            self._finish_episode(OUTCOMES[outcome], info)

    def _control_action(self) -> np.ndarray:
        if self.mode is Px4Mode.OFFBOARD:
            return self.setpoint_action
        vz = self.cfg.land_speed_m_s if self.mode is Px4Mode.AUTO_LAND else 0.0
        return command_to_action(level_hold_command(self.env.R_wb[0], self.env.v[0], vz))

    # --- input ---------------------------------------------------------------------------------
    def handle(self, msg, now_us: int | None = None) -> bool:
        """Act on one decoded message; True if it was a valid setpoint (lockstep advances)."""
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self._count_bad(msg)
            return False
        if isinstance(msg, mavlink.MAVLink_unknown):
            self.counters.unknown_msgid += 1
            return False
        self.counters.rx_messages += 1
        handler = self._handlers.get(kind)
        if handler is None:
            if kind in ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT",
                        "SET_ACTUATOR_CONTROL_TARGET"):
                if self._targets_us(msg.target_system, getattr(msg, "target_component", None), False):
                    self.counters.setpoints_unsupported += 1
                    self.statustext(mavlink.MAV_SEVERITY_WARNING,
                                    f"{kind} refused", key="sp_unsupported")
                return False
            self.counters.ignored_messages += 1
            return False
        return bool(handler(self, msg, self.sim_us if now_us is None else int(now_us)))

    def _count_bad(self, msg) -> None:
        reason = str(getattr(msg, "reason", ""))
        c = self.counters
        if reason.startswith("Bad prefix"):
            c.bad_prefix += 1
        elif "CRC" in reason:
            c.bad_crc += 1
        elif "Invalid signature" in reason:
            data = bytes(getattr(msg, "data", b""))
            signed = len(data) > 2 and data[0] == 0xFD and (data[2] & 0x01)
            if signed:
                c.bad_signature += 1
            else:
                c.unsigned_refused += 1
        elif "length" in reason.lower() or "needs" in reason:
            c.bad_length += 1
        else:
            c.bad_other += 1

    def _on_heartbeat(self, msg, now_us) -> bool:
        self.counters.heartbeats_rx += 1
        return False

    def _on_setpoint(self, msg, now_us) -> bool:
        if not self._targets_us(msg.target_system, msg.target_component, broadcast_ok=False):
            return False
        mask = int(msg.type_mask)
        if not (mask & _MASK_ATTITUDE_IGNORE) or (mask & _MASK_MUST_BE_CLEAR):
            self.counters.setpoints_bad_mask += 1
            self.statustext(mavlink.MAV_SEVERITY_WARNING,
                            f"SET_ATTITUDE_TARGET mask 0x{mask:02x}: need 0x80", key="sp_mask")
            return False
        p, q, r, thrust = msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate, msg.thrust
        if not _finite(p, q, r, thrust):
            self.counters.setpoints_nonfinite += 1
            self.statustext(mavlink.MAV_SEVERITY_WARNING, "SET_ATTITUDE_TARGET NaN/inf dropped",
                            key="sp_nonfinite")
            return False
        twr = float(mavlink_thrust_to_twr(thrust, self.hover_thrust))  # clips thrust to 0..1 first
        cmd = np.array([twr, p, q, r], dtype=np.float64)
        if not (0.0 <= thrust <= 1.0) or np.any(cmd < COMMAND_LOW - 1e-9) or np.any(cmd > COMMAND_HIGH + 1e-9):
            self.counters.setpoints_clipped += 1
        self.setpoint_action = command_to_action(cmd)
        self.last_setpoint_us = now_us
        self._sp_times_us.append(now_us)
        self.counters.setpoints_valid += 1
        return True

    def _on_set_mode(self, msg, now_us) -> bool:
        if not self._targets_us(msg.target_system, None, broadcast_ok=False):
            return False
        self.counters.commands += 1
        main, sub = (msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF
        result = self._set_mode(msg.base_mode, main, sub)
        self._ack(msg, mavlink.MAV_CMD_DO_SET_MODE, result)
        return False

    def _on_command(self, msg, now_us) -> bool:
        if not self._targets_us(msg.target_system, msg.target_component, broadcast_ok=True):
            return False
        self.counters.commands += 1
        cmd = int(msg.command)
        params = [msg.param1, msg.param2, msg.param3, msg.param4]
        handler = self._commands.get(cmd)
        if handler is None:
            self._ack(msg, cmd, mavlink.MAV_RESULT_UNSUPPORTED)
            return False
        result = handler(self, params, msg)
        if result is not None:
            self._ack(msg, cmd, result)
        return False

    def _on_param_request_list(self, msg, now_us) -> bool:
        if self._targets_us(msg.target_system, msg.target_component, broadcast_ok=True):
            for i, name in enumerate(self.param_values):
                self._send(self._param_value(name, i))
        return False

    def _on_param_request_read(self, msg, now_us) -> bool:
        if not self._targets_us(msg.target_system, msg.target_component, broadcast_ok=True):
            return False
        names = list(self.param_values)
        if msg.param_index >= 0:
            if msg.param_index >= len(names):
                self.counters.param_unknown += 1
                return False
            name = names[msg.param_index]
        else:
            name = self._param_name(msg.param_id)
            if name not in self.param_values:
                self.counters.param_unknown += 1
                return False
        self._send(self._param_value(name, names.index(name)))
        return False

    def _on_param_set(self, msg, now_us) -> bool:
        if not self._targets_us(msg.target_system, msg.target_component, broadcast_ok=True):
            return False
        name = self._param_name(msg.param_id)
        if name not in self.param_values:
            self.counters.param_unknown += 1
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"PARAM_SET: unknown {name[:20]}", key="param")
            return False
        lo, hi = PARAM_RANGES[name]
        value = float(msg.param_value)
        if math.isfinite(value) and lo <= value <= hi and not (name == "MPC_THR_HOVER" and value <= 0):
            self.param_values[name] = float(np.float32(value))
        else:
            self.counters.param_rejected += 1
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"PARAM_SET {name}={value:g} refused ({lo:g}..{hi:g})")
        self._send(self._param_value(name, list(self.param_values).index(name)))
        return False

    def _on_timesync(self, msg, now_us) -> bool:
        if msg.tc1 == 0:  # a request: answer with our time, echo theirs
            self._send(self._enc.timesync_encode(int(now_us) * 1000, msg.ts1))
        return False

    @staticmethod
    def _param_name(raw) -> str:
        if isinstance(raw, (bytes, bytearray)):
            raw = raw.decode("ascii", "replace")
        return str(raw).rstrip("\x00")

    def _param_value(self, name: str, index: int):
        return self._enc.param_value_encode(name.encode("ascii"), self.param_values[name],
                                            mavlink.MAV_PARAM_TYPE_REAL32, len(self.param_values), index)

    _handlers: dict[str, Callable] = {
        "HEARTBEAT": _on_heartbeat,
        "SET_ATTITUDE_TARGET": _on_setpoint,
        "COMMAND_LONG": _on_command,
        "COMMAND_INT": _on_command,
        "SET_MODE": _on_set_mode,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "TIMESYNC": _on_timesync,
    }

    # --- commands ------------------------------------------------------------------------------
    def _cmd_arm_disarm(self, p, msg):
        if not math.isfinite(p[0]):
            return mavlink.MAV_RESULT_DENIED
        if p[0] >= 0.5:
            if self.done:
                return mavlink.MAV_RESULT_DENIED
            if self.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            if self.mode is Px4Mode.OFFBOARD and not self.offboard_signal_ok():
                self.statustext(mavlink.MAV_SEVERITY_WARNING, "Arming denied: no offboard setpoint stream")
                return mavlink.MAV_RESULT_DENIED
            self.armed = True
            self.statustext(mavlink.MAV_SEVERITY_INFO, "Armed")
            self._send(self.heartbeat())
            return mavlink.MAV_RESULT_ACCEPTED
        if not self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if self.flying:
            self._ack(msg, int(msg.command), mavlink.MAV_RESULT_ACCEPTED)
            self._finish_episode(ABORTED, None)
            return None
        self.armed = False
        self.statustext(mavlink.MAV_SEVERITY_INFO, "Disarmed")
        self._send(self.heartbeat())
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_do_set_mode(self, p, msg):
        if not _finite(p[0], p[1]):
            return mavlink.MAV_RESULT_DENIED
        sub = int(p[2]) if math.isfinite(p[2]) else 0
        return self._set_mode(int(p[0]), int(p[1]), sub)

    def _set_mode(self, base_mode: int, main: int, sub: int) -> int:
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, "Mode change needs CUSTOM_MODE_ENABLED")
            return mavlink.MAV_RESULT_DENIED
        mode = Px4Mode.from_main_sub(main, sub)
        if mode is None:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"Mode {main}/{sub} not simulated")
            return mavlink.MAV_RESULT_UNSUPPORTED
        if mode is Px4Mode.OFFBOARD and not self.offboard_signal_ok():
            self.statustext(mavlink.MAV_SEVERITY_WARNING, "Offboard denied: no setpoint stream > 2 Hz",
                            key="offboard_denied")
            return mavlink.MAV_RESULT_DENIED
        if mode is not self.mode or (mode is Px4Mode.OFFBOARD and self.failsafe):
            self.mode = mode
            if mode is Px4Mode.OFFBOARD:
                self.failsafe = None
            self.statustext(mavlink.MAV_SEVERITY_INFO, f"Mode {mode.label}")
            self._send(self.heartbeat())
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_nav_land(self, p, msg):
        return self._set_mode(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *Px4Mode.AUTO_LAND.value)

    def _stream_id(self, value: float) -> int | None:
        if not math.isfinite(value):
            return None
        mid = int(value)
        return mid if mid in self.stream_interval_us else None

    def _cmd_set_message_interval(self, p, msg):
        mid = self._stream_id(p[0])
        if mid is None or not math.isfinite(p[1]):
            return mavlink.MAV_RESULT_DENIED
        interval = int(p[1])
        if interval == 0:
            name = next(n for n, i in STREAM_IDS.items() if i == mid)
            self.stream_interval_us[mid] = self._default_interval(name)
        elif interval == -1:
            self.stream_interval_us[mid] = -1
        elif interval > 0:
            self.stream_interval_us[mid] = interval
            self._stream_next_us[mid] = self.sim_us
        else:
            return mavlink.MAV_RESULT_DENIED
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_get_message_interval(self, p, msg):
        mid = self._stream_id(p[0])
        mid_out = int(p[0]) if math.isfinite(p[0]) else 0
        interval = 0 if mid is None else self.stream_interval_us[mid]
        self._send(self._enc.message_interval_encode(mid_out & 0xFFFF, interval))
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, p, msg):
        if not math.isfinite(p[0]):
            return mavlink.MAV_RESULT_DENIED
        mid = int(p[0])
        if mid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._send(self._msg_autopilot_version())
        elif mid in self._stream_builders:
            self._send(self._stream_builders[mid]())
        else:
            return mavlink.MAV_RESULT_UNSUPPORTED
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_request_capabilities(self, p, msg):
        self._send(self._msg_autopilot_version())
        return mavlink.MAV_RESULT_ACCEPTED

    _commands: dict[int, Callable] = {
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm_disarm,
        mavlink.MAV_CMD_DO_SET_MODE: _cmd_do_set_mode,
        mavlink.MAV_CMD_NAV_LAND: _cmd_nav_land,
        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_message_interval,
        mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_message_interval,
        mavlink.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
        mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_request_capabilities,
    }

    # --- output ---------------------------------------------------------------------------------
    def heartbeat(self):
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | _BASE_FLAGS[self.mode]
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.failsafe:
            status = mavlink.MAV_STATE_CRITICAL
        elif self.armed:
            status = mavlink.MAV_STATE_ACTIVE
        else:
            status = mavlink.MAV_STATE_STANDBY
        return self._enc.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                                          self.mode.custom_mode, status, 3)

    def collect_streams(self) -> list:
        """The stream messages due at the current simulation time (one per stream at most)."""
        out = []
        now = self.sim_us
        for mid, builder in self._stream_builders.items():
            interval = self.stream_interval_us[mid]
            if interval <= 0 or now < self._stream_next_us[mid]:
                continue
            out.append(builder())
            nxt = self._stream_next_us[mid] + interval
            self._stream_next_us[mid] = nxt if nxt > now else now + interval
        return out

    def camera_frame(self) -> bytes | None:
        """An encoded camera frame when one is due at the current simulation time."""
        if not self._cam_interval_us or self.sim_us < self._cam_next_us:
            return None
        nxt = self._cam_next_us + self._cam_interval_us
        self._cam_next_us = nxt if nxt > self.sim_us else self.sim_us + self._cam_interval_us
        with single_thread_numba():
            img = self.env.render()[0]
        pts = self.obs["gap_points"][0] if self.cfg.gap_points else None
        frame = encode_frame(self.camera_seq, self.sim_us, img[0], img[1], pts, CAMERA)
        self.camera_seq += 1
        self.counters.camera_frames += 1
        return frame

    # state accessors (env arrays, env 0)
    @property
    def time_boot_ms(self) -> int:
        return (self.sim_us // 1000) & 0xFFFFFFFF

    def _applied_command(self) -> np.ndarray:
        return action_to_command(self.applied_action)

    def _msg_highres_imu(self):
        e = self.env
        acc, gyro = e.accel_body[0], e.w[0]
        mag = e.R_wb[0].T @ _MAG_NED_GAUSS
        alt = HOME_ALT_M - float(e.p[0, 2])
        press_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
        fields_updated = 0x1FFF & ~0x400  # all but diff_pressure
        return self._enc.highres_imu_encode(self.sim_us, *acc, *gyro, *mag, press_hpa, 0.0, alt, 25.0,
                                            fields_updated)

    def _msg_attitude(self):
        e = self.env
        return self._enc.attitude_encode(self.time_boot_ms, *_euler(e.q[0]), *e.w[0])

    def _msg_attitude_quaternion(self):
        e = self.env
        return self._enc.attitude_quaternion_encode(self.time_boot_ms, *e.q[0], *e.w[0], [0.0, 0.0, 0.0, 0.0])

    def _msg_local_position_ned(self):
        e = self.env
        return self._enc.local_position_ned_encode(self.time_boot_ms, *e.p[0], *e.v[0])

    def _msg_odometry(self):
        e = self.env
        v_body = e.R_wb[0].T @ e.v[0]
        cov = [float("nan")] * 21
        for i in (0, 6, 11, 15, 18, 20):  # diagonal of the 6x6 upper triangle: exact truth
            cov[i] = 0.0
        return self._enc.odometry_encode(self.sim_us, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
                                         *e.p[0], list(e.q[0]), *v_body, *e.w[0], cov, cov,
                                         self.episode & 0xFF, mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)

    def _latlon(self, p_ned: np.ndarray) -> tuple[int, int]:
        lat = HOME_LAT_DEG + math.degrees(float(p_ned[0]) / _EARTH_RADIUS_M)
        lon = HOME_LON_DEG + math.degrees(float(p_ned[1]) / (_EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
        return int(round(lat * 1e7)), int(round(lon * 1e7))

    def _msg_global_position_int(self):
        e = self.env
        lat, lon = self._latlon(e.p[0])
        alt_mm = int(round((HOME_ALT_M - float(e.p[0, 2])) * 1000))
        rel_mm = int(round(-float(e.p[0, 2]) * 1000))
        v = np.clip(np.rint(e.v[0] * 100), -32768, 32767).astype(int)
        hdg = int(round(math.degrees(_yaw(e.q[0])) * 100)) % 36000
        return self._enc.global_position_int_encode(self.time_boot_ms, lat, lon, alt_mm, rel_mm,
                                                    int(v[0]), int(v[1]), int(v[2]), hdg)

    def _msg_attitude_target(self):
        cmd = self._applied_command()
        thrust = float(twr_to_mavlink_thrust(cmd[0], self.hover_thrust))
        return self._enc.attitude_target_encode(self.time_boot_ms, _MASK_ATTITUDE_IGNORE, [1.0, 0.0, 0.0, 0.0],
                                                float(cmd[1]), float(cmd[2]), float(cmd[3]), thrust)

    def _msg_sys_status(self):
        s = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
             | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
             | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
             | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION)
        c = self.counters
        received = c.rx_messages + c.dropped
        drop_rate = int(min(10000, round(10000 * c.dropped / received))) if received else 0
        sat = lambda x: int(min(x, 65535))  # noqa: E731
        return self._enc.sys_status_encode(s, s, s, int(min(self.load_permille, 1000)), 16800, -1, 100,
                                           drop_rate, sat(c.dropped),
                                           sat(c.setpoints_bad_mask + c.setpoints_nonfinite),
                                           sat(c.foreign_target), sat(c.unsigned_refused + c.bad_signature),
                                           sat(c.camera_dropped))

    def _msg_extended_sys_state(self):
        if not self.armed:
            landed = mavlink.MAV_LANDED_STATE_ON_GROUND
        elif self.flying and self.mode is Px4Mode.AUTO_LAND:
            landed = mavlink.MAV_LANDED_STATE_LANDING
        else:
            landed = mavlink.MAV_LANDED_STATE_IN_AIR
        return self._enc.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, landed)

    def _msg_home_position(self):
        lat, lon = self._latlon(self.home_ned)
        alt_mm = int(round((HOME_ALT_M - float(self.home_ned[2])) * 1000))
        return self._enc.home_position_encode(lat, lon, alt_mm, *self.home_ned, [1.0, 0.0, 0.0, 0.0],
                                              0.0, 0.0, 0.0, self.sim_us)

    def _msg_timesync(self):
        return self._enc.timesync_encode(0, self.sim_us * 1000)

    def _msg_autopilot_version(self):
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT)
        major, minor, patch = (int(x) for x in (GAPRT_VERSION.split(".") + ["0", "0"])[:3])
        sw = (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_DEV
        return self._enc.autopilot_version_encode(caps, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                                  0x6761707274000001)


# --- I/O ------------------------------------------------------------------------------------------
def _percentiles_us(samples_ns) -> dict:
    if len(samples_ns) == 0:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    a = np.frombuffer(samples_ns, dtype=np.int64) / 1000.0 if isinstance(samples_ns, array) else \
        np.asarray(samples_ns, dtype=np.float64) / 1000.0
    return {"n": int(a.size), "p50": round(float(np.percentile(a, 50)), 1),
            "p99": round(float(np.percentile(a, 99)), 1), "max": round(float(a.max()), 1)}


def _set_timer_slack_ns(ns: int) -> bool:
    """Ask Linux for a tighter timer slack on this thread (PR_SET_TIMERSLACK); best effort."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(29, ctypes.c_ulong(int(ns)), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


class AutopilotServer:
    """Runs an :class:`Autopilot` on a MAVLink link and (optionally) a camera stream.

    ``results`` is called with each finished episode's dict; :meth:`run` returns the summary
    (see :meth:`summary`). :meth:`stop` (any thread) ends :meth:`run` within ~0.1 s.
    ``camera_latency_ms`` delays frames (wall clock in real time, simulation time in
    lockstep) and ``camera_drop`` drops each frame with that probability (seeded), both for
    fault tests; a dropped frame leaves a gap in the sequence numbers.
    """

    ALLOWED_UNSIGNED = (mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_RADIO_STATUS)
    DRAIN_BUDGET_NS = 5_000_000  # longest stretch spent reading input before looking at the clock
    MAX_TIMING_SAMPLES = 1 << 22  # timing statistics cover the first ~23 h of periods (32 MiB)

    def __init__(self, autopilot: Autopilot, mavlink_link: str | LinkSpec, camera_link: str | LinkSpec | None = None,
                 lockstep: bool = False, signing_key: bytes | None = None, camera_latency_ms: float = 0.0,
                 camera_drop: float = 0.0, duration_s: float | None = None,
                 results: Callable[[dict], None] | None = None, log: TextIO | None = sys.stderr):
        if not 0.0 <= camera_drop <= 1.0:
            raise ValueError(f"camera drop probability {camera_drop} must be in 0..1")
        if camera_latency_ms < 0 or not math.isfinite(camera_latency_ms):
            raise ValueError(f"camera latency {camera_latency_ms} ms must be >= 0")
        self.ap = autopilot
        self.lockstep = bool(lockstep)
        self.spec = parse_link(mavlink_link) if isinstance(mavlink_link, str) else mavlink_link
        self.conn = open_mavlink(self.spec, autopilot.sysid, autopilot.compid, signing_key=signing_key,
                                 allow_unsigned=self._allow_unsigned if signing_key is not None else None)
        self.signing = signing_key is not None
        self.camera = None
        try:
            if camera_link is not None:
                self.camera = CameraSender(camera_link)
        except Exception:
            self.conn.close()
            raise
        self.camera_latency_ns = int(camera_latency_ms * 1e6)
        self.camera_drop = float(camera_drop)
        self._drop_rng = random.Random(autopilot.cfg.seed ^ 0x5EED)
        self._cam_queue: deque[tuple[int, bytes]] = deque()
        self.duration_ns = None if duration_s is None else int(duration_s * 1e9)
        self.results_cb = results
        self.log = log
        self._stop = threading.Event()
        self._udp = self.spec.transport == "udp"
        self._lateness_ns = array("q")
        self._period_err_ns = array("q")
        self._work_ns = 0
        self._load_work_ns = 0
        self._load_t0 = time.monotonic_ns()
        self.periods = 0
        self._t_first_period = None
        self._t_last_period = None
        self._t_start = None
        self._t_end = None
        self._last_advance_ns = 0
        self._last_sp_wall_ns: int | None = None
        self._logged_errors: set[str] = set()

    # --- control --------------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()

    @property
    def local_port(self) -> int | None:
        return local_port(self.conn)

    def _allow_unsigned(self, mav, msg_id: int) -> bool:
        return msg_id in self.ALLOWED_UNSIGNED

    def _say(self, text: str) -> None:
        if self.log is not None:
            print(f"gaprt-sim serve: {text}", file=self.log, flush=True)

    def _log_once(self, key: str, text: str) -> None:
        if key not in self._logged_errors:
            self._logged_errors.add(key)
            self._say(text)

    # --- I/O helpers ----------------------------------------------------------------------------
    def _fds(self) -> list:
        c = self.conn
        fds = []
        for name in ("listen", "port"):
            s = getattr(c, name, None)
            if isinstance(s, socket.socket):
                fds.append(s)
        if not fds and isinstance(getattr(c, "fd", None), int):
            fds.append(c.fd)
        return fds

    def _flush(self) -> None:
        msgs = self.ap.take_outbox()
        for m in msgs:
            try:
                self.conn.mav.send(m)
                self.ap.counters.tx_messages += 1
            except OSError as exc:
                self.ap.counters.tx_errors += 1
                self._log_once("tx", f"send failed: {exc}")

    def _send_now(self, msgs) -> None:
        self.ap.queue(msgs)
        self._flush()

    def _emit_results(self) -> None:
        for r in self.ap.take_results():
            self._say(f"episode {r['episode']}: {r['outcome']} ({r['gap']}, roll {r['roll_deg']:.1f} deg, "
                      f"{r['steps']} steps)")
            if self.results_cb is not None:
                self.results_cb(r)

    def _sim_now_us(self) -> int:
        """Simulation time now: the last period's time, plus the wall time since it (real time)."""
        if self.lockstep:
            return self.ap.sim_us
        since = (time.monotonic_ns() - self._last_advance_ns) // 1000
        return self.ap.sim_us + int(min(max(since, 0), PERIOD_US - 1))

    def _parse(self, data: bytes) -> list:
        mav = self.conn.mav
        try:
            msgs = mav.parse_buffer(bytearray(data)) or []
        except Exception as exc:  # robust_parsing turns errors into BAD_DATA; this is a backstop
            self.ap.counters.parser_errors += 1
            self._log_once("parse", f"parser error ({type(exc).__name__}: {exc}); counted and dropped")
            msgs = []
        if self._udp and mav.buf_len() > 0:  # a datagram ended inside a frame: do not glue it on
            self.ap.counters.truncated += 1
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        return msgs

    def _drain(self, budget_end_ns: int) -> None:
        c = self.ap.counters
        while True:
            try:
                data = self.conn.recv()
            except OSError as exc:
                c.parser_errors += 1
                self._log_once("rx", f"receive failed: {exc}")
                return
            if not data:
                return
            c.rx_datagrams += 1
            c.rx_bytes += len(data)
            for m in self._parse(data):
                try:
                    valid = self.ap.handle(m, self._sim_now_us())
                except Exception as exc:
                    c.handler_errors += 1
                    self._log_once(f"h-{type(exc).__name__}", f"handler error on {m.get_type()}: "
                                   f"{type(exc).__name__}: {exc}")
                    continue
                if valid and self.lockstep:
                    self._last_sp_wall_ns = time.monotonic_ns()
                    if not self.ap.free_running and not self.ap.done:
                        self._period(None)
            self._flush()
            if self.ap.done or time.monotonic_ns() >= budget_end_ns:
                return

    # --- the control period ---------------------------------------------------------------------
    def _period(self, deadline_ns: int | None) -> None:
        start = time.monotonic_ns()
        if deadline_ns is not None and len(self._lateness_ns) < self.MAX_TIMING_SAMPLES:
            self._lateness_ns.append(start - deadline_ns)
            if self._t_last_period is not None and not self.lockstep:
                self._period_err_ns.append(abs(start - self._t_last_period - PERIOD_NS))
        if self._t_first_period is None:
            self._t_first_period = start
        self._t_last_period = start
        ap = self.ap
        ap.advance()
        self._last_advance_ns = time.monotonic_ns()
        self.periods += 1
        if self.lockstep:  # the IMU sample ends the period: a lockstep client ticks on it, frame in hand
            self._camera_step()
            self._send_now(ap.collect_streams())
        else:  # as on a vehicle: the sensors of an instant are out before its frame is rendered and sent
            self._send_now(ap.collect_streams())
            self._camera_step()
        self._emit_results()
        end = time.monotonic_ns()
        self._work_ns += end - start
        self._load_work_ns += end - start
        if end - self._load_t0 >= 1_000_000_000:  # SYS_STATUS load: share of wall time spent working
            ap.load_permille = int(round(1000 * self._load_work_ns / (end - self._load_t0)))
            self._load_t0, self._load_work_ns = end, 0

    def _camera_step(self) -> None:
        ap = self.ap
        if self.camera is None:
            return
        # release frames whose latency has passed (lockstep: simulation time)
        if self.lockstep:
            while self._cam_queue and self._cam_queue[0][0] <= ap.sim_us * 1000:
                self._cam_send(self._cam_queue.popleft()[1])
        frame = ap.camera_frame()
        if frame is None:
            return
        if self.camera_drop > 0 and self._drop_rng.random() < self.camera_drop:
            ap.counters.camera_dropped += 1
            return
        if self.camera_latency_ns <= 0:
            self._cam_send(frame)
        elif self.lockstep:
            self._cam_queue.append((ap.sim_us * 1000 + self.camera_latency_ns, frame))
        else:
            self._cam_queue.append((time.monotonic_ns() + self.camera_latency_ns, frame))

    def _cam_send(self, frame: bytes) -> None:
        if self.camera.send(frame):
            self.ap.counters.camera_sent += 1
        else:
            self.ap.counters.camera_send_errors += 1

    def _release_camera_wall(self, now: int) -> int | None:
        """Real time: send queued frames that are due; return the next release time."""
        if self.lockstep or not self._cam_queue:
            return None
        while self._cam_queue and self._cam_queue[0][0] <= now:
            self._cam_send(self._cam_queue.popleft()[1])
        return self._cam_queue[0][0] if self._cam_queue else None

    # --- the loop -------------------------------------------------------------------------------
    def run(self) -> dict:
        ap = self.ap
        _set_timer_slack_ns(1000)
        mode = "lockstep" if self.lockstep else "real time"
        self._say(f"MAVLink {self.spec.direction}; system {ap.sysid} component {ap.compid}; {mode}"
                  + ("; signing on" if self.signing else ""))
        if self.camera is not None:
            self._say(f"camera {self.camera.spec.direction} at {ap.cfg.camera_rate_hz:g} Hz"
                      + (" with gap points" if ap.cfg.gap_points else ""))
        fds = self._fds()
        t0 = self._t_start = time.monotonic_ns()
        self._last_advance_ns = t0
        next_hb = t0
        next_tick: int | None = None if self.lockstep else t0 + PERIOD_NS
        self._flush()
        try:
            while not self._stop.is_set():
                now = time.monotonic_ns()
                if self.duration_ns is not None and now - t0 >= self.duration_ns:
                    break
                if ap.done:
                    break
                if now >= next_hb:
                    self._send_now([ap.heartbeat()])
                    next_hb += 1_000_000_000
                    if next_hb <= now:
                        next_hb = now + 1_000_000_000
                clocked = not self.lockstep or ap.free_running
                if clocked:
                    if next_tick is None:
                        next_tick = now + PERIOD_NS
                    if now >= next_tick:
                        self._period(next_tick)
                        next_tick += PERIOD_NS
                        now2 = time.monotonic_ns()
                        if now2 >= next_tick + PERIOD_NS:  # more than a period behind: skip, count
                            missed = (now2 - next_tick) // PERIOD_NS
                            ap.counters.deadline_misses += int(missed)
                            next_tick += missed * PERIOD_NS
                        continue
                else:
                    next_tick = None
                watchdog_at = None
                if self.lockstep and ap.awaiting_setpoints:
                    last = self._last_sp_wall_ns if self._last_sp_wall_ns is not None else now
                    self._last_sp_wall_ns = last
                    watchdog_at = last + ap.offboard_loss_timeout_us * 1000
                    if now >= watchdog_at:
                        ap.offboard_lost()
                        self._flush()
                        continue
                cam_at = self._release_camera_wall(now)
                wake = min(x for x in (next_hb, next_tick, watchdog_at, cam_at, now + 100_000_000) if x is not None)
                timeout = max(0, wake - time.monotonic_ns()) / 1e9
                try:
                    ready, _, _ = select.select(fds, [], [], timeout)
                except InterruptedError:
                    continue
                if ready:
                    budget_end = time.monotonic_ns() + self.DRAIN_BUDGET_NS
                    if next_tick is not None:
                        budget_end = min(budget_end, next_tick)
                    self._drain(budget_end)
                    if self.spec.scheme == "tcpin":
                        fds = self._fds()
            self._flush()
        finally:
            self._t_end = time.monotonic_ns()
            self.close()
        return self.summary()

    def close(self) -> None:
        if self.camera is not None:
            self.camera.close()
        try:
            self.conn.close()
        except OSError:
            pass

    def summary(self) -> dict:
        ap = self.ap
        t_end = self._t_end or time.monotonic_ns()
        wall_s = (t_end - (self._t_start or t_end)) / 1e9
        outcomes = _Counter(r["outcome"] for r in ap.results)
        n = len(ap.results)
        active_s = None
        if self._t_first_period is not None and self._t_last_period is not None:
            active_s = (self._t_last_period - self._t_first_period) / 1e9
        rate = (self.periods - 1) / active_s if active_s else None
        out = {
            "mode": "lockstep" if self.lockstep else "realtime",
            "episodes": n,
            "outcomes": dict(outcomes),
            "success_rate": round(outcomes.get("success", 0) / n, 4) if n else None,
            "wall_time_s": round(wall_s, 3),
            "sim_time_s": round(ap.sim_us * 1e-6, 3),
            "control_periods": self.periods,
            "control_periods_per_s": None if rate is None else round(rate, 1),
            "load_permille": int(round(1000 * self._work_ns / (t_end - self._t_start))) if self._t_start and t_end > self._t_start else 0,
            "counters": ap.counters.as_dict(),
            "camera": {"rate_hz": ap.cfg.camera_rate_hz if self.camera is not None else 0.0,
                       "frames": ap.counters.camera_frames, "sent": ap.counters.camera_sent,
                       "dropped": ap.counters.camera_dropped, "send_errors": ap.counters.camera_send_errors},
        }
        if not self.lockstep:
            out["realtime"] = {"period_jitter_us": _percentiles_us(self._period_err_ns),
                               "deadline_lateness_us": _percentiles_us(self._lateness_ns),
                               "deadline_misses": ap.counters.deadline_misses}
        return out


def result_line(result: dict) -> str:
    """One episode result as a JSON line."""
    return json.dumps(result, sort_keys=False)


__all__ = ["Autopilot", "AutopilotConfig", "AutopilotServer", "Counters", "Px4Mode", "STREAM_DEFAULT_HZ",
           "STREAM_IDS", "PARAM_RANGES", "episode_seed", "level_hold_command", "result_line", "ABORTED",
           "PERIOD_US"]
