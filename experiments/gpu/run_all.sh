#!/usr/bin/env bash
# One GPU command for the foundation and the task suite (each step under `left`, common.sh):
#   1. the core tests on the GPU (highest matmul precision), 2. bench-gp (default and highest
#   precision), 3. bench-env at N = 4096 for every maze (ceiling in the same run), then 1024
#   for antmaze, at highest precision (physics). JSON and logs under $OUT.
# Usage on the device, from the repo root with .whl carried:  bash experiments/gpu/run_all.sh
source "$(dirname "$0")/common.sh"
need_tinygp
export JAX_PLATFORMS=cuda,cpu  # tinygp (a test oracle) calls back to the CPU
JAX_DEFAULT_MATMUL_PRECISION=highest timeout "$(left 150)" python3 -m pytest -q -p no:cacheprovider \
  tests/test_gp.py tests/test_kalman.py tests/test_objective.py > "$OUT/tests_core.log" 2>&1
echo "core tests rc=$?"; tail -2 "$OUT/tests_core.log"
timeout "$(left 100)" python3 -m experiments.bench_gp --out "$OUT" > "$OUT/bench_gp_default.log" 2>&1
JAX_DEFAULT_MATMUL_PRECISION=highest timeout "$(left 100)" python3 -m experiments.bench_gp --out "$OUT" \
  --tag highest > "$OUT/bench_gp_highest.log" 2>&1
export JAX_DEFAULT_MATMUL_PRECISION=highest
timeout "$(left 300)" python3 -m experiments.bench_env --tasks antmaze,antpush,antfall,antfourrooms \
  --envs 4096 --steps 20 --repeats 3 --out "$OUT" --tag n4096 > "$OUT/bench_env_4096.log" 2>&1
timeout "$(left 100)" python3 -m experiments.bench_env --tasks antmaze --envs 1024 --steps 20 \
  --repeats 3 --out "$OUT" --tag n1024 > "$OUT/bench_env_1024.log" 2>&1
for f in "$OUT"/bench_*.log; do echo "== $f"; grep -v -i warp "$f" | tail -9; done
