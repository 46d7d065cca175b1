"""Soft actor-critic (Haarnoja et al., 2018) as the HLPS paper uses it at both levels, as pure
functions over a :class:`SACState` pytree: ``create``, ``act``, ``update``.

- Twin critics with ``min`` in the target and in the actor loss; Polyak targets (τ = 0.005).
- Entropy temperature α learned towards ``target_entropy`` (default ``−|A|``) or fixed.
- Tanh-squashed Gaussian actor scaled to the action bounds; ``reward_scale`` multiplies the
  reward inside the target (the paper's "reward scaling").
- One ``update`` = critic step, then actor step, then α step, then the Polyak update of the
  target critics. ``actor_against`` picks the critics in the actor loss: ``"updated"`` (this
  step's critic update first; default: the official HLPS code, pranz24/SAC, SB3 and CleanRL do
  this) or ``"current"`` (the pre-update critics, as brax's SAC does). ``"current"`` makes the
  critic and actor steps independent, so XLA can overlap them; in the trainer on 2 CPU cores
  it gained 1–3 % (bench-train; BENCHMARKS.md, "Trainer").

Paper appendix: learning rate 2e-4 for actor and critic at both levels, γ 0.99, "three
fully-connected layers (hidden layer dimension 256)" with ReLU: two hidden layers of 256 and the
output layer, the official code's 2 × 256 (``hidden=(256, 256)``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from hlps_jax import networks
from hlps_jax.types import Transition

ACTOR_AGAINST = ("updated", "current")


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """SAC hyper-parameters (frozen: part of the compiled program's identity)."""

    hidden: tuple[int, ...] = (256, 256)
    actor_lr: float = 2e-4
    critic_lr: float = 2e-4
    alpha_lr: float = 2e-4
    gamma: float = 0.99
    tau: float = 0.005
    reward_scale: float = 1.0
    learn_alpha: bool = True
    init_alpha: float = 1.0
    target_entropy: float | None = None  # None: −action_size (Haarnoja et al., 2018b)
    n_critics: int = 2
    # Observation entries zeroed at every actor and critic input (the x, y that the image
    # variants hide from the policies but x, y subgoal methods carry; envs.RevealXY).
    hidden_inputs: tuple[int, ...] = ()
    # Critics in the actor loss: "updated" (after this step's critic update) or "current".
    actor_against: str = "updated"

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first invalid field and what is allowed."""
        if any(i < 0 for i in self.hidden_inputs):
            raise ValueError(
                f"sac.hidden_inputs must be observation indices >= 0, got {self.hidden_inputs}"
            )
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"sac.hidden must be positive layer widths, got {self.hidden}")
        for name in ("actor_lr", "critic_lr", "alpha_lr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"sac.{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"sac.gamma must be in [0, 1), got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"sac.tau must be in (0, 1], got {self.tau}")
        if not self.init_alpha >= 0 or (self.learn_alpha and self.init_alpha == 0):
            raise ValueError(
                f"sac.init_alpha must be >= 0 (> 0 when learn_alpha), got {self.init_alpha}"
            )
        if self.actor_against not in ACTOR_AGAINST:
            raise ValueError(
                f"sac.actor_against must be one of {ACTOR_AGAINST}, got {self.actor_against!r}"
            )
        if self.n_critics < 1:
            raise ValueError(f"sac.n_critics must be >= 1, got {self.n_critics}")


class SACState(struct.PyTreeNode):
    """Parameters, optimiser states and counters of one SAC learner.

    ``action_low/high [A]`` are the action bounds; ``steps`` counts updates.
    """

    actor_params: dict
    critic_params: dict
    target_critic_params: dict
    log_alpha: jax.Array
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    alpha_opt: optax.OptState
    action_low: jax.Array
    action_high: jax.Array
    steps: jax.Array
    config: SACConfig = struct.field(pytree_node=False)

    @property
    def target_entropy(self) -> float:
        t = self.config.target_entropy
        return -float(self.action_low.shape[-1]) if t is None else float(t)


def _modules(config: SACConfig, action_size: int):
    actor = networks.GaussianActor(config.hidden, action_size)
    critic = networks.Critic(config.hidden, config.n_critics)
    return actor, critic


def _optimizers(config: SACConfig):
    return optax.adam(config.actor_lr), optax.adam(config.critic_lr), optax.adam(config.alpha_lr)


def create(
    key: jax.Array,
    config: SACConfig,
    obs_size: int,
    action_low: jax.Array,
    action_high: jax.Array,
) -> SACState:
    """Initialise a learner for observations ``[obs_size]`` and actions in ``[low, high]``."""
    config.validate()
    action_low, action_high = networks.action_bounds(action_low, action_high)
    action_size = action_low.shape[0]
    actor, critic = _modules(config, action_size)
    k_actor, k_critic = jax.random.split(key)
    obs = jnp.zeros((1, obs_size), jnp.float32)
    act = jnp.zeros((1, action_size), jnp.float32)
    actor_params = actor.init(k_actor, obs)
    critic_params = critic.init(k_critic, obs, act)
    log_alpha = jnp.log(jnp.asarray(config.init_alpha, jnp.float32))  # −inf for a fixed α = 0
    actor_tx, critic_tx, alpha_tx = _optimizers(config)
    return SACState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=critic_params,
        log_alpha=log_alpha,
        actor_opt=actor_tx.init(actor_params),
        critic_opt=critic_tx.init(critic_params),
        alpha_opt=alpha_tx.init(log_alpha),
        action_low=action_low,
        action_high=action_high,
        steps=jnp.zeros((), jnp.int32),
        config=config,
    )


def visible(config: SACConfig, obs: jax.Array) -> jax.Array:
    """``obs [..., O]`` as the networks see it: ``config.hidden_inputs`` entries zeroed."""
    if not config.hidden_inputs:
        return obs
    return obs.at[..., jnp.asarray(config.hidden_inputs)].set(0.0)


def act(state: SACState, obs: jax.Array, key: jax.Array, deterministic: bool = False) -> jax.Array:
    """Actions ``[..., A]`` for ``obs [..., O]``: a sample, or ``scale(tanh(mean))``."""
    actor, _ = _modules(state.config, state.action_low.shape[0])
    mean, log_std = actor.apply(state.actor_params, visible(state.config, obs))
    if deterministic:
        return networks.tanh_gaussian_mode(mean, state.action_low, state.action_high)
    action, _ = networks.tanh_gaussian_sample(
        mean, log_std, key, state.action_low, state.action_high
    )
    return action


def update(
    state: SACState, batch: Transition, key: jax.Array, actor_penalty=None
) -> tuple[SACState, dict]:
    """One SAC gradient step on ``batch`` (leaves ``[B, ...]``).

    ``actor_penalty(obs [B, O], action [B, A]) → scalar``, if given, is added to the actor's
    loss at the reparameterised actions (HRAC's adjacency constraint on the high level).

    Returns the new state and scalar metrics: ``critic_loss``, ``actor_loss``, ``alpha_loss``,
    ``alpha``, ``entropy`` (−mean log π), ``q`` (mean Q of the batch actions).
    """
    cfg = state.config
    actor, critic = _modules(cfg, state.action_low.shape[0])
    actor_tx, critic_tx, alpha_tx = _optimizers(cfg)
    low, high = state.action_low, state.action_high
    k_next, k_pi = jax.random.split(key)
    alpha = jnp.exp(state.log_alpha)
    obs, next_obs = visible(cfg, batch.obs), visible(cfg, batch.next_obs)

    # Soft Bellman target from the target critics: r·scale + γ·discount·(min Q' − α log π').
    next_mean, next_log_std = actor.apply(state.actor_params, next_obs)
    next_action, next_log_prob = networks.tanh_gaussian_sample(
        next_mean, next_log_std, k_next, low, high
    )
    next_q = jnp.min(critic.apply(state.target_critic_params, next_obs, next_action), axis=0)
    soft_next = next_q - alpha * next_log_prob
    target = cfg.reward_scale * batch.reward + cfg.gamma * batch.discount * soft_next
    target = jax.lax.stop_gradient(target)

    def critic_loss_fn(params):
        q = critic.apply(params, obs, batch.action)  # [n_critics, B]
        return 0.5 * jnp.sum(jnp.mean((q - target) ** 2, axis=-1)), q

    (critic_loss, q), grads = jax.value_and_grad(critic_loss_fn, has_aux=True)(state.critic_params)
    updates, critic_opt = critic_tx.update(grads, state.critic_opt, state.critic_params)
    critic_params = optax.apply_updates(state.critic_params, updates)

    actor_critics = critic_params if cfg.actor_against == "updated" else state.critic_params

    def actor_loss_fn(params):
        mean, log_std = actor.apply(params, obs)
        action, log_prob = networks.tanh_gaussian_sample(mean, log_std, k_pi, low, high)
        q_pi = jnp.min(critic.apply(actor_critics, obs, action), axis=0)
        loss = jnp.mean(alpha * log_prob - q_pi)
        if actor_penalty is not None:
            loss = loss + actor_penalty(batch.obs, action)
        return loss, log_prob

    (actor_loss, log_prob), grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(
        state.actor_params
    )
    updates, actor_opt = actor_tx.update(grads, state.actor_opt, state.actor_params)
    actor_params = optax.apply_updates(state.actor_params, updates)

    entropy_gap = jax.lax.stop_gradient(jnp.mean(log_prob) + state.target_entropy)
    if cfg.learn_alpha:
        alpha_loss, grad = jax.value_and_grad(lambda la: -la * entropy_gap)(state.log_alpha)
        updates, alpha_opt = alpha_tx.update(grad, state.alpha_opt, state.log_alpha)
        log_alpha = optax.apply_updates(state.log_alpha, updates)
    else:
        alpha_loss, alpha_opt, log_alpha = jnp.zeros(()), state.alpha_opt, state.log_alpha

    target_critic_params = optax.incremental_update(
        critic_params, state.target_critic_params, cfg.tau
    )
    new_state = state.replace(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=target_critic_params,
        log_alpha=log_alpha,
        actor_opt=actor_opt,
        critic_opt=critic_opt,
        alpha_opt=alpha_opt,
        steps=state.steps + 1,
    )
    metrics = {
        "critic_loss": critic_loss,
        "actor_loss": actor_loss,
        "alpha_loss": alpha_loss,
        "alpha": alpha,
        "entropy": -jnp.mean(log_prob),
        "q": jnp.mean(q),
    }
    return new_state, metrics
