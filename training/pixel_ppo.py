"""The paper's pixel-RL baseline: PPO directly from pixels, with the student's network.

The actor is the distillation student (:class:`training.student.PixelPolicy`: CNN on depth +
mask, proprioception, one GRU layer, MLP head) with a learned, state-independent log std;
the critic is the teacher's (privileged state, asymmetric), so the baseline differs from the
teacher only in what the actor sees. The task, reward, informed reset and curriculum are the
teacher's (:class:`training.ppo.PPOArgs`, :func:`training.ppo.make_env` with ``pixels=True``).

Recurrence: each iteration collects ``num_steps`` steps of ``num_envs`` envs; the GRU state
at the start of each env's chunk is stored, and the update replays every chunk from it
(truncated backpropagation through ``num_steps``), zeroing the state at episode starts
(``PixelPolicy.sequence``). Minibatches are sets of whole chunks.

Checkpoints (``OUT/checkpoint.pt``, key ``pixel_rl``) resume, and ``gaprt-train export``
writes them as a pixel policy, like a distilled student.
"""
from __future__ import annotations

import csv
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from gaprt.contract import HOVER_ACTION, IMAGE_SHAPE, PROPRIO_DIM
from sim_bridge.env import COLLISION, SUCCESS, GapVecEnv

from .networks import ValueNet, squashed_gaussian_logp
from .runlog import checkpoint_file
from .ppo import GapCurriculum, PPOArgs, clipped_surrogate, gae, make_env, resume_checkpoint, save_checkpoint
from .student import PixelPolicy


@dataclass
class PixelPPOArgs(PPOArgs):
    """The teacher's arguments, with pixel-sized defaults (rendering is the cost)."""

    num_envs: int = 64
    steps: int = 2_000_000
    minibatches: int = 4
    lr: float = 3e-4
    init_log_std: float | tuple[float, ...] = -1.6
    out: str = "runs/pixel_rl"
    checkpoint_every: int = 10
    hidden_gru: int = 128
    eval_every: int = 0  # the pixel-RL loop does not evaluate in-run (use gaprt-train evaluate)


class PixelActor(nn.Module):
    """The student network plus the exploration log std (pre-squash Gaussian)."""

    def __init__(self, hidden: int, init_log_std):
        super().__init__()
        self.policy = PixelPolicy(hidden, init_action=torch.tensor(HOVER_ACTION, dtype=torch.float32))
        self.log_std = nn.Parameter(torch.full((4,), 1.0) * torch.as_tensor(init_log_std, dtype=torch.float32))


def load_pixel_rl(run_dir: str | Path) -> tuple[PixelPolicy, dict]:
    """The deterministic student network of a pixel-RL run, with its checkpoint."""
    ck = torch.load(checkpoint_file(run_dir), weights_only=False, map_location="cpu")
    actor = PixelActor(ck["args"]["hidden_gru"], ck["args"]["init_log_std"])
    actor.load_state_dict(ck["pixel_rl"])
    return actor.policy.eval(), ck


def train_pixel_rl(args: PixelPPOArgs, log=print) -> dict:
    """Run (or resume) PPO from pixels. Writes ``out/checkpoint.pt``, ``out/progress.csv``."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(args.torch_threads)
    torch.manual_seed(args.seed)
    env = make_env(args, pixels=True)
    actor = PixelActor(args.hidden_gru, args.init_log_std)
    critic = ValueNet(GapVecEnv.PRIVILEGED_DIM, len(env.gapset.gaps), args.critic_hidden)
    opt = torch.optim.Adam(list(actor.parameters()) + list(critic.parameters()), lr=args.lr, eps=1e-5)
    ck_path = out / "checkpoint.pt"
    start_it, step, wall_prev, level = 0, 0, 0.0, None
    state = resume_checkpoint(ck_path, actor, critic, opt, actor_key="pixel_rl")
    if state is not None:
        start_it, step, wall_prev, level = state
        log(f"resumed from {ck_path} at iteration {start_it}, {step:,} env steps")
    (out / "args.json").write_text(json.dumps(asdict(args), indent=2))
    curriculum = GapCurriculum(env, args.curriculum_threshold, args.curriculum_full_prob, level)
    pol = actor.policy
    N, T = args.num_envs, args.num_steps
    obs, _ = env.reset(seed=args.seed + 1000 * start_it)
    priv = env.privileged()
    h = pol.initial_state(N)
    new_ep = torch.ones(N, dtype=torch.bool)  # the next step is an episode's first
    b_img = torch.zeros((N, T, *IMAGE_SHAPE))
    b_pro = torch.zeros((N, T, PROPRIO_DIM))
    b_start = torch.zeros((N, T), dtype=torch.bool)
    b_priv = torch.zeros((T, N, priv.shape[1]))
    b_gi = torch.zeros((T, N), dtype=torch.long)
    b_u, b_logp = torch.zeros((N, T, 4)), torch.zeros((N, T))
    b_rew, b_done, b_val = torch.zeros((T, N)), torch.zeros((T, N)), torch.zeros((T, N))
    csv_path = out / "progress.csv"
    fields = ["iteration", "global_step", "wall_s", "env_steps_per_s", "frames_per_s", "episodes", "success_rate",
              "success_rate_full", "normalized_return_full", "gap_scale", "collision_rate", "normalized_return",
              "approx_kl", "value_loss", "std"]
    new_file = not csv_path.exists()
    csv_f = open(csv_path, "a", newline="")
    writer = csv.DictWriter(csv_f, fieldnames=fields, extrasaction="ignore")
    if new_file:
        writer.writeheader()
    t0 = time.perf_counter()
    iterations = max(1, args.steps // (N * T))
    row: dict = {}
    for it in range(start_it, iterations):
        t_it = time.perf_counter()
        lr = args.lr * (0.1 + 0.9 * (1.0 - it / iterations))
        for g in opt.param_groups:
            g["lr"] = lr
        h0 = h.clone()
        outc, nret, scl = [], [], []
        with torch.no_grad():
            std = torch.exp(actor.log_std)
            for t in range(T):
                img, pro = torch.from_numpy(obs["image"]), torch.from_numpy(obs["proprio"])
                h = h * (~new_ep).float().view(1, N, 1)  # zero the state of the envs that start an episode
                mean, h = pol.sequence(img[:, None], pro[:, None], h)
                mean = mean[:, 0]
                u = mean + std * torch.randn_like(mean)
                b_img[:, t], b_pro[:, t], b_start[:, t], b_u[:, t] = img, pro, new_ep, u
                b_logp[:, t] = squashed_gaussian_logp(mean, actor.log_std, u)
                pv, gi = torch.from_numpy(priv), torch.from_numpy(env.gap_index)
                b_priv[t], b_gi[t], b_val[t] = pv, gi, critic(pv, gi)
                obs, rew, term, trunc, info = env.step(torch.tanh(u).numpy())
                rew = torch.from_numpy(rew)
                if trunc.any():  # bootstrap the time limit with the value of the final state
                    ti = np.flatnonzero(trunc)
                    rew[ti] += args.gamma * critic(torch.from_numpy(info["final_privileged"][ti]),
                                                   torch.from_numpy(info["episode"]["gap_index"][ti]))
                b_rew[t] = rew
                done = term | trunc
                b_done[t] = torch.from_numpy(done.astype(np.float32))
                new_ep = torch.from_numpy(done)
                priv = env.privileged()
                if "episode" in info:
                    m, e = info["_final"], info["episode"]
                    outc.append(e["outcome"][m])
                    nret.append(e["normalized_return"][m])
                    scl.append(e["gap_scale"][m])
            next_val = critic(torch.from_numpy(priv), torch.from_numpy(env.gap_index))
        adv = gae(b_rew, b_val, b_done, next_val, args.gamma, args.gae_lambda).T  # [N, T]
        ret = adv + b_val.T
        t_upd = time.perf_counter()
        per = max(1, N // args.minibatches)
        kls, vls = [], []
        for _ in range(args.epochs):
            perm = torch.randperm(N)
            for k in range(0, N, per):
                idx = perm[k:k + per]
                mean, _ = pol.sequence(b_img[idx], b_pro[idx], h0[:, idx], b_start[idx])
                logp = squashed_gaussian_logp(mean, actor.log_std, b_u[idx])
                pg, log_ratio, ratio = clipped_surrogate(logp, b_logp[idx], adv[idx], args.clip_coef)
                v = critic(b_priv[:, idx].transpose(0, 1).reshape(-1, priv.shape[1]),
                           b_gi[:, idx].T.reshape(-1)).reshape(len(idx), T)
                v_loss = 0.5 * ((v - ret[idx]) ** 2).mean()
                opt.zero_grad(set_to_none=True)
                (pg + args.vf_coef * v_loss).backward()
                nn.utils.clip_grad_norm_(actor.parameters(), args.max_grad_norm)
                nn.utils.clip_grad_norm_(critic.parameters(), args.max_grad_norm)
                opt.step()
                kls.append(((ratio - 1) - log_ratio).mean().item())
                vls.append(v_loss.item())
        pol.update_norms(b_pro)
        critic.norm.update(b_priv.reshape(-1, priv.shape[1]))
        step += N * T
        o = np.concatenate(outc) if outc else np.zeros(0, np.int64)
        s = np.concatenate(scl) if scl else np.zeros(0)
        r = np.concatenate(nret) if nret else np.zeros(0)
        full = s == 1.0
        scale_now = curriculum.scale
        if curriculum.update(o, s):
            log(f"curriculum: gaps now {curriculum.scale:.2f}x")
        wall = wall_prev + time.perf_counter() - t0
        dt = time.perf_counter() - t_it
        row = {"iteration": it + 1, "global_step": step, "wall_s": round(wall, 1),
               "env_steps_per_s": round(N * T / dt), "frames_per_s": round(N * T / (t_upd - t_it)),
               "episodes": len(o), "success_rate": float(np.mean(o == SUCCESS)) if len(o) else float("nan"),
               "success_rate_full": float(np.mean(o[full] == SUCCESS)) if full.any() else float("nan"),
               "normalized_return_full": float(np.mean(r[full])) if full.any() else float("nan"),
               "gap_scale": scale_now,
               "collision_rate": float(np.mean(o == COLLISION)) if len(o) else float("nan"),
               "normalized_return": float(np.mean(r)) if len(o) else float("nan"),
               "approx_kl": float(np.mean(kls)), "value_loss": float(np.mean(vls)),
               "std": float(torch.exp(actor.log_std.detach()).mean())}
        writer.writerow(row)
        csv_f.flush()
        log(f"it {it + 1}/{iterations} steps {step:,} | {row['env_steps_per_s']:,} steps/s "
            f"(collect {row['frames_per_s']:,} frames/s) | SR {row['success_rate']:.3f} "
            f"(1x {row['success_rate_full']:.3f}, gaps {scale_now:.2f}x) ret {row['normalized_return']:.3f} | "
            f"kl {row['approx_kl']:.4f} vloss {row['value_loss']:.3f} std {row['std']:.3f}")
        if (it + 1) % args.checkpoint_every == 0 or it + 1 == iterations:
            save_checkpoint(ck_path, actor, critic, opt, args, it + 1, step, wall, curriculum.level, actor_key="pixel_rl")
    csv_f.close()
    elapsed = time.perf_counter() - t0
    done_steps = step - start_it * N * T
    return {"env_steps": step, "wall_s": wall_prev + elapsed, "env_steps_per_s": done_steps / max(elapsed, 1e-9),
            "last": row, "checkpoint": str(ck_path)}
