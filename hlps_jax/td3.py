"""TD3 (Fujimoto et al., 2018), the paper's flat baseline, with the same interface as
:mod:`hlps_jax.sac`: ``create``, ``act``, ``update``.

Clipped double Q (twin critics, ``min`` in the target), target policy smoothing (noise
``policy_noise``, clipped to ``noise_clip``, both relative to the action half-range), delayed
actor and target updates every ``policy_delay`` critic updates, Gaussian exploration noise
``exploration_noise`` (relative to the half-range). Defaults follow the authors' code
(sfujim/TD3, which the paper cites): 2×256 ReLU, Adam 3e-4, τ 0.005, γ 0.99.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from hlps_jax import networks
from hlps_jax.types import Transition


@dataclasses.dataclass(frozen=True)
class TD3Config:
    """TD3 hyper-parameters (frozen)."""

    hidden: tuple[int, ...] = (256, 256)
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    reward_scale: float = 1.0
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    policy_delay: int = 2
    exploration_noise: float = 0.1

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first invalid field and what is allowed."""
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"td3.hidden must be positive layer widths, got {self.hidden}")
        for name in ("actor_lr", "critic_lr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"td3.{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"td3.gamma must be in [0, 1), got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"td3.tau must be in (0, 1], got {self.tau}")
        for name in ("policy_noise", "noise_clip", "exploration_noise"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"td3.{name} must be >= 0, got {getattr(self, name)}")
        if self.policy_delay < 1:
            raise ValueError(f"td3.policy_delay must be >= 1, got {self.policy_delay}")


class TD3State(struct.PyTreeNode):
    """Parameters, targets, optimiser states; ``steps`` counts critic updates."""

    actor_params: dict
    target_actor_params: dict
    critic_params: dict
    target_critic_params: dict
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    action_low: jax.Array
    action_high: jax.Array
    steps: jax.Array
    last_actor_loss: jax.Array  # reported on the steps between delayed actor updates
    config: TD3Config = struct.field(pytree_node=False)


def _modules(config: TD3Config, action_size: int):
    return (
        networks.DeterministicActor(config.hidden, action_size),
        networks.Critic(config.hidden, 2),
    )


def create(
    key: jax.Array, config: TD3Config, obs_size: int, action_low: jax.Array, action_high: jax.Array
) -> TD3State:
    """Initialise a learner for observations ``[obs_size]`` and actions in ``[low, high]``."""
    config.validate()
    action_low, action_high = networks.action_bounds(action_low, action_high)
    actor, critic = _modules(config, action_low.shape[0])
    k_actor, k_critic = jax.random.split(key)
    obs = jnp.zeros((1, obs_size), jnp.float32)
    actor_params = actor.init(k_actor, obs)
    critic_params = critic.init(k_critic, obs, jnp.zeros((1, action_low.shape[0]), jnp.float32))
    return TD3State(
        actor_params=actor_params,
        target_actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=critic_params,
        actor_opt=optax.adam(config.actor_lr).init(actor_params),
        critic_opt=optax.adam(config.critic_lr).init(critic_params),
        action_low=action_low,
        action_high=action_high,
        steps=jnp.zeros((), jnp.int32),
        last_actor_loss=jnp.zeros((), jnp.float32),
        config=config,
    )


def act(state: TD3State, obs: jax.Array, key: jax.Array, deterministic: bool = False) -> jax.Array:
    """Actions ``[..., A]``: the actor's, plus clipped Gaussian exploration noise unless
    ``deterministic``."""
    actor, _ = _modules(state.config, state.action_low.shape[0])
    unit = actor.apply(state.actor_params, obs)
    if not deterministic:
        unit = unit + state.config.exploration_noise * jax.random.normal(key, unit.shape)
        unit = jnp.clip(unit, -1.0, 1.0)
    return networks.scale_action(unit, state.action_low, state.action_high)


def update(state: TD3State, batch: Transition, key: jax.Array) -> tuple[TD3State, dict]:
    """One TD3 step on ``batch`` (leaves ``[B, ...]``): a critic update, and every
    ``policy_delay``-th step also the actor and both Polyak target updates.

    Metrics: ``critic_loss``, ``actor_loss`` (of the latest actor update), ``q``.
    """
    cfg = state.config
    actor, critic = _modules(cfg, state.action_low.shape[0])
    actor_tx, critic_tx = optax.adam(cfg.actor_lr), optax.adam(cfg.critic_lr)
    low, high = state.action_low, state.action_high

    # Target policy smoothing, in units of the action half-range.
    noise = cfg.policy_noise * jax.random.normal(key, batch.action.shape)
    noise = jnp.clip(noise, -cfg.noise_clip, cfg.noise_clip)
    next_unit = jnp.clip(actor.apply(state.target_actor_params, batch.next_obs) + noise, -1, 1)
    next_action = networks.scale_action(next_unit, low, high)
    next_q = jnp.min(critic.apply(state.target_critic_params, batch.next_obs, next_action), axis=0)
    target = cfg.reward_scale * batch.reward + cfg.gamma * batch.discount * next_q
    target = jax.lax.stop_gradient(target)

    def critic_loss_fn(params):
        q = critic.apply(params, batch.obs, batch.action)
        return jnp.sum(jnp.mean((q - target) ** 2, axis=-1)), q

    (critic_loss, q), grads = jax.value_and_grad(critic_loss_fn, has_aux=True)(state.critic_params)
    updates, critic_opt = critic_tx.update(grads, state.critic_opt, state.critic_params)
    critic_params = optax.apply_updates(state.critic_params, updates)
    state = state.replace(critic_params=critic_params, critic_opt=critic_opt, steps=state.steps + 1)

    def delayed(state):
        def actor_loss_fn(params):
            action = networks.scale_action(actor.apply(params, batch.obs), low, high)
            return -jnp.mean(critic.apply(state.critic_params, batch.obs, action)[0])

        actor_loss, grads = jax.value_and_grad(actor_loss_fn)(state.actor_params)
        updates, actor_opt = actor_tx.update(grads, state.actor_opt, state.actor_params)
        actor_params = optax.apply_updates(state.actor_params, updates)
        new = state.replace(
            actor_params=actor_params,
            actor_opt=actor_opt,
            target_actor_params=optax.incremental_update(
                actor_params, state.target_actor_params, cfg.tau
            ),
            target_critic_params=optax.incremental_update(
                state.critic_params, state.target_critic_params, cfg.tau
            ),
        )
        return new, actor_loss

    def skip(state):
        return state, state.last_actor_loss

    state, actor_loss = jax.lax.cond(state.steps % cfg.policy_delay == 0, delayed, skip, state)
    state = state.replace(last_actor_loss=actor_loss)
    return state, {"critic_loss": critic_loss, "actor_loss": actor_loss, "q": jnp.mean(q)}
