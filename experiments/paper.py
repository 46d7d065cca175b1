"""The paper's experiments, one command each (issue #6): trains every run of an experiment in
the one-jit trainer (seeds vmapped), then collects its metrics into ``results/<experiment>/``.

    python -m experiments.paper table3 --steps 5000000 --seeds 10      # the paper's protocol
    python -m experiments.paper ablation --tasks pointmaze --steps 20000 --seeds 2   # CPU smoke
    python -m experiments.paper table1 --dry-run                        # list the runs

Experiments (paper §5; budgets are the paper's, ``--steps`` overrides):

- ``table1``: stochastic (σ = 0.1) Ant Maze / Push / Fall / FourRooms × dense/sparse ×
  with/without image; HLPS, HESS, LESSON, HRAC, TD3; 10 M steps. In the image variants
  HRAC's policies see the image observation (x, y zeroed) while its subgoals and adjacency
  use the true x, y (``envs.RevealXY``, ``sac.hidden_inputs``).
- ``table2``: the 7-DOF Reacher and Pusher (sparse reward, success at the final step); HLPS,
  HESS, LESSON; 5 M.
- ``table3``: deterministic (σ = 0) Ant Maze, Maze-Large, Push, Fall; adds HIRO and Oracle; 5 M.
- ``noise``: σ ∈ {0, 0.1, 0.15} on Ant Maze; HLPS, HESS, LESSON; 5 M.
- ``window``: HLPS with T ∈ {3, 5, 10} on Ant Maze; 10 M.
- ``ablation``: HLPS, HLPS-A, HLPS-B on Ant Maze and Ant Push (σ = 0.1); 5 M.
- ``transfer``: HLPS on Ant Fall (source), then Ant Push from scratch vs initialised from the
  source's encoder, GP layer and low-level policy (and the image pair); 5 M each.
- ``latents``: HLPS on Ant Maze (σ = 0.1) with the learned latents saved at every evaluation,
  for the latent-space figure.

The paper names no task for the sweeps and the ablation; the choices above are ours.

Outputs: ``results/<experiment>/runs.csv`` (every evaluation row of every run, with
experiment, task, variant, method), ``manifest.json`` (budget, seeds, device, versions, wall
time per run), and for ``latents`` also ``latents.csv``. ``make figures``
(:mod:`experiments.figures`) turns these CSVs into the PNGs and Markdown tables. Runs live in
``runs/paper/<experiment>/`` and resume from their checkpoints when a command is repeated.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import re
import sys
import time
from pathlib import Path

import numpy as np

TABLE1_TASKS = ("antmaze", "antpush", "antfall", "antfourrooms")
TABLE3_TASKS = ("antmaze", "antmaze_large", "antpush", "antfall")


@dataclasses.dataclass(frozen=True)
class Run:
    """One trainer run of an experiment: ``overrides`` go onto ``preset(task, method)``."""

    experiment: str
    task: str
    variant: str
    method: str
    overrides: dict
    init_from: str | None = None

    @property
    def name(self) -> str:
        return f"{self.task}-{self.variant}-{self.method}"


def _variants_table1():
    for reward in ("dense", "sparse"):
        for image in (False, True):
            label = reward + ("_image" if image else "")
            yield label, {"env": {"reward": reward, "image": image, "xy_noise": 0.1}}


def plan(experiment: str, tasks=None, methods=None) -> list[Run]:
    """The runs of ``experiment``; ``tasks``/``methods`` replace its defaults (for smoke
    versions on small tasks)."""
    runs: list[Run] = []

    def add(task, variant, method, overrides, init_from=None):
        if methods and method not in methods:
            return
        runs.append(Run(experiment, task, variant, method, overrides, init_from))

    if experiment == "table1":
        for task in tasks or TABLE1_TASKS:
            for variant, ov in _variants_table1():
                for method in ("hlps", "hess", "lesson", "hrac", "td3"):
                    add(task, variant, method, ov)
    elif experiment == "table3":
        for task in tasks or TABLE3_TASKS:
            for method in ("hlps", "hess", "lesson", "hrac", "hiro", "oracle", "td3"):
                add(task, "deterministic", method, {"env": {"xy_noise": 0.0}})
    elif experiment == "table2":
        for task in tasks or ("reacher7dof", "pusher7dof"):
            for method in ("hlps", "hess", "lesson"):
                add(task, "sparse", method, {"env": {"reward": "sparse"}})
    elif experiment == "noise":
        for task in tasks or ("antmaze",):
            for sigma in (0.0, 0.1, 0.15):
                for method in ("hlps", "hess", "lesson"):
                    add(task, f"sigma{sigma:g}", method, {"env": {"xy_noise": sigma}})
    elif experiment == "window":
        for task in tasks or ("antmaze",):
            for t in (3, 5, 10):
                add(task, f"T{t}", "hlps", {"hlps": {"window": t}})
    elif experiment == "ablation":
        for task in tasks or ("antmaze", "antpush"):
            for method in ("hlps", "hlps_a", "hlps_b"):
                add(task, "stochastic", method, {"env": {"xy_noise": 0.1}})
    elif experiment == "transfer":
        pairs = [tasks] if tasks else [("antfall", "antpush")]
        for source, target in pairs:
            for image in (False, True) if not tasks else (False,):
                suffix = "_image" if image else ""
                env = {"env": {"image": image}}
                add(source, "source" + suffix, "hlps", env)
                src = f"{source}-source{suffix}-hlps"
                add(target, "scratch" + suffix, "hlps", env)
                add(target, "transfer" + suffix, "hlps", env, init_from=src)
    elif experiment == "latents":
        for task in tasks or ("antmaze",):
            add(task, "stochastic", "hlps", {"env": {"xy_noise": 0.1}})
    else:
        raise ValueError(f"unknown experiment {experiment!r}; allowed: {', '.join(EXPERIMENTS)}")
    return runs


EXPERIMENTS = {
    "table1": 10_000_000,
    "table3": 5_000_000,
    "table2": 5_000_000,
    "noise": 5_000_000,
    "window": 10_000_000,
    "ablation": 5_000_000,
    "transfer": 5_000_000,
    "latents": 5_000_000,
}


def make_config(run: Run, steps: int, seeds: int, runs_dir: Path, extra: dict):
    from hlps_jax.config import preset, with_overrides

    cfg = preset(run.task, run.method)
    ov = json.loads(json.dumps(run.overrides))  # deep copy
    if cfg.task in ("point", "pointmaze"):
        ov.get("env", {}).pop("image", None)  # point masses have no top-down view
    cfg = with_overrides(cfg, ov)
    cfg = with_overrides(
        cfg,
        {
            "steps": steps,
            "seeds": seeds,
            "run": run.name,
            "runs_dir": str(runs_dir),
            "init_from": run.init_from,
            "eval_every": min(cfg.eval_every, max(1, steps // 4)),
        },
    )
    return with_overrides(cfg, extra)


def collect(runs: list[Run], runs_dir: Path, out: Path) -> int:
    """Concatenate each run's ``metrics.csv`` into ``out/runs.csv`` (and, for the ``latents``
    experiment, its saved latents into ``out/latents.csv``). Returns the number of rows."""
    rows, latents = [], []
    for run in runs:
        path = runs_dir / run.name / "metrics.csv"
        if not path.exists():
            continue
        with open(path) as f:
            for row in csv.DictReader(f):
                rows.append(
                    {
                        "experiment": run.experiment,
                        "task": run.task,
                        "variant": run.variant,
                        "method": run.method,
                        **row,
                    }
                )
        if run.experiment == "latents":
            latents += latent_rows(run, runs_dir / run.name / "latents")
    out.mkdir(parents=True, exist_ok=True)
    if rows:
        write_csv(out / "runs.csv", rows)
    if latents:
        write_csv(out / "latents.csv", latents)
    return len(rows)


def latent_rows(run: Run, directory: Path) -> list[dict]:
    """The first eval-goal episode of every saved evaluation, one row per step: the online
    latent z, the subgoal in force and the true x, y."""
    out = []
    for path in sorted(directory.glob("step*_seed*.npz")):
        m = re.fullmatch(r"step(\d+)_seed(\d+)\.npz", path.name)  # not a leftover .tmp.npz
        if not m:
            continue
        with np.load(path) as data:
            out += episode_rows(run, int(m[1]), int(m[2]), data["z"], data["subgoal"], data["xy"])
    return out


def episode_rows(run: Run, env_steps: int, seed: int, z, subgoal, xy) -> list[dict]:
    """``latents.csv``'s rows of one saved evaluation's first episode (an eval-goal one):
    ``z``, ``subgoal``, ``xy`` ``[T, episodes, 2]``, one row per step."""
    z, g, xy = z[:, 0], subgoal[:, 0], xy[:, 0]
    return [
        {
            "task": run.task,
            "variant": run.variant,
            "method": run.method,
            "env_steps": env_steps,
            "seed": seed,
            "t": t,
            "z0": float(z[t, 0]),
            "z1": float(z[t, 1]),
            "g0": float(g[t, 0]),
            "g1": float(g[t, 1]),
            "x": float(xy[t, 0]),
            "y": float(xy[t, 1]),
        }
        for t in range(z.shape[0])
    ]


def _last_env_steps(run_dir: Path) -> int:
    path = run_dir / "metrics.csv"
    if not path.exists():
        return 0
    with open(path) as f:
        return max((int(float(r["env_steps"])) for r in csv.DictReader(f)), default=0)


def write_csv(path: Path, rows: list[dict]) -> None:
    columns = list(dict.fromkeys(k for row in rows for k in row))
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, columns)
        writer.writeheader()
        writer.writerows(rows)
    tmp.replace(path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.paper", description=__doc__.split("\n")[0]
    )
    parser.add_argument("experiment", choices=sorted(EXPERIMENTS))
    parser.add_argument("--steps", type=int, help="env steps per run (default: the paper's)")
    parser.add_argument("--seeds", type=int, default=10, help="seeds per run, vmapped (10)")
    parser.add_argument("--tasks", help="comma-separated tasks replacing the experiment's")
    parser.add_argument("--methods", help="comma-separated subset of the experiment's methods")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="extra config override for every run, e.g. num_envs=64",
    )
    parser.add_argument("--runs-dir", default="runs/paper")
    parser.add_argument("--out", default="results")
    parser.add_argument(
        "--time-limit",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="wall seconds for the whole experiment, compiles included (0: none): each run "
        "gets what is left (the trainer stops at its last evaluation that fits) and runs "
        "left when it is spent are skipped; calling again resumes them",
    )
    parser.add_argument("--dry-run", action="store_true", help="list the runs and exit")
    args = parser.parse_args(argv)
    if not (args.time_limit >= 0 and math.isfinite(args.time_limit)):
        parser.error(f"--time-limit must be >= 0 seconds (0: none), got {args.time_limit}")
    steps = EXPERIMENTS[args.experiment] if args.steps is None else args.steps
    if steps < 1 or args.seeds < 1:
        parser.error(f"--steps and --seeds must be >= 1, got {steps}, {args.seeds}")
    tasks = tuple(args.tasks.split(",")) if args.tasks else None
    if args.experiment == "transfer" and tasks and len(tasks) != 2:
        parser.error("transfer --tasks takes SOURCE,TARGET")
    methods = tuple(args.methods.split(",")) if args.methods else None
    try:
        from hlps_jax.config import set_overrides

        extra = set_overrides(args.set)
        runs = plan(args.experiment, tasks, methods)
    except ValueError as err:
        parser.error(str(err))
    if not runs:
        parser.error(f"no runs left: --methods {args.methods} is not among the experiment's")
    runs_dir = Path(args.runs_dir) / args.experiment
    out = Path(args.out) / args.experiment
    import envs

    configs = []
    for run in runs:
        try:
            cfg = make_config(run, steps, args.seeds, runs_dir, extra)
            cfg.validate(envs.names())
        except (ValueError, TypeError, AttributeError) as err:
            parser.error(f"run {run.name}: {err}")
        configs.append(cfg)
    for run in runs:
        print(
            f"{args.experiment}: {run.name}" + (f" (from {run.init_from})" if run.init_from else "")
        )
    if args.dry_run:
        return 0

    from experiments import benchlib
    from hlps_jax import train

    manifest_path = out / "manifest.json"
    before = json.loads(manifest_path.read_text()).get("runs", {}) if manifest_path.exists() else {}
    manifest = {
        "experiment": args.experiment,
        "steps": steps,
        "seeds": args.seeds,
        "environment": benchlib.environment(),  # device, versions, flags, commit, time
        "runs": {},
    }
    deadline = time.perf_counter() + args.time_limit if args.time_limit else None
    skipped, n = [], 0
    for run, cfg in zip(runs, configs, strict=True):
        t0 = time.perf_counter()
        if deadline is not None and deadline - t0 < 1.0:
            skipped.append(run.name)
            continue
        print(f"--- {run.name}: {steps} env steps x {args.seeds} seeds", flush=True)
        finished = _last_env_steps(runs_dir / run.name) >= steps
        limit = None if deadline is None else deadline - t0
        train.make_train(cfg)(run_dir=runs_dir / run.name, log=print, time_limit=limit)
        if finished and run.name in before:  # already complete: keep its first timing
            manifest["runs"][run.name] = before[run.name]
        else:
            manifest["runs"][run.name] = {"wall_s": round(time.perf_counter() - t0, 1)}
        n = collect(runs, runs_dir, out)  # after every run: partial results survive
        manifest_path.write_text(json.dumps(manifest, indent=2))
    if skipped:
        print(f"--time-limit {args.time_limit:g} s spent; not started: {', '.join(skipped)}")
    print(f"wrote {n} rows to {out / 'runs.csv'}; make figures draws them")
    return 0


if __name__ == "__main__":
    sys.exit(main())
