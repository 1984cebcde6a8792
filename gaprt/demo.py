"""`gaprt demo`: the whole path in one command -- simulated autopilot, MAVLink, camera, policy.

Starts the simulated PX4-style autopilot as a subprocess (:mod:`gaprt.sim_process`), flies
the shipped model (:func:`gaprt.models.default_model`: ``models/pixel.onnx``, else
``models/point_hard.onnx`` with the bridge's privileged gap-point stream) through the
gap set for a few episodes, over MAVLink on loopback, in real time (or lockstep), prints
each outcome, the success rate and the latency figures, writes the flight log and a
picture of one flight, and ends every process it started -- also on Ctrl-C or an error.

``gaprt demo --episodes 100 --gaps FILE --lockstep --json`` is the HIL-style evaluation:
the success rate through the whole MAVLink path, as one JSON object (episodes,
success_rate, collision_rate, latency_p99_us, deadline_misses, ...).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Callable

from .flightlog import plot_log
from .models import default_model
from .runtime import FlyConfig, Runtime, load_policy, open_io
from .sim_process import SimAutopilot


def _say_err(text: str) -> None:
    print(f"gaprt demo: {text}", file=sys.stderr, flush=True)


def _check_gaps(gaps: str) -> None:
    looks_like_file = any(ch in gaps for ch in "/\\") or gaps.endswith((".toml", ".json"))
    if looks_like_file and not Path(gaps).is_file():
        raise FileNotFoundError(f"gap set file {gaps!r} not found")


def run_demo(model: str | None = None, episodes: int = 3, gaps: str = "hard", lockstep: bool = False,
             seed: int = 0, log_dir: str | Path = "runs/demo", rate_hz: float | None = None,
             picture: bool = True, say: Callable[[str], None] | None = _say_err,
             out: Callable[[str], None] | None = print, verbose: bool = False,
             rt_priority: int | None = None) -> dict:
    """Run the demo; returns the summary (the JSON the CLI prints with --json). ``rt_priority``:
    the runtime's SCHED_FIFO priority (as ``gaprt fly``; None: normal scheduling)."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    _check_gaps(gaps)
    model_path = Path(model) if model else default_model()
    policy = load_policy(str(model_path))
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    emit = out or (lambda text: None)
    note = say or (lambda text: None)
    mode = "lockstep" if lockstep else "real time"
    note(f"flying {model_path} ({policy.kind} policy) through {gaps!r} gaps, {episodes} episode(s), {mode}")
    link, camera = open_io("udpin:127.0.0.1:0", "udpin:127.0.0.1:0")
    sim = None
    rt = None

    def on_episode(r: dict) -> None:
        extra = " (failsafe: " + r["failsafe"] + ")" if r.get("failsafe") else ""
        steps = f", {r['steps']} steps" if r.get("steps") is not None else ""
        emit(f"episode {r['episode']}: {r['outcome']}{steps}{extra}")

    try:
        sim = SimAutopilot(link.local_port, camera.port, gaps=gaps, seed=seed, episodes=episodes, lockstep=lockstep,
                           gap_points=policy.kind == "point", work_dir=log_dir)
        sim.start()
        note(f"simulated autopilot started (pid {sim.pid}): {' '.join(sim.cmd[1:4])} ...")
        cfg = FlyConfig(rate_hz=rate_hz, episodes=episodes, lockstep=lockstep, connect_timeout_s=60.0,
                        rt_priority=rt_priority)
        rt = Runtime(policy, link, camera, cfg, say=say if verbose else None, on_episode=on_episode,
                     watchdog=sim.problem)
        summary = rt.run()
    finally:
        link.close()
        camera.close()
        if sim is not None:
            done = rt is not None and rt.phase.value == "done"  # it exits by itself after the last episode
            code = sim.stop(exit_grace_s=3.0 if done else 0.0)
            note(f"simulated autopilot stopped (exit code {code})")
    # the bridge's view of each episode (gap, roll) next to the runtime's
    by_ep = {r["episode"]: r for r in sim.results()}
    for r in summary["results"]:
        b = by_ep.get(r.get("autopilot_episode"))
        if b is not None:
            r["gap"], r["roll_deg"], r["autopilot_outcome"] = b.get("gap"), b.get("roll_deg"), b.get("outcome")
    paths = rt.log.save(log_dir)
    summary["log"] = str(paths["npz"].parent)
    summary["gaps"] = gaps
    pic = None
    if picture and summary["results"]:
        flown = [r for r in summary["results"] if r["flight_ticks"] > 0]
        pick = next((r for r in flown if r["outcome"] == "success"), flown[0] if flown else None)
        if pick is not None:
            try:
                pic = str(plot_log(paths["npz"], log_dir / "flight.png", episode=pick["episode"]))
            except RuntimeError as exc:  # matplotlib missing: the demo still reports
                note(f"no picture: {exc}")
    summary["picture"] = pic
    f2s = summary["latency_us"]["frame_to_send"]
    summary["latency_p50_us"] = f2s["p50"]
    summary["latency_p99_us"] = f2s["p99"]
    summary["autopilot"] = sim.summary
    summary["autopilot_pid"] = sim.pid
    if summary["status"] != "done":
        note(f"run ended {summary['status']}: {summary['reason']}")
    return summary


def _p(stats: dict) -> str:
    return f"{stats['p50']} / {stats['p99']} / {stats['max']}"


def report_lines(s: dict) -> list[str]:
    """The human summary of a demo run."""
    lat = s["latency_us"]
    n = s["episodes"]
    lines = [f"success rate {s['success_rate'] * 100:.0f}% ({s['outcomes'].get('success', 0)}/{n})"
             if n else "no episode finished",
             f"outcomes {s['outcomes']}",
             "latency (µs, p50 / p99 / max): frame -> setpoint " + _p(lat["frame_to_send"])
             + "; inference " + _p(lat["inference"]),
             f"deadline misses {s['deadline_misses']} of {s['ticks']} ticks ({s['mode']} at {s['rate_hz']:g} Hz)",
             f"flight log {s['log']}" + (f"; picture {s['picture']}" if s.get("picture") else "")]
    return lines


def eval_json(s: dict) -> dict:
    """The HIL-style evaluation figures first, then the details."""
    head = {k: s[k] for k in ("episodes", "success_rate", "collision_rate", "latency_p99_us", "deadline_misses")}
    rest = {k: v for k, v in s.items() if k not in head}
    return {**head, **rest}


def main_json(s: dict) -> str:
    return json.dumps(eval_json(s))


__all__ = ["run_demo", "report_lines", "eval_json"]
