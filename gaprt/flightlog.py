"""Flight logs: one row per loop tick, plus events, saved as NPZ and CSV; and their plot.

A run's log directory holds

* ``flight.npz`` -- ``table`` [ticks, columns] float64, ``columns`` and ``units`` (str arrays),
  ``events`` (JSON list) and ``meta`` (JSON object: model, kind, rate, hover thrust, mode,
  the phase names that the ``phase`` column indexes, the fault names of ``fault``, the
  run's summary);
* ``steps.csv`` -- the same table with a header row of the column names (NaN: not
  applicable this tick, e.g. no command sent);
* ``events.csv`` -- ``t_s, sensor_time_s, episode, kind, text``: every phase transition,
  fault, command and ACK, episode outcome.

Columns (:data:`COLUMNS`, name / unit / meaning):
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("t_s", "s", "tick start, monotonic clock, since the run began"),
    ("sensor_time_s", "s", "autopilot time stamp of the newest IMU sample"),
    ("episode", "-", "episode index of this run (0-based)"),
    ("phase", "-", "loop phase, index into meta['phases']"),
    ("roll_rad", "rad", "observation: roll (ZYX Euler, body FRD w.r.t. NED)"),
    ("pitch_rad", "rad", "observation: pitch"),
    ("vel_body_x_m_s", "m/s", "observation: body velocity x (forward), from the estimator"),
    ("vel_body_y_m_s", "m/s", "observation: body velocity y (right)"),
    ("vel_body_z_m_s", "m/s", "observation: body velocity z (down)"),
    ("acc_body_x_m_s2", "m/s^2", "observation: accelerometer (specific force) x"),
    ("acc_body_y_m_s2", "m/s^2", "observation: accelerometer y"),
    ("acc_body_z_m_s2", "m/s^2", "observation: accelerometer z (-9.81 in hover)"),
    ("last_action_0", "-", "observation: last normalised action, thrust"),
    ("last_action_1", "-", "observation: last normalised action, roll rate"),
    ("last_action_2", "-", "observation: last normalised action, pitch rate"),
    ("last_action_3", "-", "observation: last normalised action, yaw rate"),
    ("q_w", "-", "attitude quaternion (ATTITUDE_QUATERNION), body -> NED"),
    ("q_x", "-", ""),
    ("q_y", "-", ""),
    ("q_z", "-", ""),
    ("gyro_x_rad_s", "rad/s", "measured body rate p (HIGHRES_IMU)"),
    ("gyro_y_rad_s", "rad/s", "measured body rate q"),
    ("gyro_z_rad_s", "rad/s", "measured body rate r"),
    ("action_0", "-", "policy output, normalised [-1, 1] (NaN when the policy did not run)"),
    ("action_1", "-", ""),
    ("action_2", "-", ""),
    ("action_3", "-", ""),
    ("cmd_twr", "-", "command sent: thrust-to-weight (NaN: nothing sent this tick)"),
    ("cmd_p_rad_s", "rad/s", "command sent: body roll rate, FRD"),
    ("cmd_q_rad_s", "rad/s", "command sent: body pitch rate"),
    ("cmd_r_rad_s", "rad/s", "command sent: body yaw rate"),
    ("thrust", "0..1", "SET_ATTITUDE_TARGET thrust = twr_to_mavlink_thrust(cmd_twr, MPC_THR_HOVER)"),
    ("frame_seq", "-", "sequence number of the camera frame used"),
    ("frame_age_ms", "ms", "age of that frame (autopilot time: newest IMU stamp - exposure stamp, "
                           "plus the wall time since that IMU sample in real time)"),
    ("gap_cx_m", "m", "gap-point centroid in body FRD, x (NaN: frame without gap points)"),
    ("gap_cy_m", "m", "gap-point centroid, y"),
    ("gap_cz_m", "m", "gap-point centroid, z"),
    ("depth_min_m", "m", "nearest depth in the frame"),
    ("mask_frac", "-", "fraction of obstacle pixels in the frame"),
    ("lat_sensor_to_obs_us", "us", "newest input received (IMU sample or frame) -> observation assembled"),
    ("lat_inference_us", "us", "policy call"),
    ("lat_obs_to_send_us", "us", "observation assembled -> SET_ATTITUDE_TARGET sent (inference, sanitising, "
                                 "encoding)"),
    ("lat_frame_to_send_us", "us", "camera frame received -> the first setpoint computed from it sent "
                                   "(NaN on ticks that reuse a frame)"),
    ("lat_imu_to_send_us", "us", "newest IMU sample received -> setpoint sent"),
    ("tick_late_us", "us", "tick start - its deadline (real time; 0 in lockstep)"),
    ("sanitize_flags", "-", "bit 0: non-finite command replaced, bit 1: clipped, bit 2: bad shape"),
    ("deadline_miss", "-", "deadlines missed at this tick: the setpoint left after the next deadline, "
                           "plus ticks skipped (real time); IMU -> send over one period (lockstep)"),
    ("fault", "-", "safety fault raised this tick, index into meta['faults'] (0: none)"),
)
COLUMN_NAMES = tuple(c[0] for c in COLUMNS)
COL = {name: i for i, name in enumerate(COLUMN_NAMES)}
N_COLUMNS = len(COLUMNS)

__doc__ += "\n".join(f"    {n:<22} {u:<6} {m}" for n, u, m in COLUMNS) + "\n"


class FlightLog:
    """Append-only table of ticks (preallocated, grows by doubling) and a list of events."""

    def __init__(self, capacity: int = 4096):
        self._table = np.full((max(16, int(capacity)), N_COLUMNS), np.nan)
        self.n = 0
        self.events: list[dict] = []
        self.meta: dict = {}

    def new_row(self) -> np.ndarray:
        """The next row (all NaN), to fill in place; it counts from now on."""
        if self.n == len(self._table):
            grown = np.full((2 * len(self._table), N_COLUMNS), np.nan)
            grown[: self.n] = self._table
            self._table = grown
        row = self._table[self.n]
        self.n += 1
        return row

    def event(self, t_s: float, sensor_time_s: float | None, episode: int, kind: str, text: str) -> None:
        self.events.append({"t_s": round(float(t_s), 6),
                            "sensor_time_s": None if sensor_time_s is None else round(float(sensor_time_s), 6),
                            "episode": int(episode), "kind": kind, "text": text})

    @property
    def table(self) -> np.ndarray:
        return self._table[: self.n]

    def column(self, name: str) -> np.ndarray:
        return self.table[:, COL[name]]

    def save(self, directory: str | Path) -> dict[str, Path]:
        """Write flight.npz, steps.csv and events.csv into ``directory`` (created)."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        paths = {"npz": d / "flight.npz", "csv": d / "steps.csv", "events": d / "events.csv"}
        np.savez_compressed(paths["npz"], table=self.table, columns=np.array(COLUMN_NAMES),
                            units=np.array([c[1] for c in COLUMNS]), events=json.dumps(self.events),
                            meta=json.dumps(self.meta, default=str))
        with open(paths["csv"], "w", newline="", encoding="utf-8") as f:
            f.write(",".join(COLUMN_NAMES) + "\n")
            np.savetxt(f, self.table, delimiter=",", fmt="%.9g")
        with open(paths["events"], "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(["t_s", "sensor_time_s", "episode", "kind", "text"])
            for e in self.events:
                w.writerow([e["t_s"], "" if e["sensor_time_s"] is None else e["sensor_time_s"], e["episode"],
                            e["kind"], e["text"]])
        return paths


class LoadedLog:
    """A saved log: ``table``, ``columns``, ``events``, ``meta``; ``col(name)``."""

    def __init__(self, table: np.ndarray, columns: list[str], events: list[dict], meta: dict):
        self.table, self.columns, self.events, self.meta = table, columns, events, meta
        self._idx = {c: i for i, c in enumerate(columns)}

    def col(self, name: str) -> np.ndarray:
        if name not in self._idx:
            raise KeyError(f"the log has no column {name!r}")
        return self.table[:, self._idx[name]]


def load_log(path: str | Path) -> LoadedLog:
    """Load ``flight.npz`` (or a log directory holding one); raises ``ValueError`` saying why
    it is not a flight log."""
    p = Path(path)
    if p.is_dir():
        p = p / "flight.npz"
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such flight log (expected a log directory or its flight.npz)")
    try:
        with np.load(p, allow_pickle=False) as z:
            missing = {"table", "columns", "events", "meta"} - set(z.files)
            if missing:
                raise ValueError(f"{p}: not a gaprt flight log (missing {sorted(missing)})")
            table, columns = z["table"], [str(c) for c in z["columns"]]
            events, meta = json.loads(str(z["events"])), json.loads(str(z["meta"]))
    except (OSError, ValueError) as e:
        if isinstance(e, ValueError) and "gaprt flight log" in str(e):
            raise
        raise ValueError(f"{p}: cannot read as a flight log: {e}") from None
    if table.ndim != 2 or table.shape[1] != len(columns):
        raise ValueError(f"{p}: table {table.shape} does not match its {len(columns)} columns")
    return LoadedLog(table, columns, events, meta)


def percentiles_us(values, ps=(50, 99, 99.9)) -> dict:
    """``{"n", "p50", "p99", "p999", "max"}`` of the finite values (µs, rounded to 0.1)."""
    a = np.asarray(values, dtype=np.float64)
    a = a[np.isfinite(a)]
    out: dict = {"n": int(a.size)}
    for p in ps:
        key = "p" + (f"{p:g}".replace(".", ""))
        out[key] = round(float(np.percentile(a, p)), 1) if a.size else None
    out["max"] = round(float(a.max()), 1) if a.size else None
    return out


def plot_log(log: LoadedLog | str | Path, out: str | Path, episode: int | None = None) -> Path:
    """Draw one flight (``episode``, default the first one that flew) of a log: attitude,
    body rates commanded vs measured, thrust, latencies. matplotlib is imported here."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise RuntimeError("plotting needs matplotlib, which is not installed: pip install matplotlib "
                           "(or the gaprt[sim] extra)") from None
    if not isinstance(log, LoadedLog):
        log = load_log(log)
    phases = list(log.meta.get("phases", []))
    fly_codes = [i for i, p in enumerate(phases) if p in ("fly", "failsafe", "handback")]
    ep = log.col("episode")
    ph = log.col("phase")
    flying = np.isin(ph, fly_codes) if fly_codes else np.ones(len(ph), bool)
    if episode is None:
        eps = np.unique(ep[flying])
        if eps.size == 0:
            raise ValueError("the log has no flying ticks to plot")
        episode = int(eps[0])
    sel = (ep == episode) & flying
    if not sel.any():
        raise ValueError(f"episode {episode} has no flying ticks in this log "
                         f"(episodes that flew: {sorted(int(e) for e in np.unique(ep[flying]))})")
    t = log.col("sensor_time_s")[sel]  # autopilot time: physical time in lockstep as in real time
    if not np.all(np.isfinite(t)):
        t = log.col("t_s")[sel]
    t = t - t[0]
    fig, axes = plt.subplots(4, 1, figsize=(10, 11), sharex=True)
    ax = axes[0]
    ax.plot(t, np.rad2deg(log.col("roll_rad")[sel]), label="roll")
    ax.plot(t, np.rad2deg(log.col("pitch_rad")[sel]), label="pitch")
    ax.set_ylabel("attitude (deg)")
    ax.legend(loc="upper left", fontsize=8)
    ax = axes[1]
    for name, meas, color in (("p", "gyro_x_rad_s", "C0"), ("q", "gyro_y_rad_s", "C1"), ("r", "gyro_z_rad_s", "C2")):
        ax.plot(t, log.col(f"cmd_{name}_rad_s")[sel], color=color, lw=1.2, label=f"{name} commanded")
        ax.plot(t, log.col(meas)[sel], color=color, lw=0.9, ls="--", label=f"{name} measured")
    ax.set_ylabel("body rate (rad/s)")
    ax.legend(loc="upper left", fontsize=7, ncol=3)
    ax = axes[2]
    ax.plot(t, log.col("cmd_twr")[sel], label="thrust-to-weight commanded")
    ax.set_ylabel("thrust / weight")
    ax2 = ax.twinx()
    ax2.plot(t, log.col("thrust")[sel], color="C3", lw=0.8, alpha=0.7, label="MAVLink thrust")
    ax2.set_ylabel("MAVLink thrust (0..1)", color="C3")
    ax.legend(loc="upper left", fontsize=8)
    ax = axes[3]
    for name, label in (("lat_frame_to_send_us", "frame -> send"), ("lat_imu_to_send_us", "IMU -> send"),
                        ("lat_sensor_to_obs_us", "sensor -> obs"), ("lat_inference_us", "inference"),
                        ("lat_obs_to_send_us", "obs -> send")):
        y = log.col(name)[sel]
        ok = np.isfinite(y) & (y > 0)
        if ok.any():
            ax.plot(t[ok], y[ok], ".", ms=3, label=label)
    ax.set_yscale("log")
    ax.set_ylabel("latency (µs)")
    ax.set_xlabel("autopilot time since the episode's first flying tick (s)")
    ax.legend(loc="upper left", fontsize=7, ncol=3)
    fs = log.col("fault")[sel] > 0
    for a in axes:
        for tf in t[fs]:
            a.axvline(tf, color="red", lw=1.0, alpha=0.6)
    outcome = next((e["text"] for e in log.events if e["kind"] == "outcome" and e["episode"] == episode), "")
    meta = log.meta
    fig.suptitle(f"episode {episode}: {outcome or 'no outcome'} -- {Path(str(meta.get('model', '?'))).name} "
                 f"({meta.get('kind', '?')}), {meta.get('mode', '?')} at {meta.get('rate_hz', '?')} Hz", fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


__all__ = ["COLUMNS", "COLUMN_NAMES", "COL", "FlightLog", "LoadedLog", "load_log", "plot_log", "percentiles_us"]
