"""The Ant maze tasks on MuJoCo MJX, as brax ``Env`` subclasses (pure, ``vmap``-able).

State layout (brax ``State``): ``pipeline_state`` is the ``mjx.Data``; ``obs`` is
``[qpos[:15], qvel[:14]]`` (x, y zeroed with ``image=True``), then the 5×5×3 top-down view if
``image=True``, then the goal; ``info`` holds ``goal``, ``rng`` (the env's own key, split at
every step for the xy noise) and ``t`` (steps since reset); ``metrics`` hold ``distance`` and
``success`` (distance < 1.5 on x, y — x, y, z for Fall). ``done`` is the time limit.
"""

from __future__ import annotations

import numbers

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import State
from mujoco import mjx

from envs import ant
from envs.base import MjxGoalEnv, physics_frames
from envs.maze import Maze
from envs.tasks import TaskSpec

SUCCESS_RADIUS = 1.5
REWARDS = ("dense", "sparse")
VIEW = 5  # top-down view: VIEW × VIEW cells of size S, 3 channels


def check_task_options(
    reward: str, xy_noise: float, episode_length: int | None, **flags: bool
) -> None:
    """The options every task shares, and its on/off ``flags`` (``random_start=…``,
    ``image=…``): raise ``ValueError`` naming the bad one. Types are checked, not coerced
    (``random_start="false"`` or ``episode_length=2.7`` would otherwise pass as True / 2)."""
    if reward not in REWARDS:
        raise ValueError(f"reward {reward!r}: allowed {REWARDS}")
    if not is_real(xy_noise) or not xy_noise >= 0:
        raise ValueError(f"xy_noise must be a number >= 0, got {xy_noise!r}")
    if episode_length is not None and (not is_integer(episode_length) or episode_length < 1):
        raise ValueError(f"episode_length must be an integer >= 1, got {episode_length!r}")
    for name, value in flags.items():
        if not isinstance(value, (bool, np.bool_)):
            raise ValueError(f"{name} must be True or False, got {value!r}")


def is_real(value) -> bool:
    """A real number, not a bool (``True`` as a noise σ or a step size is a mistake)."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def is_integer(value) -> bool:
    """An integer, not a bool nor a float (``2.7`` steps would be truncated silently)."""
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


def sample_in_cells(rng: jax.Array, centers: jax.Array, half: float) -> jax.Array:
    """A point ``[2]`` uniform in one of the cells ``centers [K, 2]`` (a cell drawn uniformly,
    then ``U(±half)`` on x and y around its centre)."""
    k_cell, k_xy = jax.random.split(rng)
    cell = jax.random.randint(k_cell, (), 0, centers.shape[0])
    return centers[cell] + jax.random.uniform(k_xy, (2,), minval=-half, maxval=half)


def _tent(u: jax.Array) -> jax.Array:
    """Overlap length of two unit intervals whose centres are ``u`` apart."""
    return jnp.maximum(0.0, 1.0 - jnp.abs(u))


class AntMazeEnv(MjxGoalEnv):
    """One Ant maze task. Build it with :func:`envs.make`.

    Args:
      task: the :class:`TaskSpec`.
      reward: ``"dense"`` (−0.1·distance, LESSON/HLPS) or ``"sparse"`` (1 on success, else 0;
        the paper's §5.1).
      xy_noise: σ of the Gaussian noise added to the torso x, y after every control step (0.1
        in the paper's main tables, 0 for deterministic, 0.15 for the sweep). A noise step
        that would put the torso centre inside a wall cell is reverted.
      random_start: training resets start the torso in a uniformly drawn free cell (paper
        §5.1 item 4), uniformly within ±(S/2 − 1.2) of its centre so that the legs start
        clear of the walls (±0.8 at scaling 4; at scaling 2, FourRooms, the centre itself);
        otherwise at the robot cell (the origin). Goals always resample uniformly
        over the free cells at training resets; :meth:`reset_eval` uses the fixed start and
        ``eval_goal``.
      image: zero x, y and append the robot-centred 5×5×3 top-down view.
      episode_length: the time limit in control steps (default: the task's, 500 or 1000).
      physics: :class:`envs.ant.Physics` (integrator, timestep, frames, solver, contacts).
    """

    def __init__(
        self,
        task: TaskSpec,
        reward: str = "dense",
        xy_noise: float = 0.1,
        random_start: bool = True,
        image: bool = False,
        episode_length: int | None = None,
        physics: ant.Physics | None = None,
    ):
        check_task_options(reward, xy_noise, episode_length, random_start=random_start, image=image)
        self.task = task
        self._episode_length = int(episode_length or task.episode_length)
        self.reward_type = reward
        self.xy_noise = float(xy_noise)
        self.random_start = bool(random_start)
        self.image = bool(image)
        self.physics = physics or ant.Physics()
        self.maze = Maze.create(task.grid, task.scaling)
        self.xml = ant.model_xml(self.maze, self.physics)
        self.mj_model = mujoco.MjModel.from_xml_string(self.xml)
        self.mjx_model = mjx.put_model(self.mj_model)
        self._data_template = mjx.make_data(self.mjx_model)

        s = self.maze.scaling
        self._qpos0 = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        self._torque = jnp.asarray(self.mj_model.actuator_ctrlrange[:, 1], jnp.float32)
        self._walls = jnp.asarray(self.maze.walls)
        self._robot_cell = jnp.asarray(self.maze.robot_cell)
        goal_cells = self.maze.sample_cells(allow_blocks=True)
        start_cells = self.maze.sample_cells(allow_blocks=False)
        self._goal_centers = jnp.asarray(
            np.stack([self.maze.cell_center(i, j) for i, j in goal_cells]), jnp.float32
        )
        self._start_centers = jnp.asarray(
            np.stack([self.maze.cell_center(i, j) for i, j in start_cells]), jnp.float32
        )
        self._goal_half = s / 2 if self.maze.shape != (1, 1) else 6.0
        # Starts keep the torso ~1.2 (a leg's reach) from the cell's edges where the cell allows.
        self._start_half = max(0.0, s / 2 - 1.2) if self.maze.shape != (1, 1) else 0.0
        self._goal_z = task.eval_goal[2] if task.goal_dim == 3 else None
        self._eval_goal = jnp.asarray(task.eval_goal, jnp.float32)
        g = self.maze.mask("g")
        if g.any() and task.goal_dim >= 2:
            center = self.maze.cell_center(*np.argwhere(g)[0])
            if not np.allclose(center, task.eval_goal[:2]):
                raise ValueError(f"{task.name}: eval goal {task.eval_goal} is not the 'g' cell")
        # Image view sources: (centre [K, 2]) per static channel; blocks come from qpos.
        self._wall_centers = self._centers(self.maze.walls)
        self._chasm_centers = self._centers(self.maze.chasms)
        self._block_home = jnp.asarray(
            [self.maze.cell_center(*b.cell) for b in self.maze.blocks], jnp.float32
        ).reshape(-1, 2)
        self._block_xy_dofs = []  # (qpos index of x slide or -1, of y slide or -1) per block
        for k, b in enumerate(self.maze.blocks):
            idx = []
            for axis in "xy":
                if axis in b.axes:
                    jid = mujoco.mj_name2id(
                        self.mj_model, mujoco.mjtObj.mjOBJ_JOINT, f"block{k}_{axis}"
                    )
                    idx.append(int(self.mj_model.jnt_qposadr[jid]))
                else:
                    idx.append(-1)
            self._block_xy_dofs.append(tuple(idx))

    def _centers(self, mask: np.ndarray) -> jax.Array:
        pts = [self.maze.cell_center(i, j) for i, j in np.argwhere(mask)]
        return jnp.asarray(np.array(pts, np.float32).reshape(-1, 2))

    # --- brax Env API -------------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return 29 + (VIEW * VIEW * 3 if self.image else 0) + self.task.goal_dim

    @property
    def dt(self) -> float:
        return self.physics.control_dt

    @property
    def goal_dim(self) -> int:
        return self.task.goal_dim

    def sample_goal(self, rng: jax.Array) -> jax.Array:
        """A goal uniform over the free interior cells (walls and chasms excluded)."""
        xy = sample_in_cells(rng, self._goal_centers, self._goal_half)
        if self._goal_z is not None:
            return jnp.concatenate([xy, jnp.array([self._goal_z], jnp.float32)])
        return xy

    def sample_start(self, rng: jax.Array) -> jax.Array:
        """A torso x, y in a free cell that is neither a wall, a chasm nor a block."""
        return sample_in_cells(rng, self._start_centers, self._start_half)

    def reset(self, rng: jax.Array) -> State:
        """A training reset: random goal, random start if ``random_start``."""
        k_start, k_goal, k_rest = jax.random.split(rng, 3)
        start = self.sample_start(k_start) if self.random_start else jnp.zeros(2)
        return self.reset_to(k_rest, start, self.sample_goal(k_goal))

    def reset_eval(self, rng: jax.Array) -> State:
        """An evaluation reset: the fixed start (origin) and the fixed ``eval_goal``."""
        return self.reset_to(rng, jnp.zeros(2), self._eval_goal)

    def reset_to(self, rng: jax.Array, start_xy: jax.Array, goal: jax.Array) -> State:
        """Reset with the torso at ``start_xy`` (plus the rllab reset noise) and ``goal``."""
        k_qpos, k_qvel, k_env = jax.random.split(rng, 3)
        qpos = self._qpos0
        qpos = qpos.at[:15].add(jax.random.uniform(k_qpos, (15,), minval=-0.1, maxval=0.1))
        qpos = qpos.at[:2].add(start_xy)
        qvel = jnp.zeros(self.mj_model.nv, jnp.float32)
        qvel = qvel.at[:14].set(0.1 * jax.random.normal(k_qvel, (14,)))
        data = self._data_template.replace(qpos=qpos, qvel=qvel)
        goal = jnp.asarray(goal, jnp.float32)
        distance = self._distance(qpos, goal)
        info = {"goal": goal, "rng": k_env, "t": jnp.zeros((), jnp.int32)}
        metrics = {"distance": distance, "success": (distance < SUCCESS_RADIUS).astype(jnp.float32)}
        return State(
            pipeline_state=data,
            obs=self._obs(data.qpos, data.qvel, goal),
            reward=jnp.zeros(()),
            done=jnp.zeros(()),
            metrics=metrics,
            info=info,
        )

    def step(self, state: State, action: jax.Array) -> State:
        """One control step: ``frame_skip`` physics steps, then the xy noise."""
        data = state.pipeline_state.replace(ctrl=jnp.clip(action, -1.0, 1.0) * self._torque)
        data = physics_frames(
            self.mjx_model,
            data,
            self.physics.frame_skip,
            self.physics.matmul_precision,
            self.physics.rk4_unroll,
            self.physics.linalg,
            self.physics.solver_loop,
        )
        rng, k_noise = jax.random.split(state.info["rng"])
        if self.xy_noise > 0:
            data = data.replace(qpos=self.add_xy_noise(data.qpos, k_noise))
        goal = state.info["goal"]
        distance = self._distance(data.qpos, goal)
        success = (distance < SUCCESS_RADIUS).astype(jnp.float32)
        reward = self.reward_fn(distance)
        t = state.info["t"] + 1
        done = (t >= self._episode_length).astype(jnp.float32)
        info = {**state.info, "rng": rng, "t": t}
        return state.replace(
            pipeline_state=data,
            obs=self._obs(data.qpos, data.qvel, goal),
            reward=reward,
            done=done,
            metrics={**state.metrics, "distance": distance, "success": success},
            info=info,
        )

    # --- helpers ------------------------------------------------------------------------
    def add_xy_noise(self, qpos: jax.Array, key: jax.Array) -> jax.Array:
        """Torso x, y + N(0, σ²), reverted where the noisy torso centre is in a wall cell."""
        xy = qpos[:2]
        noisy = xy + self.xy_noise * jax.random.normal(key, (2,))
        return qpos.at[:2].set(jnp.where(self.in_wall(noisy), xy, noisy))

    def reward_fn(self, distance: jax.Array) -> jax.Array:
        """Dense: −0.1·distance; sparse: 1 within the success radius, else 0."""
        if self.reward_type == "dense":
            return -0.1 * distance
        return (distance < SUCCESS_RADIUS).astype(jnp.float32)

    def in_wall(self, xy: jax.Array) -> jax.Array:
        """Whether the point ``xy [..., 2]`` lies in a wall cell (or outside the grid)."""
        s = self.maze.scaling
        j = jnp.round(xy[..., 0] / s).astype(jnp.int32) + self._robot_cell[1]
        i = jnp.round(xy[..., 1] / s).astype(jnp.int32) + self._robot_cell[0]
        n, m = self.maze.shape
        inside = (i >= 0) & (i < n) & (j >= 0) & (j < m)
        wall = self._walls[jnp.clip(i, 0, n - 1), jnp.clip(j, 0, m - 1)]
        if (n, m) == (1, 1):
            return jnp.zeros(xy.shape[:-1], bool)
        return wall | ~inside

    def _distance(self, qpos: jax.Array, goal: jax.Array) -> jax.Array:
        return jnp.linalg.norm(qpos[: self.task.goal_dim] - goal)

    def block_xy(self, qpos: jax.Array) -> jax.Array:
        """Current block centres ``[num_blocks, 2]``."""
        out = []
        for k, (ix, iy) in enumerate(self._block_xy_dofs):
            home = self._block_home[k]
            dx = qpos[ix] if ix >= 0 else 0.0
            dy = qpos[iy] if iy >= 0 else 0.0
            out.append(home + jnp.stack([dx, dy]))
        return jnp.stack(out) if out else jnp.zeros((0, 2))

    def top_down_view(self, qpos: jax.Array) -> jax.Array:
        """The robot-centred 5×5×3 view (walls, chasms, movable blocks), each entry the
        fractional overlap of cell-sized squares, translation only (rllab/HIRO). ``[5, 5, 3]``;
        row index grows with y, column with x, the robot in cell (2, 2).

        Departure from the official splatting (HIRO/LESSON/HLPS ``get_top_down_view``): it
        takes a view coordinate's integer part with ``int()`` (toward zero) but its fraction
        with ``% 1`` (floor), so an object 2.5–3.5 cells below or left of the robot (view
        coordinate in (−1, 0)) is drawn in row/column 0 as if a cell nearer. Here the
        overlap is exact: such an object only reaches the view by its true overlap."""
        s = self.maze.scaling
        offsets = jnp.arange(VIEW, dtype=jnp.float32) - VIEW // 2

        def splat(centers):
            if centers.shape[0] == 0:
                return jnp.zeros((VIEW, VIEW))
            rel = (centers - qpos[:2]) / s  # [K, 2]
            wx = _tent(rel[:, None, 0] - offsets[None, :])  # [K, VIEW] over columns
            wy = _tent(rel[:, None, 1] - offsets[None, :])  # [K, VIEW] over rows
            return jnp.einsum("kr,kc->rc", wy, wx)

        return jnp.stack(
            [splat(self._wall_centers), splat(self._chasm_centers), splat(self.block_xy(qpos))],
            axis=-1,
        )

    def _obs(self, qpos: jax.Array, qvel: jax.Array, goal: jax.Array) -> jax.Array:
        body = jnp.concatenate([qpos[:15], qvel[:14]])
        if not self.image:
            return jnp.concatenate([body, goal])
        body = body.at[:2].set(0.0)
        return jnp.concatenate([body, self.top_down_view(qpos).reshape(-1), goal])
