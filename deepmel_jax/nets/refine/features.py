"""Dense features for the refinement: a small Flax U-Net (learned) and the gradient direction of the blurred
log-grey image (hand-crafted), both as a list of levels (features, confidence, scale), coarse first.

Images in, maps out; nothing here knows poses, points or losses.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

_EPS = 1e-6


def l2_normalize(x: jax.Array, axis: int = -1) -> jax.Array:
    return x * jax.lax.rsqrt(jnp.sum(x * x, axis=axis, keepdims=True) + _EPS)


def _upsample2(x: jax.Array, like: jax.Array) -> jax.Array:
    """x [B, h, w, C] to like's [B, 2h, 2w, .]: bilinear with half-pixel centres and the edge row repeated, which
    is jax.image.resize's "bilinear" at a factor of 2 (to float rounding) as a fixed 0.75 / 0.25 stencil."""
    if like.shape[1:3] != (2 * x.shape[1], 2 * x.shape[2]):
        raise ValueError(f"_upsample2: {x.shape[1:3]} does not double to {like.shape[1:3]}")

    def double(x, axis):
        n = x.shape[axis]
        first, last = jax.lax.slice_in_dim(x, 0, 1, axis=axis), jax.lax.slice_in_dim(x, n - 1, n, axis=axis)
        prev = jnp.concatenate([first, jax.lax.slice_in_dim(x, 0, n - 1, axis=axis)], axis)
        nxt = jnp.concatenate([jax.lax.slice_in_dim(x, 1, n, axis=axis), last], axis)
        pair = jnp.stack([0.75 * x + 0.25 * prev, 0.75 * x + 0.25 * nxt], axis + 1)
        return pair.reshape(x.shape[:axis] + (2 * n,) + x.shape[axis + 1 :])

    return double(double(x, 1), 2)


class FeatureNet(nn.Module):
    """U-Net over one left image uint8 [B, H, W, 3] -> [(features [B, h, w, C] L2-normalised, confidence
    [B, h, w] in (0, 1), scale)] at 1/4 and full size, coarse first. Shared between live and taught images."""

    widths: Sequence[int] = (16, 32, 64)
    out_features: Sequence[int] = (16, 16)  # channels of the coarse and the fine level

    @nn.compact
    def __call__(self, images: jax.Array):
        x = images.astype(jnp.float32) / 255.0 - 0.5

        def block(x, c):
            x = nn.relu(nn.Conv(c, (3, 3))(x))
            return nn.relu(nn.Conv(c, (3, 3))(x))

        e1 = block(x, self.widths[0])
        e2 = block(nn.max_pool(e1, (2, 2), (2, 2)), self.widths[1])
        e3 = block(nn.max_pool(e2, (2, 2), (2, 2)), self.widths[2])
        d2 = block(jnp.concatenate([_upsample2(e3, e2), e2], -1), self.widths[1])
        d1 = block(jnp.concatenate([_upsample2(d2, e1), e1], -1), self.widths[0])
        levels = []
        for feat, c, scale in ((e3, self.out_features[0], 0.25), (d1, self.out_features[1], 1.0)):
            out = nn.Conv(c + 1, (1, 1))(feat)
            levels.append((l2_normalize(out[..., :c]), nn.sigmoid(out[..., c]), scale))
        return levels


def _gaussian_kernel(sigma: float) -> np.ndarray:
    r = max(1, int(np.ceil(3 * sigma)))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    return (k / k.sum()).astype(np.float32)


def _blur(x: jax.Array, sigma: float) -> jax.Array:
    """Separable Gaussian blur of [B, H, W] with edge padding."""
    k = jnp.asarray(_gaussian_kernel(sigma))
    r = (len(k) - 1) // 2
    x = jnp.pad(x, ((0, 0), (r, r), (r, r)), mode="edge")
    H, W = x.shape[1] - 2 * r, x.shape[2] - 2 * r
    x = sum(k[i] * x[:, i : i + H, :] for i in range(len(k)))
    return sum(k[i] * x[:, :, i : i + W] for i in range(len(k)))


def gradient_direction(images: jax.Array, sigmas: Sequence[float] = (2.0, 1.0), min_gradient: float = 0.02):
    """The unlearned features: per blur sigma (coarse first), the unit gradient of the blurred log-grey image
    (2 channels) and a confidence that fades out where the gradient is weaker than min_gradient (per px)."""
    g = images.astype(jnp.float32) @ jnp.array([0.299, 0.587, 0.114]) / 255.0
    g = jnp.log(g + 0.02)
    levels = []
    for sigma in sigmas:
        b = jnp.pad(_blur(g, sigma), ((0, 0), (1, 1), (1, 1)), mode="edge")
        gx = 0.5 * (b[:, 1:-1, 2:] - b[:, 1:-1, :-2])
        gy = 0.5 * (b[:, 2:, 1:-1] - b[:, :-2, 1:-1])
        grad = jnp.stack([gx, gy], -1)
        mag2 = jnp.sum(grad * grad, -1)
        levels.append((l2_normalize(grad), mag2 / (mag2 + min_gradient**2), 1.0))
    return levels
