"""Vectorised auto-reset that really resamples start and goal at every episode end.

brax's ``AutoResetWrapper`` swaps in the *first* cached state on ``done``, so a
goal-conditioned env keeps its first goal forever (the JaxGCRL defect). Here every finished
episode gets a fresh :meth:`reset` from a key derived from that env's own key, and the
observation it ended on is kept in ``info["final_obs"]`` for the replay buffer.
"""

from __future__ import annotations

import numbers

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper

RESET_SALT = 0x5E7
# info entries that describe the finished transition and so survive the reset on ``done``.
FINISHED_TRANSITION_INFO = ("terminal",)


class VmapAutoReset(Wrapper):
    """``reset(rng [N, 2]) → State [N]`` and ``step(State [N], action [N, A]) → State [N]``.

    On a step whose ``done`` is 1, the returned state is the new episode's first state
    (new start, new goal), while ``reward``, ``done``, ``metrics`` and, for envs that set it,
    ``info["terminal"]`` (a true termination, which the learners turn into discount 0) still
    describe the finished transition, and ``info["final_obs"]`` holds its last observation.
    On other steps ``info["final_obs"]`` equals ``obs``.
    """

    def __init__(self, env: Env):
        super().__init__(env)

    def reset(self, rng: jax.Array) -> State:
        state = jax.vmap(self.env.reset)(rng)
        state.info["final_obs"] = state.obs
        return state

    def step(self, state: State, action: jax.Array) -> State:
        info = {k: v for k, v in state.info.items() if k != "final_obs"}
        stepped = jax.vmap(self.env.step)(state.replace(info=info), action)
        done = stepped.done.astype(bool)

        def with_resets(stepped):
            keys = jax.vmap(lambda k: jax.random.fold_in(k, RESET_SALT))(stepped.info["rng"])
            fresh = jax.vmap(self.env.reset)(keys)

            def pick(new, old):
                mask = jnp.reshape(done, done.shape + (1,) * (old.ndim - done.ndim))
                return jnp.where(mask, new, old)

            return jax.tree.map(
                pick,
                (fresh.pipeline_state, fresh.obs, fresh.info),
                (stepped.pipeline_state, stepped.obs, stepped.info),
            )

        # On the CPU, resets are computed only on steps where some episode ended (a vmap over
        # seeds outside turns this into a select, which is still correct). On accelerators a
        # conditional reads its predicate back to the host every step, so the reset is
        # computed every step and selected (MuJoCo Playground's full_reset does the same).
        if jax.default_backend() == "cpu":
            pipeline_state, obs, new_info = jax.lax.cond(
                jnp.any(done),
                with_resets,
                lambda s: (s.pipeline_state, s.obs, s.info),
                stepped,
            )
        else:
            pipeline_state, obs, new_info = with_resets(stepped)
        new_info = dict(new_info)
        new_info["final_obs"] = stepped.obs
        for key in FINISHED_TRANSITION_INFO:
            if key in stepped.info:  # the fresh reset's value would hide the episode's end
                new_info[key] = stepped.info[key]
        return stepped.replace(pipeline_state=pipeline_state, obs=obs, info=new_info)


def stagger_episodes(state: State, key: jax.Array, episode_length: int, multiple: int = 1) -> State:
    """``state [N]`` with each env's step counter ``info["t"]`` set to its own uniform draw
    from ``0, multiple, 2·multiple, … , episode_length − multiple``, so that the first
    episodes end at spread-out steps and the envs' episodes are out of phase from then on.

    For N envs reset together (:meth:`VmapAutoReset.reset`): without it every env is at the
    same step of its episode until the first time limit, which at N = 1 024 and 500-step
    episodes is 512 k env steps. Only the first episode of each env is shortened (it keeps
    its start and goal and ends after ``episode_length − t`` steps); ``key`` is used for
    nothing else. ``multiple``: the phases' grid, e.g. HLPS's segment length k, whose
    segments must start at the same step in all envs of a seed; it must divide
    ``episode_length``. Raises ``ValueError`` for a state without a ``[N]`` integer counter
    ``"t"`` or a grid that does not fit.
    """
    t = state.info.get("t")
    if t is None or t.ndim != 1 or not jnp.issubdtype(t.dtype, jnp.integer):
        raise ValueError(
            "stagger_episodes needs the state of N envs with an integer step counter "
            f"info['t'] of shape [N], got {None if t is None else (t.shape, t.dtype)}; "
            "allowed: the envs of this package, reset through VmapAutoReset"
        )
    whole = all(
        isinstance(v, numbers.Integral) and not isinstance(v, bool)
        for v in (episode_length, multiple)
    )
    if not whole or episode_length < 1 or multiple < 1 or episode_length % multiple:
        raise ValueError(
            f"episode_length {episode_length} with multiple {multiple}; allowed: integers "
            ">= 1, multiple a divisor of episode_length"
        )
    phase = jax.random.randint(key, t.shape, 0, episode_length // multiple, dtype=t.dtype)
    return state.replace(info={**state.info, "t": phase * multiple})


class RevealXY(Wrapper):
    """Writes the robot's true x, y into ``obs[..., :2]``, which the ``image=True`` variants
    zero, on every state the env returns (``reset``, ``reset_eval``, ``reset_to``, ``step``).

    For agents whose subgoals are x, y (Oracle, HIRO, HRAC): their subgoal bookkeeping needs
    the position while their policies must not see it, so the trainer pairs this wrapper with
    ``SACConfig.hidden_inputs = (0, 1)`` for both levels, which zeroes the entries again at
    every network input; the policies see exactly the image observation.
    """

    def _reveal(self, state: State) -> State:
        xy = state.pipeline_state.qpos[..., :2]
        return state.replace(obs=state.obs.at[..., :2].set(xy))

    def reset(self, rng: jax.Array) -> State:
        return self._reveal(self.env.reset(rng))

    def reset_eval(self, rng: jax.Array) -> State:
        return self._reveal(self.env.reset_eval(rng))

    def reset_to(self, rng: jax.Array, start_xy: jax.Array, goal: jax.Array) -> State:
        return self._reveal(self.env.reset_to(rng, start_xy, goal))

    def step(self, state: State, action: jax.Array) -> State:
        return self._reveal(self.env.step(state, action))
