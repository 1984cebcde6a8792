"""The batched gap-flight environment, with Gymnasium's ``VectorEnv`` conventions.

* State lives in arrays with a leading env axis; the step path has no per-env Python
  loop (physics and collision are one compiled kernel, the rest is NumPy).
* ``reset(seed=...)`` seeds one ``np.random.Generator`` (tasks) and a second one
  spawned from it (sensor noise), so switching noise on does not change the tasks.
* Autoreset mode is ``SAME_STEP`` (``metadata["autoreset_mode"]``): the observation
  returned for a finished env is already its next episode's first; the last
  observation of the finished episode is in ``info["final_obs"]`` (arrays, valid where
  ``info["_final"]``), together with per-episode statistics in ``info["episode"]``.
* ``terminated`` = success, collision or out of the world box; ``truncated`` = time
  limit. A trainer bootstraps on truncation only.

Observations (the contract's layouts): ``{"gap_points": [N, 32, 3] float32 body FRD m,
"proprio": [N, 12] float32}``, and with ``pixels=True`` also ``"image": [N, 2, 128,
128]`` (depth m, mask). With sensor noise or latency on (``EnvConfig.noise``) they also
hold ``"gap_points_clean"`` and ``"proprio_clean"``: the same step without noise or delay,
for a privileged teacher that labels a student's noisy experience. ``privileged()`` gives
the critic's state.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gaprt.contract import (
    ACTION_DIM,
    CAMERA,
    CONTROL_DT_S,
    HOVER_ACTION,
    IMAGE_SHAPE,
    N_GAP_POINTS,
    PROPRIO_DIM,
    PROPRIO_SLICES,
    TWR_MIN,
    action_to_command,
    assemble_proprio,
    command_to_action,
)

from . import kernels
from .gapset import GapSet, load_gapset
from .informed_reset import StateBank
from .rewards import TERMS, RewardConfig, compute_terms, ideal_task_return, task_progress
from .rotations import quat_to_rotmat
from .tasks import TaskBatch, TaskDistribution, gap_rotation, wall_frame_offsets
from .vehicle import DEFAULT_PARAMS, QuadrotorParams

try:  # Gymnasium is optional: spaces are exposed when it is installed
    from gymnasium import spaces as _spaces
except ImportError:  # pragma: no cover
    _spaces = None

OUTCOMES = ("running", "success", "collision", "out_of_box", "timeout")
SUCCESS, COLLISION, OUT_OF_BOX, TIMEOUT = 1, 2, 3, 4
_LAST_ACTION = PROPRIO_SLICES["last_action"]  # proprio columns that sensor latency does not delay


@dataclass(frozen=True)
class NoiseConfig:
    """Sensor noise models (all off by default). Gaussian, seeded, per control step."""

    gap_points_m: float = 0.0  # std of each gap point coordinate, m
    attitude_rad: float = 0.0  # std of roll and pitch, rad
    velocity_m_s: float = 0.0  # std of body velocity, m/s
    accel_m_s2: float = 0.0  # std of the accelerometer, m/s^2
    depth_m: float = 0.0  # std of depth pixels (renderer), m
    # sensor delay range in control steps (per episode): the gap points, image, attitude, velocity and
    # accelerometer are read that many steps late; last_action is the policy's own, so never late
    latency_steps: tuple[int, int] = (0, 0)

    @classmethod
    def from_dict(cls, noise: dict | None) -> "NoiseConfig":
        """From a plain dict of field values (``latency_steps`` as a 2-sequence); unknown keys refused."""
        kw = dict(noise or {})
        if "latency_steps" in kw:
            kw["latency_steps"] = tuple(int(x) for x in kw["latency_steps"])
        known = set(cls.__dataclass_fields__)
        bad = sorted(set(kw) - known)
        if bad:
            raise ValueError(f"unknown noise setting(s) {bad}; known: {sorted(known)}")
        return cls(**kw)

    @staticmethod
    def parse_items(items: list[str] | None) -> dict:
        """``["depth_m=0.02", "latency_steps=1,2"]`` (a CLI's KEY=VALUE list) -> a checked dict."""
        out: dict = {}
        for item in items or []:
            key, sep, val = item.partition("=")
            if not sep:
                raise ValueError(f"--noise expects KEY=VALUE, got {item!r}")
            out[key] = [int(x) for x in val.split(",")] if key == "latency_steps" else float(val)
        NoiseConfig.from_dict(out)
        return out

    @property
    def any(self) -> bool:
        return any(x > 0 for x in (self.gap_points_m, self.attitude_rad, self.velocity_m_s, self.accel_m_s2, self.depth_m)) \
            or self.latency_steps[1] > 0


@dataclass(frozen=True)
class WorldBox:
    """Bounds of the world relative to the gap centre, in the un-rolled wall frame, m."""

    behind_m: float = 4.5  # furthest distance in front of the wall (along -normal)
    past_m: float = 1.5  # furthest distance past the wall
    lateral_m: float = 2.5  # |horizontal offset|
    vertical_m: float = 2.0  # |vertical offset|


TILT_BIN_DEG = 15.0  # width of the bank-angle bins of GapVecEnv.set_tilt_weights (6 bins over 0..90 deg)
N_TILT_BINS = 6
TILT_CANDIDATES = 4  # candidates drawn per reset under tilt weights (importance resampling)


@dataclass(frozen=True)
class EnvConfig:
    max_episode_steps: int = 250  # 5 s at 50 Hz
    reward: RewardConfig = field(default_factory=RewardConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    box: WorldBox = field(default_factory=WorldBox)
    informed_reset_prob: float = 0.5  # probability of an IR reset when a bank is given
    informed_reset_focus_s: float | None = None  # None: uniform along trajectories (paper); else weight
    # states by exp(-time to the traversing zone / focus): more starts near the gap
    roll_bins: int = 1  # task subspaces for sampling (IR datasets bring their own)
    start_bins: int = 1
    gap_scales: tuple[float, ...] = (1.0,)  # polygon scale factors an episode can be given
    # (curriculum: ``GapVecEnv.set_scale_probs``); index 0 must be 1.0, the real gaps
    ghost_wall: bool = False  # the wall stops nothing: the body flies on through it, no episode
    # ends in a collision, and ``GapVecEnv.min_clearance`` says by how much each one missed (search
    # methods that need a distance to a pass; a pass is min_clearance > 0 with a success outcome)


class GapVecEnv:
    """``num_envs`` quadrotors, each in front of its own wall with a gap."""

    metadata = {"autoreset_mode": "same_step", "render_modes": []}

    def __init__(self, num_envs: int, gaps: str | GapSet = "hard", config: EnvConfig | None = None,
                 params: QuadrotorParams = DEFAULT_PARAMS, informed_reset: StateBank | str | None = None,
                 pixels: bool = False, autoreset: bool = True):
        self.num_envs = n = int(num_envs)
        if n < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.gapset = load_gapset(gaps) if isinstance(gaps, str) else gaps
        self.cfg = config or EnvConfig()
        self.params = params
        self.tasks = TaskDistribution(self.gapset, self.cfg.roll_bins, self.cfg.start_bins)
        self.pixels = bool(pixels)
        self.autoreset = bool(autoreset)
        dt = params.physics_dt_s
        self.n_sub = int(round(CONTROL_DT_S / dt))
        if abs(self.n_sub * dt - CONTROL_DT_S) > 1e-9 or dt > 0.005 + 1e-12:
            raise ValueError(f"physics_dt_s {dt} must divide the control period {CONTROL_DT_S} and be <= 5 ms")
        self._prm = kernels.params_array(params)
        self.gap_scales = np.asarray(self.cfg.gap_scales, dtype=np.float64)
        if self.gap_scales.ndim != 1 or len(self.gap_scales) < 1 or self.gap_scales[0] != 1.0 \
                or np.any(self.gap_scales <= 0):
            raise ValueError(f"gap_scales must start with 1.0 and be > 0, got {self.cfg.gap_scales}")
        self.scale_probs = np.zeros(len(self.gap_scales))
        self.scale_probs[0] = 1.0
        self.tilt_weights: np.ndarray | None = None  # [N_TILT_BINS] or None (the task distribution as is)
        # the kernels index polygons by gap * n_scales + scale level (one table, all sizes)
        polys, self._nverts = self.gapset.padded_polygons()
        L = len(self.gap_scales)
        self._polys = np.ascontiguousarray((polys[:, None] * self.gap_scales[None, :, None, None]).reshape(-1, *polys.shape[1:]))
        self._nverts = np.repeat(self._nverts, L)
        self._thickness = np.repeat(np.array([g.thickness_m for g in self.gapset.gaps]), L)
        self._edge_pts = np.stack([g.edge_points(N_GAP_POINTS) for g in self.gapset.gaps])  # [G, 32, 2]
        self._axis_g = np.stack([np.r_[0.0, g.principal_axis()] for g in self.gapset.gaps])  # [G, 3] gap frame
        self._across_g = np.cross(np.array([1.0, 0.0, 0.0]), self._axis_g)  # [G, 3] across the narrow side
        self.bank = StateBank.load(informed_reset) if isinstance(informed_reset, str) else informed_reset
        if self.bank is not None:
            if self.bank.gap_names != self.gapset.names:
                raise ValueError(f"informed-reset dataset is for gaps {self.bank.gap_names}, "
                                 f"the env has {self.gapset.names}")
            self.bank.restrict(self.cfg.reward.zone_half_length_m, self.cfg.reward.zone_radius_m)
        self._alloc(n)
        self._rng = np.random.default_rng()
        self._noise_rng = np.random.default_rng()
        if _spaces is not None:
            self.single_observation_space = _spaces.Dict(self._obs_spaces(None))
            self.observation_space = _spaces.Dict(self._obs_spaces(n))
            self.single_action_space = _spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
            self.action_space = _spaces.Box(-1.0, 1.0, (n, ACTION_DIM), np.float32)

    # --- setup ------------------------------------------------------------------------
    def _obs_spaces(self, n):
        lead = () if n is None else (n,)
        d = {"gap_points": _spaces.Box(-np.inf, np.inf, lead + (N_GAP_POINTS, 3), np.float32),
             "proprio": _spaces.Box(-np.inf, np.inf, lead + (PROPRIO_DIM,), np.float32)}
        if self.pixels:
            d["image"] = _spaces.Box(0.0, CAMERA.max_depth_m, lead + IMAGE_SHAPE, np.float32)
        return d

    def _alloc(self, n):
        z = lambda *s, dt=np.float64: np.zeros((n, *s), dtype=dt)  # noqa: E731
        self.p, self.v, self.q, self.w, self.f = z(3), z(3), z(4), z(3), z(4)
        self.q[:, 0] = 1.0
        self.accel_body, self.R_wb = z(3), z(3, 3)
        self.last_action = np.tile(HOVER_ACTION, (n, 1))
        self.gap_index = z(dt=np.int64)
        self.scale_level = z(dt=np.int64)  # index into gap_scales, per episode
        self._kgi = z(dt=np.int64)  # kernel polygon index: gap_index * n_scales + scale_level
        self.roll, self.yaw, self.center, self.R_wg = z(), z(), z(3), z(3, 3)
        self.gap_pts_w = z(N_GAP_POINTS, 3)
        self.subspace = z(dt=np.int64)
        self.tilt_bin = z(dt=np.int64)  # bank-angle bin of each episode's gap (TILT_BIN_DEG wide)
        self.steps = z(dt=np.int64)
        self.xg, self.dist, self.start_dist, self.shape_dist = z(), z(), z(), z()
        self.ep_task = z()
        self.region = z(dt=np.int64)
        self.collided = z(dt=bool)
        # smallest clearance of the collider's cross-section in the slab to the gap's edges this
        # episode, m (kernels.NO_SECTION until the body reaches the wall; <= 0: it touched)
        self.min_clearance = np.full(n, kernels.NO_SECTION)
        self.n_visible = z(dt=np.int64)  # gap points inside the camera's FOV after the last step
        self.from_bank = z(dt=bool)
        self.ep_terms = z(len(TERMS))
        self.latency = z(dt=np.int64)
        self._scratch_c = z(8, 3)
        self._scratch_p = z(kernels.MAX_SECTION_POINTS, 2)
        self._active = np.ones(n, dtype=bool)
        lmax = self.cfg.noise.latency_steps[1]
        self._hist_len = lmax + 1
        self._hist_pts = np.zeros((self._hist_len, n, N_GAP_POINTS, 3), np.float32)
        self._hist_pro = np.zeros((self._hist_len, n, PROPRIO_DIM), np.float32)
        # the rendered images are delayed too (depth in mm as uint16 + mask: 48 KiB per env and step)
        self._hist_img = (np.zeros((self._hist_len, n, 2, CAMERA.height, CAMERA.width), np.uint16)
                          if self.pixels and self._hist_len > 1 else None)
        self._hist_i = 0

    # --- resets -------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None):
        """Reset every env. ``options={"tasks": TaskBatch}`` places given tasks (no IR)."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            self._noise_rng = self._rng.spawn(1)[0]
        mask = np.ones(self.num_envs, dtype=bool)
        tasks = (options or {}).get("tasks")
        self._reset_envs(mask, tasks=tasks)
        return self._observe(np.arange(self.num_envs)), {}

    def _reset_envs(self, mask: np.ndarray, tasks: TaskBatch | None = None) -> None:
        idx = np.flatnonzero(mask)
        m = len(idx)
        if m == 0:
            return
        given = tasks is not None
        if tasks is None:
            if self.tilt_weights is None:
                tasks = self.tasks.sample(self._rng, m)
            else:
                cand = self.tasks.sample(self._rng, TILT_CANDIDATES * m)
                tasks = cand.take(self._weighted_pick(self.task_tilt_bin(cand.gap_index, cand.roll_rad), m))
        elif len(tasks) != m:
            raise ValueError(f"{len(tasks)} tasks given for {m} envs")
        self.gap_index[idx] = tasks.gap_index
        self.roll[idx], self.yaw[idx], self.center[idx] = tasks.roll_rad, tasks.yaw_rad, tasks.center_m
        self.subspace[idx] = tasks.subspace
        self.p[idx], self.v[idx], self.q[idx] = tasks.p0_m, tasks.v0_m_s, tasks.q0_wxyz
        self.w[idx] = 0.0
        self.f[idx] = self.params.weight_n / 4.0  # hovering motors
        self.last_action[idx] = HOVER_ACTION
        self.from_bank[idx] = False
        if self.bank is not None and self.cfg.informed_reset_prob > 0 and not given:
            use = self._rng.random(m) < self.cfg.informed_reset_prob
            if use.any():
                self._reset_from_bank(idx[use])
        L = len(self.gap_scales)
        self.scale_level[idx] = 0 if L == 1 else self._rng.choice(L, size=m, p=self.scale_probs)
        self._kgi[idx] = self.gap_index[idx] * L + self.scale_level[idx]
        self.R_wg[idx] = gap_rotation(self.yaw[idx], self.roll[idx])
        self.tilt_bin[idx] = self.task_tilt_bin(self.gap_index[idx], self.roll[idx])
        # [m, 32, 2] (y^g, z^g)
        pts = self._edge_pts[self.gap_index[idx]] * self.gap_scales[self.scale_level[idx], None, None]
        pts_g = np.concatenate([np.zeros(pts.shape[:2] + (1,)), pts], axis=2)
        self.gap_pts_w[idx] = self.center[idx, None, :] + np.einsum("nij,nkj->nki", self.R_wg[idx], pts_g)
        self.steps[idx] = 0
        self._active[idx] = True
        self.ep_terms[idx] = 0.0
        self.ep_task[idx] = 0.0
        self.collided[idx] = False
        self.min_clearance[idx] = kernels.NO_SECTION
        # derived quantities at the start
        d = self.p[idx] - self.center[idx]
        self.xg[idx] = np.einsum("ni,ni->n", self.R_wg[idx, :, 0], d)
        self.dist[idx] = np.linalg.norm(d, axis=1)
        self.shape_dist[idx] = self._shaping_distance(self.xg[idx], self.dist[idx], d, idx)
        self.start_dist[idx] = self.dist[idx]
        self.region[idx] = 0
        self.R_wb[idx] = quat_to_rotmat(self.q[idx])
        # specific force of the reset state: hover, or the bank's recorded thrust
        self.accel_body[idx] = np.array([0.0, 0.0, -self.params.weight_n / self.params.mass_kg])
        if self.from_bank[idx].any():
            b = idx[self.from_bank[idx]]
            self.accel_body[b, 2] = -self.f[b].sum(axis=1) / self.params.mass_kg
        lo, hi = self.cfg.noise.latency_steps
        self.latency[idx] = self._noise_rng.integers(lo, hi + 1, size=m) if hi > 0 else 0

    def set_scale_probs(self, probs) -> None:
        """Probabilities [len(gap_scales)] of each gap scale for the episodes that start
        from now on (a curriculum's knob; episodes in flight keep their gap)."""
        p = np.asarray(probs, dtype=np.float64)
        if p.shape != self.gap_scales.shape or np.any(p < 0) or not np.isclose(p.sum(), 1.0):
            raise ValueError(f"scale probabilities must be {len(self.gap_scales)} values >= 0 summing to 1, got {probs}")
        self.scale_probs = p / p.sum()

    def set_tilt_weights(self, weights) -> None:
        """Weights [N_TILT_BINS] >= 0 of the bank-angle bins (0-15, 15-30, ... 75-90 deg, the bank a
        gap needs, :meth:`gap_tilt_rad`) for the episodes that start from now on, random and
        informed resets alike: the task distribution's density is multiplied by them (importance
        resampling from TILT_CANDIDATES candidates per reset). ``None``: the distribution as is."""
        if weights is None:
            self.tilt_weights = None
            return
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (N_TILT_BINS,) or np.any(w < 0) or not np.isfinite(w).all() or w.sum() <= 0:
            raise ValueError(f"tilt weights must be {N_TILT_BINS} finite values >= 0, not all 0, got {weights}")
        self.tilt_weights = w / w.max()

    def _weighted_pick(self, bins: np.ndarray, m: int) -> np.ndarray:
        """Indices of ``m`` of the candidates, drawn without replacement with probability
        proportional to the weight of their tilt bin (Gumbel top-k)."""
        with np.errstate(divide="ignore"):
            key = np.log(self.tilt_weights[bins]) - np.log(-np.log(self._rng.random(len(bins))))
        return np.argpartition(-key, m - 1)[:m] if m < len(bins) else np.arange(len(bins))

    def _reset_from_bank(self, idx: np.ndarray) -> None:
        b = self.bank
        if self.tilt_weights is None:
            traj, rows = b.sample(self._rng, len(idx), focus_s=self.cfg.informed_reset_focus_s)
        else:
            traj, rows = b.sample(self._rng, TILT_CANDIDATES * len(idx), focus_s=self.cfg.informed_reset_focus_s)
            pick = self._weighted_pick(self.task_tilt_bin(b.traj_gap_index[traj], b.traj_roll_rad[traj]), len(idx))
            traj, rows = traj[pick], rows[pick]
        self.gap_index[idx] = b.traj_gap_index[traj]
        self.roll[idx] = b.traj_roll_rad[traj]
        self.yaw[idx] = b.traj_yaw_rad[traj]
        self.center[idx] = b.traj_center_m[traj]
        self.subspace[idx] = b.traj_subspace[traj]
        self.p[idx] = b.p_m[rows]
        self.v[idx] = b.v_m_s[rows]
        q = b.q_wxyz[rows].astype(np.float64)
        self.q[idx] = q / np.linalg.norm(q, axis=1, keepdims=True)
        self.w[idx] = b.omega_rad_s[rows]
        self.f[idx] = (b.twr[rows] * self.params.weight_n / 4.0)[:, None]
        # the last action is the command that produced this state: the trajectory's thrust and rates
        cmd = np.concatenate([b.twr[rows, None], b.omega_rad_s[rows]], axis=1).astype(np.float64)
        self.last_action[idx] = command_to_action(cmd)
        self.from_bank[idx] = True

    # --- stepping -----------------------------------------------------------------------
    def step(self, action: np.ndarray):
        """Apply normalised actions [N, 4] for one control period (20 ms)."""
        action = np.asarray(action, dtype=np.float64).reshape(self.num_envs, ACTION_DIM)
        if not np.all(np.isfinite(action)):
            raise ValueError("action contains NaN or inf")
        action = np.clip(action, -1.0, 1.0)
        cmd = action_to_command(action)
        collided = np.zeros(self.num_envs, dtype=bool)
        kernels.step_kernel(self.p, self.v, self.q, self.w, self.f, cmd, self._active, self._prm, self.n_sub,
                            self._kgi, self._polys, self._nverts, self._thickness, self.center, self.R_wg,
                            self._scratch_c, self._scratch_p, collided, self.region, self.accel_body, self.R_wb,
                            self.min_clearance, self.cfg.ghost_wall)
        self.steps += 1
        # geometry for rewards and terminations
        d = self.p - self.center
        xg_prev, dist_prev, shape_prev = self.xg, self.dist, self.shape_dist
        self.xg = np.einsum("ni,ni->n", self.R_wg[:, :, 0], d)
        self.dist = np.linalg.norm(d, axis=1)
        self.shape_dist = self._shaping_distance(self.xg, self.dist, d)
        pts_b, v_body, n_vis = self._body_quantities()
        self.n_visible = n_vis
        nu_x = self.R_wb[:, :, 0]
        nu_g = -d / np.maximum(self.dist, 1e-9)[:, None]
        speed = np.linalg.norm(self.v, axis=1)
        terms = compute_terms(self.cfg.reward, self.xg, xg_prev, self.dist, dist_prev, action, self.last_action,
                              HOVER_ACTION, speed, n_vis, N_GAP_POINTS, nu_x, nu_g, self.R_wg[:, :, 0], collided,
                              self.shape_dist, shape_prev, *self._roll_align_axes(), self._thrust_side_speed())
        reward = terms.sum(axis=1)
        self.ep_terms += terms
        self.ep_task += task_progress(self.cfg.reward, self.xg, xg_prev, self.dist, dist_prev, collided)
        self.last_action = action
        self.collided = collided
        # terminations
        outcome = np.zeros(self.num_envs, dtype=np.int64)
        outcome[self._out_of_box(d)] = OUT_OF_BOX
        outcome[(self.region == 2) & ~collided] = SUCCESS
        outcome[collided] = COLLISION
        terminated = outcome > 0
        truncated = ~terminated & (self.steps >= self.cfg.max_episode_steps)
        outcome[truncated] = TIMEOUT
        obs = self._observe(pts_b=pts_b, v_body=v_body)
        info: dict = {"outcome": outcome}
        done = terminated | truncated
        if done.any():
            info["_final"] = done
            info["final_obs"] = {k: v.copy() for k, v in obs.items()}
            info["final_privileged"] = self.privileged()
            info["episode"] = self._episode_stats(done, outcome)
            if self.autoreset:
                self._reset_envs(done)
                di = np.flatnonzero(done)
                fresh = self._observe(di)
                for k in obs:
                    obs[k][di] = fresh[k]
        return obs, reward.astype(np.float32), terminated, truncated, info

    def _roll_align_axes(self):
        """(body y axis, gap principal axis) [N, 3] world for the roll-alignment term; (None,
        None) when it is off, so the default reward pays nothing for it on the step path."""
        if self.cfg.reward.lambda_roll_align <= 0:
            return None, None
        return self.R_wb[:, :, 1], self._gap_axis_world()

    def _thrust_side_speed(self) -> np.ndarray | None:
        """[N] m/s: the velocity across each gap's narrow side towards the side the thrust (body -z)
        points to, on gaps that need more bank than arccos(TWR_MIN) (0 elsewhere); None when the
        thrust-drift term is off, so the default reward pays nothing for it on the step path."""
        if self.cfg.reward.lambda_thrust_drift <= 0:
            return None
        across_w = np.einsum("nij,nj->ni", self.R_wg, self._across_g[self.gap_index])
        side = np.sign(np.einsum("ni,ni->n", -self.R_wb[:, :, 2], across_w))
        v_t = side * np.einsum("ni,ni->n", self.v, across_w)
        return np.where(np.cos(self.gap_tilt_rad()) < TWR_MIN, v_t, 0.0)

    def _gap_axis_world(self) -> np.ndarray:
        """[N, 3] each gap's principal (long) axis in the world frame (a line: sign arbitrary)."""
        return np.einsum("nij,nj->ni", self.R_wg, self._axis_g[self.gap_index])

    def pose_in_gap(self, idx: np.ndarray | None = None) -> dict:
        """How the vehicle sits against its gap now, for failure analysis ([M] each, envs ``idx``):
        ``align_deg`` the angle between body y and the gap's principal axis (0 = banked as the gap
        needs, a line so 0..90), ``nose_deg`` the angle between body x and the wall normal,
        ``long_m`` / ``short_m`` the centre's offset from the gap centre along the principal axis and
        across it (m, gap plane), ``xg_m`` the distance along the normal (m, < 0 in front),
        ``drift_deg`` the angle of the velocity out of the plane of the normal and the principal axis,
        i.e. towards the gap's narrow side (0..90; 0 when at rest), ``speed_m_s`` the velocity along
        the normal (m/s, > 0 towards the wall; the faster, the shorter the time inside the wall)."""
        idx = np.arange(self.num_envs) if idx is None else np.asarray(idx)
        R_gb = np.einsum("nji,njk->nik", self.R_wg[idx], self.R_wb[idx])  # body axes in the gap frame
        a = self._axis_g[self.gap_index[idx]]
        across = self._across_g[self.gap_index[idx]]
        d = np.einsum("nji,nj->ni", self.R_wg[idx], self.p[idx] - self.center[idx])
        c = np.abs(np.einsum("ni,ni->n", R_gb[:, :, 1], a))
        v = np.einsum("nji,nj->ni", self.R_wg[idx], self.v[idx])  # gap frame
        speed = np.linalg.norm(v, axis=1)
        drift = np.abs(np.einsum("ni,ni->n", v, across)) / np.maximum(speed, 1e-9)
        return {"align_deg": np.degrees(np.arccos(np.clip(c, 0.0, 1.0))),
                "nose_deg": np.degrees(np.arccos(np.clip(R_gb[:, 0, 0], -1.0, 1.0))),
                "long_m": np.einsum("ni,ni->n", d, a), "short_m": np.einsum("ni,ni->n", d, across),
                "xg_m": d[:, 0], "drift_deg": np.degrees(np.arcsin(np.clip(drift, 0.0, 1.0))),
                "speed_m_s": v[:, 0]}

    def gap_tilt_rad(self) -> np.ndarray:
        """[N] angle (rad, 0..pi/2) between each gap's principal axis and the horizontal: the
        bank angle a body needs to pass with its y axis along the gap (0 = a level pass)."""
        return self.task_tilt_rad(self.gap_index, self.roll)

    def task_tilt_rad(self, gap_index: np.ndarray, roll_rad: np.ndarray) -> np.ndarray:
        """:meth:`gap_tilt_rad` of tasks given by geometry and gap roll [N] (the wall's yaw does
        not change the angle between the gap's axis and the horizontal)."""
        a = self._axis_g[gap_index]  # gap frame (0, y^g, z^g); world z after Rx(roll): s*y + c*z
        up = np.sin(roll_rad) * a[:, 1] + np.cos(roll_rad) * a[:, 2]
        return np.arcsin(np.clip(np.abs(up), 0.0, 1.0))

    def task_tilt_bin(self, gap_index: np.ndarray, roll_rad: np.ndarray) -> np.ndarray:
        """Bank-angle bin [N] (TILT_BIN_DEG wide, 0..N_TILT_BINS-1) of tasks given by geometry and gap roll."""
        deg = np.degrees(self.task_tilt_rad(gap_index, roll_rad))
        return np.minimum((deg / TILT_BIN_DEG).astype(np.int64), N_TILT_BINS - 1)

    def _shaping_distance(self, xg: np.ndarray, dist: np.ndarray, d: np.ndarray, idx=slice(None)) -> np.ndarray:
        """The shaping reward's distance to the gap centre (m): ``d`` = p - p^g (world) of envs ``idx``."""
        k, kc = self.cfg.reward.shaping_lateral_weight, self.cfg.reward.shaping_across_weight
        lat2 = np.maximum(dist * dist - xg * xg, 0.0)
        if kc is None:
            return dist if k == 1.0 else np.sqrt(xg * xg + k * lat2)
        axis_w = np.einsum("nij,nj->ni", self.R_wg[idx], self._axis_g[self.gap_index[idx]])
        along = np.einsum("ni,ni->n", d, axis_w)
        across2 = np.maximum(lat2 - along * along, 0.0)
        return np.sqrt(xg * xg + k * along * along + kc * across2)

    # the per-episode state (first axis: env) that ``copy_state_from`` copies
    _EPISODE_STATE = ("p", "v", "q", "w", "f", "accel_body", "R_wb", "last_action", "gap_index", "scale_level",
                      "_kgi", "roll", "yaw", "center", "R_wg", "gap_pts_w", "subspace", "tilt_bin", "steps", "xg",
                      "dist", "start_dist", "shape_dist", "ep_task", "region", "collided", "min_clearance",
                      "n_visible", "from_bank", "ep_terms", "latency", "_active")

    def copy_state_from(self, src: "GapVecEnv", idx: np.ndarray) -> dict:
        """Make env i a copy of ``src``'s env ``idx[i]`` (the body, its task and the episode so far)
        and return the copies' observations: stepping a copy with the same actions flies what the
        source would (lookahead search flies them ahead). Both envs must share the gap set and
        scales. The copies are exact: this env must have no sensor noise or latency, and a source's
        are not copied (its copies read its true state, as a privileged teacher does)."""
        idx = np.asarray(idx, dtype=np.int64)
        if idx.shape != (self.num_envs,):
            raise ValueError(f"copy_state_from needs {self.num_envs} source indices, got shape {idx.shape}")
        if (self._polys.shape != src._polys.shape or not np.array_equal(self._polys, src._polys)
                or not np.array_equal(self._thickness, src._thickness)):
            raise ValueError("copy_state_from needs the same gap set and gap scales in both envs")
        if self._hist_len > 1 or self.cfg.noise.any:
            raise ValueError("copy_state_from makes exact copies: it needs an env without sensor noise or latency")
        for name in self._EPISODE_STATE:
            setattr(self, name, np.ascontiguousarray(getattr(src, name)[idx]))
        return self._observe()

    def snapshot(self, idx: np.ndarray) -> dict:
        """Copies of envs ``idx``'s episode state (the body, its task and the episode so far), rows
        in the order of ``idx``, for :meth:`restore`."""
        idx = np.asarray(idx, dtype=np.int64)
        return {name: getattr(self, name)[idx].copy() for name in self._EPISODE_STATE}

    def restore(self, idx: np.ndarray, state: dict) -> dict:
        """Put envs ``idx`` back into the episode states of a :meth:`snapshot` (row i into env
        ``idx[i]``, of this env or another on the same gap set and scales) and return their
        observations (of ``idx`` only, like a reset's: a latency buffer is refilled with the
        present). The episodes go on from there: step count, return so far and outcome."""
        idx = np.asarray(idx, dtype=np.int64)
        for name in self._EPISODE_STATE:
            v = state[name]
            if len(v) != len(idx):
                raise ValueError(f"restore: {len(v)} rows of {name!r} for {len(idx)} envs")
            getattr(self, name)[idx] = v
        return self._observe(idx)

    def freeze(self, mask: np.ndarray) -> None:
        """Stop simulating the envs in ``mask`` (their state stays as it is) until they reset.
        Used by evaluation without autoreset, so finished episodes cost nothing."""
        self._active &= ~np.asarray(mask, dtype=bool)

    def _out_of_box(self, d: np.ndarray) -> np.ndarray:
        b = self.cfg.box
        along, lateral, vertical = wall_frame_offsets(d, self.yaw)
        return (along < -b.behind_m) | (along > b.past_m) | (np.abs(lateral) > b.lateral_m) | (np.abs(vertical) > b.vertical_m)

    def _episode_stats(self, done: np.ndarray, outcome: np.ndarray) -> dict:
        rc = self.cfg.reward
        task = self.ep_task
        return {
            "return": np.where(done, self.ep_terms.sum(axis=1), 0.0),
            "normalized_return": np.where(done, task / ideal_task_return(rc, self.start_dist), 0.0),
            "length": np.where(done, self.steps, 0),
            "outcome": np.where(done, outcome, 0),
            "gap_index": self.gap_index.copy(),
            "subspace": self.subspace.copy(),
            "from_bank": self.from_bank.copy(),
            "gap_scale": self.gap_scales[self.scale_level],
            "tilt_bin": self.tilt_bin.copy(),
            "terms": {name: np.where(done, self.ep_terms[:, i], 0.0) for i, name in enumerate(TERMS)},
        }

    # --- observations -------------------------------------------------------------------
    def _body_quantities(self, idx: np.ndarray | None = None):
        """Gap points in body FRD [n, 32, 3] float32, body velocity [n, 3] and the number of
        gap points in the camera's field of view [n], for all envs or the envs ``idx``."""
        if idx is None:
            gp, p, v, R = self.gap_pts_w, self.p, self.v, self.R_wb
        else:
            gp, p, v, R = self.gap_pts_w[idx], self.p[idx], self.v[idx], self.R_wb[idx]
        n = len(p)
        pts = np.empty((n, N_GAP_POINTS, 3), np.float32)
        v_body = np.empty((n, 3))
        n_vis = np.empty(n, np.int64)
        kernels.observe_kernel(gp, p, v, R, np.cos(np.deg2rad(CAMERA.fov_deg / 2.0)), pts, v_body, n_vis)
        return pts, v_body, n_vis

    def _observe(self, idx: np.ndarray | None = None, pts_b: np.ndarray | None = None,
                 v_body: np.ndarray | None = None) -> dict:
        """Observations of all envs (``idx=None``: one control step passed, the latency
        buffer advances) or of the just-reset envs ``idx`` (their buffer is refilled)."""
        sel = slice(None) if idx is None else idx
        if pts_b is None:
            pts_b, v_body, _ = self._body_quantities(idx)
        pts = pts_b
        pro = assemble_proprio(self.q[sel], v_body, self.accel_body[sel], self.last_action[sel])
        nz = self.cfg.noise
        clean = {"gap_points_clean": pts.copy(), "proprio_clean": pro.copy()} if nz.any else None
        if nz.any:
            r, n = self._noise_rng, len(pro)
            if nz.gap_points_m > 0:
                pts += r.normal(0.0, nz.gap_points_m, pts.shape).astype(np.float32)
            if nz.attitude_rad > 0:
                pro[:, 0:2] += r.normal(0.0, nz.attitude_rad, (n, 2)).astype(np.float32)
            if nz.velocity_m_s > 0:
                pro[:, 2:5] += r.normal(0.0, nz.velocity_m_s, (n, 3)).astype(np.float32)
            if nz.accel_m_s2 > 0:
                pro[:, 5:8] += r.normal(0.0, nz.accel_m_s2, (n, 3)).astype(np.float32)
        img = self.render(idx) if self.pixels else None
        if self._hist_len > 1:
            pts, pro, img = self._delay(pts, pro, img, idx)
        obs = {"gap_points": pts, "proprio": pro}
        if clean is not None:  # what the sensors would read without noise or latency (a privileged teacher's)
            obs.update(clean)
        if img is not None:
            obs["image"] = img
        return obs

    def _delay(self, pts, pro, img, idx):
        """Sensor latency: the gap points, proprioception and image from ``latency`` steps ago, per env,
        but the last action of this step (the policy knows what it sent, as ``gaprt fly`` does; before
        session 32 it was delayed with the rest). Images are kept as depth mm (uint16) + mask, so a
        delayed depth is rounded to 1 mm."""
        hi = self._hist_img
        if idx is None:
            self._hist_i = (self._hist_i + 1) % self._hist_len
            self._hist_pts[self._hist_i], self._hist_pro[self._hist_i] = pts, pro
            if hi is not None:
                hi[self._hist_i, :, 0] = np.rint(img[:, 0] * 1000.0)
                hi[self._hist_i, :, 1] = img[:, 1]
            rows = np.arange(self.num_envs)
        else:  # a new episode has no past: fill its whole buffer
            self._hist_pts[:, idx], self._hist_pro[:, idx] = pts, pro
            if hi is not None:
                hi[:, idx, 0] = np.rint(img[:, 0] * 1000.0)
                hi[:, idx, 1] = img[:, 1]
            rows = idx
        j = (self._hist_i - self.latency[rows]) % self._hist_len
        if hi is not None:
            h = hi[j, rows]
            img = np.empty(h.shape, np.float32)
            np.multiply(h[:, 0], np.float32(0.001), out=img[:, 0])
            img[:, 1] = h[:, 1]
        late_pro = self._hist_pro[j, rows]
        late_pro[:, _LAST_ACTION] = pro[:, _LAST_ACTION]
        return self._hist_pts[j, rows], late_pro, img

    def render(self, idx: np.ndarray | None = None) -> np.ndarray:
        """Depth + mask frames [N, 2, 128, 128] float32 from the body-mounted fisheye
        (of the envs ``idx``, or all)."""
        from .render import render_depth_mask

        s = slice(None) if idx is None else idx
        img = render_depth_mask(self.p[s], self.q[s], self.center[s], self.R_wg[s], self._kgi[s],
                                self._polys, self._nverts, self._thickness)
        if self.cfg.noise.depth_m > 0:
            img[:, 0] += self._noise_rng.normal(0.0, self.cfg.noise.depth_m, img[:, 0].shape).astype(np.float32)
            np.clip(img[:, 0], 0.0, CAMERA.max_depth_m, out=img[:, 0])
        return img

    def privileged(self) -> np.ndarray:
        """Critic state [N, 27] float32, in the gap frame: position (3), velocity (3),
        attitude matrix (9), body rates (3), motor thrust / max (4), gap roll (cos 2ρ,
        sin 2ρ), time left fraction (1), collided (1), log of the gap scale (1; 0 = real size)."""
        d = self.p - self.center
        pg = np.einsum("nji,nj->ni", self.R_wg, d)
        vg = np.einsum("nji,nj->ni", self.R_wg, self.v)
        Rg = np.matmul(np.transpose(self.R_wg, (0, 2, 1)), self.R_wb).reshape(self.num_envs, 9)
        fm = self.f / self.params.max_motor_thrust_n
        rollf = np.stack([np.cos(2 * self.roll), np.sin(2 * self.roll)], axis=1)
        tl = (1.0 - self.steps / self.cfg.max_episode_steps)[:, None]
        ls = np.log(self.gap_scales[self.scale_level])[:, None]
        return np.concatenate([pg, vg, Rg, self.w, fm, rollf, tl, self.collided[:, None], ls], axis=1).astype(np.float32)

    PRIVILEGED_DIM = 27



__all__ = ["GapVecEnv", "EnvConfig", "NoiseConfig", "WorldBox", "OUTCOMES"]
