"""`gaprt`: the deployment runtime.

Subcommands:
  inspect       print an ONNX policy's gaprt metadata and check it against this runtime's contract
  fly           fly a policy over MAVLink (SET_ATTITUDE_TARGET) with a UDP camera stream
  log plot      draw a flight log: attitude, body rates commanded vs measured, thrust, latency
  bench policy  inference latency of a model (p50/p99/p99.9/max)
  bench loop    camera frame -> setpoint latency of the whole loop against the simulated autopilot
  demo          start the simulated autopilot, fly the shipped model through the gaps, report
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
from contextlib import contextmanager

from . import argtypes, contract


def load_metadata(path: str) -> dict:
    """Read the ``gaprt`` JSON metadata entry of an ONNX model (onnxruntime only)."""
    import onnxruntime as ort

    try:
        sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types
        raise ValueError(f"{path}: cannot load as an ONNX model: {e}") from None
    meta = sess.get_modelmeta().custom_metadata_map
    if contract.ONNX_METADATA_KEY not in meta:
        raise ValueError(f"{path}: no '{contract.ONNX_METADATA_KEY}' metadata entry; not a gaprt policy")
    try:
        return json.loads(meta[contract.ONNX_METADATA_KEY])
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: metadata is not valid JSON: {e}") from None


def cmd_inspect(args) -> int:
    meta = load_metadata(args.model)
    problems = contract.validate_metadata(meta)
    if args.json:
        print(json.dumps({"metadata": meta, "problems": problems}, indent=2))
    else:
        print(json.dumps(meta, indent=2))
        print("contract check:", "ok" if not problems else "MISMATCH")
        for p in problems:
            print("  -", p)
    return 0 if not problems else 1


_positive_int = argtypes.positive_int
_rate = argtypes.float_in(1.0, 1000.0, "rate (Hz)")
_positive_float = argtypes.positive_float
_rt_priority = argtypes.int_at_least(0, 99)  # SCHED_FIFO priorities on Linux; 0 = off
RT_PRIORITY = 50  # the control loop's default SCHED_FIFO priority (that of the kernel's threaded IRQ handlers)


@contextmanager
def _sigterm_as_interrupt():
    """SIGTERM and SIGINT end a flight the way Ctrl-C does (hand back, stop child processes).

    SIGINT is installed explicitly: a process started in the background by a
    non-interactive shell inherits it ignored, and a flight must still stop on it (as
    ``gaprt-sim serve`` does).
    """
    def handler(signum, frame):
        raise KeyboardInterrupt
    old = {}
    try:
        for sig in (signal.SIGTERM, signal.SIGINT):
            old[sig] = signal.signal(sig, handler)
    except ValueError:  # not the main thread
        pass
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def _exit_code(summary: dict) -> int:
    if summary["status"] == "aborted":
        return 1
    if summary["status"] == "stopped" and "interrupt" in str(summary.get("reason")):
        return 130
    return 0


def cmd_fly(args) -> int:
    from .runtime import FlyConfig, fly

    cfg = FlyConfig(rate_hz=args.rate, episodes=args.episodes, lockstep=args.lockstep,
                    connect_timeout_s=args.connect_timeout, rt_priority=args.rt_priority or None)
    if args.rate is not None and args.rate != contract.CONTROL_RATE_HZ:
        print(f"gaprt fly: warning: the loop runs at {args.rate:g} Hz; the policy was trained at "
              f"{contract.CONTROL_RATE_HZ:g} Hz", file=sys.stderr)

    def on_episode(r: dict) -> None:
        if not args.json:
            steps = f" after {r['steps']} steps" if r.get("steps") is not None else ""
            print(f"episode {r['episode']}: {r['outcome']}{steps}" +
                  (f" (failsafe: {r['failsafe']})" if r.get("failsafe") else ""), flush=True)

    kw = {"say": None} if args.quiet else {}
    with _sigterm_as_interrupt():
        summary = fly(args.model, args.mavlink, args.camera, cfg, signing_key=args.signing_key, log_dir=args.log,
                      target_system=args.target_system, on_episode=on_episode, **kw)
    if args.json:
        print(json.dumps(summary))
    else:
        lat = summary["latency_us"]
        print(f"{summary['status']}: {summary['episodes']} episode(s) {summary['outcomes']}"
              + (f", success rate {summary['success_rate']:.2f}" if summary["episodes"] else "")
              + (f" ({summary['reason']})" if summary.get("reason") else ""))
        print(f"frame -> setpoint p50 {lat['frame_to_send']['p50']} µs, p99 {lat['frame_to_send']['p99']} µs; "
              f"inference p99 {lat['inference']['p99']} µs; deadline misses {summary['deadline_misses']}")
        if summary.get("log"):
            print(f"flight log: {summary['log']}")
    return _exit_code(summary)


def cmd_log_plot(args) -> int:
    from .flightlog import plot_log

    out = plot_log(args.log, args.out, episode=args.episode)
    print(f"wrote {out}")
    return 0


def _print_figures(res: dict, keys: tuple[str, ...]) -> None:
    for k in keys:
        if k in res:
            print(f"{k:>20}: {res[k]}")


def cmd_bench_policy(args) -> int:
    from .bench import bench_policy

    res = bench_policy(args.model, threads=args.threads, calls=args.calls)
    if args.json:
        print(json.dumps(res))
    else:
        _print_figures(res, ("model", "kind", "threads", "calls", "p50_us", "p99_us", "p999_us", "max_us", "mean_us"))
    return 0


def cmd_bench_loop(args) -> int:
    from .bench import bench_loop

    say = None if args.quiet else (lambda text: print(f"gaprt bench loop: {text}", file=sys.stderr, flush=True))
    with _sigterm_as_interrupt():
        res = bench_loop(rate_hz=args.rate, seconds=args.seconds, model=args.model, say=say,
                         rt_priority=args.rt_priority or None)
    if args.json:
        print(json.dumps(res))
    else:
        _print_figures(res, ("policy", "rate_hz", "frames", "p50_us", "p99_us", "max_us", "deadline_miss_rate",
                             "status"))
    return 0 if res["status"] != "aborted" else 1


def cmd_demo(args) -> int:
    from .demo import eval_json, report_lines, run_demo

    with _sigterm_as_interrupt():
        summary = run_demo(model=args.model, episodes=args.episodes, gaps=args.gaps, lockstep=args.lockstep,
                           seed=args.seed, log_dir=args.log, rate_hz=args.rate, picture=not args.no_picture,
                           out=None if args.json else print, verbose=args.verbose,
                           rt_priority=args.rt_priority or None)
    if args.json:
        print(json.dumps(eval_json(summary)))
    else:
        for line in report_lines(summary):
            print(line)
    return _exit_code(summary)


FLY_EPILOG = """\
connection strings (gaprt.link): udp:HOST:PORT and udpin:HOST:PORT listen (PX4 SITL sends its
onboard link to 14540), udpout:HOST:PORT sends, tcp:HOST:PORT connects, tcpin:HOST:PORT listens,
/dev/ttyX[:BAUD] is a serial port. The camera stream is udpin:HOST:PORT (gaprt.camera_stream).

start-up: heartbeat -> MPC_THR_HOVER -> fresh sensors (streaming neutral setpoints) -> prime ->
arm -> OFFBOARD -> fly; each gate has a timeout and a failure disarms. In flight a stale IMU or
camera, a lost heartbeat, an inference error or an overrun triggers the failsafe: level at hover
thrust for 0.5 s, then AUTO.LOITER (else AUTO.LAND) and the stream stops.

example (with `gaprt-sim serve --camera udpout:127.0.0.1:5600 --gap-points` running):
  gaprt fly --model models/point_hard.onnx --mavlink udp:127.0.0.1:14540 --camera udpin:127.0.0.1:5600 --log runs/fly"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gaprt", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("inspect", help="print and check a model's metadata",
                       description="Print the gaprt metadata of an ONNX policy and check it against the "
                                   f"runtime's contract (version {contract.CONTRACT_VERSION}). Exit 1 on mismatch.")
    p.add_argument("model", help="path to an ONNX policy")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("fly", help="fly a policy over MAVLink with a camera stream",
                       description="Fly an ONNX policy: camera frames and MAVLink telemetry in, "
                                   "SET_ATTITUDE_TARGET (body rates + thrust) out, with a gated start-up, "
                                   "a safety monitor and a failsafe. Exit 0 when done, 1 when aborted.",
                       epilog=FLY_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="ONNX policy (its metadata is checked against the contract)")
    p.add_argument("--mavlink", default="udp:127.0.0.1:14540", metavar="LINK",
                   help="MAVLink connection (default udp:127.0.0.1:14540: listen, as for PX4 SITL)")
    p.add_argument("--camera", default="udpin:127.0.0.1:5600", metavar="udpin:HOST:PORT",
                   help="camera stream to listen on (default udpin:127.0.0.1:5600)")
    p.add_argument("--rate", type=_rate, default=None, metavar="HZ",
                   help="loop rate in real time (default: the model's control rate, 50 Hz)")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key (32 raw bytes or 64 hex digits): sign what is sent, "
                        "refuse unsigned messages")
    p.add_argument("--log", default=None, metavar="DIR",
                   help="write the flight log here (flight.npz, steps.csv, events.csv)")
    p.add_argument("--episodes", type=_positive_int, default=1, metavar="N",
                   help="episodes to fly (default 1); the vehicle is re-armed for each")
    p.add_argument("--lockstep", action="store_true",
                   help="tick on each new IMU sample (against a lockstep autopilot) instead of the clock")
    p.add_argument("--target-system", type=_positive_int, default=1, metavar="ID",
                   help="MAVLink system id of the autopilot (default 1); other systems are ignored")
    p.add_argument("--connect-timeout", type=_positive_float, default=10.0, metavar="S",
                   help="seconds to wait for the first heartbeat (default 10)")
    p.add_argument("--rt-priority", type=_rt_priority, default=RT_PRIORITY, metavar="N",
                   help=f"run the control loop under SCHED_FIFO at priority N (1-99, default {RT_PRIORITY}; "
                        "0: normal scheduling), so other work on the computer cannot delay a tick. Needs root "
                        "or CAP_SYS_NICE on Linux; without it the loop runs at normal priority and logs why")
    p.add_argument("--json", action="store_true", help="print the run's summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no phase log on stderr")
    p.set_defaults(func=cmd_fly)

    p = sub.add_parser("log", help="flight logs", description="Work with flight logs written by fly/demo.")
    logsub = p.add_subparsers(dest="log_command", required=True, metavar="ACTION")
    q = logsub.add_parser("plot", help="draw one flight of a log",
                          description="Draw attitude, body rates (commanded vs measured), thrust and latencies "
                                      "of one flight (matplotlib).")
    q.add_argument("log", help="a log directory or its flight.npz")
    q.add_argument("--out", default="flight.png", help="output PNG (default flight.png)")
    q.add_argument("--episode", type=int, default=None, help="episode to draw (default: the first that flew)")
    q.set_defaults(func=cmd_log_plot)

    p = sub.add_parser("bench", help="latency benchmarks", description="Latency benchmarks (print figures).")
    bsub = p.add_subparsers(dest="bench_command", required=True, metavar="WHAT")
    q = bsub.add_parser("policy", help="inference latency of a model",
                        description="Time one policy call (batch 1) over many calls on realistic random inputs.")
    q.add_argument("--model", required=True, help="ONNX policy")
    q.add_argument("--threads", type=_positive_int, default=1, help="onnxruntime intra-op threads (default 1)")
    q.add_argument("--calls", type=_positive_int, default=10_000, help="timed calls, >= 5000 (default 10000)")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(func=cmd_bench_policy)
    q = bsub.add_parser("loop", help="camera frame -> setpoint latency of the whole loop",
                        description="Fly the runtime against the simulated autopilot (subprocess, real time, "
                                    "loopback) and time each camera frame from its arrival to the first "
                                    "SET_ATTITUDE_TARGET computed from it. Without --model: the shipped model, "
                                    "else a built-in hover policy.")
    q.add_argument("--rate", type=_rate, default=50.0, metavar="HZ", help="loop rate (default 50; 100 works too)")
    q.add_argument("--seconds", type=_positive_float, default=10.0, metavar="S",
                   help="seconds of flight measured (default 10)")
    q.add_argument("--model", default=None, help="ONNX policy (default: the shipped model, else hover)")
    q.add_argument("--rt-priority", type=_rt_priority, default=RT_PRIORITY, metavar="N",
                   help=f"SCHED_FIFO priority of the loop, as `fly --rt-priority` (default {RT_PRIORITY}; 0: off)")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.add_argument("--quiet", action="store_true", help="no phase log on stderr")
    q.set_defaults(func=cmd_bench_loop)

    p = sub.add_parser("demo", help="fly the shipped model through the gaps against the simulated autopilot",
                       description="Start the simulated autopilot (a subprocess), fly the shipped model "
                                   "(models/pixel.onnx, else models/point_hard.onnx) through the gaps over "
                                   "MAVLink, print each outcome, the success rate and the latencies, write the "
                                   "flight log and a picture of one flight. With --lockstep --json: the "
                                   "HIL-style evaluation.")
    p.add_argument("--model", default=None, help="ONNX policy (default: the shipped model)")
    p.add_argument("--episodes", type=_positive_int, default=3, metavar="N", help="episodes (default 3)")
    p.add_argument("--gaps", default="hard", metavar="NAME|FILE", help="gap set: hard, simple or a file (default hard)")
    p.add_argument("--lockstep", action="store_true", help="lockstep: as fast as both sides go, deterministic")
    p.add_argument("--seed", type=int, default=0, help="the autopilot's base seed (default 0)")
    p.add_argument("--rate", type=_rate, default=None, metavar="HZ", help="loop rate (default: the model's, 50 Hz)")
    p.add_argument("--log", default="runs/demo", metavar="DIR", help="log directory (default runs/demo)")
    p.add_argument("--no-picture", action="store_true", help="do not draw the flight picture")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object: episodes, success_rate, collision_rate, latency_p99_us, "
                        "deadline_misses, ...")
    p.add_argument("--rt-priority", type=_rt_priority, default=RT_PRIORITY, metavar="N",
                   help=f"SCHED_FIFO priority of the runtime's loop, as `fly --rt-priority` (default {RT_PRIORITY}; "
                        "0: off)")
    p.add_argument("--verbose", action="store_true", help="print the runtime's phase log on stderr")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as e:
        print(f"gaprt: error: {e}", file=sys.stderr)
        return 2
    except (RuntimeError, ConnectionError, OSError) as e:  # missing extras, sockets that cannot open
        print(f"gaprt: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
