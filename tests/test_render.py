"""Tests of the batched depth + mask renderer (sim_bridge.render)."""
from __future__ import annotations

import numpy as np
import pytest

from gaprt.contract import CAMERA, CameraModel
from sim_bridge.gapset import load_gapset
from sim_bridge.render import camera_tables, render_depth_mask, render_reference_pixel
from sim_bridge.rotations import quat_from_euler, quat_to_rotmat, rotmat_to_quat
from sim_bridge.tasks import TaskDistribution, gap_rotation

GS = load_gapset("hard")
POLYS, NVERTS = GS.padded_polygons()
THICK = np.array([g.thickness_m for g in GS.gaps])
IDX = {name: i for i, name in enumerate(GS.names)}
MAXD = CAMERA.max_depth_m
CENTER = np.array([0.0, 0.0, -2.0])
RAYS, VALID = camera_tables(CAMERA)
VALID = VALID.astype(bool)


def _render(p, q, R_wg, gi, thickness=THICK, camera=CAMERA, center=CENTER):
    p = np.atleast_2d(p)
    n = len(p)
    return render_depth_mask(p, np.atleast_2d(q), np.broadcast_to(center, (n, 3)),
                             np.broadcast_to(R_wg, (n, 3, 3)), np.broadcast_to(gi, (n,)),
                             POLYS, NVERTS, thickness, camera=camera)


def _random_quats(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


# (1) ---------------------------------------------------------------------------------
def test_front_on_view_analytic():
    gi = IDX["rectangle"]
    h = 0.5 * THICK[gi]
    R = gap_rotation(0.0, 0.0)
    p = CENTER + np.array([-2.0, 0.0, 0.0])
    f = _render(p, [1.0, 0.0, 0.0, 0.0], R, gi)[0]
    # the four pixels around the principal point look through the hole
    for v, u in [(63, 63), (63, 64), (64, 63), (64, 64)]:
        assert f[1, v, u] == 0.0
        assert f[0, v, u] == MAXD
    # pixels well outside the hole see the front face at range (2 - h) / cos(theta)
    cu, cv = CAMERA.principal_px
    for v, u in [(64, 104), (64, 20), (10, 64), (110, 64), (30, 30), (100, 95)]:
        theta = np.hypot(u - cu, v - cv) / CAMERA.focal_px
        assert theta < np.deg2rad(60.0)
        assert f[1, v, u] == 1.0
        assert abs(f[0, v, u] - (2.0 - h) / np.cos(theta)) < 1e-4
    # along the centre row the hole spans exactly the pixels whose ray passes inside the
    # rectangle at both faces (44 cm x 16 cm)
    row = 64
    hw, hh = 0.22, 0.08
    for u in range(CAMERA.width):
        d = RAYS[row, u]
        if not VALID[row, u]:
            continue
        through = True
        for xf in (2.0 - h, 2.0 + h):
            s = xf / d[0]
            through &= abs(s * d[1]) < hw and abs(s * d[2]) < hh
        assert f[1, row, u] == (0.0 if through else 1.0), u
    assert 10 <= int((f[1, row] == 0).sum() - (~VALID[row]).sum()) <= 16


def test_image_orientation():
    """u grows with body +y (east here), v with body +z (down)."""
    gi = IDX["rectangle"]
    R = gap_rotation(0.0, 0.0)
    cu, cv = CAMERA.principal_px
    # camera 1 m east of the gap axis: the hole appears to the left (u < cu)
    f = _render(CENTER + [-2.0, 1.0, 0.0], [1, 0, 0, 0], R, gi)[0]
    vs, us = np.nonzero((f[1] == 0) & VALID)
    assert len(us) > 0 and us.max() < cu
    # camera 0.8 m below the gap: the hole appears above (v < cv)
    f = _render(CENTER + [-2.0, 0.0, 0.8], [1, 0, 0, 0], R, gi)[0]
    vs, us = np.nonzero((f[1] == 0) & VALID)
    assert len(vs) > 0 and vs.max() < cv


# (2) ---------------------------------------------------------------------------------
def _poses(rng):
    """Cameras in front (task start poses), near the gap, inside it, behind the wall and
    inside the solid wall; mixed geometries and thicknesses."""
    n = 4
    tb = TaskDistribution(GS).sample(rng, n)
    P, Q, C, R, GI = [tb.p0_m], [tb.q0_wxyz], [tb.center_m], [tb.R_wg], [tb.gap_index]
    G = len(GS.gaps)
    for kind in ("near", "inside", "behind", "material"):
        gi = rng.integers(0, G, size=n)
        Rg = gap_rotation(rng.uniform(-0.5, 0.5, n), rng.uniform(-1.5, 1.5, n))
        poly_mean = np.array([POLYS[g, :NVERTS[g]].mean(0) for g in gi])
        vert = np.array([POLYS[g, rng.integers(NVERTS[g])] for g in gi])
        h = 0.5 * THICK[gi] * 3.0  # the thick walls used below
        if kind == "near":
            x = rng.uniform(-0.6, -h - 0.02)
            yz = rng.uniform(-0.3, 0.3, (n, 2))
        elif kind == "inside":
            x = rng.uniform(-0.9, 0.9, n) * h
            yz = poly_mean + rng.uniform(0.0, 0.8, (n, 1)) * (vert - poly_mean)
        elif kind == "behind":
            x = rng.uniform(h + 0.02, 2.0, n)
            yz = rng.uniform(-0.6, 0.6, (n, 2))
        else:
            x = rng.uniform(-0.9, 0.9, n) * h
            yz = rng.uniform(1.0, 2.0, (n, 2)) * rng.choice([-1, 1], (n, 2))
        off_g = np.column_stack([np.broadcast_to(x, (n,)), yz])
        C.append(np.broadcast_to(CENTER, (n, 3)).copy())
        P.append(CENTER + np.einsum("nij,nj->ni", Rg, off_g))
        Q.append(_random_quats(rng, n))
        R.append(Rg)
        GI.append(gi)
    return tuple(np.concatenate(a) for a in (P, Q, C, R, GI))


def _check_pixels(frames, P, Q, C, R, GI, thick, picks, camera=CAMERA):
    rays, _ = camera_tables(camera)
    n_checked = 0
    for i, v, u in picks:
        g = GI[i]
        d_ref, hit_ref = render_reference_pixel(P[i], Q[i], C[i], R[i], POLYS[g, :NVERTS[g]],
                                                thick[g], rays[v, u], max_depth=camera.max_depth_m)
        assert bool(frames[i, 1, v, u]) == hit_ref, (i, v, u)
        assert abs(float(frames[i, 0, v, u]) - d_ref) < 1e-5, (i, v, u, frames[i, 0, v, u], d_ref)
        n_checked += 1
    return n_checked


def test_matches_reference_random_rays():
    rng = np.random.default_rng(1234)
    P, Q, C, R, GI = _poses(rng)
    thick = THICK * 3.0  # thick walls: more inner side-face hits
    frames = render_depth_mask(P, Q, C, R, GI, POLYS, NVERTS, thick)
    picks = []
    vv, uu = np.nonzero(VALID)
    for i in range(len(P)):
        for k in rng.choice(len(vv), 14, replace=False):
            picks.append((i, vv[k], uu[k]))
        m = frames[i, 1]
        edge = VALID & ((m != np.roll(m, 1, 0)) | (m != np.roll(m, 1, 1)))  # mask boundaries
        ev, eu = np.nonzero(edge)
        for k in rng.choice(len(ev), min(10, len(ev)), replace=False):
            picks.append((i, ev[k], eu[k]))
    assert _check_pixels(frames, P, Q, C, R, GI, thick, picks) >= 300
    # the batch really covered the interesting cases
    assert (frames[:, 1][:, VALID] == 0).any()  # seen through the hole
    assert (frames[:, 0][:, VALID] < 1e-6).any()  # camera inside the material


def test_matches_reference_full_small_frames():
    cam = CameraModel(width=20, height=20)
    rng = np.random.default_rng(7)
    P, Q, C, R, GI = _poses(rng)
    sel = np.array([0, 5, 9, 13, 17])  # front, near, inside, behind, material
    P, Q, C, R, GI = P[sel], Q[sel], C[sel], R[sel], GI[sel]
    thick = THICK * 3.0
    frames = render_depth_mask(P, Q, C, R, GI, POLYS, NVERTS, thick, camera=cam)
    assert frames.shape == (len(sel), 2, 20, 20)
    _, valid = camera_tables(cam)
    picks = [(i, v, u) for i in range(len(sel)) for v in range(20) for u in range(20) if valid[v, u]]
    _check_pixels(frames, P, Q, C, R, GI, thick, picks, camera=cam)
    assert np.all(frames[:, 0][:, ~valid.astype(bool)] == cam.max_depth_m)
    assert np.all(frames[:, 1][:, ~valid.astype(bool)] == 0.0)


# (3) ---------------------------------------------------------------------------------
def test_inner_side_faces_visible_obliquely():
    gi = IDX["rectangle"]
    h = 0.5 * THICK[gi]
    R = gap_rotation(0.2, 0.3)
    off = np.array([-0.8, 0.5, 0.1])  # gap frame: in front, to the side
    p = CENTER + R @ off
    look = -off / np.linalg.norm(off)  # at the gap centre, in the gap frame
    yaw = np.arctan2(look[1], look[0])
    pitch = -np.arcsin(look[2])
    R_wb = R @ quat_to_rotmat(quat_from_euler(0.0, pitch, yaw))  # body -> gap -> world
    q = rotmat_to_quat(R_wb)
    f = _render(p, q, R, gi)[0]
    hit = (f[1] == 1) & VALID & (f[0] < MAXD)
    # hit points in the gap frame
    pts_w = p + f[0][..., None] * np.einsum("ij,hwj->hwi", R_wb, RAYS)
    pts_g = (pts_w - CENTER) @ R
    inner = hit & (np.abs(pts_g[..., 0]) < h - 1e-3)
    assert inner.sum() >= 20, inner.sum()
    # those points lie on the side faces: on the rectangle's boundary
    yz = pts_g[inner][:, 1:]
    on_y = np.abs(np.abs(yz[:, 0]) - 0.22) < 1e-4
    on_z = np.abs(np.abs(yz[:, 1]) - 0.08) < 1e-4
    assert np.all(on_y | on_z)
    assert np.all((np.abs(yz[:, 0]) <= 0.22 + 1e-4) & (np.abs(yz[:, 1]) <= 0.08 + 1e-4))
    # and the hole is still partly see-through from there
    assert ((f[1] == 0) & VALID).sum() > 20


# (4) ---------------------------------------------------------------------------------
@pytest.mark.parametrize("roll", [0.35, -0.9, 1.4])
def test_roll_with_gap_leaves_mask_invariant(roll):
    gi = IDX["rhombus"]
    yaw = 0.4
    d = 1.7
    R0 = gap_rotation(yaw, 0.0)
    R1 = gap_rotation(yaw, roll)
    p = CENTER - d * R0[:, 0]  # on the normal axis (roll does not move the normal)
    f_ref = _render(p, quat_from_euler(0.0, 0.0, yaw), R0, gi)[0]
    f_rol = _render(p, quat_from_euler(roll, 0.0, yaw), R1, gi)[0]
    assert np.count_nonzero(f_ref[1] != f_rol[1]) <= 2
    both = (f_ref[1] == 1) & (f_rol[1] == 1)
    assert np.max(np.abs(f_ref[0][both] - f_rol[0][both])) < 1e-5
    # not vacuous: rolling only the gap changes the picture
    f_gap = _render(p, quat_from_euler(0.0, 0.0, yaw), R1, gi)[0]
    assert np.count_nonzero(f_ref[1] != f_gap[1]) > 30


# (5) ---------------------------------------------------------------------------------
def test_shape_dtype_range_and_out():
    rng = np.random.default_rng(3)
    P, Q, C, R, GI = _poses(rng)
    f = render_depth_mask(P, Q, C, R, GI, POLYS, NVERTS, THICK)
    n = len(P)
    assert f.shape == (n, 2, CAMERA.height, CAMERA.width)
    assert f.dtype == np.float32
    assert np.all(np.isfinite(f))
    assert f[:, 0].min() >= 0.0 and f[:, 0].max() <= MAXD
    assert set(np.unique(f[:, 1]).tolist()) <= {0.0, 1.0}
    assert np.all(f[:, 0][:, ~VALID] == MAXD) and np.all(f[:, 1][:, ~VALID] == 0.0)
    # through-the-hole / no-hit pixels read max depth
    assert np.all(f[:, 0][f[:, 1] == 0] == MAXD)
    out = np.full_like(f, -1.0)
    g = render_depth_mask(P, Q, C, R, GI, POLYS, NVERTS, THICK, out=out)
    assert g is out and np.array_equal(out, f)
    with pytest.raises(ValueError):
        render_depth_mask(P, Q, C, R, GI, POLYS, NVERTS, THICK, out=np.empty(f.shape, np.float64))
    # a camera far away still sees the wall (mask 1) at clipped depth
    Rz = gap_rotation(0.0, 0.0)
    far = _render(CENTER + [-20.0, 0.0, 0.0], [1, 0, 0, 0], Rz, IDX["triangle"])[0]
    assert np.all(far[0][VALID] == MAXD) and np.all(far[1][VALID] == 1.0)
    # a camera embedded in the wall material reads depth 0, mask 1
    emb = _render(CENTER + [0.0, 3.0, 0.0], [1, 0, 0, 0], Rz, IDX["triangle"])[0]
    assert np.all(emb[0][VALID] == 0.0) and np.all(emb[1][VALID] == 1.0)
