"""A pixel student that flies each gap on its better side: itself, or its mirror image (session 31).

The task is symmetric under the reflection y -> -y of the wall frame (``training.symmetry``): a
mirror-symmetric gap rolled by r reflects to the same gap rolled by -r. A learned student is not:
session 26's passes ~91.5% of the mirror-symmetric `hard` gaps rolled < 0 and ~86% of those
rolled > 0 (1000 episodes of each of seeds 0-3). Its mirror image, the student asked about the reflected
observation (image columns reversed, proprioception mirrored) with its action reflected back, flies
a task the way the student flies the task's reflection. Flying the mirror image where the gap is
rolled > 0 therefore flies both halves as the student flies the better one.

The side must come from what the policy sees, and be fixed for a flight (the GRU state is each
side's own). :class:`MirrorSideStudent` takes it from the gap's long axis at first sight: the
principal axis of the non-wall pixels inside the image circle (the mask channel), whose angle from
the image's u axis (towards +v) follows the gap roll in the simulator's start states (mean absolute
error 1.2 deg over 2000 mirror-symmetric tasks rolled 5-85 deg). At an episode's first frame that
shows at least ``min_pixels`` of the gap the side is latched: the mirror image where the axis angle
is > 0 (``mirror="positive"``) or < 0 (``"negative"``), the student elsewhere. Until then the
student flies. Near 0 and 90 deg of roll, where the sign is ambiguous, the two sides are nearly the
same task.

One network pass per step: a latched row's input is mirrored before the pass and its action after,
so the cost is the student's plus the moments of one mask. The recurrent state is the student's GRU
state with two more entries, the side and whether it is latched; zeros start an episode, as the
runtime contract asks, so ``gaprt fly`` and every evaluator run the wrapped graph unchanged.
"""
from __future__ import annotations

import torch
from torch import nn

from gaprt.contract import CAMERA
from .symmetry import ACTION_SIGN, PROPRIO_SIGN

MIRROR_SIDES = ("positive", "negative")
MIN_PIXELS = 8  # gap pixels a frame must show for the side to be latched (the simulator's start states show 30-100)


class GapAxis(nn.Module):
    """The gap's principal axis in a frame: ``forward(image [B, 2, H, W])`` -> (angle [B] rad of the
    axis of the non-wall pixels inside the image circle (the mask channel) from the image's u axis,
    towards +v, in (-pi/2, pi/2]; their count [B])."""

    def __init__(self):
        super().__init__()
        _, valid = CAMERA.pixel_rays()
        cu, cv = CAMERA.principal_px
        v = torch.arange(CAMERA.height, dtype=torch.float64) - cv
        u = torch.arange(CAMERA.width, dtype=torch.float64) - cu
        # the raw moments, separably: each row against (1, u, u^2), then the rows against (1, v, v^2)
        # (two small matrix products instead of a dozen full-image nodes)
        self.register_buffer("valid", torch.as_tensor(valid, dtype=torch.bool))
        self.register_buffer("u_powers", torch.stack([u ** 0, u, u ** 2], dim=-1).float())  # [W, 3]
        self.register_buffer("v_powers", torch.stack([v ** 0, v, v ** 2], dim=-1).float())  # [H, 3]

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        hole = ((image[:, 1] < 0.5) & self.valid).float()  # [B, H, W]
        m = (hole @ self.u_powers).transpose(1, 2) @ self.v_powers  # [B, 3, 3]: sum of u^i v^j
        n = m[:, 0, 0]
        e = m / n.clamp(min=1.0)[:, None, None]
        mu, mv = e[:, 1, 0], e[:, 0, 1]
        m20, m02, m11 = e[:, 2, 0] - mu * mu, e[:, 0, 2] - mv * mv, e[:, 1, 1] - mu * mv
        return 0.5 * torch.atan2(2.0 * m11, m20 - m02), n


def mirror_rows(image: torch.Tensor, proprio: torch.Tensor, flip: torch.Tensor,
                proprio_sign: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The observation with the rows ``flip`` [B] (bool) mirrored: image columns reversed (u -> -u is
    y -> -y: the principal point is the image's centre), proprioception times ``proprio_sign``."""
    return (torch.where(flip[:, None, None, None], image.flip(3), image),
            torch.where(flip[:, None], proprio * proprio_sign, proprio))


class MirrorSideStudent(nn.Module):
    """``student`` (a :class:`training.student.PixelPolicy`) or, per episode, its mirror image.

    ``forward(image [B, 2, H, W], proprio [B, 12], h [1, B, hidden + 2])`` -> (action [B, 4]
    normalised, command [B, 4] physical, h_out [1, B, hidden + 2]), as the student's ``step``."""

    def __init__(self, student: nn.Module, mirror: str = "positive", min_pixels: int = MIN_PIXELS):
        super().__init__()
        check_rule(mirror, min_pixels)
        self.student = student
        self.inner_hidden = int(student.hidden)
        self.hidden = self.inner_hidden + 2  # + side (1: mirror image), latched (1: side fixed)
        self.mirror = mirror
        self.min_pixels = int(min_pixels)
        self.axis = GapAxis()
        self.register_buffer("proprio_sign", torch.as_tensor(PROPRIO_SIGN))
        self.register_buffer("action_sign", torch.as_tensor(ACTION_SIGN))

    def forward(self, image: torch.Tensor, proprio: torch.Tensor, h: torch.Tensor):
        H = self.inner_hidden
        side, latched = h[0, :, H], h[0, :, H + 1]
        angle, n = self.axis(image)
        side, latched = latch(angle, n, side, latched, self.mirror, self.min_pixels)
        flip = side > 0.5
        img, pro = mirror_rows(image, proprio, flip, self.proprio_sign)
        action, _, h_gru = self.student.step(img, pro, h[..., :H])
        action = torch.where(flip[:, None], action * self.action_sign, action)
        h_out = torch.cat([h_gru, side[None, :, None], latched[None, :, None]], dim=-1)
        return action, self.student.to_command(action), h_out

    step = forward


def check_rule(mirror: str, min_pixels: int) -> None:
    if mirror not in MIRROR_SIDES:
        raise ValueError(f"mirror must be one of {MIRROR_SIDES}, got {mirror!r}")
    if min_pixels < 1:
        raise ValueError(f"min_pixels must be >= 1, got {min_pixels}")


def rolled(mirror: str) -> str:
    """The rule ``mirror``'s roll sign in words: "> 0" (positive) or "< 0" (negative)."""
    return "> 0" if mirror == "positive" else "< 0"


def pick_side(angle: torch.Tensor, mirror: str) -> torch.Tensor:
    """True where the rule ``mirror`` flies the mirror image, for gap axis angles ``angle`` (rad)."""
    return angle > 0.0 if mirror == "positive" else angle < 0.0


def latch(angle: torch.Tensor, n: torch.Tensor, side: torch.Tensor, latched: torch.Tensor, mirror: str,
          min_pixels: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The side-latch step, the graph's and distillation's: rows not yet ``latched`` whose frame shows at
    least ``min_pixels`` gap pixels (``n``) take the side of their axis ``angle``. Returns (side, latched),
    float 0 / 1."""
    now = (latched < 0.5) & (n >= min_pixels)
    return (torch.where(now, pick_side(angle, mirror).to(side.dtype), side),
            torch.where(now, torch.ones_like(latched), latched))


def mirror_side_onnx(source: str, out: str, mirror: str = "positive", min_pixels: int = MIN_PIXELS) -> str:
    """Write ``out``: the pixel policy ``source`` (.onnx) wrapped in :class:`MirrorSideStudent`,
    with the source's training metadata plus ``mirror_side`` (rule, min_pixels, source)."""
    from .onnx_import import pixel_student_from_onnx

    student, training = pixel_student_from_onnx(source)
    if training.get("mirror_side"):
        raise ValueError(f"{source} is already a mirror-side policy; wrap the student it was made from")
    return export_mirror_side(student, out, training, mirror, min_pixels, str(source))


def export_mirror_side(student: nn.Module, out, training: dict, mirror: str = "positive", min_pixels: int = MIN_PIXELS,
                       source: str = "") -> str:
    """Export ``student`` wrapped in :class:`MirrorSideStudent` to ``out`` (.onnx), ``training`` plus
    ``mirror_side`` (rule, min_pixels, source) as its training metadata."""
    from .export import export_pixel_policy

    wrapped = MirrorSideStudent(student, mirror, min_pixels).eval()
    info = {"mirror": mirror, "min_pixels": int(min_pixels), "source": source}
    export_pixel_policy(wrapped, out, {**training, "mirror_side": info})
    _strip_prefix(out, "student.")
    return str(out)


def _strip_prefix(path: str, prefix: str) -> None:
    """Rename the graph's initializers ``prefix``NAME to NAME (and their uses), so the student's
    weights carry the names a plain export gives them (``training.onnx_import`` reads those)."""
    import onnx

    m = onnx.load(str(path))
    rename = {i.name: i.name[len(prefix):] for i in m.graph.initializer if i.name.startswith(prefix)}
    for i in m.graph.initializer:
        i.name = rename.get(i.name, i.name)
    for node in m.graph.node:
        for k, name in enumerate(node.input):
            node.input[k] = rename.get(name, name)
    onnx.checker.check_model(m)
    onnx.save(m, str(path))
