"""PPO teacher on gap points, with informed reset. Reads top to bottom (CleanRL style):
arguments -> env -> networks -> rollout -> GAE -> update -> log / checkpoint.

* Asymmetric actor-critic: the actor sees the contract's observation (gap points +
  proprioception), the critic sees privileged state (``GapVecEnv.privileged``).
* Tanh-squashed Gaussian actions; the pre-squash sample ``u`` is stored for the ratio.
* GAE; bootstrapping on truncation (time limit) with the critic's value of the final
  state, never on termination (success, collision, out of the box).
* Observation normalisation whose statistics are buffers of the actor (they travel
  with checkpoints and into the ONNX graph); updated after each PPO update, so the
  log-probabilities of a batch stay consistent while it is being learned from.
* Linear learning-rate schedule, advantage normalisation per minibatch, seeded.
"""
from __future__ import annotations

import copy
import csv
import json
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from gaprt.contract import HOVER_ACTION, PROPRIO_DIM
from sim_bridge.env import COLLISION, N_TILT_BINS, SUCCESS, TIMEOUT, EnvConfig, GapVecEnv, NoiseConfig
from sim_bridge.rewards import RewardConfig

from .evaluate import evaluate
from .networks import DeterministicPointPolicy, PointPolicy, ValueNet, grow_state_dict, squashed_gaussian_logp
from .onnx_import import is_onnx, point_actor_from_onnx
from .runlog import checkpoint_file
from .symmetry import mirror_loss


@dataclass
class PPOArgs:
    gaps: str = "hard"
    """gap set: shipped name or TOML file"""
    ir: str | None = None
    """informed-reset dataset (.npz from `gaprt-train trajopt`); None = naive PPO"""
    ir_prob: float = 0.5
    """probability that a reset starts from the informed-reset dataset"""
    ir_focus_s: float | None = None
    """weight informed-reset states by exp(-time to the gap / focus); None = uniform (paper)"""
    steps: int = 20_000_000
    """total environment steps (the learning-rate schedule spans them)"""
    stop_at_steps: int | None = None
    """end this invocation (checkpoint kept, resumable) at the first iteration at or past this many
    env steps, the schedule still spanning ``steps``: a run stopped part-way, reproducibly"""
    num_envs: int = 2048
    """parallel environments"""
    num_steps: int = 32
    """rollout length per env per iteration"""
    epochs: int = 2
    """PPO epochs per iteration"""
    minibatches: int = 8
    """minibatches per epoch"""
    lr: float = 5e-4
    """initial learning rate (linearly annealed to 10%)"""
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_coef: float = 0.2
    vf_coef: float = 1.0
    max_grad_norm: float = 1.0
    target_kl: float = 0.03
    """stop an iteration's epochs early above this approximate KL"""
    init_log_std: float | tuple[float, ...] = -2.3
    """initial log std of the pre-squash Gaussian: one value or one per action (T, p, q, r)"""
    awareness: bool = True
    """include the distillation-awareness reward terms"""
    shaping_lateral_weight: float = 1.0
    """k of the shaping distance sqrt(x^2 + k r_lateral^2); 1 = the paper's Euclidean distance"""
    reward: dict = field(default_factory=dict)
    """overrides of RewardConfig fields, e.g. {"w_traverse": 50.0}"""
    noise: dict = field(default_factory=dict)
    """sensor noise during training (sim_bridge.env.NoiseConfig fields), e.g. {"accel_m_s2": 0.2}"""
    lr_warmup_iters: int = 0
    """ramp the learning rate up linearly over the first N iterations in which the actor learns
    (after any critic warm-up): a fresh Adam's first steps move every weight by ~lr whatever its
    gradient; on a fine-tune (--init-from) of a policy with a small std the training success dips
    by ~20 points and recovers over ~10M steps. The ramp avoids the dip (the evaluated policy was
    not better for it, session 6). From an ONNX source without it, the first minibatch step moved
    the policy by a KL of 0.39 at std 0.030 (session 10)"""
    init_from: str | None = None
    """start from this run's (or checkpoint file's) actor and critic weights, with a fresh optimizer
    and step count: fine-tuning on another gap set, reward or noise. An exported ``.onnx`` point
    policy works too: its actor, with a fresh critic, the std of init_log_std and its observation
    statistics frozen (as with freeze_obs_norm)"""
    critic_warmup_iters: int | None = None
    """iterations at the start of a run in which only the critic learns (the actor, its std and
    its observation statistics stay as they are); None = 100 when init_from is an ONNX file (so
    that the actor's first updates follow a critic that has learnt its returns: explained variance
    0.81 after 20 iterations, 0.90 after 100), else 0"""
    freeze_obs_norm: bool = False
    """with init_from: keep the source's actor observation statistics fixed. A noise fine-tune
    otherwise re-learns them from noisy data: a feature the source never saw vary (body-x/y specific
    force without drag, read as 0 by RunningNorm) starts to vary with the noise, and the normalised
    input then feeds weights that never trained (session 6: clean success 61% -> 20%)"""
    reset_std: bool = False
    """with init_from: set the exploration std back to init_log_std (the source's has usually collapsed)"""
    max_episode_steps: int = 250
    curriculum_start: float = 1.0
    """gap-size curriculum: episodes start with the gaps scaled by this factor (1 = off)"""
    curriculum_step: float = 0.05
    """scale decrement of one curriculum level"""
    curriculum_threshold: float = 0.8
    """success rate at the current scale that moves the curriculum one level smaller"""
    curriculum_full_prob: float = 0.2
    """fraction of episodes at the real gap size while the curriculum runs"""
    tilt_priority: float = 0.0
    """prioritise the gaps the policy fails: episodes are drawn with the weight of their
    bank-angle bin set to (failure rate of the bin + 0.05) ** tilt_priority (0 = off, the paper's
    uniform task distribution); see TiltPriority"""
    mirror_coef: float = 0.0
    """weight of the symmetry loss (training.symmetry.mirror_loss): the actor's mean for the
    mirror image of an observation (body y -> -y) should be the mirror image of its mean; 0 = off
    (the paper). The task is symmetric, and a policy trained without it is not (session 8)"""
    anchor_coef: float = 0.0
    """with init_from: weight of a penalty on the KL between the actor's Gaussian and the source
    actor's, at the same std: sum over actions of (mu - mu_source)^2 / (2 std^2), averaged over the
    minibatch (a trust region around the source, as RLHF's KL penalty). 0 = off. Without it,
    all fine-tunes of the shipped teacher but one (session 8's at std 0.011, lr 5e-5) lost 5-20
    points of deterministic success in their first 10-20M steps (sessions 6-11)"""
    min_log_std: float | None = None
    """floor of the exploration log std (None: none; without one PPO lets it collapse)"""
    eval_every: int = 150
    """iterations between deterministic evaluations (0 = none): each one flies eval_episodes
    seeded episodes of the run's gap set, logs eval_success_rate and keeps the checkpoint as
    out/snapshots/iter_NNNN.pt (pick the best with `gaprt-train select`)"""
    eval_episodes: int = 1000
    eval_seed: int = 1
    """episode seed of those evaluations: not 0, the seed shipped models are reported on"""
    seed: int = 0
    out: str = "runs/teacher"
    checkpoint_every: int = 20
    """iterations between checkpoints"""
    torch_threads: int = 2
    point_widths: tuple[int, ...] = (16, 32)
    hidden: tuple[int, ...] = (128, 128)
    critic_hidden: tuple[int, ...] = (128, 128)
    extra: dict = field(default_factory=dict)

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def iterations(self) -> int:
        return max(1, self.steps // self.batch_size)


def curriculum_scales(args: PPOArgs) -> tuple[float, ...]:
    """Gap scales of the curriculum, index 0 = 1.0 (the real gaps) up to ``curriculum_start``."""
    if args.curriculum_start < 1.0 or args.curriculum_step <= 0:
        raise ValueError(f"curriculum_start must be >= 1 and curriculum_step > 0, got "
                         f"{args.curriculum_start}, {args.curriculum_step}")
    n = int(np.ceil((args.curriculum_start - 1.0) / args.curriculum_step - 1e-9))
    return tuple(float(min(1.0 + i * args.curriculum_step, args.curriculum_start)) for i in range(n + 1))


class GapCurriculum:
    """Gap-size curriculum: new episodes get the current scale (or, with probability
    ``full_prob``, the real gaps); when the success rate at the current scale reaches
    ``threshold`` (over at least ``min_episodes``), the gaps shrink by one level.
    ``level`` is an index into ``scales`` (0 = real size, the curriculum's end)."""

    def __init__(self, env: GapVecEnv, threshold: float, full_prob: float, level: int | None = None,
                 min_episodes: int = 200):
        self.env, self.scales = env, env.gap_scales
        self.threshold, self.full_prob, self.min_episodes = threshold, full_prob, min_episodes
        self.level = len(self.scales) - 1 if level is None else int(level)
        self._apply()

    @property
    def scale(self) -> float:
        return float(self.scales[self.level])

    def _apply(self) -> None:
        p = np.zeros(len(self.scales))
        p[self.level] += 1.0 - (self.full_prob if self.level > 0 else 0.0)
        p[0] += self.full_prob if self.level > 0 else 0.0
        self.env.set_scale_probs(p)

    def update(self, outcome: np.ndarray, scale: np.ndarray) -> bool:
        """Feed one iteration's finished episodes; returns True when the gaps shrank."""
        if self.level == 0:
            return False
        m = np.isclose(scale, self.scale)
        if m.sum() < self.min_episodes or np.mean(outcome[m] == SUCCESS) < self.threshold:
            return False
        self.level -= 1
        self._apply()
        return True


class TiltPriority:
    """Task prioritisation by bank angle: tracks the success rate of finished episodes per
    bank-angle bin (exponential average over iterations, all gap scales) and weights new
    episodes by ``(1 - success + 0.05) ** alpha``, so that the gaps the policy cannot pass yet
    (the steep ones) come up more often. Its statistics start afresh on resume."""

    def __init__(self, env: GapVecEnv, alpha: float, decay: float = 0.9):
        self.env, self.alpha, self.decay = env, float(alpha), float(decay)
        self.success = np.zeros(N_TILT_BINS)
        self._seen = np.zeros(N_TILT_BINS, dtype=bool)
        self._apply()

    @property
    def weights(self) -> np.ndarray:
        return (1.0 - self.success + 0.05) ** self.alpha

    def _apply(self) -> None:
        self.env.set_tilt_weights(self.weights)

    def update(self, outcome: np.ndarray, tilt_bin: np.ndarray) -> None:
        """Feed one iteration's finished episodes (outcomes and tilt bins)."""
        n = np.bincount(tilt_bin, minlength=N_TILT_BINS)
        k = np.bincount(tilt_bin, weights=(outcome == SUCCESS).astype(np.float64), minlength=N_TILT_BINS)
        has = n > 0
        rate = np.divide(k, n, out=np.zeros(N_TILT_BINS), where=has)
        first = has & ~self._seen
        self.success[first] = rate[first]
        upd = has & self._seen
        self.success[upd] = self.decay * self.success[upd] + (1.0 - self.decay) * rate[upd]
        self._seen |= has
        self._apply()


class TorchEvalPolicy:
    """The actor's deterministic action (tanh of the mean) for :func:`training.evaluate.evaluate`."""

    pixels = False

    def __init__(self, actor: PointPolicy):
        self.policy = DeterministicPointPolicy(actor)  # what export ships, so the two agree

    def reset(self, n: int, mask=None) -> None:
        pass

    def __call__(self, obs: dict, env) -> np.ndarray:
        with torch.no_grad():
            action, _ = self.policy(torch.from_numpy(obs["gap_points"]), torch.from_numpy(obs["proprio"]))
        return action.numpy().astype(np.float64)


def make_env(args: PPOArgs, pixels: bool = False) -> GapVecEnv:
    cfg = EnvConfig(max_episode_steps=args.max_episode_steps, noise=NoiseConfig.from_dict(args.noise),
                    reward=RewardConfig(**{
        "awareness": args.awareness, "shaping_lateral_weight": args.shaping_lateral_weight, **args.reward}),
                    informed_reset_prob=args.ir_prob if args.ir else 0.0, informed_reset_focus_s=args.ir_focus_s,
                    gap_scales=curriculum_scales(args))
    return GapVecEnv(args.num_envs, args.gaps, config=cfg, informed_reset=args.ir, pixels=pixels)


def make_networks(args: PPOArgs, n_geometries: int):
    actor = PointPolicy(args.point_widths, args.hidden, args.init_log_std,
                        init_action=torch.tensor(HOVER_ACTION, dtype=torch.float32))
    critic = ValueNet(GapVecEnv.PRIVILEGED_DIM, n_geometries, args.critic_hidden)
    return actor, critic


def gae(rew: torch.Tensor, val: torch.Tensor, done: torch.Tensor, next_val: torch.Tensor, gamma: float,
        lam: float) -> torch.Tensor:
    """Generalised advantage estimates [T, N] of a rollout: rewards, values and done flags
    [T, N] (done[t]: the episode ended at step t; a time limit's bootstrap is already in its
    reward), ``next_val`` [N] the value after the last step."""
    T = rew.shape[0]
    adv = torch.zeros_like(rew)
    last = torch.zeros_like(next_val)
    for t in reversed(range(T)):
        nv = next_val if t == T - 1 else val[t + 1]
        nonterminal = 1.0 - done[t]
        delta = rew[t] + gamma * nv * nonterminal - val[t]
        last = delta + gamma * lam * nonterminal * last
        adv[t] = last
    return adv


def clipped_surrogate(logp: torch.Tensor, old_logp: torch.Tensor, adv: torch.Tensor, clip: float):
    """PPO's clipped policy loss over a minibatch, the advantages normalised within it.
    Returns (loss, log_ratio, ratio); the last two feed the KL and clip-fraction statistics."""
    log_ratio = logp - old_logp
    ratio = log_ratio.exp()
    a = (adv - adv.mean()) / (adv.std() + 1e-8)
    return torch.max(-a * ratio, -a * ratio.clamp(1 - clip, 1 + clip)).mean(), log_ratio, ratio


def _rate(outcome: np.ndarray, group: np.ndarray | None, member: bool) -> float:
    """Success rate of the episodes whose ``group`` flag (e.g. started from the informed-reset
    bank) equals ``member``; nan when there are none."""
    if group is None:
        return float("nan")
    m = group == member
    return float(np.mean(outcome[m] == SUCCESS)) if m.any() else float("nan")


def save_checkpoint(path: Path, actor, critic, opt, args, iteration: int, global_step: int,
                    wall_s: float, curriculum_level: int = 0, actor_key: str = "actor", anchor=None) -> None:
    """Write a PPO run's state atomically (``actor_key`` names the actor's entry: "actor" for
    the point teacher, "pixel_rl" for the pixel-RL baseline, so an export can tell them apart;
    ``anchor``: the source actor of --anchor-coef, kept so that a resumed run keeps its anchor)."""
    tmp = path.with_suffix(".tmp")
    state = {actor_key: actor.state_dict(), "critic": critic.state_dict(), "opt": opt.state_dict(),
             "args": asdict(args), "iteration": iteration, "global_step": global_step, "wall_s": wall_s,
             "curriculum_level": curriculum_level}
    if anchor is not None:
        state["anchor"] = anchor.state_dict()
    torch.save(state, tmp)
    os.replace(tmp, path)  # never leave a half-written checkpoint


def resume_checkpoint(path: Path, actor, critic, opt, actor_key: str = "actor") -> tuple[int, int, float, int] | None:
    """Load a run's state saved by :func:`save_checkpoint` into the modules; returns
    (iteration, global_step, wall_s, curriculum_level), or None when there is no checkpoint."""
    if not path.exists():
        return None
    ck = torch.load(path, weights_only=False)
    if "opt" not in ck:
        raise ValueError(f"{path} has no optimizer state (an averaged checkpoint?), so it does not resume; "
                         f"start a new run from it with --init-from")
    try:
        actor.load_state_dict(ck[actor_key])
        critic.load_state_dict(ck["critic"])
    except RuntimeError as e:
        raise ValueError(f"{path} holds networks of other sizes than this run's arguments "
                         f"(resume with the run's own --hidden / --critic-hidden): {str(e).splitlines()[0]}") from e
    opt.load_state_dict(ck["opt"])
    return ck["iteration"], ck["global_step"], ck["wall_s"], ck.get("curriculum_level", 0)


def train(args: PPOArgs, log=print, progress: bool = True) -> dict:
    """Run (or resume) PPO. Writes ``out/checkpoint.pt``, ``out/progress.csv``, ``out/args.json``."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(args.torch_threads)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)

    env = make_env(args)
    G = len(env.gapset.gaps)
    actor, critic = make_networks(args, G)
    opt = torch.optim.Adam(list(actor.parameters()) + list(critic.parameters()), lr=args.lr, eps=1e-5)
    ckpt_path = out / "checkpoint.pt"
    start_iter, global_step, wall_prev, level = 0, 0, 0.0, None
    state = resume_checkpoint(ckpt_path, actor, critic, opt)
    if state is not None:
        start_iter, global_step, wall_prev, level = state
        log(f"resumed from {ckpt_path} at iteration {start_iter}, {global_step:,} env steps")
    elif args.init_from and is_onnx(args.init_from):
        src_actor, src_training = point_actor_from_onnx(args.init_from, args.init_log_std)
        try:
            actor.load_state_dict(src_actor.state_dict())
        except RuntimeError as e:
            raise ValueError(f"--init-from {args.init_from}: its networks have other sizes than this run's "
                             f"--hidden / point widths ({str(e).splitlines()[-1].strip()})") from e
        log(f"initialised the actor from {args.init_from} ({src_training.get('env_steps', 0):,} env steps there, "
            f"checked against the graph); critic, optimizer and step count fresh; exploration std exp({args.init_log_std})")
    elif args.init_from:
        src = checkpoint_file(args.init_from)
        if not src.exists():
            raise FileNotFoundError(f"--init-from: no checkpoint at {src}")
        ck = torch.load(src, weights_only=False)
        src_widths = tuple(ck.get("args", {}).get("point_widths", args.point_widths))
        if src_widths != tuple(args.point_widths):
            raise ValueError(f"--init-from: the source's point encoder is {src_widths}, this run's "
                             f"{tuple(args.point_widths)}; only the MLP layers (--hidden, --critic-hidden) can grow")
        for key, net in (("actor", actor), ("critic", critic)):
            sd, grown = grow_state_dict(ck[key], net)  # a wider --hidden grows the source, function kept
            net.load_state_dict(sd)
            if grown:
                log(f"{key} grown from {src}: " + "; ".join(grown))
        if args.reset_std:
            with torch.no_grad():
                actor.log_std.copy_(torch.full_like(actor.log_std, 1.0) * torch.as_tensor(args.init_log_std))
        log(f"initialised from {src} ({ck['global_step']:,} env steps there); optimizer and step count fresh"
            + (f"; exploration std reset to exp({args.init_log_std})" if args.reset_std else ""))
    (out / "args.json").write_text(json.dumps(asdict(args), indent=2))
    onnx_source = bool(args.init_from and is_onnx(args.init_from))
    warmup = args.critic_warmup_iters
    if warmup is None:
        warmup = 100 if onnx_source else 0
    if warmup > start_iter:
        log(f"critic warm-up: iterations {start_iter + 1}-{warmup} train the critic alone")
    # an ONNX source's statistics come without their sample count, so updating them would move
    # them towards the latest batches, and the inputs of the trained layers with them (session 10:
    # with the 32 points of a step counted against a guessed 1e8 samples, the training success
    # fell from 65% to 10% in 20 iterations, whatever the actor's learning rate). Keep them.
    freeze_norm = args.freeze_obs_norm or onnx_source
    anchor = None
    if args.anchor_coef > 0:
        if not args.init_from:
            raise ValueError("anchor_coef keeps the actor near an init_from source; there is none")
        anchor = copy.deepcopy(actor)  # the source, as loaded above (or, resumed, replaced below)
        if state is not None:
            ck = torch.load(ckpt_path, weights_only=False)
            if "anchor" not in ck:
                raise ValueError(f"{ckpt_path} has no anchor actor: it was not started with anchor_coef > 0")
            anchor.load_state_dict(ck["anchor"])
        anchor.requires_grad_(False)
        if start_iter == 0:
            log(f"anchor: a KL penalty of weight {args.anchor_coef} keeps the actor near {args.init_from}")
    if freeze_norm and not args.freeze_obs_norm and start_iter == 0:
        log("the actor's observation statistics stay as the ONNX source has them (the graph has no sample count)")

    curriculum = GapCurriculum(env, args.curriculum_threshold, args.curriculum_full_prob, level)
    priority = TiltPriority(env, args.tilt_priority) if args.tilt_priority > 0 else None
    N, T = args.num_envs, args.num_steps
    obs, _ = env.reset(seed=args.seed + 1000 * start_iter)
    priv = env.privileged()
    b_pts = torch.zeros((T, N, 32, 3))
    b_pro = torch.zeros((T, N, PROPRIO_DIM))
    b_priv = torch.zeros((T, N, priv.shape[1]))
    b_gi = torch.zeros((T, N), dtype=torch.long)
    b_u = torch.zeros((T, N, 4))
    b_logp = torch.zeros((T, N))
    b_rew = torch.zeros((T, N))
    b_done = torch.zeros((T, N))
    b_val = torch.zeros((T, N))

    csv_path = out / "progress.csv"
    fields = ["iteration", "global_step", "wall_s", "env_steps_per_s", "episodes", "success_rate",
              "success_rate_full", "normalized_return_full", "gap_scale", "collision_rate", "timeout_rate", "normalized_return", "return", "ep_length", "from_bank_frac", "success_rate_bank", "success_rate_random", "success_rate_steep", "steep_frac",
              "lr", "approx_kl", "clip_frac", "value_loss", "explained_variance", "policy_loss", "std", "rollout_s", "update_s", "eval_success_rate",
              "mirror_loss", "anchor_kl"]
    new_file = not csv_path.exists()
    if not new_file:  # a run resumed by a newer version keeps the columns its file started with
        with open(csv_path, newline="") as f:
            fields = next(csv.reader(f), fields)
    csv_f = open(csv_path, "a", newline="")
    writer = csv.DictWriter(csv_f, fieldnames=fields, extrasaction="ignore")
    if new_file:
        writer.writeheader()

    t_start = time.perf_counter()
    last = {}
    for it in range(start_iter, args.iterations):
        if args.stop_at_steps is not None and global_step >= args.stop_at_steps:
            log(f"stopped at {global_step:,} env steps (--stop-at {args.stop_at_steps:,}); the run resumes from {ckpt_path}")
            break
        t_iter = time.perf_counter()
        frac = 1.0 - it / args.iterations
        lr = args.lr * (0.1 + 0.9 * frac)
        if warmup <= it < warmup + args.lr_warmup_iters:  # the ramp starts when the actor starts to learn
            lr *= (it - warmup + 1) / args.lr_warmup_iters
        for g in opt.param_groups:
            g["lr"] = lr
        ep_out, ep_ret, ep_nret, ep_len, ep_bank, ep_scale, ep_tilt = [], [], [], [], [], [], []
        # ---- rollout ----
        with torch.no_grad():
            std = torch.exp(actor.log_std)
            for t in range(T):
                pts = torch.from_numpy(obs["gap_points"])
                pro = torch.from_numpy(obs["proprio"])
                pv = torch.from_numpy(priv)
                gi = torch.from_numpy(env.gap_index)
                mean = actor(pts, pro)
                u = mean + std * torch.randn_like(mean)
                b_pts[t], b_pro[t], b_priv[t], b_gi[t], b_u[t] = pts, pro, pv, gi, u
                b_logp[t] = squashed_gaussian_logp(mean, actor.log_std, u)
                b_val[t] = critic(pv, gi)
                obs, rew, term, trunc, info = env.step(torch.tanh(u).numpy())
                rew = torch.from_numpy(rew)
                if trunc.any():  # bootstrap the time limit with the value of the final state
                    ti = np.flatnonzero(trunc)
                    fp = torch.from_numpy(info["final_privileged"][ti])
                    fg = torch.from_numpy(info["episode"]["gap_index"][ti])
                    rew[ti] += args.gamma * critic(fp, fg)
                b_rew[t] = rew
                b_done[t] = torch.from_numpy((term | trunc).astype(np.float32))
                priv = env.privileged()
                if "episode" in info:
                    m = info["_final"]
                    e = info["episode"]
                    ep_out.append(e["outcome"][m])
                    ep_ret.append(e["return"][m])
                    ep_nret.append(e["normalized_return"][m])
                    ep_len.append(e["length"][m])
                    ep_bank.append(e["from_bank"][m])
                    ep_scale.append(e["gap_scale"][m])
                    ep_tilt.append(e["tilt_bin"][m])
            next_val = critic(torch.from_numpy(priv), torch.from_numpy(env.gap_index))
        adv = gae(b_rew, b_val, b_done, next_val, args.gamma, args.gae_lambda)
        ret = adv + b_val
        # ---- update ----
        t_update = time.perf_counter()
        B = T * N
        f_pts, f_pro, f_priv = b_pts.reshape(B, 32, 3), b_pro.reshape(B, PROPRIO_DIM), b_priv.reshape(B, -1)
        f_gi, f_u, f_logp = b_gi.reshape(B), b_u.reshape(B, 4), b_logp.reshape(B)
        f_adv, f_ret = adv.reshape(B), ret.reshape(B)
        mb = B // args.minibatches
        kls, clips, vls, pls, syms, anchors = [], [], [], [], [], []
        stop = False
        actor_learns = it >= warmup
        for epoch in range(args.epochs):
            perm = torch.randperm(B)
            for k in range(args.minibatches):
                idx = perm[k * mb:(k + 1) * mb]
                mean = actor(f_pts[idx], f_pro[idx])
                logp = squashed_gaussian_logp(mean, actor.log_std, f_u[idx])
                pg_loss, log_ratio, ratio = clipped_surrogate(logp, f_logp[idx], f_adv[idx], args.clip_coef)
                v = critic(f_priv[idx], f_gi[idx])
                v_loss = 0.5 * ((v - f_ret[idx]) ** 2).mean()
                loss = pg_loss + args.vf_coef * v_loss if actor_learns else args.vf_coef * v_loss
                if args.mirror_coef > 0 and actor_learns:
                    sym = mirror_loss(actor, f_pts[idx], f_pro[idx], mean)
                    loss = loss + args.mirror_coef * sym
                    syms.append(sym.item())
                if anchor is not None and actor_learns:
                    with torch.no_grad():
                        mean0 = anchor(f_pts[idx], f_pro[idx])
                    # KL(N(mean0, std) || N(mean, std)), summed over the actions
                    kl_src = (0.5 * ((mean - mean0) / torch.exp(actor.log_std).detach()) ** 2).sum(-1).mean()
                    loss = loss + args.anchor_coef * kl_src
                    anchors.append(kl_src.item())
                opt.zero_grad(set_to_none=True)
                loss.backward()
                # clip separately: the critic's gradient must not scale the actor's away
                torch.nn.utils.clip_grad_norm_(actor.parameters(), args.max_grad_norm)
                torch.nn.utils.clip_grad_norm_(critic.parameters(), args.max_grad_norm)
                opt.step()
                if args.min_log_std is not None:
                    with torch.no_grad():
                        actor.log_std.clamp_(min=args.min_log_std)
                with torch.no_grad():
                    kls.append(((ratio - 1) - log_ratio).mean().item())
                    clips.append(((ratio - 1).abs() > args.clip_coef).float().mean().item())
                    vls.append(v_loss.item())
                    pls.append(pg_loss.item())
                if args.target_kl and kls[-1] > args.target_kl:
                    stop = True
                    break
            if stop:
                break
        # normalisation statistics follow the data, after the update that used them
        if not freeze_norm and actor_learns:
            actor.update_norms(f_pts, f_pro)
        critic.norm.update(f_priv)
        global_step += B
        # ---- log ----
        outc = np.concatenate(ep_out) if ep_out else np.zeros(0, dtype=np.int64)
        n_ep = len(outc)
        scl = np.concatenate(ep_scale) if ep_scale else np.zeros(0)
        full = scl == 1.0
        scale_now = curriculum.scale
        if curriculum.update(outc, scl):
            log(f"curriculum: gaps now {curriculum.scale:.2f}x")
        tilt = np.concatenate(ep_tilt) if ep_tilt else np.zeros(0, dtype=np.int64)
        if priority is not None:
            priority.update(outc, tilt)
        wall = wall_prev + time.perf_counter() - t_start
        row = {
            "iteration": it + 1, "global_step": global_step, "wall_s": round(wall, 1),
            "env_steps_per_s": round(B / (time.perf_counter() - t_iter)),
            "episodes": n_ep,
            "success_rate": float(np.mean(outc == SUCCESS)) if n_ep else float("nan"),
            "success_rate_full": float(np.mean(outc[full] == SUCCESS)) if full.any() else float("nan"),
            "normalized_return_full": float(np.mean(np.concatenate(ep_nret)[full])) if full.any() else float("nan"),
            "gap_scale": scale_now,
            "collision_rate": float(np.mean(outc == COLLISION)) if n_ep else float("nan"),
            "timeout_rate": float(np.mean(outc == TIMEOUT)) if n_ep else float("nan"),
            "normalized_return": float(np.mean(np.concatenate(ep_nret))) if n_ep else float("nan"),
            "return": float(np.mean(np.concatenate(ep_ret))) if n_ep else float("nan"),
            "ep_length": float(np.mean(np.concatenate(ep_len))) if n_ep else float("nan"),
            "from_bank_frac": float(np.mean(np.concatenate(ep_bank))) if n_ep else float("nan"),
            "success_rate_bank": _rate(outc, np.concatenate(ep_bank) if n_ep else None, True),
            "success_rate_random": _rate(outc, np.concatenate(ep_bank) if n_ep else None, False),
            # gaps that need >= 45 deg of bank (tilt bins 3..5), all scales
            "success_rate_steep": _rate(outc, tilt >= 3 if n_ep else None, True),
            "steep_frac": float(np.mean(tilt >= 3)) if n_ep else float("nan"),
            "lr": lr, "approx_kl": float(np.mean(kls)), "clip_frac": float(np.mean(clips)),
            "value_loss": float(np.mean(vls)), "policy_loss": float(np.mean(pls)),
            "mirror_loss": float(np.mean(syms)) if syms else float("nan"),
            "anchor_kl": float(np.mean(anchors)) if anchors else float("nan"),
            "explained_variance": float(1.0 - torch.var(f_ret - b_val.reshape(B)) / (torch.var(f_ret) + 1e-8)),
            "std": float(torch.exp(actor.log_std.detach()).mean()),
            "rollout_s": round(t_update - t_iter, 2), "update_s": round(time.perf_counter() - t_update, 2),
        }
        last = row
        if progress:
            log(f"it {it + 1}/{args.iterations} steps {global_step:,} | {row['env_steps_per_s']:,} steps/s | "
                f"SR {row['success_rate']:.3f} (1x {row['success_rate_full']:.3f}, gaps {scale_now:.2f}x; IR {row['success_rate_bank']:.3f}; >45deg {row['success_rate_steep']:.3f}) coll {row['collision_rate']:.3f} ret {row['normalized_return']:.3f} "
                f"len {row['ep_length']:.0f} | kl {row['approx_kl']:.4f} std {row['std']:.3f} vloss {row['value_loss']:.3f} ev {row['explained_variance']:.2f} "
                + (f"mirror {row['mirror_loss']:.2e} " if syms else "")
                + (f"kl-to-source {row['anchor_kl']:.4f} " if anchors else "") +
                f"| rollout {row['rollout_s']}s update {row['update_s']}s")
        evaluate_now = args.eval_every > 0 and (it + 1) % args.eval_every == 0
        if evaluate_now:
            res = evaluate(TorchEvalPolicy(actor), env.gapset, episodes=args.eval_episodes, seed=args.eval_seed,
                           config=EnvConfig(max_episode_steps=args.max_episode_steps))
            row["eval_success_rate"] = res["success_rate"]
            log(f"eval at {global_step:,} steps: success {res['success_rate']:.3f} on {args.eval_episodes} "
                f"episodes (seed {args.eval_seed}); by bank angle "
                + " ".join(f"{k} {v['success_rate']:.2f}" for k, v in res["per_tilt_deg"].items()))
        writer.writerow(row)
        csv_f.flush()
        stopping = args.stop_at_steps is not None and global_step >= args.stop_at_steps
        if (it + 1) % args.checkpoint_every == 0 or it + 1 == args.iterations or evaluate_now or stopping:
            save_checkpoint(ckpt_path, actor, critic, opt, args, it + 1, global_step, wall, curriculum.level,
                            anchor=anchor)
        if evaluate_now:
            snap = out / "snapshots" / f"iter_{it + 1:04d}.pt"
            snap.parent.mkdir(exist_ok=True)
            shutil.copyfile(ckpt_path, snap)
    csv_f.close()
    elapsed = time.perf_counter() - t_start
    steps_done = global_step - start_iter * args.batch_size if start_iter else global_step
    return {"env_steps": global_step, "wall_s": wall_prev + elapsed,
            "env_steps_per_s": steps_done / max(elapsed, 1e-9), "last": last, "checkpoint": str(ckpt_path)}


def load_actor(run_dir: str | Path) -> tuple[PointPolicy, dict]:
    """The actor of a run's checkpoint, with its arguments."""
    ck = torch.load(checkpoint_file(run_dir), weights_only=False)
    a = ck["args"]
    ls = a["init_log_std"]
    actor = PointPolicy(tuple(a["point_widths"]), tuple(a["hidden"]), tuple(ls) if isinstance(ls, list) else ls)
    actor.load_state_dict(ck["actor"])
    actor.eval()
    return actor, ck


def load_point_actor(path: str | Path) -> tuple[PointPolicy, dict]:
    """A point actor from an exported model (.onnx), a teacher run / checkpoint or an ES snapshot, with
    what is known of its training (the metadata's ``training``, or the run's path and arguments). From a
    :mod:`training.mirror_side` file it is the actor inside, without the wrapper's record: what is trained
    from it and exported is a plain policy (wrap it again with `gaprt-train mirror-side`)."""
    if is_onnx(path):
        actor, training = point_actor_from_onnx(path)
        training = dict(training)
        if training.pop("mirror_side", None):
            training["unwrapped_from"] = str(path)  # the source flew wrapped; this actor is the plain one inside
        return actor, training
    ck_path = checkpoint_file(path)
    if ck_path.is_file() and torch.load(ck_path, weights_only=False, map_location="cpu").get("kind") in ("es", "point_dagger"):
        from .es import load_es_actor

        actor, ck = load_es_actor(ck_path)
        return actor, dict(ck["training"])
    actor, ck = load_actor(path)
    return actor, {"run": str(path), "args": ck["args"]}


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use `gaprt-train teacher`")
