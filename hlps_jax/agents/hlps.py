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
from hlps_jax.objective import adjacency_loss, hlps_loss, lesson_terms
from hlps_jax.sac import SACConfig
from hlps_jax.types import Transition

# Masked window states are moved at least FAR + FAR_LENGTHSCALES·ℓ apart (from each other and
# from the kept ones): FAR dwarfs any state distance, and at 100 lengthscales the Matérn-3/2
# correlation is (1 + 173)e^{−173} ≈ 1e-73, 0 in float32, whatever ℓ the GP has learnt.
FAR, FAR_LENGTHSCALES = 1.0e4, 100.0
# HRAC's adjacency keys fold this into a key that is also split: fold_in(k, i) equals
# split(k)[i] for small i, so a small constant would repeat another draw's random bits.
ADJACENCY_SALT = 0xAD7AC


CHOICES = types.MappingProxyType(
    {
        "subgoal_space": ("latent", "xy"),
        "representation": ("gp", "deterministic"),
        "objective": ("hlps", "triplet"),
        "correction": ("none", "hiro"),
        "exploration": ("none", "hess"),
    }
)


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
    Kalman latents stored at collection time, as the official code). ``rebase_subgoals``
    (not in the paper, off by default): at sample time the low level's subgoal is rebuilt in
    the current latent frame, ``g = clip(z(s_seg) + a, ±subgoal_range)`` with ``z(s_seg)`` the
    window latent of the segment's first state under the current φ and ``a`` the stored
    high-level action, instead of the absolute ``g`` set at collection time in an older
    frame (docs/methods.md). ``relative_low_goal`` (not in the paper or the official code, off
    by default): the low level takes its latent subgoal relative to the current latent,
    ``[s, g − z(s)]``, as every x, y method takes ``g − s_xy`` (z: the Kalman latent when
    acting, the window latent under the current φ at sample time; the buffer and the reward
    keep the absolute g). ``drift_samples``: stored steps per training step behind the
    ``subgoal_drift`` diagnostic (64: its mean's s.e. is 1/8 of their spread; one window
    posterior of that many segment starts per training step, whatever the update count, drawn
    off the training stream); 0 turns the diagnostic off. ``terminal_on_success``:
    the high-level reward sums env rewards until the first success in the segment and the
    transition does not bootstrap past it (official code); False: plain sum, always
    bootstrap. ``high``/``low``: the two SAC learners (lr 2e-4, τ 0.005, γ 0.99, 2×256; the
    high level's α fixed at 0.2 as in the official code, the low level's learned). The
    paper's "reward scaling 0.1 for both levels": the low level's SAC scales its intrinsic
    reward by 0.1 (official ``low_reward_coeff``); the high level's env reward already is
    −0.1·distance (the official env's scaling), so its SAC adds none; under
    ``env.reward="sparse"`` (1 on success, else 0; the official code has no sparse variant)
    the high level takes that reward unscaled, as HRAC does for its sparse tasks.

    The baselines and ablations (:data:`METHODS`, docs/methods.md) are settings of the same
    agent: ``subgoal_space`` "latent" (learned φ) or "xy" (the true torso x, y: Oracle, HIRO,
    HRAC); ``representation`` "gp" (encoder + latent GP layer) or "deterministic" (encoder
    output as the latent: LESSON, HESS, HLPS-A); ``objective`` "hlps" (Eq. objective) or
    "triplet" (LESSON's slowness hinge, margin ``triplet_margin``); ``far_cap`` > 0 caps the
    k-step latent distance inside Eq. objective's softplus (0: uncapped, the paper; the paper's
    objective has no scale and grows the latent for as long as it trains, docs/methods.md);
    ``correction`` "hiro"
    (HIRO's off-policy relabelling among ``correction_candidates``); ``adjacency_coeff`` > 0
    (HRAC's adjacency network ψ, ``adjacency_*``: its hidden layers, output size, lr, pair
    batch, and the ``adjacency_cells``² grid of rounded x, y cells from ``adjacency_origin``);
    ``exploration`` "hess" (HESS's active subgoals, ``hess_*``: latent cell side, hash-table
    size, candidate states, search radius, outward push, potential weight, the env steps at
    which exploration and the potential start, the φ_old refresh period, and the stability
    weights before/after ``hess_stability_switch``).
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
    rebase_subgoals: bool = False
    relative_low_goal: bool = False
    drift_samples: int = 64
    terminal_on_success: bool = True
    high: SACConfig = SACConfig(learn_alpha=False, init_alpha=0.2)
    low: SACConfig = SACConfig(reward_scale=0.1)
    # --- what distinguishes the baselines and ablations (see METHODS) --------------------
    subgoal_space: str = "latent"
    representation: str = "gp"
    objective: str = "hlps"
    triplet_margin: float = 1.0
    far_cap: float = 0.0
    correction: str = "none"
    correction_candidates: int = 10
    adjacency_coeff: float = 0.0
    adjacency_hidden: tuple[int, ...] = (128, 128, 128)
    adjacency_dim: int = 32
    adjacency_lr: float = 2e-4
    adjacency_batch: int = 64
    adjacency_cells: int = 48
    adjacency_origin: float = -12.0
    exploration: str = "none"
    hess_cell: float = 3.0
    hess_table: int = 4096
    hess_candidates: int = 256
    hess_radius: float = 20.0
    hess_push: float = 5.0
    hess_potential_coeff: float = 10.0
    hess_explore_start: int = 50_000
    hess_potential_start: int = 200_000
    hess_refresh_every: int = 50_000
    hess_stability: tuple[float, float] = (0.001, 0.1)
    hess_stability_switch: int = 250_000

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first invalid field and what is allowed."""
        for name, allowed in CHOICES.items():
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"hlps.{name} {getattr(self, name)!r} is not one of: {', '.join(allowed)}"
                )
        if self.rebase_subgoals and not (self.learns_encoder and self.relabel_latents):
            raise ValueError(
                "hlps.rebase_subgoals needs a learned subgoal space (hlps.subgoal_space "
                "'latent') and hlps.relabel_latents true (rewards from the current φ), got "
                f"subgoal_space {self.subgoal_space!r}, relabel_latents {self.relabel_latents}"
            )
        if self.relative_low_goal and not (
            self.learns_encoder and self.relabel_latents and self.correction == "none"
        ):
            raise ValueError(
                "hlps.relative_low_goal needs a learned subgoal space (hlps.subgoal_space "
                "'latent'; x, y subgoals always enter relative to the torso), hlps."
                "relabel_latents true (z(s) from the current φ at sample time) and hlps."
                f"correction 'none', got subgoal_space {self.subgoal_space!r}, relabel_latents "
                f"{self.relabel_latents}, correction {self.correction!r}"
            )
        if self.subgoal_space == "xy" and self.latent_dim != 2:
            raise ValueError(
                f"hlps.subgoal_space 'xy' needs hlps.latent_dim 2, got {self.latent_dim}"
            )
        for name in ("adjacency_coeff", "far_cap"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"hlps.{name} must be >= 0, got {getattr(self, name)}")
        for name in (
            "k",
            "gp_every",
            "window",
            "latent_dim",
            "encoder_batch",
            "high_batch",
            "correction_candidates",
            "adjacency_dim",
            "adjacency_batch",
            "adjacency_cells",
            "hess_table",
            "hess_candidates",
            "hess_refresh_every",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"hlps.{name} must be >= 1, got {getattr(self, name)}")
        for name in (
            "high_action_range",
            "subgoal_range",
            "triplet_margin",
            "adjacency_lr",
            "hess_cell",
            "hess_radius",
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
        if self.drift_samples < 0:
            raise ValueError(
                f"hlps.drift_samples must be >= 0 (0: no subgoal_drift), got {self.drift_samples}"
            )
        if self.high_random_steps < 0:
            raise ValueError(f"hlps.high_random_steps must be >= 0, got {self.high_random_steps}")
        for name in ("hess_stability_switch", "hess_explore_start"):
            if getattr(self, name) < 0:
                raise ValueError(f"hlps.{name} must be >= 0, got {getattr(self, name)}")
        stab = tuple(self.hess_stability)
        if len(stab) != 2 or not all(math.isfinite(w) and w >= 0 for w in stab):
            raise ValueError(
                "hlps.hess_stability must be two finite weights >= 0 (before, after "
                f"hess_stability_switch), got {self.hess_stability}"
            )
        if not self.encoder_hidden or min(self.encoder_hidden) < 1:
            raise ValueError(
                f"hlps.encoder_hidden must be positive widths, got {self.encoder_hidden}"
            )
        self.high.validate()
        self.low.validate()

    @property
    def uses_gp(self) -> bool:
        """Latents from the latent GP layer (else the encoder output, or the true x, y)."""
        return self.subgoal_space == "latent" and self.representation == "gp"

    @property
    def learns_encoder(self) -> bool:
        return self.subgoal_space == "latent"

    @property
    def logs_drift(self) -> bool:
        """Whether ``subgoal_drift`` is computed: a learned φ, rewards from the current φ,
        and ``drift_samples`` > 0."""
        return self.learns_encoder and self.relabel_latents and self.drift_samples > 0

    @property
    def triplet_window(self) -> int:
        """Stored steps one encoder sample spans: T − 1 before s_i, then s_i … s_{i+k}."""
        return self.window + self.k - 1


# The baselines and ablations of the paper as overrides of HLPSConfig, one framework for all
# (``--agent NAME``): a method differs only in its subgoal space, representation, objective,
# high-level correction/constraint and exploration rule. Both levels are SAC for every method
# (the originals use DDPG/TD3 at some levels); docs/methods.md says what each keeps and drops.
METHODS = types.MappingProxyType(
    {
        "hlps": {},
        # Ablations (paper Fig. ablation): A = deterministic φ + LESSON's contrastive objective
        # inside HLPS's agent; B = the probabilistic (GP) φ trained with that objective.
        "hlps_a": {"representation": "deterministic", "objective": "triplet"},
        "hlps_b": {"objective": "triplet"},
        # LESSON: deterministic φ, slowness objective, low-level rewards from the φ stored at
        # collection time (its code does not recompute them).
        "lesson": {
            "representation": "deterministic",
            "objective": "triplet",
            "relabel_latents": False,
        },
        # HESS: LESSON + stability regulariser + novelty/potential active exploration.
        "hess": {
            "representation": "deterministic",
            "objective": "triplet",
            "relabel_latents": False,
            "exploration": "hess",
        },
        # Oracle: the true x, y as the subgoal space, nothing learned about it.
        "oracle": {"subgoal_space": "xy"},
        # HIRO (x, y subgoals, k 10, ±10) with its off-policy correction; HRAC adds the
        # adjacency network and its constraint on the high level (λ 20).
        "hiro": {"subgoal_space": "xy", "k": 10, "high_action_range": 10.0, "correction": "hiro"},
        "hrac": {
            "subgoal_space": "xy",
            "k": 10,
            "high_action_range": 10.0,
            "correction": "hiro",
            "adjacency_coeff": 20.0,
        },
    }
)


def method_config(name: str, base: HLPSConfig | None = None) -> HLPSConfig:
    """``base`` (default: the paper's HLPS) with the overrides of method ``name``."""
    if name not in METHODS:
        raise ValueError(f"unknown hierarchical method {name!r}; allowed: {', '.join(METHODS)}")
    return dataclasses.replace(base or HLPSConfig(), **METHODS[name])


class AdjacencyState(struct.PyTreeNode):
    """HRAC's adjacency network ψ and the k-step adjacency of the rounded x, y cells seen."""

    params: dict
    opt: optax.OptState
    adjacent: jax.Array  # [C·C, C·C] uint8: cells reached from one another within k steps
    visited: jax.Array  # [C·C] float32: 1 for cells seen


class ExploreState(struct.PyTreeNode):
    """HESS's active exploration: hashed latent-cell visit counts and potentials, candidate
    states for subgoals, and the stale φ used for counting and the stability term."""

    counts: jax.Array  # [H] visits per hashed latent cell (φ_old)
    potential_sum: jax.Array  # [H] Σ ‖g − z(s_{t+k})‖ over subgoals in the cell
    potential_n: jax.Array  # [H]
    candidates: jax.Array  # [M, S] buffer states, refreshed every update
    encoder_old: dict  # φ_old, refreshed every hess_refresh_every env steps


class HLPSState(struct.PyTreeNode):
    """Learnable state: both SAC learners, the encoder and the GP hyper-parameters (plus the
    baselines' pieces: ``adjacency`` for HRAC, ``explore`` for HESS, else ``None``)."""

    high: sac.SACState
    low: sac.SACState
    encoder_params: dict
    encoder_opt: optax.OptState
    gp: GPParams
    gp_opt: optax.OptState
    gp_steps: jax.Array  # int32 []: GP hyper-parameter updates done
    adjacency: AdjacencyState | None = None
    explore: ExploreState | None = None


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
    steps_done: jax.Array  # [N] int32: low-level items written so far (buffer write count)
    seg_start: jax.Array  # [N] int32: write count of the segment's first step
    episode_success: jax.Array  # [N] 1 once the episode has reached the goal
    success_rate: jax.Array  # [N] running mean of episode success (HESS's exploration odds)
    explored: jax.Array  # [N] 1 if the subgoal in force came from HESS's active exploration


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
    seg_end: jax.Array  # [] 1 where a segment ended with this step
    high_action: jax.Array  # [d] the relative subgoal a that set g_t (g_t = clip(z + a))
    seg_offset: jax.Array  # [] int32: steps from the segment's first step to this one
    explored: jax.Array  # [] 1 if g_t came from HESS's active exploration


@struct.dataclass
class HighItem:
    """One segment's high-level transition, and where its steps lie in the low buffer (for
    HIRO's relabelling): ``seg_start`` write count of its first step, ``seg_len`` steps."""

    obs: jax.Array  # [O] s_t ‖ G at the segment's start
    action: jax.Array  # [d] relative subgoal
    reward: jax.Array  # []
    next_obs: jax.Array  # [O]
    discount: jax.Array  # []
    seg_start: jax.Array  # [] int32
    seg_len: jax.Array  # [] int32

    def transition(self) -> Transition:
        return Transition(self.obs, self.action, self.reward, self.next_obs, self.discount)


class HLPSBuffers(struct.PyTreeNode):
    low: replay.ReplayState  # LowItem per env step, [N, L]
    high: replay.ReplayState  # HighItem per segment, [N, L_high]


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

    def latent(self, params, states: jax.Array) -> jax.Array:
        """The deterministic latent ``[..., S] → [..., d]``: the true x, y for the ``xy``
        subgoal space, else the encoder output (the GP methods' latents are
        :meth:`window_latent` and the Kalman filter)."""
        if self.config.subgoal_space == "xy":
            return states[..., :2]
        return self.encode(params, states)

    @property
    def adjacency_net(self) -> networks.MLP:
        """HRAC's ψ: ``x, y [..., 2] → [..., adjacency_dim]``."""
        return networks.MLP(self.config.adjacency_hidden, self.config.adjacency_dim)

    def cell_of(self, xy: jax.Array) -> jax.Array:
        """HRAC's cell of ``x, y [..., 2]``: the rounded position, as a flat index into the
        ``C × C`` grid starting at ``adjacency_origin`` (positions outside are clamped)."""
        c, o = self.config.adjacency_cells, self.config.adjacency_origin
        ij = jnp.clip(jnp.round(xy - o).astype(jnp.int32), 0, c - 1)
        return ij[..., 0] * c + ij[..., 1]

    def cell_centre(self, index: jax.Array) -> jax.Array:
        c, o = self.config.adjacency_cells, self.config.adjacency_origin
        return jnp.stack([index // c, index % c], -1).astype(jnp.float32) + o

    def latent_cell(self, z: jax.Array) -> jax.Array:
        """HESS's hashed grid cell (side ``hess_cell``) of latents ``z [..., d]`` →
        int32 ``[...]`` in ``[0, hess_table)``."""
        primes = jnp.array([73856093, 19349663, 83492791, 2654435761], jnp.uint32)
        ij = jnp.floor(z / self.config.hess_cell).astype(jnp.int32).astype(jnp.uint32)
        h = jnp.sum(ij * primes[: z.shape[-1]], axis=-1, dtype=jnp.uint32)
        return (h % jnp.uint32(self.config.hess_table)).astype(jnp.int32)

    def state_of(self, obs: jax.Array) -> jax.Array:
        """The state part of an observation ``[..., S + goal_dim] → [..., S]``."""
        return obs[..., : self.state_size]

    def low_input(self, states: jax.Array, subgoal: jax.Array, z=None) -> jax.Array:
        """The low level's input ``[s, g]`` (``[..., S] , [..., d] → [..., S + d]``). For x, y
        subgoals (Oracle, HIRO, HRAC) the goal enters relative to the torso, ``g − s_xy``: HIRO's
        and HRAC's controller input (their goal transition ``g' = s + g − s'`` keeps the absolute
        ``g`` fixed), and the only form that locates the goal on the image variants, where the
        networks see x, y zeroed. With ``relative_low_goal`` a latent goal enters as ``g − z``,
        ``z [..., d]`` the latent of ``states``. The buffer and the reward keep the absolute
        ``g``."""
        if self.config.subgoal_space == "xy":
            subgoal = subgoal - states[..., :2]
        elif self.config.relative_low_goal:
            subgoal = subgoal - z
        return jnp.concatenate([states, subgoal], axis=-1)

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
        adjacency = explore = None
        if cfg.adjacency_coeff > 0:
            init_key = jax.random.fold_in(key, ADJACENCY_SALT)  # not a split of key (k_low)
            params = self.adjacency_net.init(init_key, jnp.zeros((1, 2)))
            cells = cfg.adjacency_cells**2
            adjacency = AdjacencyState(
                params=params,
                opt=optax.adam(cfg.adjacency_lr).init(params),
                adjacent=jnp.zeros((cells, cells), jnp.uint8),
                visited=jnp.zeros(cells, jnp.float32),
            )
        if cfg.exploration == "hess":
            table = jnp.zeros(cfg.hess_table, jnp.float32)
            explore = ExploreState(
                counts=table,
                potential_sum=table,
                potential_n=table,
                candidates=jnp.zeros((cfg.hess_candidates, self.state_size), jnp.float32),
                encoder_old=enc,
            )
        return HLPSState(
            high=high,
            low=low,
            encoder_params=enc,
            encoder_opt=enc_tx.init(enc),
            gp=gp,
            gp_opt=gp_tx.init(gp),
            gp_steps=jnp.zeros((), jnp.int32),
            adjacency=adjacency,
            explore=explore,
        )

    # --- latents -------------------------------------------------------------------------
    @staticmethod
    def _point_belief(z: jax.Array) -> kalman.KalmanState:
        zeros = jnp.zeros(z.shape[:-1] + (2, 2), z.dtype)
        return kalman.KalmanState(mean=jnp.stack([z, jnp.zeros_like(z)], -2), cov=zeros)

    def kalman_start(self, state: HLPSState, s0: jax.Array) -> kalman.KalmanState:
        """The belief after an episode's first state ``s0 [N, S]``: the prior P∞ conditioned on
        ``f(s0)`` (= the batch posterior of that single state). Without the GP layer the belief
        is the deterministic latent itself."""
        if not self.config.uses_gp:
            return self._point_belief(self.latent(state.encoder_params, s0))
        amp, ell, noise = state.gp.positive()
        prior = kalman.init(self.config.latent_dim, amp, ell, s0.shape[:-1])
        f0 = self.encode(state.encoder_params, s0)
        return kalman.update(prior, jnp.zeros(s0.shape[:-1]), f0, amp, ell, noise)

    def kalman_step(self, state: HLPSState, belief, s_prev, s_new) -> kalman.KalmanState:
        """One online step to ``s_new [N, S]``, Δ = ‖s_new − s_prev‖."""
        if not self.config.uses_gp:
            return self._point_belief(self.latent(state.encoder_params, s_new))
        amp, ell, noise = state.gp.positive()
        f = self.encode(state.encoder_params, s_new)
        return kalman.update(belief, safe_norm(s_new - s_prev), f, amp, ell, noise)

    def window_latent(self, encoder_params, gp: GPParams, prefix, flags, target):
        """Latent of a stored state: the batch posterior (Eq. batch) over its window.

        Args:
          prefix: the T − 1 states before the target ``[..., T−1, S]`` (oldest first).
          flags: ``[..., T−1]``, 1 where an episode ended between that prefix state and the
            target; such states (and all older ones) are left out of the window (moved
            ``FAR + FAR_LENGTHSCALES·ℓ`` apart, so their kernel entries are 0 in float32).
          target: ``[..., S]``.

        Returns:
          ``(z [..., d], f [..., d])`` at the target (both the deterministic latent where
          there is no GP layer).
        """
        if not self.config.uses_gp:
            z = self.latent(encoder_params, target)
            return z, z
        x = jnp.concatenate([prefix, target[..., None, :]], axis=-2)  # [..., T, S]
        keep = jnp.concatenate(
            [_reverse_cumprod(1.0 - flags), jnp.ones(flags.shape[:-1] + (1,))], axis=-1
        )
        f = self.encode(encoder_params, x)
        t = x.shape[-2]
        amp, ell, noise = gp.positive()
        far = FAR + FAR_LENGTHSCALES * jax.lax.stop_gradient(ell)
        shift = (1.0 - keep) * far * (1.0 + jnp.arange(t, dtype=x.dtype))
        x_far = x.at[..., 0].add(shift)
        z, _ = batch_posterior(x_far, f, amp, ell, noise)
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
            steps_done=jnp.zeros(n, jnp.int32),
            seg_start=jnp.zeros(n, jnp.int32),
            episode_success=jnp.zeros(n, jnp.float32),
            success_rate=jnp.zeros(n, jnp.float32),
            explored=jnp.zeros(n, jnp.float32),
        )

    def act(
        self, state: HLPSState, carry: HLPSCarry, env_state, key, env_steps, deterministic=False
    ):
        """``(action [N, A], carry)``: a new subgoal where a segment starts, then the low level."""
        cfg, obs = self.config, env_state.obs
        k_high, k_low, k_explore = jax.random.split(key, 3)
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
        explored = jnp.zeros_like(carry.explored)
        if cfg.exploration == "hess" and not deterministic:
            # Only where a segment starts (all envs of a seed at once): skipped on the CPU.
            a_high, explored = branch(
                jnp.any(new),
                lambda _: self.explore_action(state, carry, z, a_high, k_explore, env_steps),
                lambda _: (a_high, explored),
                None,
            )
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
            seg_start=jnp.where(new, carry.steps_done, carry.seg_start),
            explored=jnp.where(new, explored, carry.explored),
        )
        low_obs = self.low_input(self.state_of(obs), subgoal, z)
        if deterministic:
            return sac.act(state.low, low_obs, k_low, deterministic=True), carry
        action = branch(
            env_steps < self.random_steps,
            lambda _: jax.random.uniform(k_low, (obs.shape[0], self.action_size), minval=-1.0),
            lambda _: sac.act(state.low, low_obs, k_low),
            None,
        )
        return action, carry

    def explore_action(self, state: HLPSState, carry: HLPSCarry, z, a_high, key, env_steps):
        """HESS's active subgoal selection (Li et al., 2022, ``select_by_count``).

        With probability ``σ(1 − 2x)``, ``x = 10 ×`` the running episode success rate, and
        once ``hess_explore_start`` env steps are done, the subgoal is the candidate state
        (buffer states in ``explore.candidates``) within ``hess_radius`` of ``z`` in latent
        space with the lowest score ``count + w·potential`` of its hashed cell (w =
        ``hess_potential_coeff`` after ``hess_potential_start`` env steps, else 0), pushed
        ``hess_push`` further from ``z`` (also after ``hess_potential_start``). The count is
        the cell's visit count, not HESS's discounted future count along stored trajectories
        (docs/methods.md). The stored high-level action is that subgoal's offset from ``z``,
        clipped to the action box.

        Returns ``(a_high [N, d], explored [N] float)``.
        """
        cfg, ex = self.config, state.explore
        cz = self.latent(state.encoder_params, ex.candidates)  # [M, d]
        # Counts are kept under φ_old (count_visits): look them up there. φ trains every step
        # and φ_old moves every hess_refresh_every steps, so the current φ's cells would read other
        # cells' counts once it drifts. The subgoals' shortfalls are in the φ of their time.
        cells = self.latent_cell(self.encode(ex.encoder_old, ex.candidates))
        goal_cells = self.latent_cell(cz)
        use_potential = env_steps >= cfg.hess_potential_start
        potential = ex.potential_sum[goal_cells] / jnp.maximum(ex.potential_n[goal_cells], 1.0)
        score = (
            ex.counts[cells] + jnp.where(use_potential, cfg.hess_potential_coeff, 0.0) * potential
        )
        near = safe_norm(cz[None] - z[:, None]) < cfg.hess_radius  # [N, M]
        masked = jnp.where(near, score[None], jnp.inf)
        best = jnp.argmin(masked, axis=-1)
        away = cz[best] - z
        push = jnp.where(use_potential, cfg.hess_push, 0.0)
        target = cz[best] + push * away / (safe_norm(away)[:, None] + 1e-6)
        r = cfg.high_action_range
        explore_a = jnp.clip(target - z, -r, r)
        p = jax.nn.sigmoid(1.0 - 2.0 * 10.0 * jnp.mean(carry.success_rate))
        chosen = (
            (jax.random.uniform(key, z.shape[:1]) < p)
            & jnp.any(near, axis=-1)
            & (env_steps >= cfg.hess_explore_start)
        )
        return jnp.where(chosen[:, None], explore_a, a_high), chosen.astype(jnp.float32)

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
        high_item = HighItem(
            obs=carry.high_obs,
            action=carry.high_action,
            reward=seg_reward,
            next_obs=final_obs,
            discount=1.0 - stop,
            seg_start=carry.seg_start,
            seg_len=carry.seg_step + 1,
        )
        low_item = LowItem(
            state=s,
            next_state=s_next,
            subgoal=carry.subgoal,
            action=action,
            done=done,
            discount=1.0 - terminal,
            z_next=belief.z_mean,
            seg_end=seg_end.astype(jnp.float32),
            high_action=carry.high_action,
            seg_offset=carry.seg_step,
            explored=carry.explored,
        )
        # A new episode restarts the filter at its first state.
        s_first = self.state_of(next_state.obs)
        restart = self.kalman_start(state, s_first)
        reset = done > 0
        episode_success = jnp.maximum(carry.episode_success, success)
        # Running mean over about the last 50 episodes (HESS counts successes in its last 50).
        rate = carry.success_rate + reset * (episode_success - carry.success_rate) / 50.0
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
            steps_done=carry.steps_done + 1,
            episode_success=jnp.where(reset, 0.0, episode_success),
            success_rate=rate,
        )
        gap = safe_norm(low_item.z_next - low_item.subgoal)
        info = {
            "segments": seg_end.astype(jnp.float32),
            "subgoal_distance_sum": gap * seg_end,
            "explored_sum": carry.explored * seg_end,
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
        :meth:`window_latent` with the current φ (or the stored Kalman latent). With
        ``rebase_subgoals``, ``g_t`` is :meth:`rebased_subgoal` (else the stored one); with
        ``relative_low_goal`` the inputs hold ``g_t − z(s_t)`` and ``g_t − z(s_{t+1})``."""
        cfg, t = self.config, self.config.window
        # Rebasing reaches back to the segment's first step (≤ k − 1 earlier) and its window.
        span = t + cfg.k - 1 if cfg.rebase_subgoals else t
        env, start = replay.sample_indices(buffer, key, size, window=span)
        items = replay.gather(buffer, env, start[:, None] + jnp.arange(span - t, span))
        last = jax.tree.map(lambda x: x[:, -1], items)
        z_now = None
        if cfg.relabel_latents:
            flags = jnp.concatenate([items.done[:, 1:-1], jnp.zeros((size, min(1, t - 1)))], -1)
            prefix, target = items.state[:, 1:], last.next_state
            if cfg.relative_low_goal:  # s_t's window as well (its t − 1 stored predecessors),
                # stacked in front of s_{t+1}'s: one posterior call for both
                prefix = jnp.stack([items.state[:, :-1], prefix])
                flags = jnp.stack([items.done[:, :-1], flags])
                target = jnp.stack([last.state, target])
            z, _ = self.window_latent(state.encoder_params, state.gp, prefix, flags, target)
            z_now, z_next = (z[0], z[1]) if cfg.relative_low_goal else (None, z)
        else:
            z_next = last.z_next
        if cfg.rebase_subgoals:
            subgoal = self.rebased_subgoal(state, buffer, env, start + span - 1, last)
        else:
            subgoal = last.subgoal
        reward = -safe_norm(z_next - subgoal)
        return Transition(
            obs=self.low_input(last.state, subgoal, z_now),
            action=last.action,
            reward=reward,
            next_obs=self.low_input(last.next_state, subgoal, z_next),
            discount=last.discount,
        )

    def rebased_subgoal(
        self, state: HLPSState, buffer: replay.ReplayState, env, offset, item: LowItem
    ) -> jax.Array:
        """The subgoal of stored steps rebuilt in the current latent frame:
        ``clip(z(s_seg) + a, ±subgoal_range)`` with ``a = item.high_action`` and ``z(s_seg)``
        the window latent (:meth:`window_latent`, current φ) of the segment's first state,
        ``item.seg_offset`` steps before the step at ``(env [B], offset [B])``. The caller
        guarantees that the T − 1 steps before that state are still stored
        (``offset ≥ T + k − 2``).

        Why: ``g`` is stored as an absolute latent, so once φ has moved (and under Eq.
        objective it keeps growing, docs/methods.md) an old transition's reward compares the
        current ``z(s_{t+1})`` with a point of an older frame. Any fixed ``g`` over a segment is
        a valid goal for the goal-conditioned low level, so relabelling it is off-policy-safe.

        Returns ``[B, d]``."""
        t = self.config.window
        seg_first = offset - item.seg_offset  # [B]
        cols = seg_first[:, None] + jnp.arange(-t + 1, 1)  # [B, T]
        sub = lambda field: buffer.replace(data=getattr(buffer.data, field))  # noqa: E731
        states = replay.gather(sub("state"), env, cols)
        flags = replay.gather(sub("done"), env, cols[:, :-1])  # episode ended after step j
        z_first, _ = self.window_latent(
            state.encoder_params, state.gp, states[:, :-1], flags, states[:, -1]
        )
        r = self.config.subgoal_range
        return jnp.clip(z_first + item.high_action, -r, r)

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

    def triplet_latents(self, encoder_params, gp: GPParams, batch: dict):
        """Latents of a :meth:`triplets` batch: ``(z [3, B, d], f [3, B, d], valid [B],
        states [3, B, S])`` for s_i, s_{i+1}, s_{i+k}. Each z is the batch posterior (Eq.
        batch) over its window of T states, f the encoder output; ``valid`` is 0 for a triplet
        that crosses an episode end."""
        cfg = self.config
        t, w = cfg.window, cfg.triplet_window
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
        return z, f, valid, target

    def representation_loss(
        self, encoder_params, gp: GPParams, batch: dict, encoder_old=None, stability=0.0
    ) -> jax.Array:
        """The representation objective on a triplet batch; triplets crossing an episode end
        weigh 0. ``objective='hlps'``: Eq. objective on (f, z); ``'triplet'``: LESSON's
        slowness hinge on z (the GP posterior means for HLPS-B, the encoder output for
        LESSON/HESS/HLPS-A). With ``encoder_old`` (HESS), ``stability ×`` the mean
        ‖φ(s_i) − φ_old(s_i)‖² over the better-learned half of the batch (per-triplet loss at
        or below its median: the paper's reading, see docs/methods.md) is added."""
        return self.representation_loss_and_scale(
            encoder_params, gp, batch, encoder_old, stability
        )[0]

    def representation_loss_and_scale(
        self, encoder_params, gp: GPParams, batch: dict, encoder_old=None, stability=0.0
    ) -> tuple[jax.Array, jax.Array]:
        """``(loss, k_distance)``: :meth:`representation_loss` and, from the same latents
        (no gradient), the latent's scale: the mean ‖z_i − z_{i+k}‖ over the valid triplets
        (for ``value_and_grad(..., has_aux=True)``)."""
        cfg = self.config
        z, f, valid, target = self.triplet_latents(encoder_params, gp, batch)
        far = jnp.linalg.norm(jax.lax.stop_gradient(z[0] - z[2]), axis=-1)
        scale = jnp.sum(valid * far) / jnp.maximum(jnp.sum(valid), 1.0)
        if cfg.objective == "hlps":
            cap = cfg.far_cap or None
            loss = hlps_loss(f[0], f[1], f[2], z[0], z[1], z[2], weights=valid, far_cap=cap)
            return loss, scale
        terms = lesson_terms(z[0], z[1], z[2], cfg.triplet_margin)
        loss = jnp.sum(valid * terms) / jnp.maximum(jnp.sum(valid), 1.0)
        if encoder_old is None:
            return loss, scale
        s_i = target[0]
        drift = jnp.sum(
            jnp.square(
                self.encode(encoder_params, s_i)
                - jax.lax.stop_gradient(self.encode(encoder_old, s_i))
            ),
            axis=-1,
        )
        easy = valid * (jax.lax.stop_gradient(terms) <= jnp.median(jax.lax.stop_gradient(terms)))
        return loss + stability * jnp.sum(easy * drift) / jnp.maximum(jnp.sum(easy), 1.0), scale

    # --- baselines' pieces ---------------------------------------------------------------
    def hiro_relabel(
        self, state: HLPSState, low_buffer: replay.ReplayState, env, items, key, writes
    ):
        """HIRO's off-policy correction (Nachum et al., 2018) for sampled high-level
        transitions ``items`` (``HighItem`` leaves ``[B, ...]`` of envs ``env [B]``).

        Candidates (``correction_candidates`` in all): the stored action, the achieved offset
        ``z(s_{t+k}) − z(s_t)``, and samples from ``N(offset, (½·range)²)``, clipped to the
        action box. z is the subgoal space's own latent under the current parameters: x, y,
        the encoder's f, or for the GP methods the window latents of
        :meth:`segment_latents`, the latent a subgoal is built on (f differs from it by the
        window posterior's shrinkage, ≈ 7 % at the GP's initial parameters and raw Ant
        distances: docs/methods.md, HIRO). The winner maximises the low level's
        log-likelihood of the segment's stored actions under its deterministic policy,
        ``−Σ_i ‖a_i − μ(s_i, g̃)‖²`` (actions are already in [−1, 1]), with
        ``g̃ = clip(z(s_t) + ã, ±subgoal_range)`` held over the segment (the absolute
        subgoal: HIRO's goal transition ``s + g − s'`` keeps exactly this point fixed).
        Segments whose steps are no longer in the low buffer (``writes − seg_start > size``)
        keep their action.

        Returns ``(actions [B, d], changed [] fraction of relabelled transitions)``.
        """
        cfg, k = self.config, self.config.k
        b, d = env.shape[0], cfg.latent_dim
        cols = (items.seg_start[:, None] + jnp.arange(k)) % low_buffer.capacity  # [B, k]
        steps = jax.tree.map(lambda buf: buf[env[:, None], cols], low_buffer.data)
        mask = (jnp.arange(k)[None] < items.seg_len[:, None]).astype(jnp.float32)
        stored = writes - items.seg_start <= low_buffer.size
        if cfg.uses_gp:
            z0, z_end = self.segment_latents(state, low_buffer, env, items, writes)
        else:
            z0 = self.latent(state.encoder_params, self.state_of(items.obs))
            z_end = self.latent(state.encoder_params, self.state_of(items.next_obs))
        offset = z_end - z0
        r = cfg.high_action_range
        noise = 0.5 * r * jax.random.normal(key, (cfg.correction_candidates - 2, b, d))
        cands = jnp.concatenate([items.action[None], offset[None], offset[None] + noise])
        cands = jnp.clip(cands, -r, r)  # [C, B, d]
        goals = jnp.clip(z0[None] + cands, -cfg.subgoal_range, cfg.subgoal_range)
        c = cands.shape[0]
        low_obs = self.low_input(
            jnp.broadcast_to(steps.state[None], (c,) + steps.state.shape),
            jnp.broadcast_to(goals[:, :, None], (c, b, k, d)),
        )
        mu = sac.act(state.low, low_obs, key, deterministic=True)  # [C, B, k, A]
        score = -jnp.sum(mask * jnp.sum(jnp.square(steps.action[None] - mu), -1), -1)
        best = jnp.where(stored, jnp.argmax(score, axis=0), 0)
        chosen = jnp.take_along_axis(cands, best[None, :, None], axis=0)[0]
        return chosen, jnp.mean(best != 0)

    def segment_latents(self, state: HLPSState, low_buffer: replay.ReplayState, env, items, writes):
        """Window latents (Eq. batch, current φ and GP) of the first and the last state of
        the segments ``items`` (``HighItem`` leaves ``[B, ...]`` of envs ``env [B]``), built
        from the low buffer as the low level's rewards are: ``s_t`` at write ``seg_start``
        with its T − 1 stored predecessors, and ``s_{t+len}``, the ``next_state`` of the
        segment's last step, with the T − 1 states before it. Episode ends among the
        predecessors leave them out of the window (``done`` flags), and so do predecessors
        older than the oldest stored write (``writes`` items written per env, the buffer
        holding the last ``size``): never written, or overwritten. One posterior call for
        both.

        Returns ``(z_first [B, d], z_end [B, d])``."""
        t, cap = self.config.window, low_buffer.capacity
        data = low_buffer.data
        oldest = writes - low_buffer.size

        def take(field, cols):
            return getattr(data, field)[env[:, None], cols % cap]

        def ended(cols):  # 1 where the window must stop: an episode end, or not stored
            return jnp.maximum(take("done", cols), (cols < oldest).astype(jnp.float32))

        first = items.seg_start[:, None] + jnp.arange(-t + 1, 0)  # s_t's predecessors
        last = items.seg_start + items.seg_len - 1  # the segment's last step
        end = last[:, None] + jnp.arange(-t + 2, 1)  # s_{t+len}'s predecessors (to s_last)
        no_end = jnp.zeros((env.shape[0], min(1, t - 1)))  # s_last's next is in its episode
        prefix = jnp.stack([take("state", first), take("state", end)])
        flags = jnp.stack([ended(first), jnp.concatenate([ended(end[:, :-1]), no_end], -1)])
        target = jnp.stack(
            [data.state[env, items.seg_start % cap], data.next_state[env, last % cap]]
        )
        z, _ = self.window_latent(state.encoder_params, state.gp, prefix, flags, target)
        return z[0], z[1]

    def mark_adjacency(self, adjacency: AdjacencyState, buffer: replay.ReplayState):
        """HRAC's adjacency from the newest step of every env: its cell and the cells of the
        previous ``k − 1`` states of the same episode are marked adjacent (both ways)."""
        k = self.config.k
        cols = (buffer.head - 1 - jnp.arange(k)) % buffer.capacity  # newest first
        cells = self.cell_of(buffer.data.next_state[:, cols, :2])  # [N, k]
        same = jnp.cumprod(1.0 - buffer.data.done[:, cols[1:]], axis=-1)  # [N, k−1]
        valid = (same * (jnp.arange(1, k) < buffer.size)).astype(jnp.uint8)
        now = jnp.broadcast_to(cells[:, :1], cells[:, 1:].shape)
        adjacent = adjacency.adjacent.at[now, cells[:, 1:]].max(valid)
        adjacent = adjacent.at[cells[:, 1:], now].max(valid)
        visited = adjacency.visited.at[cells[:, 0]].set(1.0)
        return adjacency.replace(adjacent=adjacent, visited=visited)

    def sample_cell_pairs(self, visited: jax.Array, key) -> jax.Array:
        """``[2, adjacency_batch]`` cell indices drawn uniformly from the visited cells, by
        inverse-CDF sampling: O(log C²) per draw (a categorical draws a Gumbel noise per cell
        and draw, C²·2B random numbers per step)."""
        cdf = jnp.cumsum(visited)
        u = jax.random.uniform(key, (2, self.config.adjacency_batch)) * cdf[-1]
        return jnp.minimum(jnp.searchsorted(cdf, u, side="right"), cdf.shape[0] - 1)

    def adjacency_batch_loss(self, params, adjacency: AdjacencyState, key) -> jax.Array:
        """HRAC's contrastive loss on ``adjacency_batch`` pairs of visited cells (a cell is
        adjacent to itself)."""
        pairs = self.sample_cell_pairs(adjacency.visited, key)
        label = jnp.maximum(adjacency.adjacent[pairs[0], pairs[1]], pairs[0] == pairs[1])
        psi = self.adjacency_net.apply(params, self.cell_centre(pairs))
        return adjacency_loss(psi[0], psi[1], label)

    def adjacency_penalty(self, params):
        """HRAC's high-level constraint ``λ·mean max(0, ‖ψ(s) − ψ(g)‖ − (m₊ + m₋)/2)`` for
        SAC's actor, with ``g = clip(s_xy + a)``."""
        cfg = self.config

        def penalty(obs, action):
            xy = obs[..., :2]
            goal = jnp.clip(xy + action, -cfg.subgoal_range, cfg.subgoal_range)
            psi = self.adjacency_net.apply(params, jnp.stack([xy, goal]))
            return cfg.adjacency_coeff * jnp.mean(
                jnp.maximum(0.0, safe_norm(psi[0] - psi[1]) - 1.1)
            )

        return penalty

    def count_visits(self, explore: ExploreState, buffer: replay.ReplayState, key) -> ExploreState:
        """HESS's bookkeeping for the newest step of every env: its cell's visit count (φ_old),
        the shortfall ‖z(s_{t+k}) − g‖ of actively chosen subgoals whose segment just ended (in
        the subgoal's cell; HESS scores only the count-selected ones, not the warm-up's uniform
        or the policy's subgoals), and fresh candidate states from the buffer."""
        newest = jax.tree.map(lambda x: x[:, (buffer.head - 1) % buffer.capacity], buffer.data)
        cells = self.latent_cell(self.encode(explore.encoder_old, newest.next_state))
        goal_cells = self.latent_cell(newest.subgoal)
        shortfall = safe_norm(newest.z_next - newest.subgoal)
        scored = newest.seg_end * newest.explored
        candidates = replay.sample(buffer, key, self.config.hess_candidates).state[:, 0]
        return explore.replace(
            counts=explore.counts.at[cells].add(1.0),
            potential_sum=explore.potential_sum.at[goal_cells].add(scored * shortfall),
            potential_n=explore.potential_n.at[goal_cells].add(scored),
            candidates=candidates,
        )

    def hess_stability_weight(self, env_steps) -> jax.Array:
        """HESS's stability weight λ for the encoder step at ``env_steps``: the first of
        ``hess_stability`` before ``hess_stability_switch`` env steps, the second from then on."""
        lo, hi = self.config.hess_stability
        return jnp.where(env_steps >= self.config.hess_stability_switch, hi, lo)

    def refresh_old_encoder(self, explore: ExploreState, encoder_params, env_steps, n: int):
        """HESS's φ_old ← φ (``encoder_params``) when the ``n`` env steps from ``env_steps``
        cross a multiple of ``hess_refresh_every``; otherwise ``explore`` unchanged."""
        refresh = due(env_steps, n, self.config.hess_refresh_every) > 0
        return explore.replace(
            encoder_old=jax.tree.map(
                lambda new, cur: jnp.where(refresh, new, cur), encoder_params, explore.encoder_old
            )
        )

    # --- learning ------------------------------------------------------------------------
    def update(
        self, state: HLPSState, buffers: HLPSBuffers, key, num_updates: int = 1, env_steps=0
    ):
        """One training step's updates for ``N = buffers.low.num_envs`` env steps starting at
        ``env_steps``: ``num_updates`` (low SAC + representation) pairs, the high-level SAC and
        GP steps that fall due (see :func:`due`), and the baselines' bookkeeping. Returns
        ``(state, metrics)``; ``high_*`` metrics are sums over the ``high_updates`` done."""
        cfg, n = self.config, buffers.low.num_envs
        k_low, k_rep, k_high, k_gp, k_extra = jax.random.split(key, 5)
        enc_tx, gp_tx = self._optimizers()
        adjacency, explore = state.adjacency, state.explore
        if adjacency is not None:
            adjacency = self.mark_adjacency(adjacency, buffers.low)
        stability = 0.0
        if explore is not None:
            explore = self.count_visits(explore, buffers.low, k_extra)
            stability = self.hess_stability_weight(env_steps)

        # Low level and representation, num_updates times; rewards use φ as of this step.
        u, b = num_updates, self.batch_size
        k_lb, k_lu = jax.random.split(k_low)
        lows = self.low_batch(state, buffers.low, k_lb, u * b)
        lows = jax.tree.map(lambda x: x.reshape((u, b) + x.shape[1:]), lows)
        trips = self.triplets(buffers.low, k_rep, u * cfg.encoder_batch)
        trips = jax.tree.map(lambda x: x.reshape((u, cfg.encoder_batch) + x.shape[1:]), trips)
        adj_tx = optax.adam(cfg.adjacency_lr)
        old = explore.encoder_old if explore is not None else None

        def low_and_representation(carry, xs):
            low, enc, enc_opt, adj = carry
            batch, trip, k = xs
            low, m = sac.update(low, batch, k)
            out = {f"low_{name}": v for name, v in m.items()}
            out["repr_loss"] = jnp.zeros(())
            if cfg.learns_encoder:
                (loss, scale), grads = jax.value_and_grad(
                    self.representation_loss_and_scale, has_aux=True
                )(enc, state.gp, trip, old, stability)
                upd, enc_opt = enc_tx.update(grads, enc_opt, enc)
                enc = optax.apply_updates(enc, upd)
                out["repr_loss"] = loss
                out["latent_k_distance"] = scale  # the latent's scale (Eq. objective has none)
            if adj is not None:
                # not fold_in(k, 1): that is split(k)[1], the key of SAC's actor noise above
                loss, grads = jax.value_and_grad(self.adjacency_batch_loss)(
                    adj.params, adj, jax.random.fold_in(k, ADJACENCY_SALT)
                )
                upd, opt = adj_tx.update(grads, adj.opt, adj.params)
                adj = adj.replace(params=optax.apply_updates(adj.params, upd), opt=opt)
                out["adjacency_loss"] = loss
            return (low, enc, enc_opt, adj), out

        (low, enc, enc_opt, adjacency), m_low = jax.lax.scan(
            low_and_representation,
            (state.low, state.encoder_params, state.encoder_opt, adjacency),
            (lows, trips, jax.random.split(k_lu, u)),
        )
        metrics = jax.tree.map(jnp.mean, m_low)

        # High level: one SAC update per k env steps, once a batch's worth of segments is
        # stored (the official code waits for more than its batch of 128).
        stored = buffers.high.size * n
        n_high = jnp.where(stored >= cfg.high_batch, due(env_steps, n, cfg.k), 0)
        names = ("critic_loss", "actor_loss", "alpha", "q")
        zeros = {f"high_{name}": jnp.zeros(()) for name in names}
        if cfg.correction == "hiro":
            zeros["relabel_changed"] = jnp.zeros(())
        penalty = self.adjacency_penalty(adjacency.params) if adjacency is not None else None
        writes = env_steps // n + 1  # low-level items written per env, this step's included
        relabel_state = state.replace(low=low, encoder_params=enc)

        def high_step(i, carry):
            high, sums = carry
            kb, ku, kr = jax.random.split(jax.random.fold_in(k_high, i), 3)
            env, start = replay.sample_indices(buffers.high, kb, cfg.high_batch)
            items = jax.tree.map(
                lambda x: x[:, 0], replay.gather(buffers.high, env, start[:, None])
            )
            batch = items.transition()
            sums = dict(sums)
            if cfg.correction == "hiro":
                action, changed = self.hiro_relabel(
                    relabel_state, buffers.low, env, items, kr, writes
                )
                batch = batch.replace(action=action)
                sums["relabel_changed"] = sums["relabel_changed"] + changed
            high, m = sac.update(high, batch, ku, actor_penalty=penalty)
            for name in names:
                sums[f"high_{name}"] = sums[f"high_{name}"] + m[name]
            return high, sums

        high, high_sums = repeat(n_high, math.ceil(n / cfg.k), high_step, (state.high, zeros))

        # GP hyper-parameters: one step per m env steps, same objective, encoder fixed.
        gp, gp_opt, n_gp = state.gp, state.gp_opt, jnp.zeros((), jnp.int32)
        if cfg.uses_gp:
            n_gp = due(env_steps, n, cfg.gp_every)
            bounds = self._gp_bounds()

            def gp_step(i, carry):
                gp, gp_opt = carry
                trip = self.triplets(buffers.low, jax.random.fold_in(k_gp, i), cfg.encoder_batch)
                grads = jax.grad(self.representation_loss, argnums=1)(enc, gp, trip)
                upd, gp_opt = gp_tx.update(grads, gp_opt, gp)
                return optax.apply_updates(gp, upd).clip(bounds), gp_opt

            gp, gp_opt = repeat(n_gp, math.ceil(n / cfg.gp_every), gp_step, (gp, gp_opt))

        if explore is not None:
            explore = self.refresh_old_encoder(explore, enc, env_steps, n)
        if cfg.logs_drift:  # how far stored subgoals lag φ
            span = cfg.window + cfg.k - 1
            # A fold-in constant that no split index reaches (fold_in(k, 1) == split(k)[1]).
            env, start = replay.sample_indices(
                buffers.low, jax.random.fold_in(k_extra, 0x5D1F7), cfg.drift_samples, window=span
            )
            offset = start + span - 1
            item = jax.tree.map(lambda x: x[:, 0], replay.gather(buffers.low, env, offset[:, None]))
            rebased = self.rebased_subgoal(
                state.replace(encoder_params=enc, gp=gp), buffers.low, env, offset, item
            )
            metrics["subgoal_drift"] = jnp.mean(safe_norm(rebased - item.subgoal))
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
            adjacency=adjacency,
            explore=explore,
        )
        return new, metrics

    # --- logging -------------------------------------------------------------------------
    BASE_LOG_COLUMNS = (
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

    @property
    def LOG_COLUMNS(self) -> tuple[str, ...]:  # noqa: N802 (the agent interface's name)
        """``metrics.csv`` columns: the HLPS ones, plus ``latent_k_distance`` (learned
        subgoal spaces: the mean k-step latent distance ‖z_i − z_{i+k}‖ over the step's
        encoder batches as each update saw them, the latent's scale), ``subgoal_drift``
        (learned subgoal spaces with ``relabel_latents``: mean ‖g_rebased − g_stored‖ over
        ``drift_samples`` stored steps, :meth:`rebased_subgoal` under the step's final
        φ; it includes the gap between the Kalman base of collection time and the window
        latent), ``relabel_changed`` (HIRO's correction), ``adjacency_loss`` (HRAC),
        ``explored`` (HESS: fraction of subgoals from active exploration)."""
        cfg, extra = self.config, ()
        if cfg.learns_encoder:
            extra += ("latent_k_distance",)
        if cfg.logs_drift:
            extra += ("subgoal_drift",)
        if cfg.correction == "hiro":
            extra += ("relabel_changed",)
        if cfg.adjacency_coeff > 0:
            extra += ("adjacency_loss",)
        if cfg.exploration == "hess":
            extra += ("explored",)
        return self.BASE_LOG_COLUMNS + extra

    @property
    def METRIC_COUNTS(self):  # noqa: N802
        """Metrics averaged over their own counts rather than over training steps with
        updates."""
        return types.MappingProxyType(
            {k: "high_updates" for k in self.LOG_COLUMNS if k.startswith("high_")}
            | {"relabel_changed": "high_updates"}
        )

    ROLLOUT_MEANS = types.MappingProxyType(
        {
            "subgoal_distance": ("subgoal_distance_sum", "segments"),
            "explored": ("explored_sum", "segments"),
        }
    )
