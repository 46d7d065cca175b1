"""Backend-aware control flow for the jitted loop."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def branch(pred: jax.Array, true_fn, false_fn, *operands):
    """``lax.cond(pred, true_fn, false_fn, *operands)`` on the CPU, where skipping the unused
    branch saves its work; on accelerators both branches run and the result is selected.

    The reason is a hypothesis, not yet measured (BENCHMARKS.md): XLA:GPU decides a
    conditional on the host, so a ``cond`` in the training step can read its predicate back
    from the device and stall the stream, while a select keeps the step one uninterrupted
    sequence of kernels. The outputs are identical either way (the unused
    branch's values, NaN included, are discarded by the select). ``pred`` is a scalar.
    """
    if jax.default_backend() == "cpu":
        return jax.lax.cond(pred, true_fn, false_fn, *operands)
    yes, no = true_fn(*operands), false_fn(*operands)
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), yes, no)


def repeat(count: jax.Array, max_count: int, body, carry):
    """Apply ``carry = body(i, carry)`` for ``i < count`` (a traced scalar ``≤ max_count``).

    On the CPU a ``fori_loop`` with the traced bound skips the work; on accelerators a
    fixed ``max_count``-step ``scan`` keeps every step and selects, like :func:`branch`.
    """
    if jax.default_backend() == "cpu":
        return jax.lax.fori_loop(0, count, body, carry)

    def step(c, i):
        new = body(i, c)
        return jax.tree.map(lambda a, b: jnp.where(i < count, a, b), new, c), None

    carry, _ = jax.lax.scan(step, carry, jnp.arange(max_count))
    return carry
