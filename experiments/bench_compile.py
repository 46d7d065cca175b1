"""make bench-compile: the trainer's compile time with XLA's persistent compilation cache, cold
(empty cache: the baseline) against warm (the same command again), in the same run.

Each measurement is a fresh ``python -m hlps_jax.train`` process (a cache only pays off across
processes), with ``JAX_COMPILATION_CACHE_DIR`` pointing at a cache that starts empty; the
trainer logs ``compiled in … s`` (its interval and evaluation programs, compiled in parallel
threads) and the process's wall time is timed around it. The cold and the warm run must
write identical metrics: a cache that changed a result would be a bug. Then, in this
process, the programs of a run shorter than one interval with and without the full-interval
program (:func:`short_run_programs`), and the full-interval and evaluation programs with
MJX's RK4 traced unrolled (MJX's 3, the baseline) against rolled (``envs.base.rk4_unroll``,
the default; :func:`rk4_programs`), each also run once (run time; "same metrics" is
bit-equality of the interval's output, which float32 rounding can break: the two programs
fuse differently, and a learning interval amplifies it; "1-step qpos diff" is the largest
difference of qpos after one control step from the same reset state, the physics' own).

    python -m experiments.bench_compile                          # antmaze, HLPS, 16 envs
    python -m experiments.bench_compile --task pointmaze --runs 3
    python -m experiments.bench_compile --only-rk4               # the RK4 rows alone
    python -m experiments.bench_compile --phases cache           # the cache rows alone
    python -m experiments.bench_compile --phases flags \
        --xla-flag-sets "default;--xla_gpu_autotune_level=0"      # XLA flags, cold each

The ``flags`` phase (GPU compile time: XLA's GEMM autotuning runs at every cold compile)
runs one cold process per entry of ``--xla-flag-sets`` (``;``-separated ``XLA_FLAGS``
values; ``default`` leaves the environment's ``XLA_FLAGS`` as it is), the first one the
baseline, each with its own empty cache; the rows give its compile time, process time and
the run's env steps/s (the trainer's, over the run's one interval) as ratios to the first.
Flags may change which kernels run, so their metrics are reported, not required equal.

The JSON is rewritten after every phase, so a command cut short keeps the phases it finished.
The RK4 rows exist for the Ant tasks only (the others have no ``rk4_unroll``).
"""

from __future__ import annotations

import argparse
import csv
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from experiments import benchlib

COMPILED = re.compile(r"compiled in ([0-9.]+) s")
PHASES = ("cache", "short", "rk4", "flags")
# Set by main() for the flags phase: this process then allocates GPU memory on demand, so the
# timed trainers it starts get the card (JAX preallocates 75 % of it by default).
_PARENT_PREALLOCATE_OFF = False


def learning_starts(args) -> int | None:
    """The trainer's ``--learning-starts``: ``args.learning_starts`` if given; else None (the
    task's preset, 5 000 for most Ant tasks) unless a hierarchical agent needs more at this N
    (the config's check: one triplet window, 53 × N by default): then the GPU preset's 60 × N
    (``run_learning.sh``), or the window itself if that is longer."""
    if getattr(args, "learning_starts", None) is not None:
        return args.learning_starts
    from hlps_jax.config import HIERARCHICAL, preset

    cfg, n = preset(args.task, args.agent), args.num_envs
    if cfg.agent not in HIERARCHICAL:
        return None
    span = cfg.hlps.triplet_window + 1
    return max(60, span) * n if cfg.learning_starts < span * n else None


def train_once(args, cache: Path, runs_dir: Path, name: str, xla_flags: str | None = None) -> dict:
    """One trainer process; returns its compile time, wall time and final metrics rows.
    ``xla_flags``: the process's ``XLA_FLAGS`` (None: this process's environment's)."""
    cmd = [
        sys.executable,
        "-m",
        "hlps_jax.train",
        "--task", args.task,
        "--agent", args.agent,
        "--num-envs", str(args.num_envs),
        "--seeds", str(args.seeds),
        "--steps", str(args.steps),
        "--eval-every", str(args.steps),
        "--runs-dir", str(runs_dir),
        "--run", name,
        "--quiet",
    ]  # fmt: skip
    starts = learning_starts(args)
    if starts is not None:
        cmd += ["--learning-starts", str(starts)]
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache)}
    if _PARENT_PREALLOCATE_OFF:
        env.pop("XLA_PYTHON_CLIENT_PREALLOCATE")  # the child allocates as a learning run does
    if xla_flags is not None:
        env["XLA_FLAGS"] = xla_flags
    t0 = time.perf_counter()
    out = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise RuntimeError(f"trainer failed ({out.returncode}): {out.stderr[-2000:]}")
    match = COMPILED.search(out.stdout)
    if not match:
        raise RuntimeError(f"no 'compiled in' line in the trainer's log:\n{out.stdout[-2000:]}")
    with open(runs_dir / name / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    return {"compile_s": float(match.group(1)), "wall_s": wall, "metrics": rows}


def flag_set_rows(args, tmp: Path, on_row=None) -> list[dict]:
    """The ``flags`` phase: one cold trainer process per ``--xla-flag-sets`` entry, the
    first the baseline. Rows: ``what`` (the flags), compile and process seconds, the run's
    mean env steps/s, and their ratios to the first row; a set whose trainer fails gives a
    row with its ``error`` and the next set still runs. ``on_row(rows)`` after each row (the
    JSON is rewritten there, so a command cut off keeps the rows it finished)."""
    rows = []
    for i, flags in enumerate(parse_flag_sets(args.xla_flag_sets)):
        what = f"XLA_FLAGS {flags}" if flags != "default" else "XLA_FLAGS as set (default)"
        try:
            res = train_once(
                args,
                tmp / f"cache-flags{i}",
                tmp / "runs",
                f"flags{i}",
                None if flags == "default" else flags,
            )
        except RuntimeError as err:
            row = {"what": what, "xla_flags": flags, "error": str(err)[-1000:]}
        else:
            rates = [float(r["env_steps_per_s"]) for r in res["metrics"]]
            row = {
                "what": what,
                "xla_flags": flags,
                "compile_s": res["compile_s"],
                "wall_s": res["wall_s"],
                "env_steps_per_s": sum(rates) / len(rates),
                "success_eval_goal": [float(r["success_eval_goal"]) for r in res["metrics"]],
            }
            base = rows[0] if rows else None
            if base is not None and "error" not in base:
                row.update(
                    compile_ratio=row["compile_s"] / base["compile_s"],
                    wall_ratio=row["wall_s"] / base["wall_s"],
                    steps_ratio=row["env_steps_per_s"] / base["env_steps_per_s"],
                )
        rows.append(row)
        print(row, flush=True)
        if on_row is not None:
            on_row(rows)
    return rows


def parse_flag_sets(text: str) -> list[str]:
    """``--xla-flag-sets``: ``;``-separated ``XLA_FLAGS`` values, each ``default`` or
    ``--xla_…`` words; a ``ValueError`` says what is wrong."""
    sets = [t.strip() for t in text.split(";")]
    if len(sets) < 2 or any(not t for t in sets):
        raise ValueError(
            f"--xla-flag-sets {text!r}: allowed two or more ';'-separated entries, each "
            "'default' or XLA flags such as --xla_gpu_autotune_level=0 (the first is the baseline)"
        )
    for t in sets:
        if t != "default" and not all(w.startswith("--xla_") for w in t.split()):
            raise ValueError(
                f"--xla-flag-sets entry {t!r}: allowed 'default' or words that start with --xla_"
            )
    return sets


def short_run_programs(args) -> list[dict]:
    """A run shorter than one evaluation interval (``make train``'s default shape: 10 000 env
    steps, intervals of 25 000): compile the programs it needs (the short-interval and the
    evaluation program) against also compiling the full-interval program, which the trainer
    did before it deferred that one to its first use (the baseline). In this process, a
    fresh :class:`Programs` each, persistent cache off; init compiled outside the timing."""
    import jax

    import envs
    from hlps_jax.config import parse_args
    from hlps_jax.train import Programs

    argv = [
        "--task", args.task, "--agent", args.agent, "--num-envs", str(args.num_envs),
        "--seeds", str(args.seeds), "--steps", str(args.steps),
        "--eval-every", str(25 * args.steps),
    ]  # fmt: skip
    config, _ = parse_args(argv, envs.names())
    rows = []
    for full, what in ((True, "short run: + full-interval program (before)"),
                       (False, "short run: the programs it runs (now)")):  # fmt: skip
        programs = Programs(config)
        state = programs.init(jax.random.PRNGKey(0))
        t0 = time.perf_counter()
        programs.compiled(state, partial=True, full=full)
        rows.append({"what": what, "compile_s": time.perf_counter() - t0, "same_metrics": None})
        print(rows[-1], flush=True)
    rows[1]["compile_ratio"] = rows[1]["compile_s"] / rows[0]["compile_s"]
    return rows


def rk4_programs(args) -> list[dict]:
    """The programs of a learning run (full interval + evaluation) compiled with the env's
    RK4 stage loop unrolled as MJX does (3, the baseline) and rolled (1, the default), in this
    process, a fresh :class:`Programs` each; then one interval run of each (wall time,
    metrics compared)."""
    import jax
    import numpy as np

    import envs
    from hlps_jax.config import parse_args
    from hlps_jax.train import Programs

    argv = [
        "--task", args.task, "--agent", args.agent, "--num-envs", str(args.num_envs),
        "--seeds", str(args.seeds), "--steps", str(args.steps), "--eval-every", str(args.steps),
    ]  # fmt: skip
    config, _ = parse_args(argv, envs.names())
    rows, outs, steps = [], [], []
    for unroll in (3, 1):
        env = envs.make(config.task, **config.env.options(config.task), rk4_unroll=unroll)
        # One control step (10 RK4 frames) from the same reset state: the physics' difference
        # between the two traces, before a learning run's chaos amplifies it.
        first = env.reset(jax.random.PRNGKey(0))
        action = jax.random.uniform(jax.random.PRNGKey(1), (env.action_size,), minval=-1)
        steps.append(np.asarray(jax.jit(env.step)(first, action).pipeline_state.qpos, np.float64))
        programs = Programs(config, env)
        state = programs.init(jax.random.PRNGKey(0))
        t0 = time.perf_counter()
        run_interval, _ = programs.compiled(state)
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = jax.block_until_ready(run_interval(state, config.interval_steps))
        outs.append(out)
        rows.append(
            {
                "what": f"interval + evaluation, RK4 unroll {unroll}"
                + (" (MJX's, baseline)" if unroll == 3 else " (default)"),
                "compile_s": compile_s,
                "interval_s": time.perf_counter() - t0,
                "same_metrics": None,
            }
        )
        print(rows[-1], flush=True)
    same = all(
        np.array_equal(np.asarray(a), np.asarray(b))
        for a, b in zip(jax.tree.leaves(outs[0]), jax.tree.leaves(outs[1]), strict=True)
    )
    differ = [
        float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)), initial=0.0))
        for a, b in zip(jax.tree.leaves(outs[0]), jax.tree.leaves(outs[1]), strict=True)
        if np.issubdtype(np.asarray(a).dtype, np.floating)
    ]
    rows[1].update(
        compile_ratio=rows[1]["compile_s"] / rows[0]["compile_s"],
        same_metrics=same,
        one_step_qpos_max_abs_diff=float(np.max(np.abs(steps[0] - steps[1]))),
        interval_leaves_differing=sum(d > 0 for d in differ),
        interval_float_leaves=len(differ),
    )
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="antmaze")
    parser.add_argument("--agent", default="hlps")
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--steps", type=int, default=1024, help="env steps per process")
    parser.add_argument("--runs", type=int, default=2, help="processes: 1 cold, then warm ones")
    parser.add_argument("--out", default=None)
    parser.add_argument("--tag", default="")
    parser.add_argument(
        "--phases",
        default="cache,short,rk4",
        help="comma list of: cache (cold vs warm processes), short (a run shorter than one "
        "interval), rk4 (RK4 unrolled vs rolled; Ant tasks only), flags (a cold process per "
        "--xla-flag-sets entry); default cache,short,rk4 (those that apply)",
    )
    parser.add_argument("--only-rk4", action="store_true", help="same as --phases rk4")
    parser.add_argument(
        "--learning-starts",
        type=int,
        default=None,
        help="the trainer's --learning-starts; default its own (5 000 for the Ant tasks), or "
        "60 x N where HLPS needs more than that (at least 53 x N)",
    )
    parser.add_argument(
        "--xla-flag-sets",
        default="default;--xla_gpu_autotune_level=0",
        help="the flags phase: ';'-separated XLA_FLAGS values, 'default' for the environment's; "
        "the first is the baseline",
    )
    args = parser.parse_args(argv)
    import envs
    from hlps_jax.config import AGENTS

    if args.task not in envs.names():
        parser.error(f"--task {args.task}: allowed {', '.join(envs.names())}")
    phases = ["rk4"] if args.only_rk4 else [p for p in args.phases.split(",") if p]
    bad = sorted(set(phases) - set(PHASES))
    if bad or not phases:
        parser.error(f"--phases {args.phases}: allowed a comma list of {', '.join(PHASES)}")
    if "rk4" in phases and args.task not in envs.TASKS:
        if args.only_rk4 or args.phases == "rk4":
            parser.error(
                f"--phases rk4: {args.task} has no rk4_unroll; allowed: {', '.join(envs.TASKS)}"
            )
        phases.remove("rk4")  # the default list: skip what this task does not have
        print(f"{args.task} has no rk4_unroll option: no RK4 rows", flush=True)
    if args.agent not in AGENTS:
        parser.error(f"--agent {args.agent}: allowed {', '.join(AGENTS)}")
    for name in ("num_envs", "seeds", "steps"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.runs < 2 and "cache" in phases:
        parser.error(f"--runs must be >= 2 (one cold, at least one warm), got {args.runs}")
    if "flags" in phases:
        try:
            parse_flag_sets(args.xla_flag_sets)
        except ValueError as err:
            parser.error(str(err))
    if args.learning_starts is not None and args.learning_starts < 0:
        parser.error(f"--learning-starts must be >= 0, got {args.learning_starts}")
    benchlib.no_compilation_cache()  # after the checks: a refused call changes nothing
    if "flags" in phases and "XLA_PYTHON_CLIENT_PREALLOCATE" not in os.environ:
        global _PARENT_PREALLOCATE_OFF
        os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"  # before JAX starts its backend
        _PARENT_PREALLOCATE_OFF = True

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cache, runs_dir = Path(tmp) / "cache", Path(tmp) / "runs"
        for i in range(args.runs if "cache" in phases else 0):
            res = train_once(args, cache, runs_dir, f"r{i}")
            files = list(cache.iterdir()) if cache.exists() else []
            row = {
                "what": "cold (empty cache)" if i == 0 else "warm (same command again)",
                "compile_s": res["compile_s"],
                "wall_s": res["wall_s"],
                "cache_files": len(files),
                "cache_mb": sum(f.stat().st_size for f in files) / 1e6,
                "same_metrics": None,
            }
            if i == 0:
                first = res["metrics"]
            else:
                keep = ("env_steps", "seed", "success_eval_goal", "return_eval_goal")
                same = [{k: r.get(k) for k in keep} for r in res["metrics"]] == [
                    {k: r.get(k) for k in keep} for r in first
                ]
                row.update(
                    same_metrics=same,
                    compile_ratio=res["compile_s"] / rows[0]["compile_s"],
                    wall_ratio=res["wall_s"] / rows[0]["wall_s"],
                )
            rows.append(row)
            print(row, flush=True)

    record = {
        "benchmark": "compile",
        "task": args.task,
        "agent": args.agent,
        "num_envs": args.num_envs,
        "seeds": args.seeds,
        "steps": args.steps,
        "phases": phases,
        "rows": rows,
        "short_run": [],
        "rk4_unroll": [],
        "flag_sets": [],
        "environment": benchlib.environment(),
    }
    path = benchlib.write_json("compile", record, args.out, args.tag)
    if "short" in phases:
        record["short_run"] = short_run_programs(args)
        benchlib.write_json("compile", record, args.out, args.tag)
    if "rk4" in phases:
        record["rk4_unroll"] = rk4_programs(args)
        benchlib.write_json("compile", record, args.out, args.tag)
    if "flags" in phases:

        def keep(rows):
            record["flag_sets"] = rows
            benchlib.write_json("compile", record, args.out, args.tag)

        with tempfile.TemporaryDirectory() as tmp:
            flag_set_rows(args, Path(tmp), on_row=keep)
    device = record["environment"]["device_kind"]
    print(
        f"\ntrainer compile with XLA's persistent cache: {args.task}, {args.agent}, "
        f"{args.num_envs} envs x {args.seeds} seeds, {args.steps} env steps per process ({device})"
    )
    benchlib.print_table(
        rows + record["short_run"] + record["rk4_unroll"] + record["flag_sets"],
        [
            ("what", "run", "s"),
            ("compile_s", "compile s", ".1f"),
            ("compile_ratio", "x baseline", ".2f"),
            ("wall_s", "process s", ".1f"),
            ("wall_ratio", "x first", ".2f"),
            ("cache_files", "cache files", "d"),
            ("cache_mb", "cache MB", ".1f"),
            ("interval_s", "interval run s", ".1f"),
            ("env_steps_per_s", "env steps/s", ".0f"),
            ("steps_ratio", "x steps/s", ".2f"),
            ("same_metrics", "same metrics", ""),
            ("one_step_qpos_max_abs_diff", "1-step qpos diff", ".1e"),
        ],
    )
    print("wrote", path)
    if not all(r["same_metrics"] for r in rows[1:]):
        sys.exit("the warm run's metrics differ from the cold run's")
    failed = [r["xla_flags"] for r in record["flag_sets"] if "error" in r]
    if failed:
        sys.exit(f"the trainer failed with XLA_FLAGS set(s): {'; '.join(failed)} (see the JSON)")


if __name__ == "__main__":
    main()
