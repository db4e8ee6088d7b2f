"""The refinement stage: features (learned U-Net or hand-crafted) + the 3-DOF solver, owning its loss and metrics.

`Refiner.apply(params, batch)` refines a batch of initial poses; `loss(params, batch)` is what training
differentiates. A batch holds fixed shapes only (pipeline: deepmel_jax.data.depth for the points).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from ...errors import ConfigError
from . import features as feats
from .geometry import Camera, apply_pose, project, sample, se2_invert, to_level
from .solver import FAILED_VARIANCE, Level, Result, refine_pair

FEATURES = ("learned", "gradient")
ANSWER_POINTS = 32  # a refined pair with fewer valid taught points than this is no answer (select; follow --refine)


@dataclass(frozen=True)
class RefineSettings:
    """The stage's options; `features` "learned" (FeatureNet) or "gradient" (unlearned, same solver)."""

    features: str = "learned"
    widths: tuple[int, ...] = (16, 32, 64)
    out_features: tuple[int, ...] = (16, 16)
    iterations: tuple[int, ...] = (8, 6)  # per level, coarse first
    gradient_sigmas: tuple[float, ...] = (2.0, 1.0)  # the unlearned levels' blur (px)
    cauchy_c2: float = 0.1  # Cauchy scale on squared feature residuals
    init_log10_damping: float = -1.0
    loss_clamp_px: float = 20.0  # a point's reprojection error counts at most this much
    converged_px: float = 4.0  # a finer level is counted where the coarser one's median error is below this
    # inference: refine from the first stage's pose turned by each of these (deg) and keep the lowest-cost answer
    start_heading_deg: tuple[float, ...] = (0.0,)
    # of those starts, how many go on past the first level: the lowest-cost ones there (0: every start, every level)
    carry_starts: int = 0

    def __post_init__(self):
        if self.features not in FEATURES:
            raise ConfigError(f"refine.features: expected one of {FEATURES}, got {self.features!r}")
        n = len(self.out_features) if self.features == "learned" else len(self.gradient_sigmas)
        if len(self.iterations) != n:
            raise ConfigError(
                f"refine.iterations: {len(self.iterations)} entries for {n} levels ({self.features} features)"
            )
        if any(i < 1 for i in self.iterations):
            raise ConfigError(f"refine.iterations: each must be >= 1, got {list(self.iterations)}")
        if not self.start_heading_deg:
            raise ConfigError("refine.start_heading_deg: at least one start (0.0: the first stage's pose)")
        if self.carry_starts < 0:
            raise ConfigError(f"refine.carry_starts: 0 (every start) or a positive count, got {self.carry_starts}")
        if self.features == "learned" and len(self.out_features) != 2:
            raise ConfigError("refine.out_features: the U-Net has two levels (1/4 and full size)")

    @property
    def num_levels(self) -> int:
        return len(self.iterations)

    @property
    def start_offsets(self):
        """[S, 3] (x_m, y_m, theta_rad) offsets of the starts; None: one start, the first stage's pose."""
        if tuple(self.start_heading_deg) == (0.0,):
            return None
        return jnp.asarray([[0.0, 0.0, math.radians(d)] for d in self.start_heading_deg], jnp.float32)


def reprojection_errors(cam: Camera, points_v, valid, xi, xi_true):
    """Per point |pi(xi) - pi(xi_true)| in px [..., N] and its mask (valid, in front of and inside the image
    under the true pose); xi = T_tgt_src."""
    uv, front, _ = project(cam, apply_pose(se2_invert(xi), points_v))
    uv_t, front_t, _ = project(cam, apply_pose(se2_invert(xi_true), points_v))
    d = uv - uv_t
    err = jnp.sqrt(jnp.sum(d * d, -1) + 1e-12)
    return err, valid & front_t


class Refiner:
    """Features + solver for one camera. params: {"net": FeatureNet params (learned only),
    "log10_damping": [L, 3]}."""

    def __init__(self, cam: Camera, settings: RefineSettings, image_hw: tuple[int, int]):
        self.cam = cam
        self.settings = settings
        self.image_hw = tuple(image_hw)
        self.net = feats.FeatureNet(tuple(settings.widths), tuple(settings.out_features))

    def init(self, rng: jax.Array) -> dict:
        s = self.settings
        params = {"log10_damping": jnp.full((s.num_levels, 3), s.init_log10_damping, jnp.float32)}
        if s.features == "learned":
            params["net"] = self.net.init(rng, jnp.zeros((1, *self.image_hw, 3), jnp.uint8))["params"]
        return params

    def levels(self, params: dict, images: jax.Array):
        if self.settings.features == "learned":
            return self.net.apply({"params": params["net"]}, images)
        return feats.gradient_direction(images, self.settings.gradient_sigmas)

    @property
    def scales(self) -> tuple[float, ...]:
        """Each level's map size over the image's, coarse first (static)."""
        if self.settings.features == "learned":
            return (0.25, 1.0)
        return (1.0,) * self.settings.num_levels

    def live_levels(self, params: dict, images: jax.Array) -> list[tuple[jax.Array, jax.Array]]:
        """Per level, (features [B, h, w, C], confidence [B, h, w]) of live left images [B, H, W, 3]."""
        return [(fmap, conf) for fmap, conf, _ in self.levels(params, images)]

    def keyframe_levels(self, params: dict, images: jax.Array, uv: jax.Array):
        """One feature pass over left images [B, H, W, 3], both roles: (live_levels' maps, the features and
        confidence at the full-size pixels uv [B, N, 2] of each image's own taught points, per level: [B, N, C]
        L2-normalised and [B, N])."""
        maps = self.levels(params, images)
        return [(fmap, conf) for fmap, conf, _ in maps], _at_points(maps, uv)

    def carried(self, num_starts: int) -> int:
        """How many of num_starts starts go on past the first level (settings.carry_starts; all where 0)."""
        k = self.settings.carry_starts
        return num_starts if not k or self.settings.num_levels == 1 else min(k, num_starts)

    def solve(self, params: dict, live, taught, points, valid, init, offsets=None):
        """Refine init [B, 3] from the live and taught levels (live_levels, keyframe_levels) and the taught points
        [B, N, 3] with their mask [B, N]: a Result [B, ...]. With offsets [S, 3] (apply's): (Result [B, k, ...],
        start [B, k]): every start runs the first level, and the k = carried(S) lowest-cost ones there (select's
        rule, best first) go on through the rest; start: which of the S each one is. A carried start's answer is
        the one it would get alone (the solver carries nothing but the pose from one level to the next)."""
        s = self.settings
        damping = params["log10_damping"]

        def run(points, valid, x0, lvls, cut=slice(None)):
            return refine_pair(self.cam, points, valid, x0, lvls[cut], damping[cut], s.iterations[cut], s.cauchy_c2)

        def one(points, valid, xi, *lv):
            lvls = [Level(*x, scale=scale) for x, scale in zip(lv, self.scales)]
            if offsets is None:
                return run(points, valid, xi, lvls)
            starts = xi[None] + jnp.asarray(offsets, xi.dtype)
            S = len(offsets)
            k = self.carried(S)
            if k == S:
                return jax.vmap(lambda x0: run(points, valid, x0, lvls))(starts), jnp.arange(S)
            head = jax.vmap(lambda x0: run(points, valid, x0, lvls, slice(0, 1)))(starts)
            keep = _ranked(head, ANSWER_POINTS)[:k]
            head = jax.tree_util.tree_map(lambda a: a[keep], head)
            rest = jax.vmap(lambda x0: run(points, valid, x0, lvls, slice(1, None)))(head.xi)
            failed = head.failed | rest.failed
            x0 = starts[keep]
            xi_levels = jnp.concatenate([head.xi_levels, rest.xi_levels], 1)
            return Result(
                xi=jnp.where(failed[:, None], x0, rest.xi),
                xi_levels=jnp.where(failed[:, None, None], x0[:, None], xi_levels),
                covariance=jnp.where(
                    failed[:, None, None], FAILED_VARIANCE * jnp.eye(3, dtype=x0.dtype), rest.covariance
                ),
                cost=rest.cost,
                num_valid=rest.num_valid,
                failed=failed,
            ), keep

        lv_arrays = [(fmap, conf, t, t_conf) for (fmap, conf), (t, t_conf) in zip(live, taught)]
        return jax.vmap(one)(points, valid, init, *lv_arrays)

    def apply(self, params: dict, batch: dict, offsets=None, encode=None):
        """Refine batch["init"] [B, 3] (T_tgt_src) with the live (source) and taught (target) left images, the
        taught points [B, N, 3], their mask [B, N] and pixels [B, N, 2]; a Result with a leading batch axis.

        offsets [S, 3] (static, x_m, y_m, theta_rad): refine from init + each offset, on the features computed
        once; then (Result [B, k, ...], start [B, k]) as solve gives them (`select` picks one start per pair).
        encode(params, images) -> live_levels' maps: how the features are computed (default: live_levels in one
        pass; inference passes it in chunks, which keeps a large batch's activations small)."""
        B = batch["live"].shape[0]
        images = jnp.concatenate([batch["live"], batch["taught"]], 0)
        maps = (
            self.levels(params, images)
            if encode is None
            else [(f, c, scale) for (f, c), scale in zip(encode(params, images), self.scales)]
        )
        live = [(fmap[:B], conf[:B]) for fmap, conf, _ in maps]
        taught = _at_points([(fmap[B:], conf[B:], scale) for fmap, conf, scale in maps], batch["uv"])
        return self.solve(params, live, taught, batch["points"], batch["valid"], batch["init"], offsets)

    def loss(self, params: dict, batch: dict) -> tuple[jax.Array, dict]:
        """Mean over pairs and levels of the clamped reprojection error of the taught points under each level's
        pose against the true one; a level after the first counts only where the one before converged."""
        res = self.apply(params, batch)
        s = self.settings
        mask = batch["mask"].astype(jnp.float32)
        total, metrics, gate = 0.0, {}, mask
        for i in range(s.num_levels):
            err, m = reprojection_errors(
                self.cam, batch["points"], batch["valid"], res.xi_levels[:, i], batch["labels"]
            )
            mf = m.astype(jnp.float32)
            per_pair = jnp.sum(jnp.minimum(err, s.loss_clamp_px) * mf, -1) / jnp.maximum(jnp.sum(mf, -1), 1.0)
            total = total + jnp.sum(per_pair * gate) / jnp.maximum(jnp.sum(gate), 1.0)
            med = jnp.minimum(_masked_median(err, m), s.loss_clamp_px)  # no point: counted as the clamp
            metrics[f"reproj_px_l{i}"] = jnp.sum(med * mask) / jnp.maximum(jnp.sum(mask), 1.0)
            gate = gate * jax.lax.stop_gradient((med < s.converged_px).astype(jnp.float32))
        metrics["loss"] = total
        metrics["success"] = jnp.sum(gate * mask) / jnp.maximum(jnp.sum(mask), 1.0)
        metrics["failed"] = jnp.sum(res.failed * mask) / jnp.maximum(jnp.sum(mask), 1.0)
        return total, metrics


def _at_points(maps, uv: jax.Array) -> list[tuple[jax.Array, jax.Array]]:
    """Per level (fmap [B, h, w, C], conf [B, h, w], scale): the L2-normalised features and the confidence at the
    full-size pixels uv [B, N, 2]."""
    sample_points = jax.vmap(lambda m, p: sample(m, p)[0])
    out = []
    for fmap, conf, scale in maps:
        uv_l = to_level(uv, scale)
        out.append((feats.l2_normalize(sample_points(fmap, uv_l)), sample_points(conf[..., None], uv_l)[..., 0]))
    return out


def _ranked(res: Result, min_points: int) -> jax.Array:
    """[S] the starts of one pair's multi-start Result [S, ...], best first: those not failed that kept at least
    min_points valid points by cost, then the others not failed by cost, then the failed ones in their order."""
    live = ~res.failed
    enough = live & (res.num_valid >= min_points)
    tier = jnp.where(enough, 0, jnp.where(live, 1, 2))
    cost = jnp.where(tier < 2, jnp.where(jnp.isfinite(res.cost), res.cost, jnp.inf), 0.0)
    return jnp.lexsort((jnp.arange(tier.shape[0]), cost, tier))


def select(res: Result, min_points: int) -> tuple[Result, jax.Array]:
    """Per pair of a multi-start Result [B, S, ...], the start of lowest cost among those not failed that kept at
    least min_points valid points (among those not failed where none kept that many; the first start, failed, where
    every start failed): (Result [B, ...], the chosen start's index [B])."""
    k = jax.vmap(lambda r: _ranked(r, min_points)[0])(res)
    picked = jax.tree_util.tree_map(
        lambda a: jnp.take_along_axis(a, k.reshape(k.shape + (1,) * (a.ndim - 1)), 1)[:, 0], res
    )
    return picked, k


def _masked_median(x: jax.Array, m: jax.Array) -> jax.Array:
    """Median of x [..., N] over m along the last axis (the upper median; inf where m is all False)."""
    xs = jnp.sort(jnp.where(m, x, jnp.inf), -1)
    n = jnp.sum(m, -1)
    k = jnp.clip(n // 2, 0, x.shape[-1] - 1)
    return jnp.take_along_axis(xs, k[..., None], -1)[..., 0]
