#!/usr/bin/env bash
# GPU command for the grouped evaluation (TrainConfig.eval_group, docs/gpu-notes.md plan item
# 0w): make bench-eval on ${TASK:-antmaze} with HLPS, 10 seeds x 2 x 10 episodes per snapshot,
# G = 1 (the baseline) and ${EVAL_GROUPS:-4,8} in one process (not GROUPS: bash keeps that one
# for the user's group ids); highest matmul precision (physics).
# JSON and log under $OUT.
# Usage on the device, from the repo root with .whl carried:  bash experiments/gpu/run_eval.sh
source "$(dirname "$0")/common.sh"
export JAX_PLATFORMS=cuda,cpu JAX_DEFAULT_MATMUL_PRECISION=highest
timeout "$(left "${EVAL_TIMEOUT:-500}")" python3 -m experiments.bench_eval --task "${TASK:-antmaze}" \
  --agent "${AGENT:-hlps}" --seeds "${SEEDS:-10}" --groups "${EVAL_GROUPS:-4,8}" \
  --repeats "${REPEATS:-1}" --out "$OUT" --tag gpu > "$OUT/bench_eval.log" 2>&1
echo "bench_eval rc=$?"; grep -v -i "warp\|deprecat" "$OUT/bench_eval.log" | tail -8
