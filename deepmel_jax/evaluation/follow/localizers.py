"""The localizers path following asks and the networks they run: `Localizer` (the small interface the loop
calls), the localization network's and the classical baseline's, the variance heads' calibration, and the VO
network's steps (a whole run in batches, or one live pair at a time: NetworkOdometry).

Runs networks and reads images through the caller's caches; writes nothing.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ... import geometry
from ...data import sampling, workdirs
from ...data.pipeline import ImageCache, Pipeline, load_batch
from ...errors import ConfigError
from ...nets import inference
from .. import baseline
from .fusion import val_rmse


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


def pose_or_nan(z) -> np.ndarray:
    """A localizer's answer as a float64 (x, y, theta); None (no estimate) as NaNs."""
    return np.full(3, np.nan) if z is None else np.asarray(z, np.float64)


def network_localizer(
    graph,
    model,
    params,
    pipe: Pipeline,
    teach_run: int,
    repeat_run: int | None,
    symmetric: bool = False,
    variance: bool = False,
    live_vertex: Callable[[int], tuple[int, int]] | None = None,
) -> Localizer:
    """The Localizer of the localization network: one fixed-shape call per step (the teach keyframe chosen at that
    step decides the pair), and one batch for a relocalization search or the neighbours.
    variance: its `variance(k, c)` -> [3] is the variance head's error variance of that localization; `one(k, c)`
    computes both in one forward pass and variance(k, c) right after it reuses it. live_vertex(k): the vertex whose
    images pipe.cache holds for live keyframe k (default: graph.poses(repeat_run)[k]; a Follower's live frames)."""
    teach = graph.poses(teach_run)
    if live_vertex is None:
        live = graph.poses(repeat_run)
        live_vertex = lambda k: (repeat_run, live[k])  # noqa: E731
    last: dict[tuple[int, int], np.ndarray] = {}  # the variance of the last single localization

    def images(k: int, cs) -> np.ndarray:
        pairs = np.zeros(len(cs), dtype=sampling.PAIR_DTYPE)
        pairs["src_run"], pairs["src_pose"] = live_vertex(k)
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


def baseline_localizer(
    frames: baseline.FrameCache,
    teach_run: int,
    teach_poses: np.ndarray,
    live_vertex: Callable[[int], tuple[int, int]],
    params: baseline.BaselineParams,
) -> Localizer:
    """The classical localizer (baseline.estimate_pair) of live keyframe k against teach keyframe c, the stereo
    frames of both from `frames` (features computed once per keyframe); it claims no error bound (an infinite
    variance: never tracking)."""

    def one(k: int, c: int) -> np.ndarray | None:
        est = baseline.estimate_pair(
            frames.get(live_vertex(k)), frames.get((teach_run, teach_poses[c])), frames.calib, params
        )
        return None if est.xytheta is None else np.asarray(est.xytheta, np.float64)

    return Localizer(one, variance=lambda k, c: np.full(3, np.inf))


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


class NetworkOdometry:
    """The VO network on one live pair at a time: `step(k, a, b)` -> (T_{b, a} [3], the bound's calibrated variance
    [3] or None, the fusion's noise [3] or None) for vertices a (the keyframe before) and b whose images `images`
    holds. The bound's variance is the head's times its validation calibration `scale`; the fusion's (eval.follow_fusion
    "variance": `rmse_var` without a head) the head's own, as vo_steps_and_variance gives a whole run's."""

    def __init__(self, model, params, images: ImageCache, symmetric: bool, scale, rmse_var=None, fusion_noise=False):
        self.model, self.params, self.images, self.symmetric = model, params, images, symmetric
        self.scale = None if scale is None else np.asarray(scale, np.float64)
        self.rmse_var, self.fusion_noise = rmse_var, fusion_noise

    @property
    def has_variance(self) -> bool:
        """Whether each step comes with a calibrated variance (the bound through the fusion needs one)."""
        return bool(self.model.variance_head)

    def pair(self, a, b) -> np.ndarray:
        rows = np.zeros(1, dtype=sampling.PAIR_DTYPE)
        (rows["src_run"], rows["src_pose"]), (rows["tgt_run"], rows["tgt_pose"]) = a, b
        return load_batch(self.images, rows, [0])["images"]

    def step(self, k: int, a, b) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        images = self.pair(a, b)
        if not self.model.variance_head:
            pose = inference.predict(self.model, self.params, images, symmetric=self.symmetric)[0]
            return np.asarray(pose, np.float64), None, (self.rmse_var if self.fusion_noise else None)
        pose, var = inference.predict_with_variance(self.model, self.params, images, symmetric=self.symmetric)
        var = np.asarray(var[0], np.float64)
        bound = None if self.scale is None else var * self.scale**2
        return np.asarray(pose[0], np.float64), bound, (var if self.fusion_noise else None)
