#!/usr/bin/env bash
# GPU command for the rolled RK4 (envs.Physics.rk4_unroll; docs/gpu-notes.md plan item 0b):
# compile and step time of N envs of `ant` and `antpush` with MJX's RK4 stage loop rolled
# (1, the default) and unrolled (3, MJX's own), same run. Highest matmul precision (physics).
# Usage on the device, from the repo root with .whl carried: bash experiments/gpu/run_rk4.sh
source "$(dirname "$0")/common.sh"
export JAX_PLATFORMS=cuda,cpu JAX_DEFAULT_MATMUL_PRECISION=highest
timeout "${RK4_TIMEOUT:-300}" python3 - "${N:-4096}" "${TASKS:-ant,antpush}" <<'PY' 2>&1 | grep -v -i "warp" | tee "$OUT/rk4.log"
import json, os, sys, time
import jax, jax.numpy as jnp
import envs
n, tasks = int(sys.argv[1]), sys.argv[2].split(",")
rows = []
for task in tasks:
    for unroll in (1, 3):
        env = envs.make(task, rk4_unroll=unroll)
        keys = jax.random.split(jax.random.PRNGKey(0), n)
        state = jax.jit(jax.vmap(env.reset))(keys)
        step = jax.jit(jax.vmap(env.step))
        act = jnp.zeros((n, env.action_size))
        t = time.perf_counter(); c = step.lower(state, act).compile(); comp = time.perf_counter() - t
        s = c(state, act); jax.block_until_ready(s)
        times = []
        for _ in range(5):
            t = time.perf_counter(); s = c(s, act); jax.block_until_ready(s); times.append(time.perf_counter() - t)
        med = sorted(times)[2]
        rows.append(dict(task=task, unroll=unroll, envs=n, compile_s=comp, step_ms=med * 1e3, env_steps_per_s=n / med))
        print(rows[-1], flush=True)
json.dump(dict(device=str(jax.devices()[0]), jax=jax.__version__, rows=rows), open(os.environ["OUT"] + "/rk4-gpu.json", "w"), indent=1)
print("task      unroll  compile_s  step_ms  ratio_vs_unroll3")
for r in rows:
    base = next(b for b in rows if b["task"] == r["task"] and b["unroll"] == 3)
    print(f"{r['task']:9s} {r['unroll']:6d} {r['compile_s']:10.1f} {r['step_ms']:8.2f} {base['step_ms'] / r['step_ms']:8.2f}")
PY
