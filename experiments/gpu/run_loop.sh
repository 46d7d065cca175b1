#!/usr/bin/env bash
# GPU command for the solver loop (#5: the env's latency at small N): bench-env on TASK at
# N 1 and 256 with MJX's Newton while_loop (solver_loop=while) and with its scan of
# solver_iterations steps (scan, what "auto" picks on GPUs), the plain ant in each run;
# highest matmul precision (physics). Each program has its own timeout, cut to what is left
# of BUDGET (common.sh), so partial results survive. HLPS with the default loop is
# run_rows.sh's row hlps-n256.
#   bash experiments/gpu/run_loop.sh                       (timeout_s 300)
#   TASK=antmaze ENVS=1,64,1024 bash experiments/gpu/run_loop.sh
source "$(dirname "$0")/common.sh"
export JAX_PLATFORMS=cuda,cpu JAX_DEFAULT_MATMUL_PRECISION=highest
TASK=${TASK:-antpush}; ENVS=${ENVS:-1,256}; LOOP_TIMEOUT=${LOOP_TIMEOUT:-130}
for loop in while scan; do
  t=$(left "$LOOP_TIMEOUT")
  if [ "$t" -lt 40 ]; then echo "loop-$loop: skipped, ${t}s left of BUDGET $BUDGET"; continue; fi
  timeout "$t" python3 -m experiments.bench_env --tasks "$TASK" --envs "$ENVS" --steps 20 \
    --repeats 3 --option solver_loop=$loop --out "$OUT" --tag "loop-$loop" \
    > "$OUT/loop-$loop.log" 2>&1
  echo "loop-$loop rc=$? (${SECONDS}s)"; grep -v -i "warp\|deprecat" "$OUT/loop-$loop.log" | tail -6
done
