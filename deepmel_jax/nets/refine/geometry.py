"""The refinement's camera model in JAX: planar poses, projection of vehicle-frame points through T_s_v, and
bilinear sampling of feature maps with its derivative. Pure functions of arrays; no parameters, no data.

Poses are (x, y, theta_rad) planar transforms; `apply_pose(q, p)` maps points p of frame a into frame b for
q = T_b_a. Every division is guarded so a masked or degenerate input gives finite values and gradients.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

MIN_DEPTH_M = 0.1  # a point nearer the camera than this is treated as behind it


class Camera(NamedTuple):
    """Pinhole (f, cu, cv) in px of the full-size image, and T_s_v [4,4] (left camera <- vehicle)."""

    f: jax.Array
    cu: jax.Array
    cv: jax.Array
    T_s_v: jax.Array

    @classmethod
    def from_intrinsics(cls, K, dtype=jnp.float32) -> "Camera":
        return cls(
            jnp.asarray(K.f, dtype), jnp.asarray(K.cu, dtype), jnp.asarray(K.cv, dtype), jnp.asarray(K.T_s_v, dtype)
        )


def se2_compose(q_c_b: jax.Array, q_b_a: jax.Array) -> jax.Array:
    c, s = jnp.cos(q_c_b[..., 2]), jnp.sin(q_c_b[..., 2])
    x = q_c_b[..., 0] + c * q_b_a[..., 0] - s * q_b_a[..., 1]
    y = q_c_b[..., 1] + s * q_b_a[..., 0] + c * q_b_a[..., 1]
    th = q_c_b[..., 2] + q_b_a[..., 2]
    return jnp.stack([x, y, jnp.arctan2(jnp.sin(th), jnp.cos(th))], axis=-1)


def se2_invert(q_b_a: jax.Array) -> jax.Array:
    c, s = jnp.cos(q_b_a[..., 2]), jnp.sin(q_b_a[..., 2])
    x, y = q_b_a[..., 0], q_b_a[..., 1]
    return jnp.stack([-(c * x + s * y), s * x - c * y, -q_b_a[..., 2]], axis=-1)


def apply_pose(q_b_a: jax.Array, p_a: jax.Array) -> jax.Array:
    """Points [..., N, 3] of frame a in frame b, for a planar pose q_b_a [..., 3] (rotation about z)."""
    c, s = jnp.cos(q_b_a[..., 2])[..., None], jnp.sin(q_b_a[..., 2])[..., None]
    x = c * p_a[..., 0] - s * p_a[..., 1] + q_b_a[..., 0, None]
    y = s * p_a[..., 0] + c * p_a[..., 1] + q_b_a[..., 1, None]
    return jnp.stack([x, y, p_a[..., 2]], axis=-1)


def project(cam: Camera, p_v: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(uv [..., N, 2] px, in_front bool [..., N], p_s [..., N, 3]) of vehicle-frame points in the left camera.

    A point behind or too near the camera gets in_front False and is projected at the clamped depth (finite)."""
    p_s = jnp.einsum("ij,...nj->...ni", cam.T_s_v[:3, :3], p_v) + cam.T_s_v[:3, 3]
    z = p_s[..., 2]
    front = z > MIN_DEPTH_M
    zc = jnp.where(front, z, MIN_DEPTH_M)
    uv = jnp.stack([cam.f * p_s[..., 0] / zc + cam.cu, cam.f * p_s[..., 1] / zc + cam.cv], axis=-1)
    return uv, front, p_s


def project_jacobian(cam: Camera, p_s: jax.Array, front: jax.Array) -> jax.Array:
    """d uv / d p_v [..., N, 2, 3] at camera-frame points p_s (zero for points not in front)."""
    z = jnp.where(front, p_s[..., 2], 1.0)
    fx = cam.f / z
    zero = jnp.zeros_like(z)
    d_uv_d_ps = jnp.stack(
        [jnp.stack([fx, zero, -fx * p_s[..., 0] / z], -1), jnp.stack([zero, fx, -fx * p_s[..., 1] / z], -1)], axis=-2
    )
    d_uv_d_ps = jnp.where(front[..., None, None], d_uv_d_ps, 0.0)
    return d_uv_d_ps @ cam.T_s_v[:3, :3]


def backproject(cam: Camera, uv: jax.Array, depth_m: jax.Array) -> jax.Array:
    """Vehicle-frame points [..., N, 3] of pixels uv [..., N, 2] at depths (along the optical axis) [..., N]."""
    p_s = jnp.stack([(uv[..., 0] - cam.cu) * depth_m / cam.f, (uv[..., 1] - cam.cv) * depth_m / cam.f, depth_m], -1)
    R, t = cam.T_s_v[:3, :3], cam.T_s_v[:3, 3]
    return jnp.einsum("ji,...nj->...ni", R, p_s - t)


def to_level(uv: jax.Array, scale: float) -> jax.Array:
    """Full-size pixel coordinates in a map `scale` times the size (pixel centres kept: (u + 0.5) s - 0.5)."""
    return (uv + 0.5) * scale - 0.5


def sample(fmap: jax.Array, uv: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Bilinear samples of fmap [H, W, C] at uv [N, 2] (u = column, v = row, pixel centres at integers):
    (values [N, C], d values / d uv [N, C, 2], inside bool [N]). Outside the map (less half a pixel) the sample is
    taken at the clamped position and inside is False."""
    val, d_du, d_dv, inside = sample_parts(fmap, uv)
    return val, jnp.stack([d_du, d_dv], axis=-1), inside


def sample_parts(fmap: jax.Array, uv: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """`sample` with the derivative in two arrays: (values [N, C], d / du [N, C], d / dv [N, C], inside [N])."""
    H, W = fmap.shape[0], fmap.shape[1]
    u, v = uv[..., 0], uv[..., 1]
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    u = jnp.clip(u, 0.0, W - 1.0)
    v = jnp.clip(v, 0.0, H - 1.0)
    u0 = jnp.clip(jnp.floor(u), 0, max(W - 2, 0)).astype(jnp.int32)
    v0 = jnp.clip(jnp.floor(v), 0, max(H - 2, 0)).astype(jnp.int32)
    u1 = jnp.minimum(u0 + 1, W - 1)
    v1 = jnp.minimum(v0 + 1, H - 1)
    a = (u - u0)[..., None]
    b = (v - v0)[..., None]
    f00, f01 = fmap[v0, u0], fmap[v0, u1]
    f10, f11 = fmap[v1, u0], fmap[v1, u1]
    top = f00 + a * (f01 - f00)
    bot = f10 + a * (f11 - f10)
    return top + b * (bot - top), (1 - b) * (f01 - f00) + b * (f11 - f10), bot - top, inside
