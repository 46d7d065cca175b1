"""The device scripts of ``experiments/gpu/`` without a GPU: every one parses, and
``run_learning.sh`` hands the trainer the flags its header promises (a ``--time-limit`` that
fits the command's ``BUDGET``, the batch sizes from ``N`` and ``UPD``, ``AGENT``, ``EXTRA``),
refuses a ``BUDGET`` without room, starts from a clean run directory (``RESUME=1`` keeps it),
brings ``metrics.csv`` back under ``$OUT``, also while the trainer still runs, returns only
the compilation-cache files the command added, and keeps a warm machine's cache for its next
command. ``python3`` and ``nvidia-smi`` are stand-ins
that record what they are asked; only ``python3 -c 'print(…)'`` (the scripts' arithmetic) runs
for real.

A device minute lost to a script's own bookkeeping is not recoverable in a session: on
2026-12-24 a learning command whose trainer limit did not fit the call's ``timeout_s`` was
killed whole (docs/gpu-notes.md), which is what the ``--time-limit`` test pins down.
"""

import os
import shutil
import signal
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

GPU = Path(__file__).resolve().parents[1] / "experiments" / "gpu"

FAKE_PYTHON = f"""#!/usr/bin/env bash
# python3 stand-in: arithmetic runs, the trainer records its arguments and writes metrics.
if [ "$1" = -c ] && [[ "$2" == print* ]]; then exec {sys.executable} "$@"; fi
# the trainer under experiments.cache_keys's recorder: note the log, then the trainer itself
if [ "$1" = -m ] && [ "$2" = experiments.cache_keys ] && [ "$3" = run ]; then
  shift 3; : > "$FAKE_TRAIN_ARGS.keylog"
  while [ $# -gt 0 ] && [ "$1" != -- ]; do echo "$1" >> "$FAKE_TRAIN_ARGS.keylog"; shift; done
  [ $# -gt 0 ] || {{ echo "cache_keys run without --"; exit 9; }}
  set -- -m "$2" "${{@:3}}"
fi
# bench_eval (run_eval.sh): record its arguments
if [ "$1" = -m ] && [ "$2" = experiments.bench_eval ]; then
  shift 2; printf '%s\\n' "$@" > "$FAKE_TRAIN_ARGS"; echo "G  s per call"; exit 0
fi
if [ "$1" = -m ] && [ "$2" = hlps_jax.train ]; then
  shift 2; printf '%s\\n' "$@" > "$FAKE_TRAIN_ARGS"
  while [ $# -gt 0 ]; do
    case $1 in --runs-dir) runs=$2 ;; --run) run=$2 ;; esac; shift
  done
  [ -e "$runs/$run/left_over" ] && echo "found an earlier command's run" >> "$FAKE_TRAIN_ARGS"
  mkdir -p "$runs/$run"; echo "env_steps,seed" > "$runs/$run/metrics.csv"
  # FAKE_CACHE_FILE: a file the trainer's compile adds to the compilation cache.
  if [ -n "${{FAKE_CACHE_FILE:-}}" ]; then
    mkdir -p "$(dirname "$JAX_COMPILATION_CACHE_DIR/$FAKE_CACHE_FILE")"
    echo new > "$JAX_COMPILATION_CACHE_DIR/$FAKE_CACHE_FILE"
  fi
  # FAKE_LATENT: a latent snapshot the trainer's evaluation writes.
  if [ -n "${{FAKE_LATENT:-}}" ]; then
    mkdir -p "$runs/$run/latents"; echo new > "$runs/$run/latents/$FAKE_LATENT"
  fi
  # FAKE_TRAIN_SLEEP: stay running, so only the background copier can bring metrics back.
  sleep "${{FAKE_TRAIN_SLEEP:-0}}"; touch "$FAKE_TRAIN_ARGS.done"; exit 0
fi
exit 0
"""


def test_every_gpu_script_parses():
    scripts = sorted(GPU.glob("*.sh"))
    assert len(scripts) >= 10
    for script in scripts:
        result = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
        assert result.returncode == 0, f"{script.name}: {result.stderr}"


@pytest.fixture
def fake_device(tmp_path):
    """A repo root with only the three scripts, and stand-ins first on PATH."""
    root = tmp_path / "repo"
    (root / "experiments" / "gpu").mkdir(parents=True)
    for name in ("common.sh", "pack.sh", "run_learning.sh"):
        shutil.copy(GPU / name, root / "experiments" / "gpu" / name)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "python3").write_text(FAKE_PYTHON)
    (bin_dir / "nvidia-smi").write_text("#!/usr/bin/env bash\necho 'Fake GPU, 1 MiB, 0'\n")
    for tool in bin_dir.iterdir():
        tool.chmod(0o755)
    return root, bin_dir, tmp_path


def run_learning(fake_device, expect_rc=0, **env_vars):
    root, bin_dir, tmp_path = fake_device
    out = tmp_path / "out"
    args_file = tmp_path / "train_args.txt"
    env = {
        "PATH": f"{bin_dir}:{os.environ['PATH']}",
        "HOME": str(tmp_path),
        "OUT": str(out),
        "FAKE_TRAIN_ARGS": str(args_file),
        "RUNS_DIR": str(tmp_path / "runs"),
        "MACHINE_CACHE": str(tmp_path / "machine-cache"),
        **env_vars,
    }
    # Its own process group, killed at the end: nothing the script starts outlives the test.
    proc = subprocess.Popen(
        ["bash", "experiments/gpu/run_learning.sh"],
        cwd=root,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        output, _ = proc.communicate(timeout=60)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    if expect_rc != 0:
        assert proc.returncode == expect_rc, output
        return output, out
    assert proc.returncode == 0, output
    text = args_file.read_text()
    words = text.split("\n")
    flags = {w: words[i + 1] for i, w in enumerate(words[:-1]) if w.startswith("--")}
    flags["_text"], flags["_output"] = text, output
    return flags, out


def test_run_learning_fits_the_trainer_into_the_budget(fake_device):
    flags, out = run_learning(
        fake_device,
        BUDGET="300",
        N="256",
        UPD="64",
        TASK="antpush",
        NOISE="0.1",
        EXTRA="--hlps.far-cap 2",
        AGENT="oracle",
        EVAL_GROUP="4",
    )
    # BUDGET minus the seconds spent so far (< 5 here) minus 40 for the trainer's start,
    # its stop-time checkpoint and the copy-out.
    assert 255 <= int(flags["--time-limit"]) <= 260
    assert flags["--task"] == "antpush" and flags["--env.xy-noise"] == "0.1"
    assert flags["--num-envs"] == "256" and flags["--utd"] == "0.25"
    assert flags["--batch-size"] == "512"  # 128 gradient samples per env step, 4 x fewer updates
    assert flags["--hlps.encoder-batch"] == "400"
    assert flags["--learning-starts"] == str(60 * 256)
    assert flags["--hlps.far-cap"] == "2" and flags["--eval-group"] == "4"
    assert flags["--steps"] == str(201 * 49920)  # Table 1's 10 M (σ 0.1), in whole intervals
    # deterministic Push is Table 3's (5 M); a noise that is not a number is refused
    assert run_learning(fake_device, TASK="antpush", NOISE="0")[0]["--steps"] == str(101 * 49920)
    output, _ = run_learning(fake_device, expect_rc=2, NOISE="abc")
    assert "NOISE=abc: allowed a number" in output
    assert flags["--agent"] == "oracle" and flags["--run"] == "antpush_oracle_gpu"
    assert (out / "command.txt").read_text().startswith("python3 -m hlps_jax.train")
    # the trainer ran under the cache-key recorder, its log under $OUT
    keylog = (fake_device[2] / "train_args.txt.keylog").read_text().split()
    assert keylog == ["--log", str(out / "cache_keys.jsonl")]  # jax's own keys by default
    run_learning(fake_device, PORTABLE_CACHE="1")
    keylog = (fake_device[2] / "train_args.txt.keylog").read_text().split()
    assert keylog == ["--log", str(out / "cache_keys.jsonl"), "--portable-gpu-key"]
    output, _ = run_learning(fake_device, expect_rc=2, PORTABLE_CACHE="yes")
    assert "PORTABLE_CACHE=yes: allowed 0 or 1" in output


def test_run_eval_passes_its_groups_to_the_benchmark(fake_device):
    """run_eval.sh's defaults and EVAL_GROUPS reach bench_eval (a variable named GROUPS
    would not: bash keeps that name for the user's group ids)."""
    root, bin_dir, tmp_path = fake_device
    shutil.copy(GPU / "run_eval.sh", root / "experiments" / "gpu" / "run_eval.sh")
    args_file = tmp_path / "train_args.txt"
    for extra, groups in [({}, "4,8"), ({"EVAL_GROUPS": "2,16"}, "2,16")]:
        env = {
            "PATH": f"{bin_dir}:{os.environ['PATH']}",
            "HOME": str(tmp_path),
            "OUT": str(tmp_path / "out"),
            "FAKE_TRAIN_ARGS": str(args_file),
            **extra,
        }
        proc = subprocess.run(
            ["bash", "experiments/gpu/run_eval.sh"], cwd=root, env=env, capture_output=True,
            text=True, timeout=60,
        )  # fmt: skip
        assert proc.returncode == 0 and "bench_eval rc=0" in proc.stdout, proc.stdout
        words = args_file.read_text().split("\n")
        flags = {w: words[i + 1] for i, w in enumerate(words[:-1]) if w.startswith("--")}
        assert flags["--groups"] == groups and flags["--task"] == "antmaze"
        assert flags["--seeds"] == "10" and flags["--out"] == str(tmp_path / "out")


def test_run_learning_caps_the_trainer_limit_at_540_s(fake_device):
    flags, out = run_learning(fake_device)  # BUDGET 590 by default, for timeout_s 600
    assert flags["--time-limit"] == "540" and flags["--eval-group"] == "1"
    # a RESERVE of the caller's own: BUDGET - setup - RESERVE, without the cap
    assert 555 <= int(run_learning(fake_device, RESERVE="30")[0]["--time-limit"]) <= 560
    for bad in ("abc", "10", "-5"):
        output, _ = run_learning(fake_device, expect_rc=2, RESERVE=bad)
        assert f"RESERVE={bad}: allowed a whole number of seconds >= 20" in output
    assert flags["--num-envs"] == "256" and flags["--seeds"] == "10"
    # Table 3's 5 M (σ 0) in whole intervals of round(50 000 / 256) x 256 = 49 920: 101 of them
    assert flags["--steps"] == "5041920"
    assert run_learning(fake_device, STEPS="1806336")[0]["--steps"] == "1806336"  # 0x's
    assert flags["--agent"] == "hlps" and flags["--run"] == "antmaze_hlps_gpu"
    # The stand-in trainer's metrics came back under $OUT.
    assert (out / "metrics.csv").read_text().startswith("env_steps")


def test_run_learning_copies_metrics_out_while_the_trainer_runs(fake_device):
    """The background copier: with the trainer still running (the stand-in sleeps) and the
    script's final copy not yet reached, metrics.csv is already under $OUT."""
    import threading
    import time

    root, bin_dir, tmp_path = fake_device
    out = tmp_path / "out"
    seen = []

    def watch():
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not seen:
            running = not (tmp_path / "train_args.txt.done").exists()
            if running and (out / "metrics.csv").exists():
                seen.append((out / "metrics.csv").read_text())
            time.sleep(0.1)

    watcher = threading.Thread(target=watch)
    watcher.start()
    run_learning(fake_device, COPY_EVERY="1", FAKE_TRAIN_SLEEP="4")
    watcher.join()
    # Seen while the stand-in trainer still ran, so the copier (every 1 s) brought it.
    assert seen and seen[0].startswith("env_steps")
    assert (tmp_path / "train_args.txt.done").exists()
    assert not (out / ".metrics.tmp").exists()


def test_run_learning_refuses_a_budget_without_room_and_clears_old_runs(fake_device):
    for name, value in (("N", "0"), ("UPD", "x"), ("EVAL", "-5")):
        output, _ = run_learning(fake_device, expect_rc=2, **{name: value})
        assert f"{name}={value}: allowed a whole number >= 1" in output
    for agent in ("sac", "../x", "hlps oracle"):
        output, _ = run_learning(fake_device, expect_rc=2, AGENT=agent)
        assert f"AGENT={agent}: allowed one of hlps" in output
    output, out = run_learning(fake_device, expect_rc=2, BUDGET="90")
    assert "BUDGET=90 leaves a --time-limit of" in output and ">= 60 s" in output
    assert not (out / "command.txt").exists()  # refused before the trainer's command
    _, _, tmp_path = fake_device
    old = tmp_path / "runs" / "antmaze_hlps_gpu"
    old.mkdir(parents=True)
    (old / "left_over").write_text("")
    flags, _ = run_learning(fake_device)
    assert "found an earlier command's run" not in flags["_text"]
    (old / "left_over").write_text("")
    flags, _ = run_learning(fake_device, RESUME="1")
    assert "found an earlier command's run" in flags["_text"]


def test_run_learning_brings_back_only_the_cache_files_it_added(fake_device):
    """jaxcache.tgz holds the files the trainer added to the carried .jaxcache, nothing that
    was carried in (the whole cache outgrew the 16 MB a returned file may have), and a
    command that compiled nothing new brings no archive back."""
    root = fake_device[0]
    (root / ".jaxcache" / "autotune").mkdir(parents=True)
    (root / ".jaxcache" / "jit__interval-old-cache").write_text("old")
    (root / ".jaxcache" / "autotune" / "old.textproto").write_text("old")
    for expected in (["./autotune/new.textproto"], None):
        shutil.rmtree(fake_device[2] / "out", ignore_errors=True)
        flags, out = run_learning(
            fake_device, BUDGET="300", FAKE_CACHE_FILE="autotune/new.textproto"
        )
        if expected is None:  # the second command finds the file carried in
            assert not (out / "jaxcache.tgz").exists()
        else:
            with tarfile.open(out / "jaxcache.tgz") as tar:
                assert sorted(m.name for m in tar.getmembers() if m.isfile()) == expected
    assert (root / ".jaxcache" / "jit__interval-old-cache").read_text() == "old"


def test_run_learning_keeps_the_machines_cache_for_a_later_command(fake_device):
    """A later command on the same warm machine finds what an earlier one compiled even when
    its carried .jaxcache lacks it (a caller who did not unpack jaxcache.tgz), keeps a carried
    file over the machine's copy, and brings back only what neither had."""
    root, _, tmp_path = fake_device
    cache = root / ".jaxcache"
    flags, out = run_learning(fake_device, FAKE_CACHE_FILE="jit__interval-a-cache")
    assert (tmp_path / "machine-cache" / "jit__interval-a-cache").read_text() == "new\n"
    assert "files kept on this machine" not in flags["_output"]  # nothing there yet
    shutil.rmtree(cache)  # the next call's carried tree, without the unpacked archive
    cache.mkdir()
    (cache / "jit__init-b-cache").write_text("carried")
    shutil.rmtree(out)
    flags, out = run_learning(fake_device, FAKE_CACHE_FILE="jit__other-d-cache")
    said = "compilation cache: 1 files kept on this machine by earlier commands added"
    assert said in flags["_output"]
    assert (cache / "jit__interval-a-cache").read_text() == "new\n"  # restored, not rewritten
    with tarfile.open(out / "jaxcache.tgz") as tar:  # only what this command compiled
        assert [m.name for m in tar.getmembers() if m.isfile()] == ["./jit__other-d-cache"]
    (tmp_path / "machine-cache" / "jit__init-b-cache").write_text("machine")
    shutil.rmtree(out)
    run_learning(fake_device, FAKE_CACHE_FILE="jit__eval-c-cache")
    assert (cache / "jit__init-b-cache").read_text() == "carried"
    with tarfile.open(out / "jaxcache.tgz") as tar:
        assert [m.name for m in tar.getmembers() if m.isfile()] == ["./jit__eval-c-cache"]
    (cache / "jit__interval-a-cache").unlink()  # MACHINE_CACHE=none: the carried cache only
    shutil.rmtree(out)
    flags, out = run_learning(fake_device, MACHINE_CACHE="none")
    assert "files kept on this machine" not in flags["_output"]
    assert not (cache / "jit__interval-a-cache").exists() and not (root / "none").exists()


def test_run_learning_brings_back_the_whole_latents_or_past_the_cap_its_own(fake_device):
    """latents.tgz holds the whole run's snapshots while they fit LATENTS_MAX bytes (16 MB by
    default, below the 16 MiB a returned file may have), else only those this command wrote
    (a resumed command's earlier snapshots stay out; collect_gpu --latents-from merges)."""
    old = fake_device[2] / "runs" / "antmaze_hlps_gpu" / "latents"
    old.mkdir(parents=True)
    (old / "step000000100_seed0.npz").write_text("old")
    first, new = "step000000100_seed0.npz", "step000000200_seed0.npz"
    cases = (
        (None, new, [first, new]),
        ("10", new, [new]),
        ("10", first, [first]),  # rewritten by this command (a resume after a killed one)
    )
    for cap, written, expected in cases:
        env = {"LATENTS_MAX": cap} if cap else {}
        flags, out = run_learning(fake_device, RESUME="1", FAKE_LATENT=written, **env)
        with tarfile.open(out / "latents.tgz") as tar:
            names = sorted(m.name for m in tar.getmembers() if m.isfile())
        assert names == ["latents/" + n for n in expected]
        said = "this command's 1 snapshots only: collect with --latents-from" in flags["_output"]
        assert said == (cap is not None)
        if written == new:
            (old / new).unlink()
    for bad in ("abc", "0", "16000001"):
        output, _ = run_learning(fake_device, expect_rc=2, LATENTS_MAX=bad)
        assert f"LATENTS_MAX={bad}: allowed a whole number of bytes from 1 to 16000000" in output


def test_run_learning_allows_exactly_the_hierarchical_methods():
    """The script's AGENT list is the agent's METHODS (a new method passes the check)."""
    from hlps_jax.agents.hlps import METHODS

    text = (GPU / "run_learning.sh").read_text()
    line = next(x for x in text.splitlines() if x.startswith('case " hlps'))
    assert line.split('"')[1].split() == list(METHODS)
