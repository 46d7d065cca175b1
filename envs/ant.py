"""The rllab/LESSON ant (the model every HIRO-family paper uses), written out for MJX.

Geometry, joint ranges and masses are gym's Ant (torso sphere r 0.25, capsule legs r 0.08,
density 5); the physics is rllab's: timestep 0.02 with RK4, 10 frames per control step
(0.2 s), ±16 torque motors with gear 1 in gym's actuator order, contacts condim 3,
friction (1, .5, .5), margin 0.01, solref (.02, 1), solimp (.8, .8, .01) — (.995, .995, .01)
in mazes with movable blocks. The torso starts at z = 0.75 (+ the platform height).
"""

from __future__ import annotations

import dataclasses

import jax

from envs.base import GPU_PLATFORMS, LINALGS, RK4_UNROLLS, SOLVER_LOOPS, check_precision
from envs.maze import (
    BIT_BLOCK,
    BIT_FLOOR,
    BIT_PLATFORM,
    BIT_WALL,
    BLOCK_CONTACTS,
    Maze,
    blocks_xml,
    world_xml,
)

TORQUE_LIMIT = 16.0
TORSO_Z = 0.75
TORSO_RADIUS = 0.25
ACTUATOR_ORDER = ("hip_4", "ankle_4", "hip_1", "ankle_1", "hip_2", "ankle_2", "hip_3", "ankle_3")
# (leg body, hip direction (x, y), hip joint, ankle joint, ankle axis, ankle range in degrees)
LEGS = (
    ("front_left_leg", (1, 1), 1, "-1 1 0", (30, 70)),
    ("front_right_leg", (-1, 1), 2, "1 1 0", (-70, -30)),
    ("back_leg", (-1, -1), 3, "-1 1 0", (-70, -30)),
    ("right_back_leg", (1, -1), 4, "1 1 0", (30, 70)),
)
WALL_CONTACTS = ("torso", "torso_feet", "block_legs", "all")
ANT_NV = 14  # the free joint's 6 DOFs and 8 hinges; each block adds one per slide axis
DOF_PADDINGS = ("auto", "always", "none")
GPU_WARP = 32
INTEGRATORS = {"rk4": "RK4", "euler": "Euler", "implicitfast": "implicitfast"}


@dataclasses.dataclass(frozen=True)
class Physics:
    """Simulation settings. The default is the rllab setting with fewer ant geoms touching
    the walls (a speed choice; the block's contacts measured equal to the original's:
    README "Choices"); the others are options for speed (see BENCHMARKS.md before changing
    them)."""

    integrator: str = "rk4"
    timestep: float = 0.02
    frame_skip: int = 10
    solver_iterations: int = 4
    ls_iterations: int = 8
    # Which ant geoms collide with walls, platforms, blocks: "block_legs" (default) the torso
    # and foot-tip spheres with walls and platforms, every leg capsule as well with a movable
    # block, as in the original (with the tips alone, a pressing torso sinks into Push's
    # 0.0002 kg block to within the goal's radius; README "Choices"); "torso_feet" (tips
    # alone), "torso", or "all" (every geom everything, the original; 0.53–0.87 × the tips'
    # speed on the CPU, BENCHMARKS.md)
    wall_contacts: str = "block_legs"
    max_geom_pairs: int = -1  # MJX broad-phase cap per collision type (-1: off)
    max_contact_points: int = 24  # MJX cap on contacts kept per condim, deepest first (-1: off)
    # How a movable block meets walls, platforms and the floor: "point" (its centre against
    # the geoms inflated by its half-size; exact for a block that only slides) or "box"
    block_contacts: str = "point"
    # solimp dmin = dmax of the ant's contacts with a movable block (the block's geom takes
    # priority; envs.maze.blocks_xml); 0.995 is the original's, for every geom of a maze with
    # blocks. 0.9995 with "torso_feet" also holds a pressing torso outside Push's goal radius,
    # at no added pair, but slides the block differently from the original (README "Choices")
    block_impedance: float = 0.995
    # Matmul precision of the physics, whatever the global default (envs.base.physics_frames)
    matmul_precision: str = "highest"
    # Stages of MJX's RK4 loop unrolled at trace time (envs.base.rk4_unroll): 1 compiles two
    # copies of the forward pass per physics step instead of four, the same operations (states
    # equal up to float32 rounding, ≤ 5e-7 after a Push control step); MJX uses 3
    rk4_unroll: int = 1
    # MJX's dense linear algebra: the mass matrix's Cholesky, the Newton Hessian M + JᵀDJ and
    # its Cholesky (envs.base.mjx_linalg): "library" (a dot and LAPACK/cuSOLVER/cuBLAS calls,
    # MJX's own) or "fused" (elementwise code XLA fuses; equal up to float32 rounding)
    linalg: str = "library"
    # One inert DOF (a body on a slide joint that nothing touches or drives) appended where
    # the model's nv divides the GPU warp (32), as Push's and Fall's 16 do: XLA:GPU then
    # emits the solver's many length-nv row reductions as reduction kernels instead of
    # loops (padding_dofs). "auto": on GPU backends only (the backend envs.make runs on),
    # "always", or "none". Every other DOF moves as without it
    dof_padding: str = "auto"
    # The Newton solver's iteration loop (envs.base.solver_loop): "while" (MJX's), "scan"
    # (solver_iterations steps; the same values, a trip count XLA knows: no host read of the
    # loop's predicate per iteration on GPUs) or "auto" (the scan on GPU backends)
    solver_loop: str = "auto"

    def __post_init__(self):
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"integrator {self.integrator!r}: allowed {sorted(INTEGRATORS)}")
        if self.block_contacts not in BLOCK_CONTACTS:
            raise ValueError(f"block_contacts {self.block_contacts!r}: allowed {BLOCK_CONTACTS}")
        if self.wall_contacts not in WALL_CONTACTS:
            raise ValueError(f"wall_contacts {self.wall_contacts!r}: allowed {WALL_CONTACTS}")
        if not 1e-4 <= self.block_impedance <= 0.9999:  # MuJoCo's mjMINIMP, mjMAXIMP
            raise ValueError(
                f"block_impedance must be in [0.0001, 0.9999] (MuJoCo's solimp range), "
                f"got {self.block_impedance}"
            )
        if not self.timestep > 0:
            raise ValueError(f"timestep must be > 0, got {self.timestep}")
        check_precision(self.matmul_precision)
        if self.rk4_unroll not in RK4_UNROLLS:
            raise ValueError(f"rk4_unroll {self.rk4_unroll!r}: allowed {RK4_UNROLLS}")
        if self.linalg not in LINALGS:
            raise ValueError(f"linalg {self.linalg!r}: allowed {LINALGS}")
        if self.dof_padding not in DOF_PADDINGS:
            raise ValueError(f"dof_padding {self.dof_padding!r}: allowed {DOF_PADDINGS}")
        if self.solver_loop not in SOLVER_LOOPS:
            raise ValueError(f"solver_loop {self.solver_loop!r}: allowed {SOLVER_LOOPS}")
        for name in ("frame_skip", "solver_iterations", "ls_iterations"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    @property
    def control_dt(self) -> float:
        return self.timestep * self.frame_skip


def _f(*v) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def ant_xml(z0: float, wall_contacts: str) -> str:
    """The ant body tree; contact bits by ``wall_contacts``."""
    maze_bits = BIT_WALL | BIT_BLOCK | BIT_PLATFORM
    bits_torso = BIT_FLOOR | maze_bits
    leg_maze_bits = {"all": maze_bits, "block_legs": BIT_BLOCK}.get(wall_contacts, 0)
    bits_leg = BIT_FLOOR | leg_maze_bits
    # "torso_feet": a massless sphere at each foot tip carries the maze contacts (one contact
    # per pair, cheaper than the capsule); the capsules still stand on the floor.
    # "block_legs": the same, and every leg capsule also touches the movable blocks (in the
    # original they touch everything, "all"); the tips then skip the blocks, which the ankle
    # capsules cover.
    tip_bits = {"torso_feet": maze_bits, "block_legs": maze_bits & ~BIT_BLOCK}.get(wall_contacts, 0)
    legs = []
    for body, (dx, dy), k, ankle_axis, (lo, hi) in LEGS:
        a, b = 0.2 * dx, 0.2 * dy
        legs.append(
            f'<body name="{body}" pos="0 0 0">'
            f'<geom name="aux_{k}_geom" type="capsule" fromto="0 0 0 {_f(a, b)} 0" size="0.08" '
            f'contype="{bits_leg}"/>'
            f'<body name="aux_{k}" pos="{_f(a, b)} 0">'
            f'<joint name="hip_{k}" type="hinge" pos="0 0 0" axis="0 0 1" range="-30 30"/>'
            f'<geom name="leg_{k}_geom" type="capsule" fromto="0 0 0 {_f(a, b)} 0" size="0.08" '
            f'contype="{bits_leg}"/>'
            f'<body name="foot_{k}" pos="{_f(a, b)} 0">'
            f'<joint name="ankle_{k}" type="hinge" pos="0 0 0" axis="{ankle_axis}" '
            f'range="{lo} {hi}"/>'
            f'<geom name="ankle_{k}_geom" type="capsule" fromto="0 0 0 {_f(2 * a, 2 * b)} 0" '
            f'size="0.08" contype="{bits_leg}"/>'
            + (
                f'<geom name="tip_{k}_geom" type="sphere" pos="{_f(2 * a, 2 * b)} 0" size="0.08" '
                f'mass="0" contype="{tip_bits}"/>'
                if tip_bits
                else ""
            )
            + "</body></body></body>"
        )
    return (
        f'<body name="torso" pos="0 0 {z0:.6g}">'
        f'<camera name="track" mode="trackcom" pos="0 -12 12" xyaxes="1 0 0 0 0.7 0.7"/>'
        f'<geom name="torso_geom" type="sphere" size="{TORSO_RADIUS}" pos="0 0 0" '
        f'contype="{bits_torso}"/>'
        '<joint name="root" type="free" armature="0" damping="0" limited="false" margin="0.01" '
        'pos="0 0 0"/>' + "".join(legs) + "</body>"
    )


def padding_dofs(nv: int, dof_padding: str, platform: str) -> int:
    """Inert DOFs to append to a model of ``nv`` DOFs that runs on ``platform`` (a JAX
    backend name): one when ``nv`` divides the GPU warp (``32 % nv == 0``) under
    ``"always"``, or under ``"auto"`` on a GPU; else none.

    XLA:GPU emits a row reduction as a reduction kernel when its length is at least a warp
    or divides one, and inlines it into an elementwise loop otherwise (its guess at which is
    faster). MJX's Newton solver is a long chain of reductions over the nv axis
    (``J @ qacc``, ``M @ x``, the line search's dot products) batched over thousands of
    envs, and at nv 16 Push's and Fall's solve took 2.4 × the plain ant's (nv 14) on the
    H100 (BENCHMARKS.md). One more DOF (nv 17) keeps them loops, as at 14: a
    deviceless H100 compile of the solve (``experiments/hlo_kinds.py``) has 30 reduction
    and 19 loop fusions at nv 16, 11–16 and 31–33 at nv 14 and 17. Measured on an H200
    (N 4 096, one ``mjx.step``): padded Push 0.85 × the plain ant against 0.48 unpadded,
    Fall 0.75 against 0.44. XLA:CPU has no such rule (there the padding costs 9–19 %),
    so ``"auto"`` leaves CPU models as written."""
    if dof_padding not in DOF_PADDINGS:
        raise ValueError(f"dof_padding {dof_padding!r}: allowed {DOF_PADDINGS}")
    wanted = dof_padding == "always" or (dof_padding == "auto" and platform in GPU_PLATFORMS)
    return int(wanted and GPU_WARP % nv == 0)


def padding_xml(k: int) -> str:
    """``k`` inert DOFs: bodies of unit mass on x slides, 20 below the floor, with no geom,
    damping or armature. Nothing acts on them (gravity is normal to the slide), so they stay
    at rest, and their mass-matrix block is decoupled from every other DOF's. They come
    after the ant and before the blocks (qpos ``[ant 15, padding, blocks]``): the
    observation's ``qpos[:15]`` and the blocks' coordinates, last, keep their places."""
    return "".join(
        f'<body name="dof_pad{i}" pos="0 {i} -20">'
        '<inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>'
        f'<joint name="dof_pad{i}" type="slide" axis="1 0 0" limited="false" damping="0" '
        'armature="0"/></body>'
        for i in range(k)
    )


def model_xml(maze: Maze, physics: Physics) -> str:
    """The whole MJCF: options, defaults, maze, ant, blocks, motors."""
    solimp = ".995 .995 .01" if maze.blocks else ".8 .8 .01"
    numeric = "".join(
        f'<numeric name="{name}" data="{value}"/>'
        for name, value in (
            ("max_geom_pairs", physics.max_geom_pairs),
            ("max_contact_points", physics.max_contact_points),
        )
        if value > 0
    )
    numeric = f"<custom>{numeric}</custom>" if numeric else ""
    motors = "".join(
        f'<motor joint="{j}" ctrlrange="-{TORQUE_LIMIT:g} {TORQUE_LIMIT:g}" ctrllimited="true" '
        'gear="1"/>'
        for j in ACTUATOR_ORDER
    )
    if not maze.blocks and physics.block_impedance != Physics.block_impedance:
        raise ValueError(
            f"block_impedance {physics.block_impedance} applies to the mazes with a movable "
            f"block (antpush, antfall); allowed here: {Physics.block_impedance}"
        )
    z0 = TORSO_Z + maze.height_offset
    nv = ANT_NV + sum(len(b.axes) for b in maze.blocks)
    return f"""<mujoco model="ant_maze">
<compiler angle="degree" inertiafromgeom="true"/>
<option timestep="{physics.timestep:.6g}" integrator="{INTEGRATORS[physics.integrator]}"
        solver="Newton" iterations="{physics.solver_iterations}"
        ls_iterations="{physics.ls_iterations}"/>
<size nconmax="200" njmax="600"/>
{numeric}
<visual><global offwidth="640" offheight="480"/></visual>
<default>
  <joint armature="1" damping="1" limited="true"/>
  <geom condim="3" conaffinity="0" margin="0.01" friction="1 0.5 0.5" solref=".02 1"
        solimp="{solimp}" density="5.0" rgba="0.8 0.6 0.4 1"/>
</default>
<worldbody>
<light pos="0 0 30" dir="0 0 -1" directional="true"/>
{world_xml(maze)}
{ant_xml(z0, physics.wall_contacts)}
{padding_xml(padding_dofs(nv, physics.dof_padding, jax.default_backend()))}
{blocks_xml(maze, physics.block_contacts, physics.block_impedance)}
</worldbody>
<actuator>{motors}</actuator>
</mujoco>
"""
