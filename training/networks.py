"""Policy and value networks (torch). Normalisation statistics live inside the modules,
so they travel with checkpoints and into the exported ONNX graph.

PointPolicy: PointNet-style gap-point encoder (shared MLP per point, global max-pool,
invariant to point order) fused with the proprioception by an MLP; a Gaussian over
pre-squash actions, squashed by tanh to [-1, 1].
"""
from __future__ import annotations

import math

import torch
from torch import nn

from gaprt.contract import ACTION_DIM, COMMAND_HIGH, COMMAND_LOW, PROPRIO_DIM


class RunningNorm(nn.Module):
    """Running mean / variance of a feature vector (Chan's parallel update), stored as
    buffers. ``forward`` standardises and clips to +/- ``clip``."""

    CONSTANT_VAR = 1e-6  # variance below which a feature counts as constant in training (std < 1e-3)
    VAR_EPS = 1e-8  # added to the variance before the square root (training.onnx_import inverts it)

    def __init__(self, dim: int, clip: float = 10.0, eps: float = 1e-4):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.tensor(eps, dtype=torch.float64))
        self.clip = clip

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.reshape(-1, self.mean.shape[0]).double()
        b_mean, b_var, b_n = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        n = self.count + b_n
        delta = b_mean - self.mean.double()
        new_mean = self.mean.double() + delta * b_n / n
        m2 = self.var.double() * self.count + b_var * b_n + delta.pow(2) * self.count * b_n / n
        self.mean.copy_(new_mean.float())
        self.var.copy_((m2 / n).float())
        self.count.copy_(n)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # a feature that never varied in training (e.g. body-x/y specific force in a simulator
        # without drag) taught the network nothing: it reads 0, whatever a real sensor says.
        # Without this, 0.2 m/s^2 of accelerometer noise became +/-10 standard deviations.
        scale = torch.rsqrt(self.var + self.VAR_EPS) * (self.var > self.CONSTANT_VAR).to(self.var.dtype)
        return torch.clamp((x - self.mean) * scale, -self.clip, self.clip)


def mlp(sizes: list[int], act=nn.ELU, out_gain: float | None = None) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        lin = nn.Linear(sizes[i], sizes[i + 1])
        last = i == len(sizes) - 2
        nn.init.orthogonal_(lin.weight, gain=(out_gain if (last and out_gain is not None) else math.sqrt(2)))
        nn.init.zeros_(lin.bias)
        layers.append(lin)
        if not last:
            layers.append(act())
    return nn.Sequential(*layers)


class PointEncoder(nn.Module):
    """Shared per-point MLP then max over points, plus three closed-form summaries of the
    point set: its mean (the gap's centroid, a cue for aiming), its second moments and the
    orientation of its principal axis in the body y-z plane (the gap's roll relative to
    the body, a cue for aligning). ``forward(pts_norm, pts_m)``: the normalised points for
    the MLP, the raw points (body FRD, m) for the summaries; [B, P, 3] -> [B, out_dim].
    Every part is a symmetric function, so the encoding does not depend on point order."""

    N_SUMMARY = 3 + 6 + 2

    def __init__(self, widths: tuple[int, ...] = (32, 64)):
        super().__init__()
        self.net = mlp([3, *widths])
        self.out_dim = widths[-1] + self.N_SUMMARY
        self.act = nn.ELU()

    @staticmethod
    def summaries(pts: torch.Tensor) -> torch.Tensor:
        """[B, P, 3] body FRD m -> [B, 11]: mean (m), standard deviations along x y z (in
        10 cm), correlations xy xz yz, and (cos 2θ, sin 2θ) * eccentricity of the y-z
        principal axis (θ: the gap's long axis from body y, about body x)."""
        mean = pts.mean(dim=1)
        d = pts - mean.unsqueeze(1)
        x, y, z = d[..., 0], d[..., 1], d[..., 2]
        xx, yy, zz = (x * x).mean(1), (y * y).mean(1), (z * z).mean(1)
        xy, xz, yz = (x * y).mean(1), (x * z).mean(1), (y * z).mean(1)
        sx, sy, sz = (xx + 1e-8).sqrt(), (yy + 1e-8).sqrt(), (zz + 1e-8).sqrt()
        mom = torch.stack([10.0 * sx, 10.0 * sy, 10.0 * sz, xy / (sx * sy), xz / (sx * sz), yz / (sy * sz)], dim=-1)
        tr = yy + zz + 1e-6
        orient = torch.stack([(yy - zz) / tr, 2.0 * yz / tr], dim=-1)
        return torch.cat([mean, mom, orient], dim=-1)

    def forward(self, pts_norm: torch.Tensor, pts_m: torch.Tensor) -> torch.Tensor:
        # ELU is increasing, so max over points of ELU(h) == ELU(max over points of h): taking
        # the max first runs the last activation on [B, 64] instead of [B, 32, 64]. The same values;
        # the gradient differs only where ELU rounds distinct h < 0 to one value (it now goes to the largest)
        return torch.cat([self.act(self.net(pts_norm).amax(dim=1)), self.summaries(pts_m)], dim=-1)


class PointPolicy(nn.Module):
    """Actor: (gap_points [B, 32, 3], proprio [B, 12]) -> pre-squash Gaussian mean [B, 4]."""

    def __init__(self, point_widths=(32, 64), hidden=(128, 128), init_log_std: float | tuple = -0.5,
                 init_action: torch.Tensor | None = None):
        super().__init__()
        self.point_norm = RunningNorm(3)
        self.proprio_norm = RunningNorm(PROPRIO_DIM)
        self.encoder = PointEncoder(point_widths)
        self.head = mlp([self.encoder.out_dim + PROPRIO_DIM, *hidden, ACTION_DIM], out_gain=0.01)
        # one value, or one per action (thrust, roll rate, pitch rate, yaw rate)
        self.log_std = nn.Parameter(torch.ones(ACTION_DIM) * torch.as_tensor(init_log_std, dtype=torch.float32))
        # bias of the mean so that the initial policy hovers (atanh of the hover action)
        bias = torch.zeros(ACTION_DIM) if init_action is None else torch.atanh(init_action.clamp(-0.999, 0.999))
        self.register_buffer("mean_bias", bias.float())

    def features(self, pts: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.encoder(self.point_norm(pts), pts), self.proprio_norm(proprio)], dim=-1)

    def forward(self, pts: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(pts, proprio)) + self.mean_bias

    def update_norms(self, pts: torch.Tensor, proprio: torch.Tensor) -> None:
        self.point_norm.update(pts.reshape(-1, 3))
        self.proprio_norm.update(proprio)


def _previous_linear(key: str, state: dict) -> str | None:
    """The weight of the layer before ``key`` (``prefix.N.weight``) in the same Sequential, if any."""
    prefix, idx, _ = key.rsplit(".", 2)
    if not idx.isdigit():
        return None
    before = [int(k.rsplit(".", 2)[1]) for k in state
              if k.endswith(".weight") and k.rsplit(".", 2)[0] == prefix and k.rsplit(".", 2)[1].isdigit()
              and int(k.rsplit(".", 2)[1]) < int(idx) and state[k].dim() == 2]
    return f"{prefix}.{max(before)}.weight" if before else None


def grow_state_dict(src: dict[str, torch.Tensor], dst: nn.Module) -> tuple[dict[str, torch.Tensor], list[str]]:
    """Embed a smaller network's weights into ``dst``'s wider ones, preserving the function.

    For MLP chains (``nn.Sequential`` of Linear layers) whose new units are appended after the
    old ones (wider hidden layers): a weight's old block is copied, the new units' input weights
    (new rows, old inputs) keep ``dst``'s fresh initialisation, and every weight out of a new
    unit (new columns) is zero, so the new units contribute nothing until training moves those
    weights; new bias entries keep their fresh values. Tensors of equal shape are copied.
    Returns the state dict for ``dst`` and the names of the grown tensors. Raises
    ``ValueError`` where a tensor would shrink or change rank, or where a layer's input grows
    by other than its predecessor's output (the first layer's input: the observation, fixed)."""
    out, grown = {}, []
    own = dst.state_dict()
    missing = sorted(set(own) ^ set(src))
    if missing:
        raise ValueError(f"the networks differ in structure, not only in width: {missing}")
    for k, new in own.items():
        old = src[k]
        if old.dim() == 2 and new.dim() == 2 and new.shape[1] != old.shape[1]:
            prev = _previous_linear(k, own)
            if prev is None or new.shape[1] - old.shape[1] != own[prev].shape[0] - src[prev].shape[0]:
                raise ValueError(f"{k}: its input changes from {old.shape[1]} to {new.shape[1]}, which is not "
                                 f"a wider layer before it (the observation or a one-hot changed?)")
        if old.shape == new.shape:
            out[k] = old.clone()
            continue
        if old.dim() != new.dim() or any(a > b for a, b in zip(old.shape, new.shape)):
            raise ValueError(f"cannot grow {k} from {tuple(old.shape)} to {tuple(new.shape)}")
        t = new.clone()
        if t.dim() == 2:
            t[:, old.shape[1]:] = 0.0
            t[: old.shape[0], : old.shape[1]] = old
        else:
            t[tuple(slice(0, n) for n in old.shape)] = old
        out[k] = t
        grown.append(f"{k} {tuple(old.shape)} -> {tuple(new.shape)}")
    return out, grown


class ValueNet(nn.Module):
    """Critic on privileged state (asymmetric actor-critic) plus the geometry one-hot."""

    def __init__(self, state_dim: int, n_geometries: int, hidden=(256, 256)):
        super().__init__()
        self.n_geometries = n_geometries
        self.norm = RunningNorm(state_dim)
        self.net = mlp([state_dim + n_geometries, *hidden, 1], out_gain=1.0)

    def forward(self, state: torch.Tensor, gap_index: torch.Tensor) -> torch.Tensor:
        onehot = torch.nn.functional.one_hot(gap_index, self.n_geometries).float()
        return self.net(torch.cat([self.norm(state), onehot], dim=-1)).squeeze(-1)


def squashed_gaussian_logp(mean: torch.Tensor, log_std: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """log pi(a) for a = tanh(u), u ~ N(mean, exp(log_std)); summed over action dims."""
    var = torch.exp(2 * log_std)
    logp_u = -((u - mean) ** 2) / (2 * var) - log_std - 0.5 * math.log(2 * math.pi)
    # log |d tanh(u) / du| = log(1 - tanh(u)^2), computed stably
    log_det = 2.0 * (math.log(2.0) - u - torch.nn.functional.softplus(-2.0 * u))
    return (logp_u - log_det).sum(-1)


class DeterministicPointPolicy(nn.Module):
    """What ships: (gap_points, proprio) -> (action in [-1, 1], command in physical units)."""

    def __init__(self, policy: PointPolicy):
        super().__init__()
        self.policy = policy
        self.register_buffer("cmd_mid", torch.tensor((COMMAND_HIGH + COMMAND_LOW) / 2, dtype=torch.float32))
        self.register_buffer("cmd_half", torch.tensor((COMMAND_HIGH - COMMAND_LOW) / 2, dtype=torch.float32))

    def forward(self, gap_points: torch.Tensor, proprio: torch.Tensor):
        action = torch.tanh(self.policy(gap_points, proprio))
        return action, self.cmd_mid + self.cmd_half * action

