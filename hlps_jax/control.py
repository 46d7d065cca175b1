"""Backend-aware control flow for the jitted loop, and a check that a lowered program has
none that depends on data (a host read on the GPU)."""

from __future__ import annotations

import re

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


def data_dependent_control_flow(stablehlo_text: str) -> list[str]:
    """The loops and conditionals of a lowered program (``jit(f).lower(...).as_text()``)
    whose trip count or branch depends on data: on XLA:GPU each reads a value back to the
    host (every iteration, or every call) and stalls the kernel stream.

    A ``stablehlo.while`` is static when its condition returns ``counter < constant`` and
    nothing else (what ``scan`` and a constant-bound ``fori_loop`` lower to); a
    ``stablehlo.case`` is static when its index is a constant, or the result of a static
    ``case`` (``jnp.diagonal`` lowers to such a pair, which XLA folds). Returns one line per
    dynamic one, ``"while: <condition's result>"`` or ``"case: <op>"``; ``[]`` when the
    program never decides anything on data."""
    lines = stablehlo_text.splitlines()
    starts = [i for i, line in enumerate(lines) if line.lstrip().startswith("func.func")]

    def static_value(name: str, at: int) -> bool:
        first = max((s for s in starts if s <= at), default=0)
        for k in range(at, first - 1, -1):
            line = lines[k].strip()
            if line.startswith(f"{name} = ") or line.startswith(f"{name}:"):
                if "stablehlo.constant" in line:
                    return True
                case = re.search(r'"stablehlo\.case"\((%[\w#]+)\)', line)
                return bool(case) and static_value(case.group(1), k)
        return False

    found = []
    for i, line in enumerate(lines):
        case = re.search(r'"stablehlo\.case"\((%[\w#]+)\)', line)
        if case and not static_value(case.group(1), i):
            found.append(f"case: {line.strip()[:120]}")
        if "stablehlo.while" in line:
            block, j = [], i + 1
            while j < len(lines) and "} do {" not in lines[j]:
                block.append(lines[j].strip())
                j += 1
            if not _counted(block):
                returned = next((b for b in reversed(block) if "stablehlo.return" in b), "")
                found.append(f"while: {returned or line.strip()}"[:140])
    return found


def _counted(cond_block: list[str]) -> bool:
    """Whether a ``stablehlo.while`` condition block returns ``counter < constant`` and
    nothing else (a ``while_loop`` that also tests a value, ``i < n & ~done``, does not)."""
    returned = next((b for b in reversed(cond_block) if b.startswith("stablehlo.return")), "")
    result = re.match(r"stablehlo\.return\s+(%[\w#]+)", returned)
    if not result:
        return False
    name = result.group(1)
    compare = next((b for b in cond_block if b.startswith(f"{name} = stablehlo.compare")), "")
    operands = re.search(r"compare\s+\w+,\s*(%[\w#]+),\s*(%[\w#]+)", compare)
    if not operands:
        return False
    counter, bound = operands.groups()
    return counter.startswith("%iterArg") and any(
        b.startswith(f"{bound} = stablehlo.constant") for b in cond_block
    )
