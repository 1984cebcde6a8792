"""`gaprt fly`: the deployment loop -- a gated start-up, the policy at a fixed rate, a failsafe.

The loop composes pure parts (as PX4's ``mc_rate_control`` module does): the policy
(:class:`gaprt.policy.OnnxPolicy`), the velocity estimator (:mod:`gaprt.estimator`), the
observation builder (:mod:`gaprt.observation`), the safety monitor and failsafe controller
(:mod:`gaprt.safety`) and the output sanitiser (:mod:`gaprt.setpoint`), with two I/O parts:
the MAVLink link (:mod:`gaprt.vehicle_link`) and the camera receiver
(:mod:`gaprt.camera_stream`). One tick is a short list of named steps::

    wait  -> ingest -> step (the phase's logic: a gate, the policy or the failsafe) -> send -> record

Phases (each transition is logged as an event and on stderr; every gate has a timeout):

============  ==================================================================================
connect       wait for the autopilot's HEARTBEAT (system ``target_system``, component 1)
params        read MPC_THR_HOVER with PARAM_REQUEST_READ (re-asked every 0.5 s)
health        stream neutral setpoints (hover thrust, zero rates) and wait for fresh HIGHRES_IMU,
              ATTITUDE_QUATERNION, a velocity estimate, and a valid, fresh camera frame (with
              gap points for a point policy); SYS_STATUS must not flag gyro/accelerometer
prime         keep streaming neutral setpoints for ``prime_s`` (>= ``prime_setpoints``), as PX4
              requires a > 2 Hz stream before OFFBOARD
arm           MAV_CMD_COMPONENT_ARM_DISARM, until the heartbeat says armed (ACK denial fails)
offboard      DO_SET_MODE OFFBOARD, until ACK accepted / heartbeat OFFBOARD
fly           the policy, every tick; the safety monitor may end it (-> failsafe)
failsafe      level the vehicle at hover thrust (attitude P controller) for ``failsafe_level_s``
handback      DO_SET_MODE AUTO.LOITER (then NAV_LAND) until the autopilot leaves OFFBOARD,
              still streaming the level command; then stop streaming
wait_end      the autopilot flies; wait for the episode's end (disarm / outcome STATUSTEXT)
wait_ready    between episodes: wait for the next start (disarmed, not OFFBOARD)
disarm        undo after a failed gate or a stop request on the ground: disarm
done / stopped / aborted   terminal (aborted = a gate failed or the link died)
============  ==================================================================================

MPC_THR_HOVER is read before the health gate (the brief's order has it after): against a
lockstep autopilot the sensors only advance with setpoints, and a neutral setpoint needs
the hover thrust. Streaming setpoints while disarmed is harmless on PX4.

The episode ends when the autopilot disarms, when the simulated autopilot's outcome
STATUSTEXT ("Episode K: OUTCOME after N steps") arrives, or when it leaves OFFBOARD by
itself (a pilot or its own failsafe took over: the runtime stops sending at once). The
recurrent state, the last action, the estimator and the safety monitor are reset for each
episode.

Timing. Real time: ticks on ``time.monotonic_ns()`` with absolute deadlines at the rate
(the model's control rate unless ``rate_hz``); while waiting the loop reads its sockets,
so every input is stamped when it arrives. The deadlines keep a fixed period; their phase
is held ``phase_margin_ms`` after the 95th percentile of the recent IMU arrival phases
(set at once when the sensors first pass the health gate, then followed by at most
0.25 ms per tick), so a tick follows the newest sample instead of waiting up to a period
for it. A tick that starts a period or more late skips the ticks it missed (counted as
deadline misses). In flight the camera sets the phase (``frame_trigger``): a new frame
ticks the loop as soon as the IMU sample of its instant (autopilot time) is in, before or
after it (2 ms at most), so a frame waits for nothing but the policy; the deadline, ``1 + frame_grace`` periods after
such a tick, is then the fallback that keeps the loop running when a frame is lost.
Lockstep (``lockstep=True``): a tick runs on each new HIGHRES_IMU sample
(as PX4's rate loop runs on gyro samples) -- the autopilot advances one period per
setpoint, so evaluation runs as fast as both sides allow, with the same code; durations
in flight (failsafe levelling, the flight time limit) count autopilot time, so they mean
the same in both modes.

Latency stamps (the flight log's ``lat_*`` columns): inputs are stamped when the loop reads
them from their socket (it reads while it waits), the setpoint when its datagram is handed
to the kernel.
"""
from __future__ import annotations

import math
import select
import sys
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Callable

import numpy as np

from .camera_stream import CameraFrame, CameraReceiver, FrameError
from .contract import CONTROL_RATE_HZ, HOVER_ACTION
from .estimator import EstimatorConfig, VelocityEstimator
from .flightlog import COL, FlightLog, percentiles_us
from .observation import ObservationBuilder, check_frame
from .safety import Fault, SafetyConfig, SafetyMonitor, TickHealth, level_hold_command
from .setpoint import NEUTRAL_COMMAND, check_hover_thrust, sanitize_command, twr_to_mavlink_thrust
from .vehicle_link import (
    CMD_ARM,
    CMD_LAND,
    CMD_SET_MODE,
    PX4_AUTO_LOITER,
    PX4_OFFBOARD,
    RESULT_ACCEPTED,
    EpisodeEnd,
    VehicleLink,
    mavlink,
    mode_name,
)


class Phase(str, Enum):
    CONNECT = "connect"
    PARAMS = "params"
    HEALTH = "health"
    PRIME = "prime"
    ARM = "arm"
    OFFBOARD = "offboard"
    FLY = "fly"
    FAILSAFE = "failsafe"
    HANDBACK = "handback"
    WAIT_END = "wait_end"
    WAIT_READY = "wait_ready"
    DISARM = "disarm"
    DONE = "done"
    STOPPED = "stopped"
    ABORTED = "aborted"

    @property
    def code(self) -> int:
        return _PHASE_LIST.index(self)


_PHASE_LIST = list(Phase)
TERMINAL = {Phase.DONE, Phase.STOPPED, Phase.ABORTED}
FLIGHT = {Phase.FLY, Phase.FAILSAFE, Phase.HANDBACK, Phase.WAIT_END}  # an episode is under way
PHASE_SLEW_NS = 250_000  # real time: the tick phase follows the IMU arrivals by at most this per tick
_SENSOR_BITS = mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL


@dataclass
class FlyConfig:
    """Settings of a flight (the CLI fills these)."""

    rate_hz: float | None = None  # loop rate; None: the model's control rate (50 Hz)
    episodes: int | None = 1  # stop after this many episodes; None: until stopped
    lockstep: bool = False  # tick on each new IMU sample (lockstep autopilot)
    connect_timeout_s: float = 10.0
    param_timeout_s: float = 3.0
    health_timeout_s: float = 5.0
    prime_s: float = 0.5  # neutral setpoint stream before arming, s (real time)
    prime_setpoints: int = 10  # ... and at least this many setpoints
    arm_timeout_s: float = 2.0
    offboard_timeout_s: float = 2.0
    command_retry_s: float = 0.5  # re-send an unanswered command after this long
    handback_timeout_s: float = 1.0  # per hand-back stage (LOITER, then LAND)
    episode_end_timeout_s: float = 20.0  # after a hand-back: wait this long for the episode's end
    ready_timeout_s: float = 10.0  # between episodes: wait this long for the next start
    disarm_timeout_s: float = 2.0
    stop_timeout_s: float = 4.0  # after a stop request: leave within this long, done or not
    max_flight_s: float = 30.0  # one flight longer than this is ended (level, hand back)
    phase_margin_ms: float = 1.0  # real time: tick this long after the IMU arrival phase
    frame_trigger: bool = True  # real time, in flight: tick as soon as a new camera frame arrives
    frame_grace: float = 0.25  # ... and after such a tick wait up to (1 + this) periods for the next
    duration_s: float | None = None  # stop after this much wall time (benchmarks)
    trim_streams: bool = True  # stop the streams the runtime does not read (UNUSED_STREAMS); restored at the end
    rt_priority: int | None = None  # run the loop under SCHED_FIFO at this priority (1-99; Linux, needs the right)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)


# Streams of PX4's onboard link that the runtime does not read. Each costs the loop a MAVLink
# decode per period (~20-80 µs in pymavlink), so with ``trim_streams`` the runtime asks the
# autopilot to stop them on this link at connect and to restore their defaults when it leaves.
UNUSED_STREAMS = {"ATTITUDE": mavlink.MAVLINK_MSG_ID_ATTITUDE,
                  "GLOBAL_POSITION_INT": mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                  "ATTITUDE_TARGET": mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET}
LOCAL_POSITION_NED = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED  # also stopped, once ODOMETRY is seen


class _Tick:
    """Scratch of the current tick (reused)."""

    __slots__ = ("start_ns", "deadline_ns", "late_ns", "skipped", "woke_on_imu", "action", "command", "flags",
                 "fault", "t_obs_in_ns", "t_obs_ns", "t_inf_ns", "sent_ns", "frame", "frame_first_use")

    def clear(self) -> None:
        self.start_ns = self.deadline_ns = self.late_ns = self.skipped = 0
        self.woke_on_imu = False
        self.action = self.command = self.frame = None
        self.flags = 0
        self.fault = None
        self.t_obs_in_ns = self.t_obs_ns = self.t_inf_ns = self.sent_ns = None
        self.frame_first_use = False


def _print_err(text: str) -> None:
    print(f"gaprt fly: {text}", file=sys.stderr, flush=True)


class Runtime:
    """The flight loop (see the module docstring). ``run()`` returns the summary dict."""

    def __init__(self, policy, link: VehicleLink, camera: CameraReceiver, config: FlyConfig | None = None,
                 flight_log: FlightLog | None = None, say: Callable[[str], None] | None = _print_err,
                 on_episode: Callable[[dict], None] | None = None,
                 watchdog: Callable[[], str | None] | None = None,
                 stop_when: Callable[["Runtime"], str | None] | None = None):
        self.policy = policy
        self.kind = policy.kind
        self.link = link
        self.camera = camera
        self.cfg = cfg = config or FlyConfig()
        self.rate_hz = float(cfg.rate_hz or policy.meta.get("control_rate_hz", CONTROL_RATE_HZ))
        if not (math.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 1000.0):
            raise ValueError(f"loop rate {self.rate_hz} Hz must be in 1..1000")
        if cfg.episodes is not None and cfg.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {cfg.episodes}")
        self.period_ns = int(round(1e9 / self.rate_hz))
        self.say = say or (lambda text: None)
        self.on_episode = on_episode
        self.watchdog = watchdog  # returns why the run cannot go on (e.g. the autopilot process died)
        self.stop_when = stop_when  # returns why the run should end now (e.g. a benchmark's time is up)
        self.estimator = VelocityEstimator(cfg.estimator)
        self.safety = SafetyMonitor(cfg.safety)
        self.obs = ObservationBuilder(self.kind)
        self.log = flight_log if flight_log is not None else FlightLog()
        self.log.meta.update({"model": getattr(policy, "path", "?"), "kind": self.kind, "rate_hz": self.rate_hz,
                              "mode": "lockstep" if cfg.lockstep else "realtime",
                              "phases": [p.value for p in _PHASE_LIST], "faults": ["none"] + [f.value for f in Fault],
                              "mavlink": getattr(link.spec, "text", None), "camera": camera.spec.text,
                              "target_system": link.target_system})
        # telemetry and inputs
        self.imu = None
        self.att = None
        self.frame: CameraFrame | None = None  # newest valid frame
        self.frame_errors = 0
        self.last_frame_error = ""
        self._frame_summary = (None, (math.nan,) * 5)
        self._odom_recv_ns: int | None = None
        self._imu_arrivals: deque[int] = deque(maxlen=32)
        self.hover_thrust: float | None = None
        self.last_action = HOVER_ACTION.copy()
        self._last_used_seq: int | None = None
        self._last_frame_tick_ns = 0  # start of the last frame-triggered tick
        # phase machine
        self.phase = Phase.CONNECT
        self._phase_t0_ns = 0
        self._phase_sends = 0
        self._cmd_sent_ns: int | None = None
        self._acks: dict[int, int] = {}
        self._trimmed: set[int] = set()  # streams this run stopped (restored at the end)
        self._handback_stage = ""
        self._failsafe_cause: str | None = None
        self._failsafe_fault: Fault | None = None
        self._failsafe_t0_us: int | None = None
        self._flight_t0_us: int | None = None
        self._flight_t0_ns = 0
        self.first_flight_ns: int | None = None
        self._flight_ticks = 0
        self._arm_sent = False
        self._stop_reason: str | None = None
        self._stop_at_ns: int | None = None
        self.fail_reason: str | None = None
        # episodes and statistics
        self.episode = 0
        self.results: list[dict] = []
        self.faults: Counter = Counter()
        self.ticks = 0
        self.skipped = 0
        self._overran_prev = False
        self.next_deadline_ns: int | None = None
        self._woke = False
        self._woke_imu = False
        self._phase_cmds = 0
        self._offboard_seen = False
        self._hb_prev: tuple | None = None
        self._t = _Tick()
        self._t.clear()
        self._fds = [link.fileno(), camera.fileno()]
        self.t_start_ns = time.monotonic_ns()

    # --- run ---------------------------------------------------------------------------------
    def run(self) -> dict:
        """Run until done; start-up objects are frozen out of the garbage collector meanwhile,
        so no long collection pauses land inside the control loop."""
        import gc

        gc.collect()
        gc.freeze()
        restore = self._enter_realtime()
        try:
            return self._run()
        finally:
            gc.unfreeze()
            if restore is not None:
                restore()

    def _enter_realtime(self):
        """With ``rt_priority``: SCHED_FIFO for this thread, as a flight stack runs its rate loop,
        so other work on the companion computer cannot delay a tick. Returns the undo, or None.
        Refused (no permission, no such policy): logged, and the loop runs as it is."""
        prio = self.cfg.rt_priority
        if prio is None:
            return None
        import os

        try:
            before = os.sched_getscheduler(0), os.sched_getparam(0)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(prio)))
        except (AttributeError, OSError, ValueError) as exc:
            self._event("realtime", f"SCHED_FIFO priority {prio} refused ({exc}); running at normal priority")
            return None
        self._event("realtime", f"SCHED_FIFO priority {prio}")
        return lambda: os.sched_setscheduler(0, before[0], before[1])

    def _run(self) -> dict:
        self.t_start_ns = time.monotonic_ns()
        mode = "lockstep (a tick per IMU sample)" if self.cfg.lockstep else f"real time at {self.rate_hz:g} Hz"
        self._event("start", f"{self.kind} policy {getattr(self.policy, 'path', '?')}; MAVLink "
                             f"{getattr(self.link.spec, 'direction', '?')}; "
                             f"camera {self.camera.spec.direction}; {mode}")
        self._enter(Phase.CONNECT, f"waiting for a heartbeat from system {self.link.target_system}")
        interrupts = 0
        while self.phase not in TERMINAL:
            try:
                self.tick()
            except KeyboardInterrupt:
                interrupts += 1
                if interrupts > 1:
                    self._event("stop", "second interrupt: leaving without finishing the hand-back")
                    self.phase = Phase.STOPPED
                    break
                self.request_stop("interrupted (Ctrl-C)")
            except ConnectionError as exc:
                self._fail(str(exc))
                if self.phase not in TERMINAL:  # the link is gone: nothing to undo over it
                    self.phase = Phase.ABORTED
            if self._stop_at_ns is not None and time.monotonic_ns() > self._stop_at_ns and self.phase not in TERMINAL:
                self._event("stop", f"stop not completed within {self.cfg.stop_timeout_s:g} s in phase "
                                    f"{self.phase.value}; leaving")
                self.phase = Phase.ABORTED if self.fail_reason else Phase.STOPPED
        for mid in sorted(self._trimmed):  # leave the link as we found it (a dead link: harmless)
            self.link.set_message_interval(mid, 0)
        return self.summary()

    def _trim(self, msg_id: int) -> None:
        self.link.set_message_interval(msg_id, -1)
        self._trimmed.add(msg_id)

    def request_stop(self, reason: str) -> None:
        """Finish safely (hand back if flying, disarm if armed on the ground) and end the run."""
        if self._stop_reason is None:
            self._stop_reason = reason
            self._stop_at_ns = time.monotonic_ns() + int(self.cfg.stop_timeout_s * 1e9)
            self._event("stop", reason)

    # --- one tick ------------------------------------------------------------------------------
    def tick(self) -> None:
        t = self._t
        t.clear()
        self._wait()
        t.start_ns = now = time.monotonic_ns()
        self._ingest()
        self._checks(now)
        if self.phase in TERMINAL:
            return
        command = self._step()
        if command is not None:
            self._send(command)
        self._record(self.phase)  # the phase that produced this tick's output
        self.ticks += 1

    # step 1: wait --------------------------------------------------------------------------------
    def _wait(self) -> None:
        if self.cfg.lockstep:
            self._wait_sample()
        else:
            self._wait_deadline()

    def _select(self, timeout_s: float) -> bool:
        try:
            ready, _, _ = select.select(self._fds, [], [], max(0.0, timeout_s))
        except InterruptedError:
            return False
        return bool(ready)

    FRAME_IMU_WAIT_NS = 2_000_000  # after a new frame, wait this long at most for its IMU sample

    def _frame_tick_at(self) -> int | None:
        """Frame trigger: when to tick for a camera frame the policy has not seen yet (at
        least half a period after the last frame-triggered tick; a deadline tick, such as
        the fallback for a late frame, does not hold a fresh frame back): at once if the IMU
        sample of the frame's instant (autopilot time, ``imu.t_us >= frame.time_usec``) has
        arrived, before or after the frame; else when that sample is ``FRAME_IMU_WAIT_NS``
        overdue. None: no such frame."""
        f = self.frame
        if f is None or f.seq == self._last_used_seq:
            return None
        earliest = self._last_frame_tick_ns + self.period_ns // 2
        if self.imu is not None and self.imu.t_us >= f.time_usec:
            return earliest
        return max(earliest, f.recv_ns + self.FRAME_IMU_WAIT_NS)

    def _wait_deadline(self) -> None:
        t = self._t
        trigger = self.cfg.frame_trigger and self.phase is Phase.FLY
        if self.next_deadline_ns is None:
            self.next_deadline_ns = time.monotonic_ns() + self.period_ns
        elif not trigger:
            self._align_deadlines(slew_ns=PHASE_SLEW_NS)
        d = self.next_deadline_ns
        on_frame = False
        while True:
            now = time.monotonic_ns()
            until = d
            if trigger:
                at = self._frame_tick_at()
                if at is not None and now >= at:
                    on_frame = True
                    break
                if at is not None:
                    until = min(d, at)
            if now >= d:
                break
            if self._select((until - now) / 1e9):
                self._ingest()
        start = time.monotonic_ns()
        if on_frame:  # the frame sets the phase; the deadline becomes the fallback for a lost frame
            self._last_frame_tick_ns = start
            self.next_deadline_ns = start + int(self.period_ns * (1.0 + self.cfg.frame_grace))
            t.deadline_ns, t.late_ns, t.skipped = start, 0, 0
            return
        nxt = d + self.period_ns
        skipped = 0
        if start >= nxt:
            skipped = (start - nxt) // self.period_ns + 1
            nxt += skipped * self.period_ns
        self.next_deadline_ns = nxt
        self.skipped += skipped
        t.deadline_ns, t.late_ns, t.skipped = d, start - d, int(skipped)

    def _wait_sample(self) -> None:
        """Lockstep: until a new IMU sample (or a command answer) arrives, or a timeout."""
        t = self._t
        timeout_ms = self.cfg.safety.imu_timeout_ms if self.phase is Phase.FLY else 1e3 / self.rate_hz
        end = time.monotonic_ns() + int(timeout_ms * 1e6)
        self._woke = False
        self._woke_imu = False
        while not self._woke:
            now = time.monotonic_ns()
            if now >= end:
                break
            if self._select((end - now) / 1e9):
                self._ingest()
        t.woke_on_imu = self._woke_imu

    # step 2: ingest ------------------------------------------------------------------------------
    def _ingest(self) -> None:
        # the camera first: inputs are stamped when read; a lockstep autopilot sends a period's
        # frame before its IMU sample (the sample ends the period), so this keeps the stamps in order
        frame = self.camera.poll()
        if frame is not None:
            try:
                check_frame(frame, self.kind)
            except FrameError as exc:
                self.frame_errors += 1
                if str(exc) != self.last_frame_error:
                    self._event("frame_error", str(exc))
                self.last_frame_error = str(exc)
            else:
                self.frame = frame
        for kind, value in self.link.poll():
            if kind == "imu":
                self._on_imu(value)
            elif kind == "attitude":
                self.att = value
            elif kind == "velocity":
                self._on_velocity(value)
            elif kind == "heartbeat":
                self._on_heartbeat(value)
            elif kind == "ack":
                cmd, result = value
                self._acks[cmd] = result
                self._woke = True
                self._event("ack", f"{_command_name(cmd)}: {_result_name(result)}")
            elif kind == "text":
                self._event("statustext", value[1])
            elif kind == "episode_end":
                self._on_episode_end(value)

    def _on_imu(self, s) -> None:
        self.imu = s
        self._imu_arrivals.append(s.recv_ns)
        if self.att is not None:
            self.estimator.imu(s.t_us, s.accel_body, self.att.q_wxyz)
        self._woke = True
        self._woke_imu = True

    def _on_velocity(self, m) -> None:
        if m.source == "ODOMETRY":
            self._odom_recv_ns = m.recv_ns
            if self.cfg.trim_streams and LOCAL_POSITION_NED not in self._trimmed:
                self._trim(LOCAL_POSITION_NED)  # the same estimate again: not needed while ODOMETRY flows
        elif self._odom_recv_ns is not None and m.recv_ns - self._odom_recv_ns < 500_000_000:
            return  # ODOMETRY is flowing: do not count the same estimate twice
        self.estimator.velocity(m.t_us, m.v_ned, m.std_m_s, m.reset_counter)

    def _on_heartbeat(self, s) -> None:
        self._woke = True
        prev = self._hb_prev
        cur = (s.armed, s.mode)
        if prev != cur:
            self._event("heartbeat", f"{'armed' if s.armed else 'disarmed'}, {mode_name(s.mode)}")
            self._hb_prev = cur
            if prev is not None and self.phase in FLIGHT and prev[0] and not s.armed:
                self._episode_over("disarmed", None, None)
        if self.phase in FLIGHT and s.mode == PX4_OFFBOARD:
            self._offboard_seen = True

    def _on_episode_end(self, e: EpisodeEnd) -> None:
        self._woke = True
        if self.phase in FLIGHT:
            self._episode_over(e.outcome, e.steps, e.episode)
        else:
            self._event("statustext", f"episode {e.episode} ended ({e.outcome}) while {self.phase.value}")

    def _episode_over(self, outcome: str, steps: int | None, bridge_episode: int | None) -> None:
        now = time.monotonic_ns()
        result = {"episode": self.episode, "outcome": outcome, "steps": steps, "autopilot_episode": bridge_episode,
                  "flight_ticks": self._flight_ticks, "flight_s": round((now - self._flight_t0_ns) / 1e9, 3),
                  "failsafe": self._failsafe_cause}
        self.results.append(result)
        self._event("outcome", f"{outcome}" + (f" after {steps} steps" if steps is not None else ""))
        if self.on_episode is not None:
            self.on_episode(dict(result))
        self.episode += 1
        # per-episode state
        self.policy.reset(1)
        self.last_action = HOVER_ACTION.copy()
        self.estimator.reset()
        self.safety.reset()
        self.frame = None  # frames from now on show the next start
        self._failsafe_cause = None
        self._failsafe_fault = None
        if self._stop_reason is not None:
            self._enter(Phase.STOPPED, self._stop_reason)
        elif self.cfg.episodes is not None and self.episode >= self.cfg.episodes:
            self._enter(Phase.DONE, f"{self.episode} episode(s) flown")
        else:
            self._enter(Phase.WAIT_READY, "waiting for the next start")

    def _checks(self, now: int) -> None:
        if self.cfg.duration_s is not None and now - self.t_start_ns > self.cfg.duration_s * 1e9:
            self.request_stop(f"duration of {self.cfg.duration_s:g} s reached")
        if self.stop_when is not None and self._stop_reason is None:
            why = self.stop_when(self)
            if why:
                self.request_stop(why)
        if self.watchdog is not None and self.fail_reason is None and self.phase not in TERMINAL:
            why = self.watchdog()
            if why:
                self._fail(why)
                if self.phase not in TERMINAL:
                    self.phase = Phase.ABORTED
        if LOCAL_POSITION_NED in self._trimmed and now - (self._odom_recv_ns or 0) > 500_000_000:
            self.link.set_message_interval(LOCAL_POSITION_NED, 0)  # ODOMETRY stopped: the fallback back on
            self._trimmed.discard(LOCAL_POSITION_NED)
            self._event("streams", "no ODOMETRY for 0.5 s: LOCAL_POSITION_NED restored")

    # step 3: the phase's logic ----------------------------------------------------------------------
    def _step(self) -> np.ndarray | None:
        if self._stop_reason is not None:
            cmd = self._step_stop()
            if cmd is not False:
                return cmd
        return self._steps[self.phase](self)

    def _step_stop(self):
        """A stop request: returns a command, None, or False (the phase goes on as usual)."""
        ph = self.phase
        if ph is Phase.FLY:
            return self._enter_failsafe(None, f"stop: {self._stop_reason}")
        if ph in (Phase.FAILSAFE, Phase.HANDBACK, Phase.DISARM):
            return False
        if ph in (Phase.ARM, Phase.OFFBOARD, Phase.PRIME, Phase.HEALTH, Phase.WAIT_READY) and \
                (self._arm_sent or self.link.state.armed):
            self._enter(Phase.DISARM, self._stop_reason)
            return False
        self._enter(Phase.STOPPED, self._stop_reason)
        return None

    def _elapsed_s(self) -> float:
        return (self._t.start_ns - self._phase_t0_ns) / 1e9

    def _step_connect(self):
        if self.link.state.heartbeat_recv_ns is not None:
            if self.cfg.trim_streams:
                for mid in UNUSED_STREAMS.values():
                    self._trim(mid)
            self.link.request_param("MPC_THR_HOVER")
            self._cmd_sent_ns = self._t.start_ns
            s = self.link.state
            self._enter(Phase.PARAMS, f"heartbeat from system {self.link.target_system} "
                                      f"({'armed' if s.armed else 'disarmed'}, {mode_name(s.mode)})")
        elif self._elapsed_s() > self.cfg.connect_timeout_s:
            c = self.link.counters
            hint = ""
            if c.unsigned_refused:
                hint = (f"; {c.unsigned_refused} unsigned/badly signed messages refused "
                        "(is the autopilot signing with this key?)")
            elif c.other_system:
                hint = f"; {c.other_system} messages from other system ids ignored (wrong --target-system?)"
            elif c.bad_data:
                hint = f"; {c.bad_data} undecodable datagrams"
            self._fail(f"no heartbeat from system {self.link.target_system} within "
                       f"{self.cfg.connect_timeout_s:g} s on {getattr(self.link.spec, 'direction', '?')}{hint}")
        return None

    def _step_params(self):
        value = self.link.state.params.get("MPC_THR_HOVER")
        if value is not None:
            try:
                self.hover_thrust = check_hover_thrust(value)
            except ValueError as exc:
                self._fail(str(exc))
                return None
            self.log.meta["hover_thrust"] = self.hover_thrust
            self._enter(Phase.HEALTH, f"MPC_THR_HOVER = {self.hover_thrust:.4f}")
            return NEUTRAL_COMMAND
        if self._elapsed_s() > self.cfg.param_timeout_s:
            self._fail(f"no answer to PARAM_REQUEST_READ MPC_THR_HOVER within {self.cfg.param_timeout_s:g} s")
        elif self._since_cmd_s() > self.cfg.command_retry_s:
            self.link.request_param("MPC_THR_HOVER")
            self._cmd_sent_ns = self._t.start_ns
        return None

    def _sensor_problem(self) -> str | None:
        now = self._t.start_ns
        lim_ns = self.cfg.safety.imu_timeout_ms * 1e6
        if self.imu is None or now - self.imu.recv_ns > lim_ns:
            return "no fresh HIGHRES_IMU"
        if self.att is None or now - self.att.recv_ns > lim_ns:
            return "no fresh ATTITUDE_QUATERNION"
        s = self.link.state
        if s.sensors_health is not None and s.sensors_enabled is not None:
            bad = s.sensors_enabled & ~s.sensors_health & _SENSOR_BITS
            if bad:
                return f"SYS_STATUS reports unhealthy sensors (0x{bad:x})"
        if not self.estimator.ready:
            return "no velocity estimate yet (no ODOMETRY / LOCAL_POSITION_NED)"
        if self.frame is None:
            why = f"no valid camera frame on {self.camera.spec.text} ({self.camera.frames} received"
            if self.frame_errors:
                why += f", {self.frame_errors} refused: {self.last_frame_error}"
            if self.camera.errors:
                why += f", {self.camera.errors} undecodable: {self.camera.last_error}"
            return why + ")"
        age = self._frame_age_us()
        if age is None or age / 1e3 > self.cfg.safety.camera_max_age_ms:
            return f"camera frame {age / 1e3 if age is not None else float('nan'):.0f} ms old"
        return None

    def _step_health(self):
        why = self._sensor_problem()
        if why is None:
            self._enter(Phase.PRIME, "IMU, attitude, velocity estimate and camera fresh")
            if not self.cfg.lockstep:
                self._align_deadlines()
        elif self._elapsed_s() > self.cfg.health_timeout_s:
            self._fail(f"sensors not ready within {self.cfg.health_timeout_s:g} s: {why}")
            return None
        return NEUTRAL_COMMAND

    def _step_prime(self):
        why = self._sensor_problem()
        if why is not None:
            self._enter(Phase.HEALTH, why)
        elif self._phase_sends >= self.cfg.prime_setpoints and \
                (self.cfg.lockstep or self._elapsed_s() >= self.cfg.prime_s):
            self._acks.pop(CMD_ARM, None)
            self.link.arm(True)
            self._arm_sent = True
            self._cmd_sent_ns = self._t.start_ns
            self._enter(Phase.ARM, f"{self._phase_sends} neutral setpoints streamed")
        return NEUTRAL_COMMAND

    def _step_arm(self):
        ack = self._acks.get(CMD_ARM)
        if self.link.state.armed or ack == RESULT_ACCEPTED:
            self._acks.pop(CMD_SET_MODE, None)
            self.link.set_mode(PX4_OFFBOARD)
            self._cmd_sent_ns = self._t.start_ns
            self._enter(Phase.OFFBOARD, "armed")
            return None if self.cfg.lockstep else NEUTRAL_COMMAND
        if ack is not None and ack != mavlink.MAV_RESULT_IN_PROGRESS:
            self._fail(f"arming refused ({_result_name(ack)})")
            return None
        if self._elapsed_s() > self.cfg.arm_timeout_s:
            self._fail(f"not armed within {self.cfg.arm_timeout_s:g} s")
            return None
        if self._since_cmd_s() > self.cfg.command_retry_s:
            self.link.arm(True)
            self._cmd_sent_ns = self._t.start_ns
        return NEUTRAL_COMMAND

    def _step_offboard(self):
        ack = self._acks.get(CMD_SET_MODE)
        if ack == RESULT_ACCEPTED or (self.link.in_offboard and self.link.state.armed):
            self._start_flight()
            return self._step_fly()
        if ack is not None and ack != mavlink.MAV_RESULT_IN_PROGRESS:
            self._fail(f"OFFBOARD refused ({_result_name(ack)})")
            return None
        if self._elapsed_s() > self.cfg.offboard_timeout_s:
            self._fail(f"OFFBOARD not confirmed within {self.cfg.offboard_timeout_s:g} s")
            return None
        if self._since_cmd_s() > self.cfg.command_retry_s:
            self.link.set_mode(PX4_OFFBOARD)
            self._cmd_sent_ns = self._t.start_ns
            return NEUTRAL_COMMAND  # lockstep: keep the stream alive before asking again
        # lockstep: no setpoint while the mode changes, so the first period flown is the policy's
        return None if self.cfg.lockstep else NEUTRAL_COMMAND

    def _start_flight(self) -> None:
        self.policy.reset(1)
        self.last_action = HOVER_ACTION.copy()
        self.safety.reset()
        self._flight_t0_ns = self._t.start_ns
        self._flight_t0_us = None if self.imu is None else self.imu.t_us
        if self.first_flight_ns is None:
            self.first_flight_ns = self._t.start_ns
        self._flight_ticks = 0
        self._arm_sent = False
        self._overran_prev = False
        self._offboard_seen = self.link.in_offboard
        self._enter(Phase.FLY, f"OFFBOARD; episode {self.episode}")

    def _frame_age_us(self) -> float | None:
        f, imu = self.frame, self.imu
        if f is None or imu is None:
            return None
        now_sensor_us = imu.t_us
        if not self.cfg.lockstep:
            now_sensor_us += (time.monotonic_ns() - imu.recv_ns) / 1e3
        return float(now_sensor_us - f.time_usec)

    def _step_fly(self):
        t = self._t
        s = self.link.state
        flight_s = (t.start_ns - self._flight_t0_ns) / 1e9
        if (self._offboard_seen and s.mode != PX4_OFFBOARD) or \
                (not self._offboard_seen and flight_s > self.cfg.offboard_timeout_s):
            self._event("handback", f"the autopilot left OFFBOARD ({mode_name(s.mode)}): it has control")
            self._enter(Phase.WAIT_END, "the autopilot took over")
            return None
        flown_s = flight_s
        if self.imu is not None and self._flight_t0_us is not None:
            flown_s = (self.imu.t_us - self._flight_t0_us) / 1e6
        if flown_s > self.cfg.max_flight_s:  # autopilot time: the same limit in lockstep
            return self._enter_failsafe(None, f"flight time limit {self.cfg.max_flight_s:g} s")
        if self.cfg.lockstep and not t.woke_on_imu and self._flight_ticks > 0:
            # no new sample: wait for one unless the last is too old (the monitor says so)
            if self.imu is not None and t.start_ns - self.imu.recv_ns <= self.cfg.safety.imu_timeout_ms * 1e6:
                return None
        frame_age = self._frame_age_us()
        health = TickHealth(now_ns=t.start_ns, imu_recv_ns=None if self.imu is None else self.imu.recv_ns,
                            heartbeat_recv_ns=s.heartbeat_recv_ns, frame_age_us=frame_age, late_ns=t.late_ns,
                            missed_deadline=self._overran_prev or t.skipped > 0,
                            estimator_ready=self.estimator.ready and self.att is not None)
        fault, why = self.safety.check(health)
        if fault is not None:
            return self._enter_failsafe(fault, why)
        q = self.att.q_wxyz
        v_body = self.estimator.velocity_body(q)
        frame = self.frame
        t.t_obs_in_ns = max(self.imu.recv_ns, frame.recv_ns, self.att.recv_ns)
        obs = self.obs.build(q, v_body, self.imu.accel_body, self.last_action, frame)
        t.t_obs_ns = time.monotonic_ns()
        t.frame = frame
        try:
            action, command = self.policy(obs)
            action = np.asarray(action, dtype=np.float64).reshape(-1)[:4]
            command = np.asarray(command, dtype=np.float64).reshape(-1)[:4]
            if action.shape != (4,) or command.shape != (4,) or not (np.all(np.isfinite(action))
                                                                    and np.all(np.isfinite(command))):
                raise ValueError(f"non-finite or mis-shaped output: action {action.tolist()}, "
                                 f"command {command.tolist()}")
        except Exception as exc:  # any inference failure is a fault, handled by the failsafe
            t.t_inf_ns = time.monotonic_ns()
            return self._enter_failsafe(Fault.INFERENCE, f"policy failed: {type(exc).__name__}: {exc}")
        t.t_inf_ns = time.monotonic_ns()
        t.action = action
        self.last_action = np.clip(action, -1.0, 1.0)
        self._flight_ticks += 1
        if frame.seq != self._last_used_seq:
            t.frame_first_use = True
            self._last_used_seq = frame.seq
        return command

    def _enter_failsafe(self, fault: Fault | None, why: str):
        self._t.fault = fault
        if fault is not None:
            self.faults[fault.value] += 1
            self._event("fault", f"{fault.value}: {why}")
        self._failsafe_cause = f"{fault.value}: {why}" if fault is not None else why
        self._failsafe_fault = fault
        self._failsafe_t0_us = None if self.imu is None else self.imu.t_us
        self._enter(Phase.FAILSAFE, self._failsafe_cause)
        return self._step_failsafe()

    def _level_command(self) -> np.ndarray:
        if self.att is None:
            return NEUTRAL_COMMAND
        return level_hold_command(self.att.q_wxyz, self.cfg.safety)

    def _failsafe_elapsed_s(self) -> float:
        """Time in the failsafe: autopilot time (so lockstep levels as long as real time does),
        or wall time once the IMU has gone silent."""
        wall = self._elapsed_s()
        imu = self.imu
        if imu is None or self._failsafe_t0_us is None or \
                self._t.start_ns - imu.recv_ns > self.cfg.safety.imu_timeout_ms * 1e6:
            return wall
        return (imu.t_us - self._failsafe_t0_us) / 1e6

    def _step_failsafe(self):
        if self._failsafe_elapsed_s() >= self.cfg.safety.failsafe_level_s:
            self._acks.pop(CMD_SET_MODE, None)
            self.link.set_mode(PX4_AUTO_LOITER)
            self._handback_stage = "loiter"
            self._cmd_sent_ns = self._t.start_ns
            self._enter(Phase.HANDBACK, "asking the autopilot for AUTO.LOITER")
        return self._level_command()

    def _step_handback(self):
        s = self.link.state
        if not s.armed or s.mode != PX4_OFFBOARD:
            return self._handed_back(f"the autopilot has control ({'armed' if s.armed else 'disarmed'}, "
                                     f"{mode_name(s.mode)})")
        ack = self._acks.get(CMD_SET_MODE if self._handback_stage == "loiter" else CMD_LAND)
        denied = ack is not None and ack not in (RESULT_ACCEPTED, mavlink.MAV_RESULT_IN_PROGRESS)
        if denied or self._since_cmd_s() > self.cfg.handback_timeout_s:
            if self._handback_stage == "loiter":
                self._acks.pop(CMD_LAND, None)
                self.link.command(CMD_LAND)
                self._handback_stage = "land"
                self._cmd_sent_ns = self._t.start_ns
                self._event("handback", "AUTO.LOITER " + ("refused" if denied else "not confirmed") + "; NAV_LAND")
            else:
                return self._handed_back("no hand-back confirmed: stopped streaming, the autopilot's "
                                         "offboard-loss failsafe takes over")
        return self._level_command()

    def _handed_back(self, why: str):
        if self._failsafe_fault is Fault.HEARTBEAT_LOST:
            self._fail(f"link lost ({why})")
            self.phase = Phase.ABORTED
        elif self._stop_reason is not None:
            self._enter(Phase.STOPPED, f"{why}; {self._stop_reason}")
        else:
            self._enter(Phase.WAIT_END, why)
        return None

    def _step_wait_end(self):
        hb = self.link.state.heartbeat_recv_ns
        if hb is None or self._t.start_ns - hb > self.cfg.safety.heartbeat_timeout_ms * 1e6:
            self._fail("link lost: no heartbeat while waiting for the episode's end")
            self.phase = Phase.ABORTED
        elif self._elapsed_s() > self.cfg.episode_end_timeout_s:
            self._fail(f"the episode did not end within {self.cfg.episode_end_timeout_s:g} s of the hand-back "
                       "(the vehicle is the autopilot's)")
            self.phase = Phase.ABORTED
        return None

    def _step_wait_ready(self):
        s = self.link.state
        if not s.armed and s.mode != PX4_OFFBOARD:
            self._enter(Phase.HEALTH, f"ready for episode {self.episode}")
        elif self._elapsed_s() > self.cfg.ready_timeout_s:
            self._fail(f"the next episode did not become ready within {self.cfg.ready_timeout_s:g} s")
            return None
        return NEUTRAL_COMMAND

    def _step_disarm(self):
        s = self.link.state
        if self._phase_cmds > 0 and (self._acks.get(CMD_ARM) == RESULT_ACCEPTED or (
                not s.armed and s.heartbeat_recv_ns is not None and s.heartbeat_recv_ns > self._phase_t0_ns)):
            self._arm_sent = False
            end = Phase.ABORTED if self.fail_reason else Phase.STOPPED
            self._enter(end, "disarmed")
            return None
        if self._phase_cmds == 0 or self._since_cmd_s() > self.cfg.command_retry_s:
            self._acks.pop(CMD_ARM, None)
            self.link.arm(False)
            self._phase_cmds += 1
            self._cmd_sent_ns = self._t.start_ns
        if self._elapsed_s() > self.cfg.disarm_timeout_s:
            self._event("disarm", f"disarm not confirmed within {self.cfg.disarm_timeout_s:g} s")
            self.phase = Phase.ABORTED if self.fail_reason else Phase.STOPPED
        return None

    _steps = {
        Phase.CONNECT: _step_connect, Phase.PARAMS: _step_params, Phase.HEALTH: _step_health,
        Phase.PRIME: _step_prime, Phase.ARM: _step_arm, Phase.OFFBOARD: _step_offboard, Phase.FLY: _step_fly,
        Phase.FAILSAFE: _step_failsafe, Phase.HANDBACK: _step_handback, Phase.WAIT_END: _step_wait_end,
        Phase.WAIT_READY: _step_wait_ready, Phase.DISARM: _step_disarm,
    }

    def _since_cmd_s(self) -> float:
        return math.inf if self._cmd_sent_ns is None else (self._t.start_ns - self._cmd_sent_ns) / 1e9

    def _fail(self, reason: str) -> None:
        """A gate failed: log it, undo (disarm if armed on the ground), end the run as aborted."""
        if self.fail_reason is None:
            self.fail_reason = reason
        self._event("fail", reason)
        if self.phase in FLIGHT:
            self._stop_reason = self._stop_reason or reason
            if self._stop_at_ns is None:
                self._stop_at_ns = time.monotonic_ns() + int(self.cfg.stop_timeout_s * 1e9)
            return
        if self._arm_sent or self.link.state.armed:
            self._enter(Phase.DISARM, "undoing: disarm")
        else:
            self._enter(Phase.ABORTED, reason)

    def _enter(self, phase: Phase, why: str) -> None:
        old = self.phase
        self.phase = phase
        self._phase_t0_ns = self._t.start_ns or time.monotonic_ns()
        self._phase_sends = 0
        self._phase_cmds = 0
        self._event("phase", f"{old.value} -> {phase.value}: {why}")

    def _align_deadlines(self, slew_ns: int | None = None) -> None:
        """Real time: keep the deadlines ``phase_margin_ms`` after the IMU arrival phase (the
        95th percentile of the last 32 arrivals' phases modulo the period, so jitter rarely
        lands a sample just after its tick). The period stays fixed; the phase moves by at
        most ``slew_ns`` per call (None: at once, as at start-up)."""
        if len(self._imu_arrivals) < 8 or self.next_deadline_ns is None:
            return
        P = self.period_ns
        arr = np.fromiter(self._imu_arrivals, dtype=np.int64, count=len(self._imu_arrivals))
        ref = int(arr[-1])
        rel = ((arr - ref + P // 2) % P) - P // 2  # phases in [-P/2, P/2) around the newest
        target = ref + int(np.percentile(rel, 95)) + int(self.cfg.phase_margin_ms * 1e6)
        nxt = self.next_deadline_ns
        desired = target + round((nxt - target) / P) * P
        err = desired - nxt
        if slew_ns is not None:
            err = max(-slew_ns, min(slew_ns, err))
        nxt += err
        if slew_ns is None:  # a fresh alignment starts at the next grid point still ahead
            now = time.monotonic_ns()
            if nxt <= now:
                nxt += (-(-(now - nxt) // P)) * P
        self.next_deadline_ns = nxt  # (a late loop is not hidden here: _wait_deadline counts it)

    # step 4: send ------------------------------------------------------------------------------------
    def _send(self, command) -> None:
        t = self._t
        fallback = self._level_command() if self.phase in FLIGHT else NEUTRAL_COMMAND
        cmd, flags = sanitize_command(command, fallback)
        t.command, t.flags = cmd, flags
        t.sent_ns = self.link.send_setpoint(cmd, self.hover_thrust)
        self._phase_sends += 1

    # step 5: record ------------------------------------------------------------------------------------
    def _record(self, phase: Phase) -> None:
        t = self._t
        r = self.log.new_row()
        r[COL["t_s"]] = (t.start_ns - self.t_start_ns) / 1e9
        r[COL["episode"]] = self.episode
        r[COL["phase"]] = phase.code
        imu, att = self.imu, self.att
        if imu is not None:
            r[COL["sensor_time_s"]] = imu.t_us / 1e6
            r[COL["gyro_x_rad_s"]:COL["gyro_z_rad_s"] + 1] = imu.gyro_body
            r[COL["lat_imu_to_send_us"]] = math.nan if t.sent_ns is None else (t.sent_ns - imu.recv_ns) / 1e3
        if att is not None:
            r[COL["q_w"]:COL["q_z"] + 1] = att.q_wxyz
        if t.t_obs_ns is not None:
            r[COL["roll_rad"]:COL["last_action_3"] + 1] = self.obs.proprio[0]
            r[COL["lat_sensor_to_obs_us"]] = (t.t_obs_ns - t.t_obs_in_ns) / 1e3
        if t.t_inf_ns is not None:
            r[COL["lat_inference_us"]] = (t.t_inf_ns - t.t_obs_ns) / 1e3
        if t.action is not None:
            r[COL["action_0"]:COL["action_3"] + 1] = t.action
        if t.command is not None:
            r[COL["cmd_twr"]:COL["cmd_r_rad_s"] + 1] = t.command
            r[COL["thrust"]] = float(twr_to_mavlink_thrust(t.command[0], self.hover_thrust))
            r[COL["sanitize_flags"]] = t.flags
            if t.t_obs_ns is not None:
                r[COL["lat_obs_to_send_us"]] = (t.sent_ns - t.t_obs_ns) / 1e3
        f = t.frame if t.frame is not None else self.frame
        if f is not None:
            r[COL["frame_seq"]] = f.seq
            age = self._frame_age_us()
            r[COL["frame_age_ms"]] = math.nan if age is None else age / 1e3
            if self._frame_summary[0] != f.seq:
                self._frame_summary = (f.seq, self.obs.summary(f))
            r[COL["gap_cx_m"]:COL["mask_frac"] + 1] = self._frame_summary[1]
            if t.frame_first_use and t.sent_ns is not None:
                r[COL["lat_frame_to_send_us"]] = (t.sent_ns - f.recv_ns) / 1e3
        # deadlines
        miss = 0
        if self.cfg.lockstep:
            r[COL["tick_late_us"]] = 0.0
            if t.woke_on_imu and t.sent_ns is not None and imu is not None and t.sent_ns - imu.recv_ns > self.period_ns:
                miss = 1
        else:
            r[COL["tick_late_us"]] = t.late_ns / 1e3
            end = t.sent_ns if t.sent_ns is not None else time.monotonic_ns()
            self._overran_prev = end > t.deadline_ns + self.period_ns
            miss = int(t.skipped) + int(self._overran_prev)
        r[COL["deadline_miss"]] = miss
        r[COL["fault"]] = 0 if t.fault is None else t.fault.code

    # --- reporting ----------------------------------------------------------------------------------
    def _event(self, kind: str, text: str) -> None:
        now = time.monotonic_ns()
        t_s = (now - self.t_start_ns) / 1e9
        sensor = None if self.imu is None else self.imu.t_us / 1e6
        self.log.event(t_s, sensor, self.episode, kind, text)
        if kind in ("phase", "fault", "fail", "stop", "outcome", "handback", "start", "frame_error", "disarm"):
            self.say(f"[{t_s:8.3f} s] {kind}: {text}")

    def summary(self) -> dict:
        table = self.log.table
        fly = table[:, COL["phase"]] == Phase.FLY.code
        outcomes = Counter(r["outcome"] for r in self.results)
        n = len(self.results)
        misses = int(np.nansum(table[:, COL["deadline_miss"]])) if len(table) else 0
        if self.cfg.lockstep:
            scheduled = int(np.count_nonzero(fly))
        else:
            scheduled = self.ticks + self.skipped
        lat = {name: percentiles_us(table[fly, COL[f"lat_{name}_us"]]) for name in
               ("frame_to_send", "imu_to_send", "sensor_to_obs", "inference", "obs_to_send")}
        status = self.phase.value
        out = {
            "status": status,
            "reason": self.fail_reason or self._stop_reason,
            "model": getattr(self.policy, "path", None),
            "kind": self.kind,
            "mode": "lockstep" if self.cfg.lockstep else "realtime",
            "rate_hz": self.rate_hz,
            "hover_thrust": self.hover_thrust,
            "episodes": n,
            "outcomes": dict(outcomes),
            "success_rate": round(outcomes.get("success", 0) / n, 4) if n else None,
            "collision_rate": round(outcomes.get("collision", 0) / n, 4) if n else None,
            "results": list(self.results),
            "wall_s": round((time.monotonic_ns() - self.t_start_ns) / 1e9, 3),
            "ticks": self.ticks,
            "fly_ticks": int(np.count_nonzero(fly)),
            "deadline_misses": misses,
            "deadline_miss_rate": round(misses / scheduled, 6) if scheduled else None,
            "ticks_skipped": int(self.skipped),
            "latency_us": lat,
            "faults": dict(self.faults),
            "frames": {"received": self.camera.frames, "refused": self.frame_errors,
                       "undecodable": self.camera.errors, "missed": self.camera.missed},
            "link": self.link.counters.as_dict(),
            "estimator": self.estimator.stats(),
            "sanitized": int(np.count_nonzero(np.nan_to_num(table[:, COL["sanitize_flags"]]) > 0)) if len(table) else 0,
        }
        self.log.meta["summary"] = out
        return out


def _command_name(cmd: int) -> str:
    e = mavlink.enums["MAV_CMD"].get(cmd)
    return e.name.replace("MAV_CMD_", "") if e is not None else str(cmd)


def _result_name(result: int) -> str:
    e = mavlink.enums["MAV_RESULT"].get(result)
    return e.name.replace("MAV_RESULT_", "") if e is not None else str(result)


# --- assembling a flight from paths and connection strings --------------------------------------------
def open_io(mavlink_link: str, camera_link: str, signing_key: str | None = None,
            target_system: int = 1) -> tuple[VehicleLink, CameraReceiver]:
    """Open the MAVLink link and the camera receiver (closing the first if the second fails)."""
    link = VehicleLink.open(mavlink_link, signing_key_file=signing_key, target_system=target_system)
    try:
        camera = CameraReceiver(camera_link)
    except Exception:
        link.close()
        raise
    return link, camera


def load_policy(model: str, threads: int = 1):
    """OnnxPolicy of ``model`` (validates its metadata; ContractMismatch says what differs)."""
    from .policy import OnnxPolicy

    if not Path(model).exists():
        raise FileNotFoundError(f"{model}: no such model file")
    return OnnxPolicy(model, threads=threads)


def fly(model: str, mavlink_link: str, camera_link: str, config: FlyConfig | None = None,
        signing_key: str | None = None, log_dir: str | None = None, target_system: int = 1,
        say: Callable[[str], None] | None = _print_err, on_episode=None) -> dict:
    """`gaprt fly` as a function: load, open, run, save the log; returns the summary."""
    policy = load_policy(model)
    link, camera = open_io(mavlink_link, camera_link, signing_key, target_system)
    try:
        rt = Runtime(policy, link, camera, config, say=say, on_episode=on_episode)
        summary = rt.run()
    finally:
        link.close()
        camera.close()
    if log_dir:
        paths = rt.log.save(log_dir)
        summary["log"] = str(paths["npz"].parent)
    return summary


__all__ = ["Runtime", "FlyConfig", "Phase", "fly", "open_io", "load_policy"]
