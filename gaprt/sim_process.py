"""The simulated autopilot as a child process (``sys.executable -m sim_bridge.cli serve``).

The runtime never imports ``sim_bridge``; the demo and the loop benchmark start it as a
subprocess and talk to it over loopback MAVLink and the UDP camera stream like any
autopilot. :class:`SimAutopilot` starts it in its own session (a Ctrl-C in the terminal
reaches the runtime, which then stops it in order), watches it, and always ends it:
SIGTERM (the bridge stops cleanly and prints its summary), then SIGKILL after a grace
period.
"""
from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path


class SimNotInstalled(RuntimeError):
    """sim_bridge (the gaprt[sim] extra) is not importable."""


def sim_bridge_path() -> Path:
    """Directory that holds the ``sim_bridge`` package; raises :class:`SimNotInstalled`."""
    try:
        spec = importlib.util.find_spec("sim_bridge")
    except (ImportError, ValueError):
        spec = None
    if spec is None or not spec.submodule_search_locations:
        raise SimNotInstalled("the simulated autopilot (package sim_bridge) is not installed: "
                              "pip install 'gaprt[sim]' (or run from a checkout of the repository)")
    return Path(list(spec.submodule_search_locations)[0]).resolve().parent


class SimAutopilot:
    """``sim_bridge serve`` sending MAVLink to ``127.0.0.1:mavlink_port`` and camera frames
    to ``127.0.0.1:camera_port`` (the runtime listens on both). Use as a context manager."""

    def __init__(self, mavlink_port: int, camera_port: int, gaps: str = "hard", seed: int = 0,
                 episodes: int | None = None, lockstep: bool = False, gap_points: bool = False,
                 signing_key: str | None = None, work_dir: str | Path | None = None, extra_args: tuple = ()):
        self.root = sim_bridge_path()
        self._tmp = None
        if work_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="gaprt-sim-")
            work_dir = self._tmp.name
        self.work_dir = Path(work_dir)
        self.work_dir.mkdir(parents=True, exist_ok=True)
        self.results_path = self.work_dir / "sim_results.jsonl"
        self.stdout_path = self.work_dir / "sim_stdout.txt"
        self.stderr_path = self.work_dir / "sim_stderr.txt"
        self.cmd = [sys.executable, "-m", "sim_bridge.cli", "serve",
                    "--mavlink", f"udpout:127.0.0.1:{int(mavlink_port)}",
                    "--camera", f"udpout:127.0.0.1:{int(camera_port)}",
                    "--gaps", str(gaps), "--seed", str(int(seed)), "--results", str(self.results_path), "--json"]
        if episodes is not None:
            self.cmd += ["--episodes", str(int(episodes))]
        if lockstep:
            self.cmd.append("--lockstep")
        if gap_points:
            self.cmd.append("--gap-points")
        if signing_key:
            self.cmd += ["--signing-key", str(signing_key)]
        self.cmd += [str(a) for a in extra_args]
        self.proc: subprocess.Popen | None = None
        self._exit_seen: float | None = None
        self.summary: dict | None = None

    def start(self) -> "SimAutopilot":
        env = dict(os.environ)
        env["PYTHONPATH"] = str(self.root) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self._out = open(self.stdout_path, "w", encoding="utf-8")
        self._err = open(self.stderr_path, "w", encoding="utf-8")
        self.proc = subprocess.Popen(self.cmd, stdin=subprocess.DEVNULL, stdout=self._out, stderr=self._err,
                                     env=env, start_new_session=True)
        return self

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def stderr_tail(self, n: int = 6) -> str:
        try:
            lines = self.stderr_path.read_text(encoding="utf-8", errors="replace").strip().splitlines()
        except OSError:
            return ""
        return " | ".join(lines[-n:])

    def problem(self, grace_s: float = 0.5) -> str | None:
        """Why the child can no longer serve (it exited), once it has been gone ``grace_s``
        (its last datagrams are read first); None while it runs."""
        if self.proc is None or self.proc.poll() is None:
            return None
        now = time.monotonic()
        if self._exit_seen is None:
            self._exit_seen = now
        if now - self._exit_seen < grace_s:
            return None
        return f"the simulated autopilot exited with code {self.proc.returncode}: {self.stderr_tail()}"

    def results(self) -> list[dict]:
        """Episode results the bridge wrote (JSON lines), as far as it got."""
        try:
            text = self.results_path.read_text(encoding="utf-8")
        except OSError:
            return []
        out = []
        for line in text.splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                pass
        return out

    def stop(self, timeout_s: float = 5.0, exit_grace_s: float = 0.0) -> int | None:
        """End the child: give it ``exit_grace_s`` to exit by itself (it does after its
        last episode), then SIGTERM, then SIGKILL after ``timeout_s``; returns its exit code."""
        if self.proc is None:
            return None
        if exit_grace_s > 0 and self.proc.poll() is None:
            try:
                self.proc.wait(exit_grace_s)
            except subprocess.TimeoutExpired:
                pass
        if self.proc.poll() is None:
            try:
                self.proc.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)
        for f in (getattr(self, "_out", None), getattr(self, "_err", None)):
            if f is not None and not f.closed:
                f.close()
        try:
            lines = self.stdout_path.read_text(encoding="utf-8").strip().splitlines()
            self.summary = json.loads(lines[-1]).get("summary") if lines else None
        except (OSError, json.JSONDecodeError, AttributeError):
            self.summary = None
        return self.proc.returncode

    def close(self) -> None:
        self.stop()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


__all__ = ["SimAutopilot", "SimNotInstalled", "sim_bridge_path"]
