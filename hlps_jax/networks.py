"""Flax networks for the learners: MLP, tanh-squashed Gaussian actor, deterministic actor, and
an ensemble of Q critics evaluated as one batched network.

The paper's appendix: actor and critic at both levels of "three fully-connected layers
(hidden layer dimension 256) with ReLU nonlinearities", i.e. ``MLP((256, 256), out)``: two
hidden layers and the output layer, as in the official code. Actions leave the actors
already scaled to their bounds ``[low, high]`` (``[-1, 1]`` for the env's motors,
``[-20, 20]`` for HLPS's latent subgoals).
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # pranz24/SAC's bounds, which the official code uses


class MLP(nn.Module):
    """``x [..., D_in] → [..., out]``: ``hidden`` ReLU layers, then a linear output layer."""

    hidden: Sequence[int]
    out: int
    activate_final: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        x = nn.Dense(self.out)(x)
        return nn.relu(x) if self.activate_final else x


class GaussianActor(nn.Module):
    """``obs [..., O] → (mean [..., A], log_std [..., A])`` of the pre-tanh Gaussian.
    ``log_std`` is clipped to ``[LOG_STD_MIN, LOG_STD_MAX]``."""

    hidden: Sequence[int]
    action_size: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = MLP(self.hidden, 2 * self.action_size)(obs)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class DeterministicActor(nn.Module):
    """``obs [..., O] → tanh(·) [..., A]`` in ``[-1, 1]`` (TD3); scale with :func:`scale_action`."""

    hidden: Sequence[int]
    action_size: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return jnp.tanh(MLP(self.hidden, self.action_size)(obs))


class Critic(nn.Module):
    """``(obs [..., O], action [..., A]) → Q [n_critics, ...]``: ``n_critics`` independent MLPs
    (separate parameters) run as one vmapped network, so twin Q costs one batched matmul."""

    hidden: Sequence[int]
    n_critics: int = 2

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        ensemble = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.n_critics,
        )
        q = ensemble(self.hidden, 1)(jnp.concatenate([obs, action], axis=-1))
        return q[..., 0]


def action_bounds(low, high) -> tuple[jax.Array, jax.Array]:
    """Validated float32 bounds ``[A]``: 1-d, equal shapes, and ``low < high`` where the
    values are concrete (inside ``jit`` only the shapes can be checked)."""
    low, high = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
    if low.ndim != 1 or low.shape != high.shape:
        raise ValueError(f"action bounds must be 1-d of equal shape, got {low.shape}, {high.shape}")
    try:
        ordered = bool(jnp.all(low < high))
    except jax.errors.ConcretizationTypeError:  # traced (under jit): only shapes are known
        ordered = True
    if not ordered:
        raise ValueError(f"action bounds need low < high elementwise, got {low}, {high}")
    return low, high


def scale_action(unit: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    """Map ``[-1, 1]`` to ``[low, high]`` (elementwise)."""
    return low + 0.5 * (unit + 1.0) * (high - low)


def tanh_gaussian_sample(
    mean: jax.Array, log_std: jax.Array, key: jax.Array, low: jax.Array, high: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Reparameterised sample of ``a = scale(tanh(u))``, ``u ~ N(mean, exp(log_std)²)``, and its
    log-density under the change of variables.

    Shapes: ``mean, log_std [..., A]`` → ``(action [..., A], log_prob [...])``.
    ``log(1 − tanh(u)²) = 2 (log 2 − u − softplus(−2u))`` keeps the Jacobian finite for large
    ``|u|``; the affine scale contributes ``−Σ log((high − low) / 2)``.
    """
    std = jnp.exp(log_std)
    noise = jax.random.normal(key, mean.shape, mean.dtype)
    u = mean + std * noise
    log_normal = -0.5 * noise**2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi)
    log_det_tanh = 2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    half_range = 0.5 * (high - low)
    log_prob = jnp.sum(log_normal - log_det_tanh - jnp.log(half_range), axis=-1)
    return scale_action(jnp.tanh(u), low, high), log_prob


def tanh_gaussian_mode(mean: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    """The deterministic (evaluation) action ``scale(tanh(mean))``."""
    return scale_action(jnp.tanh(mean), low, high)
