"""Export a trained policy to ONNX with the contract's metadata.

The graph holds the observation normalisation and the action mapping; outputs are
``action`` (normalised, [-1, 1]) and ``command`` (thrust-to-weight, body rates rad/s).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from gaprt.contract import N_GAP_POINTS, ONNX_METADATA_KEY, PROPRIO_DIM, ModelMetadata

from .networks import DeterministicPointPolicy, PointPolicy


def export_point_policy(actor: PointPolicy, out: str | Path, training: dict) -> Path:
    """Write ``out`` (.onnx) from a point actor; ``training`` goes into the metadata."""
    import onnx

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model = DeterministicPointPolicy(actor).eval()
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


def export_run(run_dir: str | Path, out: str | Path) -> Path:
    """Export the teacher of ``run_dir`` (its checkpoint.pt) to ``out``."""
    from .ppo import load_actor

    actor, ck = load_actor(run_dir)
    args = ck["args"]
    training = {"algorithm": "PPO" + (" + informed reset" if args.get("ir") else ""), "gaps": args["gaps"],
                "env_steps": int(ck["global_step"]), "wall_s": round(float(ck["wall_s"]), 1),
                "seed": args["seed"], "awareness_reward": args["awareness"], "run": str(run_dir),
                "args": json.loads(json.dumps(args, default=str))}
    return export_point_policy(actor, out, training)
