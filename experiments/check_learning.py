"""``make check-learning``: HLPS on ``pointmaze`` (a point mass in the U-maze) with its preset,
printing the evaluation curve. It passes (exit 0) when the mean eval-goal success over the
seeds reaches ``--target`` (0.8) at some evaluation within the step budget, and stops there
(``--full`` trains the whole budget, for the curve after it); a learning check anyone can run
on a CPU, not a timed test.

    python -m experiments.check_learning [--steps N] [--seeds 2] [--target 0.8] [--full]
        [--set hlps.k=5 --set num_envs=16 ...]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from experiments import benchlib
from hlps_jax import train
from hlps_jax.config import preset, set_overrides, with_overrides


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="pointmaze")
    parser.add_argument("--agent", default="hlps")
    parser.add_argument("--steps", type=int, default=None, help="default: the task preset's")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--target", type=float, default=0.8)
    parser.add_argument(
        "--full",
        action="store_true",
        help="train the whole step budget (default: stop at the first evaluation that passes)",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="dotted config override, e.g. hlps.high.learn_alpha=True (Python literals)",
    )
    args = parser.parse_args(argv)
    if not 0.0 <= args.target <= 1.0:  # also refuses nan
        parser.error(f"--target must be a success rate in [0, 1], got {args.target}")
    config = with_overrides(preset(args.task, args.agent), {"seeds": args.seeds, "seed": args.seed})
    for item in args.set:
        try:
            config = with_overrides(config, set_overrides([item]))
        except ValueError as err:
            parser.error(str(err))
        except (AttributeError, TypeError) as err:
            parser.error(f"--set {item}: no such config field ({err})")
    if args.steps is not None:
        config = with_overrides(config, {"steps": args.steps})
    try:
        config.validate()
    except (ValueError, TypeError) as err:
        parser.error(str(err))
    if args.set:
        print("overrides: " + ", ".join(args.set))
    print(
        f"check-learning: {args.agent} on {args.task}, {config.steps} env steps x {config.seeds} "
        f"seeds, {config.num_envs} envs, target eval success {args.target}"
    )
    env = benchlib.environment()  # CPU float results can depend on the CPU: say which
    print(
        f"host: {env['cpu_model']} ({env['host_cpus']} cores), {env['platform']}, "
        f"jax {env['versions']['jax']}, commit {env['git_commit']}"
    )
    t0 = time.perf_counter()
    try:
        fn = train.make_train(config)
    except ValueError as err:  # e.g. an unknown task (envs.make lists the valid ones)
        parser.error(str(err))
    best = 0.0

    def log(line):
        print(f"  {line}")

    def passed(interval_rows) -> bool:  # the mean over seeds of one evaluation
        return float(np.mean([r["success_eval_goal"] for r in interval_rows])) >= args.target

    _, rows = fn(log=log, stop_when=None if args.full else passed)
    print(  # the table after the training log, not above it
        f"{'env_steps':>9} {'eval_goal':>9} {'random':>7} {'repr':>7} {'|z-g|':>7} "
        f"{'k-dist':>7} {'drift':>7} {'steps/s':>8}"
    )
    by_step: dict[int, list] = {}
    for r in rows:
        by_step.setdefault(r["env_steps"], []).append(r)
    for step, rs in sorted(by_step.items()):

        def mean(k, rs=rs):
            values = np.array([r.get(k, np.nan) for r in rs], float)
            return float(np.nanmean(values)) if np.isfinite(values).any() else float("nan")

        best = max(best, mean("success_eval_goal"))
        print(
            f"{step:>9d} {mean('success_eval_goal'):>9.2f} {mean('success_random_goal'):>7.2f} "
            f"{mean('repr_loss'):>7.3f} {mean('subgoal_distance'):>7.2f} "
            f"{mean('latent_k_distance'):>7.2f} {mean('subgoal_drift'):>7.2f} "
            f"{mean('env_steps_per_s'):>8.0f}"
        )
    wall = time.perf_counter() - t0
    ok = best >= args.target
    print(
        f"best mean eval-goal success {best:.2f} (target {args.target}) in {wall:.0f} s: "
        f"{'PASS' if ok else 'FAIL'}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
