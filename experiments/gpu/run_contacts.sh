#!/usr/bin/env bash
# GPU command for issue #3 (Push/Fall at 0.43-0.45 x the plain ant on the GPU): price the
# movable block's and the ant's box pairs on the device, one mjx.step of N envs per variant
# (experiments/bench_contacts.py; all programs compiled side by side first, then timed one
# by one, the plain ant in the same run). Highest matmul precision (physics).
# Usage on the device, from the repo root with .whl carried:
#   bash experiments/gpu/run_contacts.sh
#   TASKS=antpush VARIANTS=full,pairs10 N=1024 bash experiments/gpu/run_contacts.sh
source "$(dirname "$0")/common.sh"
export JAX_PLATFORMS=cuda,cpu JAX_DEFAULT_MATMUL_PRECISION=highest
timeout "${CONTACTS_TIMEOUT:-540}" python3 -m experiments.bench_contacts --envs "${N:-4096}" \
  --tasks "${TASKS:-antpush,antfall}" \
  --variants "${VARIANTS:-full,no_block,static_block,soft_solimp}" \
  --out "$OUT" --tag "gpu-n${N:-4096}" > "$OUT/contacts.log" 2>&1
echo "bench_contacts rc=$?"; grep -v -i "warp\|deprecat" "$OUT/contacts.log" | tail -22
