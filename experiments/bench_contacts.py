"""Where a maze's physics time goes (issue #3): one ``mjx.step`` (one RK4 frame) of N envs for
the full model and for variants with groups of the block's candidate pairs switched off, the
plain ant in the same run. A diagnostic, not a physics option: the variants
drop contacts that matter (the block would pass through walls), they only price them.

Variants (applied to the compiled ``MjModel`` before ``mjx.put_model``):

- ``full``: the task as built (the block's contacts in the default ``"point"``
  representation: its centre against inflated walls and platforms, ``envs.maze.blocks_xml``).
- ``block_box`` (a physics option): ``block_contacts="box"``, the block's own box against
  walls, platforms and floor (box–box and plane–box pairs); the ``no_block_*`` diagnostics
  below price groups of this model's pairs.
- ``no_block_border``: the movable block stops touching the border planes (the ant still does).
- ``no_block_floor``: the block stops touching the floor.
- ``no_block_walls``: the block stops touching the wall boxes and border planes (box–box).
- ``no_block``: the block touches nothing (its pairs with the ant too).
- ``static_block``: the block's slide joints removed (a static box welded to the world, nv
  the plain ant's 14, or 15 with the padding DOF): the ant still touches it, the block's
  own pairs with walls and floor drop (MuJoCo skips pairs of two static bodies). Against
  ``no_block`` (the DOFs stay, every block contact goes) it tells the block's two DOFs from
  its contacts.
- ``soft_solimp``: every geom's solimp set to the mazes' without blocks (.8, .8, .01)
  instead of (.995, .995, .01): prices the stiffer contacts' solver iterations.
- ``fused_linalg`` (a physics option): ``linalg="fused"``, MJX's dense Cholesky of the mass
  matrix and the Newton Hessian, and the Hessian's ``Jᵀ D J``, as fused elementwise code
  (``envs.linalg``, ``envs.base``) instead of LAPACK/cuSOLVER/cuBLAS calls and a ``dot``;
  the block's two DOFs make those matrices 16 x 16.
- ``nested_slides``: each block's two slide joints on two nested bodies (an outer body of
  1e-9 mass sliding in x, the block sliding in y inside it), one joint per body as in the
  ant's legs: same nq and nv, a tree one level deeper. Prices MJX's grouping of a body with
  two joints against bodies with one.
- ``padded``, ``unpadded`` (a physics option): ``dof_padding="always"`` / ``"none"``,
  Push's and Fall's nv 16 with and without the inert 17th DOF that ``"auto"`` appends on
  GPUs (``envs.ant.padding_dofs``); one of them is ``full``.
- ``while_loop``, ``scan_loop`` (a physics option): ``solver_loop="while"`` / ``"scan"``,
  MJX's Newton iterations as its ``while_loop`` or as a scan of ``solver_iterations`` steps
  (``envs.base.solver_loop``; ``"auto"``, in ``full``, is the scan on GPUs).
- ``torso_feet``, ``block_legs``, ``all_legs`` (physics options): ``wall_contacts`` the
  torso and foot tips alone, every leg capsule also touching the movable block (the
  default, as ``full``; not in the default ``--variants``), and every ant geom touching
  walls, platforms and blocks (the original's).
- ``stiff_tips`` (a physics option): ``"torso_feet"`` with ``block_impedance=0.9995``, a
  stiffer ant–block contact instead of the legs' (README "Choices").
- ``no_ant_walls``: the ant's spheres (torso, foot tips) stop touching the wall boxes
  (sphere–box pairs; the border planes, the block and the floor stay).
- ``pairs<K>`` (a physics option, not a diagnostic): MJX's broad phase keeps the ``K``
  nearest pairs (bounding spheres) of each collision type (``max_geom_pairs=K``).
- ``points<K>`` (a physics option): the ``K`` deepest contacts per condim are kept
  (``max_contact_points=K``; the default is 24).

    python -m experiments.bench_contacts              # CPU: antmaze, antpush, antfall, N 64
    python -m experiments.bench_contacts --envs 4096 --tasks antpush   # GPU
"""

from __future__ import annotations

import argparse
import copy
import functools
import re
import time

import jax
import mujoco
from mujoco import mjx

import envs
from envs.base import mjx_linalg, resolve_solver_loop, solver_loop
from envs.maze import BIT_FLOOR, BIT_WALL
from experiments import benchlib

VARIANTS = (
    "full",
    "block_box",
    "no_block_border",
    "no_block_floor",
    "no_block_walls",
    "no_block",
    "no_ant_walls",
    "soft_solimp",
    "static_block",
    "fused_linalg",
    "nested_slides",
    "padded",
    "unpadded",
    "while_loop",
    "scan_loop",
    "torso_feet",
    "all_legs",
    "stiff_tips",
)
PADDINGS = {"padded": "always", "unpadded": "none"}  # envs.ant.padding_dofs
SOLVER_LOOP_VARIANTS = {"while_loop": "while", "scan_loop": "scan"}  # envs.base.solver_loop
WALL_CONTACT_VARIANTS = {"torso_feet": "torso_feet", "block_legs": "block_legs", "all_legs": "all"}
OPTION_VARIANTS = {"pairs": "max_geom_pairs", "points": "max_contact_points"}
BIT_BORDER = 32  # a fresh bit for the border planes in the variants that split them off
BIT_BLOCK_WALL = 64  # a fresh bit: wall boxes that only the block touches (no_ant_walls)
BOX_DIAGNOSTICS = ("no_block_border", "no_block_floor", "no_block_walls", "no_block")
MODEL_EDITS = (*BOX_DIAGNOSTICS, "no_ant_walls", "soft_solimp")  # variants that edit the model
XML_EDITS = ("static_block", "nested_slides")  # variants that rebuild the model from its MJCF


def variant_options(variant: str) -> dict:
    """``envs.make`` physics options of a variant (``pairs<K>``, ``points<K>``, ``block_box``
    and the box model's diagnostics), else ``{}``; a ValueError names the allowed variants."""
    for prefix, option in OPTION_VARIANTS.items():
        if variant.startswith(prefix) and variant[len(prefix) :].isdigit():
            k = int(variant[len(prefix) :])
            if k >= 1:
                return {option: k}
    if variant == "block_box" or variant in BOX_DIAGNOSTICS:
        return {"block_contacts": "box"}
    if variant == "fused_linalg":
        return {"linalg": "fused"}
    if variant in PADDINGS:
        return {"dof_padding": PADDINGS[variant]}
    if variant in SOLVER_LOOP_VARIANTS:
        return {"solver_loop": SOLVER_LOOP_VARIANTS[variant]}
    if variant in WALL_CONTACT_VARIANTS:
        return {"wall_contacts": WALL_CONTACT_VARIANTS[variant]}
    if variant == "stiff_tips":
        return {"wall_contacts": "torso_feet", "block_impedance": 0.9995}
    if variant in VARIANTS:
        return {}
    raise ValueError(
        f"variant {variant!r}; allowed: {', '.join(VARIANTS)}, "
        + ", ".join(f"{p}<K> (K >= 1)" for p in OPTION_VARIANTS)
    )


BLOCK_JOINT = re.compile(r'<joint name="block\d+_[xyz]"[^>]*/>')


def static_block_model(xml: str) -> mujoco.MjModel:
    """The model of ``xml`` (a task's MJCF) with the movable blocks' slide joints removed."""
    stripped, n = BLOCK_JOINT.subn("", xml)
    if n == 0:
        raise ValueError("static_block: the task has no movable block")
    return mujoco.MjModel.from_xml_string(stripped)


BLOCK_BODY = re.compile(
    r'<body name="(block\d+)" (pos="[^"]*")>(<joint name="block\d+_x"[^>]*/>)'
    r'(<joint name="block\d+_y"[^>]*/>)(.*?)</body>',
    re.S,
)


def nested_slides_model(xml: str) -> mujoco.MjModel:
    """The model of ``xml`` with each XY block's slides on two nested bodies (x outside)."""

    def nest(mo):
        name, pos, joint_x, joint_y, geoms = mo.groups()
        massless = '<inertial pos="0 0 0" mass="1e-9" diaginertia="1e-9 1e-9 1e-9"/>'
        return (
            f'<body name="{name}_x" {pos}>{massless}{joint_x}'
            f'<body name="{name}">{joint_y}{geoms}</body></body>'
        )

    nested, n = BLOCK_BODY.subn(nest, xml)
    if n == 0:
        raise ValueError("nested_slides: the task has no block sliding in x and y")
    return mujoco.MjModel.from_xml_string(nested)


def variant_model(mj_model: mujoco.MjModel, variant: str, xml: str = "") -> mujoco.MjModel:
    """A copy of ``mj_model`` with the ``variant``'s block pairs switched off (``xml``: the
    task's MJCF, for ``static_block`` and ``nested_slides``, which change the model's joints
    and bodies)."""
    variant_options(variant)  # a ValueError for an unknown variant
    if variant == "static_block":
        return static_block_model(xml)
    if variant == "nested_slides":
        return nested_slides_model(xml)
    if variant not in MODEL_EDITS:
        return copy.deepcopy(mj_model)  # as built, or an option already in the env's model
    m = copy.deepcopy(mj_model)
    if variant == "soft_solimp":
        m.geom_solimp[:, :3] = (0.8, 0.8, 0.01)
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or "" for i in range(m.ngeom)]
    blocks = [i for i, n in enumerate(names) if n.startswith("block") and n.endswith("_geom")]
    if variant == "no_block_border":
        for i, n in enumerate(names):
            if n.startswith("border_"):
                m.geom_conaffinity[i] = BIT_BORDER
            elif m.geom_contype[i] & BIT_WALL and i not in blocks:  # the ant's wall geoms
                m.geom_contype[i] |= BIT_BORDER
    if variant == "no_ant_walls":
        for i, n in enumerate(names):
            if n.startswith("wall_") and not n.startswith("wall_visual"):
                m.geom_conaffinity[i] = BIT_BLOCK_WALL
        for i in blocks:  # the block's box, where it touches walls ("box" model)
            if m.geom_contype[i] & BIT_WALL:
                m.geom_contype[i] |= BIT_BLOCK_WALL
    for i in blocks:
        if variant == "no_block_floor":
            m.geom_contype[i] &= ~BIT_FLOOR
        elif variant == "no_block_walls":
            m.geom_contype[i] &= ~BIT_WALL
        elif variant == "no_block":
            m.geom_contype[i] = 0
            m.geom_conaffinity[i] = 0
    return m


REPS = 10  # mjx.step calls per timed program


def variant_setup(task: str, variant: str, n: int):
    """``(env, mj_model, mjx_model, data)``: ``task``'s env and its model with ``variant``
    applied, and ``n`` reset states in that model's layout (``static_block`` drops the
    blocks' coordinates, which come last; ``nested_slides`` has one more body)."""
    env = envs.make(task, **variant_options(variant))
    mj_model = variant_model(env.mj_model, variant, getattr(env, "xml", ""))
    model = mjx.put_model(mj_model)
    data = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), n)).pipeline_state
    if (mj_model.nv, mj_model.nbody) != (env.mj_model.nv, env.mj_model.nbody):

        def own(d):
            return mjx.make_data(model).replace(
                qpos=d.qpos[: mj_model.nq], qvel=d.qvel[: mj_model.nv], ctrl=d.ctrl
            )

        data = jax.vmap(own)(data)
    return env, mj_model, model, data


def variant_program(task: str, variant: str, n: int):
    """``(compiled, compile_s, reset_data)``: ``REPS`` ``mjx.step`` calls of ``n`` envs of
    ``task``'s model with ``variant`` applied, compiled for ``n`` reset states."""
    env, _, model, data = variant_setup(task, variant, n)
    step = jax.vmap(lambda d: mjx.step(model, d))

    def chain(d):
        return jax.lax.scan(lambda d, _: (step(d), None), d, None, length=REPS)[0]

    # traced here: mjx.step directly, no physics_frames, so its settings are applied here
    loop = resolve_solver_loop(env.physics.solver_loop)
    with mjx_linalg(env.physics.linalg), solver_loop(loop, model.opt.iterations):
        compiled, compile_s = benchlib.compile_fn(chain, data)
    return compiled, compile_s, data


def _shapes(tree):
    return [(x.shape, x.dtype) for x in jax.tree_util.tree_leaves(tree)]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", default="antmaze,antpush,antfall")
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default=None)
    parser.add_argument("--tag", default="")
    parser.add_argument(
        "--compile-threads",
        default="auto",
        help="programs compiled side by side (auto: one per program on accelerators, 1 on the CPU)",
    )
    args = parser.parse_args(argv)
    tasks = [t for t in args.tasks.split(",") if t]
    variants = [v for v in args.variants.split(",") if v]
    bad_tasks = [t for t in tasks if t not in envs.names()]
    if bad_tasks:
        parser.error(f"--tasks {','.join(bad_tasks)}: allowed {', '.join(envs.names())}")
    for v in variants:
        try:
            variant_options(v)
        except ValueError as e:
            parser.error(f"--variants: {e}")
    # Variants a task cannot take (a block edit or block option on a maze without one):
    # named ones are an error before any compile starts; the default list skips them.
    skipped = set()
    for t in tasks:
        xml = getattr(envs.make(t), "xml", "")
        for v in variants:
            try:
                if v in XML_EDITS:
                    variant_model(None, v, xml)
                elif "block_impedance" in variant_options(v):
                    envs.make(t, **variant_options(v))
            except ValueError as e:
                if args.variants != ",".join(VARIANTS):
                    parser.error(f"--tasks {t} --variants {v}: {e}")
                skipped.add((t, v))
    if skipped:
        print("skipped (no such block): " + ", ".join(f"{t} {v}" for t, v in sorted(skipped)))
    if args.envs < 1 or args.repeats < 1:
        parser.error("--envs and --repeats must be >= 1")
    try:
        benchlib.compile_threads(args.compile_threads, 1)
    except ValueError as e:
        parser.error(str(e))
    benchlib.no_compilation_cache()  # after the argument checks: a usage error leaves it on
    rows = []

    def record():
        return {
            "benchmark": "contacts",
            "envs": args.envs,
            "rows": rows,
            "compile_wall_s": compile_wall_s,
            "environment": benchlib.environment(),
        }

    names = [("ant", "full")]
    names += [(t, v) for t in tasks for v in variants if v != "full" and (t, v) not in skipped]
    names += [(t, "full") for t in tasks]
    jobs = {name: functools.partial(variant_program, *name, args.envs) for name in set(names)}
    threads = benchlib.compile_threads(args.compile_threads, len(jobs))
    start = time.perf_counter()
    programs = benchlib.compile_all(jobs, threads)
    compile_wall_s = time.perf_counter() - start
    print(f"compiled {len(jobs)} programs in {compile_wall_s:.1f} s ({threads} threads)")

    def warm(name):
        """States after 2 x REPS frames of the task as built (so contacts are realistic),
        shared by its variants; a variant whose contact arrays differ warms itself."""
        task, variant = name
        full, _, data = programs[(task, "full")]
        own, _, own_data = programs[name]
        if _shapes(own_data) == _shapes(data):
            return full(full(data))
        return own(own(own_data))

    ant_ms = None
    # the plain ant first (the ratios' base), each row once (--tasks may name "ant" too)
    for name in dict.fromkeys([("ant", "full")] + [(t, v) for t in tasks for v in variants]):
        compiled, compile_s, _ = programs[name]
        t = benchlib.time_call(compiled, warm(name), repeats=args.repeats, compile_s=compile_s)
        step_ms = 1e3 * t["median_s"] / REPS
        ant_ms = ant_ms or step_ms
        rows.append(
            {
                "task": name[0],
                "variant": name[1],
                "step_ms": step_ms,
                "compile_s": compile_s,
                "of_ant": ant_ms / step_ms,
            }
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
