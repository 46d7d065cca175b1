#!/usr/bin/env bash
# GPU command for issue #8: one HLPS learning run (10 seeds vmapped) that fits one <= 9-minute
# command, compile included, with the GPU preset: N envs per seed, UPD updates per training step
# at the paper's gradient samples per env step (utd x batch = 1 x 128 low level, 1 x 100
# encoder): UPD = N is the paper's schedule. UPD=16 (16x fewer, 16x larger updates) ran at 17k
# env steps/s on the H100 and had not learned to walk by 450k env steps; UPD=256 (the paper's
# schedule at N=256) ran at 8.4k and walked by 150k (docs/gpu-notes.md #4, #8). Default UPD=64
# (4x fewer than the paper's) is between them and not yet measured.
# LR_SCALE (default 1) multiplies the low level's actor and critic learning rates (paper
# 2e-4) and the encoder's (1e-4): with UPD < N each update carries N/UPD times the batch, and
# the usual remedy for fewer, larger steps is a larger step size (sqrt(N/UPD) is the cautious
# rule); not yet measured (docs/gpu-notes.md, plan).
# Highest matmul precision (physics). metrics.csv, config.json, latents.tgz and the log come back
# under $OUT; collect them here with
#   .venv/bin/python -m experiments.collect_gpu <files_at> --experiment table3-gpu \
#     --variant deterministic-n1024-upd1024 --wall <wall_s> --command '<this command>'
# (table1-gpu for antpush): the raw run, its latent statistics, the manifest entry, runs.csv
# and `make figures`.
# A cold command (no carried .jaxcache for its programs) may prefix
# XLA_FLAGS=--xla_gpu_enable_triton_gemm=false: 0.64 x the compile, 0.95 x the training rate
# (BENCHMARKS.md, H100); gpu.txt records XLA_FLAGS and collect_gpu the manifest entry.
# Usage on the device, from the repo root with .whl carried:
#   TASK=antmaze NOISE=0.0 UPD=256 bash experiments/gpu/run_learning.sh
# BUDGET (seconds for the whole command, setup and copy-out included) must stay below the run
# tool's timeout_s: pass timeout_s 600 (the cap) with the default BUDGET=590, or BUDGET =
# timeout_s - 10. On 2026-12-24 a call with timeout_s 570 (BUDGET then 540, the trainer's own
# limit a fixed 540 s) was killed whole, and nothing came back.
BUDGET=${BUDGET:-590}
source "$(dirname "$0")/common.sh"
export JAX_PLATFORMS=cuda,cpu JAX_DEFAULT_MATMUL_PRECISION=highest
# AGENT: any hierarchical --agent (default hlps); `oracle` (true x, y subgoals, nothing
# learned about them) bounds what the low level learns in the same steps with a fixed goal space.
AGENT=${AGENT:-hlps} TASK=${TASK:-antmaze} N=${N:-256} UPD=${UPD:-64} EVAL=${EVAL:-50000}
# AGENT names the run directory that is removed below, so only the method names pass.
case " hlps hlps_a hlps_b lesson hess oracle hiro hrac " in
  *" $AGENT "*) ;;
  *) echo "AGENT=$AGENT: allowed one of hlps hlps_a hlps_b lesson hess oracle hiro hrac"; exit 2 ;;
esac
for name in N UPD EVAL; do  # whole numbers >= 1, before any arithmetic divides by them
  [[ "${!name}" =~ ^[1-9][0-9]*$ ]] || { echo "$name=${!name}: allowed a whole number >= 1"; exit 2; }
done
case "${PORTABLE_CACHE:-0}" in  # the portable GPU cache key (below): off or on
  0|1) ;;
  *) echo "PORTABLE_CACHE=$PORTABLE_CACHE: allowed 0 or 1"; exit 2 ;;
esac
# LATENTS_MAX (bytes, default 16000000): past it only this command's latent snapshots come
# back (below); at most 16000000, under the 16 MiB a returned file may have.
LATENTS_MAX=${LATENTS_MAX:-16000000}
[[ "$LATENTS_MAX" =~ ^[1-9][0-9]*$ ]] && [ "$LATENTS_MAX" -le 16000000 ] ||
  { echo "LATENTS_MAX=$LATENTS_MAX: allowed a whole number of bytes from 1 to 16000000"; exit 2; }
# STEPS: env steps per seed for the whole run, over as many commands as it takes (RESUME=1
# continues; --steps changes no program). Default: the paper's budget for the setting
# (experiments/paper.py: Table 3's deterministic tasks, NOISE 0, 5 M; Table 1's
# stochastic ones 10 M) in whole evaluation intervals (else the trainer also compiles its
# partial-interval program). It was 12 intervals until the thirty-fifth session, which
# ended 0r′'s second command at 1.2 M at 373 s of its trainer's 536 s limit.
budget=$(python3 -c "print(5000000 if float('${NOISE:-0.0}') == 0 else 10000000)" 2>/dev/null)
[ -n "$budget" ] || { echo "NOISE=${NOISE}: allowed a number >= 0 (the x, y noise sigma)"; exit 2; }
interval=$(python3 -c "print(max(1, round($EVAL / $N)) * $N)")
STEPS=${STEPS:-$(( (budget + interval - 1) / interval * interval ))}
# RUNS_DIR: where the trainer writes its run (checkpoints stay there; default /tmp/runs). A
# result counts only if one command trains it, so a run left by an earlier command of a warm
# machine is removed first (RESUME=1 keeps it and the trainer resumes it).
run=${TASK}_${AGENT}_gpu runs=${RUNS_DIR:-/tmp/runs}
[ "${RESUME:-0}" = 1 ] || rm -rf "${runs:?}/$run"
# The trainer's --time-limit counts from inside train() (after imports and env setup) and
# excludes the checkpoint it saves when it stops early (2026-12-24: a 10-seed Push run was
# killed in that save): RESERVE (40) s of BUDGET are kept for those and the copy-out, and
# the limit is at most 540 s. 0x's commands used 22-27 s of the 40 (thirty-sixth session,
# docs/gpu-notes.md); RESERVE=30 would have given its first command a sixth interval.
# A RESERVE of its own lifts the 540 s cap (as TIME_LIMIT does): the caller owns the risk.
[[ "${RESERVE:-40}" =~ ^[0-9]+$ ]] && [ "${RESERVE:-40}" -ge 20 ] ||
  { echo "RESERVE=$RESERVE: allowed a whole number of seconds >= 20"; exit 2; }
limit=${TIME_LIMIT:-$((BUDGET - SECONDS - ${RESERVE:-40}))}
[ -n "${TIME_LIMIT:-}${RESERVE:-}" ] || [ "$limit" -le 540 ] || limit=540
if [ "$limit" -lt 60 ]; then
  echo "BUDGET=$BUDGET leaves a --time-limit of $limit s; allowed: a BUDGET that leaves >= 60 s"
  exit 2
fi
args=(--task "$TASK" --agent "$AGENT" --seeds "${SEEDS:-10}" --num-envs "$N"
      --steps "$STEPS" --eval-every "$EVAL"
      --utd "$(python3 -c "print($UPD / $N)")" --batch-size "$((128 * N / UPD))"
      --hlps.encoder-batch "$((100 * N / UPD))" --env.xy-noise "${NOISE:-0.0}"
      --learning-starts "$((60 * N))" --checkpoint-every 1000 --runs-dir "$runs" --run "$run" --quiet
      --time-limit "$limit" --devices "${DEVICES:-1}" --eval-group "${EVAL_GROUP:-1}")
if [ "${LR_SCALE:-1}" != 1 ]; then
  lr() { python3 -c "print($1 * ${LR_SCALE})"; }
  args+=(--hlps.low.actor-lr "$(lr 2e-4)" --hlps.low.critic-lr "$(lr 2e-4)"
         --hlps.encoder-lr "$(lr 1e-4)")
fi
# EVAL_GROUP (default 1): evaluate that many intervals' agents in one batched evaluation (the
# first interval alone); the evaluation is latency-bound, ~20 s of an 87 s interval at
# 10 x 1 024 on an H100, and 8 copies cost 1.43 x one there (experiments/gpu/run_eval.sh,
# BENCHMARKS.md): EVAL_GROUP=8 took a 9-minute command from 401 k to 602 k env steps per
# seed (docs/gpu-notes.md, thirty-fifth session; TrainConfig.eval_group).
# Rows then reach metrics.csv a group at a time, at the latest when --time-limit stops.
# EXTRA: more trainer flags, e.g. EXTRA="--hlps.far-cap 2" (docs/methods.md, the latent's scale)
if [ -n "${EXTRA:-}" ]; then read -ra extra <<< "$EXTRA"; args+=("${extra[@]}"); fi
echo "python3 -m hlps_jax.train ${args[*]}" | tee "$OUT/command.txt"
echo "compilation cache: $(ls .jaxcache 2>/dev/null | wc -l) entries carried in"
# MACHINE_CACHE (default /tmp/hlps-jaxcache, outside the working tree): every command leaves
# its cache there, and a later command on the same warm machine takes from it the files its
# carried .jaxcache lacks. A carried .jaxcache replaces the machine's, so a resume whose caller
# had not unpacked the earlier command's jaxcache.tgz compiled cold (thirty-seventh session:
# 90.5 s where the next resume, unpacked, took 36.3 s). Files already carried are kept as is.
# MACHINE_CACHE=none turns it off (a command that must compile cold on a warm machine).
machine_cache=${MACHINE_CACHE:-/tmp/hlps-jaxcache}
if [ "$machine_cache" != none ] && [ -d "$machine_cache" ]; then
  mkdir -p .jaxcache; kept=$(mktemp)
  ( cd .jaxcache && find . -type f | sort ) > "$kept"
  ( cd "$machine_cache" && tar -cf - . ) | ( cd .jaxcache && tar -xf - --skip-old-files )
  echo "compilation cache: $( (cd .jaxcache && find . -type f | sort | comm -13 "$kept" -) |
    wc -l) files kept on this machine by earlier commands added"
  rm -f "$kept"
fi
carried=$(mktemp)  # the cache's files as carried in: only the ones the trainer adds go back
( cd .jaxcache 2>/dev/null && find . -type f | sort ) > "$carried"
before=$(mktemp)  # its mtime: latent snapshots written or rewritten after it are this command's
# --time-limit ends the run at the last interval boundary that fits (its evaluation done);
# the timeout is only a guard (#8 lost its 300 k interval to a bare timeout).
# metrics.csv is copied out every COPY_EVERY (15) s, through a temporary file so a kill
# mid-copy leaves the last whole copy, so a command cut off by the tool still brings back
# the evaluations it finished. The copier ends with this script.
( while kill -0 $$ 2>/dev/null; do
    sleep "${COPY_EVERY:-15}"
    cp -f "$runs/$run/metrics.csv" "$OUT/.metrics.tmp" && mv -f "$OUT/.metrics.tmp" "$OUT/metrics.csv"
  done ) > /dev/null 2>&1 &
copier=$!
# experiments.cache_keys runs the trainer with each program's compilation-cache key, part by
# part, in $OUT/cache_keys.jsonl: `python -m experiments.cache_keys compare A B` says which
# part of a key changed when a carried .jaxcache missed (0s', thirty-second session).
# PORTABLE_CACHE=1: GPU programs keyed by the cards' kind and count instead of the host's
# topology fingerprint, which differed between two H100 hosts (thirty-sixth session), so a
# carried .jaxcache can hit on another machine start (experiments.cache_keys,
# --portable-gpu-key; the key no longer covers the cards' clocks and the host CPU's target).
# Off by default: its keys differ from jax's, so it starts a cache of its own; it hit on the
# H100 host that wrote it (thirty-seventh session, 36.3 s) and on a later machine start of
# the same fingerprint (thirty-eighth), across fingerprints not yet measured.
keys=(--log "$OUT/cache_keys.jsonl")
[ "${PORTABLE_CACHE:-0}" = 1 ] && keys+=(--portable-gpu-key)
timeout "${TRAIN_TIMEOUT:-$(left 565)}" python3 -m experiments.cache_keys run \
  "${keys[@]}" -- hlps_jax.train "${args[@]}" > "$OUT/train.log" 2>&1
echo "train rc=$?"; kill "$copier" 2>/dev/null; wait "$copier" 2>/dev/null
rm -f "$OUT/.metrics.tmp"; grep -v -i warp "$OUT/train.log" | tail -15
# At most 8 files come back: the metrics, config, log and cache keys as they are, the latents
# as one tar (with command.txt, gpu.txt and jaxcache.tgz: 8), each at most 16 MiB. The whole
# run's latents grow by ~1.3 MB an evaluation at 10 seeds (22.7 MB at 1.7 M env steps on
# the U-maze, thirty-sixth session, which then came back only as a split); past LATENTS_MAX
# bytes only the snapshots this command wrote come back, and collect_gpu --latents-from
# merges each earlier command's.
cp "$runs/$run/metrics.csv" "$OUT/metrics.csv" 2>/dev/null
cp "$runs/$run/config.json" "$OUT/config.json" 2>/dev/null
tar -C "$runs/$run" -czf "$OUT/latents.tgz" latents 2>/dev/null
if [ "$(stat -c %s "$OUT/latents.tgz" 2>/dev/null || echo 0)" -gt "$LATENTS_MAX" ]; then
  new=$(mktemp)
  ( cd "$runs/$run" && find latents -type f -newer "$before" | sort ) > "$new"
  tar -C "$runs/$run" -czf "$OUT/latents.tgz" -T "$new" 2>/dev/null
  echo "latents.tgz: the whole run's is over $LATENTS_MAX bytes; it holds this" \
    "command's $(wc -l < "$new") snapshots only: collect with --latents-from <each earlier" \
    "command's files_at>"
  [ "$(stat -c %s "$OUT/latents.tgz" 2>/dev/null || echo 0)" -le 16000000 ] ||
    { rm -f "$OUT/latents.tgz"; echo "latents.tgz: this command's alone are over 16 MB, not brought back"; }
  rm -f "$new"
fi
rm -f "$before"
# The programs this command compiled, for a later machine start (a warm machine keeps them in
# MACHINE_CACHE too): unpack jaxcache.tgz into .jaxcache
# here (it adds to what was carried) and carry [".whl", ".jaxcache"] (the working tree travels
# up to 64 MiB; .whl takes 37). Only the new files go back: the whole cache grew past the 16 MB
# a file may have (2026-12-24, twenty-seventh session), and then nothing came back.
added=$(mktemp)
( cd .jaxcache 2>/dev/null && find . -type f | sort | comm -13 "$carried" - ) > "$added"
if [ -s "$added" ]; then
  tar -C .jaxcache -czf "$OUT/jaxcache.tgz" -T "$added" 2>/dev/null
  [ "$(stat -c %s "$OUT/jaxcache.tgz" 2>/dev/null || echo 0)" -le 16000000 ] ||
    { rm -f "$OUT/jaxcache.tgz"; echo "jaxcache.tgz: over 16 MB, not brought back"; }
fi
echo "compilation cache: $(wc -l < "$added") files added"; rm -f "$carried" "$added"
[ "$machine_cache" != none ] && mkdir -p "$machine_cache" && [ -d .jaxcache ] &&
  ( cd .jaxcache && tar -cf - . ) | ( cd "$machine_cache" && tar -xf - --skip-old-files )
ls -la "$OUT"
