"""hlps_jax.networks against float64 NumPy/SciPy references: the tanh-Gaussian change of
variables (including saturated ``|u|``), action scaling, the critic ensemble and the actors'
output ranges."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from hlps_jax import networks

LOW = np.array([-1.0, -20.0])
HIGH = np.array([1.0, 20.0])


def mlp_ref(params, x):
    """Float64 forward pass of :class:`networks.MLP` from its ``Dense_i`` parameters."""
    layers = [params[f"Dense_{i}"] for i in range(len(params))]
    h = np.asarray(x, np.float64)
    for i, layer in enumerate(layers):
        h = h @ np.asarray(layer["kernel"], np.float64) + np.asarray(layer["bias"], np.float64)
        if i < len(layers) - 1:
            h = np.maximum(h, 0.0)
    return h


def log_sech2(u):
    """``log(1 − tanh(u)²) = log 4 − 2·log(eᵘ + e⁻ᵘ)``, stable in float64 for any ``u``."""
    return np.log(4.0) - 2.0 * np.logaddexp(u, -u)


def tanh_gaussian_ref(mean, log_std, noise, low, high):
    """Float64 action and log-density of ``a = low + (tanh(u) + 1)(high − low)/2``."""
    mean, log_std, noise = (np.asarray(a, np.float64) for a in (mean, log_std, noise))
    std = np.exp(log_std)
    u = mean + std * noise
    half = 0.5 * (high - low)
    action = low + (np.tanh(u) + 1.0) * half
    log_jac = log_sech2(u) + np.log(half)  # log |d a / d u|
    return action, np.sum(stats.norm.logpdf(u, loc=mean, scale=std) - log_jac, axis=-1)


def draw(mean, log_std, key, low=LOW, high=HIGH):
    """The library's sample, and the standard-normal draw it reparameterises (same key)."""
    mean, log_std = jnp.asarray(mean, jnp.float32), jnp.asarray(log_std, jnp.float32)
    action, log_prob = networks.tanh_gaussian_sample(
        mean, log_std, key, jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
    )
    noise = jax.random.normal(key, mean.shape, mean.dtype)
    return np.asarray(action), np.asarray(log_prob), np.asarray(noise)


def test_log_sech2_reference_agrees_with_naive_formula_where_that_is_accurate():
    u = np.linspace(-8.0, 8.0, 101)
    np.testing.assert_allclose(log_sech2(u), np.log1p(-(np.tanh(u) ** 2)), rtol=1e-9, atol=1e-12)


def test_tanh_gaussian_log_prob_matches_change_of_variables(rng):
    mean = rng.normal(scale=1.5, size=(64, 2))
    log_std = rng.uniform(-2.0, 1.0, size=(64, 2))
    action, log_prob, noise = draw(mean, log_std, jax.random.PRNGKey(0))
    want_action, want_log_prob = tanh_gaussian_ref(mean, log_std, noise, LOW, HIGH)
    # The action pins down the draw (tanh is invertible here), so the reference is independent.
    np.testing.assert_allclose(action, want_action, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(log_prob, want_log_prob, rtol=1e-5, atol=1e-4)
    assert log_prob.shape == (64,)


@pytest.mark.parametrize("centre", [8.0, -8.0, 30.0, -30.0])
def test_tanh_gaussian_log_prob_stable_when_tanh_saturates(centre):
    """At ``|u| ≥ 8`` float32 ``tanh(u)²`` rounds to 1 (naive log Jacobian −inf); the
    log-density must stay finite and match the stable float64 reference."""
    mean = np.full((32, 2), centre)
    log_std = np.full((32, 2), -1.0)
    action, log_prob, noise = draw(mean, log_std, jax.random.PRNGKey(1))
    _, want = tanh_gaussian_ref(mean, log_std, noise, LOW, HIGH)
    assert np.all(np.isfinite(log_prob))
    np.testing.assert_allclose(log_prob, want, rtol=1e-5, atol=1e-3)
    # Saturated samples sit on the bound (inclusive), never beyond.
    bound = HIGH if centre > 0 else LOW
    np.testing.assert_allclose(action, np.broadcast_to(bound, action.shape), rtol=1e-5)


def test_tanh_gaussian_samples_within_bounds(rng):
    mean = rng.normal(scale=5.0, size=(4096, 2))
    log_std = rng.uniform(-3.0, 2.0, size=(4096, 2))
    action, log_prob, _ = draw(mean, log_std, jax.random.PRNGKey(2))
    assert np.all(action >= LOW) and np.all(action <= HIGH)
    assert np.all(np.isfinite(log_prob))


def test_tanh_gaussian_density_is_the_density_of_its_samples():
    """Monte Carlo, 1-d samples on ``[-1, 3]``: if ``p = exp(log_prob)`` is the samples' density,
    then ``E[1{a ∈ bin} / p(a)] = |bin|`` for every bin (interior bins, where ``1/p`` is
    bounded)."""
    n, low, high = 200_000, np.array([-1.0]), np.array([3.0])
    action, log_prob, _ = draw(
        np.full((n, 1), 0.3), np.full((n, 1), np.log(0.8)), jax.random.PRNGKey(3), low, high
    )
    edges = np.linspace(-1.0, 3.0, 21)
    which = np.clip(np.digitize(action[:, 0], edges) - 1, 0, 19)
    inv_density = np.exp(-log_prob.astype(np.float64))
    width_estimate = np.bincount(which, weights=inv_density, minlength=20) / n
    np.testing.assert_allclose(width_estimate[1:-1], np.diff(edges)[1:-1], rtol=0.05)
    # A density off by a constant factor would fail: the total is the interval's length.
    np.testing.assert_allclose(width_estimate[1:-1].sum(), 3.6, rtol=0.02)


def test_scale_action_maps_unit_interval_to_bounds():
    unit = jnp.array([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0], [0.5, -0.5]])
    got = np.asarray(networks.scale_action(unit, jnp.asarray(LOW), jnp.asarray(HIGH)))
    want = np.array([LOW, HIGH, 0.5 * (LOW + HIGH), [0.5, -10.0]])
    np.testing.assert_allclose(got, want, atol=1e-6)
    asym = networks.scale_action(jnp.array([-1.0, 0.0, 1.0]), jnp.array(2.0), jnp.array(5.0))
    np.testing.assert_allclose(asym, [2.0, 3.5, 5.0], atol=1e-6)


def test_tanh_gaussian_mode_is_scaled_tanh_of_mean():
    mean = jnp.array([[0.0, 0.0], [0.7, -2.0], [40.0, -40.0]])
    got = networks.tanh_gaussian_mode(mean, jnp.asarray(LOW), jnp.asarray(HIGH))
    want = LOW + (np.tanh(np.asarray(mean, np.float64)) + 1.0) * 0.5 * (HIGH - LOW)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-5)


@pytest.fixture(scope="module")
def critic_and_params():
    critic = networks.Critic((32, 32), n_critics=3)
    params = critic.init(jax.random.PRNGKey(4), jnp.zeros((1, 3)), jnp.zeros((1, 2)))
    return critic, params


def test_critic_outputs_one_row_per_critic_matching_float64_mlps(rng, critic_and_params):
    critic, params = critic_and_params
    obs = rng.normal(size=(5, 3)).astype(np.float32)
    action = rng.uniform(-1, 1, size=(5, 2)).astype(np.float32)
    q = np.asarray(critic.apply(params, obs, action))
    assert q.shape == (3, 5)
    inner = params["params"]["VmapMLP_0"]
    x = np.concatenate([obs, action], axis=-1)
    for i in range(3):
        member = jax.tree.map(lambda leaf, i=i: leaf[i], inner)
        np.testing.assert_allclose(q[i], mlp_ref(member, x)[:, 0], rtol=1e-5, atol=1e-5)


def test_critics_have_distinct_parameters_and_outputs(rng, critic_and_params):
    critic, params = critic_and_params
    for leaf in jax.tree.leaves(params):
        assert leaf.shape[0] == 3
        kernel_like = np.asarray(leaf).reshape(3, -1)
        if np.any(kernel_like != 0):  # biases start at zero; kernels must differ
            assert not np.allclose(kernel_like[0], kernel_like[1])
            assert not np.allclose(kernel_like[1], kernel_like[2])
    q = np.asarray(critic.apply(params, rng.normal(size=(8, 3)), rng.normal(size=(8, 2))))
    assert np.min(np.abs(q[0] - q[1])) > 1e-4 and np.min(np.abs(q[1] - q[2])) > 1e-4


def test_deterministic_actor_output_in_unit_interval(rng):
    actor = networks.DeterministicActor((32, 32), action_size=2)
    params = actor.init(jax.random.PRNGKey(5), jnp.zeros((1, 3)))
    obs = rng.normal(scale=[[[1.0]], [[1e3]]], size=(2, 256, 3)).astype(np.float32)
    out = np.asarray(actor.apply(params, obs))
    assert out.shape == (2, 256, 2)
    assert np.all(np.abs(out) <= 1.0)
    assert np.max(np.abs(out[1])) > 0.99  # huge inputs saturate, still inside
    np.testing.assert_allclose(
        out, np.tanh(mlp_ref(params["params"]["MLP_0"], obs)), rtol=1e-5, atol=1e-5
    )


def test_gaussian_actor_clips_log_std_to_bounds():
    """A final layer with zero kernel outputs its bias: means pass through, log-stds of 50 and
    −50 clip to LOG_STD_MAX and LOG_STD_MIN, 0.5 stays."""
    actor = networks.GaussianActor((32, 32), action_size=3)
    params = actor.init(jax.random.PRNGKey(6), jnp.zeros((1, 4)))
    final = params["params"]["MLP_0"]["Dense_2"]
    final["kernel"] = jnp.zeros_like(final["kernel"])
    final["bias"] = jnp.array([7.0, -3.0, 0.25, 50.0, -50.0, 0.5])
    mean, log_std = actor.apply(params, jnp.ones((2, 4)))
    np.testing.assert_allclose(mean, [[7.0, -3.0, 0.25]] * 2, atol=1e-6)
    np.testing.assert_allclose(
        log_std, [[networks.LOG_STD_MAX, networks.LOG_STD_MIN, 0.5]] * 2, atol=1e-6
    )


def test_gaussian_actor_log_std_always_within_bounds(rng):
    actor = networks.GaussianActor((32, 32), action_size=2)
    params = actor.init(jax.random.PRNGKey(7), jnp.zeros((1, 3)))
    _, log_std = actor.apply(params, rng.normal(scale=1e4, size=(512, 3)).astype(np.float32))
    log_std = np.asarray(log_std)
    assert np.all(log_std >= networks.LOG_STD_MIN) and np.all(log_std <= networks.LOG_STD_MAX)
    assert np.any(log_std == networks.LOG_STD_MAX) and np.any(log_std == networks.LOG_STD_MIN)


def test_action_bounds_are_validated():
    low, high = networks.action_bounds([-1, -20], [1, 20])
    assert low.dtype == jnp.float32 and high.tolist() == [1.0, 20.0]
    with pytest.raises(ValueError, match="1-d of equal shape"):
        networks.action_bounds([-1.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="low < high"):
        networks.action_bounds([1.0], [1.0])
    # under jit the values are traced: shapes are still checked, the bounds pass through
    traced = jax.jit(lambda lo: networks.action_bounds(lo, lo + 1.0)[1])(jnp.zeros(2))
    assert traced.tolist() == [1.0, 1.0]
