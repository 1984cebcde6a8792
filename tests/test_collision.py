"""The exact collider-vs-wall test and region classification, by hand-placed poses, and
the numba kernel (kernels.collide_kernel) against the scalar reference."""
from __future__ import annotations

import numpy as np
import pytest

from gaprt.contract import COLLIDER_SIZE_M, HOVER_ACTION
from sim_bridge import kernels, reference
from sim_bridge.env import COLLISION, GapVecEnv
from sim_bridge.gapset import load_gapset
from sim_bridge.rotations import quat_from_euler, quat_to_rotmat, rotmat_to_quat
from sim_bridge.tasks import TaskBatch, gap_rotation

SIMPLE = load_gapset("simple")
HARD = load_gapset("hard")
CENTER = np.array([0.0, 0.0, -2.0])
HX, HY, HZ = (0.5 * s for s in COLLIDER_SIZE_M)  # 0.15, 0.15, 0.05
MM = 1e-3


def _idx(gs, name):
    return gs.names.index(name)


def check(gs, name, pos_g, roll_gap=0.0, body_rpy_g=(0.0, 0.0, 0.0), yaw=0.0, center=CENTER):
    """Collision and region of a body at ``pos_g`` (gap frame, m) with attitude ZYX Euler
    ``body_rpy_g`` relative to the gap frame, by the reference and by the kernel; asserts
    they agree and returns (collided, region)."""
    gi = _idx(gs, name)
    R_wg = gap_rotation(np.array(yaw), np.array(roll_gap))
    p = center + R_wg @ np.asarray(pos_g, dtype=np.float64)
    R_gb = quat_to_rotmat(quat_from_euler(*body_rpy_g))
    q = rotmat_to_quat(R_wg @ R_gb)
    gap = gs.gaps[gi]
    cg = reference.corners_gap_frame(p, q, center, R_wg)
    ref_c = reference.collides(cg, gap.polygon_m, gap.thickness_m)
    ref_r = reference.region(cg, gap.thickness_m)
    ker_c, ker_r = kernel_collide(gs, p[None], q[None], np.array([gi]), center[None], R_wg[None])
    assert ker_c[0] == ref_c and ker_r[0] == ref_r
    return bool(ref_c), int(ref_r)


def kernel_collide(gs, p, q, gi, center, R_wg, with_clearance=False):
    n = len(p)
    polys, nverts = gs.padded_polygons()
    thick = np.array([g.thickness_m for g in gs.gaps])
    collided = np.zeros(n, dtype=bool)
    region = np.zeros(n, dtype=np.int64)
    clearance = np.zeros(n)
    kernels.collide_kernel(np.ascontiguousarray(p), np.ascontiguousarray(q), np.asarray(gi, np.int64), polys,
                           nverts, thick, np.ascontiguousarray(center), np.ascontiguousarray(R_wg),
                           np.zeros((n, 8, 3)), np.zeros((n, kernels.MAX_SECTION_POINTS, 2)), collided, region,
                           clearance)
    if with_clearance:
        return collided, region, clearance
    return collided, region


# --- wide gap, centred ---------------------------------------------------------------------
def test_centred_level_through_wide_gap_is_free():
    assert check(SIMPLE, "rectangle", [0.0, 0.0, 0.0]) == (False, 1)
    # also at every x^g through the slab
    for xg in np.linspace(-0.3, 0.3, 25):
        c, _ = check(SIMPLE, "rectangle", [xg, 0.0, 0.0])
        assert not c


def test_polygon_edge_penetration_by_1mm():
    """Simple rectangle: |y^g| <= 0.25, |z^g| <= 0.10; level body half-extents 0.15, 0.05."""
    inside, outside = 0.25 - HY - MM, 0.25 - HY + MM
    assert check(SIMPLE, "rectangle", [0.0, inside, 0.0]) == (False, 1)
    assert check(SIMPLE, "rectangle", [0.0, outside, 0.0]) == (True, 1)
    assert check(SIMPLE, "rectangle", [0.0, -outside, 0.0]) == (True, 1)
    vin, vout = 0.10 - HZ - MM, 0.10 - HZ + MM
    assert check(SIMPLE, "rectangle", [0.0, 0.0, vin]) == (False, 1)
    assert check(SIMPLE, "rectangle", [0.0, 0.0, -vout]) == (True, 1)


def test_single_corner_crosses_polygon_edge_by_1mm():
    """Body rolled 10° in the simple rectangle: only one corner of its cross-section reaches
    the gap's side; shift laterally until it is 1 mm beyond."""
    phi = np.deg2rad(10.0)
    ymax = HY * np.cos(phi) + HZ * np.sin(phi)  # farthest extent along +y^g
    zmax = HY * np.sin(phi) + HZ * np.cos(phi)
    assert zmax < 0.10  # vertically it fits
    for sign in (1, -1):
        c_in, _ = check(SIMPLE, "rectangle", [0.0, sign * (0.25 - ymax - MM), 0.0], body_rpy_g=(phi, 0, 0))
        c_out, _ = check(SIMPLE, "rectangle", [0.0, sign * (0.25 - ymax + MM), 0.0], body_rpy_g=(phi, 0, 0))
        assert (c_in, c_out) == (False, True)


def test_edge_penetration_only_partly_in_slab():
    """The body's nose is 1 cm into the slab (its part in the slab is a thin box); crossing the
    polygon's edge there collides, the same lateral offset with the nose still in front of
    the slab does not."""
    h = 0.05
    xg_nose_in = -h - HX + 0.01
    xg_nose_out = -h - HX - MM
    y_out = 0.25 - HY + MM
    assert check(SIMPLE, "rectangle", [xg_nose_in, y_out, 0.0]) == (True, 1)
    assert check(SIMPLE, "rectangle", [xg_nose_in, y_out - 2 * MM, 0.0]) == (False, 1)
    assert check(SIMPLE, "rectangle", [xg_nose_out, 1.0, 0.0]) == (False, 0)
    # leaving: the tail 1 cm in the slab, behind it 1 mm out
    assert check(SIMPLE, "rectangle", [h + HX - 0.01, y_out, 0.0]) == (True, 1)
    assert check(SIMPLE, "rectangle", [h + HX + MM, 1.0, 0.0]) == (False, 2)


def test_pitched_body_corner_through_face():
    """A pitched body whose parts outside the slab would be outside the gap but whose
    section inside the slab is within it is free (only the slab section matters)."""
    theta = np.deg2rad(30.0)
    # nose up by 30°; the body is long (0.30 m) so its nose/tail leave |z^g| <= 0.10 far
    # from the wall, but at x^g = 0 its section through the 0.10 m slab is small
    zext_body = HX * np.sin(theta) + HZ * np.cos(theta)
    assert zext_body > 0.10  # the whole box would not fit vertically
    c, r = check(SIMPLE, "rectangle", [0.0, 0.0, 0.0], body_rpy_g=(0.0, theta, 0.0))
    assert (c, r) == (False, 1)


# --- rolled gaps -------------------------------------------------------------------------------
@pytest.mark.parametrize("roll_deg", [60.0, 90.0, -90.0, -45.0])
def test_rolled_gap_aligned_body_is_free_misaligned_collides(roll_deg):
    roll = np.deg2rad(roll_deg)
    # body rolled with the gap (relative attitude identity) -> free
    assert check(HARD, "rectangle", [0.0, 0.0, 0.0], roll_gap=roll) == (False, 1)
    # same, written as a world attitude: body roll equal to the gap roll
    gi = _idx(HARD, "rectangle")
    R_wg = gap_rotation(np.array(0.0), np.array(roll))
    q_body = quat_from_euler(roll, 0.0, 0.0)
    p = CENTER.copy()
    cg = reference.corners_gap_frame(p, q_body, CENTER, R_wg)
    assert not reference.collides(cg, HARD.gaps[gi].polygon_m, HARD.gaps[gi].thickness_m)
    # body level in the world (rolled by -roll relative to the gap) -> collision
    c, r = check(HARD, "rectangle", [0.0, 0.0, 0.0], roll_gap=roll, body_rpy_g=(-roll, 0.0, 0.0))
    assert (c, r) == (True, 1)


def test_rolled_gap_with_heading():
    """The wall faces east (yaw 90°): the same rules hold in the gap frame."""
    roll = np.deg2rad(60.0)
    yaw = np.deg2rad(90.0)
    assert check(HARD, "rectangle", [0.0, 0.0, 0.0], roll_gap=roll, yaw=yaw) == (False, 1)
    assert check(HARD, "rectangle", [0.0, 0.0, 0.0], roll_gap=roll, yaw=yaw,
                 body_rpy_g=(-roll, 0.0, 0.0)) == (True, 1)


# --- the gap's inner side walls ------------------------------------------------------------------
@pytest.mark.parametrize("roll_deg", [0.0, 60.0])
def test_grazing_inner_side_wall(roll_deg):
    """Hard rectangle: |y^g| <= 0.22, |z^g| <= 0.08. The body, aligned with the gap, sits in
    the middle of the slab and is moved until its side is 1 mm inside / outside the side face."""
    roll = np.deg2rad(roll_deg)
    for axis, half_gap, half_body in ((1, 0.22, HY), (2, 0.08, HZ)):
        for sign in (1, -1):
            pos_in = np.zeros(3)
            pos_out = np.zeros(3)
            pos_in[axis] = sign * (half_gap - half_body - MM)
            pos_out[axis] = sign * (half_gap - half_body + MM)
            assert check(HARD, "rectangle", pos_in, roll_gap=roll) == (False, 1), (axis, sign)
            assert check(HARD, "rectangle", pos_out, roll_gap=roll) == (True, 1), (axis, sign)


def test_triangle_base():
    """Hard triangle: Table 1 puts its base on the file's x axis; the gap frame's origin is
    the area centroid, so the base lies at z^g = +h/3 (below the centre) and the apex at
    z^g = -2h/3, h = 0.22 m. A level body resting 1 mm above the base line fits; 1 mm
    below it collides."""
    h_tri = 0.22
    half_base = 0.22 * np.sqrt(3.0)
    z_base = h_tri / 3.0
    gi = _idx(HARD, "triangle")
    assert np.isclose(HARD.gaps[gi].polygon_m[:, 1].max(), z_base)
    assert np.isclose(HARD.gaps[gi].polygon_m[:, 1].min(), z_base - h_tri)
    zc_in = z_base - MM - HZ
    top = zc_in - HZ
    # the body's top corners at y^g = +-HY are inside the slanted sides
    assert top > z_base - h_tri * (1 - HY / half_base)
    assert check(HARD, "triangle", [0.0, 0.0, zc_in]) == (False, 1)
    assert check(HARD, "triangle", [0.0, 0.0, z_base - HZ + MM]) == (True, 1)
    # centred on the origin (the centroid) it fits too; raised until its top corners reach
    # the slanted sides (1 mm beyond), it collides
    assert check(HARD, "triangle", [0.0, 0.0, 0.0]) == (False, 1)
    z_side = z_base - h_tri * (1 - HY / half_base)  # side line at |y^g| = HY
    assert check(HARD, "triangle", [0.0, 0.0, z_side + HZ + MM]) == (False, 1)
    assert check(HARD, "triangle", [0.0, 0.0, z_side + HZ - MM]) == (True, 1)


# --- outside the slab ------------------------------------------------------------------------------
@pytest.mark.parametrize("lateral", [0.0, 0.3, 1.0, -2.0, 5.0])
def test_body_before_or_after_wall_is_free(lateral):
    before = -0.05 - HX - MM  # its nose 1 mm in front of the front face
    after = 0.05 + HX + MM  # its tail 1 mm past the back face
    for vertical in (0.0, 0.5):
        assert check(HARD, "rectangle", [before, lateral, vertical]) == (False, 0)
        assert check(HARD, "rectangle", [after, lateral, vertical]) == (False, 2)
        assert check(HARD, "rectangle", [-1.0, lateral, vertical]) == (False, 0)
        assert check(HARD, "rectangle", [2.0, lateral, vertical]) == (False, 2)
        # rotated arbitrarily, far away: still no collision
        assert check(HARD, "rhombus", [-0.6, lateral, vertical], body_rpy_g=(1.0, 0.7, -2.0)) == (False, 0)
    # and the same lateral offsets inside the slab, off the gap: collision
    if abs(lateral) >= 0.3:
        assert check(HARD, "rectangle", [0.0, lateral, 0.0]) == (True, 1)


def test_region_classification():
    assert check(HARD, "rectangle", [-0.5, 0.0, 0.0])[1] == 0  # F^0
    assert check(HARD, "rectangle", [0.0, 0.0, 0.0])[1] == 1  # F^g
    assert check(HARD, "rectangle", [0.5, 0.0, 0.0])[1] == 2  # F^1
    # a part in the slab counts as F^g on either side
    assert check(HARD, "rectangle", [-0.05 - HX + MM, 0.0, 0.0])[1] == 1
    assert check(HARD, "rectangle", [0.05 + HX - MM, 0.0, 0.0])[1] == 1
    # a yawed body (its length along y^g) is thinner along x^g
    yaw90 = (0.0, 0.0, np.pi / 2)
    assert check(SIMPLE, "rectangle", [-0.05 - HY - 2 * MM, 0.0, 0.0], body_rpy_g=yaw90)[1] == 0
    assert check(SIMPLE, "rectangle", [-0.05 - HY + 2 * MM, 0.0, 0.0], body_rpy_g=yaw90)[1] == 1


def test_region_via_reference_helper_directly():
    corners = reference.collider_corners_body()
    assert corners.shape == (8, 3)
    assert np.allclose(np.abs(corners), [HX, HY, HZ])
    assert reference.region(corners + [-1.0, 0, 0], 0.1) == 0
    assert reference.region(corners, 0.1) == 1
    assert reference.region(corners + [1.0, 0, 0], 0.1) == 2


# --- placed through the environment ----------------------------------------------------------------
def test_env_placed_pose_collides_on_first_step():
    """GapVecEnv with given tasks: a body straddling the slab off the gap collides at once;
    a centred aligned one is free."""
    gi = _idx(HARD, "rectangle")
    n = 2
    c = np.tile(CENTER, (n, 1))
    p0 = c + np.array([[0.0, 0.5, 0.0], [-0.5, 0.0, 0.0]])
    tasks = TaskBatch(gap_index=np.full(n, gi), roll_rad=np.zeros(n), yaw_rad=np.zeros(n), center_m=c, p0_m=p0,
                      v0_m_s=np.zeros((n, 3)), q0_wxyz=np.tile([1.0, 0, 0, 0], (n, 1)), subspace=np.full(n, -1))
    env = GapVecEnv(n, HARD, autoreset=False)
    env.reset(seed=0, options={"tasks": tasks})
    _, _, term, trunc, info = env.step(np.tile(HOVER_ACTION, (n, 1)))
    assert list(term) == [True, False]
    assert info["outcome"][0] == COLLISION
    assert env.region[1] == 0


# --- kernel == reference on random poses ------------------------------------------------------------
@pytest.mark.parametrize("gs", [HARD, SIMPLE], ids=["hard", "simple"])
def test_kernel_matches_reference_random_poses(gs):
    rng = np.random.default_rng(2024)
    n = 500
    gi = rng.integers(0, len(gs.gaps), size=n)
    roll = rng.uniform(-np.pi / 2, np.pi / 2, n)
    yaw = rng.uniform(-np.pi, np.pi, n)
    R_wg = gap_rotation(yaw, roll)
    center = CENTER + rng.normal(0, 1.0, (n, 3))
    pg = np.stack([rng.uniform(-0.4, 0.4, n), rng.uniform(-0.3, 0.3, n), rng.uniform(-0.2, 0.2, n)], 1)
    # half of them aligned with the gap up to a small error and near its centre, half random
    even = np.arange(n) % 2 == 0
    pg[even, 1:] *= 0.15
    p = center + np.einsum("nij,nj->ni", R_wg, pg)
    R_gb = quat_to_rotmat(quat_from_euler(rng.normal(0, 0.1, n), rng.normal(0, 0.1, n), rng.normal(0, 0.1, n)))
    q_al = rotmat_to_quat(R_wg @ R_gb)
    q_rand = rng.normal(size=(n, 4))
    q_rand /= np.linalg.norm(q_rand, axis=1, keepdims=True)
    q = np.where(even[:, None], q_al, q_rand)
    ker_c, ker_r, ker_cl = kernel_collide(gs, p, q, gi, center, R_wg, with_clearance=True)
    ref_c = np.zeros(n, dtype=bool)
    ref_r = np.zeros(n, dtype=np.int64)
    for i in range(n):
        g = gs.gaps[gi[i]]
        cg = reference.corners_gap_frame(p[i], q[i], center[i], R_wg[i])
        ref_c[i] = reference.collides(cg, g.polygon_m, g.thickness_m)
        ref_r[i] = reference.region(cg, g.thickness_m)
    assert np.array_equal(ker_c, ref_c)
    assert np.array_equal(ker_r, ref_r)
    # the clearance says the same: a collision is a clearance <= 0, nothing in the slab none at all
    assert np.array_equal(ker_c, ker_cl <= 0.0)
    assert np.all((ker_cl == kernels.NO_SECTION) == (ker_r != 1))
    # the sample covers every case
    assert ref_c.sum() > 50 and (~ref_c & (ref_r == 1)).sum() > 20
    assert set(np.unique(ref_r)) == {0, 1, 2}


def test_clearance_is_the_distance_to_the_nearest_edge():
    """Hard rectangle (44 x 16 cm) at zero roll, a level body (30 x 10 cm cross-section) in the
    slab: centred it clears the long edges by 3 cm, 2 cm up by 1 cm, 4 cm up it is 1 cm inside the
    edge (-1 cm, a collision); a corner of a 10-degree-rolled body reaches 0.15 sin 10 + 0.05 cos 10
    above the centre, so centred it clears 8 cm - 7.53 cm."""
    gi = _idx(HARD, "rectangle")
    R = np.eye(3)[None]
    level = np.array([[1.0, 0.0, 0.0, 0.0]])

    def clearance(pos_g, q=level):
        _, _, cl = kernel_collide(HARD, CENTER + np.asarray([pos_g]), q, [gi], CENTER[None], R, with_clearance=True)
        return float(cl[0])

    assert clearance([0.0, 0.0, 0.0]) == pytest.approx(0.03, abs=1e-12)
    assert clearance([0.04, 0.0, -0.02]) == pytest.approx(0.01, abs=1e-12)  # NED: z up is negative
    assert clearance([0.0, 0.0, 0.04]) == pytest.approx(-0.01, abs=1e-12)
    q = quat_from_euler(np.radians(10.0), 0.0, 0.0)[None]
    want = 0.08 - (0.15 * np.sin(np.radians(10.0)) + 0.05 * np.cos(np.radians(10.0)))
    assert clearance([0.0, 0.0, 0.0], q) == pytest.approx(want, abs=1e-12)
    assert clearance([-0.5, 0.0, 0.0]) == kernels.NO_SECTION


def test_per_gap_thickness():
    """A user set with a thin (0.10 m) and a thick (0.40 m) wall: a body 1 cm in front of the
    thin slab, off the gap, is free there but inside the thick one (collision)."""
    from sim_bridge.gapset import parse_gapset

    gs = parse_gapset('[[gap]]\nname = "thin"\nvertices_cm = [[25, 10], [-25, 10], [-25, -10], [25, -10]]\n'
                      '[[gap]]\nname = "thick"\nthickness_m = 0.4\n'
                      'vertices_cm = [[25, 10], [-25, 10], [-25, -10], [25, -10]]\n', source="<two>")
    pos = [-0.05 - HX - 0.01, 0.5, 0.0]
    assert check(gs, "thin", pos) == (False, 0)
    assert check(gs, "thick", pos) == (True, 1)
    # centred in the thick gap's slab, aligned: free; 1 mm over its side: collision
    assert check(gs, "thick", [0.0, 0.25 - HY - MM, 0.0]) == (False, 1)
    assert check(gs, "thick", [0.0, 0.25 - HY + MM, 0.0]) == (True, 1)
    assert check(gs, "thick", [0.2 + HX + MM, 3.0, 0.0]) == (False, 2)
