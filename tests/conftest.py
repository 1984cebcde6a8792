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
