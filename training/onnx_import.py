"""Read a shipped policy back from its ONNX file into torch: a point actor or a pixel student.

A run directory is training output and stays out of git, so it can be gone when the next
session starts; the shipped ONNX models are what is always there. This module inverts
:func:`training.export.export_point_policy`, so a fine-tune can start from
``models/point_hard.onnx`` itself (``gaprt-train teacher --init-from models/point_hard.onnx``);
:func:`pixel_student_from_onnx` inverts :func:`training.export.export_pixel_policy`, so a
distillation can start from ``models/pixel.onnx`` (``gaprt-train distill --init-from``).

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


def model_kind(path: str | Path) -> str:
    """The ``kind`` ("point" or "pixel") in a gaprt ONNX file's metadata; ValueError for another file."""
    import onnx

    props = {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
    if ONNX_METADATA_KEY not in props:
        raise ValueError(f"{path}: no gaprt metadata; not a model from `gaprt-train export`")
    return str(json.loads(props[ONNX_METADATA_KEY]).get("kind"))


def _load_graph(path: Path, kind: str) -> tuple[dict, dict, list]:
    """(metadata, initializers by name, nodes) of a gaprt ONNX file of ``kind``; ValueError otherwise."""
    import onnx
    from onnx import numpy_helper

    m = onnx.load(str(path))
    props = {p.key: p.value for p in m.metadata_props}
    if ONNX_METADATA_KEY not in props:
        raise ValueError(f"{path}: no gaprt metadata; not a model from `gaprt-train export`")
    meta = json.loads(props[ONNX_METADATA_KEY])
    if meta.get("kind") != kind:
        raise ValueError(f"{path} is a {meta.get('kind')} policy; a {kind} policy is needed here")
    problems = validate_metadata(meta)
    if problems:
        raise ValueError(f"{path} does not follow this contract: " + "; ".join(problems))
    return meta, {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}, list(m.graph.node)


def _norm_scale(nodes: list, init: dict, mean_name: str) -> np.ndarray:
    """The folded rsqrt(var) of a RunningNorm: the constant of the Mul after Sub(x, mean)."""
    sub = next(n for n in nodes if n.op_type == "Sub" and mean_name in n.input)
    mul = next(n for n in nodes if n.op_type == "Mul" and sub.output[0] in n.input)
    return init[next(i for i in mul.input if i != sub.output[0])]


def point_actor_from_onnx(path: str | Path, log_std: float | tuple = -2.3, check: bool = True) -> tuple[PointPolicy, dict]:
    """The point actor an ONNX file (from ``gaprt-train export``) was exported from.

    Returns (actor, metadata["training"]). ``log_std``: the exploration log std to give it
    (one value or four). Raises ValueError for a file that is not a gaprt point policy, or
    whose graph this version does not know how to read.
    """
    path = Path(path)
    meta, init, nodes = _load_graph(path, "point")

    def scale_after(mean_name: str) -> np.ndarray:
        return _norm_scale(nodes, init, mean_name)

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
        _check_against_graph(actor, path, (meta.get("training") or {}).get("mirror_side"))
    return actor, dict(meta.get("training") or {})


def _check_against_graph(actor: PointPolicy, path: Path, wrapped: dict | None = None, n: int = 256,
                         tol: float = 1e-4) -> None:
    """Raise unless the torch actor's deterministic action (``wrapped``: in :class:`training.mirror_side.
    MirrorSidePoint` with these settings) matches the graph's. Half the inputs are edges of rolled ellipses,
    so that a wrapper flies some of them mirrored."""
    import onnxruntime as ort

    from .networks import DeterministicPointPolicy

    rng = np.random.default_rng(0)
    pts = (rng.normal(size=(n, N_GAP_POINTS, 3)) * [1.5, 0.4, 0.4] + [2.0, 0.0, 0.0]).astype(np.float32)
    ang = np.linspace(0.0, 2.0 * np.pi, N_GAP_POINTS, endpoint=False)
    roll = rng.uniform(-1.5, 1.5, n // 2)[:, None]
    y, z = 0.4 * np.cos(ang), 0.15 * np.sin(ang)
    pts[: n // 2] = np.stack([rng.uniform(1.0, 3.0, (n // 2, 1)) + 0 * ang, y * np.cos(roll) - z * np.sin(roll),
                              y * np.sin(roll) + z * np.cos(roll)], -1)
    pro = (rng.normal(size=(n, PROPRIO_DIM)) * 0.5).astype(np.float32)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    want = sess.run(["action"], {"gap_points": pts, "proprio": pro})[0]
    model = DeterministicPointPolicy(actor)
    if wrapped:
        from .mirror_side import MirrorSidePoint

        model = MirrorSidePoint(model, **{k: v for k, v in wrapped.items() if k != "source"})
    with torch.no_grad():
        got = model.eval()(torch.from_numpy(pts), torch.from_numpy(pro))[0].numpy()
    err = float(np.max(np.abs(got - want)))
    if not err <= tol:
        raise ValueError(f"{path}: the imported actor differs from the graph by {err:.2e} in action (tolerance {tol})")


def is_onnx(path: str | Path) -> bool:
    """Whether a run argument names an ONNX file (rather than a run or a checkpoint)."""
    return Path(path).suffix == ".onnx"


def pixel_student_from_onnx(path: str | Path, check: bool = True):
    """The pixel student (:class:`training.student.PixelPolicy`) an ONNX file was exported from.

    Returns (student, metadata["training"]). The GRU comes back from the graph's GRU node (ONNX
    gate order z, r, h; torch's r, z, n); the proprioception statistics from the folded
    normalisation, with a sample count of :data:`OBS_COUNT` (not in the graph). Raises
    ValueError for a file that is not a gaprt pixel policy or a graph of another layout; with
    ``check`` also unless the student reproduces the graph's action and GRU state. From a
    :mod:`training.mirror_side` graph it returns the student inside (the check then runs it wrapped).
    """
    from .student import PixelPolicy

    path = Path(path)
    meta, init, nodes = _load_graph(path, "pixel")
    wrapped = (meta.get("training") or {}).get("mirror_side")  # training.mirror_side: the same names inside
    try:
        gru = next(n for n in nodes if n.op_type == "GRU")
        attrs = {a.name: a for a in gru.attribute}
        if int(getattr(attrs.get("linear_before_reset"), "i", 0)) != 1:
            raise ValueError(f"{path}: a GRU without linear_before_reset is not torch's GRU")
        W, R, B = (init[gru.input[i]] for i in (1, 2, 3))
        hidden = int(R.shape[-1])
        order = np.concatenate([np.arange(hidden) + g * hidden for g in (1, 0, 2)])  # (z, r, h) -> (r, z, n)
        convs = sorted({int(k.split(".")[2]) for k in init if k.startswith("encoder.conv.")})
        heads = sorted({int(k.split(".")[1]) for k in init if k.startswith("head.")})
        sd = {k: init[k] for k in init if k.startswith(("encoder.", "head."))}
        sd.update({"gru.weight_ih_l0": W[0][order], "gru.weight_hh_l0": R[0][order],
                   "gru.bias_ih_l0": B[0, :3 * hidden][order], "gru.bias_hh_l0": B[0, 3 * hidden:][order],
                   "proprio_norm.mean": init["proprio_norm.mean"],
                   "proprio_norm.var": _var_from_scale(_norm_scale(nodes, init, "proprio_norm.mean"))})
        for k in ("image_scale", "mean_bias", "cmd_mid", "cmd_half"):
            sd[k] = init[k]
        channels = tuple(int(init[f"encoder.conv.{i}.weight"].shape[0]) for i in convs)
        feature_dim = int(init["encoder.fc.weight"].shape[0])
        head = tuple(int(init[f"head.{i}.weight"].shape[0]) for i in heads[:-1])
    except (KeyError, StopIteration, IndexError) as e:
        raise ValueError(f"{path}: the graph does not have the layout `gaprt-train export` writes ({e!r})") from e
    student = PixelPolicy(hidden, channels, feature_dim, head)
    state = {k: torch.from_numpy(np.array(v, dtype=np.float32)) for k, v in sd.items()}
    state["proprio_norm.count"] = torch.tensor(OBS_COUNT, dtype=torch.float64)
    student.load_state_dict(state)
    student.eval()
    if check:
        if wrapped:
            from .mirror_side import MirrorSideStudent

            _check_pixel_against_graph(MirrorSideStudent(student, wrapped["mirror"], wrapped["min_pixels"]), path)
        else:
            _check_pixel_against_graph(student, path)
    return student, dict(meta.get("training") or {})


def _check_pixel_against_graph(student, path: Path, n: int = 8, tol: float = 1e-4) -> None:
    """Raise unless the torch student's (action, h_out) over a few steps match the graph's."""
    import onnxruntime as ort

    from gaprt.contract import IMAGE_SHAPE

    from .export import torch_pixel_reference

    rng = np.random.default_rng(0)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    h_t = h_o = np.zeros((1, n, student.hidden), np.float32)
    err = 0.0
    for _ in range(3):
        img = np.concatenate([rng.uniform(0.2, 8.0, (n, 1, *IMAGE_SHAPE[1:])),
                              rng.random((n, 1, *IMAGE_SHAPE[1:])) < 0.2], axis=1).astype(np.float32)
        pro = (rng.normal(size=(n, PROPRIO_DIM)) * 0.5).astype(np.float32)
        a_o, _, h_o = sess.run(["action", "command", "h_out"], {"image": img, "proprio": pro, "h_in": h_o})
        a_t, _, h_t = torch_pixel_reference(student, img, pro, h_t)
        err = max(err, float(np.max(np.abs(a_t - a_o))), float(np.max(np.abs(h_t - h_o))))
    if not err <= tol:
        raise ValueError(f"{path}: the imported student differs from the graph by {err:.2e} (tolerance {tol})")
