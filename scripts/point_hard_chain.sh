#!/usr/bin/env bash
# The shipped point_hard teacher's training (models/point_hard.md) as one resumable chain of fifteen
# stages. First eight `gaprt-train teacher` (PPO) stages, each started from the previous stage's checkpoint and
# stopped (--stop-at) where the shipped chain was stopped by hand; stages 4 to 8 are averaged
# over their snapshots. Run it again after an interruption: every stage resumes from its
# checkpoint, and a finished stage only re-reads its checkpoint. ~660M env steps: ~4 h alone on
# 2 cores, ~8 h with a second run on the machine. Stage 8's average (PREFIX.pt) is session 9's teacher,
# the one pixel.onnx was distilled from; stages 9-10 (session 12, ~1 h) fine-tune it by evolution
# strategies into session 12's point_hard.onnx (PREFIX-es.pt); stage 11 (session 15, ~40 min on one core)
# distils the one-step lookahead search around it back into it (`gaprt-train point-dagger`): session 15's
# point_hard.onnx (PREFIX-pd.pt); stage 12 (sessions 15-16, ~50 min on one core) does it again with the
# search's base re-set every 6 iterations: session 16's (PREFIX-pd2.pt); stages 13-15 (sessions 21-22, ~2.7 h
# on one core) use the CEM-MPC over whole flights as the expert instead: session 21's (PREFIX-cem.pt), then
# session 22's point_hard.onnx (PREFIX-cem3.pt), the last stage with 60% of its tasks among the steep gaps.
# The shipped file is that policy wrapped (session 32, no training): `gaprt-train mirror-side` on its export.
#
# usage: scripts/point_hard_chain.sh PREFIX [TEACHER_ARGS...]
#   PREFIX        run directories PREFIX-1 .. PREFIX-15, the stage averages PREFIX-4.pt .. PREFIX-7.pt
#                 (PREFIX-6.pt: session 8's teacher), PREFIX.pt (session 9's), PREFIX-es.pt (session 12's
#                 point_hard.onnx), PREFIX-pd.pt (session 15's), PREFIX-pd2.pt (session 16's), PREFIX-cem.pt
#                 (session 21's), PREFIX-cem2.pt and PREFIX-cem3.pt (session 22's, inside the shipped one)
#   TEACHER_ARGS  added to the PPO stages 1-8, e.g. --no-awareness (the paper's w/o-DA ablation);
#                 not --reward, which the stages set themselves
#   GAPRT_CHAIN_CHECK=1  run nothing: parse every stage's command line with gaprt-train's own parser
#
# Differences from the shipped chain, which grew by hand over many sessions: stage 1 uses its
# final settings from the start (the shipped run began with --curriculum-threshold 0.75 and
# without lambda_roll_align, see models/point_hard.md), and every stage evaluates itself every
# 150 iterations (stages 1-2 of the shipped chain predate that).
set -euo pipefail
if [ $# -lt 1 ] || [[ $1 == -* ]]; then
    sed -n '2,29p' "$0" | sed 's/^# \{0,1\}//'
    exit 2
fi
prefix=$1
shift
for a in "$@"; do
    if [ "$a" = "--reward" ]; then echo "error: the stages set --reward themselves" >&2; exit 2; fi
done
export NUMBA_NUM_THREADS=${NUMBA_NUM_THREADS:-1}
check=${GAPRT_CHAIN_CHECK:-}
if [ -n "$check" ]; then  # every gaprt-train call is written down, to be parsed at the end
    checked=$(mktemp)
    trap 'rm -f "$checked"' EXIT
    gaprt-train() { printf '%q ' "$@" >> "$checked"; echo >> "$checked"; }
fi
missing() { [ -n "$check" ] || [ ! -f "$1" ]; }  # a stage's output to make (in a check: every one)
common=(--shaping-lateral-weight 16 --checkpoint-every 10 --threads "${THREADS:-1}" "$@")

# the informed-reset datasets (kept when they exist; the 8000-trajectory set takes ~40 min on one core)
missing runs/ir_simple.npz && gaprt-train trajopt --gaps simple --roll-bins 40 --start-bins 8 --out runs/ir_simple.npz
missing runs/ir_hard.npz && gaprt-train trajopt --gaps hard --roll-bins 40 --start-bins 8 --out runs/ir_hard.npz
missing runs/ir_hard8k.npz && gaprt-train trajopt --gaps hard --roll-bins 80 --start-bins 20 --out runs/ir_hard8k.npz

# 1: simple gaps, curriculum from 3x, speed limit 2.5 m/s (123.2M steps)
gaprt-train teacher --gaps simple --ir runs/ir_simple.npz --curriculum 3.0 --curriculum-step 0.1 \
    --curriculum-threshold 0.6 --reward v_max_m_s=2.5 lambda_roll_align=0.05 \
    --steps 150000000 --stop-at 123207680 --out "$prefix-1" "${common[@]}"
# 2: hard gaps, the paper's speed limit (4 m/s), curriculum from 1.3x (80.6M steps)
gaprt-train teacher --gaps hard --ir runs/ir_hard.npz --init-from "$prefix-1" --lr 2.5e-4 --curriculum 1.3 \
    --curriculum-step 0.1 --curriculum-threshold 0.6 --reward lambda_roll_align=0.05 \
    --steps 100000000 --stop-at 80609280 --out "$prefix-2" "${common[@]}"
# 3: real-size gaps only, exploration std reset and floored (137.6M steps)
gaprt-train teacher --gaps hard --ir runs/ir_hard.npz --init-from "$prefix-2" --reset-std \
    --init-log-std -3.0 -2.5 -3.0 -3.0 --min-log-std -3.5 --lr 2.5e-4 --reward lambda_roll_align=0.05 \
    --steps 200000000 --stop-at 137625600 --out "$prefix-3" "${common[@]}"
# 4: the 8000-trajectory informed-reset set (59.0M steps), then the mean of its snapshots 300-900
gaprt-train teacher --gaps hard --ir runs/ir_hard8k.npz --init-from "$prefix-3" --min-log-std -3.5 --lr 2.5e-4 \
    --reward lambda_roll_align=0.05 --steps 200000000 --stop-at 58982400 --out "$prefix-4" "${common[@]}"
missing "$prefix-4.pt" && gaprt-train average "$prefix-4" --first 300 --last 900 --out "$prefix-4.pt"
# 5: from the stage-4 average, a 16x stronger pull across the gap's narrow side (88.5M steps)
gaprt-train teacher --gaps hard --ir runs/ir_hard8k.npz --init-from "$prefix-4.pt" --min-log-std -3.5 --lr 2.5e-4 \
    --reward lambda_roll_align=0.05 shaping_across_weight=256 --steps 200000000 --stop-at 88473600 \
    --out "$prefix-5" "${common[@]}"
missing "$prefix-5.pt" && gaprt-train average "$prefix-5" --out "$prefix-5.pt"
# 6: from the stage-5 average, a penalty on steep-gap drift towards the thrust side (78.6M steps), then
# the mean of its snapshots 600-1050
gaprt-train teacher --gaps hard --ir runs/ir_hard8k.npz --init-from "$prefix-5.pt" --min-log-std -3.5 --lr 2.5e-4 \
    --reward lambda_roll_align=0.05 shaping_across_weight=256 lambda_thrust_drift=0.2 --steps 200000000 \
    --stop-at 78643200 --out "$prefix-6" "${common[@]}"
missing "$prefix-6.pt" && gaprt-train average "$prefix-6" --first 600 --last 1050 --out "$prefix-6.pt"
# 7: from the stage-6 average, a bonus per m/s of speed at the wall's centre plane, the speed limit at 7 m/s
# (59.0M steps), then the mean of its snapshots 450-900
gaprt-train teacher --gaps hard --ir runs/ir_hard8k.npz --init-from "$prefix-6.pt" --min-log-std -3.5 --lr 2.5e-4 \
    --reward lambda_roll_align=0.05 shaping_across_weight=256 lambda_thrust_drift=0.2 v_max_m_s=7 w_pass_speed=0.3 \
    --steps 200000000 --stop-at 58982400 --out "$prefix-7" "${common[@]}"
missing "$prefix-7.pt" && gaprt-train average "$prefix-7" --first 450 --last 900 --out "$prefix-7.pt"
# 8: from the stage-7 average, a stronger speed bonus, the limit at 8 m/s (39.3M steps), then the mean of snapshots 300-600
gaprt-train teacher --gaps hard --ir runs/ir_hard8k.npz --init-from "$prefix-7.pt" --min-log-std -3.5 --lr 2.5e-4 \
    --reward lambda_roll_align=0.05 shaping_across_weight=256 lambda_thrust_drift=0.2 v_max_m_s=8 w_pass_speed=1.0 \
    --steps 200000000 --stop-at 39321600 --out "$prefix-8" "${common[@]}"
missing "$prefix.pt" && gaprt-train average "$prefix-8" --first 300 --last 600 --out "$prefix.pt"
echo "teacher: $prefix.pt (export with: gaprt-train export $prefix.pt --out FILE.onnx)"
# 9-10 (session 12): evolution strategies on the deterministic policy's last layer, then the steep gaps weighted
# up (150 updates), and the mean of those snapshots: the shipped point_hard.onnx. ES is as sensitive to float
# rounding as the policy: from PREFIX.pt instead of the session's ONNX file it replays the method, not the weights.
gaprt-train es --source "$prefix.pt" --out "$prefix-9" --updates 60 --eval-every 10 --threads "${THREADS:-1}"
gaprt-train es --source "$prefix-9/es_00060.pt" --out "$prefix-10" --lr 2e-4 --steep-fraction 0.75 --steep-deg 45 \
    --updates 150 --eval-every 25 --threads "${THREADS:-1}"
missing "$prefix-es.pt" && gaprt-train average "$prefix-10"/es_000{25,50,75}.pt "$prefix-10"/es_00{100,125,150}.pt \
    --out "$prefix-es.pt"
echo "teacher after ES: $prefix-es.pt (export with: gaprt-train export $prefix-es.pt --out FILE.onnx)"
# 11 (session 15): DAgger with the lookahead search around the ES teacher as the expert (17 iterations of 512
# episodes, 32 candidates), and the mean of iterations 10-17: session 15's point_hard.onnx
gaprt-train point-dagger --source "$prefix-es.pt" --out "$prefix-11" --iterations 17 --episodes 512 --candidates 32 \
    --lr 2e-4 --epochs 4 --eval-episodes 1000 --threads "${THREADS:-1}"
missing "$prefix-pd.pt" && gaprt-train average "$prefix-11"/it_0{10..17}.pt --out "$prefix-pd.pt"
echo "teacher after point-dagger: $prefix-pd.pt (export with: gaprt-train export $prefix-pd.pt --out FILE.onnx)"
# 12 (sessions 15-16): point-dagger again from that mean, the search's base re-set to the learner every 6 iterations,
# and the mean of iterations 12-19: session 16's point_hard.onnx. The shipped run was stopped after iteration 17 and
# resumed with an empty sample buffer (point-dagger did not keep it then) and iterations 1-17 ran before the
# encoder's ELU moved after the max (same values, gradients differ on rounding ties): this call, uninterrupted,
# replays the method, not the shipped weights.
gaprt-train point-dagger --source "$prefix-pd.pt" --out "$prefix-12" --iterations 19 --episodes 512 --candidates 32 \
    --lr 2e-4 --epochs 4 --eval-episodes 1000 --rebase-every 6 --threads "${THREADS:-1}"
missing "$prefix-pd2.pt" && gaprt-train average "$prefix-12"/it_0{12..19}.pt --out "$prefix-pd2.pt"
echo "teacher after point-dagger 2: $prefix-pd2.pt (export with: gaprt-train export $prefix-pd2.pt --out FILE.onnx)"
# 13 (session 21): point-dagger with the CEM-MPC around the learner's source as the expert (64 offset sequences
# of 16 x 100 ms per round, 8 rounds per plan, 2 per re-plan every 5 steps), 20 iterations, the mean of 8-20
gaprt-train point-dagger --source "$prefix-pd2.pt" --out "$prefix-13" --iterations 20 --episodes 512 --expert cem \
    --candidates 64 --sigma 0.05 --lr 2e-4 --epochs 4 --eval-episodes 1000 --threads "${THREADS:-1}"
missing "$prefix-cem.pt" && gaprt-train average "$prefix-13"/it_0{08..20}.pt --out "$prefix-cem.pt"
echo "teacher after the CEM-MPC: $prefix-cem.pt (export with: gaprt-train export $prefix-cem.pt --out FILE.onnx)"
# 14 (session 22): the same again from that mean (seed 5), 20 iterations, the mean of 4-20 (not shipped alone)
gaprt-train point-dagger --source "$prefix-cem.pt" --out "$prefix-14" --iterations 20 --episodes 512 --expert cem \
    --candidates 64 --sigma 0.05 --lr 2e-4 --epochs 4 --eval-episodes 1000 --seed 5 --threads "${THREADS:-1}"
missing "$prefix-cem2.pt" && gaprt-train average "$prefix-14"/it_0{04..20}.pt --out "$prefix-cem2.pt"
# 15 (session 22): from that mean (seed 7), 60% of each iteration's tasks among the gaps needing >= 60 deg of bank,
# 18 iterations, the mean of 8-18: session 22's point_hard.onnx (inside the shipped one since session 32). The shipped stages 13-15 started from the ONNX
# exports of their sources and were stopped by hand (at 22 / 20 / 19 iterations): this replays the method.
gaprt-train point-dagger --source "$prefix-cem2.pt" --out "$prefix-15" --iterations 18 --episodes 512 --expert cem \
    --candidates 64 --sigma 0.05 --lr 2e-4 --epochs 4 --eval-episodes 1000 --seed 7 --steep-fraction 0.6 \
    --steep-deg 60 --threads "${THREADS:-1}"
missing "$prefix-cem3.pt" && gaprt-train average "$prefix-15"/it_0{08..18}.pt --out "$prefix-cem3.pt"
echo "the shipped teacher's recipe: $prefix-cem3.pt (export with: gaprt-train export $prefix-cem3.pt --out FILE.onnx;" \
     "the shipped file is that flown on its better side: gaprt-train mirror-side FILE.onnx --out point_hard.onnx)"
if [ -n "$check" ]; then
    PYTHONPATH="$(cd "$(dirname "$0")/.." && pwd)${PYTHONPATH:+:$PYTHONPATH}" "${PYTHON:-python3}" - "$checked" <<'EOF'
import shlex
import sys

from training.cli import build_parser

lines = [line for line in open(sys.argv[1]) if line.strip()]
for i, line in enumerate(lines, 1):
    try:
        build_parser().parse_args(shlex.split(line))  # a bad flag or value: argparse's message on stderr
    except SystemExit:
        print(f"command {i} of {len(lines)} does not parse: gaprt-train {line.strip()}", file=sys.stderr)
        sys.exit(2)
print(f"checked {len(lines)} gaprt-train command lines: each one parses")
EOF
fi
