"""envs.wrappers: VmapAutoReset (every episode end really resamples start and goal) and
stagger_episodes (the first episodes of N envs end out of phase)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State
from conftest import ROLLOUT_ENVS, ROLLOUT_EPISODE

from envs.wrappers import VmapAutoReset, stagger_episodes


@pytest.mark.parametrize("name", ["antmaze"])  # groups it with the task's other tests
def test_auto_reset_resamples_goal_and_start_and_keeps_the_final_obs(rollout, name):
    r = rollout(name)
    _, rec = r.trajectory()
    done = rec["done"].astype(bool)  # [T, N]
    steps = done.shape[0]
    assert done.sum() == ROLLOUT_ENVS * (steps // ROLLOUT_EPISODE)  # every env, on time
    t_done, env_done = np.nonzero(done)
    np.testing.assert_array_equal(t_done + 1, ROLLOUT_EPISODE * (t_done // ROLLOUT_EPISODE + 1))
    assert (rec["t"][done] == 0).all()  # the counter restarts with the new episode
    # New goals after every reset (JaxGCRL's brax-wrapper bug keeps the first goal forever).
    before = rec["goal"][t_done - 1, env_done]
    after = rec["goal"][t_done, env_done]
    assert (np.linalg.norm(after - before, axis=-1) > 1e-3).all()
    # New starts: the torso jumps at a reset.
    jump = np.linalg.norm(
        rec["xyz"][t_done, env_done, :2] - rec["xyz"][t_done - 1, env_done, :2], axis=-1
    )
    assert (jump > 0.2).mean() > 0.8
    # final_obs is the finished episode's last observation (its goal, not the new one) ...
    goal_dim = r.env.goal_dim
    np.testing.assert_allclose(rec["final_obs"][done][:, -goal_dim:], before)
    # ... and equals the next state's obs on every other step.
    not_done = ~done
    obs_next = rec["prev_obs"][1:]  # obs of the state returned at step k = prev_obs of step k+1
    np.testing.assert_array_equal(rec["final_obs"][:-1][not_done[:-1]], obs_next[not_done[:-1]])


class _Terminating(Env):
    """A toy env: obs is the step counter; the episode terminates (``info["terminal"]`` 1,
    ``done`` 1) at step 3, and a reset starts the counter at 100 + its key's first word."""

    def reset(self, rng):
        obs = jnp.full((1,), 100.0) + (rng[0] % 7).astype(jnp.float32)
        info = {"rng": rng, "terminal": jnp.zeros(()), "t": jnp.zeros(())}
        return State(None, obs, jnp.zeros(()), jnp.zeros(()), {}, info)

    def step(self, state, action):
        t = state.info["t"] + 1
        end = (t >= 3).astype(jnp.float32)
        info = {**state.info, "terminal": end, "t": t}
        return state.replace(obs=state.obs + 1, done=end, info=info)

    observation_size = 1
    action_size = 1
    backend = "none"


def test_a_true_termination_survives_the_auto_reset():
    """On the terminating step the learners read ``info["terminal"]`` (discount 0): it must
    be the finished episode's 1, not the fresh reset's 0; the obs is already the new one."""
    env = VmapAutoReset(_Terminating())
    state = env.reset(jax.random.split(jax.random.PRNGKey(0), 2))
    step = jax.jit(env.step)
    terminal, done, obs, final = [], [], [], []
    for _ in range(4):
        state = step(state, jnp.zeros((2, 1)))
        terminal.append(state.info["terminal"])
        done.append(state.done)
        obs.append(state.obs[:, 0])
        final.append(state.info["final_obs"][:, 0])
    np.testing.assert_array_equal(np.array(done)[:, 0], [0, 0, 1, 0])
    np.testing.assert_array_equal(np.array(terminal)[:, 0], [0, 0, 1, 0])
    np.testing.assert_array_equal(np.array(final)[2], np.array(obs)[1] + 1)  # step 3's obs
    assert (np.array(obs)[2] >= 100).all() and (np.array(obs)[2] < 107).all()  # a fresh start


class _TimeLimited(Env):
    """A toy env with an int32 step counter and a time limit of ``LIMIT`` steps, as the
    package's envs have; obs counts the env's steps since its last reset."""

    LIMIT = 5

    def reset(self, rng):
        info = {"rng": rng, "t": jnp.zeros((), jnp.int32), "tag": jnp.ones(())}
        return State(None, jnp.zeros((1,)), jnp.zeros(()), jnp.zeros(()), {}, info)

    def step(self, state, action):
        t = state.info["t"] + 1
        done = (t >= self.LIMIT).astype(jnp.float32)
        return state.replace(obs=state.obs + 1, done=done, info={**state.info, "t": t})

    observation_size = 1
    action_size = 1
    backend = "none"


def test_staggered_episodes_end_out_of_phase_then_keep_the_full_time_limit():
    n, limit = 64, _TimeLimited.LIMIT
    env = VmapAutoReset(_TimeLimited())
    fresh = env.reset(jax.random.split(jax.random.PRNGKey(0), n))
    state = stagger_episodes(fresh, jax.random.PRNGKey(1), limit)
    t0 = np.asarray(state.info["t"])
    assert t0.dtype == np.int32 and t0.shape == (n,)
    assert t0.min() >= 0 and t0.max() <= limit - 1
    assert set(t0.tolist()) == set(range(limit))  # 64 draws cover all 5 phases
    # Only the counter changes: obs, the other info entries and the key stay the reset's.
    np.testing.assert_array_equal(state.obs, fresh.obs)
    np.testing.assert_array_equal(state.info["rng"], fresh.info["rng"])
    np.testing.assert_array_equal(state.info["tag"], fresh.info["tag"])
    step = jax.jit(env.step)
    done = []
    for _ in range(3 * limit):
        state = step(state, jnp.zeros((n, 1)))
        done.append(np.asarray(state.done, bool))
    done = np.array(done)  # [T, N]
    for i in range(n):
        ends = np.flatnonzero(done[:, i]) + 1  # steps after which env i's episodes ended
        first = limit - t0[i]
        np.testing.assert_array_equal(ends, np.arange(first, 3 * limit + 1, limit))
    # Out of phase: at every step some env ends its episode and most do not.
    assert done.any(axis=1).all() and (done.mean(axis=1) < 0.5).all()
    # A different key gives a different draw; the same key the same one.
    again = stagger_episodes(fresh, jax.random.PRNGKey(1), limit)
    other = stagger_episodes(fresh, jax.random.PRNGKey(2), limit)
    np.testing.assert_array_equal(again.info["t"], t0)
    assert (np.asarray(other.info["t"]) != t0).any()


def test_stagger_episodes_needs_a_step_counter_and_a_positive_limit():
    env = VmapAutoReset(_Terminating())  # its "t" is a float, as no env of the package has
    state = env.reset(jax.random.split(jax.random.PRNGKey(0), 2))
    with pytest.raises(ValueError, match=r"integer step counter info\['t'\] of shape \[N\]"):
        stagger_episodes(state, jax.random.PRNGKey(0), 5)
    no_t = state.replace(info={"rng": state.info["rng"]})
    with pytest.raises(ValueError, match="got None"):
        stagger_episodes(no_t, jax.random.PRNGKey(0), 5)
    timed = VmapAutoReset(_TimeLimited()).reset(jax.random.split(jax.random.PRNGKey(0), 2))
    for limit, multiple in ((0, 1), (5, 2), (5, 0), (5, 2.5), (5.0, 1)):
        with pytest.raises(ValueError, match=f"episode_length {limit} with multiple {multiple}"):
            stagger_episodes(timed, jax.random.PRNGKey(0), limit, multiple)


def test_staggered_phases_keep_to_the_grid():
    """With ``multiple`` k (HLPS's segments), every start phase is a multiple of k, so every
    env's episode ends where a segment ends in all envs."""
    state = VmapAutoReset(_TimeLimited()).reset(jax.random.split(jax.random.PRNGKey(0), 256))
    t0 = np.asarray(stagger_episodes(state, jax.random.PRNGKey(4), 500, 50).info["t"])
    assert (t0 % 50 == 0).all() and set(t0.tolist()) == set(range(0, 500, 50))
