#!/usr/bin/env bash
# GPU command for issue #3 (Push/Fall's block DOFs halve an mjx.step on the GPU): time each
# stage of mjx.forward on its own for the plain ant, Push and Push without the block's slide
# joints, and batched Cholesky factor+solve for n = 12..32 (experiments/bench_stages.py).
# Highest matmul precision (physics) unless PRECISION says otherwise.
# Usage on the device, from the repo root with .whl carried:
#   bash experiments/gpu/run_stages.sh
#   MODELS=ant,antfall,antfall:static_block N=1024 bash experiments/gpu/run_stages.sh
#   STAGES=identity,crb,factor_m,solve bash experiments/gpu/run_stages.sh   (fewer compiles)
#   STAGES=solve PROFILE=solve SIZES= bash experiments/gpu/run_stages.sh   (solve's XLA ops)
source "$(dirname "$0")/common.sh"
export JAX_PLATFORMS=cuda,cpu JAX_DEFAULT_MATMUL_PRECISION=${PRECISION:-highest}
TAG=${TAG:-gpu-n${N:-4096}}
timeout "${STAGES_TIMEOUT:-400}" python3 -m experiments.bench_stages --envs "${N:-4096}" \
  --models "${MODELS:-ant,antpush,antpush:static_block}" ${STAGES:+--stages "$STAGES"} \
  ${PROFILE:+--profile "$PROFILE"} ${SIZES+--linalg-sizes "$SIZES"} \
  --out "$OUT" --tag "$TAG" > "$OUT/stages-$TAG.log" 2>&1
echo "bench_stages rc=$? (precision $JAX_DEFAULT_MATMUL_PRECISION)"
grep -v -i "warp\|deprecat\|^{" "$OUT/stages-$TAG.log" | tail -"${TAIL:-32}"
