"""`gaprt-train`: offline training and evaluation.

The pipeline (each command's --help says more; README.md has the exact commands):
  trajopt -> teacher (PPO + informed reset) -> average / select -> export -> es / point-dagger -> evaluate / compare
  -> distill (the pixel student from a teacher .onnx) -> select -> card; report draws the curves.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import fields

# glibc's allocator returns memory to the OS too eagerly for torch's CPU training loop
# (measured here: ~1.6x faster PPO updates with these); set before torch starts.
_MALLOC_ENV = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": "100000000000", "MALLOC_TOP_PAD_": "1000000000"}


def _reexec_with_malloc_env() -> None:
    if os.environ.get("GAPRT_NO_REEXEC") or all(os.environ.get(k) == v for k, v in _MALLOC_ENV.items()):
        return
    env = {**os.environ, **_MALLOC_ENV}
    os.execve(sys.executable, [sys.executable, "-m", "training.cli", *sys.argv[1:]], env)


def cmd_teacher(args) -> int:
    from .ppo import PPOArgs, train

    return _run_ppo(args, PPOArgs, train)


def cmd_pixel_rl(args) -> int:
    from .pixel_ppo import PixelPPOArgs, train_pixel_rl

    if args.init_from:
        print("error: --init-from is for the point teacher; pixel-rl resumes from OUT/checkpoint.pt", file=sys.stderr)
        return 2
    if (args.tilt_priority or args.min_log_std is not None or args.eval_every != PixelPPOArgs.eval_every
            or tuple(args.hidden) != PixelPPOArgs.hidden or args.lr_warmup_iters or args.stop_at_steps is not None
            or args.mirror_coef or args.critic_warmup_iters is not None or args.anchor_coef):
        print("error: --tilt-priority, --min-log-std, --eval-every, --hidden, --lr-warmup, --stop-at, --mirror-coef, "
              "--critic-warmup and --anchor-coef "
              "are for the point teacher", file=sys.stderr)
        return 2
    return _run_ppo(args, PixelPPOArgs, train_pixel_rl)


def _run_ppo(args, args_cls, train) -> int:
    """`teacher` and `pixel-rl`: build the arguments, check the inputs, train, report."""
    kw = {f.name: getattr(args, f.name) for f in fields(args_cls) if hasattr(args, f.name) and f.name != "extra"}
    kw["reward"] = _reward_overrides(args.reward_kv)
    from sim_bridge.env import NoiseConfig

    try:
        kw["noise"] = NoiseConfig.parse_items(args.noise_kv)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.init_from and not os.path.exists(args.init_from):
        print(f"error: --init-from {args.init_from}: no such run or checkpoint", file=sys.stderr)
        return 2
    if args.tilt_priority < 0:
        print(f"error: --tilt-priority must be >= 0, got {args.tilt_priority}", file=sys.stderr)
        return 2
    if len(args.init_log_std) not in (1, 4):
        print(f"error: --init-log-std takes 1 or 4 values, got {len(args.init_log_std)}", file=sys.stderr)
        return 2
    if args.stop_at_steps is not None and args.stop_at_steps <= 0:
        print(f"error: --stop-at must be > 0, got {args.stop_at_steps}", file=sys.stderr)
        return 2
    if args.freeze_obs_norm and not args.init_from:
        print("error: --freeze-obs-norm keeps the statistics of an --init-from source; there is none", file=sys.stderr)
        return 2
    if args.critic_warmup_iters is not None and args.critic_warmup_iters < 0:
        print(f"error: --critic-warmup must be >= 0, got {args.critic_warmup_iters}", file=sys.stderr)
        return 2
    if args.lr_warmup_iters < 0:
        print(f"error: --lr-warmup must be >= 0, got {args.lr_warmup_iters}", file=sys.stderr)
        return 2
    if not args.mirror_coef >= 0:
        print(f"error: --mirror-coef must be >= 0, got {args.mirror_coef}", file=sys.stderr)
        return 2
    if not args.anchor_coef >= 0:
        print(f"error: --anchor-coef must be >= 0, got {args.anchor_coef}", file=sys.stderr)
        return 2
    if args.anchor_coef and not args.init_from:
        print("error: --anchor-coef keeps the actor near an --init-from source; there is none", file=sys.stderr)
        return 2
    for name in ("hidden", "critic_hidden"):
        if name in kw:
            if not kw[name] or min(kw[name]) < 1:
                print(f"error: --{name.replace('_', '-')} takes positive widths, got {kw[name]}", file=sys.stderr)
                return 2
            kw[name] = tuple(kw[name])
    kw["init_log_std"] = args.init_log_std[0] if len(args.init_log_std) == 1 else tuple(args.init_log_std)
    pargs = args_cls(**kw)
    if args.ir:
        from sim_bridge.informed_reset import StateBank

        StateBank.load(args.ir)  # fail now, not after the env is built
    from .runlog import run_log

    log_path = os.path.join(pargs.out, "train.log")
    if not args.json:
        print(f"training {pargs.iterations} iterations x {pargs.batch_size:,} steps; log: {log_path}, "
              f"curves: {os.path.join(pargs.out, 'progress.csv')}", flush=True)
    with run_log(pargs.out, echo=not args.json) as log:
        res = train(pargs, log=log)
    if args.json:
        print(json.dumps({"env_steps_per_s": res["env_steps_per_s"], "env_steps": res["env_steps"],
                          "wall_s": res["wall_s"], "last": res["last"], "checkpoint": res["checkpoint"]}))
    else:
        print(f"done: {res['env_steps']:,} env steps, {res['env_steps_per_s']:,.0f} env steps/s end to end; "
              f"checkpoint {res['checkpoint']}")
    return 0


def _reward_overrides(items: list[str] | None) -> dict:
    from dataclasses import fields as dc_fields

    from sim_bridge.rewards import RewardConfig

    known = {f.name: f.type for f in dc_fields(RewardConfig)}
    out = {}
    for item in items or []:
        k, sep, v = item.partition("=")
        if not sep or k not in known:
            raise ValueError(f"--reward expects KEY=VALUE with KEY one of {sorted(known)}, got {item!r}")
        out[k] = v.lower() in ("1", "true", "yes") if known[k] in (bool, "bool") else float(v)
    return out


def cmd_trajopt(args) -> int:
    from .ir_dataset import build, plot_example

    if args.plot:
        res = plot_example(args.gaps, args.plot, seed=args.seed)
        print(json.dumps(res) if args.json else f"wrote {args.plot} ({res['gap']} rolled {res['roll_deg']:.0f}°, "
              f"converged {res['converged']}, {res['duration_s']:.2f} s)")
        if not args.out:
            return 0
    if not args.out:
        raise ValueError("gaprt-train trajopt: --out PATH is required (or --plot alone)")
    rep = build(args.gaps, args.roll_bins, args.start_bins, args.out, seed=args.seed, workers=args.workers,
                progress=True, limit=args.limit)
    if args.json:
        print(json.dumps(rep.as_dict()))
    else:
        print(f"wrote {rep.out}: {rep.solved}/{rep.subspaces} subspaces solved ({rep.solved_fraction:.1%}), "
              f"{rep.states:,} states, {rep.trajectories_per_s:.1f} trajectories/s, worst violation "
              f"{rep.worst_violation_m * 100:.2f} cm")
    return 0


def cmd_average(args) -> int:
    from .averaging import average_to_file, snapshot_files

    if args.last is not None and args.first > args.last:
        print(f"error: --first {args.first} is after --last {args.last}", file=sys.stderr)
        return 2
    out_path = os.path.abspath(args.out)
    if os.path.basename(out_path) == "checkpoint.pt" or os.path.basename(os.path.dirname(out_path)) == "snapshots":
        print(f"error: --out {args.out}: an averaged checkpoint has no optimizer state; write it outside a run's "
              f"checkpoint.pt and snapshots/ (e.g. runs/avg/NAME.pt)", file=sys.stderr)
        return 2
    files = []
    for src in args.sources:
        if os.path.isdir(src):
            found = snapshot_files(src, args.first, args.last)
            if not found:
                bound = f"{args.first} <= NN" + (f" <= {args.last}" if args.last is not None else "")
                print(f"error: {src}: no snapshots/iter_NN.pt with {bound}", file=sys.stderr)
                return 2
            files += found
        else:
            files.append(src)  # a file is taken as given (--first / --last select a run's snapshots)
    out = average_to_file(files, args.out)
    if args.json:
        print(json.dumps({"out": str(out), "averaged_from": [str(f) for f in files]}))
    else:
        print(f"averaged {len(files)} checkpoints -> {out}")
    return 0


def cmd_export(args) -> int:
    from .export import export_run, run_kind

    if run_kind(args.run) is None:
        print(f"error: {args.run}: no checkpoint (a run directory with checkpoint.pt, or a checkpoint file)",
              file=sys.stderr)
        return 2
    out = export_run(args.run, args.out)
    print(f"wrote {out}")
    return 0


def cmd_mirror_side(args) -> int:
    from .mirror_side import mirror_side_onnx, rolled

    from .onnx_import import model_kind

    if args.unwrap:
        from .mirror_side import unwrap_onnx

        print(f"wrote {unwrap_onnx(args.source, args.out)}: the policy inside {args.source}, plain")
        return 0
    point = model_kind(args.source) == "point"
    out = mirror_side_onnx(args.source, args.out, args.mirror, args.min_pixels, args.symmetry_tol,
                           args.vertical_band_deg)
    where = ("the gap's edge points pass the symmetry tests and are rolled" if point
             else "the gap's axis at first sight is rolled")
    print(f"wrote {out}: {args.source}, or its mirror image where {where} {rolled(args.mirror)}")
    return 0


def _eval_policy(spec: str, gaps: str, threads: int, kind: str = "either"):
    """An ONNX file, or the name of a built-in baseline (to-pid, hover), as an evaluation policy;
    ``kind`` "model" or "baseline" accepts only that."""
    from .baselines import BASELINES, make_baseline
    from .evaluate import OnnxEvalPolicy

    if kind == "baseline" or (kind == "either" and spec in BASELINES):
        return make_baseline(spec, gaps)  # ValueError for an unknown name
    if kind == "either" and not os.path.isfile(spec):
        raise FileNotFoundError(f"{spec!r} is neither a model file nor a baseline ({', '.join(sorted(BASELINES))})")
    return OnnxEvalPolicy(spec, threads=threads)


def cmd_compare(args) -> int:
    from sim_bridge.env import EnvConfig, NoiseConfig

    from .compare import compare, compare_seeds, format_comparison, format_pooled
    from .evaluate import run_episodes

    if args.seeds and args.seed is not None:
        raise ValueError("compare: give --seed S or --seeds S1 S2 ..., not both")
    args.seed = 0 if args.seed is None else args.seed
    seeds = args.seeds or [args.seed]
    twice = sorted({s for s in seeds if seeds.count(s) > 1})
    if twice:
        raise ValueError(f"compare: --seeds lists {', '.join(map(str, twice))} twice")
    if len(args.policies) < 2:
        raise ValueError("compare: give at least two policies (the first is the reference)")
    if len(set(args.policies)) != len(args.policies):
        raise ValueError("compare: a policy is listed twice")
    policies = {spec: _eval_policy(spec, args.gaps, args.threads) for spec in args.policies}
    noise = NoiseConfig.parse_items(args.noise)
    cfg = EnvConfig(noise=NoiseConfig.from_dict(noise))
    t0 = time.perf_counter()
    records = {}
    for seed in seeds:
        records[seed] = {}
        for spec, pol in policies.items():
            records[seed][spec] = run_episodes(pol, args.gaps, episodes=args.episodes, seed=seed, batch=args.batch,
                                               config=cfg)
            if not args.json:
                print(f"  flew {spec}" + (f", seed {seed}" if args.seeds else "") + f" ({time.perf_counter() - t0:.0f} s)",
                      file=sys.stderr, flush=True)
    if not args.seeds:  # one seed: the JSON as it always was
        res = {"gaps": args.gaps, "seed": args.seed, "noise": noise, **compare(records[args.seed]),
               "wall_s": round(time.perf_counter() - t0, 2)}
        print(json.dumps(res) if args.json else format_comparison(res, args.gaps, args.seed))
        return 0
    res = {"gaps": args.gaps, "noise": noise, **compare_seeds(records), "wall_s": round(time.perf_counter() - t0, 2)}
    if args.json:
        print(json.dumps(res))
    else:
        print("\n\n".join([*(format_comparison(r, args.gaps, r["seed"]) for r in res["per_seed"]),
                            format_pooled(res, args.gaps)]))
    return 0


def cmd_es(args) -> int:
    from .es import ESArgs, train

    a = ESArgs(source=args.source, out=args.out, gaps=args.gaps, pairs=args.pairs, tasks=args.tasks,
               sigma=args.sigma, lr=args.lr, layers=args.layers, w_return=args.w_return,
               w_margin=args.w_margin, margin_scale_m=args.margin_scale_cm / 100.0, steep_fraction=args.steep_fraction, steep_deg=args.steep_deg, iterations=args.updates,
               eval_every=args.eval_every, eval_episodes=args.eval_episodes, eval_seed=args.eval_seed,
               seed=args.seed, threads=args.threads)
    if not args.json:
        print(f"es: {args.source} -> {args.out} ({args.updates} updates of {2 * args.pairs} x {args.tasks} "
              f"episodes; snapshots es_NNNNN.onnx every {args.eval_every})", file=sys.stderr, flush=True)
    res = train(a, log=(lambda m: None) if args.json else (lambda m: print(m, file=sys.stderr, flush=True)))
    best = max(res["history"], key=lambda h: h["success_rate"])
    res = {"source": args.source, "out": args.out, **res, "best": best}
    print(json.dumps(res) if args.json else
          f"best snapshot: update {best['iteration']}, success {best['success_rate']:.3f} on seed {args.eval_seed} "
          f"(update 0: {res['history'][0]['success_rate']:.3f}); decide with `gaprt-train compare` on other seeds")
    return 0


def cmd_point_dagger(args) -> int:
    from .point_dagger import PointDaggerArgs, train

    a = PointDaggerArgs(source=args.source, out=args.out, gaps=args.gaps, iterations=args.iterations,
                        episodes=args.episodes, expert_share=args.expert_share, expert=args.expert,
                        expert_model=args.expert_model,
                        candidates=args.candidates, cem_knots=args.cem_knots, cem_knot_steps=args.cem_knot_steps,
                        cem_mirror=args.cem_mirror, sigma=args.sigma, near_m=args.near_m, rebase_every=args.rebase_every, capacity=args.capacity,
                        epochs=args.epochs, batch=args.batch, lr=args.lr, near_weight=args.near_weight,
                        eval_episodes=args.eval_episodes, eval_seed=args.eval_seed, seed=args.seed,
                        threads=args.threads, steep_fraction=args.steep_fraction, steep_deg=args.steep_deg)
    if not 0.0 <= args.steep_fraction <= 1.0:
        print(f"error: --steep-fraction must be in [0, 1], got {args.steep_fraction}", file=sys.stderr)
        return 2
    if args.candidates < 2 or args.iterations < 1 or args.episodes < 1:
        print("error: point-dagger needs --candidates >= 2, --iterations >= 1 and --episodes >= 1", file=sys.stderr)
        return 2
    if args.cem_knots < 1 or args.cem_knot_steps < 1:
        print("error: --cem-knots and --cem-knot-steps must be >= 1", file=sys.stderr)
        return 2
    if args.cem_mirror and args.expert != "cem":
        print("error: --cem-mirror goes with --expert cem", file=sys.stderr)
        return 2
    if args.expert == "policy" and args.expert_model is None:
        print("error: point-dagger --expert policy needs --expert-model", file=sys.stderr)
        return 2
    if args.expert != "policy" and args.expert_model is not None:
        print("error: --expert-model only goes with --expert policy", file=sys.stderr)
        return 2
    if args.expert == "policy" and args.rebase_every:
        print("error: --rebase-every needs a search around a base (--expert lookahead or cem); a fixed model has none",
              file=sys.stderr)
        return 2
    if args.expert_model is not None and not os.path.isfile(args.expert_model):
        print(f"error: --expert-model {args.expert_model}: no such file", file=sys.stderr)
        return 2
    if args.expert == "cem" and (args.candidates < 3 or args.sigma <= 0):
        print("error: point-dagger --expert cem needs --candidates >= 3 (its population) and --sigma > 0", file=sys.stderr)
        return 2
    if not args.json:
        expert = (f"{args.expert_model}'s labels" if args.expert == "policy"
                  else f"{args.expert} expert, {args.candidates} candidates")
        print(f"point-dagger: {args.source} -> {args.out} ({args.iterations} iterations of {args.episodes} episodes, "
              f"{expert}; it_NNN.onnx and progress.csv per iteration)",
              file=sys.stderr, flush=True)
    res = train(a, log=(lambda m: None) if args.json else (lambda m: print(m, file=sys.stderr, flush=True)))
    best = max(res["history"], key=lambda h: h["success_rate"])
    print(json.dumps({"source": args.source, "out": args.out, **res, "best": best}) if args.json else
          f"best iteration: {best['iteration']}, success {best['success_rate']:.3f} on seed {args.eval_seed} "
          f"(iteration 0: {res['history'][0]['success_rate']:.3f}); decide with `gaprt-train compare` on other seeds")
    return 0


def cmd_perturb_search(args) -> int:
    from .perturb_search import SearchConfig, perturb_search

    probe = _eval_policy(args.model, args.gaps, 1, kind="model")
    if probe.pixels:
        raise ValueError("perturb-search flies thousands of rollouts per task: point policies only")
    cfg = SearchConfig(tasks=args.tasks, samples=args.samples, iterations=args.iterations, sigma=args.sigma)

    def progress(h, wall):
        if not args.json:
            print(f"  iteration {h['iteration']}: {h['tasks_with_a_pass']} tasks with a pass found, "
                  f"{100 * h['sample_pass_rate']:.1f}% of this iteration's rollouts pass ({wall:.0f} s)",
                  file=sys.stderr, flush=True)

    res = perturb_search(lambda: _eval_policy(args.model, args.gaps, args.threads, kind="model"), args.gaps,
                         seed=args.seed, min_bank_deg=args.min_bank, geometries=args.geometries, cfg=cfg,
                         passes=args.passes, progress=progress, save_bank=args.save_bank)
    res = {"model": args.model, "gaps": args.gaps, **res}
    if args.json:
        print(json.dumps(res))
        return 0
    what = "passes that still pass when perturbed" if args.passes else "failures a perturbation turns into a pass"
    print(f"{args.model} on {args.gaps} (seed {args.seed}, bank >= {args.min_bank:g} deg): {what}: "
          f"{res['tasks_with_a_pass']}/{res['tasks']} tasks, {res['rollouts']} rollouts")
    if args.passes:
        print(f"  {100 * res['perturbed_pass_rate']:.1f}% of the perturbed rollouts pass (sigma {args.sigma:g})")
    if "saved_bank" in res:
        b = res["saved_bank"]
        print(f"  wrote {b['trajectories']} passing trajectories ({b['states']} states) to {b['path']}")
    for key in ("per_tilt_deg", "per_geometry"):
        print("  " + "  ".join(f"{k}: {v['with_a_pass']}/{v['tasks']}" + (f" ({100 * v['sample_pass_rate']:.0f}%)"
                                                                          if args.passes else "")
                               for k, v in res[key].items()))
    return 0


def cmd_ir_merge(args) -> int:
    from sim_bridge.informed_reset import StateBank

    repeats = args.repeat or [1] * len(args.banks)
    if len(repeats) != len(args.banks):
        raise ValueError(f"--repeat needs one count per dataset ({len(args.banks)}), got {len(repeats)}")
    banks = [StateBank.load(b) for b in args.banks]
    merged = StateBank.merge(banks, repeats)
    merged.save(args.out)
    print(f"{args.out}: {merged.n_trajectories} trajectories ({merged.n_states} states) from "
          + ", ".join(f"{b} ({x.n_trajectories} x {r})" for b, x, r in zip(args.banks, banks, repeats)))
    return 0


def cmd_evaluate(args) -> int:
    from .evaluate import evaluate

    if (args.model is None) == (args.policy is None):
        raise SystemExit("gaprt-train evaluate: give exactly one of --model FILE.onnx or --policy NAME")
    label = args.model or args.policy
    policy = _eval_policy(label, args.gaps, args.threads, kind="model" if args.model else "baseline")
    t0 = time.perf_counter()

    shown = [0]

    def progress(done, total):  # one line per tenth of the episodes, on stderr
        if not args.json and (done == total or done - shown[0] >= max(total // 10, 1)):
            shown[0] = done
            print(f"  {done}/{total} episodes ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)

    from sim_bridge.env import EnvConfig, NoiseConfig

    noise = NoiseConfig.parse_items(args.noise)
    try:
        res = evaluate(policy, args.gaps, episodes=args.episodes, seed=args.seed, batch=args.batch, progress=progress,
                       config=EnvConfig(noise=NoiseConfig.from_dict(noise)))
    finally:
        if hasattr(policy, "close"):  # a baseline with solver processes (to-mpc)
            policy.close()
    res = {"policy": label, "gaps": args.gaps, "seed": args.seed, "noise": noise, **res,
           "wall_s": round(time.perf_counter() - t0, 2)}
    if args.json:
        print(json.dumps(res))
    else:
        lo, hi = res["success_ci95"]
        print(f"{label} on {args.gaps}: success {res['success_rate']:.3f} (95% interval {lo:.3f}-{hi:.3f}; "
              f"gaprt-train compare tests a difference between models)")
        print(f"  collision {res['collision_rate']:.3f}  "
              f"timeout {res['timeout_rate']:.3f}  normalized return {res['normalized_return']:.3f}")
        for name, r in res["per_geometry"].items():
            print(f"  {name:>14}: success {r['success_rate']:.3f}  collision {r['collision_rate']:.3f}  "
                  f"n={r['episodes']}")
        print("  by the bank angle the gap needs (its long axis from the horizontal); at the wall's approach, the "
              "medians of body y's misalignment with the gap's axis, the offset across the gap's narrow side and "
              "the velocity's angle towards it and the speed along the wall's normal, succeeded / failed:")
        for b, r in res["per_tilt_deg"].items():
            ap = r.get("approach", {})
            pose = " / ".join(f"{ap[k]['align_deg']:4.1f} deg {ap[k]['short_cm']:3.1f} cm {ap[k]['drift_deg']:4.1f} deg "
                              f"{ap[k]['speed_m_s']:.2f} m/s"
                              if k in ap else "-" for k in ("success", "failure"))
            print(f"  {b + ' deg':>14}: success {r['success_rate']:.3f}  collision {r['collision_rate']:.3f}  "
                  f"n={r['episodes']}  approach {pose}")
        print("  success by geometry and bank angle (deg): " + " ".join(f"{b:>6}" for b in res["per_tilt_deg"]))
        for name, row in res["per_geometry_tilt"].items():
            print(f"  {name:>14}" + " " * 29 + " ".join("     -" if v is None else f"{v:6.2f}" for v in row.values()))
        if "per_roll_sign" in res:
            pos, neg = res["per_roll_sign"]["positive"], res["per_roll_sign"]["negative"]
            print(f"  the mirror-symmetric gaps rolled + / -: success {pos['success_rate']:.3f} / "
                  f"{neg['success_rate']:.3f} (n={pos['episodes']} / {neg['episodes']}; the task is symmetric)")
        if res.get("visible_fraction") is not None:
            print(f"  on the way in (until 25 cm from the wall): {100 * res['visible_fraction']:.1f}% of the gap "
                  f"points in the camera's view, body x {res['heading_deg']:.1f} deg off the line to the gap (means)")
    return 0


def cmd_select(args) -> int:
    from .select_snapshot import select_snapshot, snapshots

    if not snapshots(args.run):
        print(f"error: {args.run}: no snapshots/iter_NN.pt (distillations write one per iteration, teachers one "
              "per --eval-every)",
              file=sys.stderr)
        return 2
    res = select_snapshot(args.run, args.gaps, args.out, episodes=args.episodes, seed=args.seed,
                          first=args.first, threads=args.threads, averages=args.averages, singles=args.singles,
                          log=(lambda m: print(m, file=sys.stderr, flush=True)) if args.json else print)
    if args.json:
        print(json.dumps(res))
    return 0


def cmd_report(args) -> int:
    from .report import write_report

    import shlex

    out = write_report(args.runs, args.out, _name_eq_path(args.eval, "--eval"),
                       command="gaprt-train " + shlex.join(args.argv))
    print(f"wrote {out / 'curves.png'} and {out / 'README.md'}")
    return 0


def _name_eq_path(items: list[str] | None, flag: str) -> dict[str, str]:
    out = {}
    for item in items or []:
        name, sep, path = item.partition("=")
        if not sep:
            raise ValueError(f"{flag} expects NAME=FILE.json, got {item!r}")
        out[name] = path
    return out


def cmd_card(args) -> int:
    from .model_card import write_card

    out = write_card(args.model, _name_eq_path(args.eval, "--eval"), args.command or [], args.notes or "")
    print(f"wrote {out}")
    return 0


def _add_ppo_arguments(p: argparse.ArgumentParser, d) -> None:
    """The PPO task and optimisation flags shared by `teacher` and `pixel-rl` (defaults from ``d``)."""
    p.add_argument("--gaps", default=d.gaps, help="gap set: shipped name or TOML file (default hard)")
    p.add_argument("--ir", default=None, help="informed-reset dataset (.npz from `gaprt-train trajopt`); "
                                              "omit for naive PPO")
    p.add_argument("--ir-prob", dest="ir_prob", type=float, default=d.ir_prob,
                   help=f"probability of an informed reset (default {d.ir_prob})")
    p.add_argument("--ir-focus", dest="ir_focus_s", type=float, default=d.ir_focus_s,
                   help="weight informed-reset states by exp(-time to the gap / FOCUS s); default: uniform (paper)")
    p.add_argument("--steps", type=int, default=d.steps, help=f"total env steps (default {d.steps:,})")
    p.add_argument("--stop-at", dest="stop_at_steps", type=int, default=None, metavar="STEPS",
                   help="end at the first iteration at or past STEPS env steps, checkpoint kept: the learning-rate "
                        "schedule still spans --steps, so a run stopped part-way can be reproduced (default: run to --steps)")
    p.add_argument("--num-envs", dest="num_envs", type=int, default=d.num_envs, help=f"parallel envs (default {d.num_envs})")
    p.add_argument("--num-steps", dest="num_steps", type=int, default=d.num_steps, help="rollout length (default 32)")
    p.add_argument("--epochs", type=int, default=d.epochs, help=f"PPO epochs (default {d.epochs})")
    p.add_argument("--minibatches", type=int, default=d.minibatches, help=f"minibatches (default {d.minibatches})")
    p.add_argument("--lr", type=float, default=d.lr, help=f"learning rate (default {d.lr})")
    p.add_argument("--init-log-std", dest="init_log_std", type=float, nargs="+", default=[d.init_log_std],
                   metavar="LOG_STD", help="initial log std of the pre-squash Gaussian: one value, or four "
                   f"(thrust, roll, pitch, yaw rate) (default {d.init_log_std})")
    p.add_argument("--shaping-lateral-weight", dest="shaping_lateral_weight", type=float,
                   default=d.shaping_lateral_weight,
                   help="k in the shaping distance sqrt(x^2 + k r_lat^2); 1 = the paper's (default 1)")
    p.add_argument("--reward", dest="reward_kv", nargs="*", action="extend", metavar="KEY=VALUE",
                   help="override reward weights (sim_bridge.rewards.RewardConfig), e.g. w_traverse=50")
    p.add_argument("--no-awareness", dest="awareness", action="store_false",
                   help="train without the distillation-awareness reward terms (ablation)")
    p.add_argument("--curriculum", dest="curriculum_start", type=float, default=d.curriculum_start,
                   metavar="SCALE", help="gap-size curriculum: start with the gaps scaled by SCALE (e.g. 2) and "
                   "shrink them by --curriculum-step each time the success rate at the current size reaches "
                   f"--curriculum-threshold (default {d.curriculum_start}: off)")
    p.add_argument("--curriculum-step", dest="curriculum_step", type=float, default=d.curriculum_step,
                   help=f"scale decrement per curriculum level (default {d.curriculum_step})")
    p.add_argument("--curriculum-threshold", dest="curriculum_threshold", type=float,
                   default=d.curriculum_threshold, help=f"success rate that advances the curriculum (default {d.curriculum_threshold})")
    p.add_argument("--noise", dest="noise_kv", nargs="*", action="extend", metavar="KEY=VALUE",
                   help="sensor noise during training (sim_bridge.env.NoiseConfig), e.g. accel_m_s2=0.2 "
                        "latency_steps=1,2")
    p.add_argument("--init-from", dest="init_from", default=None, metavar="RUN",
                   help="start from RUN/checkpoint.pt's weights (fresh optimizer and step count): fine-tuning. RUN may "
                        "also be an exported point policy (.onnx, e.g. models/point_hard.onnx): its actor, with a "
                        "fresh critic that --critic-warmup trains first and the std of --init-log-std (the graph "
                        "holds neither; the teachers shipped here train at --init-log-std -3.5)")
    p.add_argument("--critic-warmup", dest="critic_warmup_iters", type=int, default=None, metavar="ITERS",
                   help="train only the critic for the first ITERS iterations, the actor held as it is "
                        "(default: 100 with an .onnx --init-from, else 0)")
    p.add_argument("--hidden", type=int, nargs="+", default=list(d.hidden), metavar="N",
                   help=f"actor MLP hidden widths (default {' '.join(map(str, d.hidden))}); with --init-from, wider "
                        f"layers than the source's grow it with the function kept (new units' outputs start at 0)")
    p.add_argument("--critic-hidden", dest="critic_hidden", type=int, nargs="+", default=list(d.critic_hidden),
                   metavar="N", help=f"critic MLP hidden widths (default {' '.join(map(str, d.critic_hidden))})")
    p.add_argument("--lr-warmup", dest="lr_warmup_iters", type=int, default=d.lr_warmup_iters, metavar="ITERS",
                   help="ramp the learning rate up over the first ITERS iterations (default 0). With --init-from it "
                        "keeps the training success from dipping while the fresh optimizer settles; measured in "
                        "docs/teacher-experiments.md (session 6), it did not give a better evaluated policy")
    p.add_argument("--freeze-obs-norm", dest="freeze_obs_norm", action="store_true",
                   help="with --init-from: keep the source's observation statistics fixed (for a fine-tune with "
                        "--noise: otherwise the statistics follow the noisy data and inputs the source never saw "
                        "vary, such as the body-x/y accelerometer, reach weights that never trained)")
    p.add_argument("--reset-std", dest="reset_std", action="store_true",
                   help="with --init-from: set the exploration std back to --init-log-std")
    p.add_argument("--min-log-std", dest="min_log_std", type=float, default=d.min_log_std,
                   help="floor of the exploration log std (default: none)")
    p.add_argument("--tilt-priority", dest="tilt_priority", type=float, default=d.tilt_priority, metavar="ALPHA",
                   help="draw the gaps the policy fails more often: each 15-degree bin of the bank angle a gap "
                        "needs gets the weight (failure rate + 0.05)**ALPHA, random and informed resets alike "
                        "(default 0: the uniform task distribution)")
    p.add_argument("--mirror-coef", dest="mirror_coef", type=float, default=d.mirror_coef, metavar="W",
                   help="teacher: weight of the symmetry loss, which asks the actor to fly a task's mirror image "
                        "(body y -> -y) as the mirror image of the task (training/symmetry.py; default 0: off, "
                        "the paper)")
    p.add_argument("--anchor-coef", dest="anchor_coef", type=float, default=d.anchor_coef, metavar="W",
                   help="teacher, with --init-from: add W x the KL between the actor's Gaussian and the source "
                        "actor's (same std) to the loss, a trust region around the source; without one, all "
                        "fine-tunes of the then shipped PPO teacher but one lost 5-20 points in their first 10-20M steps; W = 0.3 at "
                        "std 0.03 and lr 2.5e-4 held its level for 15M steps, without a gain (session 11; "
                        "default 0: off)")
    p.add_argument("--eval-every", dest="eval_every", type=int, default=d.eval_every, metavar="ITERS",
                   help=f"teacher: every ITERS iterations fly --eval-episodes seeded episodes with the deterministic "
                        f"policy, log eval_success_rate and keep the checkpoint in OUT/snapshots/ for "
                        f"`gaprt-train select` (default {d.eval_every}; 0 = never)")
    p.add_argument("--eval-episodes", dest="eval_episodes", type=int, default=d.eval_episodes,
                   help=f"episodes per evaluation (default {d.eval_episodes}, seed {d.eval_seed})")
    p.add_argument("--gamma", type=float, default=d.gamma, help=f"discount (default {d.gamma})")
    p.add_argument("--gae-lambda", dest="gae_lambda", type=float, default=d.gae_lambda,
                   help=f"GAE lambda (default {d.gae_lambda}); 1 = Monte-Carlo advantages, which a biased critic "
                        "cannot bias (the critic is then only a baseline)")
    p.add_argument("--threads", dest="torch_threads", type=int, default=d.torch_threads,
                   help=f"torch threads (default {d.torch_threads}; 1 when two runs share the machine)")
    p.add_argument("--seed", type=int, default=d.seed, help="seed (default 0)")
    p.add_argument("--out", default=d.out, help=f"run directory (default {d.out})")
    p.add_argument("--checkpoint-every", dest="checkpoint_every", type=int, default=d.checkpoint_every,
                   help="iterations between checkpoints")
    p.add_argument("--json", action="store_true", help="print one JSON summary (env_steps_per_s end to end)")


def _add_episode_args(p: argparse.ArgumentParser) -> None:
    """The seeded-episode options that evaluate and compare share."""
    p.add_argument("--gaps", default="hard", help="gap set: shipped name or TOML file (default hard)")
    p.add_argument("--episodes", type=int, default=1000, help="episodes (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the episodes (default 0)")
    p.add_argument("--batch", type=int, default=1000, help="episodes simulated at once (default 1000)")
    p.add_argument("--threads", type=int, default=2, help="inference threads (default 2)")
    p.add_argument("--noise", nargs="*", action="extend", metavar="KEY=VALUE",
                   help="sensor noise and latency (sim_bridge.env.NoiseConfig fields), e.g. depth_m=0.02 "
                        "attitude_rad=0.01 velocity_m_s=0.05 accel_m_s2=0.2 latency_steps=1,2 (20 ms steps)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gaprt-train", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("trajopt", help="build the informed-reset dataset with the trajectory optimizer",
                       description="Solve one whole-body SE(3) trajectory per task subspace (every geometry x "
                                   "ROLL_BINS gap-roll bins x START_BINS start-state cells), in parallel, resumable "
                                   "(finished subspaces are kept in OUT.parts/), and write the states along the solved "
                                   "ones as the informed-reset dataset (.npz). --plot draws one solution.")
    p.add_argument("--gaps", default="hard", help="gap set: shipped name or TOML file (default hard)")
    p.add_argument("--roll-bins", dest="roll_bins", type=int, default=80, help="gap-roll bins J (default 80)")
    p.add_argument("--start-bins", dest="start_bins", type=int, default=20,
                   help="start-state cells K (default 20: with 5 geometries and 80 roll bins, the paper's ~8000 "
                        "trajectories; docs/teacher-experiments.md, session 5, compares them with 40 x 8)")
    p.add_argument("--out", default=None, help="output dataset (.npz)")
    p.add_argument("--seed", type=int, default=0, help="seed of the tasks drawn per subspace (default 0)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="solver processes (default: cores)")
    p.add_argument("--limit", type=int, default=None, help="solve only the first N subspaces (for trials)")
    p.add_argument("--plot", default=None, help="draw one solution through a rolled gap to this PNG")
    p.add_argument("--json", action="store_true",
                   help="print one JSON summary: solved_fraction, trajectories_per_s, worst_violation_m")
    p.set_defaults(func=cmd_trajopt)

    from .ppo import PPOArgs

    d = PPOArgs()
    p = sub.add_parser("teacher", help="train the PPO teacher on gap points",
                       description="PPO on gap points (asymmetric actor-critic), with informed reset from a "
                                   "trajectory-optimizer dataset (--ir). Resumes from OUT/checkpoint.pt if present. "
                                   "Logs to OUT/train.log and OUT/progress.csv. Long runs: use nohup ... &.")
    _add_ppo_arguments(p, d)
    p.set_defaults(func=cmd_teacher, reexec=True)

    from .pixel_ppo import PixelPPOArgs

    d = PixelPPOArgs()
    p = sub.add_parser("pixel-rl", help="the pixel-RL baseline: PPO from pixels with the student's network",
                       description="PPO with the pixel student's network (CNN + GRU) as the actor and the "
                                   "teacher's privileged critic, on the teacher's task, reward, informed reset and "
                                   "curriculum (the paper's pixel-RL baseline). Renders every step, so it is ~10x "
                                   "slower than the teacher. Resumes from OUT/checkpoint.pt; `gaprt-train export` "
                                   "writes the result as a pixel policy.")
    _add_ppo_arguments(p, d)
    p.set_defaults(func=cmd_pixel_rl, reexec=True)

    from .distill import add_parser as add_distill

    add_distill(sub)

    p = sub.add_parser("average", help="average the weights of a run's snapshots into one checkpoint",
                       description="Stochastic weight averaging after the run: the element-wise mean of the "
                                   "network weights (and observation statistics) of SOURCES -- checkpoint files, or "
                                   "run directories standing for their snapshots/iter_NN.pt -- written as one "
                                   "checkpoint that `export` (and `teacher --init-from`) accept; it does not resume a "
                                   "run. The snapshots of one run (or of "
                                   "runs forked from one checkpoint) fly better averaged than alone "
                                   "(docs/teacher-experiments.md, session 6).")
    p.add_argument("sources", nargs="+", metavar="SOURCE", help="checkpoint files or run directories")
    p.add_argument("--first", type=int, default=0, help="run directories: the first iteration to take (default 0)")
    p.add_argument("--last", type=int, default=None, help="run directories: the last iteration to take (default all)")
    p.add_argument("--out", required=True, help="the averaged checkpoint (.pt)")
    p.add_argument("--json", action="store_true", help="print one JSON object: out, averaged_from")
    p.set_defaults(func=cmd_average)

    p = sub.add_parser("export", help="export a run to ONNX",
                       description="Export RUN/checkpoint.pt to ONNX: normalisation and action mapping inside the "
                                   "graph, outputs in physical units, metadata per the contract.")
    p.add_argument("run", help="run directory (holds checkpoint.pt) or a checkpoint file, e.g. a distillation's "
                               "RUN/snapshots/iter_NN.pt")
    p.add_argument("--out", required=True, help="output .onnx path")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("mirror-side", help="wrap a pixel or point policy so it flies each gap on its better side",
                       description="Write OUT: the policy SOURCE (.onnx) or, per episode, its mirror image "
                                   "(observation and action mirrored: the policy flying the task's reflection "
                                   "y -> -y). A pixel student's side is latched at the first frame that shows "
                                   "--min-pixels of the gap: the mirror image where the principal axis of the gap's "
                                   "pixels is rolled > 0 (--mirror positive) or < 0 (negative); its recurrent state "
                                   "grows by 2 (side, latched) and still starts at zeros. A point policy's side comes "
                                   "at every step from its gap points (their roll in the world, from roll and pitch, "
                                   "is the same through a flight), only where they are mirror-symmetric (skew < "
                                   "--symmetry-tol): a parallelogram's mirror image is a gap never flown. A learned "
                                   "policy is not symmetric (session 31: session 26's student passed ~91.5% of the "
                                   "mirror-symmetric hard gaps rolled < 0 and ~86% of those rolled > 0), so this flies "
                                   "both halves as it flies the better one. One network pass per step "
                                   "(training/mirror_side.py).")
    p.add_argument("source", help="pixel or point policy (.onnx), e.g. from `gaprt-train export`")
    p.add_argument("--out", required=True, help="output .onnx path")
    p.add_argument("--mirror", choices=("positive", "negative"), default="positive",
                   help="the roll sign of the gaps flown by the mirror image (default positive: for a student that "
                        "passes more of the gaps rolled < 0; compare both with `gaprt-train compare`)")
    p.add_argument("--min-pixels", type=int, default=8,
                   help="gap pixels a frame must show for the side to be latched (default 8; the simulator's "
                        "start states show 30-100)")
    p.add_argument("--symmetry-tol", type=float, default=0.02,  # training.mirror_side.SYMMETRY_TOL (a test holds them equal)
                   help="a point policy: the largest asymmetry of the gap points about their principal axes (odd third "
                        "moments, fourth-moment skew) that counts as mirror-symmetric (default %(default)s; the built-in "
                        "symmetric shapes reach 0.005, the parallelogram 0.07)")
    p.add_argument("--vertical-band-deg", type=float, default=0.0,  # training.mirror_side.VERTICAL_BAND_DEG
                   help="a point policy: fly the policy itself where the gap's long axis is within this of vertical, "
                        "where the side is ambiguous (default %(default)s: a 10 deg band cost 0.6 points and did not "
                        "help with frames older than the attitude)")
    p.add_argument("--unwrap", action="store_true",
                   help="the inverse: write the plain policy inside the mirror-side graph SOURCE (e.g. the teacher "
                        "inside models/point_hard.onnx, to label a student with it as sessions 22-31 did)")
    p.set_defaults(func=cmd_mirror_side)

    p = sub.add_parser("select", help="export the best of a run's snapshots (evaluates each)",
                       description="Export every RUN/snapshots/iter_NN.pt (a distillation keeps one per iteration, "
                                   "a teacher one per --eval-every), "
                                   "fly each on the same seeded episodes of the given gap sets and export the one "
                                   "with the highest mean success rate. Select on a seed other than the one you "
                                   "report on (default 1; evaluate defaults to 0).")
    p.add_argument("run", help="run directory with snapshots/")
    p.add_argument("--gaps", nargs="+", default=["hard"], help="gap sets to score on (default hard)")
    p.add_argument("--episodes", type=int, default=300, help="episodes per snapshot and gap set (default 300)")
    p.add_argument("--seed", type=int, default=1, help="episode seed (default 1)")
    p.add_argument("--first", type=int, default=1, help="skip snapshots before this iteration (default 1)")
    p.add_argument("--threads", type=int, default=1, help="inference threads (default 1)")
    p.add_argument("--averages", nargs="+", type=int, default=None, metavar="F",
                   help="also score the mean of the snapshots' weights from iteration F on, for each F "
                        "(gaprt-train average; it usually beats every single snapshot)")
    p.add_argument("--no-singles", dest="singles", action="store_false",
                   help="with --averages: score only the averages, not each snapshot")
    p.add_argument("--out", required=True, help="output .onnx path of the best snapshot")
    p.add_argument("--json", action="store_true", help="print one JSON summary (the table and the choice)")
    p.set_defaults(func=cmd_select)

    p = sub.add_parser("evaluate", help="evaluate a policy on seeded episodes",
                       description="Fly a policy in the built-in simulator on EPISODES seeded episodes (the same "
                                   "seed gives the same tasks) and print success, collision and timeout rates and "
                                   "the normalized return, overall and per geometry.")
    p.add_argument("--model", default=None, help="ONNX policy to evaluate")
    p.add_argument("--policy", default=None, help="built-in baseline instead of a model: to-pid (plan once, track), to-pid-box (plans kept inside the world box), to-mpc (re-plan every step, track), hover")
    _add_episode_args(p)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("compare", help="fly several policies on the same episodes and test the difference",
                       description="Fly every POLICY on the same seeded episodes and print each one's success rate "
                                   "with its 95% interval and by bank angle, and for each policy after the first "
                                   "the paired difference to the first, with McNemar's exact test on the "
                                   "episodes only one of the two passed. Use it before calling a model better.")
    p.add_argument("policies", nargs="+", metavar="POLICY",
                   help="ONNX model files or built-in baselines (to-pid, hover); the first is the reference")
    _add_episode_args(p)
    p.add_argument("--seeds", type=int, nargs="+", metavar="S",
                   help="fly each of these seeds' episodes instead of --seed's and print each seed's table, then "
                        "the differences per seed and pooled over all of them (JSON: per_seed and pooled); a pooled "
                        "p-value is honest only on seeds not used to choose the policy. Put it after the policies")
    p.set_defaults(func=cmd_compare, seed=None)  # None: --seed not given (0), so that --seeds can refuse it

    p = sub.add_parser("es", help="fine-tune a point policy's last layer by evolution strategies",
                       description="Antithetic evolution strategies on the deterministic policy (what ships): each "
                                   "update flies 2 x --pairs perturbed copies of the actor's last --layers head "
                                   "layers on the same --tasks episodes and steps along the directions whose "
                                   "plus copy flew better than its minus copy (fitness: success + --w-return x "
                                   "normalised return). Every --eval-every updates it writes es_NNNNN.onnx and "
                                   "es_NNNNN.pt to --out and evaluates on --eval-episodes seeded episodes; run "
                                   "the same command again to resume. Measured (docs/teacher-experiments.md, "
                                   "session 12): from session 9's point_hard.onnx, +0.5 points in 60 updates (13 "
                                   "min), then with --steep-fraction 0.75 --lr 2e-4 150 more and the mean of their "
                                   "snapshots (gaprt-train average, export): +2.7 points on hard, session 12's "
                                   "point_hard.onnx. PPO fine-tunes and the analytic gradient lost ground instead.")
    p.add_argument("--source", required=True, help="point policy to start from: .onnx, a teacher run or checkpoint, or an es snapshot (.pt)")
    p.add_argument("--out", required=True, help="run directory (snapshots, resume)")
    p.add_argument("--gaps", default="hard", help="gap set (default hard)")
    p.add_argument("--pairs", type=int, default=16, help="antithetic direction pairs per update (default 16)")
    p.add_argument("--tasks", type=int, default=256, help="episodes each copy flies, the same for all (default 256)")
    p.add_argument("--sigma", type=float, default=0.0005,
                   help="perturbation std per weight (default 0.0005: 0.002 costs the copies ~10 points)")
    p.add_argument("--lr", type=float, default=1e-4, help="Adam step per weight (default 1e-4)")
    p.add_argument("--layers", type=int, default=1, help="head layers searched, from the last (default 1)")
    p.add_argument("--w-return", type=float, default=0.25, help="weight of the normalised return in the fitness")
    p.add_argument("--w-margin", type=float, default=0.0,
                   help="> 0: the copies fly through a ghost wall (nothing stops them) and each episode adds "
                        "W x clip(clearance / --margin-scale-cm, -1, 1), its smallest clearance to the gap's "
                        "edges (negative: how far it missed), to a fitness of success x (1 + --w-return x "
                        "normalised return): a signal from every episode, where success changes only by "
                        "whole episodes (default 0: off)")
    p.add_argument("--margin-scale-cm", type=float, default=1.0,
                   help="clearance at which the margin term saturates, cm (default 1)")
    p.add_argument("--steep-fraction", type=float, default=0.0,
                   help="share of each update's tasks drawn from gaps needing >= --steep-deg of bank (default 0)")
    p.add_argument("--steep-deg", type=float, default=45.0, help="bank of the steep share, deg (default 45)")
    p.add_argument("--updates", type=int, default=60, help="updates in all, counting a resumed run's (default 60)")
    p.add_argument("--eval-every", type=int, default=10, help="updates between snapshots (default 10)")
    p.add_argument("--eval-episodes", type=int, default=1000, help="seeded evaluation episodes (default 1000)")
    p.add_argument("--eval-seed", type=int, default=1, help="their seed (default 1: keep seed 0 for the card)")
    p.add_argument("--seed", type=int, default=0, help="seed of the tasks and directions (default 0)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--json", action="store_true", help="print one JSON object at the end")
    p.set_defaults(func=cmd_es)

    p = sub.add_parser("point-dagger", help="expert iteration: distil a search around a point policy (the one-step lookahead or the CEM-MPC), or a fixed model, into it",
                       description="DAgger for the point policy with a search around it as the expert: the one-step "
                                   "lookahead (training/lookahead.py: K candidate actions flown ahead in copies of the env "
                                   "through a ghost wall, the best by pass + clearance; session 14's teacher passed 71%% "
                                   "of 300 seed-1 hard episodes, the search around it 86-88%%) or, with --expert cem, the "
                                   "CEM-MPC over offset sequences (what sessions 21-22's teachers were made with), or, with "
                                   "--expert policy, a fixed model's actions (e.g. the pixel student's). Each iteration flies "
                                   "--episodes episodes (a share --expert-share by the search itself, the rest by the "
                                   "learner), labels every state with the expert's action (the lookahead's near the wall and the base's "
                                   "elsewhere; the CEM's or the fixed model's at every step), and regresses the learner onto all labels kept (weighted MSE on the "
                                   "squashed action), from the source's weights with its normalisation fixed. Writes "
                                   "it_NNN.onnx / .pt and progress.csv per iteration and evaluates on --eval-episodes "
                                   "seeded episodes; run the same command again to resume (the sample buffer is kept in "
                                   "OUT/buffer_NNN.npz, ~120 MB at the default capacity, so a resumed run trains on what an "
                                   "uninterrupted one would). With --rebase-every N the search's base becomes the learner every N "
                                   "iterations. Measured: docs/teacher-experiments.md, session 14.")
    p.add_argument("--source", required=True, help="point policy to start from (.onnx, teacher run or checkpoint, es snapshot)")
    p.add_argument("--out", required=True, help="run directory (snapshots, progress.csv, resume)")
    p.add_argument("--gaps", default="hard", help="gap set (default hard)")
    p.add_argument("--iterations", type=int, default=20, help="iterations in all, counting a resumed run's (default 20)")
    p.add_argument("--episodes", type=int, default=256, help="episodes per iteration (default 256)")
    p.add_argument("--expert-share", type=float, default=0.25, help="share of the episodes the search flies (default 0.25)")
    p.add_argument("--expert", choices=("lookahead", "cem", "policy"), default="lookahead",
                   help="what labels: the one-step lookahead (default), the CEM-MPC over offset "
                        "sequences (training/sequence_cem.py: 93%% of hard around point_hard.onnx; --candidates is "
                        "then its population, --sigma its std, 0.05 measured), or a fixed policy's actions "
                        "(--expert-model)")
    p.add_argument("--expert-model", metavar="ONNX", default=None,
                   help="with --expert policy: the model whose actions are the labels, point or pixel (a pixel "
                        "model sees rendered frames and keeps its GRU state along each flight), e.g. "
                        "models/pixel.onnx")
    p.add_argument("--candidates", type=int, default=32, help="candidate actions per searched step, the base's included (default 32)")
    p.add_argument("--sigma", type=float, default=0.1, help="std of the candidates' offsets, normalised action units (default 0.1)")
    p.add_argument("--cem-knots", type=int, default=16,
                   help="with --expert cem: offset values per plan (default 16); with --cem-knot-steps, fewer and "
                        "longer knots give labels that depend more on the state: 1 x 80 steps passes as often (93%% "
                        "of 300 hard episodes) and two CEM seeds' plans correlate 0.68 against 0.04 for 16 x 5 "
                        "(scripts/label_noise.py repeat, session 23)")
    p.add_argument("--cem-knot-steps", type=int, default=5,
                   help="with --expert cem: control steps each knot is held (default 5)")
    p.add_argument("--cem-mirror", choices=("start", "stuck", "roll"), default="",
                   help="with --expert cem: where an episode's first plan (start) or any (re-)plan (stuck) finds no "
                        "pass, plan afresh around the base's mirror image (it banks the other way near 90 deg) and "
                        "fly that side if it passes; roll: the side fixed by the task, the mirror image where the "
                        "gap is mirror-symmetric and rolled by > 0, the base elsewhere")
    p.add_argument("--near-m", type=float, default=1.5,
                   help="the lookahead searches within this distance in front of the wall, m, and the samples there "
                        "weigh --near-weight (the CEM and policy experts label every step; default 1.5)")
    p.add_argument("--rebase-every", type=int, default=0, help="the search's base becomes the learner every N iterations (default 0: never)")
    p.add_argument("--capacity", type=int, default=262144, help="samples kept, oldest dropped (default 262,144)")
    p.add_argument("--epochs", type=int, default=2, help="epochs over the samples per iteration (default 2)")
    p.add_argument("--batch", type=int, default=4096, help="samples per gradient step (default 4096)")
    p.add_argument("--lr", type=float, default=1e-4, help="Adam learning rate (default 1e-4)")
    p.add_argument("--near-weight", type=float, default=4.0, help="loss weight of the samples near the wall (default 4)")
    p.add_argument("--steep-fraction", type=float, default=0.0,
                   help="share of each iteration's tasks drawn from the gaps needing >= --steep-deg of bank, where the "
                        "policy fails (default 0: the gap set as is; the evaluation stays uniform)")
    p.add_argument("--steep-deg", type=float, default=45.0, help="bank of the steep share, deg (default 45)")
    p.add_argument("--eval-episodes", type=int, default=300, help="seeded evaluation episodes per iteration (default 300)")
    p.add_argument("--eval-seed", type=int, default=1, help="their seed (default 1: keep seed 0 for the card)")
    p.add_argument("--seed", type=int, default=0, help="seed of the tasks and the search (default 0)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--json", action="store_true", help="print one JSON object at the end")
    p.set_defaults(func=cmd_point_dagger)

    p = sub.add_parser("perturb-search", help="how far a point policy's failures are from a pass",
                       description="Take the failed episodes (with --passes: the passed ones) of a point policy "
                                   "among the 1000 seeded evaluation episodes that need at least --min-bank degrees "
                                   "of bank, and search, with the cross-entropy method through the simulator, for "
                                   "additive action offsets on top of the policy that make them pass. A pass found "
                                   "is a near miss of the policy; none in thousands of rollouts is not. With "
                                   "--passes: the fraction of perturbed rollouts of the passes that still pass.")
    p.add_argument("--model", required=True, help="point policy (ONNX)")
    p.add_argument("--gaps", default="hard", help="gap set (default hard)")
    p.add_argument("--seed", type=int, default=1, help="seed of the evaluation episodes (default 1)")
    p.add_argument("--min-bank", type=float, default=60.0, help="least bank angle the gap needs, deg (default 60)")
    p.add_argument("--geometries", nargs="*", action="extend", help="only these geometries (default all)")
    p.add_argument("--tasks", type=int, default=60, help="episodes searched (default 60)")
    p.add_argument("--samples", type=int, default=256, help="rollouts per task and iteration (default 256)")
    p.add_argument("--iterations", type=int, default=8, help="cross-entropy iterations (default 8)")
    p.add_argument("--sigma", type=float, default=0.1, help="initial offset std, normalised units (default 0.1)")
    p.add_argument("--passes", action="store_true", help="perturb the passes once instead (robustness)")
    p.add_argument("--save-bank", default=None, metavar="FILE.npz",
                   help="write the best pass found per task as an informed-reset dataset (see ir-merge)")
    p.add_argument("--threads", type=int, default=2, help="inference threads (default 2)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_perturb_search)

    p = sub.add_parser("ir-merge", help="merge informed-reset datasets, weighting some up",
                       description="Write one informed-reset dataset holding the trajectories of every BANK "
                                   "(the same gap set). A reset draws a trajectory uniformly, so --repeat N "
                                   "(one count per BANK) makes a small dataset's trajectories N times as likely.")
    p.add_argument("banks", nargs="+", metavar="BANK", help="informed-reset datasets (.npz)")
    p.add_argument("--repeat", type=int, nargs="*", help="how many times each BANK is included (default 1 each)")
    p.add_argument("--out", required=True, help="the merged dataset (.npz)")
    p.set_defaults(func=cmd_ir_merge)

    p = sub.add_parser("report", help="learning curves and tables",
                       description="Plot success rate and normalized return vs env steps for training runs "
                                   "(their progress.csv), with evaluation results (TO+PID as a level line) "
                                   "and write a Markdown table.")
    p.add_argument("--runs", nargs="+", required=True, help="run directories")
    p.add_argument("--eval", nargs="*", action="extend", help="NAME=FILE.json evaluation results (gaprt-train evaluate --json)")
    p.add_argument("--out", default="report", help="output directory (default report/)")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("card", help="write a model card",
                       description="Write MODEL.md next to an ONNX model from its training metadata and "
                                   "evaluation results.")
    p.add_argument("model", help="the .onnx model")
    p.add_argument("--eval", nargs="*", action="extend", help="NAME=FILE.json evaluations (gaprt-train evaluate --json)")
    p.add_argument("--command", nargs="*", action="extend", help="the exact commands that made the model")
    p.add_argument("--notes", default="", help="free text for the card")
    p.set_defaults(func=cmd_card)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # the command line, for what records it
    if getattr(args, "reexec", False) and argv is None:
        _reexec_with_malloc_env()
    from sim_bridge.gapset import GapSetError

    try:
        return int(args.func(args) or 0)
    except (GapSetError, FileNotFoundError, ValueError) as e:
        print(f"gaprt-train: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
