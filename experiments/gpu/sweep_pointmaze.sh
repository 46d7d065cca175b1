#!/usr/bin/env bash
# GPU sweep of the pointmaze learning check (for tuning its preset); each `run` is one
# configuration of `python -m experiments.check_learning`, logs under $OUT.
source "$(dirname "$0")/common.sh"
export JAX_PLATFORMS=cuda,cpu
STEPS=${SWEEP_STEPS:-150000}
run() { tag=$1; shift; timeout ${SWEEP_TIMEOUT:-85} python3 -m experiments.check_learning --seeds 2 \
  --steps $STEPS "$@" > "$OUT/cl_$tag.log" 2>&1; echo "== $tag rc=$?"; grep -v -i warp "$OUT/cl_$tag.log" | grep "env steps" | tail -15; }
H="--set hlps.high.learn_alpha=True"
run halpha $H
run halpha_r10 $H --set hlps.high_action_range=10.0
run halpha_lowa $H --set hlps.low.init_alpha=0.1
run halpha_k20 $H --set hlps.k=20 --set hlps.high_action_range=10.0
run halpha_n16 $H --set num_envs=16
run flat --agent sac
