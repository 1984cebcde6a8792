"""Batched, exact depth + mask renderer (numba) for the wall-with-a-gap world.

World: an infinite slab ``|x^g| <= thickness / 2`` (``x^g = R_wg[:, 0] . (p - center)``)
minus the convex gap prism (points whose ``(y^g, z^g)`` lie strictly inside the gap
polygon). Nothing else. The camera (:class:`gaprt.contract.CameraModel`) sits at the
body origin and looks along body +x.

Every ray is cast exactly against that geometry (front face plane, back face plane
and the prism side faces, i.e. each polygon edge extruded through the thickness):
along a ray, the slab is one interval ``[lo, hi]`` of the ray parameter (clipped to
``s >= 0``) and the prism is one open interval ``(e0, e1)`` (the polygon is convex),
so the first point on solid material is ``lo`` unless ``lo`` lies inside the prism,
and then it is the prism exit ``e1`` (a hit on an inner side face) if ``e1 <= hi``,
else the ray passes through the hole. The polygon tests are O(1) for most pixels
(bounding box reject, inscribed circle accept) and O(log V) otherwise; the side-face
exit is O(V) but only for rays that enter the hole.

Output ``[N, 2, H, W]`` float32: channel 0 depth (Euclidean range along the ray, m,
clipped to ``camera.max_depth_m``; ``max_depth_m`` where there is no hit and outside
the image circle), channel 1 mask (1.0 where the ray hits the wall, at any range,
including the inner side faces of the hole; 0.0 elsewhere and outside the image
circle). A camera inside the solid wall reads depth 0 and mask 1.

:func:`render_reference_pixel` is the slow scalar reference the tests hold the
renderer equal to; :func:`bench_render` measures throughput; :func:`save_frame_png`
draws one frame.
"""
from __future__ import annotations

import functools
import math
import time

import numba as nb
import numpy as np

from gaprt.contract import CAMERA, CameraModel

from .rotations import quat_to_rotmat

_jit = dict(cache=True, fastmath=False)
_INF = np.inf


# --- camera tables ----------------------------------------------------------------------
@functools.lru_cache(maxsize=8)
def camera_tables(camera: CameraModel = CAMERA) -> tuple[np.ndarray, np.ndarray]:
    """Unit rays in body FRD ``[H, W, 3]`` (float64, C-contiguous) and the image-circle
    mask ``[H, W]`` (uint8), computed once per camera model (read-only arrays)."""
    rays, valid = camera.pixel_rays()
    rays = np.ascontiguousarray(rays, dtype=np.float64)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    valid = np.ascontiguousarray(valid, dtype=np.uint8)
    rays.setflags(write=False)
    valid.setflags(write=False)
    return rays, valid


_RAYS, _VALID = camera_tables(CAMERA)  # the default camera, precomputed at import


# --- numba kernels ----------------------------------------------------------------------
@nb.njit(**_jit)
def gap_tables(polys, nverts):
    """Per-gap acceleration data ``[G, 7]``: bounding box (ymin, ymax, zmin, zmax),
    an interior point (cy, cz) and the squared radius of a circle around it that lies
    strictly inside the polygon (slightly shrunk)."""
    G = polys.shape[0]
    tab = np.empty((G, 7))
    for g in range(G):
        nv = nverts[g]
        ymin, ymax, zmin, zmax = 1e300, -1e300, 1e300, -1e300
        cy, cz = 0.0, 0.0
        for j in range(nv):
            y, z = polys[g, j, 0], polys[g, j, 1]
            ymin = min(ymin, y)
            ymax = max(ymax, y)
            zmin = min(zmin, z)
            zmax = max(zmax, z)
            cy += y
            cz += z
        cy /= nv
        cz /= nv  # vertex mean: strictly inside a convex polygon
        r = 1e300
        for j in range(nv):
            k = j + 1 if j + 1 < nv else 0
            ay, az = polys[g, j, 0], polys[g, j, 1]
            ey, ez = polys[g, k, 0] - ay, polys[g, k, 1] - az
            dist = (ey * (cz - az) - ez * (cy - ay)) / math.sqrt(ey * ey + ez * ez)
            r = min(r, dist)
        r = max(r, 0.0) * (1.0 - 1e-6)
        tab[g, 0], tab[g, 1], tab[g, 2], tab[g, 3] = ymin, ymax, zmin, zmax
        tab[g, 4], tab[g, 5], tab[g, 6] = cy, cz, r * r
    return tab


@nb.njit(inline="always", **_jit)
def _inside_strict(qy, qz, poly, nv, tab):
    """True if (qy, qz) lies strictly inside the CCW convex polygon (boundary = outside)."""
    if qy <= tab[0] or qy >= tab[1] or qz <= tab[2] or qz >= tab[3]:
        return False
    ry, rz = qy - tab[4], qz - tab[5]
    if ry * ry + rz * rz < tab[6]:
        return True
    # fan from vertex 0: binary search for the wedge (v0, v_lo, v_lo+1) holding q
    ay, az = poly[0, 0], poly[0, 1]
    wy, wz = qy - ay, qz - az
    if (poly[1, 0] - ay) * wz - (poly[1, 1] - az) * wy <= 0.0:
        return False
    if (poly[nv - 1, 0] - ay) * wz - (poly[nv - 1, 1] - az) * wy >= 0.0:
        return False
    lo, hi = 1, nv - 1
    while hi - lo > 1:
        mid = (lo + hi) >> 1
        if (poly[mid, 0] - ay) * wz - (poly[mid, 1] - az) * wy > 0.0:
            lo = mid
        else:
            hi = mid
    by, bz = poly[lo, 0], poly[lo, 1]
    return (poly[hi, 0] - by) * (qz - bz) - (poly[hi, 1] - bz) * (qy - by) > 0.0


@nb.njit(inline="always", **_jit)
def _cast(ox, oy, oz, dx, dy, dz, h, poly, nv, tab):
    """First hit of the ray o + s d (gap frame, s >= 0) on the wall: (s, hit)."""
    if dx != 0.0:
        inv = 1.0 / dx
        sa = (-h - ox) * inv
        sb = (h - ox) * inv
        if sa > sb:
            sa, sb = sb, sa
        lo = max(sa, 0.0)
        hi = sb
        if lo > hi:
            return _INF, False
    else:
        if ox < -h or ox > h:
            return _INF, False
        lo, hi = 0.0, _INF
    if not _inside_strict(oy + lo * dy, oz + lo * dz, poly, nv, tab):
        return lo, True  # front/back face (or the camera is inside the material)
    if hi < _INF and _inside_strict(oy + hi * dy, oz + hi * dz, poly, nv, tab):
        return _INF, False  # both ends inside the convex prism: straight through the hole
    # enters the hole, leaves the prism through a side face inside the slab
    e1 = _INF
    for j in range(nv):
        k = j + 1 if j + 1 < nv else 0
        ay, az = poly[j, 0], poly[j, 1]
        ey, ez = poly[k, 0] - ay, poly[k, 1] - az
        fd = ey * dz - ez * dy
        if fd < 0.0:
            t = (ey * (oz - az) - ez * (oy - ay)) / -fd
            if t < e1:
                e1 = t
    if e1 == _INF:
        return _INF, False
    return min(max(e1, lo), hi), True


@nb.njit(parallel=True, **_jit)
def render_kernel(p, q, center, R_wg, gap_index, polys, nverts, thickness, tab, rays, valid,
                  max_depth, out):
    """Fill ``out [N, 2, H, W]`` (float32). Parallel over env x image row."""
    N = p.shape[0]
    H, W = rays.shape[0], rays.shape[1]
    md = np.float32(max_depth)
    for k in nb.prange(N * H):
        i = k // H
        r = k - i * H
        # body -> world from the (normalised) quaternion
        q0, q1, q2, q3 = q[i, 0], q[i, 1], q[i, 2], q[i, 3]
        qn = 1.0 / math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
        q0 *= qn
        q1 *= qn
        q2 *= qn
        q3 *= qn
        b00 = 1 - 2 * (q2 * q2 + q3 * q3); b01 = 2 * (q1 * q2 - q0 * q3); b02 = 2 * (q1 * q3 + q0 * q2)
        b10 = 2 * (q1 * q2 + q0 * q3); b11 = 1 - 2 * (q1 * q1 + q3 * q3); b12 = 2 * (q2 * q3 - q0 * q1)
        b20 = 2 * (q1 * q3 - q0 * q2); b21 = 2 * (q2 * q3 + q0 * q1); b22 = 1 - 2 * (q1 * q1 + q2 * q2)
        G = R_wg[i]
        # M = R_wg^T R_wb: body -> gap frame
        m00 = G[0, 0] * b00 + G[1, 0] * b10 + G[2, 0] * b20
        m01 = G[0, 0] * b01 + G[1, 0] * b11 + G[2, 0] * b21
        m02 = G[0, 0] * b02 + G[1, 0] * b12 + G[2, 0] * b22
        m10 = G[0, 1] * b00 + G[1, 1] * b10 + G[2, 1] * b20
        m11 = G[0, 1] * b01 + G[1, 1] * b11 + G[2, 1] * b21
        m12 = G[0, 1] * b02 + G[1, 1] * b12 + G[2, 1] * b22
        m20 = G[0, 2] * b00 + G[1, 2] * b10 + G[2, 2] * b20
        m21 = G[0, 2] * b01 + G[1, 2] * b11 + G[2, 2] * b21
        m22 = G[0, 2] * b02 + G[1, 2] * b12 + G[2, 2] * b22
        wx, wy, wz = p[i, 0] - center[i, 0], p[i, 1] - center[i, 1], p[i, 2] - center[i, 2]
        ox = G[0, 0] * wx + G[1, 0] * wy + G[2, 0] * wz
        oy = G[0, 1] * wx + G[1, 1] * wy + G[2, 1] * wz
        oz = G[0, 2] * wx + G[1, 2] * wy + G[2, 2] * wz
        g = gap_index[i]
        poly = polys[g]
        nv = nverts[g]
        tg = tab[g]
        h = 0.5 * thickness[g]
        for c in range(W):
            if valid[r, c] == 0:
                out[i, 0, r, c] = md
                out[i, 1, r, c] = 0.0
                continue
            bx, by, bz = rays[r, c, 0], rays[r, c, 1], rays[r, c, 2]
            dx = m00 * bx + m01 * by + m02 * bz
            dy = m10 * bx + m11 * by + m12 * bz
            dz = m20 * bx + m21 * by + m22 * bz
            s, hit = _cast(ox, oy, oz, dx, dy, dz, h, poly, nv, tg)
            if hit:
                out[i, 0, r, c] = md if s > max_depth else np.float32(s)
                out[i, 1, r, c] = 1.0
            else:
                out[i, 0, r, c] = md
                out[i, 1, r, c] = 0.0


# --- public API -------------------------------------------------------------------------
def render_depth_mask(p, q, center, R_wg, gap_index, polys, nverts, thickness,
                      camera: CameraModel = CAMERA, out: np.ndarray | None = None) -> np.ndarray:
    """Render depth + mask images for N cameras, ``float32 [N, 2, H, W]``.

    p [N, 3] camera (body) position, world NED, m; q [N, 4] attitude w-x-y-z, body FRD ->
    world NED; center [N, 3] gap centre (on the wall's mid-plane), NED; R_wg [N, 3, 3]
    gap frame -> world (column 0 = wall normal); gap_index [N] int into polys [G, V, 2]
    (CCW (y^g, z^g) vertices, m, padded), nverts [G], thickness [G] (m). ``out``: an
    optional C-contiguous float32 ``[N, 2, H, W]`` buffer to fill (returned).
    """
    f64 = np.float64
    p = np.ascontiguousarray(p, dtype=f64)
    q = np.ascontiguousarray(q, dtype=f64)
    N = p.shape[0]
    center = np.ascontiguousarray(np.broadcast_to(center, (N, 3)), dtype=f64)
    R_wg = np.ascontiguousarray(np.broadcast_to(R_wg, (N, 3, 3)), dtype=f64)
    gap_index = np.ascontiguousarray(np.broadcast_to(gap_index, (N,)), dtype=np.int64)
    polys = np.ascontiguousarray(polys, dtype=f64)
    nverts = np.ascontiguousarray(nverts, dtype=np.int64)
    thickness = np.ascontiguousarray(np.broadcast_to(thickness, nverts.shape), dtype=f64)
    if p.shape != (N, 3) or q.shape != (N, 4):
        raise ValueError(f"p must be [N, 3] and q [N, 4], got {p.shape} and {q.shape}")
    G = polys.shape[0]
    if polys.ndim != 3 or polys.shape[2] != 2 or nverts.shape != (G,):
        raise ValueError(f"polys must be [G, V, 2] and nverts [G], got {polys.shape}, {nverts.shape}")
    if np.any(nverts < 3) or np.any(nverts > polys.shape[1]):
        raise ValueError(f"nverts must be in [3, {polys.shape[1]}], got {nverts.tolist()}")
    if N and (gap_index.min() < 0 or gap_index.max() >= G):
        raise ValueError(f"gap_index out of range [0, {G})")
    H, W = camera.height, camera.width
    if out is None:
        out = np.empty((N, 2, H, W), dtype=np.float32)
    elif out.shape != (N, 2, H, W) or out.dtype != np.float32 or not out.flags.c_contiguous:
        raise ValueError(f"out must be C-contiguous float32 {(N, 2, H, W)}, got {out.dtype} {out.shape}")
    rays, valid = (_RAYS, _VALID) if camera == CAMERA else camera_tables(camera)
    if N:
        tab = gap_tables(polys, nverts)
        render_kernel(p, q, center, R_wg, gap_index, polys, nverts, thickness, tab, rays, valid,
                      float(camera.max_depth_m), out)
    return out


def render_reference_pixel(p, q, center, R_wg, polygon, thickness, ray_body,
                           max_depth: float = CAMERA.max_depth_m) -> tuple[float, bool]:
    """Slow, obviously-correct depth and hit for one ray (plain NumPy).

    ``ray_body`` [3] direction in body FRD (normalised here); ``polygon`` [V, 2] CCW in
    (y^g, z^g) (unpadded). Candidate ray parameters: 0 (the camera itself), the front
    and back face planes, and the plane of every side face (polygon edge extruded along
    x^g); the first hit is the smallest candidate whose point lies on solid material
    (inside the closed slab and not strictly inside the polygon). Returns
    ``(min(range, max_depth), hit)``, with ``max_depth`` when there is no hit.
    """
    R_wg = np.asarray(R_wg, dtype=float)
    qv = np.asarray(q, dtype=float)
    R_wb = quat_to_rotmat(qv / np.linalg.norm(qv))
    d_b = np.asarray(ray_body, dtype=float)
    d = R_wg.T @ (R_wb @ (d_b / np.linalg.norm(d_b)))  # gap frame
    o = R_wg.T @ (np.asarray(p, dtype=float) - np.asarray(center, dtype=float))
    poly = np.asarray(polygon, dtype=float)
    a = poly
    e = np.roll(poly, -1, axis=0) - poly  # edge j: a[j] -> a[j] + e[j]
    h = 0.5 * float(thickness)

    cands = [0.0]
    if d[0] != 0.0:
        cands += [(-h - o[0]) / d[0], (h - o[0]) / d[0]]
    for j in range(len(poly)):
        # side face j: points with cross(e_j, (y, z) - a_j) == 0
        f0 = e[j, 0] * (o[2] - a[j, 1]) - e[j, 1] * (o[1] - a[j, 0])
        fd = e[j, 0] * d[2] - e[j, 1] * d[1]
        if fd != 0.0:
            cands.append(-f0 / fd)
    s = np.array([c for c in cands if c >= 0.0])
    pts = o[None, :] + s[:, None] * d[None, :]
    in_slab = np.abs(pts[:, 0]) <= h + 1e-9
    cross = (e[None, :, 0] * (pts[:, None, 2] - a[None, :, 1])
             - e[None, :, 1] * (pts[:, None, 1] - a[None, :, 0])) / np.linalg.norm(e, axis=1)[None, :]
    in_hole = np.all(cross > 1e-12, axis=1)
    solid = in_slab & ~in_hole
    if not np.any(solid):
        return float(max_depth), False
    return float(min(s[solid].min(), max_depth)), True


def save_frame_png(frame: np.ndarray, path, title: str = "",
                   max_depth: float = CAMERA.max_depth_m) -> None:
    """Save one frame ``[2, H, W]`` as a PNG: depth (m, with a colour bar) | mask."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    frame = np.asarray(frame, dtype=np.float32)
    fig = Figure(figsize=(9.0, 4.2))
    FigureCanvasAgg(fig)
    ax0, ax1 = fig.subplots(1, 2)
    im = ax0.imshow(frame[0], cmap="viridis_r", vmin=0.0, vmax=max_depth, interpolation="nearest")
    ax0.set_title("depth")
    fig.colorbar(im, ax=ax0, fraction=0.046, pad=0.04).set_label("depth [m]")
    ax1.imshow(frame[1], cmap="gray", vmin=0.0, vmax=1.0, interpolation="nearest")
    ax1.set_title("mask (1 = wall)")
    for ax in (ax0, ax1):
        ax.set_xlabel("u [px] (body +y)")
        ax.set_ylabel("v [px] (body +z)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(str(path), dpi=100)


def _bench_inputs(n_envs: int, seed: int, approach: bool):
    from .gapset import load_gapset
    from .tasks import TaskDistribution

    gs = load_gapset("hard")
    rng = np.random.default_rng(seed)
    tb = TaskDistribution(gs).sample(rng, n_envs)
    polys, nverts = gs.padded_polygons()
    thickness = np.array([g.thickness_m for g in gs.gaps])
    p = tb.p0_m
    if approach:  # part-way to the gap (and a little through it), still facing it
        frac = rng.uniform(0.0, 1.05, size=(n_envs, 1))
        p = p + frac * (tb.center_m - p)
    return (np.ascontiguousarray(p), tb.q0_wxyz, tb.center_m, tb.R_wg, tb.gap_index,
            polys, nverts, thickness)


def bench_render(n_envs: int = 64, seconds: float = 3.0, seed: int = 0) -> dict:
    """Measure rendering throughput on realistic poses from ``TaskDistribution`` on the
    'hard' gap set (start poses, facing the gap). ``frames_per_s`` is measured over
    about ``seconds`` s; ``frames_per_s_approach`` (poses part-way to the gap, where the
    hole fills more of the image) over about a third of that."""
    args = _bench_inputs(n_envs, seed, approach=False)
    out = np.empty((n_envs, 2, CAMERA.height, CAMERA.width), dtype=np.float32)
    t0 = time.perf_counter()
    render_depth_mask(*args, out=out)  # compile / load from cache
    warm_s = time.perf_counter() - t0

    def measure(a, budget):
        calls, t_start = 0, time.perf_counter()
        while True:
            render_depth_mask(*a, out=out)
            calls += 1
            el = time.perf_counter() - t_start
            if el >= budget:
                return calls, el

    calls, el = measure(args, seconds)
    wall_frac = float(out[:, 1][:, _VALID.astype(bool)].mean())
    calls_a, el_a = measure(_bench_inputs(n_envs, seed + 1, approach=True), max(seconds / 3.0, 0.1))
    return dict(frames_per_s=calls * n_envs / el, ms_per_call=1e3 * el / calls, calls=calls,
                seconds=el, n_envs=n_envs, threads=nb.get_num_threads(),
                frames_per_s_approach=calls_a * n_envs / el_a, first_call_s=warm_s,
                wall_pixel_fraction=wall_frac)
