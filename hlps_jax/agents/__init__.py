"""Agents the trainer runs. Each is a frozen dataclass (its configuration, static in the
compiled program) with pure methods over its own pytrees — the learnable ``state``, a
per-env ``carry`` between env steps, and its replay ``buffer``:

- ``create(key, env) → state``
- ``init_carry(state, env_state) → carry`` (leaves ``[N, ...]``; the flat agent's is ``()``).
- ``act(state, carry, env_state, key, env_steps, deterministic=False) → (action [N, A], carry)``;
  ``env_steps`` is the seed's env-step count (a scalar shared by all seeds, so warm-up
  switches stay real ``lax.cond`` s under the seed ``vmap``).
- ``observe(state, carry, env_state, action, next_state) → (carry, item, info)``: ``item`` is
  what the step writes to the buffer, ``info`` per-env rollout values the trainer sums.
- ``init_buffer(item, capacity) → buffer``, ``store(buffer, item) → buffer``.
- ``update(state, buffer, key, num_updates, env_steps) → (state, metrics)``.
- ``trace(carry, item) → dict``: per-step values evaluation keeps (HLPS: latents); the
  trainer adds the robot's ``xy``.
- ``LOG_COLUMNS``, ``METRIC_COUNTS`` and ``ROLLOUT_MEANS`` name what ``metrics.csv`` reports.
"""

from hlps_jax.agents.flat import FlatAgent
from hlps_jax.agents.hlps import HLPSAgent, HLPSConfig

__all__ = ["FlatAgent", "HLPSAgent", "HLPSConfig"]
