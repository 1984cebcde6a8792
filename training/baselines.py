"""Built-in baseline policies for `gaprt-train evaluate --policy NAME`."""
from __future__ import annotations

import numpy as np

from gaprt.contract import HOVER_ACTION


class HoverPolicy:
    """Holds the hover action: the floor every learned policy must beat (it never crosses)."""

    pixels = False

    def reset(self, n: int, mask=None) -> None:
        pass

    def __call__(self, obs: dict, env) -> np.ndarray:
        return np.tile(HOVER_ACTION, (len(obs["proprio"]), 1))


BASELINES = {"hover": lambda gaps: HoverPolicy()}


def make_baseline(name: str, gaps: str):
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; choose from {', '.join(sorted(BASELINES))}")
    return BASELINES[name](gaps)
