"""scripts/: the argument checks of the training chain (the chain itself is hours of training)."""
import subprocess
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
