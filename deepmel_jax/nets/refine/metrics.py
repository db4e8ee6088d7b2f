"""What the refinement is scored by and trained from, beside the loss it differentiates (Refiner.loss, model.py):
noisy initial poses drawn from (seed, step), each pair's median reprojection error and the success threshold.
Pure functions of their arguments; no training loop and no files here.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .model import reprojection_errors

SUCCESS_PX = 1.0  # a refined pair succeeds when its taught points' median reprojection error is below this


def init_poses(labels: np.ndarray, noise: list[float], seed: int, step: int) -> np.ndarray:
    """labels [B, 3] plus Gaussian noise (x_m, y_m, theta_deg std), drawn from (seed, step): the same every run."""
    std = np.array([noise[0], noise[1], np.deg2rad(noise[2])])
    eps = np.random.default_rng([int(seed), int(step), 21]).standard_normal(labels.shape) * std
    return (labels + eps).astype(np.float32)


_reprojection_errors = jax.jit(reprojection_errors)  # compiled once per shape, not op by op


def pair_errors(cam, batch: dict, xi: np.ndarray) -> np.ndarray:
    """Median reprojection error (px) of each pair's taught points under xi against the label."""
    err, m = _reprojection_errors(
        cam, jnp.asarray(batch["points"]), jnp.asarray(batch["valid"]), jnp.asarray(xi), jnp.asarray(batch["labels"])
    )
    err = np.where(np.asarray(m), np.asarray(err), np.nan)
    with np.errstate(all="ignore"):
        return np.nanmedian(err, axis=1)
