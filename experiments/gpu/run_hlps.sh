#!/usr/bin/env bash
# GPU command for HLPS (issue #5): make bench-hlps at N = 16, 256, 2048 (HLPS vs flat SAC vs
# the update-rate ceiling) and 1 vs 10 seeds, highest matmul precision (physics); JSON and
# logs under $OUT, partial rows survive a time-out. Then the pointmaze learning check.
# Usage on the device, from the repo root with .whl carried:  bash experiments/gpu/run_hlps.sh
source "$(dirname "$0")/common.sh"
export JAX_PLATFORMS=cuda,cpu JAX_DEFAULT_MATMUL_PRECISION=highest
timeout "$(left "${BENCH_TIMEOUT:-420}")" python3 -m experiments.bench_hlps --envs ${BENCH_ENVS:-16,256,2048} \
  --out "$OUT" > "$OUT/bench_hlps.log" 2>&1
echo "bench rc=$?"; grep -v -i warp "$OUT/bench_hlps.log" | tail -8
timeout "$(left "${CHECK_TIMEOUT:-150}")" python3 -m experiments.check_learning > "$OUT/check_learning.log" 2>&1
echo "check rc=$?"; grep -v -i warp "$OUT/check_learning.log" | tail -6
