#!/usr/bin/env bash
# GPU command for the task suite (#3): bench-env at N = 4096, one task per program (each with
# the plain-ant ceiling in the same run), then the small-N rows (N 1, 64, 1024) of the SMALL
# tasks (default antmaze) in one process;
# highest matmul precision (physics). Every program has its own timeout, cut to what is left of
# BUDGET (default 540 s, under the 600 s command cap), so partial results survive and the
# command always returns; past 8 files, common.sh packs $OUT into results.tar.
# Measured (H200, 2026-12-13): one task at N 4096 takes ≈ 110 s (compiles 30 + 46 s, then
# 3 repeats of 20 steps of both programs), so five tasks need two commands:
#   bash experiments/gpu/run_envs.sh                                   (antmaze push fall, small N)
#   TASKS="antfourrooms antmaze_large" SMALL= bash experiments/gpu/run_envs.sh
source "$(dirname "$0")/common.sh"
export JAX_PLATFORMS=cuda,cpu JAX_DEFAULT_MATMUL_PRECISION=highest
STEP_TIMEOUT=${STEP_TIMEOUT:-150}
bench() {  # bench TAG TIMEOUT_CAP ARGS...: one bench_env process under what is left of BUDGET
  local tag=$1 cap=$2; shift 2
  local t; t=$(left "$cap")
  if [ "$t" -lt 40 ]; then echo "$tag: skipped, ${t}s left of BUDGET $BUDGET"; return; fi
  timeout "$t" python3 -m experiments.bench_env "$@" --steps 20 --repeats 3 --out "$OUT" \
    --tag "$tag" > "$OUT/bench_env_$tag.log" 2>&1
  echo "$tag rc=$? (${SECONDS}s)"; grep -v -i "warp\|deprecat" "$OUT/bench_env_$tag.log" | tail -4
}
for task in ${TASKS-antmaze antpush antfall}; do
  bench "$task-n4096" "$STEP_TIMEOUT" --tasks "$task" --envs 4096
done
# SMALL: the N 1, 64, 1024 rows (one process, compiled side by side); SMALL= skips them.
# The tag is SMALL with its commas as dashes (a file name with a comma does not come back
# from $OUT); SMALL_TIMEOUT caps the process, by default 80 s per program group (the plain
# ant's and each task's three N): on an H200 two tasks took 174-204 s (2026-12-20).
small=${SMALL-antmaze}
if [ -n "$small" ]; then
  groups=$(( $(tr , '\n' <<< "$small" | wc -l) + 1 ))
  bench "$(tr , - <<< "$small")-small" "${SMALL_TIMEOUT:-$((80 * groups))}" \
    --tasks "$small" --envs 1,64,1024
fi
