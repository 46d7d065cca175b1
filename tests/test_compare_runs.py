"""experiments.compare_runs on two synthetic run directories: means ± s.e., medians, the
derived loss / Q², steps merged within the tolerance, missing values, and bad input refused
with what is allowed."""

import csv
import json

import pytest

from experiments import compare_runs
from experiments.compare_runs import CompareError, parse_column, table


def write_run(path, rows, stats_rows=None):
    path.mkdir(parents=True)
    keys = sorted({k for r in rows for k in r})
    with open(path / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    if stats_rows is not None:
        (path / "latent_stats.json").write_text(json.dumps({"rows": stats_rows}))
    return path


def row(env_steps, seed, **values):
    return {"env_steps": env_steps, "seed": seed, **values}


@pytest.fixture
def runs(tmp_path):
    a = write_run(
        tmp_path / "a",
        [
            row(100, 0, success_random_goal=0.2, high_critic_loss=80, high_q=-10),
            row(100, 1, success_random_goal=0.6, high_critic_loss=120, high_q=-30),
            row(200, 0, success_random_goal=1.0, high_critic_loss="nan", high_q=-5),
        ],
        stats_rows=[
            {"env_steps": 100, "seed": s, "walk_fixed": w} for s, w in enumerate((1.0, 9.0, 2.0))
        ],
    )
    b = write_run(  # its first evaluation 1 % later than a's: the same row
        tmp_path / "b",
        [{"env_steps": 101, "seed": s, "success_random_goal": 0.5} for s in range(3)],
    )
    return {"a": compare_runs.load_run(a), "b": compare_runs.load_run(b)}


def test_cells_are_the_statistics_over_seeds_joined_by_run(runs):
    out = table(runs, ["success_random_goal", "median:walk_fixed", "high_loss_per_q2"])
    lines = out.splitlines()
    assert lines[0] == (
        "| env steps | success_random_goal: a / b | median:walk_fixed: a / b "
        "| high_loss_per_q2: a / b |"
    )
    # 100: a's mean 0.40 ± 0.20 (the sample std of 0.2, 0.6 is √0.08, over √2) and b's
    # 0.50 ± 0.00 share the row (101 within 2 %);
    # the median of 1, 9, 2 is 2 (the mean would be 4); loss / Q² = 100 / 20² = 0.25
    assert lines[2] == "| 100 | 0.40 ± 0.20 / 0.50 ± 0.00 | 2.00 / – | 0.250 / – |"
    # 200: one seed (no s.e.), the nan loss leaves no ratio, b has no row
    assert lines[3] == "| 200 | 1.00 / – | – / – | – / – |"
    # with no tolerance b's 101 is a row of its own
    assert len(table(runs, ["success_random_goal"], tolerance=0.0).splitlines()) == 5


def test_parse_column_defaults_and_refusals():
    assert parse_column("success_eval_goal") == ("mean±se", "success_eval_goal")
    assert parse_column("high_q") == ("mean", "high_q")
    assert parse_column("median:walk_fixed") == ("median", "walk_fixed")
    with pytest.raises(CompareError, match="statistic 'p90' unknown; allowed"):
        parse_column("p90:walk_fixed")
    with pytest.raises(CompareError, match="has no name"):
        parse_column("median:")


def test_bad_input_is_refused_with_what_is_allowed(runs, tmp_path, capsys):
    with pytest.raises(CompareError, match=r"columns \['nope'\] are in none of the runs; allowed"):
        table(runs, ["nope"])
    assert compare_runs.main([str(tmp_path / "missing")]) == 2
    assert "no metrics.csv; allowed: a run directory" in capsys.readouterr().err
    a = str(tmp_path / "a")
    assert compare_runs.main([f"x={a}", f"x={a}"]) == 2
    assert "label 'x' given twice" in capsys.readouterr().err
    assert compare_runs.main([a, "--tolerance", "1.5"]) == 2
    assert "--tolerance 1.5 must be in [0, 1)" in capsys.readouterr().err
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "metrics.csv").write_text("seed\n0\n")
    assert compare_runs.main([str(tmp_path / "broken")]) == 2
    assert "not a metrics table with env_steps" in capsys.readouterr().err
    (tmp_path / "broken" / "metrics.csv").write_text("env_steps,seed\ninf,0\n")
    assert compare_runs.main([str(tmp_path / "broken")]) == 2
    assert "not a metrics table with env_steps" in capsys.readouterr().err
    assert compare_runs.main([a, "--cols", "success_random_goal"]) == 0
    assert "| 100 | 0.40 ± 0.20 |" in capsys.readouterr().out
