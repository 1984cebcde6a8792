"""Flight logs: the table grows, saves to NPZ + CSV + events CSV, loads back, plots; bad inputs."""
from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from gaprt.flightlog import COL, COLUMN_NAMES, COLUMNS, FlightLog, load_log, percentiles_us, plot_log

PHASES = ["connect", "health", "fly", "failsafe", "handback", "done"]


def small_log(n=40, capacity=16) -> FlightLog:
    log = FlightLog(capacity=capacity)
    log.meta.update({"phases": PHASES, "model": "m.onnx", "kind": "point", "mode": "lockstep", "rate_hz": 50.0})
    for i in range(n):
        r = log.new_row()
        r[COL["t_s"]] = 0.02 * i
        r[COL["sensor_time_s"]] = 0.02 * i
        r[COL["episode"]] = 0 if i < 30 else 1
        r[COL["phase"]] = PHASES.index("health") if i < 5 else PHASES.index("fly")
        r[COL["roll_rad"]] = 0.01 * i
        if i >= 5:
            r[COL["cmd_twr"]] = 1.0 + 0.01 * i
            r[COL["cmd_p_rad_s"]] = 0.1
            r[COL["lat_inference_us"]] = 100.0 + i
        r[COL["fault"]] = 1 if i == 20 else 0
    log.event(0.0, None, 0, "phase", "connect -> health: x")
    log.event(0.6, 0.6, 0, "outcome", "success after 25 steps")
    return log


def test_columns_are_unique_and_documented():
    assert len(set(COLUMN_NAMES)) == len(COLUMNS)
    assert all(unit for _, unit, _ in COLUMNS)
    from gaprt import flightlog
    for name in COLUMN_NAMES:
        assert name in flightlog.__doc__


def test_table_grows_and_rows_start_nan():
    log = small_log(n=40, capacity=16)
    assert log.n == 40 and log.table.shape == (40, len(COLUMNS))
    assert math.isnan(log.column("cmd_twr")[0]) and log.column("cmd_twr")[5] == pytest.approx(1.05)
    np.testing.assert_allclose(log.column("t_s"), 0.02 * np.arange(40))


def test_save_and_load_round_trip(tmp_path):
    log = small_log()
    paths = log.save(tmp_path / "run")
    assert {p.name for p in paths.values()} == {"flight.npz", "steps.csv", "events.csv"}
    back = load_log(tmp_path / "run")
    np.testing.assert_array_equal(back.table, log.table)
    assert back.columns == list(COLUMN_NAMES) and back.meta["phases"] == PHASES
    assert back.events[1] == {"t_s": 0.6, "sensor_time_s": 0.6, "episode": 0, "kind": "outcome",
                              "text": "success after 25 steps"}
    assert load_log(paths["npz"]).table.shape == log.table.shape
    with open(paths["csv"], newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == list(COLUMN_NAMES) and len(rows) == 41
    assert float(rows[7][COL["cmd_twr"]]) == pytest.approx(1.06) and rows[1][COL["cmd_twr"]] == "nan"
    with open(paths["events"], newline="") as f:
        ev = list(csv.reader(f))
    assert ev[0] == ["t_s", "sensor_time_s", "episode", "kind", "text"] and ev[1][1] == "" and ev[2][3] == "outcome"


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such flight log"):
        load_log(tmp_path / "nothing")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(ValueError,
                       match=r"not a gaprt flight log \(missing \['columns', 'events', 'meta', 'table'\]\)"):
        load_log(tmp_path / "other.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="cannot read as a flight log"):
        load_log(tmp_path / "junk.npz")


def test_plot_writes_a_png_and_refuses_an_episode_that_did_not_fly(tmp_path):
    pytest.importorskip("matplotlib")
    log = small_log()
    log.save(tmp_path / "run")
    out = plot_log(tmp_path / "run", tmp_path / "pics" / "f.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    plot_log(tmp_path / "run", tmp_path / "f1.png", episode=1)
    with pytest.raises(ValueError, match=r"episode 7 has no flying ticks in this log \(episodes that flew: \[0, 1\]\)"):
        plot_log(tmp_path / "run", tmp_path / "f7.png", episode=7)


def test_percentiles_ignore_nan():
    p = percentiles_us([1.0, np.nan, 2.0, 3.0, np.inf])
    assert p["n"] == 3 and p["p50"] == 2.0 and p["max"] == 3.0 and set(p) == {"n", "p50", "p99", "p999", "max"}
    assert percentiles_us([]) == {"n": 0, "p50": None, "p99": None, "p999": None, "max": None}
