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
    """The loops, conditionals and host callbacks of a lowered program
    (``jax.jit(f).lower(...).as_text()``) that are decided on data. On XLA:GPU a loop
    without a known trip count copies its predicate to the host every iteration and a
    conditional every call (unless command buffers capture them,
    ``--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL``); what that costs a program is
    a measurement (BENCHMARKS.md), not assumed here.

    A ``stablehlo.while`` counts as static when it is a counted loop, what ``scan`` and a
    constant-bound ``fori_loop`` lower to: its condition returns a comparison of an
    integer loop variable with a constant, that variable starts from a constant and its
    body adds a constant to it. A ``stablehlo.case`` or ``stablehlo.if`` is static when its
    index is a constant, or the result of a static one whose branches return constants
    (``jnp.diagonal`` lowers to such a pair, which XLA folds). Any host callback
    (``jax.debug.print``, ``pure_callback``) is reported too.

    Returns one line per finding, ``"while: …"``, ``"case: …"``, ``"if: …"`` or
    ``"callback: …"``; ``[]`` when the program decides nothing on data. It reads the text as
    lowered for the backend at hand (a ``jax.default_backend`` faked as ``"gpu"`` selects
    this library's accelerator branches, not XLA:GPU's own lowering rules), and sees only
    the program, not Python between calls."""
    lines = stablehlo_text.splitlines()
    found = []
    for i, line in enumerate(lines):
        branch_op = _BRANCH.search(line)
        if branch_op and not _static_index(lines, branch_op.group(2), i):
            found.append(f"{branch_op.group(1)}: {line.strip()}"[:140])
        if "stablehlo.while" in line and not _counted_loop(lines, i):
            found.append(f"while: {line.strip()}"[:140])
        if "stablehlo.custom_call" in line and "callback" in line:
            found.append(f"callback: {line.strip()}"[:140])
    return found


_BRANCH = re.compile(r'"stablehlo\.(case|if)"\((%[\w#]+)\)')
_COMPARE = re.compile(
    r"^(%[\w#]+) = stablehlo\.compare\s+\w+,\s*(%[\w#]+),\s*(%[\w#]+).*\(tensor<[iu]\d+>,"
)


def _function_start(lines: list[str], at: int) -> int:
    return next((k for k in range(at, -1, -1) if lines[k].lstrip().startswith("func.func")), 0)


def _defined_as(lines: list[str], name: str, first: int, last: int) -> str:
    """The line defining ``name`` between ``first`` and ``last`` (searching back), or ''."""
    for k in range(last, first - 1, -1):
        text = lines[k].strip()
        if text.startswith(f"{name} = ") or text.startswith(f"{name}:"):
            return text
    return ""


def _is_constant(lines, name, first, last) -> bool:
    return "stablehlo.constant" in _defined_as(lines, name, first, last)


def _regions(lines: list[str], at: int) -> list[tuple[int, int]]:
    """The ``(first, last)`` line spans of the regions of the op opening at line ``at``
    (``({ … }, { … })`` of a case/if, ``cond { … } do { … }`` of a while), by brace depth."""
    spans, depth, begin = [], 0, None
    for k in range(at, len(lines)):
        text = lines[k].strip()
        opening, closing = text.count("{"), text.count("}")
        if depth == 1 and closing and begin is not None and text.startswith("}"):
            spans.append((begin, k - 1))
            begin = None
        depth += opening - closing
        if depth == 1 and text.endswith("{"):
            begin = k + 1
        if depth <= 0 and k > at:
            return spans
    return spans


def _static_index(lines: list[str], name: str, at: int) -> bool:
    first = _function_start(lines, at)
    definition = _defined_as(lines, name, first, at)
    if "stablehlo.constant" in definition:
        return True
    producer = _BRANCH.search(definition)
    if not producer:
        return False
    k = next(j for j in range(at, first - 1, -1) if lines[j].strip() == definition)
    if not _static_index(lines, producer.group(2), k):
        return False
    for begin, end in _regions(lines, k):
        returned = [
            t.strip() for t in lines[begin : end + 1] if t.strip().startswith("stablehlo.return")
        ]
        names = re.findall(r"%[\w#]+", returned[-1].split(":")[0]) if returned else []
        if not names or not all(_is_constant(lines, n, begin, end) for n in names):
            return False
    return True


def _counted_loop(lines: list[str], at: int) -> bool:
    """Whether the ``stablehlo.while`` at line ``at`` is ``for i in range(c0, c1, c2)``."""
    spans = _regions(lines, at)
    if len(spans) != 2:
        return False
    (c_first, c_last), (d_first, d_last) = spans
    cond = [t.strip() for t in lines[c_first : c_last + 1]]
    returned = re.match(r"stablehlo\.return\s+(%[\w#]+)", cond[-1]) if cond else None
    compare = None
    for text in cond if returned else []:
        match = _COMPARE.match(text)
        if match and match.group(1) == returned.group(1):
            compare = match
    if not compare:
        return False
    a, b = compare.group(2), compare.group(3)
    counter, bound = (a, b) if a.startswith("%iterArg") else (b, a)
    if not counter.startswith("%iterArg") or not _is_constant(lines, bound, c_first, c_last):
        return False
    inits = dict(re.findall(r"(%iterArg[\w]*) = (%[\w#]+)", lines[at]))
    first = _function_start(lines, at)
    if counter not in inits or not _is_constant(lines, inits[counter], first, at):
        return False
    body_return = lines[d_last].strip()
    outputs = (
        re.findall(r"%[\w#]+", body_return.split(":")[0])
        if body_return.startswith("stablehlo.return")
        else []
    )
    position = list(inits).index(counter)
    if position >= len(outputs):
        return False
    step = _defined_as(lines, outputs[position], d_first, d_last)
    add = re.match(r"^%[\w#]+ = stablehlo\.add (%[\w#]+), (%[\w#]+)", step)
    if not add or counter not in add.groups():
        return False
    other = add.group(2) if add.group(1) == counter else add.group(1)
    return _is_constant(lines, other, d_first, d_last)
