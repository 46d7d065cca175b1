#!/usr/bin/env bash
# GPU command: the full-size physics check (64 envs x 2000 steps per maze, make check-walls),
# then the core tests on the GPU. Highest matmul precision. JSON and logs under $OUT.
# Usage on the device, from the repo root with .whl carried:  bash experiments/gpu/run_walls.sh
source "$(dirname "$0")/common.sh"
need_tinygp
export JAX_PLATFORMS=cuda,cpu JAX_DEFAULT_MATMUL_PRECISION=highest
timeout 400 python3 -m experiments.check_walls --out "$OUT" > "$OUT/check_walls.log" 2>&1
echo "check-walls rc=$?"; grep -v -i warp "$OUT/check_walls.log" | tail -9
timeout "$(left 130)" python3 -m pytest -q -p no:cacheprovider tests/test_gp.py tests/test_kalman.py \
  tests/test_objective.py > "$OUT/tests_core.log" 2>&1
echo "core tests rc=$?"; tail -2 "$OUT/tests_core.log"
