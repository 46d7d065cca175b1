"""Where one MJX physics evaluation spends its time, stage by stage (issue #3): each stage of
``mjx.forward`` (kinematics, com_pos, crb, factor_m, collision, make_constraint, ... solve)
jitted and vmapped over N envs on its own, for several models in one run, plus batched dense
Cholesky factor-and-solve of ``n x n`` matrices for a range of ``n`` (the solver's and the
mass matrix's linear algebra). A diagnostic for the GPU gap of Push and Fall: on an H200 their
block's two slide DOFs (nv 16 instead of 14) double the time of an ``mjx.step``, with or
without any block contact (``bench_contacts`` variants ``no_block``/``static_block``).

Models are ``task`` or ``task:variant`` (variants of :mod:`experiments.bench_contacts`).
Every stage reads the Data of one full ``mjx.forward`` of N reset states (the ``forward``
program, compiled with the others, makes it); its time includes
writing its output Data, so the ``identity`` row (a program that copies the Data) is the
floor.

``--profile solve`` also runs each model's listed stages under ``jax.profiler.trace`` and
sums the device's kernel time by XLA op (the profiler's "XLA Ops" line; on the CPU, the XLA
client thread's ops), with each profiled program's optimised HLO written beside the JSON:
which ops a model's extra DOFs make slower.

    python -m experiments.bench_stages --envs 64                  # CPU
    python -m experiments.bench_stages --envs 4096 --out $OUT     # GPU
    python -m experiments.bench_stages --envs 4096 --stages solve --profile solve \
        --linalg-sizes "" --out $OUT                              # GPU, solve's ops
"""

from __future__ import annotations

import argparse
import collections
import functools
import re
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from mujoco.mjx._src import collision_driver, constraint, forward, passive, smooth, solver

import envs
from envs import linalg as envs_linalg
from envs.base import mjx_linalg, resolve_solver_loop, solver_loop
from experiments import benchlib
from experiments.bench_contacts import variant_options, variant_setup

STAGES = {
    "identity": lambda m, d: d,
    "kinematics": smooth.kinematics,
    "com_pos": smooth.com_pos,
    "crb": smooth.crb,
    "factor_m": smooth.factor_m,
    "collision": collision_driver.collision,
    "make_constraint": constraint.make_constraint,
    "transmission": smooth.transmission,
    "com_vel": smooth.com_vel,
    "passive": passive.passive,
    "rne": smooth.rne,
    "fwd_actuation": forward.fwd_actuation,
    "fwd_acceleration": forward.fwd_acceleration,
    "solve": solver.solve,
    "forward": forward.forward,
}


ANT_TASKS = tuple(name for name in envs.names() if name.startswith("ant"))


def parse_model(spec: str) -> tuple[str, str]:
    """``"task"`` or ``"task:variant"`` → ``(task, variant)``; a ValueError names the
    allowed Ant tasks or variants."""
    task, _, variant = spec.partition(":")
    variant = variant or "full"
    if task not in ANT_TASKS:
        raise ValueError(f"model {spec!r}: task {task!r}; allowed: {', '.join(ANT_TASKS)}")
    variant_options(variant)  # a ValueError names the allowed variants
    return task, variant


def library_calls(compiled) -> dict[str, int]:
    """Custom calls (cuBLAS, cuSOLVER, LAPACK kernels) in a compiled program's optimised HLO,
    by target, plus ``"instructions"``: how the backend split the program (on the GPU each
    library call is a kernel launch that XLA cannot fuse with its neighbours)."""
    text = compiled.as_text()
    calls = collections.Counter(re.findall(r'custom_call_target="([^"]+)"', text))
    calls["instructions"] = len(re.findall(r"\n\s*(?:ROOT )?%?[\w.-]+ = ", text))
    return dict(calls)


def stage_program(model, data, linalg: str, stage: str):
    fn = STAGES[stage]
    # variant fused_linalg: envs.linalg's Cholesky in MJX; the solver loop as the envs run it
    loop = resolve_solver_loop("auto")
    with mjx_linalg(linalg), solver_loop(loop, model.opt.iterations):
        compiled, compile_s = benchlib.compile_fn(jax.vmap(lambda d: fn(model, d)), data)
    return compiled, compile_s, library_calls(compiled)


def linalg_program(n: int, batch: int, fused: bool = False):
    """Batched ``cho_factor`` + ``cho_solve`` of ``batch`` SPD ``n x n`` matrices: the library
    routines (``jax.scipy.linalg``) or ``envs.linalg``'s fused ones."""
    rng = np.random.default_rng(n)
    a = rng.normal(size=(batch, n, n)).astype(np.float32)
    spd = jnp.asarray(a @ a.transpose(0, 2, 1) + n * np.eye(n, dtype=np.float32))
    b = jnp.asarray(rng.normal(size=(batch, n)).astype(np.float32))
    lib = envs_linalg if fused else jax.scipy.linalg

    def fn(spd, b):
        return jax.vmap(lambda m, v: lib.cho_solve(lib.cho_factor(m), v))(spd, b)

    compiled, compile_s = benchlib.compile_fn(fn, spd, b)
    return compiled, compile_s, (spd, b), library_calls(compiled)


def matvec_program(n: int, batch: int, chain: int = 10):
    """``chain`` dependent batched ``n x n`` matrix-vector products at the highest precision
    (the solver's and the mass matrix's ``M @ v`` shapes)."""
    rng = np.random.default_rng(n)
    a = jnp.asarray(rng.normal(size=(batch, n, n)).astype(np.float32) / n)
    v = jnp.asarray(rng.normal(size=(batch, n)).astype(np.float32))

    def fn(a, v):
        with jax.default_matmul_precision("highest"):
            return jax.lax.fori_loop(0, chain, lambda _, v: jnp.einsum("bij,bj->bi", a, v), v)

    compiled, compile_s = benchlib.compile_fn(fn, a, v)
    return compiled, compile_s, (a, v), library_calls(compiled)


def op_times(compiled, data, repeats: int, top: int = 40) -> dict[str, dict]:
    """Device time by XLA op of ``repeats`` calls of ``compiled(data)`` under the profiler:
    ``{line: {op: {"us": time per call, "count": events per call}}}`` for each timeline of the
    device planes (``/device:...``; on the CPU, the host's XLA client threads), the ``top``
    ops of each line by time."""
    jax.block_until_ready(compiled(data))
    with tempfile.TemporaryDirectory() as folder:
        with jax.profiler.trace(folder):
            for _ in range(repeats):
                jax.block_until_ready(compiled(data))
        path = sorted(Path(folder).rglob("*.xplane.pb"))[-1]
        profile = jax.profiler.ProfileData.from_file(str(path))
    planes = [p for p in profile.planes if p.name.startswith("/device:")]
    on_host = not planes
    if on_host:  # CPU: the ops run on the host's XLA client threads
        planes = [p for p in profile.planes if p.name == "/host:CPU"]
    timelines: dict[str, dict] = {}
    for plane in planes:
        for line in plane.lines:
            if line.name == "python" or line.name.startswith("tf_XLAEigen"):
                continue
            # On the host, consecutive calls run on whichever XLA client thread is free: one
            # timeline for all of them, so that an op's count is per call, not per thread.
            client = on_host and line.name.startswith("tf_XLAPjRtCpuClient")
            name = f"{plane.name} {'XLA client threads' if client else line.name}"
            ops = timelines.setdefault(
                name, collections.defaultdict(lambda: {"us": 0.0, "count": 0.0})
            )
            for event in line.events:
                ops[event.name]["us"] += event.duration_ns / 1e3 / repeats
                ops[event.name]["count"] += 1 / repeats
    lines: dict[str, dict] = {}
    for name, ops in timelines.items():
        if ops:
            lines[name] = dict(sorted(ops.items(), key=lambda kv: -kv[1]["us"])[:top])
    return lines


def busiest_line(lines: dict[str, dict]) -> str:
    """The "XLA Ops" timeline if the profile has one, else the one with the most op time."""
    ops_lines = [k for k in lines if k.endswith("XLA Ops")]
    if ops_lines:
        return ops_lines[0]
    return max(lines, key=lambda k: sum(v["us"] for v in lines[k].values()), default="")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--models", default="ant,antpush,antpush:static_block")
    parser.add_argument("--stages", default=",".join(STAGES))
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--linalg-sizes", default="12,14,15,16,17,18,20,24,32")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--out", default=None)
    parser.add_argument("--tag", default="")
    parser.add_argument("--compile-threads", default="auto")
    parser.add_argument(
        "--profile", default="", help="stages to profile by XLA op (comma list; none by default)"
    )
    args = parser.parse_args(argv)
    try:
        models = [parse_model(s) for s in args.models.split(",") if s]
        sizes = [int(s) for s in args.linalg_sizes.split(",") if s]
        benchlib.compile_threads(args.compile_threads, 1)
    except ValueError as e:
        parser.error(str(e))
    stages = [s for s in args.stages.split(",") if s]
    bad = [s for s in stages if s not in STAGES]
    if bad:
        parser.error(f"--stages {','.join(bad)}: allowed {', '.join(STAGES)}")
    profiled = [s for s in args.profile.split(",") if s]
    bad = [s for s in profiled if s not in stages]
    if bad:
        parser.error(f"--profile {','.join(bad)}: each must be one of --stages {args.stages}")
    if args.envs < 1 or args.repeats < 1 or any(n < 1 for n in sizes):
        parser.error("--envs, --repeats and the --linalg-sizes must be >= 1")
    benchlib.no_compilation_cache()  # after the checks: a refused command changes nothing
    names = [f"{t}:{v}" for t, v in models]
    try:  # (env, MjModel, mjx.Model, n reset states) per model
        built = {n: variant_setup(t, v, args.envs) for n, (t, v) in zip(names, models, strict=True)}
    except ValueError as e:  # e.g. static_block of a task without a movable block
        parser.error(str(e))
    # "forward" is always compiled (in parallel with the rest): its output on the reset
    # states is every stage's input
    jobs = {
        (name, stage): functools.partial(
            stage_program, built[name][2], built[name][3], built[name][0].physics.linalg, stage
        )
        for name in names
        for stage in dict.fromkeys([*stages, "forward"])
    }
    jobs.update({("linalg", n): functools.partial(linalg_program, n, args.envs) for n in sizes})
    jobs.update({("matvec", n): functools.partial(matvec_program, n, args.envs) for n in sizes})
    jobs.update(
        {("fused", n): functools.partial(linalg_program, n, args.envs, True) for n in sizes}
    )
    threads = benchlib.compile_threads(args.compile_threads, len(jobs))
    start = time.perf_counter()
    programs = benchlib.compile_all(jobs, threads)
    compile_wall_s = time.perf_counter() - start
    print(f"compiled {len(jobs)} programs in {compile_wall_s:.1f} s ({threads} threads)")
    inputs = {name: programs[(name, "forward")][0](built[name][3]) for name in names}
    rows, linalg, profiles = [], [], {}

    def record():
        return {
            "benchmark": "stages",
            "envs": args.envs,
            "models": {
                n: {"nv": int(built[n][1].nv), "ngeom": int(built[n][1].ngeom)} for n in names
            },
            "rows": rows,
            "linalg": linalg,
            "profiles": profiles,
            "compile_wall_s": compile_wall_s,
            "environment": benchlib.environment(),
        }

    for stage in stages:
        row = {"stage": stage}
        for name in names:
            compiled, compile_s, calls = programs[(name, stage)]
            t = benchlib.time_call(compiled, inputs[name], repeats=args.repeats)
            row[name] = 1e3 * t["median_s"]
            row[f"{name} compile_s"] = compile_s
            row[f"{name} calls"] = calls
            row[f"{name} lib"] = sum(v for k, v in calls.items() if k != "instructions")
        rows.append(row)
        print(row, flush=True)
        benchlib.write_json("stages", record(), args.out, args.tag)  # partial rows survive
    for stage in profiled:
        for name in names:
            compiled = programs[(name, stage)][0]
            lines = op_times(compiled, inputs[name], args.repeats)
            profiles[f"{name} {stage}"] = lines
            slug = name.replace(":", "-")
            hlo = Path(args.out or benchlib.RESULTS_DIR) / f"hlo-{slug}-{stage}.txt"
            hlo.parent.mkdir(parents=True, exist_ok=True)
            hlo.write_text(compiled.as_text())
            line = busiest_line(lines)
            ops = lines.get(line, {})
            total = sum(v["us"] for v in ops.values())
            print(f"\n{name} {stage}: {total:.0f} us per call in {line!r}; top ops:")
            benchlib.print_table(
                [{"op": k[:60], **v} for k, v in list(ops.items())[:14]],
                [("op", "op", "s"), ("us", "us/call", ".1f"), ("count", "count", ".1f")],
            )
        benchlib.write_json("stages", record(), args.out, args.tag)
    for n in sizes:
        row = {"n": n}
        for kind in ("linalg", "fused", "matvec"):
            compiled, compile_s, inputs, calls = programs[(kind, n)]
            t = benchlib.time_call(compiled, *inputs, repeats=args.repeats)
            row.update({f"{kind}_ms": 1e3 * t["median_s"], f"{kind}_calls": calls})
        linalg.append(row)
        print(linalg[-1], flush=True)
    benchlib.write_json("stages", record(), args.out, args.tag)
    device = jax.devices()[0].device_kind
    print(f"\none stage of N = {args.envs} envs, ms ({device}); nv: ", end="")
    print(", ".join(f"{n} {built[n][1].nv}" for n in names))
    columns = [("stage", "stage", "s")]
    for n in names:
        columns += [(n, n, ".3f"), (f"{n} lib", "lib calls", "d")]
    benchlib.print_table(rows, columns)
    print(
        f"\n{args.envs} n x n matrices: cho_factor + cho_solve (library, envs.linalg's fused), "
        "and 10 chained matvecs "
        f"(highest precision), ms ({device})"
    )
    benchlib.print_table(
        linalg,
        [
            ("n", "n", "d"),
            ("linalg_ms", "cholesky ms", ".3f"),
            ("fused_ms", "fused ms", ".3f"),
            ("matvec_ms", "matvec ms", ".3f"),
        ],
    )
    print("wrote", benchlib.write_json("stages", record(), args.out, args.tag))


if __name__ == "__main__":
    main()
