"""hlps_jax.train: one program per interval (trace count), learning on the point task, vmapped
seeds, bit-identical resume, atomic checkpoints, NaN stop, the command line, and a short
``make train`` (HLPS) on Ant Push."""

import csv
import json
import logging
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import OPTIMISED, leaves_equal

import envs
from hlps_jax import checkpoint, train
from hlps_jax.config import PRESETS, TrainConfig, with_overrides

ROOT = Path(__file__).resolve().parents[1]


class CountingPoint(envs.PointEnv):
    """The point task, counting how often ``step`` and ``reset`` are traced; its trainer's
    programs run ≈ 12 k env steps of SAC: compiled at XLA's level 3 (conftest.OPTIMISED)."""

    cpu_compiler_options = OPTIMISED

    def __init__(self, **kw):
        super().__init__(**kw)
        self.step_traces = 0
        self.reset_traces = 0

    def step(self, state, action):
        self.step_traces += 1
        return super().step(state, action)

    def reset_to(self, rng, start_xy, goal):
        self.reset_traces += 1
        return super().reset_to(rng, start_xy, goal)


def point_config(**overrides):
    cfg = with_overrides(TrainConfig(task="point"), PRESETS["point"])
    return with_overrides(cfg, {"seeds": 2, "steps": 4000, **overrides})


@pytest.fixture(scope="session")
def point_run(tmp_path_factory):
    """One compiled point trainer (2 seeds, 4 envs) and a run of 4000 env steps per seed."""
    cfg = point_config()
    env = CountingPoint(**cfg.env.options("point"))
    fn = train.make_train(cfg, env)
    logs = []
    run_dir = tmp_path_factory.mktemp("point") / "run"
    state, rows = fn(run_dir=run_dir, log=logs.append)
    return {"cfg": cfg, "env": env, "train": fn, "state": state, "rows": rows, "dir": run_dir}


def test_env_step_is_traced_once_per_program(point_run):
    fn, env = point_run["train"], point_run["env"]
    # one trace in the interval program, one in the evaluation program — for 2 intervals
    assert env.step_traces == 2
    fn(steps=4000 + 2000, log=lambda *_: None)  # three intervals, no new trace
    assert env.step_traces == 2
    # a shorter interval (end of a run, first after a resume) adds one program, once
    fn(steps=7_000, log=lambda *_: None)  # 3 intervals and a partial one of 250 steps
    fn(steps=8_500, log=lambda *_: None)  # 4 intervals and a partial one of 125 steps
    assert env.step_traces == 3


def test_point_task_is_learned_within_the_budget(point_run):
    rows = point_run["rows"]
    assert [r["env_steps"] for r in rows] == [2000, 2000, 4000, 4000]
    final = [r for r in rows if r["env_steps"] == 4000]
    assert [r["seed"] for r in final] == [0, 1]
    for r in final:
        assert r["success_eval_goal"] >= 0.9 and r["success_random_goal"] >= 0.9, r
        assert r["return_eval_goal"] > -14.0, r  # the straight path to (1.5, 1.5) costs ≈ −12
        assert r["updates"] == 500 * 4 and np.isfinite(r["critic_loss"])
    # the untrained policy, through the same compiled evaluation, does not reach the goal
    programs = point_run["train"].programs
    init = programs.init(jax.random.PRNGKey(0))
    _, evaluate = programs.compiled(init)
    before, _ = jax.device_get(evaluate(init.seeds.agent, programs.eval_key(0)))
    assert np.all(before["success_random_goal"] <= 0.3), before
    assert np.all(before["return_eval_goal"] < max(r["return_eval_goal"] for r in final) - 5)


def test_episode_totals_include_the_last_step_of_every_ended_episode():
    """train_return / train_success of the log: a float64 loop over a random step stream in
    which some episodes succeed only on their last step."""
    from types import SimpleNamespace

    rng = np.random.default_rng(0)
    steps, n = 30, 6
    reward = rng.normal(size=(steps, n))
    done = rng.uniform(size=(steps, n)) < 0.15
    done[-1] = True
    success = (rng.uniform(size=(steps, n)) < 0.05) | (done & (rng.uniform(size=(steps, n)) < 0.5))
    totals = jax.jit(
        lambda ret, reached, reward, done, success: train.episode_totals(
            ret, reached, SimpleNamespace(reward=reward, done=done, metrics={"success": success})
        )
    )
    ret, reached = jnp.zeros(n), jnp.zeros(n)
    want_ret, want_reached = np.zeros(n), np.zeros(n)
    last_only = 0
    for t in range(steps):
        step = [jnp.asarray(x[t], jnp.float32) for x in (reward, done, success)]
        ret, reached, sums = totals(ret, reached, *step)
        last_only += int(np.sum(done[t] & success[t] & (want_reached == 0)))
        want_ret += reward[t]
        want_reached = np.maximum(want_reached, success[t])
        assert float(sums["episodes"]) == done[t].sum()
        np.testing.assert_allclose(sums["return_sum"], want_ret[done[t]].sum(), atol=1e-4)
        assert float(sums["success_sum"]) == want_reached[done[t]].sum()
        want_ret[done[t]] = 0.0
        want_reached[done[t]] = 0.0
        np.testing.assert_allclose(ret, want_ret, atol=1e-4)
        np.testing.assert_array_equal(reached, want_reached)
    assert last_only > 0


def test_seeds_are_independent_learners(point_run):
    state = point_run["state"]
    w = jax.tree.leaves(state.seeds.agent.actor_params)[0]
    assert w.shape[0] == 2 and not np.allclose(w[0], w[1])
    assert not np.array_equal(state.seeds.buffer.data.obs[0], state.seeds.buffer.data.obs[1])
    assert int(state.step) == 1000


def test_outputs_of_a_run(point_run):
    run_dir, cfg = point_run["dir"], point_run["cfg"]
    with open(run_dir / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(int(r["env_steps"]), int(r["seed"])) for r in rows] == [
        (2000, 0),
        (2000, 1),
        (4000, 0),
        (4000, 1),
    ]
    assert float(rows[-1]["env_steps_per_s"]) > 0
    assert TrainConfig.from_dict(json.load(open(run_dir / "config.json"))) == cfg
    assert any(p.name.startswith("events.out.tfevents") for p in (run_dir / "tb").iterdir())
    with checkpoint.Checkpointer(run_dir / "checkpoints") as reader:
        assert reader.all_steps() == [500, 1000]


def test_resume_is_bit_identical_to_an_uninterrupted_run(point_run, tmp_path):
    fn, quiet = point_run["train"], (lambda *_: None)
    # stop mid-interval (1203 → 301 training steps), then resume the same run to 4000
    fn(run_dir=tmp_path / "a", steps=1203, log=quiet)
    resumed, rows = fn(run_dir=tmp_path / "a", steps=4000, log=quiet)
    assert [r["env_steps"] for r in rows] == [2000, 2000, 4000, 4000]
    assert leaves_equal(resumed, point_run["state"])
    # the CSV holds the interrupted run's end row and then the resumed rows, no duplicates
    with open(tmp_path / "a" / "metrics.csv") as f:
        steps = [int(r["env_steps"]) for r in csv.DictReader(f)]
    assert steps == [1204, 1204, 2000, 2000, 4000, 4000]


def test_time_limit_forecast_scales_the_training_not_the_evaluation():
    # after a 1-step interval (0.07 s of training, 0.5 s of evaluation and checkpoint), a
    # 500-step one takes 35 s + 0.5 s, not 500 x 0.57 s nor 0.57 s
    assert train.forecast_interval_s(0.07, 0.5, 500) == pytest.approx(35.5)
    assert train.forecast_interval_s(0.01, 2.0, 0) == pytest.approx(2.0)


def test_time_limit_stops_at_an_interval_boundary_with_a_checkpoint_and_resumes(
    point_run, tmp_path
):
    """A time limit shorter than one interval: the first interval still runs (no timing to
    predict from), then the run stops before the second with a checkpoint; the same call
    again resumes and ends bit-identical to the uninterrupted run."""
    fn, logs = point_run["train"], []
    state, rows = fn(run_dir=tmp_path / "t", time_limit=1e-6, log=logs.append)
    assert fn.stopped_early
    assert [r["env_steps"] for r in rows] == [2000, 2000]
    assert any("time limit" in line and "stopped at env step 2000 of 4000" in line for line in logs)
    assert checkpoint.latest_step(tmp_path / "t" / "checkpoints") == 500
    assert not any("saved in" in line for line in logs)  # the interval's checkpoint is it
    resumed, rows = fn(run_dir=tmp_path / "t", log=lambda *_: None)
    assert not fn.stopped_early
    assert [r["env_steps"] for r in rows] == [4000, 4000]
    assert leaves_equal(resumed, point_run["state"])


def test_time_limit_stop_saves_a_checkpoint_between_scheduled_ones_and_logs_its_seconds(
    tmp_path,
):
    """With checkpoints every 1 000 intervals (the GPU scripts' setting) the only checkpoint
    of a time-limited run is the one its stop saves; the log says how long that save took
    (on the device it is the one cost of the stop that was not measured)."""
    cfg = point_config(checkpoint_every=1000)
    fn, logs = train.make_train(cfg, CountingPoint(**cfg.env.options("point"))), []
    fn(run_dir=tmp_path / "c", time_limit=1e-6, log=logs.append)
    assert fn.stopped_early
    assert checkpoint.latest_step(tmp_path / "c" / "checkpoints") == 500
    saved = [line for line in logs if "saved in" in line]
    assert len(saved) == 1 and saved[0].startswith("checkpoint at env step 2000 saved in ")
    assert float(saved[0].split("saved in ")[1].rstrip(" s")) >= 0.0


def test_stop_when_ends_the_run_after_the_interval_it_accepts_and_resumes(point_run, tmp_path):
    """stop_when sees each interval's rows (one per seed) after their evaluation; True ends
    the run there with a checkpoint, and the same call without it resumes bit-identically."""
    fn, seen, logs = point_run["train"], [], []

    def stop_when(rows):
        seen.append([r["env_steps"] for r in rows])
        return True

    _, rows = fn(run_dir=tmp_path / "s", log=logs.append, stop_when=stop_when)
    assert fn.stopped_early and seen == [[2000, 2000]]
    assert [r["env_steps"] for r in rows] == [2000, 2000]
    assert any("stop_when: stopped at env step 2000 of 4000" in line for line in logs)
    assert checkpoint.latest_step(tmp_path / "s" / "checkpoints") == 500
    resumed, rows = fn(run_dir=tmp_path / "s", log=lambda *_: None, stop_when=lambda r: False)
    assert not fn.stopped_early
    assert [r["env_steps"] for r in rows] == [4000, 4000]
    assert leaves_equal(resumed, point_run["state"])


def test_eval_group_evaluates_each_interval_as_alone_in_fewer_calls(point_run, monkeypatch):
    """eval_group G: the first interval is evaluated alone (it times an evaluation for
    --time-limit's forecast), later ones G at a time in one batched call, with their own
    agents' copies and keys: every row and the final state are the G = 1 run's, bit for bit.
    A --time-limit stop first evaluates the intervals still waiting; a stop_when stop comes
    at the end of the group whose rows it accepted."""
    fn, quiet = point_run["train"], (lambda *_: None)
    programs = fn.programs
    state1, rows1 = fn(steps=6000, log=quiet)
    calls = []

    def counted(group):
        programs.compiled(point_run["state"], group=group)
        real = programs._group_compiled[group]

        def call(snapshots, keys):
            calls.append((group, [int(k[1]) for k in np.asarray(keys)]))
            return real(snapshots, keys)

        programs._group_compiled[group] = call

    def key(env_steps):
        return int(np.asarray(programs.eval_key(env_steps))[1])

    def same_rows(a, b):
        assert [(r["env_steps"], r["seed"]) for r in a] == [(r["env_steps"], r["seed"]) for r in b]
        for x, y in zip(a, b, strict=True):
            for k in x:
                if k not in ("wall_s", "env_steps_per_s"):
                    assert x[k] == y[k] or (np.isnan(x[k]) and np.isnan(y[k])), (k, x, y)

    counted(2)
    state2, rows2 = fn(steps=6000, log=quiet, eval_group=2)
    assert calls == [(2, [key(2000)] * 2), (2, [key(4000), key(6000)])]  # the first padded
    same_rows(rows2, rows1)
    assert leaves_equal(state2, state1)

    # Stopped by the time limit before the fourth interval: the second and third, waiting
    # for a group of 3, are evaluated before the stop.
    forecasts = iter([0.0, 0.0, 1e9])
    monkeypatch.setattr(train, "forecast_interval_s", lambda *_: next(forecasts))
    counted(3)
    calls.clear()
    logs = []
    _, rows3 = fn(steps=8000, log=logs.append, eval_group=3, time_limit=1000)
    assert fn.stopped_early
    assert calls == [(3, [key(2000)] * 3), (3, [key(4000), key(6000), key(6000)])]
    same_rows(rows3, rows1)
    # The stop line follows the rows it stopped behind (it came before them once).
    stop_line = [i for i, line in enumerate(logs) if "stopped at env step 6000 of 8000" in line]
    row_lines = [i for i, line in enumerate(logs) if line.split()[:3] == ["env", "steps", "6000"]]
    assert len(stop_line) == 1 and len(row_lines) == 1 and row_lines[0] < stop_line[0], logs
    # each call's cost is logged, measured in the run: the first interval alone, then 2 of 3
    evaluated = [line for line in logs if line.startswith("evaluated ")]
    assert [line.split(" in one call")[0] for line in evaluated] == [
        "evaluated 1 of 3 intervals (env steps 2000-2000)",
        "evaluated 2 of 3 intervals (env steps 4000-6000)",
    ], evaluated
    assert all(re.search(r"call: \d+\.\d s, rows and latents written in \d+\.\d s$", line)
               for line in evaluated), evaluated  # fmt: skip

    # stop_when sees a group's rows when the group is evaluated: accepting the 4000 rows
    # (which wait for 6000's) stops the run at the group's end, 6000, with G = 1's rows.
    seen = []

    def accept_at_4000(rows):
        seen.append(rows[0]["env_steps"])
        return rows[0]["env_steps"] >= 4000

    calls.clear()
    logs.clear()
    _, rows4 = fn(steps=8000, log=logs.append, eval_group=2, stop_when=accept_at_4000)
    assert fn.stopped_early and seen == [2000, 4000, 6000]
    assert calls == [(2, [key(2000)] * 2), (2, [key(4000), key(6000)])]
    same_rows(rows4, rows1)
    assert any("stop_when: stopped at env step 6000 of 8000" in line for line in logs)
    with pytest.raises(ValueError, match=r"eval_group must be >= 1 \(intervals evaluated"):
        fn(eval_group=0, log=quiet)


# The save made to fail below fails in orbax's writer thread (orbax logs its traceback), and
# under pytest an unraisable asyncio "Event loop is closed" follows at a garbage collection
# (seen at 53a4bda too, before readers were closed; a script with the same steps shows none).
# Only that warning is ignored, in this one test.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_save_that_fails_midway_keeps_the_last_checkpoint(point_run, tmp_path, caplog):
    state = point_run["state"]
    ckpt = checkpoint.Checkpointer(tmp_path / "ckpt")
    ckpt.save(5, state, {"env_steps": 20})
    # the record cannot be serialised: orbax fails after it has started writing step 6
    with pytest.raises(TypeError, match="not JSON serializable"):
        ckpt.save(6, state, {"env_steps": object()})
    assert any(".orbax-checkpoint-tmp" in p.name for p in (tmp_path / "ckpt").iterdir())
    ckpt.close()
    fresh = checkpoint.Checkpointer(tmp_path / "ckpt")
    assert fresh.latest_step() == 5
    # A state with one more array (another configuration or version): one clear error, also
    # from a checkpointer that has neither saved nor restored (a resume in a new process:
    # its layout check once read no metadata there, with orbax's "could not be restored").
    grown = (state, jnp.zeros(3))
    with caplog.at_level(logging.WARNING):
        with pytest.raises(ValueError, match="does not fit this run's state: it holds .* arrays"):
            fresh.restore(jax.eval_shape(lambda: grown))
    assert "could not be restored" not in caplog.text
    restored, meta = fresh.restore(jax.eval_shape(lambda: state))
    assert meta == {"env_steps": 20} and leaves_equal(restored, state)
    # Same arrays, one of another shape: the error names the array and both shapes.
    first, *rest = jax.tree.leaves(state)
    reshaped = [jnp.zeros((first.size + 1,), first.dtype), *rest]
    with pytest.raises(ValueError, match=r"leaf_00000 is \(\) int32 there, \(2,\) int32 here"):
        fresh.restore(jax.eval_shape(lambda: reshaped))
    # Same shapes, another structure (two same-shaped fields swapped, say): the paths differ.
    renamed = {"state": state}
    with pytest.raises(ValueError, match=r"array 0 is (\S+) there, \['state'\]\1 here"):
        fresh.restore(jax.eval_shape(lambda: renamed))
    # The layout fits but the array files are damaged: "could not be read", not "does not fit".
    for f in (tmp_path / "ckpt" / "5" / "state").rglob("d/*"):
        f.write_bytes(b"junk")
    with checkpoint.Checkpointer(tmp_path / "ckpt") as reader:
        with pytest.raises(ValueError, match="checkpoint 5 under .* could not be read: .*damag"):
            reader.restore(jax.eval_shape(lambda: state))
    fresh.close()  # releases orbax's manager; the checkpoints stay readable
    assert checkpoint.latest_step(tmp_path / "ckpt") == 5


def test_save_fsyncs_every_file_and_directory_of_the_step(tmp_path, monkeypatch):
    """A returned save is durable: each file and directory of the new step, and the folder
    that names it, went through ``os.fsync`` after orbax's rename."""
    synced = []
    real_fsync = os.fsync

    def record(fd):
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", record)
    ckpt = checkpoint.Checkpointer(tmp_path / "ckpt")
    ckpt.save(3, {"a": np.arange(4.0), "b": np.ones((2, 3), np.int32)}, {"env_steps": 3})
    step_dir = tmp_path / "ckpt" / "3"
    expected = {str(step_dir), str(tmp_path / "ckpt")}
    for root, dirs, files in os.walk(step_dir):
        expected |= {os.path.join(root, n) for n in dirs + files}
    assert len(expected) > 6  # the step holds several files (arrays, record, metadata)
    assert expected <= set(synced)
    # The step's own directory after its entries; the parent last.
    assert synced[-1] == str(tmp_path / "ckpt") and synced[-2] == str(step_dir)


def test_non_finite_loss_stops_the_run_and_keeps_the_last_checkpoint(tmp_path):
    class NaNAfter(envs.PointEnv):
        def step(self, state, action):
            out = super().step(state, action)
            bad = state.info["t"] >= 40  # NaN rewards from the 41st step of an episode
            return out.replace(reward=jnp.where(bad, jnp.nan, out.reward))

    cfg = point_config(seeds=1, steps=400, eval_every=100, learning_starts=0, eval_episodes=1)
    cfg = with_overrides(cfg, {"env": {"episode_length": 200}})
    fn = train.make_train(cfg, NaNAfter(episode_length=200))
    with pytest.raises(train.TrainingDiverged, match="non-finite critic_loss.*env step 200"):
        fn(run_dir=tmp_path / "nan", log=lambda *_: None)
    assert checkpoint.Checkpointer(tmp_path / "nan" / "checkpoints").all_steps() == [25]


def test_a_divergence_with_eval_group_still_writes_the_intervals_before_it(tmp_path):
    """eval_group 3: the NaN shows in the fourth interval, while the second and third wait
    for their group; they are evaluated and written before the error, as G = 1 would."""

    class NaNAfter(envs.PointEnv):
        def step(self, state, action):
            out = super().step(state, action)
            bad = state.info["t"] >= 40
            return out.replace(reward=jnp.where(bad, jnp.nan, out.reward))

    cfg = point_config(seeds=1, steps=400, eval_every=48, learning_starts=0, eval_episodes=1,
                       checkpoint_every=1000, eval_group=3)  # fmt: skip
    cfg = with_overrides(cfg, {"env": {"episode_length": 200}})
    fn = train.make_train(cfg, NaNAfter(episode_length=200))
    with pytest.raises(train.TrainingDiverged, match="non-finite critic_loss.*env step 192"):
        fn(run_dir=tmp_path / "nan", log=lambda *_: None)
    with open(tmp_path / "nan" / "metrics.csv") as f:
        assert [int(r["env_steps"]) for r in csv.DictReader(f)] == [48, 96, 144]


def _cli(*args, cwd):
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    return subprocess.run(
        [sys.executable, "-m", "hlps_jax.train", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )


@pytest.mark.parametrize(
    "args, message",
    [
        (["--task", "antmase"], "unknown task 'antmase'; allowed: antmaze"),
        (
            ["--agent", "ppo"],
            "unknown agent 'ppo'; allowed: hlps, hlps_a, hlps_b, lesson, hess, oracle, hiro, "
            "hrac, sac, td3",
        ),
        (["--steps", "0"], "steps must be >= 1, got 0"),
        (["--seeds", "-2"], "seeds must be >= 1, got -2"),
        (["--batch-size", "512", "--buffer-size", "256"], "batch_size 512 is larger than"),
        (["--num-envs", "x"], "argument --num-envs: invalid int value: 'x'"),
        (["--sac.gamma", "1.5"], "sac.gamma must be in [0, 1), got 1.5"),
    ],
)
def test_bad_command_lines_exit_with_one_line_and_write_nothing(args, message, tmp_path):
    out = _cli(*args, "--runs-dir", str(tmp_path / "runs"), cwd=tmp_path)
    assert out.returncode == 2
    errors = [line for line in out.stderr.splitlines() if "error" in line]
    assert len(errors) == 1 and message in errors[0], out.stderr
    assert not (tmp_path / "runs").exists()


def test_cli_refuses_to_resume_a_run_with_other_options(point_run, tmp_path):
    runs = point_run["dir"].parent
    out = _cli(
        "--task",
        "point",
        "--run",
        "run",
        "--runs-dir",
        str(runs),
        "--batch-size",
        "64",
        cwd=tmp_path,
    )
    assert out.returncode == 2 and "with different seeds, batch_size;" in out.stderr, out.stderr


def test_make_train_end_to_end_runs_hlps_on_ant_push(tmp_path):
    """The README's `make train TASK=antpush` (HLPS, the Makefile's default agent) with a tiny
    budget and the NOISE/REWARD overrides: MJX Ant Push, 2 seeds, compilation cache on."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    args = (
        "--num-envs 2 --batch-size 32 --learning-starts 10 --eval-episodes 1 "
        "--env.episode-length 6 --hlps.k 3 --hlps.window 2 --hlps.encoder-batch 8 "
        "--hlps.high-batch 4 --hlps.low.hidden 32,32 --hlps.high.hidden 32,32 "
        f"--runs-dir {tmp_path}"
    )
    out = subprocess.run(
        [
            "make",
            "-s",
            "train",
            "TASK=antpush",
            "STEPS=15",
            "SEEDS=2",
            "RUN=e2e",
            "NOISE=0.0",
            "REWARD=sparse",
            f"ARGS={args}",
            f"JAX_CACHE={tmp_path / 'xla-cache'}",
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert "agent hlps" in out.stdout
    assert "steps 15 rounded up to 16 (8 training steps x 2 envs)" in out.stdout
    # make train keeps XLA's persistent compilation cache (a rerun skips XLA's compile)
    assert f"(XLA compilation cache: {tmp_path / 'xla-cache'})" in out.stdout
    assert any(p.name.startswith("jit__interval") for p in (tmp_path / "xla-cache").iterdir())
    saved = json.load(open(tmp_path / "e2e" / "config.json"))
    assert saved["agent"] == "hlps" and saved["env"]["xy_noise"] == 0.0
    assert saved["env"]["reward"] == "sparse"
    with open(tmp_path / "e2e" / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["env_steps"], r["seed"]) for r in rows] == [("16", "0"), ("16", "1")]
    for r in rows:
        # updates from env step 8 (training steps 4..7), 2 per step; the high level once 4
        # segments are stored (step 5) and one per k = 3 env steps: at env steps 12 and 15
        assert float(r["updates"]) == 2 * 4
        for key in ("low_critic_loss", "high_critic_loss", "repr_loss", "gp_noise"):
            assert np.isfinite(float(r[key])), (key, r)
        assert 0.0 <= float(r["success_eval_goal"]) <= 1.0
    assert checkpoint.Checkpointer(tmp_path / "e2e" / "checkpoints").all_steps() == [8]
    snapshots = sorted((tmp_path / "e2e" / "latents").glob("*.npz"))
    assert len(snapshots) == 2
    with np.load(snapshots[0]) as saved_latents:  # Push's block: where the episodes put it
        blocks = saved_latents["block_xy"]
        assert blocks.shape == (6, 2, 1, 2)  # [T, 2E, B, 2]: 6 steps, 1 + 1 episodes, 1 block
        # it starts at its cell (0, 4) and, 6 steps in, has not been reached
        np.testing.assert_allclose(
            blocks[:, :, 0], np.broadcast_to([0.0, 4.0], (6, 2, 2)), atol=1e-3
        )


def test_flat_td3_learns_the_point_task_through_the_same_loop():
    cfg = point_config(agent="td3", seeds=1)
    state, rows = train.make_train(cfg)(log=lambda *_: None)
    final = rows[-1]
    assert final["env_steps"] == 4000 and np.isnan(final["alpha"])  # TD3 reports no α
    assert final["success_eval_goal"] >= 0.9 and final["success_random_goal"] >= 0.8, final
    # updates start on the step that reaches learning_starts (500): steps 124..999, 4 each
    assert int(state.seeds.agent.steps[0]) == (1000 - 124) * 4


def test_seed_vmap_keeps_the_auto_reset_a_real_conditional():
    """The env steps over all seeds × envs as one flat batch outside the seed vmap, so the
    auto-reset's `cond` stays a conditional in the CPU program of a 2-seed run as in a 1-seed
    run; under the seed vmap its predicate would be batched and XLA would compute every reset
    each step (a select: one `stablehlo.case` fewer). Counted in the lowered interval programs
    of the point task."""

    def conditionals(seeds):
        programs = train.Programs(point_config(seeds=seeds))
        state = programs.init(jax.random.PRNGKey(0))
        return programs.interval.lower(state, jnp.int32(1)).as_text().count("stablehlo.case")

    one, two = conditionals(1), conditionals(2)
    assert one == two == 3, (one, two)


# Traces the trainer's programs on the accelerator code paths (the backend faked as "gpu"
# before anything is built, in a process of its own so that no trace cached under the fake
# reaches the suite's CPU programs) and lowers them, without compiling.
GPU_PATHS_SCRIPT = r"""
import json
import jax
jax.default_backend = lambda: "gpu"
import jax.numpy as jnp
from hlps_jax.config import preset, with_overrides
from hlps_jax.control import data_dependent_control_flow as dynamic
from hlps_jax.train import Programs

def programs(task, agent, **overrides):
    small = {"seeds": 2, "num_envs": 2, "batch_size": 16, "learning_starts": 0}
    p = Programs(with_overrides(preset(task, agent), {**small, **overrides}))
    return p, p.init(jax.random.PRNGKey(0))

found = {}
ant, state = programs("antmaze", "sac", sac={"hidden": (8,)})
found["antmaze sac interval"] = dynamic(ant.interval_full.lower(state).as_text())
net = {"hidden": (8,)}
hlps, state = programs(
    "pointmaze",
    "hlps",
    learning_starts=32,
    hlps={"encoder_batch": 8, "high_batch": 8, "low": net, "high": net},
)
found["pointmaze hlps interval"] = dynamic(hlps.interval_full.lower(state).as_text())
evaluation = hlps.evaluate.lower(state.seeds.agent, hlps.eval_key(0))
found["pointmaze hlps evaluation"] = dynamic(evaluation.as_text())
partial = hlps.interval.lower(state, jnp.int32(1))
found["pointmaze hlps partial interval"] = dynamic(partial.as_text())
print("RESULT" + json.dumps(found))
"""


def test_accelerator_programs_decide_nothing_on_data():
    """On the accelerator code paths (selects for ``branch`` and the auto-reset, the solver's
    scan), the lowered full-interval programs of flat SAC on the Ant maze and of HLPS on the
    point maze, and HLPS's evaluation program, have no loop, conditional or host callback
    decided on data (``data_dependent_control_flow``; on XLA:GPU each would copy a predicate
    to the host). The partial-interval program's traced bound is the one such loop, and it
    is found. HLPS on the Ant tasks is not lowered here (≈ 40 s per Ant program on this
    CPU): its Ant parts are the flat trainer's, its own the point maze's."""
    proc = subprocess.run(
        [sys.executable, "-c", GPU_PATHS_SCRIPT],
        cwd=ROOT,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT"))
    found = json.loads(line[len("RESULT") :])
    partial = found.pop("pointmaze hlps partial interval")
    assert found == {name: [] for name in found}, found
    assert len(partial) == 1 and partial[0].startswith("while:"), partial


def test_resume_check_allows_another_dof_padding_only(tmp_path):
    """``check_resumable``: a run resumes with another ``env.dof_padding`` (the same physics:
    a GPU run of Push on the CPU) but not with another batch size; a config.json written
    before the field existed reads as ``"auto"``, and before ``env.wall_contacts`` as the
    ``"torso_feet"`` such a Push run had."""
    import json

    from hlps_jax.checkpoint import Checkpointer
    from hlps_jax.config import preset, with_overrides
    from hlps_jax.train import check_resumable

    saved = preset("antpush", "hlps")
    record = saved.to_dict()
    del record["env"]["dof_padding"]  # an older run's config.json
    (tmp_path / "config.json").write_text(json.dumps(record))
    other = with_overrides(saved, {"batch_size": 64})
    check_resumable(other, tmp_path)  # no checkpoint yet: nothing to resume, any config
    Checkpointer(tmp_path / "checkpoints").save(8, {"x": np.zeros(2)}, {"env_steps": 8})
    check_resumable(with_overrides(saved, {"env": {"dof_padding": "always"}}), tmp_path)
    with pytest.raises(ValueError, match="with different batch_size; allowed: the same"):
        check_resumable(other, tmp_path)
    # A Push run from before env.wall_contacts had the foot tips alone touch the block: at
    # the new default it is refused with the flag to pass, and resumes with it.
    del record["env"]["wall_contacts"]
    (tmp_path / "config.json").write_text(json.dumps(record))
    with pytest.raises(ValueError, match=r"different env.wall_contacts; .*contacts torso_feet; "):
        check_resumable(saved, tmp_path)
    check_resumable(with_overrides(saved, {"env": {"wall_contacts": "torso_feet"}}), tmp_path)


def test_a_transfer_run_resumes_without_its_source_and_bad_configs_are_named(tmp_path, capsys):
    """``--init-from`` is read once, before the first checkpoint: a run that has one resumes
    with the same command after its source is gone (the source was checked every time), and
    a failed transfer (config.json written, no checkpoint) does not block a corrected
    ``--init-from``. A damaged config.json is named in the error. Nothing compiles: the
    trainer is replaced by a stub once the checks have passed."""
    import shutil

    from hlps_jax.config import preset

    runs = tmp_path / "runs"
    (runs / "xfer").mkdir(parents=True)
    cfg = with_overrides(preset("point", "hlps"), {"init_from": "gone", "run": "xfer"})
    (runs / "xfer" / "config.json").write_text(json.dumps(cfg.to_dict()))
    argv = ["--task", "point", "--agent", "hlps", "--run", "xfer", "--runs-dir", str(runs)]
    reached = []

    def stub(config, env):
        def run(run_dir, progress):
            reached.append(config.init_from)

        run.stopped_early = False
        return run

    def save(path, step):
        checkpoint.Checkpointer(path).save(step, {"x": np.zeros(2)}, {"env_steps": step})

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(train, "make_train", stub)
        # no checkpoint yet: the source is checked, and a corrected one replaces it
        assert train.main([*argv, "--init-from", "gone"]) == 2
        assert "init_from 'gone': no run at" in capsys.readouterr().err
        src = with_overrides(preset("point", "hlps"), {"run": "src"})
        (runs / "src").mkdir()
        (runs / "src" / "config.json").write_text(json.dumps(src.to_dict()))
        save(runs / "src" / "checkpoints", 4)
        assert train.main([*argv, "--init-from", "src"]) == 0 and reached == ["src"]
        # a checkpoint of its own: the same command resumes with the source gone
        (runs / "xfer" / "config.json").write_text(
            json.dumps(with_overrides(cfg, {"init_from": "src"}).to_dict())
        )
        save(runs / "xfer" / "checkpoints", 8)
        shutil.rmtree(runs / "src")
        assert train.main([*argv, "--init-from", "src"]) == 0 and reached == ["src", "src"]
        capsys.readouterr()
        (runs / "xfer" / "config.json").write_text("{not json")
        assert train.main([*argv, "--init-from", "src"]) == 2
    err = capsys.readouterr().err
    assert f"{runs / 'xfer' / 'config.json'} is not a readable run configuration" in err, err


def test_evaluate_refuses_the_mujoco_renderer_for_a_task_without_a_model(
    point_run, tmp_path, capsys
):
    from hlps_jax import evaluate

    out = tmp_path / "x.gif"
    rc = evaluate.main(["--run", str(point_run["dir"]), "--renderer", "mujoco", "--out", str(out)])
    assert rc == 2 and not out.exists()
    captured = capsys.readouterr()
    assert "--renderer mujoco: point has no MuJoCo model" in captured.err
    assert "checkpoint at" not in captured.out  # refused before the evaluation ran


def test_stagger_resets_spreads_the_first_episodes_and_leaves_the_rest_of_the_start(point_run):
    """``stagger_resets``: every env of every seed starts at its own step of the time limit;
    everything else in the initial state is the unstaggered run's (its own key)."""
    key = jax.random.PRNGKey(3)
    plain = point_run["train"].programs.init(key)  # compiled by the session's run
    cfg = point_config(stagger_resets=True)
    programs = train.Programs(cfg, CountingPoint(**cfg.env.options("point")))  # same options
    staggered, limit = programs.init(key), programs.env.episode_length
    t = np.asarray(staggered.seeds.env_state.info["t"])  # [seeds, envs]
    assert t.shape == (2, 4) and t.min() >= 0 and t.max() < limit
    assert len(set(t.ravel().tolist())) > 1  # not one phase for all 8 envs
    assert (np.asarray(plain.seeds.env_state.info["t"]) == 0).all()
    assert not (t[0] == t[1]).all()  # the seeds draw independently
    without_t = lambda s: s.replace(  # noqa: E731
        seeds=s.seeds.replace(
            env_state=s.seeds.env_state.replace(
                info={k: v for k, v in s.seeds.env_state.info.items() if k != "t"}
            )
        )
    )
    assert leaves_equal(without_t(staggered), without_t(plain))


def test_stagger_resets_keeps_hlps_segments_in_step_or_refuses():
    """For HLPS the start phases are multiples of k, taken from the agent itself; a k that
    does not divide the episode is refused before anything runs."""
    hlps = point_config(agent="hlps", stagger_resets=True)
    env = envs.make("point")  # 25-step episodes
    agent = train.make_agent(with_overrides(hlps, {"hlps": {"k": 5}}), env)
    assert train.stagger_grid(agent) == 5
    assert train.stagger_grid(train.make_agent(point_config(), env)) == 1  # flat SAC
    staggered = train.Programs(with_overrides(hlps, {"hlps": {"k": 5}}), env, agent)
    t = np.asarray(jax.jit(staggered._init_seed)(jax.random.PRNGKey(0)).env_state.info["t"])
    assert (t % 5 == 0).all() and t.max() < 25 and len(set(t.tolist())) > 1
    bad = with_overrides(hlps, {"hlps": {"k": 4}})
    with pytest.raises(ValueError, match="hlps.k 4 and 25-step episodes"):
        train.Programs(bad, env)
    train.Programs(with_overrides(bad, {"stagger_resets": False}), env)  # no stagger: any k
