"""The brax ``Env`` properties every goal-conditioned task here shares, written once."""

from __future__ import annotations

import jax
from brax.envs.base import Env
from mujoco import mjx

MATMUL_PRECISIONS = ("default", "high", "highest")


def check_precision(precision: str) -> str:
    """``precision`` if it is one of :data:`MATMUL_PRECISIONS`, else ``ValueError``."""
    if precision not in MATMUL_PRECISIONS:
        raise ValueError(f"matmul_precision {precision!r}: allowed {MATMUL_PRECISIONS}")
    return precision


def physics_frames(mjx_model, data, frames: int, precision: str):
    """``frames`` MJX steps of ``data`` with every matmul traced at ``precision``
    (``jax.default_matmul_precision``), whatever the program's global default: the physics
    stays exact on accelerators (TF32 is XLA:GPU's default for float32) while the networks
    around it may run at the default."""
    with jax.default_matmul_precision(precision):
        return jax.lax.fori_loop(0, frames, lambda _, d: mjx.step(mjx_model, d), data)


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
