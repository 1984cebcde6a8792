"""Analytic policy gradient through the differentiable simulator: widen the margins of the passes.

PPO improves the policy under its exploration noise; the teacher ships its deterministic mean,
whose passes clear the hard gaps by a centimetre or two (docs/teacher-experiments.md). This
fine-tune optimises that deterministic policy directly: it flies a batch of episodes in
:mod:`training.diffsim` (the simulator's physics in torch, exact to float rounding) and
back-propagates through the closed loop of policy and dynamics

* a margin loss: ``huber(relu(margin - c) / margin)`` per episode, c the smallest clearance of
  the collider's cross-section inside the wall's slab to the gap's edges over the flight
  (negative at a collision, where the simulator's episode ends and so does the sum);
* a through loss: how far (m) the collider still is from being through the wall at the end;
* an anchor: the squared distance of the pre-squash mean action from the source policy's on
  the same observations.

Measured in session 12 (docs/teacher-experiments.md): the gradient is right, but only within
about 1e-6 of the weights (``scripts/apg_gradient_check.py``); a step of 1e-5 along it already
raises the loss, and 20 Adam updates at lr 3e-5 took session 9's ``point_hard.onnx`` from 71.9% to 57.8% of
seed 1. Truncating the back-propagation (``window``) shrinks the gradient 150-fold and moves the
limit to ~1e-5, no further. Kept for that check and as the record; ``gaprt-train es``, which
sees the policy through perturbations of a useful size, is the fine-tune to use.
"""
from __future__ import annotations

import copy
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from sim_bridge.env import EnvConfig, GapVecEnv
from sim_bridge.gapset import load_gapset
from sim_bridge.kernels import HALF_DIAGONAL_M

from .diffsim import DiffWorld, State
from .es import sample_tasks
from .evaluate import evaluate
from .networks import PointPolicy
from .ppo import TorchEvalPolicy, load_point_actor


@dataclass
class APGArgs:
    source: str  # .onnx or a teacher run / .pt checkpoint
    out: str
    gaps: str = "hard"
    batch: int = 256  # episodes per iteration
    horizon: int = 80  # control steps per episode at most (the policy's passes take 40-60)
    iterations: int = 300
    lr: float = 3e-5
    margin_m: float = 0.02  # clearance below which the margin loss charges, m
    w_margin: float = 1.0
    w_through: float = 1.0  # per m still to go at the end
    anchor_coef: float = 1.0  # on the squared pre-squash mean distance from the source
    grad_clip: float = 1.0
    window: int = 0  # control steps a gradient flows back through (0: the whole flight)
    min_bank_deg: float = 0.0  # train only on tasks whose gap needs at least this bank
    eval_every: int = 25
    eval_episodes: int = 1000
    eval_seed: int = 1
    seed: int = 0
    threads: int = 1


def rollout_loss(actor: PointPolicy, anchor: PointPolicy | None, world: DiffWorld, args: APGArgs) -> tuple[torch.Tensor, dict]:
    """Fly the world's episodes with the deterministic actor; return the loss and its parts."""
    B = world.center.shape[0]
    s, acc, last = world.initial, world.accel_body0, world.last_action0
    anchor_loss = torch.zeros((), dtype=torch.float64)
    done = torch.zeros(B, dtype=torch.bool)  # through the wall, or collided (the simulator's episode ends)
    through = torch.zeros(B, dtype=torch.bool)
    inf = torch.full((B,), float("inf"), dtype=torch.float64)
    min_clear = inf  # the smallest clearance of the flight so far (with its gradient)
    xc = None
    h = world.half_thickness + HALF_DIAGONAL_M  # the centre's x beyond which the collider is through
    steps = 0
    for t in range(args.horizon):
        if args.window and t % args.window == 0:  # truncated back-propagation through time
            s = State(*(x.detach() for x in (s.p, s.v, s.q, s.w, s.f)))
            acc, last = acc.detach(), last.detach()
        pts, pro = world.observe(s, acc, last)
        pts32, pro32 = pts.float(), pro.float()
        mean = actor(pts32, pro32)
        if anchor is not None and args.anchor_coef > 0:
            with torch.no_grad():
                ref = anchor(pts32, pro32)
            live = (~done).float()
            anchor_loss = anchor_loss + (((mean - ref) ** 2).sum(-1) * live).sum()
            steps += int(live.sum())
        a = torch.tanh(mean).double()
        cmd = world.command(a)
        for _ in range(world.n_sub):
            s = world.substep(s, cmd[:, 0], cmd[:, 1:])
            clear, xc = world.clearance(s)
            min_clear = torch.where(done, min_clear, torch.minimum(min_clear, clear))
            through = through | (~done & (xc.detach() > h))
            done = done | through | (clear.detach() <= 0.0)
        acc, last = world.accel_body(s), a
        if bool(done.all()):
            break
    hit = torch.isfinite(min_clear)
    deficit = torch.relu(args.margin_m - torch.where(hit, min_clear, torch.zeros_like(min_clear))) / args.margin_m
    margin_loss = torch.where(hit, torch.nn.functional.huber_loss(deficit, torch.zeros_like(deficit), reduction="none",
                                                                  delta=2.0), torch.zeros_like(deficit))
    through_loss = torch.where(done, torch.zeros_like(xc), torch.relu(h - xc))
    loss = (args.w_margin * margin_loss.mean() + args.w_through * through_loss.mean()
            + args.anchor_coef * anchor_loss / max(steps, 1))
    min_clear = min_clear.detach()
    hit = torch.isfinite(min_clear)
    parts = {"loss": float(loss.detach()), "margin": float(margin_loss.detach().mean()), "through_m": float(through_loss.detach().mean()),
             "anchor": float(anchor_loss.detach()) / max(steps, 1), "through_frac": float((through & (min_clear > 0)).float().mean()),
             "clear_p10_cm": float(torch.quantile(min_clear[hit], 0.1)) * 100 if hit.any() else float("nan"),
             "clear_med_cm": float(min_clear[hit].median()) * 100 if hit.any() else float("nan"),
             "collide_frac": float((min_clear <= 0).float().mean()), "steps": t + 1}
    return loss, parts


def train(args: APGArgs, log=print) -> dict:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    actor = load_point_actor(args.source)[0]
    anchor = copy.deepcopy(actor).eval()
    for p in anchor.parameters():
        p.requires_grad_(False)
    actor.train()
    opt = torch.optim.Adam([p for n, p in actor.named_parameters() if n != "log_std"], lr=args.lr)
    gapset = load_gapset(args.gaps)
    env = GapVecEnv(args.batch, gapset, config=EnvConfig(informed_reset_prob=0.0), autoreset=False)
    rng = np.random.default_rng(args.seed)
    history = []
    t0 = time.perf_counter()

    def run_eval(it):
        r = evaluate(TorchEvalPolicy(actor), gapset, args.eval_episodes, seed=args.eval_seed)
        history.append({"iteration": it, "success_rate": r["success_rate"], "wall_s": round(time.perf_counter() - t0, 1)})
        log(f"[eval] it {it} success {r['success_rate']:.3f}")
        torch.save({"actor": actor.state_dict(), "iteration": it, "args": asdict(args), "history": history},
                   out / f"apg_{it:05d}.pt")

    run_eval(0)
    for it in range(1, args.iterations + 1):
        tasks = sample_tasks(env, rng, args.batch, 1.0 if args.min_bank_deg > 0 else 0.0, args.min_bank_deg)
        env.reset(options={"tasks": tasks})
        world = DiffWorld(env)
        ts = time.perf_counter()
        loss, parts = rollout_loss(actor, anchor, world, args)
        opt.zero_grad()
        loss.backward()
        gn = float(torch.nn.utils.clip_grad_norm_(actor.parameters(), args.grad_clip))
        opt.step()
        parts.update(it=it, grad_norm=round(gn, 4), iter_s=round(time.perf_counter() - ts, 2))
        log(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in parts.items()}))
        if it % args.eval_every == 0:
            run_eval(it)
    return {"history": history}
