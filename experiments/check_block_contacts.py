"""``python -m experiments.check_block_contacts``: Push's block under the ant's contact options.

Two scenes of AntPush, each 30 s (1 500 frames) of a steady force on the torso, in MuJoCo's
C engine and in MJX (one vmapped program per option, MJX's contact cap included):

- ``press``: the block held in the goal's cell (0, 8), the torso below it at (0, 5.3),
  pushed +y; reported, the torso's y (a success from 6.5: within 1.5 of the goal). With
  soft contacts the torso sinks into the 0.0002 kg block (README "Choices").
- ``push``: the block in its home cell (0, 4), the torso west of it at (-2.4, 4), pushed
  +x: the solution's move; reported, the block's x offset.

Options (``envs.make`` physics): ``block_legs`` (the default), ``all`` (every ant geom, the
original's), ``torso_feet`` (the foot tips alone touch the block, the default before the
thirty-ninth session), ``stiff_tips`` (``torso_feet`` with ``block_impedance`` 0.9995) and
``block_legs_uncapped`` (no MJX contact cap). Prints a table, writes JSON under
``results/bench/``.

    python -m experiments.check_block_contacts            # C engine and MJX (CPU: ≈ 5 min)
    python -m experiments.check_block_contacts --no-mjx   # C engine only (seconds)
"""

from __future__ import annotations

import argparse

import mujoco
import numpy as np

import envs
from envs.maze_env import SUCCESS_RADIUS
from experiments import benchlib

FRAMES = 1500  # 30 s at the 0.02 s timestep
SCENES = (("press", 10.0), ("press", 20.0), ("push", 5.0), ("push", 8.0))
OPTIONS = {
    "block_legs": {},
    "all": {"wall_contacts": "all"},
    "torso_feet": {"wall_contacts": "torso_feet"},
    "stiff_tips": {"wall_contacts": "torso_feet", "block_impedance": 0.9995},
    "block_legs_uncapped": {"max_contact_points": -1},
}
SUCCESS_FROM_Y = 8.0 - SUCCESS_RADIUS  # the goal (0, 8) less the success radius


def scene(model: mujoco.MjModel, kind: str, force: float) -> mujoco.MjData:
    """The start of scene ``kind`` ("press" or "push") with ``force`` newtons on the torso."""
    if kind not in ("press", "push"):
        raise ValueError(f"scene {kind!r}; allowed: press, push")
    block = model.jnt_qposadr[model.joint("block0_x").id]
    data = mujoco.MjData(model)
    torso = model.body("torso").id
    if kind == "press":
        data.qpos[:3] = [0.0, 5.3, 0.75]
        data.qpos[block : block + 2] = [0.0, 4.0]  # the slides' offsets from the home cell
        data.xfrc_applied[torso, 1] = force
    else:
        data.qpos[:3] = [-2.4, 4.0, 0.75]
        data.xfrc_applied[torso, 0] = force
    return data


def readout(model: mujoco.MjModel, qpos: np.ndarray) -> dict:
    """``torso_y``, ``block_x``, ``block_y`` (the block's centre) of a Push ``qpos``."""
    block = model.jnt_qposadr[model.joint("block0_x").id]
    return {
        "torso_y": float(qpos[1]),
        "block_x": float(qpos[block]),
        "block_y": float(qpos[block + 1] + 4.0),
    }


def c_engine(kind: str, force: float, frames: int = FRAMES, **options) -> dict:
    """:func:`readout` after ``frames`` C-engine steps of the scene, on ``envs.make("antpush",
    **options)``'s model."""
    model = envs.make("antpush", **options).mj_model
    data = scene(model, kind, force)
    for _ in range(frames):
        mujoco.mj_step(model, data)
    return readout(model, data.qpos)


def mjx_all_scenes(frames: int = FRAMES, **options) -> list[dict]:
    """:func:`readout` of every scene in ``SCENES`` after ``frames`` MJX steps, one vmapped
    program stepped as the env steps (``envs.base.physics_frames`` with the env's physics
    settings; no inert DOF, so the layout is the C engine's)."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    from envs import base

    env = envs.make("antpush", dof_padding="none", **options)
    model, p = env.mj_model, env.physics
    mx = mjx.put_model(model)
    starts = []
    for kind, force in SCENES:
        data = scene(model, kind, force)
        mujoco.mj_forward(model, data)
        starts.append(mjx.put_data(model, data))
    batch = jax.tree.map(lambda *x: jnp.stack(x), *starts)

    def run(d):
        settings = (p.matmul_precision, p.rk4_unroll, p.linalg, p.solver_loop)
        return base.physics_frames(mx, d, frames, *settings)

    qpos = np.asarray(jax.jit(jax.vmap(run))(batch).qpos)
    return [readout(model, q) for q in qpos]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--options", default=",".join(OPTIONS), help="comma-separated")
    parser.add_argument("--mjx", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--out", default=None, help="folder for the JSON (results/bench)")
    args = parser.parse_args(argv)
    names = [n for n in args.options.split(",") if n]
    bad = [n for n in names if n not in OPTIONS]
    if bad or not names:
        parser.error(f"--options {','.join(bad) or '(none)'}; allowed: {', '.join(OPTIONS)}")
    env = benchlib.environment()
    rows = []
    for name in names:
        sim = mjx_all_scenes(**OPTIONS[name]) if args.mjx else [None] * len(SCENES)
        for (kind, force), m in zip(SCENES, sim, strict=True):
            key = "torso_y" if kind == "press" else "block_x"
            c = c_engine(kind, force, **OPTIONS[name])
            rows.append(
                {
                    "option": name,
                    "scene": kind,
                    "force_n": force,
                    "reported": key,
                    "c_engine": c[key],
                    "mjx": m[key] if m else float("nan"),
                    "c_block_y": c["block_y"],
                }
            )
            print(rows[-1], flush=True)
    record = {"benchmark": "block_contacts", "environment": env, "rows": rows}
    path = benchlib.write_json("block_contacts", record, args.out, "" if args.mjx else "c-engine")
    print(
        f"\nPush's block scenes, {FRAMES} frames (torso y in press: success from {SUCCESS_FROM_Y})"
    )
    benchlib.print_table(
        rows,
        [
            ("option", "option", "s"),
            ("scene", "scene", "s"),
            ("force_n", "force N", ".0f"),
            ("reported", "value", "s"),
            ("c_engine", "C engine", ".3f"),
            ("mjx", "MJX", ".3f"),
        ],
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
