#!/usr/bin/env bash
# GPU command for issue #9's throughput row on a multi-GPU kind (nvidia-h100-x2 or larger):
# make bench-devices over 1, 2, ... of the host's cards in one run (the 1-card row is the
# baseline), flat SAC on antmaze by default; AGENT=hlps for HLPS. Highest matmul precision.
# Usage on the device, from the repo root with .whl carried:
#   DEVICES=1,2 SEEDS=2 N=256 bash experiments/gpu/run_devices.sh            # x2
#   DEVICES=1,2,4,8 SEEDS=8 N=256 bash experiments/gpu/run_devices.sh        # x8
#   DEVICES=1,2 SEEDS=1 N=256 bash experiments/gpu/run_devices.sh            # one seed's envs split
source "$(dirname "$0")/common.sh"
export JAX_PLATFORMS=cuda,cpu JAX_DEFAULT_MATMUL_PRECISION=highest
timeout "${DEVICES_TIMEOUT:-540}" python3 -m experiments.bench_devices --devices "${DEVICES:-1,2}" \
  --agent "${AGENT:-sac}" --seeds "${SEEDS:-2}" --envs "${N:-256}" --updates "${UPD:-64}" \
  --batch "${BATCH:-256}" --out "$OUT" --tag "gpu-${AGENT:-sac}-n${N:-256}" > "$OUT/devices.log" 2>&1
echo "bench_devices rc=$?"; grep -v -i "warp\|deprecat" "$OUT/devices.log" | tail -12
