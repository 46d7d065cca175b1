"""MJX Ant task suite: ``antmaze``, ``antmaze_large``, ``antpush``, ``antfall``,
``antfourrooms`` (and ``ant``, the plain ant with no maze, a throughput ceiling), plus two
point masses with no physics engine for fast learning checks: ``point`` (an open square) and
``pointmaze`` (the U-maze of ``antmaze``: same layout, goals, success radius and rewards),
and the PETS 7-DOF arm tasks ``reacher7dof`` and ``pusher7dof`` (:mod:`envs.arm7dof`).

>>> import envs
>>> env = envs.make("antmaze", reward="dense", xy_noise=0.1)
>>> state = env.reset(jax.random.PRNGKey(0))
"""

from __future__ import annotations

import dataclasses
import inspect

from envs.ant import Physics
from envs.arm7dof import Arm7DofEnv
from envs.maze_env import AntMazeEnv
from envs.point import PointEnv
from envs.pointmaze import PointMazeEnv
from envs.tasks import TASKS
from envs.wrappers import RevealXY, VmapAutoReset, stagger_episodes

__all__ = [
    "AntMazeEnv",
    "Arm7DofEnv",
    "Physics",
    "PointEnv",
    "PointMazeEnv",
    "RevealXY",
    "VmapAutoReset",
    "make",
    "names",
    "render",
    "stagger_episodes",
]

_PHYSICS_FIELDS = tuple(f.name for f in dataclasses.fields(Physics))
_ENV_OPTIONS = tuple(
    p
    for p in inspect.signature(AntMazeEnv.__init__).parameters
    if p not in ("self", "task", "physics")
)
_POINT_OPTIONS = ("reward", "xy_noise", "random_start", "episode_length")
_POINT_TASKS = {
    "point": (PointEnv, _POINT_OPTIONS),
    "pointmaze": (PointMazeEnv, (*_POINT_OPTIONS, "max_step")),
}
_ARM_OPTIONS = tuple(
    p for p in inspect.signature(Arm7DofEnv.__init__).parameters if p not in ("self", "task")
)
_ARM_TASKS = {"reacher7dof": "reacher", "pusher7dof": "pusher"}


def names() -> list[str]:
    """The task names :func:`make` accepts."""
    return [*TASKS, *_POINT_TASKS, *_ARM_TASKS]


def make(name: str, **options) -> AntMazeEnv | PointEnv | PointMazeEnv | Arm7DofEnv:
    """Build a task by name.

    Options: ``reward`` ("dense" | "sparse"), ``xy_noise`` (σ ≥ 0), ``random_start``,
    ``image``, and the physics settings of :class:`envs.ant.Physics` (``integrator``,
    ``timestep``, ``frame_skip``, ``solver_iterations``, ``ls_iterations``, ``wall_contacts``,
    ``max_geom_pairs``, ``max_contact_points``, ``block_contacts``, ``block_impedance``,
    ``matmul_precision``, ``rk4_unroll``, ``linalg``, ``dof_padding``, ``solver_loop``), or
    ``physics=Physics(...)``. ``point`` and
    ``pointmaze`` take ``reward``, ``xy_noise``, ``random_start`` and ``episode_length``;
    ``pointmaze`` also ``max_step``. ``reacher7dof`` and ``pusher7dof`` take ``reward``
    (default "sparse"), ``episode_length``, ``integrator``, ``timestep``, ``frame_skip``,
    ``solver_iterations``, ``object_density`` and ``matmul_precision``.
    """
    if name not in names():
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(names())}")
    if name in _POINT_TASKS:
        cls, valid = _POINT_TASKS[name]
        unknown = sorted(set(options) - set(valid))
        if unknown:
            raise ValueError(f"unknown option(s) {unknown} for {name!r}; valid: {', '.join(valid)}")
        return cls(**options)
    if name in _ARM_TASKS:
        unknown = sorted(set(options) - set(_ARM_OPTIONS))
        if unknown:
            raise ValueError(
                f"unknown option(s) {unknown} for {name!r}; valid: {', '.join(_ARM_OPTIONS)}"
            )
        return Arm7DofEnv(_ARM_TASKS[name], **options)
    allowed = set(_ENV_OPTIONS) | set(_PHYSICS_FIELDS) | {"physics"}
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise ValueError(
            f"unknown option(s) {unknown} for {name!r}; valid: {', '.join(sorted(allowed))}"
        )
    physics_kwargs = {k: options.pop(k) for k in list(options) if k in _PHYSICS_FIELDS}
    physics = options.pop("physics", None)
    if physics is not None and physics_kwargs:
        raise ValueError("pass either physics=Physics(...) or individual physics options, not both")
    physics = physics or Physics(**physics_kwargs)
    return AntMazeEnv(TASKS[name], physics=physics, **options)


def render(env: AntMazeEnv, states, width: int = 320, height: int = 240, camera: str = "track"):
    """RGB frames ``[T, height, width, 3]`` (uint8) of a sequence of states, rendered with
    ``mujoco.Renderer`` on the CPU.

    Args:
      env: the env the states came from.
      states: a ``State`` whose leaves have a leading time axis (one env), or a list of
        single ``State`` objects.
      camera: a camera name of the model ("track" follows the torso) or -1 for the free one.

    Raises:
      RuntimeError: when no OpenGL backend is available (set ``MUJOCO_GL=egl`` or
        ``MUJOCO_GL=osmesa`` with the matching system library installed).
    """
    import mujoco
    import numpy as np

    seq = states if isinstance(states, list | tuple) else [states]
    if not all(hasattr(s, "pipeline_state") for s in seq):
        raise ValueError(
            "render expects brax States of one env with a leading time axis (or a list of "
            f"States), got {type(states).__name__}"
        )
    if isinstance(states, list | tuple):
        qpos = np.stack([np.asarray(s.pipeline_state.qpos) for s in states])
    else:
        qpos = np.asarray(states.pipeline_state.qpos)
        if qpos.ndim == 1:
            qpos = qpos[None]
    if qpos.ndim != 2 or qpos.shape[1] != env.mj_model.nq:
        raise ValueError(
            "render expects states of one env with a leading time axis: "
            f"qpos [T, {env.mj_model.nq}], got {qpos.shape}"
        )
    try:
        renderer = mujoco.Renderer(env.mj_model, height=height, width=width)
    except Exception as err:  # mujoco raises various errors when no GL context can be made
        raise RuntimeError(
            "envs.render: no OpenGL backend is available for mujoco.Renderer "
            f"({type(err).__name__}: {err}). Install one and set MUJOCO_GL=egl (GPU) or "
            "MUJOCO_GL=osmesa (CPU, e.g. Debian's libosmesa6)."
        ) from err
    data = mujoco.MjData(env.mj_model)
    frames = []
    with renderer:
        for q in qpos:
            data.qpos[:] = q
            mujoco.mj_forward(env.mj_model, data)
            renderer.update_scene(data, camera=camera)
            frames.append(renderer.render().copy())
    return np.stack(frames)
