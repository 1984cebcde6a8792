"""The pixel student (torch): depth + mask image and proprioception -> action, with memory.

    image [B, 2, 128, 128] (depth m, mask 0/1)
      -> depth * 1 / CAMERA.max_depth_m (inside the graph, so the ONNX input is in metres)
      -> CNN (stride-4 stem, three stride-2 3x3 convs, ELU) -> 4 x 4 x 64 -> Linear -> ELU -> [B, F]
    proprio [B, 12] -> RunningNorm (buffers: they travel with checkpoints and into ONNX)
    concat -> one GRU layer (hidden H) -> MLP head -> pre-squash action (+ hover bias)
      -> tanh -> action in [-1, 1] -> command (the contract's affine map)

Two ways to run it, same weights and the same numbers:

* :meth:`PixelPolicy.sequence` for training: chunks ``[B, T, ...]`` from an initial
  hidden state ``h0 [1, B, H]`` (truncated BPTT), with optional per-step episode-start
  flags that zero the state *before* that step.
* :meth:`PixelPolicy.forward` (= :meth:`step`) for deployment and export: one step,
  ``(image, proprio, h_in) -> (action, command, h_out)``.

With ``aux_dim > 0`` the student also has an auxiliary head, GRU output -> :func:`gap_moments` of
the gap (its centre and spread in the body frame), trained beside the action in distillation
(``--aux-weight``) so that the encoder is taught where the gap is; it is not part of
:meth:`step`, so the exported graph and the deployed policy are the same without it.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from gaprt.contract import ACTION_DIM, CAMERA, COMMAND_HIGH, COMMAND_LOW, IMAGE_SHAPE, PROPRIO_DIM

from .networks import RunningNorm, mlp

GAP_MOMENT_DIM = 9
GAP_CENTRE_SCALE_M = 2.0  # the centre's coordinates are divided by this
GAP_SPREAD_SCALE_M2 = 0.03  # the second moments by this (the hard gaps' 32 points: largest eigenvalue 0.025-0.054 m^2)
_UPPER = np.triu_indices(3)


def gap_moments(points: np.ndarray) -> np.ndarray:
    """The gap's first two moments, the auxiliary head's target: ``points`` [N, K, 3] (the gap edge's
    points, body FRD, m; e.g. ``obs["gap_points"]``) -> [N, 9] float32 = centre [N, 3] / 2 m and the
    upper triangle (xx, xy, xz, yy, yz, zz) of the points' covariance about it / 0.03 m^2.

    Invariant to the points' order, so a gap rolled by 180 deg (the same hole for the rectangle,
    the rhombus, the ellipse and the parallelogram) has one target; the covariance's principal
    axis is the gap's long side, the bank it needs, and its smallest the wall's normal."""
    p = np.asarray(points, dtype=np.float64)
    c = p.mean(axis=1)
    d = p - c[:, None]
    cov = np.einsum("nki,nkj->nij", d, d) / p.shape[1]
    return np.concatenate([c / GAP_CENTRE_SCALE_M, cov[:, _UPPER[0], _UPPER[1]] / GAP_SPREAD_SCALE_M2],
                          axis=1).astype(np.float32)


class PixelEncoder(nn.Module):
    """Light CNN for [B, 2, 128, 128] (depth already scaled to [0, 1], mask 0/1) -> [B, feature_dim].

    Conv 2->c0 k4 s4 (128 -> 32), then c_i k3 s2 p1 (32 -> 16 -> 8 -> 4), ELU after each;
    flatten 4 x 4 x c_last -> Linear -> ELU."""

    def __init__(self, channels: tuple[int, ...] = (16, 32, 64, 64), feature_dim: int = 128,
                 image_shape: tuple[int, int, int] = IMAGE_SHAPE):
        super().__init__()
        c_in, h, w = image_shape
        layers: list[nn.Module] = [nn.Conv2d(c_in, channels[0], kernel_size=4, stride=4), nn.ELU()]
        h, w = h // 4, w // 4
        for a, b in zip(channels[:-1], channels[1:]):
            layers += [nn.Conv2d(a, b, kernel_size=3, stride=2, padding=1), nn.ELU()]
            h, w = (h + 1) // 2, (w + 1) // 2
        self.conv = nn.Sequential(*layers)
        self.fc = nn.Linear(channels[-1] * h * w, feature_dim)
        self.act = nn.ELU()
        self.out_dim = feature_dim
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                nn.init.orthogonal_(m.weight, gain=math.sqrt(2))
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.fc(self.conv(x).flatten(1)))


class PixelPolicy(nn.Module):
    """Pixel student: CNN + proprioception -> GRU (1 layer) -> MLP -> tanh (see module doc)."""

    def __init__(self, hidden: int = 128, channels: tuple[int, ...] = (16, 32, 64, 64), feature_dim: int = 128,
                 head: tuple[int, ...] = (128,), init_action: torch.Tensor | None = None, aux_dim: int = 0):
        super().__init__()
        self.hidden = int(hidden)
        self.aux_dim = int(aux_dim)
        self.encoder = PixelEncoder(tuple(channels), feature_dim)
        self.proprio_norm = RunningNorm(PROPRIO_DIM)
        self.gru = nn.GRU(self.encoder.out_dim + PROPRIO_DIM, self.hidden, num_layers=1)
        self.head = mlp([self.hidden, *head, ACTION_DIM], out_gain=0.01)
        # training only (gap_moments from the GRU output); not in step(), so not exported
        self.aux_head = mlp([self.hidden, 64, self.aux_dim]) if self.aux_dim else None
        # per-channel input scale: depth m -> [0, 1], mask unchanged
        scale = torch.ones(IMAGE_SHAPE[0], 1, 1)
        scale[0] = 1.0 / CAMERA.max_depth_m
        self.register_buffer("image_scale", scale)
        # bias of the pre-squash output so that the initial policy hovers (atanh of the hover action)
        bias = torch.zeros(ACTION_DIM) if init_action is None else torch.atanh(
            torch.as_tensor(init_action, dtype=torch.float32).clamp(-0.999, 0.999))
        self.register_buffer("mean_bias", bias.float())
        self.register_buffer("cmd_mid", torch.tensor((COMMAND_HIGH + COMMAND_LOW) / 2, dtype=torch.float32))
        self.register_buffer("cmd_half", torch.tensor((COMMAND_HIGH - COMMAND_LOW) / 2, dtype=torch.float32))

    # --- pieces --------------------------------------------------------------------------
    def initial_state(self, batch: int) -> torch.Tensor:
        """Zero GRU state [1, batch, hidden] (an episode start)."""
        return torch.zeros(1, batch, self.hidden)

    def features(self, image: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """[N, 2, H, W] (depth m, mask), [N, 12] -> GRU input [N, F + 12]."""
        return torch.cat([self.encoder(image * self.image_scale), self.proprio_norm(proprio)], dim=-1)

    def to_command(self, action: torch.Tensor) -> torch.Tensor:
        return self.cmd_mid + self.cmd_half * action

    def update_norms(self, proprio: torch.Tensor) -> None:
        self.proprio_norm.update(proprio.reshape(-1, PROPRIO_DIM))

    # --- one step (deployment, export) ----------------------------------------------------
    def step(self, image: torch.Tensor, proprio: torch.Tensor, h: torch.Tensor):
        """One control step: image [B, 2, H, W], proprio [B, 12], h [1, B, hidden]
        -> (action [B, 4] in [-1, 1], command [B, 4] physical, h_out [1, B, hidden])."""
        x = self.features(image, proprio)
        y, h_out = self.gru(x.unsqueeze(0), h)
        action = torch.tanh(self.head(y[0]) + self.mean_bias)
        return action, self.to_command(action), h_out

    forward = step

    # --- sequences (training) -------------------------------------------------------------
    def sequence(self, image: torch.Tensor, proprio: torch.Tensor, h0: torch.Tensor | None = None,
                 starts: torch.Tensor | None = None, outputs: bool = False):
        """Run chunks: image [B, T, 2, H, W], proprio [B, T, 12], h0 [1, B, hidden] (None: zeros),
        starts [B, T] bool (True: step t is the first of an episode, the state is zeroed
        before it; None: no resets). Returns (pre-squash action [B, T, 4], h_T [1, B, hidden]),
        and with ``outputs`` also the GRU outputs [B, T, hidden] (what the heads read).

        The CNN runs once over all B*T frames; the GRU runs over the longest stretches
        without a reset in any chunk (one cuDNN/MKL call each), zeroing the state of the
        chunks that start an episode at each boundary."""
        B, T = image.shape[:2]
        # channels-last frames: ~1.4x faster CNN training on CPU (oneDNN); same numbers
        frames = image.reshape(B * T, *image.shape[2:]).contiguous(memory_format=torch.channels_last)
        x = self.features(frames, proprio.reshape(B * T, -1))
        x = x.reshape(B, T, -1).transpose(0, 1)  # [T, B, F]
        h = self.initial_state(B).to(x) if h0 is None else h0
        if starts is None:
            y, h = self.gru(x, h)
        else:
            keep = (~starts.bool()).to(x.dtype).transpose(0, 1)  # [T, B]: 0 where the state resets
            cuts = [0] + [t for t in range(1, T) if bool((keep[t] == 0).any())] + [T]
            h = h * keep[0].view(1, B, 1)
            ys = []
            for a, b in zip(cuts[:-1], cuts[1:]):
                if a > 0:
                    h = h * keep[a].view(1, B, 1)
                y, h = self.gru(x[a:b], h)
                ys.append(y)
            y = torch.cat(ys, dim=0)
        pre = self.head(y) + self.mean_bias  # [T, B, 4]
        if outputs:
            return pre.transpose(0, 1), h, y.transpose(0, 1)
        return pre.transpose(0, 1), h


@torch.no_grad()
def grow_student(src: PixelPolicy, channels: tuple[int, ...] | None = None, feature_dim: int | None = None,
                 hidden: int | None = None) -> PixelPolicy:
    """A wider copy of ``src`` that computes exactly what ``src`` does: more CNN channels per layer
    (``channels``, as many layers), encoder features (``feature_dim``) and GRU units (``hidden``),
    each at least ``src``'s (None: the same). The head keeps its widths (only its input widens).

    Every new unit takes fresh weights (its layer's own initialisation) from all of its inputs and
    sends zero weights to the old units and the head, so its activity changes nothing at first, yet
    the weights out of it get gradients (random in, zero out): the extra capacity is trained from the
    function ``src`` was. A state of ``src`` (e.g. a stored chunk's h0) is one of the grown student
    padded with zeros: the new units at rest.
    Proprioception statistics, the hover bias and an auxiliary head (its input widened) carry over."""
    old_ch = tuple(int(m.out_channels) for m in src.encoder.conv if isinstance(m, nn.Conv2d))
    channels = old_ch if channels is None else tuple(int(c) for c in channels)
    F0, H0 = src.encoder.out_dim, src.hidden
    F, H = F0 if feature_dim is None else int(feature_dim), H0 if hidden is None else int(hidden)
    if len(channels) != len(old_ch) or any(c < o for c, o in zip(channels, old_ch)) or F < F0 or H < H0:
        raise ValueError(f"grow_student: the new network ({channels}, features {F}, hidden {H}) must be at least "
                         f"the source's ({old_ch}, features {F0}, hidden {H0}) in every layer, with as many layers")
    head = tuple(int(m.out_features) for m in src.head if isinstance(m, nn.Linear))[:-1]
    new = PixelPolicy(H, channels, F, head, aux_dim=src.aux_dim)
    ar = torch.arange
    gates = lambda n_old, n_new: torch.cat([g * n_new + ar(n_old) for g in range(3)])  # noqa: E731  (r, z, n)
    convs = [n for n, m in new.encoder.conv.named_children() if isinstance(m, nn.Conv2d)]
    spatial = new.encoder.fc.in_features // channels[-1]
    maps = {}  # parameter name -> (new indices of the old outputs, new indices of the old inputs or None)
    c_in = ar(IMAGE_SHAPE[0])
    for name, c_old in zip(convs, old_ch):
        maps[f"encoder.conv.{name}"] = (ar(c_old), c_in)
        c_in = ar(c_old)
    maps["encoder.fc"] = (ar(F0), ar(old_ch[-1] * spatial))  # channel-major flatten: the old channels come first
    maps["gru.weight_ih_l0"] = (gates(H0, H), torch.cat([ar(F0), F + ar(PROPRIO_DIM)]))
    maps["gru.weight_hh_l0"] = (gates(H0, H), ar(H0))
    maps["gru.bias_ih_l0"] = maps["gru.bias_hh_l0"] = (gates(H0, H), None)
    lin = [n for n, m in new.head.named_children() if isinstance(m, nn.Linear)]
    maps[f"head.{lin[0]}"] = (ar(new.head[int(lin[0])].out_features), ar(H0))
    if new.aux_head is not None:
        first = next(n for n, m in new.aux_head.named_children() if isinstance(m, nn.Linear))
        maps[f"aux_head.{first}"] = (ar(new.aux_head[int(first)].out_features), ar(H0))
    old_state = src.state_dict()
    state = new.state_dict()
    for key, t in state.items():
        o = old_state[key]
        if o.shape == t.shape:  # not widened (every map is the identity then)
            t.copy_(o)
            continue
        base, _, kind = key.rpartition(".")
        rows, cols = maps.get(key) or maps[base]
        if kind == "bias" or cols is None:
            t[rows] = o
        else:
            t[rows] = 0.0  # the old units hear nothing from the new ones ...
            t[rows[:, None], cols] = o  # ... and what they heard before
    new.load_state_dict(state)
    new.eval()
    return new


def chunk_losses(student: PixelPolicy, image: torch.Tensor, proprio: torch.Tensor, label: torch.Tensor,
                 starts: torch.Tensor, valid: torch.Tensor, h0: torch.Tensor | None = None,
                 weight: torch.Tensor | None = None, aux: torch.Tensor | None = None) -> dict:
    """The losses of one batch of chunks, {"label": ..., "aux": ... or None}.

    "label", the behaviour-cloning loss: MSE between the student's squashed (normalised, [-1, 1])
    action and the teacher's normalised action ``label [B, T, 4]``, averaged over the ``valid [B, T]``
    steps only (weighted by ``weight [B, T]`` if given). The GRU starts from ``h0`` and is zeroed where
    ``starts`` is True (truncated BPTT over the chunk).
    "aux" (a student with an aux head, and ``aux [B, T, 9]`` given: :func:`gap_moments`, NaN where
    unknown): MSE of the head's prediction, over the valid steps whose target is known, unweighted;
    None when no step has one."""
    pre, _, y = student.sequence(image, proprio, h0, starts, outputs=True)
    se = (torch.tanh(pre) - label).pow(2).mean(-1)
    v = valid.to(se.dtype)
    if weight is not None:
        v = v * weight.to(se.dtype)
    out = {"label": (se * v).sum() / v.sum().clamp_min(1e-9), "aux": None}
    if aux is not None and student.aux_head is not None:
        known = valid.bool() & torch.isfinite(aux).all(-1)
        if bool(known.any()):
            out["aux"] = (student.aux_head(y[known]) - aux[known]).pow(2).mean()
    return out


def chunk_loss(student: PixelPolicy, image: torch.Tensor, proprio: torch.Tensor, label: torch.Tensor,
               starts: torch.Tensor, valid: torch.Tensor, h0: torch.Tensor | None = None,
               weight: torch.Tensor | None = None) -> torch.Tensor:
    """The behaviour-cloning loss of :func:`chunk_losses` (the action's, no auxiliary term)."""
    return chunk_losses(student, image, proprio, label, starts, valid, h0, weight)["label"]


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
