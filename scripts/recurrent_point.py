"""Does memory lift the point policy? DAgger of a GRU point policy from a fixed model's labels.

The feed-forward point teacher regressed onto the pixel student's actions (``gaprt-train point-dagger
--expert policy``, session 24) fits them closely (weighted loss 0.00044) and still passes no more than
before (+0.4 points over three seeds), while the student it imitates passes ~4 points more. This
script adds a branch with memory to a copy of the source teacher: pre-squash action = the
teacher's head(features) + MLP(GRU(features)), the branch's last layer zero, so the learner starts
as the teacher itself and the GRU learns a correction. It is trained by DAgger on the same labels
(the learner flies (1 - --expert-share) of the episodes with its memory, every state labelled by the
expert), everything trained but the normalisation. ``--no-memory`` is the control: the same
network with the GRU's state zeroed before every step (a feed-forward correction). Whole episodes are the training sequences
(back-propagation through up to 250 steps from a zero state). The learner is evaluated on seeded
``hard`` episodes after each iteration, and the mean of iterations --average-from..N at the end on
--final-seeds. A research tool: nothing here is exported or shipped.

    python scripts/recurrent_point.py --source models/point_hard.onnx --expert models/pixel.onnx \\
        --out runs/rp_gru --iterations 30 --json

Writes OUT/it_NNN.pt (weights, optimiser, history) and a row of OUT/progress.csv per iteration; run
the same command again to resume from the last iteration (the sample buffer starts empty then, which
the log says; other settings are refused).
"""
from __future__ import annotations

import argparse
import copy
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_bridge.env import EnvConfig, GapVecEnv  # noqa: E402
from sim_bridge.gapset import load_gapset  # noqa: E402
from training.evaluate import evaluate  # noqa: E402
from training.averaging import average_checkpoints  # noqa: E402
from training.lookahead import settle_episodes  # noqa: E402
from training.networks import PointPolicy, mlp  # noqa: E402
from training.point_dagger import PointDaggerArgs, PolicyExpert  # noqa: E402
from training.ppo import load_point_actor  # noqa: E402


RUN_FREE = ("iterations", "threads", "json", "final_seeds", "average_from")  # a resumed run may change these
FIELDS = ["iteration", "success_rate", "collect_success_learner", "collect_success_expert", "loss", "collect_s", "wall_s"]


def append_row(path: Path, row: dict) -> None:
    """One row of progress.csv (the header first when the file is new)."""
    new = not path.exists()
    with open(path, "a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS, restval="")
        if new:
            w.writeheader()
        w.writerow(row)


class RecurrentPointPolicy(nn.Module):
    """(gap points [B, 32, 3] body FRD m, proprio [B, 12]) -> the source's features f -> pre-squash action
    [B, 4] = source head(f) + MLP(GRU(f)); the MLP's last layer starts at zero (the source's function).
    ``memory=False`` zeroes the state before every step (the control)."""

    def __init__(self, source: PointPolicy, hidden: int = 128, head: tuple[int, ...] = (128,), memory: bool = True):
        super().__init__()
        self.base = copy.deepcopy(source)  # its normalisation (fixed), point encoder and head (trained)
        feat = self.base.encoder.out_dim + self.base.proprio_norm.mean.shape[0]
        self.hidden, self.memory = int(hidden), bool(memory)
        self.gru = nn.GRU(feat, self.hidden, num_layers=1)
        self.head = mlp([self.hidden, *head, 4], out_gain=0.0)

    def trainable(self) -> list[nn.Parameter]:
        return [*self.base.encoder.parameters(), *self.base.head.parameters(), *self.gru.parameters(),
                *self.head.parameters()]

    def step(self, pts: torch.Tensor, pro: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One control step from the state h [1, B, hidden]: (pre-squash action [B, 4], h_out)."""
        f = self.base.features(pts, pro)
        y, h = self.gru(f.unsqueeze(0), h if self.memory else torch.zeros_like(h))
        return self.base.head(f) + self.base.mean_bias + self.head(y[0]), h

    def sequence(self, pts: torch.Tensor, pro: torch.Tensor) -> torch.Tensor:
        """Whole episodes from a zero state: pts [B, T, 32, 3], pro [B, T, 12] -> pre-squash [B, T, 4]."""
        B, T = pro.shape[:2]
        f = self.base.features(pts.reshape(B * T, *pts.shape[2:]), pro.reshape(B * T, -1))
        if self.memory:
            y, _ = self.gru(f.reshape(B, T, -1).transpose(0, 1), torch.zeros(1, B, self.hidden))
            y = y.transpose(0, 1).reshape(B * T, -1)
        else:
            y, _ = self.gru(f.unsqueeze(0), torch.zeros(1, B * T, self.hidden))
            y = y[0]
        return (self.base.head(f) + self.base.mean_bias + self.head(y)).reshape(B, T, -1)


class EvalPolicy:
    """The learner's deterministic action, its memory reset at each episode batch, for ``evaluate``."""

    pixels = False

    def __init__(self, net: RecurrentPointPolicy):
        self.net, self.h = net, None

    def reset(self, n: int, mask=None) -> None:
        self.h = torch.zeros(1, n, self.net.hidden)

    def __call__(self, obs: dict, env) -> np.ndarray:
        with torch.no_grad():
            pre, self.h = self.net.step(torch.from_numpy(obs["gap_points"]), torch.from_numpy(obs["proprio"]), self.h)
        return torch.tanh(pre).numpy().astype(np.float64)


def collect(net: RecurrentPointPolicy, expert: PolicyExpert, env: GapVecEnv, tasks, share: float,
            rng: np.random.Generator, near_m: float, near_weight: float) -> tuple[dict, np.ndarray, np.ndarray]:
    """Fly ``tasks`` (``share`` of them by the expert), label every step with the expert's action.
    Returns the episodes as arrays [N, T, ...] (pts, pro, y, w: loss weight, 0 after the episode's end),
    per-episode success and who flew it."""
    n = len(tasks)
    obs, _ = env.reset(options={"tasks": tasks})
    expert.reset(n)
    pol = EvalPolicy(net)
    pol.reset(n)
    by_expert = rng.random(n) < share
    ok, done = np.zeros(n, bool), np.zeros(n, bool)
    steps = {k: [] for k in ("pts", "pro", "y", "w")}
    for _ in range(env.cfg.max_episode_steps):
        alive = env._active.copy()
        best, label = expert.act_and_label(obs, env)
        steps["pts"].append(obs["gap_points"].copy())
        steps["pro"].append(obs["proprio"].copy())
        steps["y"].append(label.astype(np.float32))
        steps["w"].append(np.where(alive, np.where(env.xg >= -near_m, near_weight, 1.0), 0.0).astype(np.float32))
        act = np.where(by_expert[:, None], best, pol(obs, env))
        obs, _, term, trunc, info = env.step(act)
        if settle_episodes(env, term, trunc, info, ok, done):
            break
    pad = env.cfg.max_episode_steps - len(steps["y"])  # every iteration's episodes as long: one batch mixes them
    return {k: np.pad(np.stack(v, axis=1), [(0, 0), (0, pad)] + [(0, 0)] * (v[0].ndim - 1))
            for k, v in steps.items()}, ok, by_expert


def train_epochs(net, opt, buf: list[dict], epochs: int, batch: int, rng: np.random.Generator) -> float:
    """Weighted MSE (summed over the 4 actions) of the squashed action on whole episodes."""
    eps = [(d, i) for d in buf for i in range(len(d["y"]))]
    losses = []
    for _ in range(epochs):
        order = rng.permutation(len(eps))
        for s in range(0, len(order), batch):
            chosen = [eps[j] for j in order[s:s + batch]]
            T = max(int(np.flatnonzero(d["w"][i] > 0).max()) + 1 for d, i in chosen)
            get = lambda k: torch.from_numpy(np.stack([d[k][i, :T] for d, i in chosen]))  # noqa: E731
            pts, pro, y, w = get("pts"), get("pro"), get("y"), get("w")
            err = (torch.tanh(net.sequence(pts, pro)) - y).pow(2).sum(-1)
            loss = (w * err).sum() / w.sum()
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(net.trainable(), 1.0)
            opt.step()
            losses.append(float(loss.detach()))
    return float(np.mean(losses))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", required=True, help="the feed-forward point policy whose features are copied (.onnx)")
    ap.add_argument("--expert", required=True, help="the model whose actions are the labels (e.g. models/pixel.onnx)")
    ap.add_argument("--out", required=True, help="run directory")
    ap.add_argument("--gaps", default="hard")
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--episodes", type=int, default=512, help="per iteration (default 512)")
    ap.add_argument("--expert-share", type=float, default=0.25, help="share of the episodes the expert flies (default 0.25)")
    ap.add_argument("--keep", type=int, default=4, help="iterations' episodes kept in the buffer (default 4)")
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--batch", type=int, default=64, help="episodes per gradient step (default 64)")
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--hidden", type=int, default=128)
    ap.add_argument("--no-memory", action="store_true", help="the control: the state zeroed before every step")
    ap.add_argument("--eval-episodes", type=int, default=1000)
    ap.add_argument("--eval-seed", type=int, default=1)
    ap.add_argument("--near-m", type=float, default=PointDaggerArgs.near_m,
                    help=f"samples this close in front of the wall, m, weigh --near-weight (default {PointDaggerArgs.near_m})")
    ap.add_argument("--near-weight", type=float, default=PointDaggerArgs.near_weight,
                    help=f"their loss weight (default {PointDaggerArgs.near_weight:g}; 1 elsewhere)")
    ap.add_argument("--average-from", type=int, default=10, help="first iteration of the final mean (default 10)")
    ap.add_argument("--final-seeds", default="1,2,3", help="seeds the final mean is evaluated on (default 1,2,3)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true", help="print one JSON object at the end")
    a = ap.parse_args(argv)
    if a.iterations < 1 or a.average_from < 1 or a.episodes < 1 or a.keep < 1:
        ap.error("--iterations, --average-from, --episodes and --keep must be >= 1")
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    source, _ = load_point_actor(a.source)
    net = RecurrentPointPolicy(source.eval(), hidden=a.hidden, memory=not a.no_memory)
    opt = torch.optim.Adam(net.trainable(), lr=a.lr)
    gapset = load_gapset(a.gaps)
    expert = PolicyExpert(a.expert, a.threads, a.seed)
    env = GapVecEnv(a.episodes, gapset, config=EnvConfig(informed_reset_prob=0.0), autoreset=False,
                    pixels=expert.pixels)
    history, start, t0 = [], 0, time.perf_counter()
    snaps = sorted(out.glob("it_*.pt"))
    if snaps:
        ck = torch.load(snaps[-1], weights_only=False)
        mine = {k: v for k, v in vars(a).items() if k not in RUN_FREE}
        theirs = {k: v for k, v in ck["args"].items() if k not in RUN_FREE}
        if mine != theirs:
            ap.error(f"{out} holds a run with other settings "
                     f"({', '.join(sorted(k for k in mine if mine[k] != theirs.get(k)))}); use another --out")
        net.load_state_dict(ck["actor"])
        opt.load_state_dict(ck["opt"])
        rng.bit_generator.state = ck["rng"]
        history, start = ck["history"], ck["iteration"]
        t0 -= history[-1]["wall_s"]
        print(f"resuming {out} at iteration {start} (the sample buffer starts empty)", file=sys.stderr)
    else:  # iteration 0: the source's function (the branch's last layer is zero)
        r = evaluate(EvalPolicy(net.eval()), gapset, a.eval_episodes, seed=a.eval_seed)
        history.append({"iteration": 0, "success_rate": r["success_rate"], "wall_s": 0.0})
        print(json.dumps(history[0]), file=sys.stderr, flush=True)
        (out / "progress.csv").unlink(missing_ok=True)
        append_row(out / "progress.csv", history[0])
    buf: list[dict] = []
    for it in range(start + 1, a.iterations + 1):
        tc = time.perf_counter()
        net.eval()
        eps, ok, by_exp = collect(net, expert, env, env.tasks.sample(rng, a.episodes), a.expert_share, rng,
                                  a.near_m, a.near_weight)
        buf = (buf + [eps])[-a.keep:]
        collect_s = time.perf_counter() - tc
        net.train()
        loss = train_epochs(net, opt, buf, a.epochs, a.batch, rng)
        net.eval()
        r = evaluate(EvalPolicy(net), gapset, a.eval_episodes, seed=a.eval_seed)
        row = {"iteration": it, "success_rate": r["success_rate"],
               "collect_success_learner": round(float(ok[~by_exp].mean()), 4) if (~by_exp).any() else None,
               "collect_success_expert": round(float(ok[by_exp].mean()), 4) if by_exp.any() else None,
               "loss": round(loss, 6), "collect_s": round(collect_s, 1), "wall_s": round(time.perf_counter() - t0, 1)}
        history.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
        append_row(out / "progress.csv", row)
        tmp = out / f"it_{it:03d}.pt.tmp"
        torch.save({"actor": net.state_dict(), "opt": opt.state_dict(), "rng": rng.bit_generator.state,
                    "history": history, "iteration": it, "args": vars(a)}, tmp)
        tmp.rename(out / f"it_{it:03d}.pt")
    first = min(a.average_from, a.iterations)
    mean = RecurrentPointPolicy(source, hidden=a.hidden, memory=not a.no_memory)
    mean.load_state_dict(average_checkpoints([out / f"it_{i:03d}.pt" for i in range(first, a.iterations + 1)])["actor"])
    mean.eval()
    final = {}
    for s in (int(x) for x in a.final_seeds.split(",") if x):
        final[s] = evaluate(EvalPolicy(mean), gapset, a.eval_episodes, seed=s)["success_rate"]
    res = {"memory": not a.no_memory, "history": history, "mean_of": [first, a.iterations],
           "mean_success_by_seed": final}
    print(json.dumps(res) if a.json else f"mean of iterations {first}-{a.iterations}: " +
          ", ".join(f"seed {s} {v:.3f}" for s, v in final.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
