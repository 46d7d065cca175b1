"""hlps_jax.kalman against SciPy (expm, Lyapunov, quadrature), the batch GP and tinygp."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tinygp
from scipy.integrate import quad_vec
from scipy.linalg import expm, solve_continuous_lyapunov
from tinygp.kernels import quasisep

from hlps_jax import gp, kalman


def sde(amplitude, lengthscale):
    """Matérn-3/2 SDE in float64: drift F, dispersion L, spectral density q = 4λ³γ²."""
    lam = np.sqrt(3.0) / lengthscale
    f = np.array([[0.0, 1.0], [-(lam**2), -2.0 * lam]])
    l_vec = np.array([[0.0], [1.0]])
    return f, l_vec, 4.0 * lam**3 * amplitude


def process_noise_ref(delta, amplitude, lengthscale, epsabs=1e-12):
    """Q(Δ) = ∫₀^Δ e^{Fs} L q Lᵀ e^{Fᵀs} ds by adaptive quadrature (independent of P∞);
    ``epsabs=0`` for a relative tolerance alone (Q₀₀ ∝ (λΔ)³ is tiny for short steps)."""
    f, l_vec, q = sde(amplitude, lengthscale)

    def integrand(s):
        e = expm(f * s) @ l_vec
        return q * e @ e.T

    return quad_vec(integrand, 0.0, delta, epsabs=epsabs, epsrel=1e-10)[0]


def collinear_trajectory(rng, batch, t, d, dim=3):
    """Ordered states on a line (so D(s_i, s_j) = |u_i − u_j|) and their distance steps."""
    u = np.sort(rng.uniform(0.0, 6.0, size=batch + (t,)), axis=-1)
    direction = rng.normal(size=dim)
    direction /= np.linalg.norm(direction)
    x = u[..., None] * direction + rng.normal(size=dim)
    deltas = np.diff(u, axis=-1, prepend=np.nan)  # deltas[..., 0] must be ignored
    f = rng.normal(size=batch + (t, d))
    return x.astype(np.float32), deltas.astype(np.float32), f.astype(np.float32), u


@pytest.mark.parametrize("delta", [0.0, 1e-3, 0.37, 2.0, 15.0])
@pytest.mark.parametrize("amplitude,lengthscale", [(1.0, 1.0), (2.5, 0.4), (0.3, 3.0)])
def test_transition_matches_expm_and_quadrature(delta, amplitude, lengthscale):
    a, q = kalman.transition(jnp.float32(delta), amplitude, lengthscale)
    f, _, _ = sde(amplitude, lengthscale)
    np.testing.assert_allclose(a, expm(f * delta), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        q, process_noise_ref(delta, amplitude, lengthscale), rtol=1e-4, atol=1e-5
    )
    assert np.all(np.linalg.eigvalsh(np.asarray(q, np.float64)) > -1e-6)


@pytest.mark.parametrize("lam_delta", [1e-6, 1e-4, 3e-3, 0.05, 0.6, 3.0])
def test_process_noise_keeps_float32_accuracy_for_short_steps(lam_delta):
    """Every entry of Q to float32 precision relative to its own size, and Q positive
    definite, down to λΔ = 1e-6: written out, Q₀₀ = γ²(1 − e^{−2λΔ}(1 + 2λΔ + 2λ²Δ²)) ≈
    (4/3)γ²(λΔ)³ cancels to round-off in float32 (relative error 1.0 at λΔ = 3e-3, 4e4 at
    1e-4) and Q came out indefinite."""
    amplitude, lengthscale = 2.5, 0.4
    delta = np.float32(lam_delta * lengthscale / np.sqrt(3.0))
    _, q = kalman.transition(jnp.float32(delta), amplitude, lengthscale)
    ref = process_noise_ref(np.float64(delta), amplitude, lengthscale, epsabs=0.0)
    np.testing.assert_allclose(np.asarray(q, np.float64), ref, rtol=5e-6, atol=0)
    assert np.all(np.linalg.eigvalsh(np.asarray(q, np.float64)) > 0)


def test_float32_filter_follows_float64_over_many_short_steps():
    """1000 steps of λΔ = 9e-5 (a long lengthscale, small moves), γ² = 20: the float32
    filter stays within 1e-4 of a float64 NumPy filter (SciPy's expm and quadrature Q); with
    Q₀₀ at round-off it had drifted 0.29 away."""
    amplitude, lengthscale, noise, steps = 20.0, 200.0, 0.005, 1000
    lam = np.sqrt(3.0) / lengthscale
    delta = np.float32(9e-5 / lam)
    rng = np.random.default_rng(0)
    f = np.sin(np.arange(steps) / 100.0)[:, None] * [1.0, -2.0]
    f = (f + 0.05 * rng.normal(size=(steps, 2))).astype(np.float32)
    mean, var = kalman.filter(jnp.full(steps, delta), jnp.asarray(f), amplitude, lengthscale, noise)
    drift, _, _ = sde(amplitude, lengthscale)
    a = expm(drift * np.float64(delta))
    q = process_noise_ref(np.float64(delta), amplitude, lengthscale, epsabs=0.0)
    m, p = np.zeros((2, 2)), np.diag([amplitude, lam**2 * amplitude])
    ref_mean, ref_var = [], []
    for t in range(steps):
        if t:
            m, p = a @ m, a @ p @ a.T + q
        gain = p[:, 0] / (p[0, 0] + noise)
        m, p = m + np.outer(gain, f[t] - m[0]), p - np.outer(gain, p[0])
        ref_mean.append(m[0].copy())
        ref_var.append(p[0, 0])
    np.testing.assert_allclose(mean, np.array(ref_mean), rtol=0, atol=1e-4)
    np.testing.assert_allclose(var, np.array(ref_var), rtol=1e-3)


def test_stationary_covariance_is_the_lyapunov_solution_not_the_paper_typo():
    amplitude, lengthscale = 1.7, 0.5
    f, l_vec, q = sde(amplitude, lengthscale)
    p_inf = solve_continuous_lyapunov(f, -q * l_vec @ l_vec.T)
    got = kalman.stationary_covariance(amplitude, lengthscale)
    np.testing.assert_allclose(got, p_inf, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got, np.diag([amplitude, 3 * amplitude / lengthscale**2]), rtol=1e-6)
    paper_typo = np.diag([amplitude, 3 * amplitude / lengthscale])
    assert not np.allclose(got, paper_typo, rtol=1e-2)


def test_transition_is_not_the_official_undamped_rotation():
    # The official code's F*[[0, d], [d, 0]] loses the damping and gives Q = 0 exactly.
    a, q = kalman.transition(1.5, 1.0, 1.0)
    assert np.abs(np.asarray(q)).max() > 0.1
    lam = np.sqrt(3.0)
    undamped = expm(np.array([[0.0, 1.5], [-(lam**2) * 1.5, 0.0]]))
    assert not np.allclose(a, undamped, atol=1e-2)


@pytest.mark.parametrize("batch", [(), (3,)])
def test_filter_equals_batch_gp_on_every_prefix(rng, batch):
    t, d = 9, 2
    x, deltas, f, _ = collinear_trajectory(rng, batch, t, d)
    amp, ell, noise = 1.3, 1.6, 0.15
    mean, var = kalman.filter(deltas, f, amp, ell, noise)
    assert mean.shape == batch + (t, d) and var.shape == batch + (t,)
    for step in range(t):
        bmean, bvar = gp.batch_posterior(
            x[..., : step + 1, :], f[..., : step + 1, :], amp, ell, noise
        )
        np.testing.assert_allclose(mean[..., step, :], bmean[..., -1, :], atol=5e-5)
        np.testing.assert_allclose(var[..., step], bvar[..., -1], atol=5e-5)


def test_filter_matches_tinygp_quasiseparable_gp(rng):
    # tinygp's quasiseparable Matérn-3/2 is an independent state-space implementation; its
    # posterior at the last point of each prefix is the filtering distribution.
    t, d = 12, 2
    _, deltas, f, u = collinear_trajectory(rng, (), t, d)
    amp, ell, noise = 0.8, 0.9, 0.05
    mean, var = kalman.filter(deltas, f, amp, ell, noise)
    with jax.enable_x64(True):
        kernel = quasisep.Matern32(scale=ell, sigma=np.sqrt(amp))
        for step in (0, 1, 5, t - 1):
            times = jnp.asarray(u[: step + 1])
            prior = tinygp.GaussianProcess(kernel, times, diag=noise)
            for j in range(d):
                post = prior.condition(jnp.asarray(f[: step + 1, j], np.float64)).gp
                np.testing.assert_allclose(mean[step, j], post.loc[-1], atol=5e-5)
                np.testing.assert_allclose(var[step], post.variance[-1], atol=5e-5)


def test_online_update_equals_filter(rng):
    t, d, envs = 20, 2, 4
    _, deltas, f, _ = collinear_trajectory(rng, (envs,), t, d)
    deltas[:, 0] = 0.0
    amp, ell, noise = 1.0, 2.0, 0.1
    mean, var = kalman.filter(deltas, f, amp, ell, noise)
    step = jax.jit(kalman.update)
    state = kalman.init(d, amp, ell, batch_shape=(envs,))
    assert state.mean.shape == (envs, 2, d) and state.cov.shape == (envs, 2, 2)
    for i in range(t):
        state = step(state, deltas[:, i], f[:, i], amp, ell, noise)
        np.testing.assert_allclose(state.z_mean, mean[:, i], atol=1e-5)
        np.testing.assert_allclose(state.z_var, var[:, i], atol=1e-5)


@pytest.mark.parametrize("batch,t", [((), 1), ((), 37), ((2, 3), 16)])
def test_filter_parallel_equals_filter(rng, batch, t):
    d = 2
    deltas = rng.uniform(0.0, 3.0, size=batch + (t,)).astype(np.float32)
    f = rng.normal(size=batch + (t, d)).astype(np.float32)
    want = kalman.filter(deltas, f, 1.2, 0.7, 0.08)
    got = kalman.filter_parallel(deltas, f, 1.2, 0.7, 0.08)
    np.testing.assert_allclose(got[0], want[0], atol=5e-5)
    np.testing.assert_allclose(got[1], want[1], atol=5e-5)


@pytest.mark.parametrize("fn", [kalman.filter, kalman.filter_parallel], ids=["scan", "parallel"])
def test_gradients_are_finite_with_coincident_states(rng, fn):
    t, d = 10, 2
    deltas = rng.uniform(0.0, 2.0, size=(3, t)).astype(np.float32)
    deltas[:, 3:6] = 0.0  # the agent stands still: coincident states
    f = rng.normal(size=(3, t, d)).astype(np.float32)
    params = gp.GPParams.create(amplitude=1.0, lengthscale=1.5, noise=0.05)

    def loss(params, deltas, f):
        mean, var = fn(deltas, f, *params.positive())
        return jnp.sum(jnp.square(mean)) + jnp.sum(var)

    value, grads = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))(params, deltas, f)
    assert np.isfinite(value)
    for leaf in jax.tree.leaves(grads):
        assert np.all(np.isfinite(leaf))
    assert np.abs(np.asarray(grads[0].log_lengthscale)) > 0


def test_vmap_over_trajectories_equals_batched_filter(rng):
    deltas = rng.uniform(0.0, 2.0, size=(5, 8)).astype(np.float32)
    f = rng.normal(size=(5, 8, 2)).astype(np.float32)
    amps = np.linspace(0.5, 2.0, 5).astype(np.float32)
    batched = kalman.filter(deltas, f, amps, 1.0, 0.1)
    mapped = jax.jit(jax.vmap(kalman.filter, in_axes=(0, 0, 0, None, None)))(
        deltas, f, amps, 1.0, 0.1
    )
    np.testing.assert_allclose(batched[0], mapped[0], atol=1e-6)
    np.testing.assert_allclose(batched[1], mapped[1], atol=1e-6)


def test_filter_tracks_a_slowly_drifting_latent():
    # The official code's filter drifts ≈ 1.5–1.9 latent units off φ on such a signal; the
    # exact discretisation tracks it closely.
    t = 500
    key = jax.random.PRNGKey(0)
    deltas = jax.random.uniform(key, (t,), minval=0.5, maxval=8.0)
    phi = jnp.stack([jnp.sin(jnp.arange(t) / 80.0), jnp.cos(jnp.arange(t) / 60.0)], -1)
    mean, _ = kalman.filter(deltas, phi, jnp.e, jnp.e, jnp.exp(-3.0))
    assert float(jnp.max(jnp.abs(mean[10:] - phi[10:]))) < 0.1


def test_shape_errors_name_the_shapes():
    with pytest.raises(ValueError, match=r"deltas \(5,\) and f \(6, 2\)"):
        kalman.filter(jnp.zeros(5), jnp.zeros((6, 2)), 1.0, 1.0, 0.1)
    with pytest.raises(ValueError, match=r"deltas \(5,\) and f \(5,\)"):
        kalman.filter_parallel(jnp.zeros(5), jnp.zeros(5), 1.0, 1.0, 0.1)
    state = kalman.init(2, 1.0, 1.0, batch_shape=(4,))
    with pytest.raises(ValueError, match=r"f has shape \(4, 3\)"):
        kalman.update(state, jnp.zeros(4), jnp.zeros((4, 3)), 1.0, 1.0, 0.1)
    with pytest.raises(ValueError, match="share the batch shape"):
        kalman.update(state, jnp.zeros(3), jnp.zeros((4, 2)), 1.0, 1.0, 0.1)
