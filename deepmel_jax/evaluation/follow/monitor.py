"""The integrity monitor of path following: one object that owns the bound on the estimate's error and its updates
(the fused estimate's variance, the bound through the fusion, the shadow estimate and its bound).

Pure numpy over what the loop hands it per keyframe (integrity.py holds the bounds' algebra); no network, no file.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ... import geometry
from ...config import EvalConfig
from .. import integrity
from .fusion import fuse


def localization_evidence(
    route, localizer, k: int, c: int, loc: np.ndarray, fused: np.ndarray, kappa: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(bound [3], sigma [3], spread [3]) of live keyframe k's fused estimate against teach keyframe c, x m, y m,
    theta rad: the bound from the localization alone (integrity.localization_bound: kappa times the localization's
    predicted sigma, the gap between the fused estimate and the localization, and `spread`, the localization's
    disagreement with the network's answers against c's neighbours); integrity.as_protection makes it a
    protection level."""
    if not np.isfinite(loc).all():
        return np.full(3, np.inf), np.full(3, np.nan), np.full(3, np.nan)
    nb = route.neighbours(c)
    T_c_nb = geometry.se2_between(route.T_0_teach[c], route.T_0_teach[nb])  # T_{c, c'}
    placed = geometry.se2_compose(T_c_nb, localizer.search(k, nb)) if len(nb) else np.empty((0, 3))
    sigma, spread = localizer.sigma(k, c), integrity.neighbour_spread(loc, placed)
    return integrity.localization_bound(loc, fused, sigma, spread, kappa), sigma, spread


def zero_bound() -> integrity.ChainBound:
    return integrity.ChainBound.of(np.zeros(3))


@dataclass
class IntegrityMonitor:
    """The bound (x m, y m, theta rad) on the fused estimate's error that its protection level claims, and the
    model-based one recorded beside it, kept from one live keyframe to the next.

    eval.follow_protection "fused" (with both networks' variances: `fused_available`) carries the bound through
    the fusion (integrity.ChainBound: the previous bound propagated by the VO step, fused by the gain, tightened
    by the localization's own); else (or "localization") the localization's own bound alone. With
    eval.follow_shadow a second estimate, fused only on the DOFs where the localization's bound is below its own
    prior's, is carried beside the estimate: its bound plus the gap between the two is one more bound on the
    estimate. `var` is the fused estimate's error variance through the gains used (integrity.fused_variance), for
    the model-based bound (integrity.filter_bound).
    """

    limits: integrity.Limits
    protection: str  # eval.follow_protection
    walked: np.ndarray  # eval.follow_vo_walk's DOFs
    observed: bool  # eval.follow_observed_coupling
    fused_available: bool  # the VO steps' and the localizer's variances are both known (the model-based bound too)
    var: np.ndarray
    bound: integrity.ChainBound
    shadow: np.ndarray | None = None
    shadow_bound: integrity.ChainBound = field(default_factory=zero_bound)

    @classmethod
    def start(cls, est: np.ndarray, g: EvalConfig, fused_available: bool) -> "IntegrityMonitor":
        """At the initial estimate, exact: variance 0, bound 0; the shadow (eval.follow_shadow) starts as it."""
        return cls(
            integrity.Limits.of(g),
            g.follow_protection,
            integrity.walked_dofs(g.follow_vo_walk),
            g.follow_observed_coupling,
            fused_available,
            np.zeros(3),
            zero_bound(),
            np.array(est, np.float64).copy() if g.follow_shadow else None,
            zero_bound(),
        )

    @property
    def kappa(self) -> float:
        return self.limits.kappa

    @property
    def through_fusion(self) -> bool:
        """Whether the bound is carried through the fusion (eval.follow_protection "fused" and both variances)."""
        return self.protection == "fused" and self.fused_available

    def moved(self, route, c: int, o: int, step_back: np.ndarray) -> None:
        """The estimate moved by VO (step_back = T_{k-1, k}) to candidate o of teach keyframe c's window: so does the
        shadow."""
        if self.shadow is not None:
            self.shadow = route.carry(c, o, self.shadow, step_back)

    def update(self, est, p, loc, use: bool, weight, vo_var, vo_step, evidence) -> None:
        """After live keyframe k's fusion: est = the fused estimate (p the propagated one, loc the localization,
        fused when `use` by `weight`), vo_var [3] the VO step's calibrated variance (None: none known), evidence
        localization_evidence's (bound, sigma, spread) of est."""
        own, sigma, spread = evidence
        self.var = integrity.propagate_variance(self.var, vo_var, vo_step) if vo_var is not None else self.var
        self.var = integrity.fused_variance(self.var, weight, sigma**2) if use else self.var
        if not self.through_fusion:
            self.bound = integrity.ChainBound.of(own)
            return
        kappa = self.kappa
        if self.shadow is not None:
            self._shadow_after(loc, use, weight, vo_var, vo_step, sigma, spread)
        nu = geometry.se2_difference(loc, p) if self.observed else None
        self.bound = self._bound_after(est, use, weight, vo_var, vo_step, own, kappa * sigma + spread, nu)
        if self.shadow is not None and np.all(self.bound.value(kappa) <= self.shadow_bound.value(kappa)):
            self.shadow, self.shadow_bound = est.copy(), self.bound

    def _bound_after(self, est, use: bool, weight, vo_var, vo_step, own, loc_bound, innovation):
        """The bound on the fused estimate's error through the fusion (integrity.ChainBound): the previous bound
        carried by the VO step (kappa times its calibrated sigma, or on the walked DOFs its variance to a random
        walk) weighted by (I - W), plus the localization's bound `loc_bound` (kappa sigma + spread) weighted by W;
        per DOF the smaller of that, `own` (the localization's alone) and the shadow's bound plus the gap between
        the two estimates. Where the localization is weak its weight is small and the estimate rests on VO; the
        bound then says so instead of inheriting the localization's. innovation: the localization minus the
        propagated estimate (eval.follow_observed_coupling; None: the gain's cross-DOF terms in the worst case)."""
        kappa = self.kappa
        chain = self.bound.propagated(vo_var, vo_step, kappa, self.walked)
        if use:  # else the estimate is the propagated one
            chain = chain.fused(weight, loc_bound, innovation, kappa)
        chain = chain.tightened(own, kappa)
        if self.shadow is not None:  # the shadow's bound plus the gap between the two: one more bound on the estimate
            chain = chain.tightened(self.shadow_bound.value(kappa) + integrity.pose_difference(est, self.shadow), kappa)
        return chain

    def _shadow_after(self, loc, use: bool, weight, vo_var, vo_step, sigma, spread) -> None:
        """Move the shadow estimate past this keyframe: propagated by VO, then fused with the estimate's own gain
        rows only on the DOFs where the localization's bound (kappa sigma + spread) is below the shadow's
        propagated one, so a weak localization does not pull its bound towards its own; its bound through that
        fusion and its own localization bound, the smaller. It restarts as the estimate (update) wherever the
        estimate's bound is no larger on every DOF. Called before _bound_after, which bounds the estimate by it."""
        kappa = self.kappa
        b_z = kappa * sigma + spread
        prior = self.shadow_bound.propagated(vo_var, vo_step, kappa, self.walked)
        h = self.shadow
        if use and np.isfinite(b_z).all():
            W = np.diag((b_z < prior.value(kappa)).astype(np.float64)) @ integrity.gain_matrix(weight)
            prior = prior.fused(W, b_z, geometry.se2_difference(loc, h) if self.observed else None, kappa)
            h = fuse(h, loc, W)
        self.shadow = h
        self.shadow_bound = prior.tightened(integrity.localization_bound(loc, h, sigma, spread, kappa), kappa)

    def restart(self, loc: np.ndarray, own: np.ndarray, sigma: np.ndarray) -> None:
        """A relocalization: the estimate is the localization loc alone, bounded by its own bound `own`."""
        self.var = sigma**2
        self.bound = integrity.ChainBound.of(own)
        if self.shadow is not None:
            self.shadow, self.shadow_bound = loc.copy(), self.bound

    def protection_level(self, spacing_m: float) -> np.ndarray:
        """The status's protection level [3] (lateral m, heading deg, along-track teach keyframes)."""
        return integrity.as_protection(self.bound.value(self.kappa), spacing_m)

    def filter_protection(self, spread: np.ndarray, spacing_m: float) -> np.ndarray:
        """The model-based protection level of the current estimate (integrity.filter_bound), infinite without
        both networks' variances."""
        if not self.fused_available:
            return np.full(3, np.inf)
        return integrity.filter_bound(np.sqrt(self.var), spread, self.kappa, spacing_m)
