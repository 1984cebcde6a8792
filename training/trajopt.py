"""Whole-body SE(3) trajectory optimisation through a gap, for informed reset.

In the spirit of Wang et al. 2022 ("Geometrically constrained trajectory optimization for
multicopters"): MINCO minimum-jerk quintics (:mod:`training.minco`), quadrotor differential
flatness (:mod:`training.flatness`), polytope constraints on the collider's whole body
enforced by sampled smooth penalties, and L-BFGS (SciPy's L-BFGS-B without bounds).

Frames and units: world NED, body FRD, SI units (m, s, rad), quaternions w-x-y-z body ->
world; the gap frame G has x^g along the wall normal (direction of travel), y^g / z^g in the
wall plane, ``p_g = R_wg^T (p - center)`` (:func:`sim_bridge.tasks.gap_rotation`).

Trajectory and decision variables
---------------------------------
``M = n_before + 2 + n_after`` quintic pieces (default 2 + 2 + 1 = 5): approach pieces from
the start to a pre-gap waypoint ``q_pre``, two crossing pieces ``q_pre -> q_mid -> q_post``
(``q_mid`` starts at the gap, on the polygon centroid), and exit pieces to the end. The
decision vector holds the ``M - 1`` intermediate waypoints (world, m), ``M`` unconstrained
time variables ``tau`` (durations ``T = tau_to_T(tau)``, Wang's C^2 map), the end position as
an offset ``e`` in the gap frame from ``center + R_wg (t/2 + end_past_wall_m, 0, 0)``
(penalised for ``e_x < 0``: the end lies in the F^1 half-space at least ``end_past_wall_m``
past the far face) and the end velocity (world, m/s; free, only speed-limited). Start: the
task's p0, v0 and zero acceleration; end acceleration zero. Yaw is constant and equal to the
gap yaw (the body faces the wall normal); roll and pitch come from the flatness map, so the
gap-aligned roll at the crossing is found by the optimiser (no attitude hint is given).

Polytope assignment: ``q_pre`` is penalised unless its x^g <= ``-x_clear`` and ``q_post``
unless x^g >= ``x_clear``, ``x_clear = t/2 + band_full_m + band_ramp_m + r_body`` (r_body the
collider's half-diagonal): the body is wholly in F^0 at ``q_pre`` and wholly in F^1 at
``q_post``, so the slab is crossed during the two crossing pieces, which carry
``samples_crossing`` samples each (about 1.3 cm of travel along x^g per sample by default,
below ``band_full_m``, so no body point skips the penalised band between two samples).
Every piece is still checked by the whole-body penalty.

Cost
----
``w_jerk * int |jerk|^2 + rho_T * sum T + penalties``. Every penalty is ``w * sum relu(g /
scale)^3`` over the ``K + 1`` uniformly spaced samples of each piece (a discrete sum, not a
time integral), with analytic gradients w.r.t. coefficients and durations (the sample times
move with T), chained through the flatness map and the MINCO adjoint:

* speed ``|v| <= speed_max``;
* thrust-to-weight in ``[TWR_MIN + twr_margin, TWR_MAX - twr_margin]``;
* body rates ``|omega_i| <= BODY_RATE_MAX - rate_margin`` per FRD axis (flatness rates);
* whole body vs. the wall. The free space is ``F^0 u P u F^1`` with the half-spaces
  ``F^0 = {x^g < -t/2}``, ``F^1 = {x^g > t/2}`` and the gap prism ``P = polygon x R`` (convex).
  A body point collides iff it lies in the slab ``|x^g| <= t/2`` outside the polygon. The
  cuboid's part in the slab is convex and its vertices lie on the cuboid's 12 edges, so the
  body is collision-free iff every point of its edges inside the slab is inside the polygon.
  We sample the edges every ``<= edge_spacing_m`` and require every sample with
  ``|x^g| <= t/2 + band_full_m`` to satisfy all polygon half-planes with ``margin_m`` to spare,
  weighted by 1, fading out with a C^1 smoothstep over a further ``band_ramp_m`` (so the
  penalty is differentiable where a point enters the band). With ``edge_spacing_m <=
  band_full_m`` an edge's crossing of a slab face lies between two consecutive edge samples
  that are both in the full-weight band, hence (polygon convexity) inside the polygon
  whenever they are: zero penalty implies the exact test passes at that sample time.
  Polygons with many vertices (ellipses) are replaced by an inscribed sub-polygon of at
  most ``max_polygon_vertices`` of their vertices (conservative).

Solve
-----
L-BFGS from a straight-line initial guess (start -> q_pre -> polygon centroid -> q_post ->
end, durations from a nominal speed). Every ``check_every`` iterations, once the penalty
terms are small, the iterate is checked exactly on a fine resampling (``check_dt_s``):
exact slab-section clearance with the full polygon (:func:`section_clearance`), command
limits, speed and the end region; the first passing iterate (plus ``polish_iter``) ends the
try. Failing tries restart from the next nominal speed. A solution is "solved" when
:func:`replay_ok` passes (5 ms kinematic replay with :func:`sim_bridge.reference.collides`).

Performance: the linear algebra is tiny, so :func:`solve` limits OpenBLAS to one thread
while it runs (:func:`blas_threads`); run one solver per core for parallel throughput.

Public API: :class:`TrajOptConfig`, :class:`TaskSpec`, :class:`Trajectory`,
:class:`SolveResult`, :func:`solve`, :func:`replay_ok`, :func:`replay_report`,
:func:`section_clearance`, :func:`body_edge_points`, :func:`blas_threads`,
:func:`plot_solution`.
"""
from __future__ import annotations

import contextlib
import ctypes
import time
from dataclasses import dataclass, field, replace
from math import comb

import numpy as np
from scipy.optimize import minimize

from gaprt.contract import BODY_RATE_MAX_RAD_S, COLLIDER_SIZE_M, TWR_MAX, TWR_MIN
from sim_bridge import reference
from sim_bridge.gapset import Gap
from sim_bridge.rotations import rotmat_to_quat
from sim_bridge.tasks import TaskBatch, gap_rotation, wall_frame_offsets

from .flatness import flat_backward, flat_forward
from .minco import Minco, T_to_tau, basis, jerk_energy, tau_to_T


# --- BLAS threads ------------------------------------------------------------------------------
def _openblas_libs() -> list:
    """(get, set) ctypes functions of every OpenBLAS loaded in this process (numpy's and
    scipy's each bundle one). Linux only; empty elsewhere or if none is found."""
    out = []
    try:
        with open("/proc/self/maps") as f:
            paths = sorted({ln.split()[-1] for ln in f if ln.split()[-1].startswith("/")})
        paths = [p for p in paths if "openblas" in p.rsplit("/", 1)[-1].lower() and ".so" in p.rsplit("/", 1)[-1]]
    except OSError:
        return out
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for pre in ("", "scipy_"):
            for suf in ("", "64_"):
                get, set_ = f"{pre}openblas_get_num_threads{suf}", f"{pre}openblas_set_num_threads{suf}"
                if hasattr(lib, get) and hasattr(lib, set_):
                    out.append((getattr(lib, get), getattr(lib, set_)))
    return out


@contextlib.contextmanager
def blas_threads(n: int = 1):
    """Temporarily limit OpenBLAS to ``n`` threads (restored on exit).

    The optimiser's linear algebra is tiny (<= 48x48); multi-threaded OpenBLAS then only
    spins idle worker threads, which doubles the CPU time and, on a loaded 2-core machine,
    made one cost evaluation ~10x slower. :func:`solve` runs inside ``blas_threads(1)``
    (``TrajOptConfig.single_thread_blas``); setting ``OPENBLAS_NUM_THREADS=1`` does the same.
    """
    libs = _openblas_libs()
    old = []
    for get, set_ in libs:
        try:
            old.append(get())
            set_(int(n))
        except Exception:  # pragma: no cover - exotic builds
            old.append(None)
    try:
        yield
    finally:
        for (get, set_), k in zip(libs, old):
            if k is not None:
                set_(int(k))


# --- configuration and task -------------------------------------------------------------------
@dataclass(frozen=True)
class TrajOptConfig:
    """Optimiser settings (SI units). The defaults are tuned for the 'hard' gap set."""

    n_before: int = 2  # approach pieces (start -> the pre-gap waypoint); 0 (warm starts only): the start is it
    n_after: int = 1  # exit pieces (post-gap waypoint -> end); two crossing pieces in between
    samples_far: int = 12  # K of approach / exit pieces: K + 1 samples each (both ends)
    samples_crossing: int = 24  # K of each of the two crossing pieces
    w_jerk: float = 1e-3  # weight of int |jerk|^2 (s^5/m^2)
    rho_T: float = 1.0  # weight of the total duration (1/s)
    # penalties: w_* * sum over samples of relu(violation / *_scale)^3
    w_collision: float = 100.0
    w_twr: float = 100.0
    w_rate: float = 100.0
    w_speed: float = 100.0
    w_end: float = 100.0
    collision_scale_m: float = 0.01
    twr_scale: float = 0.1
    rate_scale_rad_s: float = 0.5
    speed_scale_m_s: float = 0.5
    end_scale_m: float = 0.05
    margin_m: float = 0.005  # safety margin inside every polygon half-plane, m
    band_full_m: float = 0.02  # slab band extension at full penalty weight, m (>= edge_spacing_m)
    band_ramp_m: float = 0.02  # C^1 fade-out beyond it, m
    edge_spacing_m: float = 0.02  # spacing of the body-edge samples, m
    twr_margin: float = 0.03  # keep twr within [TWR_MIN + m, TWR_MAX - m]
    rate_margin_rad_s: float = 0.15  # keep |omega_i| <= BODY_RATE_MAX - m
    speed_max_m_s: float = 4.0
    # the world's bounds around the gap centre in the un-rolled wall frame, m: (behind, past, lateral,
    # vertical) as sim_bridge.env.WorldBox (an episode whose centre leaves them ends); None: unbounded
    box_m: tuple[float, float, float, float] | None = None
    box_margin_m: float = 0.25  # penalised inside the bounds by this much; the exact check uses the bounds
    w_box: float = 100.0
    box_scale_m: float = 0.05
    end_past_wall_m: float = 0.6  # end position at least this far past the wall's far face
    max_polygon_vertices: int = 32
    max_iter: int = 400  # L-BFGS iterations per try
    check_every: int = 10  # run the exact checks every this many iterations ...
    check_penalty_below: float = 1.0  # ... when the penalty terms sum below this
    polish_iter: int = 0  # stop this many iterations after the first passing check
    nominal_speeds_m_s: tuple[float, ...] = (2.0, 1.5, 2.8)  # initial-guess speeds, one per try
    check_dt_s: float = 0.002  # fine resampling for the exact checks, s
    single_thread_blas: bool = True  # run the solve with OpenBLAS limited to 1 thread


@dataclass(frozen=True)
class TaskSpec:
    """One task: start state and gap pose (world NED)."""

    p0: np.ndarray  # m
    v0: np.ndarray  # m/s
    center: np.ndarray  # gap centre, m
    roll_rad: float  # gap roll about its normal
    yaw_rad: float  # heading of the wall normal
    a0: np.ndarray | None = None  # start acceleration, m/s^2 (None: zero, a hover start)

    @property
    def R_wg(self) -> np.ndarray:
        return gap_rotation(np.asarray(self.yaw_rad), np.asarray(self.roll_rad))

    @classmethod
    def from_batch(cls, batch: TaskBatch, i: int = 0) -> "TaskSpec":
        return cls(p0=np.array(batch.p0_m[i], dtype=float), v0=np.array(batch.v0_m_s[i], dtype=float),
                   center=np.array(batch.center_m[i], dtype=float), roll_rad=float(batch.roll_rad[i]),
                   yaw_rad=float(batch.yaw_rad[i]))


# --- trajectory ---------------------------------------------------------------------------------
@dataclass
class Trajectory:
    """Piecewise quintic flat-output trajectory with a constant yaw (world NED)."""

    coeffs: np.ndarray  # [M, 6, 3], p_i(t) = sum_n coeffs[i, n] t^n, t local to piece i
    durations: np.ndarray  # [M] s
    yaw_rad: float

    @property
    def duration(self) -> float:
        return float(np.sum(self.durations))

    @property
    def n_pieces(self) -> int:
        return len(self.durations)

    @property
    def waypoints(self) -> np.ndarray:
        """Piece start positions plus the end position, [M + 1, 3] m."""
        ends = np.einsum("mdn,mnj->mdj", basis(self.durations), self.coeffs)[:, 0]
        return np.vstack([self.coeffs[:1, 0], ends])

    def sample(self, ts: np.ndarray) -> dict:
        """States at times ``ts`` (s from the start; clipped to [0, duration]).

        Returns arrays: ``t`` [N]; ``p``, ``v``, ``a``, ``j`` [N, 3] (world NED, m, m/s, m/s^2,
        m/s^3); ``q`` [N, 4] w-x-y-z body FRD -> world; ``R`` [N, 3, 3]; ``twr`` [N] collective
        thrust / weight; ``omega`` [N, 3] body rates FRD, rad/s.
        """
        ts = np.clip(np.atleast_1d(np.asarray(ts, dtype=np.float64)), 0.0, self.duration)
        starts = np.concatenate([[0.0], np.cumsum(self.durations)[:-1]])
        idx = np.clip(np.searchsorted(starts, ts, side="right") - 1, 0, self.n_pieces - 1)
        tl = np.minimum(ts - starts[idx], self.durations[idx])
        D = np.einsum("ndk,nkj->ndj", basis(tl), self.coeffs[idx])
        R, twr, omega, _ = flat_forward(D[:, 2], D[:, 3], self.yaw_rad)
        return dict(t=ts, p=D[:, 0], v=D[:, 1], a=D[:, 2], j=D[:, 3], q=rotmat_to_quat(R), R=R,
                    twr=twr, omega=omega)


@dataclass
class SolveResult:
    """Outcome of :func:`solve`. ``converged``: the trajectory passed the exact checks on a
    fine resampling (no collision, command limits met, ends wholly in F^1)."""

    converged: bool
    max_violation_m: float  # worst penetration of the slab section outside the polygon (>= 0), m
    duration_s: float  # trajectory duration, s
    iterations: int  # L-BFGS iterations, all tries together
    cost: float
    trajectory: Trajectory
    min_clearance_m: float = float("nan")  # signed: < 0 is clear (distance inside the polygon)
    twr_range: tuple[float, float] = (float("nan"), float("nan"))
    max_rate_rad_s: float = float("nan")  # max over samples and axes of |omega_i|
    max_speed_m_s: float = float("nan")
    end_region: int = -1
    tries: int = 0
    solve_time_s: float = 0.0
    message: str = ""
    cost_terms: dict = field(default_factory=dict)


# --- geometry ------------------------------------------------------------------------------------
def _halfplanes(poly: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outward unit normals [E, 2] and offsets [E] of a CCW polygon: inside iff n.p < d."""
    e = np.roll(poly, -1, axis=0) - poly
    n = np.stack([e[:, 1], -e[:, 0]], axis=1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return n, np.sum(n * poly, axis=1)


def _reduced_polygon(poly: np.ndarray, max_vertices: int) -> np.ndarray:
    """At most ``max_vertices`` of the polygon's vertices (every k-th): an inscribed polygon."""
    k = int(np.ceil(len(poly) / max_vertices))
    return poly[::k] if k > 1 else poly


def _polygon_centroid(poly: np.ndarray) -> np.ndarray:
    x, y = poly[:, 0], poly[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cr = x * yn - xn * y
    A = 0.5 * cr.sum()
    return np.array([np.sum((x + xn) * cr), np.sum((y + yn) * cr)]) / (6.0 * A)


def body_edge_points(size=COLLIDER_SIZE_M, spacing: float = 0.02) -> np.ndarray:
    """Corners plus points along the 12 edges of the collider, no more than ``spacing`` apart
    along each edge, [P, 3] body FRD, m."""
    corners = reference.collider_corners_body(size)
    pts = [corners]
    for a, b in reference.CUBOID_EDGES:
        L = np.linalg.norm(corners[b] - corners[a])
        n = int(np.ceil(L / spacing - 1e-9))
        s = np.arange(1, n) / n
        pts.append(corners[a] + s[:, None] * (corners[b] - corners[a]))
    return np.vstack(pts)


def section_clearance(corners_g: np.ndarray, polygon: np.ndarray, thickness: float) -> np.ndarray:
    """Exact signed clearance of the collider's slab section, vectorised over samples.

    corners_g: ``[S, 8, 3]`` collider corners in the gap frame (index order of
    :func:`sim_bridge.reference.collider_corners_body`). Returns ``[S]``: the maximum over the
    vertices of the cuboid-slab intersection of the maximum over polygon half-planes of
    ``n . p - d`` (m); ``>= 0`` means :func:`sim_bridge.reference.collides` is True, ``< 0``
    is the distance to spare; ``-inf`` where the cuboid does not touch the slab.
    """
    corners_g = np.asarray(corners_g, dtype=np.float64)
    h = 0.5 * thickness
    n, d = _halfplanes(polygon)
    pts = [corners_g[..., 1:]]
    valid = [np.abs(corners_g[..., 0]) <= h]
    ea = np.array([a for a, _ in reference.CUBOID_EDGES])
    eb = np.array([b for _, b in reference.CUBOID_EDGES])
    A, B = corners_g[:, ea], corners_g[:, eb]
    for face in (-h, h):
        da, db = A[..., 0] - face, B[..., 0] - face
        cross = da * db < 0
        s = np.where(cross, da / np.where(cross, da - db, 1.0), 0.0)
        pts.append((A + s[..., None] * (B - A))[..., 1:])
        valid.append(cross)
    P = np.concatenate(pts, axis=1)
    V = np.concatenate(valid, axis=1)
    g = np.max(P @ n.T - d, axis=-1)
    return np.max(np.where(V, g, -np.inf), axis=1)


def _corners_gap(p: np.ndarray, R: np.ndarray, center: np.ndarray, R_wg: np.ndarray) -> np.ndarray:
    body = reference.collider_corners_body()
    world = p[:, None, :] + np.einsum("sij,kj->ski", R, body)
    return (world - center) @ R_wg


# --- the optimisation problem ------------------------------------------------------------------
def _cubic(g: np.ndarray, scale: float):
    """relu(g / scale)^3 and its derivative w.r.t. g."""
    v = np.maximum(g / scale, 0.0)
    return v * v * v, 3.0 * v * v / scale


class _Problem:
    """Cost and analytic gradient of the decision vector for one task.

    Piece layout: ``n_before`` approach pieces from the start to the pre-gap waypoint
    ``q_pre``, two crossing pieces ``q_pre -> q_mid -> q_post`` (densely sampled), and
    ``n_after`` exit pieces to the end. ``q_pre`` is penalised unless the whole body band
    clears the wall (``x^g <= -x_clear``), ``q_post`` unless ``x^g >= x_clear``, with
    ``x_clear = t/2 + band_full + band_ramp + r_body``: all body points that can touch the
    penalised band do so during the crossing pieces, whose sample spacing along x^g is about
    ``2 x_clear / (2 samples_crossing)`` (< ``band_full_m`` by default, so a body point cannot
    skip the band between samples). The penalty is still evaluated on every piece.
    """

    def __init__(self, task: TaskSpec, gap: Gap, cfg: TrajOptConfig):
        self.cfg = cfg
        if cfg.n_before < 0 or cfg.n_after < 1:
            raise ValueError("need n_before >= 0 approach pieces and at least one exit piece")
        self.M = M = cfg.n_before + 2 + cfg.n_after
        self.i_pre = cfg.n_before - 1  # index of q_pre among the M - 1 waypoints
        self.center = np.asarray(task.center, dtype=np.float64)
        self.R_wg = np.asarray(task.R_wg, dtype=np.float64)
        self.normal = self.R_wg[:, 0]
        self.yaw = float(task.yaw_rad)
        self.h = 0.5 * gap.thickness_m
        a0 = np.zeros(3) if task.a0 is None else np.asarray(task.a0, float)
        self.head = np.stack([np.asarray(task.p0, float), np.asarray(task.v0, float), a0])
        self.pf0 = self.center + self.R_wg @ np.array([self.h + cfg.end_past_wall_m, 0.0, 0.0])
        self.poly_n, self.poly_d = _halfplanes(_reduced_polygon(gap.polygon_m, cfg.max_polygon_vertices))
        self.body = body_edge_points(spacing=cfg.edge_spacing_m)
        self.r_body = float(np.max(np.linalg.norm(self.body, axis=1)))
        self.x_clear = self.h + cfg.band_full_m + cfg.band_ramp_m + self.r_body
        self.minco = Minco(M)
        Ks = [cfg.samples_far] * cfg.n_before + [cfg.samples_crossing] * 2 + [cfg.samples_far] * cfg.n_after
        self.piece = np.concatenate([np.full(k + 1, i) for i, k in enumerate(Ks)])  # [S] piece of sample
        self.frac = np.concatenate([np.arange(k + 1) / k for k in Ks])  # [S] fraction of T_piece
        self.onehot = (self.piece[None, :] == np.arange(M)[:, None]).astype(np.float64)  # [M, S]
        self.n_eval = 0
        self.gap_target_yz = _polygon_centroid(gap.polygon_m)  # initial crossing point (y^g, z^g)

    # layout of x: q [(M-1)*3], tau [M], e [3], vf [3]
    def unpack(self, x):
        M = self.M
        i = 3 * (M - 1)
        return x[:i].reshape(M - 1, 3), x[i:i + M], x[i + M:i + M + 3], x[i + M + 3:i + M + 6]

    def pack(self, q, tau, e, vf):
        return np.concatenate([np.ravel(q), tau, e, vf])

    def trajectory(self, x) -> Trajectory:
        q, tau, e, vf = self.unpack(x)
        T, _ = tau_to_T(tau)
        tail = np.stack([self.pf0 + self.R_wg @ e, vf, np.zeros(3)])
        c = Minco(self.M).build(self.head, tail, q, T)
        return Trajectory(coeffs=c.copy(), durations=T.copy(), yaw_rad=self.yaw)

    def fun(self, x, terms: dict | None = None):
        """Cost and gradient at ``x``; fills ``terms`` with the cost breakdown when given."""
        cfg, M = self.cfg, self.M
        self.n_eval += 1
        q, tau, e, vf = self.unpack(x)
        T, dT = tau_to_T(tau)
        tail = np.stack([self.pf0 + self.R_wg @ e, vf, np.zeros(3)])
        c = self.minco.build(self.head, tail, q, T)

        E, g_cE, g_TE = jerk_energy(c, T)
        cost_jerk = cfg.w_jerk * E
        cost_time = cfg.rho_T * float(T.sum())
        g_c = cfg.w_jerk * g_cE
        g_T = cfg.w_jerk * g_TE + cfg.rho_T

        # samples at fractions of their piece's duration
        S = len(self.piece)
        B = basis(T[self.piece] * self.frac)  # [S, 6, 6]
        cs = c[self.piece]  # [S, 6, 3]
        D = B @ cs  # [S, 6, 3]: p, v, a, j, snap, crackle
        p, v, a, jk = D[:, 0], D[:, 1], D[:, 2], D[:, 3]
        R, twr, w, cache = flat_forward(a, jk, self.yaw)
        gD = np.zeros((S, 4, 3))  # dJ/d(p, v, a, j) per sample

        # speed
        sp = np.sqrt(np.einsum("si,si->s", v, v) + 1e-12)
        val, d = _cubic(sp - cfg.speed_max_m_s, cfg.speed_scale_m_s)
        cost_speed = cfg.w_speed * float(val.sum())
        gD[:, 1] += (cfg.w_speed * d / sp)[:, None] * v
        # world box
        cost_box = 0.0
        if cfg.box_m is not None:
            cost_box = self._box(p, gD)
        # thrust-to-weight
        vlo, dlo = _cubic(TWR_MIN + cfg.twr_margin - twr, cfg.twr_scale)
        vhi, dhi = _cubic(twr - (TWR_MAX - cfg.twr_margin), cfg.twr_scale)
        cost_twr = cfg.w_twr * float(vlo.sum() + vhi.sum())
        g_twr = cfg.w_twr * (dhi - dlo)
        # body rates, per axis
        val, d = _cubic(np.abs(w) - (BODY_RATE_MAX_RAD_S - cfg.rate_margin_rad_s), cfg.rate_scale_rad_s)
        cost_rate = cfg.w_rate * float(val.sum())
        g_w = cfg.w_rate * d * np.sign(w)
        # whole body vs. wall
        cost_coll, g_R = self._collision(p, R, gD)

        g_a, g_j = flat_backward(cache, g_R, g_twr, g_w)
        gD[:, 2] += g_a
        gD[:, 3] += g_j

        # structural waypoint / end constraints (directly on the decision variables)
        g_q = np.zeros_like(q)
        # (n_before = 0: the start is the pre-gap point, a re-plan during the crossing; no q_pre term)
        v1 = 0.0
        if self.i_pre >= 0:
            v1, d1 = _cubic((q[self.i_pre] - self.center) @ self.normal + self.x_clear, cfg.end_scale_m)
            g_q[self.i_pre] += cfg.w_end * d1 * self.normal
        v2, d2 = _cubic(self.x_clear - (q[self.i_pre + 2] - self.center) @ self.normal, cfg.end_scale_m)
        g_q[self.i_pre + 2] -= cfg.w_end * d2 * self.normal
        val, d = _cubic(-e[0], cfg.end_scale_m)
        cost_end = cfg.w_end * float(val + v1 + v2)
        g_e = np.array([-cfg.w_end * d, 0.0, 0.0])

        # samples -> coefficients and durations (the sample times scale with T)
        g_cs = np.einsum("sdn,sdj->snj", B[:, 0:4], gD)  # [S, 6, 3]
        g_c = g_c + (self.onehot @ g_cs.reshape(S, 18)).reshape(M, 6, 3)
        g_T = g_T + self.onehot @ (self.frac * np.einsum("sdj,sdj->s", gD, D[:, 1:5]))
        g_qm, g_Tt, _, g_tail = self.minco.backward(g_c, g_T)
        g_e = g_e + self.R_wg.T @ g_tail[0]
        grad = self.pack(g_q + g_qm, g_Tt * dT, g_e, g_tail[1])
        cost = cost_jerk + cost_time + cost_speed + cost_twr + cost_rate + cost_coll + cost_end + cost_box
        self.last_x = x
        self.last_penalty = cost_speed + cost_twr + cost_rate + cost_coll + cost_end + cost_box
        if terms is not None:
            terms.update(jerk=cost_jerk, time=cost_time, speed=cost_speed, twr=cost_twr, rate=cost_rate,
                         collision=cost_coll, end=cost_end, box=cost_box)
        return cost, grad

    def _box(self, p, gD) -> float:
        """Penalty on sample positions within ``box_margin_m`` of the world's bounds (or past them);
        adds dJ/dp into gD[:, 0]."""
        cfg = self.cfg
        behind, past, lateral, vertical = cfg.box_m
        m = cfg.box_margin_m
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        u_along, u_lat = np.array([c, s, 0.0]), np.array([-s, c, 0.0])  # d(along)/dp, d(lat)/dp
        along, lat, vert = wall_frame_offsets(p - self.center, self.yaw)
        cost = 0.0
        for x, bound, sign, axis in ((-along, behind, -1.0, u_along), (along, past, 1.0, u_along),
                                     (np.abs(lat), lateral, np.sign(lat), u_lat),
                                     (np.abs(vert), vertical, np.sign(vert), np.array([0.0, 0.0, 1.0]))):
            val, dv = _cubic(x - (bound - m), cfg.box_scale_m)
            cost += cfg.w_box * float(val.sum())
            gD[:, 0] += (cfg.w_box * dv * sign)[:, None] * axis
        return cost

    def _collision(self, p, R, gD):
        """Sampled whole-body penalty; adds dJ/dp into gD[:, 0], returns (cost, dJ/dR)."""
        cfg, h = self.cfg, self.h
        S = len(p)
        g_R = np.zeros((S, 3, 3))
        pc = p - self.center
        band = h + cfg.band_full_m + cfg.band_ramp_m
        sel = np.nonzero(np.abs(pc @ self.normal) < band + self.r_body)[0]
        if sel.size == 0:
            return 0.0, g_R
        Rgb = np.einsum("ji,sjk->sik", self.R_wg, R[sel])  # body -> gap
        pg = pc[sel] @ self.R_wg
        body = self.body
        Pg = pg[:, None, :] + np.einsum("sij,kj->ski", Rgb, body)  # [ns, P, 3]
        xx = Pg[..., 0]
        ax = np.abs(xx)
        m = ax < band
        if not np.any(m):
            return 0.0, g_R
        u = np.clip((ax[m] - h - cfg.band_full_m) / cfg.band_ramp_m, 0.0, 1.0)
        wgt = 1.0 - u * u * (3.0 - 2.0 * u)
        dw = -6.0 * u * (1.0 - u) / cfg.band_ramp_m * np.sign(xx[m])
        yz = Pg[..., 1:][m]
        G = yz @ self.poly_n.T - self.poly_d + cfg.margin_m
        V = np.maximum(G / cfg.collision_scale_m, 0.0)
        V2 = V * V
        pen = np.sum(V2 * V, axis=1)
        cost = cfg.w_collision * float(np.dot(wgt, pen))
        if cost == 0.0:
            return 0.0, g_R
        gsub = np.zeros_like(Pg)
        gsub[m, 0] = cfg.w_collision * pen * dw
        gsub[m, 1:] = (3.0 * cfg.w_collision / cfg.collision_scale_m) * wgt[:, None] * (V2 @ self.poly_n)
        gD[sel, 0] += gsub.sum(axis=1) @ self.R_wg.T
        g_Rgb = np.einsum("ski,kj->sij", gsub, body)
        g_R[sel] = np.einsum("ij,sjk->sik", self.R_wg, g_Rgb)
        return cost, g_R

    # --- initial guess ---------------------------------------------------------------------
    def warm_guess(self, traj: "Trajectory") -> np.ndarray:
        """Decision vector of a trajectory with this problem's piece count (its inner waypoints,
        durations, end offset and end velocity): a warm start from an earlier plan."""
        if traj.n_pieces != self.M:
            raise ValueError(f"warm start has {traj.n_pieces} pieces, the problem {self.M}")
        wp = traj.waypoints
        end = traj.sample(np.array([traj.duration]))
        e = self.R_wg.T @ (end["p"][0] - self.pf0)
        return self.pack(wp[1:-1], T_to_tau(np.maximum(traj.durations, 1e-3)), e, end["v"][0])

    def initial_guess(self, v_nom: float, gap: Gap) -> np.ndarray:
        """Straight lines start -> pre-gap waypoint -> the polygon centroid on the wall plane ->
        post-gap waypoint -> end (gap frame), durations from a nominal speed ``v_nom`` (m/s)."""
        cfg = self.cfg
        if cfg.n_before < 1:
            raise ValueError("the nominal initial guess needs n_before >= 1 (n_before = 0 takes a warm start)")
        s0 = (self.head[0] - self.center) @ self.R_wg
        yz = self.gap_target_yz
        off = self.x_clear + 0.05
        pre, mid, post = np.array([-off, *yz]), np.array([0.0, *yz]), np.array([off, *yz])
        end_g = np.array([self.h + cfg.end_past_wall_m + 0.1, *yz])
        if s0[0] > pre[0] - 0.1:  # start too close: keep the approach pieces short but ordered
            pre[0] = min(pre[0], s0[0] - 0.1)
        far = [s0 + (pre - s0) * (i + 1) / cfg.n_before for i in range(cfg.n_before - 1)]
        exitp = [post + (end_g - post) * (i + 1) / cfg.n_after for i in range(cfg.n_after - 1)]
        wg = np.array(far + [pre, mid, post] + exitp)
        q = self.center + wg @ self.R_wg.T
        pts_g = np.vstack([s0, wg, end_g])
        L = np.linalg.norm(np.diff(pts_g, axis=0), axis=1)
        T = np.maximum(L / v_nom, 0.1)
        T[0] *= 1.5  # the first piece accelerates from (near) rest
        e = np.array([0.1, *yz])
        vf = v_nom * self.normal
        return self.pack(q, T_to_tau(T), e, vf)


def _check(traj: Trajectory, gap: Gap, center, R_wg, cfg: TrajOptConfig) -> dict:
    """Exact checks on a fine resampling (every ``cfg.check_dt_s`` and the end)."""
    ts = np.append(np.arange(0.0, traj.duration, cfg.check_dt_s), traj.duration)
    s = traj.sample(ts)
    cg = _corners_gap(s["p"], s["R"], center, R_wg)
    clr = section_clearance(cg, gap.polygon_m, gap.thickness_m)
    worst = float(np.max(clr))
    h = 0.5 * gap.thickness_m
    end = cg[-1]
    end_region = 0 if end[:, 0].max() < -h else (2 if end[:, 0].min() > h else 1)
    twr = s["twr"]
    out = dict(min_clearance=worst, max_violation=max(0.0, worst) if np.isfinite(worst) else 0.0,
               twr_range=(float(twr.min()), float(twr.max())),
               max_rate=float(np.max(np.abs(s["omega"]))),
               max_speed=float(np.max(np.linalg.norm(s["v"], axis=1))), end_region=end_region)
    out["in_box"] = True
    if cfg.box_m is not None:
        behind, past, lateral, vertical = cfg.box_m
        yaw = float(np.arctan2(R_wg[1, 0], R_wg[0, 0]))  # the wall normal's heading
        along, lat, vert = wall_frame_offsets(s["p"] - np.asarray(center, dtype=np.float64), yaw)
        out["in_box"] = bool(np.all((along >= -behind) & (along <= past) & (np.abs(lat) <= lateral)
                                    & (np.abs(vert) <= vertical)))
    out["ok"] = bool(worst < 0.0 and end_region == 2 and out["twr_range"][0] >= TWR_MIN
                     and out["twr_range"][1] <= TWR_MAX and out["max_rate"] <= BODY_RATE_MAX_RAD_S
                     and out["max_speed"] <= cfg.speed_max_m_s + 0.05 and out["in_box"])
    return out


def solve(task: TaskSpec | TaskBatch, gap: Gap, config: TrajOptConfig | None = None, index: int = 0,
          warm_start: Trajectory | None = None, **overrides) -> SolveResult:
    """Optimise a whole-body trajectory from the task's start state through ``gap`` into F^1.

    task: a :class:`TaskSpec`, or a :class:`~sim_bridge.tasks.TaskBatch` with ``index``;
    gap: its geometry (``gapset.gaps[batch.gap_index[i]]``). ``overrides`` replace fields of
    ``config``. Tries the initial guesses of ``config.nominal_speeds_m_s`` in turn until one
    passes the exact checks; returns that one, else the try with the smallest violation.
    ``warm_start``: a trajectory with ``n_before + 2 + n_after`` pieces (an earlier plan, see
    :func:`shift_plan`) tried first; the nominal guesses follow only if it fails.
    """
    if isinstance(task, TaskBatch):
        task = TaskSpec.from_batch(task, index)
    cfg = replace(config or TrajOptConfig(), **overrides)
    with blas_threads(1) if cfg.single_thread_blas else contextlib.nullcontext():
        return _solve(task, gap, cfg, warm_start)


def shift_plan(traj: Trajectory, elapsed_s: float, min_piece_s: float = 0.05) -> Trajectory:
    """The rest of ``traj`` after ``elapsed_s`` s, as a warm start for re-planning from there:
    the pieces already flown dropped, the current one re-expressed from ``elapsed_s`` on (dropped
    too when under ``min_piece_s`` s are left; its end waypoint then becomes the next start).
    Sampling the result at ``t`` gives ``traj`` at ``elapsed_s + t``; when a piece is dropped, the
    next one's polynomial is extended back over the < ``min_piece_s`` s that were left of it (its
    start is then extrapolated; the waypoints and the end stay exact)."""
    starts = np.concatenate([[0.0], np.cumsum(traj.durations)])
    k = int(np.searchsorted(starts, elapsed_s, side="right") - 1)
    k = min(max(k, 0), traj.n_pieces - 1)
    left = starts[k + 1] - elapsed_s
    if left < min_piece_s and k + 1 < traj.n_pieces:
        k += 1
        left += traj.durations[k]
    T = traj.durations[k:].copy()
    c = traj.coeffs[k:].copy()
    d = T[0] - left  # local time into piece k where the rest starts (< 0: before it, a dropped piece's rest)
    if d != 0.0:  # re-express piece k in the shifted local time s = t - d: p(s + d)
        n = np.arange(6)
        shift = np.array([[comb(i, j) * d ** (i - j) if i >= j else 0.0 for j in n] for i in n])  # [n, m]
        c[0] = shift.T @ c[0]
    T[0] = left
    if T[0] < min_piece_s:  # the last piece nearly done: stretch it rather than return a degenerate one
        T[0] = min_piece_s
    return Trajectory(coeffs=c, durations=T, yaw_rad=traj.yaw_rad)


def _solve(task: TaskSpec, gap: Gap, cfg: TrajOptConfig, warm_start: Trajectory | None = None) -> SolveResult:
    t0 = time.perf_counter()
    prob = _Problem(task, gap, cfg)
    lbfgs = dict(maxcor=20, ftol=1e-12, gtol=1e-6)
    best, iters, tries = None, 0, 0
    guesses = ([None] if warm_start is not None else []) + list(cfg.nominal_speeds_m_s)
    if not guesses:
        raise ValueError("nothing to start from: no warm_start and no nominal_speeds_m_s")
    for v_nom in guesses:
        tries += 1
        x = prob.warm_guess(warm_start) if v_nom is None else prob.initial_guess(v_nom, gap)
        state = dict(nit=0, first_ok=None, best=None)

        def monitor(intermediate_result):
            state["nit"] += 1
            n = state["nit"]
            if n % cfg.check_every or prob.last_penalty > cfg.check_penalty_below:
                return
            xk = intermediate_result.x
            chk = _check(prob.trajectory(xk), gap, task.center, task.R_wg, cfg)
            if chk["ok"]:
                if state["best"] is None or intermediate_result.fun < state["best"][0]:
                    state["best"] = (float(intermediate_result.fun), xk.copy())
                if state["first_ok"] is None:
                    state["first_ok"] = n
                if n - state["first_ok"] >= cfg.polish_iter:
                    raise StopIteration

        res = minimize(prob.fun, x, jac=True, method="L-BFGS-B", callback=monitor,
                       options=dict(lbfgs, maxiter=cfg.max_iter))
        iters += int(res.nit)
        xs = [res.x]
        if state["best"] is not None and not np.array_equal(state["best"][1], res.x):
            xs.append(state["best"][1])
        for xc in xs:
            traj = prob.trajectory(xc)
            chk = _check(traj, gap, task.center, task.R_wg, cfg)
            terms: dict = {}
            f, _ = prob.fun(xc, terms)
            cand = (chk["ok"], -chk["max_violation"], -f)
            if best is None or cand > best[0]:
                best = (cand, f, traj, chk, terms, str(res.message))
        if best[3]["ok"]:
            break
    _, f, traj, chk, terms, msg = best
    return SolveResult(converged=chk["ok"], max_violation_m=chk["max_violation"], duration_s=traj.duration,
                       iterations=iters, cost=f, trajectory=traj,
                       min_clearance_m=chk["min_clearance"], twr_range=chk["twr_range"],
                       max_rate_rad_s=chk["max_rate"], max_speed_m_s=chk["max_speed"],
                       end_region=chk["end_region"], tries=tries, solve_time_s=time.perf_counter() - t0,
                       message=msg, cost_terms=terms)


# --- replay ----------------------------------------------------------------------------------------
def replay_report(result: SolveResult | Trajectory, gap: Gap, center, R_wg, dt: float = 0.005) -> dict:
    """Kinematic replay with the scalar reference: sample every ``dt`` s (and the end), place
    the collider by the flatness attitude, test :func:`sim_bridge.reference.collides` at every
    sample whose region is 1 (samples wholly outside the slab cannot collide) and the last
    sample's :func:`sim_bridge.reference.region`. Returns a dict with ``ok``, ``collisions``
    (count), ``first_collision_t``, ``end_region`` and ``n_samples``."""
    traj = result.trajectory if isinstance(result, SolveResult) else result
    center = np.asarray(center, dtype=np.float64)
    R_wg = np.asarray(R_wg, dtype=np.float64)
    ts = np.append(np.arange(0.0, traj.duration, dt), traj.duration)
    s = traj.sample(ts)
    n_coll, first = 0, None
    reg = 0
    for i in range(len(ts)):
        cg = reference.corners_gap_frame(s["p"][i], s["q"][i], center, R_wg)
        reg = reference.region(cg, gap.thickness_m)
        if reg == 1 and reference.collides(cg, gap.polygon_m, gap.thickness_m):
            n_coll += 1
            if first is None:
                first = float(ts[i])
    return dict(ok=bool(n_coll == 0 and reg == 2), collisions=n_coll, first_collision_t=first,
                end_region=int(reg), n_samples=len(ts))


def replay_ok(result: SolveResult | Trajectory, gap: Gap, center, R_wg, dt: float = 0.005) -> bool:
    """True iff the trajectory replays collision-free (every ``dt`` s) and ends in F^1."""
    return replay_report(result, gap, center, R_wg, dt)["ok"]


# --- plotting --------------------------------------------------------------------------------------
def plot_solution(result: SolveResult | Trajectory, gap: Gap, center, R_wg, path, n_boxes: int = 14,
                  title: str | None = None) -> None:
    """Save a figure to ``path``: the path in the gap frame from the top (x^g, y^g) and the side
    (x^g, z^g) with collider boxes drawn along it and the wall / gap outline, the gap-plane
    view (y^g, z^g) with the collider's slab sections, and thrust-to-weight and body rates vs.
    time with the command limits dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    traj = result.trajectory if isinstance(result, SolveResult) else result
    center = np.asarray(center, dtype=np.float64)
    R_wg = np.asarray(R_wg, dtype=np.float64)
    ts = np.linspace(0.0, traj.duration, 400)
    s = traj.sample(ts)
    pg = (s["p"] - center) @ R_wg
    h = 0.5 * gap.thickness_m
    poly = gap.polygon_m
    fig = plt.figure(figsize=(14, 8))
    axs = [fig.add_subplot(2, 3, i + 1) for i in range(6)]
    tb = np.linspace(0.0, traj.duration, n_boxes)
    sb = traj.sample(tb)
    cb = _corners_gap(sb["p"], sb["R"], center, R_wg)
    for ax, (i, j), lab in ((axs[0], (0, 1), "top: x^g / y^g (m)"), (axs[1], (0, 2), "side: x^g / z^g (m)")):
        ax.plot(pg[:, i], pg[:, j], "b-", lw=1.5)
        for c in cb:
            for a, b in reference.CUBOID_EDGES:
                ax.plot([c[a, i], c[b, i]], [c[a, j], c[b, j]], "k-", lw=0.4, alpha=0.6)
        lo, hi = poly[:, j - 1].min(), poly[:, j - 1].max()
        big = max(1.0, np.abs(pg[:, j]).max() + 0.3)
        for y0, y1 in ((-big, lo), (hi, big)):
            ax.fill([-h, h, h, -h], [y0, y0, y1, y1], color="tab:red", alpha=0.35)
        ax.set_title(lab)
        ax.set_aspect("equal")
        if j == 2:
            ax.invert_yaxis()
    ax = axs[2]
    cp = np.vstack([poly, poly[:1]])
    ax.plot(cp[:, 0], cp[:, 1], "r-", lw=2)
    tf = np.arange(0.0, traj.duration, 0.005)
    sf = traj.sample(tf)
    cf = _corners_gap(sf["p"], sf["R"], center, R_wg)
    inslab = np.nonzero((cf[:, :, 0].max(axis=1) >= -h) & (cf[:, :, 0].min(axis=1) <= h))[0]
    for k in inslab[:: max(1, len(inslab) // 8)]:
        sec = reference.slab_section(cf[k], gap.thickness_m)
        if len(sec) >= 3:
            ctr = sec.mean(axis=0)
            order = np.argsort(np.arctan2(sec[:, 1] - ctr[1], sec[:, 0] - ctr[0]))
            sec = np.vstack([sec[order], sec[order[:1]]])
            ax.plot(sec[:, 0], sec[:, 1], "b-", lw=0.7)
    ax.plot(pg[:, 1], pg[:, 2], "c-", lw=0.8)
    ax.set_xlim(-0.6, 0.6)
    ax.set_ylim(0.6, -0.6)
    ax.set_aspect("equal")
    ax.set_title("gap plane y^g / z^g (m): slab sections")
    ax = axs[3]
    ax.plot(ts, s["twr"], "b-")
    for lim in (TWR_MIN, TWR_MAX):
        ax.axhline(lim, color="k", ls="--", lw=1)
    ax.set_xlabel("t (s)")
    ax.set_title("thrust-to-weight")
    ax = axs[4]
    for k, name in enumerate(("p", "q", "r")):
        ax.plot(ts, s["omega"][:, k], label=name)
    for lim in (-BODY_RATE_MAX_RAD_S, BODY_RATE_MAX_RAD_S):
        ax.axhline(lim, color="k", ls="--", lw=1)
    ax.legend()
    ax.set_xlabel("t (s)")
    ax.set_title("body rates FRD (rad/s)")
    ax = axs[5]
    from gaprt.contract import quat_to_roll_pitch

    roll, pitch = quat_to_roll_pitch(s["q"])
    ax.plot(ts, np.rad2deg(roll), label="roll")
    ax.plot(ts, np.rad2deg(pitch), label="pitch")
    ax.plot(ts, np.linalg.norm(s["v"], axis=1) * 10, label="speed x10 (m/s)")
    ax.axvline(ts[np.argmin(np.abs(pg[:, 0]))], color="gray", ls=":")
    ax.legend()
    ax.set_xlabel("t (s)")
    ax.set_title("attitude (deg)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
