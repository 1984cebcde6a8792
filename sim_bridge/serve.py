"""``gaprt-sim serve``: the simulated PX4-style MAVLink autopilot, with a camera stream.

Register with ``add_parser(subparsers)`` (sim_bridge.cli does) and call ``run(args)``;
``python -m sim_bridge.serve [flags]`` runs it directly.

Output: a human log on stderr; one JSON line per finished episode on stdout (or in
``--results FILE``); with ``--json`` a last JSON line ``{"summary": {...}}`` on stdout with
episodes, outcomes, control periods per second, real-time jitter percentiles and the
drop counters. SIGINT / SIGTERM stop it cleanly (the summary is still printed).
"""
from __future__ import annotations

import argparse
import gc
import json
import signal
import sys
import threading

from gaprt import argtypes

DESCRIPTION = """\
Run the simulated PX4-style autopilot: the gap-flight simulator behind a MAVLink 2 link
(PX4 SITL's onboard link by default: send to UDP 14540, answer whoever talks), flown with
SET_ATTITUDE_TARGET (body rates + normalised thrust) in OFFBOARD mode, with an optional
UDP depth+mask camera stream. Start-up as with PX4: stream setpoints (> 2 Hz), arm,
switch to OFFBOARD. Each episode starts at a start state of the task distribution and ends
on the simulator's outcome (success, collision, out_of_box, timeout); the vehicle is then
disarmed and the next start placed."""

EPILOG = """\
examples:
  gaprt-sim serve --mavlink udpout:127.0.0.1:14540 --camera udpout:127.0.0.1:5600 --gaps hard --seed 0
  gaprt-sim serve --lockstep --episodes 100 --results runs/eval.jsonl --json
connection strings: udpin:HOST:PORT (listen), udp:HOST:PORT (listen), udpout:HOST:PORT
(send), tcp:HOST:PORT (connect), tcpin:HOST:PORT (listen), /dev/ttyX[:BAUD] (serial)."""


_positive_int = argtypes.positive_int
_nonneg_int = argtypes.nonneg_int
_system_id = argtypes.system_id
_float_in = argtypes.float_in
_link = argtypes.link


def configure_parser(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    g = p.add_argument_group("links")
    g.add_argument("--mavlink", type=_link(), default="udpout:127.0.0.1:14540", metavar="LINK",
                   help="MAVLink connection (default udpout:127.0.0.1:14540, PX4 SITL's onboard link: "
                        "send to the companion's port 14540 from an ephemeral port and answer whoever "
                        "replies; use udpin:0.0.0.0:14540 to listen instead)")
    g.add_argument("--camera", type=_link(("udpout",)), default=None, metavar="udpout:HOST:PORT",
                   help="send depth+mask camera frames (gaprt.camera_stream format, one UDP datagram "
                        "each) to this address; default: no camera stream (no rendering). "
                        "The runtime's receiver listens on udpin:0.0.0.0:5600 by convention")
    g.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key file (32 raw bytes or 64 hex digits): sign everything "
                        "sent and refuse unsigned or badly signed messages (HEARTBEAT and RADIO_STATUS "
                        "excepted), counting them")
    c = p.add_argument_group("camera")
    c.add_argument("--camera-rate", type=_float_in(0.0, 50.0, "camera rate (Hz)", lo_open=True), default=50.0,
                   metavar="HZ", help="camera frames per second of simulation time (default 50, one per "
                                      "20 ms control period, the policy rate; at most 50)")
    c.add_argument("--camera-latency-ms", type=_float_in(0.0, 10_000.0, "camera latency (ms)"), default=0.0,
                   metavar="MS", help="delay each frame by this much (wall clock in real time, simulation "
                                      "time in lockstep) for fault tests (default 0)")
    c.add_argument("--camera-drop", type=_float_in(0.0, 1.0, "camera drop probability"), default=0.0,
                   metavar="P", help="drop each frame with probability P (seeded by --seed; the sequence "
                                     "number still advances) for fault tests (default 0)")
    c.add_argument("--gap-points", action="store_true",
                   help="include the 32 privileged gap points (body FRD, m) in each frame, for "
                        "point (teacher) policies")
    w = p.add_argument_group("world and run")
    w.add_argument("--gaps", default="hard", metavar="NAME|FILE",
                   help="gap set: a shipped name (simple, hard) or a TOML/JSON file (default hard)")
    w.add_argument("--seed", type=_nonneg_int, default=0,
                   help="base seed; episode k starts from env.reset(seed=episode_seed(seed, k)) (default 0)")
    w.add_argument("--lockstep", action="store_true",
                   help="advance the world one 20 ms control period per valid setpoint (deterministic, "
                        "as fast as the client); default: real time on the monotonic clock")
    w.add_argument("--episodes", type=_positive_int, default=None, metavar="N",
                   help="stop after N finished episodes (default: run until stopped)")
    w.add_argument("--duration", type=_float_in(0.0, 1e9, "duration (s)", lo_open=True), default=None,
                   metavar="S", help="stop after S seconds of wall time (default: no limit)")
    w.add_argument("--system-id", type=_system_id, default=1, metavar="ID",
                   help="MAVLink system id of the vehicle (default 1, component 1)")
    o = p.add_argument_group("output")
    o.add_argument("--results", default=None, metavar="FILE",
                   help="write one JSON line per episode here instead of stdout (episode, seed, gap, "
                        "roll_deg, outcome, steps, time_s, normalized_return, ...)")
    o.add_argument("--json", action="store_true",
                   help="print a JSON summary on exit: episodes, outcomes, control periods per second, "
                        "real-time jitter p50/p99/max (µs), drop counters")
    o.add_argument("--quiet", action="store_true", help="no log on stderr")
    return p


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``serve`` on an argparse subparsers object; sets ``func=run``."""
    p = subparsers.add_parser("serve", help="run the simulated PX4-style MAVLink autopilot",
                              description=DESCRIPTION, epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    configure_parser(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run the autopilot until --episodes/--duration/SIGINT/SIGTERM; 0 on a clean stop."""
    from gaprt.link import LinkError, load_signing_key, parse_link

    from .autopilot import Autopilot, AutopilotConfig, AutopilotServer, result_line, warm_up_kernels

    log = None if args.quiet else sys.stderr
    try:
        mav_link = args.mavlink if not isinstance(args.mavlink, str) else parse_link(args.mavlink)
        cam_link = args.camera if not isinstance(args.camera, str) else parse_link(args.camera, ("udpout",))
        key = load_signing_key(args.signing_key) if args.signing_key else None
    except LinkError as exc:
        print(f"gaprt-sim serve: error: {exc}", file=sys.stderr)
        return 2
    cfg = AutopilotConfig(gaps=args.gaps, seed=args.seed, episodes=args.episodes, system_id=args.system_id,
                          camera_rate_hz=args.camera_rate if cam_link is not None else 0.0,
                          gap_points=args.gap_points)
    results_file = None
    try:
        try:
            ap = Autopilot(cfg)
        except (ValueError, OSError) as exc:
            print(f"gaprt-sim serve: error: {exc}", file=sys.stderr)
            return 2
        if args.results:
            results_file = open(args.results, "w", encoding="utf-8")
        warm_s = warm_up_kernels(cfg.gaps)  # before the first heartbeat: no JIT stall mid-episode
        if log is not None and warm_s > 1.0:
            print(f"gaprt-sim serve: simulator kernels compiled in {warm_s:.1f} s (cached for the next start)",
                  file=log, flush=True)

        def emit(result: dict) -> None:
            out = results_file if results_file is not None else sys.stdout
            print(result_line(result), file=out, flush=True)

        try:
            server = AutopilotServer(ap, mav_link, cam_link, lockstep=args.lockstep, signing_key=key,
                                     camera_latency_ms=args.camera_latency_ms, camera_drop=args.camera_drop,
                                     duration_s=args.duration, results=emit, log=log)
        except OSError as exc:
            print(f"gaprt-sim serve: error: cannot open {mav_link.text!r}: {exc}", file=sys.stderr)
            return 2
        old = {}
        if threading.current_thread() is threading.main_thread():
            def on_signal(signum, frame):
                server.stop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                old[sig] = signal.signal(sig, on_signal)
        gc.collect()
        gc.freeze()  # keep the start-up objects (numba, numpy) out of later collections: no multi-ms GC pauses
        try:
            summary = server.run()
        finally:
            for sig, handler in old.items():
                signal.signal(sig, handler)
    finally:
        if results_file is not None:
            results_file.close()
    if args.json:
        print(json.dumps({"summary": summary}), flush=True)
    elif log is not None:
        c = summary["counters"]
        print(f"gaprt-sim serve: {summary['episodes']} episodes {summary['outcomes']}, "
              f"{summary['control_periods']} control periods, {c['dropped_total']} inputs dropped",
              file=log, flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gaprt-sim")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] != "serve":
        argv = ["serve", *argv]
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
