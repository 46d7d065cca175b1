#!/usr/bin/env bash
# GPU command for the N >= 256 and 10-seed rows of make bench-train (#4) and make bench-hlps
# (#5), which do not fit one command one after the other (each program compiles for minutes).
# The rows run as parallel processes: they compile at the same time on the host's cores and
# take turns on the GPU for everything they execute (benchlib.device_lock, BENCH_LOCK), so no
# timing overlaps another. Compile times are measured under that contention. Highest matmul
# precision (physics). One JSON per process (tagged) and its log, packed into $OUT/rows.tgz
# (at most 8 files come back from a command).
# Usage on the device, from the repo root with .whl carried:  bash experiments/gpu/run_rows.sh
source "$(dirname "$0")/common.sh"
export JAX_PLATFORMS=cuda,cpu JAX_DEFAULT_MATMUL_PRECISION=highest
export BENCH_LOCK=/tmp/bench.lock XLA_PYTHON_CLIENT_PREALLOCATE=false
T=${ROWS_TIMEOUT:-540}
R=/tmp/rows; mkdir -p "$R"
run() {  # tag, module, args...
  local tag=$1 mod=$2; shift 2
  timeout "$T" python3 -m "experiments.$mod" "$@" --out "$R" --tag "$tag" \
    > "$R/$tag.log" 2>&1; echo "$tag rc=$?" >> "$R/rc.txt"
}
run hlps-n256 bench_hlps --envs 256 --no-seed-rows &
run hlps-n2048 bench_hlps --envs 2048 --no-seed-rows --no-flat &
run hlps-seeds-n256 bench_hlps --envs 256 --only-seed-rows --seeds 10 --seeds-envs 256 &
run hlps-seeds-n16 bench_hlps --envs 16 --only-seed-rows --seeds 10 --seeds-envs 16 &
run train-n256 bench_train --envs 256 --steps 40 --no-seed-rows --actor-against updated &
run train-n2048 bench_train --envs 2048 --steps 40 --no-seed-rows --actor-against updated &
# brax's update order (sac.actor_against=current), against the brax rows of the two above
run train-n256-cur bench_train --envs 256 --steps 40 --no-seed-rows --actor-against current --no-brax &
run train-n2048-cur bench_train --envs 2048 --steps 40 --no-seed-rows --actor-against current --no-brax &
run train-seeds-n16 bench_train --envs 16 --steps 40 --only-seed-rows --seeds 10 --seeds-envs 16 --no-brax &
wait
tar -C /tmp -czf "$OUT/rows.tgz" rows
cat "$R/rc.txt"
for f in "$R"/*.log; do echo "== $f"; grep -v -i warp "$f" | grep -E "^ *[0-9a-z].*  |rror" | tail -4; done
