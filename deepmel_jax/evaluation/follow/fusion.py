"""How a localization is weighed against the VO-propagated pose: `fuse` and one `Fusion` rule per subclass (Fixed,
Kalman, Variance, Covariance), as pixloc's optimizers are; pure numpy, no network and no file beyond a workdir's
summary.json (Kalman's noise).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from ... import geometry
from ...config import EvalConfig
from ...data import workdirs
from ...errors import ConfigError
from .. import integrity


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


class Fusion:
    """How a localization is weighed against the VO-propagated pose, one rule per subclass (as pixloc's optimizers).

    follow_path calls `propagate` once per keyframe (VO moved the estimate), `weights` for each localization it
    fuses (by `fuse`), `restart` when a relocalization replaces the estimate by a localization alone, then `record` and
    `arrays` for follow.json and follow.npz; Covariance is the refinement's (follow --refine). A rule may keep
    state (Variance: the filter's variance), so each followed path gets its own.
    """

    name = "fusion"

    def propagate(self, k: int, vo_step: np.ndarray, noise: np.ndarray | None = None) -> None:
        """Live keyframe k: the estimate was moved by the VO step T_{k, k-1}, of error variance (or covariance)
        `noise` where the rule needs one and was not given the run's at construction."""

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

    q [n-1, 3]: each VO step's error variance (x m^2, y m^2, theta rad^2; None: each step's given to propagate,
    as a live follower has it); the prior variance grows by it, and y's also by the step length^2 times the heading
    variance. r(k, c) -> [3]: the localization's error variance. The initial estimate is exact (variance 0); the
    gains are recorded ("gain", NaN where nothing was fused).
    """

    name = "variance"

    def __init__(self, q: np.ndarray | None, r: Callable[[int, int], np.ndarray]):
        self.q, self.r = (None if q is None else np.asarray(q, np.float64)), r
        self.var = np.zeros(3)  # the estimate's error variance per DOF
        self.gain: list[np.ndarray] = []  # per propagated keyframe

    def propagate(self, k: int, vo_step: np.ndarray, noise: np.ndarray | None = None) -> None:
        q = self.q[k - 1] if noise is None else np.asarray(noise, np.float64)
        self.var = integrity.propagate_variance(self.var, q, vo_step)
        self.gain.append(np.full(3, np.nan))

    def weights(self, k: int, c: int):
        w = self.gain[k - 1] = self.var / (self.var + np.asarray(self.r(k, c), np.float64))
        self.var = (1.0 - w) * self.var
        return w

    def restart(self, k: int, c: int) -> None:
        self.var = np.asarray(self.r(k, c), np.float64)

    def record(self) -> dict:
        return {"weight_loc": "variance", "weight_propagated": "variance"}

    def arrays(self) -> dict[str, np.ndarray]:
        return {"gain": np.array(self.gain, np.float64).reshape(-1, 3)}


class Covariance(Fusion):
    """A Kalman filter on the full 3x3 covariance (follow --refine: the refinement's calibrated covariances).

    q [n-1, 3, 3]: each VO step T_{k, k-1}'s covariance (None: given to propagate); r(k, c) -> [3, 3]: the
    localization's. The estimate
    T_{c, k} = T_{c, k-1} (+) T_{k-1, k} is linearised at a small heading of the live keyframe against the teach
    one (as Variance is): P <- F P F^T + J q J^T, F = [[1, 0, -b_y], [0, 1, b_x], [0, 0, 1]] with b the inverse
    step, J the inverse's Jacobian. The gain is K = P (P + R)^-1 and the posterior (I - K) P (I - K)^T + K R K^T.
    The initial estimate is exact (P = 0); each fused keyframe's gain diagonal is recorded ("gain")."""

    name = "covariance"

    def __init__(self, q: np.ndarray | None, r: Callable[[int, int], np.ndarray]):
        self.q, self.r = (None if q is None else np.asarray(q, np.float64).reshape(-1, 3, 3)), r
        self.P = np.zeros((3, 3))
        self.gain: list[np.ndarray] = []

    def propagate(self, k: int, vo_step: np.ndarray, noise: np.ndarray | None = None) -> None:
        x, y, th = np.asarray(vo_step, np.float64)
        c, s = np.cos(th), np.sin(th)
        b = geometry.se2_invert(np.array([x, y, th]))
        F = np.array([[1.0, 0.0, -b[1]], [0.0, 1.0, b[0]], [0.0, 0.0, 1.0]])
        J = np.array([[-c, -s, s * x - c * y], [s, -c, c * x + s * y], [0.0, 0.0, -1.0]])  # d inverse / d step
        q = self.q[k - 1] if noise is None else np.asarray(noise, np.float64)
        self.P = F @ self.P @ F.T + J @ q @ J.T
        self.gain.append(np.full(3, np.nan))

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
        return {"gain": np.array(self.gain, np.float64).reshape(-1, 3)}


def make_fusion(
    cfg_eval: EvalConfig,
    vo_workdir,
    loc_workdir,
    step_m: float,
    q: np.ndarray | None = None,
    r: Callable[[int, int], np.ndarray] | None = None,
) -> Fusion:
    """The config's fusion rule: Fixed(eval.follow_weight_loc), Kalman from both workdirs' validation RMSE and a
    step length step_m (median_step_m: the live run's median VO step), or Variance(q, r) from the networks'
    predicted variances."""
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
    return Kalman.from_rmse(val_rmse(vo_workdir, why), val_rmse(loc_workdir, why), step_m)


def median_step_m(vo_steps: np.ndarray) -> float:
    """The median length (m) of VO steps [n, 3]; 0 for none."""
    return float(np.median(np.hypot(vo_steps[:, 0], vo_steps[:, 1]))) if len(vo_steps) else 0.0
