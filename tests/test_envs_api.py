"""envs: the registry, option errors, brax compatibility and rendering."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env

import envs


def test_names_and_make():
    assert envs.names() == [
        "antmaze",
        "antmaze_large",
        "antpush",
        "antfall",
        "antfourrooms",
        "ant",
        "point",
        "pointmaze",
        "reacher7dof",
        "pusher7dof",
    ]
    env = envs.make("antpush", reward="sparse", xy_noise=0.0, solver_iterations=2)
    assert isinstance(env, Env) and env.backend == "mjx"
    assert env.action_size == 8 and env.observation_size == 31
    assert env.physics.solver_iterations == 2 and env.reward_type == "sparse"
    assert env.mj_model.opt.iterations == 2
    image = envs.make("antfall", image=True)
    assert image.observation_size == 29 + 75 + 3


def test_unknown_names_and_options_list_the_valid_ones():
    with pytest.raises(ValueError, match="unknown task 'antmase'.*antmaze, antmaze_large"):
        envs.make("antmase")
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['noise'\].*xy_noise"):
        envs.make("antmaze", noise=0.1)
    with pytest.raises(ValueError, match="either physics"):
        envs.make("antmaze", physics=envs.Physics(), timestep=0.01)


def test_brax_training_wrappers_run_the_env_unchanged():
    from brax.envs import training

    env = envs.make("ant", xy_noise=0.0)
    wrapped = training.wrap(env, episode_length=3, action_repeat=1)
    state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
    step = jax.jit(wrapped.step)
    for _ in range(3):
        state = step(state, jnp.zeros((2, 8)))
    assert state.obs.shape == (2, env.observation_size)
    np.testing.assert_array_equal(state.done, [1, 1])  # brax's episode limit ended them
    assert set(state.metrics) >= {"success", "distance"}
    assert set(state.info) >= {"goal", "rng", "t"}


def test_render_gives_frames_or_says_there_is_no_gl_backend():
    """With MUJOCO_GL set (CI installs OSMesa), frames must come; without, a clear error."""
    env = envs.make("antmaze")
    states = [env.reset(jax.random.PRNGKey(k)) for k in range(2)]
    if os.environ.get("MUJOCO_GL"):
        frames = envs.render(env, states, width=64, height=48)
        assert frames.shape == (2, 48, 64, 3) and frames.dtype == np.uint8
        assert frames.std() > 10  # a real picture: walls, floor and the ant
        assert np.abs(frames[0].astype(int) - frames[1].astype(int)).max() > 0  # two starts
        return
    with pytest.raises(RuntimeError, match="no OpenGL backend.*MUJOCO_GL"):
        envs.render(env, states, width=64, height=48)
    with pytest.raises(ValueError, match="leading time axis"):
        envs.render(env, np.zeros(3))
