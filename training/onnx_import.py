"""Read a shipped point policy back from its ONNX file into a torch actor.

A run directory is training output and stays out of git, so it can be gone when the next
session starts; the shipped ONNX models are what is always there. This module inverts
:func:`training.export.export_point_policy`, so a fine-tune can start from
``models/point_hard.onnx`` itself (``gaprt-train teacher --init-from models/point_hard.onnx``).

What the graph does not hold, and so cannot come back: the exploration std (the graph is
the deterministic policy), the critic, the optimizer and the sample counts of the
observation statistics. The caller supplies the std; the critic starts fresh (the teacher's
``--critic-warmup`` trains it alone first). The import is checked: the torch actor must
reproduce the graph's ``action`` on random observations, or it raises.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from gaprt.contract import N_GAP_POINTS, ONNX_METADATA_KEY, PROPRIO_DIM, validate_metadata

from .networks import PointPolicy, RunningNorm

OBS_COUNT = 1e8
"""Sample count given to the imported observation statistics: the source's count is not in the
graph. Only a guess; a teacher run from an ONNX source keeps the statistics frozen instead
(``training.ppo``): at 1e8 the 2M gap points of an iteration still moved them 2% per iteration,
enough to take the training success from 65% to 10% in 20 iterations (session 10)."""


def _var_from_scale(scale: np.ndarray) -> np.ndarray:
    """Invert RunningNorm's folded scale rsqrt(var + VAR_EPS) * (var > CONSTANT_VAR): a zero scale
    is a feature that never varied (var 0)."""
    var = np.zeros_like(scale, dtype=np.float64)
    nz = scale > 0
    var[nz] = 1.0 / np.square(scale[nz].astype(np.float64)) - RunningNorm.VAR_EPS
    return var.astype(np.float32)


def point_actor_from_onnx(path: str | Path, log_std: float | tuple = -2.3, check: bool = True) -> tuple[PointPolicy, dict]:
    """The point actor an ONNX file (from ``gaprt-train export``) was exported from.

    Returns (actor, metadata["training"]). ``log_std``: the exploration log std to give it
    (one value or four). Raises ValueError for a file that is not a gaprt point policy, or
    whose graph this version does not know how to read.
    """
    import onnx
    from onnx import numpy_helper

    path = Path(path)
    m = onnx.load(str(path))
    props = {p.key: p.value for p in m.metadata_props}
    if ONNX_METADATA_KEY not in props:
        raise ValueError(f"{path}: no gaprt metadata; not a model from `gaprt-train export`")
    meta = json.loads(props[ONNX_METADATA_KEY])
    if meta.get("kind") != "point":
        raise ValueError(f"{path} is a {meta.get('kind')} policy; only a point policy can start a teacher run")
    problems = validate_metadata(meta)
    if problems:
        raise ValueError(f"{path} does not follow this contract: " + "; ".join(problems))
    init = {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}
    nodes = list(m.graph.node)

    def scale_after(mean_name: str) -> np.ndarray:
        # Sub(x, mean) -> Mul(., scale): the folded rsqrt(var) of a RunningNorm
        sub = next(n for n in nodes if n.op_type == "Sub" and mean_name in n.input)
        mul = next(n for n in nodes if n.op_type == "Mul" and sub.output[0] in n.input)
        return init[next(i for i in mul.input if i != sub.output[0])]

    try:
        point_mm = [init[n.input[1]] for n in nodes if n.op_type == "MatMul" and "/encoder/" in n.output[0]]
        head = sorted({k.rsplit(".", 2)[1] for k in init if k.startswith("policy.head.")}, key=int)
        sd = {
            "point_norm.mean": init["policy.point_norm.mean"], "point_norm.var": _var_from_scale(scale_after("policy.point_norm.mean")),
            "proprio_norm.mean": init["policy.proprio_norm.mean"],
            "proprio_norm.var": _var_from_scale(scale_after("policy.proprio_norm.mean")),
            "mean_bias": init["policy.mean_bias"],
        }
        for j, w in enumerate(point_mm):  # MatMul(x, W) holds the Linear's weight transposed
            sd[f"encoder.net.{2 * j}.weight"] = w.T
            sd[f"encoder.net.{2 * j}.bias"] = init[f"policy.encoder.net.{2 * j}.bias"]
        for i in head:
            sd[f"head.{i}.weight"] = init[f"policy.head.{i}.weight"]
            sd[f"head.{i}.bias"] = init[f"policy.head.{i}.bias"]
    except (KeyError, StopIteration, IndexError) as e:
        raise ValueError(f"{path}: the graph does not have the layout `gaprt-train export` writes ({e!r})") from e
    point_widths = tuple(int(w.shape[1]) for w in point_mm)
    hidden = tuple(int(sd[f"head.{i}.weight"].shape[0]) for i in head[:-1])
    actor = PointPolicy(point_widths, hidden, log_std)
    state = {k: torch.from_numpy(np.array(v, dtype=np.float32)) for k, v in sd.items()}
    for name in ("point_norm", "proprio_norm"):
        state[f"{name}.count"] = torch.tensor(OBS_COUNT, dtype=torch.float64)
    state["log_std"] = actor.log_std.detach().clone()
    actor.load_state_dict(state)
    actor.eval()
    if check:
        _check_against_graph(actor, path)
    return actor, dict(meta.get("training") or {})


def _check_against_graph(actor: PointPolicy, path: Path, n: int = 256, tol: float = 1e-4) -> None:
    """Raise unless the torch actor's deterministic action matches the graph's."""
    import onnxruntime as ort

    from .export import torch_point_reference

    rng = np.random.default_rng(0)
    pts = (rng.normal(size=(n, N_GAP_POINTS, 3)) * [1.5, 0.4, 0.4] + [2.0, 0.0, 0.0]).astype(np.float32)
    pro = (rng.normal(size=(n, PROPRIO_DIM)) * 0.5).astype(np.float32)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    want = sess.run(["action"], {"gap_points": pts, "proprio": pro})[0]
    got, _ = torch_point_reference(actor, pts, pro)
    err = float(np.max(np.abs(got - want)))
    if not err <= tol:
        raise ValueError(f"{path}: the imported actor differs from the graph by {err:.2e} in action (tolerance {tol})")


def is_onnx(path: str | Path) -> bool:
    """Whether a run argument names an ONNX file (rather than a run or a checkpoint)."""
    return Path(path).suffix == ".onnx"
