"""hlps_jax.control.branch and the auto-reset's accelerator path: the select form gives the
same values as the conditional (forced here on the CPU by faking the backend); and
data_dependent_control_flow, which finds a lowered program's host reads."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from hlps_jax.control import branch, data_dependent_control_flow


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


def test_data_dependent_control_flow_finds_the_loops_and_branches_decided_on_data():
    """Static: a scan, a fori_loop with constant bounds, jnp.diagonal's constant case pair.
    Decided on data (each a host read on XLA:GPU): a fori_loop with a traced bound, a
    while_loop that also tests a value (MJX's solver), loops whose variable starts from an
    input, steps by an input or is a float, a cond on a traced predicate, a host callback."""

    def lowered(f, *args):
        return jax.jit(f).lower(*args).as_text()

    def loop(cond, body, init):
        return lambda *args: jax.lax.while_loop(cond, body, init(*args))

    x = jnp.arange(3.0)
    static = {
        "scan": lowered(lambda x: jax.lax.scan(lambda c, _: (2 * c, None), x, None, 4)[0], x),
        "fori": lowered(lambda x: jax.lax.fori_loop(0, 4, lambda i, c: c + i, x), x),
        "diagonal": lowered(jnp.diagonal, jnp.eye(3)),
    }
    assert "stablehlo.while" in static["scan"] and "stablehlo.while" in static["fori"]
    assert "stablehlo.case" in static["diagonal"]  # the constant pair the rule is for
    for name, text in static.items():
        assert data_dependent_control_flow(text) == [], name
    n = jnp.int32(3)
    dynamic = {
        "traced bound": lowered(lambda n, x: jax.lax.fori_loop(0, n, lambda i, c: c + i, x), n, x),
        "converging": lowered(
            loop(
                lambda c: (c[0] < 5) & (jnp.sum(c[1]) > 0.1),
                lambda c: (c[0] + 1, c[1] / 2),
                lambda x: (0, x),
            ),
            x,
        ),
        "input start": lowered(loop(lambda i: i < 10, lambda i: i + 1, lambda n: n), n),
        "input step": lowered(
            loop(lambda c: c[0] < 10, lambda c: (c[0] + c[1], c[1]), lambda n: (0, n)), n
        ),
        "doubling": lowered(loop(lambda i: i < 100, lambda i: 2 * i, lambda n: jnp.int32(1)), n),
        "float time": lowered(
            loop(lambda t: t < 1.0, lambda t: t + 0.1 * (1.1 - t), lambda x: x[0]), x
        ),
        "cond": lowered(lambda p, x: jax.lax.cond(p, lambda v: 2 * v, lambda v: v, x), True, x),
        "callback": lowered(lambda x: (jax.debug.print("{}", x[0]), 2 * x)[1], x),
    }
    kinds = {
        name: [f.split(":")[0] for f in data_dependent_control_flow(t)]
        for name, t in dynamic.items()
    }
    assert kinds == {
        "traced bound": ["while"],
        "converging": ["while"],
        "input start": ["while"],
        "input step": ["while"],
        "doubling": ["while"],
        "float time": ["while"],
        "cond": ["case"],
        "callback": ["callback"],
    }, kinds
