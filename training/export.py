"""Export a trained policy to ONNX with the contract's metadata.

The graph holds the observation normalisation and the action mapping; outputs are
``action`` (normalised, [-1, 1]) and ``command`` (thrust-to-weight, body rates rad/s).
The pixel student also takes ``h_in`` and returns ``h_out`` (its GRU state).
"""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import torch

from gaprt.contract import IMAGE_SHAPE, N_GAP_POINTS, ONNX_METADATA_KEY, PROPRIO_DIM, ModelMetadata

from .networks import DeterministicPointPolicy, PointPolicy
from .runlog import checkpoint_file


def export_point_policy(actor: PointPolicy, out: str | Path, training: dict, model: torch.nn.Module | None = None) -> Path:
    """Write ``out`` (.onnx) from a point actor; ``training`` goes into the metadata. ``model``: the
    module to trace instead of the actor's :class:`DeterministicPointPolicy` (a wrapper around it)."""
    import onnx

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model = (DeterministicPointPolicy(actor) if model is None else model).eval()
    pts = torch.zeros(1, N_GAP_POINTS, 3)
    pro = torch.zeros(1, PROPRIO_DIM)
    torch.onnx.export(model, (pts, pro), str(out), input_names=["gap_points", "proprio"],
                      output_names=["action", "command"],
                      dynamic_axes={"gap_points": {0: "batch"}, "proprio": {0: "batch"},
                                    "action": {0: "batch"}, "command": {0: "batch"}},
                      opset_version=17, dynamo=False)
    m = onnx.load(str(out))
    meta = ModelMetadata.for_kind("point", training=training)
    entry = m.metadata_props.add()
    entry.key, entry.value = ONNX_METADATA_KEY, meta.to_json()
    onnx.checker.check_model(m)
    onnx.save(m, str(out))
    return out


def torch_point_reference(actor: PointPolicy, pts: np.ndarray, pro: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The torch policy's deterministic (action, command), for comparing with the ONNX graph."""
    with torch.no_grad():
        a, c = DeterministicPointPolicy(actor).eval()(torch.from_numpy(pts), torch.from_numpy(pro))
    return a.numpy(), c.numpy()


def export_pixel_policy(student, out: str | Path, training: dict) -> Path:
    """Write ``out`` (.onnx) from a :class:`training.student.PixelPolicy`.

    Inputs ``image [B, 2, 128, 128]`` (depth m, mask), ``proprio [B, 12]``, ``h_in [1, B, H]``;
    outputs ``action`` (normalised), ``command`` (physical) and ``h_out`` (the GRU state to
    feed back as the next ``h_in``; zeros at an episode start). Depth scaling, proprio
    normalisation and the action mapping are inside the graph; the metadata carries the
    camera model and the recurrent-state names (``ModelMetadata.for_kind("pixel")``).
    """
    import copy

    import onnx

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model = copy.deepcopy(student).cpu().eval()
    img = torch.zeros(1, *IMAGE_SHAPE)
    pro = torch.zeros(1, PROPRIO_DIM)
    h = torch.zeros(1, 1, model.hidden)
    with warnings.catch_warnings():
        # benign here: the tracer's shape checks inside nn.GRU, and the GRU batch-size advice
        # (the initial state is an explicit input, h_in, so any batch size runs)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", message=".*variable length with GRU.*")
        torch.onnx.export(model, (img, pro, h), str(out), input_names=["image", "proprio", "h_in"],
                          output_names=["action", "command", "h_out"],
                          dynamic_axes={"image": {0: "batch"}, "proprio": {0: "batch"}, "h_in": {1: "batch"},
                                        "action": {0: "batch"}, "command": {0: "batch"}, "h_out": {1: "batch"}},
                          opset_version=17, dynamo=False)
    m = onnx.load(str(out))
    meta = ModelMetadata.for_kind("pixel", hidden=model.hidden, training=training)
    entry = m.metadata_props.add()
    entry.key, entry.value = ONNX_METADATA_KEY, meta.to_json()
    onnx.checker.check_model(m)
    onnx.save(m, str(out))
    return out


def torch_pixel_reference(student, image: np.ndarray, proprio: np.ndarray, h: np.ndarray):
    """The torch student's (action, command, h_out) for one step, to compare with the ONNX graph."""
    with torch.no_grad():
        a, c, h_out = student.eval()(torch.from_numpy(image), torch.from_numpy(proprio), torch.from_numpy(h))
    return a.numpy(), c.numpy(), h_out.numpy()


def run_kind(run_dir: str | Path) -> str | None:
    """What ``run_dir/checkpoint.pt`` (or a checkpoint file) holds: "distill" (a pixel student), "pixel_rl" (the
    pixel-RL baseline), "teacher" (a point policy), "es" / "point_dagger" (a snapshot of ``gaprt-train es`` /
    ``point-dagger``, or a mean of them); None without a checkpoint."""
    path = checkpoint_file(run_dir)
    if not path.exists():
        return None
    ck = torch.load(path, weights_only=False, map_location="cpu")
    if ck.get("kind") in ("es", "point_dagger"):
        return ck["kind"]
    return "distill" if "student" in ck else "pixel_rl" if "pixel_rl" in ck else "teacher"


def is_distill_run(run_dir: str | Path) -> bool:
    """True when ``run_dir/checkpoint.pt`` is a distillation (pixel student) checkpoint."""
    return run_kind(run_dir) == "distill"


def export_run(run_dir: str | Path, out: str | Path) -> Path:
    """Export the policy of ``run_dir`` (its checkpoint.pt) to ``out``: the PPO teacher
    (point policy), the pixel student of a distillation run (``gaprt-train distill``) or the
    network of a pixel-RL run (``gaprt-train pixel-rl``)."""
    kind = run_kind(run_dir)
    if kind == "distill":
        from .distill import load_student, training_metadata

        student, ck = load_student(run_dir)
        side = ck["args"].get("mirror_side")
        if side:  # trained in the mirror-side frame: it flies wrapped (training.mirror_side)
            from .mirror_side import export_mirror_side

            return Path(export_mirror_side(student, out, training_metadata(ck, run_dir), side, source=str(run_dir)))
        return export_pixel_policy(student, out, training_metadata(ck, run_dir))
    if kind == "pixel_rl":
        from .pixel_ppo import load_pixel_rl

        net, ck = load_pixel_rl(run_dir)
        a = ck["args"]
        return export_pixel_policy(net, out, {
            "algorithm": "PPO from pixels" + (" + informed reset" if a.get("ir") else ""), "gaps": a["gaps"],
            "env_steps": int(ck["global_step"]), "wall_s": round(float(ck["wall_s"]), 1), "seed": a["seed"],
            "awareness_reward": bool(a.get("awareness", True)), "run": str(run_dir),
            "args": json.loads(json.dumps(a, default=str))})
    if kind in ("es", "point_dagger"):
        from .es import load_es_actor

        actor, ck = load_es_actor(run_dir)
        training = dict(ck["training"])
        if ck.get("averaged_from"):
            training["fine_tune"] = {**training["fine_tune"], "averaged_from": ck["averaged_from"]}
        return export_point_policy(actor, out, training)
    from .ppo import load_actor

    actor, ck = load_actor(run_dir)
    args = ck["args"]
    curriculum = float(args.get("curriculum_start", 1.0)) > 1.0
    training = {"algorithm": "PPO" + (" + informed reset" if args.get("ir") else "")
                + (" + gap-size curriculum" if curriculum else ""), "gaps": args["gaps"],
                "curriculum_level": int(ck.get("curriculum_level", 0)),
                "env_steps": int(ck["global_step"]), "wall_s": round(float(ck["wall_s"]), 1),
                "seed": args["seed"], "awareness_reward": args["awareness"], "run": str(run_dir),
                "args": json.loads(json.dumps(args, default=str))}
    if ck.get("averaged_from"):  # `gaprt-train average`: the mean of these snapshots' weights
        training["averaged_from"] = ck["averaged_from"]
    return export_point_policy(actor, out, training)
