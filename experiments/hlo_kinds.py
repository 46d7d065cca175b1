"""How XLA:GPU splits an MJX program into kernels, without a GPU (issue #3): compile
``mjx``'s constraint solver (or a whole env step) for an H100 on this machine through a
deviceless CUDA topology (``jax.experimental.topologies`` with a target config,
``experiments/gpu/h100.txtpb``) and count the optimised HLO's fusions by emitter kind
(``kLoop``: elementwise loops, reductions inlined; ``kInput``: reduction and tiled-transpose
kernels; ``kCustom``: GEMM fusions) and its library calls.

It told why Push and Fall run at half the plain ant's rate on the GPU: the fusion kinds of
the solve depend on nv alone, and at nv 16 (the block's two slides) the solver's length-nv
row reductions become reduction kernels (``envs.ant.padding_dofs``). A count, not a timing:
the GPU measures what each kind costs (``experiments/gpu/run_contacts.sh``).

Needs jax's CUDA plugin, e.g. a Python 3.12 venv with ``pip install "jax[cuda12]==0.11.2"
mujoco-mjx==3.17.0 brax==0.14.2`` (the GPU image's jax), run from the repo root:

    /path/to/venv/bin/python -m experiments.hlo_kinds --models ant,antpush:padded,antpush:unpadded
    /path/to/venv/bin/python -m experiments.hlo_kinds --program step --models antpush:padded
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import sys
from pathlib import Path

TARGET_CONFIG = Path(__file__).parent / "gpu" / "h100.txtpb"
PROGRAMS = ("solve", "step")
KINDS = ("kLoop", "kInput", "kCustom")


def fusion_kinds(hlo_text: str) -> dict[str, int]:
    """Fusions of an optimised HLO module by emitter kind (``KINDS``, zero if absent) and its
    library calls by custom-call target."""
    kinds = collections.Counter(re.findall(r"kind=(k\w+)", hlo_text))
    calls = collections.Counter(re.findall(r'custom_call_target="([^"]+)"', hlo_text))
    return {**{k: kinds.get(k, 0) for k in KINDS}, **dict(calls)}


def h100_sharding():
    """A replicated sharding on one compile-only H100 (no device needed). Raises
    ``RuntimeError`` naming the missing CUDA plugin."""
    from jax.experimental import topologies
    from jax.sharding import NamedSharding, PartitionSpec

    try:
        topology = topologies.get_topology_desc(
            platform="cuda", topology="1x1x1", target_config=TARGET_CONFIG.read_text()
        )
    except Exception as err:  # no plugin: RuntimeError / NotImplementedError by jax version
        raise RuntimeError(
            f"no deviceless CUDA topology ({err}); install jax's CUDA plugin, "
            '"jax[cuda12]", in a Python 3.12 venv'
        ) from err
    mesh = topologies.make_mesh(topology, (1,), ("x",))
    return NamedSharding(mesh, PartitionSpec())


def program(spec: str, kind: str, envs_n: int, sharding):
    """``(hlo_text, nv)``: ``kind`` ("solve": ``solver.solve`` on the output of
    ``mjx.forward``; "step": the env's control step) vmapped over ``envs_n`` envs of the
    model ``spec`` (``task[:variant]``, variants of :mod:`experiments.bench_contacts`),
    compiled for the H100 at the highest matmul precision, as the physics runs. "solve"
    takes the Newton loop the GPU runs (``solver_loop="auto"`` resolved for CUDA: the scan);
    "step" resolves it on this host's backend (the CPU's while_loop) unless the variant
    names one (``task:scan_loop``)."""
    import jax
    from mujoco.mjx._src import forward, solver

    from envs.base import mjx_linalg, resolve_solver_loop, solver_loop
    from experiments.bench_contacts import variant_setup
    from experiments.bench_stages import parse_model

    task, variant = parse_model(spec)
    env, mj_model, model, data = variant_setup(task, variant, 1)

    def spec_of(x):
        return jax.ShapeDtypeStruct((envs_n, *x.shape[1:]), x.dtype, sharding=sharding)

    loop = resolve_solver_loop(env.physics.solver_loop, "cuda")
    with (
        jax.default_matmul_precision("highest"),
        mjx_linalg(env.physics.linalg),
        solver_loop(loop, model.opt.iterations),  # "step": physics_frames sets its own
    ):
        if kind == "solve":
            forwarded = jax.eval_shape(jax.vmap(lambda d: forward.forward(model, d)), data)
            fn, args = jax.vmap(lambda d: solver.solve(model, d)), (forwarded,)
        else:
            state = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.key(0), 1))
            action = jax.ShapeDtypeStruct((1, env.action_size), jax.numpy.float32)
            fn, args = jax.vmap(env.step), (state, action)
        args = jax.tree.map(spec_of, args)
        text = jax.jit(fn).trace(*args).lower().compile().as_text()
    return text, int(mj_model.nv)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", default="ant,antpush:padded,antpush:unpadded")
    parser.add_argument("--program", default="solve", choices=PROGRAMS)
    parser.add_argument("--envs", type=int, default=4096)
    parser.add_argument("--out", type=Path, default=Path("results/bench"))
    args = parser.parse_args(argv)
    if "jax" not in sys.modules:
        # The CUDA plugin's topology factory needs no device, but initialising the plugin as
        # a backend needs a driver: run on the CPU backend, compile for the topology.
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax

    from experiments.bench_stages import parse_model

    models = [m for m in args.models.split(",") if m]
    for m in models:
        try:
            parse_model(m)
        except ValueError as err:
            parser.error(f"--models: {err}")
    if args.envs < 1:
        parser.error("--envs must be >= 1")
    try:
        sharding = h100_sharding()
    except RuntimeError as err:
        parser.error(str(err))
    rows = []
    for m in models:
        text, nv = program(m, args.program, args.envs, sharding)
        rows.append({"model": m, "nv": nv, **fusion_kinds(text)})
        print(rows[-1], flush=True)
    record = {
        "benchmark": "hlo_kinds",
        "program": args.program,
        "envs": args.envs,
        "target": TARGET_CONFIG.name,
        "rows": rows,
        "versions": {"jax": jax.__version__},
    }
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"hlo-kinds-h100-{args.program}.json"
    path.write_text(json.dumps(record, indent=2) + "\n")
    print(f"{'model':>24} {'nv':>3} " + " ".join(f"{k:>7}" for k in KINDS))
    for r in rows:
        print(f"{r['model']:>24} {r['nv']:>3} " + " ".join(f"{r[k]:>7}" for k in KINDS))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
