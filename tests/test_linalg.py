"""envs.linalg (fused dense Cholesky) against float64 SciPy, and MJX traced with it."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import scipy.linalg
from conftest import RK4_TOY, ROLLOUT_ENVS
from mujoco import mjx

import envs
from envs import base, linalg


def _spd(rng, batch, n):
    a = rng.normal(size=(batch, n, n))
    return a @ a.transpose(0, 2, 1) + n * np.eye(n)


@pytest.mark.parametrize("n", [1, 5, 16])
@pytest.mark.parametrize("lower", [False, True])
def test_factor_and_solve_match_scipy(rng, n, lower):
    a, b = _spd(rng, 4, n), rng.normal(size=(4, n, 3))
    c, lo = linalg.cho_factor(jnp.asarray(a, jnp.float32), lower=lower)
    assert lo is lower
    ref = np.stack([scipy.linalg.cholesky(x, lower=lower) for x in a])
    np.testing.assert_allclose(np.asarray(c), ref, rtol=0, atol=2e-6 * np.abs(ref).max())
    solved = np.linalg.solve(a, b)
    for rhs, want in ((b, solved), (b[..., 0], solved[..., 0])):  # matrix and vector b
        x = np.asarray(linalg.cho_solve((c, lo), jnp.asarray(rhs, jnp.float32)))
        assert x.shape == want.shape
        np.testing.assert_allclose(x, want, rtol=0, atol=1e-5 * np.abs(want).max())
    # jax.scipy's factor works with this solve (MJX may mix them: io.py factors on the host)
    jax_factor = jax.scipy.linalg.cho_factor(jnp.asarray(a, jnp.float32), lower=lower)
    x = np.asarray(linalg.cho_solve(jax_factor, jnp.asarray(b, jnp.float32)))
    np.testing.assert_allclose(x, solved, rtol=0, atol=1e-5 * np.abs(solved).max())


def test_not_positive_definite_gives_nan_like_the_library():
    assert np.isnan(np.asarray(linalg.cho_factor(-jnp.eye(3))[0])).any()


def _library_calls(fn, *args) -> tuple[bool, bool]:
    """Whether ``fn``'s trace (not compiled) has a Cholesky and a triangular-solve primitive."""
    jaxpr = str(jax.jit(fn).trace(*args).jaxpr)
    return "cholesky" in jaxpr, "triangular_solve" in jaxpr


def test_mjx_traced_with_fused_linalg_makes_no_library_calls():
    """physics_frames(linalg="fused") routes MJX's mass-matrix and Newton factorisations to
    envs.linalg: the traced Ant Push step has no Cholesky or triangular-solve primitive (the
    LAPACK/cuSOLVER/cuBLAS calls), which MJX's own trace of the same physics has, and the
    Newton Hessian is no ``dot`` (two fewer per RK4 stage's solve); MJX's modules are left
    as they were. (The values: the RK4 test in test_maze_env.py.)"""
    from mujoco.mjx._src import smooth, solver

    fused = envs.make("antpush", linalg="fused")
    state = jax.eval_shape(fused.reset, jax.random.PRNGKey(0))
    action = jax.ShapeDtypeStruct((fused.action_size,), jnp.float32)
    assert _library_calls(fused.step, state, action) == (False, False)
    model = mjx.put_model(mujoco.MjModel.from_xml_string(RK4_TOY))
    data = mjx.make_data(model)
    dots = {}
    for la, calls in (("library", True), ("fused", False)):
        frames = lambda d, la=la: base.physics_frames(model, d, 2, "highest", 1, la)  # noqa: E731
        assert _library_calls(frames, data) == (calls, calls), la
        dots[la] = str(jax.jit(frames).trace(data).jaxpr).count("dot_general")
    assert dots["fused"] < dots["library"], dots  # the Hessian's Jᵀ D J: a reduction
    assert smooth.jax is jax and solver.jax is jax
    assert solver._update_gradient is base._MJX_UPDATE_GRADIENT  # MJX's own again
    with pytest.raises(ValueError, match=r"linalg 'cusolver': allowed \('library', 'fused'\)"):
        envs.make("antmaze", linalg="cusolver")


@pytest.mark.parametrize("name", ["antpush"])  # groups it with the task's rollout tests
def test_fused_newton_step_matches_mjx_on_ant_push_contacts(rollout, name):
    """linalg="fused"'s Newton step (``envs.base._update_gradient``) at Ant Push's size: on
    the shared rollout's states (16 DOFs; the feet on the floor, the block on its floor and
    walls), MJX's solver context built with the fused Hessian ``M + Jᵀ D J`` and Cholesky has
    the same preconditioned gradient ``Mgrad = H⁻¹ grad`` as MJX's own, to float32 rounding.
    (Small: the context alone is compiled, not a physics step.)"""
    from mujoco.mjx._src import solver

    r = rollout(name)
    state = r.trajectory()[0]  # the rollout's end: an episode boundary, fresh resets
    action = np.random.default_rng(0).uniform(-1, 1, (ROLLOUT_ENVS, r.env.action_size))
    for _ in range(5):  # the shared step program: the ant lands and walks into contacts
        state = r.step(state, action)
    data = state.pipeline_state  # [ROLLOUT_ENVS] envs
    model = r.env.mjx_model

    def context(la):
        def one(d):
            # the solver's cold start: the unconstrained acceleration, which contacts resist
            with jax.default_matmul_precision("highest"), base.mjx_linalg(la):
                ctx = solver.Context.create(model, d.replace(qacc=d.qacc_smooth))
            return ctx.grad, ctx.Mgrad, ctx.active

        return jax.device_get(jax.jit(jax.vmap(one))(data))

    grad, mgrad, active = context("library")
    fused_grad, fused_mgrad, fused_active = context("fused")
    # nv 16 (17 where envs.ant.padding_dofs pads: on GPUs)
    assert mgrad.shape == (ROLLOUT_ENVS, r.env.mj_model.nv) and r.env.mj_model.nv in (16, 17)
    assert active.sum(axis=1).min() >= 4  # in contact
    np.testing.assert_array_equal(fused_active, active)
    np.testing.assert_allclose(fused_grad, grad, rtol=1e-5, atol=1e-5)
    # per env, relative to its largest entry (Mgrad spans orders of magnitude across DOFs)
    error = np.abs(fused_mgrad - mgrad).max(axis=1) / np.abs(mgrad).max(axis=1)
    assert error.max() < 1e-4, error
    assert not np.allclose(mgrad, grad, rtol=0.1)  # a real preconditioner, not the identity
    assert solver._update_gradient is base._MJX_UPDATE_GRADIENT
