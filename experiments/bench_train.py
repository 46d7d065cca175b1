"""make bench-train: flat SAC env steps/s *with learning* on ``antmaze``, hlps-jax's trainer
against brax's own SAC trainer (``brax.training.agents.sac``) on the same env object, in the
same run, at the same number of envs N, batch size, gradient updates per vectorised env step
and network (3×256 ReLU); plus 1 vs S vmapped seeds.

Both are timed on chunks of ``--steps`` training steps after compilation and warm-up,
excluding evaluation, and report the median of ``--repeats`` chunks: ours are calls of the
compiled interval program; brax's are the ``training/sps`` of its training epochs after the
first (brax times each epoch around its pmapped scan, and the first includes its compile).
brax's evaluations are skipped (``Evaluator.run_evaluation`` returns the training metrics
only): they are not timed, and on the GPU each is a one-env 500-step episode of ≈ 20 s.

    python -m experiments.bench_train                      # CPU: N = 16, 256
    python -m experiments.bench_train --envs 16,256,2048   # GPU
"""

from __future__ import annotations

import argparse
import functools
import time
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np

from experiments import benchlib

HIDDEN = (256, 256, 256)


def _config(task, n, batch, updates, seeds, steps, actor_against="updated"):
    from hlps_jax.config import TrainConfig, with_overrides

    return with_overrides(
        TrainConfig(task=task, agent="sac"),
        {
            "num_envs": n,
            "batch_size": batch,
            "utd": updates / n,
            "seeds": seeds,
            "learning_starts": 0,
            "buffer_size": max(64 * n, 2 * batch, 8192),
            "steps": steps * n,
            "eval_every": steps * n,  # one interval = the timed chunk (the fixed-length program)
            "sac": {"hidden": HIDDEN, "actor_against": actor_against},
            "env": {"xy_noise": 0.1},
        },
    )


def measure_ours(
    env, task, n, batch, updates, seeds, steps, actor_against="updated", repeats=3
) -> dict:
    """Env steps/s (all seeds together) of the compiled interval program: the median of
    ``repeats`` calls of ``steps`` training steps."""
    from hlps_jax.train import Programs

    cfg = _config(task, n, batch, updates, seeds, steps, actor_against)
    assert cfg.updates_per_step == updates
    programs = Programs(cfg, env)
    t0 = time.perf_counter()
    state = programs.init(jax.random.PRNGKey(0))
    interval, _ = programs.compiled(state)
    compile_s = time.perf_counter() - t0
    state, _, timing = benchlib.time_interval(interval, state, steps, repeats=repeats)
    dt = timing["median_s"]
    return {
        "sps": steps * n * seeds / dt,
        "compile_s": compile_s,
        "timed_s": dt,
        "all_sps": [steps * n * seeds / t for t in timing["all_s"]],
    }


def measure_brax(env, n, batch, updates, steps, episode_length, repeats=3) -> dict:
    """brax SAC's ``training/sps``: the median of its ``repeats`` epochs after the first
    (which includes its compile), each of ``steps`` training steps (same env object, N,
    batch, updates)."""
    if not hasattr(jax, "device_put_replicated"):  # removed in jax 0.10; one device suffices
        jax.device_put_replicated = lambda x, devices: jax.tree.map(
            lambda a: jax.device_put(jnp.stack([a] * len(devices)), devices[0]), x
        )
    from brax.training import acting
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac_train

    def skip_evaluation(self, policy_params, training_metrics, aggregate_episodes=True):
        # brax evaluates num_evals times, a 1-env episode of `episode_length` steps each; on
        # the GPU one env steps at ≈ 25 control steps/s (latency-bound; bench-env's N 1 row),
        # ≈ 20 s an evaluation, five a row. Untimed either way: training/sps is the epoch's.
        return dict(training_metrics)

    metrics = []
    t0 = time.perf_counter()
    # brax compiles inside its train(): the lock is held throughout.
    with (
        benchlib.device_lock(),
        mock.patch.object(acting.Evaluator, "run_evaluation", skip_evaluation),
    ):
        sac_train.train(
            environment=env,
            # num_evals = repeats + 2 → repeats + 1 epochs of `steps` training steps
            num_timesteps=(repeats + 1) * steps * n,
            episode_length=episode_length,
            num_envs=n,
            num_eval_envs=1,
            batch_size=batch,
            grad_updates_per_step=updates,
            min_replay_size=batch,
            max_replay_size=max(64 * n, 2 * batch, 8192),
            num_evals=repeats + 2,
            learning_rate=2e-4,
            discounting=0.99,
            network_factory=functools.partial(
                sac_networks.make_sac_networks, hidden_layer_sizes=HIDDEN
            ),
            progress_fn=lambda step, m: metrics.append(m),
        )
    sps = [m["training/sps"] for m in metrics if "training/sps" in m]
    if len(sps) < 2:
        raise RuntimeError(f"brax reported {len(sps)} training epochs, expected {repeats + 1}")
    return {
        "sps": float(np.median(sps[1:])),
        "all_epochs_sps": sps,
        "total_s": time.perf_counter() - t0,
    }


def main(argv=None) -> None:
    import envs

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="antmaze", choices=[t for t in envs.names()])
    parser.add_argument("--envs", default="16,256", help="comma list of N")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--updates", type=int, default=8, help="gradient updates per env step")
    parser.add_argument("--steps", type=int, default=40, help="training steps per timed chunk")
    parser.add_argument(
        "--repeats", type=int, default=3, help="timed chunks per row (the median is reported)"
    )
    parser.add_argument("--seeds", type=int, default=10, help="S for the 1-vs-S seed row")
    parser.add_argument("--seeds-envs", type=int, default=16, help="N for the seed rows")
    parser.add_argument("--no-brax", action="store_true")
    parser.add_argument("--no-seed-rows", action="store_true", help="skip the 1 vs S seeds row")
    parser.add_argument(
        "--only-seed-rows", action="store_true", help="skip the per-N rows (parallel GPU runs)"
    )
    parser.add_argument(
        "--actor-against",
        default="updated,current",
        help="comma list of sac.actor_against values timed per N: 'updated' (the default, "
        "the official code's order) and/or 'current' (brax's order: pre-update critics)",
    )
    parser.add_argument("--episode-length", type=int, default=500)
    parser.add_argument("--out", default=None)
    parser.add_argument("--tag", default="")
    args = parser.parse_args(argv)
    benchlib.no_compilation_cache()
    try:
        ns = [int(x) for x in args.envs.split(",") if x]
    except ValueError:
        parser.error(f"--envs must be comma-separated integers, got {args.envs!r}")
    if not ns or min(ns) < 1 or min(args.steps, args.seeds, args.updates, args.repeats) < 1:
        parser.error("--envs, --steps, --seeds, --updates and --repeats must be >= 1")
    from hlps_jax.sac import ACTOR_AGAINST

    orders = [x for x in args.actor_against.split(",") if x]
    if not orders or any(o not in ACTOR_AGAINST for o in orders):
        parser.error(f"--actor-against takes a comma list of {ACTOR_AGAINST}, got {orders}")

    env = envs.make(args.task, episode_length=args.episode_length)
    rows, single = [], {}
    for n in [] if args.only_seed_rows else ns:
        brax = None
        if not args.no_brax:
            try:
                brax = measure_brax(
                    env, n, args.batch, args.updates, args.steps, args.episode_length, args.repeats
                )
            except Exception as err:  # report, keep measuring
                brax = {"error": f"{type(err).__name__}: {err}"[:300]}
        for order in orders:
            ours = measure_ours(
                env, args.task, n, args.batch, args.updates, 1, args.steps, order, args.repeats
            )
            if order == "updated":
                single[n] = ours
            row = {
                "what": "1 seed",
                "n": n,
                "actor_against": order,
                "ours_sps": ours["sps"],
                "ours_chunks_sps": ours["all_sps"],
                "ours_compile_s": ours["compile_s"],
            }
            if brax and "error" in brax:
                row["brax_error"] = brax["error"]
            elif brax:
                row.update(
                    brax_sps=brax["sps"],
                    ratio=ours["sps"] / brax["sps"],
                    brax_epochs_sps=brax["all_epochs_sps"],
                )
            rows.append(row)
            print(row, flush=True)
            _write(args, rows, partial=True)
    if not args.no_seed_rows:
        n, b, u = args.seeds_envs, args.batch, args.updates
        r = args.repeats
        one = single.get(n) or measure_ours(env, args.task, n, b, u, 1, args.steps, repeats=r)
        many = measure_ours(env, args.task, n, b, u, args.seeds, args.steps, repeats=r)
        rows.append(
            {
                "what": f"{args.seeds} seeds vs 1",
                "n": n,
                "actor_against": "updated",
                "ours_sps": many["sps"],
                "ours_compile_s": many["compile_s"],
                "one_seed_sps": one["sps"],
                "seed_ratio": many["sps"] / one["sps"],
            }
        )
        print(rows[-1], flush=True)

    print(
        f"\nflat SAC with learning on {args.task}: batch {args.batch}, {args.updates} updates per "
        f"env step, {HIDDEN} networks, env steps/s ({jax.devices()[0].device_kind})"
    )
    benchlib.print_table(
        rows,
        [
            ("what", "run", "s"),
            ("n", "N", "d"),
            ("actor_against", "actor vs critics", "s"),
            ("ours_sps", "hlps-jax", ",.0f"),
            ("brax_sps", "brax SAC", ",.0f"),
            ("ratio", "x brax", ".2f"),
            ("one_seed_sps", "1 seed", ",.0f"),
            ("seed_ratio", "x 1 seed", ".2f"),
            ("ours_compile_s", "compile s", ".1f"),
        ],
    )
    print("wrote", _write(args, rows, partial=False))


def _write(args, rows, partial: bool):
    """The JSON record (rewritten after every row, so a time-out keeps the rows so far)."""
    record = {
        "benchmark": "train",
        "task": args.task,
        "batch": args.batch,
        "updates_per_step": args.updates,
        "timed_steps": args.steps,
        "repeats": args.repeats,
        "hidden": HIDDEN,
        "partial": partial,
        "rows": rows,
        "environment": benchlib.environment(),
    }
    return benchlib.write_json("train", record, args.out, args.tag)


if __name__ == "__main__":
    main()
