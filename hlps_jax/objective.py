"""Representation objectives over triplets (s_t, s_{t+1}, s_{t+k}).

- :func:`hlps_loss`: the HLPS objective (paper §3.3, Eq. objective),
  ``L = Δf¹/Δfᵏ · log(1 + exp(Δz¹ − Δzᵏ))``, averaged over the batch.
- :func:`lesson_loss`: LESSON's slowness objective (Li et al., 2021), for the baselines.
- :func:`adjacency_loss`: HRAC's contrastive adjacency objective (Zhang et al., 2020).

Every input is ``[..., d]`` (usually ``[B, d]``) with identical shapes; the loss is the mean
over all leading dimensions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hlps_jax.gp import safe_norm


def _check_same_shape(**arrays) -> list[jax.Array]:
    arrays = {k: jnp.asarray(v) for k, v in arrays.items()}
    shapes = {k: v.shape for k, v in arrays.items()}
    first = next(iter(shapes.values()))
    if len(set(shapes.values())) != 1 or len(first) < 1:
        listing = ", ".join(f"{k} {s}" for k, s in shapes.items())
        raise ValueError(f"all inputs must have the same shape [..., d] (rank >= 1); got {listing}")
    return list(arrays.values())


def _weighted_mean(per_sample, weights):
    if weights is None:
        return jnp.mean(per_sample)
    weights = jnp.broadcast_to(jnp.asarray(weights, per_sample.dtype), per_sample.shape)
    return jnp.sum(weights * per_sample) / jnp.maximum(jnp.sum(weights), 1.0)


def hlps_loss(
    f_t, f_t1, f_tk, z_t, z_t1, z_tk, eps: float = 1e-6, weights=None, far_cap=None
) -> jax.Array:
    """The HLPS objective (Eq. objective), a batch mean of

    ``(Δf¹ + ε) / (Δfᵏ + ε) · softplus(Δz¹ − Δzᵏ)``

    with ``Δf¹ = ‖f_t − f_{t+1}‖``, ``Δfᵏ = ‖f_t − f_{t+k}‖`` (encoder outputs) and
    ``Δz¹``, ``Δzᵏ`` the same for the GP posterior means z. The softplus pulls one-step
    neighbours together and pushes k-step ones apart in z; the ratio, a relative distance in
    f, carries gradient to the encoder too.

    The paper states Δ only up to proportionality; here they are plain Euclidean norms. The
    small ε (not in the paper) keeps value and gradient finite when distances are 0: two
    coincident k-step states give the ratio 1 instead of a division by zero.

    Eq. objective has no scale: the ratio is unchanged when f and z grow by a common factor,
    and ``softplus(c·(Δz¹ − Δzᵏ))`` falls as c grows wherever Δzᵏ > Δz¹, so the loss keeps
    rewarding a larger latent (the softplus replaces the hinge margin that bounds LESSON's;
    docs/methods.md measures the growth). ``far_cap`` (not in the paper) bounds it:
    ``softplus(Δz¹ − min(Δzᵏ, far_cap))`` stops pushing k-step states apart once they are
    ``far_cap`` apart, and the pull on Δz¹ then shrinks the scale back.

    Args:
      f_t, f_t1, f_tk: encoder outputs ``[..., d]`` at s_t, s_{t+1}, s_{t+k}.
      z_t, z_t1, z_tk: latent subgoals ``[..., d]`` at the same states.
      eps: ε ≥ 0 added to both norms of the ratio.
      weights: optional ``[...]`` non-negative sample weights (e.g. 0 for a triplet whose
        s_{t+k} lies in another episode); the loss is then ``Σ w·ℓ / max(Σ w, 1)``.
      far_cap: optional cap ``> 0`` on Δzᵏ inside the softplus; ``None`` (default): the
        paper's uncapped objective.

    Returns:
      Scalar loss.
    """
    if far_cap is not None and not far_cap > 0:
        raise ValueError(f"far_cap must be > 0 or None, got {far_cap}")
    f_t, f_t1, f_tk, z_t, z_t1, z_tk = _check_same_shape(
        f_t=f_t, f_t1=f_t1, f_tk=f_tk, z_t=z_t, z_t1=z_t1, z_tk=z_tk
    )
    ratio = (safe_norm(f_t - f_t1) + eps) / (safe_norm(f_t - f_tk) + eps)
    far = safe_norm(z_t - z_tk)
    if far_cap is not None:
        far = jnp.minimum(far, far_cap)
    margin = safe_norm(z_t - z_t1) - far
    return _weighted_mean(ratio * jax.nn.softplus(margin), weights)


def lesson_terms(phi_t, phi_t1, phi_tk, margin: float = 1.0) -> jax.Array:
    """Per-sample LESSON slowness terms ``[...]`` (see :func:`lesson_loss`)."""
    phi_t, phi_t1, phi_tk = _check_same_shape(phi_t=phi_t, phi_t1=phi_t1, phi_tk=phi_tk)
    near = jnp.mean(jnp.square(phi_t - phi_t1), axis=-1)
    far = jnp.mean(jnp.square(phi_t - phi_tk), axis=-1)
    return near + jnp.maximum(0.0, margin - far)


def adjacency_loss(psi_a, psi_b, adjacent, margins=(1.0, 1.2), weights=None) -> jax.Array:
    """HRAC's contrastive adjacency loss (Zhang et al., 2020), a batch mean of

    ``l·max(0, d − m₊) + (1 − l)·max(0, m₋ − d)``, ``d = ‖ψ_a − ψ_b‖``,

    pulling k-step-adjacent cells (``l = 1``) within m₊ = 1.0 and pushing the others beyond
    m₋ = 1.2 in ψ space.

    Args:
      psi_a, psi_b: embeddings ``[..., e]`` of the two cells of each pair.
      adjacent: labels ``[...]`` in {0, 1}.
      margins: (m₊, m₋).
      weights: optional sample weights ``[...]``.
    """
    psi_a, psi_b = _check_same_shape(psi_a=psi_a, psi_b=psi_b)
    d = safe_norm(psi_a - psi_b)
    label = jnp.asarray(adjacent, d.dtype)
    per = label * jnp.maximum(0.0, d - margins[0]) + (1 - label) * jnp.maximum(0.0, margins[1] - d)
    return _weighted_mean(per, weights)


def lesson_loss(phi_t, phi_t1, phi_tk, margin: float = 1.0, weights=None) -> jax.Array:
    """LESSON's slowness objective, as the official code computes it:

    ``mean_b[ mean_d(φ_t − φ_{t+1})² + max(0, margin − mean_d(φ_t − φ_{t+k})²) ]``

    (squared distances averaged over the d latent dimensions, not square-rooted; hinge
    margin 1).

    Args:
      phi_t, phi_t1, phi_tk: representations ``[..., d]`` of s_t, s_{t+1}, s_{t+k}.
      margin: hinge margin on the k-step squared distance.
      weights: optional ``[...]`` sample weights, as in :func:`hlps_loss`.

    Returns:
      Scalar loss.
    """
    return _weighted_mean(lesson_terms(phi_t, phi_t1, phi_tk, margin), weights)
