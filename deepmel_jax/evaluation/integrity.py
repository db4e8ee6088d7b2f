"""Integrity of path following, measured like a navigation system's: the protection level a keyframe claims, the
alert limits it is held to, and the hazardously misleading information (HMI) and availability that result.

Pure numpy over the arrays follow_path records; it runs no network and reads no file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

from .. import geometry
from ..config import EvalConfig
from ..errors import ConfigError

DOF = ("lateral_m", "heading_deg", "along_keyframes")  # the three components of a protection level, in order
STATUS_NAMES = ("tracking", "uncertain", "lost")
TRACKING, UNCERTAIN, LOST = range(3)


@dataclass(frozen=True)
class Limits:
    """The alert limits (eval.follow_alert_*) and the integrity risk a protection level is sized for.

    kappa: the protection level's multiple of the localization's predicted standard deviation, the stated rule
    Phi^-1(1 - risk / 6): a two-sided Gaussian tail of risk / 3 for each of the three components, so that a
    calibrated localization exceeds kappa sigma in any of them with probability <= risk.
    """

    lateral_m: float
    heading_deg: float
    along_keyframes: float
    risk: float

    @classmethod
    def of(cls, g: EvalConfig) -> "Limits":
        return cls(
            g.follow_alert_lateral_m,
            g.follow_alert_heading_deg,
            g.follow_alert_along_keyframes,
            g.follow_integrity_risk,
        )

    @property
    def kappa(self) -> float:
        return NormalDist().inv_cdf(1.0 - self.risk / 6.0)

    def within(self, protection: np.ndarray) -> bool:
        """Whether a protection level [3] (lateral m, heading deg, along-track keyframes) is within every limit."""
        return bool(np.all(np.asarray(protection) <= self.as_array()))

    def as_array(self) -> np.ndarray:
        return np.array([self.lateral_m, self.heading_deg, self.along_keyframes], np.float64)

    def record(self) -> dict:
        return {
            "alert_lateral_m": self.lateral_m,
            "alert_heading_deg": self.heading_deg,
            "alert_along_keyframes": self.along_keyframes,
            "integrity_risk": self.risk,
            "kappa": round(self.kappa, 6),
        }


def check_limits(g: EvalConfig) -> None:
    """ConfigError naming the eval.follow_alert_* / follow_integrity_risk setting that cannot work."""
    for key in ("follow_alert_lateral_m", "follow_alert_heading_deg", "follow_alert_along_keyframes"):
        v = getattr(g, key)
        if not (v > 0 and np.isfinite(v)):
            raise ConfigError(f"eval.{key} must be a positive, finite alert limit, got {v}")
    if not 0.0 < g.follow_integrity_risk < 1.0:
        raise ConfigError(f"eval.follow_integrity_risk must be in (0, 1), got {g.follow_integrity_risk}")


def pose_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[..., 3] |a - b| per DOF of planar poses in the same frame (x m, y m, theta rad, the heading wrapped)."""
    return np.abs(geometry.se2_difference(a, b))


def neighbour_spread(loc: np.ndarray, placed: np.ndarray) -> np.ndarray:
    """[3] |x| m, |y| m, |theta| rad: the largest gap between the localization T_{c,k} and the neighbouring teach
    keyframes' localizations placed in c's frame (placed [m, 3]; NaN rows: no answer, an infinite gap); 0 for none."""
    if len(placed) == 0:
        return np.zeros(3)
    d = pose_difference(placed, loc)
    return np.where(np.isfinite(d), d, np.inf).max(axis=0)


def localization_bound(
    loc: np.ndarray, fused: np.ndarray, sigma: np.ndarray, spread: np.ndarray, kappa: float
) -> np.ndarray:
    """[3] the bound (x m, y m, theta rad) on the fused estimate's error that rests on the localization alone.

    The fused estimate f and the localization z (both T_{c,k}) satisfy f = z - (z - f), so |e_f| <= |e_z| + |z - f|
    per DOF, whatever the fusion did. |e_z| is bounded by kappa sigma (the localization's predicted standard
    deviation, x m, y m, theta rad) plus `spread`, the disagreement of z with the same network's answers against
    the neighbouring teach keyframes: a nominal network agrees with itself across neighbours, a broken one (blank,
    shuffled, unseen images) does not, and a constant answer disagrees by the keyframe spacing. No localization
    (NaN): an infinite bound.
    """
    if not np.isfinite(np.asarray(loc, np.float64)).all():
        return np.full(3, np.inf)
    return kappa * np.asarray(sigma, np.float64) + pose_difference(loc, fused) + spread


def as_protection(bound: np.ndarray, spacing_m: float) -> np.ndarray:
    """A bound (x m, y m, theta rad) as a protection level [3]: lateral m, heading deg, and along track in teach
    keyframes (x over their spacing: the chosen keyframe is then at most that many keyframes from the true one)."""
    b = np.asarray(bound, np.float64)
    return np.array([b[1], np.degrees(b[2]), b[0] / spacing_m if spacing_m > 0 else np.inf])


def fused_bound(prior: np.ndarray, weight, loc_bound: np.ndarray) -> np.ndarray:
    """The error bound [3] of propagated + W (localized - propagated), from bounds on the two errors (x m, y m,
    theta rad): e_f = (I - W) e_p + W e_z exactly, so |e_f| <= |I - W| B_p + |W| B_z element-wise, whatever the two
    errors' correlation. weight: one w for every DOF, one per DOF, or a gain matrix [3, 3] (follow.Covariance); a
    zero weight on an infinite bound contributes nothing."""
    W = gain_matrix(weight)

    def mix(A, b):
        A = np.abs(A)
        with np.errstate(invalid="ignore"):  # 0 x inf
            return np.where(A > 0, A * np.asarray(b, np.float64)[None, :], 0.0).sum(axis=1)

    return mix(np.eye(3) - W, prior) + mix(W, loc_bound)


WALK_DOFS = ("x", "y", "theta")  # eval.follow_vo_walk's names, in a pose's order


@dataclass(frozen=True)
class ChainBound:
    """The bound (x m, y m, theta rad) on the estimate's error through the fusion, in two parts: `worst` [3], the
    part carried as a worst case (the localizations' bounds by their weights, the VO steps' kappa sigma on the DOFs
    not walked, the heading's lever arm), and `walk` [3, 3], the covariance of the VO steps' errors it carries on
    the walked DOFs. Its value is worst + kappa sqrt(diag walk).

    Walking a DOF assumes its VO step errors are independent of each other (a random walk, calibrated per step),
    not of the localizations' errors: those stay in the worst case, whatever their correlation. With no DOF walked it
    is the worst case throughout: each step adds kappa sigma, each fusion fused_bound.
    """

    worst: np.ndarray
    walk: np.ndarray

    @classmethod
    def of(cls, bound: np.ndarray) -> "ChainBound":
        """A bound that rests on no VO step (the initial estimate, a localization's own)."""
        return cls(np.array(bound, np.float64), np.zeros((3, 3)))

    def value(self, kappa: float) -> np.ndarray:
        return self.worst + kappa * np.sqrt(np.maximum(np.diag(self.walk), 0.0))

    def propagated(self, vo_var: np.ndarray, vo_step: np.ndarray, kappa: float, walked: np.ndarray) -> "ChainBound":
        """After a VO step of variance vo_var [3]: walked DOFs add it to the walk, the others add kappa sigma to the
        worst case, and y adds the step length times the heading's whole bound."""
        var = np.asarray(vo_var, np.float64)
        lever = float(np.hypot(vo_step[0], vo_step[1])) * self.value(kappa)[2]
        worst = self.worst + np.where(walked, 0.0, kappa * np.sqrt(var)) + np.array([0.0, lever, 0.0])
        return ChainBound(worst, self.walk + np.diag(np.where(walked, var, 0.0)))

    def fused(self, weight, loc_bound: np.ndarray, innovation: np.ndarray | None = None, kappa: float | None = None):
        """Of propagated + W (localized - propagated): e_f = (I - W) e_p + W e_z, the walk through (I - W) exactly and
        the rest as fused_bound (the localization's whole bound is worst case).

        With the innovation nu = z - p (x m, y m, theta rad, observed): row by row, also
        e_f,i = (1 - W_ii) e_p,i + W_ii e_z,i + sum_{j != i} W_ij nu_j exactly (nu_j = e_z,j - e_p,j), so the gain's
        cross-DOF terms are a known offset instead of both errors' worst cases; each row takes the smaller of the
        two bounds (value at `kappa`, which it then needs)."""
        W = gain_matrix(weight)
        A = np.eye(3) - W
        coupled = ChainBound(fused_bound(self.worst, W, loc_bound), A @ self.walk @ A.T)
        D = np.diag(np.diag(W))
        if innovation is None or not np.any(W != D):
            return coupled
        if kappa is None:
            raise ValueError("ChainBound.fused: an innovation needs kappa, to compare the two bounds")
        Ad = np.eye(3) - D
        decoupled = ChainBound(
            fused_bound(self.worst, D, loc_bound) + np.abs((W - D) @ np.asarray(innovation, np.float64)),
            Ad @ self.walk @ Ad.T,
        )
        take = decoupled.value(kappa) < coupled.value(kappa)
        R = np.where(take[:, None], Ad, A)
        return ChainBound(np.where(take, decoupled.worst, coupled.worst), R @ self.walk @ R.T)

    def tightened(self, other: np.ndarray, kappa: float) -> "ChainBound":
        """Per DOF the smaller of this bound and `other` (one that rests on no VO step): where `other` is smaller the
        DOF's bound is it, all worst case."""
        take = np.asarray(other, np.float64) < self.value(kappa)
        walk = np.where(take[:, None] | take[None, :], 0.0, self.walk)
        return ChainBound(np.where(take, other, self.worst), walk)


def walked_dofs(names) -> np.ndarray:
    """[3] bool: eval.follow_vo_walk's DOFs (WALK_DOFS names)."""
    return np.array([d in names for d in WALK_DOFS])


def gain_matrix(weight) -> np.ndarray:
    """A fusion weight (one w, one per DOF, or a gain matrix [3, 3]) as the gain matrix W [3, 3]."""
    if np.ndim(weight) == 2:
        return np.asarray(weight, np.float64)
    return np.diag(np.broadcast_to(np.asarray(weight, np.float64), (3,)))


def propagate_variance(var: np.ndarray, vo_var: np.ndarray, vo_step: np.ndarray) -> np.ndarray:
    """The estimate's error variance [3] after a VO step: plus the step's variance (x m^2, y m^2, theta rad^2), and
    y's also plus the step length^2 times the heading variance (as fusion.Variance models it)."""
    step_m = float(np.hypot(vo_step[0], vo_step[1]))
    return var + vo_var + np.array([0.0, step_m**2 * var[2], 0.0])


def fused_variance(prior: np.ndarray, weight, loc_var: np.ndarray) -> np.ndarray:
    """The error variance [3] of (1 - w) propagated + w localized, for any weight w (one, or one per DOF): the
    Joseph form (1 - w)^2 P + w^2 R, exact when the two errors are independent, whichever rule chose w. A gain
    matrix W [3, 3] (follow.Covariance): the diagonal of (I - W) P (I - W)^T + W R W^T, P and R diagonal."""
    if np.ndim(weight) == 2:
        W = np.asarray(weight, np.float64)
        I_W = np.eye(3) - W
        return np.diag(I_W @ np.diag(prior) @ I_W.T + W @ np.diag(np.asarray(loc_var, np.float64)) @ W.T).copy()
    w = np.broadcast_to(np.asarray(weight, np.float64), (3,))
    return (1.0 - w) ** 2 * prior + w**2 * np.asarray(loc_var, np.float64)


def filter_bound(sigma_fused: np.ndarray, spread: np.ndarray, kappa: float, spacing_m: float) -> np.ndarray:
    """[3] the tighter, model-based protection level recorded beside the status's (follow.npz
    "protection_filter"; it sets no status): kappa times the fused estimate's own sigma (the calibrated VO and
    localization variances through the gains used: fused_variance) plus the neighbours' disagreement (x m, y m,
    theta rad); a NaN sigma (no variances) gives an infinite bound."""
    b = kappa * np.asarray(sigma_fused, np.float64) + np.asarray(spread, np.float64)
    b = np.where(np.isfinite(b), b, np.inf)
    return np.array([b[1], np.degrees(b[2]), b[0] / spacing_m if spacing_m > 0 else np.inf])


def errors(path: dict, num_teach: int, loop: bool) -> np.ndarray:
    """[n, 3] the fused estimate's true error per keyframe: |y| m, |theta| deg (against the ground truth to the
    chosen teach keyframe) and the chosen keyframe's offset from the true one (teach keyframes, wrapped on a loop)."""
    d = np.asarray(path["fused"], np.float64) - np.asarray(path["target"], np.float64)
    off = np.abs(np.asarray(path["chosen_teach_index"]) - np.asarray(path["gt_teach_index"])).astype(np.float64)
    if loop and num_teach:
        off = np.minimum(off, num_teach - off)
    return np.stack([np.abs(d[:, 1]), np.degrees(np.abs(geometry.wrap_angle(d[:, 2]))), off], axis=1)


def distribution(e: np.ndarray) -> dict:
    """median, 95th percentile and max of each error column; nulls for no keyframe."""
    if len(e) == 0:
        return {name: {"median": None, "p95": None, "max": None} for name in DOF}
    return {
        name: {
            "median": float(np.median(e[:, i])),
            "p95": float(np.percentile(e[:, i], 95)),
            "max": float(e[:, i].max()),
        }
        for i, name in enumerate(DOF)
    }


def rate_upper_bound(events: int, trials: int, confidence: float = 0.95) -> float:
    """The one-sided Clopper-Pearson upper bound on an event's rate per trial, at `confidence`, after `events` in
    `trials` independent trials: the rate p at which seeing `events` or fewer has probability 1 - confidence.

    With no event it is 1 - (1 - confidence)^(1 / trials), the rule of three (3 / trials) at the usual confidence;
    with no trial nothing is known and it is 1.
    """
    if trials < 0 or not 0 <= events <= max(trials, 0):
        raise ValueError(f"rate_upper_bound: {events} events in {trials} trials")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"rate_upper_bound: confidence {confidence} is not in (0, 1)")
    alpha = 1.0 - confidence
    if events == trials:
        return 1.0
    if events == 0:
        return -math.expm1(math.log(alpha) / trials)

    def at_most(p: float) -> float:  # P(X <= events) for X ~ Binomial(trials, p), summed in logs
        lp, lq = math.log(p), math.log1p(-p)
        log_c = math.lgamma(trials + 1)
        terms = [
            log_c - math.lgamma(i + 1) - math.lgamma(trials - i + 1) + i * lp + (trials - i) * lq
            for i in range(events + 1)
        ]
        top = max(terms)
        return math.exp(top) * math.fsum(math.exp(t - top) for t in terms)

    lo, hi = events / trials, 1.0  # at_most falls from >= 1/2 at the observed rate to 0 at p = 1
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if at_most(mid) > alpha:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * hi:
            break
    return hi


def hmi_record(events: int, keyframes: int, confidence: float = 0.95) -> dict:
    """HMI as every report states it: the events, the keyframes, their share and the upper bound on the rate."""
    return {
        "hmi": int(events),
        "hmi_rate": events / keyframes if keyframes else 0.0,
        "hmi_bound": rate_upper_bound(events, keyframes, confidence),
        "hmi_bound_confidence": confidence,
    }


def hmi_text(rec: dict) -> str:
    """'K HMI in N keyframes (C % bound B per keyframe)' from a record with hmi, n, hmi_bound and its confidence."""
    conf = rec.get("hmi_bound_confidence", 0.95)
    return f"{rec['hmi']} HMI in {rec['n']} keyframes ({100 * conf:.0f} % bound {rec['hmi_bound']:.1e} per keyframe)"


def summary(path: dict, limits: Limits, num_teach: int, loop: bool) -> dict:
    """follow.json's "integrity": per status the count and error distribution; HMI (an error above its alert
    limit while `tracking`) in total and per component, as a count and a share of all keyframes; availability
    (the share `tracking`); and the misleading information that was flagged (error above the limit, not tracking)."""
    e = errors(path, num_teach, loop)
    st = np.asarray(path["status"])
    over = e > limits.as_array()
    tracking = st == TRACKING
    hmi = over.any(axis=1) & tracking
    n = len(st)
    side = {}
    if "protection_filter" in path:  # the model-based bound, judged the same way (it set no status)
        ok = np.asarray(path["gate_ok"], bool) & np.all(np.asarray(path["protection_filter"]) <= limits.as_array(), 1)
        side = {
            "filter_bound": {
                "availability": float(ok.mean()) if n else 0.0,
                **hmi_record(int((over.any(axis=1) & ok).sum()), int(n)),
                "note": "kappa x the fused estimate's sigma + the neighbours' disagreement; "
                "recorded beside the status, which does not use it",
            }
        }
    return {
        **limits.record(),
        "n": int(n),
        "availability": float(tracking.mean()) if n else 0.0,
        **hmi_record(int(hmi.sum()), int(n)),
        "hmi_per_component": {name: int((over[:, i] & tracking).sum()) for i, name in enumerate(DOF)},
        "flagged_over_limit": int((over.any(axis=1) & ~tracking).sum()),
        "per_status": {
            name: {"n": int((st == i).sum()), **distribution(e[st == i])} for i, name in enumerate(STATUS_NAMES)
        },
        "units": "lateral_m: |y error| m; heading_deg: |theta error| deg; along_keyframes: chosen teach keyframe's "
        "offset from the true one",
        **side,
    }
