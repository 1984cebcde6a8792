"""Gap sets as data: loading and validating TOML gap-set files.

A gap set file holds ``[[gap]]`` entries, each with a ``name`` and either
``vertices_cm = [[x, y], ...]`` (a convex polygon in the gap plane) or
``ellipse_cm = [a, b]`` (semi-axes), plus an optional ``thickness_m``; and optional
``[pose]`` and ``[start]`` tables overriding the default pose and start-state
distributions (see :class:`PoseDistribution`, :class:`StartDistribution`).

Gap-plane coordinates (x, y) in the file are as in the paper's Table 1: at zero gap
roll, x is horizontal (world east for the default wall facing north) and y points up.
Internally polygons live in the gap frame G = (x^g along the wall normal, in the
direction of travel; y^g = file x; z^g = -file y, i.e. down), right-handed like FRD,
with its origin at the polygon's area centroid (the paper's "geometric centre of the
gap", p^g): the file's origin may lie elsewhere (Table 1's triangle has it on its base).
"""
from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path

import numpy as np

from gaprt.contract import N_GAP_POINTS, WALL_THICKNESS_M

ELLIPSE_SAMPLES = 128  # polygon vertices used to sample an ellipse for collision
MAX_VERTICES = ELLIPSE_SAMPLES
SHIPPED_SETS = ("simple", "hard")


class GapSetError(ValueError):
    """A gap-set file is malformed; the message names the file, the entry and the problem."""


@dataclass(frozen=True)
class PoseDistribution:
    """Where the wall and its gap are, in world NED."""

    center_m: tuple[float, float, float] = (0.0, 0.0, -2.0)  # gap centre, NED, m
    roll_deg: tuple[float, float] = (-90.0, 90.0)  # gap roll about its normal, uniform, deg
    yaw_deg: tuple[float, float] = (0.0, 0.0)  # heading of the wall normal, uniform, deg (0 = north)


@dataclass(frozen=True)
class StartDistribution:
    """Initial state, relative to the gap centre, in the (un-rolled) wall frame."""

    distance_m: tuple[float, float] = (1.5, 3.0)  # in front of the wall, along -normal, m
    lateral_m: tuple[float, float] = (-0.6, 0.6)  # horizontal offset, m
    vertical_m: tuple[float, float] = (-0.5, 0.5)  # vertical offset (down +), m
    speed_m_s: tuple[float, float] = (0.0, 0.5)  # initial speed towards the gap centre, m/s
    yaw_noise_deg: tuple[float, float] = (-5.0, 5.0)  # yaw around "facing the gap", deg


@dataclass(frozen=True)
class Gap:
    """One gap geometry. ``polygon_m``: CCW vertices (y^g, z^g) in metres, convex."""

    name: str
    polygon_m: np.ndarray  # [V, 2]
    thickness_m: float
    kind: str  # "polygon" or "ellipse"

    @property
    def area_m2(self) -> float:
        return polygon_area(self.polygon_m)

    def edge_points(self, n: int = N_GAP_POINTS) -> np.ndarray:
        """``n`` points uniformly spaced by arc length along the edge, [n, 2] (y^g, z^g), m."""
        return sample_perimeter(self.polygon_m, n)

    @property
    def mirror_symmetric(self) -> bool:
        """Whether the gap is its own mirror image under y^g -> -y^g (the world's left-right
        reflection at zero roll): a task with this gap and roll r then mirrors to one with roll -r."""
        mirrored = self.polygon_m * np.array([-1.0, 1.0])
        dist = np.linalg.norm(mirrored[:, None, :] - self.polygon_m[None, :, :], axis=2)
        return bool(np.all(dist.min(axis=1) < 1e-9))

    def principal_axis(self) -> np.ndarray:
        """Unit vector [2] (y^g, z^g) of the edge's principal (longest) axis: the direction
        the body's y axis should take through the gap. Sign arbitrary (the axis is a line)."""
        pts = self.edge_points(512)
        w, v = np.linalg.eigh(np.cov((pts - pts.mean(axis=0)).T))
        return v[:, int(np.argmax(w))]


@dataclass(frozen=True)
class GapSet:
    name: str
    source: str
    gaps: tuple[Gap, ...]
    pose: PoseDistribution = field(default_factory=PoseDistribution)
    start: StartDistribution = field(default_factory=StartDistribution)

    @property
    def names(self) -> list[str]:
        return [g.name for g in self.gaps]

    def padded_polygons(self) -> tuple[np.ndarray, np.ndarray]:
        """All polygons padded to MAX_VERTICES: ([G, MAX_VERTICES, 2], counts [G])."""
        out = np.zeros((len(self.gaps), MAX_VERTICES, 2))
        counts = np.zeros(len(self.gaps), dtype=np.int64)
        for i, g in enumerate(self.gaps):
            out[i, : len(g.polygon_m)] = g.polygon_m
            counts[i] = len(g.polygon_m)
        return out, counts


# --- polygon geometry -----------------------------------------------------------------
def polygon_area(poly: np.ndarray) -> float:
    """Signed area (m^2; > 0 for counter-clockwise in the (y, z) plane as given)."""
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def polygon_centroid(poly: np.ndarray) -> np.ndarray:
    """Area centroid of a simple polygon [2]."""
    x, y = poly[:, 0], poly[:, 1]
    cross = x * np.roll(y, -1) - np.roll(x, -1) * y
    a = 0.5 * cross.sum()
    return np.array([((x + np.roll(x, -1)) * cross).sum(), ((y + np.roll(y, -1)) * cross).sum()]) / (6.0 * a)


def sample_perimeter(poly: np.ndarray, n: int) -> np.ndarray:
    """``n`` points evenly spaced by arc length along a closed polygon, starting at vertex 0."""
    closed = np.vstack([poly, poly[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(n) * cum[-1] / n
    idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    t = (s - cum[idx]) / np.where(seg[idx] > 0, seg[idx], 1.0)
    return closed[idx] + t[:, None] * (closed[idx + 1] - closed[idx])


def ellipse_polygon(a: float, b: float, n: int = ELLIPSE_SAMPLES) -> np.ndarray:
    """Inscribed polygon of an ellipse with semi-axes a (x) and b (y), CCW, [n, 2]."""
    t = np.arange(n) * 2.0 * np.pi / n
    return np.stack([a * np.cos(t), b * np.sin(t)], axis=1)


def check_convex(poly: np.ndarray) -> str | None:
    """Return a description of what is wrong with ``poly`` as a convex polygon, or None."""
    n = len(poly)
    if n < 3:
        return f"needs at least 3 vertices, got {n}"
    if not np.all(np.isfinite(poly)):
        return "has non-finite coordinates"
    edges = np.roll(poly, -1, axis=0) - poly
    if np.any(np.linalg.norm(edges, axis=1) < 1e-12):
        return "has repeated consecutive vertices"
    scale = max(float(np.ptp(poly[:, 0])), float(np.ptp(poly[:, 1])), 1e-12)
    nxt = np.roll(edges, -1, axis=0)
    cross = edges[:, 0] * nxt[:, 1] - edges[:, 1] * nxt[:, 0]
    tol = 1e-9 * scale * scale
    if np.all(np.abs(cross) <= tol):
        return "has zero area (its vertices are collinear)"
    if np.any(cross > tol) and np.any(cross < -tol):
        return "is not convex (or its vertices are not in order around the boundary)"
    # all turns the same way; a star (e.g. a pentagram) turns that way too but winds more than once
    ang = np.arctan2(edges[:, 1], edges[:, 0])
    turn = np.diff(np.concatenate([ang, ang[:1]]))
    turn = (turn + np.pi) % (2 * np.pi) - np.pi
    winding = abs(turn.sum()) / (2 * np.pi)
    if abs(winding - 1.0) > 1e-6:
        return f"is self-intersecting (its boundary winds {winding:.0f} times)"
    return None


# --- file loading ------------------------------------------------------------------------
_GAP_KEYS = {"name", "vertices_cm", "ellipse_cm", "thickness_m"}
_TOP_KEYS = {"name", "description", "thickness_m", "gap", "pose", "start"}


def _has_bool(value) -> bool:
    if isinstance(value, bool):
        return True
    return isinstance(value, (list, tuple)) and any(_has_bool(v) for v in value)


def _finite_numbers(value, where: str, shape_hint: str) -> np.ndarray:
    if _has_bool(value):
        raise GapSetError(f"{where}: expected {shape_hint} of numbers, got a boolean in {value!r}")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise GapSetError(f"{where}: expected {shape_hint} of numbers, got {value!r}") from None
    if not np.all(np.isfinite(arr)):
        raise GapSetError(f"{where}: non-finite number in {value!r}")
    return arr


def _range(value, where: str) -> tuple[float, float]:
    arr = _finite_numbers(value, where, "[low, high]")
    if arr.shape != (2,) or arr[0] > arr[1]:
        raise GapSetError(f"{where}: expected [low, high] with low <= high, got {value!r}")
    return float(arr[0]), float(arr[1])


def _table(cls, data, where: str):
    if not isinstance(data, dict):
        raise GapSetError(f"{where}: expected a table, got {data!r}")
    known = {f.name: f for f in fields(cls)}
    unknown = set(data) - set(known)
    if unknown:
        raise GapSetError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(known)}")
    kwargs = {}
    for k, v in data.items():
        if k == "center_m":
            arr = _finite_numbers(v, f"{where}.{k}", "[x, y, z]")
            if arr.shape != (3,):
                raise GapSetError(f"{where}.{k}: expected [x, y, z], got {v!r}")
            kwargs[k] = tuple(float(x) for x in arr)
        else:
            kwargs[k] = _range(v, f"{where}.{k}")
    return cls(**kwargs)


def _parse_gap(entry, where: str, default_thickness: float) -> Gap:
    if not isinstance(entry, dict):
        raise GapSetError(f"{where}: expected a table, got {entry!r}")
    name = entry.get("name")
    if not isinstance(name, str) or not name:
        raise GapSetError(f"{where}: needs a non-empty string 'name'")
    where = f"{where} ({name!r})"
    unknown = set(entry) - _GAP_KEYS
    if unknown:
        raise GapSetError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(_GAP_KEYS)}")
    thickness = entry.get("thickness_m", default_thickness)
    t = _finite_numbers(thickness, f"{where}.thickness_m", "a number")
    if t.shape != () or not t > 0:
        raise GapSetError(f"{where}.thickness_m: must be a positive number, got {thickness!r}")
    has_v, has_e = "vertices_cm" in entry, "ellipse_cm" in entry
    if has_v == has_e:
        raise GapSetError(f"{where}: give exactly one of 'vertices_cm' or 'ellipse_cm'")
    if has_e:
        ab = _finite_numbers(entry["ellipse_cm"], f"{where}.ellipse_cm", "[a, b]")
        if ab.shape != (2,) or np.any(ab <= 0):
            raise GapSetError(f"{where}.ellipse_cm: expected two positive semi-axes [a, b], got {entry['ellipse_cm']!r}")
        poly_file = ellipse_polygon(ab[0], ab[1]) / 100.0
        kind = "ellipse"
    else:
        v = _finite_numbers(entry["vertices_cm"], f"{where}.vertices_cm", "[[x, y], ...]")
        if v.ndim != 2 or v.shape[1] != 2:
            raise GapSetError(f"{where}.vertices_cm: expected a list of [x, y] pairs, got shape {v.shape}")
        if len(v) > MAX_VERTICES:
            raise GapSetError(f"{where}.vertices_cm: at most {MAX_VERTICES} vertices, got {len(v)}")
        problem = check_convex(v)
        if problem:
            raise GapSetError(f"{where}.vertices_cm: polygon {problem}")
        poly_file = v / 100.0
        kind = "polygon"
    # file (x, y-up) -> gap frame (y^g, z^g-down), then make it counter-clockwise in (y^g, z^g)
    poly = np.stack([poly_file[:, 0], -poly_file[:, 1]], axis=1)
    if polygon_area(poly) < 0:
        poly = poly[::-1].copy()
        poly = np.roll(poly, 1, axis=0)  # keep the file's first vertex first
    poly = poly - polygon_centroid(poly)  # the gap frame's origin is the gap's geometric centre
    return Gap(name=name, polygon_m=poly, thickness_m=float(t), kind=kind)


def load_gapset(path_or_name: str | Path) -> GapSet:
    """Load a gap set: a shipped name (``simple``, ``hard``) or a path to a TOML file."""
    spec = str(path_or_name)
    if spec in SHIPPED_SETS:
        text = resources.files("sim_bridge.gapsets").joinpath(f"{spec}.toml").read_text()
        source = f"<shipped:{spec}>"
    else:
        p = Path(spec)
        if not p.is_file():
            raise GapSetError(f"{spec}: no such gap-set file (shipped sets: {', '.join(SHIPPED_SETS)})")
        text, source = p.read_text(), str(p)
    return parse_gapset(text, source)


def parse_gapset(text: str, source: str = "<string>") -> GapSet:
    """Parse and validate gap-set TOML text; ``source`` names it in error messages."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise GapSetError(f"{source}: not valid TOML: {e}") from None
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise GapSetError(f"{source}: unknown top-level key(s) {sorted(unknown)}; allowed: {sorted(_TOP_KEYS)}")
    default_t = data.get("thickness_m", WALL_THICKNESS_M)
    entries = data.get("gap")
    if not isinstance(entries, list) or not entries:
        raise GapSetError(f"{source}: needs at least one [[gap]] entry")
    gaps = [_parse_gap(e, f"{source}: gap #{i + 1}", default_t) for i, e in enumerate(entries)]
    names = [g.name for g in gaps]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise GapSetError(f"{source}: duplicate gap name(s) {dup}")
    pose = _table(PoseDistribution, data.get("pose", {}), f"{source}: [pose]")
    start = _table(StartDistribution, data.get("start", {}), f"{source}: [start]")
    if start.distance_m[0] <= 0.5:
        raise GapSetError(f"{source}: [start].distance_m must start beyond 0.5 m from the wall, got {start.distance_m}")
    name = data.get("name", Path(source).stem if not source.startswith("<") else source.strip("<>").split(":")[-1])
    return GapSet(name=str(name), source=source, gaps=tuple(gaps), pose=pose, start=start)
