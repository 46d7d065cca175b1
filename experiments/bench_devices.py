"""make bench-devices: the trainer's env steps/s against the number of devices (issue #9), one
program per device count, in the same run, as a ratio to one device.

Each row trains the same config (default: flat SAC on ``antmaze``, 2 seeds × 16 envs, 8
updates of batch 256 per training step) with ``--devices D``: the ``("seeds", "envs")``
mesh of :func:`hlps_jax.config.mesh_shape` (seeds over ``gcd(seeds, D)`` devices, each
seed's envs over the rest). Timed like ``make bench-train``: one compiled full interval
after a warm-up interval, evaluation excluded, env steps/s summed over seeds.

On the CPU the devices are XLA's forced host devices (``make bench-devices`` sets
``XLA_FLAGS=--xla_force_host_platform_device_count=2``): they share the machine's cores, so
the row shows what the sharding costs, not a speed-up. On a multi-GPU host:

    python -m experiments.bench_devices --devices 1,2,4,8 --seeds 8 --envs 256
"""

from __future__ import annotations

import argparse
import time

import jax

from experiments import benchlib
from experiments.bench_train import _config


def measure(task: str, agent: str, n: int, batch: int, updates: int, seeds: int, steps: int,
            devices: int) -> dict:  # fmt: skip
    """Env steps/s (all seeds) of the compiled interval program on ``devices`` devices."""
    from hlps_jax.config import mesh_shape, with_overrides
    from hlps_jax.train import Programs

    cfg = _config(task, n, batch, updates, seeds, steps)
    cfg = with_overrides(cfg, {"agent": agent, "devices": str(devices)})
    programs = Programs(cfg)  # the config's env (xy noise 0.1, as bench-train)
    t0 = time.perf_counter()
    state = programs.place(programs.init(jax.random.PRNGKey(0)))
    interval, _ = programs.compiled(state, evaluation=False)
    compile_s = time.perf_counter() - t0
    state, _, timing = benchlib.time_interval(interval, state, steps)
    dt = timing["median_s"]  # of three calls
    return {
        "devices": devices,
        "mesh": "x".join(map(str, mesh_shape(seeds, n, devices))),
        "sps": steps * n * seeds / dt,
        "compile_s": compile_s,
        "timed_s": dt,
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="antmaze")
    parser.add_argument("--agent", default="sac", choices=["sac", "hlps"])
    parser.add_argument("--devices", default="1,2", help="comma list of device counts")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--envs", type=int, default=16, help="N envs per seed")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--updates", type=int, default=8, help="gradient updates per env step")
    parser.add_argument("--steps", type=int, default=20, help="timed training steps")
    parser.add_argument("--out", default=None)
    parser.add_argument("--tag", default="")
    args = parser.parse_args(argv)
    from hlps_jax.config import mesh_shape

    try:
        counts = [int(x) for x in args.devices.split(",") if x]
    except ValueError:
        parser.error(f"--devices {args.devices!r}: allowed a comma list of integers >= 1")
    available = len(jax.devices())
    for d in counts:
        if not 1 <= d <= available:
            parser.error(
                f"--devices {d}: {available} {jax.default_backend()} device(s) here; allowed "
                f"1..{available} (on the CPU, set XLA_FLAGS="
                "--xla_force_host_platform_device_count=K before starting)"
            )
        try:
            mesh_shape(args.seeds, args.envs, d)
        except ValueError as e:
            parser.error(str(e))
    benchlib.no_compilation_cache()
    rows = []
    for d in counts:
        r = measure(
            args.task, args.agent, args.envs, args.batch, args.updates, args.seeds, args.steps, d
        )
        r["x_one"] = r["sps"] / rows[0]["sps"] if rows else 1.0
        rows.append(r)
        print(rows[-1], flush=True)
        record = {
            "benchmark": "devices",
            "task": args.task,
            "agent": args.agent,
            "seeds": args.seeds,
            "envs": args.envs,
            "batch": args.batch,
            "updates": args.updates,
            "rows": rows,
            "environment": benchlib.environment(),
        }
        benchlib.write_json("devices", record, args.out, args.tag)  # partial rows survive
    print(
        f"\n{args.agent} on {args.task}, {args.seeds} seeds x {args.envs} envs, {args.updates} "
        f"updates of batch {args.batch} per training step ({jax.devices()[0].device_kind})"
    )
    benchlib.print_table(
        rows,
        [
            ("devices", "devices", "d"),
            ("mesh", "mesh (seeds x envs)", "s"),
            ("sps", "env steps/s", ".0f"),
            ("x_one", "x 1 device", ".2f"),
            ("compile_s", "compile s", ".1f"),
        ],
    )
    print("wrote", benchlib.write_json("devices", record, args.out, args.tag))


if __name__ == "__main__":
    main()
