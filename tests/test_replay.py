"""hlps_jax.replay: circular writes (wrap-around, saturating size), gather order, sampled
windows (consecutive writes of one env, never across the write head, uniform over valid
starts), episode masks and pytree items. Every item stores its insertion counter ``t`` and its
env id, so a window's contents say exactly where it came from."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import leaves_equal
from scipy import stats

from hlps_jax import replay

E, L = 3, 8
EXAMPLE = {
    "t": jnp.zeros((), jnp.int32),
    "env": jnp.zeros((), jnp.int32),
    "x": jnp.zeros((2,), jnp.float32),
}


def item(t, num_envs=E):
    env = np.arange(num_envs, dtype=np.int32)
    return {
        "t": np.full(num_envs, t, np.int32),
        "env": env,
        "x": np.stack([env + 0.5, np.full(num_envs, t * 0.25)], -1).astype(np.float32),
    }


insert = jax.jit(replay.insert)
sample = jax.jit(replay.sample, static_argnums=(2, 3))
gather = jax.jit(replay.gather)


def filled(n, num_envs=E, capacity=L):
    """A buffer after ``n`` inserts of ``item(0) … item(n − 1)``."""
    state = replay.init(EXAMPLE, num_envs, capacity)
    for t in range(n):
        state = insert(state, item(t, num_envs))
    return state


def test_init_is_empty_and_zero_filled():
    state = replay.init(EXAMPLE, E, L)
    assert (state.num_envs, state.capacity) == (E, L)
    assert int(state.head) == 0 and int(state.size) == 0
    assert state.data["x"].shape == (E, L, 2) and state.data["t"].dtype == jnp.int32
    assert all(np.all(np.asarray(leaf) == 0) for leaf in jax.tree.leaves(state.data))


@pytest.mark.parametrize("bad", [(0, 4), (2, 0)])
def test_init_rejects_empty_buffers(bad):
    with pytest.raises(ValueError, match=">= 1"):
        replay.init(EXAMPLE, *bad)


def test_insert_rejects_items_that_would_fill_part_of_a_column():
    state = replay.init(EXAMPLE, E, L)
    short = item(0, num_envs=E - 1)  # one env too few: would write rows 0..E-2 only
    with pytest.raises(ValueError, match=r"\['env'\] has shape \(2,\); allowed: \(3,\)"):
        replay.insert(state, short)
    thin = {**item(0), "x": np.zeros((E, 1), np.float32)}
    with pytest.raises(ValueError, match=r"\['x'\] has shape \(3, 1\); allowed: \(3, 2\)"):
        replay.insert_if(state, thin, True)
    with pytest.raises(ValueError, match="tree"):
        replay.insert(state, {"t": item(0)["t"]})


def test_insert_if_writes_exactly_the_items_whose_predicate_holds():
    """Against a plain list of the accepted items, through a wrap-around: a refused item
    changes nothing (data, head, size), an accepted one is an ordinary insert."""
    insert_if = jax.jit(replay.insert_if)
    state = replay.init(EXAMPLE, E, L)
    rng = np.random.default_rng(0)
    accepted = []
    for t in range(3 * L):
        keep = bool(rng.uniform() < 0.6)
        before = state
        state = insert_if(state, item(t), keep)
        if keep:
            accepted.append(t)
        else:
            assert leaves_equal(before, state)
    assert len(accepted) > L  # the buffer wrapped
    assert int(state.head) == len(accepted) % L and int(state.size) == L
    plain = replay.init(EXAMPLE, E, L)
    for t in accepted:
        plain = insert(plain, item(t))
    assert leaves_equal(plain, state)


def test_a_window_longer_than_the_buffer_is_refused():
    state = filled(2)
    with pytest.raises(ValueError, match=f"allowed: 1 <= window <= {L}"):
        replay.sample_indices(state, jax.random.key(0), 4, window=L + 1)


@pytest.mark.parametrize("n", [1, 5, L, L + 3, 3 * L + 1])
def test_head_and_size_after_inserts(n):
    state = filled(n)
    assert int(state.head) == n % L
    assert int(state.size) == min(n, L)


def test_wrap_around_overwrites_oldest_columns():
    """After L + 3 inserts, columns 0–2 hold t = L … L + 2 and columns 3… the older t = 3…."""
    data = filled(L + 3).data
    want_t = np.array([L, L + 1, L + 2, *range(3, L)])
    np.testing.assert_array_equal(data["t"], np.broadcast_to(want_t, (E, L)))
    np.testing.assert_array_equal(data["env"], np.broadcast_to(np.arange(E)[:, None], (E, L)))
    np.testing.assert_allclose(data["x"][..., 1], np.broadcast_to(want_t * 0.25, (E, L)))


@pytest.mark.parametrize("n", [5, L, L + 3, 2 * L + 5])
def test_gather_offsets_run_oldest_to_newest_per_env(n):
    state = filled(n)
    size = min(n, L)
    env = jnp.array([2, 0, 1, 2])
    offset = jnp.broadcast_to(jnp.arange(size), (4, size))
    got = gather(state, env, offset)
    np.testing.assert_array_equal(got["t"], np.broadcast_to(np.arange(n - size, n), (4, size)))
    np.testing.assert_array_equal(got["env"], np.broadcast_to(np.asarray(env)[:, None], (4, size)))
    assert got["x"].shape == (4, size, 2)


def check_windows(batch, n, size, window):
    """Each row: one env, ``window`` consecutive insertions, all among the ``size`` newest."""
    t, env = np.asarray(batch["t"]), np.asarray(batch["env"])
    assert t.shape == env.shape == (len(t), window)
    assert np.all(env == env[:, :1])
    assert np.all(np.diff(t, axis=1) == 1)
    assert np.all(t[:, 0] >= n - size) and np.all(t[:, -1] <= n - 1)
    np.testing.assert_allclose(batch["x"][..., 0], env + 0.5)
    np.testing.assert_allclose(batch["x"][..., 1], t * 0.25)


@pytest.mark.parametrize("n", [4, L, L + 3, 2 * L + 5])
@pytest.mark.parametrize("window", [1, 3, 4])
def test_sampled_windows_are_consecutive_and_never_cross_head(n, window):
    state = filled(n)
    size = min(n, L)
    for seed in range(20):
        check_windows(sample(state, jax.random.PRNGKey(seed), 64, window), n, size, window)


@pytest.mark.parametrize("n", [5, L, L + 3])
def test_window_equal_to_size_returns_whole_history(n):
    state = filled(n)
    size = min(n, L)
    batch = sample(state, jax.random.PRNGKey(0), 32, size)
    check_windows(batch, n, size, size)
    np.testing.assert_array_equal(batch["t"], np.broadcast_to(np.arange(n - size, n), (32, size)))
    assert set(np.asarray(batch["env"][:, 0])) == set(range(E))


def test_sample_indices_ranges():
    state = filled(L + 3)
    env, offset = replay.sample_indices(state, jax.random.PRNGKey(0), 4096, 3)
    assert set(np.asarray(env)) == set(range(E))
    assert set(np.asarray(offset)) == set(range(L - 3 + 1))


def test_sampling_is_uniform_over_env_and_start():
    """3 envs × (8 − 2 + 1) = 21 valid (env, start) windows of length 2 after a wrap-around:
    60 000 draws are consistent with equal frequencies (chi-square), each within 10 %."""
    n, window = L + 5, 2
    state = filled(n)
    draws = jax.jit(jax.vmap(lambda k: replay.sample(state, k, 2000, window)))(
        jax.random.split(jax.random.PRNGKey(11), 30)
    )
    env = np.asarray(draws["env"][..., 0]).ravel()
    start = np.asarray(draws["t"][..., 0]).ravel() - (n - L)  # 0 … L − window
    n_starts = L - window + 1
    assert start.min() == 0 and start.max() == n_starts - 1
    counts = np.bincount(env * n_starts + start, minlength=E * n_starts)
    assert counts.size == E * n_starts
    expected = env.size / counts.size
    assert stats.chisquare(counts).pvalue > 1e-3
    np.testing.assert_allclose(counts, expected, rtol=0.1)


@pytest.mark.parametrize(
    "done, want",
    [
        ([0, 0, 0, 0], [1, 1, 1, 1]),
        ([0, 0, 1, 0, 1], [1, 1, 1, 0, 0]),
        ([1, 0, 0], [1, 0, 0]),
        ([0, 1, 1, 0], [1, 1, 0, 0]),
        ([[0, 1, 0], [0, 0, 0], [1, 1, 1]], [[1, 1, 0], [1, 1, 1], [1, 0, 0]]),
    ],
)
def test_episode_mask_keeps_first_episode_including_its_done_step(done, want):
    for dtype in (jnp.float32, jnp.bool_, jnp.int32):
        got = replay.episode_mask(jnp.asarray(done, dtype))
        assert got.dtype == jnp.float32
        np.testing.assert_array_equal(got, np.asarray(want, np.float32))


def test_pytree_items_round_trip_with_shapes_and_dtypes(rng):
    example = {
        "obs": jnp.zeros((4,), jnp.float32),
        "count": jnp.zeros((), jnp.int32),
        "nested": {"img": jnp.zeros((2, 3), jnp.uint8), "flag": jnp.zeros((), jnp.bool_)},
    }
    state = replay.init(example, 2, 5)
    items = [
        {
            "obs": rng.normal(size=(2, 4)).astype(np.float32),
            "count": rng.integers(-(2**30), 2**30, size=2).astype(np.int32),
            "nested": {
                "img": rng.integers(0, 256, size=(2, 2, 3)).astype(np.uint8),
                "flag": rng.uniform(size=2) < 0.5,
            },
        }
        for _ in range(7)
    ]
    for it in items:
        state = replay.insert(state, it)
    assert jax.tree.map(lambda x: (x.shape, x.dtype), state.data) == jax.tree.map(
        lambda x: ((2, 5) + x.shape, x.dtype), example
    )
    got = replay.gather(state, jnp.array([0, 1]), jnp.broadcast_to(jnp.arange(5), (2, 5)))
    for w, it in enumerate(items[2:]):  # the 5 newest, oldest first
        for e in (0, 1):
            jax.tree.map(
                lambda g, x, w=w, e=e: np.testing.assert_array_equal(g[e, w], x[e]), got, it
            )
