"""envs.pointmaze: registration and options, resets, scripted paths around the U, walls that
hold (scripted and under noise through the auto-reset wrapper), start/goal sampling,
determinism and the time limit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env

import envs

# The U-maze at scaling 4 with the robot cell at the origin, written out independently of the
# env: the interior is [-2, 10]², the middle wall is the cells (row 2, cols 1-2), i.e. the open
# rectangle -2 < x < 6, 2 < y < 6 (cell boundaries belong to either side).
LOW, HIGH = -2.0, 10.0
FREE_CENTERS = np.array([[0, 0], [4, 0], [8, 0], [8, 4], [0, 8], [4, 8], [8, 8]], float)


def in_middle_wall(xy):
    x, y = xy[..., 0], xy[..., 1]
    return (x > -2) & (x < 6) & (y > 2) & (y < 6)


def outside(xy):
    return np.any((xy < LOW) | (xy > HIGH), axis=-1)


def scan_actions(env):
    """A jitted ``run(start [B, 2], actions [B, T, 2])`` → per-step (pos, reward, success,
    done, t) ``[B, T, ...]`` from ``reset_to(start, eval_goal)``."""

    def one(start, actions):
        state = env.reset_to(jax.random.PRNGKey(0), start, env.eval_goal)

        def body(state, a):
            state = env.step(state, a)
            m = state.metrics
            return state, (state.pipeline_state, state.reward, m["success"], state.done)

        return jax.lax.scan(body, state, actions)[1]

    return jax.jit(jax.vmap(one))


def test_registration_defaults_and_option_errors():
    names = envs.names()
    assert "pointmaze" in names and names.index("pointmaze") == names.index("point") + 1
    env = envs.make("pointmaze")
    assert isinstance(env, envs.PointMazeEnv) and isinstance(env, Env)
    assert (env.observation_size, env.action_size, env.goal_dim) == (4, 2, 2)
    assert (env.backend, env.dt, env.episode_length) == ("none", 1.0, 100)
    assert (env.reward_type, env.xy_noise, env.random_start, env.max_step) == (
        "dense",
        0.1,
        True,
        1.0,
    )
    np.testing.assert_array_equal(env.eval_goal, [0.0, 8.0])
    custom = envs.make(
        "pointmaze", reward="sparse", xy_noise=0.0, random_start=False, episode_length=7, max_step=2
    )
    assert (custom.reward_type, custom.xy_noise, custom.random_start) == ("sparse", 0.0, False)
    assert (custom.episode_length, custom.max_step) == (7, 2.0)
    with pytest.raises(
        ValueError, match=r"unknown option\(s\) \['image'\] for 'pointmaze'.*max_step"
    ):
        envs.make("pointmaze", image=True)
    with pytest.raises(ValueError, match=r"valid: reward, xy_noise, random_start, episode_length$"):
        envs.make("point", max_step=1.0)  # 'point' keeps its own option list
    with pytest.raises(ValueError, match="size must be a number > 0, got -1"):
        envs.point.PointEnv(size=-1)
    for bad, match in [
        ({"reward": "shaped"}, "reward 'shaped'"),
        ({"xy_noise": -0.1}, "xy_noise must be a number >= 0"),
        ({"xy_noise": True}, "xy_noise must be a number >= 0, got True"),
        ({"episode_length": 0}, "episode_length must be an integer >= 1"),
        ({"episode_length": 2.7}, "episode_length must be an integer >= 1, got 2.7"),
        ({"random_start": "false"}, "random_start must be True or False, got 'false'"),
        ({"max_step": 0.0}, r"max_step must be a number in \(0, 4\)"),
        # a whole cell would jump the U's one-cell wall: (0, 2) + 4 lands on (0, 6), free
        ({"max_step": 4.0}, r"max_step must be a number in \(0, 4\) \(under one cell\)"),
    ]:
        with pytest.raises(ValueError, match=match):
            envs.make("pointmaze", **bad)


def test_eval_reset_state():
    env = envs.make("pointmaze")
    state = env.reset_eval(jax.random.PRNGKey(3))
    np.testing.assert_array_equal(state.pipeline_state, [0.0, 0.0])
    np.testing.assert_array_equal(state.obs, [0.0, 0.0, 0.0, 8.0])
    np.testing.assert_array_equal(state.info["goal"], [0.0, 8.0])
    assert set(state.info) == {"goal", "rng", "t"} and int(state.info["t"]) == 0
    assert set(state.metrics) == {"distance", "success"}
    assert float(state.metrics["distance"]) == 8.0 and float(state.metrics["success"]) == 0.0
    assert float(state.reward) == 0.0 and float(state.done) == 0.0
    fixed = envs.make("pointmaze", random_start=False).reset(jax.random.PRNGKey(0))
    np.testing.assert_array_equal(fixed.pipeline_state, [0.0, 0.0])


def _ramp(start, step, n, low=LOW, high=HIGH):
    return np.clip(start + step * np.arange(1, n + 1), low, high)


def test_scripted_paths_reach_the_goal_and_walls_hold():
    """One compiled program, five scripted 24-step paths without noise."""
    env = envs.make("pointmaze", xy_noise=0.0)
    T = 24
    right, up, left = [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]
    cases = {  # name: (start, actions [T, 2])
        "around_the_u": ([0, 0], [right] * 8 + [up] * 8 + [left] * 8),
        "up_into_the_wall": ([0, 0], [up] * T),
        "left_into_the_wall": ([8, 4], [left] * T),
        "slide_along_the_wall": ([0, 1.5], [[1.0, 1.0]] * T),
        "clipped_into_the_corner": ([0, 0], [[-5.0, -0.5]] * T),  # |a| > 1 is clipped
    }
    starts = jnp.asarray([c[0] for c in cases.values()], jnp.float32)
    actions = jnp.asarray([c[1] for c in cases.values()], jnp.float32)
    pos, reward, success, done = jax.tree.map(np.asarray, scan_actions(env)(starts, actions))
    pos = dict(zip(cases, pos, strict=True))

    # Around the U: (0,0) → (8,0) → (8,8) → (0,8), the eval goal.
    k = np.arange(1, 9.0)
    expected = np.concatenate([np.c_[k, 0 * k], np.c_[8 + 0 * k, k], np.c_[8 - k, 8 + 0 * k]])
    np.testing.assert_array_equal(pos["around_the_u"], expected)
    distance = np.linalg.norm(expected - [0.0, 8.0], axis=-1)
    np.testing.assert_allclose(reward[0], -0.1 * distance, rtol=1e-6)
    np.testing.assert_array_equal(success[0], distance < 1.5)  # the last two steps
    assert success[0][-2:].all() and not success[0][:-2].any()
    np.testing.assert_array_equal(done, 0.0)  # T < episode_length

    # Straight into the middle wall from below: y stops at its face (y = 2 is still free).
    np.testing.assert_array_equal(
        pos["up_into_the_wall"], np.c_[np.zeros(T), _ramp(0, 1, T, high=2)]
    )
    # Straight into it from the right (x = 6 is still the free cell): x stops at 6.
    np.testing.assert_array_equal(
        pos["left_into_the_wall"], np.c_[_ramp(8, -1, T, low=6), np.full(T, 4.0)]
    )
    # Diagonal under the wall: y is held at 1.5 while x slides along the wall's lower face,
    # turns up the right corridor at x = 6, then stops in the corner x = 10, y = 9.5 (y = 10.5
    # and x = 11 would leave the grid).
    slide_x = _ramp(0, 1, T)
    slide_y = np.r_[np.full(5, 1.5), _ramp(1.5, 1, T - 5, high=9.5)]
    np.testing.assert_array_equal(pos["slide_along_the_wall"], np.c_[slide_x, slide_y])
    # Actions clipped to [-1, 1]: x stops at the west border, y at the south one.
    np.testing.assert_array_equal(
        pos["clipped_into_the_corner"], np.c_[_ramp(0, -1, T), _ramp(0, -0.5, T)]
    )
    for p in pos.values():
        assert not in_middle_wall(p).any() and not outside(p).any()
        assert not np.asarray(env.in_wall(jnp.asarray(p))).any()


def test_sparse_reward_max_step_and_the_time_limit():
    """Eager single steps (no compilation)."""
    env = envs.make("pointmaze", reward="sparse", xy_noise=0.0, episode_length=3, max_step=0.5)
    state = env.reset_to(jax.random.PRNGKey(0), jnp.array([0.0, 6.0]), env.eval_goal)
    rewards, dones, ts = [], [], []
    for _ in range(4):
        state = env.step(state, jnp.array([0.3, 1.0]))
        rewards.append(float(state.reward))
        dones.append(float(state.done))
        ts.append(int(state.info["t"]))
    np.testing.assert_allclose(state.pipeline_state, [0.6, 8.0], rtol=1e-6)  # 4 × (0.15, 0.5)
    # distances to (0, 8): 1.507, 1.044, 0.673, 0.6 → success (< 1.5) from the second step
    assert rewards == [0.0, 1.0, 1.0, 1.0]
    assert dones == [0.0, 0.0, 1.0, 1.0] and ts == [1, 2, 3, 4]  # done from t = episode_length
    np.testing.assert_allclose(state.obs, [0.6, 8.0, 0.0, 8.0], rtol=1e-6)
    np.testing.assert_allclose(state.metrics["distance"], 0.6, rtol=1e-6)


def test_random_starts_and_goals_lie_in_free_cells():
    env = envs.make("pointmaze")
    keys = jax.random.split(jax.random.PRNGKey(1), 20000)
    states = jax.jit(jax.vmap(env.reset))(keys)
    starts, goals = np.asarray(states.pipeline_state), np.asarray(states.info["goal"])
    for xy, half in [(starts, 0.8), (goals, 2.0)]:
        assert not in_middle_wall(xy).any() and not outside(xy).any()
        assert not np.asarray(env.in_wall(jnp.asarray(xy))).any()
        # Each point within `half` of a free cell centre; every free cell is used, evenly.
        offset = np.abs(xy[:, None, :] - FREE_CENTERS[None]).max(-1)  # [N, 7]
        assert (offset.min(-1) <= half + 1e-5).all()
        counts = np.bincount(offset.argmin(-1), minlength=7)
        assert counts.min() > 0.8 * len(xy) / 7
    assert goals[:, 0].min() < -1.99 and goals[:, 0].max() > 9.99  # the whole interior
    assert starts[:, 0].min() > -0.81 and starts[:, 0].max() < 8.81  # 1.2 from the borders
    np.testing.assert_array_equal(states.obs, np.c_[starts, goals])


def test_noisy_random_rollout_never_enters_a_wall_and_is_reproducible():
    """64 envs × 300 random steps with xy noise 0.1 through the auto-reset wrapper."""
    n, steps = 64, 300
    env = envs.make("pointmaze", xy_noise=0.1)
    wrapped = envs.VmapAutoReset(env)

    @jax.jit
    def rollout(key):
        k_reset, k_act = jax.random.split(key)

        def body(state, k):
            action = jax.random.uniform(k, (n, 2), minval=-1, maxval=1)
            state = wrapped.step(state, action)
            return state, (state.pipeline_state, state.info["final_obs"], state.done)

        state = wrapped.reset(jax.random.split(k_reset, n))
        return jax.lax.scan(body, state, jax.random.split(k_act, steps))[1]

    pos, final_obs, done = jax.tree.map(np.asarray, rollout(jax.random.PRNGKey(0)))
    for xy in (pos, final_obs[..., :2]):  # after resets and the last state of each episode
        assert not in_middle_wall(xy).any() and not outside(xy).any()
        assert not np.asarray(env.in_wall(jnp.asarray(xy))).any()
    # The rollout really pressed on the walls and the border.
    x, y = pos[..., 0], pos[..., 1]
    assert ((x < 5.9) & (y > 1.8) & (y <= 2)).any()  # under the middle wall
    assert ((x < 5.9) & (y >= 6) & (y < 6.2)).any()  # above it
    assert ((x >= 6) & (x < 6.2) & (y > 2) & (y < 6)).any()  # at its end
    assert (pos < -1.9).any() and (pos > 9.9).any()
    # Episodes end at exactly episode_length (100): steps 100, 200, 300 for every env.
    expected_done = (np.arange(1, steps + 1) % 100 == 0)[:, None].repeat(n, 1)
    np.testing.assert_array_equal(done, expected_done)
    # Same key, same trajectory; another key, another one.
    again = np.asarray(rollout(jax.random.PRNGKey(0))[0])
    np.testing.assert_array_equal(again, pos)
    other = np.asarray(rollout(jax.random.PRNGKey(1))[0])
    assert np.abs(other - pos).max() > 1.0
