"""The end-to-end jitted trainer: ``make_train(config) → train``, and its command line.

One compiled program per evaluation interval::

    interval(TrainState) = scan_n( vmap_seeds( train_step ) )
    train_step = agent.act → env.step (vectorised, real auto-reset) → replay.insert
                 → branch(warm, agent.update × updates_per_step, skip)

A shorter last interval (or the first one after a resume) runs the same step in a
``fori_loop`` program with a traced bound, compiled only when a run needs it. Python runs
only between intervals: evaluation (a second compiled program), logging and checkpoints.
The train state is donated, so the replay buffers are updated in place. Seeds are a
``vmap`` over everything except the step counter, which stays unbatched so that warm-up
switches remain real conditionals on the CPU (:func:`hlps_jax.control.branch`; on
accelerators they become selects), and except the env step, which runs once over all
seeds × envs as one flat batch (under the seed vmap the auto-reset's conditional would
become a select). ``devices`` shards the run over a ``("seeds", "envs")`` device mesh
(seeds first, then each seed's envs; several hosts with ``distributed``); one device is the
plain single-device program.

Bit-identical resume: the training stream depends only on the train state (agent, buffers,
env states, per-seed keys, step), never on how the steps are split into calls, and
evaluation draws from its own key (``seed``, env steps), so a run restarted from any
checkpoint continues exactly as an uninterrupted one (on the CPU; GPU reductions need not
be deterministic).

Command line::

    python -m hlps_jax.train --task antmaze --agent sac --steps 20000 --seeds 2 --run demo
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from hlps_jax import replay
from hlps_jax.agents import FlatAgent, HLPSAgent
from hlps_jax.checkpoint import Checkpointer, latest_step
from hlps_jax.config import (
    HIERARCHICAL,
    TrainConfig,
    changed_fields,
    mesh_shape,
    parse_args,
    read_config,
)
from hlps_jax.control import branch

EVAL_SALT = 0x0E7A1
STAGGER_SALT = 0x57A6
STEP_COUNTERS = ("update_steps", "updates", "episodes", "return_sum", "success_sum")


class TrainingDiverged(RuntimeError):
    """A loss became NaN or infinite; the last good checkpoint is kept."""


class SeedState(struct.PyTreeNode):
    """Everything one seed carries: leaves have a leading seed axis inside ``TrainState``."""

    agent: Any
    buffer: Any  # the agent's replay buffer(s)
    env_state: Any  # brax State [N]
    carry: Any  # the agent's per-env carry between steps (HLPS: Kalman belief, subgoal, ...)
    rng: jax.Array
    episode_return: jax.Array  # [N] return so far of each env's running episode
    episode_success: jax.Array  # [N] 1 once the running episode has reached its goal


class TrainState(struct.PyTreeNode):
    step: jax.Array  # int32 []: training steps done (shared by all seeds)
    seeds: SeedState  # leaves [S, ...]


def stagger_grid(agent) -> int:
    """The steps between ``stagger_resets``' start phases: the segment length k of a
    hierarchical agent (all envs of a seed start their segments together, and the high
    level writes one column of N segments at a time), else 1."""
    return agent.config.k if isinstance(agent, HLPSAgent) else 1


def make_agent(config: TrainConfig, env) -> FlatAgent | HLPSAgent:
    """The configured agent for ``env``; ``ValueError`` if HLPS's segments do not fit in an
    episode (every triplet would cross an episode end and the objective would vanish)."""
    if config.agent in HIERARCHICAL:
        if config.hlps.k >= env.episode_length:
            raise ValueError(
                f"hlps.k {config.hlps.k} is not shorter than the episode ({env.episode_length} "
                f"steps); allowed: hlps.k < {env.episode_length}"
            )
        hlps = config.hlps
        if reveals_xy(config):
            hidden = {"hidden_inputs": (0, 1)}
            hlps = dataclasses.replace(
                hlps,
                low=dataclasses.replace(hlps.low, **hidden),
                high=dataclasses.replace(hlps.high, **hidden),
            )
        return HLPSAgent.for_env(
            hlps, env, batch_size=config.batch_size, random_steps=config.learning_starts
        )
    return FlatAgent(
        learner=config.agent,
        config=config.learner_config,
        batch_size=config.batch_size,
        random_steps=config.learning_starts,
    )


def reveals_xy(config: TrainConfig) -> bool:
    """True for x, y-subgoal methods (Oracle, HIRO, HRAC) on an image variant: the env is
    wrapped in ``envs.RevealXY`` and both SAC levels hide obs[:2] (``sac.hidden_inputs``)."""
    return config.agent in HIERARCHICAL and config.hlps.subgoal_space == "xy" and config.env.image


def make_env(config: TrainConfig):
    import envs

    env = envs.make(config.task, **config.env.options(config.task))
    return envs.RevealXY(env) if reveals_xy(config) else env


class Programs:
    """The jitted pieces of a run, for users who drive training themselves.

    - ``init(rng) → TrainState``
    - ``interval(TrainState, n) → (TrainState, metrics)``: ``n`` training steps; metrics are
      per-seed sums (``[S]`` leaves); the state argument is donated.
    - ``evaluate(agents, key) → (metrics, traces)``: deterministic episodes per seed,
      ``[S]`` metric leaves; ``traces`` holds the agent's per-step values ``[S, T, 2E, ...]``
      (the first E episodes on the eval goal, the next E on random goals).
    """

    def __init__(self, config: TrainConfig, env=None, agent=None):
        import envs

        config.validate()
        self.config = config
        self.env = env if env is not None else make_env(config)
        self.agent = agent if agent is not None else make_agent(config, self.env)
        self.wrapped = envs.VmapAutoReset(self.env)
        grid, limit = stagger_grid(self.agent), self.env.episode_length
        if config.stagger_resets and limit % grid:
            raise ValueError(
                f"stagger_resets with hlps.k {grid} and {limit}-step episodes: the envs' "
                f"segments would fall out of step; allowed: an hlps.k that divides {limit}, "
                "or stagger_resets false"
            )
        # Envs whose programs need XLA options on the CPU (the 7-DOF arms) say so.
        opts = getattr(self.env, "cpu_compiler_options", None)
        opts = opts if jax.default_backend() == "cpu" else None
        self.mesh = self._mesh()
        self.init = jax.jit(self._init, compiler_options=opts)
        # On a mesh the interval programs take and return the state in exactly its
        # shardings, so every interval's output is the next one's input (XLA left some
        # zero-size leaves of the mjx.Data replicated otherwise, and the second interval's
        # call failed on them).
        partial_kw, full_kw = {}, {}
        if self.mesh is not None:
            state = self.shardings(jax.eval_shape(self._init, jax.random.PRNGKey(0)))
            whole = NamedSharding(self.mesh, PartitionSpec())
            out = {"out_shardings": (state, whole)}
            partial_kw = {"in_shardings": (state, whole), **out}
            full_kw = {"in_shardings": (state,), **out}
        self.interval = jax.jit(
            self._interval, donate_argnums=0, compiler_options=opts, **partial_kw
        )
        self.interval_full = jax.jit(
            self._interval_full, donate_argnums=0, compiler_options=opts, **full_kw
        )
        self.evaluate = jax.jit(self._evaluate, compiler_options=opts)
        # eval_group > 1: a copy of the agents at an interval's end (the state is donated to
        # the next interval), and G copies evaluated in one program.
        self.snapshot = jax.jit(lambda agents: jax.tree.map(jnp.copy, agents))
        self.evaluate_group = jax.jit(self._evaluate_group, compiler_options=opts)
        self._full = self._partial = self._evaluate_compiled = None
        self._group_compiled = {}  # eval_group G → its compiled evaluation

    # --- devices ------------------------------------------------------------------------
    def _mesh(self) -> Mesh | None:
        """A 2-D ``("seeds", "envs")`` mesh (:func:`mesh_shape`) over the configured
        devices (every process's, after ``jax.distributed.initialize``), or ``None`` for one
        device (then the programs are exactly the single-device ones)."""
        available = jax.devices()  # every process's devices (= local ones on one host)
        wanted = self.config.devices
        count = len(available) if wanted == "all" else int(wanted)
        if count > len(available):
            raise ValueError(
                f"devices {wanted}: only {len(available)} "
                f"{available[0].platform} device(s); allowed: 'all' or 1..{len(available)}"
            )
        if jax.process_count() > 1 and count != len(available):
            raise ValueError(
                f"devices {wanted} with {jax.process_count()} processes; allowed: 'all' "
                f"({len(available)}: every process takes part in every program)"
            )
        shape = mesh_shape(self.config.seeds, self.config.num_envs, count)  # checked, or now
        if count == 1:
            return None
        return Mesh(np.array(available[:count]).reshape(shape), ("seeds", "envs"))

    def shardings(self, state) -> TrainState:
        """The ``NamedSharding`` of every leaf of a train state (``None`` on one device):
        per-seed leaves ``[S, ...]`` split over the mesh's seed axis; the per-env ones (env
        states, carries and episode sums ``[S, N, ...]``, replay rows ``[S, N, L, ...]``)
        also over its env axis; the agent's parameters and optimiser states, the rng and
        the step are replicated along the env axis (XLA inserts the collectives: an update
        gathers its sampled batch from every env shard)."""
        if self.mesh is None:
            return None
        n = self.config.num_envs
        seeds = NamedSharding(self.mesh, PartitionSpec("seeds"))
        per_env = NamedSharding(self.mesh, PartitionSpec("seeds", "envs"))

        def env_axis(x):
            return per_env if x.ndim >= 2 and x.shape[1] == n else seeds

        def buffers(tree):
            def one(node):
                if isinstance(node, replay.ReplayState):
                    return node.replace(
                        data=jax.tree.map(env_axis, node.data),
                        head=seeds,
                        size=seeds,
                    )
                return seeds

            return jax.tree.map(one, tree, is_leaf=lambda x: isinstance(x, replay.ReplayState))

        s = state.seeds
        return TrainState(
            step=NamedSharding(self.mesh, PartitionSpec()),
            seeds=s.replace(
                agent=jax.tree.map(lambda _: seeds, s.agent),
                buffer=buffers(s.buffer),
                env_state=jax.tree.map(env_axis, s.env_state),
                carry=jax.tree.map(env_axis, s.carry),
                rng=jax.tree.map(lambda _: seeds, s.rng),
                episode_return=env_axis(s.episode_return),
                episode_success=env_axis(s.episode_success),
            ),
        )

    def place(self, state: TrainState) -> TrainState:
        """Put a host (or one-device) ``state`` on the devices (:meth:`shardings`); with
        several processes every process holds the same full state (the init is
        deterministic) and contributes its devices' slices."""
        if self.mesh is None:
            return jax.device_put(state)
        if jax.process_count() == 1:
            return jax.device_put(state, self.shardings(state))

        def global_array(x, sharding):
            host = np.asarray(x)
            return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])

        return jax.tree.map(global_array, state, self.shardings(state))

    def abstract_state(self, rng: jax.Array) -> TrainState:
        """``jax.ShapeDtypeStruct`` leaves of the train state, with their shardings on a
        mesh (what a multi-process checkpoint restores into)."""
        like = jax.eval_shape(self.init, rng)
        shardings = self.shardings(like)
        if shardings is None:
            return like
        return jax.tree.map(
            lambda x, sh: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sh), like, shardings
        )

    def compiled(
        self,
        state: TrainState,
        partial: bool = False,
        evaluation: bool = True,
        full: bool = True,
        group: int = 1,
    ):
        """Ahead-of-time compiled ``(run_interval, evaluate)`` for states like ``state``,
        compiled once per :class:`Programs` and reused by every later call.

        ``run_interval(state, n)`` runs a full interval (``n == interval_steps``, the common
        case) as a fixed-length ``scan``, which XLA can schedule without reading a loop bound
        back from the device; any other ``n`` (the last interval of a run, the first after a
        resume) goes to a ``fori_loop`` program with a traced bound, compiled on first use or
        here with ``partial=True``. Both run the same step function, so the split never
        changes the result. ``evaluation=False`` skips the evaluation program (benchmarks;
        the second element is then ``None`` until a later call compiles it); ``full=False``
        defers the full-interval program to its first use (a run shorter than one interval
        never needs it). ``group`` > 1 (``eval_group``): the evaluation is
        :meth:`_evaluate_group` for that many snapshots, called as ``evaluate(snapshots,
        keys [G, 2])``. The programs are lowered one after the other and compiled in
        parallel threads, meant for the GPU host's spare cores (compile dominates a short
        GPU run's wall time; whether the threads shorten it there is not yet measured).
        """
        todo = {}
        if full and self._full is None:
            todo["_full"] = self.interval_full.lower(state)
        if evaluation and group == 1 and self._evaluate_compiled is None:
            todo["_evaluate_compiled"] = self.evaluate.lower(state.seeds.agent, self.eval_key(0))
        if evaluation and group > 1 and group not in self._group_compiled:
            key = self.eval_key(0)
            keys = jax.ShapeDtypeStruct((group, *key.shape), key.dtype)
            snapshots = (state.seeds.agent,) * group  # their shapes and shardings
            todo[("group", group)] = self.evaluate_group.lower(snapshots, keys)
        if partial and self._partial is None:
            todo["_partial"] = self.interval.lower(state, jnp.int32(1))
        if len(todo) > 1:
            with ThreadPoolExecutor(len(todo)) as pool:
                done = dict(
                    zip(todo, pool.map(lambda low: low.compile(), todo.values()), strict=True)
                )
        else:
            done = {name: low.compile() for name, low in todo.items()}
        for name, program in done.items():
            if isinstance(name, tuple):
                self._group_compiled[name[1]] = program
            else:
                setattr(self, name, program)

        def run_interval(state, n: int):
            if n == self.config.interval_steps:
                if self._full is None:
                    self._full = self.interval_full.lower(state).compile()
                return self._full(state)
            if self._partial is None:
                self._partial = self.interval.lower(state, jnp.int32(1)).compile()
            return self._partial(state, jnp.int32(n))

        if group > 1:
            return run_interval, self._group_compiled.get(group)
        return run_interval, self._evaluate_compiled

    # --- init ---------------------------------------------------------------------------
    def _init_seed(self, key: jax.Array) -> SeedState:
        cfg, n = self.config, self.config.num_envs
        k_agent, k_env, k_run = jax.random.split(key, 3)
        agent_state = self.agent.create(k_agent, self.env)
        env_state = self.wrapped.reset(jax.random.split(k_env, n))
        if cfg.stagger_resets:  # its own key: the unstaggered streams stay as they were
            from envs import stagger_episodes

            k_stagger = jax.random.fold_in(key, STAGGER_SALT)  # `key` is split 3 ways only
            env_state = stagger_episodes(
                env_state, k_stagger, self.env.episode_length, stagger_grid(self.agent)
            )
        carry = self.agent.init_carry(agent_state, env_state)
        _, example, _ = self.agent.observe(
            agent_state, carry, env_state, self._zero_action(), env_state
        )
        return SeedState(
            agent=agent_state,
            buffer=self.agent.init_buffer(example, cfg.capacity_per_env),
            env_state=env_state,
            carry=carry,
            rng=k_run,
            episode_return=jnp.zeros(n),
            episode_success=jnp.zeros(n),
        )

    def _zero_action(self):
        return jnp.zeros((self.config.num_envs, self.env.action_size), jnp.float32)

    def _init(self, rng: jax.Array) -> TrainState:
        keys = jax.random.split(rng, self.config.seeds)
        return TrainState(step=jnp.zeros((), jnp.int32), seeds=jax.vmap(self._init_seed)(keys))

    # --- one training step of one seed --------------------------------------------------
    def _update_metrics_shape(self, seed: SeedState):
        _, metrics = jax.eval_shape(
            functools.partial(self.agent.update, num_updates=1, env_steps=jnp.int32(0)),
            seed.agent,
            seed.buffer,
            jax.random.PRNGKey(0),
        )
        return metrics

    def _rollout_info_shape(self, seed: SeedState):
        _, _, info = jax.eval_shape(
            self.agent.observe,
            seed.agent,
            seed.carry,
            seed.env_state,
            self._zero_action(),
            seed.env_state,
        )
        return info

    def _seed_act(self, step: jax.Array, s: SeedState):
        """One seed's actions ``[N, A]`` for its ``N`` envs, its new carry and keys."""
        rng, k_act, k_update = jax.random.split(s.rng, 3)
        env_steps = step * self.config.num_envs
        action, carry = self.agent.act(s.agent, s.carry, s.env_state, k_act, env_steps)
        return action, carry, rng, k_update

    def _seed_learn(self, step, s: SeedState, action, carry, rng, k_update, next_state):
        """One seed's buffer write, updates and counters after its env step."""
        cfg, agent, n = self.config, self.agent, self.config.num_envs
        env_steps = step * n
        carry, item, info = agent.observe(s.agent, carry, s.env_state, action, next_state)
        buffer = agent.store(s.buffer, item)

        zeros = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), self._update_metrics_shape(s))

        def learn(agent_state):
            agent_state, m = agent.update(
                agent_state, buffer, k_update, cfg.updates_per_step, env_steps
            )
            return agent_state, m, jnp.float32(cfg.updates_per_step)

        def wait(agent_state):
            return agent_state, zeros, jnp.float32(0.0)

        # `step` is unbatched under the seed vmap, so on the CPU this stays a real conditional.
        warm = env_steps + n >= cfg.learning_starts
        agent_state, update_metrics, n_updates = branch(warm, learn, wait, s.agent)

        episode_return, episode_success, finished = episode_totals(
            s.episode_return, s.episode_success, next_state
        )
        out = {
            **{k: v * (n_updates > 0) for k, v in update_metrics.items()},
            "update_steps": (n_updates > 0).astype(jnp.float32),
            "updates": n_updates,
            **finished,
            **{k: jnp.sum(v) for k, v in info.items()},
        }
        new = s.replace(
            agent=agent_state,
            buffer=buffer,
            env_state=next_state,
            carry=carry,
            rng=rng,
            episode_return=episode_return,
            episode_success=episode_success,
        )
        return new, out

    def _step_all(self, step: jax.Array, seeds: SeedState):
        """One training step of every seed: ``seeds`` has a leading axis ``[S]``.

        Acting and learning are vmapped over seeds; the env step is not: it runs once over
        all ``S × N`` envs as one flat batch. Under a seed vmap the auto-reset's ``cond`` ("is
        any episode over?") would get a batched predicate and XLA would compute every reset
        and select over the whole ``mjx.Data`` at each step (+7.6 % of an N = 2048 Ant step on
        the CPU, BENCHMARKS.md "Trainer"); flat, it stays a real conditional.
        """
        per_seed = functools.partial(jax.vmap, in_axes=(None, 0, 0, 0, 0, 0, 0))
        action, carry, rng, k_update = jax.vmap(self._seed_act, in_axes=(None, 0))(step, seeds)
        s, n = self.config.seeds, self.config.num_envs
        flat = lambda x: x.reshape((s * n, *x.shape[2:]))  # noqa: E731
        next_state = self.wrapped.step(jax.tree.map(flat, seeds.env_state), flat(action))
        next_state = jax.tree.map(lambda x: x.reshape((s, n, *x.shape[1:])), next_state)
        return per_seed(self._seed_learn)(step, seeds, action, carry, rng, k_update, next_state)

    def _interval_body(self, state: TrainState):
        # Per-seed sums of the update metrics and episode counters (shapes known without
        # tracing the env step a second time).
        one_seed = jax.tree.map(lambda x: x[0], state.seeds)
        keys = [
            *self._update_metrics_shape(one_seed),
            *STEP_COUNTERS,
            *self._rollout_info_shape(one_seed),
        ]
        acc0 = {k: jnp.zeros(self.config.seeds, jnp.float32) for k in keys}

        def body(carry):
            state, acc = carry
            seeds, out = self._step_all(state.step, state.seeds)
            acc = jax.tree.map(lambda a, o: a + o.astype(jnp.float32), acc, out)
            return state.replace(step=state.step + 1, seeds=seeds), acc

        return body, acc0

    def _constrain(self, state: TrainState) -> TrainState:
        """On a mesh, pin the loop carry ``state`` to :meth:`shardings` (the programs'
        in/out shardings fix their ends, this keeps the layout in between); a no-op on one
        device."""
        if self.mesh is None:
            return state
        return jax.lax.with_sharding_constraint(state, self.shardings(state))

    def _interval(self, state: TrainState, n_steps: jax.Array):
        body, acc0 = self._interval_body(state)
        return jax.lax.fori_loop(0, n_steps, lambda _, c: self._carry(body(c)), (state, acc0))

    def _interval_full(self, state: TrainState):
        body, acc0 = self._interval_body(state)
        carry, _ = jax.lax.scan(
            lambda c, _: (self._carry(body(c)), None),
            (state, acc0),
            None,
            length=self.config.interval_steps,
        )
        return carry

    def _carry(self, carry):
        state, acc = carry
        return self._constrain(state), acc

    # --- evaluation -----------------------------------------------------------------------
    def _evaluate(self, agents, key: jax.Array):
        env, agent, episodes = self.env, self.agent, self.config.eval_episodes
        blocks = has_blocks(env)

        def one_seed(agent_state, key):
            k_fixed, k_random, k_act = jax.random.split(key, 3)
            fixed = jax.vmap(env.reset_eval)(jax.random.split(k_fixed, episodes))
            rand = jax.vmap(env.reset)(jax.random.split(k_random, episodes))
            state = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), fixed, rand)

            def body(carry, k):
                state, agent_carry, ret, reached = carry
                action, agent_carry = agent.act(
                    agent_state, agent_carry, state, k, jnp.int32(0), deterministic=True
                )
                next_state = jax.vmap(env.step)(state, action)
                agent_carry, item, _ = agent.observe(
                    agent_state, agent_carry, state, action, next_state
                )
                reached = jnp.maximum(reached, next_state.metrics["success"])
                trace = agent.trace(agent_carry, item)
                if trace:
                    trace["xy"] = robot_xy(next_state)
                    if blocks:  # Push, Fall: where the agent put the block [2E, B, 2]
                        trace["block_xy"] = jax.vmap(env.block_xy)(next_state.pipeline_state.qpos)
                return (next_state, agent_carry, ret + next_state.reward, reached), trace

            agent_carry = agent.init_carry(agent_state, state)
            init = (state, agent_carry, jnp.zeros(2 * episodes), jnp.zeros(2 * episodes))
            keys = jax.random.split(k_act, env.episode_length)
            (_, _, ret, reached), trace = jax.lax.scan(body, init, keys)
            summary = {
                "success_eval_goal": jnp.mean(reached[:episodes]),
                "success_random_goal": jnp.mean(reached[episodes:]),
                "return_eval_goal": jnp.mean(ret[:episodes]),
                "return_random_goal": jnp.mean(ret[episodes:]),
            }
            return summary, trace

        keys = jax.random.split(key, jax.tree.leaves(agents)[0].shape[0])
        return jax.vmap(one_seed)(agents, keys)

    def _evaluate_group(self, snapshots: tuple, keys: jax.Array):
        """:meth:`_evaluate` of G agent snapshots (a tuple of ``[S, ...]`` pytrees) with their
        own keys ``[G, 2]``, batched: ``(metrics [G, S], traces [G, S, ...])``. Each
        snapshot's episodes are those :meth:`_evaluate` runs for it alone."""
        agents = jax.tree.map(lambda *xs: jnp.stack(xs), *snapshots)
        return jax.vmap(self._evaluate)(agents, keys)

    def eval_key(self, env_steps: int) -> jax.Array:
        """Evaluation's own key: independent of the training stream."""
        base = jax.random.fold_in(jax.random.PRNGKey(self.config.seed), EVAL_SALT)
        return jax.random.fold_in(base, env_steps)


def episode_totals(episode_return, episode_success, next_state):
    """The training episodes' running totals after one env step, and what the episodes that
    just ended add to the interval's log.

    ``episode_return``/``episode_success`` ``[N]``: the return so far and whether success was
    reached so far; ``next_state``: the auto-reset env state after the step (its ``reward``,
    ``done`` and ``metrics["success"]`` are the step's, before the reset). Returns
    ``(episode_return, episode_success, sums)``: the totals carried into the next step (0
    where an episode ended) and ``sums = {"episodes", "return_sum", "success_sum"}`` over
    the ended episodes, the step's own reward and success included.
    """
    done = next_state.done
    ret = episode_return + next_state.reward
    reached = jnp.maximum(episode_success, next_state.metrics["success"])
    sums = {
        "episodes": jnp.sum(done),
        "return_sum": jnp.sum(ret * done),
        "success_sum": jnp.sum(reached * done),
    }
    return ret * (1.0 - done), reached * (1.0 - done), sums


def forecast_interval_s(step_s: float, overhead_s: float, steps: int) -> float:
    """``--time-limit``'s forecast of an interval of ``steps`` training steps: the previous
    interval's seconds per step times ``steps``, plus its fixed part (evaluation, logs,
    checkpoint), which does not grow with the steps. Scaling the previous interval's whole
    time instead would forecast a full interval after a short one (a resume inside an
    interval) as nearly free."""
    return step_s * steps + overhead_s


def gather(tree):
    """Host copies (NumPy) of a pytree of arrays; with several processes every process gets
    the whole of each global array (``process_allgather``), not only its own slices."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def has_blocks(env) -> bool:
    """Whether ``env`` is a maze with movable blocks (Push, Fall), whose centres
    ``env.block_xy(qpos)`` ``[B, 2]`` the evaluation traces record."""
    maze = getattr(env, "maze", None)
    return bool(getattr(maze, "blocks", None)) and hasattr(env, "block_xy")


def robot_xy(state) -> jax.Array:
    """The robot's true x, y ``[..., 2]`` (also for image observations, whose x, y are 0)."""
    physics = state.pipeline_state
    return (physics.qpos if hasattr(physics, "qpos") else physics)[..., :2]


def _finite_or_raise(sums: dict, keys, env_steps: int, last_good: int | None) -> None:
    for key in keys:
        if key in sums and not np.all(np.isfinite(sums[key])):
            bad = [int(i) for i in np.flatnonzero(~np.isfinite(sums[key]))]
            where = (
                f"last good checkpoint at env step {last_good}"
                if last_good is not None
                else ("no checkpoint was written yet")
            )
            raise TrainingDiverged(
                f"non-finite {key} in the interval ending at env step {env_steps} "
                f"(seed {', '.join(map(str, bad))}); stopped, {where}"
            )


def _rows(config, agent, env_steps, sums, evals, sps, wall):
    rows = []
    for s in range(config.seeds):
        eps = float(sums["episodes"][s])

        def mean(key, count="update_steps", s=s):
            n = float(sums[count][s]) if count in sums else 0.0
            return float(sums[key][s]) / n if (key in sums and n > 0) else math.nan

        agent_columns = {}
        for k in agent.LOG_COLUMNS:
            if k in agent.ROLLOUT_MEANS:
                agent_columns[k] = mean(*agent.ROLLOUT_MEANS[k])
            else:
                agent_columns[k] = mean(k, agent.METRIC_COUNTS.get(k, "update_steps"))
        rows.append(
            {
                "env_steps": env_steps,
                "seed": config.seed + s,
                **{k: float(v[s]) for k, v in evals.items()},
                "train_return": float(sums["return_sum"][s]) / eps if eps else math.nan,
                "train_success": float(sums["success_sum"][s]) / eps if eps else math.nan,
                **agent_columns,
                "updates": float(sums["updates"][s]),
                "env_steps_per_s": sps,
                "wall_s": wall,
            }
        )
    return rows


def make_train(config: TrainConfig, env=None, agent=None):
    """``train(rng=None, run_dir=None, progress=False, log=print, steps=None,
    time_limit=None, stop_when=None, eval_group=None) → (TrainState, rows)``; ``steps``,
    ``time_limit`` and ``eval_group`` override the config's (same compiled training
    programs). ``stop_when(rows) → bool``, called on each interval's rows (one per seed)
    after its evaluation (all but the last interval's, which ends the run anyway), ends the
    run there when it returns True (with a checkpoint where there is a ``run_dir``), e.g.
    once a learning check has passed; with ``eval_group`` G > 1 it is called when a group
    is evaluated, so the run stops at the group's end.
    ``train.stopped_early`` is set after each call: True when the time limit or
    ``stop_when`` ended it before ``steps``.

    Without ``run_dir`` nothing is written. With it: ``config.json``, ``metrics.csv``,
    TensorBoard events and orbax checkpoints go there, and an existing checkpoint is resumed.
    ``rng`` defaults to ``PRNGKey(config.seed)``; seed ``i`` uses ``split(rng, seeds)[i]``.
    """
    programs = Programs(config, env, agent)

    def train(
        rng=None,
        run_dir=None,
        progress: bool = False,
        log=print,
        steps=None,
        time_limit=None,
        stop_when=None,
        eval_group=None,
    ):
        cfg = config if steps is None else dataclasses.replace(config, steps=steps)
        if eval_group is not None:
            cfg = dataclasses.replace(cfg, eval_group=eval_group)
            cfg.validate()
        group = cfg.eval_group
        limit = cfg.time_limit if time_limit is None else time_limit
        lead = jax.process_index() == 0  # the one process that logs and writes files
        if not lead:
            log, progress = (lambda *_: None), False
        train.stopped_early = False
        rng = jax.random.PRNGKey(cfg.seed) if rng is None else rng
        n_envs, total, per_interval = cfg.num_envs, cfg.train_steps, cfg.interval_steps
        if total * n_envs != cfg.steps:
            log(
                f"steps {cfg.steps} rounded up to {total * n_envs} "
                f"({total} training steps x {n_envs} envs)"
            )
        checkpointer = run_log = None
        state = None
        last_ckpt = None
        t_compile = t_call = time.perf_counter()
        if run_dir is not None:
            run_dir = Path(run_dir)
            run_dir.mkdir(parents=True, exist_ok=True)
            checkpointer = Checkpointer(run_dir / "checkpoints")
            last_ckpt = checkpointer.latest_step()
            if last_ckpt is not None:
                state, meta = checkpointer.restore(programs.abstract_state(rng), last_ckpt)
                if jax.process_count() == 1:  # several processes: restored onto the mesh
                    state = programs.place(state)
                log(f"resumed {run_dir} from env step {meta['env_steps']}")
            if lead:
                with open(run_dir / "config.json.tmp", "w") as f:
                    json.dump(cfg.to_dict(), f, indent=2)
                os.replace(run_dir / "config.json.tmp", run_dir / "config.json")
                from hlps_jax.logs import RunLog

                run_log = RunLog(
                    run_dir,
                    None if last_ckpt is None else last_ckpt * n_envs,
                    columns=log_columns(programs.agent),
                )
        if state is None:
            state = programs.init(rng)
            if cfg.init_from:
                state = transfer(programs, state, cfg)
                log(f"encoder, GP layer and low level initialised from {cfg.init_from}")
            state = programs.place(state)
        step = int(state.step)
        # A partial interval comes at a resume inside an interval or at an uneven end.
        partial = step % per_interval != 0 or total % per_interval != 0
        # ... and a full one only if some interval of this call runs whole.
        full = -(-step // per_interval) * per_interval + per_interval <= total
        interval, evaluate = programs.compiled(state, partial=partial, full=full, group=group)
        cache = jax.config.jax_enable_compilation_cache and jax.config.jax_compilation_cache_dir
        log(
            f"compiled in {time.perf_counter() - t_compile:.1f} s"
            + (f" (XLA compilation cache: {cache})" if cache else "")
        )
        one_seed = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), state.seeds)
        # Losses first, so a divergence is reported by the term where it shows first.
        metric_keys = sorted(
            programs._update_metrics_shape(one_seed), key=lambda k: "loss" not in k
        )
        metric_keys.sort(key=lambda k: "critic_loss" not in k)

        rows_all = []
        bar = _progress(progress, total * n_envs, step * n_envs)
        t_start = time.perf_counter()
        intervals_done = 0
        # --time-limit's forecast of the next interval, from the previous one: its training
        # seconds per step (the interval may have been short: a resume, an uneven end), its
        # fixed part (logs, checkpoint) and the last evaluation's seconds (reserved for the
        # evaluation that follows the next interval, with eval_group > 1 that of the
        # intervals still waiting). None before the first interval.
        step_s = overhead_s = eval_s = None
        # eval_group > 1: (env steps, agents' copy, sums, env steps/s, wall s) of the
        # intervals whose evaluation waits for their group.
        pending = []
        stop_requested = False

        def save_unless_saved(state, step, last_ckpt):
            """An early stop's checkpoint (none if this step has one); the new latest step."""
            if checkpointer is None or last_ckpt == step:
                return last_ckpt
            checkpointer.save(step, state, {"env_steps": step * n_envs, "step": step})
            return step

        def evaluate_pending():
            """Evaluate the waiting intervals (one program call), then write their rows in
            order; returns the seconds it took. Sets ``stop_requested`` when ``stop_when``
            accepts a row group."""
            nonlocal stop_requested
            t_eval = time.perf_counter()
            keys = [np.asarray(programs.eval_key(p[0])) for p in pending]
            if group == 1:
                results = [gather(evaluate(pending[0][1], keys[0]))]
            else:
                pad = group - len(pending)  # a short group: the last copy again, discarded
                snaps = tuple([p[1] for p in pending] + [pending[-1][1]] * pad)
                evals, traces = gather(evaluate(snaps, np.stack(keys + [keys[-1]] * pad)))
                results = [
                    jax.tree.map(lambda x, g=g: x[g], (evals, traces)) for g in range(len(pending))
                ]
            call_s = time.perf_counter() - t_eval
            for (env_steps, _, sums, sps, wall), (evals, traces) in zip(
                pending, results, strict=True
            ):
                if run_dir is not None and traces and lead:
                    _save_latents(run_dir / "latents", env_steps, cfg, traces)
                if wall is None:  # eval_group 1: the row's time includes its evaluation
                    wall = time.perf_counter() - t_start
                rows = _rows(cfg, programs.agent, env_steps, sums, evals, sps, wall)
                rows_all.extend(rows)
                if run_log is not None:
                    run_log.write(rows)
                success = np.mean([r["success_eval_goal"] for r in rows])
                if bar is not None:
                    bar.update(env_steps, sps, success)
                else:
                    log(
                        f"env steps {env_steps:>9d}  {sps:8.0f} steps/s  "
                        f"eval success {success:.2f} (mean of {cfg.seeds} seeds)"
                        + _progress_extras(rows)
                    )
                if stop_when is not None and env_steps < total * n_envs and stop_when(rows):
                    stop_requested = True
            if group > 1:  # what a group costs, measured in the run (G = 1 logs no line)
                log(
                    f"evaluated {len(pending)} of {group} intervals (env steps "
                    f"{pending[0][0]}-{pending[-1][0]}) in one call: {call_s:.1f} s, rows and "
                    f"latents written in {time.perf_counter() - t_eval - call_s:.1f} s"
                )
            pending.clear()
            return time.perf_counter() - t_eval

        try:
            while step < total:
                n = min((step // per_interval + 1) * per_interval, total) - step
                t0 = time.perf_counter()
                if limit and step_s is not None:
                    predicted = forecast_interval_s(step_s, overhead_s + eval_s, n)
                    stop = t0 - t_call + predicted > limit
                    if jax.process_count() > 1:  # one decision (process 0's clock) for all
                        from jax.experimental import multihost_utils

                        stop = bool(multihost_utils.broadcast_one_to_all(np.bool_(stop)))
                    if stop:
                        if pending:  # their evaluation was reserved in the forecast
                            evaluate_pending()
                        # Logged after the rows it stops behind (their evaluation is in the
                        # forecast) and before the checkpoint's save, which can take seconds
                        # (10 seeds' buffers): a command killed during the save still shows
                        # why it stopped.
                        log(
                            f"time limit {limit:g} s: stopped at env step {step * n_envs} of "
                            f"{total * n_envs} (the next interval would end at "
                            f"{t0 - t_call + predicted:.0f} s); run the same command to resume"
                        )
                        t_save = time.perf_counter()
                        if save_unless_saved(state, step, last_ckpt) != last_ckpt:
                            last_ckpt = step
                            log(
                                f"checkpoint at env step {step * n_envs} saved in "
                                f"{time.perf_counter() - t_save:.1f} s"
                            )
                        train.stopped_early = True
                        break
                state, sums = interval(state, n)
                sums = gather(sums)
                dt = time.perf_counter() - t0
                step += n
                env_steps = step * n_envs
                try:
                    _finite_or_raise(
                        sums,
                        metric_keys,
                        env_steps,
                        None if last_ckpt is None else last_ckpt * n_envs,
                    )
                except TrainingDiverged:
                    if pending:  # the intervals before it, as G = 1 would have written them
                        evaluate_pending()
                    raise
                sps = n * n_envs * cfg.seeds / dt
                if group == 1:  # evaluated now, on the state itself
                    pending.append((env_steps, state.seeds.agent, sums, sps, None))
                else:  # a copy: the next interval takes the state
                    agents = programs.snapshot(state.seeds.agent)
                    pending.append((env_steps, agents, sums, sps, time.perf_counter() - t_start))
                intervals_done += 1
                save = checkpointer is not None and (
                    intervals_done % cfg.checkpoint_every == 0 or step == total
                )
                # A group is evaluated when full, at the end, before a checkpoint, and after
                # the first interval (which measures an evaluation for the forecast).
                spent_s = 0.0
                if len(pending) >= group or step == total or save or eval_s is None:
                    spent_s = eval_s = evaluate_pending()
                if save:
                    checkpointer.save(step, state, {"env_steps": env_steps, "step": step})
                    last_ckpt = step
                step_s, overhead_s = dt / n, time.perf_counter() - t0 - dt - spent_s
                if stop_requested and step < total:
                    last_ckpt = save_unless_saved(state, step, last_ckpt)
                    log(f"stop_when: stopped at env step {env_steps} of {total * n_envs}")
                    train.stopped_early = True
                    break
        finally:
            if bar is not None:
                bar.close()
            if run_log is not None:
                run_log.close()
            if checkpointer is not None:
                checkpointer.close()
        return state, rows_all

    train.programs = programs
    train.stopped_early = False
    return train


def _run_dir(config: TrainConfig, name: str) -> Path:
    path = Path(name)
    return path if (path.is_absolute() or "/" in name) else Path(config.runs_dir) / name


def check_init_from(config: TrainConfig):
    """``(source config, latest step, its checkpoints directory)`` of ``config.init_from``,
    or a ``ValueError`` saying what is missing."""
    source = _run_dir(config, config.init_from)
    if not (source / "config.json").exists():
        raise ValueError(
            f"init_from {config.init_from!r}: no run at {source} (config.json missing)"
        )
    src_cfg = read_config(source / "config.json")
    if src_cfg.agent not in HIERARCHICAL:
        raise ValueError(
            f"init_from {config.init_from!r} is a {src_cfg.agent} run; allowed: a run of "
            f"{', '.join(HIERARCHICAL)}"
        )
    step = latest_step(source / "checkpoints")
    if step is None:
        raise ValueError(f"init_from {config.init_from!r}: no checkpoint in {source}")
    return src_cfg, step, source / "checkpoints"


def transfer(programs: Programs, state: TrainState, config: TrainConfig) -> TrainState:
    """Initialise the encoder, the GP layer and the low-level SAC learner (actor, critics, α,
    optimiser states) of every seed from the latest checkpoint of the HLPS run
    ``config.init_from`` (seed ``i`` from its seed ``i mod S``); the high level, the buffers
    and the envs stay fresh. The Kalman carries restart with the transferred φ.

    Raises ``ValueError`` when the source is missing, is not an HLPS run, or its networks do
    not fit (another robot, latent size or hidden sizes).
    """
    src_cfg, step, source = check_init_from(config)
    src = Programs(src_cfg)
    with Checkpointer(source, create=False) as ckpt:
        restored, _ = ckpt.restore(jax.eval_shape(src.init, jax.random.PRNGKey(0)), step)
    old = restored.seeds.agent
    pick = np.arange(config.seeds) % src_cfg.seeds
    moved = {
        "encoder_params": old.encoder_params,
        "encoder_opt": old.encoder_opt,
        "gp": old.gp,
        "gp_opt": old.gp_opt,
        "low": old.low,
    }
    agent = state.seeds.agent
    for name, tree in moved.items():
        want = jax.tree.map(lambda x: x.shape, getattr(agent, name))
        tree = jax.tree.map(lambda x: jnp.asarray(x)[pick], tree)
        got = jax.tree.map(lambda x: x.shape, tree)
        if jax.tree.structure(want) != jax.tree.structure(got) or want != got:
            raise ValueError(
                f"init_from {config.init_from!r}: its {name} does not fit this run "
                f"(source {src_cfg.task}, shapes differ); allowed: a run with the same robot, "
                "latent size and network sizes"
            )
        agent = agent.replace(**{name: tree})
    carry = jax.jit(jax.vmap(programs.agent.init_carry))(agent, state.seeds.env_state)
    return state.replace(seeds=state.seeds.replace(agent=agent, carry=carry))


def log_columns(agent) -> tuple[str, ...]:
    """``metrics.csv`` columns for an agent: evaluation, training episodes, the agent's own
    metrics, throughput."""
    from hlps_jax.logs import BASE_COLUMNS, TAIL_COLUMNS

    return (*BASE_COLUMNS, *agent.LOG_COLUMNS, *TAIL_COLUMNS)


def _save_latents(directory: Path, env_steps: int, config: TrainConfig, traces: dict) -> None:
    """One ``.npz`` per seed and evaluation: the agent's per-step traces ``[T, 2E, ...]``
    (HLPS: ``z``, ``subgoal``, ``xy``, and ``block_xy`` ``[T, 2E, B, 2]`` in a maze with
    movable blocks; episodes ``[:E]`` on the eval goal, ``[E:]`` random)."""
    directory.mkdir(parents=True, exist_ok=True)
    for s in range(config.seeds):
        path = directory / f"step{env_steps:09d}_seed{config.seed + s}.npz"
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, **{k: np.asarray(v[s]) for k, v in traces.items()})
        os.replace(tmp, path)


class _Bar:
    def __init__(self, total, done):
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        self.progress = Progress(
            TextColumn("[bold]train"),
            BarColumn(),
            TextColumn("{task.completed:,.0f}/{task.total:,.0f} env steps"),
            TextColumn("{task.fields[sps]:>8,.0f} steps/s"),
            TextColumn("success {task.fields[success]}"),
            TimeRemainingColumn(),
        )
        self.progress.start()
        self.task = self.progress.add_task("train", total=total, completed=done, sps=0, success="-")

    def update(self, done, sps, success):
        self.progress.update(self.task, completed=done, sps=sps, success=f"{success:.2f}")

    def close(self):
        self.progress.stop()


def _progress_extras(rows) -> str:
    """Learning signals worth a glance before success rates move (HLPS: the representation
    loss and how close the low level gets to its subgoals), means over seeds."""
    parts = []
    for key, label in (
        ("train_success", "train success"),
        ("repr_loss", "repr loss"),
        ("subgoal_distance", "|z-g| at segment end"),
    ):
        values = [r[key] for r in rows if key in r and math.isfinite(r[key])]
        if values:
            parts.append(f"{label} {np.mean(values):.3f}")
    return ("  " + "  ".join(parts)) if parts else ""


def _progress(enabled, total, done):
    return _Bar(total, done) if enabled else None


def check_resumable(config: TrainConfig, run_dir: Path) -> None:
    """Raise ``ValueError`` if ``run_dir`` holds a run whose configuration differs from
    ``config`` in anything but how it runs: ``steps``, the time limit, the devices, and
    ``env.dof_padding`` (an inert DOF: a GPU run of Push resumes on the CPU with
    ``--env.dof-padding always``). A run without a checkpoint has nothing to resume (it
    starts over, its config.json and metrics rewritten), so any configuration may take it
    over: e.g. a corrected ``--init-from`` after a source that did not fit."""
    path = run_dir / "config.json"
    if not path.exists() or latest_step(run_dir / "checkpoints") is None:
        return
    saved = read_config(path)
    ignored = ("steps", "run", "runs_dir", "time_limit", "devices", "distributed", "eval_group")
    ignored += ("env.dof_padding",)
    diff = [k for k in changed_fields(saved, config) if k not in ignored]
    if diff:
        raise ValueError(
            f"run {config.run_name!r} exists at {run_dir} with different {', '.join(diff)}; "
            "allowed: the same options (any steps, time limit, devices, distributed, "
            "eval group, env.dof_padding) to resume, or a new --run"
            + (
                f" (the saved run has --env.wall-contacts {saved.env.wall_contacts}; Push and "
                "Fall runs from before the option read back as torso_feet)"
                if "env.wall_contacts" in diff
                else ""
            )
        )


def init_distributed() -> None:
    """``jax.distributed.initialize`` from ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``
    and ``JAX_PROCESS_ID`` where set (else JAX's cluster detection); CPU collectives over
    gloo, so that CPU processes (the tests) can run the same programs as GPU hosts."""
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    kwargs = {}
    for name, key in (("num_processes", "JAX_NUM_PROCESSES"), ("process_id", "JAX_PROCESS_ID")):
        if os.environ.get(key):
            try:
                kwargs[name] = int(os.environ[key])
            except ValueError:
                raise ValueError(f"{key}={os.environ[key]!r}; allowed: an integer") from None
    try:
        jax.distributed.initialize(**kwargs)
    except (RuntimeError, ValueError) as err:
        raise ValueError(
            f"jax.distributed.initialize failed ({err}); allowed: JAX_COORDINATOR_ADDRESS "
            "(host:port of process 0), JAX_NUM_PROCESSES and JAX_PROCESS_ID set in every "
            "process, or a cluster that JAX detects"
        ) from None


def import_envs():
    """The ``envs`` package, imported with MJX's "Failed to import warp" lines (``print``s of
    ``mujoco.mjx.warp``, where the optional Warp backend is absent) sent to stderr, so that a
    command's stdout holds only its own output (``--show-config``'s JSON)."""
    import contextlib

    with contextlib.redirect_stdout(sys.stderr):
        import envs
    return envs


def main(argv=None) -> int:
    envs = import_envs()
    config, args = parse_args(argv, envs.names())
    if args.show_config:
        print(json.dumps(config.to_dict(), indent=2, default=list))
        return 0
    run_dir = Path(config.runs_dir) / config.run_name
    try:
        if config.distributed:
            init_distributed()
        check_resumable(config, run_dir)
        if config.init_from and latest_step(run_dir / "checkpoints") is None:
            check_init_from(config)  # resuming needs no source: the checkpoint holds it all
        env = make_env(config)
        train = make_train(config, env)
    except ValueError as err:
        sys.stderr.write(f"python -m hlps_jax.train: error: {err}\n")
        return 2
    lead = jax.process_index() == 0
    print(
        f"task {config.task}  agent {config.agent}  seeds {config.seeds}  envs {config.num_envs}  "
        f"updates/step {config.updates_per_step}  batch {config.batch_size}  run {run_dir}"
    )
    try:
        train(run_dir=run_dir, progress=not args.quiet and sys.stdout.isatty())
        if train.stopped_early:
            if lead:
                print(f"stopped by --time-limit: {run_dir / 'metrics.csv'}; rerun to resume")
            return 0
    except TrainingDiverged as err:
        sys.stderr.write(f"training stopped: {err}\n")
        return 1
    except ValueError as err:  # e.g. --init-from a run whose networks do not fit
        sys.stderr.write(f"python -m hlps_jax.train: error: {err}\n")
        return 2
    if lead:
        print(f"done: {run_dir / 'metrics.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
