"""envs.wrappers.VmapAutoReset: every episode end really resamples start and goal."""

import numpy as np
import pytest
from conftest import ROLLOUT_ENVS, ROLLOUT_EPISODE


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
