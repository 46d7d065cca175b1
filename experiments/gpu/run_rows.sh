#!/usr/bin/env bash
# GPU command for the N >= 256 and 10-seed rows of make bench-train (#4) and make bench-hlps
# (#5): ROWS names the rows to run, one after the other, each under its own timeout; each
# writes its JSON (tagged) after every measured row, so a timeout keeps what was measured.
# Measured on the H100 (docs/gpu-notes.md, 2026-12-14): nine rows as parallel processes
# finished none in 9 minutes, and brax's trainer alone at N 256 needs more than 5, so give
# each brax row a command of its own.
# Usage on the device, from the repo root with .whl carried:
#   ROWS="train-n256" bash experiments/gpu/run_rows.sh
#   ROWS="train-n256-ours hlps-n256" ROW_TIMEOUT=270 bash experiments/gpu/run_rows.sh
source "$(dirname "$0")/common.sh"
export JAX_PLATFORMS=cuda,cpu JAX_DEFAULT_MATMUL_PRECISION=highest
T=${ROW_TIMEOUT:-540}
R=$OUT/rows; mkdir -p "$R"
declare -A ARGS=(
  [train-n16]="bench_train --envs 16 --no-seed-rows --actor-against updated"
  [train-n256]="bench_train --envs 256 --no-seed-rows --actor-against updated"
  [train-n256-ours]="bench_train --envs 256 --no-seed-rows --no-brax"
  [train-n2048]="bench_train --envs 2048 --no-seed-rows --actor-against updated"
  [train-n2048-ours]="bench_train --envs 2048 --no-seed-rows --no-brax"
  [train-seeds-n16]="bench_train --envs 16 --only-seed-rows --seeds 10 --seeds-envs 16 --no-brax"
  [hlps-n256]="bench_hlps --envs 256 --no-seed-rows"
  [hlps-n2048]="bench_hlps --envs 2048 --no-seed-rows --no-flat"
  [hlps-seeds-n16]="bench_hlps --envs 16 --only-seed-rows --seeds 10 --seeds-envs 16"
  [hlps-seeds-n256]="bench_hlps --envs 256 --only-seed-rows --seeds 10 --seeds-envs 256"
  [hlps-seeds-n1024]="bench_hlps --envs 1024 --only-seed-rows --seeds 10 --seeds-envs 1024"
)
[ -n "${ROWS:-}" ] || { echo "set ROWS to some of: ${!ARGS[*]}"; exit 2; }
for row in $ROWS; do
  [ -n "${ARGS[$row]:-}" ] || { echo "unknown row $row; allowed: ${!ARGS[*]}"; exit 2; }
  read -r mod rest <<< "${ARGS[$row]}"
  # shellcheck disable=SC2086
  timeout "$(left "$T")" python3 -m "experiments.$mod" $rest --out "$R" --tag "$row" 2>&1 \
    | grep -v -i "warp\|deprecat\|device_put" > "$R/$row.log"
  echo "$row rc=${PIPESTATUS[0]}"; tail -8 "$R/$row.log"
done
