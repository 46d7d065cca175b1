#!/usr/bin/env bash
# GPU command for XLA's CUDA-graph command buffers (docs/gpu-notes.md plan item 0d): bench_env's
# step time of N envs (the plain ant beside ${TASKS}) with the command buffers extended to
# while loops and conditionals (tag cmdbuf-on), XLA's default set (cmdbuf-default: XLA_FLAGS
# unset) and switched off (cmdbuf-off), one after the other in the same command. MODES picks
# some of them (default "default on off"). On 2026-12-24 (H200, N 256) on/off was 2.25 x, and
# "off" drops XLA's default buffers too, so it is not the baseline for "on"; the default
# row, added after that run, is: in the same run (thirtieth session, H200, N 256) on/default
# was 0.93, and at N 1 (thirty-first session, H100) 0.89, so the default set stays and this
# item is closed (BENCHMARKS.md). The env's step is a chain of small launches at N <= 256
# (its latency, not its FLOPs, sets the rate there); a command buffer replays such a chain
# as one CUDA graph. Highest matmul precision (physics). bench_env records XLA_FLAGS in its JSON.
# Tags are plain words: a file name with '+' or ',' does not come back from $OUT.
# Usage on the device, from the repo root with .whl carried (timeout_s >= 3 x CMDBUF_TIMEOUT
# + 30): bash experiments/gpu/run_cmdbuf.sh          # N=1,256 by default
source "$(dirname "$0")/common.sh"
export JAX_PLATFORMS=cuda,cpu JAX_DEFAULT_MATMUL_PRECISION=highest
modes=${MODES:-default on off}
for mode in $modes; do  # every mode checked before the first one runs
  case $mode in default|on|off) ;; *) echo "MODES: unknown mode '$mode' (allowed: default on off)"; exit 2 ;; esac
done
for mode in $modes; do
  case $mode in
    default) flags= ;;
    on) flags=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL ;;
    off) flags=--xla_gpu_enable_command_buffer= ;;
  esac
  XLA_FLAGS="$flags" timeout "$(left "${CMDBUF_TIMEOUT:-130}")" python3 -m experiments.bench_env \
    --tasks "${TASKS:-antpush}" --envs "${N:-1,256}" --steps 20 --repeats 3 \
    --out "$OUT" --tag "cmdbuf-$mode" > "$OUT/cmdbuf-$mode.log" 2>&1
  echo "bench_env cmdbuf-$mode (XLA_FLAGS='$flags') rc=$?"; grep -v -i "warp\|deprecat" "$OUT/cmdbuf-$mode.log" | tail -6
done
