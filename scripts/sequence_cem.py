#!/usr/bin/env python
"""Does a pass exist? The cross-entropy method over a whole flight's action offsets (session 21).

Every search tried so far around the teacher (one-step offsets, persistent aim shifts, TO+ILC,
TO-MPC) saturates at 89-91% of `hard`, with the gaps that need 75-90 deg of bank at 40-57%. This
script asks a different question: from an episode's start state, is there a flight at all that
passes, and how often does a strong optimiser with the simulator as its model find one?

At an episode's first step the flight is planned once, open-loop in its offsets and closed-loop
in the teacher: the teacher flies each copy of the episode (``GapVecEnv.copy_state_from``, a
ghost wall) with its action plus a piecewise-constant offset sequence (KNOTS values of 4
normalised offsets, each held KNOT_STEPS control steps; after them the teacher alone). The
cross-entropy method draws POPULATION sequences per episode from a Gaussian, keeps the ELITES
best by the lookahead's score (pass + W_MARGIN x clip(clearance / 2 cm, -1, 1)), refits the
Gaussian to them and repeats for ITERATIONS rounds; the teacher alone (all offsets zero) and the
best sequence so far are always in the population, so the result passes every episode the teacher
passes. An episode stops being optimised once its best flight passes with STOP_CLEARANCE of
clearance. The real episode then flies the teacher plus the best sequence: the simulator is
deterministic, so it flies exactly what the copy flew (``replay_mismatches`` counts otherwise).

It uses the simulator as a model, so it is an existence test and an upper reference, not a policy
that ships; its passing flights are candidates for informed-reset data and demonstrations.

usage: scripts/sequence_cem.py [--episodes 300] [--seed 1] [--population 128] [--iterations 8]
           [--knots 16] [--knot-steps 5] [--sigma 0.1] [--min-tilt-deg DEG]
           [--replan-every N --replan-iterations R --replan-sigma S] [--stop-clearance M]
           [--mirror start|stuck|roll] [--base teacher|mirror-image] [--save-plans FILE.npz] [--json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from sim_bridge.env import SUCCESS, GapVecEnv
from training.sequence_cem import CEMConfig, SequenceCEM


class RecordedCEM(SequenceCEM):
    """SequenceCEM that keeps each batch's per-episode records (scores, rounds, last plans) in
    ``kept`` before the next batch's reset clears them."""

    def reset(self, n: int, mask=None) -> None:
        if mask is None and len(getattr(self, "planned", ())):
            self.kept.append((self.scores.copy(), self.rounds.copy(), self.plan.copy(), self.mirrored.copy()))
        elif not hasattr(self, "kept"):
            self.kept = []
        super().reset(n, mask)


def mirrored(teacher, obs: dict):
    """The teacher's mirror image: its action [n, 4] for the reflected observation, reflected back."""
    from training.symmetry import act_mirrored

    return act_mirrored(lambda o: teacher(o)[0], obs["gap_points"], obs["proprio"],
                        np.ones(len(obs["proprio"]), dtype=bool))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="models/point_hard.onnx", help="point teacher (ONNX)")
    p.add_argument("--gaps", default="hard")
    p.add_argument("--episodes", type=int, default=300)
    p.add_argument("--seed", type=int, default=1)
    d = CEMConfig()
    p.add_argument("--population", type=int, default=d.population)
    p.add_argument("--iterations", type=int, default=d.iterations)
    p.add_argument("--elites", type=int, default=d.elites)
    p.add_argument("--knots", type=int, default=d.knots)
    p.add_argument("--knot-steps", type=int, default=d.knot_steps)
    p.add_argument("--sigma", type=float, default=d.sigma)
    p.add_argument("--batch", type=int, default=300, help="episodes flown at once")
    p.add_argument("--min-tilt-deg", type=float, default=0.0,
                   help="fly only the seed's episodes whose gap needs at least this bank angle (deg)")
    p.add_argument("--smoothing", type=float, default=d.smoothing)
    p.add_argument("--replan-every", type=int, default=d.replan_every,
                   help="re-plan every this many control steps from the current state (0: plan once)")
    p.add_argument("--replan-iterations", type=int, default=d.replan_iterations)
    p.add_argument("--replan-sigma", type=float, default=d.replan_sigma)
    p.add_argument("--w-effort", type=float, default=d.w_effort,
                   help="penalty per mean squared offset / sigma^2 in the choice, traded against the score "
                        "(small offsets win ties; at 1.0 it gives up passes: training/sequence_cem.py)")
    p.add_argument("--cem-seed", type=int, default=d.seed, help="seed of the CEM's draws")
    p.add_argument("--stop-clearance", type=float, default=d.stop_clearance_m, metavar="M",
                   help=f"a (re-)plan is done once its best flight passes with this clearance, m (default "
                        f"{d.stop_clearance_m:g}; at most {d.margin_scale_m:g}, where the score saturates: a search "
                        "then ends on a flight with that clearance or when its rounds run out)")
    p.add_argument("--mirror", choices=("start", "stuck", "roll"), default="",
                   help="where an episode's first plan (start) or any (re-)plan (stuck) finds no pass, plan afresh "
                        "around the teacher's mirror image and fly that side if it passes (session 30); roll: the "
                        "mirror image where the gap is mirror-symmetric and rolled by > 0, the teacher elsewhere "
                        "(session 31)")
    p.add_argument("--base", choices=("teacher", "mirror-image"), default="teacher",
                   help="what the offsets are added to: the teacher, or its mirror image all along (the teacher asked "
                        "about the reflected task; session 30's comparison of the two sides)")
    p.add_argument("--save-plans", metavar="FILE.npz",
                   help="write each episode's last plan [episodes, knots, 4], success and side (mirrored) [episodes]")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if a.episodes < 1 or a.batch < 1:
        p.error("--episodes and --batch must be >= 1")
    if not 0 <= a.stop_clearance <= d.margin_scale_m:
        p.error(f"--stop-clearance must be in [0, {d.margin_scale_m:g}] m (the score saturates there)")

    from gaprt.policy import OnnxPolicy
    from sim_bridge.gapset import load_gapset
    from training.evaluate import run_episodes, sample_episodes

    teacher = OnnxPolicy(a.model)
    if (a.mirror or a.base == "mirror-image") and (teacher.meta.get("training") or {}).get("mirror_side"):
        p.error(f"--mirror / --base mirror-image: {a.model} already flies its mirror image on the mirror-symmetric "
                "gaps (a mirror-side file); give the plain teacher (gaprt-train mirror-side --unwrap)")
    gs = load_gapset(a.gaps)
    cfg = CEMConfig(population=a.population, iterations=a.iterations, elites=a.elites, knots=a.knots,
                    knot_steps=a.knot_steps, sigma=a.sigma, smoothing=a.smoothing,
                    replan_every=a.replan_every, replan_iterations=a.replan_iterations, replan_sigma=a.replan_sigma,
                    w_effort=a.w_effort, stop_clearance_m=a.stop_clearance, mirror=a.mirror,
                    seed=a.cem_seed)
    try:
        pol = RecordedCEM(lambda obs: teacher(obs)[0] if a.base == "teacher" else mirrored(teacher, obs), cfg)
    except ValueError as e:
        p.error(str(e))
    t0 = time.perf_counter()
    tasks = None
    if a.min_tilt_deg > 0:  # the first EPISODES of the seed's tasks that need at least this bank
        pool = sample_episodes(gs, 20 * a.episodes, a.seed)
        tilt = np.degrees(GapVecEnv(1, gs).task_tilt_rad(pool.gap_index, pool.roll_rad))
        tasks = pool.take(np.flatnonzero(tilt >= a.min_tilt_deg)[:a.episodes])
        if len(tasks) == 0:
            p.error(f"no episode among the seed's first {len(pool)} needs {a.min_tilt_deg:g} deg of bank or more")
        if len(tasks) < a.episodes:
            print(f"note: only {len(tasks)} of the seed's first {len(pool)} episodes need {a.min_tilt_deg:g} deg "
                  "of bank or more; flying those", file=sys.stderr)
    rec = run_episodes(pol, gs, episodes=a.episodes, seed=a.seed, batch=a.batch, tasks=tasks)
    pol.reset(0)  # keeps the last batch's records
    s = rec.summary()
    sc, rd, plans, mir = (np.concatenate(x) for x in zip(*pol.kept))
    if a.save_plans:
        np.savez_compressed(a.save_plans, plans=plans, success=rec.outcome == SUCCESS, mirrored=mir)
    ok = rec.outcome == SUCCESS
    planned_pass = sc > 1.0
    res = {"model": a.model, "base": a.base, "gaps": a.gaps, "episodes": len(rec.outcome), "seed": a.seed,
           "min_tilt_deg": a.min_tilt_deg,
           "config": cfg.__dict__, "success_rate": s["success_rate"],
           "per_tilt_deg": {k: v["success_rate"] for k, v in s["per_tilt_deg"].items() if v["episodes"]},
           "per_geometry_tilt": s["per_geometry_tilt"],
           "planned_pass_rate": float(planned_pass.mean()),
           "replay_mismatches": int((planned_pass != ok).sum()),
           "mean_rounds": float(rd.mean()), "switched_sides": pol.switched,
           "ended_mirrored": int(mir.sum()), "plan_rms_offset": float(np.sqrt(np.mean(plans ** 2))),
           "wall_s": round(time.perf_counter() - t0, 1)}
    if a.json:
        print(json.dumps(res))
    else:
        bins = ", ".join(f"{k}: {100 * v:.0f}%" for k, v in res["per_tilt_deg"].items())
        print(f"sequence CEM on {res['episodes']} seed-{a.seed} {a.gaps} episodes: {100 * res['success_rate']:.1f}% "
              f"(by bank bin {bins}; planned passes {100 * res['planned_pass_rate']:.1f}%, "
              f"replay mismatches {res['replay_mismatches']}; {res['mean_rounds']:.1f} rounds on average; "
              f"{res['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
