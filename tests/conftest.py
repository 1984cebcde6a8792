"""Session set-up: compile the numba kernels once, before any test that measures time.

On a fresh clone numba's on-disk cache is empty and the first render or env step takes
several seconds to compile; timing-sensitive tests (lockstep bridges, camera streams)
would otherwise spend their timeouts compiling.
"""
import numpy as np
import pytest


@pytest.fixture(scope="session", autouse=True)
def _compiled_kernels():
    from sim_bridge.env import GapVecEnv

    env = GapVecEnv(2, "hard", pixels=True)
    env.reset(seed=0)
    env.step(np.zeros((2, 4)))
    yield


@pytest.fixture(scope="session")
def point_model(tmp_path_factory) -> str:
    """A randomly initialised point policy exported to ONNX (init_action = hover: it hovers-ish)."""
    torch = pytest.importorskip("torch")
    from gaprt.contract import HOVER_ACTION
    from training.export import export_point_policy
    from training.networks import PointPolicy

    torch.manual_seed(0)
    actor = PointPolicy(init_action=torch.tensor(HOVER_ACTION, dtype=torch.float32))
    path = tmp_path_factory.mktemp("models") / "point.onnx"
    export_point_policy(actor, path, training={"test": "random init"})
    return str(path)


@pytest.fixture
def one_torch_thread():
    """One torch thread: small tensors, and a shared machine (oversubscribed OpenMP spins)."""
    torch = pytest.importorskip("torch")
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def plain_teacher(tmp_path_factory) -> str:
    """The shipped point teacher without its mirror-side wrapper (since session 32 models/point_hard.onnx
    flies the mirror image on some gaps), for tests that compare the actor inside with the graph."""
    pytest.importorskip("torch")
    from training.mirror_side import unwrap_onnx
    from training.onnx_import import point_actor_from_onnx

    model = "models/point_hard.onnx"
    if not point_actor_from_onnx(model)[1].get("mirror_side"):
        return model
    return unwrap_onnx(model, str(tmp_path_factory.mktemp("plain_teacher") / "point_hard_plain.onnx"))
