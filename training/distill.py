"""Online distillation of the point teacher into the pixel student: behaviour cloning, then
DAgger (paper, Sec. "Online Distillation via Supervised Learning"). Reads top to bottom
(CleanRL style): arguments -> envs + teachers -> chunk buffer -> collection -> training ->
loop (log / checkpoint / resume) -> CLI.

* The teacher is an exported ONNX point policy run through :class:`gaprt.policy.OnnxPolicy`
  (the runtime's inference code) on ``obs["gap_points"]`` / ``obs["proprio"]``; the very
  same env steps give the student its ``obs["image"]`` / ``obs["proprio"]``
  (``GapVecEnv(pixels=True)``). With ``--noise`` the student's inputs are noisy (and
  delayed) while the teacher reads the clean ones (``obs["*_clean"]``): a privileged
  teacher, so the student learns to fly with the noise the teacher never had to handle.
  A unified student (``teacher2`` / ``gaps2``) runs half the
  envs on each gap set, each half labelled by its own teacher.
* Iteration 0 is behaviour cloning: the teacher drives every env (beta = 1), the states
  are recorded with the teacher's action as the label, and the student is pre-trained.
  Iterations 1..D are DAgger: at each episode start, per env, the teacher drives with
  probability beta (``beta0 * beta_decay ** (i - 1)``, floored at ``beta_min``), else the
  student drives; the teacher labels every visited state; the data are aggregated into
  the buffer (capacity-capped, the oldest chunks are dropped) and the student is retrained
  on the whole buffer.
* Loss: MSE between the student's squashed (normalised, [-1, 1]) action and the
  teacher's normalised action. Not on pre-squash values: the teacher's saturated actions
  have no finite atanh, and the normalised action is what reaches the vehicle. With
  ``near_gap_weight`` the labels close to the wall weigh more (each stores its weight).
* Truncated BPTT over chunks of ``chunk_len`` consecutive steps of one env. The chunks tile
  each env's step stream, episode boundaries included: each chunk stores the student's
  GRU state at its first step as it was computed during collection (R2D2's "stored
  state"; zero at an episode start) and per-step episode-start flags; training zeroes the
  state before each flagged step, so no gradient or memory crosses an episode boundary.
  Steps never written (a reserved chunk that collection did not fill) are masked out.
* Images are stored compactly (depth uint16 mm + mask uint8 = 48 KiB per sample) and
  converted to float per batch.
* The proprioception normalisation (a buffer of the student) is updated with each
  iteration's new data before that iteration's training.
* Checkpoint (``out/checkpoint.pt``, after every iteration): the student (with its norm
  statistics), the optimizer, the iteration, counters, the arguments and the buffer's ring
  position. The buffer itself (48 KiB a sample, GBs) lives in ``out/buffer/`` as memory-mapped
  ``.npy`` files, so a resumed run keeps the samples it had, without re-labelling them (with the
  CEM expert a refill took 5-18 min; the samples collected after the resume differ from an
  uninterrupted run's, the collection's rng being re-seeded). With ``keep_buffer`` off the buffer is
  in RAM; either way, a checkpoint without a kept buffer (or one of another capacity or chunk
  length) has it refilled on resume by one collection pass (``refill_steps``, teacher-labelled,
  driven with the resumed iteration's beta) before the interrupted iteration runs again.
"""
from __future__ import annotations

import argparse
import copy
import csv
import hashlib
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from gaprt.contract import ACTION_DIM, CAMERA, HOVER_ACTION, IMAGE_SHAPE, PROPRIO_DIM
from sim_bridge.env import COLLISION, SUCCESS, TIMEOUT, EnvConfig, GapVecEnv, NoiseConfig
from sim_bridge.rewards import RewardConfig

from .averaging import WeightEMA, average_checkpoints, snapshot_files
from .onnx_import import is_onnx, pixel_student_from_onnx
from .runlog import checkpoint_file
from .self_reset import PoolEntry, StatePool, stack_states
from .sequence_cem import CEMConfig, SequenceCEMTeacher
from .symmetry import ACTION_SIGN, PROPRIO_SIGN, act_mirrored
from .student import GAP_MOMENT_DIM, PixelPolicy, chunk_losses, gap_moments, grow_student


# --- arguments -------------------------------------------------------------------------------
@dataclass
class DistillArgs:
    teacher: str = "models/point_hard.onnx"
    """teacher: exported ONNX point policy (gaprt-train export of a PPO run)"""
    gaps: str = "hard"
    """gap set the teacher flies: shipped name or TOML file"""
    teacher2: str | None = None
    """second teacher for a unified student (None: one teacher)"""
    gaps2: str | None = None
    """gap set of the second teacher (half of the envs)"""
    num_envs: int = 64
    """parallel envs (split in halves with teacher2)"""
    chunk_len: int = 32
    """L: steps per training chunk (truncated BPTT length)"""
    bc_steps: int = 32_768
    """env steps (samples) the teacher drives for behaviour cloning (iteration 0)"""
    bc_epochs: int = 4
    """epochs over the buffer in the behaviour-cloning iteration"""
    dagger_iterations: int = 20
    """DAgger iterations after behaviour cloning"""
    steps_per_iter: int = 16_384
    """env steps (samples) collected per DAgger iteration"""
    capacity: int = 65_536
    """buffer capacity in samples (48 KiB each); the oldest chunks are dropped"""
    epochs: int = 2
    """epochs over the buffer per DAgger iteration"""
    batch: int = 16
    """chunks per gradient step (batch * chunk_len samples)"""
    lr: float = 5e-4
    max_grad_norm: float = 1.0
    beta0: float = 0.5
    """probability that the teacher drives an episode in the first DAgger iteration"""
    beta_decay: float = 0.5
    """beta is multiplied by this every DAgger iteration"""
    beta_min: float = 0.0
    keep_buffer: bool = True
    """keep the buffer in ``out/buffer/`` (memory-mapped files, capacity x 48 KiB of disk, checked free
    when they are made) for resume; False: in RAM, refilled on resume"""
    refill_steps: int | None = None
    """samples collected to refill a buffer that was not kept, on resume (None: bc_steps)"""
    near_gap_weight: float = 0.0
    """extra weight of the labels close to the wall: a sample counts 1 + near_gap_weight *
    exp(-d / near_gap_scale_m) in the loss, d the vehicle's distance in front of the wall's
    centre plane (m, 0 from there on; 0 = every label alike)"""
    near_gap_scale_m: float = 0.5
    """length scale of near_gap_weight's decay, m"""
    fail_weight: float = 1.0
    """the loss weight of the samples of every student-driven episode that fails (crash, out of the
    box or time-out) is multiplied by this, from the episode's start (or the collection's, if it
    began in an earlier one) to its end: more say for the flights the student loses. 1: off"""
    hopeless_weight: float = 1.0
    """with ``teacher_cem``: the loss weight of a sample whose label comes from a plan that does not pass
    (the CEM found no passing flight from a state at most ``cem_replan_every`` steps back: a lost or
    never-passable flight, whose labels are the best near miss) is multiplied by this. 1: off"""
    self_reset_prob: float = 0.0
    """the student's own informed reset: an episode the student drives is snapshotted (the env's state
    and the student's GRU state) where ``self_reset_from`` says; when it then fails, the snapshot joins
    a pool, and an env that finishes an episode and whose next one the student drives is, with this
    probability, put back into a pool state from an earlier collection (at the next chunk boundary, so the GRU state
    travels as the chunk's h0), for the student of now to fly again from there. 0: off"""
    self_reset_m: tuple[float, float] = (0.5, 1.5)
    """with ``self_reset_prob``: the snapshot distance in front of the wall's centre plane, m, drawn
    uniformly per episode from this range (session 28: the last passable state of a lost flight
    was a median 0.78 m out, 16 of 19 beyond 0.5 m)"""
    self_reset_uses: int = 2
    """with ``self_reset_prob``: times a pool state is flown again at most (a restored flight that
    fails once more puts its state back until then)"""
    self_reset_from: str = "distance"
    """with ``self_reset_prob``, which state of a failed flight is pooled: "distance", the one at
    ``self_reset_m``; "last-pass", the last one from which the CEM teacher's (re-)plan scored a pass
    (the point of loss of scripts/failure_anatomy.py; flights it never found a pass for leave none;
    needs ``teacher_cem``; ``self_reset_m`` is not used)"""
    tilt_weights: tuple[float, ...] | None = None
    """weights of the six bank-angle bins (0-15 ... 75-90 deg) in the episodes' task draw
    (GapVecEnv.set_tilt_weights); None: the gap set's distribution as is"""
    init_from: str | None = None
    """a distillation checkpoint (run directory, RUN/snapshots/iter_NN.pt or an averaged .pt) or an
    exported pixel policy (.onnx) whose student (weights and norm statistics) starts this run instead of a fresh network,
    e.g. to re-distil the shipped student from a better teacher; its architecture must match.
    Ignored on resume (the run's own checkpoint holds the student)"""
    grow: bool = False
    """with ``init_from``: a source narrower than this run's network (``channels``, ``feature_dim``,
    ``hidden``; the same head) is grown to it with its function kept (random weights into the new
    units, zero out of them: training.student.grow_student) instead of refused"""

    def label_weight(self, xg: np.ndarray) -> np.ndarray:
        """Loss weight [N] of samples whose vehicle is at ``xg`` (m along the wall normal, < 0 in front)."""
        if self.near_gap_weight <= 0:
            return np.ones(len(xg), np.float32)
        d = np.maximum(-np.asarray(xg, dtype=np.float64), 0.0)
        return (1.0 + self.near_gap_weight * np.exp(-d / self.near_gap_scale_m)).astype(np.float32)
    teacher_lookahead: int = 0
    """> 1: near the wall (``lookahead_near_m``) the labels come from a one-step lookahead search around
    the teacher with this many candidate actions (training.lookahead: 77.7% -> 89% of `hard` for the
    shipped point teacher); 0: the teacher's own action everywhere. Not with noise"""
    teacher_cem: int = 0
    """> 2: every label comes from the CEM-MPC around the teacher (training.sequence_cem) with this many
    offset sequences per episode and round: planned at an episode's start, re-planned every
    ``cem_replan_every`` steps from the state the student flew into. Not with ``teacher_lookahead``
    or ``teacher_sees_noise``: with noise it plans on the true state, a privileged teacher"""
    cem_replan_every: int = 5
    """with ``teacher_cem``: control steps between re-plans"""
    cem_knots: int = 16
    """with ``teacher_cem``: offset values per plan, each held ``cem_knot_steps`` control steps (1 x 80
    passes as often as 16 x 5 and its plans are far more a function of the state: session 23)"""
    cem_knot_steps: int = 5
    cem_rounds: int = 8
    """with ``teacher_cem``: CEM rounds of an episode's first plan (128 sequences x 12 rounds, 3 per re-plan,
    passed 94.7% of 300 seed-1 `hard` episodes against 92-93% at 64 x 8 / 2: session 21)"""
    cem_replan_rounds: int = 2
    """with ``teacher_cem``: CEM rounds of each re-plan, started from the rest of the last plan"""
    cem_stop_clearance_m: float = CEMConfig.stop_clearance_m
    """with ``teacher_cem``: a (re-)plan is done once its best flight passes with this clearance (m), at
    most 2 cm, where the search's score saturates (there a search ends on a flight with 2 cm or when its
    rounds run out; session 28: 2.1x the rounds of 1 cm, offsets 1.7x larger, the same passes)"""
    cem_mirror: str = ""
    """with ``teacher_cem``: "start", where an episode's first plan finds no pass, the CEM plans it afresh
    around the teacher's mirror image (it banks the other way near 90 deg) and labels from that side
    if it passes; "stuck", the same wherever a (re-)plan finds no pass (training.sequence_cem; session
    30: the expert 94.3% -> 97.0% of 300 seed-1 `hard` episodes, the student worse); "roll", the side
    fixed by the task: the mirror image where the gap is mirror-symmetric and rolled by > 0, the teacher
    elsewhere (session 31); "": off"""
    mirror_side: str = ""
    """"positive" / "negative": train in the frame of `gaprt-train mirror-side` (training.mirror_side). The student
    flies each episode as itself or its mirror image, the side latched at the episode's first frame from the gap's
    axis as the wrapped graph does (the mirror image where it is rolled > 0 / < 0); a mirrored episode's samples
    are stored mirrored and labelled by the teacher's mirror image (with teacher_cem: the CEM around it), so the
    student learns one half of the roll range only; `export` writes the student wrapped; "": off"""
    lookahead_near_m: float = 1.5
    """with ``teacher_lookahead``: the search labels the states at most this far in front of the
    wall's centre plane, m (1.5: 89.3%, 3.0: 91.0% of 300 seed-1 `hard` episodes, ~3x the search)"""
    drive_mean: int = 1
    """the student-driven episodes of a DAgger iteration are flown by the mean of the weights of the
    run's last ``drive_mean`` snapshots (:func:`driving_student`), the kind of policy that ships
    (`gaprt-train average`), instead of the latest iterate (1). Training goes on from the iterate.
    Session 18: 8 did not help (docs/teacher-experiments.md)"""
    ema_decay: float = 0.0
    """> 0: keep an exponential moving average of the student's weights, updated after every
    optimizer step with this decay (horizon 1 / (1 - decay) steps; an iteration is at most
    epochs x capacity / (batch x chunk_len) steps, 256 by default, ~241 measured), saved next to each iteration's
    snapshot as ``snapshots/ema_NN.pt`` (export / compare it like one) and in the checkpoint (it
    resumes). It starts at the student's weights when the run starts or resumes without one.
    Training and driving stay with the iterate. 0: off. Session 19: 0.9997 over 34 iterations flew
    within 0.3 points of the uniform mean of the snapshots, not better (docs/teacher-experiments.md)"""
    max_episode_steps: int = 250
    noise: dict = field(default_factory=dict)
    """sensor noise (sim_bridge.env.NoiseConfig fields), e.g. {"depth_m": 0.02, "latency_steps": [0, 2]}"""
    teacher_sees_noise: bool = False
    """with noise: the teacher labels (and drives) from the student's noisy, delayed sensors, not the
    clean ones. For a teacher trained with that noise (`teacher --noise`): its labels are actions
    that can be chosen from what the student sees, where a clean-sensor teacher's are not (under
    20-40 ms of latency they need the present state)"""
    awareness: bool | None = None
    """reward config of the envs (only the logged raw return depends on it; the normalised
    return does not). None: the teacher's own setting, from its metadata"""
    hidden: int = 128
    """GRU hidden size"""
    channels: tuple[int, ...] = (16, 32, 64, 64)
    feature_dim: int = 128
    head: tuple[int, ...] = (128,)
    aux_weight: float = 0.0
    """> 0: the student gains an auxiliary head (GRU output -> the gap's centre and covariance in the
    body frame, :func:`training.student.gap_moments`, from the privileged gap points) and its mean square
    error joins the loss with this weight: a lesson in where the gap is for the encoder and the GRU.
    The targets are the present pose from the clean gap points even when the student's sensors are
    noisy or delayed (like the teacher's labels). The head is not exported (the deployed graph is the same). 0: no head"""
    aux_warmup_epochs: int = 2
    """with ``aux_weight``: epochs of the auxiliary head alone (the student frozen) over the first
    collection, before the two train together. Session 27: a new head's first errors (~0.3) times
    0.02 outweighed the label loss (~0.0004) and one behaviour-cloning epoch took the student from
    86% to 58% of its episodes"""
    seed: int = 0
    out: str = "runs/student"
    torch_threads: int = 2
    teacher_threads: int = 1

    @property
    def iterations(self) -> int:
        """Total iterations: behaviour cloning (iteration 0) plus DAgger."""
        return 1 + self.dagger_iterations

    def beta(self, iteration: int) -> float:
        """Probability that the teacher drives an episode started in ``iteration`` (0 = BC)."""
        if iteration == 0:
            return 1.0
        return max(self.beta_min, self.beta0 * self.beta_decay ** (iteration - 1))

    def steps_per_env(self, samples: int) -> int:
        """Steps per env for a collection of at least ``samples``: a multiple of ``chunk_len``."""
        L = self.chunk_len
        return max(1, math.ceil(samples / (self.num_envs * L))) * L


def gap_label(gaps: str) -> str:
    return Path(gaps).stem if gaps.endswith(".toml") else gaps


# --- envs and teachers ------------------------------------------------------------------------
@dataclass
class Group:
    """Envs on one gap set, labelled by one teacher."""

    label: str
    env: GapVecEnv
    teacher: object  # gaprt.policy.OnnxPolicy (point)
    sl: slice  # this group's rows in the concatenated batch


def load_teacher(path: str, threads: int = 1):
    """The teacher: an ONNX *point* policy through the runtime's OnnxPolicy."""
    from gaprt.policy import OnnxPolicy

    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: no such teacher model (export a PPO run with `gaprt-train export`)")
    pol = OnnxPolicy(path, threads=threads)
    if pol.kind != "point":
        raise ValueError(f"{path}: the teacher must be a point policy, this one is {pol.kind!r}")
    return pol


def make_groups(args: DistillArgs) -> list[Group]:
    if (args.teacher2 is None) != (args.gaps2 is None):
        raise ValueError("--teacher2 and --gaps2 go together")
    specs = [(args.teacher, args.gaps)] + ([(args.teacher2, args.gaps2)] if args.teacher2 else [])
    if args.num_envs < len(specs):
        raise ValueError(f"num_envs {args.num_envs} < {len(specs)} teachers")
    teachers = [load_teacher(t, args.teacher_threads) for t, _ in specs]  # fail before building envs
    aware = args.awareness
    if aware is None:
        aware = bool(teachers[0].meta.get("training", {}).get("awareness_reward", True))
    cfg = EnvConfig(max_episode_steps=args.max_episode_steps, reward=RewardConfig(awareness=aware),
                    noise=NoiseConfig.from_dict(args.noise), informed_reset_prob=0.0)
    sizes = [args.num_envs // len(specs)] * len(specs)
    sizes[0] += args.num_envs - sum(sizes)
    groups, start = [], 0
    for (_, gaps), teacher, n in zip(specs, teachers, sizes):
        env = GapVecEnv(n, gaps, config=cfg, pixels=True)
        env.set_tilt_weights(args.tilt_weights)
        if args.teacher_lookahead > 1:
            from .lookahead import LookaheadConfig, LookaheadTeacher

            if not args.lookahead_near_m > 0:
                raise ValueError(f"--lookahead-near-m must be > 0 m, got {args.lookahead_near_m}")

            teacher = LookaheadTeacher(teacher, env, LookaheadConfig(candidates=args.teacher_lookahead,
                                                                     near_m=args.lookahead_near_m,
                                                                     seed=args.seed + start))
        elif args.teacher_cem > 2:  # (with mirror_side the collector fixes the sides: the roll rule, its rule)
            teacher = SequenceCEMTeacher(teacher, env, CEMConfig(
                population=args.teacher_cem, elites=max(1, args.teacher_cem // 8), sigma=0.05,
                replan_every=args.cem_replan_every, knots=args.cem_knots, knot_steps=args.cem_knot_steps,
                iterations=args.cem_rounds, replan_iterations=args.cem_replan_rounds,
                stop_clearance_m=args.cem_stop_clearance_m, mirror="roll" if args.mirror_side else args.cem_mirror,
                seed=args.seed + start))
        groups.append(Group(gap_label(gaps), env, teacher, slice(start, start + n)))
        start += n
    if len(groups) == 2 and groups[0].label == groups[1].label:
        groups[1].label += "_2"
    return groups


# --- the chunk buffer -------------------------------------------------------------------------
class ChunkBuffer:
    """Ring buffer of training chunks (``chunk_len`` consecutive steps of one env).

    Per chunk: depth [L, H, W] uint16 (mm), mask [L, H, W] uint8, proprio [L, 12], label
    [L, 4] (the teacher's normalised action), weight [L] (the label's loss weight), start [L]
    (episode starts: the GRU state is zeroed before that step), valid [L] (written steps), h0
    [hidden] (the student's GRU state at the chunk's first step, as computed during
    collection), aux [L, 9] (the gap's :func:`~training.student.gap_moments`, the auxiliary
    head's target; NaN where unknown, e.g. in a buffer kept by a run older than the field).
    When full, new chunks overwrite the oldest."""

    ARRAYS = ("depth", "mask", "proprio", "label", "weight", "start", "valid", "h0", "aux")

    def __init__(self, capacity_samples: int, chunk_len: int, hidden: int, path: str | Path | None = None):
        self.L = int(chunk_len)
        self.capacity = max(1, int(capacity_samples) // self.L)  # chunks
        self.path = None if path is None else Path(path)
        self.ptr = 0  # next chunk to write
        self.size = 0  # chunks held
        self.added = 0  # chunks ever reserved
        if self.path is not None:  # sparse files: a disk that fills up later kills the run with SIGBUS
            self.path.mkdir(parents=True, exist_ok=True)
            need = self.capacity * (self.L * self.bytes_per_sample() + 4 * hidden)
            have = sum(f.stat().st_blocks * 512 for f in self.path.glob("*.npy")) + shutil.disk_usage(self.path).free
            if need > have:
                raise OSError(f"{self.path}: the buffer needs {need / 2**30:.1f} GiB of disk, {have / 2**30:.1f} GiB "
                              f"are free: lower --capacity or pass --buffer-in-ram")
        for name, (shape, dtype) in self._layout(hidden).items():
            if self.path is None:  # zeros: pages are only touched when written
                arr = np.zeros(shape, dtype)
            else:  # a memory-mapped .npy file; a new (sparse) file reads as zeros
                arr = np.lib.format.open_memmap(self.path / f"{name}.npy", mode="w+", dtype=dtype, shape=shape)
            setattr(self, name, arr)
        self.weight[:] = 1.0
        self.aux[:] = np.nan

    def _layout(self, hidden: int) -> dict:
        C, L = self.capacity, self.L
        _, H, W = IMAGE_SHAPE
        return {"depth": ((C, L, H, W), np.uint16), "mask": ((C, L, H, W), np.uint8),
                "proprio": ((C, L, PROPRIO_DIM), np.float32), "label": ((C, L, ACTION_DIM), np.float32),
                "weight": ((C, L), np.float32), "start": ((C, L), bool), "valid": ((C, L), bool),
                "h0": ((C, hidden), np.float32), "aux": ((C, L, GAP_MOMENT_DIM), np.float32)}

    def state_dict(self) -> dict:
        """The ring's position (its contents are the arrays, on disk with ``path``)."""
        return {"capacity": self.capacity, "chunk_len": self.L, "ptr": self.ptr, "size": self.size,
                "added": self.added}

    def flush(self) -> None:
        """Write a disk-backed buffer's changed pages out (before a checkpoint names its state)."""
        if self.path is not None:
            for name in self.ARRAYS:
                arr = getattr(self, name)
                if isinstance(arr, np.memmap):
                    arr.flush()

    @classmethod
    def reopen(cls, path: str | Path, state: dict, hidden: int, add_aux_file: bool = True) -> "ChunkBuffer":
        """The disk-backed buffer at ``path`` as a checkpoint's :meth:`state_dict` left it.

        Chunks written after that checkpoint (a run killed during its next collection) lie in the
        slots the resumed collection reserves first (with the same --steps-per-iter: all of them),
        so they are overwritten before training reads them; every step marked valid was written
        whole, so what training reads is never half a sample either way. A buffer kept before the
        gap moments were (no ``aux.npy``) has them unknown (NaN): in a new ``aux.npy`` beside the
        others (``add_aux_file``; 36 bytes per sample), else in RAM and nothing is written.
        Raises ``FileNotFoundError`` / ``ValueError`` for other missing or mismatched files."""
        buf = cls.__new__(cls)
        buf.L, buf.capacity, buf.path = int(state["chunk_len"]), int(state["capacity"]), Path(path)
        for name, (shape, dtype) in buf._layout(hidden).items():
            f = buf.path / f"{name}.npy"
            if name == "aux" and not f.exists():  # kept by a run older than the field: targets unknown
                arr = np.lib.format.open_memmap(f, mode="w+", dtype=dtype, shape=shape) if add_aux_file \
                    else np.empty(shape, dtype)
                arr[:] = np.nan
                setattr(buf, name, arr)
                continue
            if not f.exists():
                raise FileNotFoundError(f"{f}: missing from the kept buffer")
            arr = np.lib.format.open_memmap(f, mode="r+")
            if arr.shape != shape or arr.dtype != np.dtype(dtype):
                raise ValueError(f"{f}: {arr.shape} {arr.dtype}, the checkpoint's buffer is {shape} {np.dtype(dtype)}")
            setattr(buf, name, arr)
        buf.ptr, buf.size, buf.added = int(state["ptr"]), int(state["size"]), int(state["added"])
        return buf

    @property
    def samples(self) -> int:
        return int(self.valid[:self.size].sum())

    @staticmethod
    def bytes_per_sample() -> int:
        _, H, W = IMAGE_SHAPE
        return H * W * (2 + 1) + 4 * (PROPRIO_DIM + ACTION_DIM + 1 + GAP_MOMENT_DIM) + 2

    def check_fits(self, n: int) -> None:
        if n > self.capacity:
            raise ValueError(f"one collection needs {n} chunks of {self.L} steps, the buffer holds "
                             f"{self.capacity}: raise the capacity to >= {n * self.L} samples")

    def reserve(self, n: int) -> np.ndarray:
        """Claim the next ``n`` chunks (dropping the oldest when full); they start empty."""
        self.check_fits(n)
        slots = (self.ptr + np.arange(n)) % self.capacity
        self.ptr = int((self.ptr + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)
        self.added += n
        self.valid[slots] = False
        self.start[slots] = False
        self.h0[slots] = 0.0
        self.aux[slots] = np.nan
        return slots

    def write(self, slots: np.ndarray, j: int, image: np.ndarray, proprio: np.ndarray, label: np.ndarray,
              start: np.ndarray, weight: np.ndarray | None = None, aux: np.ndarray | None = None) -> None:
        """Write step ``j`` of the chunks ``slots`` (one per env): image [n, 2, H, W] float (depth m),
        ``weight`` [n] the labels' loss weights (default 1), ``aux`` [n, 9] the gap moments (default unknown)."""
        self.depth[slots, j] = np.rint(image[:, 0] * (1.0 / CAMERA.depth_scale_m)).astype(np.uint16)
        self.mask[slots, j] = image[:, 1] > 0.5
        self.proprio[slots, j] = proprio
        self.label[slots, j] = label
        self.weight[slots, j] = 1.0 if weight is None else weight
        self.start[slots, j] = start
        self.aux[slots, j] = np.nan if aux is None else aux
        self.valid[slots, j] = True

    def add(self, image, proprio, label, start, valid=None, h0=None, aux=None) -> np.ndarray:
        """Append whole chunks: image [n, L, 2, H, W], proprio [n, L, 12], label [n, L, 4],
        start [n, L] (and optional valid [n, L], h0 [n, hidden], aux [n, L, 9]). Returns their slots."""
        n = len(image)
        slots = self.reserve(n)
        for j in range(self.L):
            self.write(slots, j, image[:, j], proprio[:, j], label[:, j], start[:, j],
                       aux=None if aux is None else aux[:, j])
        if valid is not None:
            self.valid[slots] = valid
        if h0 is not None:
            self.h0[slots] = h0
        return slots

    def get(self, idx: np.ndarray) -> dict:
        """Torch tensors of the chunks ``idx``: image [B, L, 2, H, W] float32 (depth m, mask),
        proprio, label, weight, start, valid, h0 [1, B, hidden], aux [B, L, 9] (NaN: unknown)."""
        idx = np.sort(np.asarray(idx))  # sequential reads
        n, (C, H, W) = len(idx), IMAGE_SHAPE
        # built channels-last ([..., H, W, C] in memory), the layout the student's CNN trains fastest in
        hwc = torch.empty((n, self.L, H, W, C), dtype=torch.float32)
        torch.mul(torch.from_numpy(self.depth[idx]), CAMERA.depth_scale_m, out=hwc[..., 0])
        hwc[..., 1] = torch.from_numpy(self.mask[idx])
        image = hwc.permute(0, 1, 4, 2, 3)  # [n, L, C, H, W] view
        return {"image": image, "proprio": torch.from_numpy(self.proprio[idx]),
                "label": torch.from_numpy(self.label[idx]), "weight": torch.from_numpy(self.weight[idx]),
                "start": torch.from_numpy(self.start[idx]),
                "valid": torch.from_numpy(self.valid[idx]), "h0": torch.from_numpy(self.h0[idx]).unsqueeze(0),
                "aux": torch.from_numpy(self.aux[idx])}

    def held(self) -> np.ndarray:
        """Indices of the chunks that hold at least one sample."""
        return np.flatnonzero(self.valid[:self.size].any(axis=1))


# --- collection -------------------------------------------------------------------------------
class Collector:
    """Steps the envs with the teacher / student mixture, labels every state with the teacher,
    and writes chunks into the buffer. The student's GRU state and who drives each env
    persist across calls (the envs keep running between iterations)."""

    def __init__(self, groups: list[Group], hidden: int, rng: np.random.Generator,
                 label_weight: Callable[[np.ndarray], np.ndarray] | None = None, teacher_sees_noise: bool = False,
                 fail_weight: float = 1.0, self_reset_prob: float = 0.0,
                 self_reset_m: tuple[float, float] = (0.5, 1.5), self_reset_uses: int = 2,
                 self_reset_from: str = "distance", hopeless_weight: float = 1.0, mirror_side: str = ""):
        self.groups = groups
        self.mirror_side = mirror_side  # DistillArgs.mirror_side
        if mirror_side:
            from .mirror_side import MIRROR_SIDES, GapAxis

            if mirror_side not in MIRROR_SIDES:
                raise ValueError(f"mirror_side must be one of {MIRROR_SIDES}, got {mirror_side!r}")
            from .lookahead import LookaheadTeacher

            if self_reset_prob > 0 or any(isinstance(g.teacher, LookaheadTeacher) for g in groups):
                raise ValueError("mirror_side goes with a point or CEM teacher and no self_reset")
            self.axis = GapAxis()
            n = sum(g.env.num_envs for g in groups)
            self.side = np.zeros(n, bool)  # flying the mirror image
            self.latched = np.zeros(n, bool)
            for g in groups:  # a CEM teacher plans each episode on the side the collector fixed
                if isinstance(g.teacher, SequenceCEMTeacher):
                    if g.teacher.search.cfg.mirror != "roll":
                        raise ValueError("with mirror_side a CEM teacher needs mirror='roll' (its sides come from here)")
                    g.teacher.search.side_rule = lambda env, idx, sl=g.sl: self.side[sl][idx]
        self.fail_weight = float(fail_weight)  # DistillArgs.fail_weight
        self.hopeless_weight = float(hopeless_weight)  # DistillArgs.hopeless_weight
        if self.hopeless_weight != 1.0 and not all(hasattr(g.teacher, "plan_passes") for g in groups):
            raise ValueError("hopeless_weight needs a CEM teacher (teacher_cem), whose plans score passes")
        self.sr_prob, self.sr_m, self.sr_uses = float(self_reset_prob), tuple(self_reset_m), int(self_reset_uses)
        if self_reset_from not in ("distance", "last-pass"):
            raise ValueError(f"self_reset_from must be 'distance' or 'last-pass', got {self_reset_from!r}")
        if self.sr_prob > 0 and self_reset_from == "last-pass" and not all(
                hasattr(g.teacher, "passing_plans") for g in groups):
            raise ValueError("the self-reset from the last pass needs a CEM teacher (teacher_cem), whose plans score passes")
        self.sr_last_pass = self_reset_from == "last-pass"
        # DistillArgs.self_reset_*: the pool, and per env its snapshot (a PoolEntry or None) and whether
        # its episode came from the pool; None: off (and the rng draws exactly what it drew without)
        self.pool = (StatePool(len(groups), 4 * max(g.env.num_envs for g in groups))
                     if self.sr_prob > 0 else None)
        self.collections = 0  # collect() calls so far: a pool entry is flown only by a later one
        # the pool's draws from a stream of their own: the drivers' draws stay those of a run without
        self.sr_rng = np.random.Generator(rng.bit_generator.jumped()) if self.pool is not None else None
        self.teacher_suffix = "" if teacher_sees_noise else "_clean"  # which observation the teacher reads
        self.label_weight = label_weight  # x^g [N] (m) -> loss weight [N]; None: 1
        self.N = sum(g.env.num_envs for g in groups)
        self.rng = rng
        self.h = torch.zeros(1, self.N, hidden)
        self.start = np.ones(self.N, bool)  # the next step is the first of an episode
        self.student_drives = np.zeros(self.N, bool)
        self.group_of = np.concatenate([np.full(g.env.num_envs, i) for i, g in enumerate(groups)])
        self.render = [0.0, 0]  # seconds, frames
        for g in groups:
            self._time_render(g.env)
        self.obs = None
        self.ep_t0 = np.zeros(self.N, np.int64)  # the step of this collection its episode started at
        if self.pool is not None:
            self.snap: list = [None] * self.N
            self.restored = np.zeros(self.N, bool)
            self.want = np.zeros(self.N, bool)  # put back into a pool state at the next chunk boundary
            self.snap_at = np.zeros(self.N)
            self._clear_snapshots(np.ones(self.N, bool))

    def _clear_snapshots(self, mask: np.ndarray) -> None:
        """Forget envs ``mask``'s snapshots (their episodes ended) and draw the next ones' distances."""
        for e in np.flatnonzero(mask):
            self.snap[e] = None
        self.restored[mask] = False
        self.snap_at[mask] = self.sr_rng.uniform(*self.sr_m, int(mask.sum()))

    def _take_snapshots(self) -> None:
        """Snapshot the student-driven envs that came within their distance of the wall, or (last-pass)
        whose teacher's plan made at this step passes (the newer snapshot replaces the older; a
        restored flight's keeps its uses)."""
        if self.sr_last_pass:
            due = self.student_drives & np.concatenate([g.teacher.passing_plans() for g in self.groups])
        else:
            has = np.array([s is not None for s in self.snap])
            due = self.student_drives & ~has & (self._xg() >= -self.snap_at)
        for g in self.groups:
            loc = np.flatnonzero(due[g.sl])
            if not len(loc):
                continue
            state = g.env.snapshot(loc)
            for r, e in enumerate(g.sl.start + loc):
                old = self.snap[e]
                self.snap[e] = PoolEntry({k: v[r].copy() for k, v in state.items()}, self.h[0, e].numpy().copy(),
                                         made=-1, uses=0 if old is None else old.uses)

    def _pool_failures(self, failed: np.ndarray) -> None:
        """Add the snapshots of the failed envs ``failed`` to the pool (a restored one while it has uses left)."""
        for e in np.flatnonzero(failed):
            entry = self.snap[e]
            if entry is None or (self.restored[e] and entry.uses >= self.sr_uses):
                continue
            entry.made = self.collections
            self.pool.add(int(self.group_of[e]), entry)

    def _restore(self, t: int) -> int:
        """Put the envs that want it into pool states; returns how many were."""
        n = 0
        for i, g in enumerate(self.groups):
            loc = np.flatnonzero(self.want[g.sl])
            got = self.pool.take(i, len(loc), self.collections, self.sr_rng) if len(loc) else []
            if not got:
                continue
            loc = loc[:len(got)]
            state, h = stack_states(got)
            fresh = g.env.restore(loc, state)
            for key, v in fresh.items():
                self.obs[i][key][loc] = v
            glob = g.sl.start + loc
            self.h[0, torch.from_numpy(glob)] = torch.from_numpy(h)
            self.start[glob] = False  # the GRU state goes on (the chunk's h0), not zeroed
            self.student_drives[glob] = True
            self.restored[glob] = True
            self.ep_t0[glob] = t
            for e, entry in zip(glob, got):
                entry.uses += 1
                self.snap[e] = entry
            forget = getattr(g.teacher, "forget", None)  # a planning teacher plans the restored envs afresh
            if forget is not None:
                mask = np.zeros(g.env.num_envs, bool)
                mask[loc] = True
                forget(mask)
            n += len(loc)
        self.want[:] = False
        return n

    def _weight_failed(self, buffer: "ChunkBuffer", slots: np.ndarray, failed: np.ndarray, t: int) -> None:
        """Multiply the weights of the failed envs' episodes (their steps of this collection up to ``t``)."""
        L = buffer.L
        for e in np.flatnonzero(failed):
            ts = np.arange(self.ep_t0[e], t + 1)
            rows, cols = slots[ts // L, e], ts % L
            buffer.weight[rows, cols] = buffer.weight[rows, cols] * self.fail_weight

    def _time_render(self, env: GapVecEnv) -> None:
        orig, acc = env.render, self.render

        def timed(idx=None):
            t = time.perf_counter()
            img = orig(idx)
            acc[0] += time.perf_counter() - t
            acc[1] += len(img)
            return img

        env.render = timed  # the env calls self.render(...) for its observations

    def reset(self, seed: int, beta: float) -> None:
        self.obs = [g.env.reset(seed=seed + 7919 * i)[0] for i, g in enumerate(self.groups)]
        self.start[:] = True
        self.h.zero_()
        self.student_drives[:] = self.rng.random(self.N) >= beta
        self.ep_t0[:] = 0
        if self.pool is not None:
            self._clear_snapshots(np.ones(self.N, bool))
            self.want[:] = False

    def _xg(self) -> np.ndarray:
        """[N] every env's distance along its wall normal now (m, < 0 in front)."""
        return np.concatenate([g.env.xg for g in self.groups])

    def _cat(self, key: str) -> np.ndarray:
        return self.obs[0][key] if len(self.obs) == 1 else np.concatenate([o[key] for o in self.obs])

    def _teacher_actions(self) -> np.ndarray:
        """The teacher's actions [N, 4] (env frame). It labels (and drives) from the clean sensors when the
        student's are noisy, unless it was trained for the noise (teacher_sees_noise). With mirror_side, a
        point teacher is asked about the mirrored rows' reflected observation (its mirror image; a CEM
        teacher plans around it itself)."""
        sfx, out = self.teacher_suffix, []
        for g, o in zip(self.groups, self.obs):
            o = {"gap_points": o.get("gap_points" + sfx, o["gap_points"]), "proprio": o.get("proprio" + sfx, o["proprio"])}
            if self.mirror_side and not isinstance(g.teacher, SequenceCEMTeacher):
                out.append(act_mirrored(lambda x, t=g.teacher: t(x)[0], o["gap_points"], o["proprio"], self.side[g.sl]))
            else:
                out.append(np.asarray(g.teacher(o)[0]))
        return np.concatenate(out)

    def _latch_sides(self, image: np.ndarray) -> None:
        """Fix the sides from this step's frames ``image`` [N, 2, H, W] (env frame), as the mirror-side graph
        does (training.mirror_side.latch): an episode starts unlatched, flying the student's own side, and
        latches at its first frame showing MIN_PIXELS of the gap (the simulator's start states show 30-100).
        A CEM teacher re-plans an episode latched after its first step on its new side."""
        from .mirror_side import MIN_PIXELS, latch

        self.latched[self.start] = False
        self.side[self.start] = False
        todo = np.flatnonzero(~self.latched)
        if not len(todo):
            return
        with torch.no_grad():
            angle, n = self.axis(torch.from_numpy(image[todo]))
            side, latched = latch(angle, n, torch.from_numpy(self.side[todo]).float(), torch.zeros(len(todo)),
                                  self.mirror_side, MIN_PIXELS)
        side, latched = side.numpy() > 0.5, latched.numpy() > 0.5
        late = np.zeros(self.N, bool)  # latched on the mirror image after the first step: planned on the other side
        late[todo[latched & side & ~self.start[todo]]] = True
        self.side[todo], self.latched[todo] = side, latched
        for g in self.groups if late.any() else ():
            if isinstance(g.teacher, SequenceCEMTeacher) and late[g.sl].any():
                g.teacher.forget(late[g.sl])

    @torch.no_grad()
    def collect(self, student: PixelPolicy, buffer: ChunkBuffer, steps_per_env: int, beta: float) -> dict:
        """Run ``steps_per_env`` (a multiple of ``buffer.L``) steps of every env, drivers drawn with
        probability ``beta`` of the teacher at each episode start. Returns statistics."""
        L, N = buffer.L, self.N
        if steps_per_env % L:
            raise ValueError(f"steps_per_env {steps_per_env} is not a multiple of chunk_len {L}")
        if self.obs is None:
            raise RuntimeError("Collector.reset() first")
        student.eval()
        slots = buffer.reserve(N * steps_per_env // L).reshape(-1, N)  # [chunks per env, N]
        ep = {"outcome": [], "nret": [], "student": [], "group": [], "restored": []}
        self.ep_t0[:] = 0  # episodes in flight started, as far as this collection's samples go, at its start
        n_restored = 0
        se_all = se_student = 0.0
        n_student = 0
        t_teacher = t_student = 0.0
        render0 = tuple(self.render)
        t0 = time.perf_counter()
        for t in range(steps_per_env):
            k, j = divmod(t, L)
            if self.start.any():
                self.h[:, torch.from_numpy(self.start)] = 0.0
            if self.pool is not None:
                if j == 0 and self.want.any():
                    n_restored += self._restore(t)
                if not self.sr_last_pass:
                    self._take_snapshots()
            if j == 0:
                buffer.h0[slots[k]] = self.h[0].numpy()
            image, proprio = self._cat("image"), self._cat("proprio")
            if self.mirror_side:  # the student's frame: mirrored rows mirrored (copies: _cat may hand out the env's)
                self._latch_sides(image)
                f = self.side
                image, proprio = image.copy(), proprio.copy()
                image[f], proprio[f] = image[f][..., ::-1], proprio[f] * PROPRIO_SIGN
            ts = time.perf_counter()
            a_s, _, h_next = student.step(torch.from_numpy(image), torch.from_numpy(proprio), self.h)
            a_s = a_s.numpy()
            tt = time.perf_counter()
            a_t = self._teacher_actions()  # the env's frame
            if self.mirror_side:  # the label to the student's frame
                a_t = a_t.copy()
                a_t[self.side] *= ACTION_SIGN
            t_teacher += time.perf_counter() - tt
            t_student += tt - ts
            if self.pool is not None and self.sr_last_pass:  # the teacher has planned this step's states
                self._take_snapshots()
            w = None if self.label_weight is None else self.label_weight(self._xg())
            if self.hopeless_weight != 1.0:
                sure = np.concatenate([g.teacher.plan_passes() for g in self.groups])
                w = (np.ones(N, np.float32) if w is None else w) * np.where(sure, 1.0, self.hopeless_weight).astype(np.float32)
            aux = np.concatenate([gap_moments(o.get("gap_points_clean", o["gap_points"])) for o in self.obs])
            if self.mirror_side:
                aux[self.side] = np.nan  # the env's frame: not the stored image's (aux_weight is refused)
            buffer.write(slots[k], j, image, proprio, a_t, self.start, w, aux)
            se = ((a_s - a_t) ** 2).mean(axis=1)
            se_all += float(se.sum())
            se_student += float(se[self.student_drives].sum())
            n_student += int(self.student_drives.sum())
            act = np.where(self.student_drives[:, None], a_s, a_t)
            if self.mirror_side:
                act[self.side] *= ACTION_SIGN  # to the env's frame
            done = np.zeros(N, bool)
            failed = np.zeros(N, bool)  # student-driven episodes that ended other than through the gap
            for i, g in enumerate(self.groups):
                obs, _, term, trunc, info = g.env.step(act[g.sl])
                self.obs[i] = obs
                d = term | trunc
                done[g.sl] = d
                if d.any():
                    e = info["episode"]
                    ep["outcome"].append(e["outcome"][d])
                    ep["nret"].append(e["normalized_return"][d])
                    ep["student"].append(self.student_drives[g.sl][d])
                    ep["group"].append(np.full(int(d.sum()), i))
                    ep["restored"].append(self.restored[g.sl][d] if self.pool is not None
                                          else np.zeros(int(d.sum()), bool))
                    failed[g.sl] = d & (info["outcome"] != SUCCESS) & self.student_drives[g.sl]
            self.h = h_next
            self.start = done
            if done.any():
                if self.fail_weight != 1.0 and failed.any():
                    self._weight_failed(buffer, slots, failed, t)
                if self.pool is not None:
                    self._pool_failures(failed)
                    self._clear_snapshots(done)
                    self.want[done] = self.sr_rng.random(int(done.sum())) < self.sr_prob
                self.ep_t0[done] = t + 1
                # the next episode's driver
                self.student_drives[done] = self.rng.random(int(done.sum())) >= beta
                if self.pool is not None:  # only an episode the student drives is replaced: beta keeps its meaning
                    self.want &= self.student_drives
        wall = time.perf_counter() - t0
        cat = lambda k, dt: np.concatenate(ep[k]) if ep[k] else np.zeros(0, dt)  # noqa: E731
        frames = self.render[1] - render0[1]
        self.collections += 1
        return {"outcome": cat("outcome", np.int64), "nret": cat("nret", float), "student": cat("student", bool),
                "group": cat("group", np.int64), "restored": cat("restored", bool), "restores": n_restored,
                "pool": len(self.pool) if self.pool is not None else 0, "samples": N * steps_per_env, "wall_s": wall,
                "label_mse": se_all / (N * steps_per_env),
                "label_mse_student": se_student / n_student if n_student else float("nan"),
                "render_s": self.render[0] - render0[0], "frames": frames,
                "teacher_s": t_teacher, "student_s": t_student, "slots": slots.reshape(-1)}


# --- training ---------------------------------------------------------------------------------
def batch_losses(student: PixelPolicy, b: dict, aux: bool = False) -> dict:
    """:func:`~training.student.chunk_losses` of a batch from :meth:`ChunkBuffer.get` (its label
    weights included; the auxiliary term only with ``aux``)."""
    return chunk_losses(student, b["image"], b["proprio"], b["label"], b["start"], b["valid"], b["h0"], b["weight"],
                        b["aux"] if aux else None)


def batch_loss(student: PixelPolicy, b: dict, aux_weight: float = 0.0) -> torch.Tensor:
    """The loss training minimises on a batch: the label loss, plus ``aux_weight`` x the auxiliary
    gap-moment loss (where the student has the head and the batch's targets are known)."""
    return total_loss(batch_losses(student, b, aux=aux_weight > 0), aux_weight)


def total_loss(parts: dict, aux_weight: float) -> torch.Tensor:
    """``parts["label"]`` + ``aux_weight`` x ``parts["aux"]`` (the label loss alone without an auxiliary term)."""
    return parts["label"] if parts["aux"] is None else parts["label"] + aux_weight * parts["aux"]


def train_on_buffer(student: PixelPolicy, opt: torch.optim.Optimizer, buffer: ChunkBuffer, epochs: int,
                    batch: int, rng: np.random.Generator, max_grad_norm: float = 1.0,
                    ema: WeightEMA | None = None, chunks: np.ndarray | None = None, aux_weight: float = 0.0) -> dict:
    """``epochs`` passes over the buffer's chunks (or only its slots ``chunks``) in random batches of
    ``batch`` chunks, minimising :func:`batch_loss` (``aux_weight``: its auxiliary term's weight);
    ``ema``, if given, is updated after every optimizer step. "loss" / "aux_loss": the last
    epoch's mean label / auxiliary loss (NaN without one)."""
    student.train()
    held = buffer.held() if chunks is None else np.asarray(chunks)
    losses, aux_losses, samples = [], [], 0
    t0 = time.perf_counter()
    for _ in range(epochs):
        perm = rng.permutation(held)
        losses, aux_losses = [], []
        for i in range(0, len(perm), batch):
            b = buffer.get(perm[i:i + batch])
            parts = batch_losses(student, b, aux=aux_weight > 0)
            loss = total_loss(parts, aux_weight)
            if parts["aux"] is not None:
                aux_losses.append(parts["aux"].item())
            if not loss.requires_grad:  # nothing to learn here (the head alone, and no known target in the batch)
                continue
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(student.parameters(), max_grad_norm)
            opt.step()
            if ema is not None:
                ema.update(student)
            losses.append(parts["label"].item())
            samples += int(b["valid"].sum())
    wall = time.perf_counter() - t0
    student.eval()
    return {"loss": float(np.mean(losses)) if losses else float("nan"),
            "aux_loss": float(np.mean(aux_losses)) if aux_losses else float("nan"), "samples": samples, "wall_s": wall,
            "samples_per_s": samples / max(wall, 1e-9)}


def train_aux_head(student: PixelPolicy, buffer: ChunkBuffer, epochs: int, batch: int, rng: np.random.Generator,
                   lr: float = 1e-3, max_grad_norm: float = 1.0, chunks: np.ndarray | None = None,
                   opt: torch.optim.Optimizer | None = None) -> dict:
    """Fit only the student's auxiliary head (``opt``, or a new Adam at ``lr``, over the head's
    parameters) for ``epochs`` passes, the rest of the network frozen and left exactly as it was (a
    probe of what its GRU state holds, or a new head's warm-up before it trains the network).
    Returns :func:`train_on_buffer`'s statistics."""
    if student.aux_head is None:
        raise ValueError("the student has no auxiliary head to train")
    held = buffer.held() if chunks is None else np.asarray(chunks)
    chunks = held[(buffer.valid[held] & np.isfinite(buffer.aux[held]).all(-1)).any(axis=1)]  # those with a target
    was = {n: p.requires_grad for n, p in student.named_parameters()}
    try:
        for n, p in student.named_parameters():
            p.requires_grad_(n.startswith("aux_head."))
        opt = torch.optim.Adam(student.aux_head.parameters(), lr=lr) if opt is None else opt
        return train_on_buffer(student, opt, buffer, epochs, batch, rng, max_grad_norm, chunks=chunks, aux_weight=1.0)
    finally:
        for n, p in student.named_parameters():
            p.requires_grad_(was[n])


@torch.no_grad()
def buffer_losses(student: PixelPolicy, buffer: ChunkBuffer, batch: int = 16, chunks: np.ndarray | None = None) -> dict:
    """Losses over the whole buffer (or only its slots ``chunks``), without training: "label", the mean
    over every valid sample with the samples' label weights (the loss training minimises); "aux", the
    auxiliary head's mean square error over the samples whose gap moments are known (NaN without a
    head or targets)."""
    student.eval()
    held = buffer.held() if chunks is None else np.asarray(chunks)
    tot, n, aux_tot, aux_n = 0.0, 0.0, 0.0, 0
    for i in range(0, len(held), batch):
        b = buffer.get(held[i:i + batch])
        w = float((b["valid"] * b["weight"]).sum())  # the label loss is the weighted mean over this
        parts = batch_losses(student, b, aux=student.aux_head is not None)
        tot += parts["label"].item() * w
        n += w
        if parts["aux"] is not None:
            k = int((b["valid"].bool() & torch.isfinite(b["aux"]).all(-1)).sum())  # the aux loss's mean is over this
            aux_tot += parts["aux"].item() * k
            aux_n += k
    return {"label": tot / max(n, 1e-9), "aux": aux_tot / aux_n if aux_n else float("nan")}


def buffer_loss(student: PixelPolicy, buffer: ChunkBuffer, batch: int = 16, chunks: np.ndarray | None = None) -> float:
    """The label loss of :func:`buffer_losses`."""
    return buffer_losses(student, buffer, batch, chunks)["label"]


# --- checkpoints ------------------------------------------------------------------------------
def make_student(args: DistillArgs | dict) -> PixelPolicy:
    """A fresh student of the run's architecture (with the auxiliary head where ``aux_weight`` > 0)."""
    a = asdict(args) if isinstance(args, DistillArgs) else args
    return PixelPolicy(a["hidden"], tuple(a["channels"]), a["feature_dim"], tuple(a["head"]),
                       init_action=torch.tensor(HOVER_ACTION, dtype=torch.float32),
                       aux_dim=GAP_MOMENT_DIM if float(a.get("aux_weight") or 0.0) > 0 else 0)


def load_student_weights(student: PixelPolicy, state: dict) -> None:
    """Load ``state`` into ``student`` where only the auxiliary head may differ: a student without one
    (an ONNX file, an older run) starts a run with one with the head fresh, and a run without one
    takes a student with one less its head. Any other missing or unexpected key raises ``RuntimeError``."""
    missing, unexpected = student.load_state_dict(state, strict=False)
    bad = [k for k in (*missing, *unexpected) if not k.startswith("aux_head.")]
    if bad:
        raise RuntimeError(f"the student's weights do not fit this network: {', '.join(bad[:6])}")


def save_checkpoint(path: Path, student, opt, args: DistillArgs, iteration: int, counters: dict,
                    teachers: list[dict], init_from: dict | None = None, ema: WeightEMA | None = None,
                    buffer_state: dict | None = None) -> None:
    """Write the resumable checkpoint ``path`` and, next to it, ``snapshots/iter_NN.pt`` (the
    same without the optimizer): the student changes from one DAgger iteration to the next by
    more than it improves, so every iteration is kept for evaluation and export. ``init_from``:
    the lineage of the student this run started from (:func:`init_student`), kept in both. With
    ``ema``, also ``snapshots/ema_NN.pt`` (the same with the averaged weights as ``student``) and the
    EMA's state in the checkpoint; ``buffer_state``: a kept buffer's ring position, in the checkpoint."""
    state = {"student": student.state_dict(), "args": asdict(args), "iteration": iteration,
             "teachers": teachers, **counters, **({"init_from": init_from} if init_from else {})}
    snap = path.parent / "snapshots" / f"iter_{iteration:02d}.pt"
    snap.parent.mkdir(exist_ok=True)
    targets = [(snap, {}), (path, {"opt": opt.state_dict()})]
    if buffer_state is not None:
        targets[1][1]["buffer"] = buffer_state
    if ema is not None:
        targets[1][1]["ema"] = ema.state_dict()
        targets.insert(1, (snap.with_name(f"ema_{iteration:02d}.pt"),
                           {"student": ema.module_state(student), "ema_decay": ema.decay, "ema_updates": ema.updates}))
    for target, extra in targets:
        tmp = target.with_suffix(".tmp")
        torch.save({**state, **extra}, tmp)
        os.replace(tmp, target)  # never leave a half-written checkpoint


def driving_student(student: PixelPolicy, run_dir: str | Path, iteration: int, k: int) -> PixelPolicy:
    """The network that flies the student-driven episodes of the iteration after ``iteration`` done
    (0: behaviour cloning; the run's snapshots ``iter_01`` ... ``iter_NN``, NN = ``iteration``, are on disk).

    ``k`` <= 1, or fewer than two snapshots yet: ``student`` itself. Otherwise a copy whose weights
    and norm statistics are the mean of the last ``k`` of those snapshots, the kind of policy that
    ships (single iterates fly 64-73% of `hard` where the mean of eight passes 81.5%, session 18)."""
    if k <= 1:
        return student
    files = snapshot_files(run_dir, first=max(1, iteration - k + 1), last=iteration)
    if len(files) < 2:
        return student
    driver = copy.deepcopy(student)
    driver.load_state_dict(average_checkpoints(files)["student"])
    driver.eval()
    return driver


def load_student(run_dir: str | Path) -> tuple[PixelPolicy, dict]:
    """The student of a distillation run's checkpoint, with the checkpoint."""
    ck = torch.load(checkpoint_file(run_dir), weights_only=False, map_location="cpu")
    student = make_student(ck["args"])
    student.load_state_dict(ck["student"])
    student.eval()
    return student, ck


ARCH_FIELDS = ("hidden", "channels", "feature_dim", "head")


def student_arch(student: PixelPolicy) -> dict:
    """The :data:`ARCH_FIELDS` of a student network, read from its layers."""
    return {"hidden": student.hidden,
            "channels": tuple(int(c.out_channels) for c in student.encoder.conv if isinstance(c, torch.nn.Conv2d)),
            "feature_dim": student.encoder.out_dim,
            "head": tuple(int(m.out_features) for m in student.head if isinstance(m, torch.nn.Linear))[:-1]}


def init_student(student: PixelPolicy, args: DistillArgs) -> dict:
    """Load ``args.init_from``'s student into ``student`` (weights and proprioception norm
    statistics); return its lineage for the new run's checkpoints: the source's path, its
    teachers, iterations, env steps, wall time, the snapshots it averages and its own
    ``init_from``. An ONNX file (``models/pixel.onnx``: run directories stay out of git) gives its
    graph's weights (:func:`training.onnx_import.pixel_student_from_onnx`) and its metadata's
    lineage. With ``args.grow`` a source narrower than ``student`` is first grown to its widths with
    its function kept (:func:`training.student.grow_student`; the lineage says from what). Raises
    ``FileNotFoundError`` / ``ValueError`` for a missing file, a checkpoint that holds no student,
    or a different architecture (one that cannot be grown into this one, with ``grow``)."""
    mine = student_arch(student)
    if is_onnx(args.init_from):
        path = Path(args.init_from)
        if not path.is_file():
            raise FileNotFoundError(f"--init-from {path}: no such file")
        src, tr = pixel_student_from_onnx(path)
        lineage = {"path": str(path), "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
                   "teachers": tr.get("teachers", []), "iterations": int(tr.get("iterations", 0)),
                   "env_steps": int(tr.get("env_steps", 0)), "wall_s": round(float(tr.get("wall_s", 0.0)), 1)}
    else:
        path = checkpoint_file(args.init_from)
        if not path.is_file():
            raise FileNotFoundError(f"--init-from {args.init_from}: no distillation checkpoint there")
        tr = torch.load(path, weights_only=False, map_location="cpu")
        if not isinstance(tr, dict) or "student" not in tr:
            raise ValueError(f"--init-from {path}: not a distillation checkpoint (no student in it)")
        src = make_student(tr["args"])
        load_student_weights(src, tr["student"])
        lineage = {"path": str(path), "teachers": tr.get("teachers", []), "iterations": int(tr["iteration"]),
                   "env_steps": int(tr["env_steps"]), "wall_s": round(float(tr["wall_s"]), 1)}
    theirs = student_arch(src)
    if theirs != mine:
        fits = (theirs["head"] == mine["head"] and len(theirs["channels"]) == len(mine["channels"])
                and all(a <= b for a, b in zip(theirs["channels"], mine["channels"]))
                and theirs["feature_dim"] <= mine["feature_dim"] and theirs["hidden"] <= mine["hidden"])
        if not (args.grow and fits):
            raise ValueError(f"--init-from {path}: its student is {theirs}, this run's is {mine} ("
                             + ("pass --grow to grow it into this one" if fits else
                                ("--grow only widens, with the same head: " if args.grow else "")
                                + f"pass e.g. --hidden {theirs['hidden']} --channels "
                                  f"{' '.join(map(str, theirs['channels']))} --feature-dim {theirs['feature_dim']}") + ")")
        src = grow_student(src, mine["channels"], mine["feature_dim"], mine["hidden"])
        lineage["grown_from"] = {k: list(v) if isinstance(v, tuple) else v for k, v in theirs.items()}
    load_student_weights(student, src.state_dict())
    for k in ("averaged_from", "init_from"):
        if tr.get(k):
            lineage[k] = tr[k]
    side = (tr.get("mirror_side") or {}).get("mirror") if is_onnx(args.init_from) else (tr["args"].get("mirror_side") or None)
    if side:  # a mirror-side source (models/pixel.onnx since session 31): the run gets the student inside
        lineage["mirror_side"] = side
    return lineage


def training_metadata(ck: dict, run_dir: str | Path) -> dict:
    """The ``training`` entry of the exported model's metadata."""
    from .lookahead import LookaheadConfig

    a = ck["args"]
    k = int(a.get("teacher_lookahead") or 0)
    near = float(a.get("lookahead_near_m") or LookaheadConfig().near_m)  # older runs: the default
    cem = int(a.get("teacher_cem") or 0)
    labels = (f"teacher-labelled; from {near:g} m before the wall on, by a {k}-candidate lookahead search "
              "around the teacher" if k > 1 else
              f"teacher-labelled, by a CEM-MPC around the teacher ({cem} offset sequences per round, re-planned "
              f"every {a.get('cem_replan_every')} steps"
              + (f", {a.get('cem_knots')} knot(s) of {a.get('cem_knot_steps')} steps"
                 if (a.get("cem_knots", 16), a.get("cem_knot_steps", 5)) != (16, 5) else "")
              + (f", {a.get('cem_rounds')} rounds per first plan and {a.get('cem_replan_rounds')} per re-plan"
                 if (a.get("cem_rounds", 8), a.get("cem_replan_rounds", 2)) != (8, 2) else "")
              + (f", done at {100 * a['cem_stop_clearance_m']:g} cm of clearance"
                 if a.get("cem_stop_clearance_m", 0.01) != 0.01 else "")
              + ({"start": ", and around its mirror image where an episode's first plan finds no pass",
                  "stuck": ", and around its mirror image where a plan finds no pass",
                  "roll": ", around its mirror image where the gap is mirror-symmetric and rolled by > 0"}.get(a.get("cem_mirror") or "", ""))
              + ")"
              if cem > 2 else "teacher-labelled")
    if a.get("hopeless_weight", 1.0) != 1.0:
        labels += f"; the labels of plans that do not pass weighted x{float(a['hopeless_weight']):g}"
    if float(a.get("fail_weight") or 1.0) != 1.0:
        labels += f"; the samples of failed student flights weighted x{float(a['fail_weight']):g}"
    if float(a.get("self_reset_prob") or 0.0) > 0:
        lo, hi = a["self_reset_m"]
        where = ("from the last state its plans passed from" if a.get("self_reset_from") == "last-pass"
                 else f"from {lo:g}-{hi:g} m before the wall")
        labels += (f"; the student's own informed reset (p {float(a['self_reset_prob']):g}, {where}, "
                   f"each state up to {a['self_reset_uses']} times)")
    if float(a.get("aux_weight") or 0.0) > 0:
        labels += f"; an auxiliary loss on the gap's centre and covariance, weight {float(a['aux_weight']):g}"
    if a.get("mirror_side"):
        from .mirror_side import rolled

        labels += (f"; in the mirror-side frame: the episodes whose gap axis at first sight is rolled "
                   f"{rolled(a['mirror_side'])} flown, stored and labelled mirrored")
    return {"algorithm": f"online distillation: behaviour cloning + DAgger ({labels})",
            "teachers": ck.get("teachers", []),
            "gaps": [a["gaps"]] + ([a["gaps2"]] if a.get("gaps2") else []),
            "iterations": int(ck["iteration"]), "env_steps": int(ck["env_steps"]),
            "samples_trained": int(ck["samples_trained"]), "wall_s": round(float(ck["wall_s"]), 1),
            "seed": a["seed"], "noise": a.get("noise", {}), "run": str(run_dir),
            "args": json.loads(json.dumps(a, default=str)),
            **({"averaged_from": ck["averaged_from"]} if ck.get("averaged_from") else {}),
            **({"ema": {"decay": float(ck["ema_decay"]), "updates": int(ck["ema_updates"])}}
               if "ema_decay" in ck else {}),  # snapshots/ema_NN.pt (--ema-decay)
            **({"init_from": ck["init_from"]} if ck.get("init_from") else {})}


def _teacher_info(groups: list[Group]) -> list[dict]:
    """Per teacher: path, gap set, reward setting, algorithm, env steps and the file's SHA-256
    (a path such as models/point_hard.onnx names a different model once a better one ships)."""
    out = []
    for g in groups:
        tr = g.teacher.meta.get("training", {})
        out.append({"path": g.teacher.path, "gaps": g.label, "awareness_reward": tr.get("awareness_reward"),
                    "algorithm": tr.get("algorithm"), "env_steps": tr.get("env_steps"),
                    "sha256": hashlib.sha256(Path(g.teacher.path).read_bytes()).hexdigest()})
    return out


# --- the loop ---------------------------------------------------------------------------------
def _rate(outc: np.ndarray, code: int) -> float:
    return float(np.mean(outc == code)) if len(outc) else float("nan")


def side_switches(groups: list[Group]) -> int:
    """Episodes the groups' CEM teachers have put on the other side so far (``CEMConfig.mirror``)."""
    return sum(g.teacher.search.switched for g in groups if isinstance(g.teacher, SequenceCEMTeacher))


def distill(args: DistillArgs, log=print, progress: bool = True) -> dict:
    """Run (or resume) distillation. Writes ``out/checkpoint.pt``, ``out/progress.csv``, ``out/args.json``."""
    out = Path(args.out)
    torch.set_num_threads(args.torch_threads)
    torch.manual_seed(args.seed)
    if args.drive_mean < 1:
        raise ValueError(f"--drive-mean must be >= 1 snapshot, got {args.drive_mean}")
    if not 0.0 <= args.ema_decay < 1.0:
        raise ValueError(f"--ema-decay must be in [0, 1), got {args.ema_decay}")
    if not (0 <= args.aux_weight < math.inf and args.aux_warmup_epochs >= 0):
        raise ValueError(f"--aux-weight must be finite and >= 0 (got {args.aux_weight}), --aux-warmup-epochs >= 0 "
                         f"(got {args.aux_warmup_epochs})")
    if args.cem_mirror and not (args.teacher_cem > 2 and args.teacher_lookahead <= 1):
        raise ValueError(f"cem_mirror ({args.cem_mirror!r}) needs a CEM teacher (teacher_cem > 2, no teacher_lookahead)")
    if args.teacher_cem > 2 and args.teacher_sees_noise:
        raise ValueError("teacher_cem plans on the true state: not with teacher_sees_noise")
    if args.cem_mirror:
        for t in (args.teacher, args.teacher2):
            if t and (load_teacher(t).meta.get("training") or {}).get("mirror_side"):
                raise ValueError(f"cem_mirror: {t} already flies its mirror image on the mirror-symmetric gaps, so its "
                                 "mirror image is itself there; give the plain teacher (gaprt-train mirror-side --unwrap)")
    if args.mirror_side and (args.cem_mirror or args.teacher_lookahead > 1 or args.self_reset_prob > 0
                             or args.aux_weight > 0):
        raise ValueError("mirror_side fixes the sides itself: not with cem_mirror, teacher_lookahead, self_reset or "
                         "aux_weight")
    groups = make_groups(args)
    out.mkdir(parents=True, exist_ok=True)  # after every check, so that a refused run leaves nothing
    N, L = args.num_envs, args.chunk_len
    bc_T, it_T = args.steps_per_env(args.bc_steps), args.steps_per_env(args.steps_per_iter)
    buffer_dir = out / "buffer"
    kept = None
    if args.keep_buffer and (out / "checkpoint.pt").exists():
        state = torch.load(out / "checkpoint.pt", weights_only=False, map_location="cpu").get("buffer")
        try:
            if state is None:
                raise FileNotFoundError("the checkpoint names no kept buffer")
            if state["capacity"] != max(1, args.capacity // L) or state["chunk_len"] != L:
                raise ValueError(f"it holds {state['capacity']} chunks of {state['chunk_len']} steps, "
                                 f"--capacity / --chunk-len ask for {max(1, args.capacity // L)} of {L}")
            kept = ChunkBuffer.reopen(buffer_dir, state, args.hidden)
        except (FileNotFoundError, ValueError) as e:
            log(f"the kept buffer is not reopened: {e}")
    buffer = kept if kept is not None else ChunkBuffer(args.capacity, L, args.hidden, buffer_dir if args.keep_buffer else None)
    buffer.check_fits(N * max(bc_T, it_T if args.dagger_iterations else 0) // L)  # fail now, not later

    student = make_student(args)
    opt = torch.optim.Adam(student.parameters(), lr=args.lr)
    ckpt_path = out / "checkpoint.pt"
    start_iter = 0
    counters = {"env_steps": 0, "samples_trained": 0, "wall_s": 0.0}
    init_from = None
    ck: dict = {}
    if ckpt_path.exists():
        ck = torch.load(ckpt_path, weights_only=False, map_location="cpu")
        if "student" not in ck:
            raise ValueError(f"{ckpt_path} is not a distillation checkpoint")
        had = float(ck["args"].get("aux_weight") or 0.0) > 0
        if had != (args.aux_weight > 0):
            raise ValueError(f"{ckpt_path}: the run was started {'with' if had else 'without'} --aux-weight (its student "
                             f"{'has' if had else 'has no'} auxiliary head); resume it "
                             f"{'with one > 0' if had else 'without'}, or start a new run with --init-from {out}")
        was = ck["args"].get("mirror_side") or ""
        if was != args.mirror_side:
            raise ValueError(f"{ckpt_path}: the run was started with --mirror-side {was or '(off)'}; resume it with the "
                             "same (its buffer and student are in that frame)")
        student.load_state_dict(ck["student"])
        opt.load_state_dict(ck["opt"])
        start_iter = int(ck["iteration"])
        counters = {k: ck[k] for k in counters}
        init_from = ck.get("init_from")
        log(f"resumed from {ckpt_path} at iteration {start_iter} ({counters['env_steps']:,} env steps)")
    elif args.init_from:
        init_from = init_student(student, args)
        log(f"student initialised from {init_from['path']} ({init_from['iterations']} iterations, "
            f"{init_from['env_steps']:,} env steps, teachers {[t.get('path') for t in init_from['teachers']]})"
            + (f", grown from {init_from['grown_from']}" if init_from.get("grown_from") else ""))
        if (init_from.get("mirror_side") or "") != args.mirror_side:
            log(f"note: the source flies in the mirror-side frame ({init_from.get('mirror_side') or 'off'}), this run "
                f"trains {'in it (' + args.mirror_side + ')' if args.mirror_side else 'the student plain'}: its "
                "student starts from a policy of another frame" + ("" if args.mirror_side else
                                                                  "; wrap the result with `gaprt-train mirror-side`"))
    (out / "args.json").write_text(json.dumps(asdict(args), indent=2))
    teachers = _teacher_info(groups)
    ema = None
    if args.ema_decay > 0:
        ema = WeightEMA(student, args.ema_decay)
        if "ema" in ck:
            ema.load_state_dict(ck["ema"])
            log(f"EMA of the weights resumed ({ema.updates:,} updates, decay {args.ema_decay:g})")
        else:
            log(f"EMA of the weights starts at the student's (decay {args.ema_decay:g})")

    rng = np.random.default_rng([args.seed, start_iter])
    collector = Collector(groups, args.hidden, rng, label_weight=args.label_weight,
                          teacher_sees_noise=args.teacher_sees_noise, fail_weight=args.fail_weight,
                          self_reset_prob=args.self_reset_prob, self_reset_m=args.self_reset_m,
                          self_reset_uses=args.self_reset_uses, self_reset_from=args.self_reset_from,
                          hopeless_weight=args.hopeless_weight, mirror_side=args.mirror_side)
    collector.reset(args.seed + 1000 * start_iter, args.beta(start_iter))

    csv_path = out / "progress.csv"
    fields_ = ["iteration", "phase", "beta", "env_steps", "buffer_samples", "wall_s", "env_steps_per_s",
               "render_fps", "train_samples_per_s", "episodes", "success_rate", "collision_rate", "timeout_rate",
               "normalized_return", "teacher_episodes", "teacher_success_rate", "teacher_normalized_return",
               "label_mse", "label_mse_student", "train_loss", "collect_s", "render_s", "student_s", "teacher_s",
               "train_s"]
    if len(groups) > 1:
        fields_ += [f"success_rate_{g.label}" for g in groups] + [f"normalized_return_{g.label}" for g in groups]
    if args.aux_weight > 0:  # only then: the columns of older runs' files stay as they were
        fields_ += ["aux_loss"]
    if args.self_reset_prob > 0:
        fields_ += ["restores", "restored_episodes", "restored_success_rate", "pool"]
    if args.cem_mirror:
        fields_ += ["side_switches"]  # episodes the CEM teacher put on its mirror image's side, this iteration
    new_file = not csv_path.exists() or csv_path.stat().st_size == 0
    if not new_file:  # a resumed run keeps its file's columns (options that add some may differ on resume)
        with open(csv_path, newline="") as f:
            fields_ = next(csv.reader(f), fields_)
    csv_f = open(csv_path, "a", newline="")
    writer = csv.DictWriter(csv_f, fieldnames=fields_, extrasaction="ignore")
    if new_file:
        writer.writeheader()

    t_start = time.perf_counter()
    wall_prev = float(counters["wall_s"])
    last: dict = {}
    totals = {"frames": 0, "render_s": 0.0, "samples": 0, "train_s": 0.0, "steps": 0, "collect_s": 0.0}
    if kept is not None:
        log(f"the buffer resumed from {buffer_dir}: {buffer.samples:,} samples")
    elif start_iter and start_iter < args.iterations:
        refill = args.refill_steps if args.refill_steps is not None else args.bc_steps
        T = min(args.steps_per_env(refill), (buffer.capacity // N) * L)
        if T > 0:
            st = collector.collect(driving_student(student, out, start_iter, args.drive_mean), buffer, T,
                                   args.beta(start_iter))
            counters["env_steps"] += st["samples"]
            student.update_norms(torch.from_numpy(buffer.proprio[st["slots"]]))
            log(f"refilled the buffer with {st['samples']:,} samples in {st['wall_s']:.1f} s "
                f"(the buffer was not kept)")
    switched_before = side_switches(groups)
    for it in range(start_iter, args.iterations):
        beta = args.beta(it)
        phase = "bc" if it == 0 else "dagger"
        # ---- collect: drive (teacher with probability beta, else the student), label with the teacher ----
        st = collector.collect(driving_student(student, out, it, args.drive_mean), buffer,
                               bc_T if it == 0 else it_T, beta)
        counters["env_steps"] += st["samples"]
        student.update_norms(torch.from_numpy(buffer.proprio[st["slots"]]))
        if it == 0 and args.aux_weight > 0 and args.aux_warmup_epochs > 0:
            wu = train_aux_head(student, buffer, args.aux_warmup_epochs, args.batch, rng, max_grad_norm=args.max_grad_norm)
            log(f"the auxiliary head alone, {args.aux_warmup_epochs} epoch(s): its loss {wu['aux_loss']:.4f} "
                f"({wu['wall_s']:.0f} s)")
        # ---- train on the aggregated buffer ----
        tr = train_on_buffer(student, opt, buffer, args.bc_epochs if it == 0 else args.epochs, args.batch, rng,
                             args.max_grad_norm, ema, aux_weight=args.aux_weight)
        counters["samples_trained"] += tr["samples"]
        wall = wall_prev + time.perf_counter() - t_start
        counters["wall_s"] = wall
        for k, v in (("frames", st["frames"]), ("render_s", st["render_s"]), ("samples", tr["samples"]),
                     ("train_s", tr["wall_s"]), ("steps", st["samples"]), ("collect_s", st["wall_s"])):
            totals[k] += v
        # ---- log ----
        # the student's success rate is of the episodes it flew from a task's start; restored ones apart
        s, te = st["student"] & ~st["restored"], ~st["student"]
        outc, nret = st["outcome"], st["nret"]
        row = {"iteration": it + 1, "phase": phase, "beta": round(beta, 4), "env_steps": counters["env_steps"],
               "buffer_samples": buffer.samples, "wall_s": round(wall, 1),
               "env_steps_per_s": round(st["samples"] / max(st["wall_s"], 1e-9)),
               "render_fps": round(st["frames"] / max(st["render_s"], 1e-9)),
               "train_samples_per_s": round(tr["samples_per_s"]),
               "episodes": int(s.sum()), "success_rate": _rate(outc[s], SUCCESS),
               "collision_rate": _rate(outc[s], COLLISION), "timeout_rate": _rate(outc[s], TIMEOUT),
               "normalized_return": float(nret[s].mean()) if s.any() else float("nan"),
               "teacher_episodes": int(te.sum()), "teacher_success_rate": _rate(outc[te], SUCCESS),
               "teacher_normalized_return": float(nret[te].mean()) if te.any() else float("nan"),
               "label_mse": st["label_mse"], "label_mse_student": st["label_mse_student"], "train_loss": tr["loss"],
               "collect_s": round(st["wall_s"], 2), "render_s": round(st["render_s"], 2),
               "student_s": round(st["student_s"], 2), "teacher_s": round(st["teacher_s"], 2),
               "train_s": round(tr["wall_s"], 2)}
        if len(groups) > 1:
            for i, g in enumerate(groups):
                m = s & (st["group"] == i)
                row[f"success_rate_{g.label}"] = _rate(outc[m], SUCCESS)
                row[f"normalized_return_{g.label}"] = float(nret[m].mean()) if m.any() else float("nan")
        if args.aux_weight > 0:
            row["aux_loss"] = tr["aux_loss"]
        if args.self_reset_prob > 0:
            r = st["restored"]
            row.update(restores=st["restores"], restored_episodes=int(r.sum()),
                       restored_success_rate=_rate(outc[r], SUCCESS), pool=st["pool"])
        if args.cem_mirror:
            switched = side_switches(groups)
            row["side_switches"], switched_before = switched - switched_before, switched
        writer.writerow(row)
        csv_f.flush()
        last = row
        if progress:
            log(f"it {it + 1}/{args.iterations} {phase} beta {beta:.3f} | steps {counters['env_steps']:,} "
                f"buffer {row['buffer_samples']:,} | student SR {row['success_rate']:.3f} ret "
                f"{row['normalized_return']:.3f} (n={row['episodes']}) teacher SR {row['teacher_success_rate']:.3f} "
                f"(n={row['teacher_episodes']}) | label mse {row['label_mse']:.4f} train loss {tr['loss']:.4f}"
                + (f" aux {tr['aux_loss']:.4f}" if args.aux_weight > 0 else "")
                + (f" | restored {row['restores']} SR {row['restored_success_rate']:.3f} pool {row['pool']}"
                   if args.self_reset_prob > 0 else "") + " | "
                f"{row['env_steps_per_s']:,} steps/s, render {row['render_fps']:,} fps, train "
                f"{row['train_samples_per_s']:,} samples/s | collect {row['collect_s']}s train {row['train_s']}s")
        buffer.flush()  # the files hold what the checkpoint's ring position describes
        save_checkpoint(ckpt_path, student, opt, args, it + 1, counters, teachers, init_from, ema,
                        buffer.state_dict() if buffer.path is not None else None)
    csv_f.close()
    return {"iterations": args.iterations, "env_steps": counters["env_steps"],
            "samples_trained": counters["samples_trained"], "wall_s": round(wall_prev + time.perf_counter() - t_start, 1),
            "env_steps_per_s": totals["steps"] / totals["collect_s"] if totals["collect_s"] else float("nan"),
            "render_fps": totals["frames"] / totals["render_s"] if totals["render_s"] else float("nan"),
            "train_samples_per_s": totals["samples"] / totals["train_s"] if totals["train_s"] else float("nan"),
            "last": last, "checkpoint": str(ckpt_path)}


# --- CLI --------------------------------------------------------------------------------------
DESCRIPTION = """\
Distil a point teacher (ONNX, from `gaprt-train export` of a PPO run) into the pixel student
(CNN -> GRU -> MLP on depth + mask and proprioception), paper Sec. "Online Distillation":

  iteration 0      behaviour cloning: the teacher drives every env; its actions label the
                   recorded images and proprioception; the student is pre-trained on them.
  iterations 1..D  DAgger: per env and episode the teacher drives with probability beta
                   (BETA0 * BETA_DECAY^(i-1), at least BETA_MIN), else the student; the
                   teacher labels every visited state; the data join the buffer (capacity-
                   capped, oldest dropped) and the student is retrained on all of it.

Loss: MSE on normalised actions, truncated BPTT over chunks of CHUNK_LEN steps (GRU state
stored per chunk at collection, zeroed at episode starts). With --teacher2/--gaps2, half
the envs fly each gap set, each labelled by its own teacher (the unified student).
With --init-from the student starts from an earlier distillation's (re-distilling it from a
better teacher costs a fraction of a run from scratch); iteration 0 still collects teacher-driven
labels and trains --bc-epochs over them.
Resumes from OUT/checkpoint.pt (written after every iteration) with the sample buffer kept in
OUT/buffer/ (memory-mapped, --capacity x 48 KiB of disk; --buffer-in-ram: in RAM, refilled by one
collection pass on resume). Logs to OUT/train.log and OUT/progress.csv
(student success rate and normalised return of the episodes it drove, label loss,
rendering frames/s, training samples/s). Every iteration's student is also kept as
OUT/snapshots/iter_NN.pt (NN = iterations done, 01 = after behaviour cloning): export the last
with `gaprt-train export OUT --out M.onnx`, any other with `gaprt-train export
OUT/snapshots/iter_NN.pt --out M.onnx`.
"""


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``distill`` subcommand to ``gaprt-train``'s subparsers."""
    d = DistillArgs()
    p = subparsers.add_parser("distill", help="distil a point teacher into the pixel student (BC + DAgger)",
                              description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--teacher", required=True, help="teacher: ONNX point policy")
    p.add_argument("--gaps", default=d.gaps, help="gap set of the teacher: shipped name or TOML (default hard)")
    p.add_argument("--teacher2", default=None, help="second teacher (unified student; needs --gaps2)")
    p.add_argument("--gaps2", default=None, help="gap set of the second teacher (half the envs)")
    p.add_argument("--out", default=d.out, help=f"run directory (default {d.out})")
    p.add_argument("--num-envs", dest="num_envs", type=int, default=d.num_envs,
                   help=f"parallel envs (default {d.num_envs})")
    p.add_argument("--chunk-len", dest="chunk_len", type=int, default=d.chunk_len,
                   help=f"steps per training chunk, the BPTT length (default {d.chunk_len})")
    p.add_argument("--bc-steps", dest="bc_steps", type=int, default=d.bc_steps,
                   help=f"teacher-driven samples for behaviour cloning (default {d.bc_steps:,})")
    p.add_argument("--bc-epochs", dest="bc_epochs", type=int, default=d.bc_epochs,
                   help=f"epochs over the buffer after behaviour-cloning collection (default {d.bc_epochs})")
    p.add_argument("--iterations", dest="dagger_iterations", type=int, default=d.dagger_iterations,
                   help=f"DAgger iterations after behaviour cloning (default {d.dagger_iterations})")
    p.add_argument("--steps-per-iter", dest="steps_per_iter", type=int, default=d.steps_per_iter,
                   help=f"samples collected per DAgger iteration (default {d.steps_per_iter:,})")
    p.add_argument("--capacity", type=int, default=d.capacity,
                   help=f"buffer capacity in samples, 48 KiB each (default {d.capacity:,} = "
                        f"{d.capacity * ChunkBuffer.bytes_per_sample() / 2**30:.1f} GiB)")
    p.add_argument("--epochs", type=int, default=d.epochs, help=f"epochs per DAgger iteration (default {d.epochs})")
    p.add_argument("--batch", type=int, default=d.batch, help=f"chunks per gradient step (default {d.batch})")
    p.add_argument("--lr", type=float, default=d.lr, help=f"Adam learning rate (default {d.lr})")
    p.add_argument("--beta0", type=float, default=d.beta0,
                   help=f"teacher-drive probability in the first DAgger iteration (default {d.beta0})")
    p.add_argument("--beta-decay", dest="beta_decay", type=float, default=d.beta_decay,
                   help=f"beta factor per DAgger iteration (default {d.beta_decay})")
    p.add_argument("--beta-min", dest="beta_min", type=float, default=d.beta_min,
                   help=f"floor of beta (default {d.beta_min})")
    p.add_argument("--buffer-in-ram", dest="keep_buffer", action="store_false",
                   help="hold the buffer in RAM and refill it on resume (default: memory-mapped files in OUT/buffer/, "
                        "--capacity x 48 KiB of disk, so a resumed run keeps its samples; a buffer/ left by an "
                        "earlier run is then not used: delete it to free the disk)")
    p.add_argument("--refill-steps", dest="refill_steps", type=int, default=None,
                   help="samples collected to refill a buffer that was not kept, on resume (default: --bc-steps)")
    p.add_argument("--near-gap-weight", dest="near_gap_weight", type=float, default=d.near_gap_weight,
                   help="extra loss weight of the labels close to the wall: 1 + W * exp(-d / --near-gap-scale), d the "
                        "distance in front of the wall (m); the last metres decide a pass (default 0: all alike)")
    p.add_argument("--near-gap-scale", dest="near_gap_scale_m", type=float, default=d.near_gap_scale_m,
                   help=f"decay length of --near-gap-weight, m (default {d.near_gap_scale_m})")
    p.add_argument("--fail-weight", dest="fail_weight", type=float, default=d.fail_weight, metavar="W",
                   help="multiply the loss weight of every student-driven episode that fails (its samples of "
                        "the collection it ends in) by W (default 1: off)")
    p.add_argument("--hopeless-weight", dest="hopeless_weight", type=float, default=d.hopeless_weight, metavar="W",
                   help="with --teacher-cem: multiply the loss weight of the labels whose plan does not pass (no "
                        "passing flight found from the state of the last re-plan: lost or never-passable flights) by W "
                        "(default 1: off)")
    p.add_argument("--self-reset", dest="self_reset_prob", type=float, default=d.self_reset_prob, metavar="P",
                   help="the student's own informed reset: snapshot each student flight (env and GRU state; where: "
                        "--self-reset-from); a flight that then fails leaves its snapshot in a pool (4 x the envs per "
                        "gap set, oldest dropped), and an env whose next episode the student drives is, with "
                        "probability P, put back into a pool state from an earlier collection at the next chunk "
                        "boundary (the steps and teacher plans of the fresh episode before it are spent), for the "
                        "student to fly again from there (not in the success rate logged; its own columns). With "
                        "latency the restored observations start from the present. Not kept on resume (default 0: off)")
    p.add_argument("--self-reset-m", dest="self_reset_m", type=float, nargs=2, default=d.self_reset_m,
                   metavar=("LO", "HI"), help=f"the snapshot distance in front of the wall, m, drawn uniformly per "
                                              f"episode (default {d.self_reset_m[0]:g} {d.self_reset_m[1]:g})")
    p.add_argument("--self-reset-uses", dest="self_reset_uses", type=int, default=d.self_reset_uses, metavar="K",
                   help=f"times a pool state is flown again at most (default {d.self_reset_uses})")
    p.add_argument("--self-reset-from", dest="self_reset_from", choices=("distance", "last-pass"),
                   default=d.self_reset_from,
                   help="which state of a failed flight is pooled: the one at --self-reset-m (distance), or the "
                        "last one from which the CEM teacher's plan passed, the point of loss (last-pass; needs "
                        f"--teacher-cem; flights it never found a pass for leave none) (default {d.self_reset_from})")
    p.add_argument("--tilt-weights", dest="tilt_weights", type=float, nargs=6, metavar="W",
                   help="weights of the bank-angle bins 0-15 ... 75-90 deg in the task draw, e.g. 1 1 1 2 2 2 to fly "
                        "the steep gaps twice as often (default: the gap set as is)")
    p.add_argument("--init-from", dest="init_from", default=None, metavar="CKPT",
                   help="start the student from a distillation checkpoint (run directory, snapshot or "
                        "`gaprt-train average` output) or an exported pixel policy (.onnx, e.g. models/pixel.onnx) "
                        "instead of a fresh network, e.g. to re-distil the shipped student from a better teacher "
                        "(ignored on resume; with a converged student pass --lr 1.5e-4: at the default 5e-4 it first "
                        "loses ground, docs/teacher-experiments.md, session 15)")
    p.add_argument("--teacher-lookahead", dest="teacher_lookahead", type=int, default=d.teacher_lookahead,
                   metavar="K",
                   help="label the states within --lookahead-near-m of the wall with a one-step lookahead search "
                        "around the teacher, K candidate actions each flown ahead in copies of the env "
                        "(training/lookahead.py; the shipped point teacher: 77.7%% -> 89%% of hard). Costs collection "
                        "time (~2x at K = 32); not with --noise (default 0: the teacher's own action)")
    p.add_argument("--teacher-cem", dest="teacher_cem", type=int, default=d.teacher_cem, metavar="P",
                   help="label every state with the CEM-MPC around the teacher, P offset sequences per episode and "
                        "round flown in copies of the env (training/sequence_cem.py: planned at an episode's start, "
                        "re-planned every --cem-replan-every steps from the student's state; with --noise on the true "
                        "state); not with --teacher-lookahead or --teacher-sees-noise (default 0: off)")
    p.add_argument("--cem-replan-every", dest="cem_replan_every", type=int, default=d.cem_replan_every, metavar="N",
                   help=f"with --teacher-cem: control steps between re-plans (default {d.cem_replan_every})")
    p.add_argument("--cem-knots", dest="cem_knots", type=int, default=d.cem_knots, metavar="K",
                   help=f"with --teacher-cem: offset values per plan (default {d.cem_knots}; session 23: 1 knot of 80 "
                        "steps passes as often and two CEM seeds' plans correlate 0.68 against 0.04)")
    p.add_argument("--cem-knot-steps", dest="cem_knot_steps", type=int, default=d.cem_knot_steps, metavar="S",
                   help=f"with --teacher-cem: control steps each knot is held (default {d.cem_knot_steps})")
    p.add_argument("--cem-rounds", dest="cem_rounds", type=int, default=d.cem_rounds, metavar="R",
                   help=f"with --teacher-cem: CEM rounds of an episode's first plan (default {d.cem_rounds}; "
                        "session 21: 128 x 12 rounds, 3 per re-plan, passed 94.7%% of hard against 92-93%% at 64 x 8 / 2)")
    p.add_argument("--cem-replan-rounds", dest="cem_replan_rounds", type=int, default=d.cem_replan_rounds,
                   metavar="R", help=f"with --teacher-cem: CEM rounds of each re-plan (default {d.cem_replan_rounds})")
    p.add_argument("--cem-stop-clearance", dest="cem_stop_clearance_m", type=float, default=d.cem_stop_clearance_m,
                   metavar="M", help="with --teacher-cem: a (re-)plan is done once its best flight passes with this "
                                     f"clearance, m (default {d.cem_stop_clearance_m:g}; at most {CEMConfig.margin_scale_m:g}, where "
                                     "the score saturates: a search then ends on a flight with that clearance or when "
                                     "its rounds run out)")
    p.add_argument("--mirror-side", dest="mirror_side", choices=("positive", "negative"), default="",
                   help="train in the frame of `gaprt-train mirror-side`: each episode flown as the student or its "
                        "mirror image, the side latched at the first frame from the gap's axis (positive: the mirror "
                        "image where it is rolled > 0); mirrored episodes stored mirrored and labelled by the "
                        "teacher's mirror image (with --teacher-cem: the CEM around it), so the student learns one "
                        "half of the roll range; export writes the student wrapped (session 31)")
    p.add_argument("--cem-mirror", dest="cem_mirror", choices=("start", "stuck", "roll"), default="",
                   help="with --teacher-cem: where an episode's first plan (start) or any (re-)plan (stuck) finds no "
                        "pass, plan afresh around the teacher's mirror image (the teacher flying the reflected task; "
                        "it banks the other way near 90 deg) and label from that side if it passes "
                        "(session 30: stuck lifts the expert from 94.3%% to 97.0%% of hard, and costs the student); "
                        "roll: the side fixed by the task, the mirror image where the gap is mirror-symmetric and "
                        "rolled by > 0, the teacher elsewhere (session 31)")
    p.add_argument("--lookahead-near-m", dest="lookahead_near_m", type=float, default=d.lookahead_near_m,
                   metavar="M",
                   help=f"with --teacher-lookahead: search the states at most M metres in front of the wall "
                        f"(default {d.lookahead_near_m:g}; 3.0 searches earlier, 89 -> 91%% of hard, ~3x the search)")
    p.add_argument("--drive-mean", dest="drive_mean", type=int, default=d.drive_mean, metavar="K",
                   help="the student-driven episodes are flown by the mean of the run's last K snapshots, the kind "
                        "of policy that ships (`gaprt-train average`), not the latest iterate; training goes on "
                        f"from the iterate (default {d.drive_mean}: the iterate; session 18: K 8 did not help, the means of "
                        "its iterates flew no better than those of the plain run's, docs/teacher-experiments.md)")
    p.add_argument("--ema-decay", dest="ema_decay", type=float, default=d.ema_decay, metavar="D",
                   help="keep an exponential moving average of the weights (decay D per optimizer step, horizon "
                        "1/(1-D) steps; an iteration is ~240-256 steps by default) and save it as snapshots/ema_NN.pt "
                        "beside each snapshot, to export or compare like one; training and driving stay with the "
                        f"iterate (default {d.ema_decay:g}: off; session 19: 0.9997 flew like the mean of the "
                        "snapshots, not better)")
    p.add_argument("--noise", nargs="*", metavar="KEY=VALUE",
                   help="sensor noise for robustness runs (NoiseConfig fields), e.g. depth_m=0.02 "
                        "velocity_m_s=0.05 latency_steps=0,2")
    p.add_argument("--teacher-sees-noise", dest="teacher_sees_noise", action="store_true",
                   help="with --noise: the teacher labels from the student's noisy, delayed sensors instead of the "
                        "clean ones (for a teacher trained with the noise, `teacher --noise`)")
    p.add_argument("--hidden", type=int, default=d.hidden, help=f"GRU hidden size (default {d.hidden})")
    p.add_argument("--channels", type=int, nargs=4, default=d.channels, metavar="C",
                   help=f"CNN channels of the four conv layers (default {' '.join(map(str, d.channels))})")
    p.add_argument("--feature-dim", dest="feature_dim", type=int, default=d.feature_dim,
                   help=f"image features out of the CNN (default {d.feature_dim})")
    p.add_argument("--grow", action="store_true",
                   help="with --init-from: a source narrower than --channels / --feature-dim / --hidden is grown to "
                        "them with its function kept (new units: random weights in, zero out) instead of refused")
    p.add_argument("--aux-weight", dest="aux_weight", type=float, default=d.aux_weight, metavar="W",
                   help="give the student an auxiliary head that predicts the gap's centre and covariance in the body "
                        "frame (from the privileged gap points) and add W x its mean square error to the loss; the "
                        "head is not exported (default 0: none)")
    p.add_argument("--aux-warmup-epochs", dest="aux_warmup_epochs", type=int, default=d.aux_warmup_epochs, metavar="E",
                   help="with --aux-weight: epochs of the auxiliary head alone over the first collection before it "
                        f"trains the student's network (default {d.aux_warmup_epochs}; 0: none, and a new head's first "
                        "errors then reach the network at full size)")
    p.add_argument("--max-episode-steps", dest="max_episode_steps", type=int, default=d.max_episode_steps,
                   help=f"episode time limit in control steps (default {d.max_episode_steps})")
    p.add_argument("--seed", type=int, default=d.seed, help=f"seed (default {d.seed})")
    p.add_argument("--threads", dest="torch_threads", type=int, default=d.torch_threads,
                   help=f"torch threads (default {d.torch_threads})")
    p.add_argument("--json", action="store_true",
                   help="print one JSON summary (render_fps, train_samples_per_s, env_steps, last row)")
    p.set_defaults(func=run, reexec=True)
    return p


def args_from_namespace(ns: argparse.Namespace) -> DistillArgs:
    kw = {f.name: getattr(ns, f.name) for f in fields(DistillArgs) if hasattr(ns, f.name) and f.name != "noise"}
    return DistillArgs(**kw, noise=NoiseConfig.parse_items(getattr(ns, "noise", None)))


def run(ns: argparse.Namespace) -> int:
    """``gaprt-train distill``: returns the exit code."""
    args = args_from_namespace(ns)
    if args.teacher_sees_noise and not args.noise:
        print("error: --teacher-sees-noise needs --noise (without noise the teacher sees what the student sees)",
              file=sys.stderr)
        return 2
    if args.drive_mean < 1:
        print(f"error: --drive-mean must be >= 1 snapshot, got {args.drive_mean}", file=sys.stderr)
        return 2
    if not 0.0 <= args.ema_decay < 1.0:
        print(f"error: --ema-decay must be in [0, 1), got {args.ema_decay}", file=sys.stderr)
        return 2
    if args.grow and not args.init_from:
        print("error: --grow grows the student of --init-from: pass one", file=sys.stderr)
        return 2
    if not (0 <= args.aux_weight < math.inf and args.aux_warmup_epochs >= 0):
        print(f"error: --aux-weight must be finite and >= 0 (got {args.aux_weight}), --aux-warmup-epochs >= 0 "
              f"(got {args.aux_warmup_epochs})", file=sys.stderr)
        return 2
    if args.teacher_cem and (args.teacher_cem < 3 or args.teacher_lookahead > 1 or args.teacher_sees_noise
                             or min(args.cem_replan_every, args.cem_knots, args.cem_knot_steps, args.cem_rounds,
                                    args.cem_replan_rounds) < 1
                             or not 0 <= args.cem_stop_clearance_m <= CEMConfig.margin_scale_m):
        print("error: --teacher-cem needs P >= 3, --cem-replan-every, --cem-knots, --cem-knot-steps, --cem-rounds "
              "and --cem-replan-rounds >= 1, "
              f"--cem-stop-clearance in [0, {CEMConfig.margin_scale_m:g}], "
              "no --teacher-lookahead and no --teacher-sees-noise (it plans on the true state)", file=sys.stderr)
        return 2
    lo, hi = args.self_reset_m
    if not (0 < args.fail_weight < math.inf and 0 <= args.self_reset_prob <= 1 and 0 < lo <= hi < math.inf
            and args.self_reset_uses >= 1):
        print(f"error: --fail-weight must be finite and > 0 (got {args.fail_weight}), --self-reset in [0, 1] "
              f"(got {args.self_reset_prob}), --self-reset-m LO HI with 0 < LO <= HI (got {lo:g} {hi:g}) and "
              f"--self-reset-uses >= 1 (got {args.self_reset_uses})", file=sys.stderr)
        return 2
    if args.cem_mirror and not args.teacher_cem:
        print("error: --cem-mirror needs --teacher-cem", file=sys.stderr)
        return 2
    if args.mirror_side and (args.cem_mirror or args.teacher_lookahead > 1 or args.self_reset_prob > 0
                             or args.aux_weight > 0):
        print("error: --mirror-side fixes the sides itself: not with --cem-mirror, --teacher-lookahead, --self-reset "
              "or --aux-weight", file=sys.stderr)
        return 2
    if args.hopeless_weight != 1.0 and not (0 <= args.hopeless_weight < math.inf and args.teacher_cem >= 3):
        print(f"error: --hopeless-weight needs --teacher-cem and a finite weight >= 0 (got {args.hopeless_weight})",
              file=sys.stderr)
        return 2
    if args.self_reset_prob > 0 and args.self_reset_from == "last-pass" and args.teacher_cem < 3:
        print("error: --self-reset-from last-pass needs --teacher-cem (the CEM's plans say which states pass)",
              file=sys.stderr)
        return 2
    if args.teacher_lookahead > 1 and args.noise:
        print("error: --teacher-lookahead needs clean sensors (the search flies copies of the env, which do not "
              "see the student's noise)", file=sys.stderr)
        return 2
    for t in (args.teacher, args.teacher2):
        if t is not None:
            load_teacher(t)  # fail now, with a clear message
    from .runlog import run_log

    log_path = os.path.join(args.out, "train.log")
    if not ns.json:
        print(f"distilling: 1 behaviour-cloning + {args.dagger_iterations} DAgger iterations, {args.num_envs} envs, "
              f"buffer {args.capacity:,} samples; log: {log_path}, curves: {os.path.join(args.out, 'progress.csv')}",
              flush=True)
    with run_log(args.out, echo=not ns.json) as log:
        res = distill(args, log=log)
    if ns.json:
        print(json.dumps(res))
    else:
        print(f"done: {res['env_steps']:,} env steps, rendering {res['render_fps']:,.0f} frames/s, training "
              f"{res['train_samples_per_s']:,.0f} samples/s; checkpoint {res['checkpoint']}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use `gaprt-train distill`")
