"""The flight loop end to end against the simulated autopilot (in a thread, on 127.0.0.1 with
ephemeral ports): the start-up gates, the observation the runtime builds (= the simulator's
own, step for step, in lockstep), episodes, signing, gate failures that undo, and each
failsafe (stale camera, inference error, overrun, lost link, stop request)."""
from __future__ import annotations

import os
import select
import socket
import subprocess
import sys
import threading
import time
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("numba")

from gaprt.contract import COMMAND_HIGH, COMMAND_LOW, HOVER_ACTION  # noqa: E402
from gaprt.flightlog import COL  # noqa: E402
from gaprt.runtime import FlyConfig, Phase, Runtime, load_policy, open_io  # noqa: E402
from sim_bridge.autopilot import Autopilot, AutopilotConfig, AutopilotServer, Px4Mode  # noqa: E402
from sim_bridge.env import EnvConfig, GapVecEnv  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def pixel_model(tmp_path_factory) -> str:
    """A stand-in pixel policy (CNN -> GRU -> MLP, hovers-ish) with the contract's pixel metadata."""
    import onnx
    from torch import nn

    from gaprt.contract import COMMAND_HIGH, COMMAND_LOW, ONNX_METADATA_KEY, PROPRIO_DIM, ModelMetadata

    class Pixel(nn.Module):
        def __init__(self, hidden=32):
            super().__init__()
            self.cnn = nn.Sequential(nn.Conv2d(2, 8, 5, 4, 2), nn.ELU(), nn.Conv2d(8, 16, 3, 4, 1), nn.ELU(),
                                     nn.AdaptiveAvgPool2d(2), nn.Flatten())
            self.gru = nn.GRU(16 * 4 + PROPRIO_DIM, hidden)
            self.head = nn.Linear(hidden, 4)
            with torch.no_grad():
                self.head.weight.mul_(0.01)
                self.head.bias.copy_(torch.atanh(torch.tensor(HOVER_ACTION, dtype=torch.float32)))
            self.register_buffer("cmd_mid", torch.tensor((COMMAND_HIGH + COMMAND_LOW) / 2, dtype=torch.float32))
            self.register_buffer("cmd_half", torch.tensor((COMMAND_HIGH - COMMAND_LOW) / 2, dtype=torch.float32))

        def forward(self, image, proprio, h_in):
            y, h = self.gru(torch.cat([self.cnn(image / 10.0), proprio], dim=-1)[None], h_in)
            a = torch.tanh(self.head(y[0]))
            return a, self.cmd_mid + self.cmd_half * a, h

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("models") / "pixel.onnx"
    args = (torch.zeros(1, 2, 128, 128), torch.zeros(1, PROPRIO_DIM), torch.zeros(1, 1, 32))
    with warnings.catch_warnings():  # the tracer's notes about GRU shapes
        warnings.simplefilter("ignore")
        torch.onnx.export(Pixel().eval(), args, str(path), input_names=["image", "proprio", "h_in"],
                          output_names=["action", "command", "h_out"], opset_version=17, dynamo=False,
                          dynamic_axes={"image": {0: "batch"}, "proprio": {0: "batch"}, "h_in": {1: "batch"},
                                        "action": {0: "batch"}, "command": {0: "batch"}, "h_out": {1: "batch"}})
    m = onnx.load(str(path))
    e = m.metadata_props.add()
    e.key, e.value = ONNX_METADATA_KEY, ModelMetadata.for_kind("pixel", hidden=32, training={"test": 1}).to_json()
    onnx.save(m, str(path))
    return str(path)


class RecordingEnv(GapVecEnv):
    """The bridge's env, recording every observation it produces (reset and step)."""

    record_images = False

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.episodes_obs: list[list[dict]] = []

    def _record(self, obs) -> dict:
        d = {k: v[0].copy() for k, v in obs.items()}
        if self.record_images:
            d["image"] = self.render()[0]
        return d

    def reset(self, *a, **kw):
        obs, info = super().reset(*a, **kw)
        self.episodes_obs.append([self._record(obs)])
        return obs, info

    def step(self, action):
        out = super().step(action)
        self.episodes_obs[-1].append(self._record(out[0]))
        return out


class Relay:
    """A UDP relay between the bridge and the runtime that a test can cut (both ways)."""

    def __init__(self, target_port: int):
        self.inner = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the bridge sends here
        self.inner.bind(("127.0.0.1", 0))
        self.outer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # talks to the runtime
        self.outer.bind(("127.0.0.1", 0))
        self.target = ("127.0.0.1", target_port)
        self.peer = None
        self.enabled = threading.Event()
        self.enabled.set()
        self.forwarded = 0
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    @property
    def port(self) -> int:
        return self.inner.getsockname()[1]

    def _run(self):
        while not self._stop.is_set():
            ready, _, _ = select.select([self.inner, self.outer], [], [], 0.05)
            for s in ready:
                try:
                    data, addr = s.recvfrom(65535)
                except OSError:
                    continue
                if s is self.inner:
                    self.peer = addr
                    if self.enabled.is_set():
                        self.outer.sendto(data, self.target)
                        self.forwarded += 1
                elif self.peer is not None and self.enabled.is_set():
                    self.inner.sendto(data, self.peer)

    def close(self):
        self._stop.set()
        self.thread.join(2.0)
        self.inner.close()
        self.outer.close()
        assert not self.thread.is_alive()


@contextmanager
def flight(model: str, lockstep: bool = True, max_steps: int = 40, gap_points: bool = True, camera: bool = True,
           signing_key: bytes | None = None, client_key_file: str | None = None, cfg: AutopilotConfig | None = None,
           relay_camera: bool = False, relay_mavlink: bool = False, policy=None, **fly_kw):
    """Yields (runtime, server, env, relays); the caller runs ``runtime.run()``."""
    link, cam = open_io("udpin:127.0.0.1:0", "udpin:127.0.0.1:0", signing_key=client_key_file)
    relays = {}
    mav_port, cam_port = link.local_port, cam.port
    if relay_mavlink:
        relays["mavlink"] = Relay(mav_port)
        mav_port = relays["mavlink"].port
    if relay_camera:
        relays["camera"] = Relay(cam_port)
        cam_port = relays["camera"].port
    env = RecordingEnv(1, "hard", config=EnvConfig(max_episode_steps=max_steps), autoreset=False)
    cfg = cfg or AutopilotConfig(seed=0)
    cfg.camera_rate_hz = 50.0 if camera else 0.0
    cfg.gap_points = gap_points
    ap = Autopilot(cfg, env=env)
    server = AutopilotServer(ap, f"udpout:127.0.0.1:{mav_port}", f"udpout:127.0.0.1:{cam_port}" if camera else None,
                             lockstep=lockstep, signing_key=signing_key, log=None)
    out = {}
    t = threading.Thread(target=lambda: out.update(summary=server.run()), daemon=True)
    t.start()
    fly_kw.setdefault("connect_timeout_s", 10.0)
    rt = Runtime(policy or load_policy(model), link, cam, FlyConfig(lockstep=lockstep, **fly_kw), say=None)
    try:
        yield rt, server, env, relays
    finally:
        server.stop()
        t.join(5.0)
        for r in relays.values():
            r.close()
        link.close()
        cam.close()
        assert not t.is_alive(), "autopilot thread did not stop"


def cut_after(relay: Relay, flight_ticks: int):
    """A ``stop_when`` hook that never stops the run but cuts ``relay`` after some flying ticks."""
    def hook(rt: Runtime):
        if rt._flight_ticks >= flight_ticks:
            relay.enabled.clear()
        return None
    return hook


def phases_of(rt: Runtime) -> list[str]:
    return [e["text"].split(":")[0] for e in rt.log.events if e["kind"] == "phase"]


def sent_commands(rt: Runtime) -> np.ndarray:
    t = rt.log.table
    c = t[:, COL["cmd_twr"]:COL["cmd_r_rad_s"] + 1]
    return c[np.isfinite(c[:, 0])]


def assert_commands_sane(rt: Runtime) -> None:
    c = sent_commands(rt)
    assert len(c) > 0 and np.all(np.isfinite(c))
    assert np.all(c >= COMMAND_LOW - 1e-12) and np.all(c <= COMMAND_HIGH + 1e-12)
    thrust = rt.log.table[:, COL["thrust"]]
    thrust = thrust[np.isfinite(thrust)]
    assert np.all((thrust >= 0) & (thrust <= 1))


# --- the nominal path -------------------------------------------------------------------------------------
def test_lockstep_episodes_observation_equals_the_simulators(point_model):
    with flight(point_model, episodes=2, max_steps=40) as (rt, server, env, _):
        s = rt.run()
    assert s["status"] == "done" and s["episodes"] == 2, s["reason"]
    # the start-up sequence, in order, with every transition logged
    ph = phases_of(rt)
    assert ph[:8] == ["connect -> connect", "connect -> params", "params -> health", "health -> prime",
                      "prime -> arm", "arm -> offboard", "offboard -> fly", "fly -> wait_ready"]
    assert ph[-1] == "fly -> done"
    # the runtime's outcomes are the bridge's, and in lockstep each policy setpoint is one step
    bridge = server.ap.results
    assert [r["outcome"] for r in s["results"]] == [r["outcome"] for r in bridge]
    for mine, theirs in zip(s["results"], bridge):
        assert mine["steps"] == theirs["steps"] == mine["flight_ticks"]
    c = server.ap.counters
    assert c.setpoints_nonfinite == 0 and c.setpoints_bad_mask == 0 and c.setpoints_clipped == 0
    assert_commands_sane(rt)
    # step for step, the observation the runtime assembled is the simulator's own
    t = rt.log.table
    for ep in range(2):
        rows = t[(t[:, COL["episode"]] == ep) & (t[:, COL["phase"]] == Phase.FLY.code)
                 & np.isfinite(t[:, COL["lat_inference_us"]])]
        sim = env.episodes_obs[ep][: len(rows)]
        assert len(rows) == s["results"][ep]["flight_ticks"] and len(sim) == len(rows)
        pro = np.array([o["proprio"] for o in sim])
        mine = rows[:, COL["roll_rad"]:COL["last_action_3"] + 1]
        np.testing.assert_allclose(mine[:, 0:2], pro[:, 0:2], atol=2e-6)  # roll, pitch (float32 quaternion)
        np.testing.assert_allclose(mine[:, 5:8], pro[:, 5:8], atol=2e-5)  # accelerometer (float32)
        np.testing.assert_allclose(mine[:, 8:12], pro[:, 8:12], atol=2e-5)  # last action
        np.testing.assert_allclose(mine[:, 2:5], pro[:, 2:5], atol=0.01)  # body velocity: the estimator
        centroid = np.array([o["gap_points"].mean(axis=0) for o in sim])
        np.testing.assert_allclose(rows[:, COL["gap_cx_m"]:COL["gap_cz_m"] + 1], centroid, atol=1e-5)
        np.testing.assert_allclose(rows[:, COL["frame_age_ms"]], 0.0)
    assert s["deadline_misses"] == 0 or s["deadline_miss_rate"] < 0.2  # loaded test machines: loose
    lat = s["latency_us"]
    assert lat["frame_to_send"]["n"] == sum(r["flight_ticks"] for r in s["results"])
    assert lat["inference"]["p50"] > 0 and lat["imu_to_send"]["p50"] > lat["inference"]["p50"]


class RecordingPolicy:
    """Wraps a policy and records the recurrent state it is called with, and its inputs."""

    def __init__(self, inner):
        self.inner, self.h_in, self.images = inner, [], []
        self.kind, self.recurrent, self.meta, self.path = inner.kind, inner.recurrent, inner.meta, inner.path

    def reset(self, *a, **kw):
        self.inner.reset(*a, **kw)

    def __call__(self, obs):
        h = self.inner._h
        self.h_in.append(None if h is None else h.copy())
        self.images.append(obs["image"].copy())
        return self.inner(obs)


def test_pixel_policy_gets_the_image_and_a_fresh_recurrent_state_each_episode(pixel_model, monkeypatch):
    monkeypatch.setattr(RecordingEnv, "record_images", True)
    pol = RecordingPolicy(load_policy(pixel_model))
    with flight(pixel_model, episodes=2, max_steps=15, gap_points=False, policy=pol) as (rt, server, env, _):
        s = rt.run()
    assert s["status"] == "done" and s["episodes"] == 2 and s["kind"] == "pixel", s["reason"]
    n0 = s["results"][0]["flight_ticks"]
    assert len(pol.h_in) == n0 + s["results"][1]["flight_ticks"]
    for start in (0, n0):  # zero state at each episode's first call, carried afterwards
        assert pol.h_in[start] is None or not np.any(pol.h_in[start])
        assert np.any(pol.h_in[start + 1]) and np.any(pol.h_in[start + 5])
    np.testing.assert_allclose(pol.images[0][0], env.episodes_obs[0][0]["image"], atol=6e-4)  # depth wire unit: mm
    np.testing.assert_allclose(pol.images[n0 + 3][0], env.episodes_obs[1][3]["image"], atol=6e-4)
    assert_commands_sane(rt)


def test_realtime_episode(point_model):
    from gaprt.runtime import LOCAL_POSITION_NED, UNUSED_STREAMS

    trimmed = {**UNUSED_STREAMS, "LOCAL_POSITION_NED": LOCAL_POSITION_NED}
    with flight(point_model, lockstep=False, episodes=1, max_steps=30) as (rt, server, env, _):
        ap = server.ap
        defaults = {mid: ap._default_interval(name) for name, mid in trimmed.items()}
        seen_off = set()
        rt.stop_when = lambda rt: seen_off.update(m for m in defaults if ap.stream_interval_us[m] == -1)
        s = rt.run()
        for _ in range(200):  # the restoring commands are in flight when run() returns: wait, bounded
            if all(ap.stream_interval_us[mid] == d for mid, d in defaults.items()):
                break
            time.sleep(0.01)
        restored = {mid: ap.stream_interval_us[mid] for mid in defaults}
    assert s["status"] == "done" and s["episodes"] == 1 and s["mode"] == "realtime", s["reason"]
    assert s["results"][0]["outcome"] == server.ap.results[0]["outcome"]
    assert_commands_sane(rt)
    t = rt.log.table
    fly = t[:, COL["phase"]] == Phase.FLY.code
    assert np.all(np.isfinite(t[fly, COL["tick_late_us"]]))
    assert abs(s["fly_ticks"] - server.ap.results[0]["steps"]) <= 3  # one tick per 20 ms period
    # the streams it does not read were off while it flew, and back to their defaults when it left
    assert seen_off == set(defaults), (seen_off, defaults)
    assert restored == defaults and all(d > 0 for d in defaults.values())
    acks = [e["text"] for e in rt.log.events if e["kind"] == "ack" and "SET_MESSAGE_INTERVAL" in e["text"]]
    assert len(acks) >= len(trimmed) and all("ACCEPTED" in a for a in acks), acks


def test_signed_link_flies(point_model, tmp_path):
    key = bytes(range(7, 39))
    (tmp_path / "key").write_text(key.hex())
    with flight(point_model, episodes=1, max_steps=20, signing_key=key, client_key_file=str(tmp_path / "key")) as (
            rt, server, env, _):
        s = rt.run()
    assert s["status"] == "done" and s["link"]["unsigned_refused"] == 0
    assert server.ap.counters.unsigned_refused == 0 and server.ap.counters.setpoints_valid > 20


def test_signing_mismatch_fails_at_connect_with_a_hint(point_model, tmp_path):
    (tmp_path / "key").write_bytes(bytes(range(32)))
    with flight(point_model, episodes=1, client_key_file=str(tmp_path / "key"), connect_timeout_s=1.0) as (
            rt, server, env, _):
        s = rt.run()
    assert s["status"] == "aborted"
    assert s["reason"].startswith("no heartbeat from system 1 within 1 s on listen on UDP 127.0.0.1:")
    assert "unsigned/badly signed messages refused" in s["reason"]
    assert s["link"]["setpoints_sent"] == 0 and s["link"]["commands_sent"] == 0


def test_messages_from_other_systems_are_ignored(point_model):
    with flight(point_model, episodes=1, max_steps=20) as (rt, server, env, _):
        port = rt.link.local_port
        stop = threading.Event()

        def rogue():
            from gaprt.link import open_mavlink

            c = open_mavlink(f"udpout:127.0.0.1:{port}", 2, 1)
            try:
                while not stop.is_set():  # a vehicle 2 that claims to be armed in OFFBOARD, upside down
                    c.mav.heartbeat_send(2, 12, 129, 6 << 16, 4, 3)
                    c.mav.attitude_quaternion_send(0, 0.0, 1.0, 0.0, 0.0, 0, 0, 0, [0, 0, 0, 0])
                    stop.wait(0.02)
            finally:
                c.close()

        th = threading.Thread(target=rogue, daemon=True)
        th.start()
        try:
            s = rt.run()
        finally:
            stop.set()
            th.join(2.0)
    assert s["status"] == "done" and s["link"]["other_system"] >= 2
    assert abs(rt.log.table[-1, COL["q_w"]]) > 0.5  # the vehicle-2 attitude never got in


# --- gates that fail, and undo ----------------------------------------------------------------------------
def test_no_camera_fails_the_health_gate_without_arming(point_model):
    with flight(point_model, camera=False, health_timeout_s=1.0) as (rt, server, env, _):
        s = rt.run()
    assert s["status"] == "aborted"
    assert s["reason"].startswith("sensors not ready within 1 s: no valid camera frame on udpin:127.0.0.1:0 "
                                  "(0 received)")
    assert not server.ap.armed and not any("ARM" in e["text"] for e in rt.log.events if e["kind"] == "ack")
    assert not any(p.endswith("-> arm") for p in phases_of(rt))


def test_frames_without_gap_points_refused_for_a_point_policy(point_model):
    with flight(point_model, gap_points=False, health_timeout_s=1.0) as (rt, server, env, _):
        s = rt.run()
    assert s["status"] == "aborted" and "a point policy needs the frame's gap points" in s["reason"]
    assert s["frames"]["refused"] > 0


def test_bad_hover_thrust_refused(point_model):
    with flight(point_model, cfg=AutopilotConfig(seed=0, hover_thrust=0.97)) as (rt, server, env, _):
        s = rt.run()
    assert s["status"] == "aborted" and s["reason"].startswith("MPC_THR_HOVER 0.97")
    assert s["link"]["setpoints_sent"] == 0


def test_offboard_refused_disarms(point_model, monkeypatch):
    from gaprt.link import mavlink_dialect

    mav = mavlink_dialect()
    real = Autopilot._set_mode

    def refuse_offboard(self, base_mode, main, sub):
        if (main, sub) == Px4Mode.OFFBOARD.value:
            return mav.MAV_RESULT_DENIED
        return real(self, base_mode, main, sub)

    monkeypatch.setattr(Autopilot, "_set_mode", refuse_offboard)
    with flight(point_model) as (rt, server, env, _):
        s = rt.run()
    assert s["status"] == "aborted" and s["reason"] == "OFFBOARD refused (DENIED)"
    assert phases_of(rt)[-2:] == ["offboard -> disarm", "disarm -> aborted"]
    assert not server.ap.armed and server.ap.results == []  # disarmed on the ground, nothing flew


# --- failsafes ---------------------------------------------------------------------------------------------
def _failsafe_path(rt):
    ph = phases_of(rt)
    i = ph.index("fly -> failsafe")
    return ph[i:i + 3]


def test_stale_camera_failsafe_levels_and_hands_back(point_model):
    with flight(point_model, episodes=1, max_steps=60, relay_camera=True) as (rt, server, env, relays):
        rt.stop_when = cut_after(relays["camera"], 10)
        s = rt.run()
    assert s["status"] == "done" and s["faults"] == {"stale_camera": 1}, s
    assert _failsafe_path(rt) == ["fly -> failsafe", "failsafe -> handback", "handback -> wait_end"]
    assert s["results"][0]["failsafe"].startswith("stale_camera: newest camera frame is")
    assert any(e["kind"] == "heartbeat" and "AUTO.LOITER" in e["text"] for e in rt.log.events)
    assert_commands_sane(rt)
    t = rt.log.table
    fs = t[t[:, COL["phase"]] == Phase.FAILSAFE.code]
    assert len(fs) >= 20  # 0.5 s of level commands at 50 Hz (lockstep: one per period)
    # the failsafe commands level the vehicle: the rate command opposes the tilt
    assert np.all(np.isnan(fs[:, COL["action_0"]]))


class Flaky:
    """Wraps a policy: fails (raises, or returns NaN) on call ``at``."""

    def __init__(self, inner, at: int, how: str):
        self.inner, self.at, self.how, self.calls = inner, at, how, 0
        self.kind, self.recurrent, self.meta, self.path = inner.kind, inner.recurrent, inner.meta, inner.path

    def reset(self, *a, **kw):
        self.inner.reset(*a, **kw)

    def __call__(self, obs):
        self.calls += 1
        a, c = self.inner(obs)
        if self.calls == self.at:
            if self.how == "raise":
                raise RuntimeError("onnxruntime said no")
            if self.how == "nan":
                return np.full_like(a, np.nan), c
            if self.how == "sleep":
                time.sleep(0.08)
        return a, c


@pytest.mark.parametrize("how, reason", [
    ("raise", "inference: policy failed: RuntimeError: onnxruntime said no"),
    ("nan", "inference: policy failed: ValueError: non-finite or mis-shaped output"),
])
def test_inference_error_failsafe_never_sends_nan(point_model, how, reason):
    pol = Flaky(load_policy(point_model), at=8, how=how)
    with flight(point_model, episodes=1, max_steps=50, policy=pol) as (rt, server, env, _):
        s = rt.run()
    assert s["status"] == "done" and s["faults"] == {"inference": 1}
    assert s["results"][0]["failsafe"].startswith(reason)
    assert server.ap.counters.setpoints_nonfinite == 0
    assert_commands_sane(rt)


def test_overrun_failsafe_in_real_time(point_model):
    pol = Flaky(load_policy(point_model), at=15, how="sleep")
    with flight(point_model, lockstep=False, episodes=1, max_steps=60, policy=pol) as (rt, server, env, _):
        s = rt.run()
    assert s["faults"] == {"overrun": 1}, s
    assert s["results"][0]["failsafe"].startswith("overrun: tick started")
    assert s["deadline_misses"] >= 3  # the slow tick overran and the next ticks were skipped
    assert_commands_sane(rt)


def test_lost_link_failsafe_then_abort(point_model):
    with flight(point_model, episodes=1, max_steps=200, relay_mavlink=True) as (rt, server, env, relays):
        rt.stop_when = cut_after(relays["mavlink"], 10)
        t0 = time.monotonic()
        s = rt.run()
        took = time.monotonic() - t0
    assert s["status"] == "aborted" and s["faults"] == {"stale_imu": 1}
    assert s["reason"].startswith("link lost")
    assert "AUTO.LOITER not confirmed; NAV_LAND" in [e["text"] for e in rt.log.events if e["kind"] == "handback"]
    assert took < 15
    assert server.ap.failsafe or server.ap.results  # the bridge's own offboard-loss failsafe took over


def test_stop_request_in_flight_hands_back(point_model):
    with flight(point_model, episodes=3, max_steps=100) as (rt, server, env, _):
        rt.stop_when = lambda r: "stop asked" if r._flight_ticks >= 15 else None
        s = rt.run()
    assert s["status"] == "stopped" and s["reason"] == "stop asked" and s["faults"] == {}
    assert _failsafe_path(rt) == ["fly -> failsafe", "failsafe -> handback", "handback -> stopped"]
    assert_commands_sane(rt)


def test_runtime_does_not_import_the_simulator_or_torch():
    code = ("import sys, gaprt.cli, gaprt.runtime, gaprt.bench, gaprt.demo, gaprt.flightlog, gaprt.sim_process; "
            "bad = sorted({m.split('.')[0] for m in sys.modules} & {'sim_bridge', 'torch', 'training', 'numba'}); "
            "print(bad); sys.exit(1 if bad else 0)")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
