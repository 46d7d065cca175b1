"""Where a maze's physics time goes (issue #3): one ``mjx.step`` (one RK4 frame) of N envs for
the full model and for variants with groups of the block's candidate pairs switched off, the
plain ant in the same run. A diagnostic, not a physics option: the variants
drop contacts that matter (the block would pass through walls), they only price them.

Variants (applied to the compiled ``MjModel`` before ``mjx.put_model``):

- ``full``: the task as built.
- ``no_block_border``: the movable block stops touching the border planes (the ant still does).
- ``no_block_floor``: the block stops touching the floor.
- ``no_block_walls``: the block stops touching the wall boxes and border planes (box–box).
- ``no_block``: the block touches nothing (its pairs with the ant too).

    python -m experiments.bench_contacts              # CPU: antmaze, antpush, antfall, N 64
    python -m experiments.bench_contacts --envs 4096 --tasks antpush   # GPU
"""

from __future__ import annotations

import argparse
import copy

import jax
import mujoco
from mujoco import mjx

import envs
from envs.maze import BIT_FLOOR, BIT_WALL
from experiments import benchlib

VARIANTS = ("full", "no_block_border", "no_block_floor", "no_block_walls", "no_block")
BIT_BORDER = 16  # a fresh bit for the border planes in the variants that split them off


def variant_model(mj_model: mujoco.MjModel, variant: str) -> mujoco.MjModel:
    """A copy of ``mj_model`` with the ``variant``'s block pairs switched off."""
    if variant not in VARIANTS:
        raise ValueError(f"variant {variant!r}; allowed: {', '.join(VARIANTS)}")
    m = copy.deepcopy(mj_model)
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or "" for i in range(m.ngeom)]
    blocks = [i for i, n in enumerate(names) if n.startswith("block") and n.endswith("_geom")]
    if variant == "no_block_border":
        for i, n in enumerate(names):
            if n.startswith("border_"):
                m.geom_conaffinity[i] = BIT_BORDER
            elif m.geom_contype[i] & BIT_WALL and i not in blocks:  # the ant's wall geoms
                m.geom_contype[i] |= BIT_BORDER
    for i in blocks:
        if variant == "no_block_floor":
            m.geom_contype[i] &= ~BIT_FLOOR
        elif variant == "no_block_walls":
            m.geom_contype[i] &= ~BIT_WALL
        elif variant == "no_block":
            m.geom_contype[i] = 0
            m.geom_conaffinity[i] = 0
    return m


def warm_states(env, n: int, warm_steps: int = 20):
    """``mjx.Data [n]`` after ``warm_steps`` frames of the full model from ``n`` resets (so
    contacts are realistic); computed once per task and shared by its variants."""
    full = mjx.put_model(env.mj_model)
    data = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), n)).pipeline_state

    def frames(d):
        return jax.lax.fori_loop(0, warm_steps, lambda _, d: mjx.step(full, d), d)

    return jax.jit(jax.vmap(frames))(data)


def measure(env, variant: str, data, repeats: int) -> dict:
    """Milliseconds per ``mjx.step`` of the envs in ``data`` (a scan of 10, median of
    ``repeats``) for ``env``'s model with ``variant`` applied."""
    model = mjx.put_model(variant_model(env.mj_model, variant))
    step = jax.vmap(lambda d: mjx.step(model, d))
    reps = 10

    def chain(d):
        return jax.lax.scan(lambda d, _: (step(d), None), d, None, length=reps)[0]

    t_step = benchlib.time_compiled(chain, data, repeats=repeats)
    return {"step_ms": 1e3 * t_step["median_s"] / reps, "compile_s": t_step["compile_s"]}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", default="antmaze,antpush,antfall")
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default=None)
    parser.add_argument("--tag", default="")
    args = parser.parse_args(argv)
    benchlib.no_compilation_cache()
    tasks = [t for t in args.tasks.split(",") if t]
    variants = [v for v in args.variants.split(",") if v]
    bad_tasks = [t for t in tasks if t not in envs.names()]
    bad_variants = [v for v in variants if v not in VARIANTS]
    if bad_tasks:
        parser.error(f"--tasks {','.join(bad_tasks)}: allowed {', '.join(envs.names())}")
    if bad_variants:
        parser.error(f"--variants {','.join(bad_variants)}: allowed {', '.join(VARIANTS)}")
    if args.envs < 1 or args.repeats < 1:
        parser.error("--envs and --repeats must be >= 1")
    rows = []

    def record():
        return {
            "benchmark": "contacts",
            "envs": args.envs,
            "rows": rows,
            "environment": benchlib.environment(),
        }

    ant_env = envs.make("ant")
    ant = measure(ant_env, "full", warm_states(ant_env, args.envs), args.repeats)
    rows.append({"task": "ant", "variant": "full", **ant, "of_ant": 1.0})
    print(rows[-1], flush=True)
    for task in tasks:
        env = envs.make(task)
        data = warm_states(env, args.envs)
        for variant in variants:
            r = measure(env, variant, data, args.repeats)
            rows.append(
                {"task": task, "variant": variant, **r, "of_ant": ant["step_ms"] / r["step_ms"]}
            )
            print(rows[-1], flush=True)
            benchlib.write_json("contacts", record(), args.out, args.tag)  # partial rows survive
    print(
        f"\none mjx.step (one RK4 frame) of {args.envs} envs, ms "
        f"({jax.devices()[0].device_kind}); 'x ant' = plain-ant step time / this step time"
    )
    benchlib.print_table(
        rows,
        [
            ("task", "task", "s"),
            ("variant", "variant", "s"),
            ("step_ms", "step ms", ".2f"),
            ("of_ant", "x ant", ".2f"),
            ("compile_s", "compile s", ".1f"),
        ],
    )
    print("wrote", benchlib.write_json("contacts", record(), args.out, args.tag))


if __name__ == "__main__":
    main()
