"""The latent GP layer: Matérn-3/2 kernel and the batch GP posterior (Eq. batch).

HLPS models the encoder output ``f`` as a noisy observation of the latent subgoal ``z``
(paper §3.2, Eq. gp)::

    z ~ GP(0, κ(s, s')),    f = z + ε,  ε ~ N(0, σ²)

with the Matérn-3/2 kernel κ on the ℓ²-distance D between *states*. Every latent dimension
shares the kernel and the noise, so one Cholesky factor serves all of them.

Hyper-parameters are positive arrays: ``amplitude`` = γ², ``lengthscale`` = ℓ and
``noise`` = σ² (a variance). They are scalars, or arrays that broadcast against the leading
batch dimensions ``[...]`` of the inputs. :class:`GPParams` holds them unconstrained (logs).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.scipy.linalg import cho_factor, cho_solve

SQRT3 = math.sqrt(3.0)


def safe_norm(x: jax.Array, axis: int = -1) -> jax.Array:
    """Euclidean norm along ``axis`` whose gradient is 0 (not NaN) where the norm is 0."""
    sq = jnp.sum(jnp.square(x), axis=axis)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def pairwise_distance(x1: jax.Array, x2: jax.Array) -> jax.Array:
    """ℓ²-distances between two point sets.

    Args:
      x1: ``[..., N, D]``.
      x2: ``[..., M, D]``.

    Returns:
      ``[..., N, M]``, computed from differences (no ‖a‖²+‖b‖²−2ab cancellation), with a
      finite (zero) gradient at coincident points.
    """
    return safe_norm(x1[..., :, None, :] - x2[..., None, :, :], axis=-1)


def _hyper(value, batch_ndim: int, name: str, batch_shape) -> jax.Array:
    """A hyper-parameter broadcast against ``[..., N, M]``; checks it fits the batch shape."""
    value = jnp.asarray(value)
    try:
        jnp.broadcast_shapes(value.shape, tuple(batch_shape))
    except ValueError:
        raise ValueError(
            f"{name} has shape {value.shape}, which does not broadcast against the batch "
            f"shape {tuple(batch_shape)}; pass a scalar or an array of that batch shape"
        ) from None
    if value.ndim > batch_ndim:
        raise ValueError(
            f"{name} has shape {value.shape}, more dimensions than the batch shape "
            f"{tuple(batch_shape)}"
        )
    return value[..., None, None]


def matern32_from_distance(distance: jax.Array, amplitude, lengthscale) -> jax.Array:
    """Matérn-3/2 covariance γ²(1 + √3D/ℓ)·exp(−√3D/ℓ) of precomputed distances ``D ≥ 0``.

    ``amplitude`` and ``lengthscale`` broadcast elementwise against ``distance``.
    """
    scaled = SQRT3 * distance / lengthscale
    return amplitude * (1.0 + scaled) * jnp.exp(-scaled)


def _check_points(x: jax.Array, name: str) -> None:
    if x.ndim < 2:
        raise ValueError(f"{name} must have shape [..., N, D] (rank >= 2), got shape {x.shape}")


def matern32(x1: jax.Array, x2: jax.Array, amplitude, lengthscale) -> jax.Array:
    """Matérn-3/2 kernel matrix (paper §3.2): κ(s_i, s_j) = γ²(1+√3D/ℓ)exp(−√3D/ℓ).

    Args:
      x1: states ``[..., N, D]``.
      x2: states ``[..., M, D]``; the same leading batch dimensions as ``x1``.
      amplitude: γ² > 0, scalar or broadcastable to ``[...]``.
      lengthscale: ℓ > 0, scalar or broadcastable to ``[...]``.

    Returns:
      ``[..., N, M]``. Differentiable everywhere, also at D = 0 (the diagonal).
    """
    x1, x2 = jnp.asarray(x1), jnp.asarray(x2)
    _check_points(x1, "x1")
    _check_points(x2, "x2")
    if x1.shape[-1] != x2.shape[-1]:
        raise ValueError(
            f"x1 {x1.shape} and x2 {x2.shape} must have the same feature size (last axis)"
        )
    try:
        batch = jnp.broadcast_shapes(x1.shape[:-2], x2.shape[:-2])
    except ValueError:
        raise ValueError(
            f"the batch dimensions of x1 {x1.shape} and x2 {x2.shape} do not broadcast"
        ) from None
    amp = _hyper(amplitude, len(batch), "amplitude", batch)
    ell = _hyper(lengthscale, len(batch), "lengthscale", batch)
    return matern32_from_distance(pairwise_distance(x1, x2), amp, ell)


UNROLL_MAX = 8  # windows up to this many states use the unrolled factorisation


def cholesky_unrolled(a: jax.Array) -> list[list[jax.Array | None]]:
    """Lower Cholesky factor of small SPD matrices ``a [..., n, n]`` as nested lists of
    ``[...]`` arrays (``L[i][j]`` for ``j <= i``; ``None`` above the diagonal).

    The textbook column-by-column algorithm written out for a static ``n``: elementwise
    operations over the batch that XLA fuses, instead of a LAPACK/cuSOLVER call per batch of
    tiny matrices (HLPS's windows are 3 × 3; such a call breaks fusion, and its gradient adds
    triangular solves). Same operations as an unblocked ``potrf``, so the same round-off.
    """
    n = a.shape[-1]
    factor: list[list[jax.Array | None]] = [[None] * n for _ in range(n)]
    for j in range(n):
        diag = a[..., j, j]
        for k in range(j):
            diag = diag - jnp.square(factor[j][k])
        factor[j][j] = jnp.sqrt(diag)
        for i in range(j + 1, n):
            entry = a[..., i, j]
            for k in range(j):
                entry = entry - factor[i][k] * factor[j][k]
            factor[i][j] = entry / factor[j][j]
    return factor


def cho_solve_unrolled(factor: list[list[jax.Array | None]], b: jax.Array) -> jax.Array:
    """``(L Lᵀ)⁻¹ b`` for ``b [..., n, m]`` and a :func:`cholesky_unrolled` factor ``L``:
    forward then back substitution, written out for a static ``n``."""
    n = len(factor)
    y: list[jax.Array] = []
    for i in range(n):
        row = b[..., i, :]
        for k in range(i):
            row = row - factor[i][k][..., None] * y[k]
        y.append(row / factor[i][i][..., None])
    x: list[jax.Array | None] = [None] * n
    for i in reversed(range(n)):
        row = y[i]
        for k in range(i + 1, n):
            row = row - factor[k][i][..., None] * x[k]
        x[i] = row / factor[i][i][..., None]
    return jnp.stack(x, axis=-2)


def batch_posterior(
    x: jax.Array, f: jax.Array, amplitude, lengthscale, noise, *, unroll: bool | None = None
) -> tuple[jax.Array, jax.Array]:
    """Batch GP posterior of the latent subgoals over a set of states (Eq. batch).

    ``E[Z | S, F] = C (C + σ²I)⁻¹ F`` and ``V[Z | S, F] = diag(C − C (C + σ²I)⁻¹ C)``, with
    ``C_ij = κ(s_i, s_j)``, through one Cholesky factorisation of ``C + σ²I`` that serves the
    mean of every latent dimension and the variance at once. Up to ``UNROLL_MAX`` states per
    set the factorisation and solves are unrolled into fusible elementwise operations
    (:func:`cholesky_unrolled`); larger sets use ``jax.scipy.linalg.cho_factor``.

    Unlike the official code (which hands ``C + σ²I`` itself to ``torch.cholesky_solve``
    where the Cholesky factor is expected, shrinking the posterior to ≈ 0.36·F at its
    defaults), this is the exact posterior: ≈ γ²/(γ²+σ²)·F for isolated states.

    Args:
      x: support states ``[..., N, D]`` (in HLPS: B windows of T = 3 states, ``[B, 3, D]``).
      f: encoder outputs at those states ``[..., N, d]``.
      amplitude: γ² > 0, scalar or broadcastable to ``[...]``.
      lengthscale: ℓ > 0, scalar or broadcastable to ``[...]``.
      noise: σ² > 0 (a variance), scalar or broadcastable to ``[...]``.
      unroll: factorise with :func:`cholesky_unrolled` (``True``) or ``cho_factor``
        (``False``); ``None`` (default) unrolls for ``N <= UNROLL_MAX``.

    Returns:
      ``(mean [..., N, d], var [..., N])``: the posterior mean z of every latent dimension,
      and the posterior variance (shared by the latent dimensions), clipped at 0 against
      round-off.
    """
    x, f = jnp.asarray(x), jnp.asarray(f)
    _check_points(x, "x")
    _check_points(f, "f")
    if x.shape[:-1] != f.shape[:-1]:
        raise ValueError(
            f"x {x.shape} and f {f.shape} must agree on all but the last axis ([..., N])"
        )
    cov = matern32(x, x, amplitude, lengthscale)  # [..., N, N]
    n = x.shape[-2]
    sigma2 = _hyper(noise, x.ndim - 2, "noise", x.shape[:-2])
    gram = cov + sigma2 * jnp.eye(n, dtype=cov.dtype)
    d = f.shape[-1]
    # One pair of triangular solves for [F | C]: (C+σ²I)⁻¹F and (C+σ²I)⁻¹C.
    rhs = jnp.concatenate([f.astype(cov.dtype), cov], axis=-1)
    if (n <= UNROLL_MAX) if unroll is None else unroll:
        solved = cho_solve_unrolled(cholesky_unrolled(gram), rhs)
    else:
        solved = cho_solve(cho_factor(gram, lower=True), rhs)
    alpha, w = solved[..., :d], solved[..., d:]
    mean = cov @ alpha
    # diag(C W) = Σ_j C_ij W_ji; C is symmetric.
    var = jnp.diagonal(cov, axis1=-2, axis2=-1) - jnp.sum(cov * jnp.swapaxes(w, -1, -2), -1)
    return mean, jnp.maximum(var, 0.0)


@struct.dataclass
class GPParams:
    """Learnable GP hyper-parameters, stored unconstrained as logs (a pytree of 3 leaves).

    The official code also keeps log γ², log ℓ, log σ²; :meth:`positive` exponentiates.
    Use :meth:`create` to build from positive values.
    """

    log_amplitude: jax.Array
    log_lengthscale: jax.Array
    log_noise: jax.Array

    @classmethod
    def create(cls, amplitude=1.0, lengthscale=1.0, noise=0.05, dtype=jnp.float32) -> GPParams:
        """Parameters whose :meth:`positive` values are the given γ², ℓ, σ² (all > 0)."""
        values = {"amplitude": amplitude, "lengthscale": lengthscale, "noise": noise}
        for name, value in values.items():
            try:
                bad = bool(np.any(np.asarray(value) <= 0))
            except jax.errors.TracerArrayConversionError:  # traced: checked by the caller
                bad = False
            if bad:
                raise ValueError(f"GPParams.create: {name} must be > 0, got {value}")
        return cls(
            log_amplitude=jnp.log(jnp.asarray(amplitude, dtype)),
            log_lengthscale=jnp.log(jnp.asarray(lengthscale, dtype)),
            log_noise=jnp.log(jnp.asarray(noise, dtype)),
        )

    def positive(self) -> tuple[jax.Array, jax.Array, jax.Array]:
        """``(amplitude γ², lengthscale ℓ, noise σ²)``, all > 0."""
        return jnp.exp(self.log_amplitude), jnp.exp(self.log_lengthscale), jnp.exp(self.log_noise)

    def clip(self, log_bounds: dict[str, tuple[float, float]]) -> GPParams:
        """Project the logs into boxes, e.g. ``{"log_noise": (-3.0, -1.0)}`` (the official
        code clamps after every GP step)."""
        unknown = set(log_bounds) - {"log_amplitude", "log_lengthscale", "log_noise"}
        if unknown:
            raise ValueError(
                f"GPParams.clip: unknown fields {sorted(unknown)}; allowed: "
                "log_amplitude, log_lengthscale, log_noise"
            )
        changes = {k: jnp.clip(getattr(self, k), lo, hi) for k, (lo, hi) in log_bounds.items()}
        return self.replace(**changes)
