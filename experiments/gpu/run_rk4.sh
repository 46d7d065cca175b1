#!/usr/bin/env bash
# GPU command for the rolled RK4 (envs.Physics.rk4_unroll; docs/gpu-notes.md plan item 0b):
# bench_env's compile and step time of N envs (the plain ant beside ${TASKS}) with MJX's RK4
# stage loop rolled (1, the default) and unrolled (3, MJX's own), one after the other in the
# same command. Highest matmul precision (physics).
# Usage on the device, from the repo root with .whl carried: bash experiments/gpu/run_rk4.sh
source "$(dirname "$0")/common.sh"
export JAX_PLATFORMS=cuda,cpu JAX_DEFAULT_MATMUL_PRECISION=highest
for unroll in 1 3; do
  timeout "$(left "${RK4_TIMEOUT:-150}")" python3 -m experiments.bench_env --tasks "${TASKS:-antpush}" \
    --envs "${N:-4096}" --steps 20 --repeats 3 --option "rk4_unroll=$unroll" \
    --out "$OUT" --tag "gpu-rk4-unroll$unroll" > "$OUT/rk4-unroll$unroll.log" 2>&1
  echo "bench_env rk4_unroll=$unroll rc=$?"; grep -v -i "warp\|deprecat" "$OUT/rk4-unroll$unroll.log" | tail -6
done
