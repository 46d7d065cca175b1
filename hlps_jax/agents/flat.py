"""Flat (non-hierarchical) goal-conditioned agent: SAC or TD3 on ``[s, goal]`` (the env's
observation already ends with the goal). The paper's "flat RL" baseline row."""

from __future__ import annotations

import dataclasses
import types

import jax
import jax.numpy as jnp

from hlps_jax import replay, sac, td3
from hlps_jax.control import branch
from hlps_jax.types import Transition

LEARNERS = {"sac": sac, "td3": td3}


@dataclasses.dataclass(frozen=True)
class FlatAgent:
    """``learner``: ``"sac"`` or ``"td3"`` with its config; ``random_steps``: env steps per seed
    of uniform random actions before the policy acts; ``batch_size``: transitions per update.
    It carries nothing between env steps (its carry is the empty tuple)."""

    learner: str
    config: sac.SACConfig | td3.TD3Config
    batch_size: int = 256
    random_steps: int = 5_000

    @property
    def module(self):
        return LEARNERS[self.learner]

    def create(self, key: jax.Array, env):
        ones = jnp.ones(env.action_size, jnp.float32)
        return self.module.create(key, self.config, env.observation_size, -ones, ones)

    def init_carry(self, state, env_state):
        return ()

    def act(self, state, carry, env_state, key, env_steps, deterministic: bool = False):
        """``(action [N, A], carry)`` for the observations of ``env_state``."""
        obs = env_state.obs
        if deterministic:
            return self.module.act(state, obs, key, deterministic=True), carry

        def uniform(_):
            return jax.random.uniform(key, obs.shape[:-1] + state.action_low.shape, minval=-1.0)

        def policy(_):
            return self.module.act(state, obs, key)

        return branch(env_steps < self.random_steps, uniform, policy, None), carry

    def observe(self, state, carry, env_state, action, next_state):
        """``(carry, item, info)``: the transition one env step writes to the buffer; no
        per-step rollout metrics (``info`` is empty)."""
        terminal = next_state.info.get("terminal", jnp.zeros_like(next_state.reward))
        item = Transition(
            obs=env_state.obs,
            action=action,
            reward=next_state.reward,
            next_obs=next_state.info.get("final_obs", next_state.obs),
            discount=1.0 - terminal,
        )
        return carry, item, {}

    def trace(self, carry, item) -> dict:
        return {}

    # Class constants (not fields) naming what metrics.csv reports; see hlps_jax.agents.
    LOG_COLUMNS = ("critic_loss", "actor_loss", "alpha", "q")
    METRIC_COUNTS = types.MappingProxyType({})
    ROLLOUT_MEANS = types.MappingProxyType({})

    def init_buffer(self, item, capacity: int) -> replay.ReplayState:
        example = jax.tree.map(lambda x: x[0], item)
        return replay.init(example, jax.tree.leaves(item)[0].shape[0], capacity)

    def store(self, buffer: replay.ReplayState, item) -> replay.ReplayState:
        return replay.insert(buffer, item)

    def update(self, state, buffer: replay.ReplayState, key, num_updates: int = 1, env_steps=0):
        """``num_updates`` gradient steps on batches drawn in one go from ``buffer`` (one
        gather of ``num_updates × batch_size`` transitions, then a scan); metrics are means."""
        k_sample, k_update = jax.random.split(key)
        n, b = num_updates, self.batch_size
        batch = replay.sample(buffer, k_sample, n * b)
        batch = jax.tree.map(lambda x: x[:, 0].reshape((n, b) + x.shape[2:]), batch)
        state, metrics = jax.lax.scan(
            lambda s, xs: self.module.update(s, xs[0], xs[1]),
            state,
            (batch, jax.random.split(k_update, n)),
        )
        return state, jax.tree.map(jnp.mean, metrics)
