"""hlps_jax.control.branch and the auto-reset's accelerator path: the select form gives the
same values as the conditional (forced here on the CPU by faking the backend)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from hlps_jax.control import branch


def _both(pred):
    def yes(x):
        return {"v": x * 2.0, "n": jnp.log(x - 10.0)}  # NaN in the unused branch is dropped

    def no(x):
        return {"v": x - 1.0, "n": jnp.zeros_like(x)}

    return jax.jit(lambda p, x: branch(p, yes, no, x))(pred, jnp.arange(3.0))


@pytest.mark.parametrize("pred", [True, False])
def test_select_form_equals_the_conditional(pred, monkeypatch):
    as_cond = _both(pred)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    as_select = _both(pred)
    for k in ("v", "n"):
        np.testing.assert_array_equal(as_cond[k], as_select[k])
    np.testing.assert_array_equal(as_cond["v"], [0.0, 2.0, 4.0] if pred else [-1.0, 0.0, 1.0])


def test_auto_reset_select_path_equals_the_conditional_path(monkeypatch):
    def rollout():
        wrapped = envs.VmapAutoReset(envs.PointEnv(episode_length=3))

        def run(key):
            state = wrapped.reset(jax.random.split(key, 4))

            def body(state, k):
                state = wrapped.step(state, jax.random.uniform(k, (4, 2), minval=-1))
                return state, (state.obs, state.info["goal"], state.info["final_obs"])

            return jax.lax.scan(body, state, jax.random.split(key, 7))[1]

        return jax.jit(run)(jax.random.PRNGKey(3))

    as_cond = rollout()
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    as_select = rollout()
    for a, b in zip(as_cond, as_select, strict=True):
        np.testing.assert_array_equal(a, b)
    goals = as_cond[1]
    assert not np.allclose(goals[0], goals[3])  # episodes of 3 steps: goals resampled
