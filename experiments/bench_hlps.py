"""make bench-hlps: HLPS env steps/s *with learning* against the flat SAC of the same trainer
(same task, N envs, low-level batch and update ratio), and against the update-rate ceiling —
a bare loop of back-to-back SAC updates of the same network and batch sizes, measured in the
same run; plus 1 vs S vmapped seeds, with the ceiling of S vmapped agents (each update a
``vmap`` of ``sac.update`` over S, the S × N env steps alone) in the same run.

At the paper's ratios every env step costs one low-level SAC update and one encoder step (plus
1/k high-level and 1/m GP steps), so a training step of N envs runs ``round(utd·N)``
sequential SAC-sized updates: the ceiling in env steps/s is the bare update rate × N / U.
The N env steps alone are timed too, and the ceiling with them paid in sequence.

    python -m experiments.bench_hlps                     # CPU: N = 16
    python -m experiments.bench_hlps --envs 16,256,2048  # GPU
    python -m experiments.bench_hlps --variant hlps.drift_samples=0  # a setting's cost
"""

from __future__ import annotations

import argparse
import functools
import time

import jax
import numpy as np

from experiments import benchlib

HIDDEN = (256, 256, 256)


def _config(task, agent, n, batch, seeds, steps, overrides=None):
    from hlps_jax.config import preset, with_overrides

    cfg = preset(task, agent)
    if overrides:
        cfg = with_overrides(cfg, overrides)
    span = cfg.hlps.triplet_window + 1
    cfg = with_overrides(
        cfg,
        {
            "num_envs": n,
            "batch_size": batch,
            "utd": 1.0,
            "seeds": seeds,
            # updates (and, for HLPS, the high-level policy) from the first timed step on
            "learning_starts": span * n,
            "buffer_size": max(64 * n, 2 * batch, 8192, 2 * span * n),
            "steps": steps * n,
            "eval_every": steps * n,
            "sac": {"hidden": HIDDEN},
            "hlps": {"high_random_steps": 0, "low": {"hidden": HIDDEN}, "high": {"hidden": HIDDEN}},
            "env": {"xy_noise": 0.1},
        },
    )
    cfg.validate()
    return cfg


def _leaves(tree: dict, prefix: str = ""):
    """``("hlps.k", 5)`` pairs of a nested override dict (:func:`set_overrides`'s)."""
    for key, value in tree.items():
        if isinstance(value, dict):
            yield from _leaves(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def prepare_trainer(env, task, agent, n, batch, seeds, steps, overrides=None) -> dict:
    """The trainer's interval program for this row (``overrides``: nested config changes on
    top of the preset, for ``--variant``), initialised and compiled (no evaluation program:
    the benchmark never evaluates)."""
    from hlps_jax.train import Programs

    cfg = _config(task, agent, n, batch, seeds, steps, overrides)
    programs = Programs(cfg, env)
    t0 = time.perf_counter()
    state = programs.init(jax.random.PRNGKey(0))
    interval, _ = programs.compiled(state, evaluation=False)
    return {
        "cfg": cfg,
        "agent": agent,
        "state": state,
        "interval": interval,
        "compile_s": time.perf_counter() - t0,
    }


def time_trainer(p: dict, steps: int) -> dict:
    """Env steps/s (all seeds together) of a prepared interval program: the median of three
    calls of ``steps`` training steps, after warm-up calls that fill the buffer past the
    warm-up."""
    from hlps_jax.config import HIERARCHICAL

    cfg, interval, state = p["cfg"], p["interval"], p.pop("state")  # donated below
    warm = max(steps, cfg.hlps.triplet_window + 2)
    key = "low_critic_loss" if p["agent"] in HIERARCHICAL else "critic_loss"
    state, sums, timing = benchlib.time_interval(
        interval, state, steps, warmup_calls=-(-warm // steps), loss_key=key
    )
    dt = timing["median_s"]
    assert np.all(sums["updates"] == steps * cfg.updates_per_step), "not all steps updated"
    return {
        "sps": steps * cfg.num_envs * cfg.seeds / dt,
        "compile_s": p["compile_s"],
        "timed_s": dt,
        "timed_all_s": timing["all_s"],
        "updates_per_step": cfg.updates_per_step,
    }


def measure_trainer(env, task, agent, n, batch, seeds, steps, overrides=None) -> dict:
    """:func:`prepare_trainer` then :func:`time_trainer`."""
    return time_trainer(prepare_trainer(env, task, agent, n, batch, seeds, steps, overrides), steps)


def prepare_ceiling(obs_size, action_size, batch, updates, seeds=1, hidden=HIDDEN) -> dict:
    """Back-to-back SAC updates (``hidden`` networks, batch ``batch``) on a fixed batch,
    compiled. With ``seeds`` > 1, each update is ``vmap(sac.update)`` over that many
    independent agents, each with its own batch, as the trainer's seed vmap runs them: the
    ceiling of a run of S vmapped seeds. ``losses`` of a call: ``[updates]`` or
    ``[updates, seeds]``."""
    import jax.numpy as jnp

    from hlps_jax import sac
    from hlps_jax.types import Transition

    cfg = sac.SACConfig(hidden=hidden)
    ones = jnp.ones(action_size)

    def agent(key):
        return sac.create(key, cfg, obs_size, -ones, ones)

    def fixed_batch(key):
        k = jax.random.split(key, 3)
        return Transition(
            obs=jax.random.normal(k[0], (batch, obs_size)),
            action=jax.random.uniform(k[1], (batch, action_size), minval=-1),
            reward=jax.random.normal(k[2], (batch,)),
            next_obs=jax.random.normal(k[0], (batch, obs_size)),
            discount=jnp.ones(batch),
        )

    if seeds == 1:
        state, data, update = (
            agent(jax.random.PRNGKey(0)),
            fixed_batch(jax.random.PRNGKey(1)),
            sac.update,
        )
    else:
        state = jax.vmap(agent)(jax.random.split(jax.random.PRNGKey(0), seeds))
        data = jax.vmap(fixed_batch)(jax.random.split(jax.random.PRNGKey(1), seeds))
        update = jax.vmap(sac.update)

    def loop(state, key):
        def body(s, k):
            s, m = update(s, data, k if seeds == 1 else jax.random.split(k, seeds))
            return s, m["critic_loss"]

        return jax.lax.scan(body, state, jax.random.split(key, updates))

    args = (state, jax.random.PRNGKey(2))
    compiled, compile_s = benchlib.compile_fn(loop, *args)
    return {
        "compiled": compiled,
        "args": args,
        "compile_s": compile_s,
        "updates": updates,
        "data": data,
    }


def time_ceiling(p: dict) -> dict:
    """Updates/s of a prepared :func:`prepare_ceiling` loop."""
    timing = benchlib.time_call(p["compiled"], *p["args"], repeats=3)
    return {"updates_per_s": p["updates"] / timing["median_s"], "median_s": timing["median_s"]}


def prepare_env(env, n, steps) -> dict:
    """The N vectorised env steps alone (uniform random actions, the real auto-reset), what
    every training step pays before any update, compiled."""
    import jax.numpy as jnp

    import envs

    wrapped = envs.VmapAutoReset(env)

    def run(key):
        k_reset, k_act = jax.random.split(key)
        state = wrapped.reset(jax.random.split(k_reset, n))

        def body(state, k):
            a = jax.random.uniform(k, (n, env.action_size), minval=-1.0)
            state = wrapped.step(state, a)
            return state, jnp.sum(state.reward)

        return jax.lax.scan(body, state, jax.random.split(k_act, steps))[1]

    args = (jax.random.PRNGKey(0),)
    compiled, compile_s = benchlib.compile_fn(run, *args)
    return {"compiled": compiled, "args": args, "compile_s": compile_s, "env_steps": steps * n}


def time_env(p: dict) -> dict:
    """Env steps/s of a prepared :func:`prepare_env` program."""
    timing = benchlib.time_call(p["compiled"], *p["args"], repeats=3)
    return {"sps": p["env_steps"] / timing["median_s"]}


def ceiling_fields(ready: dict, env_steps_per_update: float, hlps_sps: float) -> dict:
    """A row's ceiling columns from the prepared ``ready["ceiling"]`` and ``ready["env"]``:
    the ceiling in env steps/s (the bare update rate × the env steps each update serves,
    N / U per seed, × S for S vmapped seeds), HLPS's fraction of it, the env steps alone,
    and the ceiling with them paid in sequence, as one training step pays them.
    ``sac_update_ms`` is one update of the prepared loop: with S seeds, one update
    vmapped over S agents."""
    ceiling = time_ceiling(ready["ceiling"])
    ceiling_sps = ceiling["updates_per_s"] * env_steps_per_update
    env_sps = time_env(ready["env"])["sps"]
    with_env = 1.0 / (1.0 / ceiling_sps + 1.0 / env_sps)
    return {
        "ceiling_sps": ceiling_sps,
        "of_ceiling": hlps_sps / ceiling_sps,
        "sac_update_ms": 1e3 / ceiling["updates_per_s"],
        "env_sps": env_sps,
        "ceiling_with_env_sps": with_env,
        "of_ceiling_with_env": hlps_sps / with_env,
    }


def main(argv=None) -> None:
    import envs
    from hlps_jax.config import HIERARCHICAL, set_overrides

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="antpush", choices=list(envs.names()))
    parser.add_argument("--envs", default="16", help="comma list of N")
    parser.add_argument("--batch", type=int, default=128, help="low-level (and flat) batch")
    parser.add_argument(
        "--steps", type=int, default=20, help="training steps per timed call (median of 3)"
    )
    parser.add_argument("--seeds", type=int, default=10, help="S for the 1-vs-S seed row")
    parser.add_argument("--seeds-envs", type=int, default=16, help="N for the seed rows")
    parser.add_argument("--no-seed-rows", action="store_true")
    parser.add_argument(
        "--only-seed-rows", action="store_true", help="skip the per-N rows (parallel GPU runs)"
    )
    parser.add_argument("--no-flat", action="store_true")
    parser.add_argument(
        "--compile-threads",
        default="auto",
        help="compile a row's programs in this many threads before timing them one by one "
        "('auto': one per program on accelerators, 1 on the CPU)",
    )
    parser.add_argument(
        "--methods",
        default="",
        help="comma list of hierarchical methods (hess, lesson, hrac, ...) to time against "
        "HLPS at the first N (same trainer, N, batch and ratios)",
    )
    parser.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="FIELD=VALUE[,FIELD=VALUE]",
        help="an HLPS configuration to time against the preset at the first N (same "
        "trainer, N, batch and ratios), e.g. hlps.drift_samples=0; repeatable",
    )
    parser.add_argument("--out", default=None)
    parser.add_argument("--tag", default="")
    args = parser.parse_args(argv)
    try:
        ns = [int(x) for x in args.envs.split(",") if x]
    except ValueError:
        parser.error(f"--envs must be comma-separated integers, got {args.envs!r}")
    counts = {"--steps": args.steps, "--seeds": args.seeds, "--seeds-envs": args.seeds_envs}
    counts.update({"--batch": args.batch, "--envs": min(ns, default=0)})
    bad = [name for name, value in counts.items() if value < 1]
    if bad:
        parser.error(f"{', '.join(bad)}: must be >= 1 (--envs: a comma list of N >= 1)")
    try:
        benchlib.compile_threads(args.compile_threads, 1)
    except ValueError as e:
        parser.error(str(e))

    methods = [m for m in args.methods.split(",") if m]  # checked before any row runs
    bad = [m for m in methods if m not in HIERARCHICAL or m == "hlps"]
    if bad:
        others = ", ".join(m for m in HIERARCHICAL if m != "hlps")
        parser.error(f"--methods {','.join(bad)}: allowed {others}")
    variants = {}
    for variant in args.variant:
        items = [x for x in variant.split(",") if x]
        try:
            overrides = set_overrides(items)
            cfg = _config(args.task, "hlps", ns[0], args.batch, 1, args.steps, overrides)
        except (ValueError, TypeError, AttributeError) as e:
            parser.error(f"--variant {variant!r}: {e}")
        # A field the benchmark sets itself (N, batch, warm-up, networks, ...) would be
        # overwritten: refuse it rather than time the preset under the variant's name.
        fixed = [
            name
            for name, value in _leaves(overrides)
            if functools.reduce(getattr, name.split("."), cfg) != value
        ]
        if fixed:
            parser.error(
                f"--variant {variant!r}: {', '.join(fixed)} set by the benchmark itself "
                "(--envs, --batch, --steps or the fixed row settings); allowed: other fields"
            )
        variants[variant] = overrides
    benchlib.no_compilation_cache()  # only once every argument is known to be good

    env = envs.make(args.task)
    low_obs = env.observation_size - env.goal_dim + 2  # [s, g]: the low level's input
    rows, single = [], {}
    for n in [] if args.only_seed_rows else ns:
        u = _config(args.task, "hlps", n, args.batch, 1, args.steps).updates_per_step
        trainer = functools.partial(prepare_trainer, env, args.task, n=n, batch=args.batch)
        jobs = {
            "hlps": functools.partial(trainer, "hlps", seeds=1, steps=args.steps),
            "ceiling": functools.partial(
                prepare_ceiling, low_obs, env.action_size, args.batch, u * args.steps
            ),
            "env": functools.partial(prepare_env, env, n, args.steps),
        }
        if not args.no_flat:
            jobs["flat"] = functools.partial(trainer, "sac", seeds=1, steps=args.steps)
        t0 = time.perf_counter()
        ready = benchlib.compile_all(
            jobs, benchlib.compile_threads(args.compile_threads, len(jobs))
        )
        row_compile_s = time.perf_counter() - t0
        hlps = single[n] = time_trainer(ready["hlps"], args.steps)
        row = {
            "what": "1 seed",
            "n": n,
            "hlps_sps": hlps["sps"],
            "hlps_compile_s": hlps["compile_s"],
            "row_compile_s": row_compile_s,
            **ceiling_fields(ready, n / u, hlps["sps"]),
        }
        if not args.no_flat:
            flat = time_trainer(ready["flat"], args.steps)
            row.update(flat_sps=flat["sps"], of_flat=hlps["sps"] / flat["sps"])
        rows.append(row)
        print(row, flush=True)
        _write(args, rows, partial=True)
    # Other methods, then HLPS variants, each against HLPS's preset at the first N.
    others = [(f"{m} vs hlps", m, None) for m in methods]
    others += [(f"hlps {v} vs hlps", "hlps", o) for v, o in variants.items()]
    for what, agent, overrides in others:
        n = ns[0]
        ref = single.get(n) or measure_trainer(env, args.task, "hlps", n, args.batch, 1, args.steps)
        single[n] = ref
        other = measure_trainer(env, args.task, agent, n, args.batch, 1, args.steps, overrides)
        rows.append(
            {
                "what": what,
                "n": n,
                "hlps_sps": ref["sps"],
                "method_sps": other["sps"],
                "hlps_compile_s": other["compile_s"],
                "of_hlps": other["sps"] / ref["sps"],
            }
        )
        print(rows[-1], flush=True)
        _write(args, rows, partial=True)
    if not args.no_seed_rows:
        n = args.seeds_envs
        trainer = functools.partial(
            prepare_trainer, env, args.task, "hlps", n, args.batch, steps=args.steps
        )
        u = _config(args.task, "hlps", n, args.batch, 1, args.steps).updates_per_step
        jobs = {
            "many": functools.partial(trainer, seeds=args.seeds),
            # the ceiling of S vmapped seeds: u updates per training step, each vmapped over
            # S agents, and the S × N env steps alone
            "ceiling": functools.partial(
                prepare_ceiling,
                low_obs,
                env.action_size,
                args.batch,
                u * args.steps,
                seeds=args.seeds,
            ),
            "env": functools.partial(prepare_env, env, args.seeds * n, args.steps),
        }
        if n not in single:
            jobs["one"] = functools.partial(trainer, seeds=1)
        ready = benchlib.compile_all(
            jobs, benchlib.compile_threads(args.compile_threads, len(jobs))
        )
        one = single.get(n) or time_trainer(ready["one"], args.steps)
        many = time_trainer(ready["many"], args.steps)
        rows.append(
            {
                "what": f"{args.seeds} seeds vs 1",
                "n": n,
                "hlps_sps": many["sps"],
                "hlps_compile_s": many["compile_s"],
                "one_seed_sps": one["sps"],
                "seed_ratio": many["sps"] / one["sps"],
                **ceiling_fields(ready, args.seeds * n / u, many["sps"]),
            }
        )
        print(rows[-1], flush=True)

    print(
        f"\nHLPS with learning on {args.task}: low-level batch {args.batch}, 1 update per env "
        f"step, {HIDDEN} networks, env steps/s ({jax.devices()[0].device_kind})"
    )
    benchlib.print_table(
        rows,
        [
            ("what", "run", "s"),
            ("n", "N", "d"),
            ("hlps_sps", "HLPS", ",.0f"),
            ("flat_sps", "flat SAC", ",.0f"),
            ("of_flat", "x flat", ".2f"),
            ("method_sps", "method", ",.0f"),
            ("of_hlps", "x HLPS", ".2f"),
            ("ceiling_sps", "ceiling", ",.0f"),
            ("of_ceiling", "x ceiling", ".2f"),
            ("sac_update_ms", "update ms", ".2f"),
            ("env_sps", "env only", ",.0f"),
            ("of_ceiling_with_env", "x (ceiling+env)", ".2f"),
            ("one_seed_sps", "1 seed", ",.0f"),
            ("seed_ratio", "x 1 seed", ".2f"),
            ("hlps_compile_s", "compile s", ".1f"),
            ("row_compile_s", "row compile s", ".1f"),
        ],
    )
    print("wrote", _write(args, rows, partial=False))


def _write(args, rows, partial: bool):
    record = {
        "benchmark": "hlps",
        "task": args.task,
        "batch": args.batch,
        "timed_steps": args.steps,
        "hidden": HIDDEN,
        "partial": partial,
        "rows": rows,
        "environment": benchlib.environment(),
    }
    return benchlib.write_json("hlps", record, args.out, args.tag)


if __name__ == "__main__":
    main()
