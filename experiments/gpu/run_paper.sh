#!/usr/bin/env bash
# GPU command for one of the paper's experiments (issue #6/#8) at a budget that fits one
# command: EXP (table1 table3 noise window ablation transfer latents), STEPS, SEEDS (vmapped),
# TASKS/METHODS (optional subsets), highest matmul precision (physics). The collected
# runs.csv, latents.csv and manifest.json come back under $OUT; copy them to results/EXP/ and
# run `make figures` here.
# Usage on the device, from the repo root with .whl carried:
#   EXP=table3 TASKS=antmaze METHODS=hlps STEPS=300000 SEEDS=10 bash experiments/gpu/run_paper.sh
source "$(dirname "$0")/common.sh"
export JAX_PLATFORMS=cuda,cpu JAX_DEFAULT_MATMUL_PRECISION=highest
args=(--steps "${STEPS:-200000}" --seeds "${SEEDS:-10}" --runs-dir /tmp/runs --out "$OUT")
[ -n "${TASKS:-}" ] && args+=(--tasks "$TASKS")
[ -n "${METHODS:-}" ] && args+=(--methods "$METHODS")
# --time-limit: the runs share what is left (each stops at its last evaluation that fits and
# is collected into $OUT); the timeout, 30 s later, is only a guard.
t=$(left "${PAPER_TIMEOUT:-530}")
timeout "$t" python3 -m experiments.paper "${EXP:-ablation}" "${args[@]}" --time-limit $((t - 30)) \
  > "$OUT/paper.log" 2>&1
echo "paper rc=$?"; grep -v -i warp "$OUT/paper.log" | tail -12
