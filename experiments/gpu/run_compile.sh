#!/usr/bin/env bash
# GPU command for make bench-compile (#8): the HLPS trainer's compile time with a cold and a
# warm XLA compilation cache, in the same run, at the learning preset's shapes (256 envs x 10
# seeds). Physics at its own highest precision (envs.Physics.matmul_precision); the global
# flag is set as in the learning runs. ≈ 159 s cold (#4 in docs/gpu-notes.md) + the warm run,
# so only the cache phase runs here (PHASES=cache,short,rk4 adds bench_compile's in-process rows,
# several more compiles each: give those a command of their own). The JSON is rewritten
# after every phase; the log is kept under $OUT.
# PHASES=flags: one cold process per FLAG_SETS entry (';'-separated XLA_FLAGS, 'default' the
# baseline; default "default;--xla_gpu_autotune_level=0": XLA's GEMM autotuning runs at every
# cold compile), compile s, process s and env steps/s as ratios to the first, in one command.
# At the 10 x 1 024 learning shapes each process takes ~210 s (compile ~150 s, 80 training
# steps, the last 20 with updates: bench_compile's learning starts are 60 x N at this N; one
# evaluation ~22 s): TASK=antpush N=1024 STEPS=81920 PHASES=flags TAG=autotune BUDGET=440
# with timeout_s 450.
# Measured (BENCHMARKS.md): autotune level 0 compiles 0.71 x and trains 0.62 x (H200);
# FLAG_SETS="default;--xla_gpu_enable_triton_gemm=false" compiles 0.64 x and trains 0.95 x (H100).
# Usage on the device, from the repo root with .whl carried:  bash experiments/gpu/run_compile.sh
source "$(dirname "$0")/common.sh"
export JAX_PLATFORMS=cuda,cpu JAX_DEFAULT_MATMUL_PRECISION=highest
timeout "$(left "${COMPILE_TIMEOUT:-540}")" python3 -m experiments.bench_compile \
  --task "${TASK:-antmaze}" --num-envs "${N:-256}" --seeds "${SEEDS:-10}" \
  --steps "${STEPS:-$(( ${N:-256} * 4 ))}" --phases "${PHASES:-cache}" --out "$OUT" --tag "${TAG:-gpu}" \
  --xla-flag-sets="${FLAG_SETS:-default;--xla_gpu_autotune_level=0}" \
  > "$OUT/compile.log" 2>&1
echo "bench_compile rc=$?"; grep -v -i "warp\|deprecat" "$OUT/compile.log" | tail -14
