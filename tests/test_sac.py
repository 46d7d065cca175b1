"""hlps_jax.sac: probe environments (Andy Jones, "Debugging RL, Without the Agonizing Pain")
fed to ``sac.update`` as hand-built :class:`Transition` batches, each probe one jitted
``lax.scan`` of updates, plus a single update checked against a float64 NumPy recomputation
(soft target, critic/actor/α losses, Polyak targets)."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hlps_jax import networks, sac
from hlps_jax.types import Transition

B = 64
LOW, HIGH = jnp.array([-1.0]), jnp.array([1.0])
# One config for the Q probes a–d (so they share one compiled program): fixed α = 0, γ 0.9,
# τ 0.05 so the targets follow within the run. Discount 0 makes γ irrelevant for a, b, d.
PROBE = sac.SACConfig(
    hidden=(32, 32),
    actor_lr=3e-3,
    critic_lr=3e-3,
    gamma=0.9,
    tau=0.05,
    learn_alpha=False,
    init_alpha=0.0,
)
UPDATES = 1500


@jax.jit
def train(state, batch, key):
    """``UPDATES`` updates on the same batch, in one program."""

    def body(state, k):
        state, metrics = sac.update(state, batch, k)
        return state, metrics["critic_loss"]

    return jax.lax.scan(body, state, jax.random.split(key, UPDATES))


def q_values(state, obs, action):
    """All critics' Q ``[n_critics, N]``."""
    critic = networks.Critic(state.config.hidden, state.config.n_critics)
    return np.asarray(critic.apply(state.critic_params, jnp.asarray(obs), jnp.asarray(action)))


def batch_of(obs, action, reward, next_obs, discount):
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return Transition(f32(obs), f32(action), f32(reward), f32(next_obs), f32(discount))


def fit(batch, config=PROBE, seed=0):
    state = sac.create(jax.random.PRNGKey(seed), config, 1, LOW, HIGH)
    state, losses = train(state, batch, jax.random.PRNGKey(seed + 1))
    assert np.all(np.isfinite(np.asarray(losses)))
    return state


def signs():
    return np.where(np.arange(B) % 2 == 0, -1.0, 1.0)[:, None]  # obs ∈ {−1, +1}, half each


def actions(rng):
    return rng.uniform(-1.0, 1.0, size=(B, 1))


ACTION_GRID = np.linspace(-1.0, 1.0, 9)[:, None]


def test_probe_constant_reward_q_converges_to_one(rng):
    """(a) Reward 1, terminal, α 0: Q(s, a) = 1 for every observation and action."""
    obs = rng.normal(size=(B, 1))
    state = fit(batch_of(obs, actions(rng), np.ones(B), obs, np.zeros(B)))
    q = q_values(state, np.linspace(-1.5, 1.5, 9)[:, None], ACTION_GRID)
    np.testing.assert_allclose(q, 1.0, atol=0.05)


def test_probe_observation_dependent_reward_q_equals_observation(rng):
    """(b) Reward = obs ∈ {−1, +1}, terminal: Q(obs, a) = obs whatever the action."""
    obs = signs()
    state = fit(batch_of(obs, actions(rng), obs[:, 0], obs, np.zeros(B)))
    for o in (-1.0, 1.0):
        np.testing.assert_allclose(q_values(state, np.full((9, 1), o), ACTION_GRID), o, atol=0.05)


def test_probe_two_step_chain_discounts_by_gamma(rng):
    """(c) obs −1 → reward 0 → obs +1 (not terminal), obs +1 → reward 1 (terminal), γ 0.9:
    Q(−1) = 0.9 through the target critics, Q(+1) = 1."""
    obs = signs()
    first = obs[:, 0] < 0
    next_obs = np.ones((B, 1))
    reward = np.where(first, 0.0, 1.0)
    discount = np.where(first, 1.0, 0.0)
    state = fit(batch_of(obs, actions(rng), reward, next_obs, discount))
    np.testing.assert_allclose(q_values(state, np.full((9, 1), -1.0), ACTION_GRID), 0.9, atol=0.05)
    np.testing.assert_allclose(q_values(state, np.full((9, 1), 1.0), ACTION_GRID), 1.0, atol=0.05)


def test_probe_action_dependent_reward_actor_picks_best_action(rng):
    """(d) Reward = action ∈ [−1, 1], terminal: the critic learns Q(s, a) = a and the actor's
    deterministic action goes to the upper bound (> 0.9)."""
    obs = rng.normal(size=(B, 1))
    action = np.linspace(-1.0, 1.0, B)[:, None]
    state = fit(batch_of(obs, action, action[:, 0], obs, np.zeros(B)))
    test_obs = np.linspace(-1.5, 1.5, 7)[:, None].astype(np.float32)
    np.testing.assert_allclose(q_values(state, test_obs, np.ones((7, 1))), 1.0, atol=0.05)
    np.testing.assert_allclose(q_values(state, test_obs, -np.ones((7, 1))), -1.0, atol=0.05)
    greedy = np.asarray(sac.act(state, jnp.asarray(test_obs), jax.random.PRNGKey(0), True))
    assert greedy.shape == (7, 1)
    assert np.all(greedy > 0.9), greedy


def test_probe_reward_scale_multiplies_reward_in_target(rng):
    """(e) reward_scale 3, terminal rewards 0.25 / 0.5 by observation: Q = 3·r (0.75 / 1.5)."""
    config = dataclasses.replace(PROBE, reward_scale=3.0)
    obs = signs()
    reward = np.where(obs[:, 0] < 0, 0.25, 0.5)
    state = fit(batch_of(obs, actions(rng), reward, obs, np.zeros(B)), config)
    np.testing.assert_allclose(q_values(state, np.full((9, 1), -1.0), ACTION_GRID), 0.75, atol=0.06)
    np.testing.assert_allclose(q_values(state, np.full((9, 1), 1.0), ACTION_GRID), 1.5, atol=0.06)


# --- one update against float64 NumPy -------------------------------------------------
ONE = sac.SACConfig(
    hidden=(32, 32),
    actor_lr=1e-3,
    critic_lr=1e-3,
    alpha_lr=1e-2,
    gamma=0.9,
    tau=0.3,
    reward_scale=2.0,
    learn_alpha=True,
    init_alpha=0.5,
    target_entropy=1e3,
)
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
    n = jax.tree.leaves(inner)[0].shape[0]
    x = np.concatenate([obs, action], axis=-1)
    return np.stack([mlp_ref(jax.tree.map(lambda p, i=i: p[i], inner), x)[:, 0] for i in range(n)])


def sample_ref(actor_params, obs, noise, low, high):
    out = mlp_ref(actor_params["params"]["MLP_0"], obs)
    mean, log_std = np.split(out, 2, axis=-1)
    log_std = np.clip(log_std, networks.LOG_STD_MIN, networks.LOG_STD_MAX)
    u = mean + np.exp(log_std) * noise
    half = 0.5 * (high - low)
    log_sech2 = np.log(4.0) - 2.0 * np.logaddexp(u, -u)
    log_normal = -0.5 * noise**2 - log_std - 0.5 * np.log(2 * np.pi)
    log_prob = np.sum(log_normal - log_sech2 - np.log(half), axis=-1)
    return low + (np.tanh(u) + 1.0) * half, log_prob


@functools.cache
def one_update(target_entropy=1e3, learn_alpha=True, actor_against="updated"):
    """(before, batch, key, after, metrics) of one jitted update; the target critics are first
    moved away from the online ones so the test can tell them apart."""
    config = dataclasses.replace(
        ONE, target_entropy=target_entropy, learn_alpha=learn_alpha, actor_against=actor_against
    )
    r = np.random.default_rng(123)
    state = sac.create(jax.random.PRNGKey(0), config, OBS, *BOUNDS)
    state = state.replace(
        target_critic_params=jax.tree.map(
            lambda p: p * 0.8 + 0.05 * jnp.asarray(r.normal(size=p.shape), jnp.float32),
            state.critic_params,
        )
    )
    batch = batch_of(
        r.normal(size=(16, OBS)),
        r.uniform(BOUNDS[0], BOUNDS[1], size=(16, ACT)),
        r.normal(size=16),
        r.normal(size=(16, OBS)),
        (r.uniform(size=16) < 0.7).astype(float),
    )
    key = jax.random.PRNGKey(7)
    after, metrics = jax.jit(sac.update)(state, batch, key)
    return state, batch, key, after, jax.tree.map(np.asarray, metrics)


def test_one_update_metrics_keys_finite_and_step_counted():
    before, _, _, after, metrics = one_update()
    assert set(metrics) == {"critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q"}
    assert all(np.isfinite(v) and v.shape == () for v in metrics.values())
    assert int(before.steps) == 0 and int(after.steps) == 1


@pytest.mark.parametrize("actor_against", sac.ACTOR_AGAINST)
def test_one_update_losses_match_float64_recomputation(actor_against):
    """Soft target ``2·r + 0.9·d·(min Q'(s', a') − α log π(a'|s'))`` from the target critics;
    critic loss ``½ Σ_critics mean (Q − y)²``; actor loss ``mean(α log π − min Q)`` against
    the updated critics (``actor_against="updated"``) or the pre-update ones (``"current"``);
    entropy ``−mean log π``. The Gaussian draws are reproduced from the update's key
    (``k_next, k_pi = split(key)``)."""
    before, batch, key, after, metrics = one_update(actor_against=actor_against)
    low, high = BOUNDS
    k_next, k_pi = jax.random.split(key)
    obs, next_obs = np.asarray(batch.obs, np.float64), np.asarray(batch.next_obs, np.float64)
    alpha = 0.5

    noise = np.asarray(jax.random.normal(k_next, (16, ACT)), np.float64)
    next_action, next_log_prob = sample_ref(before.actor_params, next_obs, noise, low, high)
    next_q = critic_ref(before.target_critic_params, next_obs, next_action).min(axis=0)
    y = 2.0 * np.asarray(batch.reward, np.float64) + 0.9 * np.asarray(batch.discount) * (
        next_q - alpha * next_log_prob
    )
    q = critic_ref(before.critic_params, obs, np.asarray(batch.action, np.float64))
    np.testing.assert_allclose(
        metrics["critic_loss"], 0.5 * np.sum(np.mean((q - y) ** 2, -1)), rtol=1e-4
    )
    np.testing.assert_allclose(metrics["q"], q.mean(), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(metrics["alpha"], alpha, rtol=1e-6)

    noise = np.asarray(jax.random.normal(k_pi, (16, ACT)), np.float64)
    action, log_prob = sample_ref(before.actor_params, obs, noise, low, high)
    critics = {"updated": after, "current": before}[actor_against].critic_params
    q_pi = critic_ref(critics, obs, action).min(axis=0)
    np.testing.assert_allclose(metrics["actor_loss"], np.mean(alpha * log_prob - q_pi), rtol=1e-4)
    other = {"updated": before, "current": after}[actor_against].critic_params
    other_loss = np.mean(alpha * log_prob - critic_ref(other, obs, action).min(axis=0))
    assert abs(other_loss - metrics["actor_loss"]) > 1e-3  # the two choices differ here
    np.testing.assert_allclose(metrics["entropy"], -log_prob.mean(), rtol=1e-4)


def test_one_update_polyak_targets():
    """Target critics after the update are ``τ·new + (1 − τ)·old`` (τ 0.3), leaf by leaf."""
    before, _, _, after, _ = one_update()
    want = jax.tree.map(
        lambda new, old: 0.3 * np.asarray(new, np.float64) + 0.7 * np.asarray(old, np.float64),
        after.critic_params,
        before.target_critic_params,
    )
    jax.tree.map(
        lambda got, w: np.testing.assert_allclose(got, w, rtol=1e-6, atol=1e-7),
        after.target_critic_params,
        want,
    )
    # The online critics did move, so this is not trivially satisfied.
    moved = jax.tree.map(
        lambda a, b: np.max(np.abs(np.asarray(a) - np.asarray(b))),
        after.critic_params,
        before.critic_params,
    )
    assert max(jax.tree.leaves(moved)) > 1e-4


@pytest.mark.parametrize("target_entropy, direction", [(1e3, 1.0), (-1e3, -1.0)])
def test_alpha_rises_below_target_entropy_and_falls_above(target_entropy, direction):
    """(f) Entropy below a huge target raises log α; above a very negative target lowers it.
    Adam's first step moves it by exactly ``alpha_lr`` (0.01); the α loss is
    ``−log α · (target − entropy)``."""
    before, _, _, after, metrics = one_update(target_entropy=target_entropy)
    step = float(after.log_alpha) - float(before.log_alpha)
    np.testing.assert_allclose(step, direction * 1e-2, rtol=1e-4)
    np.testing.assert_allclose(
        metrics["alpha_loss"], -np.log(0.5) * (target_entropy - metrics["entropy"]), rtol=1e-5
    )


def test_fixed_alpha_does_not_change():
    """(f) learn_alpha=False: log α is untouched and the α loss is 0."""
    before, _, _, after, metrics = one_update(learn_alpha=False)
    assert float(after.log_alpha) == float(before.log_alpha) == pytest.approx(np.log(0.5))
    assert metrics["alpha_loss"] == 0.0


def test_default_target_entropy_is_minus_action_size():
    state = sac.create(jax.random.PRNGKey(0), sac.SACConfig(hidden=(8,)), 3, *BOUNDS)
    assert state.target_entropy == -2.0
    assert one_update()[0].target_entropy == 1e3


def test_stochastic_actions_within_bounds_and_differ_from_greedy(rng):
    state = one_update()[0]
    obs = jnp.asarray(rng.normal(size=(256, OBS)), jnp.float32)
    sampled = np.asarray(sac.act(state, obs, jax.random.PRNGKey(1)))
    greedy = np.asarray(sac.act(state, obs, jax.random.PRNGKey(1), deterministic=True))
    assert sampled.shape == greedy.shape == (256, ACT)
    for a in (sampled, greedy):
        assert np.all(a >= BOUNDS[0]) and np.all(a <= BOUNDS[1])
    assert np.mean(np.abs(sampled - greedy) > 1e-3) > 0.9
