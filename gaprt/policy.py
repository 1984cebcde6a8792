"""An ONNX policy that meets the contract: pure observation -> action, no I/O.

Used by the runtime (``gaprt fly``) and by offline evaluation (``gaprt-train evaluate``),
so both run the very same inference code.
"""
from __future__ import annotations

import json

import numpy as np

from . import contract


class ContractMismatch(ValueError):
    """The model's metadata disagrees with this runtime's contract."""


class OnnxPolicy:
    """Load an exported policy, check its metadata, and run it on batches.

    ``__call__(obs)`` takes the contract's observation dict (``gap_points`` and
    ``proprio`` for a point policy; ``image`` and ``proprio`` for a pixel policy) with a
    leading batch axis and returns ``(action [B, 4] normalised, command [B, 4] physical)``.
    A pixel policy carries its GRU state between calls; ``reset(mask)`` zeroes it for
    the envs that start a new episode.
    """

    def __init__(self, path: str, threads: int = 1):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            self.session = ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime's own exception types
            raise ValueError(f"{path}: cannot load as an ONNX model: {e}") from None
        meta_map = self.session.get_modelmeta().custom_metadata_map
        if contract.ONNX_METADATA_KEY not in meta_map:
            raise ContractMismatch(f"{path}: no '{contract.ONNX_METADATA_KEY}' metadata; not a gaprt policy")
        self.meta = json.loads(meta_map[contract.ONNX_METADATA_KEY])
        problems = contract.validate_metadata(self.meta)
        names_in = {i.name for i in self.session.get_inputs()}
        names_out = {o.name for o in self.session.get_outputs()}
        want_in = set(self.meta.get("inputs", {}))
        if names_in != want_in:
            problems.append(f"graph inputs {sorted(names_in)} != metadata inputs {sorted(want_in)}")
        need_out = {"action", "command"} | ({"h_out"} if self.meta.get("kind") == "pixel" else set())
        if not need_out <= names_out:
            problems.append(f"graph outputs {sorted(names_out)} lack {sorted(need_out - names_out)}")
        if problems:
            raise ContractMismatch(f"{path}: model does not meet the runtime contract:\n  - " + "\n  - ".join(problems))
        self.path = str(path)
        self.kind = self.meta["kind"]
        self.recurrent = self.kind == "pixel"
        self._h = None
        if self.recurrent:
            shape = self.meta["recurrent_state"]["shape"]
            self.hidden = int(shape[-1])
        self._out_names = ["action", "command"] + (["h_out"] if self.recurrent else [])

    @property
    def input_names(self) -> list[str]:
        return list(self.meta["inputs"])

    def reset(self, batch: int, mask: np.ndarray | None = None) -> None:
        """Zero the recurrent state of all envs (``mask=None``) or of those in ``mask``."""
        if not self.recurrent:
            return
        if self._h is None or self._h.shape[1] != batch or mask is None:
            self._h = np.zeros((1, batch, self.hidden), np.float32)
        else:
            self._h[:, np.asarray(mask, dtype=bool)] = 0.0

    def __call__(self, obs: dict) -> tuple[np.ndarray, np.ndarray]:
        feeds = {k: np.ascontiguousarray(obs[k], dtype=np.float32) for k in self.meta["inputs"] if k != "h_in"}
        if self.recurrent:
            b = next(iter(feeds.values())).shape[0]
            if self._h is None or self._h.shape[1] != b:
                self.reset(b)
            feeds["h_in"] = self._h
        out = self.session.run(self._out_names, feeds)
        if self.recurrent:
            self._h = out[2]
        return out[0], out[1]
