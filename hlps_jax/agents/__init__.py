"""Agents the trainer runs. Each is a frozen dataclass (its configuration, static in the
compiled program) with pure methods over its own pytree state:

- ``create(key, env) → state``
- ``act(state, obs [N, O], key, env_steps, deterministic) → action [N, A]``; ``env_steps`` is
  the seed's env-step count (a scalar shared by all seeds, so warm-up switches stay real
  ``lax.cond`` s under the seed ``vmap``).
- ``transition(obs, action, next_state) → item``: what one env step writes to the replay
  buffer (leaves ``[N, ...]``).
- ``update(state, buffer, key, num_updates) → (state, metrics)``: ``num_updates`` gradient
  steps (the trainer passes ``updates_per_step``), metrics averaged over them.
"""

from hlps_jax.agents.flat import FlatAgent

__all__ = ["FlatAgent"]
