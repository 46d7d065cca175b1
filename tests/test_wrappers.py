"""envs.wrappers.VmapAutoReset: every episode end really resamples start and goal."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State
from conftest import ROLLOUT_ENVS, ROLLOUT_EPISODE

from envs.wrappers import VmapAutoReset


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
