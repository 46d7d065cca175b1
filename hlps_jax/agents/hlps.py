"""HLPS (Wang et al., ICML 2024): two-level SAC with probabilistic (GP) subgoal
representations, as pure functions the one-jit trainer runs (paper §3, Algorithm 1).

Representation φ (paper Fig. network): an encoder MLP ``f`` (one hidden layer of 100, ReLU)
maps the state ``s`` (the observation without the env goal) to ``f(s) ∈ ℝ^d``; the latent GP
layer (Matérn-3/2 on raw state distances, learnable γ², ℓ, σ²) turns ``f`` into the latent
``z``, the posterior mean (Eq. batch).

- **Online (rollouts and evaluation alike)**: ``z_t`` is the Kalman filter of the
  state-space GP carried per env (:mod:`hlps_jax.kalman`, Δ = distance between consecutive
  states), restarted at every episode start. The official code uses a window GP in training
  and a (mis-discretised) Kalman filter at evaluation; here both use the same estimator.
- **Stored states (sample time)**: the latent of a stored state is the batch posterior over
  its *window* of T states ending at it, within its episode (:meth:`HLPSAgent.window_latent`).
  The low-level reward and the objective both use it, recomputed with the current φ.

Two levels (both SAC, paper appendix):

- High level every ``k`` steps on ``[s, goal]``: action ``a ∈ [−20, 20]^d`` (relative), subgoal
  ``g = clip(z_t + a, ±200)`` held for ``k`` steps. Its transition
  ``(s_t‖G, a, Σ r_env, s_{t+k}‖G, discount)`` is written at the segment's end. Uniform random
  actions for the first ``high_random_steps`` env steps.
- Low level every step on ``[s, g]``, intrinsic reward ``−‖z(s_{t+1}) − g‖₂`` (its SAC's
  ``reward_scale`` is the paper's 0.1).

Learning (Algorithm 1), with N envs per training step of the trainer: per env step one
low-level SAC update and one encoder step (``hlps_loss``, Eq. objective, on triplets
(s_i, s_{i+1}, s_{i+k})); one high-level SAC update per ``k`` env steps; one GP
hyper-parameter step per ``gp_every`` (m) env steps — the counts per training step are
``⌊(e + N)/p⌋ − ⌊e/p⌋`` at env step ``e``, so every period is exact in env steps.

Requires fixed-length episodes (the env's ``done`` is its time limit, as in every task here):
all envs of a seed then start their segments together, and the high-level buffer writes one
column of N segment transitions at a time (:func:`hlps_jax.replay.insert_if`).
"""

from __future__ import annotations

import dataclasses
import math
import types

import jax
import jax.numpy as jnp
import optax
from flax import struct

from hlps_jax import kalman, networks, replay, sac
from hlps_jax.control import branch, repeat
from hlps_jax.gp import GPParams, batch_posterior, safe_norm
from hlps_jax.objective import hlps_loss
from hlps_jax.sac import SACConfig
from hlps_jax.types import Transition

FAR = 1.0e4  # masked window states are moved this far apart: their kernel entries are exactly 0


@dataclasses.dataclass(frozen=True)
class HLPSConfig:
    """HLPS hyper-parameters (paper appendix; the rest from the official code).

    ``k``: subgoal interval, also the triplet offset (paper k = 50). ``gp_every``: m, env steps
    per GP hyper-parameter step (100). ``window``: T, states per batch-posterior window (3).
    ``latent_dim``: d (2). ``high_action_range``: the relative subgoal box (20, official
    ``abs_range``). ``subgoal_range``: clip of the absolute subgoal (200). Encoder: ``(100,)``
    hidden, lr 1e-4, batch 100 triplets (official). GP: lr 1e-5; initial γ² = 1, ℓ = 10,
    σ² = 0.1, chosen for raw Ant state distances (consecutive states ≈ 5 apart, so ℓ = 10 gives
    correlations ≈ 0.8 between neighbours and ≈ 0.1 at distance 22; the official ℓ = e^0.001 ≈ 1
    gives ≈ 0.002 and smooths nothing); the logs stay within ``gp_log_span`` of their initial
    values (the official code clamps them too). ``high_batch`` 128, ``high_random_steps``
    150 000 (official: 300 episodes), ``high_buffer_size`` 10⁵ segment transitions per seed
    (every segment of a 5 M-step run at k = 50; the official 10⁶ is never reached).
    ``relabel_latents``: intrinsic rewards from the current φ at sample time (False: the
    Kalman latents stored at collection time, as the official code). ``terminal_on_success``:
    the high-level reward sums env rewards until the first success in the segment and the
    transition does not bootstrap past it (official code); False: plain sum, always
    bootstrap. ``high``/``low``: the two SAC learners (lr 2e-4, τ 0.005, γ 0.99, 3×256; the
    high level's α fixed at 0.2 as in the official code, the low level's learned). The
    paper's "reward scaling 0.1 for both levels": the low level's SAC scales its intrinsic
    reward by 0.1 (official ``low_reward_coeff``); the high level's env reward already is
    −0.1·distance (the official env's scaling), so its SAC adds none.
    """

    k: int = 50
    gp_every: int = 100
    window: int = 3
    latent_dim: int = 2
    high_action_range: float = 20.0
    subgoal_range: float = 200.0
    encoder_hidden: tuple[int, ...] = (100,)
    encoder_lr: float = 1e-4
    encoder_batch: int = 100
    gp_lr: float = 1e-5
    gp_amplitude: float = 1.0
    gp_lengthscale: float = 10.0
    gp_noise: float = 0.1
    gp_log_span: float = 3.0
    high_batch: int = 128
    high_random_steps: int = 150_000
    high_buffer_size: int = 100_000
    relabel_latents: bool = True
    terminal_on_success: bool = True
    high: SACConfig = SACConfig(learn_alpha=False, init_alpha=0.2)
    low: SACConfig = SACConfig(reward_scale=0.1)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first invalid field and what is allowed."""
        for name in ("k", "gp_every", "window", "latent_dim", "encoder_batch", "high_batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"hlps.{name} must be >= 1, got {getattr(self, name)}")
        for name in (
            "high_action_range",
            "subgoal_range",
            "encoder_lr",
            "gp_lr",
            "gp_amplitude",
            "gp_lengthscale",
            "gp_noise",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"hlps.{name} must be > 0, got {getattr(self, name)}")
        if not self.gp_log_span >= 0:
            raise ValueError(f"hlps.gp_log_span must be >= 0, got {self.gp_log_span}")
        if self.high_random_steps < 0:
            raise ValueError(f"hlps.high_random_steps must be >= 0, got {self.high_random_steps}")
        if not self.encoder_hidden or min(self.encoder_hidden) < 1:
            raise ValueError(
                f"hlps.encoder_hidden must be positive widths, got {self.encoder_hidden}"
            )
        self.high.validate()
        self.low.validate()

    @property
    def triplet_window(self) -> int:
        """Stored steps one encoder sample spans: T − 1 before s_i, then s_i … s_{i+k}."""
        return self.window + self.k - 1


class HLPSState(struct.PyTreeNode):
    """Learnable state: both SAC learners, the encoder and the GP hyper-parameters."""

    high: sac.SACState
    low: sac.SACState
    encoder_params: dict
    encoder_opt: optax.OptState
    gp: GPParams
    gp_opt: optax.OptState
    gp_steps: jax.Array  # int32 []: GP hyper-parameter updates done


class HLPSCarry(struct.PyTreeNode):
    """What every env carries between steps (leaves ``[N, ...]``)."""

    kalman: kalman.KalmanState  # online belief over z at the current state
    prev_state: jax.Array  # [N, S] the current state (Δ of the next Kalman step)
    seg_step: jax.Array  # [N] int32: steps done in the current segment (0: pick a subgoal)
    subgoal: jax.Array  # [N, d] absolute latent subgoal g in force
    high_action: jax.Array  # [N, d] the high-level action that set it
    high_obs: jax.Array  # [N, O] observation at the segment's start
    seg_reward: jax.Array  # [N] env reward summed over the segment so far
    seg_success: jax.Array  # [N] 1 once the segment has reached the goal


@struct.dataclass
class LowItem:
    """One env step as the low-level buffer stores it (leaves ``[..., ...]``)."""

    state: jax.Array  # s_t [S]
    next_state: jax.Array  # s_{t+1} [S] (pre-reset at episode ends)
    subgoal: jax.Array  # g_t [d]
    action: jax.Array  # a_t [A]
    done: jax.Array  # [] episode ended after this step
    discount: jax.Array  # [] 1 − terminal
    z_next: jax.Array  # [d] the Kalman latent of s_{t+1} at collection time


class HLPSBuffers(struct.PyTreeNode):
    low: replay.ReplayState  # LowItem per env step, [N, L]
    high: replay.ReplayState  # Transition per segment, [N, L_high]


def _reverse_cumprod(x: jax.Array) -> jax.Array:
    return jnp.flip(jnp.cumprod(jnp.flip(x, -1), -1), -1)


def due(env_steps: jax.Array, num_envs: int, period: int) -> jax.Array:
    """Updates owed by a training step of ``num_envs`` env steps that starts at ``env_steps``
    for a schedule of one per ``period`` env steps: ``⌊(e + N)/p⌋ − ⌊e/p⌋``."""
    return (env_steps + num_envs) // period - env_steps // period


@dataclasses.dataclass(frozen=True)
class HLPSAgent:
    """The HLPS agent for an env with ``state_size + goal_dim`` observations.

    ``batch_size``: low-level SAC batch; ``random_steps``: env steps of uniform random
    low-level actions (the trainer's ``learning_starts``, after which updates begin).
    """

    config: HLPSConfig
    state_size: int
    goal_dim: int
    action_size: int
    batch_size: int = 128
    random_steps: int = 5_000

    @classmethod
    def for_env(cls, config: HLPSConfig, env, **kw) -> HLPSAgent:
        return cls(
            config,
            state_size=env.observation_size - env.goal_dim,
            goal_dim=env.goal_dim,
            action_size=env.action_size,
            **kw,
        )

    # --- pieces --------------------------------------------------------------------------
    @property
    def encoder(self) -> networks.MLP:
        return networks.MLP(self.config.encoder_hidden, self.config.latent_dim)

    def encode(self, params, states: jax.Array) -> jax.Array:
        """Encoder outputs ``f(s)``: ``[..., S] → [..., d]``."""
        return self.encoder.apply(params, states)

    def state_of(self, obs: jax.Array) -> jax.Array:
        """The state part of an observation ``[..., S + goal_dim] → [..., S]``."""
        return obs[..., : self.state_size]

    def _optimizers(self):
        return optax.adam(self.config.encoder_lr), optax.adam(self.config.gp_lr)

    def _gp_bounds(self) -> dict:
        c, span = self.config, self.config.gp_log_span
        return {
            "log_amplitude": (math.log(c.gp_amplitude) - span, math.log(c.gp_amplitude) + span),
            "log_lengthscale": (
                math.log(c.gp_lengthscale) - span,
                math.log(c.gp_lengthscale) + span,
            ),
            "log_noise": (math.log(c.gp_noise) - span, math.log(c.gp_noise) + span),
        }

    def create(self, key: jax.Array, env=None) -> HLPSState:
        cfg, d = self.config, self.config.latent_dim
        cfg.validate()
        k_high, k_low, k_enc = jax.random.split(key, 3)
        r = cfg.high_action_range * jnp.ones(d, jnp.float32)
        ones = jnp.ones(self.action_size, jnp.float32)
        high = sac.create(k_high, cfg.high, self.state_size + self.goal_dim, -r, r)
        low = sac.create(k_low, cfg.low, self.state_size + d, -ones, ones)
        enc = self.encoder.init(k_enc, jnp.zeros((1, self.state_size), jnp.float32))
        gp = GPParams.create(cfg.gp_amplitude, cfg.gp_lengthscale, cfg.gp_noise)
        enc_tx, gp_tx = self._optimizers()
        return HLPSState(
            high=high,
            low=low,
            encoder_params=enc,
            encoder_opt=enc_tx.init(enc),
            gp=gp,
            gp_opt=gp_tx.init(gp),
            gp_steps=jnp.zeros((), jnp.int32),
        )

    # --- latents -------------------------------------------------------------------------
    def kalman_start(self, state: HLPSState, s0: jax.Array) -> kalman.KalmanState:
        """The belief after an episode's first state ``s0 [N, S]``: the prior P∞ conditioned on
        ``f(s0)`` (= the batch posterior of that single state)."""
        amp, ell, noise = state.gp.positive()
        prior = kalman.init(self.config.latent_dim, amp, ell, s0.shape[:-1])
        f0 = self.encode(state.encoder_params, s0)
        return kalman.update(prior, jnp.zeros(s0.shape[:-1]), f0, amp, ell, noise)

    def kalman_step(self, state: HLPSState, belief, s_prev, s_new) -> kalman.KalmanState:
        """One online step to ``s_new [N, S]``, Δ = ‖s_new − s_prev‖."""
        amp, ell, noise = state.gp.positive()
        f = self.encode(state.encoder_params, s_new)
        return kalman.update(belief, safe_norm(s_new - s_prev), f, amp, ell, noise)

    def window_latent(self, encoder_params, gp: GPParams, prefix, flags, target):
        """Latent of a stored state: the batch posterior (Eq. batch) over its window.

        Args:
          prefix: the T − 1 states before the target ``[..., T−1, S]`` (oldest first).
          flags: ``[..., T−1]``, 1 where an episode ended between that prefix state and the
            target; such states (and all older ones) are left out of the window (moved
            ``FAR`` apart, so their kernel entries are exactly 0).
          target: ``[..., S]``.

        Returns:
          ``(z [..., d], f [..., d])`` at the target.
        """
        x = jnp.concatenate([prefix, target[..., None, :]], axis=-2)  # [..., T, S]
        keep = jnp.concatenate(
            [_reverse_cumprod(1.0 - flags), jnp.ones(flags.shape[:-1] + (1,))], axis=-1
        )
        f = self.encode(encoder_params, x)
        t = x.shape[-2]
        shift = (1.0 - keep) * FAR * (1.0 + jnp.arange(t, dtype=x.dtype))
        x_far = x.at[..., 0].add(shift)
        z, _ = batch_posterior(x_far, f, *gp.positive())
        return z[..., -1, :], f[..., -1, :]

    # --- rollout -------------------------------------------------------------------------
    def init_carry(self, state: HLPSState, env_state) -> HLPSCarry:
        obs = env_state.obs
        n, d = obs.shape[0], self.config.latent_dim
        s = self.state_of(obs)
        return HLPSCarry(
            kalman=self.kalman_start(state, s),
            prev_state=s,
            seg_step=jnp.zeros(n, jnp.int32),
            subgoal=jnp.zeros((n, d), jnp.float32),
            high_action=jnp.zeros((n, d), jnp.float32),
            high_obs=obs,
            seg_reward=jnp.zeros(n, jnp.float32),
            seg_success=jnp.zeros(n, jnp.float32),
        )

    def act(
        self, state: HLPSState, carry: HLPSCarry, env_state, key, env_steps, deterministic=False
    ):
        """``(action [N, A], carry)``: a new subgoal where a segment starts, then the low level."""
        cfg, obs = self.config, env_state.obs
        k_high, k_low = jax.random.split(key)
        r = cfg.high_action_range
        if deterministic:
            a_high = sac.act(state.high, obs, k_high, deterministic=True)
        else:
            a_high = branch(
                env_steps < cfg.high_random_steps,
                lambda _: jax.random.uniform(
                    k_high, obs.shape[:-1] + (cfg.latent_dim,), minval=-r, maxval=r
                ),
                lambda _: sac.act(state.high, obs, k_high),
                None,
            )
        new = carry.seg_step == 0
        z = carry.kalman.z_mean
        a_high = jnp.where(new[:, None], a_high, carry.high_action)
        subgoal = jnp.where(
            new[:, None], jnp.clip(z + a_high, -cfg.subgoal_range, cfg.subgoal_range), carry.subgoal
        )
        carry = carry.replace(
            subgoal=subgoal,
            high_action=a_high,
            high_obs=jnp.where(new[:, None], obs, carry.high_obs),
            seg_reward=jnp.where(new, 0.0, carry.seg_reward),
            seg_success=jnp.where(new, 0.0, carry.seg_success),
        )
        low_obs = jnp.concatenate([self.state_of(obs), subgoal], axis=-1)
        if deterministic:
            return sac.act(state.low, low_obs, k_low, deterministic=True), carry
        action = branch(
            env_steps < self.random_steps,
            lambda _: jax.random.uniform(k_low, (obs.shape[0], self.action_size), minval=-1.0),
            lambda _: sac.act(state.low, low_obs, k_low),
            None,
        )
        return action, carry

    def observe(self, state: HLPSState, carry: HLPSCarry, env_state, action, next_state):
        """``(carry, item, info)`` after one env step: Kalman step (restart at episode ends),
        segment bookkeeping, and the low- and high-level items to store."""
        cfg = self.config
        done = next_state.done
        terminal = next_state.info.get("terminal", jnp.zeros_like(next_state.reward))
        final_obs = next_state.info.get("final_obs", next_state.obs)
        s, s_next = carry.prev_state, self.state_of(final_obs)
        belief = self.kalman_step(state, carry.kalman, s, s_next)
        success = next_state.metrics["success"]
        if cfg.terminal_on_success:
            seg_reward = carry.seg_reward + next_state.reward * (1.0 - carry.seg_success)
        else:
            seg_reward = carry.seg_reward + next_state.reward
        seg_success = jnp.maximum(carry.seg_success, success)
        seg_end = (carry.seg_step + 1 >= cfg.k) | (done > 0)
        stop = jnp.maximum(terminal, seg_success) if cfg.terminal_on_success else terminal
        high_item = Transition(
            obs=carry.high_obs,
            action=carry.high_action,
            reward=seg_reward,
            next_obs=final_obs,
            discount=1.0 - stop,
        )
        low_item = LowItem(
            state=s,
            next_state=s_next,
            subgoal=carry.subgoal,
            action=action,
            done=done,
            discount=1.0 - terminal,
            z_next=belief.z_mean,
        )
        # A new episode restarts the filter at its first state.
        s_first = self.state_of(next_state.obs)
        restart = self.kalman_start(state, s_first)
        reset = done > 0
        belief = jax.tree.map(
            lambda a, b: jnp.where(reset.reshape(reset.shape + (1,) * (a.ndim - 1)), a, b),
            restart,
            belief,
        )
        carry = carry.replace(
            kalman=belief,
            prev_state=s_first,
            seg_step=jnp.where(seg_end, 0, carry.seg_step + 1),
            seg_reward=seg_reward,
            seg_success=seg_success,
        )
        gap = safe_norm(low_item.z_next - low_item.subgoal)
        info = {
            "segments": seg_end.astype(jnp.float32),
            "subgoal_distance_sum": gap * seg_end,
        }
        return carry, (low_item, high_item, jnp.all(seg_end)), info

    def trace(self, carry: HLPSCarry, item) -> dict:
        """Per-step values the evaluation saves for the latent-space figure: the online latent
        of the state reached (before any episode restart) and the subgoal in force."""
        low_item = item[0]
        return {"z": low_item.z_next, "subgoal": low_item.subgoal}

    # --- buffers -------------------------------------------------------------------------
    def init_buffer(self, item, capacity: int) -> HLPSBuffers:
        low_item, high_item, _ = item
        n = low_item.done.shape[0]
        one = lambda tree: jax.tree.map(lambda x: x[0], tree)  # noqa: E731
        high_capacity = max(1, self.config.high_buffer_size // n)
        return HLPSBuffers(
            low=replay.init(one(low_item), n, capacity),
            high=replay.init(one(high_item), n, high_capacity),
        )

    def store(self, buffers: HLPSBuffers, item) -> HLPSBuffers:
        low_item, high_item, segment_end = item
        return HLPSBuffers(
            low=replay.insert(buffers.low, low_item),
            high=replay.insert_if(buffers.high, high_item, segment_end),
        )

    # --- sampling ------------------------------------------------------------------------
    def low_batch(self, state: HLPSState, buffer: replay.ReplayState, key, size: int) -> Transition:
        """``size`` low-level transitions
        ``([s_t, g_t], a_t, −‖z(s_{t+1}) − g_t‖, [s_{t+1}, g_t])``; z from
        :meth:`window_latent` with the current φ (or the stored Kalman latent)."""
        t = self.config.window
        env, start = replay.sample_indices(buffer, key, size, window=t)
        items = replay.gather(buffer, env, start[:, None] + jnp.arange(t))  # [B, T, ...]
        last = jax.tree.map(lambda x: x[:, -1], items)
        if self.config.relabel_latents:
            flags = jnp.concatenate([items.done[:, 1:-1], jnp.zeros((size, min(1, t - 1)))], -1)
            z_next, _ = self.window_latent(
                state.encoder_params, state.gp, items.state[:, 1:], flags, last.next_state
            )
        else:
            z_next = last.z_next
        reward = -safe_norm(z_next - last.subgoal)
        return Transition(
            obs=jnp.concatenate([last.state, last.subgoal], -1),
            action=last.action,
            reward=reward,
            next_obs=jnp.concatenate([last.next_state, last.subgoal], -1),
            discount=last.discount,
        )

    def triplets(self, buffer: replay.ReplayState, key, size: int) -> dict:
        """``size`` triplets (s_i, s_{i+1}, s_{i+k}) with the window states each latent needs:
        ``states [B, 2T−1, S]`` (steps i−T+1 … i, then i+k−T+1 … i+k−1), ``next [B, 2, S]``
        (s_{i+1}, s_{i+k}), ``done [B, T+k−1]``."""
        t, w = self.config.window, self.config.triplet_window
        env, start = replay.sample_indices(buffer, key, size, window=w)
        offs = start[:, None] + jnp.arange(w)
        sub = lambda field: buffer.replace(data=getattr(buffer.data, field))  # noqa: E731
        pick = jnp.concatenate([jnp.arange(t), jnp.arange(w - t + 1, w)])
        return {
            "states": replay.gather(sub("state"), env, offs[:, pick]),
            "next": replay.gather(sub("next_state"), env, offs[:, jnp.array([t - 1, w - 1])]),
            "done": replay.gather(sub("done"), env, offs),
        }

    def representation_loss(self, encoder_params, gp: GPParams, batch: dict) -> jax.Array:
        """Eq. objective on a triplet batch; triplets crossing an episode end weigh 0."""
        t, w = self.config.window, self.config.triplet_window
        states, nxt, done = batch["states"], batch["next"], batch["done"]
        b = done.shape[0]
        zero = jnp.zeros((b, min(1, t - 1)))
        head, tail = states[:, :t], states[:, t:]
        prefix = jnp.stack([head[:, : t - 1], head[:, 1:], tail])  # [3, B, T−1, S]
        flags = jnp.stack(
            [
                done[:, : t - 1],
                jnp.concatenate([done[:, 1 : t - 1], zero], -1),
                jnp.concatenate([done[:, w - t + 1 : w - 1], zero], -1),
            ]
        )
        target = jnp.stack([head[:, t - 1], nxt[:, 0], nxt[:, 1]])  # [3, B, S]
        z, f = self.window_latent(encoder_params, gp, prefix, flags, target)
        valid = 1.0 - jnp.max(done[:, t - 1 : w - 1], axis=-1, initial=0.0)
        return hlps_loss(f[0], f[1], f[2], z[0], z[1], z[2], weights=valid)

    # --- learning ------------------------------------------------------------------------
    def update(
        self, state: HLPSState, buffers: HLPSBuffers, key, num_updates: int = 1, env_steps=0
    ):
        """One training step's updates for ``N = buffers.low.num_envs`` env steps starting at
        ``env_steps``: ``num_updates`` (low SAC + encoder) pairs, the high-level SAC and GP steps
        that fall due (see :func:`due`). Returns ``(state, metrics)``; ``high_*`` metrics are
        sums over the ``high_updates`` done."""
        cfg, n = self.config, buffers.low.num_envs
        k_low, k_rep, k_high, k_gp = jax.random.split(key, 4)
        enc_tx, gp_tx = self._optimizers()

        # Low level and encoder, num_updates times; rewards use φ as of this step's start.
        u, b = num_updates, self.batch_size
        k_lb, k_lu = jax.random.split(k_low)
        lows = self.low_batch(state, buffers.low, k_lb, u * b)
        lows = jax.tree.map(lambda x: x.reshape((u, b) + x.shape[1:]), lows)
        trips = self.triplets(buffers.low, k_rep, u * cfg.encoder_batch)
        trips = jax.tree.map(lambda x: x.reshape((u, cfg.encoder_batch) + x.shape[1:]), trips)

        def low_and_encoder(carry, xs):
            low, enc, enc_opt = carry
            batch, trip, k = xs
            low, m = sac.update(low, batch, k)
            loss, grads = jax.value_and_grad(self.representation_loss)(enc, state.gp, trip)
            upd, enc_opt = enc_tx.update(grads, enc_opt, enc)
            enc = optax.apply_updates(enc, upd)
            return (low, enc, enc_opt), {**{f"low_{k}": v for k, v in m.items()}, "repr_loss": loss}

        (low, enc, enc_opt), m_low = jax.lax.scan(
            low_and_encoder,
            (state.low, state.encoder_params, state.encoder_opt),
            (lows, trips, jax.random.split(k_lu, u)),
        )
        metrics = jax.tree.map(jnp.mean, m_low)

        # High level: one SAC update per k env steps, once a batch's worth of segments is
        # stored (the official code waits for more than its batch of 128).
        stored = buffers.high.size * n
        n_high = jnp.where(stored >= cfg.high_batch, due(env_steps, n, cfg.k), 0)
        zeros = {f"high_{k}": jnp.zeros(()) for k in ("critic_loss", "actor_loss", "alpha", "q")}

        def high_step(i, carry):
            high, sums = carry
            kb, ku = jax.random.split(jax.random.fold_in(k_high, i))
            batch = jax.tree.map(lambda x: x[:, 0], replay.sample(buffers.high, kb, cfg.high_batch))
            high, m = sac.update(high, batch, ku)
            return high, {k: sums[k] + m[k[5:]] for k in sums}

        high, high_sums = repeat(n_high, math.ceil(n / cfg.k), high_step, (state.high, zeros))

        # GP hyper-parameters: one step per m env steps, same objective, encoder fixed.
        n_gp = due(env_steps, n, cfg.gp_every)
        bounds = self._gp_bounds()

        def gp_step(i, carry):
            gp, gp_opt = carry
            trip = self.triplets(buffers.low, jax.random.fold_in(k_gp, i), cfg.encoder_batch)
            grads = jax.grad(self.representation_loss, argnums=1)(enc, gp, trip)
            upd, gp_opt = gp_tx.update(grads, gp_opt, gp)
            return optax.apply_updates(gp, upd).clip(bounds), gp_opt

        gp, gp_opt = repeat(n_gp, math.ceil(n / cfg.gp_every), gp_step, (state.gp, state.gp_opt))
        amp, ell, noise = gp.positive()
        metrics.update(high_sums)
        metrics.update(
            high_updates=n_high.astype(jnp.float32),
            gp_amplitude=amp,
            gp_lengthscale=ell,
            gp_noise=noise,
        )
        new = state.replace(
            high=high,
            low=low,
            encoder_params=enc,
            encoder_opt=enc_opt,
            gp=gp,
            gp_opt=gp_opt,
            gp_steps=state.gp_steps + n_gp,
        )
        return new, metrics

    # --- logging -------------------------------------------------------------------------
    LOG_COLUMNS = (
        "low_critic_loss",
        "low_actor_loss",
        "low_alpha",
        "low_q",
        "high_critic_loss",
        "high_actor_loss",
        "high_alpha",
        "high_q",
        "repr_loss",
        "gp_amplitude",
        "gp_lengthscale",
        "gp_noise",
        "subgoal_distance",
    )
    # Metrics averaged over their own counts rather than over training steps with updates.
    METRIC_COUNTS = types.MappingProxyType(
        {k: "high_updates" for k in LOG_COLUMNS if k.startswith("high_")}
    )
    ROLLOUT_MEANS = types.MappingProxyType(
        {"subgoal_distance": ("subgoal_distance_sum", "segments")}
    )
