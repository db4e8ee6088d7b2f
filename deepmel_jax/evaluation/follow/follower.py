"""The streaming follower: `Follower.step(left, right)` takes one live stereo frame and returns an Estimate (the pose
in the chosen teach keyframe's frame and in the teach run's first frame, the status, the protection level, the
covariance), keeping its own state (VO's previous frame, the teach window, the integrity bound) until `reset`.

The offline `follow` is a loop over the same step on a recorded run (`step_recorded`); nothing here writes a file.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ... import geometry
from ...config import EvalConfig
from ...errors import ConfigError
from ..integrity import LOST, STATUS_NAMES, TRACKING
from .fusion import Covariance, Variance
from .live import LIVE_RUN, open_live
from .localizers import pose_or_nan
from .loop import PathTracker, Step
from .sources import Leg, Source
from .teachmap import TeachMap


@dataclass(frozen=True)
class Estimate:
    """One live frame's estimate. T_teach_live [3]: the pose T_{c, k} in teach keyframe `teach_index`'s frame;
    T_first_live [3]: T_{0, k} in the teach run's first keyframe's frame (x m, y m, theta rad); status "tracking",
    "uncertain" or "lost"; protection [3] (lateral m, heading deg, along-track teach keyframes); covariance [3, 3]
    the fused estimate's error covariance as its fusion rule carries it (NaN where no variance is known);
    localized [3] the localization of this frame (NaN: none); step: the loop's record (None at the first frame)."""

    frame: int
    t_ns: int | None
    teach_index: int | None
    T_teach_live: np.ndarray
    T_first_live: np.ndarray
    status: str
    protection: np.ndarray
    covariance: np.ndarray
    localized: np.ndarray
    relocalized: bool = False
    step: Step | None = None


class Follower:
    """Path following live against a teach map, one stereo frame at a time.

    Follower(map, vo, loc, refine=None, config=None): map a TeachMap; vo the VO network's workdir; loc the
    localization network's workdir, or "baseline" (the classical stereo-feature localizer, `features` sift|orb);
    refine a refinement's workdir (the network's localizations and VO steps refined, fused by their covariance);
    config eval.* settings over the workdirs' (["eval.follow_recovery=true"], or an EvalConfig). step(left, right,
    t_ns) takes uint8 RGB images of one stereo frame (any size: resized to the networks'; the classical localizer's
    at its calibration's) and returns an Estimate; reset(start) begins a new run, from start = (teach index,
    T_{c, k} [3]) when known, else from the teach keyframe the first frame localizes nearest to. close() ends it.
    rig: the live camera's calibration (a Calibration, or a dataset root with one), refused unless it is the map's.
    """

    def __init__(
        self,
        map: TeachMap,
        vo,
        loc,
        refine=None,
        config: Sequence[str] | EvalConfig | None = None,
        features: str = "sift",
        start: tuple[int, np.ndarray] | None = None,
        rig=None,
    ):
        if rig is not None:
            map.check_rig(rig)
        self._frames: dict[int, tuple[int, int]] = {}  # live keyframe k -> the vertex its frame is filed under
        leg, source = open_live(map, vo, loc, refine, config, features, self._frames.__getitem__)
        self._setup(leg, source, source.live_odometry(), float(np.median(leg.route.spacing_m)), start)

    @classmethod
    def recorded(cls, leg: Leg, source: Source, odometry, step_m: float, start) -> "Follower":
        """A Follower of leg's recorded live run (leg.repeat_run, whose images the caches read from their files), its
        VO answered by `odometry` (a whole run's, in batches); step_recorded() takes its next keyframe."""
        self = cls.__new__(cls)
        self._frames = None
        self._setup(leg, source, odometry, step_m, start)
        return self

    def _setup(self, leg: Leg, source: Source, odometry, step_m: float, start) -> None:
        self.leg, self.source, self.odometry, self.step_m = leg, source, odometry, step_m
        self.route, self.gates = leg.route, leg.cfg.eval
        self._serial = 0
        self._stack: contextlib.ExitStack | None = None
        self.reset(start)

    def reset(self, start: tuple[int, np.ndarray] | None = None) -> None:
        """Begin a new live run: the next frame is its first, at `start` = (teach index c, T_{c, k} [3]) when given,
        else placed by localizing it against every teach keyframe (cold_start)."""
        self.close()
        self._stack = contextlib.ExitStack()
        self.localizer = self.source.localizer(self._stack)
        self.fusion = self.source.fusion(self.step_m, self.localizer)
        self.start = None if start is None else (int(start[0]), np.asarray(start[1], np.float64))
        self.tracker: PathTracker | None = None
        self.k = 0
        if self._frames is not None:
            for v in list(self._frames.values()):
                self._forget(v)
            self._frames.clear()

    def close(self) -> None:
        """Close the pipelines the localizer opened (a Follower is also a context manager)."""
        if self._stack is not None:
            self._stack.close()
            self._stack = None

    def __enter__(self) -> "Follower":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---------------------------------------------------------------------------------------------------- a frame

    def step(self, left: np.ndarray, right: np.ndarray, t_ns: int | None = None) -> Estimate:
        """One live stereo frame (uint8 RGB [H, W, 3] each) -> its Estimate."""
        if self._frames is None:
            raise ConfigError("this Follower follows a recorded run: call step_recorded()")
        for img in (left, right):
            if not (isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3):
                raise ConfigError(f"Follower.step: a frame must be uint8 RGB [H, W, 3], got {_describe(img)}")
        v = (LIVE_RUN, self._serial)
        self._serial += 1
        for cache in self._caches():
            cache.put(v, left, right)
        old = self._frames.pop(self.k - 2, None)
        if old is not None:
            self._forget(old)
        self._frames[self.k] = v
        return self._advance(t_ns)

    def step_recorded(self, t_ns: int | None = None) -> Estimate:
        """The recorded live run's next keyframe (Follower.recorded)."""
        return self._advance(t_ns)

    def _caches(self):
        caches = list(self.leg.cache.images.values())
        return caches + ([self.leg.stereo] if self.leg.stereo is not None else [])

    def _forget(self, v) -> None:
        for cache in self._caches():
            cache.drop(v)
        stage = getattr(self.source, "stage", None)
        if stage is not None:
            stage.data.points.forget(v)

    def _advance(self, t_ns) -> Estimate:
        k, leg = self.k, self.leg
        if self.tracker is None:
            est = self._begin(t_ns)
            if self.tracker is not None:
                self.k += 1
            return est
        vo_step, vo_var, noise = self.odometry.step(k, leg.live_vertex(k - 1), leg.live_vertex(k))
        step = self.tracker.advance(k, vo_step, vo_var, noise)
        self.k += 1
        return self._estimate(k, t_ns, step)

    def _begin(self, t_ns) -> Estimate:
        """The first frame: at the given start, or cold_start's; lost (and the next frame tried again) when
        nothing places it."""
        start = self.start if self.start is not None else self.cold_start(self.k)
        if start is None:  # the localizer's per-keyframe state starts again with the next frame
            self.reset(None)
            nan = np.full(3, np.nan)
            inf, unknown = np.full(3, np.inf), np.full((3, 3), np.nan)
            return Estimate(0, t_ns, None, nan, nan, STATUS_NAMES[LOST], inf, unknown, nan)
        c, est = start
        window, known = self.gates.follow_window, self.odometry.has_variance
        self.tracker = PathTracker(self.route, c, est, self.localizer, self.fusion, window, self.gates, known)
        return self._estimate(self.k, t_ns, None)

    def cold_start(self, k: int) -> tuple[int, np.ndarray] | None:
        """(c, T_{c, k}): frame k localized against every teach keyframe, the answer nearest its teach keyframe
        among those within eval.follow_max_teach_distance_m; None when there is none."""
        cands = np.arange(self.route.size)
        loc = self.localizer.search(k, cands)
        dist = np.where(np.isfinite(loc).all(1), np.hypot(loc[:, 0], loc[:, 1]), np.inf)
        best = int(np.argmin(dist))
        if not dist[best] <= self.gates.follow_max_teach_distance_m:
            return None
        return best, loc[best]

    def _estimate(self, k: int, t_ns, step: Step | None) -> Estimate:
        track, monitor = self.tracker.track, self.tracker.monitor
        c = track.c
        if step is None:  # the start
            protection, status, localized = monitor.protection_level(float(self.route.spacing_m[c])), TRACKING, None
            relocalized = False
        else:
            protection, status, localized, relocalized = step.protection, step.status, step.localized, step.relocalized
        return Estimate(
            k,
            t_ns,
            c,
            track.est.copy(),
            geometry.se2_compose(self.route.T_0_teach[c], track.est),
            STATUS_NAMES[status],
            np.asarray(protection, np.float64).copy(),
            self._covariance(),
            pose_or_nan(localized).copy(),
            bool(relocalized),
            step,
        )

    def _covariance(self) -> np.ndarray:
        """The fused estimate's error covariance: the Covariance rule's P, the Variance rule's variances, else the
        monitor's (the gains' Joseph form on both networks' calibrated variances); NaN without variances."""
        if isinstance(self.fusion, Covariance):
            return self.fusion.P.copy()
        if isinstance(self.fusion, Variance):
            return np.diag(self.fusion.var)
        monitor = self.tracker.monitor
        return np.diag(monitor.var) if monitor.fused_available else np.full((3, 3), np.nan)


def _describe(img) -> str:
    if isinstance(img, np.ndarray):
        return f"{img.dtype} {list(img.shape)}"
    return type(img).__name__
