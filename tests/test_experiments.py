"""experiments.paper (the run grids, collection, the command line) and experiments.figures
(curves, tables, the latent figure and results/README.md) on synthetic CSVs."""

import csv
import json
import platform
from pathlib import Path

import numpy as np
import pytest

from experiments import figures, latent_scale, paper


def test_run_grids_match_the_paper():
    t1 = paper.plan("table1")
    assert {r.task for r in t1} == {"antmaze", "antpush", "antfall", "antfourrooms"}
    assert {r.method for r in t1} == {"hlps", "hess", "lesson", "hrac", "td3"}
    # 4 tasks x 4 variants x 5 methods (HRAC too on the image variants, as in the paper).
    assert len(t1) == 4 * 4 * 5
    assert len([r for r in t1 if r.method == "hrac" and r.overrides["env"]["image"]]) == 4 * 2
    assert all(r.overrides["env"]["xy_noise"] == 0.1 for r in t1)
    t3 = paper.plan("table3")
    assert len(t3) == 4 * 7 and {"hiro", "oracle"} <= {r.method for r in t3}
    assert all(r.overrides["env"]["xy_noise"] == 0.0 for r in t3)
    noise = paper.plan("noise")
    assert sorted({r.overrides["env"]["xy_noise"] for r in noise}) == [0.0, 0.1, 0.15]
    t2 = paper.plan("table2")
    assert [(r.task, r.method) for r in t2][:3] == [
        ("reacher7dof", m) for m in ("hlps", "hess", "lesson")
    ]
    assert len(t2) == 6 and all(r.overrides["env"]["reward"] == "sparse" for r in t2)
    window = paper.plan("window")
    assert [r.overrides["hlps"]["window"] for r in window] == [3, 5, 10]
    assert {r.method for r in paper.plan("ablation")} == {"hlps", "hlps_a", "hlps_b"}
    transfer = paper.plan("transfer")
    targets = [r for r in transfer if r.init_from]
    assert [(r.task, r.init_from) for r in targets] == [
        ("antpush", "antfall-source-hlps"),
        ("antpush", "antfall-source_image-hlps"),
    ]
    # Sources come before the runs that start from them.
    names = [r.name for r in transfer]
    assert all(names.index(r.init_from) < names.index(r.name) for r in targets)
    assert [r.method for r in paper.plan("table3", tasks=("pointmaze",), methods=("hiro",))] == [
        "hiro"
    ]


def test_command_line_lists_runs_and_rejects_bad_input(capsys):
    assert paper.main(["ablation", "--tasks", "pointmaze", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert out.count("ablation: pointmaze-stochastic-") == 3
    for argv, msg in [
        (["table3", "--methods", "ppo", "--dry-run"], "no runs left"),
        (["table3", "--steps", "0", "--dry-run"], "must be >= 1"),
        (["ablation", "--set", "hlps.kk=3", "--dry-run"], "kk"),
        (["transfer", "--tasks", "antfall", "--dry-run"], "SOURCE,TARGET"),
        (["ablation", "--tasks", "antmase", "--dry-run"], "antmase"),
        (["ablation", "--time-limit", "-1", "--dry-run"], "--time-limit must be >= 0"),
        (["ablation", "--time-limit", "nan", "--dry-run"], "--time-limit must be >= 0"),
    ]:
        with pytest.raises(SystemExit) as err:
            paper.main(argv)
        assert err.value.code == 2
        assert msg in capsys.readouterr().err


def test_time_limit_is_shared_by_the_runs_and_skips_the_rest(monkeypatch, tmp_path, capsys):
    """Each run gets what is left of --time-limit; runs past it are skipped, and what ran is
    collected (a device command's timeout used to kill the run before any collection)."""
    from hlps_jax import train

    clock = {"now": 0.0}
    limits = []

    def fake_make_train(cfg):
        def run(run_dir, log, time_limit=None):
            limits.append(time_limit)
            clock["now"] += 70.0  # each run takes 70 s of the budget
            return None, []

        return run

    monkeypatch.setattr(train, "make_train", fake_make_train)
    monkeypatch.setattr(paper.time, "perf_counter", lambda: clock["now"])
    argv = ["ablation", "--tasks", "pointmaze", "--steps", "100", "--seeds", "1"]
    argv += ["--runs-dir", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]
    assert paper.main([*argv, "--time-limit", "100"]) == 0
    assert limits == [100.0, 30.0]  # the third of the ablation's three runs never starts
    out = capsys.readouterr().out
    assert "--time-limit 100 s spent; not started: pointmaze-stochastic-hlps_b" in out
    limits.clear()
    assert paper.main(argv) == 0  # no limit: every run, unbounded
    assert limits == [None, None, None]


def test_bench_compile_names_bad_phases_and_tasks_without_rk4(capsys):
    from experiments import bench_compile

    for argv, msg in [
        (["--phases", "cache,foo"], "allowed a comma list of cache, short, rk4, flags"),
        (["--task", "point", "--phases", "rk4"], "point has no rk4_unroll; allowed: antmaze"),
        (["--task", "pointmaze", "--only-rk4"], "pointmaze has no rk4_unroll"),
    ]:
        with pytest.raises(SystemExit) as err:
            bench_compile.main(argv)
        assert err.value.code == 2
        assert msg in capsys.readouterr().err


def test_bench_compile_flags_phase_checks_its_sets(capsys, monkeypatch, tmp_path):
    """Bad sets exit 2 naming what is allowed, before any trainer starts or a JSON is written."""
    from experiments import bench_compile

    def no_trainer(*args, **kwargs):
        raise AssertionError("a trainer started for a refused command")

    monkeypatch.setattr(bench_compile, "train_once", no_trainer)
    for sets, msg in [
        ("default", "two or more ';'-separated entries"),
        ("default;", "two or more ';'-separated entries"),
        ("default;xla_gpu_autotune_level=0", "words that start with --xla_"),
    ]:
        argv = ["--phases", "flags", f"--xla-flag-sets={sets}", "--out", str(tmp_path)]
        with pytest.raises(SystemExit) as err:
            bench_compile.main(argv)
        assert err.value.code == 2
        assert msg in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
    assert bench_compile.parse_flag_sets(" default ; --xla_a=1 --xla_b=2") == [
        "default",
        "--xla_a=1 --xla_b=2",
    ]


def test_bench_compile_learning_starts_fit_hlps_at_large_n():
    """The trainer refuses HLPS learning starts below one triplet window (53 x N): the
    default 5 000 stays where it fits, 60 x N (the GPU preset) where it does not."""
    import argparse

    from experiments import bench_compile

    def starts(n, given=None, task="antmaze", agent="hlps"):
        ns = argparse.Namespace(task=task, agent=agent, num_envs=n, learning_starts=given)
        return bench_compile.learning_starts(ns)

    assert starts(16) is None and starts(94) is None  # 53 x 94 = 4 982 <= 5 000
    assert starts(95) == 60 * 95 and starts(1024) == 61_440
    assert starts(1024, given=0) == 0
    assert starts(1024, agent="sac") is None  # no triplet window to fill
    # antfourrooms' preset starts at 10 000 env steps: enough up to N 188
    assert starts(188, task="antfourrooms") is None and starts(189, task="antfourrooms") == 60 * 189


def test_bench_compile_flag_rows_are_ratios_to_the_first_set(monkeypatch, tmp_path):
    """Each set runs in its own process with its own XLA_FLAGS ('default': unchanged) and
    its own empty cache; ratios are to the first set (not the previous one); a set whose
    trainer fails gives an error row and the next set still runs; each row is handed on."""
    import argparse

    from experiments import bench_compile

    calls, seen = [], []
    results = {None: (100.0, 1000.0), "--xla_a=1": (60.0, 900.0), "--xla_c=1": (50.0, 1200.0)}

    def fake_train_once(args, cache, runs_dir, name, xla_flags=None):
        calls.append((cache.name, xla_flags))
        if xla_flags == "--xla_b=1":
            raise RuntimeError("trainer failed (1): bad flag")
        compile_s, rate = results[xla_flags]
        rows = [{"env_steps_per_s": str(rate + d), "success_eval_goal": "0.5"} for d in (-10, 10)]
        return {"compile_s": compile_s, "wall_s": compile_s + 20.0, "metrics": rows}

    monkeypatch.setattr(bench_compile, "train_once", fake_train_once)
    args = argparse.Namespace(xla_flag_sets="default;--xla_a=1;--xla_b=1;--xla_c=1")
    rows = bench_compile.flag_set_rows(args, tmp_path, on_row=lambda r: seen.append(len(r)))
    assert calls == [
        ("cache-flags0", None),
        ("cache-flags1", "--xla_a=1"),
        ("cache-flags2", "--xla_b=1"),
        ("cache-flags3", "--xla_c=1"),
    ]
    assert seen == [1, 2, 3, 4]
    assert rows[0]["env_steps_per_s"] == 1000.0 and "compile_ratio" not in rows[0]
    assert rows[1]["compile_ratio"] == pytest.approx(0.6)
    assert rows[1]["wall_ratio"] == pytest.approx(80.0 / 120.0)
    assert rows[1]["steps_ratio"] == pytest.approx(0.9)
    assert "bad flag" in rows[2]["error"] and "compile_s" not in rows[2]
    assert rows[3]["compile_ratio"] == pytest.approx(0.5)  # to the first, not to 60 s
    assert rows[3]["steps_ratio"] == pytest.approx(1.2)
    assert rows[1]["success_eval_goal"] == [0.5, 0.5]


def test_bench_eval_rows_and_bad_input(capsys, tmp_path):
    """bench_eval: G = 1 and each G of --groups in one run, the first snapshot of a group
    evaluated as G = 1 evaluates it (same key, same episodes); bad --groups, --seeds,
    --repeats exit 2 naming them, before anything runs."""
    import jax

    from experiments import bench_eval

    rows, setup = bench_eval.run("pointmaze", "hlps", 1, 2, [2], 1)
    assert [r["group"] for r in rows] == [1, 2]
    assert rows[0]["per_snapshot_ratio"] == 1.0
    assert rows[1]["per_snapshot_s"] == pytest.approx(rows[1]["median_s"] / 2)
    assert rows[1]["episodes_per_call"] == 2 * rows[0]["episodes_per_call"] == 2 * 1 * 2 * 2
    # (the untrained agent reaches no goal: the returns tell the episodes apart)
    assert rows[0]["return_random_goal"] == rows[1]["return_random_goal"] < 0
    assert setup["episode_length"] == 100 and setup["eval_episodes"] == 2
    for argv, msg in [
        (["--groups", "1,4"], "--groups '1,4': allowed a comma list of integers >= 2"),
        (["--groups", "x"], "allowed a comma list"),
        (["--seeds", "0", "--repeats", "0"], "--seeds, --repeats: must be >= 1"),
    ]:
        with pytest.raises(SystemExit) as err:
            bench_eval.main(["--out", str(tmp_path), *argv])
        assert err.value.code == 2
        assert msg in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
    assert jax.config.jax_enable_compilation_cache  # refused before switching it off


def test_bench_hlps_rejects_bad_rows_before_timing_any(capsys, tmp_path):
    """A bad --variant or --methods exits 2 naming it, before a row runs or a JSON is written
    (the checks used to come after the per-N rows), and before it switches the process's
    compilation cache off."""
    import jax

    from experiments import bench_hlps

    for argv, msg in [
        (["--variant", "hlps.drift_samples=-1"], "hlps.drift_samples must be >= 0"),
        (["--variant", "hlps.nosuch=1"], "nosuch"),
        (["--variant", "hlps.k=10,num_envs=4"], "num_envs set by the benchmark itself"),
        (["--methods", "ppo"], "--methods ppo: allowed"),
        (["--seeds-envs", "0", "--batch", "0"], "--seeds-envs, --batch: must be >= 1"),
        (["--envs", "4,0"], "--envs: must be >= 1"),
    ]:
        with pytest.raises(SystemExit) as err:
            bench_hlps.main(["--task", "pointmaze", "--out", str(tmp_path), *argv])
        assert err.value.code == 2
        assert msg in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
    assert jax.config.jax_enable_compilation_cache  # the run's shared cache is still on


def test_bench_hlps_vmapped_ceiling_runs_independent_agents():
    """The S-seed ceiling of bench-hlps's seed row: every update is vmap(sac.update) over S
    agents, each with a batch of its own, so one call returns [updates, S] finite critic
    losses that differ between seeds, and the state and the batches carry a leading seed
    axis."""
    import jax

    from experiments import bench_hlps

    p = bench_hlps.prepare_ceiling(5, 2, 8, updates=3, seeds=2, hidden=(8,))
    _, losses = p["compiled"](*p["args"])
    losses = np.asarray(losses)
    assert losses.shape == (3, 2) and np.isfinite(losses).all()
    assert not np.allclose(losses[:, 0], losses[:, 1])
    assert jax.tree.leaves(p["args"][0])[0].shape[0] == 2
    obs = np.asarray(p["data"].obs)
    assert obs.shape == (2, 8, 5) and not np.allclose(obs[0], obs[1])  # a batch per seed
    assert bench_hlps.time_ceiling(p)["updates_per_s"] > 0


def test_bench_hlps_ceiling_columns(monkeypatch):
    """ceiling_fields: env steps/s = updates/s × the env steps one update serves (S·N/U),
    the fraction of it, and the sequential ceiling + env."""
    from experiments import bench_hlps

    monkeypatch.setattr(bench_hlps, "time_ceiling", lambda p: {"updates_per_s": 400.0})
    monkeypatch.setattr(bench_hlps, "time_env", lambda p: {"sps": 3000.0})
    seeds, n, u = 10, 256, 256
    row = bench_hlps.ceiling_fields({"ceiling": None, "env": None}, seeds * n / u, 1000.0)
    assert row["ceiling_sps"] == 4000.0 and row["of_ceiling"] == 0.25
    assert row["sac_update_ms"] == 2.5 and row["env_sps"] == 3000.0
    np.testing.assert_allclose(row["ceiling_with_env_sps"], 1 / (1 / 4000 + 1 / 3000))
    np.testing.assert_allclose(row["of_ceiling_with_env"], 1000 / row["ceiling_with_env_sps"])


def synthetic_rows(experiment="table3", tasks=("antmaze", "antpush"), seeds=3, points=5):
    rng = np.random.default_rng(0)
    rows = []
    methods = ("hlps", "hess", "td3")
    for task in tasks:
        for mi, method in enumerate(methods):
            for seed in range(seeds):
                for i in range(points):
                    value = min(1.0, (i / points) * (1 - mi / 3) + 0.05 * rng.random())
                    rows.append(
                        {
                            "experiment": experiment,
                            "task": task,
                            "variant": "deterministic",
                            "method": method,
                            "env_steps": (i + 1) * 1000,
                            "seed": seed,
                            "success_eval_goal": value,
                        }
                    )
    return rows


def test_curves_have_one_line_per_method_and_panel(tmp_path):
    rows = synthetic_rows()
    fig = figures.plot_curves(rows, "table3", tmp_path / "curves.png")
    visible = [ax for ax in fig.axes if ax.get_visible() and ax.lines]
    assert len(visible) == 2 and all(len(ax.lines) == 3 for ax in visible)
    assert (tmp_path / "curves.png").stat().st_size > 10_000
    # The band is mean ± t·s.e. over seeds.
    steps, values = figures.curves_of(rows)[("antmaze", "deterministic")]["hlps"]
    mean, se, half = figures.mean_ci(values)
    np.testing.assert_allclose(mean, values.mean(0))
    np.testing.assert_allclose(se, values.std(0, ddof=1) / np.sqrt(3))
    np.testing.assert_allclose(half, 4.302652729911275 * se, rtol=1e-6)  # t(0.975, 2)
    assert list(steps) == [1000, 2000, 3000, 4000, 5000]


def test_final_table_puts_the_paper_next_to_ours():
    rows = synthetic_rows()
    table = figures.final_table(rows, "table3")
    lines = table.strip().splitlines()
    assert lines[0] == "| task | variant | HLPS | HESS | TD3 |"
    antmaze = next(line for line in lines if line.startswith("| antmaze |"))
    final = [r["success_eval_goal"] for r in rows if r["task"] == "antmaze"
             and r["method"] == "hlps" and r["env_steps"] == 5000]  # fmt: skip
    assert (
        f"{np.mean(final):.2f} ± {np.std(final, ddof=1) / np.sqrt(3):.2f} @ 5k (0.96 ± 0.00)"
        in antmaze
    )
    # A results directory named after a paper experiment (``table3-gpu``) compares with it.
    assert figures.final_table(rows, "table3-gpu") == table
    suffixed = [{**r, "variant": r["variant"] + "-upd64"} for r in rows]
    assert "(0.96 ± 0.00)" in figures.final_table(suffixed, "table3-gpu")
    assert "(0.96" not in figures.final_table(rows, "noise")


def test_mean_ci_counts_only_the_seeds_with_a_value():
    values = np.array([[1.0, 2.0, np.nan], [3.0, np.nan, np.nan], [5.0, 6.0, 4.0]])
    mean, se, half = figures.mean_ci(values)
    np.testing.assert_allclose(mean, [3.0, 4.0, 4.0])
    np.testing.assert_allclose(se, [2.0 / np.sqrt(3), np.sqrt(8.0) / np.sqrt(2), 0.0])
    from scipy.stats import t

    np.testing.assert_allclose(half, [t.ppf(0.975, 2) * se[0], t.ppf(0.975, 1) * se[1], 0.0])


def test_latent_figure_and_results_readme_from_csvs_alone(tmp_path):
    results = tmp_path / "results"
    exp = results / "latents"
    exp.mkdir(parents=True)
    paper.write_csv(exp / "runs.csv", synthetic_rows("latents", tasks=("antmaze",)))
    latents = []
    for stage in (1000, 2000, 3000, 4000, 5000, 6000):
        for t in range(20):
            latents.append({"task": "antmaze", "variant": "stochastic", "method": "hlps",
                            "env_steps": stage, "seed": 0, "t": t, "z0": t, "z1": -t,
                            "g0": t // 10, "g1": 0, "x": t * 0.1, "y": 0})  # fmt: skip
    paper.write_csv(exp / "latents.csv", latents)
    env = {"device_kind": "cpu", "platform": "cpu", "timestamp": "2026-12-13T22:00:00+00:00"}
    (exp / "manifest.json").write_text(json.dumps({"environment": env, "command": "make x"}))
    written = figures.build(results)
    assert exp / "latents.png" in written and (exp / "latents.png").stat().st_size > 10_000
    fig = figures.plot_latents(figures.read_csv(exp / "latents.csv"), tmp_path / "l.png")
    assert len([ax for ax in fig.axes if ax.get_title().endswith("env steps")]) == 4  # stages
    other = dict(latents[0], method="hess", seed=0)  # another run, with a seed hlps lacks
    hlps_seed1 = [dict(r, seed=1) for r in latents]
    fig = figures.plot_latents([*hlps_seed1, other], tmp_path / "l2.png")
    assert len([ax for ax in fig.axes if ax.get_title().endswith("env steps")]) == 4
    readme = (results / "README.md").read_text()
    assert "| [latents](latents/table.md) | 3 | 5,000 | 3 | cpu (cpu) | 2026-12-13 |" in readme
    assert "- `latents`: `make x`" in readme  # a manifest's command is listed


def test_collect_concatenates_metrics_and_latents(tmp_path):
    run = paper.plan("latents", tasks=("pointmaze",))[0]
    run_dir = tmp_path / "runs" / run.name
    (run_dir / "latents").mkdir(parents=True)
    with open(run_dir / "metrics.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["env_steps", "seed", "success_eval_goal"])
        w.writerows([[100, 0, 0.5], [200, 0, 0.75]])
    z = np.arange(12, dtype=np.float32).reshape(3, 2, 2)  # [T, episodes, d]
    np.savez(run_dir / "latents" / "step000000200_seed0.npz", z=z, subgoal=z + 1, xy=z - 1)
    np.savez(run_dir / "latents" / "step000000300_seed0.tmp.npz", z=z)  # a killed write's
    n = paper.collect([run], tmp_path / "runs", tmp_path / "out")
    assert n == 2
    rows = figures.read_csv(tmp_path / "out" / "runs.csv")
    assert rows[1]["method"] == "hlps" and rows[1]["success_eval_goal"] == "0.75"
    assert rows[1]["experiment"] == "latents" and rows[1]["variant"] == "stochastic"
    lat = figures.read_csv(tmp_path / "out" / "latents.csv")
    assert len(lat) == 3 and lat[2]["z0"] == "8.0" and lat[2]["g1"] == "10.0"


def test_figures_reject_broken_csvs_with_a_clear_error(tmp_path, capsys):
    exp = tmp_path / "table3"
    exp.mkdir()
    (exp / "runs.csv").write_text("task,variant,method,seed\nantmaze,d,hlps,0\n")
    assert figures.main(["--results", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "runs.csv: missing column(s) env_steps, success_eval_goal" in err
    cols = ",".join(figures.RUN_COLUMNS)
    (exp / "runs.csv").write_text(f"{cols}\nantmaze,d,hlps,zero,100,0.5\n")
    assert figures.main(["--results", str(tmp_path)]) == 2
    assert "line 2: seed 'zero' is not a number" in capsys.readouterr().err


def test_compilation_cache_for_training_only_never_for_benchmarks():
    """make's training targets pass XLA's persistent cache (JAX_COMPILATION_CACHE_DIR); the
    benchmarks, which report compile times, switch it off themselves."""
    import subprocess

    import jax

    from experiments import benchlib

    root = Path(__file__).resolve().parent.parent

    def dry(*target):
        out = subprocess.run(["make", "-n", *target], cwd=root, capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        return out.stdout

    assert "JAX_COMPILATION_CACHE_DIR=" in dry("train")
    assert "JAX_COMPILATION_CACHE_DIR=" in dry("paper")
    assert "JAX_COMPILATION_CACHE_DIR=" not in dry("train", "JAX_CACHE=")
    assert "JAX_COMPILATION_CACHE_DIR=" not in dry("bench-train") + dry("test")
    before = jax.config.jax_enable_compilation_cache
    try:
        benchlib.no_compilation_cache()
        assert jax.config.jax_enable_compilation_cache is False
        assert benchlib.environment()["flags"]["compilation_cache"] is False
    finally:
        jax.config.update("jax_enable_compilation_cache", before)


def test_cpu_model_reads_the_model_name_and_falls_back(tmp_path):
    from experiments import benchlib

    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: X\nmodel name\t: Test CPU 9000\n")
    assert benchlib.cpu_model(str(info)) == "Test CPU 9000"
    # No cpuinfo file: platform.processor(), or "unknown" where that is empty.
    assert benchlib.cpu_model(str(tmp_path / "none")) == (platform.processor() or "unknown")
    no_name = tmp_path / "no_name"
    no_name.write_text("processor\t: 0\nmodel name\t:   \n")
    assert benchlib.cpu_model(str(no_name)) == (platform.processor() or "unknown")
    assert benchlib.environment()["cpu_model"]


def test_bench_devices_refuses_device_counts_it_cannot_run(capsys):
    from experiments import bench_devices

    with pytest.raises(SystemExit) as err:
        bench_devices.main(["--devices", "1,4096"])
    assert err.value.code == 2
    message = capsys.readouterr().err
    assert "--devices 4096:" in message and "device(s) here; allowed 1.." in message
    with pytest.raises(SystemExit) as err:
        bench_devices.main(["--devices", "2,x"])
    assert err.value.code == 2 and "allowed a comma list of integers" in capsys.readouterr().err


def test_check_block_contacts_reports_both_scenes_and_refuses_unknown_options(tmp_path, capsys):
    """``check_block_contacts --no-mjx``: the C engine's four scenes for an option, in the
    JSON and the table (the stiff tips-only contact: the pressed torso outside the goal's
    radius, the pushed block farther than the original's); an unknown option exits 2."""
    import json

    from experiments import check_block_contacts

    check_block_contacts.main(["--options", "stiff_tips", "--no-mjx", "--out", str(tmp_path)])
    rows = json.loads((tmp_path / "block_contacts-cpu-c-engine.json").read_text())["rows"]
    got = {(r["scene"], r["force_n"]): r["c_engine"] for r in rows}
    assert set(got) == set(check_block_contacts.SCENES)
    assert got[("press", 10.0)] == pytest.approx(5.85, abs=0.02)  # outside: success from 6.5
    assert got[("push", 5.0)] == pytest.approx(1.78, abs=0.05)
    assert "stiff_tips" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        check_block_contacts.main(["--options", "legs"])
    assert exc.value.code == 2
    assert "allowed: block_legs, all, torso_feet" in capsys.readouterr().err


def test_static_block_variant_keeps_geoms_and_drops_the_block_dofs():
    """bench_contacts' ``static_block`` diagnostic: the plain ant's DOFs, every geom kept."""
    import envs
    from experiments import bench_contacts

    env = envs.make("antpush", dof_padding="none")  # "auto" pads on GPUs
    static = bench_contacts.static_block_model(env.xml)
    assert (env.mj_model.nv, static.nv) == (16, 14)
    assert static.ngeom == env.mj_model.ngeom
    assert static.body("block0").weldid == 0  # welded to the world: a static box
    with pytest.raises(ValueError, match="no movable block"):
        bench_contacts.static_block_model(envs.make("antmaze").xml)


def test_nested_slides_variant_moves_the_block_as_the_task_does(capsys):
    """bench_contacts' ``nested_slides`` diagnostic: same nq/nv, one more body, and in
    MuJoCo's C engine the same trajectory as the task (the outer body's 1e-9 mass aside)."""
    import mujoco
    import numpy as np

    import envs
    from experiments import bench_contacts

    env = envs.make("antpush")
    nested = bench_contacts.nested_slides_model(env.xml)
    m = env.mj_model
    assert (nested.nq, nested.nv, nested.nbody) == (m.nq, m.nv, m.nbody + 1)
    assert nested.body("block0").parentid == nested.body("block0_x").id
    ours, theirs = mujoco.MjData(m), mujoco.MjData(nested)
    rng = np.random.default_rng(0)
    for d in (ours, theirs):
        d.qvel[-2:] = (1.0, 0.5)  # the block slides
    for _ in range(100):
        ours.ctrl[:] = theirs.ctrl[:] = rng.uniform(-1, 1, m.nu)
        mujoco.mj_step(m, ours)
        mujoco.mj_step(nested, theirs)
    assert abs(ours.qpos[-2]) > 0.01  # it moved
    np.testing.assert_allclose(theirs.qpos, ours.qpos, atol=1e-4)
    with pytest.raises(ValueError, match="no block sliding"):
        bench_contacts.nested_slides_model(envs.make("antmaze").xml)

    with pytest.raises(SystemExit) as err:  # the CLI names it before compiling anything
        bench_contacts.main(["--tasks", "antfall", "--variants", "full,nested_slides"])
    assert err.value.code == 2
    assert "--tasks antfall --variants nested_slides: nested_slides: the task has no block" in (
        capsys.readouterr().err
    )
    with pytest.raises(SystemExit):  # a named block option on the U-maze: refused
        bench_contacts.main(["--tasks", "antmaze", "--variants", "stiff_tips"])
    assert "--tasks antmaze --variants stiff_tips: block_impedance" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # the default list skips them (--envs 0 stops it there)
        bench_contacts.main(["--envs", "0"])
    assert capsys.readouterr().out.startswith(
        "skipped (no such block): antfall nested_slides, antmaze nested_slides, "
        "antmaze static_block, antmaze stiff_tips\n"
    )


def test_bench_stages_names_bad_models_and_stages_before_compiling(capsys):
    """bench_stages refuses an unknown task, variant, stage or thread count with the allowed
    values (before it switches the compilation cache off), and its stage list is MJX's
    forward pass (every name resolves to a function of (m, d))."""
    import jax

    from experiments import bench_stages

    assert bench_stages.parse_model("antpush:static_block") == ("antpush", "static_block")
    assert bench_stages.parse_model("ant") == ("ant", "full")
    assert list(bench_stages.STAGES)[-2:] == ["solve", "forward"]
    assert all(callable(f) for f in bench_stages.STAGES.values())
    for argv, msg in (
        (["--models", "antpsh"], "task 'antpsh'; allowed: antmaze, antmaze_large"),
        (["--models", "pointmaze"], "task 'pointmaze'; allowed: antmaze"),  # not an MJX Ant
        (["--compile-threads", "0"], "--compile-threads '0': allowed 'auto'"),
        (["--models", "antpush:nope"], "variant 'nope'; allowed: full"),
        (["--stages", "solve,fly"], "--stages fly: allowed identity, kinematics"),
        (["--linalg-sizes", "0"], "must be >= 1"),
        (["--stages", "solve", "--profile", "forward"], "--profile forward: each must be one"),
    ):
        with pytest.raises(SystemExit) as err:
            bench_stages.main(argv)
        assert err.value.code == 2 and msg in capsys.readouterr().err
    assert jax.config.jax_enable_compilation_cache  # the run's shared cache is still on


def test_bench_stages_profile_sums_op_time_per_call():
    """``op_times`` reads the profiler's trace back: the ops of a program that has a matmul
    and a sine, each seen once per call, with positive time."""
    import jax
    import jax.numpy as jnp

    from experiments import bench_stages

    x = jnp.ones((64, 64))
    compiled = jax.jit(lambda x: jnp.sin(x @ x)).lower(x).compile()
    lines = bench_stages.op_times(compiled, x, repeats=3)
    ops = lines[bench_stages.busiest_line(lines)]
    dots = [v for k, v in ops.items() if "dot" in k and not k.startswith("end")]
    assert dots and all(v["us"] > 0 for v in dots)
    assert any(v["count"] == pytest.approx(1.0) for v in dots)  # one event per call


def test_latent_scale_rejects_bad_input_before_any_work(capsys):
    for argv, message in (
        (["--caps", "0,-1"], "--caps must be comma-separated numbers >= 0 (0: uncapped), got"),
        (["--caps", "two"], "--caps must be comma-separated numbers >= 0 (0: uncapped), got two"),
        (["--envs", "0"], "--envs must be >= 1, got 0"),
        (["--report", "500", "--steps", "100"], "--steps 100 must be a multiple of --report 500"),
        (["--report", "2", "--steps", "3"], "--steps 3 must be a multiple of --report 2"),
        (["--task", "pointmaze", "--length", "10"], "--length 10 is shorter than one triplet"),
        (["--task", "antmase"], "unknown task 'antmase'; valid tasks: antmaze"),
        (["--task", "pointmaze", "--length", "100"], "--length must be < the episode length 100"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            latent_scale.main(argv)
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err


def test_hlo_kinds_counts_fusions_and_needs_the_cuda_plugin(capsys):
    """hlo_kinds counts an optimised HLO's fusions by emitter kind and its library calls; a
    bad model is refused first, and without jax's CUDA plugin (CI) it says what to install."""
    from experiments import hlo_kinds

    text = (
        "%a = f32[4096,16]{1,0} fusion(%p), kind=kInput, calls=%fused_reduce\n"
        "%b = f32[4096,16]{1,0} fusion(%a), kind=kLoop, calls=%fused_add\n"
        "%c = f32[4096,104]{1,0} fusion(%b), kind=kInput, calls=%fused_reduce.1\n"
        '%d = f32[4096,16,16]{2,1,0} custom-call(%c), custom_call_target="cusolver_potrf_ffi"\n'
    )
    assert hlo_kinds.fusion_kinds(text) == {
        "kLoop": 1,
        "kInput": 2,
        "kCustom": 0,
        "cusolver_potrf_ffi": 1,
    }
    for argv, msg in (
        (["--models", "antpush:nope"], "--models: variant 'nope'; allowed: full"),
        (["--models", "ant", "--envs", "0"], "--envs must be >= 1"),
        (["--models", "ant"], "install jax's CUDA plugin"),
    ):
        with pytest.raises(SystemExit) as err:
            hlo_kinds.main(argv)
        assert err.value.code == 2 and msg in capsys.readouterr().err


def test_check_walls_and_check_learning_refuse_bad_input_before_any_work(capsys):
    """check-walls reads ``env.maze``: only the Ant mazes (its default list) are allowed;
    check-learning names an unknown task and an impossible target in one line, exit 2."""
    from experiments import check_learning, check_walls

    for module, argv, message in (
        (check_walls, ["--tasks", "reacher7dof"], "task 'reacher7dof' is not an Ant maze; valid:"),
        (check_walls, ["--tasks", "point"], "valid: antmaze, antmaze_large, antpush, antfall, ant"),
        (check_learning, ["--task", "antmase"], "unknown task 'antmase'; valid tasks: antmaze"),
        (check_learning, ["--target", "1.5"], "--target must be a success rate in [0, 1]"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            module.main(argv)
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err


def test_time_interval_reports_the_median_of_its_timed_calls(monkeypatch):
    """benchlib.time_interval: warm-up calls untimed, ``repeats`` timed calls, the median of
    their seconds (not the last call's), and a non-finite loss in any timed call refused."""
    from experiments import benchlib

    clock = iter([0.0, 5.0, 10.0, 11.0, 20.0, 22.0])  # calls of 5, 1 and 2 s
    monkeypatch.setattr(benchlib.time, "perf_counter", lambda: next(clock))
    calls, losses = [], iter([1.0, 2.0, 3.0, 4.0])

    def interval(state, steps):
        calls.append(steps)
        return state + 1, {"critic_loss": np.float32(next(losses))}

    state, sums, timing = benchlib.time_interval(interval, 0, 7, warmup_calls=1, repeats=3)
    assert calls == [7] * 4 and state == 4 and sums["critic_loss"] == 4.0
    assert timing == {"median_s": 2.0, "min_s": 1.0, "all_s": [5.0, 1.0, 2.0]}
    # One non-finite loss among the timed calls (not the last one) is enough to refuse.
    clock = iter(range(100))
    losses = iter([1.0, np.nan, 1.0, 1.0])
    with pytest.raises(ValueError, match="non-finite critic_loss"):
        benchlib.time_interval(interval, 0, 7, repeats=3)
    with pytest.raises(ValueError, match="repeats must be >= 1, got 0"):
        benchlib.time_interval(interval, 0, 7, repeats=0)


def test_bench_train_refuses_zero_repeats_before_compiling(capsys):
    from experiments import bench_train

    with pytest.raises(SystemExit) as err:
        bench_train.main(["--repeats", "0", "--no-brax"])
    assert err.value.code == 2 and "--repeats must be >= 1" in capsys.readouterr().err
