"""The trainer's evaluation against the number of interval snapshots it evaluates at once
(``TrainConfig.eval_group``), in one run: G = 1 (the per-interval ``evaluate`` program, the
baseline) and each G of ``--groups`` (``Programs.evaluate_group``: G copies of the agents,
their own keys, one batched program). An evaluation steps its 2 × ``eval_episodes`` episodes
per seed one env step at a time for the task's whole episode, so on a GPU it is
latency-bound: on an H100 (``experiments/gpu/run_eval.sh``, 10 seeds) one snapshot takes
19.5 s and eight cost 1.43 × one. On the 2-core CPU, at ``make bench-eval``'s 4 episodes a
snapshot, four cost 1.9 × one (BENCHMARKS.md).

    python -m experiments.bench_eval                                       # CPU (make bench-eval)
    python -m experiments.bench_eval --task antmaze --seeds 10 --groups 4,8 --repeats 1 --out $OUT

The table: seconds per call (median of ``--repeats`` after one warm-up call), per snapshot,
and the per-snapshot ratio to G = 1 (below 1: grouping saves; ``1/G``: free). JSON:
``results/bench/eval-<platform>[-<tag>].json``.
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import numpy as np

from experiments import benchlib


def _config(task: str, agent: str, seeds: int, episodes: int):
    from hlps_jax.config import PRESETS, TrainConfig, with_overrides

    cfg = TrainConfig(task=task, agent=agent)
    if task in PRESETS:
        cfg = with_overrides(cfg, PRESETS[task])
    # The training envs only shape the state: 4 per seed, the least the presets allow.
    return with_overrides(
        cfg, {"agent": agent, "seeds": seeds, "num_envs": 4, "eval_episodes": episodes}
    )


def run(task, agent, seeds, episodes, groups, repeats, on_row=None) -> tuple[list[dict], dict]:
    """The rows (G = 1 first) and the setup; ``on_row(rows, setup)`` after each row (the
    JSON is rewritten then, so a timed-out command keeps the rows it finished)."""
    from hlps_jax.train import Programs

    cfg = _config(task, agent, seeds, episodes)
    programs = Programs(cfg)
    setup = {
        "task": task,
        "agent": agent,
        "seeds": seeds,
        "eval_episodes": episodes,
        "episode_length": programs.env.episode_length,
        "repeats": repeats,
    }
    state = programs.init(jax.random.PRNGKey(0))
    agents = state.seeds.agent
    rows, base = [], None
    for g in [1, *groups]:
        t0 = time.perf_counter()
        _, evaluate = programs.compiled(state, full=False, group=g)
        compile_s = time.perf_counter() - t0
        if g == 1:
            args = (agents, programs.eval_key(0))
        else:
            keys = np.stack([np.asarray(programs.eval_key(i)) for i in range(g)])
            args = ((agents,) * g, keys)
        timing = benchlib.time_call(evaluate, *args, repeats=repeats, compile_s=compile_s)
        metrics = jax.device_get(timing.pop("output")[0])
        if g > 1:  # the first snapshot's, whose key is G = 1's: the same episodes
            metrics = jax.tree.map(lambda x: x[0], metrics)
        success = float(np.mean(metrics["success_random_goal"]))
        episode_return = float(np.mean(metrics["return_random_goal"]))
        base = timing["median_s"] if g == 1 else base
        per = timing["median_s"] / g
        rows.append(
            {
                "group": g,
                "compile_s": compile_s,
                "median_s": timing["median_s"],
                "min_s": timing["min_s"],
                "per_snapshot_s": per,
                "per_snapshot_ratio": per / base,
                "episodes_per_call": g * seeds * 2 * episodes,
                "env_steps_per_call": g * seeds * 2 * episodes * programs.env.episode_length,
                # the first snapshot's, mean over seeds: the same episodes at every G
                "success_random_goal": success,
                "return_random_goal": episode_return,
            }
        )
        if on_row is not None:
            on_row(rows, setup)
    return rows, setup


def main(argv=None) -> int:
    import envs
    from hlps_jax.config import AGENTS

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="pointmaze", choices=list(envs.names()))
    parser.add_argument("--agent", default="hlps", choices=list(AGENTS))
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--episodes", type=int, default=10, help="eval_episodes per goal type")
    parser.add_argument("--groups", default="2,4", help="comma list of G > 1")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per row")
    parser.add_argument("--out", default=None)
    parser.add_argument("--tag", default="")
    args = parser.parse_args(argv)
    try:
        groups = [int(x) for x in args.groups.split(",") if x.strip()]
    except ValueError:
        groups = [0]
    if not groups or min(groups) < 2:
        parser.error(f"--groups {args.groups!r}: allowed a comma list of integers >= 2")
    bad = [n for n in ("seeds", "episodes", "repeats") if getattr(args, n) < 1]
    if bad:
        parser.error(f"{', '.join('--' + n for n in bad)}: must be >= 1")
    benchlib.no_compilation_cache()
    environment = benchlib.environment()

    def write(rows, setup):
        record = {"environment": environment, "setup": setup, "rows": rows}
        return benchlib.write_json("eval", record, args.out, args.tag)

    rows, setup = run(
        args.task, args.agent, args.seeds, args.episodes, groups, args.repeats, on_row=write
    )
    print(
        f"evaluation of {setup['agent']} on {setup['task']}: {setup['seeds']} seeds x "
        f"2 x {setup['eval_episodes']} episodes of {setup['episode_length']} steps per snapshot"
    )
    benchlib.print_table(
        rows,
        [
            ("group", "G", "d"),
            ("compile_s", "compile s", ".1f"),
            ("median_s", "s per call", ".3f"),
            ("per_snapshot_s", "s per snapshot", ".3f"),
            ("per_snapshot_ratio", "per snapshot / G=1", ".2f"),
        ],
    )
    print(write(rows, setup))
    return 0


if __name__ == "__main__":
    sys.exit(main())
