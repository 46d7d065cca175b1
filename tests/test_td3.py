"""hlps_jax.td3: the Q probes (constant, observation-dependent and two-step rewards), the
action probe, delayed actor/target updates, target policy smoothing (one update against a
float64 NumPy recomputation) and exploration noise."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hlps_jax import networks, td3
from hlps_jax.types import Transition

B = 64
LOW, HIGH = jnp.array([-1.0]), jnp.array([1.0])
# One config for all probes (one compiled program); τ 0.05 so the targets follow in the run.
PROBE = td3.TD3Config(
    hidden=(32, 32), actor_lr=3e-3, critic_lr=3e-3, gamma=0.9, tau=0.05, policy_delay=2
)
UPDATES = 1500
ACTION_GRID = np.linspace(-1.0, 1.0, 9)[:, None]


@jax.jit
def train(state, batch, key):
    """``UPDATES`` updates on the same batch, in one program."""

    def body(state, k):
        state, metrics = td3.update(state, batch, k)
        return state, metrics["critic_loss"]

    return jax.lax.scan(body, state, jax.random.split(key, UPDATES))


def batch_of(obs, action, reward, next_obs, discount):
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return Transition(f32(obs), f32(action), f32(reward), f32(next_obs), f32(discount))


def fit(batch, seed=0):
    state = td3.create(jax.random.PRNGKey(seed), PROBE, 1, LOW, HIGH)
    state, losses = train(state, batch, jax.random.PRNGKey(seed + 1))
    assert np.all(np.isfinite(np.asarray(losses)))
    return state


def q_values(state, obs, action):
    critic = networks.Critic(state.config.hidden, 2)
    return np.asarray(critic.apply(state.critic_params, jnp.asarray(obs), jnp.asarray(action)))


def signs():
    return np.where(np.arange(B) % 2 == 0, -1.0, 1.0)[:, None]


def actions(rng):
    return rng.uniform(-1.0, 1.0, size=(B, 1))


def test_probe_constant_reward_q_converges_to_one(rng):
    """(a) Reward 1, terminal: Q(s, a) = 1 everywhere."""
    obs = rng.normal(size=(B, 1))
    state = fit(batch_of(obs, actions(rng), np.ones(B), obs, np.zeros(B)))
    q = q_values(state, np.linspace(-1.5, 1.5, 9)[:, None], ACTION_GRID)
    np.testing.assert_allclose(q, 1.0, atol=0.05)


def test_probe_observation_dependent_reward_q_equals_observation(rng):
    """(b) Reward = obs ∈ {−1, +1}, terminal: Q(obs, a) = obs."""
    obs = signs()
    state = fit(batch_of(obs, actions(rng), obs[:, 0], obs, np.zeros(B)))
    for o in (-1.0, 1.0):
        np.testing.assert_allclose(q_values(state, np.full((9, 1), o), ACTION_GRID), o, atol=0.05)


def test_probe_two_step_chain_discounts_by_gamma(rng):
    """(c) obs −1 → reward 0 → obs +1 (not terminal), obs +1 → reward 1 (terminal), γ 0.9:
    Q(−1) = 0.9, Q(+1) = 1."""
    obs = signs()
    first = obs[:, 0] < 0
    batch = batch_of(
        obs, actions(rng), np.where(first, 0.0, 1.0), np.ones((B, 1)), np.where(first, 1.0, 0.0)
    )
    state = fit(batch)
    np.testing.assert_allclose(q_values(state, np.full((9, 1), -1.0), ACTION_GRID), 0.9, atol=0.05)
    np.testing.assert_allclose(q_values(state, np.full((9, 1), 1.0), ACTION_GRID), 1.0, atol=0.05)


def test_probe_action_dependent_reward_actor_picks_best_action(rng):
    """(d) Reward = action, terminal: Q(s, a) = a, and the deterministic action exceeds 0.9."""
    obs = rng.normal(size=(B, 1))
    action = np.linspace(-1.0, 1.0, B)[:, None]
    state = fit(batch_of(obs, action, action[:, 0], obs, np.zeros(B)))
    test_obs = np.linspace(-1.5, 1.5, 7)[:, None].astype(np.float32)
    np.testing.assert_allclose(q_values(state, test_obs, np.ones((7, 1))), 1.0, atol=0.05)
    np.testing.assert_allclose(q_values(state, test_obs, -np.ones((7, 1))), -1.0, atol=0.05)
    greedy = np.asarray(td3.act(state, jnp.asarray(test_obs), jax.random.PRNGKey(0), True))
    assert np.all(greedy > 0.9), greedy


# --- single updates -------------------------------------------------------------------
OBS, ACT = 3, 2
BOUNDS = (np.array([-1.0, -20.0]), np.array([1.0, 20.0]))


def mlp_ref(params, x):
    layers = [params[f"Dense_{i}"] for i in range(len(params))]
    h = np.asarray(x, np.float64)
    for i, layer in enumerate(layers):
        h = h @ np.asarray(layer["kernel"], np.float64) + np.asarray(layer["bias"], np.float64)
        h = np.maximum(h, 0.0) if i < len(layers) - 1 else h
    return h


def critic_ref(params, obs, action):
    inner = params["params"]["VmapMLP_0"]
    x = np.concatenate([obs, action], axis=-1)
    return np.stack([mlp_ref(jax.tree.map(lambda p, i=i: p[i], inner), x)[:, 0] for i in (0, 1)])


def actor_ref(params, obs):
    return np.tanh(mlp_ref(params["params"]["MLP_0"], obs))


def scale_ref(unit):
    low, high = BOUNDS
    return low + (unit + 1.0) * 0.5 * (high - low)


def random_batch(r, n=16):
    return batch_of(
        r.normal(size=(n, OBS)),
        r.uniform(BOUNDS[0], BOUNDS[1], size=(n, ACT)),
        r.normal(size=n),
        r.normal(size=(n, OBS)),
        (r.uniform(size=n) < 0.7).astype(float),
    )


def perturbed(params, r):
    return jax.tree.map(
        lambda p: p * 0.8 + 0.05 * jnp.asarray(r.normal(size=p.shape), jnp.float32), params
    )


SMOOTH = td3.TD3Config(
    hidden=(32, 32),
    gamma=0.9,
    tau=0.3,
    reward_scale=2.0,
    policy_noise=2.0,
    noise_clip=0.1,
    policy_delay=1,
)


@functools.cache
def smoothing_update():
    """One update (policy_delay 1, so the actor and targets update too) from a state whose
    target networks differ from the online ones."""
    r = np.random.default_rng(5)
    state = td3.create(jax.random.PRNGKey(0), SMOOTH, OBS, *BOUNDS)
    state = state.replace(
        target_actor_params=perturbed(state.actor_params, r),
        target_critic_params=perturbed(state.critic_params, r),
    )
    batch, key = random_batch(r), jax.random.PRNGKey(9)
    after, metrics = jax.jit(td3.update)(state, batch, key)
    return state, batch, key, after, jax.tree.map(np.asarray, metrics)


def td3_target(before, batch, noise):
    next_obs = np.asarray(batch.next_obs, np.float64)
    unit = np.clip(actor_ref(before.target_actor_params, next_obs) + noise, -1.0, 1.0)
    next_q = critic_ref(before.target_critic_params, next_obs, scale_ref(unit)).min(axis=0)
    return 2.0 * np.asarray(batch.reward, np.float64) + 0.9 * np.asarray(batch.discount) * next_q


def test_target_policy_smoothing_noise_is_clipped():
    """Critic loss ``Σ_critics mean (Q − y)²`` with ``y = 2·r + 0.9·d·min Q'(s', a')``,
    ``a' = scale(clip(μ'(s') + clip(2·ε, ±0.1), ±1))`` from the target networks, ``ε`` the
    update key's normal draw."""
    before, batch, key, _, metrics = smoothing_update()
    raw = 2.0 * np.asarray(jax.random.normal(key, (16, ACT)), np.float64)
    q = critic_ref(before.critic_params, np.asarray(batch.obs), np.asarray(batch.action))
    loss = lambda y: np.sum(np.mean((q - y) ** 2, axis=-1))  # noqa: E731
    want = loss(td3_target(before, batch, np.clip(raw, -0.1, 0.1)))
    np.testing.assert_allclose(metrics["critic_loss"], want, rtol=1e-4)
    np.testing.assert_allclose(metrics["q"], q.mean(), rtol=1e-4, atol=1e-6)
    # Unclipped or absent noise misses by over 10× the tolerance above.
    for wrong in (raw, 0.0 * raw):
        assert abs(loss(td3_target(before, batch, wrong)) - want) > 1e-3 * want


def test_delayed_update_actor_loss_and_polyak_targets():
    """On an actor step: actor loss ``−mean Q₁(s, scale(μ(s)))`` under the updated critics, and
    both targets become ``τ·new + (1 − τ)·old`` (τ 0.3)."""
    before, batch, _, after, metrics = smoothing_update()
    obs = np.asarray(batch.obs, np.float64)
    q1 = critic_ref(after.critic_params, obs, scale_ref(actor_ref(before.actor_params, obs)))[0]
    np.testing.assert_allclose(metrics["actor_loss"], -q1.mean(), rtol=1e-4)
    for online, target in (
        ("actor_params", "target_actor_params"),
        ("critic_params", "target_critic_params"),
    ):
        jax.tree.map(
            lambda got, new, old: np.testing.assert_allclose(
                got,
                0.3 * np.asarray(new, np.float64) + 0.7 * np.asarray(old, np.float64),
                rtol=1e-6,
                atol=1e-7,
            ),
            getattr(after, target),
            getattr(after, online),
            getattr(before, target),
        )
    assert set(metrics) == {"critic_loss", "actor_loss", "q"}
    assert int(after.steps) == 1


def max_change(a, b):
    return max(
        float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


def test_policy_delay_updates_actor_and_targets_every_second_step(rng):
    """policy_delay 2: the critic changes on every update; the actor, target actor and target
    critics only on updates 2 and 4 (``steps % 2 == 0``); the reported actor loss is carried
    over on the others (0 before the first actor step)."""
    config = dataclasses.replace(PROBE, tau=0.3)
    state = td3.create(jax.random.PRNGKey(3), config, OBS, *BOUNDS)
    update = jax.jit(td3.update)
    batch = random_batch(rng, 32)
    losses = []
    for i in range(1, 5):
        new, metrics = update(state, batch, jax.random.PRNGKey(i))
        assert int(new.steps) == i
        assert max_change(new.critic_params, state.critic_params) > 0
        delayed = i % 2 == 0
        for name in ("actor_params", "target_actor_params", "target_critic_params"):
            change = max_change(getattr(new, name), getattr(state, name))
            assert (change > 0) == delayed, (i, name, change)
        losses.append(float(metrics["actor_loss"]))
        state = new
    assert losses[0] == 0.0
    assert losses[2] == losses[1] != 0.0
    assert losses[3] != losses[1]


def test_exploration_within_bounds_with_noise_scaled_to_half_range(rng):
    """act(deterministic=False) = scale(clip(μ + 0.1·ε, ±1)): within the bounds, different from
    the greedy action, with a spread of 0.1 half-ranges (1 and 20 for the two dimensions)."""
    state = smoothing_update()[0]
    state = state.replace(config=dataclasses.replace(state.config, exploration_noise=0.1))
    obs = jnp.asarray(rng.normal(size=(4000, OBS)), jnp.float32)
    noisy = np.asarray(td3.act(state, obs, jax.random.PRNGKey(1)))
    greedy = np.asarray(td3.act(state, obs, jax.random.PRNGKey(1), deterministic=True))
    assert np.all(noisy >= BOUNDS[0]) and np.all(noisy <= BOUNDS[1])
    assert np.all(np.abs(noisy - greedy) > 0)
    half = 0.5 * (BOUNDS[1] - BOUNDS[0])
    np.testing.assert_allclose(np.std((noisy - greedy) / half, axis=0), 0.1, rtol=0.05)


@pytest.mark.parametrize("noise", [0.0, 5.0])
def test_exploration_extremes(noise, rng):
    """Noise 0 gives the greedy action; noise 5 pushes most actions onto the bounds, never
    past them."""
    state = smoothing_update()[0]
    state = state.replace(config=dataclasses.replace(state.config, exploration_noise=noise))
    obs = jnp.asarray(rng.normal(size=(512, OBS)), jnp.float32)
    noisy = np.asarray(td3.act(state, obs, jax.random.PRNGKey(2)))
    greedy = np.asarray(td3.act(state, obs, jax.random.PRNGKey(2), deterministic=True))
    assert np.all(noisy >= BOUNDS[0]) and np.all(noisy <= BOUNDS[1])
    if noise == 0.0:
        np.testing.assert_array_equal(noisy, greedy)
    else:
        on_bound = np.isclose(noisy, BOUNDS[0]) | np.isclose(noisy, BOUNDS[1])
        assert on_bound.mean() > 0.7
