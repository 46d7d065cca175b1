"""Compare collected runs evaluation by evaluation: one Markdown table, a row per env step,
each cell ``a / b / c`` over the runs, as the results READMEs write them by hand.

Reads each run directory's ``metrics.csv`` (one row per evaluation and seed, as
``hlps_jax.train`` and ``experiments.collect_gpu`` keep it) and, for the ``latent_stats``
columns, its ``latent_stats.json``. No JAX.

A column is a name with an optional statistic, ``name`` or ``stat:name``:

- ``success_*`` columns default to ``mean±se``: the mean over seeds ± its standard error
  (sample standard deviation / √n); any other column defaults to ``mean``;
- ``median:name`` is the median over seeds (the READMEs' ``walk_fixed``), ``mean:name``
  and ``mean±se:name`` force the others;
- ``high_loss_per_q2`` (derived) is the high level's critic loss over the square of its
  Q, both means over seeds: the loss of a TD regression scales with Q², and Q's size is the
  dense reward's discounted distance to the goal, so runs' raw losses compare how far their
  episodes stay from the goals, not how well the targets fit (docs/gpu-notes.md,
  thirty-first session); ``low_loss_per_q2`` likewise for the low level.

A run is ``path`` or ``label=path``; the label defaults to the directory's name. A run with
no row at some env step shows ``–`` there; steps within ``--tolerance`` of each other
(default 2 %: evaluations at 299 520 and 301 056 env steps) share a row, which shows each
run's earliest step in it.

Usage::

    R=results/table1-gpu/raw
    python -m experiments.compare_runs hiro=$R/antpush-dense-n1024-upd1024-cap2-hiro-hlps \\
        0f=$R/antpush-dense-n1024-upd1024-cap2-hlps \\
        --cols success_random_goal,high_critic_loss,high_loss_per_q2,first_walk
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from experiments.figures import mean_ci, steps_label, to_float

STATS = ("mean", "mean±se", "median")
DERIVED = {  # name: (numerator column, Q column)
    "high_loss_per_q2": ("high_critic_loss", "high_q"),
    "low_loss_per_q2": ("low_critic_loss", "low_q"),
}


class CompareError(ValueError):
    """Bad input: the message says what was wrong and what is allowed."""


def parse_column(text: str) -> tuple[str, str]:
    """``"median:walk_fixed"`` → ``("median", "walk_fixed")``; the default statistic for a
    bare name is ``mean±se`` for ``success_*`` and ``mean`` otherwise."""
    stat, _, name = text.rpartition(":")
    name = name.strip()
    if not name:
        raise CompareError(f"column {text!r} has no name; allowed: name or stat:name")
    if not stat:
        stat = "mean±se" if name.startswith("success_") else "mean"
    if stat not in STATS:
        raise CompareError(f"column {text!r}: statistic {stat!r} unknown; allowed: {STATS}")
    return stat, name


def _finite(values) -> np.ndarray:
    """The entries that are finite numbers (a metrics.csv cell may be empty or ``nan``)."""
    v = np.array([to_float(x) for x in values], float)
    return v[np.isfinite(v)]


def load_run(path: Path) -> dict[int, dict[str, list]]:
    """``{env_steps: {column: [value per seed]}}`` from ``metrics.csv`` and, where it
    exists, ``latent_stats.json`` (its rows joined on env steps)."""
    metrics = path / "metrics.csv"
    if not metrics.is_file():
        raise CompareError(f"{path}: no metrics.csv; allowed: a run directory holding one")
    by_step: dict[int, dict[str, list]] = {}
    try:
        with open(metrics, newline="") as f:
            for row in csv.DictReader(f):
                step = int(float(row["env_steps"]))
                cell = by_step.setdefault(step, {})
                for key, value in row.items():
                    cell.setdefault(key, []).append(value)
    except (KeyError, ValueError, TypeError, OverflowError, csv.Error) as err:
        raise CompareError(f"{metrics}: not a metrics table with env_steps ({err!r})") from err
    stats_file = path / "latent_stats.json"
    if stats_file.is_file():
        try:
            rows = json.loads(stats_file.read_text())["rows"]
            for row in rows:
                cell = by_step.setdefault(int(row["env_steps"]), {})
                for key, value in row.items():
                    if key not in ("env_steps", "seed"):
                        cell.setdefault(key, []).append(value)
        except (KeyError, ValueError, TypeError, OverflowError) as err:
            raise CompareError(f"{stats_file}: not latent_stats rows ({err!r})") from err
    if not by_step:
        raise CompareError(f"{metrics}: no evaluation rows")
    return by_step


def value(cell: dict[str, list], stat: str, name: str) -> str:
    """One run's entry at one env step, formatted; ``–`` where the run has no such value."""
    if name in DERIVED:
        loss, q = (_finite(cell.get(c, ())) for c in DERIVED[name])
        if loss.size == 0 or q.size == 0 or q.mean() == 0:
            return "–"
        return f"{loss.mean() / q.mean() ** 2:.3f}"
    v = _finite(cell.get(name, ()))
    if v.size == 0:
        return "–"
    if stat == "median":
        return _fmt(float(np.median(v)))
    mean, se, _ = mean_ci(v[:, None])
    if stat == "mean±se" and v.size > 1:
        return f"{mean[0]:.2f} ± {se[0]:.2f}"
    return _fmt(float(mean[0]))


def _fmt(x: float) -> str:
    return f"{x:.2f}" if abs(x) < 100 else f"{x:.0f}"


def merged_steps(runs: list[dict[int, dict]], tolerance: float) -> list[list[int | None]]:
    """Rows of the table: for each group of env steps within ``tolerance`` (relative) of the
    group's first, the step each run has in it (``None`` where it has none)."""
    groups: list[int] = []
    for step in sorted({s for run in runs for s in run}):
        if not groups or step > groups[-1] * (1 + tolerance):
            groups.append(step)
    rows = []
    for g in groups:
        row = []
        for run in runs:
            near = [s for s in run if g <= s <= g * (1 + tolerance)]
            row.append(min(near) if near else None)
        rows.append(row)
    return rows


def table(runs: dict[str, dict[int, dict]], columns: list[str], tolerance: float = 0.02) -> str:
    """The Markdown table: a row per env step (``figures.steps_label``: 301k, 5M), a column
    per entry of ``columns``, each cell the runs' values joined by `` / `` in run order."""
    parsed = [parse_column(c) for c in columns]
    known = {k for run in runs.values() for cell in run.values() for k in cell} | set(DERIVED)
    unknown = [name for _, name in parsed if name not in known]
    if unknown:
        raise CompareError(
            f"columns {unknown} are in none of the runs; allowed: {sorted(known - {'seed'})}"
        )
    labels = list(runs)
    head = " / ".join(labels)
    lines = [
        "| env steps | " + " | ".join(f"{c}: {head}" for c in columns) + " |",
        "| ---: |" + " --- |" * len(columns),
    ]
    for steps in merged_steps(list(runs.values()), tolerance):
        first = next(s for s in steps if s is not None)
        cells = []
        for stat, name in parsed:
            entries = [
                "–" if s is None else value(run[s], stat, name)
                for s, run in zip(steps, runs.values(), strict=True)
            ]
            cells.append(" / ".join(entries))
        lines.append(f"| {steps_label(first)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", help="run directories, each path or label=path")
    parser.add_argument(
        "--cols",
        default="success_eval_goal,success_random_goal",
        help="comma-separated columns, each name or stat:name (stat: mean, mean±se, median)",
    )
    parser.add_argument(
        "--tolerance", type=float, default=0.02, help="relative env-step gap that shares a row"
    )
    args = parser.parse_args(argv)
    try:
        if not 0 <= args.tolerance < 1:
            raise CompareError(f"--tolerance {args.tolerance} must be in [0, 1)")
        runs: dict[str, dict] = {}
        for spec in args.runs:
            label, sep, path = spec.partition("=")
            if not sep:
                label, path = Path(spec).name, spec
            if label in runs:
                raise CompareError(f"label {label!r} given twice; allowed: one label per run")
            runs[label] = load_run(Path(path))
        columns = [c.strip() for c in args.cols.split(",") if c.strip()]
        if not columns:
            raise CompareError("--cols is empty; allowed: one or more column names")
        print(table(runs, columns, args.tolerance))
    except (CompareError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
