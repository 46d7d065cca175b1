"""The baselines' and ablations' distinctive pieces (hlps_jax.agents.hlps METHODS): HIRO's
relabelling picks the maximum-likelihood candidate, HRAC's adjacency labels and loss, the
LESSON objective and HESS's stability term inside the agent, HESS's novelty counts and
subgoal choice; and every hierarchical method trains end to end through the trainer."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import leaves_equal

import envs
from hlps_jax import objective, replay, sac, train
from hlps_jax.agents.hlps import (
    METHODS,
    HighItem,
    HLPSAgent,
    HLPSConfig,
    LowItem,
    method_config,
)
from hlps_jax.config import preset, with_overrides
from hlps_jax.sac import SACConfig

SMALL = SACConfig(hidden=(16, 16))


def make_agent(name, **kw):
    base = HLPSConfig(
        k=4,
        window=2,
        encoder_hidden=(8,),
        high_action_range=3.0,
        high=SMALL,
        low=SMALL,
        adjacency_hidden=(16,),
        adjacency_cells=8,
        adjacency_origin=-4.0,
        hess_table=64,
        hess_candidates=5,
    )
    cfg = dataclasses.replace(method_config(name, base), k=4, high_action_range=3.0, **kw)
    env = envs.PointEnv(episode_length=20)
    return HLPSAgent.for_env(cfg, env, batch_size=8, random_steps=0)


def low_items(states, actions, done, subgoal=None, z_next=None, seg_end=None):
    """LowItem leaves ``[N, L, ...]`` from per-step arrays (next_state = the state after)."""
    n, length = done.shape
    d = 2
    return LowItem(
        state=jnp.asarray(states[:, :-1], jnp.float32),
        next_state=jnp.asarray(states[:, 1:], jnp.float32),
        subgoal=jnp.zeros((n, length, d)) if subgoal is None else jnp.asarray(subgoal),
        action=jnp.asarray(actions, jnp.float32),
        done=jnp.asarray(done, jnp.float32),
        discount=jnp.ones((n, length)),
        z_next=jnp.zeros((n, length, d)) if z_next is None else jnp.asarray(z_next),
        seg_end=jnp.zeros((n, length)) if seg_end is None else jnp.asarray(seg_end),
        high_action=jnp.zeros((n, length, d)),
        seg_offset=jnp.zeros((n, length), jnp.int32),
        explored=jnp.zeros((n, length)),
    )


def fill(items, capacity):
    n = items.done.shape[0]
    buf = replay.init(jax.tree.map(lambda x: x[0, 0], items), n, capacity)
    for t in range(items.done.shape[1]):
        buf = replay.insert(buf, jax.tree.map(lambda x, t=t: x[:, t], items))
    return buf


# --- HIRO ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def hiro():
    agent = make_agent("hiro")
    state = agent.create(jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    k, b = agent.config.k, 6
    # One segment per env: k states, its end state, and actions from the deterministic low
    # policy towards the *achieved* offset (the candidate HIRO must find); steps past a short
    # segment's length hold garbage actions that must be ignored.
    states = rng.uniform(-2, 2, (b, k + 1, 2)).astype(np.float32)
    seg_len = np.array([4, 4, 3, 2, 4, 4])
    end = states[np.arange(b), seg_len]  # s_{t+len}
    offset = np.clip(end - states[:, 0], -3, 3)
    goal = states[:, 0] + offset
    # The low level sees its x, y goal relative to the torso: [s, g − s_xy] (HIRO's input).
    low_obs = np.concatenate([states[:, :k], goal[:, None] - states[:, :k, :2]], -1)
    actions = np.asarray(sac.act(state.low, jnp.asarray(low_obs), jax.random.PRNGKey(1), True))
    actions = np.where(np.arange(k)[None, :, None] < seg_len[:, None, None], actions, 5.0)
    buf = fill(low_items(states, actions, np.zeros((b, k))), capacity=k)
    wrong = np.full((b, 2), -2.5, np.float32)
    items = HighItem(
        obs=jnp.asarray(np.concatenate([states[:, 0], np.zeros((b, 2))], -1)),
        action=jnp.asarray(wrong),
        reward=jnp.zeros(b),
        next_obs=jnp.asarray(np.concatenate([end, np.zeros((b, 2))], -1)),
        discount=jnp.ones(b),
        seg_start=jnp.zeros(b, jnp.int32),
        seg_len=jnp.asarray(seg_len, jnp.int32),
    )
    relabel = jax.jit(agent.hiro_relabel)
    return dict(
        agent=agent,
        state=state,
        buf=buf,
        items=items,
        offset=offset,
        wrong=wrong,
        relabel=relabel,
        actions=actions,
        states=states,
        seg_len=seg_len,
    )


def test_hiro_relabel_picks_the_maximum_likelihood_candidate(hiro):
    h = hiro
    env = jnp.arange(6)
    chosen, changed = h["relabel"](h["state"], h["buf"], env, h["items"], jax.random.PRNGKey(2), 4)
    np.testing.assert_allclose(np.asarray(chosen), h["offset"], atol=1e-6)
    assert float(changed) == 1.0

    # Brute force over the stored action, the offset and other points: the offset's
    # log-likelihood (0, exact) beats every other candidate of each segment.
    def score(rel):
        goal = h["states"][:, 0] + rel
        obs = np.concatenate([h["states"][:, :4], goal[:, None] - h["states"][:, :4, :2]], -1)
        mu = np.asarray(sac.act(h["state"].low, jnp.asarray(obs), jax.random.PRNGKey(0), True))
        mask = np.arange(4)[None] < h["seg_len"][:, None]
        return -np.sum(mask * np.sum((h["actions"] - mu) ** 2, -1), -1)

    best = score(h["offset"])
    np.testing.assert_allclose(best, 0.0, atol=1e-9)
    assert np.all(score(h["wrong"]) < best - 1e-4)


def test_hiro_keeps_the_action_of_segments_no_longer_in_the_buffer(hiro):
    h = hiro
    # After 4 more writes the segment's steps are overwritten (capacity 4, seg_start 0).
    chosen, changed = h["relabel"](
        h["state"], h["buf"], jnp.arange(6), h["items"], jax.random.PRNGKey(2), 5
    )
    np.testing.assert_array_equal(np.asarray(chosen), h["wrong"])
    assert float(changed) == 0.0


def test_hiro_relabel_offsets_hlps_subgoals_in_the_window_latent():
    """With HLPS's GP latent the achieved offset is z(s_{t+len}) − z(s_t) in window latents
    (the latent its subgoals are built on), read from a wrapped low buffer with each state's
    stored predecessors and episode-end flags, not the encoder's f of the item's obs."""
    agent = make_agent("hlps", correction="hiro", window=3)
    assert agent.config.uses_gp
    state = agent.create(jax.random.PRNGKey(0))
    rng = np.random.default_rng(3)
    k, b, s = agent.config.k, 4, agent.state_size
    pad, lead = 3, 3  # writes overwritten by the wrap; stored writes before the segment
    writes = pad + lead + k
    seg = pad + lead  # the segment's first write
    states = rng.uniform(-3, 3, (b, writes + 1, s)).astype(np.float32)  # state of write w
    done = np.zeros((b, writes))
    done[1, seg - 1] = 1.0  # env 1's segment starts an episode: no predecessor
    done[2, seg - 2] = 1.0  # env 2: one predecessor, the older one is another episode's
    seg_len = np.array([4, 3, 2, 4])
    last = seg + seg_len - 1
    done[[1, 2], last[[1, 2]]] = 1.0  # short segments end with their episode
    done[0, last[0] - 1] = 1.0  # env 0: the end window's older predecessor is cut off
    env = jnp.arange(b)
    window = jax.jit(agent.window_latent)

    def latents(prefix_writes, flags, target):
        prefix = jnp.asarray(states[env[:, None], prefix_writes])
        flags = jnp.asarray(flags, jnp.float32)
        z, _ = window(state.encoder_params, state.gp, prefix, flags, jnp.asarray(target))
        return np.asarray(z)

    before = seg + np.arange(-2, 0)[None].repeat(b, 0)  # s_t's two predecessors
    z_first = latents(before, done[env[:, None], before], states[:, seg])
    end = last[:, None] + np.arange(-1, 1)  # s_{t+len}'s: the segment's last two states
    end_flags = np.stack([done[np.arange(b), last - 1], np.zeros(b)], -1)
    z_end = latents(end, end_flags, states[np.arange(b), last + 1])
    offset = np.clip(z_end - z_first, -3.0, 3.0)
    goal = z_first + offset
    low_obs = agent.low_input(jnp.asarray(states[:, seg : seg + k]),
                              jnp.broadcast_to(goal[:, None], (b, k, 2)))  # fmt: skip
    actions = np.asarray(sac.act(state.low, low_obs, jax.random.PRNGKey(1), True))
    actions = np.where(np.arange(k)[None, :, None] < seg_len[:, None, None], actions, 5.0)
    full = np.concatenate([np.zeros((b, seg, actions.shape[-1])), actions], 1)
    buf = fill(low_items(states, full, done), capacity=lead + k)  # the first pad writes gone
    zeros_goal = np.zeros((b, agent.goal_dim), np.float32)
    items = HighItem(
        obs=jnp.asarray(np.concatenate([states[:, seg], zeros_goal], -1)),
        action=jnp.full((b, 2), -2.5),
        reward=jnp.zeros(b),
        next_obs=jnp.asarray(np.concatenate([states[np.arange(b), last + 1], zeros_goal], -1)),
        discount=jnp.ones(b),
        seg_start=jnp.full(b, seg, jnp.int32),
        seg_len=jnp.asarray(seg_len, jnp.int32),
    )
    segment = jax.jit(agent.segment_latents)
    got_first, got_end = segment(state, buf, env, items, writes)
    np.testing.assert_allclose(np.asarray(got_first), z_first, atol=1e-5)
    np.testing.assert_allclose(np.asarray(got_end), z_end, atol=1e-5)
    chosen, changed = jax.jit(agent.hiro_relabel)(
        state, buf, env, items, jax.random.PRNGKey(2), writes
    )
    np.testing.assert_allclose(np.asarray(chosen), offset, atol=1e-5)
    assert float(changed) == 1.0
    # The encoder's f gives another offset: the test tells the two latents apart.
    f = agent.encode(state.encoder_params, jnp.asarray(states[np.arange(b), last + 1]))
    f0 = agent.encode(state.encoder_params, jnp.asarray(states[:, seg]))
    assert np.max(np.abs(np.clip(np.asarray(f - f0), -3, 3) - offset)) > 1e-3

    # Had three more steps been written, s_t's predecessors would be overwritten (older
    # than the oldest stored write, seg) and left out, as at an episode start.
    alone = latents(before, np.ones((b, 2)), states[:, seg])
    got_first, _ = segment(state, buf, env, items, writes + 3)
    np.testing.assert_allclose(np.asarray(got_first), alone, atol=1e-5)


# --- HRAC ------------------------------------------------------------------------------
def test_hrac_adjacency_marks_cells_within_k_steps_of_one_episode():
    agent = make_agent("hrac")
    k, cells = agent.config.k, agent.config.adjacency_cells
    rng = np.random.default_rng(1)
    n, length = 2, 14
    xy = rng.integers(-4, 4, (n, length + 1, 2)).astype(np.float32) + rng.uniform(
        -0.3, 0.3, (n, length + 1, 2)
    )
    done = np.zeros((n, length))
    done[0, 5] = done[1, 9] = 1.0
    items = low_items(xy, np.zeros((n, length, 2)), done)
    state = agent.create(jax.random.PRNGKey(0))
    adj = state.adjacency
    buf = replay.init(jax.tree.map(lambda x: x[0, 0], items), n, 32)
    mark = jax.jit(agent.mark_adjacency)
    for t in range(length):
        buf = replay.insert(buf, jax.tree.map(lambda x, t=t: x[:, t], items))
        adj = mark(adj, buf)
    # Brute force: next_state[t] and next_state[t−j], 1 ≤ j < k, no episode end in between.
    want = np.zeros((cells * cells,) * 2, np.uint8)
    cell = np.clip(np.round(xy[:, 1:] + 4).astype(int), 0, cells - 1)
    flat = cell[..., 0] * cells + cell[..., 1]
    for e in range(n):
        for t in range(length):
            for j in range(1, k):
                if t - j >= 0 and not done[e, t - j : t].any():
                    want[flat[e, t], flat[e, t - j]] = want[flat[e, t - j], flat[e, t]] = 1
    np.testing.assert_array_equal(np.asarray(adj.adjacent), want)
    visited = np.zeros(cells * cells)
    visited[np.unique(flat)] = 1
    np.testing.assert_array_equal(np.asarray(adj.visited), visited)


def test_hrac_pairs_are_drawn_uniformly_from_visited_cells():
    agent = make_agent("hrac", adjacency_batch=20_000)
    cells = [3, 17, 50, 63]
    visited = jnp.zeros(agent.config.adjacency_cells**2).at[jnp.array(cells)].set(1.0)
    pairs = np.asarray(agent.sample_cell_pairs(visited, jax.random.PRNGKey(0)))
    values, counts = np.unique(pairs, return_counts=True)
    assert list(values) == cells
    np.testing.assert_allclose(counts / pairs.size, 0.25, atol=0.01)


def test_hrac_keys_repeat_no_split_of_the_same_key():
    """HRAC's adjacency pairs (and its network's init) fold ADJACENCY_SALT into a key that
    SAC (or create) also splits: the salted key must be none of the split keys. fold_in(k, 1)
    is split(k)[1] (SAC's actor-noise key), which had drawn HRAC's pairs from the same bits."""
    from hlps_jax.agents.hlps import ADJACENCY_SALT

    for seed in range(3):
        k = jax.random.PRNGKey(seed)
        salted = np.asarray(jax.random.key_data(jax.random.fold_in(k, ADJACENCY_SALT)))
        splits = [
            np.asarray(jax.random.key_data(s)) for n in (2, 3, 4) for s in jax.random.split(k, n)
        ]
        assert not any(np.array_equal(salted, s) for s in splits)
    k = jax.random.PRNGKey(0)  # the old constant did repeat one (so this check can fail)
    assert np.array_equal(jax.random.fold_in(k, 1), jax.random.split(k)[1])


def test_hrac_penalty_is_the_hinged_adjacency_distance_to_the_clipped_subgoal(rng):
    """HRAC's actor penalty ``λ·mean max(0, ‖ψ(s_xy) − ψ(clip(s_xy + a))‖ − 1.1)``, against a
    float64 NumPy forward pass of ψ; the subgoal range is set small enough to clip."""
    agent = make_agent("hrac", subgoal_range=3.0)
    coeff = agent.config.adjacency_coeff
    assert coeff > 0
    params = agent.create(jax.random.PRNGKey(0)).adjacency.params
    # Scale ψ's output layer so that about half of the distances pass the 1.1 hinge.
    params["params"]["Dense_1"]["kernel"] = params["params"]["Dense_1"]["kernel"] * 0.3
    obs = rng.uniform(-2.5, 2.5, (64, agent.state_size + agent.goal_dim)).astype(np.float32)
    action = rng.uniform(-2.0, 2.0, (64, 2)).astype(np.float32)
    got = float(agent.adjacency_penalty(params)(jnp.asarray(obs), jnp.asarray(action)))

    p = jax.tree.map(lambda x: np.asarray(x, np.float64), params["params"])

    def psi(x):
        h = np.maximum(0.0, x @ p["Dense_0"]["kernel"] + p["Dense_0"]["bias"])
        return h @ p["Dense_1"]["kernel"] + p["Dense_1"]["bias"]

    xy = obs[:, :2].astype(np.float64)
    goal = np.clip(xy + action, -3.0, 3.0)
    assert np.any(np.abs(xy + action) > 3.0)  # the clip is exercised
    dist = np.linalg.norm(psi(xy) - psi(goal), axis=-1)
    assert 0.2 < np.mean(dist > 1.1) < 0.8  # so is the hinge
    want = coeff * np.mean(np.maximum(0.0, dist - 1.1))
    np.testing.assert_allclose(got, want, rtol=1e-5)


def test_adjacency_loss_matches_numpy(rng):
    a, b = rng.normal(size=(2, 32, 5)).astype(np.float32)
    label = rng.integers(0, 2, 32)
    d = np.linalg.norm(a - b, axis=-1)
    want = np.mean(label * np.maximum(0, d - 1.0) + (1 - label) * np.maximum(0, 1.2 - d))
    np.testing.assert_allclose(objective.adjacency_loss(a, b, label), want, rtol=1e-5)


# --- LESSON / HESS objective -----------------------------------------------------------
def triplet_batch(rng, b=16, t=2, s=2):
    return {
        "states": jnp.asarray(rng.normal(size=(b, 2 * t - 1, s)), jnp.float32),
        "next": jnp.asarray(rng.normal(size=(b, 2, s)), jnp.float32),
        "done": jnp.zeros((b, t + 4 - 1)),
    }


def test_lesson_objective_is_the_slowness_loss_of_the_encoder_outputs(rng):
    agent = make_agent("lesson")
    state = agent.create(jax.random.PRNGKey(0))
    batch = triplet_batch(rng)
    f = lambda x: agent.encode(state.encoder_params, x)  # noqa: E731
    want = objective.lesson_loss(
        f(batch["states"][:, 1]), f(batch["next"][:, 0]), f(batch["next"][:, 1])
    )
    got = agent.representation_loss(state.encoder_params, state.gp, batch)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    # HESS's stability term: λ·mean ‖φ − φ_old‖² over the triplets at or below the median loss.
    old = agent.create(jax.random.PRNGKey(9)).encoder_params
    terms = np.asarray(
        objective.lesson_terms(
            f(batch["states"][:, 1]), f(batch["next"][:, 0]), f(batch["next"][:, 1])
        )
    )
    s_i = batch["states"][:, 1]
    drift = np.sum((np.asarray(f(s_i)) - np.asarray(agent.encode(old, s_i))) ** 2, -1)
    easy = terms <= np.median(terms)
    with_reg = agent.representation_loss(state.encoder_params, state.gp, batch, old, 0.1)
    np.testing.assert_allclose(with_reg - got, 0.1 * drift[easy].mean(), rtol=1e-4)


# --- HESS exploration ------------------------------------------------------------------
def test_hess_counts_the_hashed_latent_cell_of_every_new_state():
    agent = make_agent("hess")
    state = agent.create(jax.random.PRNGKey(0))
    rng = np.random.default_rng(3)
    n, length = 3, 6
    xy = rng.uniform(-3, 3, (n, length + 1, 2)).astype(np.float32)
    subgoal = rng.uniform(-3, 3, (n, length, 2)).astype(np.float32)
    z_next = rng.uniform(-3, 3, (n, length, 2)).astype(np.float32)
    seg_end = np.zeros((n, length))
    seg_end[:, -1] = 1
    items = low_items(xy, np.zeros((n, length, 2)), np.zeros((n, length)), subgoal, z_next, seg_end)
    explored = np.array([1.0, 0.0, 1.0])  # env 1's subgoal came from the policy, not HESS
    items = items.replace(explored=jnp.broadcast_to(jnp.asarray(explored)[:, None], (n, length)))
    buf = fill(items, 8)
    ex = jax.jit(agent.count_visits)(state.explore, buf, jax.random.PRNGKey(1))
    phi = np.asarray(agent.encode(state.explore.encoder_old, jnp.asarray(xy[:, -1])))
    counts = np.zeros(agent.config.hess_table)
    np.add.at(counts, np.asarray(agent.latent_cell(jnp.asarray(phi))), 1)
    np.testing.assert_array_equal(np.asarray(ex.counts), counts)
    pot = np.zeros(agent.config.hess_table)
    gap = np.linalg.norm(z_next[:, -1] - subgoal[:, -1], axis=-1)
    # Only actively chosen subgoals are scored (HESS's success_hash), each in its own cell.
    np.add.at(pot, np.asarray(agent.latent_cell(jnp.asarray(subgoal[:, -1]))), explored * gap)
    np.testing.assert_allclose(np.asarray(ex.potential_sum), pot, rtol=1e-6)
    assert float(ex.potential_n.sum()) == explored.sum()
    # Hash cells: side 3.0 in latent space, so points 3 apart on one axis differ in cell.
    c = agent.latent_cell(jnp.array([[0.1, 0.1], [2.9, 2.9], [3.1, 0.1]]))
    assert int(c[0]) == int(c[1]) != int(c[2])


def test_hess_subgoal_is_the_least_visited_candidate_within_reach():
    agent = make_agent("hess", hess_explore_start=0, hess_potential_start=10**9)
    state = agent.create(jax.random.PRNGKey(0))
    ex = state.explore
    # φ has drifted 3.5 (more than a cell) from φ_old since the counts began: the counts are
    # φ_old's (count_visits), so they must be looked up in φ_old's cells.
    drifted = jax.tree.map(lambda x: x, ex.encoder_old)
    drifted["params"]["Dense_1"]["bias"] = drifted["params"]["Dense_1"]["bias"] + 3.5
    state = state.replace(encoder_params=drifted)
    # Spread candidates apart in latent space by choosing states whose latents differ; then
    # make all but one candidate's cell heavily visited.
    cands = jnp.asarray(np.random.default_rng(4).uniform(-30, 30, (5, 2)), jnp.float32)
    cz = agent.latent(state.encoder_params, cands)
    cells = agent.latent_cell(agent.encode(ex.encoder_old, cands))
    counts = jnp.zeros(agent.config.hess_table).at[cells].set(100.0).at[cells[2]].set(0.0)
    state = state.replace(explore=ex.replace(candidates=cands, counts=counts))
    n = 64
    z = jnp.broadcast_to(cz[2], (n, 2)) + 0.01
    carry = agent.init_carry(
        state, envs.VmapAutoReset(envs.PointEnv()).reset(jax.random.split(jax.random.PRNGKey(0), n))
    )
    policy = jnp.full((n, 2), 1.5)
    a, explored = agent.explore_action(state, carry, z, policy, jax.random.PRNGKey(5), 0)
    a, explored = np.asarray(a), np.asarray(explored).astype(bool)
    # Unsuccessful so far: explore with probability σ(1) ≈ 0.73.
    assert 0.5 < explored.mean() < 0.95
    np.testing.assert_allclose(
        a[explored], np.clip(np.asarray(cz[2] - z[explored]), -3, 3), atol=1e-5
    )
    np.testing.assert_array_equal(a[~explored], 1.5)
    # Successful (rate 1): σ(1 − 20) ≈ 0: no exploration.
    carry = carry.replace(success_rate=jnp.ones(n))
    _, explored = agent.explore_action(state, carry, z, policy, jax.random.PRNGKey(5), 0)
    assert float(explored.sum()) == 0.0


def test_hess_stability_weight_and_old_encoder_refresh_follow_their_schedules():
    agent = make_agent("hess", hess_refresh_every=100, hess_stability_switch=1000)
    lo, hi = agent.config.hess_stability
    assert lo < hi
    weight = jax.jit(agent.hess_stability_weight)
    for env_steps, want in ((0, lo), (999, lo), (1000, hi), (5000, hi)):
        assert float(weight(jnp.int32(env_steps))) == np.float32(want), env_steps
    state = agent.create(jax.random.PRNGKey(0))
    new = agent.create(jax.random.PRNGKey(1)).encoder_params
    old = state.explore.encoder_old
    assert not leaves_equal(new, old)
    refresh = jax.jit(agent.refresh_old_encoder, static_argnums=3)
    # due() counts the multiples of 100 in (e, e + 4]: from 98 or 296 one; from 100 or 195 none.
    assert leaves_equal(refresh(state.explore, new, jnp.int32(98), 4).encoder_old, new)
    assert leaves_equal(refresh(state.explore, new, jnp.int32(296), 4).encoder_old, new)
    for start in (100, 195):
        assert leaves_equal(refresh(state.explore, new, jnp.int32(start), 4).encoder_old, old)


# --- every method end to end -------------------------------------------------------------
@pytest.mark.parametrize("method", [m for m in METHODS if m != "hlps"])
def test_every_hierarchical_method_trains_end_to_end(method, tmp_path):
    cfg = with_overrides(
        preset("pointmaze", method),
        {
            "seeds": 1,
            "num_envs": 4,
            "steps": 400,
            "eval_every": 400,
            "eval_episodes": 1,
            "learning_starts": 200,
            "batch_size": 16,
            "env": {"episode_length": 40},
            "hlps": {
                "encoder_batch": 8,
                "high_batch": 8,
                "high_random_steps": 200,
                "adjacency_hidden": (16,),
                "adjacency_cells": 16,
                "adjacency_origin": -8.0,
                "hess_table": 256,
                "hess_candidates": 16,
                "hess_explore_start": 0,
                "hess_potential_start": 0,
                "hess_refresh_every": 100,
                "low": {"hidden": (16, 16)},
                "high": {"hidden": (16, 16)},
            },
        },
    )
    state, rows = train.make_train(cfg)(run_dir=tmp_path / "run", log=lambda *_: None)
    last = rows[-1]
    assert last["env_steps"] == 400
    assert last["updates"] > 0 and np.isfinite(last["low_critic_loss"])
    assert np.isfinite(last["high_critic_loss"])  # NaN when no high-level update was made
    learns = method not in ("oracle", "hiro", "hrac")
    assert (last["repr_loss"] != 0.0) == learns
    if method == "hiro" or method == "hrac":
        assert 0.0 <= last["relabel_changed"] <= 1.0
    if method == "hrac":
        assert last["adjacency_loss"] > 0
        assert float(state.seeds.agent.adjacency.visited.sum()) > 1
    if method == "hess":
        assert 0.0 < last["explored"] <= 1.0
        assert float(state.seeds.agent.explore.counts.sum()) > 0
    if method in ("oracle", "hiro", "hrac"):  # x, y subgoals: z is the true position
        trace = np.load(sorted((tmp_path / "run" / "latents").glob("*.npz"))[-1])
        np.testing.assert_allclose(trace["z"], trace["xy"], atol=1e-5)


# --- x, y subgoals on image observations ----------------------------------------------------
def test_hidden_inputs_make_sac_blind_to_those_entries():
    cfg = dataclasses.replace(SMALL, hidden_inputs=(0, 1))
    ones = jnp.ones(2)
    state = sac.create(jax.random.PRNGKey(0), cfg, 5, -ones, ones)
    k = jax.random.split(jax.random.PRNGKey(1), 4)
    obs = jax.random.normal(k[0], (8, 5))
    moved = obs.at[:, :2].add(jax.random.normal(k[1], (8, 2)) * 5.0)
    np.testing.assert_array_equal(
        sac.act(state, obs, k[2], deterministic=True),
        sac.act(state, moved, k[2], deterministic=True),
    )

    # The same update from either batch; without hidden inputs the batches differ.
    def batch(o):
        return sac.Transition(o, jnp.zeros((8, 2)), jnp.ones(8), o, jnp.ones(8))

    a, _ = sac.update(state, batch(obs), k[3])
    b, _ = sac.update(state, batch(moved), k[3])
    for x, y in zip(jax.tree.leaves(a.actor_params), jax.tree.leaves(b.actor_params), strict=True):
        np.testing.assert_array_equal(x, y)
    plain = sac.create(jax.random.PRNGKey(0), SMALL, 5, -ones, ones)
    c = sac.act(plain, obs, k[2], deterministic=True)
    assert not np.allclose(c, sac.act(plain, moved, k[2], deterministic=True))

    # The actor penalty (HRAC's constraint) still gets the full observation: with x
    # negated (invisible to the networks) a dominant penalty ∝ x·a turns the actor's step.
    def penalty(o, action):
        return 100.0 * jnp.mean(o[:, 0] * action[:, 0])

    negated = obs.at[:, 0].multiply(-1.0)
    a, _ = sac.update(state, batch(obs), k[3], actor_penalty=penalty)
    b, _ = sac.update(state, batch(negated), k[3], actor_penalty=penalty)
    step_a = jax.tree.map(jnp.subtract, a.actor_params, state.actor_params)
    step_b = jax.tree.map(jnp.subtract, b.actor_params, state.actor_params)
    # the output column of the mean of action 0
    mean0 = lambda p: np.asarray(p["params"]["MLP_0"]["Dense_2"]["kernel"][:, 0])  # noqa: E731
    assert np.mean(np.sign(mean0(step_a)) != np.sign(mean0(step_b))) > 0.5


def test_xy_methods_on_image_tasks_reveal_xy_to_the_agent_only():
    cfg = with_overrides(preset("antmaze", "oracle"), {"env": {"image": True}})
    cfg.validate()
    env = train.make_env(cfg)
    assert isinstance(env, envs.RevealXY) and env.image
    agent = train.make_agent(cfg, env)
    assert agent.config.low.hidden_inputs == (0, 1) == agent.config.high.hidden_inputs
    # Latent-subgoal methods keep the plain image env and see no hidden inputs.
    lat = with_overrides(preset("antmaze", "hlps"), {"env": {"image": True}})
    assert not isinstance(train.make_env(lat), envs.RevealXY)
    assert train.make_agent(lat, train.make_env(lat)).config.low.hidden_inputs == ()

    inner = env.env
    state = jax.jit(env.reset)(jax.random.PRNGKey(3))
    plain = jax.jit(inner.reset)(jax.random.PRNGKey(3))
    after = jax.jit(env.step)(state, jnp.full(env.action_size, 0.5))
    # The image env's own observation of the stepped state (one physics program, not two).
    ps = after.pipeline_state
    after_plain = after.replace(obs=jax.jit(inner._obs)(ps.qpos, ps.qvel, after.info["goal"]))
    for s, p in ((state, plain), (after, after_plain)):
        xy = np.asarray(s.pipeline_state.qpos[:2])
        assert np.abs(xy).max() > 0.0
        np.testing.assert_array_equal(np.asarray(s.obs[:2]), xy)  # revealed
        np.testing.assert_array_equal(np.asarray(p.obs[:2]), 0.0)  # image: zeroed
        np.testing.assert_array_equal(np.asarray(s.obs[2:]), np.asarray(p.obs[2:]))
    evaluation = jax.jit(env.reset_eval)(jax.random.PRNGKey(4))
    np.testing.assert_array_equal(evaluation.obs[:2], evaluation.pipeline_state.qpos[:2])


def test_xy_agent_with_hidden_inputs_sets_subgoals_from_the_true_position():
    hidden = dataclasses.replace(SMALL, hidden_inputs=(0, 1))
    agent = make_agent("oracle", low=hidden, high=hidden)
    state = agent.create(jax.random.PRNGKey(0))
    n = 3
    obs = jnp.concatenate([jnp.zeros((n, agent.state_size)), jnp.ones((n, 2))], -1)
    shift = jnp.array([[0.5, -0.25], [1.0, 0.0], [-0.5, 0.75]])
    moved = obs.at[:, :2].add(shift)

    def act(o):
        env_state = envs.PointEnv(episode_length=20).reset(jax.random.PRNGKey(0))
        env_state = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), env_state)
        env_state = env_state.replace(obs=o)
        carry = agent.init_carry(state, env_state)
        return agent.act(state, carry, env_state, jax.random.PRNGKey(1), 0, deterministic=True)

    (_, c0), (_, c1) = act(obs), act(moved)
    np.testing.assert_array_equal(c0.high_action, c1.high_action)  # the policy is blind to x, y
    np.testing.assert_allclose(c1.subgoal - c0.subgoal, shift, atol=1e-6)  # g = clip(x, y + a)
    # Mid-segment, with g held, the low level must still locate g although its x, y inputs are
    # zeroed: it sees g − s_xy (HIRO's and HRAC's controller input), not the absolute g.
    env_state = envs.PointEnv(episode_length=20).reset(jax.random.PRNGKey(0))
    env_state = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), env_state)
    held = c0.replace(seg_step=jnp.ones(n, c0.seg_step.dtype))
    a0, _ = agent.act(state, held, env_state.replace(obs=obs), jax.random.PRNGKey(1), 0, True)
    a1, _ = agent.act(state, held, env_state.replace(obs=moved), jax.random.PRNGKey(1), 0, True)
    assert np.abs(np.asarray(a1 - a0)).max() > 1e-4
    s_xy = jnp.asarray([[1.0, 2.0]])
    np.testing.assert_allclose(
        agent.low_input(s_xy, jnp.asarray([[4.0, 0.0]]))[:, 2:], [[3.0, -2.0]]
    )
    latent_agent = make_agent("hlps")
    np.testing.assert_allclose(
        latent_agent.low_input(s_xy, jnp.asarray([[4.0, 0.0]]))[:, 2:], [[4.0, 0.0]]
    )
