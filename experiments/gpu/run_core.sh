#!/usr/bin/env bash
# GPU run for the pure core: the test suite on the GPU (float32 at highest matmul precision),
# then make bench-gp at default and at highest matmul precision. JSON and logs under $OUT.
# Usage on the device:  bash experiments/gpu/run_core.sh
source "$(dirname "$0")/common.sh"
need_tinygp
export JAX_PLATFORMS=cuda,cpu  # tinygp (a test oracle) calls back to the CPU
JAX_DEFAULT_MATMUL_PRECISION=highest python3 -m pytest -q -p no:cacheprovider tests \
  > "$OUT/tests.log" 2>&1; echo "tests rc=$?" | tee -a "$OUT/tests.log"; tail -3 "$OUT/tests.log"
python3 -m experiments.bench_gp --out "$OUT" > "$OUT/bench_gp_default.log" 2>&1
JAX_DEFAULT_MATMUL_PRECISION=highest python3 -m experiments.bench_gp --out "$OUT" --tag highest \
  > "$OUT/bench_gp_highest.log" 2>&1
tail -8 "$OUT/bench_gp_default.log" "$OUT/bench_gp_highest.log"
