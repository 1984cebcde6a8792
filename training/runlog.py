"""The log of a training run: timestamped lines appended to RUN/train.log, echoed to stdout;
and where a run keeps its checkpoint."""
from __future__ import annotations

import os
import time
from contextlib import contextmanager
from pathlib import Path


def checkpoint_file(run: str | Path) -> Path:
    """The checkpoint a run argument names: ``RUN/checkpoint.pt`` for a run directory, the
    file itself for a checkpoint file (e.g. a distillation's ``RUN/snapshots/iter_07.pt``)."""
    run = Path(run)
    return run if run.is_file() else run / "checkpoint.pt"


@contextmanager
def run_log(out_dir: str, echo: bool = True):
    """Yield ``log(msg)``, which appends ``[HH:MM:SS] msg`` to ``out_dir/train.log`` (and prints it)."""
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "train.log"), "a") as f:
        def log(msg: str) -> None:
            line = f"[{time.strftime('%H:%M:%S')}] {msg}"
            f.write(line + "\n")
            f.flush()
            if echo:
                print(line, flush=True)

        yield log
