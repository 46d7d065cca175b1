"""The brax ``Env`` properties every goal-conditioned task here shares, written once."""

from __future__ import annotations

import jax
from brax.envs.base import Env


class GoalEnv(Env):
    """A goal-conditioned task: subclasses set ``self._eval_goal`` and
    ``self._episode_length`` and define the rest of the brax API."""

    @property
    def eval_goal(self) -> jax.Array:
        return self._eval_goal

    @property
    def episode_length(self) -> int:
        return self._episode_length


class MjxGoalEnv(GoalEnv):
    """A goal-conditioned task simulated by MJX from ``self.mj_model`` (one actuator per
    action entry)."""

    @property
    def action_size(self) -> int:
        return self.mj_model.nu

    @property
    def backend(self) -> str:
        return "mjx"
