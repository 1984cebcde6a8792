"""Evolution strategies on the deterministic policy: fine-tune the actor's last layers on what ships.

PPO improves the policy under its exploration noise; the teacher ships its deterministic mean
(tanh of the mean action), which PPO's updates move off its best point (docs/teacher-experiments.md,
sessions 10-11), and whose analytic gradient through the simulator is valid only within ~1e-6 of
the weights (training.diffsim, session 12). Antithetic evolution strategies see the deterministic
policy as it flies: each update draws ``pairs`` directions ε in the weights of the actor's last
``layers`` Linear layers and flies θ + σε and θ - σε on the same ``tasks`` episodes (common random
numbers: the difference between the two is the direction's effect, not the tasks'); the fitness of
an episode is success + ``w_return`` · normalised return. The step is Adam on the estimate
Σ (F+ - F-) ε / (2 σ pairs), the differences standardised. Every ``eval_every`` updates the
unperturbed policy flies the seeded evaluation episodes; those figures decide.
"""
from __future__ import annotations

import json
import time
from dataclasses import MISSING, asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch

from sim_bridge.env import EnvConfig, GapVecEnv
from sim_bridge.gapset import load_gapset

from .evaluate import evaluate
from .lookahead import clearance_margin
from .networks import PointPolicy
from .perturb_search import fly
from .ppo import TorchEvalPolicy, load_point_actor


@dataclass
class ESArgs:
    source: str  # .onnx or a teacher run / .pt checkpoint
    out: str
    gaps: str = "hard"
    pairs: int = 16  # antithetic direction pairs per update
    tasks: int = 256  # episodes each perturbed policy flies (the same for all)
    sigma: float = 0.0005  # perturbation std per weight (0.002 costs the perturbed copies ~10 points)
    lr: float = 1e-4  # Adam, on the weights
    layers: int = 1  # how many of the head's last Linear layers are searched
    w_return: float = 0.25
    w_margin: float = 0.0  # > 0: fly through a ghost wall and add w_margin * clip(clearance / margin_scale)
    margin_scale_m: float = 0.01
    steep_fraction: float = 0.0  # share of the tasks drawn from gaps needing >= steep_deg of bank
    steep_deg: float = 45.0
    horizon: int = 120  # control steps
    iterations: int = 60  # updates
    eval_every: int = 10
    eval_episodes: int = 1000
    eval_seed: int = 1
    seed: int = 0
    threads: int = 1


class PerturbedHead:
    """The actor with its last ``layers`` head layers replaced, per group of envs, by perturbed copies."""

    def __init__(self, actor: PointPolicy, layers: int):
        lin = [m for m in actor.head if isinstance(m, torch.nn.Linear)]
        if not 1 <= layers <= len(lin):
            raise ValueError(f"layers must be 1..{len(lin)}, got {layers}")
        self.actor = actor
        self.searched = lin[-layers:]
        cut = list(actor.head).index(self.searched[0])
        self.shared = actor.head[:cut]
        self.params = [p for m in self.searched for p in (m.weight, m.bias)]
        self.n = sum(p.numel() for p in self.params)

    def flat(self) -> torch.Tensor:
        return torch.cat([p.detach().reshape(-1) for p in self.params])

    def load(self, flat: torch.Tensor) -> None:
        i = 0
        with torch.no_grad():
            for p in self.params:
                p.copy_(flat[i:i + p.numel()].reshape(p.shape))
                i += p.numel()

    def unflatten(self, flat: torch.Tensor):
        """[G, n] -> per searched layer (weights [G, out, in], biases [G, out])."""
        out, i = [], 0
        for m in self.searched:
            w = flat[:, i:i + m.weight.numel()].reshape(-1, *m.weight.shape)
            i += m.weight.numel()
            b = flat[:, i:i + m.bias.numel()]
            i += m.bias.numel()
            out.append((w, b))
        return out

    @torch.no_grad()
    def actions(self, pts: np.ndarray, pro: np.ndarray, flat: torch.Tensor) -> np.ndarray:
        """Actions [G * M, 4] of G weight vectors ``flat`` [G, n], each on its block of M envs."""
        G = flat.shape[0]
        x = self.shared(self.actor.features(torch.from_numpy(pts), torch.from_numpy(pro)))
        x = x.reshape(G, -1, x.shape[-1])
        layers = self.unflatten(flat.float())
        for k, (w, b) in enumerate(layers):
            x = torch.baddbmm(b[:, None], x, w.transpose(1, 2))
            if k < len(layers) - 1:
                x = torch.nn.functional.elu(x)
        return torch.tanh(x + self.actor.mean_bias).reshape(-1, x.shape[-1]).numpy().astype(np.float64)


def fly_groups(head: PerturbedHead, env: GapVecEnv, tasks, flat: torch.Tensor, horizon: int,
               w_return: float, w_margin: float = 0.0, margin_scale_m: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Fly every weight vector of ``flat`` [G, n] on the same M tasks (``env`` has G * M envs);
    return (fitness, passed), each [G, M] per episode.

    Fitness: passed + ``w_return`` x normalised return; with ``w_margin`` > 0 (``env`` must have a
    ghost wall) passed x (1 + ``w_return`` x normalised return) + ``w_margin`` x clip(c / scale, -1, 1),
    c the episode's smallest clearance to the gap's edges (m; negative: by how much it missed;
    an episode that never reached the wall counts -1): a measure of how near a failure came to a
    pass and how far a pass stayed from a failure, where passed alone changes only by whole episodes."""
    G = flat.shape[0]
    obs, _ = env.reset(options={"tasks": tasks.take(np.tile(np.arange(len(tasks)), G))})
    _, ok, _, nret = fly(env, obs, lambda o, t: head.actions(o["gap_points"], o["proprio"], flat), horizon)
    if w_margin > 0.0:
        if not env.cfg.ghost_wall:
            raise ValueError("a margin fitness needs an env with ghost_wall=True")
        c = env.min_clearance
        ok = ok & (c > 0.0)
        fit = ok * (1.0 + w_return * nret) + w_margin * clearance_margin(c, margin_scale_m)
    else:
        fit = ok + w_return * nret
    return fit.reshape(G, -1), ok.reshape(G, -1)


def sample_tasks(env: GapVecEnv, rng: np.random.Generator, n: int, steep_fraction: float, steep_deg: float):
    """n tasks of the env's distribution, ``steep_fraction`` of them (rounded) among those whose gap
    needs at least ``steep_deg`` of bank (the rest uniform)."""
    k = int(round(n * steep_fraction))
    if k == 0:
        return env.tasks.sample(rng, n)
    for _ in range(4):  # draws of 8 n candidates; a rare steep share needs more than one
        cand = env.tasks.sample(rng, 8 * n)
        steep = np.rad2deg(env.task_tilt_rad(cand.gap_index, cand.roll_rad)) >= steep_deg
        if steep.sum() >= k and (~steep).sum() >= n - k:
            return cand.take(np.concatenate([np.flatnonzero(steep)[:k], np.flatnonzero(~steep)[: n - k]]))
    raise ValueError(f"too few tasks with {'>=' if steep.sum() < k else '<'} {steep_deg} deg of bank among "
                     f"{len(steep)} drawn ({int(steep.sum())} steep): lower --steep-fraction or change --steep-deg")


def actor_arch(actor: PointPolicy) -> dict:
    """The widths that rebuild ``actor``'s PointPolicy (an ONNX-read actor has no run arguments)."""
    lin = lambda seq: [m.out_features for m in seq if isinstance(m, torch.nn.Linear)]  # noqa: E731
    return {"point_widths": lin(actor.encoder.net), "hidden": lin(actor.head)[:-1]}


# snapshots of the point fine-tunes (``es``, ``point-dagger``): kind, arch, actor, training
FINE_TUNE_KINDS = ("es", "point_dagger")


def load_es_actor(path: str | Path) -> tuple[PointPolicy, dict]:
    """The actor of a point fine-tune's snapshot (``es_NNNNN.pt`` of ``gaprt-train es``, ``it_NNN.pt``
    of ``gaprt-train point-dagger``) or of a mean of them (``gaprt-train average``)."""
    ck = torch.load(path, weights_only=False, map_location="cpu")
    if ck.get("kind") not in FINE_TUNE_KINDS:
        raise ValueError(f"{path} is not a snapshot of `gaprt-train es` or `gaprt-train point-dagger`")
    a = ck["arch"]
    actor = PointPolicy(tuple(a["point_widths"]), tuple(a["hidden"]))
    actor.load_state_dict(ck["actor"])
    return actor.eval(), ck


def snapshot_path(out: Path, it: int, suffix: str) -> Path:
    return out / f"es_{it:05d}{suffix}"


def train(args: ESArgs, log=print) -> dict:
    """Run (or resume, from the last snapshot in ``args.out``) the search; every ``eval_every``
    updates write ``es_NNNNN.pt`` (state, to resume) and ``es_NNNNN.onnx`` (the policy, with the
    source's training metadata and this fine-tune's) and evaluate. Returns the history."""
    from .export import export_point_policy

    if args.pairs < 2 or args.tasks < 1 or args.iterations < 1 or args.eval_every < 1:
        raise ValueError("es needs --pairs >= 2, --tasks >= 1, --updates >= 1 and --eval-every >= 1")
    if not (args.sigma > 0 and args.lr > 0 and 0.0 <= args.steep_fraction <= 1.0):
        raise ValueError("es needs --sigma > 0, --lr > 0 and --steep-fraction in [0, 1]")
    if args.w_margin < 0 or args.margin_scale_m <= 0:
        raise ValueError("es needs --w-margin >= 0 and --margin-scale-cm > 0")
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    actor, source_training = load_point_actor(args.source)
    actor.eval()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    head = PerturbedHead(actor, args.layers)
    theta = head.flat().double()
    opt_m, opt_v = torch.zeros_like(theta), torch.zeros_like(theta)
    history, start, wall0 = [], 0, 0.0
    snaps = sorted(out.glob("es_*.pt"))
    if snaps:
        ck = torch.load(snaps[-1], weights_only=False)
        mine = {k: v for k, v in asdict(args).items() if k not in ("iterations", "eval_every", "threads")}
        # a run from before a setting existed ran with its default
        theirs = {**{f.name: f.default for f in fields(ESArgs) if f.default is not MISSING},
                  **{k: v for k, v in ck["args"].items()}}
        theirs = {k: v for k, v in theirs.items() if k not in ("iterations", "eval_every", "threads")}
        if mine != theirs:
            diff = sorted(k for k in mine if mine.get(k) != theirs.get(k))
            raise ValueError(f"{out} holds a run with other settings ({', '.join(diff)}); use another --out")
        theta, opt_m, opt_v = ck["theta"], ck["opt_m"], ck["opt_v"]
        rng.bit_generator.state = ck["rng"]
        history, start, wall0 = ck["history"], ck["iteration"], ck["wall_s"]
        log(f"resuming {out} at update {start}")
    prior = source_training.pop("fine_tune", None)  # a source that was itself fine-tuned keeps that record
    training = {**source_training,
                "fine_tune": {"method": "evolution strategies on the deterministic policy (gaprt-train es)",
                              "source": args.source, **{k: v for k, v in asdict(args).items()
                                                        if k not in ("source", "out", "threads")},
                              **({"source_fine_tune": prior} if prior else {})}}
    gapset = load_gapset(args.gaps)
    env = GapVecEnv(2 * args.pairs * args.tasks, gapset,
                    config=EnvConfig(max_episode_steps=args.horizon, informed_reset_prob=0.0,
                                     ghost_wall=args.w_margin > 0), autoreset=False)
    t0 = time.perf_counter() - wall0

    def snapshot(it):
        head.load(theta.float())
        r = evaluate(TorchEvalPolicy(actor), gapset, args.eval_episodes, seed=args.eval_seed)
        wall = round(time.perf_counter() - t0, 1)
        history.append({"iteration": it, "success_rate": r["success_rate"],
                        "normalized_return": r["normalized_return"], "wall_s": wall})
        log(f"[eval] update {it}: success {r['success_rate']:.3f} on {args.eval_episodes} seed-{args.eval_seed} "
            f"episodes ({wall:.0f} s)")
        meta = {**training, "fine_tune": {**training["fine_tune"], "updates": it, "wall_s": wall}}
        export_point_policy(actor, snapshot_path(out, it, ".onnx"), meta)
        tmp = snapshot_path(out, it, ".pt.tmp")
        torch.save({"kind": "es", "actor": actor.state_dict(), "arch": actor_arch(actor), "training": meta,
                    "theta": theta, "opt_m": opt_m, "opt_v": opt_v,
                    "rng": rng.bit_generator.state, "iteration": it, "args": asdict(args), "history": history,
                    "wall_s": wall}, tmp)
        tmp.rename(snapshot_path(out, it, ".pt"))

    if start == 0:
        snapshot(0)
    for it in range(start + 1, args.iterations + 1):
        ts = time.perf_counter()
        tasks = sample_tasks(env, rng, args.tasks, args.steep_fraction, args.steep_deg)
        eps = torch.from_numpy(rng.standard_normal((args.pairs, head.n)))
        flat = torch.cat([theta + args.sigma * eps, theta - args.sigma * eps])
        fit, passed = fly_groups(head, env, tasks, flat, args.horizon, args.w_return, args.w_margin,
                                 args.margin_scale_m)
        d = fit[: args.pairs].mean(1) - fit[args.pairs:].mean(1)  # [pairs]
        g = torch.from_numpy(d / (d.std() + 1e-12)) @ eps / (args.pairs * args.sigma)
        # Adam ascent
        opt_m.mul_(0.9).add_(0.1 * g)
        opt_v.mul_(0.999).add_(0.001 * g * g)
        step = args.lr * (opt_m / (1 - 0.9 ** it)) / ((opt_v / (1 - 0.999 ** it)).sqrt() + 1e-8)
        theta = theta + step
        log(json.dumps({"update": it, "success_perturbed": round(float(passed.mean()), 4),
                        "fitness": round(float(fit.mean()), 4), "pair_diff": round(float(np.abs(d).mean()), 5),
                        "step_norm": round(float(step.norm()), 5), "update_s": round(time.perf_counter() - ts, 2)}))
        if it % args.eval_every == 0 or it == args.iterations:
            snapshot(it)
    head.load(theta.float())
    return {"history": history}
