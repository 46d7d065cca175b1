"""``point``: a goal-conditioned point mass in an open square, for fast learning checks.

No physics engine: ``pos ← clip(pos + max_step · clip(a, −1, 1), −size, size)`` (+ optional
xy noise). Same API as the Ant tasks (brax ``Env``; ``info["goal"]``, ``metrics["distance"]``
and ``metrics["success"]``, ``reset_eval`` to a fixed start and ``eval_goal``), so the
trainer, the auto-reset wrapper and the tests run on it unchanged and compile in seconds.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import State

from envs.base import GoalEnv
from envs.maze_env import check_task_options, is_real


class PointMassEnv(GoalEnv):
    """What the point-mass tasks share: observation ``[pos (2), goal (2)]``, action ``[2]`` in
    ``[-1, 1]``, no physics engine (``pipeline_state`` is the position), ``reset_to``, and
    success within ``self.success_radius``. Subclasses set ``_episode_length``,
    ``_eval_goal`` and ``success_radius`` and define ``reset``, ``reset_eval`` and ``step``."""

    @property
    def observation_size(self) -> int:
        return 4

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "none"

    @property
    def dt(self) -> float:
        return 1.0

    @property
    def goal_dim(self) -> int:
        return 2

    def reset_to(self, rng: jax.Array, start_xy: jax.Array, goal: jax.Array) -> State:
        """Reset with the point exactly at ``start_xy`` and ``goal``."""
        pos = jnp.asarray(start_xy, jnp.float32)
        goal = jnp.asarray(goal, jnp.float32)
        distance = jnp.linalg.norm(pos - goal)
        return State(
            pipeline_state=pos,
            obs=jnp.concatenate([pos, goal]),
            reward=jnp.zeros(()),
            done=jnp.zeros(()),
            metrics={"distance": distance, "success": self._success(distance)},
            info={"goal": goal, "rng": rng, "t": jnp.zeros((), jnp.int32)},
        )

    def _success(self, distance):
        return (distance < self.success_radius).astype(jnp.float32)


class PointEnv(PointMassEnv):
    """Observation ``[pos (2), goal (2)]``; action ``[2]`` in ``[-1, 1]``.

    Args:
      reward: ``"dense"`` (−distance) or ``"sparse"`` (1 within ``success_radius``, else 0).
      xy_noise: σ of Gaussian noise added to the position after every step.
      random_start: training resets start uniformly in the square (else at the origin).
      episode_length: time limit in steps.
      size: half-width of the square; ``max_step``: the largest move per step.
    """

    def __init__(
        self,
        reward: str = "dense",
        xy_noise: float = 0.0,
        random_start: bool = True,
        episode_length: int | None = None,
        size: float = 2.0,
        max_step: float = 0.4,
        success_radius: float = 0.3,
    ):
        check_task_options(reward, xy_noise, episode_length, random_start=random_start)
        for name, value in (
            ("size", size),
            ("max_step", max_step),
            ("success_radius", success_radius),
        ):
            if not is_real(value) or not value > 0:
                raise ValueError(f"{name} must be a number > 0, got {value!r}")
        self.reward_type = reward
        self.xy_noise = float(xy_noise)
        self.random_start = bool(random_start)
        self._episode_length = int(episode_length or 25)
        self.size, self.max_step, self.success_radius = float(size), float(max_step), success_radius
        self._eval_goal = jnp.array([0.75 * size, 0.75 * size], jnp.float32)

    def _uniform(self, key):
        return jax.random.uniform(key, (2,), minval=-self.size, maxval=self.size)

    def reset(self, rng: jax.Array) -> State:
        k_start, k_goal, k_env = jax.random.split(rng, 3)
        start = self._uniform(k_start) if self.random_start else jnp.zeros(2)
        return self.reset_to(k_env, start, self._uniform(k_goal))

    def reset_eval(self, rng: jax.Array) -> State:
        return self.reset_to(rng, jnp.zeros(2), self._eval_goal)

    def step(self, state: State, action: jax.Array) -> State:
        rng, k_noise = jax.random.split(state.info["rng"])
        pos = state.pipeline_state + self.max_step * jnp.clip(action, -1.0, 1.0)
        if self.xy_noise > 0:
            pos = pos + self.xy_noise * jax.random.normal(k_noise, (2,))
        pos = jnp.clip(pos, -self.size, self.size)
        goal = state.info["goal"]
        distance = jnp.linalg.norm(pos - goal)
        success = self._success(distance)
        reward = -distance if self.reward_type == "dense" else success
        t = state.info["t"] + 1
        return state.replace(
            pipeline_state=pos,
            obs=jnp.concatenate([pos, goal]),
            reward=reward,
            done=(t >= self._episode_length).astype(jnp.float32),
            metrics={**state.metrics, "distance": distance, "success": success},
            info={**state.info, "rng": rng, "t": t},
        )
