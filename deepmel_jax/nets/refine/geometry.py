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


def _rotate(R: jax.Array, p: jax.Array, t: jax.Array | None = None) -> list[jax.Array]:
    """R p (+ t) for points [..., 3], as three arrays [...] (element by element: no tiny matrix products)."""
    out = [R[i, 0] * p[..., 0] + R[i, 1] * p[..., 1] + R[i, 2] * p[..., 2] for i in range(3)]
    return out if t is None else [c + t[i] for i, c in enumerate(out)]


def project_parts(cam: Camera, p_v: jax.Array):
    """`project` as separate arrays [..., N]: (u, v, in_front, (x, y, z) of p_s)."""
    x, y, z = _rotate(cam.T_s_v[:3, :3], p_v, cam.T_s_v[:3, 3])
    front = z > MIN_DEPTH_M
    inv = 1.0 / jnp.where(front, z, MIN_DEPTH_M)
    return cam.f * x * inv + cam.cu, cam.f * y * inv + cam.cv, front, (x, y, z)


def project(cam: Camera, p_v: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(uv [..., N, 2] px, in_front bool [..., N], p_s [..., N, 3]) of vehicle-frame points in the left camera.

    A point behind or too near the camera gets in_front False and is projected at the clamped depth (finite)."""
    u, v, front, p_s = project_parts(cam, p_v)
    return jnp.stack([u, v], axis=-1), front, jnp.stack(p_s, axis=-1)


def project_jacobian(cam: Camera, p_s: tuple[jax.Array, jax.Array, jax.Array], front: jax.Array):
    """(d u / d p_v, d v / d p_v) at camera-frame points p_s (project_parts' (x, y, z), each [..., N]): two triples
    of arrays [..., N], one per vehicle-frame axis (zero for points not in front)."""
    x, y, z = p_s
    z = jnp.where(front, z, 1.0)
    fx = jnp.where(front, cam.f / z, 0.0)
    du = (fx, -fx * x / z)  # d u / d p_s = [fx, 0, du[1]]
    dv = (fx, -fx * y / z)  # d v / d p_s = [0, fx, dv[1]]
    R = cam.T_s_v[:3, :3]  # d p_s / d p_v
    return (
        tuple(du[0] * R[0, j] + du[1] * R[2, j] for j in range(3)),
        tuple(dv[0] * R[1, j] + dv[1] * R[2, j] for j in range(3)),
    )


def backproject(cam: Camera, uv: jax.Array, depth_m: jax.Array) -> jax.Array:
    """Vehicle-frame points [..., N, 3] of pixels uv [..., N, 2] at depths (along the optical axis) [..., N]."""
    p_s = jnp.stack([(uv[..., 0] - cam.cu) * depth_m / cam.f, (uv[..., 1] - cam.cv) * depth_m / cam.f, depth_m], -1)
    R, t = cam.T_s_v[:3, :3], cam.T_s_v[:3, 3]
    return jnp.stack(_rotate(R.T, p_s - t), -1)


def to_level(uv: jax.Array, scale: float) -> jax.Array:
    """Full-size pixel coordinates in a map `scale` times the size (pixel centres kept: (u + 0.5) s - 0.5)."""
    return (uv + 0.5) * scale - 0.5


def sample(fmap: jax.Array, uv: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Bilinear samples of fmap [H, W, C] at uv [N, 2] (u = column, v = row, pixel centres at integers):
    (values [N, C], d values / d uv [N, C, 2], inside bool [N]). Outside the map (less half a pixel) the sample is
    taken at the clamped position and inside is False."""
    val, d_du, d_dv, inside = sample_uv(fmap, uv[..., 0], uv[..., 1])
    return val, jnp.stack([d_du, d_dv], axis=-1), inside


def sample_uv(fmap: jax.Array, u: jax.Array, v: jax.Array):
    """`sample` at columns u and rows v [N] given apart, with the derivative in two arrays: (values [N, C],
    d / du [N, C], d / dv [N, C], inside [N])."""
    H, W = fmap.shape[0], fmap.shape[1]
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    u = jnp.clip(u, 0.0, W - 1.0)
    v = jnp.clip(v, 0.0, H - 1.0)
    u0 = jnp.clip(jnp.floor(u), 0, max(W - 2, 0)).astype(jnp.int32)
    v0 = jnp.clip(jnp.floor(v), 0, max(H - 2, 0)).astype(jnp.int32)
    a = (u - u0)[..., None]
    b = (v - v0)[..., None]
    # the four neighbours in one gather from the flattened map; the clamps above keep every index inside it
    i00 = v0 * W + u0
    du, dv = min(1, W - 1), min(1, H - 1) * W
    idx = jnp.stack([i00, i00 + du, i00 + dv, i00 + dv + du], -1)
    f = fmap.reshape(H * W, *fmap.shape[2:]).at[idx].get(mode="promise_in_bounds")
    f00, f01, f10, f11 = f[..., 0, :], f[..., 1, :], f[..., 2, :], f[..., 3, :]
    top = f00 + a * (f01 - f00)
    bot = f10 + a * (f11 - f10)
    return top + b * (bot - top), (1 - b) * (f01 - f00) + b * (f11 - f10), bot - top, inside
