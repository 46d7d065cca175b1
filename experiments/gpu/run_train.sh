#!/usr/bin/env bash
# GPU command for the jitted core (issue #4): a short CLI run of the trainer on the point task
# (checks the trainer, orbax and the CSV on the image's jax), then make bench-train at
# N = 16, 256, 2048 against brax's SAC, and 1 vs 10 vmapped seeds at N = 16. Highest matmul
# precision (physics). JSON and logs under $OUT; partial rows survive a time-out.
# Usage on the device, from the repo root with .whl carried:  bash experiments/gpu/run_train.sh
source "$(dirname "$0")/common.sh"
export JAX_PLATFORMS=cuda,cpu JAX_DEFAULT_MATMUL_PRECISION=highest
timeout 90 python3 -m hlps_jax.train --task point --steps 4000 --seeds 2 --runs-dir /tmp/runs \
  --quiet > "$OUT/train_point.log" 2>&1; echo "point rc=$?"; grep -v -i warp "$OUT/train_point.log" | tail -3
cp /tmp/runs/point_sac/metrics.csv "$OUT/point_metrics.csv" 2>/dev/null
timeout "$(left "${BENCH_TIMEOUT:-450}")" python3 -m experiments.bench_train --envs ${BENCH_ENVS:-16,256,2048} \
  --steps 40 --seeds 10 --seeds-envs 16 --out "$OUT" > "$OUT/bench_train.log" 2>&1
echo "bench rc=$?"; grep -v -i warp "$OUT/bench_train.log" | tail -9
