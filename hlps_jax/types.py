"""Shared pytree types."""

from __future__ import annotations

import jax
from flax import struct


@struct.dataclass
class Transition:
    """One transition, or a batch of them (leading axes ``[...]``).

    ``discount`` is ``1 − terminal``: 0 only where the episode truly terminated. Time-limit
    ends keep ``discount = 1`` and ``next_obs`` is the pre-reset observation, so the learner
    bootstraps through them (Pardo et al., 2018), as the official HLPS code does.

    Fields: ``obs [..., O]``, ``action [..., A]``, ``reward [...]``, ``next_obs [..., O]``,
    ``discount [...]``.
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    discount: jax.Array
