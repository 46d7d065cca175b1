"""Every plot and table of the paper's experiments from their CSVs alone (``make figures``):
no training, no JAX. Reads ``results/<experiment>/runs.csv`` (and ``latents.csv``) written by
:mod:`experiments.paper` and writes next to them:

- ``curves.png``: success rate on the evaluation goal against env steps, one panel per
  (task, variant), one curve per method: the mean over seeds with a 95 % confidence band
  (mean ± t₀.₉₇₅ · s.e., Student's t with seeds − 1 degrees of freedom);
- ``table.md``: the final success (last evaluation of each run) as mean ± s.e. over seeds,
  with the paper's number beside it where the paper has one;
- ``latents.png`` (experiment ``latents``): trajectories in the learned 2-d latent space,
  coloured red → blue over time, subgoals as stars, with an x–y minimap, one column per
  training stage;

and ``results/README.md``: what has been run, at what budget, on which device, next to the
paper's numbers.

    python -m experiments.figures [--results results]
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np

METRIC = "success_eval_goal"
LABELS = {
    "hlps": "HLPS",
    "hlps_a": "HLPS-A",
    "hlps_b": "HLPS-B",
    "hess": "HESS",
    "lesson": "LESSON",
    "hrac": "HRAC",
    "hiro": "HIRO",
    "oracle": "Oracle",
    "td3": "TD3",
    "sac": "SAC",
}

# The paper's final success rates (mean, s.e.): Table 1 (10 M steps, σ = 0.1), Table 2 (the
# 7-DOF arms, 5 M, sparse) and Table 3 (5 M steps, deterministic), keyed by
# (experiment, task, variant, method).
_T1_METHODS = ("hlps", "hess", "lesson", "hrac")  # TD3: 0.00 ± 0.00 everywhere
_T1 = {  # per task: dense, sparse, dense with image, sparse with image; (mean, s.e.) pairs
    "antmaze": [
        (0.90, 0.04, 0.86, 0.01, 0.81, 0.04, 0.76, 0.06),
        (0.93, 0.05, 0.84, 0.01, 0.77, 0.10, 0.83, 0.06),
        (0.83, 0.06, 0.78, 0.05, 0.73, 0.05, 0.00, 0.00),
        (0.79, 0.07, 0.67, 0.12, 0.71, 0.05, 0.00, 0.00),
    ],
    "antpush": [
        (0.93, 0.01, 0.80, 0.04, 0.71, 0.02, 0.01, 0.00),
        (0.91, 0.01, 0.77, 0.05, 0.71, 0.02, 0.08, 0.03),
        (0.84, 0.05, 0.70, 0.03, 0.24, 0.01, 0.01, 0.01),
        (0.87, 0.03, 0.73, 0.06, 0.67, 0.03, 0.00, 0.00),
    ],
    "antfall": [
        (0.69, 0.03, 0.54, 0.01, 0.49, 0.03, 0.11, 0.09),
        (0.79, 0.01, 0.29, 0.05, 0.54, 0.02, 0.24, 0.07),
        (0.66, 0.01, 0.54, 0.07, 0.19, 0.02, 0.28, 0.10),
        (0.74, 0.04, 0.30, 0.02, 0.32, 0.01, 0.00, 0.00),
    ],
    "antfourrooms": [
        (0.93, 0.02, 0.80, 0.01, 0.76, 0.03, 0.65, 0.03),
        (0.89, 0.04, 0.82, 0.08, 0.77, 0.01, 0.76, 0.01),
        (0.61, 0.02, 0.42, 0.06, 0.34, 0.04, 0.00, 0.00),
        (0.57, 0.03, 0.42, 0.07, 0.21, 0.01, 0.00, 0.00),
    ],
}
_T3 = {
    "hlps": (0.96, 0.00, 0.93, 0.03, 0.90, 0.01, 0.74, 0.02),
    "hess": (0.91, 0.01, 0.85, 0.02, 0.80, 0.02, 0.56, 0.02),
    "lesson": (0.89, 0.06, 0.74, 0.15, 0.74, 0.02, 0.54, 0.03),
    "hrac": (0.90, 0.03, 0.83, 0.03, 0.01, 0.00, 0.45, 0.08),
    "hiro": (0.71, 0.02, 0.57, 0.05, 0.00, 0.00, 0.13, 0.07),
    "oracle": (0.64, 0.11, 0.56, 0.09, 0.70, 0.05, 0.28, 0.09),
    "td3": (0.00, 0.00, 0.00, 0.00, 0.01, 0.00, 0.00, 0.00),
}


def paper_numbers() -> dict:
    out = {}
    variants = ("dense", "sparse", "dense_image", "sparse_image")
    for task, rows in _T1.items():
        for variant, row in zip(variants, rows, strict=True):
            for i, method in enumerate(_T1_METHODS):
                out[("table1", task, variant, method)] = (row[2 * i], row[2 * i + 1])
            out[("table1", task, variant, "td3")] = (0.0, 0.0)
    for task, row in (("reacher7dof", (0.62, 0.03, 0.48, 0.13, 0.06, 0.04)),
                      ("pusher7dof", (0.54, 0.11, 0.21, 0.10, 0.01, 0.01))):  # fmt: skip
        for i, method in enumerate(("hlps", "hess", "lesson")):
            out[("table2", task, "sparse", method)] = (row[2 * i], row[2 * i + 1])
    for method, row in _T3.items():
        for i, task in enumerate(("antmaze", "antmaze_large", "antpush", "antfall")):
            out[("table3", task, "deterministic", method)] = (row[2 * i], row[2 * i + 1])
    return out


PAPER = paper_numbers()


def paper_experiment(name: str) -> str:
    """The paper experiment a results directory reports on: ``table3-gpu`` (a run of Table 3's
    setting made elsewhere, e.g. by one GPU command) compares with ``table3``; likewise a
    variant ``deterministic-upd64`` (one setting of ours) compares with ``deterministic``."""
    return name.split("-")[0]


# --- data --------------------------------------------------------------------------------
RUN_COLUMNS = ("task", "variant", "method", "seed", "env_steps", METRIC)
LATENT_COLUMNS = (
    "task",
    "variant",
    "method",
    "seed",
    "env_steps",
    "t",
    "z0",
    "z1",
    "g0",
    "g1",
    "x",
    "y",
)


def read_csv(path: Path, required=()) -> list[dict]:
    """The rows of ``path``; ``ValueError`` naming the file and what is wrong if a required
    column is missing or a seed/step/time entry is not a number."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        missing = [c for c in required if c not in (reader.fieldnames or ())]
    if missing:
        raise ValueError(
            f"{path}: missing column(s) {', '.join(missing)}; expected the columns that "
            f"experiments.paper writes ({', '.join(required)})"
        )
    for i, row in enumerate(rows, start=2):
        for col in ("seed", "env_steps", "t"):
            if col in required and not _is_number(row.get(col)):
                raise ValueError(f"{path}, line {i}: {col} {row.get(col)!r} is not a number")
    return rows


def _is_number(x) -> bool:
    try:
        float(x)
    except (TypeError, ValueError):
        return False
    return True


def to_float(x) -> float:
    """``float(x)``, or NaN for an empty or non-numeric CSV cell."""
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def curves_of(rows: list[dict], metric: str = METRIC) -> dict:
    """``{(task, variant): {method: (steps [T], values [seeds, T])}}`` from runs.csv rows
    (steps where not every seed has a value are dropped)."""
    table: dict = defaultdict(lambda: defaultdict(lambda: defaultdict(dict)))
    for r in rows:
        key = (r["task"], r["variant"])
        table[key][r["method"]][int(float(r["seed"]))][int(float(r["env_steps"]))] = to_float(
            r[metric]
        )
    out: dict = {}
    for key, methods in table.items():
        out[key] = {}
        for method, seeds in methods.items():
            steps = sorted(set.intersection(*(set(s) for s in seeds.values())))
            values = np.array([[seeds[s][t] for t in steps] for s in sorted(seeds)])
            out[key][method] = (np.array(steps), values)
    return out


def mean_ci(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(mean, s.e., 95 % half-width)`` over seeds (axis 0), each column over its finite
    values (a seed missing at a step is NaN there, and not counted); s.e. 0 for one seed."""
    n = np.sum(np.isfinite(values), axis=0)  # seeds per column
    with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN column is NaN
        mean = np.nanmean(values, axis=0)
        se = np.where(n > 1, np.nanstd(values, axis=0, ddof=1) / np.sqrt(np.maximum(n, 1)), 0.0)
    t = np.array([_t975(int(k) - 1) for k in np.ravel(n)]).reshape(np.shape(n))
    return mean, se, t * se


def _t975(dof: int) -> float:
    if dof < 1:
        return 0.0
    try:
        from scipy.stats import t

        return float(t.ppf(0.975, dof))
    except ImportError:  # normal approximation
        return 1.96


def steps_label(steps) -> str:
    """450048 → ``450k``, 5000000 → ``5M``, 2500000 → ``2.5M``, 800 → ``800``."""
    steps = int(steps)
    if steps >= 1_000_000:
        return f"{steps / 1e6:.3g}M"
    return f"{steps / 1e3:.0f}k" if steps >= 1000 else str(steps)


def final_table(rows: list[dict], experiment: str, commands: dict | None = None) -> str:
    """Markdown: rows (task, variant), columns methods, cells ``ours @ env steps (paper)``:
    the mean ± s.e. over seeds at the last env step all of a method's seeds reached (the
    paper's figure is at the end of its own, longer, runs). ``commands`` maps a run's
    ``(task, variant, method)`` to the number of device commands it took when more than
    one (a resumed run); its cell says so."""
    commands = commands or {}
    curves = curves_of(rows)
    methods = list(dict.fromkeys(r["method"] for r in rows))
    head = "| task | variant | " + " | ".join(LABELS.get(m, m) for m in methods) + " |"
    lines = [head, "|" + " --- |" * (len(methods) + 2)]
    for (task, variant), by_method in sorted(curves.items()):
        cells = []
        for m in methods:
            if m not in by_method:
                cells.append("–")
                continue
            steps, values = by_method[m]
            mean, se, _ = mean_ci(values[:, -1:])
            # Methods of a row may end at different steps: each cell names its own.
            cell = f"{mean[0]:.2f} ± {se[0]:.2f} @ {steps_label(steps[-1])}"
            if commands.get((task, variant, m), 1) > 1:
                cell += f" [{commands[(task, variant, m)]} commands]"
            paper = PAPER.get((paper_experiment(experiment), task, variant.split("-")[0], m))
            if paper:
                cell += f" ({paper[0]:.2f} ± {paper[1]:.2f})"
            cells.append(cell)
        lines.append(f"| {task} | {variant} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# --- plots -------------------------------------------------------------------------------
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_curves(rows: list[dict], title: str, path: Path, metric: str = METRIC):
    """Learning curves with 95 % bands; returns the figure (one ``Line2D`` per method and
    panel)."""
    plt = _pyplot()
    curves = curves_of(rows, metric)
    keys = sorted(curves)
    cols = min(4, len(keys))
    nrows = math.ceil(len(keys) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4 * cols, 3.2 * nrows), squeeze=False)
    for ax in axes.flat[len(keys) :]:
        ax.set_visible(False)
    for ax, key in zip(axes.flat, keys, strict=False):
        for method, (steps, values) in curves[key].items():
            mean, _, half = mean_ci(values)
            ax.plot(steps, mean, label=f"{LABELS.get(method, method)} ({values.shape[0]})")
            ax.fill_between(
                steps, np.clip(mean - half, 0, 1), np.clip(mean + half, 0, 1), alpha=0.2
            )
        ax.set_title(f"{key[0]} · {key[1]}", fontsize=9)
        ax.set_xlabel("env steps")
        ax.set_ylabel(metric.replace("_", " "))
        ax.set_ylim(-0.05, 1.05)
        ax.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return fig


def plot_latents(rows: list[dict], path: Path, max_stages: int = 4):
    """The latent-space figure of the first run in ``rows`` (its lowest seed): per training
    stage (columns, evenly picked among the saved evaluations; the first eval-goal episode of
    each), the latent trajectory coloured red → blue
    over time, subgoals as stars, and the x–y path as a minimap. Returns the figure."""
    plt = _pyplot()
    first = rows[0]
    run = (first["task"], first["variant"], first["method"])
    rows = [r for r in rows if (r["task"], r["variant"], r["method"]) == run]
    seed = min(int(float(r["seed"])) for r in rows)  # the lowest seed of that run
    rows = [r for r in rows if int(float(r["seed"])) == seed]
    stages = sorted({int(float(r["env_steps"])) for r in rows})
    if len(stages) > max_stages:
        stages = [stages[round(i)] for i in np.linspace(0, len(stages) - 1, max_stages)]
    fig, axes = plt.subplots(1, len(stages), figsize=(4 * len(stages), 4), squeeze=False)
    for ax, stage in zip(axes[0], stages, strict=True):
        pts = sorted(
            (r for r in rows if int(float(r["env_steps"])) == stage),
            key=lambda r: int(float(r["t"])),
        )
        z = np.array([[to_float(r["z0"]), to_float(r["z1"])] for r in pts])
        g = np.array([[to_float(r["g0"]), to_float(r["g1"])] for r in pts])
        xy = np.array([[to_float(r["x"]), to_float(r["y"])] for r in pts])
        colour = plt.cm.coolwarm_r(np.linspace(0, 1, len(z)))  # red (start) → blue (end)
        ax.scatter(z[:, 0], z[:, 1], c=colour, s=6)
        # above the x–y inset (an inset axes draws at zorder 5), which may cover a corner
        ax.scatter(*np.unique(g, axis=0).T, marker="*", s=90, c="gold", edgecolors="k", zorder=6)
        ax.set_title(f"{stage:,} env steps", fontsize=9)
        ax.set_xlabel("z₁")
        ax.set_ylabel("z₂")
        inset = ax.inset_axes([0.68, 0.68, 0.3, 0.3])
        inset.patch.set_alpha(0.6)  # the latent points behind it stay visible
        inset.scatter(xy[:, 0], xy[:, 1], c=colour, s=2)
        inset.set_xticks([])
        inset.set_yticks([])
        inset.set_title("x–y", fontsize=7)
    fig.suptitle(f"{LABELS.get(run[2], run[2])} latents · {run[0]} · {run[1]} · seed {seed}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return fig


# --- driver ------------------------------------------------------------------------------
def build(results: Path) -> list[Path]:
    """Rebuild every figure and table under ``results``; returns the files written."""
    written = []
    from experiments.collect_gpu import parse_key

    summary, commands, resumed = [], [], []
    for exp_dir in sorted(p for p in results.iterdir() if (p / "runs.csv").exists()):
        rows = read_csv(exp_dir / "runs.csv", RUN_COLUMNS)
        if not rows:
            continue
        experiment = exp_dir.name
        manifest = {}
        if (exp_dir / "manifest.json").exists():
            manifest = json.loads((exp_dir / "manifest.json").read_text())
        counts = {
            parse_key(name): 1 + len(run["resumed_from"])
            for name, run in manifest.get("runs", {}).items()
            if isinstance(run, dict) and run.get("resumed_from")
        }
        plot_curves(rows, experiment, exp_dir / "curves.png")
        (exp_dir / "table.md").write_text(final_table(rows, experiment, counts))
        written += [exp_dir / "curves.png", exp_dir / "table.md"]
        if (exp_dir / "latents.csv").exists():
            latents = read_csv(exp_dir / "latents.csv", LATENT_COLUMNS)
            plot_latents(latents, exp_dir / "latents.png")
            written.append(exp_dir / "latents.png")
        steps = max(int(float(r["env_steps"])) for r in rows)
        seeds = len({r["seed"] for r in rows})
        runs = len({(r["task"], r["variant"], r["method"]) for r in rows})
        env = manifest.get("environment", manifest)  # older manifests: flat keys
        device = env.get("device_kind", env.get("device", "?"))
        backend = env.get("platform", env.get("backend", "?"))
        date = str(env.get("timestamp", env.get("date", "?")))[:10]
        summary.append(
            f"| [{experiment}]({experiment}/table.md) | {runs} | {steps:,} | {seeds} | "
            f"{device} ({backend}) | {date} |"
        )
        # "command": one command for the whole experiment, or a per-run "command" in "runs"
        if manifest.get("command"):
            commands.append(f"- `{experiment}`: `{manifest['command']}`")
        for name, run in sorted(manifest.get("runs", {}).items()):
            if not (isinstance(run, dict) and run.get("command")):
                continue
            if run.get("resumed_from"):  # several commands: each, in order
                steps_of = [f"`{e['command']}` ({e['wall_s']} s)" for e in run["resumed_from"]]
                steps_of.append(f"`{run['command']}`")
                resumed.append(
                    f"- `{experiment}/{name}` ({run['wall_s']} s in all): "
                    + ", then ".join(steps_of)
                )
            else:
                commands.append(f"- `{experiment}/{name}`: `{run['command']}`")
    readme = results / "README.md"
    tail = README_TAIL
    if commands:
        tail += "\nRuns made by one command each (the exact command):\n\n" + "\n".join(commands)
        tail += "\n"
    if resumed:
        tail += (
            "\nRuns resumed across commands on one warm machine (`RESUME=1` continues the "
            "earlier command's checkpoint; marked `[K commands]` in the tables; not "
            "one-command results):\n\n" + "\n".join(resumed) + "\n"
        )
    readme.write_text(README_HEAD + "\n".join(summary) + "\n" + tail)
    written.append(readme)
    return written


README_HEAD = """# Results

Written by `make figures` (`experiments/figures.py`) from the CSVs that `experiments/paper.py`
collects; do not edit by hand. Each experiment's `table.md` puts our final success rate
(mean ± s.e. over seeds at the last evaluation all seeds reached, `@` its env step) next to the
paper's `(mean ± s.e.)` where the paper reports one, and `curves.png` shows the learning
curves with 95 % bands.

| experiment | runs | env steps per run | seeds | device | date |
| --- | ---: | ---: | ---: | --- | --- |
"""

README_TAIL = """
The paper's budgets are 10 M env steps (Table 1, the window sweep) and 5 M (Table 3, the noise
sweep, ablation, transfer), 10 seeds. A row with fewer steps is a smoke version: its numbers
show that the pipeline runs, not the paper's result. Reproduce with
`python -m experiments.paper EXPERIMENT --steps N --seeds S`, then `make figures`.
The runs dated before 2026-12-18 used SAC networks of three hidden layers of 256 (the default
then; now two, the paper's "three fully-connected layers" as the official code has them):
each run's `config.json` (under `raw/`, where kept) names its networks. In those runs the low
level of the x, y methods (Oracle, HIRO, HRAC) also took its goal absolute (now relative to
the torso, docs/methods.md), and HESS looked its counts up under the current φ.
"""


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.figures")
    parser.add_argument("--results", default="results")
    args = parser.parse_args(argv)
    results = Path(args.results)
    if not results.is_dir():
        parser.error(f"--results {results}: no such directory")
    try:
        written = build(results)
    except ValueError as err:
        print(f"python -m experiments.figures: error: {err}", file=sys.stderr)
        return 2
    for path in written:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
