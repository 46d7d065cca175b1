"""The brax ``Env`` properties every goal-conditioned task here shares, written once."""

from __future__ import annotations

import contextlib
import functools
import threading

import jax
import jax.numpy as jnp
from brax.envs.base import Env
from mujoco import mjx
from mujoco.mjx._src import forward as _mjx_forward
from mujoco.mjx._src import smooth as _mjx_smooth
from mujoco.mjx._src import solver as _mjx_solver
from mujoco.mjx._src import support as _mjx_support
from mujoco.mjx._src.types import ConeType, SolverType

from envs import linalg as _linalg

MATMUL_PRECISIONS = ("default", "high", "highest")


def check_precision(precision: str) -> str:
    """``precision`` if it is one of :data:`MATMUL_PRECISIONS`, else ``ValueError``."""
    if precision not in MATMUL_PRECISIONS:
        raise ValueError(f"matmul_precision {precision!r}: allowed {MATMUL_PRECISIONS}")
    return precision


RK4_UNROLLS = (1, 2, 3)  # stages of MJX's RK4 loop unrolled; MJX's own choice is 3
LINALGS = ("library", "fused")  # MJX's dense Cholesky: its library calls, or envs.linalg
# The Newton solver's iteration loop: MJX's while_loop, a scan of opt.iterations steps, or
# "auto" (the scan on GPU backends, the while_loop elsewhere)
SOLVER_LOOPS = ("auto", "while", "scan")
GPU_PLATFORMS = ("gpu", "cuda", "rocm")  # JAX backend names of GPUs


class _Delegate:
    """A module stand-in: the given attributes, everything else from ``real``."""

    def __init__(self, real, **overrides):
        self._real = real
        self.__dict__.update(overrides)

    def __getattr__(self, name):
        return getattr(self._real, name)


_REAL_JAX = _mjx_forward.jax
_SETTINGS = threading.local()  # this thread's settings (unroll, linalg, solver_bound), or None


def _scan(*args, **kwargs):
    unroll = getattr(_SETTINGS, "unroll", None)
    if unroll is not None:
        kwargs["unroll"] = unroll
    return _REAL_JAX.lax.scan(*args, **kwargs)


def _cho_factor(*args, **kwargs):
    if getattr(_SETTINGS, "linalg", None) == "fused":
        return _linalg.cho_factor(*args, **kwargs)
    return _REAL_JAX.scipy.linalg.cho_factor(*args, **kwargs)


def _cho_solve(*args, **kwargs):
    if getattr(_SETTINGS, "linalg", None) == "fused":
        return _linalg.cho_solve(*args, **kwargs)
    return _REAL_JAX.scipy.linalg.cho_solve(*args, **kwargs)


def _while_loop(cond_fun, body_fun, init_val):
    """MJX's solver ``while_loop`` (its one: the Newton iterations, ``solver.solve``), or,
    with this thread's ``solver_bound`` set to ``n``, a ``scan`` of ``n`` steps that applies
    ``body_fun`` while ``cond_fun`` holds and keeps the value after: the same result for a
    loop that ends within ``n`` iterations, as MJX's does within ``opt.iterations``
    (``solver_niter >= iterations`` is one of its exit tests). Under ``vmap`` a batched
    ``while_loop`` already runs to the slowest env with per-env selects, so the work is the
    same; what changes is the loop's trip count, known to XLA: XLA:GPU copies an unknown
    loop's predicate to the host after every iteration."""
    bound = getattr(_SETTINGS, "solver_bound", None)
    if bound is None:
        return _REAL_JAX.lax.while_loop(cond_fun, body_fun, init_val)

    def step(value, _):
        going = cond_fun(value)
        advanced = body_fun(value)
        return jax.tree.map(lambda new, old: jnp.where(going, new, old), advanced, value), None

    return _REAL_JAX.lax.scan(step, init_val, None, length=bound)[0]


def resolve_solver_loop(solver_loop: str, backend: str | None = None) -> str:
    """``"while"`` or ``"scan"`` for ``solver_loop`` on ``backend`` (default: JAX's default
    backend); ``"auto"`` is the scan on GPU backends."""
    if solver_loop not in SOLVER_LOOPS:
        raise ValueError(f"solver_loop {solver_loop!r}: allowed {SOLVER_LOOPS}")
    if solver_loop != "auto":
        return solver_loop
    backend = jax.default_backend() if backend is None else backend
    return "scan" if backend in GPU_PLATFORMS else "while"


_MJX_UPDATE_GRADIENT = _mjx_solver._update_gradient


def _update_gradient(m, d, ctx):
    """MJX's Newton gradient step (``solver._update_gradient``) with ``linalg="fused"``: the
    Hessian ``H = M + Jᵀ diag(D · active) J`` summed over the constraint rows as elementwise
    code (``[nefc, nv, nv]`` products reduced over rows) instead of a ``dot``, then factored
    and solved with :mod:`envs.linalg`; ``grad = Ma − qfrc_smooth − qfrc_constraint`` and
    ``Mgrad = H⁻¹ grad`` as in MJX. MJX's own function for anything else (CG, elliptic cones,
    sparse mass matrices, other threads)."""
    if (
        getattr(_SETTINGS, "linalg", None) != "fused"
        or m.opt.solver != SolverType.NEWTON
        or m.opt.cone != ConeType.PYRAMIDAL
        or _mjx_support.is_sparse(m)
    ):
        return _MJX_UPDATE_GRADIENT(m, d, ctx)
    grad = ctx.Ma - d.qfrc_smooth - ctx.qfrc_constraint
    jac = d._impl.efc_J  # [nefc, nv]
    weighted = (d._impl.efc_D * ctx.active)[:, None] * jac
    hessian = d._impl.M + (jac[:, :, None] * weighted[:, None, :]).sum(axis=0)
    hessian = 0.5 * (hessian + hessian.T)  # as MJX: symmetric for the factor
    mgrad = _linalg.cho_solve(_linalg.cho_factor(hessian), grad)
    return ctx.replace(grad=grad, Mgrad=mgrad)


_SCIPY = _Delegate(
    _REAL_JAX.scipy,
    linalg=_Delegate(_REAL_JAX.scipy.linalg, cho_factor=_cho_factor, cho_solve=_cho_solve),
)
# Stand-ins for the ``jax`` name of MJX's modules: the RK4 loop is forward's only lax.scan;
# smooth (factor_m, solve_m), solver (the Newton step) and forward (implicit) factor matrices.
_PROXIES = {
    _mjx_forward: _Delegate(_REAL_JAX, lax=_Delegate(_REAL_JAX.lax, scan=_scan), scipy=_SCIPY),
    _mjx_smooth: _Delegate(_REAL_JAX, scipy=_SCIPY),
    _mjx_solver: _Delegate(
        _REAL_JAX, scipy=_SCIPY, lax=_Delegate(_REAL_JAX.lax, while_loop=_while_loop)
    ),
}
_LOCK = threading.Lock()
_DEPTH = [0]  # contexts open in any thread; the stand-ins are installed while > 0


@contextlib.contextmanager
def _mjx_settings(**values):
    """Trace MJX with this thread's ``values`` (``unroll``, ``linalg``, ``solver_bound``) in
    effect: while any
    thread has a context open, MJX's modules see the stand-ins, which apply the calling
    thread's values (threads outside a context get MJX's own behaviour); re-entrant."""
    previous = {k: getattr(_SETTINGS, k, None) for k in values}
    for k, v in values.items():
        setattr(_SETTINGS, k, v)
    with _LOCK:
        _DEPTH[0] += 1
        for module, proxy in _PROXIES.items():
            module.jax = proxy
        _mjx_solver._update_gradient = _update_gradient
    try:
        yield
    finally:
        for k, v in previous.items():
            setattr(_SETTINGS, k, v)
        with _LOCK:
            _DEPTH[0] -= 1
            if _DEPTH[0] == 0:
                for module in _PROXIES:
                    module.jax = _REAL_JAX
                _mjx_solver._update_gradient = _MJX_UPDATE_GRADIENT


def rk4_unroll(unroll: int):
    """Trace MJX's RK4 (``mjx.rungekutta4``) with its loop over the three later stages
    unrolled ``unroll`` times instead of MJX's 3.

    The stages run the same operations in the same order either way, but unrolled, XLA
    compiles four copies of ``mjx.forward`` per physics step; rolled (1), two: 45 → 26 s for
    a 64-env U-maze control step on this CPU, run time within 2 % (BENCHMARKS.md "Compile
    time"). Values: bit-identical on a small RK4 model (tested); on the Ant tasks XLA fuses
    the two programs differently and one Push control step differs by float32 rounding
    (≤ 5e-7 in qpos and qvel). Only the ``lax.scan`` of the module that holds
    ``rungekutta4`` (its one call) goes through a stand-in that applies this thread's value
    (threads outside the context keep MJX's 3; the stand-ins of ``smooth`` and ``solver``
    override only their Cholesky calls, :func:`mjx_linalg`); re-entrant and thread-safe
    (programs are traced in parallel threads).
    """
    if unroll not in RK4_UNROLLS:
        raise ValueError(f"rk4_unroll {unroll!r}: allowed {RK4_UNROLLS}")
    return _mjx_settings(unroll=unroll)


def mjx_linalg(linalg: str):
    """Trace MJX's dense linear algebra (the mass matrix's Cholesky; the Newton solver's
    Hessian ``M + Jᵀ D J`` and its Cholesky) with ``linalg``: ``"library"`` (MJX's own: a
    ``dot`` for the Hessian, ``jax.scipy.linalg`` calls, i.e. LAPACK, cuSOLVER and cuBLAS
    kernels) or ``"fused"`` (the Hessian as an elementwise product summed over constraint
    rows, :func:`_update_gradient`, and :mod:`envs.linalg`'s Cholesky: code that XLA fuses;
    equal up to float32 rounding). Thread-safe like :func:`rk4_unroll`."""
    if linalg not in LINALGS:
        raise ValueError(f"linalg {linalg!r}: allowed {LINALGS}")
    return _mjx_settings(linalg=linalg)


def solver_loop(loop: str, iterations: int):
    """Trace MJX's Newton solver with its iteration loop as ``loop``: ``"while"`` (MJX's
    ``lax.while_loop``) or ``"scan"`` (a ``scan`` of ``iterations`` steps, the model's
    ``opt.iterations``; :func:`_while_loop`): the same values (tested), a trip count XLA
    knows. Thread-safe like :func:`rk4_unroll`."""
    if loop not in ("while", "scan"):
        raise ValueError(f"solver_loop {loop!r}: allowed ('while', 'scan') after 'auto'")
    return _mjx_settings(solver_bound=int(iterations) if loop == "scan" else None)


def physics_frames(
    mjx_model,
    data,
    frames: int,
    precision: str,
    unroll: int = 1,
    linalg: str = "library",
    loop: str = "auto",
):
    """``frames`` MJX steps of ``data`` with every matmul traced at ``precision``
    (``jax.default_matmul_precision``), whatever the program's global default: the physics
    stays exact on accelerators (TF32 is XLA:GPU's default for float32) while the networks
    around it may run at the default. ``unroll``: :func:`rk4_unroll` (RK4 models only);
    ``linalg``: :func:`mjx_linalg`; ``loop``: :func:`solver_loop` (``"auto"``:
    :func:`resolve_solver_loop` on JAX's default backend).

    Traced once per process: the frames are a nested ``jax.jit(..., inline=True)`` of
    ``(mjx_model, data)`` per setting (:func:`_physics_program`), so JAX keeps their jaxpr
    (keyed by the model's static structure and the arrays' shapes), and under ``vmap`` the
    batched one per batch size. A later program that steps an equal model (the trainer's
    evaluation beside its training interval, an env built again) reuses them instead of
    running MJX's Python again: ≈ 9–14 s of tracing per vmapped Ant step on this CPU, 0.1–0.4 s
    reused, 4–6 s at a new batch size. Inlined, the program is the one traced in place (the
    same optimised HLO to a few instructions; with a plain nested jit XLA got 10 % more
    instructions on the CPU and 2–3 % more fusions on an H100) and its values are
    bit-identical (tested)."""
    loop = resolve_solver_loop(loop)
    return _physics_program(int(frames), precision, int(unroll), linalg, loop)(mjx_model, data)


@functools.cache
def _physics_program(frames: int, precision: str, unroll: int, linalg: str, loop: str):
    """The jitted ``(mjx_model, data) -> data`` of :func:`physics_frames`, one per setting."""

    def run(mjx_model, data):
        with (
            jax.default_matmul_precision(precision),
            rk4_unroll(unroll),
            mjx_linalg(linalg),
            solver_loop(loop, mjx_model.opt.iterations),
        ):
            return jax.lax.fori_loop(0, frames, lambda _, d: mjx.step(mjx_model, d), data)

    return jax.jit(run, inline=True)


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
