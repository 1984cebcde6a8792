"""Evaluate a policy on seeded episodes of the built-in simulator (vectorised over episodes).

The same ``--seed`` and number of episodes give the same episodes (geometry, roll, start state)
whatever the policy and the batch size, so two models can be compared on identical tasks
(``gaprt-train compare`` does, with a paired test).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from gaprt.contract import N_GAP_POINTS
from sim_bridge.env import COLLISION, OUT_OF_BOX, SUCCESS, TIMEOUT, EnvConfig, GapVecEnv
from sim_bridge.gapset import GapSet, load_gapset
from sim_bridge.tasks import TaskBatch, TaskDistribution

from .stats import wilson_interval


class Policy(Protocol):
    """What evaluation drives: ``reset(n, mask)`` and ``__call__(obs, env) -> actions [n, 4]``."""

    pixels: bool

    def reset(self, n: int, mask: np.ndarray | None = None) -> None: ...

    def __call__(self, obs: dict, env: GapVecEnv) -> np.ndarray: ...


@dataclass
class OnnxEvalPolicy:
    """Adapts :class:`gaprt.policy.OnnxPolicy` (the runtime's inference code) to evaluation."""

    path: str
    threads: int = 2

    def __post_init__(self):
        from gaprt.policy import OnnxPolicy

        self.model = OnnxPolicy(self.path, threads=self.threads)
        self.pixels = self.model.kind == "pixel"

    def reset(self, n: int, mask=None) -> None:
        self.model.reset(n, mask)

    def __call__(self, obs: dict, env) -> np.ndarray:
        return self.model(obs)[0]


def sample_episodes(gapset: GapSet, episodes: int, seed: int) -> TaskBatch:
    """The evaluation tasks for ``seed``: uniform over the whole task distribution."""
    return TaskDistribution(gapset).sample(np.random.default_rng(seed), episodes)


@dataclass
class EpisodeRecord:
    """Per-episode results of :func:`run_episodes`, index i = the i-th seeded episode."""

    outcome: np.ndarray  # SUCCESS / COLLISION / TIMEOUT / OUT_OF_BOX (sim_bridge.env)
    normalized_return: np.ndarray
    length: np.ndarray  # control steps
    gap_index: np.ndarray  # into names
    names: list
    tilt_deg: np.ndarray  # the bank angle each gap needs
    approach: dict  # APPROACH_KEYS -> pose at the wall's approach, NaN where never reached
    view: dict  # visible_fraction, heading_deg: means over the approach
    roll_sign: np.ndarray  # sign of the gap roll for mirror-symmetric geometries, else 0

    def summary(self) -> dict:
        return summarize(self.outcome, self.normalized_return, self.length, self.gap_index, self.names,
                         self.tilt_deg, self.approach, self.view, self.roll_sign)


def evaluate(policy: Policy, gaps: str | GapSet, episodes: int = 1000, seed: int = 0, batch: int = 1000,
             config: EnvConfig | None = None, progress: Callable[[int, int], None] | None = None) -> dict:
    """Fly ``episodes`` seeded episodes; return success / collision / timeout rates and the
    normalised return, overall and per geometry."""
    return run_episodes(policy, gaps, episodes, seed, batch, config, progress).summary()


def run_episodes(policy: Policy, gaps: str | GapSet, episodes: int = 1000, seed: int = 0, batch: int = 1000,
                 config: EnvConfig | None = None,
                 progress: Callable[[int, int], None] | None = None,
                 tasks: TaskBatch | None = None) -> EpisodeRecord:
    """Fly ``episodes`` seeded episodes (``batch`` at a time) and return what each one did; with
    ``tasks`` given, fly those instead (``episodes`` is then their number)."""
    gapset = load_gapset(gaps) if isinstance(gaps, str) else gaps
    cfg = config or EnvConfig()
    cfg = EnvConfig(**{**cfg.__dict__, "informed_reset_prob": 0.0})
    if tasks is None:
        tasks = sample_episodes(gapset, episodes, seed)
    episodes = len(tasks)
    outcome = np.zeros(episodes, dtype=np.int64)
    nret = np.zeros(episodes)
    length = np.zeros(episodes, dtype=np.int64)
    tilt = np.zeros(episodes)
    approach = {k: np.full(episodes, np.nan) for k in APPROACH_KEYS}
    # over the approach (the steps before the centre comes APPROACH_XG_M from the wall's centre plane):
    # the fraction of the gap points in view and the angle between body x and the line to the gap
    vis_sum, head_sum, vis_n = np.zeros(episodes), np.zeros(episodes), np.zeros(episodes)
    done_count = 0
    for start in range(0, episodes, batch):
        sl = slice(start, min(start + batch, episodes))
        n = sl.stop - sl.start
        env = GapVecEnv(n, gapset, config=cfg, pixels=getattr(policy, "pixels", False), autoreset=False)
        obs, _ = env.reset(seed=seed + start, options={"tasks": tasks.take(sl)})
        tilt[sl] = env.gap_tilt_rad()
        policy.reset(n)
        finished = np.zeros(n, dtype=bool)
        reached = np.zeros(n, dtype=bool)
        for _ in range(cfg.max_episode_steps):
            act = policy(obs, env)
            obs, _, term, trunc, info = env.step(act)
            before = np.flatnonzero(~finished & (env.xg < -APPROACH_XG_M))  # in front of the wall, flying
            to_gap = env.center[before] - env.p[before]
            cos_h = np.einsum("ni,ni->n", env.R_wb[before, :, 0], to_gap) / np.maximum(np.linalg.norm(to_gap, axis=1), 1e-9)
            vis_sum[sl][before] += env.n_visible[before] / N_GAP_POINTS
            head_sum[sl][before] += np.degrees(np.arccos(np.clip(cos_h, -1.0, 1.0)))
            vis_n[sl][before] += 1
            hit = np.flatnonzero(~reached & ~finished & (env.xg >= -APPROACH_XG_M))
            if len(hit):  # the pose at the wall's approach (the step's end; also a terminal one)
                pose = env.pose_in_gap(hit)
                for k in APPROACH_KEYS:
                    approach[k][sl][hit] = pose[k]
                reached[hit] = True
            new = (term | trunc) & ~finished
            if new.any():
                e = info["episode"]
                outcome[sl][new] = e["outcome"][new]
                nret[sl][new] = e["normalized_return"][new]
                length[sl][new] = e["length"][new]
                finished |= new
                env.freeze(new)
                done_count += int(new.sum())
                if progress:
                    progress(done_count, episodes)
            if finished.all():
                break
    with np.errstate(invalid="ignore", divide="ignore"):
        view = {"visible_fraction": vis_sum / vis_n, "heading_deg": head_sum / vis_n}
    symmetric = np.array([g.mirror_symmetric for g in gapset.gaps])[tasks.gap_index]
    roll_sign = np.where(symmetric, np.sign(tasks.roll_rad), 0.0)
    return EpisodeRecord(outcome, nret, length, tasks.gap_index, list(gapset.names), np.degrees(tilt), approach,
                         view, roll_sign)


TILT_BINS_DEG = (0, 15, 30, 45, 60, 75, 90)
APPROACH_XG_M = 0.25  # the approach pose is taken where the centre first comes this close to the wall's centre plane
APPROACH_KEYS = ("align_deg", "nose_deg", "long_m", "short_m", "drift_deg", "speed_m_s")


def approach_summary(approach: dict, ok: np.ndarray) -> dict:
    """Medians of the approach pose (:meth:`GapVecEnv.pose_in_gap`, offsets as |cm|) of the
    successful and the failed episodes among those that reached the approach."""
    out = {}
    for label, m in (("success", ok), ("failure", ~ok)):
        m = m & ~np.isnan(approach["align_deg"])
        if not m.any():
            continue
        out[label] = {"episodes": int(m.sum()),
                      "align_deg": round(float(np.median(approach["align_deg"][m])), 2),
                      "nose_deg": round(float(np.median(approach["nose_deg"][m])), 2),
                      "long_cm": round(float(np.median(np.abs(approach["long_m"][m]))) * 100, 2),
                      "short_cm": round(float(np.median(np.abs(approach["short_m"][m]))) * 100, 2),
                      "drift_deg": round(float(np.median(approach["drift_deg"][m])), 2),
                      "speed_m_s": round(float(np.median(approach["speed_m_s"][m])), 2)}
    return out


def tilt_bins(tilt_deg: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Each episode's 15-degree bank-angle bin (index into the labels) and the labels ("0-15", ...)."""
    b = np.clip(np.digitize(tilt_deg, TILT_BINS_DEG[1:-1]), 0, len(TILT_BINS_DEG) - 2)
    return b, [f"{lo}-{hi}" for lo, hi in zip(TILT_BINS_DEG[:-1], TILT_BINS_DEG[1:])]


def summarize(outcome, nret, length, gap_index, names, tilt_deg=None, approach=None, view=None,
              roll_sign=None) -> dict:
    """Rates overall, per geometry and (with ``tilt_deg``, the bank angle each gap needs,
    :meth:`GapVecEnv.gap_tilt_rad`) per 15-degree tilt bin; with ``approach`` (the pose at the
    wall's approach per episode, NaN where never reached) its medians, succeeded against failed;
    with ``view`` (per episode, over the approach: ``visible_fraction``, the mean fraction of the
    gap points inside the camera's FOV, and ``heading_deg``, the mean angle between body x and
    the line to the gap's centre -- what the distillation-awareness reward pays for) their means.
    With ``tilt_deg`` also ``per_geometry_tilt``: the success rate of each geometry in each bin.
    With ``roll_sign`` (per episode: the sign of the gap roll where the geometry is its own mirror
    image, :attr:`Gap.mirror_symmetric`, else 0) ``per_roll_sign``: those episodes split by the
    sign. The task is left-right symmetric, so a policy that has learned it scores the same on both
    (training/symmetry.py)."""
    def block(m):
        k = max(int(m.sum()), 1)
        extra = {} if approach is None else {"approach": approach_summary({a: v[m] for a, v in approach.items()},
                                                                           outcome[m] == SUCCESS)}
        for key, per_ep in (view or {}).items():
            v = per_ep[m][np.isfinite(per_ep[m])]
            extra[key] = round(float(v.mean()), 4) if len(v) else None
        return {"episodes": int(m.sum()),
                "success_rate": float((outcome[m] == SUCCESS).sum() / k),
                "collision_rate": float((outcome[m] == COLLISION).sum() / k),
                "timeout_rate": float((outcome[m] == TIMEOUT).sum() / k),
                "out_of_box_rate": float((outcome[m] == OUT_OF_BOX).sum() / k),
                "normalized_return": float(nret[m].mean()) if m.any() else float("nan"),
                "mean_steps": float(length[m].mean()) if m.any() else float("nan"), **extra}

    res = block(np.ones(len(outcome), dtype=bool))
    res["success_ci95"] = [round(v, 4) for v in wilson_interval(int((outcome == SUCCESS).sum()), len(outcome))]
    res["per_geometry"] = {name: block(gap_index == i) for i, name in enumerate(names)}
    if roll_sign is not None:
        res["per_roll_sign"] = {"positive": block(roll_sign > 0), "negative": block(roll_sign < 0)}
    if tilt_deg is not None:
        b, bins = tilt_bins(tilt_deg)
        res["per_tilt_deg"] = {label: block(b == i) for i, label in enumerate(bins)}
        ok = outcome == SUCCESS
        # success rate per geometry and tilt bin (None where no episode fell in the cell)
        res["per_geometry_tilt"] = {name: {label: (float(ok[m].mean()) if (m := (gap_index == g) & (b == i)).any()
                                                   else None) for i, label in enumerate(bins)}
                                    for g, name in enumerate(names)}
    return res
