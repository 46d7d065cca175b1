"""The brax ``Env`` properties every goal-conditioned task here shares, written once."""

from __future__ import annotations

import contextlib
import threading

import jax
from brax.envs.base import Env
from mujoco import mjx
from mujoco.mjx._src import forward as _mjx_forward

MATMUL_PRECISIONS = ("default", "high", "highest")


def check_precision(precision: str) -> str:
    """``precision`` if it is one of :data:`MATMUL_PRECISIONS`, else ``ValueError``."""
    if precision not in MATMUL_PRECISIONS:
        raise ValueError(f"matmul_precision {precision!r}: allowed {MATMUL_PRECISIONS}")
    return precision


RK4_UNROLLS = (1, 2, 3)  # stages of MJX's RK4 loop unrolled; MJX's own choice is 3


class _Delegate:
    """A module stand-in: the given attributes, everything else from ``real``."""

    def __init__(self, real, **overrides):
        self._real = real
        self.__dict__.update(overrides)

    def __getattr__(self, name):
        return getattr(self._real, name)


_REAL_JAX = _mjx_forward.jax
_UNROLL = threading.local()  # this thread's rk4_unroll, None outside the context


def _scan(*args, **kwargs):
    unroll = getattr(_UNROLL, "value", None)
    if unroll is not None:
        kwargs["unroll"] = unroll
    return _REAL_JAX.lax.scan(*args, **kwargs)


_PROXY = _Delegate(_REAL_JAX, lax=_Delegate(_REAL_JAX.lax, scan=_scan))
_LOCK = threading.Lock()
_DEPTH = [0]  # contexts open in any thread; the stand-in is installed while > 0


@contextlib.contextmanager
def rk4_unroll(unroll: int):
    """Trace MJX's RK4 (``mjx.rungekutta4``) with its loop over the three later stages
    unrolled ``unroll`` times instead of MJX's 3.

    The stages run the same operations in the same order either way, but unrolled, XLA
    compiles four copies of ``mjx.forward`` per physics step; rolled (1), two: 45 → 26 s for
    a 64-env U-maze control step on this CPU, run time within 2 % (BENCHMARKS.md "Compile
    time"). Values: bit-identical on a small RK4 model (tested); on the Ant tasks XLA fuses
    the two programs differently and one Push control step differs by float32 rounding
    (≤ 5e-7 in qpos and qvel). Only the module that holds ``rungekutta4`` sees the
    change (its one ``lax.scan`` call goes through a stand-in that applies this thread's
    value; threads outside the context keep MJX's 3); re-entrant and thread-safe (programs
    are traced in parallel threads).
    """
    if unroll not in RK4_UNROLLS:
        raise ValueError(f"rk4_unroll {unroll!r}: allowed {RK4_UNROLLS}")
    previous = getattr(_UNROLL, "value", None)
    _UNROLL.value = unroll
    with _LOCK:
        _DEPTH[0] += 1
        _mjx_forward.jax = _PROXY
    try:
        yield
    finally:
        _UNROLL.value = previous
        with _LOCK:
            _DEPTH[0] -= 1
            if _DEPTH[0] == 0:
                _mjx_forward.jax = _REAL_JAX


def physics_frames(mjx_model, data, frames: int, precision: str, unroll: int = 1):
    """``frames`` MJX steps of ``data`` with every matmul traced at ``precision``
    (``jax.default_matmul_precision``), whatever the program's global default: the physics
    stays exact on accelerators (TF32 is XLA:GPU's default for float32) while the networks
    around it may run at the default. ``unroll``: :func:`rk4_unroll` (RK4 models only)."""
    with jax.default_matmul_precision(precision), rk4_unroll(unroll):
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
