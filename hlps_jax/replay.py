"""A device-resident circular buffer of per-env trajectories: pure ``init / insert / sample``.

Layout: every leaf is ``[E, L, ...]`` (E envs written in lockstep, L steps per env), so each
env's steps stay contiguous in time and a window of W consecutive steps is one gather. Writes
go to the time column ``head`` with an in-place ``dynamic_update_slice`` (no roll of the whole
buffer, unlike brax's queue); pass the state through ``jit(..., donate_argnums=...)`` so XLA
updates it in place.

Windows never cross the write head: a window starts at one of the ``size − W + 1`` offsets
after the oldest stored step, so its W steps are always the W oldest-to-newest consecutive
writes of one env. Windows may cross *episode* ends; store ``done`` and mask with
:func:`episode_mask` where that matters (the high level's k+1-step segments, the HLPS
windows of T states).

Why not flashbax: its trajectory buffer fixes one sample length and period per buffer
object, while the hierarchy samples the same storage at several lengths (1 for flat and
low-level transitions, k+1 for high-level segments, T for latent windows, (i, i+1, i+k)
triplets for the encoder) and needs explicit (env, time) indices to look up neighbours of
a sampled step. Both fit in the ~100 lines here.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


class ReplayState(struct.PyTreeNode):
    """``data``: pytree of ``[E, L, ...]`` leaves; ``head``: next time column to write;
    ``size``: valid steps per env (``≤ L``)."""

    data: object
    head: jax.Array
    size: jax.Array

    @property
    def num_envs(self) -> int:
        return jax.tree.leaves(self.data)[0].shape[0]

    @property
    def capacity(self) -> int:
        """Steps kept per env (L)."""
        return jax.tree.leaves(self.data)[0].shape[1]


def init(example, num_envs: int, capacity: int) -> ReplayState:
    """An empty buffer for items shaped like ``example`` (one env's item, no batch axis),
    ``num_envs`` envs and ``capacity`` steps per env. Leaves are zero-filled."""
    if num_envs < 1 or capacity < 1:
        raise ValueError(f"num_envs and capacity must be >= 1, got {num_envs}, {capacity}")
    data = jax.tree.map(
        lambda x: jnp.zeros((num_envs, capacity) + jnp.shape(x), jnp.asarray(x).dtype), example
    )
    return ReplayState(data=data, head=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def _check_item(state: ReplayState, item) -> None:
    """Trace-time check: ``item`` has the buffer's tree and every leaf is ``[E, ...]`` with
    the buffer's per-step shape (a smaller leaf would silently fill only part of a column)."""
    if jax.tree.structure(item) != jax.tree.structure(state.data):
        raise ValueError(
            f"replay item's tree {jax.tree.structure(item)} is not the buffer's "
            f"{jax.tree.structure(state.data)}"
        )
    for (path, buf), x in zip(
        jax.tree.leaves_with_path(state.data), jax.tree.leaves(item), strict=True
    ):
        want = buf.shape[:1] + buf.shape[2:]
        if jnp.shape(x) != want:
            raise ValueError(
                f"replay item leaf {jax.tree_util.keystr(path)} has shape {jnp.shape(x)}; "
                f"allowed: {want} ([num_envs, *the example's shape])"
            )


def insert(state: ReplayState, item) -> ReplayState:
    """Write one step of every env: ``item`` leaves ``[E, ...]`` go to column ``head``."""
    _check_item(state, item)
    data = jax.tree.map(
        lambda buf, x: jax.lax.dynamic_update_index_in_dim(buf, x.astype(buf.dtype), state.head, 1),
        state.data,
        item,
    )
    capacity = state.capacity
    return state.replace(
        data=data,
        head=(state.head + 1) % capacity,
        size=jnp.minimum(state.size + 1, capacity),
    )


def insert_if(state: ReplayState, item, pred: jax.Array) -> ReplayState:
    """:func:`insert` where the scalar ``pred`` holds, else ``state`` unchanged, without a
    conditional: the column at ``head`` is rewritten with either the item or its own old
    contents, and ``head``/``size`` advance by ``pred``. (A ``select`` between two whole
    buffers would copy the buffer every step.) The high level writes its segment
    transitions this way."""
    _check_item(state, item)
    pred = jnp.asarray(pred, bool)
    old = jax.tree.map(
        lambda buf: jax.lax.dynamic_index_in_dim(buf, state.head, 1, False), state.data
    )
    item = jax.tree.map(lambda x, o: jnp.where(pred, x.astype(o.dtype), o), item, old)
    data = jax.tree.map(
        lambda buf, x: jax.lax.dynamic_update_index_in_dim(buf, x, state.head, 1), state.data, item
    )
    step = pred.astype(jnp.int32)
    return state.replace(
        data=data,
        head=(state.head + step) % state.capacity,
        size=jnp.minimum(state.size + step, state.capacity),
    )


def sample_indices(
    state: ReplayState, key: jax.Array, batch_size: int, window: int = 1
) -> tuple[jax.Array, jax.Array]:
    """Uniform window starts: ``(env [B], offset [B])``, with ``offset`` counted from the
    oldest stored step, in ``[0, size − window]``. Requires ``size ≥ window`` (the caller's
    warm-up guarantees it; otherwise offsets are clamped to 0). ``window`` above the
    capacity raises: such a window would wrap onto itself."""
    if not 1 <= window <= state.capacity:
        raise ValueError(
            f"window {window} does not fit a buffer of {state.capacity} steps per env; "
            f"allowed: 1 <= window <= {state.capacity}"
        )
    k_env, k_off = jax.random.split(key)
    env = jax.random.randint(k_env, (batch_size,), 0, state.num_envs)
    n_starts = jnp.maximum(state.size - window + 1, 1)
    offset = jax.random.randint(k_off, (batch_size,), 0, n_starts)
    return env, offset


def gather(state: ReplayState, env: jax.Array, offset: jax.Array):
    """Items at ``env [B]`` and logical offsets ``offset [B, W]`` (from the oldest stored step):
    leaves ``[B, W, ...]``. Offsets index time modulo the capacity."""
    oldest = state.head - state.size
    column = (oldest + offset) % state.capacity
    return jax.tree.map(lambda buf: buf[env[:, None], column], state.data)


def sample(state: ReplayState, key: jax.Array, batch_size: int, window: int = 1):
    """``batch_size`` uniform windows of ``window`` consecutive steps: leaves ``[B, W, ...]``."""
    env, start = sample_indices(state, key, batch_size, window)
    return gather(state, env, start[:, None] + jnp.arange(window))


def episode_mask(done: jax.Array) -> jax.Array:
    """``done [..., W] → mask [..., W]``: 1 for the window's steps in the same episode as its
    first step (a step after a ``done`` belongs to the next episode)."""
    ended_before = jnp.cumsum(done.astype(jnp.int32), axis=-1) - done.astype(jnp.int32)
    return (ended_before == 0).astype(jnp.float32)
