"""A policy that flies each gap on its better side: itself, or its mirror image (pixel students since session 31,
point policies since session 32).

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

A point policy (session 32) needs no state for it: its observation holds the gap's 32 edge points in
the body frame, and with roll and pitch they give the gap's roll in the world at every step
(:class:`GapPointAxis`), the same through a flight. :class:`MirrorSidePoint` flies the mirror image
where that roll is > 0 (``"positive"``) and the points are mirror-symmetric about a principal axis
(the mirror image of a parallelogram is a gap the teacher never flew: the session-22 teacher passes
79.2% of seed-1 `hard` with it flipped too; plain, 84.1%; wrapped with the parallelogram left alone, 85.1%).
"""
from __future__ import annotations

import math

import torch
from torch import nn

from gaprt.contract import CAMERA, PROPRIO_SLICES
from .symmetry import ACTION_SIGN, GAP_POINT_SIGN, PROPRIO_SIGN

MIRROR_SIDES = ("positive", "negative")
MIN_PIXELS = 8  # gap pixels a frame must show for the side to be latched (the simulator's start states show 30-100)
# the largest asymmetry of the edge points about a principal axis (GapPointAxis) that counts as mirror-symmetric:
# the built-in sets' symmetric shapes, sampled by arc length from a vertex, reach 0.005, the parallelogram 0.07
SYMMETRY_TOL = 0.02
# a point policy may fly itself where the gap's long axis is this near vertical; 0 by default: on 1000 seed-11
# `hard` episodes a 10 deg band cost 0.6 points and did not help where the side came from points 20-40 ms
# older than the attitude (85.1 / 84.9 / 83.7% without it, 84.5 / 83.7 / 83.0% with it; the plain teacher 83.0%)
VERTICAL_BAND_DEG = 0.0
MIN_ELONGATION = 0.1  # below it the long axis is too ill-defined to take a side from (the built-in gaps: 0.6-0.9)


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


class GapPointAxis(nn.Module):
    """The gap's roll and shape from its edge points: ``forward(gap_points [B, 32, 3] body FRD m,
    proprio [B, 12])`` -> (angle [B] rad, asymmetry [B], elongation [B]).

    ``angle``: of the points' principal (long) axis in the wall plane from the horizontal, in
    [-pi/2, pi/2], signed as the gap's roll for a gap whose long axis is horizontal at roll 0 (every
    built-in one): the plane's normal by Newell's method over the edge in order, the horizontal from
    gravity by the proprioception's roll and pitch, so it holds through a flight while the frame and
    the attitude are of one instant. ``asymmetry``: the larger of two moment tests in the principal
    axes (s, t), each 0 for a shape mirror-symmetric about one of them: the odd third moments about the
    better axis, min(|E[t s^2]| + |E[t^3]|, |E[s t^2]| + |E[s^3]|) / E[r^2]^1.5, and the fourth-moment
    skew (|E[t s^3]| + |E[s t^3]|) / E[r^2]^2, which a centrally symmetric parallelogram fails (the
    built-in symmetric shapes, sampled by arc length from a vertex: <= 0.005; the parallelogram 0.07).
    ``elongation``: (l1 - l2) / (l1 + l2) of the in-plane second moments (0 for a circle or a square,
    whose axis says nothing)."""

    def forward(self, gap_points: torch.Tensor, proprio: torch.Tensor):
        c = gap_points - gap_points.mean(dim=1, keepdim=True)  # [B, K, 3]
        nxt = torch.cat([c[:, 1:], c[:, :1]], dim=1)
        n = _cross(c, nxt).sum(dim=1)  # Newell: along the normal, for any closed edge in order
        n = torch.where(n[:, :1] < 0, -n, n)  # towards the wall (+x): one sign for both windings
        n = n / n.norm(dim=1, keepdim=True).clamp(min=1e-12)
        phi = proprio[:, PROPRIO_SLICES["roll"]][:, 0]
        theta = proprio[:, PROPRIO_SLICES["pitch"]][:, 0]
        down = torch.stack([-torch.sin(theta), torch.sin(phi) * torch.cos(theta), torch.cos(phi) * torch.cos(theta)], 1)
        d = down - (down * n).sum(dim=1, keepdim=True) * n
        d = d / d.norm(dim=1, keepdim=True).clamp(min=1e-12)
        right = _cross(d, n)  # in the plane, horizontal: body +y when level and facing the wall
        u = (c * right[:, None]).sum(-1)  # [B, K]
        w = (c * d[:, None]).sum(-1)
        suu, sww, suw = (u * u).mean(1), (w * w).mean(1), (u * w).mean(1)
        # the long axis from (right) towards (down), its sign suw's; torch and ONNX Runtime differ on
        # atan2(+0, x < 0) (+-pi/2 here), and MirrorSidePoint never flips at |angle| = pi/2, so they agree
        a0 = 0.5 * torch.atan2(2.0 * suw, suu - sww)
        ca, sa = torch.cos(a0), torch.sin(a0)
        s_ = u * ca[:, None] + w * sa[:, None]
        t_ = w * ca[:, None] - u * sa[:, None]
        r2 = (suu + sww).clamp(min=1e-12)
        odd_t = (t_ * s_ ** 2).mean(1).abs() + (t_ ** 3).mean(1).abs()  # 0 if symmetric under t -> -t
        odd_s = (s_ * t_ ** 2).mean(1).abs() + (s_ ** 3).mean(1).abs()  # 0 if symmetric under s -> -s
        third = torch.minimum(odd_t, odd_s) / r2 ** 1.5
        skew = ((t_ * s_ ** 3).mean(1).abs() + (s_ * t_ ** 3).mean(1).abs()) / (r2 * r2)
        elongation = torch.sqrt((suu - sww) ** 2 + 4.0 * suw * suw) / r2
        return a0, torch.maximum(third, skew), elongation  # a0 from body +y towards +z: the gap roll's sense


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a x b over the last axis (3), in elementwise ops (ONNX has no cross product)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return torch.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], dim=-1)


class MirrorSidePoint(nn.Module):
    """A point policy (``inner``: (gap_points, proprio) -> (action, command), e.g.
    :class:`training.networks.DeterministicPointPolicy`) or, at each step, its mirror image: where the
    gap's points pass the symmetry tests (:class:`GapPointAxis`: asymmetry < ``symmetry_tol``, elongation
    >= ``min_elongation``) and their long axis is rolled > 0 (``"positive"``) or < 0, but not within
    ``vertical_band_deg`` of vertical. There the roll's sign is ambiguous (a gap at 89 deg is one at -91)
    and the teacher and its mirror image may bank opposite ways, so a frame older than the attitude
    (``gaprt fly`` pairs the newest of each) or noisy points can switch sides mid-flight; a band makes the
    policy itself fly there, but measured it did not pay (:data:`VERTICAL_BAND_DEG`)."""

    def __init__(self, inner: nn.Module, mirror: str = "positive", symmetry_tol: float = SYMMETRY_TOL,
                 vertical_band_deg: float = VERTICAL_BAND_DEG, min_elongation: float = MIN_ELONGATION):
        super().__init__()
        check_rule(mirror, 1)
        if not (symmetry_tol > 0 and 0 <= vertical_band_deg < 90 and 0 <= min_elongation < 1):
            raise ValueError(f"symmetry_tol must be > 0 (got {symmetry_tol}), vertical_band_deg in [0, 90) "
                             f"(got {vertical_band_deg}), min_elongation in [0, 1) (got {min_elongation})")
        self.inner, self.mirror, self.symmetry_tol = inner, mirror, float(symmetry_tol)
        self.vertical_band_deg, self.min_elongation = float(vertical_band_deg), float(min_elongation)
        self.axis = GapPointAxis()
        self.register_buffer("point_sign", torch.as_tensor(GAP_POINT_SIGN))
        self.register_buffer("proprio_sign", torch.as_tensor(PROPRIO_SIGN))
        self.register_buffer("action_sign", torch.as_tensor(ACTION_SIGN))
        self.register_buffer("cmd_mid", inner.cmd_mid.clone())

    def settings(self) -> dict:
        """The rule's parameters, as the metadata records them."""
        return {"mirror": self.mirror, "symmetry_tol": self.symmetry_tol,
                "vertical_band_deg": self.vertical_band_deg, "min_elongation": self.min_elongation}

    def sides(self, gap_points: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """[B] bool: the rows flown by the mirror image."""
        angle, asym, elong = self.axis(gap_points, proprio)
        clear = angle.abs() < math.radians(90.0 - self.vertical_band_deg)
        return pick_side(angle, self.mirror) & clear & (asym < self.symmetry_tol) & (elong >= self.min_elongation)

    def forward(self, gap_points: torch.Tensor, proprio: torch.Tensor):
        flip = self.sides(gap_points, proprio)
        pts = torch.where(flip[:, None, None], gap_points * self.point_sign, gap_points)
        pro = torch.where(flip[:, None], proprio * self.proprio_sign, proprio)
        action, command = self.inner(pts, pro)
        action = torch.where(flip[:, None], action * self.action_sign, action)
        # the command map is affine: mid + half * action, so a reflected action reflects about mid
        command = torch.where(flip[:, None], self.cmd_mid + (command - self.cmd_mid) * self.action_sign, command)
        return action, command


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


def mirror_side_onnx(source: str, out: str, mirror: str = "positive", min_pixels: int = MIN_PIXELS,
                     symmetry_tol: float = SYMMETRY_TOL, vertical_band_deg: float = VERTICAL_BAND_DEG) -> str:
    """Write ``out``: the policy ``source`` (.onnx) wrapped, a pixel student in :class:`MirrorSideStudent`
    (``min_pixels``), a point policy in :class:`MirrorSidePoint` (``symmetry_tol``, ``vertical_band_deg``),
    with the source's training metadata plus ``mirror_side`` (the rule, its parameters, the source)."""
    from .onnx_import import model_kind, pixel_student_from_onnx, point_actor_from_onnx

    point = model_kind(source) == "point"
    policy, training = (point_actor_from_onnx if point else pixel_student_from_onnx)(source)
    if training.get("mirror_side"):
        raise ValueError(f"{source} is already a mirror-side policy; wrap the policy it was made from")
    if point:
        settings = {"mirror": mirror, "symmetry_tol": symmetry_tol, "vertical_band_deg": vertical_band_deg}
        return export_mirror_side_point(policy, out, training, settings, str(source))
    return export_mirror_side(policy, out, training, mirror, min_pixels, str(source))


def unwrap_onnx(source: str, out: str) -> str:
    """Write ``out``: the policy inside the mirror-side graph ``source`` (.onnx), exported plain with the
    source's training metadata less ``mirror_side`` (the same weights; the inverse of :func:`mirror_side_onnx`)."""
    from .export import export_pixel_policy, export_point_policy
    from .onnx_import import model_kind, pixel_student_from_onnx, point_actor_from_onnx

    point = model_kind(source) == "point"
    policy, training = (point_actor_from_onnx if point else pixel_student_from_onnx)(source)
    training = dict(training)
    if not training.pop("mirror_side", None):
        raise ValueError(f"{source} is not a mirror-side policy: there is nothing to unwrap")
    (export_point_policy if point else export_pixel_policy)(policy, out, training)
    return str(out)


def export_mirror_side_point(actor: nn.Module, out, training: dict, settings: dict | None = None,
                             source: str = "") -> str:
    """Export the point actor ``actor`` (:class:`training.networks.PointPolicy`) wrapped in
    :class:`MirrorSidePoint` (``settings``: its :meth:`~MirrorSidePoint.settings`, default ones if None) to
    ``out`` (.onnx), ``training`` plus ``mirror_side`` (the settings and the source) as its metadata."""
    from .export import export_point_policy
    from .networks import DeterministicPointPolicy

    wrapped = MirrorSidePoint(DeterministicPointPolicy(actor), **(settings or {})).eval()
    export_point_policy(actor, out, {**training, "mirror_side": {**wrapped.settings(), "source": source}}, model=wrapped)
    _strip_prefix(out, "inner.")
    return str(out)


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
