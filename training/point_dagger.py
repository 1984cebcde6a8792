"""Expert iteration for the point policy: DAgger from the lookahead search (``training.lookahead``).

PPO improves the policy under its exploration noise and its updates move the deterministic policy
that ships off its best point (docs/teacher-experiments.md, sessions 10-12). The lookahead around
the deterministic policy is a better one (71% -> 86-88% of `hard`), but it needs the simulator as a
model. This module distils it back into a point policy of the same architecture: episodes are
flown by the learner (a share by the lookahead itself), every state is labelled with the
lookahead's action, and the learner is regressed onto the labels (weighted MSE on the squashed
action, heavier near the wall), starting from the source's weights and normalisation (kept fixed).
With ``rebase_every`` the lookahead's base policy becomes the latest learner, so the search starts
from a better policy each time (expert iteration); otherwise it stays the source. With ``expert =
"cem"`` the expert is the CEM-MPC over action-offset sequences around the base instead
(``training.sequence_cem``: planned at each episode's start, re-planned every 5 steps, labelling
every step, not only those near the wall). With ``expert = "policy"`` the labels are a fixed
policy's actions (:class:`PolicyExpert`), e.g. the pixel student's, which passes more than the teacher
it was distilled from (docs/teacher-experiments.md, session 24).
"""
from __future__ import annotations

import copy
import csv
import hashlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from sim_bridge.env import EnvConfig, GapVecEnv
from sim_bridge.gapset import load_gapset

from .es import actor_arch, sample_tasks
from .evaluate import evaluate
from .lookahead import LookaheadConfig, LookaheadPolicy, on_active, settle_episodes
from .ppo import TorchEvalPolicy, load_point_actor


@dataclass
class PointDaggerArgs:
    source: str  # the point policy to start from (.onnx, run, checkpoint, es snapshot)
    out: str
    gaps: str = "hard"
    iterations: int = 20
    episodes: int = 256  # per iteration
    expert_share: float = 0.25  # share of each iteration's episodes the expert flies itself
    expert: str = "lookahead"  # or "cem": the CEM-MPC around the base (training.sequence_cem); or "policy"
    expert_model: str | None = None  # with expert "policy": the ONNX whose actions are the labels (e.g. pixel.onnx)
    candidates: int = 32  # the lookahead's candidate actions per step; the CEM's population
    sigma: float = 0.1
    cem_knots: int = 16  # the CEM expert's plan: knots of cem_knot_steps control steps each
    cem_knot_steps: int = 5  # (1 x 80: two seeds' plans correlate 0.68 where 16 x 5 give 0.04, session 23)
    cem_mirror: str = ""  # "start" / "stuck": the CEM expert plans around the base's mirror image where it finds no pass;
    # "roll": around the mirror image where the gap is mirror-symmetric and rolled by > 0 (training.sequence_cem)
    near_m: float = 1.5
    rebase_every: int = 0  # 0: the lookahead's base stays the source
    capacity: int = 262144  # samples kept (first in, first out)
    epochs: int = 2
    batch: int = 4096
    lr: float = 1e-4
    near_weight: float = 4.0  # loss weight of samples within near_m of the wall (1 elsewhere)
    steep_fraction: float = 0.0  # share of each iteration's tasks among the gaps needing >= steep_deg of bank
    steep_deg: float = 45.0
    eval_episodes: int = 300
    eval_seed: int = 1
    seed: int = 0
    threads: int = 1


EXPERT_METHODS = {"lookahead": "expert iteration: DAgger from the lookahead search (gaprt-train point-dagger)",
                  "cem": "expert iteration: DAgger from the CEM-MPC over action-offset sequences "
                         "(gaprt-train point-dagger --expert cem)",
                  "policy": "DAgger from a fixed policy's actions "
                            "(gaprt-train point-dagger --expert policy --expert-model M)"}


class PolicyExpert:
    """A fixed policy as point-dagger's expert: every visited state is labelled with its action
    (normalised, [-1, 1]), and it flies its share of the episodes with the same action. Any ONNX the
    runtime flies (``gaprt.policy.OnnxPolicy``); a pixel model (GRU) sees the env's frames and keeps
    its memory along the flight the learner or it flies, from a zero state at each collection."""

    def __init__(self, path: str, threads: int = 1, seed: int = 0):
        from .evaluate import OnnxEvalPolicy

        self.policy = OnnxEvalPolicy(path, threads=threads)
        self.pixels = self.policy.pixels
        self.rng = np.random.default_rng(seed)  # draws nothing; a run's checkpoint keeps every expert's rng
        self.changed = self.searched = 0  # every label is the expert's own: changed_share 1

    def reset(self, n: int) -> None:
        self.policy.reset(n)

    def act_and_label(self, obs: dict, env) -> tuple[np.ndarray, np.ndarray]:
        a = np.asarray(self.policy(obs, env), dtype=np.float32)
        n = int(env._active.sum())
        self.changed += n
        self.searched += n
        return a, a


def method_name(fine_tune: dict) -> str:
    """What a point-dagger run's ``fine_tune`` metadata says it was, from its expert (runs before
    the CEM expert: the lookahead)."""
    return EXPERT_METHODS.get(fine_tune.get("expert", "lookahead"), fine_tune.get("method", "fine-tune"))


def _actions(actor, pts, pro):
    return torch.tanh(actor(torch.from_numpy(pts), torch.from_numpy(pro)))


def regress(actor, opt, P, R, Y, W, epochs: int, batch: int) -> list[float]:
    """``epochs`` passes in random minibatches of ``batch`` over the samples (gap points P, proprio R,
    labels Y: squashed actions, weights W; torch tensors): the weighted MSE on the squashed action.
    Returns each step's loss."""
    losses = []
    for _ in range(epochs):
        perm = torch.randperm(len(Y))
        for s in range(0, len(Y), batch):
            b = perm[s:s + batch]
            err = ((_actions(actor, P[b].numpy(), R[b].numpy()) - Y[b]) ** 2).sum(-1)
            loss = (W[b] * err).sum() / W[b].sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
    return losses


def collect(learner_policy, expert, env: GapVecEnv, tasks, expert_share: float,
            rng: np.random.Generator, horizon: int, near_m: float):
    """Fly ``tasks``: a share by the expert, the rest by the learner; label every visited state with
    the expert's action. Returns (gap_points, proprio, labels, near, passed-per-episode, expert_flown)."""
    n = len(tasks)
    obs, _ = env.reset(options={"tasks": tasks})
    if isinstance(expert, PolicyExpert):  # a model with memory starts each collection from a zero state
        expert.reset(n)                      # (the searches plan afresh at step 0 by themselves)
    by_expert = rng.random(n) < expert_share
    P, R, Y, NR = [], [], [], []
    done = np.zeros(n, dtype=bool)
    ok = np.zeros(n, dtype=bool)
    for _ in range(horizon):
        alive = np.flatnonzero(env._active)
        best, label = expert.act_and_label(obs, env)
        P.append(obs["gap_points"][alive].copy())
        R.append(obs["proprio"][alive].copy())
        Y.append(label[alive].astype(np.float32))
        NR.append(env.xg[alive] >= -near_m)
        act = np.where(by_expert[:, None], best, learner_policy(obs, env))
        obs, _, term, trunc, info = env.step(act)
        if settle_episodes(env, term, trunc, info, ok, done):
            break
    return (np.concatenate(P), np.concatenate(R), np.concatenate(Y), np.concatenate(NR), ok, by_expert)


BUFFER_KEYS = ("pts", "pro", "y", "w")  # gap points, proprioception, labels, loss weights


def buffer_path(out: Path, iteration: int) -> Path:
    """Where the sample buffer after ``iteration`` is kept (beside ``it_NNN.pt``)."""
    return out / f"buffer_{iteration:03d}.npz"


def save_buffer(path: Path, buf: dict) -> None:
    """Write the sample buffer (one array per iteration's collection and key), atomically (a resume
    then trains on the same samples as an uninterrupted run)."""
    tmp = path.with_name(path.stem + ".tmp.npz")
    arrays = {f"{k}_{i}": v for k, vs in buf.items() for i, v in enumerate(vs)}
    np.savez(tmp, chunks=np.int64(len(buf["y"])), **arrays)
    tmp.rename(path)


def load_buffer(path: Path) -> dict | None:
    """The buffer :func:`save_buffer` wrote, or None where there is no such file."""
    if not path.exists():
        return None
    with np.load(path) as z:
        n = int(z["chunks"])
        return {k: [z[f"{k}_{i}"] for i in range(n)] for k in BUFFER_KEYS}


def _sha256(path: str) -> str:
    """Hex SHA-256 of a file's bytes (a resumed run's fixed expert is identified by it, not its path)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def train(args: PointDaggerArgs, log=print) -> dict:
    """Run the expert iteration; per iteration write ``it_NNN.onnx`` and a row of ``progress.csv``."""
    from .export import export_point_policy

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    learner, source_training = load_point_actor(args.source)
    prior = source_training.pop("fine_tune", None)  # a source that was itself fine-tuned keeps that record
    learner.train()
    base = copy.deepcopy(learner).eval()
    snaps = sorted(out.glob("it_*.pt"))
    ck = torch.load(snaps[-1], weights_only=False) if snaps else None
    expert_sha = _sha256(args.expert_model) if args.expert_model else None
    if ck is not None:
        mine = {k: v for k, v in asdict(args).items() if k not in ("iterations", "threads")}
        theirs = {"expert": "lookahead", "steep_fraction": 0.0, "steep_deg": 45.0,  # runs from before these fields
                  "cem_knots": 16, "cem_knot_steps": 5, "expert_model": None, "cem_mirror": "",
                  **{k: v for k, v in ck["args"].items() if k not in ("iterations", "threads")}}
        if ck.get("expert_sha256") and args.expert_model and theirs.get("expert_model"):
            if expert_sha != ck["expert_sha256"]:  # the file, not its path, decides
                raise ValueError(f"{out} was labelled by another --expert-model ({theirs['expert_model']}, sha256 "
                                 f"{ck['expert_sha256'][:12]}; {args.expert_model} is {expert_sha[:12]}); use another --out")
            theirs["expert_model"] = args.expert_model
        if mine != theirs:
            diff = sorted(k for k in mine if mine.get(k) != theirs.get(k))
            raise ValueError(f"{out} holds a run with other settings ({', '.join(diff)}); use another --out")
    gapset = load_gapset(args.gaps)
    if args.expert == "policy" and args.rebase_every:
        raise ValueError("rebase_every needs a search around a base (expert lookahead or cem); a fixed model has none")
    # a fixed model is loaded first: the env renders frames for a pixel one
    expert = PolicyExpert(args.expert_model, args.threads, args.seed) if args.expert == "policy" else None
    env = GapVecEnv(args.episodes, gapset, config=EnvConfig(informed_reset_prob=0.0), autoreset=False,
                    pixels=bool(expert and expert.pixels))
    sample_tasks(env, np.random.default_rng(0), args.episodes, args.steep_fraction, args.steep_deg)  # fail now, not later
    base_policy = TorchEvalPolicy(base)
    if args.expert == "cem":  # re-plans every 5 steps from the learner's states; an episode is planned at its start
        from .sequence_cem import CEMConfig, SequenceCEM

        expert = SequenceCEM(lambda o: base_policy(o, None), CEMConfig(
            population=args.candidates, elites=max(1, args.candidates // 8), sigma=args.sigma, replan_every=5,
            knots=args.cem_knots, knot_steps=args.cem_knot_steps, mirror=args.cem_mirror, seed=args.seed))
    elif args.expert == "policy":
        pass  # loaded above
    elif args.expert == "lookahead":
        la_cfg = LookaheadConfig(candidates=args.candidates, sigma=args.sigma, near_m=args.near_m, seed=args.seed)
        expert = LookaheadPolicy(lambda obs, env: on_active(lambda o: base_policy(o, env), obs, env), gapset, la_cfg)
    else:
        raise ValueError(f"unknown expert {args.expert!r} (lookahead, cem or policy)")
    opt = torch.optim.Adam([p for n, p in learner.named_parameters() if n != "log_std"], lr=args.lr)
    buf = {k: [] for k in BUFFER_KEYS}
    fields = ["iteration", "success_rate", "collect_success_learner", "collect_success_expert", "samples",
              "changed_share", "loss", "collect_s", "train_s", "wall_s"]
    if ck is not None:  # resume: the learner, its optimiser, the base, the rngs and the sample buffer
        learner.load_state_dict(ck["actor"])
        base.load_state_dict(ck["base"])
        opt.load_state_dict(ck["opt"])
        rng.bit_generator.state = ck["rng"]
        expert.rng.bit_generator.state = ck["expert_rng"]
        if "torch_rng" in ck:
            torch.set_rng_state(ck["torch_rng"])
        history, start = ck["history"], ck["iteration"]
        t0 = time.perf_counter() - history[-1]["wall_s"]
        buf = load_buffer(buffer_path(out, start))
        kept = ("the sample buffer as it was" if buf
                else f"the sample buffer starts empty: no {buffer_path(out, start).name}")
        buf = buf or {k: [] for k in BUFFER_KEYS}
        log(f"resuming {out} at iteration {start} ({kept})")
    else:
        history, start = [], 0
        t0 = time.perf_counter()
        r = evaluate(TorchEvalPolicy(learner.eval()), gapset, args.eval_episodes, seed=args.eval_seed)
        history.append({"iteration": 0, "success_rate": r["success_rate"], "wall_s": 0.0})
        log(f"[eval] iteration 0: success {r['success_rate']:.3f} on {args.eval_episodes} seed-{args.eval_seed} "
            f"episodes")
        with open(out / "progress.csv", "w", newline="") as fh:
            csv.writer(fh).writerow(fields)
    for it in range(start + 1, args.iterations + 1):
        tc = time.perf_counter()
        tasks = sample_tasks(env, rng, args.episodes, args.steep_fraction, args.steep_deg)
        ch0, se0 = expert.changed, expert.searched
        learner.eval()
        pts, pro, y, near, ok, by_exp = collect(TorchEvalPolicy(learner), expert, env, tasks, args.expert_share,
                                                rng, env.cfg.max_episode_steps, args.near_m)
        collect_s = time.perf_counter() - tc
        w = np.where(near, args.near_weight, 1.0).astype(np.float32)
        for k, v in (("pts", pts), ("pro", pro), ("y", y), ("w", w)):
            buf[k].append(v)
        size = sum(len(b) for b in buf["y"])
        while size - len(buf["y"][0]) >= args.capacity:
            size -= len(buf["y"][0])
            for k in buf:
                buf[k].pop(0)
        P, R, Y, W = (torch.from_numpy(np.concatenate(buf[k])) for k in BUFFER_KEYS)
        tt = time.perf_counter()
        learner.train()
        losses = regress(learner, opt, P, R, Y, W, args.epochs, args.batch)
        train_s = time.perf_counter() - tt
        learner.eval()
        r = evaluate(TorchEvalPolicy(learner), gapset, args.eval_episodes, seed=args.eval_seed)
        wall = time.perf_counter() - t0
        row = {"iteration": it, "success_rate": r["success_rate"],
               "collect_success_learner": round(float(ok[~by_exp].mean()), 4) if (~by_exp).any() else None,
               "collect_success_expert": round(float(ok[by_exp].mean()), 4) if by_exp.any() else None,
               "samples": len(Y), "changed_share": round((expert.changed - ch0) / max(1, expert.searched - se0), 4),
               "loss": round(float(np.mean(losses)), 6), "collect_s": round(collect_s, 1),
               "train_s": round(train_s, 1), "wall_s": round(wall, 1)}
        history.append(row)
        with open(out / "progress.csv", "a", newline="") as fh:
            csv.writer(fh).writerow([row[f] for f in fields])
        log(json.dumps(row))
        meta = {**source_training, "fine_tune": {"method": EXPERT_METHODS[args.expert],
                                                 **{k: v for k, v in asdict(args).items() if k not in ("out", "threads")},
                                                 "iterations_done": it, "wall_s": round(wall, 1),
                                                 **({"source_fine_tune": prior} if prior else {})}}
        if args.rebase_every and it % args.rebase_every == 0:
            base.load_state_dict(learner.state_dict())
            log(f"iteration {it}: the expert's base is now the learner")
        export_point_policy(learner, out / f"it_{it:03d}.onnx", meta)
        tmp = out / f"it_{it:03d}.pt.tmp"
        torch.save({"kind": "point_dagger", "arch": actor_arch(learner), "actor": learner.state_dict(),
                    "base": base.state_dict(),
                    "opt": opt.state_dict(), "rng": rng.bit_generator.state,
                    "expert_rng": expert.rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                    "args": asdict(args), "iteration": it,
                    "expert_sha256": expert_sha,
                    "history": history, "training": meta}, tmp)
        save_buffer(buffer_path(out, it), buf)  # before the snapshot: a snapshot always has its buffer
        tmp.rename(out / f"it_{it:03d}.pt")
        buffer_path(out, it - 1).unlink(missing_ok=True)
    return {"history": history}
