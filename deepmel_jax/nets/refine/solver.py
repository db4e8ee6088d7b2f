"""The differentiable planar 3-DOF solver: Levenberg-Marquardt on the feature residual of taught points projected
into the live image, Cauchy IRLS weights times both confidences, coarse to fine, a fixed number of iterations.

Pure JAX on one pair (vmap for a batch); it knows nothing of networks, data or losses. No input (no valid point,
points behind the camera, a singular system) gives NaN forward or backward: such a pair keeps its initial pose
and is flagged failed.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp

from .geometry import Camera, apply_pose, project_jacobian, project_parts, sample_uv, se2_compose, se2_invert, to_level

MIN_POINTS = 8  # fewer valid points than this: no step, and the pair fails
_TINY = 1e-12
_NO_INFORMATION = 1e-10  # a Hessian of smaller trace (a flat map, zero weights) says nothing
FAILED_VARIANCE = 1e6  # the covariance diagonal of a failed pair: no information


class Level(NamedTuple):
    """One scale of one pair: the live map and the taught points' features (both L2-normalised per point)."""

    live: jax.Array  # [h, w, C] live features
    live_conf: jax.Array  # [h, w] in [0, 1]
    taught: jax.Array  # [N, C] taught features at the points
    taught_conf: jax.Array  # [N] in [0, 1]
    scale: float  # the map's size over the full image's (static)


class Result(NamedTuple):
    """The solver's answer for one pair; xi = T_tgt_src (x_m, y_m, theta_rad), as the networks' labels."""

    xi: jax.Array  # [3] the refined pose (the initial one where failed)
    xi_levels: jax.Array  # [L, 3] the pose after each level
    covariance: jax.Array  # [3, 3] of xi: the scaled inverse Hessian of the last level
    cost: jax.Array  # [] the last level's mean robust cost over its valid points
    num_valid: jax.Array  # [] valid points at the last iteration of the last level
    failed: jax.Array  # [] bool


def cauchy_weight(sq: jax.Array, c2: float) -> jax.Array:
    """rho'(s) of the Cauchy loss rho(s) = c2 log(1 + s / c2) on squared residuals s."""
    return 1.0 / (1.0 + sq / c2)


def _adjugate_det(A: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(adj(A), det(A)) of a 3x3 A in closed form: a few dozen products, nothing to factorize or compile."""
    c = [
        [
            A[(i + 1) % 3, (j + 1) % 3] * A[(i + 2) % 3, (j + 2) % 3]
            - A[(i + 1) % 3, (j + 2) % 3] * A[(i + 2) % 3, (j + 1) % 3]
            for j in range(3)
        ]
        for i in range(3)
    ]  # cofactors
    det = A[0, 0] * c[0][0] + A[0, 1] * c[0][1] + A[0, 2] * c[0][2]
    return jnp.stack([jnp.stack([c[j][i] for j in range(3)]) for i in range(3)]), det


def guarded_solve(A: jax.Array, b: jax.Array, ok: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(A^-1 b, ok) for a symmetric 3x3 A (b [3] or [3, k]), (0, False) where ok is False or A is near singular;
    finite gradients either way (A is swapped for the identity before the solve, not after)."""
    scale = jnp.maximum(jnp.trace(A) / 3.0, _TINY)
    _, det = _adjugate_det(A / scale)
    ok = ok & jnp.isfinite(det) & (det > 1e-9) & jnp.all(jnp.isfinite(b))
    adj, det = _adjugate_det(jnp.where(ok, A / scale, jnp.eye(3, dtype=A.dtype)))
    x = (adj @ jnp.where(ok, b, 0.0)) / (det * jnp.where(ok, scale, 1.0))
    return jnp.where(ok, x, 0.0), ok


def _point_terms(cam: Camera, points_v, valid, q_src_tgt, level: Level, cauchy_c2: float):
    """At pose q = T_src_tgt, per taught point: residual r [N, C], the live features' derivative along u and v
    (du, dv [N, C]), the rows of d uv / d delta for the left update q <- delta (+) q (m0 = d u, m1 = d v: triples
    of [N], one per DOF), squared residual sq [N], weight w [N] and mask [N]. The live confidence is sampled with
    the features, as one more channel. Element by element throughout: no small matrix products per point."""
    p_src = apply_pose(q_src_tgt, points_v)
    u, v, front, p_cam = project_parts(cam, p_src)
    C, s = level.live.shape[-1], level.scale
    val, du, dv, inside = sample_uv(
        jnp.concatenate([level.live, level.live_conf[..., None]], -1), to_level(u, s), to_level(v, s)
    )
    conf, val, du, dv = val[:, C], val[:, :C], du[:, :C], dv[:, :C]
    r = val - level.taught
    mask = valid & front & inside
    # d uv / d p_src (level pixels), times d p_src / d delta = [[1, 0, -y], [0, 1, x], [0, 0, 0]]
    x, y = p_src[:, 0], p_src[:, 1]
    m0, m1 = ((s * d[0], s * d[1], s * (d[1] * x - d[0] * y)) for d in project_jacobian(cam, p_cam, front))
    sq = jnp.sum(r * r, axis=-1)
    w = jnp.where(mask, level.taught_conf * conf * cauchy_weight(sq, cauchy_c2), 0.0)
    return r, du, dv, m0, m1, sq, w, mask


def linearize(cam: Camera, points_v: jax.Array, valid: jax.Array, q_src_tgt: jax.Array, level: Level, cauchy_c2: float):
    """At pose q = T_src_tgt: (residuals [N, C], Jacobians d r / d delta [N, C, 3] for the left update
    q <- delta (+) q, weights [N], mask [N]) of the taught points in the live map. The explicit Jacobian of what
    normal_equations reduces (which the solver uses: it never forms J)."""
    r, du, dv, m0, m1, _, w, mask = _point_terms(cam, points_v, valid, q_src_tgt, level, cauchy_c2)
    J = du[..., None] * jnp.stack(m0, -1)[:, None, :] + dv[..., None] * jnp.stack(m1, -1)[:, None, :]
    return r, J, w, mask


def normal_equations(cam: Camera, points_v, valid, q_src_tgt, level: Level, cauchy_c2: float):
    """(H = J^T W J [3, 3], g = J^T W r [3], squared residuals [N], weights [N], mask [N]) at q = T_src_tgt, with
    J and r as linearize gives them, reduced over the channels point by point (J_n = D_n M_n, D_n = [du dv] of
    [C, 2], so J_n^T J_n = M_n^T (D_n^T D_n) M_n): no [N, C, 3] array is formed."""
    r, du, dv, m0, m1, sq, w, mask = _point_terms(cam, points_v, valid, q_src_tgt, level, cauchy_c2)
    wuu, wuv, wvv = w * jnp.sum(du * du, -1), w * jnp.sum(du * dv, -1), w * jnp.sum(dv * dv, -1)
    # the six entries of the symmetric H, each one sum over the points of element-wise products
    entries = {
        (i, j): jnp.sum(wuu * m0[i] * m0[j] + wuv * (m0[i] * m1[j] + m1[i] * m0[j]) + wvv * m1[i] * m1[j])
        for i in range(3)
        for j in range(i, 3)
    }
    H = jnp.stack([jnp.stack([entries[min(i, j), max(i, j)] for j in range(3)]) for i in range(3)])
    wur, wvr = w * jnp.sum(du * r, -1), w * jnp.sum(dv * r, -1)
    g = jnp.stack([jnp.sum(wur * m0[i] + wvr * m1[i]) for i in range(3)])
    return H, g, sq, w, mask


def _robust_cost(sq, mask, n, cauchy_c2):
    return jnp.sum(jnp.where(mask, cauchy_c2 * jnp.log1p(sq / cauchy_c2), 0.0)) / jnp.maximum(n, 1)


def lm_step(cam, points_v, valid, q, level: Level, damping: jax.Array, cauchy_c2: float):
    """One damped Gauss-Newton step: (new q, cost, valid count, Hessian, step ok)."""
    H, g, sq, _, mask = normal_equations(cam, points_v, valid, q, level, cauchy_c2)
    n = jnp.sum(mask)
    Hd = H + jnp.diag(damping * (jnp.diag(H) + 1e-6)) + 1e-9 * jnp.eye(3, dtype=H.dtype)
    delta, ok = guarded_solve(Hd, -g, (n >= MIN_POINTS) & (jnp.trace(H) > _NO_INFORMATION))
    return se2_compose(delta, q), _robust_cost(sq, mask, n, cauchy_c2), n, H, ok


def refine_pair(
    cam: Camera,
    points_v: jax.Array,
    valid: jax.Array,
    xi_init: jax.Array,
    levels: Sequence[Level],
    log10_damping: jax.Array,
    iterations: Sequence[int],
    cauchy_c2: float = 0.1,
) -> Result:
    """Refine xi_init = T_tgt_src given the target's points [N, 3] (vehicle frame, mask [N]) and the levels, coarse
    first. log10_damping [L, 3]: per level and DOF, the LM damping's log10. The pose's gradient is stopped between
    levels, so each level learns to converge from where the one before left it."""
    q = se2_invert(xi_init)
    xi_levels, all_ok = [], jnp.bool_(True)
    for i, (level, n_iter) in enumerate(zip(levels, iterations)):
        damping = 10.0 ** log10_damping[i]
        if i:
            q = jax.lax.stop_gradient(q)

        def body(carry, _):
            q, ok = carry
            q_new, cost, n, H, step_ok = lm_step(cam, points_v, valid, q, level, damping, cauchy_c2)
            return (q_new, ok & step_ok), None

        (q, ok), _ = jax.lax.scan(body, (q, jnp.bool_(True)), None, length=n_iter)
        all_ok = all_ok & ok
        xi_levels.append(se2_invert(q))
    H, _, sq, w, mask = normal_equations(cam, points_v, valid, q, levels[-1], cauchy_c2)
    n = jnp.sum(mask)
    cost = _robust_cost(sq, mask, n, cauchy_c2)
    sigma2 = jnp.sum(w * sq) / jnp.maximum(jnp.sum(w) - 3.0, 1.0)
    H_inv, cov_ok = guarded_solve(
        H + 1e-9 * jnp.eye(3, dtype=H.dtype),
        jnp.eye(3, dtype=H.dtype),
        (n >= MIN_POINTS) & (jnp.trace(H) > _NO_INFORMATION),
    )
    xi = se2_invert(q)
    # q' = delta (+) q  =>  xi' = xi (+) (-delta) to first order: the covariance of xi is A cov_delta A^T
    c, s = jnp.cos(xi[2]), jnp.sin(xi[2])
    A = jnp.array([[-c, s, 0.0], [-s, -c, 0.0], [0.0, 0.0, -1.0]], dtype=H.dtype)
    cov = A @ (H_inv * sigma2) @ A.T
    failed = ~(all_ok & cov_ok & jnp.all(jnp.isfinite(xi)))
    xi_levels = jnp.stack(xi_levels)
    return Result(
        xi=jnp.where(failed, xi_init, xi),
        xi_levels=jnp.where(failed, xi_init[None], xi_levels),
        covariance=jnp.where(failed, FAILED_VARIANCE * jnp.eye(3, dtype=H.dtype), cov),
        cost=cost,
        num_valid=n,
        failed=failed,
    )
