"""`gaprt demo`: the one-command run against the simulated autopilot subprocess (lockstep JSON
evaluation end to end; Ctrl-C in real time cleans up every process) and its bad inputs."""
from __future__ import annotations

import json
import os
import re
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("numba")

from gaprt import cli  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_demo_lockstep_evaluation_json(point_model, tmp_path):
    cmd = [sys.executable, "-m", "gaprt.cli", "demo", "--model", point_model, "--episodes", "2", "--lockstep",
           "--json", "--log", str(tmp_path / "demo"), "--seed", "5"]
    t0 = time.monotonic()
    r = subprocess.run(cmd, cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=60)
    took = time.monotonic() - t0
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert list(s)[:5] == ["episodes", "success_rate", "collision_rate", "latency_p99_us", "deadline_misses"]
    assert s["episodes"] == 2 and s["mode"] == "lockstep" and s["status"] == "done" and s["gaps"] == "hard"
    assert 0.0 <= s["success_rate"] <= 1.0 and s["latency_p99_us"] > 0
    assert sum(s["outcomes"].values()) == 2
    for res in s["results"]:  # the runtime's outcome is the bridge's, with the bridge's gap and roll
        assert res["outcome"] == res["autopilot_outcome"] and isinstance(res["gap"], str)
        assert res["steps"] == res["flight_ticks"]  # lockstep: one setpoint per simulated period
    assert s["autopilot"]["episodes"] == 2 and s["autopilot"]["counters"]["dropped_total"] == 0
    d = tmp_path / "demo"
    assert {"flight.npz", "steps.csv", "events.csv", "flight.png", "sim_results.jsonl"} <= {p.name for p in d.iterdir()}
    assert s["picture"] == str(d / "flight.png") and (d / "flight.png").stat().st_size > 10_000
    assert not alive(s["autopilot_pid"])
    assert took < 60


def test_demo_ctrl_c_in_real_time_hands_back_and_cleans_up(point_model, tmp_path):
    cmd = [sys.executable, "-m", "gaprt.cli", "demo", "--model", point_model, "--episodes", "5", "--verbose",
           "--log", str(tmp_path / "demo")]
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err = ""
    pid = None
    try:
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and "phase: offboard -> fly" not in err:
            ready, _, _ = select.select([proc.stderr], [], [], 0.5)
            if ready:
                line = proc.stderr.readline()
                if not line:
                    break
                err += line
                m = re.search(r"simulated autopilot started \(pid (\d+)\)", line)
                if m:
                    pid = int(m.group(1))
        assert "phase: offboard -> fly" in err, err
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
        out, rest = proc.communicate(timeout=20)
        err += rest
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert "stop: interrupted (Ctrl-C)" in err and "phase: failsafe -> handback" in err
    assert re.search(r"phase: handback -> stopped", err), err
    assert "simulated autopilot stopped" in err
    assert pid is not None and not alive(pid)
    assert (tmp_path / "demo" / "flight.npz").exists()


def test_demo_without_a_shipped_model_says_so(capsys, monkeypatch, tmp_path):
    from gaprt import models

    monkeypatch.setattr(models, "models_dirs", lambda: [tmp_path])
    assert cli.main(["demo"]) == 2
    assert "no shipped model (pixel.onnx or point_hard.onnx) in" in capsys.readouterr().err


def test_demo_without_the_simulator_says_so(capsys, monkeypatch, point_model, tmp_path):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "sim_bridge" else real(name, *a))
    assert cli.main(["demo", "--model", point_model, "--log", str(tmp_path)]) == 2
    assert "the simulated autopilot (package sim_bridge) is not installed: pip install 'gaprt[sim]'" in \
        capsys.readouterr().err


def test_demo_bad_gap_file(capsys, point_model, tmp_path):
    assert cli.main(["demo", "--model", point_model, "--gaps", str(tmp_path / "no.toml")]) == 2
    assert f"gap set file '{tmp_path / 'no.toml'}' not found" in capsys.readouterr().err
