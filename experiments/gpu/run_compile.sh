#!/usr/bin/env bash
# GPU command for make bench-compile (#8): the HLPS trainer's compile time with a cold and a
# warm XLA compilation cache, in the same run, at the learning preset's shapes (256 envs x 10
# seeds). Physics at its own highest precision (envs.Physics.matmul_precision); the global
# flag is set as in the learning runs. ≈ 159 s cold (#4 in docs/gpu-notes.md) + the warm run.
# Usage on the device, from the repo root with .whl carried:  bash experiments/gpu/run_compile.sh
source "$(dirname "$0")/common.sh"
export JAX_PLATFORMS=cuda,cpu JAX_DEFAULT_MATMUL_PRECISION=highest
timeout "${COMPILE_TIMEOUT:-540}" python3 -m experiments.bench_compile --task "${TASK:-antmaze}" \
  --num-envs "${N:-256}" --seeds "${SEEDS:-10}" --steps "$(( ${N:-256} * 4 ))" \
  --out "$OUT" --tag "${TAG:-gpu}" 2>&1 | grep -v -i "warp"
