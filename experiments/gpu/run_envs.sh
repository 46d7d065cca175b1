#!/usr/bin/env bash
# GPU command for the task suite: bench-env at N = 4096, one task per program (each with the
# plain-ant ceiling in the same run), then N = 1024 for antmaze; highest matmul precision
# (physics). Partial results survive a time-out. JSON and logs under $OUT.
# Usage on the device, from the repo root with .whl carried:  bash experiments/gpu/run_envs.sh
source "$(dirname "$0")/common.sh"
export JAX_PLATFORMS=cuda,cpu JAX_DEFAULT_MATMUL_PRECISION=highest
for task in antmaze antpush antfall antfourrooms; do
  timeout 150 python3 -m experiments.bench_env --tasks $task --envs 4096 --steps 20 --repeats 3 \
    --out "$OUT" --tag "$task-n4096" > "$OUT/bench_env_$task.log" 2>&1
  grep -v -i warp "$OUT/bench_env_$task.log" | tail -4
done
timeout 100 python3 -m experiments.bench_env --tasks antmaze --envs 1024 --steps 20 --repeats 3 \
  --out "$OUT" --tag antmaze-n1024 > "$OUT/bench_env_1024.log" 2>&1
grep -v -i warp "$OUT/bench_env_1024.log" | tail -4
