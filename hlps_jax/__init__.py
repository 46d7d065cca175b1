"""hlps-jax: HLPS (probabilistic subgoal representations for HRL) in JAX.

Pure building blocks, each jit-, vmap- and grad-compatible:

- :mod:`hlps_jax.gp`: Matérn-3/2 kernel, batch GP posterior (Eq. batch), :class:`GPParams`.
- :mod:`hlps_jax.kalman`: state-space Matérn-3/2 and its Kalman filter (online inference).
- :mod:`hlps_jax.objective`: the HLPS objective (Eq. objective) and LESSON's slowness loss.
"""

from hlps_jax import gp, kalman, objective

__all__ = ["gp", "kalman", "objective"]
__version__ = "0.1.0"
