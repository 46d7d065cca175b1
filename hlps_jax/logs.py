"""Run outputs: ``metrics.csv`` (one row per seed per evaluation) and TensorBoard events."""

from __future__ import annotations

import csv
import math
import os
import time
from pathlib import Path

BASE_COLUMNS = (
    "env_steps",
    "seed",
    "success_eval_goal",
    "success_random_goal",
    "return_eval_goal",
    "return_random_goal",
    "train_return",
    "train_success",
)
TAIL_COLUMNS = ("updates", "env_steps_per_s", "wall_s")
# The flat agent's columns (an agent's own metrics sit between the two groups).
COLUMNS = (*BASE_COLUMNS, "critic_loss", "actor_loss", "alpha", "q", *TAIL_COLUMNS)


class RunLog:
    """Appends evaluation rows to ``metrics.csv`` and TensorBoard (``tb/``).

    When a run resumes from a checkpoint at ``resume_env_steps``, rows written after that
    checkpoint (by an interrupted process) are dropped first, so the CSV never repeats a step;
    the new TensorBoard file starts with a purge at ``resume_env_steps + 1``, so TensorBoard
    likewise hides the interrupted process's later points.
    """

    def __init__(
        self,
        run_dir: str | os.PathLike,
        resume_env_steps: int | None = None,
        columns: tuple[str, ...] = COLUMNS,
    ):
        self.columns = columns
        self.run_dir = Path(run_dir)
        self.csv_path = self.run_dir / "metrics.csv"
        if resume_env_steps is None or not self.csv_path.exists():
            with open(self.csv_path, "w", newline="") as f:
                csv.writer(f).writerow(columns)
        else:
            with open(self.csv_path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["env_steps"]) <= resume_env_steps]
            tmp = self.csv_path.with_suffix(".csv.tmp")
            with open(tmp, "w", newline="") as f:
                w = csv.DictWriter(f, columns, extrasaction="ignore")
                w.writeheader()
                w.writerows(rows)
            os.replace(tmp, self.csv_path)
        from tensorboardX import SummaryWriter

        purge = None if resume_env_steps is None else resume_env_steps + 1
        # tensorboardX names files by the second and opens them "wb": the suffix keeps a
        # writer opened within the same second (a quick resume) from truncating the last.
        self.tb = SummaryWriter(
            str(self.run_dir / "tb"), purge_step=purge, filename_suffix=f".{time.time_ns()}"
        )

    def write(self, rows: list[dict]) -> None:
        with open(self.csv_path, "a", newline="") as f:
            w = csv.DictWriter(f, self.columns, extrasaction="ignore")
            for row in rows:
                w.writerow({k: row.get(k, "") for k in self.columns})
        for row in rows:
            for k in self.columns[2:]:
                v = row.get(k)
                if isinstance(v, float | int) and math.isfinite(v):
                    self.tb.add_scalar(f"seed{row['seed']}/{k}", v, row["env_steps"])
        self.tb.flush()

    def close(self) -> None:
        self.tb.close()
