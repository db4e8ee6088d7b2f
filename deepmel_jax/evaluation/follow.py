"""The paper's path-following experiment: VO propagation, teach-keyframe choice in a window, localization, fusion;
plus a per-keyframe status (tracking / uncertain / lost) and, as an option, recovery by a wide search of the teach run.

The algorithm is `follow_path`, one `follow_step` per live keyframe (choose_teach, gate, a `Fusion` rule: Fixed,
Kalman, Variance or Covariance, and `search` when lost); networks come in as arrays/callables, so a test can feed
it perfect or broken ones; `follow` loads the two workdirs, runs it and writes follow.json and the figures. It
never trains anything.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .. import atomic, geometry
from ..config import EvalConfig, apply_overrides
from ..data import sampling, workdirs
from ..data.pipeline import ImageCache, Pipeline, load_batch
from ..errors import ConfigError
from ..nets import inference, metrics
from . import baseline, follow_refine, integrity, report, trajectories
from .integrity import LOST, STATUS_NAMES, TRACKING, UNCERTAIN  # noqa: F401  (follow's status codes)

INITIAL_ESTIMATE = (
    "ground truth: the graph's relative pose from the first live keyframe to the teach keyframe "
    "localized to the same teach vertex (the paper starts from a known first localization)"
)


def fuse(propagated: np.ndarray, localized: np.ndarray, weight_loc) -> np.ndarray:
    """Weighted average of planar poses [..., 3]: x, y linearly, theta on the circle (atan2 of weighted sin, cos).
    weight_loc: the localization's weight, one for all DOF (the paper's 0.7) or one per DOF (x, y, theta); or a
    Kalman gain matrix [3, 3] (Covariance): propagated + K (localized - propagated), the heading gap wrapped."""
    p = np.asarray(propagated, np.float64)
    q = np.asarray(localized, np.float64)
    if np.ndim(weight_loc) == 2:
        out = p + geometry.se2_difference(q, p) @ np.asarray(weight_loc, np.float64).T
        out[..., 2] = geometry.wrap_angle(out[..., 2])
        return out
    w = np.broadcast_to(np.asarray(weight_loc, np.float64), (3,))
    xy = (1.0 - w[:2]) * p[..., :2] + w[:2] * q[..., :2]
    s = (1.0 - w[2]) * np.sin(p[..., 2]) + w[2] * np.sin(q[..., 2])
    c = (1.0 - w[2]) * np.cos(p[..., 2]) + w[2] * np.cos(q[..., 2])
    return np.concatenate([xy, np.arctan2(s, c)[..., None]], axis=-1)


def steady_state_gains(vo_rmse: np.ndarray, loc_rmse: np.ndarray, step_m: float) -> np.ndarray:
    """Per-DOF weights of the localization (x, y, theta) for eval.follow_fusion = "kalman".

    Each DOF as a scalar random walk observed every keyframe: process noise Q = the VO network's per-step error
    variance, measurement noise R = the localization network's; the steady-state prior variance solves
    P = P R / (P + R) + Q, i.e. P = (Q + sqrt(Q^2 + 4 Q R)) / 2, and the gain is K = Q / P. The heading error left
    after fusing, P_theta (1 - K_theta), turns a step of length step_m into a lateral error, so y's Q adds
    step_m^2 times it. vo_rmse, loc_rmse: (x_m, y_m, theta_rad) RMSE, e.g. from validation.
    """
    q = np.asarray(vo_rmse, np.float64) ** 2
    r = np.asarray(loc_rmse, np.float64) ** 2
    if q.shape != (3,) or r.shape != (3,) or not (np.all(q > 0) and np.all(r > 0) and np.isfinite(q + r).all()):
        raise ConfigError(
            f"kalman fusion needs positive, finite VO and localization RMSEs per DOF; got {vo_rmse} and {loc_rmse}"
        )

    def prior(q, r):
        return (q + np.sqrt(q * q + 4.0 * q * r)) / 2.0

    p = prior(q, r)
    q = q.copy()
    q[1] += float(step_m) ** 2 * (p[2] - q[2])  # the posterior heading variance P (1 - K) = P - Q
    return q / prior(q, r)


def val_rmse(workdir, why: str) -> np.ndarray:
    """A workdir's validation RMSE (x_m, y_m, theta_rad) from summary.json; a ConfigError saying `why` it is
    needed when there is none."""
    v = workdirs.read_summary(workdir).get("val_rmse")
    if not v:
        raise ConfigError(f"{Path(workdir) / workdirs.SUMMARY_FILE}: no val_rmse ({why})")
    return np.array([v["x_m"], v["y_m"], np.radians(v["theta_deg"])])


# ------------------------------------------------------------------------------------------------------------- fusion


class Fusion:
    """How a localization is weighed against the VO-propagated pose, one rule per subclass (as pixloc's optimizers).

    follow_path calls `propagate` once per keyframe (VO moved the estimate), `weights` for each localization it
    fuses (by `fuse`), `restart` when a relocalization replaces the estimate by a localization alone, then `record` and
    `arrays` for follow.json and follow.npz; Covariance is the refinement's (follow --refine). A rule may keep
    state (Variance: the filter's variance), so each followed path gets its own.
    """

    name = "fusion"

    def propagate(self, k: int, vo_step: np.ndarray) -> None:
        """Live keyframe k: the estimate was moved by the VO step T_{k, k-1}."""

    def weights(self, k: int, c: int):
        """The localization's weight (one, or one per DOF x, y, theta) at live keyframe k against teach index c."""
        raise NotImplementedError

    def restart(self, k: int, c: int) -> None:
        """The estimate is now the localization of live keyframe k against teach index c alone."""

    def record(self) -> dict:
        """follow.json's account of the weights."""
        raise NotImplementedError

    def arrays(self) -> dict[str, np.ndarray]:
        """follow.npz's per-keyframe arrays of this rule (none for a constant weight)."""
        return {}


class Fixed(Fusion):
    """The paper's rule: every DOF at one weight (eval.follow_weight_loc, 0.7)."""

    name = "fixed"

    def __init__(self, weight_loc: float):
        self.weight_loc = weight_loc

    def weights(self, k: int, c: int):
        return self.weight_loc

    def record(self) -> dict:
        w = float(self.weight_loc)
        return {"weight_loc": w, "weight_propagated": round(1.0 - w, 12)}


class Kalman(Fusion):
    """One constant weight per DOF (x, y, theta): a filter's steady-state gains (steady_state_gains)."""

    name = "kalman"

    def __init__(self, gains: np.ndarray):
        self.gains = np.asarray(gains, np.float64)

    @classmethod
    def from_rmse(cls, vo_rmse: np.ndarray, loc_rmse: np.ndarray, step_m: float) -> "Kalman":
        return cls(steady_state_gains(vo_rmse, loc_rmse, step_m))

    def weights(self, k: int, c: int):
        return self.gains

    def record(self) -> dict:
        w = self.gains
        return {
            "weight_loc": dict(zip(("x", "y", "theta"), w.tolist())),
            "weight_propagated": dict(zip(("x", "y", "theta"), (1.0 - w).round(12).tolist())),
        }


class Variance(Fusion):
    """A Kalman filter per DOF on predicted variances, keyframe by keyframe (eval.follow_fusion = "variance").

    q [n-1, 3]: each VO step's error variance (x m^2, y m^2, theta rad^2); the prior variance grows by it, and y's
    also by the step length^2 times the heading variance. r(k, c) -> [3]: the localization's error variance. The
    initial estimate is exact (variance 0); the gains are recorded ("gain", NaN where nothing was fused).
    """

    name = "variance"

    def __init__(self, q: np.ndarray, r: Callable[[int, int], np.ndarray]):
        self.q, self.r = np.asarray(q, np.float64), r
        self.var = np.zeros(3)  # the estimate's error variance per DOF
        self.gain = np.full((len(self.q), 3), np.nan)

    def propagate(self, k: int, vo_step: np.ndarray) -> None:
        self.var = integrity.propagate_variance(self.var, self.q[k - 1], vo_step)

    def weights(self, k: int, c: int):
        w = self.gain[k - 1] = self.var / (self.var + np.asarray(self.r(k, c), np.float64))
        self.var = (1.0 - w) * self.var
        return w

    def restart(self, k: int, c: int) -> None:
        self.var = np.asarray(self.r(k, c), np.float64)

    def record(self) -> dict:
        return {"weight_loc": "variance", "weight_propagated": "variance"}

    def arrays(self) -> dict[str, np.ndarray]:
        return {"gain": self.gain}


class Covariance(Fusion):
    """A Kalman filter on the full 3x3 covariance (follow --refine: the refinement's calibrated covariances).

    q [n-1, 3, 3]: each VO step T_{k, k-1}'s covariance; r(k, c) -> [3, 3]: the localization's. The estimate
    T_{c, k} = T_{c, k-1} (+) T_{k-1, k} is linearised at a small heading of the live keyframe against the teach
    one (as Variance is): P <- F P F^T + J q J^T, F = [[1, 0, -b_y], [0, 1, b_x], [0, 0, 1]] with b the inverse
    step, J the inverse's Jacobian. The gain is K = P (P + R)^-1 and the posterior (I - K) P (I - K)^T + K R K^T.
    The initial estimate is exact (P = 0); each fused keyframe's gain diagonal is recorded ("gain")."""

    name = "covariance"

    def __init__(self, q: np.ndarray, r: Callable[[int, int], np.ndarray]):
        self.q, self.r = np.asarray(q, np.float64).reshape(-1, 3, 3), r
        self.P = np.zeros((3, 3))
        self.gain = np.full((len(self.q), 3), np.nan)

    def propagate(self, k: int, vo_step: np.ndarray) -> None:
        x, y, th = np.asarray(vo_step, np.float64)
        c, s = np.cos(th), np.sin(th)
        b = geometry.se2_invert(np.array([x, y, th]))
        F = np.array([[1.0, 0.0, -b[1]], [0.0, 1.0, b[0]], [0.0, 0.0, 1.0]])
        J = np.array([[-c, -s, s * x - c * y], [s, -c, c * x + s * y], [0.0, 0.0, -1.0]])  # d inverse / d step
        self.P = F @ self.P @ F.T + J @ self.q[k - 1] @ J.T

    def weights(self, k: int, c: int):
        R = np.asarray(self.r(k, c), np.float64)
        K = self.P @ np.linalg.inv(self.P + R)
        I_K = np.eye(3) - K
        self.P = I_K @ self.P @ I_K.T + K @ R @ K.T
        self.gain[k - 1] = np.diag(K)
        return K

    def restart(self, k: int, c: int) -> None:
        self.P = np.asarray(self.r(k, c), np.float64).copy()

    def record(self) -> dict:
        return {"weight_loc": "covariance", "weight_propagated": "covariance"}

    def arrays(self) -> dict[str, np.ndarray]:
        return {"gain": self.gain}


def make_fusion(
    cfg_eval: EvalConfig,
    vo_workdir,
    loc_workdir,
    vo_steps: np.ndarray,
    q: np.ndarray | None = None,
    r: Callable[[int, int], np.ndarray] | None = None,
) -> Fusion:
    """The config's fusion rule: Fixed(eval.follow_weight_loc), Kalman from both workdirs' validation RMSE and the
    live run's median VO step, or Variance(q, r) from the networks' predicted variances."""
    if cfg_eval.follow_fusion == "fixed":
        return Fixed(float(cfg_eval.follow_weight_loc))
    if cfg_eval.follow_fusion == "variance":
        return Variance(q, r)
    if loc_workdir is None:
        raise ConfigError(
            'eval.follow_fusion = "kalman" needs the localization network\'s validation RMSE; the '
            'classical localizer has none (use eval.follow_fusion = "fixed")'
        )
    why = 'training has not finished; eval.follow_fusion = "kalman" takes its noise from it'
    step = float(np.median(np.hypot(vo_steps[:, 0], vo_steps[:, 1]))) if len(vo_steps) else 0.0
    return Kalman.from_rmse(val_rmse(vo_workdir, why), val_rmse(loc_workdir, why), step)


def teach_window(graph, teach_run: int, window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidates around each teach keyframe: (index [n, 2w+1], valid [n, 2w+1], T_{cand, c} planar [n, 2w+1, 3]).

    The teach experience's own motion between its keyframes (the map), from the graph in one vectorised call.
    On a closed-loop route indices wrap around: a repeat that drives the whole loop ends where it began, so its
    last keyframes neighbour its first. A wrapped candidate that is not near costs nothing: its relative pose
    comes from the graph, so it is simply not the nearest.
    """
    poses = graph.poses(teach_run)
    n = len(poses)
    offsets = np.arange(-window, window + 1)
    idx = np.arange(n)[:, None] + offsets[None, :]
    wrap = graph.closed_loop
    if wrap:
        valid = np.ones_like(idx, bool)
        idx = idx % n
    else:
        valid = (idx >= 0) & (idx < n)
        idx = np.clip(idx, 0, n - 1)
    a = np.stack([np.full(idx.size, teach_run), np.repeat(poses, len(offsets))], 1)
    b = np.stack([np.full(idx.size, teach_run), poses[idx.reshape(-1)]], 1)
    rel = geometry.se3_to_xytheta(graph.relative_transforms(a, b)).reshape(n, len(offsets), 3)
    return idx, valid, rel


def ground_truth_teach(graph, repeat_run: int, teach_run: int) -> np.ndarray:
    """Per live keyframe of `repeat_run` (in order), the index into graph.poses(teach_run) of the teach keyframe
    the test-time pairs match it with (same teach vertex, or the nearest along the chain)."""
    return np.searchsorted(graph.poses(teach_run), sampling.matched_poses(graph, repeat_run, teach_run))


def pose_gap(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(translation m, |heading| deg) between planar poses a and b [..., 3] expressed in the same frame."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return (
        np.hypot(a[..., 0] - b[..., 0], a[..., 1] - b[..., 1]),
        np.degrees(np.abs(geometry.wrap_angle(a[..., 2] - b[..., 2]))),
    )


def teach_in_first_frame(graph, teach_run: int) -> np.ndarray:
    """[n, 3] T_{0, c}: every teach keyframe in the first teach keyframe's frame, through the teach chain."""
    teach = graph.poses(teach_run)
    a = np.stack([np.full(len(teach), teach_run), teach], 1)
    b = np.stack([np.full(len(teach), teach_run), np.full(len(teach), teach[0])], 1)
    return geometry.se3_to_xytheta(graph.relative_transforms(a, b))


def search_candidates(c: int, n: int, search_window: int, stride: int, loop: bool) -> np.ndarray:
    """Teach indices a relocalization tries: every `stride`-th of the whole run (search_window 0) or of c's
    neighbourhood (wrapping on a loop route)."""
    if search_window <= 0:
        return np.arange(0, n, max(1, stride))
    idx = c + np.arange(-search_window, search_window + 1, max(1, stride))
    return np.unique(idx % n) if loop else np.unique(idx[(idx >= 0) & (idx < n)])


def relocalize(
    T_0_teach: np.ndarray,
    cands: np.ndarray,
    loc: np.ndarray,
    loc_before: np.ndarray,
    prior_0: np.ndarray,
    tol_m: float,
    tol_deg: float,
    max_dist_m: float,
    neighbours: int,
    min_support: int,
    num_teach: int,
    loop: bool,
) -> tuple[int, int] | None:
    """The most self-consistent candidate of a wide search, or None: (row into cands, its support).

    loc [m, 3]: the localization network's T_{s, k} against each candidate teach keyframe s at this live keyframe;
    loc_before [m, 3]: its T_{s, k} from the previous live keyframe's search carried by VO (NaN where there was none).
    A candidate counts only when it claims to be near (translation <= max_dist_m: beyond that the network has no
    say) and agrees with itself across the two keyframes (within tol_m and tol_deg): a network that is right about
    s stays right as the vehicle moves, random answers almost never do, and a constant answer (blank images) does
    not follow the motion. Each candidate places the live keyframe in the teach frame (T_{0,s} T_{s,k}); its
    support is the number of counting candidates within `neighbours` teach keyframes that place it within tol_m
    and tol_deg of the same pose (tol_m is below the keyframe spacing, so a constant answer placed from two
    neighbours never agrees). The winner has the most support, ties broken by the placement nearest `prior_0` (the
    VO-propagated pose in the teach frame), and needs at least `min_support`.
    """
    steady_m, steady_deg = pose_gap(loc, loc_before)
    counts = (np.hypot(loc[:, 0], loc[:, 1]) <= max_dist_m) & (steady_m <= tol_m) & (steady_deg <= tol_deg)
    if not counts.any():
        return None
    placed = geometry.se2_compose(T_0_teach[cands], loc)
    d_m, d_deg = pose_gap(placed[:, None], placed[None, :])
    gap = np.abs(cands[:, None] - cands[None, :])
    if loop:
        gap = np.minimum(gap, num_teach - gap)
    agree = (d_m <= tol_m) & (d_deg <= tol_deg) & (gap <= neighbours) & counts[:, None] & counts[None, :]
    np.fill_diagonal(agree, False)
    support = np.where(counts, agree.sum(1), -1)
    to_prior = np.hypot(placed[:, 0] - prior_0[0], placed[:, 1] - prior_0[1])
    best = int(np.lexsort((to_prior, -support))[0])
    return (best, int(support[best])) if support[best] >= min_support else None


def pose_or_nan(z) -> np.ndarray:
    """A localizer's answer as a float64 (x, y, theta); None (no estimate) as NaNs."""
    return np.full(3, np.nan) if z is None else np.asarray(z, np.float64)


# ----------------------------------------------------------------------------------------------- the following loop


@dataclass(frozen=True)
class Localizer:
    """The localizer path following asks: one(k, c) -> T_{(teach, c), (live, k)} [3] or None (no estimate),
    many(k, cs) -> [m, 3] for a relocalization search and the neighbours' answers (default: `one` in a loop), and
    variance(k, c) -> [3] the error variance of one(k, c) (x m^2, y m^2, theta rad^2), times variance_scale^2 in
    the protection level (sigma). Without `variance` the localizer claims no error of its own: its protection
    level is what it observes (integrity.protection_level)."""

    one: Callable[[int, int], np.ndarray | None]
    many: Callable[[int, np.ndarray], np.ndarray] | None = None
    variance: Callable[[int, int], np.ndarray] | None = None
    variance_scale: np.ndarray | float = 1.0

    def sigma(self, k: int, c: int) -> np.ndarray:
        if self.variance is None:
            return np.zeros(3)
        return np.sqrt(np.asarray(self.variance(k, c), np.float64)) * self.variance_scale

    def search(self, k: int, cs: np.ndarray) -> np.ndarray:
        if self.many is not None:
            return np.asarray(self.many(k, cs), np.float64).reshape(len(cs), 3)
        return np.stack([pose_or_nan(self.one(k, int(s))) for s in cs]).reshape(len(cs), 3)


@dataclass(frozen=True)
class Route:
    """The teach run as path following sees it: each keyframe's window of candidates (teach_window), every
    keyframe in the first one's frame, and the agreement tolerance of a relocalization."""

    cand_idx: np.ndarray
    cand_valid: np.ndarray
    cand_rel: np.ndarray
    T_0_teach: np.ndarray
    loop: bool
    tol_m: float
    spacing_m: np.ndarray  # [n] each teach keyframe's mean distance to its neighbours

    @classmethod
    def of(cls, graph, teach_run: int, window: int, gates: EvalConfig) -> "Route":
        T_0_teach = teach_in_first_frame(graph, teach_run)
        spacing = np.hypot(*np.diff(T_0_teach[:, :2], axis=0).T)
        # below the keyframe spacing, so a constant answer placed from two neighbours never agrees with itself
        tol_m = min(gates.follow_gate_m, 0.5 * float(np.median(spacing))) if len(spacing) else gates.follow_gate_m
        if graph.closed_loop and len(spacing):
            gaps = np.concatenate([[np.hypot(*(T_0_teach[0, :2] - T_0_teach[-1, :2]))], spacing])
            each = (gaps + np.roll(gaps, -1)) / 2.0
        else:
            each = (
                np.concatenate([spacing[:1], (spacing[:-1] + spacing[1:]) / 2.0, spacing[-1:]])
                if len(spacing)
                else np.zeros(len(T_0_teach))
            )
        return cls(*teach_window(graph, teach_run, window), T_0_teach, graph.closed_loop, tol_m, each)

    @property
    def size(self) -> int:
        return len(self.T_0_teach)

    def neighbours(self, c: int) -> np.ndarray:
        """The teach keyframes either side of c (wrapping on a loop route)."""
        nb = np.array([c - 1, c + 1])
        return nb % self.size if self.loop else nb[(nb >= 0) & (nb < self.size)]


@dataclass
class Track:
    """What path following carries from one live keyframe to the next."""

    c: int  # the teach index the estimate is relative to
    est: np.ndarray  # T_{c, k}: the estimate
    carried: np.ndarray  # the last accepted localization, carried by VO: what the next one should agree with
    bad_run: int = 0  # bad keyframes in a row
    var: np.ndarray = field(default_factory=lambda: np.zeros(3))  # the fused estimate's error variance (integrity)
    # the bound on the fused estimate's error (x m, y m, theta rad) its protection level claims (integrity)
    bound: integrity.ChainBound = field(default_factory=lambda: integrity.ChainBound.of(np.zeros(3)))
    # a second estimate T_{c, k} fused only on the DOFs where the localization's bound is below its own prior's, and
    # its bound: |e_est| <= its bound + |est - shadow| is one more bound on the estimate (bound_after)
    shadow: np.ndarray | None = None
    shadow_bound: integrity.ChainBound = field(default_factory=lambda: integrity.ChainBound.of(np.zeros(3)))
    last_search: dict = field(default_factory=dict)  # the previous keyframe's search: teach index -> T_{s, k-1}


@dataclass
class Step:
    """One live keyframe's outcome, as follow.npz records it."""

    propagated: np.ndarray
    localized: np.ndarray
    fused: np.ndarray
    c: int
    status: int
    signals: tuple[float, ...]  # SIGNALS, in order
    protection: np.ndarray  # [3] the claimed bound: lateral m, heading deg, along-track teach keyframes
    sigma_loc: np.ndarray  # [3] the localization's sigma it rests on: x m, y m, theta rad
    neighbour_spread: np.ndarray  # [3] the localization's disagreement with its neighbours': x m, y m, theta rad
    protection_filter: np.ndarray  # [3] the model-based bound recorded beside `protection` (integrity.filter_bound)
    gate_ok: bool  # the gates passed (EvalConfig.follow_gate_m)
    relocalized: bool = False
    support: int = -1


SIGNALS = ("innovation_m", "innovation_deg", "consistency_m", "consistency_deg", "teach_distance_m")


def choose_teach(route: Route, track: Track, step_back: np.ndarray) -> tuple[np.ndarray, float]:
    """Propagate the estimate by VO (step_back = T_{k-1, k}) and move it to the window's candidate teach keyframe
    nearest it: (T_{c, k} at the new track.c, its distance m). The carried localization moves with it."""
    p = geometry.se2_compose(track.est, step_back)  # T_{c, k}
    cands = geometry.se2_compose(route.cand_rel[track.c], p[None])  # T_{c', k} for every candidate c'
    dist = np.where(route.cand_valid[track.c], np.hypot(cands[:, 0], cands[:, 1]), np.inf)
    o = int(np.argmin(dist))
    track.carried = geometry.se2_compose(route.cand_rel[track.c, o], geometry.se2_compose(track.carried, step_back))
    if track.shadow is not None:
        track.shadow = geometry.se2_compose(route.cand_rel[track.c, o], geometry.se2_compose(track.shadow, step_back))
    track.c = int(route.cand_idx[track.c, o])
    return cands[o], float(dist[o])


def gate(
    loc: np.ndarray, propagated: np.ndarray, carried: np.ndarray, teach_distance_m: float, g: EvalConfig
) -> tuple[bool, tuple[float, ...]]:
    """(good, SIGNALS): a localization is good when it exists, is within eval.follow_gate_m / follow_gate_deg of
    the propagated pose and of the carried one, and it and the teach keyframe are within
    follow_max_teach_distance_m of the live keyframe."""
    inn_m, inn_deg = pose_gap(loc, propagated)
    con_m, con_deg = pose_gap(loc, carried)
    far = max(teach_distance_m, float(np.hypot(loc[0], loc[1])))
    good = bool(
        np.isfinite(loc).all()
        and max(inn_m, con_m) <= g.follow_gate_m
        and max(inn_deg, con_deg) <= g.follow_gate_deg
        and far <= g.follow_max_teach_distance_m
    )
    return good, (inn_m, inn_deg, con_m, con_deg, teach_distance_m)


def status_after(bad_run: int, g: EvalConfig) -> int:
    """tracking after a good keyframe, lost from eval.follow_lost_after bad ones in a row, uncertain before."""
    return TRACKING if bad_run == 0 else (LOST if bad_run >= g.follow_lost_after else UNCERTAIN)


def protect(
    route: Route, localizer: Localizer, k: int, c: int, loc: np.ndarray, fused: np.ndarray, limits: integrity.Limits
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
    return integrity.localization_bound(loc, fused, sigma, spread, limits.kappa), sigma, spread


def bound_after(
    track: Track, use: bool, weight, vo_var, vo_step, own, loc_bound, walked, kappa: float, innovation=None
) -> integrity.ChainBound:
    """The bound (x m, y m, theta rad) on the fused estimate's error through the fusion (eval.follow_protection
    "fused", integrity.ChainBound): the previous keyframe's bound carried by the VO step (kappa times its calibrated
    sigma, or on the `walked` DOFs its variance to a random walk) weighted by (I - W), plus the localization's
    bound `loc_bound` (kappa sigma + spread) weighted by W; per DOF the smaller of that, `own` (the localization's
    alone, protect) and the shadow's bound plus the gap between the two estimates. Where the localization is weak
    its weight is small and the estimate rests on VO; the bound then says so instead of inheriting the
    localization's. innovation: the localization minus the propagated estimate (eval.follow_observed_coupling; None:
    the gain's cross-DOF terms in the worst case, integrity.ChainBound.fused)."""
    chain = track.bound.propagated(vo_var, vo_step, kappa, walked)
    if use:  # else the estimate is the propagated one
        chain = chain.fused(weight, loc_bound, innovation, kappa)
    chain = chain.tightened(own, kappa)
    if track.shadow is not None:  # the shadow's bound plus the gap between the two: one more bound on the estimate
        chain = chain.tightened(
            track.shadow_bound.value(kappa) + integrity.pose_difference(track.est, track.shadow), kappa
        )
    return chain


def shadow_after(
    track: Track, loc, use: bool, weight, vo_var, vo_step, sigma, spread, walked, kappa: float, observed: bool = False
) -> None:
    """Move track's shadow estimate (Track.shadow, started as the initial estimate) past this keyframe: propagated
    by VO, then fused with the estimate's own gain rows only on the DOFs where the localization's bound (kappa
    sigma + spread) is below the shadow's propagated one, so a weak localization does not pull its bound towards
    its own; its bound through that fusion (integrity.ChainBound) and its own localization bound, the smaller. It
    restarts as the estimate (follow_step) wherever the estimate's bound is no larger on every DOF. Called before
    bound_after, which bounds the estimate by it. observed: the gain's cross-DOF terms on the shadow's innovation
    (eval.follow_observed_coupling)."""
    b_z = kappa * sigma + spread
    prior = track.shadow_bound.propagated(vo_var, vo_step, kappa, walked)
    h = track.shadow
    if use and np.isfinite(b_z).all():
        W = np.diag((b_z < prior.value(kappa)).astype(np.float64)) @ integrity.gain_matrix(weight)
        prior = prior.fused(W, b_z, geometry.se2_difference(loc, h) if observed else None, kappa)
        h = fuse(h, loc, W)
    track.shadow = h
    track.shadow_bound = prior.tightened(integrity.localization_bound(loc, h, sigma, spread, kappa), kappa)


def filter_protection(
    route: Route,
    track: Track,
    vo_var: np.ndarray | None,
    localizer: Localizer,
    spread: np.ndarray,
    limits: integrity.Limits,
) -> np.ndarray:
    """The model-based bound of the current estimate (integrity.filter_bound), infinite without both networks'
    variances."""
    if vo_var is None or localizer.variance is None:
        return np.full(3, np.inf)
    return integrity.filter_bound(np.sqrt(track.var), spread, limits.kappa, float(route.spacing_m[track.c]))


def search(
    route: Route,
    track: Track,
    k: int,
    propagated: np.ndarray,
    step_back: np.ndarray,
    searched: dict,
    localizer: Localizer,
    window: int,
    g: EvalConfig,
    limits: integrity.Limits,
) -> tuple[int, np.ndarray, np.ndarray, int, tuple] | None:
    """A lost keyframe's relocalization: localize against the search candidates (recorded in track.last_search for
    the next keyframe), and `relocalize` among them with the previous keyframe's answers (`searched`) carried by VO.
    The winner is accepted only when its own protection level is within the alert limits (a wrong restart is worse
    than staying lost). Returns (teach index s, T_{s, k} localized, T_{s, k} propagated, support, protect's
    (bound, sigma, spread)) or None."""
    tries = search_candidates(track.c, route.size, g.follow_search_window, g.follow_search_stride, route.loop)
    found_loc = localizer.search(k, tries)
    track.last_search = dict(zip(tries.tolist(), found_loc))
    before = np.stack(
        [geometry.se2_compose(searched[s], step_back) if s in searched else np.full(3, np.nan) for s in tries.tolist()]
    )
    prior_0 = geometry.se2_compose(route.T_0_teach[track.c], propagated)
    found = relocalize(
        route.T_0_teach,
        tries,
        found_loc,
        before,
        prior_0,
        route.tol_m,
        g.follow_gate_deg,
        g.follow_max_teach_distance_m,
        max(window, g.follow_search_stride),
        g.follow_relocalize_support,
        route.size,
        route.loop,
    )
    if found is None:
        return None
    row, support = found
    s = int(tries[row])
    evidence = protect(route, localizer, k, s, found_loc[row], found_loc[row], limits)
    if not limits.within(integrity.as_protection(evidence[0], float(route.spacing_m[s]))):
        return None
    # the propagated pose against the new teach keyframe, for the record: T_{s,k} = T_{0,s}^-1 T_{0,c} p
    return s, found_loc[row], geometry.se2_between(route.T_0_teach[s], prior_0), support, evidence


def follow_step(
    route: Route,
    track: Track,
    k: int,
    vo_step: np.ndarray,
    vo_var: np.ndarray | None,
    localizer: Localizer,
    fusion: Fusion,
    window: int,
    g: EvalConfig,
    limits: integrity.Limits,
) -> Step:
    """Live keyframe k: propagate, choose the teach keyframe, localize, gate, fuse, bound the error (protect), and
    relocalize when lost (eval.follow_recovery). A keyframe is good when the gates pass and its protection level is
    within the alert limits. With recovery a localization that fails the gates is not fused; without it (the paper)
    every one is. Without an estimate the step keeps the propagated pose (VO alone), recovery or not.
    vo_var [3]: the VO step's calibrated error variance for the model-based bound (None: no such bound)."""
    step_back = geometry.se2_invert(vo_step)
    p, teach_distance_m = choose_teach(route, track, step_back)
    loc = pose_or_nan(localizer.one(k, track.c))
    good, signals = gate(loc, p, track.carried, teach_distance_m, g)
    fusion.propagate(k, vo_step)
    use = (good or not g.follow_recovery) and bool(np.isfinite(loc).all())
    w = fusion.weights(k, track.c) if use else 0.0
    track.est = fuse(p, loc, w) if use else p
    evidence = protect(route, localizer, k, track.c, loc, track.est, limits)
    track.var = integrity.propagate_variance(track.var, vo_var, vo_step) if vo_var is not None else track.var
    track.var = integrity.fused_variance(track.var, w, evidence[1] ** 2) if use else track.var
    own, sigma, spread = evidence
    # eval.follow_protection "fused" needs both networks' variances; else (or "localization") the localization's
    # own bound alone
    if g.follow_protection == "fused" and vo_var is not None and localizer.variance is not None:
        kappa, walked = limits.kappa, integrity.walked_dofs(g.follow_vo_walk)
        observed = g.follow_observed_coupling
        if track.shadow is not None:
            shadow_after(track, loc, use, w, vo_var, vo_step, sigma, spread, walked, kappa, observed)
        nu = geometry.se2_difference(loc, p) if observed else None
        track.bound = bound_after(track, use, w, vo_var, vo_step, own, kappa * sigma + spread, walked, kappa, nu)
        if track.shadow is not None and np.all(track.bound.value(kappa) <= track.shadow_bound.value(kappa)):
            track.shadow, track.shadow_bound = track.est.copy(), track.bound
    else:
        track.bound = integrity.ChainBound.of(own)
    evidence = (
        integrity.as_protection(track.bound.value(limits.kappa), float(route.spacing_m[track.c])),
        sigma,
        spread,
    )
    track.bad_run = 0 if good and limits.within(evidence[0]) else track.bad_run + 1
    st = status_after(track.bad_run, g)
    if good:
        track.carried = loc
    searched, track.last_search = track.last_search, {}
    step = Step(
        p,
        loc,
        track.est,
        track.c,
        st,
        signals,
        *evidence,
        filter_protection(route, track, vo_var, localizer, evidence[2], limits),
        good,
    )
    if g.follow_recovery and st == LOST:
        found = search(route, track, k, p, step_back, searched, localizer, window, g, limits)
        if found is not None:
            track.c, loc, p, step.support, (own, step.sigma_loc, step.neighbour_spread) = found
            step.protection = integrity.as_protection(own, float(route.spacing_m[track.c]))
            track.est = track.carried = loc
            track.var = step.sigma_loc**2
            track.bound = integrity.ChainBound.of(own)
            if track.shadow is not None:
                track.shadow, track.shadow_bound = loc.copy(), track.bound
            step.protection_filter = filter_protection(route, track, vo_var, localizer, step.neighbour_spread, limits)
            track.bad_run = 0
            fusion.restart(k, track.c)
            step.propagated, step.localized, step.fused, step.c, step.relocalized = p, loc, loc, track.c, True
    return step


def follow_path(
    graph,
    teach_run: int,
    repeat_run: int,
    vo_steps: np.ndarray,
    localizer: Localizer | Callable[[int, int], np.ndarray],
    fusion: Fusion,
    window: int,
    gates: EvalConfig | None = None,
    vo_variance: np.ndarray | None = None,
    route: Route | None = None,
) -> dict:
    """Follow `repeat_run` (live) along `teach_run`; returns per-step arrays (keyframes 1..n-1 of the live run).

    vo_steps [n-1, 3]: the VO network's T_{k, k-1} (x_m, y_m, theta_rad) for consecutive live keyframes.
    localizer: a Localizer, or its `one(k, c)` alone. Each step (follow_step) propagates the last fused T_{c, k-1}
    by VO to T_{c, k}, moves it to the teach keyframe nearest it within `window` of c (choose_teach), localizes
    against it, gates it and fuses by `fusion` (a Fusion: Fixed, Kalman, Variance); "protection" [n-1, 3] is the
    error bound each keyframe claims (lateral m, heading deg, along-track keyframes; `protect`), and each keyframe
    is tracking, uncertain or lost ("status": the gates of EvalConfig.follow_gate_m and the alert limits); with
    gates.follow_recovery a lost keyframe searches the teach run (`search`) and, when it finds a winner that the
    alert limits accept, restarts from that teach keyframe's localization.
    gates: an EvalConfig (default: its defaults). The initial estimate is exact: the ground truth to the teach
    keyframe matched with the first live one. vo_variance [n-1, 3]: each VO step's calibrated error variance, for
    the model-based bound recorded beside the status's ("protection_filter"; None: not recorded). route: the
    teach run's Route.of(graph, teach_run, window, gates) where the caller has it already.
    """
    g = gates if gates is not None else EvalConfig()
    localizer = localizer if isinstance(localizer, Localizer) else Localizer(localizer)
    live, teach = graph.poses(repeat_run), graph.poses(teach_run)
    n = len(live)
    if n < 2:
        raise ConfigError(f"run {repeat_run} has {n} keyframe(s); path following needs at least 2")
    vo_steps = np.asarray(vo_steps, np.float64).reshape(-1, 3)
    if len(vo_steps) != n - 1:
        raise ValueError(f"vo_steps has {len(vo_steps)} rows for {n} live keyframes")
    route = route if route is not None else Route.of(graph, teach_run, window, g)
    gt_c = ground_truth_teach(graph, repeat_run, teach_run)
    c = int(gt_c[0])
    est = relative_poses(graph, (repeat_run, live[:1]), (teach_run, teach[[c]]))[0]  # T_{c, live 0}
    track = Track(c, est, est, shadow=est.copy() if g.follow_shadow else None)
    limits = integrity.Limits.of(g)
    vo_var = None if vo_variance is None else np.asarray(vo_variance, np.float64).reshape(n - 1, 3)
    steps = [
        follow_step(
            route,
            track,
            k,
            vo_steps[k - 1],
            None if vo_var is None else vo_var[k - 1],
            localizer,
            fusion,
            window,
            g,
            limits,
        )
        for k in range(1, n)
    ]
    chosen = np.array([s.c for s in steps], np.int64)
    return {
        "live_pose": live[1:],
        "chosen_teach_index": chosen,
        "chosen_teach_pose": teach[chosen],
        "gt_teach_index": gt_c[1:],
        "gt_teach_pose": teach[gt_c[1:]],
        **{
            key: np.array([getattr(s, key) for s in steps]).reshape(n - 1, 3)
            for key in ("propagated", "localized", "fused")
        },
        "target": relative_poses(graph, (repeat_run, live[1:]), (teach_run, teach[chosen])),
        "status": np.array([s.status for s in steps], np.int8),
        "relocalized": np.array([s.relocalized for s in steps], bool),
        "relocalize_support": np.array([s.support for s in steps], np.int64),
        **{
            key: np.array([getattr(s, key) for s in steps], np.float64).reshape(n - 1, 3)
            for key in ("protection", "sigma_loc", "neighbour_spread")
        },
        **(
            {
                "protection_filter": np.array([s.protection_filter for s in steps], np.float64).reshape(n - 1, 3),
                "gate_ok": np.array([s.gate_ok for s in steps], bool),
            }
            if vo_var is not None
            else {}
        ),
        **{key: np.array([s.signals[i] for s in steps], np.float64) for i, key in enumerate(SIGNALS)},
        **fusion.arrays(),
    }


def relative_poses(graph, a: tuple[int, np.ndarray], b: tuple[int, np.ndarray]) -> np.ndarray:
    """[m, 3] T_{b_i, a_i} planar, for a = (run, poses [m]) and b = (run, poses [m])."""
    (ra, pa), (rb, pb) = a, b
    return geometry.se3_to_xytheta(
        graph.relative_transforms(np.stack([np.full(len(pa), ra), pa], 1), np.stack([np.full(len(pb), rb), pb], 1))
    )


def status_summary(path: dict) -> dict:
    """follow.json's account of the detection: keyframes per status, relocalizations, the first and longest loss."""
    st = np.asarray(path["status"])
    lost = st == LOST
    longest, run = 0, 0
    for flag in lost:
        run = run + 1 if flag else 0
        longest = max(longest, run)
    return {
        "status_counts": {name: int((st == i).sum()) for i, name in enumerate(STATUS_NAMES)},
        "lost_fraction": float(lost.mean()) if len(st) else 0.0,
        "first_lost_keyframe": int(np.argmax(lost)) + 1 if lost.any() else None,
        "longest_lost_run": int(longest),
        "relocalizations": int(np.sum(path["relocalized"])),
        "status_codes": {str(i): name for i, name in enumerate(STATUS_NAMES)},
    }


def summarize(
    path: dict,
    teach_run: int,
    repeat_run: int,
    names: dict,
    window: int,
    fusion: Fusion,
    num_teach_keyframes: int | None = None,
    loop: bool = False,
    limits: integrity.Limits | None = None,
) -> dict:
    """follow.json's figures of a followed path (fusion: the rule it was fused by, for its weights; limits: the
    alert limits its "integrity" is judged against, default EvalConfig's)."""
    differs = path["chosen_teach_index"] != path["gt_teach_index"]
    has_loc = np.isfinite(path["localized"]).all(axis=1)
    off = np.abs(path["chosen_teach_index"] - path["gt_teach_index"])
    if loop and num_teach_keyframes:
        off = np.minimum(off, num_teach_keyframes - off)
    return {
        "teach": int(teach_run),
        "repeat": int(repeat_run),
        "teach_name": names[teach_run],
        "repeat_name": names[repeat_run],
        "n": int(len(path["target"])),
        "initial_estimate": INITIAL_ESTIMATE,
        "window": int(window),
        **fusion.record(),
        "rmse_loc": metrics.error_rmse(path["localized"][has_loc], path["target"][has_loc]),
        "localization_failures": int((~has_loc).sum()),
        "rmse_fused": metrics.error_rmse(path["fused"], path["target"]),
        "rmse_propagated": metrics.error_rmse(path["propagated"], path["target"]),
        "teach_choice_differs": int(differs.sum()),
        "teach_choice_differs_fraction": float(differs.mean()) if len(differs) else 0.0,
        # how far off, in the teach run's keyframes: ties between neighbours give 1, getting lost gives more
        "teach_choice_offset_mean": float(off.mean()) if len(off) else 0.0,
        "teach_choice_offset_max": int(off.max()) if len(off) else 0,
        "units": "x_m, y_m in metres; theta_deg in degrees; against the ground truth to the chosen teach keyframe",
        **(status_summary(path) if "status" in path else {}),
        **(
            {
                "integrity": integrity.summary(
                    path, limits or integrity.Limits.of(EvalConfig()), num_teach_keyframes or 0, loop
                )
            }
            if "protection" in path
            else {}
        ),
    }


def check_settings(gates: EvalConfig) -> None:
    """ConfigError naming the eval.follow_* setting (window, fusion, detection, alert limits) that cannot work."""
    integrity.check_limits(gates)
    if gates.follow_window < 0 or not 0.0 <= gates.follow_weight_loc <= 1.0:
        raise ConfigError(
            f"eval.follow_window must be >= 0 and eval.follow_weight_loc in [0, 1]; "
            f"got {gates.follow_window} and {gates.follow_weight_loc}"
        )
    if gates.follow_fusion not in ("fixed", "kalman", "variance"):
        raise ConfigError(f'eval.follow_fusion: expected "fixed", "kalman" or "variance", got {gates.follow_fusion!r}')
    for key in ("follow_gate_m", "follow_gate_deg", "follow_max_teach_distance_m"):
        if not getattr(gates, key) > 0:
            raise ConfigError(f"eval.{key} must be > 0, got {getattr(gates, key)}")
    for key, low in (
        ("follow_lost_after", 1),
        ("follow_search_stride", 1),
        ("follow_search_window", 0),
        ("follow_relocalize_support", 0),
    ):
        if getattr(gates, key) < low:
            raise ConfigError(f"eval.{key} must be >= {low}, got {getattr(gates, key)}")


def detection_settings(gates: EvalConfig) -> dict:
    """The eval.follow_* settings of the detection and recovery, as follow.json records them."""
    keys = (
        "follow_gate_m",
        "follow_gate_deg",
        "follow_max_teach_distance_m",
        "follow_lost_after",
        "follow_recovery",
        "follow_search_window",
        "follow_search_stride",
        "follow_relocalize_support",
    )
    return {k.removeprefix("follow_"): getattr(gates, k) for k in keys}


def bound_settings(gates: EvalConfig, fused_available: bool) -> dict:
    """How the status's bound was formed, as follow.json's integrity records it: the eval.follow_* settings of the
    bound, and the one it rested on ("fused" needs both networks' variances, else the localization's own)."""
    used = gates.follow_protection if fused_available else "localization"
    return {
        "protection": gates.follow_protection,
        "protection_used": used,
        **(
            {
                "vo_walk": list(gates.follow_vo_walk),
                "shadow": gates.follow_shadow,
                "observed_coupling": gates.follow_observed_coupling,
            }
            if used == "fused"
            else {}
        ),
    }


def in_teach_frame(graph, teach_run: int, path: dict) -> dict[str, np.ndarray]:
    """The followed path as one trajectory in the first teach keyframe's frame: T_{0,k} = T_{0,c} T_{c,k} for the
    fused estimate, localization alone and the ground truth (each relative to the chosen teach keyframe c)."""
    T_0_c = teach_in_first_frame(graph, teach_run)[path["chosen_teach_index"]]
    return {k: geometry.se2_compose(T_0_c, path[k]) for k in ("fused", "localized", "target")}


def write_trajectories(out: Path, graph, teach_run: int, repeat_run: int, path: dict) -> dict[str, str]:
    """out/trajectories/follow_{fused,loc}_{est,gt}.{tum,kitti}: the followed paths for evo, in the teach frame."""
    traj = in_teach_frame(graph, teach_run, path)
    t_ns = graph.timestamps_ns(repeat_run, path["live_pose"])
    files = {}
    for stem, key in (("follow_fused", "fused"), ("follow_loc", "localized")):
        ok = np.isfinite(traj[key]).all(axis=1)  # localization alone: only the keyframes it gave an estimate for
        if not ok.any():
            continue
        written = trajectories.write_trajectory_pair(
            out / "trajectories", stem, t_ns[ok], traj[key][ok], traj["target"][ok]
        )
        files.update({f"{stem}_{k}": str(v) for k, v in written.items()})
    return files


def write_figures(out: Path, path: dict, summary: dict, num_teach: int = 0, loop: bool = False) -> dict[str, bytes]:
    title = (
        f"Path following: live {summary['repeat_name']} (run {summary['repeat']}) on teach "
        f"{summary['teach_name']} (run {summary['teach']})"
    )
    figs = {
        "follow_path.png": report.fig_along_path(
            {"localization alone": path["localized"], "fused": path["fused"]},
            path["target"],
            title,
            out / "follow_path.png",
            marks={"lost": np.asarray(path["status"]) == LOST, "relocalized": np.asarray(path["relocalized"], bool)},
        )
    }
    groups = {}
    for label, key in (("localization alone", "localized"), ("fused", "fused")):
        d = path[key] - path["target"]
        groups[label] = (d[:, 1], np.degrees(geometry.wrap_angle(d[:, 2])))
    figs["follow_cdf.png"] = report.fig_error_cdf(
        groups, out / "follow_cdf.png", title="Path following: cumulative distribution of errors"
    )
    if "protection" in path:
        it = summary["integrity"]
        figs["follow_stanford.png"] = report.fig_stanford(
            integrity.errors(path, num_teach, loop),
            path["protection"],
            np.asarray(path["status"]) == TRACKING,
            (it["alert_lateral_m"], it["alert_heading_deg"], it["alert_along_keyframes"]),
            out / "follow_stanford.png",
            title=f"{title}: error against protection level ({it['hmi']} HMI, availability {it['availability']:.1%})",
        )
    return figs


def default_pair(graph, cfg) -> tuple[int, int]:
    """(teach, repeat): the first two test runs of the config's split."""
    runs = sampling.test_runs(graph, cfg.data)
    if len(runs) < 2:
        raise ConfigError("path following needs two runs: pass --teach and --repeat")
    return runs[0], runs[1]


def network_localizer(
    graph,
    model,
    params,
    pipe: Pipeline,
    teach_run: int,
    repeat_run: int,
    symmetric: bool = False,
    variance: bool = False,
) -> Localizer:
    """The Localizer of the localization network: one fixed-shape call per step (the teach keyframe chosen at that
    step decides the pair), and one batch for a relocalization search or the neighbours.
    variance: its `variance(k, c)` -> [3] is the variance head's error variance of that localization; `one(k, c)`
    computes both in one forward pass and variance(k, c) right after it reuses it."""
    live, teach = graph.poses(repeat_run), graph.poses(teach_run)
    last: dict[tuple[int, int], np.ndarray] = {}  # the variance of the last single localization

    def images(k: int, cs) -> np.ndarray:
        pairs = np.zeros(len(cs), dtype=sampling.PAIR_DTYPE)
        pairs["src_run"], pairs["src_pose"] = repeat_run, live[k]
        pairs["tgt_run"], pairs["tgt_pose"] = teach_run, teach[np.asarray(cs)]
        return load_batch(pipe.cache, pairs, np.arange(len(cs)))["images"]

    def one(k: int, c: int) -> np.ndarray:
        if not variance:
            return inference.predict(model, params, images(k, [c]), symmetric=symmetric)[0]
        pose, var = inference.predict_with_variance(model, params, images(k, [c]), symmetric=symmetric)
        last.clear()
        last[(k, c)] = var[0]
        return pose[0]

    def many(k: int, cs: np.ndarray) -> np.ndarray:
        return inference.predict(model, params, images(k, cs), symmetric=symmetric)

    def r(k: int, c: int) -> np.ndarray:
        if (k, c) not in last:
            one(k, c)
        return last[(k, c)]

    return Localizer(one, many, r if variance else None)


def variance_scale(model, params, pipe: Pipeline, table: np.ndarray, symmetric: bool, max_rows: int) -> np.ndarray:
    """[3] the variance head's calibration on a validation table: per DOF, the RMS of error / predicted sigma over
    (an evenly spaced subset of max_rows of) its rows. The protection level's sigma is the head's times this, so
    a head that is overconfident on data it was not trained on claims accordingly more."""
    ratio_sq, count = np.zeros(3), 0
    for batch in pipe.eval_batches(table, max_rows):
        keep = np.asarray(batch["mask"], bool)
        pose, var = inference.predict_with_variance(model, params, batch["images"], symmetric=symmetric)
        truth = sampling.labels(table[batch["index"][keep]]).astype(np.float64)
        d = geometry.se2_difference(pose[keep], truth)
        ratio_sq += (d**2 / np.asarray(var[keep], np.float64)).sum(axis=0)
        count += int(keep.sum())
    if not count:
        raise ConfigError("the localization network's validation table is empty: no variance calibration")
    return np.sqrt(ratio_sq / count)


def with_sigma(
    localize: Localizer, graph, loc_cfg, loc, pipe: Pipeline, loc_workdir, scale: np.ndarray | None = None
) -> tuple[Localizer, dict]:
    """The network's Localizer with the sigma its protection level claims, and follow.json's account of it: the
    variance head's, times its calibration on the validation table (variance_scale over train.max_eval_samples
    rows; `scale` given: that one); without a head, the validation RMSE (summary.json) for every localization;
    without that either, no bound (never tracking)."""
    model, params, _ = loc
    if model.variance_head:
        if scale is None:
            val = sampling.task_tables(graph, loc_cfg)[1]
            scale = variance_scale(model, params, pipe, val, loc_cfg.eval.symmetric, loc_cfg.train.max_eval_samples)
        scale = np.asarray(scale, np.float64)
        return (
            dataclasses.replace(localize, variance_scale=scale),
            {
                "sigma_source": "the variance head, times its RMS error / sigma on the validation table",
                "variance_scale": dict(zip(("x", "y", "theta"), scale.tolist())),
            },
        )
    v = workdirs.read_summary(loc_workdir).get("val_rmse")
    if not v:
        return (
            dataclasses.replace(localize, variance=lambda k, c: np.full(3, np.inf)),
            {"sigma_source": "none: no variance head and no validation RMSE (never tracking)"},
        )
    var = np.array([v["x_m"], v["y_m"], np.radians(v["theta_deg"])]) ** 2
    return (
        dataclasses.replace(localize, variance=lambda k, c: var),
        {"sigma_source": "the validation RMSE (summary.json), for every localization"},
    )


def vo_steps_and_variance(
    model, params, pipe: Pipeline, vo_table: np.ndarray, vo_workdir, symmetric: bool, with_variance: bool
) -> tuple[np.ndarray, np.ndarray | None]:
    """Every VO step of the live run [n-1, 3] and, with_variance, each step's error variance [n-1, 3]: the VO
    network's variance head (from the same forward pass), or without one its validation RMSE squared (summary.json)
    for every step; None without with_variance."""
    if not (with_variance and model.variance_head):
        steps = inference.predict_table(model, params, pipe, vo_table, symmetric)
        if not with_variance:
            return steps, None
        rmse = val_rmse(
            vo_workdir, 'and the VO network has no variance head; eval.follow_fusion = "variance" needs one of them'
        )
        return steps, np.tile(rmse**2, (len(vo_table), 1))
    steps, var = (np.empty((len(vo_table), 3), np.float32) for _ in range(2))
    for batch in pipe.eval_batches(vo_table):
        keep = np.asarray(batch["mask"], bool)
        pose, v = inference.predict_with_variance(model, params, batch["images"], symmetric=symmetric)
        steps[batch["index"][keep]], var[batch["index"][keep]] = pose[keep], v[keep]
    return steps, var


def follow(
    vo_workdir,
    loc_workdir=None,
    teach_run=None,
    repeat_run=None,
    data_root=None,
    out=None,
    progress: bool = True,
    localizer: str = "network",
    features: str = "sift",
    calibration=None,
    overrides: Sequence[str] = (),
    variance_scales: dict | None = None,
    refine=None,
    refine_cache: dict | None = None,
) -> dict:
    """Run path following of `repeat_run` along `teach_run` with the VO network and a localizer; write `out`.

    localizer: "network" (the localization network of `loc_workdir`) or "baseline" (the classical stereo-feature
    pipeline, `features` sift|orb, calibration from dataset.json or the named preset). Returns the follow.json dict
    plus "out". With teach_run/repeat_run None, the first two test runs are used.
    `overrides`: `eval.key=value` settings over the workdirs' own (e.g. eval.follow_recovery=true).
    variance_scales: {"loc": [3], "vo": [3]}, the variance heads' validation calibrations (variance_scale) when
    already known (follow_all).
    refine: a refinement's workdir (train --task refine): the network's localization of the chosen teach keyframe
    (and of its neighbours, for the protection level) and every VO step are refined, fused by `Covariance` on the
    refinement's covariance calibrated on the validation tables (follow_refine.calibrate; its sigma is what the
    protection level claims); a localization is the chosen keyframe's refinement combined with its neighbours'
    that agree with it (follow_refine.combine); a refined pair that failed or has too few valid points
    (follow_refine.accepted) is no localization. eval.follow_fusion is not used then. refine_cache: the
    loaded refinement, the decoded images, the calibrations and the refined VO steps already computed (follow_all;
    refine_stage).
    """
    if localizer not in ("network", "baseline"):
        raise ConfigError(f"--localizer: expected network or baseline, got {localizer!r}")
    if localizer == "network" and loc_workdir is None:
        raise ConfigError("--loc WORKDIR is needed with the network localizer (or pass --localizer baseline)")
    if refine is not None and localizer != "network":
        raise ConfigError("--refine refines the localization network's answers: it needs --localizer network")
    for text in overrides:
        if not text.startswith("eval."):
            raise ConfigError(f"--set {text!r}: follow takes eval.* settings only (the networks are trained)")
    vo_cfg, loc_cfg, graph = workdirs.read_network_pair(
        vo_workdir, loc_workdir if localizer == "network" else None, data_root
    )
    cfg = loc_cfg or vo_cfg  # the follow window, weights and gates, and the data
    apply_overrides(vo_cfg, overrides)
    if loc_cfg is not None:
        apply_overrides(loc_cfg, overrides)
    if teach_run is None or repeat_run is None:
        teach_run, repeat_run = default_pair(graph, cfg)
    teach_run, repeat_run = int(teach_run), int(repeat_run)
    if teach_run == repeat_run:
        raise ConfigError(f"--teach and --repeat are both run {teach_run}; path following needs two runs")
    graph.run(teach_run), graph.run(repeat_run)
    check_settings(cfg.eval)
    calib = baseline.load_calibration(graph.root, calibration) if loc_cfg is None else None
    vo_model, vo_params, _ = inference.load(vo_workdir)
    loc = inference.load(loc_workdir) if loc_cfg is not None else None
    home = Path(loc_workdir) if loc is not None else Path(vo_workdir)
    out = Path(out) if out else home / (f"follow_{repeat_run}_on_{teach_run}" + ("" if loc else "_baseline"))
    out.mkdir(parents=True, exist_ok=True)

    cache = refine_cache if refine_cache is not None else {}
    caches = cache.setdefault("images", {})  # ImageCache.shared: every consumer, every pair of follow_all
    stage = (
        refine_stage(cache, refine, graph, loc_cfg, ImageCache.shared(caches, graph, loc_cfg))
        if refine is not None
        else None
    )
    by_variance = cfg.eval.follow_fusion == "variance" and stage is None
    if by_variance and (loc is None or not loc[0].variance_head):
        where = loc_workdir if loc is not None else "the classical localizer has none"
        raise ConfigError(
            f'eval.follow_fusion = "variance" needs a localization network trained with '
            f"model.variance_head = true ({where})"
        )

    # every VO step of the live run in one batched pass: it does not depend on the teach keyframes chosen
    vo_table = sampling.vo_pairs(graph, [repeat_run])
    scales = dict(variance_scales or {})
    with Pipeline(graph, vo_cfg, cache=ImageCache.shared(caches, graph, vo_cfg)) as pipe:
        vo_steps, q = vo_steps_and_variance(
            vo_model,
            vo_params,
            pipe,
            vo_table,
            vo_workdir,
            vo_cfg.eval.symmetric,
            by_variance or vo_model.variance_head,
        )
        if vo_model.variance_head and "vo" not in scales and stage is None:
            scales["vo"] = variance_scale(
                vo_model,
                vo_params,
                pipe,
                sampling.task_tables(graph, vo_cfg)[1],
                vo_cfg.eval.symmetric,
                vo_cfg.train.max_eval_samples,
            )
        if stage is not None and "vo_calibration" not in cache:
            cache["vo_calibration"] = follow_refine.calibrate(stage, graph, vo_cfg, vo_model, vo_params, pipe)
    # the model-based bound's VO noise: the head's variances, calibrated on the VO validation table
    vo_var = q * np.asarray(scales["vo"], np.float64) ** 2 if vo_model.variance_head and stage is None else None
    live = graph.poses(repeat_run)
    if len(vo_table) != len(live) - 1 or np.any(vo_table["src_pose"] != live[:-1]):
        raise ConfigError(f"run {repeat_run}: its VO pairs are not consecutive keyframes in order")
    if stage is not None:
        if ("vo", repeat_run) not in cache:
            refined_vo = follow_refine.refine_vo(stage, vo_table, vo_steps, cache["vo_calibration"])
            refined_vo["drift"] = follow_refine.drift(
                vo_table, {"network": vo_steps, "refined": refined_vo["steps"]}, repeat_run, graph.run_name(repeat_run)
            )
            cache["vo", repeat_run] = refined_vo
        refined_vo = cache["vo", repeat_run]
        vo_steps, vo_var = refined_vo["steps"], np.diagonal(refined_vo["covariance"], axis1=1, axis2=2)
    with contextlib.ExitStack() as stack:
        if loc is not None:
            pipe = stack.enter_context(Pipeline(graph, loc_cfg, cache=ImageCache.shared(caches, graph, loc_cfg)))
            localize = network_localizer(
                graph,
                loc[0],
                loc[1],
                pipe,
                teach_run,
                repeat_run,
                loc_cfg.eval.symmetric,
                loc[0].variance_head and stage is None,
            )
            if stage is None:
                localize, sigma = with_sigma(localize, graph, loc_cfg, loc, pipe, loc_workdir, scales.get("loc"))
            else:
                if "loc_calibration" not in cache:
                    cache["loc_calibration"] = follow_refine.calibrate(
                        stage,
                        graph,
                        loc_cfg,
                        loc[0],
                        loc[1],
                        pipe,
                        route_of=lambda run: Route.of(graph, run, cfg.eval.follow_window, cfg.eval),
                    )
                cal = cache["loc_calibration"]
                route = Route.of(graph, teach_run, cfg.eval.follow_window, cfg.eval)  # follow_path's too
                refined = follow_refine.RefinedPairs(
                    stage,
                    localize.search,
                    graph,
                    teach_run,
                    repeat_run,
                    route.neighbours,
                    route.T_0_teach,
                    cal,
                    with_neighbours=True,
                )
                localize = Localizer(refined.one, refined.many, refined.variance, np.asarray(cal["scale"]))
                sigma = {
                    "sigma_source": "the covariance of the refinement combined with its agreeing neighbours', "
                    "times its RMS error / sigma on the validation table (the same combination)",
                    "variance_scale": dict(zip(("x", "y", "theta"), cal["scale"])),
                }
        else:
            localize = Localizer(
                baseline.make_localizer(
                    graph, calib, teach_run, repeat_run, baseline.BaselineParams(features=features)
                ),
                variance=lambda k, c: np.full(3, np.inf),
            )
            sigma = {"sigma_source": "none: the classical localizer claims no error bound (never tracking)"}
        if stage is None:
            fusion = make_fusion(
                cfg.eval,
                vo_workdir,
                loc_workdir if loc is not None else None,
                vo_steps,
                q if by_variance else None,
                localize.variance,
            )
        else:
            fusion = Covariance(refined_vo["covariance"], refined.covariance)
        path = follow_path(
            graph,
            teach_run,
            repeat_run,
            vo_steps,
            localize,
            fusion,
            cfg.eval.follow_window,
            cfg.eval,
            vo_var,
            route if stage is not None else None,
        )
    if "vo" in scales:
        sigma["vo_variance_scale"] = dict(zip(("x", "y", "theta"), np.asarray(scales["vo"]).tolist()))

    names = {teach_run: graph.run_name(teach_run), repeat_run: graph.run_name(repeat_run)}
    summary = summarize(
        path,
        teach_run,
        repeat_run,
        names,
        cfg.eval.follow_window,
        fusion,
        len(graph.poses(teach_run)),
        graph.closed_loop,
        integrity.Limits.of(cfg.eval),
    )
    summary["integrity"].update(sigma)
    summary["integrity"]["bound"] = bound_settings(cfg.eval, vo_var is not None and localize.variance is not None)
    summary["detection"] = detection_settings(cfg.eval)
    summary["localizer"] = "network" if loc is not None else f"baseline ({features})"
    summary["vo"] = str(Path(vo_workdir).resolve())
    summary["loc"] = str(Path(loc_workdir).resolve()) if loc is not None else None
    summary["data_root"] = str(graph.root)
    if stage is not None:
        summary["refine"] = {
            "workdir": stage.workdir,
            "calibration": {"loc": cache["loc_calibration"], "vo": cache["vo_calibration"]},
            "min_points": follow_refine.MIN_POINTS,
            "localizations_refined": refined.refined,
            "localizations_rejected": refined.rejected,
            "vo_steps_accepted": int(refined_vo["accepted"].sum()),
            "vo_steps_retried": refined_vo["retried"],
            "vo_drift": refined_vo["drift"],
        }
    summary["trajectories"] = write_trajectories(out, graph, teach_run, repeat_run, path)
    atomic.write_text(out / "follow.json", json.dumps(summary, indent=2) + "\n")
    with atomic.replacing(out / "follow.npz") as tmp:
        np.savez_compressed(tmp, **path)
    write_figures(out, path, summary, len(graph.poses(teach_run)), graph.closed_loop)
    if progress:
        f, lo = summary["rmse_fused"], summary["rmse_loc"]
        print(
            f"[follow] {summary['n']} keyframes ({summary['localizer']}); y RMSE fused {fmt(f['y_m'], '.4f')} m vs "
            f"loc {fmt(lo['y_m'], '.4f')} m; θ fused {fmt(f['theta_deg'], '.3f')}° vs loc "
            f"{fmt(lo['theta_deg'], '.3f')}°; "
            f"{summary['localization_failures']} without a localization; wrote {out / 'follow.json'}",
            flush=True,
        )
        sc, it = summary["status_counts"], summary["integrity"]
        print(
            f"[follow] status: {sc['tracking']} tracking, {sc['uncertain']} uncertain, {sc['lost']} lost; "
            f"{summary['relocalizations']} relocalization(s) (eval.follow_recovery={cfg.eval.follow_recovery})",
            flush=True,
        )
        print(
            f"[follow] integrity: availability {it['availability']:.1%}, {integrity.hmi_text(it)} "
            f"at alert limits {it['alert_lateral_m']} m / {it['alert_heading_deg']}° / "
            f"{it['alert_along_keyframes']} keyframe(s)",
            flush=True,
        )
    return {**summary, "out": str(out)}


def refine_stage(cache: dict, refine, graph, loc_cfg, images: ImageCache) -> follow_refine.Stage:
    """The refinement of workdir `refine` on `graph`'s dataset at loc_cfg's image size (decoding into `images`),
    loaded once into `cache` (follow's refine_cache) and reused by every pair that follows with it: its compiled
    programs, decoded images and taught points carry over from one pair to the next instead of being made again."""
    stage = cache.get("stage")
    same = stage is not None and (
        stage.workdir == str(Path(refine).resolve())
        and stage.data.graph.root == graph.root
        and stage.data.images is images
    )
    if not same:
        stage = cache["stage"] = follow_refine.load_stage(refine, graph, loc_cfg, images)
    return stage


def follow_all(
    vo_workdir,
    loc_workdir,
    data_root=None,
    out=None,
    progress: bool = True,
    overrides: Sequence[str] = (),
    refine=None,
    repeats: Sequence[int] | None = None,
    split: str = "test",
) -> dict:
    """Follow every ordered (teach, repeat) pair of the config's test runs with both networks (each pair's own
    folder under `out`, default LOC/follow_all) and write one table of their integrity: follow_all.json and
    follow_all.md; `refine`: with that refinement (follow's), calibrated once; `repeats`: only the pairs whose live
    run is one of these (e.g. the runs of a held-out condition); `split` "val": the validation runs' pairs instead
    (where options are chosen). Returns the follow_all.json dict plus "out"."""
    if loc_workdir is None:
        raise ConfigError("follow --all needs --loc WORKDIR (it follows with the localization network)")
    if split not in ("test", "val"):
        raise ConfigError(f"follow --all --split {split!r}: 'test' or 'val'")
    _, loc_cfg, graph = workdirs.read_network_pair(vo_workdir, loc_workdir, data_root)
    runs = (
        sampling.test_runs(graph, loc_cfg.data) if split == "test" else sampling.split_runs(graph, loc_cfg.data)["val"]
    )
    if len(runs) < 2:
        raise ConfigError(f"follow --all needs two {split} runs or more; the config's split has {runs}")
    if repeats is not None:
        repeats = [int(r) for r in repeats]
        if not set(repeats) <= set(runs):
            raise ConfigError(f"--repeats {repeats}: not all among the {split} runs {runs}")
    out = Path(out) if out else Path(loc_workdir) / "follow_all"
    rows, scales, cache = [], {}, {}
    for teach in runs:
        for repeat in runs:
            if teach == repeat or (repeats is not None and repeat not in repeats):
                continue
            res = follow(
                vo_workdir,
                loc_workdir,
                teach,
                repeat,
                data_root=graph.root,
                out=out / f"{repeat}_on_{teach}",
                progress=False,
                overrides=overrides,
                variance_scales=scales,
                refine=refine,
                refine_cache=cache,
            )
            it = res["integrity"]
            for key, name in (("loc", "variance_scale"), ("vo", "vo_variance_scale")):  # computed once
                if name in it:
                    scales[key] = np.array([it[name][k] for k in ("x", "y", "theta")])
            rows.append(pair_row(res))
            if progress:
                r = rows[-1]
                print(
                    f"[follow --all] {r['repeat_name']} on {r['teach_name']}: availability "
                    f"{r['availability']:.1%}, {r['hmi']} HMI of {r['n']}",
                    flush=True,
                )
    n = sum(r["n"] for r in rows)
    hmi = sum(r["hmi"] for r in rows)
    pooled = {
        "pairs": len(rows),
        "n": n,
        **integrity.hmi_record(hmi, n),
        "availability": sum(r["tracking"] for r in rows) / n if n else 0.0,
        "availability_min": min(r["availability"] for r in rows),
    }
    result = {
        "vo": str(Path(vo_workdir).resolve()),
        "loc": str(Path(loc_workdir).resolve()),
        "data_root": str(graph.root),
        "overrides": list(overrides),
        "split": split,
        "test_runs": [int(r) for r in runs],
        "repeats": repeats,
        "limits": {k: v for k, v in rows[0].items() if k.startswith(("alert_", "integrity_", "kappa"))},
        "pooled": pooled,
        "pairs": rows,
    }
    if refine is not None:
        result["refine"] = {
            "workdir": str(Path(refine).resolve()),
            "calibration": {"loc": cache["loc_calibration"], "vo": cache["vo_calibration"]},
            "vo_drift": [cache[key]["drift"] for key in cache if isinstance(key, tuple)],
        }
    out.mkdir(parents=True, exist_ok=True)
    atomic.write_text(out / "follow_all.json", json.dumps(result, indent=2) + "\n")
    atomic.write_text(out / "follow_all.md", all_pairs_markdown(result))
    if progress:
        print(
            f"[follow --all] {len(rows)} pairs: {integrity.hmi_text(pooled)}, availability "
            f"{pooled['availability']:.1%} (lowest pair {pooled['availability_min']:.1%}); wrote "
            f"{out / 'follow_all.md'}",
            flush=True,
        )
    return {**result, "out": str(out)}


def pair_row(res: dict) -> dict:
    """One row of follow --all's table from a follow.json dict."""
    it = res["integrity"]
    return {
        "teach": res["teach"],
        "repeat": res["repeat"],
        "teach_name": res["teach_name"],
        "repeat_name": res["repeat_name"],
        "n": it["n"],
        "tracking": res["status_counts"]["tracking"],
        "availability": it["availability"],
        **{k: it[k] for k in ("hmi", "hmi_rate", "hmi_bound", "hmi_bound_confidence")},
        "hmi_per_component": it["hmi_per_component"],
        "lost": res["status_counts"]["lost"],
        "relocalizations": res["relocalizations"],
        "rmse_fused": res["rmse_fused"],
        "tracking_error_max": {k: v["max"] for k, v in it["per_status"]["tracking"].items() if k != "n"},
        **{
            k: it[k]
            for k in ("alert_lateral_m", "alert_heading_deg", "alert_along_keyframes", "integrity_risk", "kappa")
        },
    }


def all_pairs_markdown(result: dict) -> str:
    """follow_all.md: one row per ordered pair and the pooled figures."""
    p = result["pooled"]
    lim = result["limits"]
    lines = [
        f"# Path-following integrity, every ordered pair of {result.get('split', 'test')} runs {result['test_runs']}",
        "",
        f"Alert limits {lim['alert_lateral_m']} m lateral, {lim['alert_heading_deg']}° heading, "
        f"{lim['alert_along_keyframes']} teach keyframe(s) along track; kappa {lim['kappa']:.3f} "
        f"(integrity risk {lim['integrity_risk']}). HMI: an error above its alert limit while `tracking`.",
        "",
        "| repeat on teach | keyframes | availability | HMI (lat / head / along) | lost | reloc. | "
        "fused y RMSE (m) | fused θ RMSE (°) | max tracking error (m / ° / kf) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["pairs"]:
        c, f, m = r["hmi_per_component"], r["rmse_fused"], r["tracking_error_max"]
        worst = " / ".join(
            fmt(m[k], s) for k, s in (("lateral_m", ".3f"), ("heading_deg", ".2f"), ("along_keyframes", ".0f"))
        )
        lines.append(
            f"| {r['repeat_name']} ({r['repeat']}) on {r['teach_name']} ({r['teach']}) | {r['n']} | "
            f"{r['availability']:.1%} | {r['hmi']} ({c['lateral_m']} / {c['heading_deg']} / "
            f"{c['along_keyframes']}) | {r['lost']} | {r['relocalizations']} | {fmt(f['y_m'], '.3f')} | "
            f"{fmt(f['theta_deg'], '.2f')} | {worst} |"
        )
    lines += [
        "",
        f"Pooled: {p['pairs']} pairs, {integrity.hmi_text(p)}, "
        f"availability {p['availability']:.1%} (lowest pair {p['availability_min']:.1%}).",
        "",
    ]
    if "refine" in result:
        ref = result["refine"]
        lines += [f"Refined by {ref['workdir']}; sigma scale on the validation tables (x / y / θ):"]
        for kind, cal in ref["calibration"].items():
            lines.append(
                f"{kind} {' / '.join(f'{v:.2f}' for v in cal['scale'])} ({cal['accepted']} of {cal['rows']} "
                "validation pairs accepted)."
            )
        lines += ["", "| VO lap | length (m) | end error, network | end error, refined |", "|---|---|---|---|"]
        for d in ref["vo_drift"]:
            a, b = d["network"], d["refined"]
            lines.append(
                f"| {a['name']} ({a['run']}) | {a['path_length_m']:.1f} | {a['end_error_m']:.3f} m "
                f"({fmt(a['end_error_pct'], '.2f')} %) | {b['end_error_m']:.3f} m "
                f"({fmt(b['end_error_pct'], '.2f')} %) |"
            )
        lines.append("")
    return "\n".join(lines)


def fmt(v: float | None, spec: str) -> str:
    """A figure of follow.json formatted by `spec`; "-" where it is null (no keyframe had a localization)."""
    return "-" if v is None else format(v, spec)
