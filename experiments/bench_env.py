"""``make bench-env``: env steps/s of every Ant task through the vectorised auto-reset
wrapper, with the plain ant (no maze) measured in the same run as the ceiling.

Each measurement is one jitted ``lax.scan`` of ``--steps`` control steps of N envs under
uniform random actions; reported: compile seconds, env steps/s (N × steps / wall time) and
the ratio to the plain ant at the same N.
"""

from __future__ import annotations

import argparse
import functools
import time

import jax
import jax.numpy as jnp

import envs
from experiments import benchlib


def rollout_fn(env, steps: int):
    wrapped = envs.VmapAutoReset(env)

    def run(state, key):
        def body(state, k):
            action = jax.random.uniform(
                k, (state.obs.shape[0], env.action_size), minval=-1, maxval=1
            )
            state = wrapped.step(state, action)
            return state, state.metrics["success"].mean()

        return jax.lax.scan(body, state, jax.random.split(key, steps))

    return wrapped, run


def prepare(env, n: int, steps: int, env_compiler_options: bool = True) -> dict:
    """The reset states and the compiled rollout of ``n`` envs (see :func:`rollout_fn`)."""
    wrapped, run = rollout_fn(env, steps)
    # The 7-DOF arms need XLA options on the CPU (envs/arm7dof.py); --xla-default leaves
    # them out, to measure what they buy.
    cpu = jax.default_backend() == "cpu"
    opts = getattr(env, "cpu_compiler_options", None) if cpu and env_compiler_options else None
    reset = jax.jit(wrapped.reset, compiler_options=opts)
    state = reset(jax.random.split(jax.random.PRNGKey(0), n))
    start = time.perf_counter()
    compiled = jax.jit(run, compiler_options=opts).lower(state, jax.random.PRNGKey(1)).compile()
    return {"n": n, "state": state, "compiled": compiled, "compile_s": time.perf_counter() - start}


def time_prepared(p: dict, repeats: int) -> dict:
    """Best-of-``repeats`` env steps/s of a :func:`prepare`d rollout (after one warm-up)."""
    compiled, state = p["compiled"], p.pop("state")
    with benchlib.device_lock():
        state, success = compiled(state, jax.random.PRNGKey(1))
        jax.block_until_ready(state)
        steps = success.shape[0]
        times = []
        for r in range(repeats):
            start = time.perf_counter()
            state, _ = compiled(state, jax.random.PRNGKey(2 + r))
            jax.block_until_ready(state)
            times.append(time.perf_counter() - start)
    best = min(times)
    nan = bool(jnp.isnan(state.obs).any())
    return {
        "compile_s": p["compile_s"],
        "best_s": best,
        "steps_per_s": p["n"] * steps / best,
        "nan": nan,
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    mazes = [t for t in envs.names() if t not in ("ant", "point", "pointmaze")]
    parser.add_argument("--tasks", default=",".join(mazes))
    parser.add_argument(
        "--envs", default=None, help="comma list of N (default CPU 1,64,256; GPU 1,64,1024,4096)"
    )
    parser.add_argument("--steps", type=int, default=20, help="control steps per timed program")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--option", action="append", default=[], help="env option k=v (repeatable)")
    parser.add_argument(
        "--compile-threads",
        default="auto",
        help="compile every (task, N) program in this many threads before timing them one by "
        "one ('auto': one per program on accelerators, 1 on the CPU)",
    )
    parser.add_argument("--out", default=None)
    parser.add_argument("--tag", default="")
    parser.add_argument(
        "--xla-default",
        action="store_true",
        help="compile without the XLA options an env asks for on the CPU (the 7-DOF arms)",
    )
    args = parser.parse_args(argv)
    benchlib.no_compilation_cache()
    gpu = jax.default_backend() != "cpu"
    ns = [int(x) for x in (args.envs or ("1,64,1024,4096" if gpu else "1,64,256")).split(",")]
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    for t in tasks:
        if t not in envs.names():
            parser.error(f"unknown task {t!r}; valid: {', '.join(envs.names())}")
    if args.steps <= 0 or args.repeats <= 0 or any(n <= 0 for n in ns):
        parser.error("--steps, --repeats and every N in --envs must be positive")
    options = {}
    for kv in args.option:
        key, _, value = kv.partition("=")
        options[key] = {"true": True, "false": False}.get(value.lower(), value)
        for cast in (int, float):
            try:
                options[key] = cast(value)
                break
            except ValueError:
                pass

    try:
        for t in ["ant", *tasks]:
            envs.make(t, **options)
    except (ValueError, TypeError) as err:
        parser.error(f"--option: {err}")

    try:
        threads = benchlib.compile_threads(args.compile_threads, len(ns) * (len(tasks) + 1))
    except ValueError as err:
        parser.error(str(err))
    record = {"benchmark": "env", "config": vars(args), "options": options, "results": []}

    def write(partial: bool):
        record.update(environment=benchlib.environment(), partial=partial)
        return benchlib.write_json("env", record, args.out, args.tag)

    # Every program first (side by side on accelerators), then each timed alone; the JSON is
    # rewritten after every row, so a time-out keeps what was measured.
    jobs = {
        (t, n): functools.partial(
            prepare, envs.make(t, **options), n, args.steps, t == "ant" or not args.xla_default
        )
        for n in ns
        for t in ["ant", *tasks]
    }
    ready = benchlib.compile_all(jobs, threads)
    rows = record["results"]
    for n in ns:
        ceiling = time_prepared(ready[("ant", n)], args.repeats)
        rows.append({"task": "ant (ceiling)", "n": n, **ceiling, "ratio": 1.0})
        for t in tasks:
            res = time_prepared(ready[(t, n)], args.repeats)
            rows.append(
                {"task": t, "n": n, **res, "ratio": res["steps_per_s"] / ceiling["steps_per_s"]}
            )
            print(
                f"  {t:14s} N={n:5d} {res['steps_per_s']:10.0f} steps/s  x{rows[-1]['ratio']:.2f}",
                flush=True,
            )
            write(partial=True)

    path = write(partial=False)
    env = record["environment"]
    print(
        f"\nbench-env on {env['platform']} ({env['device_kind']}), options {options or 'default'}"
    )
    benchlib.print_table(
        rows,
        [
            ("task", "task", "s"),
            ("n", "N", "d"),
            ("compile_s", "compile s", ".1f"),
            ("steps_per_s", "env steps/s", ".0f"),
            ("ratio", "x plain ant", ".2f"),
            ("nan", "NaN", ""),
        ],
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
