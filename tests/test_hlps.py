"""hlps_jax.agents.hlps: segments and subgoals, the high-level transitions, the intrinsic reward
against a float64 NumPy recomputation, the online Kalman latents, the update schedule, and a
two-seed run of the trainer end to end with resume."""

import csv

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from hlps_jax import kalman, replay, sac, train
from hlps_jax.agents.hlps import HLPSAgent, HLPSConfig, due
from hlps_jax.config import preset, with_overrides
from hlps_jax.sac import SACConfig

N, STEPS, EPISODE, K, T = 4, 60, 25, 10, 3
SMALL = SACConfig(hidden=(16, 16), reward_scale=0.1)


def small_config(**kw):
    return HLPSConfig(
        k=K,
        gp_every=6,
        window=T,
        encoder_hidden=(8,),
        gp_lengthscale=1.0,
        high_action_range=2.0,
        high_random_steps=0,
        high_buffer_size=400,
        high_batch=16,
        high=SACConfig(hidden=(16, 16), reward_scale=0.1, learn_alpha=False, init_alpha=0.2),
        low=SMALL,
        **kw,
    )


def matern(d, amp, ell):
    r = np.sqrt(3.0) * d / ell
    return amp * (1 + r) * np.exp(-r)


def posterior_last(x, f, amp, ell, noise):
    """float64 batch posterior mean at the last of the states ``x [n, S]``."""
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    c = matern(d, amp, ell)
    return (c @ np.linalg.solve(c + noise * np.eye(len(x)), f))[-1]


@pytest.fixture(scope="session")
def agent_rollout():
    """A point env (25-step episodes, success radius 1) driven by an HLPS agent for 60 steps
    of 4 envs through the real auto-reset, recording what the agent saw and did."""
    env = envs.PointEnv(episode_length=EPISODE, success_radius=1.0)
    agent = HLPSAgent.for_env(small_config(), env, batch_size=32, random_steps=0)
    wrapped = envs.VmapAutoReset(env)

    def run(key):
        k_agent, k_env, k_run = jax.random.split(key, 3)
        state = agent.create(k_agent)
        env_state = wrapped.reset(jax.random.split(k_env, N))
        carry = agent.init_carry(state, env_state)
        _, example, _ = agent.observe(state, carry, env_state, jnp.zeros((N, 2)), env_state)
        buffers = agent.init_buffer(example, 100)

        def body(c, k):
            env_state, carry, buffers = c
            before = carry
            action, carry = agent.act(state, carry, env_state, k, jnp.int32(10**6))
            nxt = wrapped.step(env_state, action)
            carry, item, info = agent.observe(state, carry, env_state, action, nxt)
            record = {
                **info,
                "z_next": item[0].z_next,
                "seg_step": before.seg_step,
                "z": before.kalman.z_mean,
                "state": agent.state_of(env_state.obs),
                "subgoal": item[0].subgoal,
                "high_action": carry.high_action,
                "reward": nxt.reward,
                "success": nxt.metrics["success"],
                "done": nxt.done,
                "final_obs": nxt.info["final_obs"],
                "obs": env_state.obs,
            }
            return (nxt, carry, agent.store(buffers, item)), record

        (_, _, buffers), rec = jax.lax.scan(
            body, (env_state, carry, buffers), jax.random.split(k_run, STEPS)
        )
        return state, buffers, rec

    state, buffers, rec = jax.jit(run)(jax.random.PRNGKey(3))
    return {
        "agent": agent,
        "state": state,
        "buffers": buffers,
        "rec": jax.tree.map(np.asarray, rec),
    }


def test_subgoal_is_held_exactly_k_steps_and_relabelled_at_segment_starts(agent_rollout):
    rec, cfg = agent_rollout["rec"], agent_rollout["agent"].config
    t_in_episode = np.arange(STEPS) % EPISODE
    expected_seg_step = t_in_episode % K  # segments of 10, 10 and 5 (cut by the episode end)
    assert np.array_equal(rec["seg_step"], np.repeat(expected_seg_step[:, None], N, 1))
    for t in range(STEPS):
        if expected_seg_step[t] == 0:  # a new subgoal: clip(z_t + a)
            want = np.clip(
                rec["z"][t] + rec["high_action"][t], -cfg.subgoal_range, cfg.subgoal_range
            )
            np.testing.assert_allclose(rec["subgoal"][t], want, rtol=1e-6, atol=1e-6)
            if t > 0:
                assert np.all(np.abs(rec["subgoal"][t] - rec["subgoal"][t - 1]) > 0)
        else:  # held
            assert np.array_equal(rec["subgoal"][t], rec["subgoal"][t - 1])
    assert np.all(np.abs(rec["high_action"]) <= cfg.high_action_range)


def test_high_level_transitions_sum_the_segment_rewards(agent_rollout):
    rec, high = agent_rollout["rec"], agent_rollout["buffers"].high
    ends = [t for t in range(STEPS) if (t % EPISODE) % K == K - 1 or t % EPISODE == EPISODE - 1]
    assert ends == [9, 19, 24, 34, 44, 49, 59]
    assert int(high.size) == len(ends)
    starts = [0] + [e + 1 for e in ends[:-1]]
    assert sum(rec["success"].ravel()) > 0  # the check below exercises the cut at success
    for j, (s, e) in enumerate(zip(starts, ends, strict=True)):
        r, succ = rec["reward"][s : e + 1], rec["success"][s : e + 1]
        before = np.concatenate([np.zeros((1, N)), np.maximum.accumulate(succ, 0)[:-1]])
        # official semantics: env rewards summed until the first success in the segment
        np.testing.assert_allclose(high.data.reward[:, j], np.sum(r * (1 - before), 0), rtol=1e-5)
        np.testing.assert_array_equal(high.data.discount[:, j], 1.0 - succ.max(0))
        np.testing.assert_array_equal(high.data.obs[:, j], rec["obs"][s])
        np.testing.assert_array_equal(high.data.next_obs[:, j], rec["final_obs"][e])
        np.testing.assert_array_equal(high.data.action[:, j], rec["high_action"][s])
    no_success = rec["success"][starts[0] : ends[0] + 1].max(0) == 0
    np.testing.assert_allclose(
        high.data.reward[no_success, 0], rec["reward"][: ends[0] + 1, no_success].sum(0), rtol=1e-5
    )


def test_logged_subgoal_distance_is_taken_at_segment_ends_only(agent_rollout):
    rec = agent_rollout["rec"]
    t = np.arange(STEPS) % EPISODE
    seg_end = np.repeat(((t % K == K - 1) | (t == EPISODE - 1))[:, None], N, 1)
    np.testing.assert_array_equal(rec["segments"], seg_end)
    gap = np.linalg.norm(rec["z_next"].astype(np.float64) - rec["subgoal"], axis=-1)
    assert gap[seg_end].min() > 1e-3 and gap[~seg_end].min() > 1e-3
    np.testing.assert_allclose(rec["subgoal_distance_sum"], gap * seg_end, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(rec["explored_sum"], 0.0)  # HLPS never explores by count


def test_success_rate_is_a_running_mean_of_the_ended_episodes_success(agent_rollout):
    """HESS's exploration probability reads this rate (every method carries it): an ended
    episode moves it 1/50 of the way to its success (reached at any step, the last one
    included); a running episode leaves it."""
    agent, state = agent_rollout["agent"], agent_rollout["state"]
    wrapped = envs.VmapAutoReset(envs.PointEnv(episode_length=EPISODE, success_radius=1.0))
    env_state = wrapped.reset(jax.random.split(jax.random.PRNGKey(0), N))
    nxt = wrapped.step(env_state, jnp.zeros((N, 2)))
    nxt = nxt.replace(
        done=jnp.array([1.0, 1.0, 0.0, 0.0]),
        metrics={**nxt.metrics, "success": jnp.array([1.0, 0.0, 1.0, 0.0])},
    )
    carry = agent.init_carry(state, env_state)
    carry = carry.replace(
        success_rate=jnp.array([0.5, 0.5, 0.2, 0.2]),
        episode_success=jnp.array([0.0, 0.0, 0.0, 1.0]),
    )
    carry, _, _ = jax.jit(agent.observe)(state, carry, env_state, jnp.zeros((N, 2)), nxt)
    np.testing.assert_allclose(carry.success_rate, [0.51, 0.49, 0.2, 0.2], rtol=1e-6)
    np.testing.assert_array_equal(carry.episode_success, [0.0, 0.0, 1.0, 1.0])


def test_intrinsic_reward_is_the_window_latent_distance_to_the_subgoal(agent_rollout):
    agent, state, low = agent_rollout["agent"], agent_rollout["state"], agent_rollout["buffers"].low
    key, b = jax.random.PRNGKey(11), 64
    batch = jax.device_get(agent.low_batch(state, low, key, b))
    env, start = jax.device_get(replay.sample_indices(low, key, b, window=T))
    data = jax.tree.map(np.asarray, low.data)
    amp, ell, noise = (float(v) for v in state.gp.positive())
    oldest = int(low.head) - int(low.size)
    crossed = 0
    for i in range(b):
        cols = (oldest + start[i] + np.arange(T)) % low.capacity
        e = env[i]
        states, done = data.state[e, cols], data.done[e, cols]
        target = data.next_state[e, cols[-1]]
        window = [target]
        for m in range(T - 1, 0, -1):  # states[m], walking back while in the same episode
            if done[m : T - 1].any():
                break
            window.insert(0, states[m])
        crossed += len(window) < T
        x = np.stack(window).astype(np.float64)
        f = np.asarray(agent.encode(state.encoder_params, jnp.asarray(x, jnp.float32)), np.float64)
        z = posterior_last(x, f, amp, ell, noise)
        g = data.subgoal[e, cols[-1]]
        np.testing.assert_allclose(batch.reward[i], -np.linalg.norm(z - g), rtol=2e-4, atol=2e-5)
        np.testing.assert_array_equal(batch.obs[i], np.concatenate([states[-1], g]))
        np.testing.assert_array_equal(batch.next_obs[i], np.concatenate([target, g]))
    assert crossed > 0  # some windows were cut at an episode start


def test_relative_low_goal_enters_as_the_subgoal_minus_the_current_latent(agent_rollout):
    """``relative_low_goal``: a sampled transition's inputs hold g − z(s_t) and g − z(s_{t+1}),
    each z the float64 window posterior under the current φ (predecessors within the
    episode), while the reward, the action and the state part stay the absolute-goal batch's.
    Acting, the input is g − the Kalman latent: at a segment start, the high-level action."""
    state, low = agent_rollout["state"], agent_rollout["buffers"].low
    base = agent_rollout["agent"]
    env_ = envs.PointEnv(episode_length=EPISODE, success_radius=1.0)
    agent = HLPSAgent.for_env(
        small_config(relative_low_goal=True), env_, batch_size=32, random_steps=0
    )
    key, b = jax.random.PRNGKey(11), 64
    batch = jax.device_get(agent.low_batch(state, low, key, b))
    plain = jax.device_get(base.low_batch(state, low, key, b))
    np.testing.assert_array_equal(batch.reward, plain.reward)
    np.testing.assert_array_equal(batch.action, plain.action)
    np.testing.assert_array_equal(batch.obs[:, :-2], plain.obs[:, :-2])
    np.testing.assert_array_equal(batch.next_obs[:, :-2], plain.next_obs[:, :-2])
    env, start = jax.device_get(replay.sample_indices(low, key, b, window=T))
    data = jax.tree.map(np.asarray, low.data)
    amp, ell, noise = (float(v) for v in state.gp.positive())
    oldest = int(low.head) - int(low.size)

    def window_z(window):
        x = np.stack(window).astype(np.float64)
        f = np.asarray(agent.encode(state.encoder_params, jnp.asarray(x, jnp.float32)))
        return posterior_last(x, f.astype(np.float64), amp, ell, noise)

    cut = 0
    for i in range(b):
        cols = (oldest + start[i] + np.arange(T)) % low.capacity
        e = env[i]
        states, done = data.state[e, cols], data.done[e, cols]
        now, nxt = [states[-1]], [data.next_state[e, cols[-1]]]
        for m in range(T - 2, -1, -1):  # s_t's window: states[m] while in s_t's episode
            if done[m : T - 1].any():
                break
            now.insert(0, states[m])
        for m in range(T - 1, 0, -1):  # s_{t+1}'s window
            if done[m : T - 1].any():
                break
            nxt.insert(0, states[m])
        cut += len(now) < T
        g = data.subgoal[e, cols[-1]]
        np.testing.assert_array_equal(plain.obs[i, -2:], g)
        np.testing.assert_allclose(batch.obs[i, -2:], g - window_z(now), rtol=2e-4, atol=5e-5)
        np.testing.assert_allclose(batch.next_obs[i, -2:], g - window_z(nxt), rtol=2e-4, atol=5e-5)
    assert cut > 0  # some of s_t's windows were cut at an episode start
    # the inputs moved (z = 0 only at an episode's first state: zero state, zero biases)
    assert np.median(np.abs(batch.obs[:, -2:] - plain.obs[:, -2:]).max(-1)) > 1e-2

    wrapped = envs.VmapAutoReset(env_)
    env_state = wrapped.reset(jax.random.split(jax.random.PRNGKey(5), N))
    carry = agent.init_carry(state, env_state)
    k = jax.random.PRNGKey(6)
    action, carry = agent.act(state, carry, env_state, k, jnp.int32(10**6), deterministic=True)
    s = agent.state_of(env_state.obs)
    want = sac.act(state.low, jnp.concatenate([s, carry.high_action], -1), k, deterministic=True)
    np.testing.assert_allclose(action, want, rtol=1e-5, atol=1e-6)
    absolute, _ = base.act(
        state, base.init_carry(state, env_state), env_state, k, jnp.int32(10**6), deterministic=True
    )
    assert np.abs(np.asarray(absolute) - np.asarray(action)).max() > 1e-4


def test_rebased_subgoal_is_the_stored_action_on_the_current_window_latent(agent_rollout):
    """``rebase_subgoals``: the low level's g is rebuilt at sample time as clip(z(s_seg) + a):
    z(s_seg) the float64 window posterior of the segment's first state (its predecessors
    within the episode) under the current φ, a the stored high-level action; the reward
    compares z(s_{t+1}) with that g. Recomputed from the raw buffer and the recorded segment
    steps, for the φ of collection time and for a moved φ, with a clip that binds."""
    state, low, rec = agent_rollout["state"], agent_rollout["buffers"].low, agent_rollout["rec"]
    env_ = envs.PointEnv(episode_length=EPISODE, success_radius=1.0)
    r = 1.0  # small enough that some rebased subgoals are clipped
    agent = HLPSAgent.for_env(
        small_config(rebase_subgoals=True, subgoal_range=r), env_, batch_size=32, random_steps=0
    )
    data = jax.tree.map(np.asarray, low.data)
    assert int(low.size) == STEPS and int(low.head) == STEPS  # not wrapped: column = step
    np.testing.assert_array_equal(data.seg_offset[:, :STEPS], rec["seg_step"].T)
    np.testing.assert_array_equal(
        data.high_action[:, :STEPS], rec["high_action"].transpose(1, 0, 2)
    )
    key, b, span = jax.random.PRNGKey(12), 64, T + K - 1
    env, start = jax.device_get(replay.sample_indices(low, key, b, window=span))
    amp, ell, noise = (float(v) for v in state.gp.positive())
    moved_params = jax.tree.map(lambda p: 1.5 * p + 0.1, state.encoder_params)

    def window_z(params, e, stop, prefix_cols, target):
        """Posterior at ``target`` over the prefix states kept: walking back, a state stays
        while no step from it to ``stop`` (exclusive) ended an episode."""
        window = [target]
        for c in prefix_cols[::-1]:
            if data.done[e, c:stop].any():
                break
            window.insert(0, data.state[e, c])
        x = np.stack(window).astype(np.float64)
        f = np.asarray(agent.encode(params, jnp.asarray(x, jnp.float32)), np.float64)
        return posterior_last(x, f, amp, ell, noise), len(window)

    cut, clipped, free, moved = 0, 0, 0, []
    for params in (state.encoder_params, moved_params):
        batch = jax.device_get(agent.low_batch(state.replace(encoder_params=params), low, key, b))
        goals = []
        for i in range(b):
            e, col = env[i], start[i] + span - 1
            first = col - data.seg_offset[e, col]
            assert first >= T - 1 and first > col - K
            assert not data.done[e, first:col].any()  # a segment never spans an episode end
            prefix = np.arange(first - T + 1, first)
            z_first, n = window_z(params, e, first, prefix, data.state[e, first])
            cut += n < T
            g = np.clip(z_first + data.high_action[e, col], -r, r)
            clipped += np.sum(np.abs(g) == r)
            free += np.sum(np.abs(g) < r)
            prefix = np.arange(col - T + 2, col + 1)
            z_next, _ = window_z(params, e, col, prefix, data.next_state[e, col])
            np.testing.assert_allclose(batch.obs[i, -2:], g, rtol=2e-4, atol=2e-5)
            np.testing.assert_allclose(batch.next_obs[i, -2:], g, rtol=2e-4, atol=2e-5)
            np.testing.assert_array_equal(batch.obs[i, :-2], data.state[e, col])
            np.testing.assert_allclose(
                batch.reward[i], -np.linalg.norm(z_next - g), rtol=2e-4, atol=2e-5
            )
            goals.append(g)
        moved.append(np.stack(goals))
    assert cut > 0  # some segments started an episode, so their window was cut
    assert clipped > 0 and free > 0
    assert np.abs(moved[1] - moved[0]).max() > 0.1  # a moved φ moves the rebased subgoals


def test_representation_loss_matches_a_float64_recomputation_of_its_windows(agent_rollout):
    """Eq. objective on triplets (s_i, s_i+1, s_i+k): each z is the posterior over the window
    of T states ending at that state within its episode; triplets crossing an episode end
    weigh 0; the logged scale is the mean ‖z_i − z_i+k‖ of the valid ones. Recomputed from
    the raw buffer in NumPy."""
    agent, state, low = agent_rollout["agent"], agent_rollout["state"], agent_rollout["buffers"].low
    key, b = jax.random.PRNGKey(21), 48
    loss, scale = (
        float(v)
        for v in agent.representation_loss_and_scale(
            state.encoder_params, state.gp, agent.triplets(low, key, b)
        )
    )
    w = agent.config.triplet_window
    env, start = jax.device_get(replay.sample_indices(low, key, b, window=w))
    data = jax.tree.map(np.asarray, low.data)
    amp, ell, noise = (float(v) for v in state.gp.positive())
    oldest = int(low.head) - int(low.size)

    def enc(x):
        out = agent.encode(state.encoder_params, jnp.asarray(np.asarray(x), jnp.float32))
        return np.asarray(out, np.float64)

    def latent(e, cols, j):
        """z and f at the state of local step j, over the T states ending at it within its
        episode (state of step m joins unless an episode ended in steps m .. j-1)."""
        done = data.done[e, cols]
        window = [data.state[e, cols[j]]]
        for m in range(j - 1, max(j - T, -1), -1):
            if done[m:j].any():
                break
            window.insert(0, data.state[e, cols[m]])
        x = np.stack(window).astype(np.float64)
        f = enc(x)
        return posterior_last(x, f, amp, ell, noise), f[-1]

    terms, weights, crossed, far = [], [], 0, []
    for i in range(b):
        cols = (oldest + start[i] + np.arange(w)) % low.capacity
        e = env[i]
        done = data.done[e, cols]
        # local index of s_i is T-1; s_i+1 = next_state of step T-1; s_i+k = next_state of w-1
        z0, f0 = latent(e, cols, T - 1)
        seq_next1 = np.concatenate([data.state[e, cols[:T]], data.next_state[e, cols[T - 1]][None]])
        z1, f1 = latent_next(enc, seq_next1, done[:T], amp, ell, noise)
        seq_nextk = np.concatenate(
            [data.state[e, cols[w - T + 1 :]], data.next_state[e, cols[-1]][None]]
        )
        zk, fk = latent_next(enc, seq_nextk, done[w - T + 1 :], amp, ell, noise)
        valid = 0.0 if done[T - 1 : w - 1].any() else 1.0
        crossed += valid == 0.0
        ratio = (np.linalg.norm(f0 - f1) + 1e-6) / (np.linalg.norm(f0 - fk) + 1e-6)
        margin = np.linalg.norm(z0 - z1) - np.linalg.norm(z0 - zk)
        terms.append(ratio * np.logaddexp(0.0, margin))
        weights.append(valid)
        far.append(np.linalg.norm(z0 - zk))
    want = np.dot(terms, weights) / max(sum(weights), 1.0)
    assert 0 < crossed < b  # some triplets cross an episode end, most do not
    np.testing.assert_allclose(loss, want, rtol=2e-4)
    # the logged scale (latent_k_distance): mean k-step distance over the valid triplets
    np.testing.assert_allclose(scale, np.dot(far, weights) / sum(weights), rtol=2e-4)


def latent_next(enc, seq, done, amp, ell, noise):
    """z and f at ``seq[-1]``, the next_state of the step whose state is ``seq[-2]``: the window
    walks back over ``seq[-2], seq[-3], ...`` while no episode ended between them and it
    (``done`` of each step but the last is a split)."""
    window = [seq[-1], seq[-2]][:T]
    n = len(seq) - 1  # steps; seq[m] is the state of step m
    for m in range(n - 2, n - T, -1):
        if m < 0 or done[m : n - 1].any():
            break
        window.append(seq[m])
    x = np.stack(window[::-1]).astype(np.float64)
    f = enc(x)
    return posterior_last(x, f, amp, ell, noise), f[-1]


def test_rollout_latents_are_the_kalman_filter_of_each_episode(agent_rollout):
    agent, state, rec = agent_rollout["agent"], agent_rollout["state"], agent_rollout["rec"]
    amp, ell, noise = state.gp.positive()
    for first in (0, EPISODE):
        s = rec["state"][first : first + EPISODE]  # [T, N, S]
        deltas = np.linalg.norm(np.diff(s, axis=0), axis=-1)
        deltas = np.concatenate([np.zeros((1, N)), deltas]).T  # [N, T]
        f = agent.encode(state.encoder_params, jnp.asarray(s.transpose(1, 0, 2)))
        mean, _ = kalman.filter(deltas, f, amp, ell, noise)
        np.testing.assert_allclose(
            rec["z"][first : first + EPISODE], np.asarray(mean).transpose(1, 0, 2), atol=2e-5
        )


@pytest.mark.parametrize("lengthscale", [0.5, 10.0, 5000.0])
def test_window_latent_leaves_out_states_before_an_episode_end(lengthscale):
    """Eq. batch over a stored state's window: prefix states on the far side of an episode
    end (and all older ones) are left out, whatever the GP's lengthscale: the latent equals a
    float64 posterior over the kept states alone. (Masked states were once moved a fixed 1e4
    apart, which left them correlated at ℓ = 5000: k = 0.14 γ².)"""
    from hlps_jax.gp import GPParams

    agent = HLPSAgent(small_config(), state_size=3, goal_dim=2, action_size=2)
    state = agent.create(jax.random.PRNGKey(1))
    gp = GPParams.create(2.0, lengthscale, 0.01)
    rng = np.random.default_rng(4)
    x = rng.normal(scale=3.0, size=(3, T, 3)).astype(np.float32)  # 3 windows of T states
    flags = np.array([[0, 0], [1, 0], [0, 1]], np.float32)  # kept: all, last 2, target only
    z, _ = agent.window_latent(
        state.encoder_params, gp, jnp.asarray(x[:, :-1]), jnp.asarray(flags), jnp.asarray(x[:, -1])
    )
    amp, ell, noise = (float(v) for v in gp.positive())
    for w, kept in enumerate((3, 2, 1)):
        xs = x[w, -kept:].astype(np.float64)
        f = np.asarray(agent.encode(state.encoder_params, jnp.asarray(x[w, -kept:])), np.float64)
        np.testing.assert_allclose(
            z[w], posterior_last(xs, f, amp, ell, noise), rtol=1e-4, atol=1e-5
        )


def test_online_latent_equals_the_batch_posterior_of_the_prefix_in_1d():
    agent = HLPSAgent(small_config(), state_size=1, goal_dim=1, action_size=1)
    state = agent.create(jax.random.PRNGKey(0))
    x = np.cumsum(np.random.default_rng(0).uniform(0.05, 1.5, 12))[:, None]  # ordered 1-D
    amp, ell, noise = (float(v) for v in state.gp.positive())
    f = np.asarray(agent.encode(state.encoder_params, jnp.asarray(x, jnp.float32)), np.float64)
    belief = agent.kalman_start(state, jnp.asarray(x[:1], jnp.float32))
    for t in range(len(x)):
        if t:
            belief = agent.kalman_step(
                state,
                belief,
                jnp.asarray(x[t - 1 : t], jnp.float32),
                jnp.asarray(x[t : t + 1], jnp.float32),
            )
        want = posterior_last(x[: t + 1], f[: t + 1], amp, ell, noise)
        np.testing.assert_allclose(np.asarray(belief.z_mean)[0], want, rtol=1e-4, atol=1e-5)


def test_gp_changes_only_when_a_multiple_of_m_env_steps_is_crossed(agent_rollout):
    agent, state, buffers = agent_rollout["agent"], agent_rollout["state"], agent_rollout["buffers"]
    update = jax.jit(lambda s, e: agent.update(s, buffers, jax.random.PRNGKey(5), 2, e))
    m, k = agent.config.gp_every, agent.config.k
    seen = []
    for e in (0, 4, 8, 12, 16, 20, 36):
        new, metrics = update(state, jnp.int32(e))
        n_gp, n_high = int(due(e, N, m)), int(due(e, N, k))
        seen.append(n_gp)
        assert int(new.gp_steps) == n_gp
        moved = not all(
            np.array_equal(a, b)
            for a, b in zip(jax.tree.leaves(new.gp), jax.tree.leaves(state.gp), strict=True)
        )
        assert moved == (n_gp > 0), e
        assert float(metrics["high_updates"]) == n_high
        assert int(new.high.steps) == n_high and int(new.low.steps) == 2
        assert not np.array_equal(  # the encoder learns every step
            jax.tree.leaves(new.encoder_params)[0], jax.tree.leaves(state.encoder_params)[0]
        )
    assert seen == [0, 1, 1, 0, 1, 1, 0]  # ⌊(e+4)/6⌋ − ⌊e/6⌋ for e = 0, 4, 8, 12, 16, 20, 36


class CountingPointMaze(envs.PointMazeEnv):
    def __init__(self, **kw):
        super().__init__(**kw)
        self.step_traces = 0

    def step(self, state, action):
        self.step_traces += 1
        return super().step(state, action)


def tiny_config(**kw):
    cfg = preset("pointmaze", "hlps")
    return with_overrides(
        cfg,
        {
            "seeds": 2,
            "num_envs": 4,
            "steps": 800,
            "eval_every": 400,
            "eval_episodes": 2,
            "learning_starts": 200,
            "batch_size": 32,
            "env": {"episode_length": 50},
            "hlps": {
                "encoder_batch": 16,
                "high_batch": 16,
                "high_random_steps": 400,
                "low": {"hidden": (16, 16)},
                "high": {"hidden": (16, 16), "learn_alpha": False},  # the official fixed α
            },
            **kw,
        },
    )


@pytest.fixture(scope="session")
def hlps_run(tmp_path_factory):
    cfg = tiny_config()
    env = CountingPointMaze(**cfg.env.options("pointmaze"))
    fn = train.make_train(cfg, env)
    run_dir = tmp_path_factory.mktemp("hlps") / "run"
    state, rows = fn(run_dir=run_dir, log=lambda *_: None)
    return {"cfg": cfg, "env": env, "train": fn, "state": state, "rows": rows, "dir": run_dir}


def test_two_seed_run_logs_hlps_metrics_and_latents(hlps_run):
    rows, run_dir = hlps_run["rows"], hlps_run["dir"]
    assert hlps_run["env"].step_traces == 2  # one interval program, one evaluation program
    assert [(r["env_steps"], r["seed"]) for r in rows] == [(400, 0), (400, 1), (800, 0), (800, 1)]
    for r in rows:
        for key in (
            "low_critic_loss",
            "high_critic_loss",
            "repr_loss",
            "gp_lengthscale",
            "subgoal_distance",
            "high_alpha",
            "latent_k_distance",
            "subgoal_drift",
        ):
            assert np.isfinite(r[key]), (key, r)
        assert r["latent_k_distance"] > 0
        assert r["subgoal_drift"] > 0  # the stored Kalman-based g is not the window-based one
        assert r["high_alpha"] == pytest.approx(0.2)
    with open(run_dir / "metrics.csv") as f:
        header = next(csv.reader(f))
    assert "repr_loss" in header and "gp_noise" in header and "critic_loss" not in header
    files = sorted(p.name for p in (run_dir / "latents").iterdir())
    assert files == [f"step{s:09d}_seed{i}.npz" for s in (400, 800) for i in (0, 1)]
    z = np.load(run_dir / "latents" / files[-1])
    assert (
        z["z"].shape == (50, 4, 2)
        and z["subgoal"].shape == (50, 4, 2)
        and z["xy"].shape == (50, 4, 2)
    )
    state = hlps_run["state"]
    # updates start with the training step that reaches learning_starts (env step 196 → 200)
    assert int(state.seeds.agent.gp_steps[0]) == 800 // 20 - 196 // 20
    w = jax.tree.leaves(state.seeds.agent.encoder_params)[0]
    assert not np.allclose(w[0], w[1])  # independent seeds
    # every segment ends in all envs at once: one high-level column per k steps
    np.testing.assert_array_equal(state.seeds.buffer.high.size, [200 // hlps_run["cfg"].hlps.k] * 2)


def test_hlps_resume_is_bit_identical(hlps_run, tmp_path):
    fn, quiet = hlps_run["train"], (lambda *_: None)
    fn(run_dir=tmp_path / "a", steps=400, log=quiet)
    resumed, _ = fn(run_dir=tmp_path / "a", steps=800, log=quiet)
    la, lb = jax.tree.leaves(resumed), jax.tree.leaves(hlps_run["state"])
    assert all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(la, lb, strict=True))
    assert hlps_run["env"].step_traces == 2


def test_hlps_eval_group_writes_the_same_rows_and_latents(hlps_run, tmp_path):
    """eval_group 2 through HLPS's evaluation (its traces, the latents files): the batched
    program's rows and latents are the one-at-a-time run's. (A checkpoint every interval
    evaluates each before its save, so each call here holds one real copy and one pad.)"""
    fn, run_dir = hlps_run["train"], tmp_path / "g"
    _, rows = fn(run_dir=run_dir, log=lambda *_: None, eval_group=2)
    for a, b in zip(rows, hlps_run["rows"], strict=True):
        for k in a:
            if k not in ("wall_s", "env_steps_per_s"):
                assert a[k] == b[k] or (np.isnan(a[k]) and np.isnan(b[k])), (k, a, b)
    files = sorted(p.name for p in (run_dir / "latents").iterdir())
    assert files == sorted(p.name for p in (hlps_run["dir"] / "latents").iterdir())
    for name in files:
        mine, theirs = (
            np.load(run_dir / "latents" / name),
            np.load(hlps_run["dir"] / "latents" / name),
        )
        assert set(mine.files) == set(theirs.files)
        for k in mine.files:
            np.testing.assert_array_equal(mine[k], theirs[k])


def test_config_rejects_windows_longer_than_the_warm_up():
    with pytest.raises(ValueError, match="learning_starts 10 is shorter than one HLPS triplet"):
        tiny_config(learning_starts=10).validate()
    with pytest.raises(ValueError, match="hlps.k must be >= 1"):
        with_overrides(tiny_config(), {"hlps": {"k": 0}}).validate()
    with pytest.raises(ValueError, match="hlps.far_cap must be >= 0, got -1"):
        with_overrides(tiny_config(), {"hlps": {"far_cap": -1.0}}).validate()
    with pytest.raises(ValueError, match=r"hlps.drift_samples must be >= 0 \(0: no subgoal_drift"):
        with_overrides(tiny_config(), {"hlps": {"drift_samples": -1}}).validate()
    off = HLPSAgent(
        HLPSConfig(drift_samples=0), state_size=1, goal_dim=1, action_size=1
    ).LOG_COLUMNS
    assert "latent_k_distance" in off and "subgoal_drift" not in off
    with pytest.raises(ValueError, match="hlps.rebase_subgoals needs a learned subgoal space"):
        with_overrides(
            tiny_config(), {"hlps": {"rebase_subgoals": True, "relabel_latents": False}}
        ).validate()
    for bad in ({"subgoal_space": "xy"}, {"relabel_latents": False}, {"correction": "hiro"}):
        with pytest.raises(ValueError, match="hlps.relative_low_goal needs a learned subgoal"):
            with_overrides(tiny_config(), {"hlps": {"relative_low_goal": True, **bad}}).validate()
    with pytest.raises(ValueError, match="hlps.k 60 is not shorter than the episode .50 steps"):
        train.Programs(with_overrides(tiny_config(learning_starts=400), {"hlps": {"k": 60}}))


def test_init_from_transfers_encoder_gp_and_low_level_only(hlps_run):
    from hlps_jax.checkpoint import latest_step

    # pointmaze → point: the same robot (a 2-d point) on another task, like Fall → Push
    cfg = with_overrides(
        tiny_config(), {"task": "point", "seeds": 3, "init_from": str(hlps_run["dir"])}
    )
    programs = train.Programs(cfg)
    fresh = programs.init(jax.random.PRNGKey(1))
    moved = train.transfer(programs, fresh, cfg)
    source = hlps_run["state"].seeds.agent  # == its latest checkpoint (saved at the end)
    assert latest_step(hlps_run["dir"] / "checkpoints") == int(hlps_run["state"].step)
    for name in ("encoder_params", "gp", "low"):
        for a, b in zip(
            jax.tree.leaves(getattr(moved.seeds.agent, name)),
            jax.tree.leaves(getattr(source, name)),
            strict=True,
        ):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[np.array([0, 1, 0])])
    for a, b in zip(
        jax.tree.leaves(moved.seeds.agent.high),
        jax.tree.leaves(fresh.seeds.agent.high),
        strict=True,
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # the Kalman carry restarts with the transferred φ
    agent = programs.agent
    want = jax.vmap(agent.init_carry)(moved.seeds.agent, moved.seeds.env_state)
    np.testing.assert_allclose(moved.seeds.carry.kalman.mean, want.kalman.mean, rtol=1e-6)
    with pytest.raises(ValueError, match="no run at"):
        train.check_init_from(with_overrides(cfg, {"init_from": "/nonexistent/run"}))


def test_make_eval_prints_success_and_writes_a_rollout_gif(hlps_run, tmp_path, capsys):
    from PIL import Image

    from hlps_jax import evaluate

    out = tmp_path / "roll.gif"
    rc = evaluate.main(["--run", str(hlps_run["dir"]), "--renderer", "topdown", "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "checkpoint at 800 env steps" in text
    # The restored checkpoint, evaluated with the run's key, gives the run's last evaluation.
    for r in hlps_run["rows"][-2:]:
        line = (
            f"seed {r['seed']}: eval goal {r['success_eval_goal']:.2f}  random goals "
            f"{r['success_random_goal']:.2f}  return {r['return_eval_goal']:.1f}"
        )
        assert line in text, (line, text)
    with Image.open(out) as gif:
        assert gif.n_frames == 51 and gif.size == (320, 320)  # start + 50 steps
    assert evaluate.main(["--run", str(tmp_path / "missing")]) == 2
    assert "no run at" in capsys.readouterr().err
    # A bad --out is refused before any load or compile.
    for bad, msg in [
        (tmp_path, "allowed a .gif file path"),
        (tmp_path / "roll.mp4", "allowed a .gif file path"),
        (tmp_path / "no" / "roll.gif", "does not exist"),
    ]:
        assert evaluate.main(["--run", str(tmp_path / "missing"), "--out", str(bad)]) == 2
        assert msg in capsys.readouterr().err
