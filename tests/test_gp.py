"""hlps_jax.gp against float64 NumPy/SciPy references and tinygp."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tinygp
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.distance import cdist
from tinygp.kernels.distance import L2Distance

from hlps_jax import gp

F32 = dict(rtol=2e-5, atol=2e-5)


def matern32_ref(x1, x2, amplitude, lengthscale):
    d = cdist(np.asarray(x1, np.float64), np.asarray(x2, np.float64))
    r = np.sqrt(3.0) * d / lengthscale
    return amplitude * (1 + r) * np.exp(-r)


def posterior_ref(x, f, amplitude, lengthscale, noise):
    c = matern32_ref(x, x, amplitude, lengthscale)
    a = c + noise * np.eye(len(x))
    mean = c @ np.linalg.solve(a, np.asarray(f, np.float64))
    var = np.diag(c - c @ np.linalg.solve(a, c))
    return mean, var


BATCHES = [(), (5,), (2, 3)]


@pytest.mark.parametrize("batch", BATCHES)
def test_matern32_matches_numpy(rng, batch):
    x1 = rng.normal(size=batch + (4, 3)).astype(np.float32)
    x2 = rng.normal(size=batch + (6, 3)).astype(np.float32)
    amp, ell = 1.7, 0.9
    got = np.asarray(gp.matern32(x1, x2, amp, ell))
    assert got.shape == batch + (4, 6)
    flat1, flat2 = x1.reshape(-1, 4, 3), x2.reshape(-1, 6, 3)
    want = np.stack([matern32_ref(a, b, amp, ell) for a, b in zip(flat1, flat2, strict=True)])
    np.testing.assert_allclose(got.reshape(-1, 4, 6), want, **F32)


def test_matern32_per_batch_hyper_parameters(rng):
    x = rng.normal(size=(3, 4, 2)).astype(np.float32)
    amp = np.array([0.5, 1.0, 2.0], np.float32)
    ell = np.array([0.3, 1.0, 4.0], np.float32)
    got = np.asarray(gp.matern32(x, x, amp, ell))
    for i in range(3):
        np.testing.assert_allclose(got[i], matern32_ref(x[i], x[i], amp[i], ell[i]), **F32)


def test_matern32_diagonal_gradient_is_finite_and_zero():
    # D = 0 on the diagonal: a naive sqrt has an infinite derivative there.
    x = jnp.array([[0.3, -1.2, 2.0], [0.3, -1.2, 2.0], [1.0, 0.0, 0.0]])

    def total(x, amp, ell):
        return jnp.sum(gp.matern32(x, x, amp, ell))

    gx, gamp, gell = jax.grad(total, argnums=(0, 1, 2))(x, 1.3, 0.7)
    assert np.all(np.isfinite(gx)) and np.isfinite(gamp) and np.isfinite(gell)
    # dκ/dD = −γ²λ²D e^{−λD} vanishes at D = 0: two coincident points pull on each other with
    # zero force, so the gradient on x comes only from the distinct third point.
    _, vjp = jax.vjp(lambda x0: gp.matern32(x0[None], x[:2], 1.3, 0.7), x[0])
    np.testing.assert_allclose(vjp(jnp.ones((1, 2)))[0], 0.0, atol=1e-7)


@settings(max_examples=12, deadline=None)
@given(
    batch=st.sampled_from(BATCHES),
    n=st.sampled_from([1, 3, 8, 12]),  # 12: past UNROLL_MAX, the LAPACK path
    d=st.sampled_from([1, 2]),
    seed=st.integers(0, 2**31 - 1),
    log_amp=st.floats(-1.0, 1.0),
    log_ell=st.floats(-1.0, 1.5),
    log_noise=st.floats(-3.0, 0.0),
)
def test_batch_posterior_matches_numpy(batch, n, d, seed, log_amp, log_ell, log_noise):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=batch + (n, 4)).astype(np.float32)
    f = rng.normal(size=batch + (n, d)).astype(np.float32)
    amp, ell, noise = np.exp([log_amp, log_ell, log_noise])
    mean, var = gp.batch_posterior(x, f, amp, ell, noise)
    assert mean.shape == batch + (n, d) and var.shape == batch + (n,)
    flat_x, flat_f = x.reshape(-1, n, 4), f.reshape(-1, n, d)
    for i, (xi, fi) in enumerate(zip(flat_x, flat_f, strict=True)):
        want_mean, want_var = posterior_ref(xi, fi, amp, ell, noise)
        np.testing.assert_allclose(np.asarray(mean).reshape(-1, n, d)[i], want_mean, atol=1e-4)
        np.testing.assert_allclose(np.asarray(var).reshape(-1, n)[i], want_var, atol=1e-4)


def test_unrolled_cholesky_matches_lapack_in_values_and_gradients(rng):
    """The unrolled factorisation (windows up to UNROLL_MAX states) against
    jax.scipy.linalg.cho_factor / cho_solve, values and gradients, at every small n."""
    from jax.scipy.linalg import cho_factor, cho_solve

    def gram(x):
        return gp.matern32(x, x, 1.2, 0.9) + 0.1 * jnp.eye(x.shape[-2])

    def unrolled(x, b):
        return gp.cho_solve_unrolled(gp.cholesky_unrolled(gram(x)), b)

    def lapack(x, b):
        return cho_solve(cho_factor(gram(x), lower=True), b)

    def check(solve):  # one compiled program per form and n: values, factor, gradients
        def run(x, b):
            grads = jax.grad(lambda x, b: jnp.sum(solve(x, b) ** 2), argnums=(0, 1))(x, b)
            return solve(x, b), grads

        return jax.jit(run)

    factor_of = jax.jit(lambda x: gp.cholesky_unrolled(gram(x)))
    for n in (1, 2, 3, 5, gp.UNROLL_MAX):
        x = rng.normal(size=(5, n, 3)).astype(np.float32)
        b = rng.normal(size=(5, n, 2)).astype(np.float32)
        (got, g_unrolled), (want, g_lapack) = check(unrolled)(x, b), check(lapack)(x, b)
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
        factor = factor_of(x)
        dense = np.zeros((5, n, n), np.float32)
        for i in range(n):
            for j in range(i + 1):
                dense[:, i, j] = factor[i][j]
        np.testing.assert_allclose(dense, np.linalg.cholesky(np.asarray(gram(x))), atol=1e-5)
        for a, c in zip(g_unrolled, g_lapack, strict=True):
            np.testing.assert_allclose(a, c, rtol=2e-3, atol=2e-4)


def test_small_windows_compile_without_a_solver_call(rng):
    """HLPS's 3-state windows: no LAPACK/cuSOLVER custom call in the posterior's program,
    forward or backward (a call per batch of tiny matrices breaks fusion); above UNROLL_MAX
    the factorisation is a solver call."""

    def program(n):
        x = jnp.zeros((4, n, 3))
        f = jnp.zeros((4, n, 2))
        loss = lambda x, f: jnp.sum(gp.batch_posterior(x, f, 1.0, 1.0, 0.1)[0])  # noqa: E731
        return jax.jit(jax.grad(loss, argnums=(0, 1))).lower(x, f).as_text()

    assert "custom_call" not in program(3)
    assert "custom_call" in program(gp.UNROLL_MAX + 1)


def test_batch_posterior_matches_tinygp(rng):
    # An independent GP library (float64), with the Euclidean distance the paper specifies.
    x = rng.normal(size=(7, 3))
    f = rng.normal(size=(7, 2))
    amp, ell, noise = 1.4, 1.1, 0.2
    mean, var = gp.batch_posterior(x.astype(np.float32), f.astype(np.float32), amp, ell, noise)
    with jax.enable_x64(True):
        kernel = amp * tinygp.kernels.Matern32(scale=ell, distance=L2Distance())
        prior = tinygp.GaussianProcess(kernel, jnp.asarray(x), diag=noise)
        for j in range(2):
            post = prior.condition(jnp.asarray(f[:, j]), jnp.asarray(x)).gp
            np.testing.assert_allclose(mean[:, j], np.asarray(post.loc), atol=2e-5)
            np.testing.assert_allclose(var, np.asarray(post.variance), atol=2e-5)


def test_isolated_states_get_the_exact_gain_not_the_official_bug():
    # At the official defaults (γ² = e, σ² = e⁻³) and far-apart states the exact posterior is
    # γ²/(γ²+σ²)·f ≈ 0.982·f; the official cholesky_solve misuse gives γ²/(γ²+σ²)²·f ≈ 0.355·f.
    amp, noise = np.e, np.exp(-3.0)
    x = jnp.array([[0.0, 0.0], [100.0, 0.0], [0.0, 100.0]])
    f = jnp.array([[1.0, -2.0], [0.5, 0.0], [3.0, 1.0]])
    mean, var = gp.batch_posterior(x, f, amp, 1.0, noise)
    gain = amp / (amp + noise)
    np.testing.assert_allclose(mean, gain * f, rtol=1e-5)
    np.testing.assert_allclose(gain, 0.982, atol=1e-3)
    np.testing.assert_allclose(var, amp * noise / (amp + noise), rtol=1e-5)


def test_posterior_interpolates_when_noise_is_small(rng):
    x = rng.normal(size=(5, 3)).astype(np.float32)
    f = rng.normal(size=(5, 2)).astype(np.float32)
    mean, var = gp.batch_posterior(x, f, 1.0, 1.0, 1e-5)
    np.testing.assert_allclose(mean, f, atol=2e-3)
    assert np.all(np.asarray(var) < 1e-3)


def test_jit_vmap_grad_compose_with_coincident_states(rng):
    # B windows of T = 3 states; the official rollout duplicates s₀ at episode start (D = 0).
    x = rng.normal(size=(6, 3, 29)).astype(np.float32)
    x[:, 1] = x[:, 0]
    f = rng.normal(size=(6, 3, 2)).astype(np.float32)
    params = gp.GPParams.create(amplitude=1.0, lengthscale=2.0, noise=0.05)

    def loss(params, x, f):
        mean, var = gp.batch_posterior(x, f, *params.positive())
        return jnp.sum(jnp.square(mean[..., -1, :])) + jnp.sum(var)

    batched = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))(params, x, f)
    per_window = jax.jit(jax.vmap(jax.grad(loss, argnums=(0, 1, 2)), in_axes=(None, 0, 0)))(
        params, x[:, None], f[:, None]
    )
    value, (g_params, g_x, g_f) = batched
    assert np.isfinite(value)
    for leaf in jax.tree.leaves((g_params, g_x, g_f)):
        assert np.all(np.isfinite(leaf))
    # The per-window gradients (vmap) sum to the batched gradient.
    summed = jax.tree.map(lambda g: g.sum(0), per_window[0])
    for a, b in zip(jax.tree.leaves(summed), jax.tree.leaves(g_params), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(per_window[1][:, 0], g_x, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(per_window[2][:, 0], g_f, rtol=1e-4, atol=1e-5)


def test_gradient_matches_finite_differences(rng):
    x = rng.normal(size=(4, 2))
    f = rng.normal(size=(4, 2))

    def loss(log_hyper):
        mean, var = gp.batch_posterior(x, f, *jnp.exp(log_hyper))
        return jnp.sum(mean * f) + jnp.sum(var)

    theta = np.array([0.2, -0.1, -1.5])
    with jax.enable_x64(True):
        grad = np.asarray(jax.grad(loss)(jnp.asarray(theta)))
        h = 1e-6
        fd = [
            (loss(jnp.asarray(theta + h * e)) - loss(jnp.asarray(theta - h * e))) / (2 * h)
            for e in np.eye(3)
        ]
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-7)


def test_gp_params_roundtrip_and_pytree():
    params = gp.GPParams.create(amplitude=2.0, lengthscale=3.0, noise=0.1)
    np.testing.assert_allclose(params.positive(), (2.0, 3.0, 0.1), rtol=1e-6)
    assert len(jax.tree.leaves(params)) == 3
    doubled = jax.tree.map(lambda v: v + jnp.log(2.0), params)
    np.testing.assert_allclose(doubled.positive(), (4.0, 6.0, 0.2), rtol=1e-6)
    clipped = params.clip({"log_noise": (-3.0, -2.5)})
    np.testing.assert_allclose(clipped.positive()[2], np.exp(-2.5), rtol=1e-6)
    np.testing.assert_allclose(clipped.positive()[:2], (2.0, 3.0), rtol=1e-6)


def test_gp_params_bad_input():
    with pytest.raises(ValueError, match="noise must be > 0"):
        gp.GPParams.create(noise=0.0)
    with pytest.raises(ValueError, match="unknown fields.*allowed"):
        gp.GPParams.create().clip({"sigma": (0, 1)})


def test_shape_errors_name_the_shapes():
    x, f = jnp.zeros((4, 3, 5)), jnp.zeros((4, 2, 2))
    with pytest.raises(ValueError, match=r"\(4, 3, 5\).*\(4, 2, 2\)"):
        gp.batch_posterior(x, f, 1.0, 1.0, 0.1)
    with pytest.raises(ValueError, match=r"rank >= 2.*\(5,\)"):
        gp.matern32(jnp.zeros(5), jnp.zeros((2, 5)), 1.0, 1.0)
    with pytest.raises(ValueError, match="same feature size"):
        gp.matern32(jnp.zeros((3, 5)), jnp.zeros((2, 4)), 1.0, 1.0)
    with pytest.raises(ValueError, match=r"amplitude has shape \(3,\).*batch shape \(4,\)"):
        gp.batch_posterior(x, jnp.zeros((4, 3, 2)), jnp.ones(3), 1.0, 0.1)
    # Errors come at trace time, inside jit too.
    with pytest.raises(ValueError, match="must agree"):
        jax.jit(gp.batch_posterior)(x, f, 1.0, 1.0, 0.1)
