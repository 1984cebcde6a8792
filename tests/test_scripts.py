"""scripts/: the argument checks of the training chain (the chain itself is hours of training)."""
import subprocess

import pytest
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "point_hard_chain.sh"


def _run(*args):
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=30)


def test_chain_without_a_prefix_prints_its_usage():
    r = _run()
    assert r.returncode == 2 and "usage: scripts/point_hard_chain.sh PREFIX" in r.stdout
    assert "set -euo" not in r.stdout  # the header only


def test_chain_refuses_a_reward_override_before_training():
    r = _run("runs/never", "--no-awareness", "--reward", "w_traverse=50")
    assert r.returncode == 2 and "set --reward themselves" in r.stderr


def _ballistic():
    import importlib.util

    spec = importlib.util.spec_from_file_location("ballistic_entry", SCRIPT.parent / "ballistic_entry.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_ballistic_entry_room_grows_with_the_gap_and_the_speed():
    import numpy as np

    be = _ballistic()
    be.GRID = {"across_m": np.linspace(-0.02, 0.02, 5), "across_m_s": np.linspace(0.0, 0.8, 5),
               "along_m": np.zeros(1), "along_m_s": np.linspace(-1.2, 0.0, 5)}  # 125 entries, not 232k
    count = {(g, v): int(be.ballistic_passes("hard", g, 90.0, v)[1].sum())
             for g, v in (("rectangle", 6.0), ("rhombus", 3.0), ("rhombus", 6.0))}
    assert count[("rhombus", 3.0)] == 0 < count[("rhombus", 6.0)] < count[("rectangle", 6.0)]
    with pytest.raises(SystemExit, match="unknown geometry"):
        be.ballistic_passes("hard", "hexagon", 90.0, 4.0)
