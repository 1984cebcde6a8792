"""The `gaprt` subcommands: fly (bad inputs, and a lockstep flight against the simulated
autopilot in a thread), log plot, bench policy, bench loop (a short real run)."""
from __future__ import annotations

import json
import socket
import sys
import threading

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("numba")

from gaprt import cli  # noqa: E402


def run_cli(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_fly_refuses_a_missing_model(capsys, tmp_path):
    code, out, err = run_cli(capsys, "fly", "--model", tmp_path / "nope.onnx")
    assert code == 2 and f"gaprt: error: {tmp_path / 'nope.onnx'}: no such model file" in err


def test_fly_refuses_a_model_that_breaks_the_contract(capsys, point_model, tmp_path):
    import onnx

    m = onnx.load(point_model)
    meta = json.loads(m.metadata_props[0].value)
    meta["control_rate_hz"] = 25.0
    meta["inputs"]["proprio"]["layout"] = meta["inputs"]["proprio"]["layout"][:-1]
    m.metadata_props[0].value = json.dumps(meta)
    onnx.save(m, str(tmp_path / "bad.onnx"))
    code, out, err = run_cli(capsys, "fly", "--model", tmp_path / "bad.onnx")
    assert code == 2 and "model does not meet the runtime contract" in err
    assert "control_rate_hz 25.0 != 50.0" in err and "input 'proprio' layout differs" in err


def test_fly_refuses_bad_links(capsys, point_model):
    code, out, err = run_cli(capsys, "fly", "--model", point_model, "--mavlink", "bogus:1:2")
    assert code == 2 and "unknown scheme 'bogus'" in err
    code, out, err = run_cli(capsys, "fly", "--model", point_model, "--camera", "udpout:127.0.0.1:5600")
    assert code == 2 and "scheme 'udpout' is not usable here" in err


def test_fly_cli_lockstep_flight_then_log_plot(capsys, point_model, tmp_path):
    pytest.importorskip("matplotlib")
    from sim_bridge.autopilot import Autopilot, AutopilotConfig, AutopilotServer
    from sim_bridge.env import EnvConfig, GapVecEnv

    mav_port, cam_port = free_udp_port(), free_udp_port()
    env = GapVecEnv(1, "hard", config=EnvConfig(max_episode_steps=30), autoreset=False)
    ap = Autopilot(AutopilotConfig(seed=2, camera_rate_hz=50.0, gap_points=True), env=env)
    server = AutopilotServer(ap, f"udpout:127.0.0.1:{mav_port}", f"udpout:127.0.0.1:{cam_port}", lockstep=True,
                             log=None)
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    try:
        code, out, err = run_cli(capsys, "fly", "--model", point_model, "--mavlink", f"udp:127.0.0.1:{mav_port}",
                                 "--camera", f"udpin:127.0.0.1:{cam_port}", "--lockstep", "--episodes", 2,
                                 "--log", tmp_path / "log", "--json")
    finally:
        server.stop()
        th.join(5.0)
    assert not th.is_alive()
    assert code == 0, err
    s = json.loads(out)
    assert s["status"] == "done" and s["episodes"] == 2 and s["log"] == str(tmp_path / "log")
    assert [r["outcome"] for r in s["results"]] == [r["outcome"] for r in ap.results]
    assert "phase: offboard -> fly: OFFBOARD; episode 0" in err and "phase: fly -> done" in err
    assert {p.name for p in (tmp_path / "log").iterdir()} == {"flight.npz", "steps.csv", "events.csv"}
    code, out, err = run_cli(capsys, "log", "plot", tmp_path / "log", "--out", tmp_path / "f.png", "--episode", 1)
    assert code == 0 and (tmp_path / "f.png").stat().st_size > 10_000 and out.strip() == f"wrote {tmp_path / 'f.png'}"


def test_log_plot_errors(capsys, tmp_path, monkeypatch):
    code, out, err = run_cli(capsys, "log", "plot", tmp_path / "none")
    assert code == 2 and "no such flight log" in err
    from gaprt.flightlog import FlightLog

    FlightLog().save(tmp_path / "empty")
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if it were not installed
    code, out, err = run_cli(capsys, "log", "plot", tmp_path / "empty")
    assert code == 2 and "plotting needs matplotlib, which is not installed" in err


def test_bench_policy_json(capsys, point_model):
    code, out, err = run_cli(capsys, "bench", "policy", "--model", point_model, "--calls", 5000, "--json")
    assert code == 0, err
    r = json.loads(out)
    assert r["calls"] == 5000 and r["threads"] == 1 and r["kind"] == "point"
    assert 0 < r["p50_us"] <= r["p99_us"] <= r["p999_us"] <= r["max_us"]


def test_bench_policy_needs_enough_calls(capsys, point_model):
    code, out, err = run_cli(capsys, "bench", "policy", "--model", point_model, "--calls", 100)
    assert code == 2 and "calls must be >= 5000 for a p99.9, got 100" in err


def test_bench_random_observations_are_plausible():
    from gaprt.bench import random_observations

    pts = random_observations("point", 8)
    assert all(o["gap_points"].shape == (1, 32, 3) and np.all(o["gap_points"][0, :, 0] > 0.4) for o in pts)
    pix = random_observations("pixel", 2)
    img = pix[0]["image"]
    assert img.shape == (1, 2, 128, 128) and 0 <= img.min() and img.max() <= 10 and set(np.unique(img[0, 1])) <= {0, 1}


def test_bench_loop_short_run(capsys, point_model):
    code, out, err = run_cli(capsys, "bench", "loop", "--model", point_model, "--seconds", 1, "--rate", 100,
                             "--json", "--quiet")
    assert code == 0, err
    r = json.loads(out)
    assert r["rate_hz"] == 100.0 and r["frames"] >= 20 and r["status"] == "stopped"
    assert 0 < r["p50_us"] <= r["p99_us"] <= r["max_us"] and 0 <= r["deadline_miss_rate"] <= 1


def test_rt_priority_flag_defaults_on_and_is_checked(capsys):
    from gaprt.cli import RT_PRIORITY, build_parser

    p = build_parser()
    assert p.parse_args(["bench", "loop"]).rt_priority == RT_PRIORITY == 50
    assert p.parse_args(["fly", "--model", "m.onnx", "--rt-priority", "0"]).rt_priority == 0  # off
    with pytest.raises(SystemExit):
        p.parse_args(["fly", "--model", "m.onnx", "--rt-priority", "100"])
    assert "must be >= 0 and <= 99, got 100" in capsys.readouterr().err
