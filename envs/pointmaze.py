"""``pointmaze``: a goal-conditioned point mass in the U-maze of ``antmaze``, no physics engine.

The layout, scaling, evaluation start and goal, success radius, rewards, xy noise and the start
and goal distributions are those of the ``antmaze`` task (:data:`envs.tasks.TASKS`), so a
hierarchical agent can be checked for learning the maze on the CPU in minutes.

Dynamics, per step with ``d = max_step · clip(a, −1, 1)``: move along x (``x ← x + d_x``,
undone if the point would be in a wall cell), then along y likewise, so the point slides along
walls; then add ``N(0, xy_noise²)`` to x, y, undone if the noisy point is in a wall cell. A wall
cell is found as in :meth:`envs.maze_env.AntMazeEnv.in_wall` (the nearest cell centre, with the
robot cell at the origin; outside the grid counts as wall), so the point never enters a wall.

State layout (brax ``State``): ``pipeline_state`` is the position ``[2]``; ``obs`` is
``[x, y, goal_x, goal_y]``; ``info`` holds ``goal``, ``rng`` (split at every step for the
noise) and ``t``; ``metrics`` hold ``distance`` and ``success`` (distance < 1.5). ``done`` is
the time limit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State

from envs.maze import Maze
from envs.maze_env import SUCCESS_RADIUS, check_task_options, is_real, sample_in_cells
from envs.point import PointMassEnv
from envs.tasks import TASKS

TASK = TASKS["antmaze"]


def grid_in_wall(
    walls: jax.Array, robot_cell: tuple[int, int], scaling: float, xy: jax.Array
) -> jax.Array:
    """Whether the points ``xy [..., 2]`` lie in a wall cell of ``walls [n, m]`` or outside the
    grid: the cell is the nearest cell centre, ``(round(x / S) + j_r, round(y / S) + i_r)``."""
    j = jnp.round(xy[..., 0] / scaling).astype(jnp.int32) + robot_cell[1]
    i = jnp.round(xy[..., 1] / scaling).astype(jnp.int32) + robot_cell[0]
    n, m = walls.shape
    inside = (i >= 0) & (i < n) & (j >= 0) & (j < m)
    return walls[jnp.clip(i, 0, n - 1), jnp.clip(j, 0, m - 1)] | ~inside


class PointMazeEnv(PointMassEnv):
    """Observation ``[pos (2), goal (2)]``; action ``[2]`` in ``[-1, 1]``. Build it with
    ``envs.make("pointmaze", ...)``.

    Args:
      reward: ``"dense"`` (−0.1·distance) or ``"sparse"`` (1 within 1.5 of the goal, else 0).
      xy_noise: σ of the Gaussian noise added to x, y after every step (a noise step that
        would land in a wall cell is undone).
      random_start: training resets start uniformly in a free cell, as the Ant tasks do
        (within ``S/2 − 1.2`` of its centre); otherwise at the origin. Goals always resample
        uniformly over the free cells at training resets; :meth:`reset_eval` starts at the
        origin with ``eval_goal`` (0, 8).
      episode_length: time limit in steps (default 100).
      max_step: the largest move per axis per step, ``0 < max_step < S`` (4; a move of a
        whole cell would jump a one-cell wall).
    """

    def __init__(
        self,
        reward: str = "dense",
        xy_noise: float = 0.1,
        random_start: bool = True,
        episode_length: int | None = None,
        max_step: float = 1.0,
    ):
        check_task_options(reward, xy_noise, episode_length, random_start=random_start)
        self.maze = Maze.create(TASK.grid, TASK.scaling)
        s = self.maze.scaling
        # < one cell: only a move's end point is tested, and a move of exactly S from one
        # face of a one-cell wall lands on the other face (both count as free)
        if not is_real(max_step) or not 0 < max_step < s:
            raise ValueError(
                f"max_step must be a number in (0, {s:g}) (under one cell), got {max_step!r}"
            )
        self.reward_type = reward
        self.xy_noise = float(xy_noise)
        self.random_start = bool(random_start)
        self._episode_length = int(episode_length or 100)
        self.max_step = float(max_step)
        self.success_radius = SUCCESS_RADIUS
        self._walls = jnp.asarray(self.maze.walls)
        self._robot_cell = self.maze.robot_cell

        def centers(cells):
            return jnp.asarray(np.stack([self.maze.cell_center(i, j) for i, j in cells]), "float32")

        self._goal_centers = centers(self.maze.sample_cells(allow_blocks=True))
        self._start_centers = centers(self.maze.sample_cells(allow_blocks=False))
        self._goal_half = s / 2
        self._start_half = max(0.0, s / 2 - 1.2)  # as AntMazeEnv.sample_start
        self._eval_goal = jnp.asarray(TASK.eval_goal, jnp.float32)

    def sample_goal(self, rng: jax.Array) -> jax.Array:
        """A goal uniform over the free interior cells (as the Ant tasks)."""
        return sample_in_cells(rng, self._goal_centers, self._goal_half)

    def sample_start(self, rng: jax.Array) -> jax.Array:
        """A start uniform in a free cell, within ``S/2 − 1.2`` of its centre (as the Ants)."""
        return sample_in_cells(rng, self._start_centers, self._start_half)

    def reset(self, rng: jax.Array) -> State:
        """A training reset: random goal, random start if ``random_start``."""
        k_start, k_goal, k_env = jax.random.split(rng, 3)
        start = self.sample_start(k_start) if self.random_start else jnp.zeros(2)
        return self.reset_to(k_env, start, self.sample_goal(k_goal))

    def reset_eval(self, rng: jax.Array) -> State:
        """An evaluation reset: the origin and ``eval_goal``."""
        return self.reset_to(rng, jnp.zeros(2), self._eval_goal)

    def step(self, state: State, action: jax.Array) -> State:
        """One step: the move (x, then y, each undone into a wall), then the xy noise."""
        rng, k_noise = jax.random.split(state.info["rng"])
        pos = self.move(state.pipeline_state, action)
        if self.xy_noise > 0:
            noisy = pos + self.xy_noise * jax.random.normal(k_noise, (2,))
            pos = jnp.where(self.in_wall(noisy), pos, noisy)
        goal = state.info["goal"]
        distance = jnp.linalg.norm(pos - goal)
        t = state.info["t"] + 1
        return state.replace(
            pipeline_state=pos,
            obs=jnp.concatenate([pos, goal]),
            reward=self.reward_fn(distance),
            done=(t >= self._episode_length).astype(jnp.float32),
            metrics={**state.metrics, "distance": distance, "success": self._success(distance)},
            info={**state.info, "rng": rng, "t": t},
        )

    # --- helpers ------------------------------------------------------------------------
    def move(self, pos: jax.Array, action: jax.Array) -> jax.Array:
        """``pos + max_step · clip(action, −1, 1)``, along x then y, each axis's move undone
        where it would end in a wall cell (noise-free)."""
        d = self.max_step * jnp.clip(action, -1.0, 1.0)
        x = pos.at[0].add(d[0])
        pos = jnp.where(self.in_wall(x), pos, x)
        y = pos.at[1].add(d[1])
        return jnp.where(self.in_wall(y), pos, y)

    def in_wall(self, xy: jax.Array) -> jax.Array:
        """Whether ``xy [..., 2]`` lies in a wall cell (or outside the grid)."""
        return grid_in_wall(self._walls, self._robot_cell, self.maze.scaling, xy)

    def reward_fn(self, distance: jax.Array) -> jax.Array:
        """Dense: −0.1·distance; sparse: 1 within the success radius, else 0."""
        if self.reward_type == "dense":
            return -0.1 * distance
        return self._success(distance)
