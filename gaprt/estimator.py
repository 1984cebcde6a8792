"""Body velocity for the observation: the autopilot's velocity estimate fused with the IMU.

The policy's proprioception needs the body velocity at the instant of the attitude and
accelerometer it sees. The autopilot sends its velocity estimate (ODOMETRY or
LOCAL_POSITION_NED, 30 Hz on PX4's onboard link) less often than the IMU (HIGHRES_IMU,
50 Hz), and a message may arrive after IMU samples that are newer than it. This filter
bridges both, with filterpy's Kalman predict and update (its functional forms: the
state of every stored instant is kept here, not in one filter object); it is pure (no
clock, no I/O): every input carries its own time stamp (µs, the autopilot's clock).

Model
-----
State ``x = v_ned`` (world NED velocity, m/s), covariance ``P`` (3 x 3).

* Predict at each IMU sample k (time ``t_k``, specific force ``f_k`` in body FRD,
  attitude ``R_k`` body -> world)::

      a_k   = R_k f_k + g_ned                       (kinematic acceleration, NED)
      x_k   = x_{k-1} + dt * (a_{k-1} + a_k) / 2    (trapezoid over the interval)
      P_k   = P_{k-1} + (accel_noise * dt)^2 * I

  with ``dt = t_k - t_{k-1}`` from the samples' own stamps, clamped to ``max_dt_s`` (a
  longer gap is counted and integrated only over ``max_dt_s``).
* Update with a velocity measurement ``z = v_ned`` at its own time ``t_m`` (``H = I``,
  ``R = max(std, velocity_noise)^2 * I``; ODOMETRY's body-frame velocity is rotated to
  NED with the message's own quaternion before it gets here).
* Latency: the filter keeps ``history_s`` of IMU samples with the state after each. A
  measurement stamped between two stored samples is applied at its time (the state is
  propagated from the sample before it, updated, stored as an extra entry) and every
  later sample is replayed, so a late message corrects the present exactly as an
  on-time one would have. A measurement newer than the newest IMU sample waits until the
  IMU reaches its time; one older than the history, or older than the last measurement
  applied, is dropped (counted).
* Resets: the first measurement initialises ``x = z, P = R`` (before that ``ready`` is
  False); so do a changed ``reset_counter`` (ODOMETRY's, which PX4 increments on EKF
  resets and the simulated autopilot on each episode) and an innovation larger than
  ``reset_innovation_m_s`` (counted in ``reinits``). :meth:`reset` forgets everything.

Output: :meth:`velocity_body` -- ``R^T x`` at the newest IMU sample, rotated with the
attitude the caller gives (the same attitude that goes into the observation).

Not modelled: accelerometer bias (the autopilot's estimate corrects the drift at every
update), and the autopilot's own estimation error (its velocity is the measurement).
"""
from __future__ import annotations

from bisect import bisect_right
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import predict as kf_predict
from filterpy.kalman import update as kf_update

from .contract import GRAVITY_NED
from .frames import quat_to_rotmat


@dataclass(frozen=True)
class EstimatorConfig:
    """Noise and window settings of :class:`VelocityEstimator`."""

    accel_noise_m_s2: float = 1.0  # std of the acceleration model error (white), m/s^2
    velocity_noise_m_s: float = 0.02  # floor of a velocity measurement's std, m/s
    history_s: float = 0.5  # how late a measurement may arrive and still be applied, s
    max_dt_s: float = 0.1  # longest IMU interval integrated, s
    reset_innovation_m_s: float = 3.0  # innovation that re-initialises the filter, m/s


class _Entry:
    __slots__ = ("t_us", "a_ned", "x", "P", "seed")

    def __init__(self, t_us: int, a_ned: np.ndarray, x=None, P=None, seed: bool = False):
        self.t_us, self.a_ned, self.x, self.P, self.seed = t_us, a_ned, x, P, seed


class VelocityEstimator:
    """Kalman filter of the NED velocity from IMU samples and delayed velocity measurements
    (model in the module docstring). Feed :meth:`imu` and :meth:`velocity` in arrival order."""

    def __init__(self, config: EstimatorConfig | None = None):
        self.cfg = cfg = config or EstimatorConfig()
        if not (cfg.accel_noise_m_s2 > 0 and cfg.velocity_noise_m_s > 0 and cfg.history_s > 0 and cfg.max_dt_s > 0):
            raise ValueError(f"estimator settings must be > 0: {cfg}")
        self._I = np.eye(3)
        self._history_us = int(cfg.history_s * 1e6)
        self.predictions = 0
        self.updates = 0
        self.delayed_updates = 0  # measurements applied in the past and replayed forward
        self.dropped = 0  # measurements too old (before the history / the last one applied)
        self.reinits = 0
        self.imu_gaps = 0  # IMU intervals longer than max_dt_s
        self.imu_rejected = 0  # IMU samples whose time did not advance
        self.reset()

    # --- state ---------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the state and the history (e.g. at an episode start)."""
        self._entries: list[_Entry] = []
        self._times: list[int] = []
        self._pending: list[tuple[int, np.ndarray, float]] = []
        self._last_meas_us: int | None = None
        self._reset_counter: int | None = None
        self.ready = False

    @property
    def t_us(self) -> int | None:
        """Time of the newest IMU sample (the time the estimate refers to)."""
        return self._entries[-1].t_us if self._entries else None

    @property
    def v_ned(self) -> np.ndarray | None:
        if not self.ready or self._entries[-1].x is None:
            return None
        return self._entries[-1].x.copy()

    def velocity_body(self, q_wxyz) -> np.ndarray | None:
        """Body FRD velocity (m/s) at the newest IMU sample, rotated with ``q_wxyz``; None
        before the first measurement."""
        v = self.v_ned
        if v is None:
            return None
        return quat_to_rotmat(q_wxyz).T @ v

    @property
    def std_m_s(self) -> np.ndarray | None:
        """Standard deviation of each NED velocity component now."""
        if not self.ready or self._entries[-1].P is None:
            return None
        return np.sqrt(np.diag(self._entries[-1].P))

    # --- inputs --------------------------------------------------------------------------
    def imu(self, t_us: int, accel_body, q_wxyz) -> bool:
        """One IMU sample: specific force (m/s^2, body FRD) at ``t_us`` with the attitude
        then. Returns False if the sample was rejected (time did not advance)."""
        t_us = int(t_us)
        f = np.asarray(accel_body, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(f)):
            self.imu_rejected += 1
            return False
        a_ned = quat_to_rotmat(q_wxyz) @ f + GRAVITY_NED
        last = self._entries[-1] if self._entries else None
        if last is not None and last.seed and t_us == last.t_us:  # the IMU sample of the seed's instant
            last.a_ned, last.seed = a_ned, False
            self._apply_pending()
            return True
        if last is not None and last.seed and t_us > last.t_us:  # no IMU at the seed: hold this one back
            last.a_ned, last.seed = a_ned, False
        if last is not None and t_us <= last.t_us:
            if t_us < last.t_us - 1_000_000:  # the clock restarted: start over
                self.reset()
            else:
                self.imu_rejected += 1
                return False
        e = _Entry(t_us, a_ned)
        if self.ready:
            prev = self._entries[-1]
            e.x, e.P = self._predict(prev.x, prev.P, prev.a_ned, a_ned, t_us - prev.t_us)
        self._append(e)
        self._apply_pending()
        return True

    def velocity(self, t_us: int, v_ned, std_m_s: float | None = None, reset_counter: int | None = None) -> str:
        """A velocity measurement (NED, m/s) stamped ``t_us``. Returns what happened:
        ``"init"``, ``"reinit"``, ``"applied"``, ``"delayed"`` (applied in the past and
        replayed), ``"pending"`` (newer than the IMU; applied when it gets there) or
        ``"dropped"``."""
        t_us = int(t_us)
        z = np.asarray(v_ned, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(z)):
            self.dropped += 1
            return "dropped"
        std = self.cfg.velocity_noise_m_s if std_m_s is None or not np.isfinite(std_m_s) \
            else max(float(std_m_s), self.cfg.velocity_noise_m_s)
        if reset_counter is not None:
            if self._reset_counter is not None and reset_counter != self._reset_counter and self.ready:
                self._reset_counter = reset_counter
                self._init(t_us, z, std)
                self.reinits += 1
                return "reinit"
            self._reset_counter = reset_counter
        if not self.ready:
            self._init(t_us, z, std)
            return "init"
        if self._last_meas_us is not None and t_us < self._last_meas_us:
            self.dropped += 1
            return "dropped"
        if t_us > self._entries[-1].t_us:
            self._pending.append((t_us, z, std))
            return "pending"
        return self._apply(t_us, z, std)

    # --- internals -----------------------------------------------------------------------
    def _q(self, dt_s: float) -> np.ndarray:
        s = self.cfg.accel_noise_m_s2 * dt_s
        return (s * s) * self._I

    def _predict(self, x, P, a0, a1, dt_us: int):
        dt = dt_us * 1e-6
        if dt > self.cfg.max_dt_s:
            self.imu_gaps += 1
            dt = self.cfg.max_dt_s
        self.predictions += 1
        return kf_predict(x, P, F=self._I, Q=self._q(dt), u=0.5 * (a0 + a1), B=dt * self._I)

    def _append(self, e: _Entry) -> None:
        self._entries.append(e)
        self._times.append(e.t_us)
        cut = e.t_us - self._history_us
        n = bisect_right(self._times, cut) - 1  # keep one entry at or before the cut
        if n > 0:
            del self._entries[:n]
            del self._times[:n]

    def _init(self, t_us: int, z: np.ndarray, std: float) -> None:
        """Start the state at measurement time: x = z, P = R; replay newer IMU samples."""
        P0 = (std * std) * self._I
        self.ready = True
        self._last_meas_us = t_us
        self._pending.clear()
        if not self._entries:
            return self._seed(t_us, z, P0)
        i = bisect_right(self._times, t_us) - 1
        if i < 0:  # older than every stored IMU sample: anchor at the oldest
            i = 0
        anchor = self._entries[i]
        for e in self._entries[:i]:
            e.x = e.P = None
        anchor.x, anchor.P = z.copy(), P0
        self._replay(i)

    def _seed(self, t_us: int, z: np.ndarray, P0: np.ndarray) -> None:
        """No IMU yet: anchor the state on an entry whose acceleration is that of the first
        IMU sample to come (held back to the anchor's time)."""
        e = _Entry(t_us, np.zeros(3), z.copy(), P0, seed=True)
        self._entries.append(e)
        self._times.append(t_us)

    def _replay(self, i: int) -> None:
        for k in range(i + 1, len(self._entries)):
            p, e = self._entries[k - 1], self._entries[k]
            e.x, e.P = self._predict(p.x, p.P, p.a_ned, e.a_ned, e.t_us - p.t_us)

    def _apply(self, t_us: int, z: np.ndarray, std: float) -> str:
        i = bisect_right(self._times, t_us) - 1
        if i < 0 or self._entries[i].x is None:
            self.dropped += 1
            return "dropped"
        e = self._entries[i]
        delayed = i < len(self._entries) - 1 or t_us != e.t_us
        if t_us != e.t_us:  # between two samples: make an entry at t_m
            nxt = self._entries[i + 1]
            w = (t_us - e.t_us) / (nxt.t_us - e.t_us)
            a_m = (1.0 - w) * e.a_ned + w * nxt.a_ned
            m = _Entry(t_us, a_m)
            m.x, m.P = self._predict(e.x, e.P, e.a_ned, a_m, t_us - e.t_us)
            self._entries.insert(i + 1, m)
            self._times.insert(i + 1, t_us)
            i += 1
            e = m
        innovation = z - e.x
        if float(np.sqrt(innovation @ innovation)) > self.cfg.reset_innovation_m_s:
            self.reinits += 1
            e.x, e.P = z.copy(), (std * std) * self._I
            status = "reinit"
        else:
            e.x, e.P = kf_update(e.x, e.P, z, R=(std * std) * self._I, H=self._I)
            status = "delayed" if delayed else "applied"
        self.updates += 1
        if delayed:
            self.delayed_updates += 1
        self._last_meas_us = t_us
        self._replay(i)
        return status

    def _apply_pending(self) -> None:
        if not self._pending:
            return
        newest = self._entries[-1].t_us
        due = [p for p in self._pending if p[0] <= newest]
        if not due:
            return
        self._pending = [p for p in self._pending if p[0] > newest]
        for t_us, z, std in sorted(due, key=lambda p: p[0]):
            if self._last_meas_us is not None and t_us < self._last_meas_us:
                self.dropped += 1
                continue
            self._apply(t_us, z, std)

    def stats(self) -> dict:
        return {"predictions": self.predictions, "updates": self.updates, "delayed_updates": self.delayed_updates,
                "dropped": self.dropped, "reinits": self.reinits, "imu_gaps": self.imu_gaps,
                "imu_rejected": self.imu_rejected}


def odometry_velocity_ned(msg_q_wxyz, v, child_frame_is_body: bool) -> np.ndarray:
    """ODOMETRY's velocity in NED: rotate it with the message's own attitude when
    ``child_frame_id`` is a body frame (PX4 up to v1.13), else it already is NED."""
    v = np.asarray(v, dtype=np.float64).reshape(3)
    if child_frame_is_body:
        return quat_to_rotmat(msg_q_wxyz) @ v
    return v


__all__ = ["EstimatorConfig", "VelocityEstimator", "odometry_velocity_ned"]
