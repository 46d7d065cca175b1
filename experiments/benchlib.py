"""Shared benchmark plumbing: timing of compiled JAX programs, the run's environment
(device, versions, flags), a printed table and a JSON record under ``results/bench/``."""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import json
import os
import platform
import statistics
import subprocess
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from importlib import metadata
from pathlib import Path
from typing import Any

import jax
import numpy as np

RESULTS_DIR = Path(__file__).resolve().parent.parent / "results" / "bench"


def no_compilation_cache() -> None:
    """Benchmarks report compile times: never serve them from a persistent compilation cache
    (the Makefile sets one for training through ``JAX_COMPILATION_CACHE_DIR``)."""
    jax.config.update("jax_enable_compilation_cache", False)


_THREAD_LOCK = threading.Lock()


@contextlib.contextmanager
def device_lock():
    """Exclusive use of the device for a timed section, when several benchmark processes
    share one accelerator (set ``BENCH_LOCK=<file>`` for all of them):
    they compile in parallel (compile is host work and dominates GPU benchmark commands) and
    execute one at a time, so no timing overlaps another process's. A no-op otherwise. (On the
    H100, nine such processes finished no row in 9 minutes: docs/gpu-notes.md.)"""
    with _THREAD_LOCK:  # one timed section at a time within this process too
        path = os.environ.get("BENCH_LOCK")
        if not path:
            yield
            return
        with open(path, "a") as handle:
            fcntl.flock(handle, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)


def compile_fn(fn: Callable, *args) -> tuple[Callable, float]:
    """``jax.jit(fn)`` compiled ahead of time for ``args``, and the seconds it took."""
    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - start


def compile_all(jobs: dict[str, Callable[[], Any]], threads: int = 1) -> dict[str, Any]:
    """Run the compile ``jobs`` (each a no-argument callable) in ``threads`` threads; returns
    their results by name. A benchmark that times several programs compiles them all first,
    then times them one by one, so no timing overlaps a compile. XLA's compile releases the
    GIL: on the 16-core GPU host the programs of one row compile side by side; on a 2-core
    CPU one compile already fills the machine, so ``threads=1`` there."""
    if threads <= 1 or len(jobs) <= 1:
        return {name: job() for name, job in jobs.items()}
    with ThreadPoolExecutor(min(threads, len(jobs))) as pool:
        futures = {name: pool.submit(job) for name, job in jobs.items()}
        return {name: f.result() for name, f in futures.items()}


def compile_threads(value: str, jobs: int) -> int:
    """``--compile-threads``: ``auto`` = one per job on accelerators, 1 on the CPU."""
    if value == "auto":
        return 1 if jax.default_backend() == "cpu" else jobs
    try:
        threads = int(value)
    except ValueError:
        threads = 0
    if threads < 1:
        raise ValueError(f"--compile-threads {value!r}: allowed 'auto' or an integer >= 1")
    return threads


def time_call(compiled: Callable, *args, repeats: int = 5, compile_s: float = 0.0) -> dict:
    """Time an already compiled program on ``args`` (see :func:`time_compiled`)."""
    with device_lock():
        jax.block_until_ready(compiled(*args))
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            times.append(time.perf_counter() - start)
        output = compiled(*args)
        jax.block_until_ready(output)
    return {
        "compile_s": compile_s,
        "median_s": statistics.median(times),
        "min_s": min(times),
        "repeats": repeats,
        "output": output,
    }


def time_interval(
    interval: Callable,
    state,
    steps: int,
    warmup_calls: int = 1,
    loss_key: str = "critic_loss",
    repeats: int = 3,
):
    """``(state, sums, timing)``: ``repeats`` timed calls of a compiled trainer interval
    program (``Programs.compiled``'s ``run_interval``) of ``steps`` training steps each,
    after ``warmup_calls`` calls of the same program. ``timing`` is ``{"median_s", "min_s",
    "all_s"}`` (seconds per call); ``sums`` are the last call's. ``ValueError`` if any
    call's ``sums[loss_key]`` came back non-finite."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    times, finite = [], True
    with device_lock():
        for _ in range(warmup_calls):
            state, _ = interval(state, steps)
        jax.block_until_ready(state)
        for _ in range(repeats):
            start = time.perf_counter()
            state, sums = interval(state, steps)
            jax.block_until_ready(sums)
            times.append(time.perf_counter() - start)
            finite &= bool(np.all(np.isfinite(np.asarray(jax.device_get(sums[loss_key])))))
    if not finite:
        raise ValueError(f"non-finite {loss_key} in the benchmark")
    timing = {"median_s": float(np.median(times)), "min_s": min(times), "all_s": times}
    return state, sums, timing


def time_compiled(fn: Callable, *args, repeats: int = 5) -> dict:
    """Compile ``jax.jit(fn)`` for ``args`` and time it.

    Returns ``{"compile_s", "median_s", "min_s", "repeats", "output"}``; the first (warm-up)
    call after compilation is not timed, every timed call ends with ``block_until_ready``.
    """
    compiled, compile_s = compile_fn(fn, *args)
    return time_call(compiled, *args, repeats=repeats, compile_s=compile_s)


def _git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        )
        dirty = subprocess.run(["git", "status", "--porcelain"], capture_output=True, text=True)
        return out.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def cpu_model(cpuinfo: str = "/proc/cpuinfo") -> str:
    """The host CPU's model name (Linux), else ``platform.processor()`` or ``"unknown"``.
    Recorded because XLA:CPU's code, and so the float results of a CPU run, can depend on
    the CPU: the same commit's learning check gave other numbers on another host."""
    try:
        with open(cpuinfo) as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name" and value.strip():
                    return value.strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def environment() -> dict:
    """Device, versions and flags of this run."""
    device = jax.devices()[0]
    versions = {"python": platform.python_version()}
    for name in (
        "jax",
        "jaxlib",
        "numpy",
        "scipy",
        "mujoco",
        "mujoco-mjx",
        "flax",
        "optax",
        "brax",
    ):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {
        "platform": device.platform,
        "device_kind": device.device_kind,
        "device_count": jax.device_count(),
        "host_cpus": os.cpu_count(),
        "host": platform.machine(),
        "cpu_model": cpu_model(),
        "versions": versions,
        "flags": {
            "XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
            "JAX_DEFAULT_MATMUL_PRECISION": str(jax.config.jax_default_matmul_precision),
            "JAX_ENABLE_X64": bool(jax.config.jax_enable_x64),
            "compilation_cache": bool(
                jax.config.jax_enable_compilation_cache and jax.config.jax_compilation_cache_dir
            ),
        },
        "git_commit": _git_commit(),
        "timestamp": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }


def print_table(rows: list[dict], columns: list[tuple[str, str, str]]) -> None:
    """Print rows as an aligned table; ``columns`` are (key, header, format)."""
    cells = [[h for _, h, _ in columns]]
    for row in rows:
        cells.append(
            [format(row[k], fmt) if row.get(k) is not None else "-" for k, _, fmt in columns]
        )
    widths = [max(len(c[i]) for c in cells) for i in range(len(columns))]
    for n, line in enumerate(cells):
        print("  ".join(c.rjust(w) for c, w in zip(line, widths, strict=True)))
        if n == 0:
            print("  ".join("-" * w for w in widths))


def write_json(name: str, record: dict, out_dir: Path | None = None, tag: str = "") -> Path:
    """Write ``record`` to ``<out_dir>/<name>-<platform>[-<tag>].json`` (default folder
    ``results/bench``)."""
    out_dir = Path(out_dir) if out_dir else RESULTS_DIR
    out_dir.mkdir(parents=True, exist_ok=True)
    suffix = f"-{tag}" if tag else ""
    path = out_dir / f"{name}-{record['environment']['platform']}{suffix}.json"
    tmp = path.with_name(path.name + ".tmp")  # atomic: a killed run keeps the last JSON
    tmp.write_text(json.dumps(record, indent=2, default=float) + "\n")
    tmp.replace(path)
    return path
