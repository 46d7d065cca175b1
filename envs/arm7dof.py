"""``reacher7dof`` and ``pusher7dof``: the PETS 7-DOF arm tasks (Chua et al. 2018) made
goal-conditioned as in HIGL and the HLPS appendix, on MuJoCo MJX (pure, ``vmap``-able).

The arm is the PR2-like right arm of PETS' ``reacher3d.xml`` / ``pusher.xml``, written out here
(same links, geoms, densities, joint axes, ranges, damping and armature; see docs/arm7dof.md).

- ``reacher7dof``: no collisions, zero gravity, RK4, timestep 0.01, 2 frames per control step,
  motors ±20. The arm starts at rest at q = 0; the goal is ``(0, 0.25, 0) + N(0, 0.1²·I)``
  (world coordinates) and the achieved goal is the end-effector site ``ee`` (the point PETS'
  analytic ``get_EE_pos`` computes, :func:`reacher_ee_fk`). The goal lives in ``info["goal"]``
  and in a mocap body (``target``, visual only), not in slide joints.
- ``pusher7dof``: table plane, a cylinder (r 0.05) sliding in x, y (damping 0.5), Euler,
  timestep 0.01, 4 frames, motors ±2, zero gravity. The object starts at ≈ (0.60, −0.30) +
  N(0, 0.025²) per coordinate, arm at q = 0 with qvel ~ U(±0.005); the goal is fixed at the
  PETS goal body (0.45, −0.05, −0.323) and the achieved goal is the object body position.

Observation ``[qpos[:7], qvel[:7], ee (3), goal (3)]`` (reacher, 20) or ``[qpos[:7], qvel[:7],
xpos(tips_arm) (3), xpos(object) (3), goal (3)]`` (pusher, 23): the goal is always the last 3.
``metrics["distance"]`` is ‖achieved − goal‖ at every step; ``metrics["success"]`` is 1 only on
the final step of an episode (``t >= episode_length``, the step that sets ``done``) when the
distance is ≤ 0.25, so the trainer's "max over the episode" is the paper's final-step
success. The sparse reward (the default) is 1 at every step within 0.25 of the goal, else 0;
dense is −0.1·distance.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import State
from mujoco import mjx

from envs.base import MjxGoalEnv, check_precision, physics_frames
from envs.maze_env import check_task_options, is_integer, is_real

SUCCESS_RADIUS = 0.25
# PETS' cylinder density; so light (1.3e-8 kg) that MuJoCo 3 makes its contact with the fork
# extremely soft and the cylinder barely moves when pushed (docs/arm7dof.md).
PUSHER_OBJECT_DENSITY = 1e-5
EPISODE_LENGTH = 100
# XLA's CPU fusion emitters recompute the chained body transforms of this 7-level tree
# exponentially (160-360 x slower at 16 envs: BENCHMARKS.md, "The 7-DOF arms"). On the CPU, compile
# programs that step these envs with ``jax.jit(f, compiler_options=CPU_COMPILER_OPTIONS)`` or
# run with ``XLA_FLAGS=--xla_cpu_use_fusion_emitters=false`` (GPU builds: not measured).
CPU_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
INTEGRATORS = {"euler": "Euler", "rk4": "RK4", "implicitfast": "implicitfast"}
ARM_JOINTS = (
    "r_shoulder_pan",
    "r_shoulder_lift",
    "r_upper_arm_roll",
    "r_elbow_flex",
    "r_forearm_roll",
    "r_wrist_flex",
    "r_wrist_roll",
)
# Per task: joint (range or None for unlimited, damping); the shoulder's world y; forearm
# capsule length; motor limit; physics defaults (integrator, timestep, frame_skip, iterations).
ARMS = {
    "reacher": {
        "joints": (
            ((-2.2854, 1.714602), 10.0),
            ((-0.5236, 1.3963), 10.0),
            ((-3.9, 0.8), 0.1),
            ((-2.3213, 0.0), 1.0),
            (None, 0.1),
            ((-2.094, 0.0), 0.1),
            (None, 0.1),
        ),
        "shoulder_y": -0.188,
        "forearm": 0.321,
        "ctrl": 20.0,
        "physics": ("rk4", 0.01, 2, 20),
        "density": 1000.0,
        "friction": 0.5,
    },
    "pusher": {
        "joints": (
            ((-2.2854, 2.0), 1.0),
            ((-0.5236, 1.3963), 1.0),
            ((-1.5, 1.7), 0.1),
            ((-2.3213, 0.0), 0.1),
            ((-1.5, 1.5), 0.1),
            ((-1.094, 0.0), 0.1),
            ((-1.5, 1.5), 0.1),
        ),
        "shoulder_y": -0.6,
        "forearm": 0.291,
        "ctrl": 2.0,
        "physics": ("euler", 0.01, 4, 20),
        "density": 300.0,
        "friction": 0.8,
    },
}
# The hinge axes of the seven joints, in their link frames.
AXES = ("0 0 1", "0 1 0", "1 0 0", "0 1 0", "1 0 0", "0 1 0", "1 0 0")
# Link lengths of PETS' get_EE_pos: shoulder offset, upper arm, forearm, wrist to finger tips.
SHOULDER, UPPER_ARM, FOREARM, HAND = 0.1, 0.4, 0.321, 0.16828

REACHER_GOAL_MEAN = (0.0, 0.25, 0.0)
REACHER_GOAL_STD = 0.1
PUSHER_OBJECT_HOME = (0.45, -0.05, -0.275)  # the object body's position at zero slide
PUSHER_OBJECT_QPOS = (-0.25, 0.15)  # (slide y, slide x) mean at reset → world (0.60, −0.30)
PUSHER_OBJECT_STD = 0.025
PUSHER_QVEL_NOISE = 0.005
PUSHER_GOAL = (0.45, -0.05, -0.323)  # the PETS goal body (its slides stay at zero)


def _f(*v) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def _capsule(a, b, r, extra="") -> str:
    return f'<geom type="capsule" fromto="{_f(*a, *b)}" size="{r:g}"{extra}/>'


def _joint(task: str, k: int) -> str:
    rng, damping = ARMS[task]["joints"][k]
    limits = f'limited="true" range="{_f(*rng)}"' if rng else 'limited="false"'
    return (
        f'<joint name="{ARM_JOINTS[k]}_joint" type="hinge" axis="{AXES[k]}" {limits} '
        f'damping="{damping:g}"/>'
    )


def _hand(task: str) -> str:
    """What the wrist roll link carries: the PR2 palm and fingers (reacher) or the pusher's
    fork, as geoms of the wrist roll body itself (PETS has them in jointless child bodies)."""
    if task == "reacher":
        finger, tip = (0.07691, 0.03, 0.0), (0.09137, 0.00495, 0.0)
        geoms = [
            _capsule((-0.02, 0, 0), (0.02, 0, 0), 0.01),  # wrist roll
            _capsule((0.05, 0, -0.02), (0.05, 0, 0.02), 0.05),  # palm
        ]
        for s in (1, -1):  # left, right finger and finger tip
            a = (finger[0], s * finger[1], 0.0)
            b = (a[0] + tip[0], a[1] + s * tip[1], 0.0)
            geoms += [_capsule(a, b, 0.01), _capsule(b, (b[0] + tip[0], b[1], 0.0), 0.01)]
        return "".join(geoms) + f'<site name="ee" pos="{_f(HAND, 0, 0)}" size="0.01"/>'
    collide = ' contype="1" conaffinity="1"'
    return (
        '<site name="tips_arm" pos="0 0 0" size="0.01"/>'
        '<geom type="sphere" pos="0.1 -0.1 0" size="0.01"/>'
        '<geom type="sphere" pos="0.1 0.1 0" size="0.01"/>'
        + _capsule((0, -0.1, 0), (0, 0.1, 0), 0.02, collide)
        + _capsule((0, -0.1, 0), (0.1, -0.1, 0), 0.02, collide)
        + _capsule((0, 0.1, 0), (0.1, 0.1, 0), 0.02, collide)
    )


def arm_xml(
    task: str,
    integrator: str | None = None,
    timestep: float | None = None,
    solver_iterations: int | None = None,
    object_density: float | None = None,
) -> str:
    """The MJCF of ``task`` ("reacher" or "pusher"); ``None`` keeps the faithful setting
    (``object_density``: the pusher's cylinder, PETS 1e-5).

    One body per joint (7 levels): PETS' jointless bodies at the same frame (upper arm,
    forearm, palm, fingers, ``tips_arm``) are merged into their parents, which leaves the
    rigid-body dynamics unchanged and keeps MJX's tree scans shallow (see docs/arm7dof.md)."""
    rho = PUSHER_OBJECT_DENSITY if object_density is None else float(object_density)
    spec = ARMS[task]
    d_int, d_dt, _, d_iter = spec["physics"]
    integrator = INTEGRATORS[integrator or d_int]
    timestep = d_dt if timestep is None else timestep
    iterations = d_iter if solver_iterations is None else solver_iterations
    j = [_joint(task, k) for k in range(7)]
    arm = (
        f'<body name="r_shoulder_pan_link" pos="{_f(0, spec["shoulder_y"], 0)}">'
        '<geom type="sphere" pos="-0.06 0.05 0.2" size="0.05" rgba="0.6 0.6 0.6 1"/>'
        '<geom type="sphere" pos="0.06 0.05 0.2" size="0.05" rgba="0.6 0.6 0.6 1"/>'
        '<geom type="sphere" pos="-0.06 0.09 0.2" size="0.03" rgba="0.1 0.1 0.1 1"/>'
        '<geom type="sphere" pos="0.06 0.09 0.2" size="0.03" rgba="0.1 0.1 0.1 1"/>'
        + _capsule((0, 0, -0.4), (0, 0, 0.2), 0.1)
        + j[0]
        + f'<body name="r_shoulder_lift_link" pos="{_f(SHOULDER, 0, 0)}">'
        + _capsule((0, -0.1, 0), (0, 0.1, 0), 0.1)
        + j[1]
        + '<body name="r_upper_arm_roll_link" pos="0 0 0">'
        + _capsule((-0.1, 0, 0), (0.1, 0, 0), 0.02)
        + _capsule((0, 0, 0), (UPPER_ARM, 0, 0), 0.06)  # upper arm
        + j[2]
        + f'<body name="r_elbow_flex_link" pos="{_f(UPPER_ARM, 0, 0)}">'
        + _capsule((0, -0.02, 0), (0, 0.02, 0), 0.06)
        + j[3]
        + '<body name="r_forearm_roll_link" pos="0 0 0">'
        + _capsule((-0.1, 0, 0), (0.1, 0, 0), 0.02)
        + _capsule((0, 0, 0), (spec["forearm"], 0, 0), 0.05)  # forearm
        + j[4]
        + f'<body name="r_wrist_flex_link" pos="{_f(FOREARM, 0, 0)}">'
        + _capsule((0, -0.02, 0), (0, 0.02, 0), 0.01)
        + j[5]
        + '<body name="r_wrist_roll_link" pos="0 0 0">'
        + j[6]
        + _hand(task)
        + "</body>" * 7
    )
    if task == "reacher":
        scene = (
            f'<body name="target" mocap="true" pos="{_f(*REACHER_GOAL_MEAN)}">'
            '<geom type="sphere" size="0.035" rgba="0.9 0.2 0.2 1"/></body>'
        )
    else:
        scene = (
            '<geom name="table" type="plane" pos="0 0.5 -0.325" size="1 1 0.1" '
            'contype="1" conaffinity="1" rgba="0.5 0.5 0.5 1"/>'
            f'<body name="object" pos="{_f(*PUSHER_OBJECT_HOME)}">'
            f'<geom type="sphere" size="0.05" density="{rho:g}" rgba="1 1 1 0"/>'
            f'<geom name="object" type="cylinder" size="0.05 0.05" density="{rho:g}" '
            'contype="1" conaffinity="0" rgba="1 1 1 1"/>'
            '<joint name="obj_slidey" type="slide" axis="0 1 0" limited="false" damping="0.5"/>'
            '<joint name="obj_slidex" type="slide" axis="1 0 0" limited="false" damping="0.5"/>'
            "</body>"
            f'<body name="goal" pos="{_f(*PUSHER_GOAL)}">'
            '<geom type="cylinder" size="0.08 0.001" density="0.00001" rgba="1 0 0 1"/></body>'
        )
    motors = "".join(
        f'<motor joint="{n}_joint" ctrlrange="{_f(-spec["ctrl"], spec["ctrl"])}" '
        'ctrllimited="true"/>'
        for n in ARM_JOINTS
    )
    return (
        f'<mujoco model="{task}7dof">'
        '<compiler inertiafromgeom="true" angle="radian"/>'
        f'<option timestep="{timestep:.6g}" gravity="0 0 0" iterations="{int(iterations)}" '
        f'integrator="{integrator}"/>'
        '<default><joint armature="0.04" damping="1" limited="true"/>'
        f'<geom friction="{spec["friction"]:g} .1 .1" density="{spec["density"]:g}" '
        'margin="0.002" condim="1" contype="0" conaffinity="0"/></default>'
        "<worldbody>"
        '<light pos="0 0 3" dir="0 0 -1" diffuse=".7 .7 .7"/>'
        '<camera name="track" pos="0.5 -2.4 1.2" euler="1.1 0 0"/>'
        f"{arm}{scene}</worldbody><actuator>{motors}</actuator></mujoco>"
    )


def reacher_ee_fk(q: jax.Array) -> jax.Array:
    """PETS' analytic end-effector position (``get_EE_pos``) of the reacher from the 7 joint
    angles ``q [..., 7]``: world coordinates ``[..., 3]``. Equals the ``ee`` site."""
    t1, t2, t3, t4, t5, t6 = (q[..., k] for k in range(6))
    c1, s1, c2, s2 = jnp.cos(t1), jnp.sin(t1), jnp.cos(t2), jnp.sin(t2)
    axis = jnp.stack([c2 * c1, c2 * s1, -s2], axis=-1)
    perp = jnp.stack([-s1, c1, jnp.zeros_like(t1)], axis=-1)
    end = jnp.stack(
        [
            SHOULDER * c1 + UPPER_ARM * c1 * c2,
            SHOULDER * s1 + UPPER_ARM * s1 * c2 + ARMS["reacher"]["shoulder_y"],
            -UPPER_ARM * s2,
        ],
        axis=-1,
    )
    for length, hinge, roll in ((FOREARM, t4, t3), (HAND, t6, t5)):
        normal = jnp.cross(axis, perp)
        new_axis = (
            jnp.cos(hinge)[..., None] * axis
            + (jnp.sin(hinge) * jnp.sin(roll))[..., None] * perp
            - (jnp.sin(hinge) * jnp.cos(roll))[..., None] * normal
        )
        new_perp = jnp.cross(new_axis, axis)
        norm = jnp.linalg.norm(new_perp, axis=-1, keepdims=True)
        new_perp = jnp.where(norm < 1e-12, perp, new_perp / jnp.maximum(norm, 1e-12))
        axis, perp, end = new_axis, new_perp, end + length * new_axis
    return end


class Arm7DofEnv(MjxGoalEnv):
    """One 7-DOF arm task. Build it with :func:`envs.make` ("reacher7dof", "pusher7dof").

    Args:
      task: ``"reacher"`` or ``"pusher"``.
      reward: ``"sparse"`` (default, the paper's Table 2: 1 at every step within 0.25 of the
        goal, else 0) or ``"dense"`` (−0.1·distance).
      episode_length: the time limit in control steps (default 100, the paper's horizon).
      integrator, timestep, frame_skip, solver_iterations: physics settings; ``None`` keeps
        the faithful PETS value (reacher: RK4, 0.01, 2, 20; pusher: Euler, 0.01, 4, 20).
      matmul_precision: the physics' matmul precision whatever the global default
        (``"highest"``; ``envs.base.physics_frames``).
      object_density: the pusher's cylinder density (``None``: PETS' 1e-5, which barely moves
        under MuJoCo 3; e.g. 50 gives a 0.065 kg object, the 0.039 kg cylinder and its 0.026 kg
        invisible sphere, that the fork pushes).
    """

    # Programs that step this env on the CPU compile with these options (see above).
    cpu_compiler_options = CPU_COMPILER_OPTIONS

    def __init__(
        self,
        task: str = "reacher",
        reward: str = "sparse",
        episode_length: int | None = None,
        integrator: str | None = None,
        timestep: float | None = None,
        frame_skip: int | None = None,
        solver_iterations: int | None = None,
        object_density: float | None = None,
        matmul_precision: str = "highest",
    ):
        if task not in ARMS:
            raise ValueError(f"task {task!r}: allowed {tuple(ARMS)}")
        check_task_options(reward, 0.0, episode_length)
        if integrator is not None and integrator not in INTEGRATORS:
            raise ValueError(f"integrator {integrator!r}: allowed {tuple(INTEGRATORS)}")
        if timestep is not None and (not is_real(timestep) or not timestep > 0):
            raise ValueError(f"timestep must be a number > 0, got {timestep!r}")
        for name, value in (("frame_skip", frame_skip), ("solver_iterations", solver_iterations)):
            if value is not None and (not is_integer(value) or value < 1):
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        self.task = task
        self.matmul_precision = check_precision(matmul_precision)
        self.reward_type = reward
        self._episode_length = int(episode_length or EPISODE_LENGTH)
        self.frame_skip = int(frame_skip or ARMS[task]["physics"][2])
        self.success_radius = SUCCESS_RADIUS
        if object_density is not None and not (
            task == "pusher" and is_real(object_density) and object_density > 0
        ):
            raise ValueError(
                f"object_density {object_density}: only the pusher has an object; allowed > 0"
            )
        self.xml = arm_xml(task, integrator, timestep, solver_iterations, object_density)
        self.mj_model = mujoco.MjModel.from_xml_string(self.xml)
        self.mjx_model = mjx.put_model(self.mj_model)
        self._data_template = mjx.make_data(self.mjx_model)
        self._ctrl = jnp.asarray(self.mj_model.actuator_ctrlrange[:, 1], jnp.float32)
        if task == "reacher":
            self._ee_site = self.mj_model.site("ee").id
            self._eval_goal = jnp.asarray(REACHER_GOAL_MEAN, jnp.float32)
        else:
            self._tips_site = self.mj_model.site("tips_arm").id
            self._object_body = self.mj_model.body("object").id
            self._eval_goal = jnp.asarray(PUSHER_GOAL, jnp.float32)

    # --- brax Env API -------------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return (17 if self.task == "reacher" else 20) + self.goal_dim

    @property
    def dt(self) -> float:
        return float(self.mj_model.opt.timestep) * self.frame_skip

    @property
    def goal_dim(self) -> int:
        return 3

    def sample_goal(self, rng: jax.Array) -> jax.Array:
        """Reacher: ``(0, 0.25, 0) + N(0, 0.1²·I)``; pusher: the fixed goal."""
        if self.task == "reacher":
            return self._eval_goal + REACHER_GOAL_STD * jax.random.normal(rng, (3,))
        return self._eval_goal

    def sample_arm(self, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The training start ``(qpos [nq], qvel [nv])``: reacher at rest at q = 0 (PETS);
        pusher at q = 0 with arm qvel ~ U(±0.005), the object at (slide y, slide x) =
        (−0.25, 0.15) + N(0, 0.025²) at rest (PETS)."""
        nq, nv = self.mj_model.nq, self.mj_model.nv
        qpos, qvel = jnp.zeros(nq, jnp.float32), jnp.zeros(nv, jnp.float32)
        if self.task == "pusher":
            k_obj, k_vel = jax.random.split(rng)
            obj = jnp.asarray(PUSHER_OBJECT_QPOS) + PUSHER_OBJECT_STD * jax.random.normal(
                k_obj, (2,)
            )
            qpos = qpos.at[7:9].set(obj)
            noise = PUSHER_QVEL_NOISE
            qvel = qvel.at[:7].set(jax.random.uniform(k_vel, (7,), minval=-noise, maxval=noise))
        return qpos, qvel

    def reset(self, rng: jax.Array) -> State:
        """A training reset: random goal (reacher) or random object and arm velocity (pusher)."""
        k_arm, k_goal, k_env = jax.random.split(rng, 3)
        qpos, qvel = self.sample_arm(k_arm)
        return self.reset_to(k_env, qpos, qvel, self.sample_goal(k_goal))

    def reset_eval(self, rng: jax.Array) -> State:
        """The evaluation reset: reacher at rest with the mean goal (0, 0.25, 0), no noise;
        pusher with the fixed goal and the object and arm velocity randomised as in training
        (the paper's trials randomise them; the goal is the fixed one anyway)."""
        k_arm, k_env = jax.random.split(rng)
        qpos, qvel = self.sample_arm(k_arm)
        return self.reset_to(k_env, qpos, qvel, self._eval_goal)

    def reset_to(self, rng: jax.Array, qpos: jax.Array, qvel: jax.Array, goal: jax.Array):
        """Reset to exactly ``qpos [nq]``, ``qvel [nv]`` and ``goal [3]``."""
        goal = jnp.asarray(goal, jnp.float32)
        data = self._data_template.replace(
            qpos=jnp.asarray(qpos, jnp.float32), qvel=jnp.asarray(qvel, jnp.float32)
        )
        if self.task == "reacher":
            data = data.replace(mocap_pos=goal[None])
        with jax.default_matmul_precision(self.matmul_precision):
            data = mjx.kinematics(self.mjx_model, data)
        distance = jnp.linalg.norm(self.achieved_goal(data) - goal)
        return State(
            pipeline_state=data,
            obs=self._obs(data, goal),
            reward=jnp.zeros(()),
            done=jnp.zeros(()),
            metrics={"distance": distance, "success": jnp.zeros(())},
            info={"goal": goal, "rng": rng, "t": jnp.zeros((), jnp.int32)},
        )

    def step(self, state: State, action: jax.Array) -> State:
        """One control step: ``frame_skip`` physics steps with ctrl = clip(a, −1, 1)·limit,
        then the kinematics of the new state (positions in obs are of the new qpos)."""
        data = state.pipeline_state.replace(ctrl=jnp.clip(action, -1.0, 1.0) * self._ctrl)
        # The reacher's RK4 is traced rolled too (envs.base.rk4_unroll's default; no option here).
        data = physics_frames(self.mjx_model, data, self.frame_skip, self.matmul_precision)
        with jax.default_matmul_precision(self.matmul_precision):
            data = mjx.kinematics(self.mjx_model, data)
        goal = state.info["goal"]
        distance = jnp.linalg.norm(self.achieved_goal(data) - goal)
        t = state.info["t"] + 1
        last = t >= self._episode_length
        within = distance <= SUCCESS_RADIUS
        rng, _ = jax.random.split(state.info["rng"])
        return state.replace(
            pipeline_state=data,
            obs=self._obs(data, goal),
            reward=self.reward_fn(distance),
            done=last.astype(jnp.float32),
            metrics={
                **state.metrics,
                "distance": distance,
                "success": (last & within).astype(jnp.float32),
            },
            info={**state.info, "rng": rng, "t": t},
        )

    # --- helpers ------------------------------------------------------------------------
    def reward_fn(self, distance: jax.Array) -> jax.Array:
        """Dense: −0.1·distance; sparse: 1 within the success radius (≤ 0.25), else 0."""
        if self.reward_type == "dense":
            return -0.1 * distance
        return (distance <= SUCCESS_RADIUS).astype(jnp.float32)

    def achieved_goal(self, data: mjx.Data) -> jax.Array:
        """The end-effector site (reacher) or the object body position (pusher), ``[3]``."""
        if self.task == "reacher":
            return data.site_xpos[self._ee_site]
        return data.xpos[self._object_body]

    def _obs(self, data: mjx.Data, goal: jax.Array) -> jax.Array:
        parts = [data.qpos[:7], data.qvel[:7]]
        if self.task == "reacher":
            parts.append(data.site_xpos[self._ee_site])
        else:
            parts += [data.site_xpos[self._tips_site], data.xpos[self._object_body]]
        return jnp.concatenate([*parts, goal])
