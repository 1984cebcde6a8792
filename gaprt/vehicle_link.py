"""The runtime's MAVLink side: telemetry in, commands and setpoints out (I/O only, no policy).

:class:`VehicleLink` wraps a pymavlink connection opened by :func:`gaprt.link.open_mavlink`
(MAVLink 2, optionally signed). :meth:`VehicleLink.poll` drains it without blocking and
returns what arrived, in arrival order, as ``(kind, value)`` events, each stamped with its
``time.monotonic_ns()`` receive time:

==============  ================================================================================
``imu``         :class:`ImuSample` from HIGHRES_IMU (specific force, gyro; body FRD; time_usec)
``attitude``    :class:`AttitudeSample` from ATTITUDE_QUATERNION (w-x-y-z, body rates)
``velocity``    :class:`VelocityMeasurement` from ODOMETRY (velocity rotated to NED with the
                message's quaternion when child_frame_id is a body frame) or LOCAL_POSITION_NED
``heartbeat``   the autopilot's HEARTBEAT (armed flag and PX4 mode kept in ``armed``/``mode``)
``ack``         COMMAND_ACK: ``(command, result)``
``param``       PARAM_VALUE: ``(name, value)``
``text``        STATUSTEXT: ``(severity, text)``
``episode_end`` STATUSTEXT ``"Episode K: OUTCOME after N steps"`` (the simulated autopilot's
                outcome): :class:`EpisodeEnd`
==============  ================================================================================

Only messages from the target system are used; telemetry and heartbeats only from the
target component (the autopilot). Everything else is counted in ``counters``:
``other_system``, ``other_component``, ``bad_data`` (undecodable), ``unsigned_refused``
(signing on and the message unsigned or badly signed).
"""
from __future__ import annotations

import re
import time
from dataclasses import dataclass, field

import numpy as np

from .estimator import odometry_velocity_ned
from .link import LinkSpec, load_signing_key, local_port, mavlink_dialect, open_mavlink, parse_link
from .setpoint import attitude_target

mavlink = mavlink_dialect()

# PX4 custom modes: (main_mode, sub_mode)
PX4_MANUAL = (1, 0)
PX4_POSCTL = (3, 0)
PX4_AUTO_LOITER = (4, 3)
PX4_AUTO_LAND = (4, 6)
PX4_OFFBOARD = (6, 0)
_MODE_NAMES = {PX4_MANUAL: "MANUAL", (2, 0): "ALTCTL", PX4_POSCTL: "POSCTL", PX4_AUTO_LOITER: "AUTO.LOITER",
               PX4_AUTO_LAND: "AUTO.LAND", (4, 2): "AUTO.TAKEOFF", (4, 4): "AUTO.MISSION", (4, 5): "AUTO.RTL",
               PX4_OFFBOARD: "OFFBOARD", (7, 0): "STABILIZED", (8, 0): "RATTITUDE", (5, 0): "ACRO"}

EPISODE_TEXT = re.compile(r"^Episode (\d+): ([a-z_]+) after (\d+) steps")
BODY_FRAMES = {mavlink.MAV_FRAME_BODY_FRD, getattr(mavlink, "MAV_FRAME_BODY_NED", -1),
               getattr(mavlink, "MAV_FRAME_BODY_OFFSET_NED", -1)}
ODOM_VEL_COV_DIAG = (0, 6, 11)  # vx, vy, vz variances in ODOMETRY's 21-element upper triangle


def px4_main_sub(custom_mode: int) -> tuple[int, int]:
    """PX4's custom_mode packs ``main << 16 | sub << 24``."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    return (main, sub if main == 4 else 0)


def mode_name(mode: tuple[int, int] | None) -> str:
    if mode is None:
        return "unknown"
    return _MODE_NAMES.get(mode, f"{mode[0]}/{mode[1]}")


@dataclass
class ImuSample:
    t_us: int  # autopilot time
    accel_body: np.ndarray  # m/s^2 specific force, body FRD
    gyro_body: np.ndarray  # rad/s, body FRD
    recv_ns: int


@dataclass
class AttitudeSample:
    t_us: int
    q_wxyz: np.ndarray  # body -> world NED
    rates_body: np.ndarray  # rad/s FRD
    recv_ns: int


@dataclass
class VelocityMeasurement:
    t_us: int
    v_ned: np.ndarray  # m/s
    std_m_s: float | None  # from the message's covariance, None if not given
    reset_counter: int | None
    source: str  # "ODOMETRY" or "LOCAL_POSITION_NED"
    recv_ns: int


@dataclass
class EpisodeEnd:
    episode: int
    outcome: str
    steps: int
    recv_ns: int


@dataclass
class LinkCounters:
    messages: int = 0  # accepted messages
    other_system: int = 0
    other_component: int = 0
    bad_data: int = 0
    unsigned_refused: int = 0
    bad_values: int = 0  # telemetry with NaN/inf or an invalid quaternion, dropped
    odometry_frame_unknown: int = 0
    setpoints_sent: int = 0
    commands_sent: int = 0
    send_errors: int = 0

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class VehicleState:
    """The autopilot as the last heartbeat described it."""

    heartbeat_recv_ns: int | None = None
    armed: bool = False
    mode: tuple[int, int] | None = None
    system_status: int | None = None
    params: dict = field(default_factory=dict)
    sensors_health: int | None = None  # SYS_STATUS onboard_control_sensors_health
    sensors_enabled: int | None = None


class VehicleLink:
    """MAVLink I/O with one autopilot (see the module docstring)."""

    def __init__(self, conn, spec: LinkSpec | None = None, target_system: int = 1, target_component: int = 1,
                 signing: bool = False):
        self.conn = conn
        self.spec = spec
        self.target_system = int(target_system)
        self.target_component = int(target_component)
        self.signing = signing
        self.state = VehicleState()
        self.counters = LinkCounters()
        self._t0_ns = time.monotonic_ns()

    @classmethod
    def open(cls, link: str | LinkSpec, signing_key_file: str | None = None, target_system: int = 1,
             target_component: int = 1, source_system: int | None = None,
             source_component: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER) -> "VehicleLink":
        """Open ``link`` (gaprt.link forms; ``udp:HOST:PORT`` listens). As a companion
        computer does, it speaks as the vehicle's system id with component 191 unless told."""
        spec = parse_link(link) if isinstance(link, str) else link
        key = load_signing_key(signing_key_file) if signing_key_file else None
        conn = open_mavlink(spec, source_system if source_system is not None else target_system,
                            source_component, signing_key=key)
        return cls(conn, spec, target_system, target_component, signing=key is not None)

    # --- properties ------------------------------------------------------------------------
    @property
    def local_port(self) -> int | None:
        return local_port(self.conn)

    def fileno(self) -> int:
        return self.conn.fd if isinstance(getattr(self.conn, "fd", None), int) else self.conn.port.fileno()

    @property
    def in_offboard(self) -> bool:
        return self.state.mode == PX4_OFFBOARD

    # --- input -----------------------------------------------------------------------------
    def poll(self, max_messages: int = 10_000) -> list[tuple[str, object]]:
        """Drain the link (non-blocking); return the events in arrival order."""
        events: list[tuple[str, object]] = []
        for _ in range(max_messages):
            try:
                msg = self.conn.recv_msg()
            except OSError as exc:  # a socket error is an I/O failure: say so, do not hide it
                raise ConnectionError(f"MAVLink receive failed: {exc}") from exc
            if msg is None:
                break
            self._handle(msg, time.monotonic_ns(), events)
        return events

    def _handle(self, msg, now_ns: int, events: list) -> None:
        kind = msg.get_type()
        c = self.counters
        if kind == "BAD_DATA":
            if "signature" in str(getattr(msg, "reason", "")).lower():
                c.unsigned_refused += 1
            else:
                c.bad_data += 1
            return
        if msg.get_srcSystem() != self.target_system:
            c.other_system += 1
            return
        from_autopilot = msg.get_srcComponent() == self.target_component
        handler = self._handlers.get(kind)
        if handler is None:
            return
        if not from_autopilot and kind != "STATUSTEXT":
            c.other_component += 1
            return
        c.messages += 1
        handler(self, msg, now_ns, events)

    def _on_heartbeat(self, msg, now_ns, events) -> None:
        if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
            return  # a GCS or peripheral on the autopilot's component id: not the autopilot
        s = self.state
        s.heartbeat_recv_ns = now_ns
        s.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        s.mode = px4_main_sub(msg.custom_mode) if msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED else None
        s.system_status = msg.system_status
        events.append(("heartbeat", s))

    def _on_imu(self, msg, now_ns, events) -> None:
        acc = np.array([msg.xacc, msg.yacc, msg.zacc], dtype=np.float64)
        gyro = np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=np.float64)
        if not (np.all(np.isfinite(acc)) and np.all(np.isfinite(gyro))):
            self.counters.bad_values += 1
            return
        events.append(("imu", ImuSample(int(msg.time_usec), acc, gyro, now_ns)))

    def _on_attitude_quaternion(self, msg, now_ns, events) -> None:
        q = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=np.float64)
        n = float(np.sqrt(q @ q)) if np.all(np.isfinite(q)) else float("nan")
        rates = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=np.float64)
        if not (abs(n - 1.0) < 0.1 and np.all(np.isfinite(rates))):
            self.counters.bad_values += 1
            return
        events.append(("attitude", AttitudeSample(int(msg.time_boot_ms) * 1000, q / n, rates, now_ns)))

    def _on_odometry(self, msg, now_ns, events) -> None:
        v = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
        q = np.array(msg.q, dtype=np.float64)
        if not np.all(np.isfinite(v)):
            self.counters.bad_values += 1
            return
        if msg.child_frame_id in BODY_FRAMES:
            n = float(np.sqrt(q @ q)) if np.all(np.isfinite(q)) else 0.0
            if not abs(n - 1.0) < 0.1:
                self.counters.bad_values += 1
                return
            v = odometry_velocity_ned(q / n, v, child_frame_is_body=True)
        elif msg.child_frame_id not in (mavlink.MAV_FRAME_LOCAL_NED, getattr(mavlink, "MAV_FRAME_LOCAL_FRD", -1)):
            self.counters.odometry_frame_unknown += 1
            return
        cov = [msg.velocity_covariance[i] for i in ODOM_VEL_COV_DIAG]
        std = float(np.sqrt(max(cov))) if all(np.isfinite(cov)) and min(cov) >= 0 else None
        events.append(("velocity", VelocityMeasurement(int(msg.time_usec), v, std, int(msg.reset_counter),
                                                       "ODOMETRY", now_ns)))

    def _on_local_position(self, msg, now_ns, events) -> None:
        v = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
        if not np.all(np.isfinite(v)):
            self.counters.bad_values += 1
            return
        events.append(("velocity", VelocityMeasurement(int(msg.time_boot_ms) * 1000, v, None, None,
                                                       "LOCAL_POSITION_NED", now_ns)))

    def _on_sys_status(self, msg, now_ns, events) -> None:
        self.state.sensors_health = int(msg.onboard_control_sensors_health)
        self.state.sensors_enabled = int(msg.onboard_control_sensors_enabled)

    def _on_ack(self, msg, now_ns, events) -> None:
        events.append(("ack", (int(msg.command), int(msg.result))))

    def _on_param(self, msg, now_ns, events) -> None:
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode("ascii", "replace")
        name = name.rstrip("\x00")
        self.state.params[name] = float(msg.param_value)
        events.append(("param", (name, float(msg.param_value))))

    def _on_statustext(self, msg, now_ns, events) -> None:
        text = msg.text if isinstance(msg.text, str) else msg.text.decode("ascii", "replace")
        text = text.rstrip("\x00")
        events.append(("text", (int(msg.severity), text)))
        m = EPISODE_TEXT.match(text)
        if m and msg.get_srcComponent() == self.target_component:
            events.append(("episode_end", EpisodeEnd(int(m.group(1)), m.group(2), int(m.group(3)), now_ns)))

    _handlers = {
        "HEARTBEAT": _on_heartbeat,
        "HIGHRES_IMU": _on_imu,
        "ATTITUDE_QUATERNION": _on_attitude_quaternion,
        "ODOMETRY": _on_odometry,
        "LOCAL_POSITION_NED": _on_local_position,
        "SYS_STATUS": _on_sys_status,
        "COMMAND_ACK": _on_ack,
        "PARAM_VALUE": _on_param,
        "STATUSTEXT": _on_statustext,
    }

    # --- output ----------------------------------------------------------------------------
    def _time_boot_ms(self) -> int:
        return ((time.monotonic_ns() - self._t0_ns) // 1_000_000) & 0xFFFFFFFF

    def send_setpoint(self, command: np.ndarray, hover_thrust: float) -> int:
        """SET_ATTITUDE_TARGET (body rates + thrust) of a sanitised command; returns the
        monotonic time (ns) at which the datagram was handed to the kernel (stamped before
        the write, so a context switch to the receiver on return does not count)."""
        mask, q, p, qr, r, thrust = attitude_target(command, hover_thrust)
        mav = self.conn.mav
        msg = mav.set_attitude_target_encode(self._time_boot_ms(), self.target_system, self.target_component,
                                             mask, q, p, qr, r, thrust)
        buf = msg.pack(mav)  # what MAVLink.send does, with the hand-over to the kernel stamped
        t_ns = time.monotonic_ns()
        try:
            self.conn.write(buf)
        except OSError:
            self.counters.send_errors += 1
            return t_ns
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(buf)
        self.counters.setpoints_sent += 1
        return t_ns

    def command(self, command: int, *params: float) -> None:
        ps = [float(x) for x in params] + [0.0] * (7 - len(params))
        try:
            self.conn.mav.command_long_send(self.target_system, self.target_component, int(command), 0, *ps[:7])
            self.counters.commands_sent += 1
        except OSError:
            self.counters.send_errors += 1

    def arm(self, on: bool = True) -> None:
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if on else 0.0, 0.0)

    def set_mode(self, mode: tuple[int, int]) -> None:
        """DO_SET_MODE with a PX4 custom mode (main, sub)."""
        self.command(mavlink.MAV_CMD_DO_SET_MODE, float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                     float(mode[0]), float(mode[1]))

    def set_message_interval(self, msg_id: int, interval_us: int) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL for this link: ``interval_us`` > 0, -1 (stop the
        stream) or 0 (the autopilot's default). The answer comes back as an ``ack`` event."""
        self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), float(interval_us))

    def request_param(self, name: str) -> None:
        try:
            self.conn.mav.param_request_read_send(self.target_system, self.target_component,
                                                  name.encode("ascii"), -1)
        except OSError:
            self.counters.send_errors += 1

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass


CMD_ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
CMD_SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
CMD_LAND = mavlink.MAV_CMD_NAV_LAND
RESULT_ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
RESULT_IN_PROGRESS = mavlink.MAV_RESULT_IN_PROGRESS

__all__ = ["VehicleLink", "VehicleState", "ImuSample", "AttitudeSample", "VelocityMeasurement", "EpisodeEnd",
           "LinkCounters", "px4_main_sub", "mode_name", "PX4_OFFBOARD", "PX4_POSCTL", "PX4_AUTO_LOITER",
           "PX4_AUTO_LAND", "CMD_ARM", "CMD_SET_MODE", "CMD_LAND", "RESULT_ACCEPTED"]
