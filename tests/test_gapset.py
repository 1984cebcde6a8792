"""Gap sets as data: the shipped sets (paper Table 1), user files with overrides, the
validation of bad files, and the gap-edge points."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from gaprt.contract import N_GAP_POINTS, WALL_THICKNESS_M
from sim_bridge.gapset import (
    ELLIPSE_SAMPLES,
    Gap,
    GapSetError,
    load_gapset,
    parse_gapset,
    polygon_area,
)
from sim_bridge.tasks import TaskDistribution

S3 = math.sqrt(3.0)
# paper Table 1, file coordinates (x horizontal, y up), cm
TABLE1 = {
    "simple": {
        "rectangle": [(25, 10), (-25, 10), (-25, -10), (25, -10)],
        "rhombus": [(42, 0), (0, 12), (-42, 0), (0, -12)],
        "triangle": [(24 * S3, 0), (0, 24), (-24 * S3, 0)],
        "ellipse": (30, 10),
        "parallelogram": [(18, 0), (-18, 26), (-18, 0), (18, -26)],
    },
    "hard": {
        "rectangle": [(22, 8), (-22, 8), (-22, -8), (22, -8)],
        "rhombus": [(40, 0), (0, 10), (-40, 0), (0, -10)],
        "triangle": [(22 * S3, 0), (0, 22), (-22 * S3, 0)],
        "ellipse": (30, 10),
        "parallelogram": [(16, 0), (-16, 24), (-16, 0), (16, -24)],
    },
}
# areas, cm^2
AREAS = {
    "simple": {"rectangle": 1000.0, "rhombus": 1008.0, "triangle": 576 * S3, "parallelogram": 936.0},
    "hard": {"rectangle": 704.0, "rhombus": 800.0, "triangle": 484 * S3, "parallelogram": 768.0},
}


def _to_gap_frame(v_cm):
    """File (x, y-up) cm -> gap frame (y^g, z^g-down) m, origin at the area centroid."""
    v = np.asarray(v_cm, dtype=np.float64) / 100.0
    g = np.stack([v[:, 0], -v[:, 1]], axis=1)
    a = polygon_area(g)
    x, y = g[:, 0], g[:, 1]
    cr = x * np.roll(y, -1) - np.roll(x, -1) * y
    c = np.array([((x + np.roll(x, -1)) * cr).sum(), ((y + np.roll(y, -1)) * cr).sum()]) / (6 * a)
    return g - c


def _same_vertex_set(a, b, tol=1e-9):
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        return False
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    return bool(np.all(d.min(axis=1) < tol) and np.all(d.min(axis=0) < tol))


# --- shipped sets ----------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["simple", "hard"])
def test_shipped_sets_match_table1(name):
    gs = load_gapset(name)
    assert gs.name == name
    assert gs.names == ["rectangle", "rhombus", "triangle", "ellipse", "parallelogram"]
    assert len(gs.gaps) == 5
    for g in gs.gaps:
        assert g.thickness_m == pytest.approx(WALL_THICKNESS_M)
        assert g.area_m2 > 0  # counter-clockwise in (y^g, z^g)
        expected = TABLE1[name][g.name]
        if g.name == "ellipse":
            a, b = expected
            assert g.kind == "ellipse"
            assert len(g.polygon_m) == ELLIPSE_SAMPLES
            assert np.allclose(g.polygon_m[:, 0].max(), a / 100) and np.allclose(g.polygon_m[:, 0].min(), -a / 100)
            assert np.allclose(np.abs(g.polygon_m[:, 1]).max(), b / 100)
            # every vertex on the ellipse
            assert np.allclose((g.polygon_m[:, 0] / (a / 100)) ** 2 + (g.polygon_m[:, 1] / (b / 100)) ** 2, 1.0)
            assert g.area_m2 == pytest.approx(math.pi * a * b / 1e4, rel=1e-3)
        else:
            assert g.kind == "polygon"
            assert _same_vertex_set(g.polygon_m, _to_gap_frame(expected))
            # the file's first vertex stays first
            assert np.allclose(g.polygon_m[0], _to_gap_frame(expected)[0])
            assert g.area_m2 * 1e4 == pytest.approx(AREAS[name][g.name], rel=1e-9)
        # the origin is the area centroid (the paper's geometric centre of the gap)
        x, y = g.polygon_m[:, 0], g.polygon_m[:, 1]
        cr = x * np.roll(y, -1) - np.roll(x, -1) * y
        assert abs((((x + np.roll(x, -1)) * cr).sum())) < 1e-12
        assert abs((((y + np.roll(y, -1)) * cr).sum())) < 1e-12


def test_hard_rectangle_and_triangle_explicit():
    gs = load_gapset("hard")
    rect = gs.gaps[gs.names.index("rectangle")]
    assert rect.area_m2 == pytest.approx(0.0704, rel=1e-12)  # 704 cm^2
    assert _same_vertex_set(rect.polygon_m, [[0.22, -0.08], [-0.22, -0.08], [-0.22, 0.08], [0.22, 0.08]])
    tri = gs.gaps[gs.names.index("triangle")]
    # file (+-22 sqrt 3, 0), (0, 22): in the gap frame z^g = -y, shifted by the centroid (0, -22/3)
    h = 0.22
    assert _same_vertex_set(tri.polygon_m, [[0.22 * S3, h / 3], [-0.22 * S3, h / 3], [0.0, -2 * h / 3]])
    assert tri.area_m2 == pytest.approx(0.0484 * S3, rel=1e-9)
    # hard rectangle / collider cross-section (0.30 x 0.10 m)
    assert rect.area_m2 / (0.30 * 0.10) == pytest.approx(2.3467, abs=1e-3)


def test_shipped_set_polygons_padded():
    gs = load_gapset("hard")
    polys, counts = gs.padded_polygons()
    assert polys.shape == (5, ELLIPSE_SAMPLES, 2)
    assert counts.tolist() == [4, 4, 3, ELLIPSE_SAMPLES, 4]
    for i, g in enumerate(gs.gaps):
        assert np.array_equal(polys[i, : counts[i]], g.polygon_m)
        assert np.all(polys[i, counts[i]:] == 0)


# --- a user's file ---------------------------------------------------------------------------
USER_TOML = """
name = "mine"
description = "two gaps"
thickness_m = 0.05

[[gap]]
name = "slot"
vertices_cm = [[-30, 6], [-30, -6], [30, -6], [30, 6]]   # clockwise in the file

[[gap]]
name = "oval"
ellipse_cm = [20, 12]
thickness_m = 0.2

[pose]
center_m = [1.0, -2.0, -3.0]
roll_deg = [10.0, 20.0]
yaw_deg = [30.0, 30.0]

[start]
distance_m = [2.0, 2.5]
lateral_m = [0.0, 0.0]
speed_m_s = [1.0, 1.0]
"""


def test_user_file_loads_with_overrides(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(USER_TOML)
    gs = load_gapset(str(path))
    assert gs.name == "mine"
    assert gs.source == str(path)
    assert gs.names == ["slot", "oval"]
    slot, oval = gs.gaps
    assert slot.kind == "polygon" and oval.kind == "ellipse"
    assert slot.thickness_m == pytest.approx(0.05)  # top-level default
    assert oval.thickness_m == pytest.approx(0.2)  # entry override
    assert slot.area_m2 == pytest.approx(0.60 * 0.12)
    assert _same_vertex_set(slot.polygon_m, [[-0.3, -0.06], [-0.3, 0.06], [0.3, 0.06], [0.3, -0.06]])
    assert np.allclose(slot.polygon_m[0], [-0.3, -0.06])  # first file vertex (-30, 6) stays first
    assert oval.area_m2 == pytest.approx(math.pi * 0.2 * 0.12, rel=1e-3)
    # overrides
    assert gs.pose.center_m == (1.0, -2.0, -3.0)
    assert gs.pose.roll_deg == (10.0, 20.0)
    assert gs.pose.yaw_deg == (30.0, 30.0)
    assert gs.start.distance_m == (2.0, 2.5)
    assert gs.start.lateral_m == (0.0, 0.0)
    assert gs.start.speed_m_s == (1.0, 1.0)
    # not overridden: defaults
    assert gs.start.vertical_m == (-0.5, 0.5)
    # the overrides take effect in the sampled tasks
    tasks = TaskDistribution(gs).sample(np.random.default_rng(0), 200)
    assert np.allclose(tasks.center_m, [1.0, -2.0, -3.0])
    assert np.all((np.rad2deg(tasks.roll_rad) >= 10.0) & (np.rad2deg(tasks.roll_rad) <= 20.0))
    assert np.allclose(np.rad2deg(tasks.yaw_rad), 30.0)
    d = tasks.p0_m - tasks.center_m
    yaw = np.deg2rad(30.0)
    along = np.cos(yaw) * d[:, 0] + np.sin(yaw) * d[:, 1]
    lateral = -np.sin(yaw) * d[:, 0] + np.cos(yaw) * d[:, 1]
    assert np.all((-along >= 2.0 - 1e-9) & (-along <= 2.5 + 1e-9))
    assert np.allclose(lateral, 0.0, atol=1e-9)
    assert np.allclose(np.linalg.norm(tasks.v0_m_s, axis=1), 1.0)
    assert set(np.unique(tasks.gap_index)) == {0, 1}


def test_user_file_accepts_path_objects(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text('[[gap]]\nname = "a"\nvertices_cm = [[0, 0], [10, 0], [0, 10]]\n')
    gs = load_gapset(Path(path))
    assert gs.name == "p"  # the file's stem when no name is given
    assert gs.gaps[0].area_m2 == pytest.approx(0.005)


def test_missing_file_is_refused(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(GapSetError, match="no such gap-set file") as e:
        load_gapset(str(path))
    assert str(path) in str(e.value)


# --- bad files -------------------------------------------------------------------------------
GOOD_GAP = '[[gap]]\nname = "ok"\nvertices_cm = [[10, 10], [-10, 10], [-10, -10], [10, -10]]\n'


def _bad(tmp_path, body, fname="bad.toml"):
    path = tmp_path / fname
    path.write_text(body)
    with pytest.raises(GapSetError) as e:
        load_gapset(str(path))
    msg = str(e.value)
    assert msg.startswith(str(path) + ":"), msg
    return msg


def _foo(body):
    """The good gap first, then gap #2 named 'foo' with ``body`` lines."""
    return GOOD_GAP + '\n[[gap]]\nname = "foo"\n' + body + "\n"


ENTRY = "gap #2 ('foo')"


def _pentagram_cm(r=20.0):
    ang = np.deg2rad(90.0 + 144.0 * np.arange(5))
    return [[float(r * np.cos(a)), float(r * np.sin(a))] for a in ang]


@pytest.mark.parametrize(
    "body, fragment",
    [
        ("vertices_cm = [[0, 0], [10, 0], [10, 10], [5, 2], [0, 10]]",
         ".vertices_cm: polygon is not convex (or its vertices are not in order around the boundary)"),
        ("vertices_cm = [[0, 0], [10, 0], [10, 10], [0, 10], [5, 5]]", ".vertices_cm: polygon is not convex"),
        ("vertices_cm = [[0, 0], [10, 10], [10, 0], [0, 20]]", ".vertices_cm: polygon is not convex"),  # bow tie
        ("vertices_cm = [[0, 0], [10, 0]]", ".vertices_cm: polygon needs at least 3 vertices, got 2"),
        ("vertices_cm = " + str(_pentagram_cm()),
         ".vertices_cm: polygon is self-intersecting (its boundary winds 2 times)"),
        ("vertices_cm = [[0, 0], [10, 0], [20, 0]]", ".vertices_cm: polygon has zero area"),
        ("vertices_cm = [[0, 0], [10, 10], [20, 20], [30, 30]]", ".vertices_cm: polygon has zero area"),
        ("vertices_cm = [[0, 0], [10, 0], [10, 0], [0, 10]]", ".vertices_cm: polygon has repeated consecutive vertices"),
        ("vertices_cm = [[0, 0], [10, nan], [0, 10]]", ".vertices_cm: non-finite number in"),
        ("vertices_cm = [[0, 0], [inf, 0], [0, 10]]", ".vertices_cm: non-finite number in"),
        ("vertices_cm = [[0, 0], [-inf, 0], [0, 10]]", ".vertices_cm: non-finite number in"),
        ("ellipse_cm = [nan, 10]", ".ellipse_cm: non-finite number in"),
        ("ellipse_cm = [10, inf]", ".ellipse_cm: non-finite number in"),
        ("ellipse_cm = [10, 0]", ".ellipse_cm: expected two positive semi-axes [a, b]"),
        ("ellipse_cm = [10, 5, 3]", ".ellipse_cm: expected two positive semi-axes [a, b]"),
        ("vertices_cm = [[0, 0], [10, 0], [0, 10]]\nthickness_m = nan", ".thickness_m: non-finite number in"),
        ("vertices_cm = [[0, 0], [10, 0], [0, 10]]\nthickness_m = -0.1",
         ".thickness_m: must be a positive number, got -0.1"),
        ("vertices_cm = [[0, 0], [10, 0], [0, 10]]\nthickness_m = 0.0",
         ".thickness_m: must be a positive number, got 0.0"),
        ("vertices_cm = [[0, 0], [10, 0], [0, 10]]\nellipse_cm = [10, 5]",
         ": give exactly one of 'vertices_cm' or 'ellipse_cm'"),
        ("thickness_m = 0.1", ": give exactly one of 'vertices_cm' or 'ellipse_cm'"),
        ("vertices_cm = [0, 10, 20]", ".vertices_cm: expected a list of [x, y] pairs, got shape (3,)"),
        ("vertices_cm = [[0, 0, 0], [10, 0, 0], [0, 10, 0]]",
         ".vertices_cm: expected a list of [x, y] pairs, got shape (3, 3)"),
        ("vertices_cm = [[0, 0], [10, 'a'], [0, 10]]", ".vertices_cm: expected [[x, y], ...] of numbers"),
    ],
    ids=["concave", "interior-vertex", "bowtie", "two-vertices", "pentagram", "collinear", "collinear4",
         "repeated", "nan", "inf", "-inf", "ellipse-nan", "ellipse-inf", "ellipse-zero", "ellipse-3",
         "thickness-nan", "thickness-negative", "thickness-zero", "both", "neither",
         "flat-list", "triples", "string"],
)
def test_bad_gap_entry_is_refused(tmp_path, body, fragment):
    msg = _bad(tmp_path, _foo(body))
    assert f"bad.toml: {ENTRY}" in msg, msg
    assert f"{ENTRY}{fragment}" in msg, msg


def test_unknown_key_in_entry(tmp_path):
    msg = _bad(tmp_path, _foo("vertices_cm = [[0, 0], [10, 0], [0, 10]]\ncolour = 'red'"))
    assert ("bad.toml: gap #2: unknown key(s) ['colour']; "
            "allowed: ['ellipse_cm', 'name', 'thickness_m', 'vertices_cm']") in msg or \
        f"bad.toml: {ENTRY}: unknown key(s) ['colour']" in msg, msg


def test_unknown_key_in_entry_names_the_gap(tmp_path):
    msg = _bad(tmp_path, _foo("vertices_cm = [[0, 0], [10, 0], [0, 10]]\ncolour = 'red'"))
    assert f"bad.toml: {ENTRY}: unknown key(s) ['colour']" in msg, msg


def test_symmetric_bowtie_is_reported_as_self_intersecting(tmp_path):
    msg = _bad(tmp_path, _foo("vertices_cm = [[0, 0], [10, 10], [10, 0], [0, 10]]"))
    assert f"{ENTRY}.vertices_cm: polygon" in msg
    assert "zero area" not in msg, msg


def test_symmetric_bowtie_is_refused(tmp_path):
    msg = _bad(tmp_path, _foo("vertices_cm = [[0, 0], [10, 10], [10, 0], [0, 10]]"))
    assert f"bad.toml: {ENTRY}.vertices_cm: polygon" in msg, msg


def test_pentagram_turns_one_way():
    """The pentagram passes the local convexity test (every turn the same way) and is
    caught only by its winding number."""
    from sim_bridge.gapset import check_convex

    v = np.array(_pentagram_cm())
    e = np.roll(v, -1, axis=0) - v
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    assert np.all(cross > 0) or np.all(cross < 0)
    assert check_convex(v) == "is self-intersecting (its boundary winds 2 times)"


@pytest.mark.parametrize("body", [_foo("vertices_cm = [[0, 0], [10, 0], [0, 10]]\nthickness_m = true"),
                                  _foo("vertices_cm = [[0, 0], [true, 0], [0, 10]]"),
                                  GOOD_GAP + "\n[pose]\nroll_deg = [false, true]\n"],
                         ids=["thickness", "vertex", "pose"])
def test_booleans_are_not_numbers(tmp_path, body):
    _bad(tmp_path, body)


def test_too_many_vertices(tmp_path):
    ang = np.linspace(0, 2 * np.pi, ELLIPSE_SAMPLES + 2)[:-1]
    v = [[float(10 * np.cos(a)), float(10 * np.sin(a))] for a in ang]
    msg = _bad(tmp_path, _foo(f"vertices_cm = {v}"))
    assert f"{ENTRY}.vertices_cm: at most {ELLIPSE_SAMPLES} vertices, got {ELLIPSE_SAMPLES + 1}" in msg


def test_gap_without_name(tmp_path):
    msg = _bad(tmp_path, GOOD_GAP + "\n[[gap]]\nvertices_cm = [[0, 0], [10, 0], [0, 10]]\n")
    assert "gap #2: needs a non-empty string 'name'" in msg
    msg = _bad(tmp_path, GOOD_GAP + '\n[[gap]]\nname = ""\nvertices_cm = [[0, 0], [10, 0], [0, 10]]\n')
    assert "gap #2: needs a non-empty string 'name'" in msg


def test_unknown_top_level_key(tmp_path):
    msg = _bad(tmp_path, 'colour = "red"\n' + GOOD_GAP)
    assert "unknown top-level key(s) ['colour']; allowed:" in msg
    msg = _bad(tmp_path, '[[gaps]]\nname = "a"\nvertices_cm = [[0, 0], [10, 0], [0, 10]]\n')
    assert "unknown top-level key(s) ['gaps']" in msg


def test_no_gap_entries(tmp_path):
    msg = _bad(tmp_path, 'name = "empty"\n')
    assert "needs at least one [[gap]] entry" in msg


def test_duplicate_names(tmp_path):
    body = GOOD_GAP + '\n[[gap]]\nname = "foo"\nellipse_cm = [10, 5]\n' + '\n[[gap]]\nname = "foo"\nellipse_cm = [12, 5]\n'
    msg = _bad(tmp_path, body)
    assert "bad.toml: duplicate gap name(s) ['foo']" in msg


def test_top_level_thickness_negative(tmp_path):
    msg = _bad(tmp_path, "thickness_m = -0.1\n" + GOOD_GAP)
    assert "gap #1 ('ok').thickness_m: must be a positive number, got -0.1" in msg


def test_not_toml(tmp_path):
    msg = _bad(tmp_path, "[[gap]\nname = 1\n")
    assert "not valid TOML" in msg


@pytest.mark.parametrize(
    "table, fragment",
    [
        ("[pose]\nroll_deg = [90.0, -90.0]", "[pose].roll_deg: expected [low, high] with low <= high, got [90.0, -90.0]"),
        ("[pose]\nroll_deg = [10.0]", "[pose].roll_deg: expected [low, high] with low <= high, got [10.0]"),
        ("[pose]\nyaw_deg = [0.0, 1.0, 2.0]", "[pose].yaw_deg: expected [low, high] with low <= high"),
        ("[pose]\nroll_deg = [nan, 1.0]", "[pose].roll_deg: non-finite number in"),
        ("[pose]\nroll_deg = [-inf, 1.0]", "[pose].roll_deg: non-finite number in"),
        ("[pose]\nroll_deg = 'wide'", "[pose].roll_deg: expected [low, high] of numbers, got 'wide'"),
        ("[pose]\ncenter_m = [0.0, 1.0]", "[pose].center_m: expected [x, y, z], got [0.0, 1.0]"),
        ("[pose]\ncenter_m = [0.0, 1.0, inf]", "[pose].center_m: non-finite number in"),
        ("[pose]\ntilt_deg = [0.0, 1.0]", "[pose]: unknown key(s) ['tilt_deg']; allowed: ['center_m', 'roll_deg', 'yaw_deg']"),
        ("pose = 3", "[pose]: expected a table, got 3"),
        ("[start]\nspeed_m_s = [2.0, 1.0]", "[start].speed_m_s: expected [low, high] with low <= high"),
        ("[start]\nheight_m = [0.0, 1.0]", "[start]: unknown key(s) ['height_m']"),
        ("[start]\ndistance_m = [0.2, 1.0]", "[start].distance_m must start beyond 0.5 m from the wall"),
    ],
    ids=["roll-reversed", "roll-short", "yaw-long", "roll-nan", "roll-inf", "roll-string", "center-short",
         "center-inf", "pose-unknown", "pose-not-table", "speed-reversed", "start-unknown", "start-too-close"],
)
def test_bad_pose_or_start_is_refused(tmp_path, table, fragment):
    if table.startswith("pose ="):
        body = table + "\n" + GOOD_GAP
    else:
        body = GOOD_GAP + "\n" + table + "\n"
    msg = _bad(tmp_path, body)
    assert f"bad.toml: {fragment}" in msg, msg


def test_parse_gapset_names_source_in_errors():
    with pytest.raises(GapSetError, match=r"^<mine>: gap #1 \('x'\): give exactly one of"):
        parse_gapset('[[gap]]\nname = "x"\n', source="<mine>")


# --- edge points -----------------------------------------------------------------------------
def _arc_position(poly, pts):
    """Arc-length coordinate of each point on the closed polygon, and its distance from it."""
    closed = np.vstack([poly, poly[:1]])
    seg = np.diff(closed, axis=0)
    L = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(L)])
    s_out, d_out = [], []
    for p in pts:
        t = np.clip(np.einsum("ij,ij->i", p - closed[:-1], seg) / L**2, 0.0, 1.0)
        foot = closed[:-1] + t[:, None] * seg
        d = np.linalg.norm(p - foot, axis=1)
        k = int(np.argmin(d))
        s_out.append(cum[k] + t[k] * L[k])
        d_out.append(d[k])
    return np.array(s_out), np.array(d_out), cum[-1]


@pytest.mark.parametrize("name", ["simple", "hard"])
def test_edge_points_uniform_by_arc_length(name):
    gs = load_gapset(name)
    for g in gs.gaps:
        pts = g.edge_points()
        assert pts.shape == (N_GAP_POINTS, 2) == (32, 2)
        s, dist, perimeter = _arc_position(g.polygon_m, pts)
        assert np.all(dist < 1e-12), g.name  # on the boundary
        assert np.allclose(pts[0], g.polygon_m[0])  # starts at vertex 0
        # uniformly spaced by arc length, going once round
        ds = np.diff(np.concatenate([s, [s[0] + perimeter]]))
        ds = np.where(ds < -perimeter / 2, ds + perimeter, ds)
        assert np.allclose(ds, perimeter / N_GAP_POINTS, atol=1e-9), g.name
        # chords never exceed the arc spacing
        chords = np.linalg.norm(np.diff(np.vstack([pts, pts[:1]]), axis=0), axis=1)
        assert np.all(chords <= perimeter / N_GAP_POINTS + 1e-12)


def test_edge_points_of_hard_rectangle_explicit():
    rect = load_gapset("hard").gaps[0]
    pts = rect.edge_points()
    perimeter = 2 * (0.44 + 0.16)
    assert perimeter / 32 == pytest.approx(0.0375)
    # vertex 0 at (0.22, -0.08), CCW in (y^g, z^g): first along the side y^g = 0.22
    assert np.allclose(pts[0], [0.22, -0.08])
    assert np.allclose(pts[1], [0.22, -0.08 + 0.0375])
    # points on each side: 0.16 / 0.0375 and 0.44 / 0.0375 in turn
    on_right = np.isclose(pts[:, 0], 0.22)
    on_left = np.isclose(pts[:, 0], -0.22)
    assert on_right.sum() == 5 and on_left.sum() == 5
    assert np.all(np.isclose(np.abs(pts[:, 0]), 0.22) | np.isclose(np.abs(pts[:, 1]), 0.08))


@pytest.mark.parametrize("name", ["simple", "hard"])
def test_mirror_symmetry_of_the_shipped_geometries(name):
    """All shipped shapes but the parallelogram are their own left-right mirror image."""
    gs = load_gapset(name)
    assert {g.name: g.mirror_symmetric for g in gs.gaps} == {
        "rectangle": True, "rhombus": True, "triangle": True, "ellipse": True, "parallelogram": False}
    shifted = Gap("off-centre", gs.gaps[0].polygon_m + [0.05, 0.0], 0.1, "polygon")
    assert not shifted.mirror_symmetric  # a rectangle moved sideways is not
