"""Where the shipped policies are, and which one the demo flies by default.

Search order for the models directory: ``$GAPRT_MODELS_DIR``, then ``models/`` next to the
``gaprt`` package (a checkout or an editable install), then ``<prefix>/share/gaprt/models``.
The default model is ``pixel.onnx`` if one of them has it, else ``point_hard.onnx``.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

DEFAULT_MODEL_NAMES = ("pixel.onnx", "point_hard.onnx")


def models_dirs() -> list[Path]:
    dirs = []
    env = os.environ.get("GAPRT_MODELS_DIR")
    if env:
        dirs.append(Path(env))
    dirs.append(Path(__file__).resolve().parents[1] / "models")
    dirs.append(Path(sys.prefix) / "share" / "gaprt" / "models")
    return dirs


def default_model(names: tuple[str, ...] = DEFAULT_MODEL_NAMES) -> Path:
    """The first of ``names`` found in :func:`models_dirs` (all of a name's places before
    the next name); ``FileNotFoundError`` lists where it looked."""
    dirs = models_dirs()
    for name in names:
        for d in dirs:
            p = d / name
            if p.is_file():
                return p
    raise FileNotFoundError(f"no shipped model ({' or '.join(names)}) in "
                            f"{', '.join(str(d) for d in dirs)}; pass --model MODEL.onnx")


__all__ = ["models_dirs", "default_model", "DEFAULT_MODEL_NAMES"]
