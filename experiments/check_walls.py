"""``make check-walls``: the full-size physics check of the task suite.

For every maze: ``--envs`` envs × ``--steps`` random-action control steps with the default
xy noise, through the auto-reset wrapper (500-step episodes, fresh starts and goals). Checks
that the torso centre never enters a wall cell or leaves the maze, never drops through the
floor or (Fall) a platform, and that nothing is NaN; prints a table and writes JSON under
``results/bench/``. ``tests/test_maze_env.py`` runs the same checks at a smaller size.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from experiments import benchlib


def check(name: str, n: int, steps: int, chunk: int) -> dict:
    env = envs.make(name)
    wrapped = envs.VmapAutoReset(env)
    mz = env.maze
    walls = jnp.asarray(mz.walls)
    chasms = jnp.asarray(mz.chasms)
    i_r, j_r = mz.robot_cell

    def body(carry, k):
        state, worst = carry
        action = jax.random.uniform(k, (n, env.action_size), minval=-1, maxval=1)
        state = wrapped.step(state, action)
        q = state.pipeline_state.qpos
        i = jnp.rint(q[:, 1] / mz.scaling).astype(jnp.int32) + i_r
        j = jnp.rint(q[:, 0] / mz.scaling).astype(jnp.int32) + j_r
        inside = (i >= 0) & (i < mz.shape[0]) & (j >= 0) & (j < mz.shape[1])
        ic, jc = jnp.clip(i, 0, mz.shape[0] - 1), jnp.clip(j, 0, mz.shape[1] - 1)
        platform = ~chasms[ic, jc] if mz.elevated else jnp.zeros(n, bool)
        worst = {
            "in_wall": worst["in_wall"] + jnp.sum(walls[ic, jc] | ~inside, dtype=jnp.int32),
            "nan": worst["nan"] + jnp.sum(~jnp.all(jnp.isfinite(state.obs), -1), dtype=jnp.int32),
            "min_z": jnp.minimum(worst["min_z"], q[:, 2].min()),
            "min_z_on_platform": jnp.minimum(
                worst["min_z_on_platform"], jnp.where(platform, q[:, 2], jnp.inf).min()
            ),
            "episodes": worst["episodes"] + jnp.sum(state.done),
        }
        return (state, worst), None

    run = jax.jit(lambda carry, key: jax.lax.scan(body, carry, jax.random.split(key, chunk))[0])
    state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), n))
    worst = {
        "in_wall": jnp.zeros((), jnp.int32),
        "nan": jnp.zeros((), jnp.int32),
        "min_z": jnp.full((), jnp.inf, jnp.float32),
        "min_z_on_platform": jnp.full((), jnp.inf, jnp.float32),
        "episodes": jnp.zeros((), jnp.float32),
    }
    start = time.perf_counter()
    carry = (state, worst)
    for c in range(steps // chunk):
        carry = run(carry, jax.random.PRNGKey(c + 1))
    worst = jax.tree.map(lambda x: float(np.asarray(x)), carry[1])
    worst["seconds"] = time.perf_counter() - start
    worst["ok"] = (
        worst["in_wall"] == 0
        and worst["nan"] == 0
        and worst["min_z"] > 0.1
        and (not mz.elevated or worst["min_z_on_platform"] > mz.height_offset)
    )
    return {"task": name, "n": n, "steps": steps // chunk * chunk, **worst}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    mazes = [t for t in envs.TASKS if t != "ant"]  # the Ant mazes (the check reads env.maze)
    parser.add_argument("--tasks", default=",".join(mazes), help="comma-separated Ant mazes")
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--chunk", type=int, default=250, help="steps per compiled program")
    parser.add_argument("--out", default=None, help="folder for the JSON (results/bench)")
    args = parser.parse_args(argv)
    tasks = [t for t in args.tasks.split(",") if t]
    for t in tasks:
        if t not in mazes:
            parser.error(f"task {t!r} is not an Ant maze; valid: {', '.join(mazes)}")
    if min(args.envs, args.steps, args.chunk) <= 0 or args.chunk > args.steps:
        parser.error("--envs, --steps and --chunk must be positive, with --chunk <= --steps")
    env = benchlib.environment()
    record = {"benchmark": "check_walls", "environment": env, "config": vars(args), "results": []}
    rows = record["results"]
    for t in tasks:
        rows.append(check(t, args.envs, args.steps, args.chunk))
        print(rows[-1], flush=True)
        path = benchlib.write_json("check_walls", record, args.out)  # after every maze
    print(f"\ncheck-walls on {env['platform']} ({env['device_kind']})")
    benchlib.print_table(
        rows,
        [
            ("task", "task", "s"),
            ("n", "envs", "d"),
            ("steps", "steps", "d"),
            ("episodes", "episodes", ".0f"),
            ("in_wall", "in wall", ".0f"),
            ("nan", "NaN", ".0f"),
            ("min_z", "min z", ".2f"),
            ("min_z_on_platform", "min z on platform", ".2f"),
            ("ok", "ok", ""),
        ],
    )
    print(f"wrote {path}")
    if not all(r["ok"] for r in rows):
        raise SystemExit("check-walls: a check failed (see the table)")


if __name__ == "__main__":
    main()
