"""hlps_jax.objective against float64 NumPy references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hlps_jax import objective


def hlps_ref(f_t, f_t1, f_tk, z_t, z_t1, z_tk, eps=1e-6, far_cap=np.inf):
    f_t, f_t1, f_tk, z_t, z_t1, z_tk = (
        np.asarray(a, np.float64) for a in (f_t, f_t1, f_tk, z_t, z_t1, z_tk)
    )
    norm = lambda a: np.sqrt(np.sum(a * a, axis=-1))  # noqa: E731
    ratio = (norm(f_t - f_t1) + eps) / (norm(f_t - f_tk) + eps)
    far = np.minimum(norm(z_t - z_tk), far_cap)
    return np.mean(ratio * np.log1p(np.exp(norm(z_t - z_t1) - far)))


def lesson_ref(p_t, p_t1, p_tk, margin=1.0):
    p_t, p_t1, p_tk = (np.asarray(a, np.float64) for a in (p_t, p_t1, p_tk))
    near = np.mean((p_t - p_t1) ** 2, axis=-1)
    far = np.mean((p_t - p_tk) ** 2, axis=-1)
    return np.mean(near + np.maximum(0.0, margin - far))


@pytest.mark.parametrize("shape", [(2,), (16, 2), (3, 5, 4)])
def test_hlps_loss_matches_numpy(rng, shape):
    args = [rng.normal(scale=2.0, size=shape).astype(np.float32) for _ in range(6)]
    np.testing.assert_allclose(objective.hlps_loss(*args), hlps_ref(*args), rtol=2e-5)
    capped = objective.hlps_loss(*args, far_cap=1.5)  # some k-step distances above, some below
    np.testing.assert_allclose(capped, hlps_ref(*args, far_cap=1.5), rtol=2e-5)


def test_hlps_loss_hand_computed_value():
    f_t, f_t1, f_tk = jnp.zeros((1, 2)), jnp.array([[1.0, 0.0]]), jnp.array([[2.0, 0.0]])
    z_t, z_t1, z_tk = jnp.zeros((1, 2)), jnp.array([[0.0, 1.0]]), jnp.array([[0.0, 3.0]])
    # ratio 1/2, softplus(1 − 3) = log(1 + e^{−2}).
    want = 0.5 * np.log1p(np.exp(-2.0))
    np.testing.assert_allclose(
        objective.hlps_loss(f_t, f_t1, f_tk, z_t, z_t1, z_tk), want, rtol=1e-5
    )


def test_hlps_loss_safe_at_zero_distances():
    same = jnp.ones((4, 2))
    value, grads = jax.value_and_grad(lambda *a: objective.hlps_loss(*a), argnums=range(6))(
        *([same] * 6)
    )
    np.testing.assert_allclose(value, np.log(2.0), rtol=1e-6)  # ratio 1, softplus(0)
    for g in grads:
        assert np.all(np.isfinite(g))


def test_hlps_loss_gradients_pull_neighbours_and_push_k_step_states(rng):
    f = [jnp.asarray(rng.normal(size=(8, 2)), jnp.float32) for _ in range(3)]
    z_t = jnp.zeros((8, 2))
    z_t1 = jnp.asarray(rng.normal(scale=0.5, size=(8, 2)), jnp.float32)
    z_tk = jnp.asarray(rng.normal(scale=0.5, size=(8, 2)), jnp.float32)
    g_t1, g_tk = jax.grad(lambda a, b: objective.hlps_loss(*f, z_t, a, b), argnums=(0, 1))(
        z_t1, z_tk
    )
    # Descent moves z_{t+1} towards z_t and z_{t+k} away from it.
    assert np.all(np.sum(np.asarray(g_t1) * np.asarray(z_t1 - z_t), -1) > 0)
    assert np.all(np.sum(np.asarray(g_tk) * np.asarray(z_tk - z_t), -1) < 0)


def test_hlps_loss_rewards_a_larger_latent_unless_capped(rng):
    """Eq. objective has no scale: for triplets whose k-step states are farther apart than
    their neighbours, scaling f and z up by c lowers the loss without limit (so training grows
    the latent for as long as it runs); with ``far_cap`` the loss rises again once the k-step
    distances pass the cap, so the scale settles near it."""
    f = [rng.normal(size=(16, 2)) for _ in range(3)]
    z_t = rng.normal(size=(16, 2))
    z_t1 = z_t + rng.normal(scale=0.1, size=(16, 2))
    z_tk = z_t + 2.0 * rng.normal(size=(16, 2))
    args = [jnp.asarray(a, jnp.float32) for a in (*f, z_t, z_t1, z_tk)]

    def scaled(c, cap=None):
        return objective.hlps_loss(*(c * a for a in args), far_cap=cap)

    slope = jax.grad(scaled)
    for c in (0.5, 1.0, 10.0, 100.0):
        assert float(slope(c)) < 0, c  # uncapped: always downhill towards a larger latent
    assert float(scaled(100.0)) < 1e-3 * float(scaled(1.0))
    assert float(slope(0.05, 1.0)) < 0  # capped, small latent: still pushed apart
    assert float(slope(10.0, 1.0)) > 0  # capped, k-step distances ≫ 1: pulled back
    with pytest.raises(ValueError, match="far_cap must be > 0 or None, got 0"):
        objective.hlps_loss(*args, far_cap=0)


@pytest.mark.parametrize("shape", [(2,), (32, 2), (4, 6, 3)])
def test_lesson_loss_matches_numpy(rng, shape):
    args = [rng.normal(scale=0.8, size=shape).astype(np.float32) for _ in range(3)]
    np.testing.assert_allclose(objective.lesson_loss(*args), lesson_ref(*args), rtol=2e-5)
    np.testing.assert_allclose(
        objective.lesson_loss(*args, margin=3.0), lesson_ref(*args, margin=3.0), rtol=2e-5
    )


def test_lesson_hinge_is_inactive_beyond_the_margin():
    p_t, p_t1, p_tk = jnp.zeros((1, 2)), jnp.array([[0.1, 0.0]]), jnp.array([[5.0, 5.0]])
    np.testing.assert_allclose(objective.lesson_loss(p_t, p_t1, p_tk), 0.005, rtol=1e-5)
    assert float(jnp.abs(jax.grad(objective.lesson_loss, argnums=2)(p_t, p_t1, p_tk)).max()) == 0.0


def test_jit_vmap_grad_compose(rng):
    args = [jnp.asarray(rng.normal(size=(5, 7, 2)), jnp.float32) for _ in range(6)]
    per_batch = jax.jit(jax.vmap(objective.hlps_loss))(*args)
    np.testing.assert_allclose(per_batch.mean(), objective.hlps_loss(*args), rtol=1e-5)
    grads = jax.jit(jax.grad(objective.hlps_loss, argnums=range(6)))(*args)
    assert all(np.all(np.isfinite(g)) for g in grads)


def test_shape_errors_name_the_shapes():
    with pytest.raises(ValueError, match=r"z_tk \(4, 3\)"):
        objective.hlps_loss(*([jnp.zeros((4, 2))] * 5), jnp.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"rank >= 1.*phi_t \(\)"):
        objective.lesson_loss(jnp.zeros(()), jnp.zeros(()), jnp.zeros(()))
