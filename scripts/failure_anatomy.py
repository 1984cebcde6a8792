"""Where along its flight does the student lose a gap it fails? The driver (a pixel or point model)
flies the episodes while the CEM-MPC around the point teacher labels every state it flies into, as
in `gaprt-train distill --teacher-cem` (re-planned every --replan-every steps from the driver's
state). The simulator is deterministic, so a plan that scores a pass from a state is a flight that
passes from there: the last step at which the expert held such a plan is the point after which the
driver's own flight was lost, as far as the expert can see. Reported for the failed episodes: where
that point lies (by signed distance along the wall normal, < 0 in front; "never" if no plan from
the driver's states ever passed), and for all episodes the mean square difference between the
driver's action and the expert's label by that distance, passed and failed apart. Session 28.

    python scripts/failure_anatomy.py --driver models/pixel.onnx --teacher models/point_hard.onnx --episodes 300 --json
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_bridge.env import EnvConfig, GapVecEnv  # noqa: E402
from sim_bridge.gapset import load_gapset  # noqa: E402
from training.evaluate import OnnxEvalPolicy, tilt_bins  # noqa: E402
from training.lookahead import settle_episodes  # noqa: E402
from training.sequence_cem import CEMConfig, SequenceCEM  # noqa: E402

EDGES_M = (-np.inf, -2.0, -1.0, -0.5, -0.25, 0.0, np.inf)  # signed distance along the wall normal, m


def bin_names() -> list[str]:
    return [f"[{lo:g}, {hi:g}) m" for lo, hi in zip(EDGES_M[:-1], EDGES_M[1:])]


def fly(driver: OnnxEvalPolicy, expert: SequenceCEM, env: GapVecEnv, tasks) -> dict:
    """Fly ``tasks`` with the driver, the expert labelling each step; per step [T, N]: alive, wall
    distance (m), the expert's last plan score (> 1: a pass) and whether it was (re-)planned at that
    step, the driver's and the expert's actions [T, N, 4]; per episode the success."""
    n = len(tasks)
    obs, _ = env.reset(options={"tasks": tasks})
    driver.reset(n)
    expert.reset(n)
    ok, done = np.zeros(n, bool), np.zeros(n, bool)
    rec = {k: [] for k in ("alive", "xg", "score", "fresh", "driver", "label")}
    for _ in range(env.cfg.max_episode_steps):
        rec["alive"].append(env._active.copy())
        rec["xg"].append(env.xg.copy())
        _, label = expert.act_and_label(obs, env)
        rec["score"].append(expert.scores.copy())
        rec["fresh"].append(expert.t0 == env.steps)  # (re-)planned at this step
        a = driver(obs, env)
        rec["driver"].append(a)
        rec["label"].append(label)
        obs, _, term, trunc, info = env.step(a)
        if settle_episodes(env, term, trunc, info, ok, done):
            break
    return {**{k: np.stack(v) for k, v in rec.items()}, "ok": ok}


def episode_losses(f: dict) -> tuple[np.ndarray, np.ndarray]:
    """Per episode: the last step at which a plan made from the driver's state passed (-1: none),
    and the wall distance there (m; NaN: none)."""
    alive, xg, score = f["alive"], f["xg"], f["score"]
    passing = alive & f["fresh"] & (score > 1.0)  # a plan made at this step from the driver's state passes
    T = np.arange(len(alive))[:, None]
    last = np.where(passing, T, -1).max(0)
    lost_xg = np.where(last >= 0, xg[np.maximum(last, 0), np.arange(xg.shape[1])], np.nan)
    return last, lost_xg


def summarise(f: dict, tilt_deg: np.ndarray) -> dict:
    """The point of loss of each failed episode by wall distance, and the driver-label gap."""
    alive, xg, ok = f["alive"], f["xg"], f["ok"]
    names = bin_names()
    planned = alive & f["fresh"]
    last, lost_xg = episode_losses(f)
    T = np.arange(len(alive))[:, None]
    fail = ~ok
    never, lost = fail & (last < 0), fail & (last >= 0)
    loss_at = {k: 0 for k in [*names, "never"]}
    loss_at["never"] = int(never.sum())
    for x in lost_xg[lost]:
        loss_at[names[int(np.searchsorted(EDGES_M, x, side="right")) - 1]] += 1
    d2 = ((f["driver"] - f["label"]) ** 2).sum(-1)
    gap = {}
    # the lost flights up to their last passing plan (after it the labels come from searches that failed)
    for label, m in (("passed", alive & ok[None]), ("lost, before the point of loss", alive & lost[None] & (T <= last[None])),
                     ("never passable", alive & never[None])):
        row = {}
        for name, lo, hi in zip(names, EDGES_M[:-1], EDGES_M[1:]):
            s = m & (xg >= lo) & (xg < hi)
            row[name] = round(float(d2[s].mean()), 6) if s.any() else None
        gap[label] = row
    after = alive & lost[None] & (T > last[None])  # the steps a lost flight flew after its last passing plan
    tb, tilt_names = tilt_bins(tilt_deg)
    by_tilt = lambda sel: {name: int((sel & (tb == k)).sum()) for k, name in enumerate(tilt_names)}  # noqa: E731
    return {"episodes": int(len(ok)), "success_rate": round(float(ok.mean()), 4), "failed": int(fail.sum()),
            "failed_by_tilt_deg": by_tilt(fail), "never_by_tilt_deg": by_tilt(never),
            "failed_lost_at": loss_at,
            "failed_lost_at_median_m": round(float(np.median(lost_xg[lost])), 3) if lost.any() else None,
            "lost_steps_after_loss_mean": round(float(after.sum() / lost.sum()), 1) if lost.any() else None,
            "passed_plans_passing_share": round(float((planned & (f["score"] > 1.0))[:, ok].sum()
                                                      / max(planned[:, ok].sum(), 1)), 4),
            "label_gap_by_wall_distance": gap}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--driver", required=True, help="the model that flies (ONNX, pixel or point)")
    ap.add_argument("--teacher", default="models/point_hard.onnx", help="the point teacher the CEM plans around")
    ap.add_argument("--gaps", default="hard")
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--seed", type=int, default=1, help="of the tasks (default 1)")
    ap.add_argument("--population", type=int, default=128)
    ap.add_argument("--rounds", type=int, default=8, help="CEM rounds of the first plan (default 8)")
    ap.add_argument("--replan-rounds", type=int, default=2)
    ap.add_argument("--replan-every", type=int, default=5)
    ap.add_argument("--knots", type=int, default=1)
    ap.add_argument("--knot-steps", type=int, default=80)
    ap.add_argument("--stop-clearance", type=float, default=CEMConfig.stop_clearance_m, metavar="M",
                    help="a (re-)plan is done once its best flight passes with this clearance, m (as distill's "
                         "--cem-stop-clearance)")
    ap.add_argument("--cem-seed", type=int, default=0)
    ap.add_argument("--save", metavar="FILE.npz", help="write per episode: success, bank needed (deg), the step and "
                                                        "wall distance of the last passing plan (-1 / NaN: none)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.episodes < 1 or a.population < 3 or min(a.rounds, a.replan_rounds, a.replan_every, a.knots, a.knot_steps) < 1:
        ap.error("--episodes >= 1, --population >= 3, and the CEM's rounds, knots and steps >= 1")
    if not 0 <= a.stop_clearance <= CEMConfig.margin_scale_m:
        ap.error(f"--stop-clearance must be in [0, {CEMConfig.margin_scale_m:g}] m (the score saturates there)")
    from gaprt.policy import OnnxPolicy

    t0 = time.perf_counter()
    driver = OnnxEvalPolicy(a.driver, a.threads)
    teacher = OnnxPolicy(a.teacher)
    # the settings `distill --teacher-cem` uses (elites P / 8, sigma 0.05)
    expert = SequenceCEM(lambda obs: np.asarray(teacher(obs)[0], dtype=np.float64), CEMConfig(
        population=a.population, elites=max(1, a.population // 8), sigma=0.05, replan_every=a.replan_every,
        knots=a.knots, knot_steps=a.knot_steps, iterations=a.rounds, replan_iterations=a.replan_rounds,
        stop_clearance_m=a.stop_clearance, seed=a.cem_seed))
    env = GapVecEnv(a.episodes, load_gapset(a.gaps), config=EnvConfig(informed_reset_prob=0.0), autoreset=False,
                    pixels=driver.pixels)
    tasks = env.tasks.sample(np.random.default_rng(a.seed), a.episodes)
    f = fly(driver, expert, env, tasks)
    tilt = np.degrees(env.task_tilt_rad(tasks.gap_index, tasks.roll_rad))
    if a.save:
        last, lost_xg = episode_losses(f)
        np.savez_compressed(a.save, success=f["ok"], tilt_deg=tilt, last_pass_step=last, last_pass_xg_m=lost_xg)
    res = {"driver": a.driver, "teacher": a.teacher, "gaps": a.gaps, "seed": a.seed,
           "cem": dict(expert.cfg.__dict__),
           **summarise(f, tilt), "wall_s": round(time.perf_counter() - t0, 1)}
    if a.json:
        print(json.dumps(res))
    else:
        print(f"{a.driver} flew {res['episodes']} seed-{a.seed} {a.gaps} episodes: {res['success_rate']:.1%} passed; "
              f"of the {res['failed']} failed, the expert last held a pass at {res['failed_lost_at']} "
              f"(median {res['failed_lost_at_median_m']} m); label gap {res['label_gap_by_wall_distance']}")
    if a.save:
        print(f"wrote {a.save}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
