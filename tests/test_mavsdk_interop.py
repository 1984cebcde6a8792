"""MAVSDK interop: the native ``mavsdk`` 4.x binding flies the simulated autopilot.

The bridge runs as ``python -m sim_bridge.serve`` (real time, udpout to the client's port,
as PX4 SITL's onboard link does) and the MAVSDK client in a second process (this file run
as a script), so a native crash or hang cannot take pytest down and both are bounded by
timeouts. The client connects (``udpin://127.0.0.1:PORT``), reads telemetry, arms, sets an
attitude-rate setpoint, starts offboard, checks that the flight mode reported by the
heartbeat is OFFBOARD and still is after MAVSDK's 3 s grace period (MAVSDK stops streaming
setpoints when the heartbeat does not follow), stops offboard (HOLD) and disarms.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HOVER_THRUST = 1.0 / 4.6  # the vehicle's MPC_THR_HOVER (sim_bridge.vehicle: 1 / max_twr)


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _mavsdk_usable() -> str | None:
    """None if the native binding can be used here, else the reason."""
    try:
        import mavsdk
    except ImportError as exc:
        return f"mavsdk not installed ({exc})"
    if not hasattr(mavsdk, "Mavsdk") or not hasattr(mavsdk, "Configuration"):
        return f"mavsdk {getattr(mavsdk, '__version__', '?')} is not the native 4.x binding (Mavsdk/Configuration missing)"
    return None


def _client(port: int) -> dict:
    """The MAVSDK side (runs in its own process); returns what it saw, step by step."""
    res: dict = {}
    try:
        from mavsdk import ComponentType, Configuration, Mavsdk
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.offboard import AttitudeRate, Offboard
        from mavsdk.plugins.telemetry import FlightMode, Telemetry
    except Exception as exc:  # the binding or its native library cannot load here
        return {"skip": f"mavsdk binding unusable: {type(exc).__name__}: {exc}"}
    try:
        m = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
    except Exception as exc:
        return {"skip": f"mavsdk could not start: {type(exc).__name__}: {exc}"}
    try:
        res["connection_result"] = int(m.add_any_connection(f"udpin://127.0.0.1:{port}"))
        system = m.first_autopilot(15.0)
        res["connected"] = system is not None
        if system is None:
            return res
        tel, act, off = Telemetry(system), Action(system), Offboard(system)

        def wait_for(pred, timeout_s):
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                if pred():
                    return True
                time.sleep(0.02)
            return False

        res["telemetry"] = wait_for(lambda: tel.position_velocity_ned().position.down_m != 0.0
                                    and tel.attitude_quaternion().timestamp_us > 0, 5.0)
        att = tel.attitude_euler()
        pos = tel.position_velocity_ned().position
        res["attitude_deg"] = [att.roll_deg, att.pitch_deg, att.yaw_deg]
        res["position_m"] = [pos.north_m, pos.east_m, pos.down_m]
        res["mode_before"] = tel.flight_mode().name
        act.arm()
        res["armed"] = wait_for(lambda: tel.armed(), 3.0)
        for _ in range(15):  # a setpoint stream before the switch (PX4's > 2 Hz rule)
            off.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, HOVER_THRUST))
            time.sleep(0.02)
        t0 = time.monotonic()
        off.start()
        res["offboard_seen"] = wait_for(lambda: tel.flight_mode() == FlightMode.OFFBOARD, 3.0)
        res["offboard_after_s"] = round(time.monotonic() - t0, 3)
        time.sleep(3.5)  # past MAVSDK's 3 s: it keeps streaming only if the heartbeat says OFFBOARD
        res["mode_after_3_5_s"] = tel.flight_mode().name
        res["offboard_active"] = bool(off.is_active())
        off.stop()
        res["mode_after_stop"] = tel.flight_mode().name if wait_for(
            lambda: tel.flight_mode() == FlightMode.HOLD, 3.0) else tel.flight_mode().name
        act.disarm()
        res["disarmed"] = wait_for(lambda: not tel.armed(), 3.0)
    except Exception as exc:
        res["error"] = f"{type(exc).__name__}: {exc}"
    finally:
        m.destroy()
    return res


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))


def test_mavsdk_connect_arm_offboard_attitude_rate_stop_disarm():
    reason = _mavsdk_usable()
    if reason:
        pytest.skip(reason)
    port = _free_udp_port()
    bridge = subprocess.Popen([sys.executable, "-m", "sim_bridge.serve", "--mavlink", f"udpout:127.0.0.1:{port}",
                               "--seed", "0", "--json", "--quiet", "--duration", "45"],
                              cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        client = subprocess.run([sys.executable, __file__, "--client", str(port)], cwd=ROOT, env=_env(),
                                capture_output=True, text=True, timeout=45)
    finally:
        if bridge.poll() is None:
            bridge.send_signal(signal.SIGINT)
        try:
            b_out, b_err = bridge.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            bridge.kill()
            b_out, b_err = bridge.communicate()
    lines = [ln for ln in client.stdout.splitlines() if ln.startswith("{")]
    assert lines, f"MAVSDK client printed no result (rc {client.returncode}): {client.stderr[-2000:]}"
    res = json.loads(lines[-1])
    if "skip" in res:
        pytest.skip(res["skip"])
    assert "error" not in res, res
    assert res["connection_result"] == 0 and res["connected"], res
    assert res["telemetry"] and -3.5 < res["position_m"][2] < -0.5, res  # start state: 0.5..3.5 m up
    assert all(abs(a) < 1.0 for a in res["attitude_deg"][:2]), res  # starts level
    assert res["mode_before"] == "POSCTL" and res["armed"], res
    assert res["offboard_seen"] and res["offboard_after_s"] < 3.0, res
    assert res["mode_after_3_5_s"] == "OFFBOARD" and res["offboard_active"], res
    assert res["mode_after_stop"] == "HOLD" and res["disarmed"], res
    assert bridge.returncode == 0, b_err[-2000:]
    summary = json.loads(b_out.strip().splitlines()[-1])["summary"]
    c = summary["counters"]
    assert c["setpoints_valid"] > 50 and c["handler_errors"] == 0 and c["setpoints_bad_mask"] == 0
    assert summary["outcomes"] == {"aborted": 1}  # disarmed in flight by the client
    results = [json.loads(ln) for ln in b_out.strip().splitlines()[:-1]]
    assert results[0]["outcome"] == "aborted" and results[0]["steps"] > 150  # ~3.5 s of OFFBOARD at 50 Hz
    assert results[0]["failsafe"] is False  # MAVSDK kept streaming: no offboard loss


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--client":
        print(json.dumps(_client(int(sys.argv[2]))), flush=True)
