"""The pose task's loss and error sums: weighted 0.5 (xi - xi_hat)^T W (xi - xi_hat), and masked per-DOF squared errors.

Pure jnp functions of (pred, target, mask); the trainer and the evaluators call these and never re-derive them.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp

DEFAULT_WEIGHTS = (1.0, 1.0, 10.0)  # the paper's W = diag(1, 1, 10): theta in radians is ~10x smaller than x, y in m


def wrap_angle(theta_rad: jax.Array) -> jax.Array:
    """Angles wrapped to [-pi, pi) inside jitted code: the jnp twin of geometry.wrap_angle."""
    return (theta_rad + jnp.pi) % (2 * jnp.pi) - jnp.pi


def _mask_or_ones(mask, n: int) -> jax.Array:
    return jnp.ones((n,), jnp.float32) if mask is None else jnp.asarray(mask).astype(jnp.float32)


def pose_loss(
    pred: jax.Array, target: jax.Array, weights: Sequence[float] = DEFAULT_WEIGHTS, mask: jax.Array | None = None
) -> jax.Array:
    """Mean over the batch (over mask=True rows when a mask is given) of 0.5 (xi - xi_hat)^T diag(W) (xi - xi_hat).

    pred, target: [B, 3] = (x_m, y_m, theta_rad). The difference is taken as is (the paper's loss; labels are
    relative poses of nearby keyframes, far from the +-pi seam). An all-False mask gives 0, not NaN.
    """
    d = jnp.asarray(pred, jnp.float32) - jnp.asarray(target, jnp.float32)
    per_sample = 0.5 * jnp.sum(jnp.asarray(weights, jnp.float32) * d * d, axis=-1)
    m = _mask_or_ones(mask, per_sample.shape[0])
    return jnp.sum(per_sample * m) / jnp.maximum(jnp.sum(m), 1.0)


def gaussian_nll(log_var: jax.Array, sq_err: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Mean over the (masked) batch of 0.5 sum_d (e_d^2 exp(-s_d) + s_d): the negative log-likelihood (constant
    dropped) of errors e under N(0, exp(s)). log_var s, sq_err e^2: [B, 3]; pass e^2 with its gradient stopped to
    train only the variance (its minimum is s = log e^2)."""
    per_sample = 0.5 * jnp.sum(sq_err * jnp.exp(-log_var) + log_var, axis=-1)
    m = _mask_or_ones(mask, per_sample.shape[0])
    return jnp.sum(per_sample * m) / jnp.maximum(jnp.sum(m), 1.0)


def squared_errors(pred: jax.Array, target: jax.Array) -> jax.Array:
    """[B, 3] per-DOF squared errors; the theta difference is wrapped to [-pi, pi) first."""
    d = jnp.asarray(pred, jnp.float32) - jnp.asarray(target, jnp.float32)
    d = d.at[..., 2].set(wrap_angle(d[..., 2]))
    return d * d


def segment_squared_error_sums(
    pred: jax.Array, target: jax.Array, mask: jax.Array | None, segment_ids: jax.Array, num_segments: int
) -> tuple[jax.Array, jax.Array]:
    """Per-segment ([S, 3] squared-error sums, [S] counts) of valid rows; segment_ids int [B] in [0, S).

    The evaluators accumulate these over batches for every (repeat run, teach run) cell, then RMSE = sqrt(sum/count).
    """
    se = squared_errors(pred, target)
    m = _mask_or_ones(mask, se.shape[0])
    sums = jax.ops.segment_sum(se * m[:, None], segment_ids, num_segments=num_segments)
    counts = jax.ops.segment_sum(m, segment_ids, num_segments=num_segments)
    return sums, counts
