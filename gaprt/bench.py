"""Latency benchmarks: `gaprt bench policy` and `gaprt bench loop` (commands, not tests).

* :func:`bench_policy` -- one ONNX policy call (batch 1) timed with ``perf_counter_ns``
  over ``calls`` (>= 5,000) calls on realistic random inputs, after a warm-up: gap points
  on a gap polygon 0.5-4 m ahead (any roll), or depth+mask frames of a wall with a hole;
  proprioception near hover; a recurrent policy is reset every 250 calls (an episode).
* :func:`bench_loop` -- the whole runtime against the simulated autopilot (a
  ``sim_bridge serve`` subprocess in real time with its camera stream, on loopback):
  for each camera frame, from its arrival (the receiver's stamp) to the first
  SET_ATTITUDE_TARGET computed from it being handed to the kernel; plus the loop's
  deadline-miss rate. Without a model (none given, none shipped) it flies a built-in
  hover policy (:class:`HoverPolicy`): the loop is what is measured, inference is
  measured by ``bench policy``.

Both print percentiles, never assert on them.
"""
from __future__ import annotations

import gc
import time

import numpy as np

from .contract import (
    CAMERA,
    CONTROL_RATE_HZ,
    GRAVITY_M_S2,
    HOVER_ACTION,
    IMAGE_SHAPE,
    N_GAP_POINTS,
    PROPRIO_DIM,
    action_to_command,
)
from .flightlog import percentiles_us

MIN_CALLS = 5000


class HoverPolicy:
    """A stand-in point policy that always asks for hover (no ONNX model)."""

    kind = "point"
    recurrent = False
    path = "hover (built-in: no model)"
    meta = {"control_rate_hz": CONTROL_RATE_HZ}

    def __init__(self):
        self._a = HOVER_ACTION[None].astype(np.float32)
        self._c = action_to_command(HOVER_ACTION)[None].astype(np.float32)

    def reset(self, batch: int, mask=None) -> None:
        pass

    def __call__(self, obs: dict):
        return self._a.copy(), self._c.copy()


def random_observations(kind: str, n: int, seed: int = 0) -> list[dict]:
    """``n`` realistic single observations (batch 1) for a ``kind`` policy."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        pro = np.zeros((1, PROPRIO_DIM), np.float32)
        pro[0, 0:2] = rng.normal(0.0, 0.2, 2)  # roll, pitch
        pro[0, 2:5] = rng.normal([1.0, 0.0, 0.0], 0.5)  # body velocity
        pro[0, 5:8] = np.array([0.0, 0.0, -GRAVITY_M_S2]) + rng.normal(0.0, 1.0, 3)
        pro[0, 8:12] = rng.uniform(-1.0, 1.0, 4)
        obs = {"proprio": pro}
        if kind == "point":
            ang = np.linspace(0.0, 2 * np.pi, N_GAP_POINTS, endpoint=False)
            a, b = rng.uniform(0.2, 0.6), rng.uniform(0.1, 0.4)
            roll = rng.uniform(-np.pi / 2, np.pi / 2)
            y, z = a * np.cos(ang), b * np.sin(ang)
            c, s = np.cos(roll), np.sin(roll)
            pts = np.stack([np.full(N_GAP_POINTS, rng.uniform(0.5, 4.0)), c * y - s * z + rng.normal(0, 0.3),
                            s * y + c * z + rng.normal(0, 0.3)], axis=1)
            obs["gap_points"] = pts[None].astype(np.float32)
        else:
            h, w = IMAGE_SHAPE[1:]
            v, u = np.mgrid[0:h, 0:w]
            cu, cv = rng.uniform(40, 88, 2)
            hole = ((u - cu) / rng.uniform(8, 30)) ** 2 + ((v - cv) / rng.uniform(5, 20)) ** 2 < 1.0
            wall = rng.uniform(0.5, 4.0)
            depth = np.where(hole, CAMERA.max_depth_m, wall + rng.normal(0, 0.02, (h, w)))
            img = np.stack([np.clip(depth, 0, CAMERA.max_depth_m), (~hole).astype(np.float32)])
            obs["image"] = img[None].astype(np.float32)
        out.append(obs)
    return out


def bench_policy(model: str, threads: int = 1, calls: int = 10_000, warmup: int = 200, seed: int = 0) -> dict:
    """Latency of one policy call (batch 1): p50/p99/p99.9/max in µs over ``calls``."""
    import onnxruntime as ort

    from .policy import OnnxPolicy

    if calls < MIN_CALLS:
        raise ValueError(f"calls must be >= {MIN_CALLS} for a p99.9, got {calls}")
    policy = OnnxPolicy(model, threads=threads)
    pool = random_observations(policy.kind, 64, seed)
    for i in range(warmup):
        policy(pool[i % len(pool)])
    samples = np.empty(calls, dtype=np.int64)
    gc.collect()
    gc.freeze()
    clock = time.perf_counter_ns
    for i in range(calls):
        if policy.recurrent and i % 250 == 0:
            policy.reset(1)
        obs = pool[i % len(pool)]
        t0 = clock()
        policy(obs)
        samples[i] = clock() - t0
    gc.unfreeze()
    us = samples / 1e3
    p = percentiles_us(us)
    return {"model": str(model), "kind": policy.kind, "threads": int(threads), "calls": int(calls),
            "p50_us": p["p50"], "p99_us": p["p99"], "p999_us": p["p999"], "max_us": p["max"],
            "mean_us": round(float(us.mean()), 1), "onnxruntime": ort.__version__}


def bench_loop(rate_hz: float = 50.0, seconds: float = 10.0, model: str | None = None, threads: int = 1,
               say=None, rt_priority: int | None = None) -> dict:
    """Camera frame arrival -> its SET_ATTITUDE_TARGET leaving, against the simulated
    autopilot on loopback in real time, for ``seconds`` of flight at ``rate_hz``."""
    from .models import default_model
    from .runtime import FlyConfig, Runtime, load_policy, open_io
    from .sim_process import SimAutopilot

    if not (seconds > 0):
        raise ValueError(f"seconds must be > 0, got {seconds}")
    if model is None:
        try:
            model = str(default_model())
        except FileNotFoundError:
            model = None
    policy = load_policy(model, threads=threads) if model else HoverPolicy()
    link, camera = open_io("udpin:127.0.0.1:0", "udpin:127.0.0.1:0")
    sim = SimAutopilot(link.local_port, camera.port, gaps="hard", lockstep=False, gap_points=policy.kind == "point")
    fly_ns = int(seconds * 1e9)

    def time_up(rt) -> str | None:
        if rt.first_flight_ns is not None and time.monotonic_ns() - rt.first_flight_ns >= fly_ns:
            return f"benchmark time of {seconds:g} s flown"
        return None

    cfg = FlyConfig(rate_hz=rate_hz, episodes=None, connect_timeout_s=60.0, max_flight_s=max(30.0, seconds + 5),
                    rt_priority=rt_priority)
    try:
        sim.start()
        rt = Runtime(policy, link, camera, cfg, say=say, watchdog=sim.problem, stop_when=time_up)
        summary = rt.run()
    finally:
        link.close()
        camera.close()
        sim.stop()
    lat = summary["latency_us"]
    f2s = lat["frame_to_send"]
    res = {"rate_hz": rt.rate_hz, "seconds": seconds, "frames": f2s["n"], "p50_us": f2s["p50"], "p99_us": f2s["p99"],
           "max_us": f2s["max"], "deadline_miss_rate": summary["deadline_miss_rate"],
           "deadline_misses": summary["deadline_misses"], "ticks": summary["ticks"],
           "imu_to_send_us": lat["imu_to_send"], "inference_us": lat["inference"],
           "sensor_to_obs_us": lat["sensor_to_obs"], "obs_to_send_us": lat["obs_to_send"],
           "policy": policy.path, "kind": policy.kind, "episodes": summary["episodes"], "status": summary["status"],
           "reason": summary["reason"], "faults": summary["faults"], "rt_priority": rt_priority,
           "realtime": next((e["text"] for e in rt.log.events if e["kind"] == "realtime"), None)}
    if sim.summary is not None:
        rt_s = sim.summary.get("realtime", {})
        res["autopilot"] = {"control_periods_per_s": sim.summary.get("control_periods_per_s"),
                            "deadline_misses": rt_s.get("deadline_misses"),
                            "period_jitter_us": rt_s.get("period_jitter_us")}
    return res


__all__ = ["bench_policy", "bench_loop", "HoverPolicy", "random_observations", "MIN_CALLS"]
