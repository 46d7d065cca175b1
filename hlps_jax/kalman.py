"""Online subgoal inference: the state-space form of the Matérn-3/2 GP (paper §3.4, appendix
"Online Inference"), filtered with a Kalman filter in constant memory per state.

Along an ordered sequence of states, with "time" the travelled state distance
``Δ_i = D(s_i, s_{i−1})``, the Matérn-3/2 prior is the SDE ``dx = F x dD + L dw`` on
``x = (z, dz/dD)`` with ``λ = √3/ℓ``::

    F = [[0, 1], [−λ², −2λ]],    P∞ = diag(γ², λ²γ²) = diag(γ², 3γ²/ℓ²)

Erratum: the paper prints Σ₀ = diag(γ², 3γ²/ℓ); the stationary covariance (the solution of
F P + P Fᵀ + L q Lᵀ = 0 with q = 4λ³γ²) is diag(γ², 3γ²/ℓ²), and only with it does the filter
reproduce the batch GP. The official code also multiplies F element-wise by a 2 × 2 distance
matrix before ``expm`` (losing the damping, so Q = 0); :func:`transition` uses the exact
closed-form discretisation instead.

Every latent dimension shares the kernel, so the state mean is ``[..., 2, d]`` and one
covariance ``[..., 2, 2]`` serves all d dimensions. Observation model h = (1, 0)ᵀ, noise σ².
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

SQRT3 = math.sqrt(3.0)


@struct.dataclass
class KalmanState:
    """Filter belief over ``x = (z, dz/dD)`` for every latent dimension.

    Attributes:
      mean: ``[..., 2, d]``.
      cov: ``[..., 2, 2]``, shared by the d latent dimensions.
    """

    mean: jax.Array
    cov: jax.Array

    @property
    def z_mean(self) -> jax.Array:
        """Posterior mean of the latent subgoal z, ``[..., d]``."""
        return self.mean[..., 0, :]

    @property
    def z_var(self) -> jax.Array:
        """Posterior variance of z, ``[...]`` (the same for every latent dimension)."""
        return self.cov[..., 0, 0]


def _mat2(a00, a01, a10, a11) -> jax.Array:
    """Stack four broadcastable arrays into ``[..., 2, 2]``."""
    a00, a01, a10, a11 = jnp.broadcast_arrays(a00, a01, a10, a11)
    return jnp.stack([jnp.stack([a00, a01], -1), jnp.stack([a10, a11], -1)], -2)


def stationary_covariance(amplitude, lengthscale) -> jax.Array:
    """P∞ = diag(γ², 3γ²/ℓ²), ``[..., 2, 2]`` for hyper-parameters of shape ``[...]``."""
    amplitude, lengthscale = jnp.asarray(amplitude), jnp.asarray(lengthscale)
    lam2 = 3.0 / jnp.square(lengthscale)
    zero = jnp.zeros_like(amplitude * lam2)
    return _mat2(amplitude + zero, zero, zero, amplitude * lam2)


def transition(delta, amplitude, lengthscale) -> tuple[jax.Array, jax.Array]:
    """Exact discretisation of the Matérn-3/2 SDE over a state distance Δ ≥ 0.

    ``A = expm(F Δ) = e^{−λΔ} [[1+λΔ, Δ], [−λ²Δ, 1−λΔ]]`` and ``Q = P∞ − A P∞ Aᵀ``, the
    latter written out entry by entry (exactly symmetric, no matrix products).

    Args:
      delta: ``[...]`` distances between consecutive states.
      amplitude: γ², broadcastable against ``delta``.
      lengthscale: ℓ, broadcastable against ``delta``.

    Returns:
      ``(A [..., 2, 2], Q [..., 2, 2])``. Δ = 0 gives A = I and Q = 0.
    """
    delta = jnp.asarray(delta)
    amplitude, lengthscale = jnp.asarray(amplitude), jnp.asarray(lengthscale)
    lam = SQRT3 / lengthscale
    ld = lam * delta
    decay = jnp.exp(-ld)
    a = _mat2(decay * (1.0 + ld), decay * delta, -decay * lam * ld, decay * (1.0 - ld))
    decay2 = jnp.square(decay)
    y = 2.0 * ld  # Q in terms of y = 2λΔ: e^{−2λΔ} = e^{−y}
    q00 = amplitude * _one_minus_exp_taylor2(y, decay2)
    q01 = 2.0 * amplitude * lam * jnp.square(ld) * decay2
    # 1 − e^{−y}(1 − y + y²/2) = (1 − e^{−y}) + e^{−y} y (1 − y/2): a sum of two positive
    # terms while y < 2 (where Q₁₁ ≈ 2y·λ²γ² is small), so no cancellation.
    q11 = amplitude * jnp.square(lam) * (-jnp.expm1(-y) + decay2 * y * (1.0 - 0.5 * y))
    return a, _mat2(q00, q01, q01, q11)  # both diagonal entries ≥ 0 by construction


# Below this y the series of :func:`_one_minus_exp_taylor2` is used: its first dropped term,
# y¹²/12!, is 6y⁹/12! ≈ 1.3e-8 of the sum (≈ y³/6) at y = 1; above it the closed form loses
# at most ≈ float32's ε / P(3, 1) ≈ 1e-6 relative (P(3, 1) = 0.080; 1.0e-6 measured).
_SERIES_BELOW = 1.0


def _one_minus_exp_taylor2(y, exp_minus_y):
    """``1 − e^{−y}(1 + y + y²/2)`` (the regularised incomplete gamma P(3, y); Q₀₀/γ² with
    y = 2λΔ) to float32 accuracy for every ``y ≥ 0``.

    Written out, the difference cancels catastrophically for small y (the result is
    ≈ y³/6): in float32 Q₀₀ was pure round-off below λΔ ≈ 1e-2 and Q came out indefinite.
    For ``y < 1`` it is ``e^{−y} Σ_{n≥3} yⁿ/n!`` instead (the tail of e^{y}'s series,
    summed to n = 11 by Horner's rule), with the series' argument masked so that neither
    branch's gradient overflows."""
    small = y < _SERIES_BELOW
    ys = jnp.where(small, y, 0.0)
    tail = jnp.ones_like(ys)
    for n in range(11, 3, -1):  # 1 + y/4 (1 + y/5 (… (1 + y/11)))
        tail = 1.0 + ys / n * tail
    series = exp_minus_y * ys**3 / 6.0 * tail
    closed = 1.0 - exp_minus_y * (1.0 + y + 0.5 * jnp.square(y))
    return jnp.where(small, series, closed)


def init(latent_dim: int, amplitude, lengthscale, batch_shape=(), dtype=None) -> KalmanState:
    """The prior belief at the start of an episode: mean 0, covariance P∞.

    Args:
      latent_dim: d, the number of latent dimensions.
      amplitude, lengthscale: γ², ℓ, scalars or broadcastable to ``batch_shape``.
      batch_shape: leading shape ``[...]`` (e.g. ``(num_envs,)``).

    Returns:
      ``KalmanState(mean [..., 2, d], cov [..., 2, 2])``.
    """
    p_inf = stationary_covariance(amplitude, lengthscale)
    if dtype is None:
        dtype = p_inf.dtype
    cov = jnp.broadcast_to(p_inf, tuple(batch_shape) + (2, 2)).astype(dtype)
    mean = jnp.zeros(tuple(batch_shape) + (2, latent_dim), dtype)
    return KalmanState(mean=mean, cov=cov)


def predict(state: KalmanState, delta, amplitude, lengthscale) -> KalmanState:
    """Prediction step: ``μ̃ = A μ``, ``Σ̃ = A Σ Aᵀ + Q`` for a travelled distance Δ ``[...]``."""
    a, q = transition(delta, amplitude, lengthscale)
    mean = jnp.einsum("...ij,...jd->...id", a, state.mean)
    cov = jnp.einsum("...ij,...jk,...lk->...il", a, state.cov, a) + q
    return KalmanState(mean=mean, cov=cov)


def correct(state: KalmanState, f, noise) -> KalmanState:
    """Update step with the encoder output ``f [..., d]`` observed through h = (1, 0)ᵀ.

    ``k = Σ̃h / (hᵀΣ̃h + σ²)``, ``μ = μ̃ + k (f − hᵀμ̃)``, ``Σ = Σ̃ − k hᵀ Σ̃``.
    """
    f = jnp.asarray(f)
    s = state.cov[..., 0, 0] + jnp.asarray(noise)  # innovation variance [...]
    gain = state.cov[..., :, 0] / s[..., None]  # [..., 2]
    innovation = f - state.mean[..., 0, :]  # [..., d]
    mean = state.mean + gain[..., :, None] * innovation[..., None, :]
    # Σ̃ − k hᵀ Σ̃ = Σ̃ − s k kᵀ (symmetric by construction).
    cov = state.cov - s[..., None, None] * gain[..., :, None] * gain[..., None, :]
    return KalmanState(mean=mean, cov=cov)


def update(state: KalmanState, delta, f, amplitude, lengthscale, noise) -> KalmanState:
    """One online step for a new state s_i: predict over ``Δ_i = D(s_i, s_{i−1})``, then
    condition on ``f_i = f(s_i)``. Pass ``delta = 0`` for the first state of an episode (the
    prediction is then the identity). Constant memory and cost per state.

    Args:
      state: belief after s_{i−1} (or :func:`init` at episode start).
      delta: ``[...]``.
      f: ``[..., d]``.
      amplitude, lengthscale, noise: γ², ℓ, σ², broadcastable to ``[...]``.

    Returns:
      The belief after s_i; its ``z_mean`` is the online subgoal representation z_i.
    """
    _check_online(state, delta, f)
    return correct(predict(state, delta, amplitude, lengthscale), f, noise)


def _check_online(state: KalmanState, delta, f) -> None:
    f, delta = jnp.asarray(f), jnp.asarray(delta)
    if f.ndim < 1 or state.mean.shape[-2:] != (2, f.shape[-1]):
        raise ValueError(
            f"f has shape {f.shape}, but the Kalman state's mean {state.mean.shape} expects "
            f"[..., {state.mean.shape[-1]}]"
        )
    try:
        jnp.broadcast_shapes(delta.shape, f.shape[:-1], state.cov.shape[:-2])
    except ValueError:
        raise ValueError(
            f"delta {delta.shape}, f {f.shape} and the Kalman state (cov {state.cov.shape}) "
            "must share the batch shape [...]"
        ) from None


def _check_trajectory(deltas, f) -> tuple[jax.Array, jax.Array]:
    deltas, f = jnp.asarray(deltas), jnp.asarray(f)
    if f.ndim < 2 or deltas.shape != f.shape[:-1]:
        raise ValueError(
            f"deltas must have shape [..., T] and f [..., T, d] with the same [..., T]; got "
            f"deltas {deltas.shape} and f {f.shape}"
        )
    # deltas[..., 0] is the distance to a state before the trajectory: ignored.
    return deltas.at[..., 0].set(0.0), f


def filter(deltas, f, amplitude, lengthscale, noise) -> tuple[jax.Array, jax.Array]:  # noqa: A001
    """Kalman filter over whole trajectories with ``lax.scan`` (paper §3.4).

    Args:
      deltas: ``[..., T]``, ``deltas[..., t] = D(s_t, s_{t−1})``; ``deltas[..., 0]`` is ignored.
      f: encoder outputs ``[..., T, d]``.
      amplitude, lengthscale, noise: γ², ℓ, σ², scalars or broadcastable to ``[...]``.

    Returns:
      ``(mean [..., T, d], var [..., T])``: the filtering posterior of z_t given f_0..f_t at
      every step. On ordered collinear states it equals :func:`hlps_jax.gp.batch_posterior`
      over the prefix s_0..s_t, evaluated at s_t.
    """
    deltas, f = _check_trajectory(deltas, f)
    batch = f.shape[:-2]
    state = init(f.shape[-1], amplitude, lengthscale, batch, dtype=jnp.result_type(f, float))
    amplitude, lengthscale, noise = (jnp.asarray(v) for v in (amplitude, lengthscale, noise))

    def step(state, inputs):
        delta, f_t = inputs
        state = correct(predict(state, delta, amplitude, lengthscale), f_t, noise)
        return state, (state.z_mean, state.z_var)

    _, (mean, var) = jax.lax.scan(
        step, state, (jnp.moveaxis(deltas, -1, 0), jnp.moveaxis(f, -2, 0))
    )
    return jnp.moveaxis(mean, 0, -2), jnp.moveaxis(var, 0, -1)


def _inv2(m: jax.Array) -> jax.Array:
    """Closed-form inverse of ``[..., 2, 2]`` matrices."""
    a, b, c, d = m[..., 0, 0], m[..., 0, 1], m[..., 1, 0], m[..., 1, 1]
    det = a * d - b * c
    return _mat2(d, -b, -c, a) / det[..., None, None]


def _mm(*ms: jax.Array) -> jax.Array:
    out = ms[0]
    for m in ms[1:]:
        out = jnp.einsum("...ij,...jk->...ik", out, m)
    return out


def _t(m: jax.Array) -> jax.Array:
    return jnp.swapaxes(m, -1, -2)


def filter_parallel(deltas, f, amplitude, lengthscale, noise) -> tuple[jax.Array, jax.Array]:
    """The same filtering posterior as :func:`filter`, by ``lax.associative_scan``: O(log T)
    depth instead of O(T) (parallel Kalman filter of Särkkä & García-Fernández, 2021).

    Each step becomes an element (A, b, C, η, J) of an associative operator whose prefix
    combination holds the filtering mean (b) and covariance (C). Same arguments and returns
    as :func:`filter`.
    """
    deltas, f = _check_trajectory(deltas, f)
    dtype = jnp.result_type(f, float)
    amplitude, lengthscale, noise = (jnp.asarray(v, dtype) for v in (amplitude, lengthscale, noise))
    # Time first: deltas [T, ...], y [T, ..., d].
    deltas, y = jnp.moveaxis(deltas, -1, 0).astype(dtype), jnp.moveaxis(f, -2, 0).astype(dtype)
    a, q = transition(deltas, amplitude, lengthscale)  # [T, ..., 2, 2]
    # The first element filters from the prior P∞ (its Q is P∞ and its A is dropped).
    first = jnp.arange(deltas.shape[0]).reshape((-1,) + (1,) * (deltas.ndim - 1)) == 0
    p_inf = jnp.broadcast_to(stationary_covariance(amplitude, lengthscale), q.shape)
    q = jnp.where(first[..., None, None], p_inf, q)
    s = q[..., 0, 0] + noise  # [T, ...]
    gain = q[..., :, 0] / s[..., None]  # [T, ..., 2]
    eye = jnp.eye(2, dtype=dtype)
    keep = eye - gain[..., :, None] * eye[0]  # I − k hᵀ
    elem_a = jnp.where(first[..., None, None], 0.0, _mm(keep, a))
    elem_b = gain[..., :, None] * y[..., None, :]  # [T, ..., 2, d]
    elem_c = q - s[..., None, None] * gain[..., :, None] * gain[..., None, :]
    a_row = jnp.where(first[..., None], 0.0, a[..., 0, :])  # hᵀA, [T, ..., 2]
    elem_eta = a_row[..., :, None] * y[..., None, :] / s[..., None, None]
    elem_j = a_row[..., :, None] * a_row[..., None, :] / s[..., None, None]

    def combine(earlier, later):
        a_i, b_i, c_i, eta_i, j_i = earlier
        a_j, b_j, c_j, eta_j, j_j = later
        m = _inv2(eye + _mm(c_i, j_j))  # (I + C_i J_j)⁻¹; (I + J_j C_i)⁻¹ = mᵀ
        a_jm = _mm(a_j, m)
        a_new = _mm(a_jm, a_i)
        b_new = _mm(a_jm, b_i + _mm(c_i, eta_j)) + b_j
        c_new = _mm(a_jm, c_i, _t(a_j)) + c_j
        a_it_n = _mm(_t(a_i), _t(m))
        eta_new = _mm(a_it_n, eta_j - _mm(j_j, b_i)) + eta_i
        j_new = _mm(a_it_n, j_j, a_i) + j_i
        return a_new, b_new, c_new, eta_new, j_new

    _, b, c, _, _ = jax.lax.associative_scan(
        combine, (elem_a, elem_b, elem_c, elem_eta, elem_j), axis=0
    )
    return jnp.moveaxis(b[..., 0, :], 0, -2), jnp.moveaxis(c[..., 0, 0], 0, -1)
