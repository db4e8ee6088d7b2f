"""The localization sources of path following behind one small interface: `Localizer` (the callables the loop asks),
and a `Source` per kind (the network, the classical baseline, the refinement) that gives one followed pair its VO
steps, its Localizer, its fusion rule and follow.json's account of them.

Loads networks and images through the data pipeline; writes nothing.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Callable

import numpy as np

from ... import geometry
from ...config import Config
from ...data import sampling, workdirs
from ...data.pipeline import ImageCache, Pipeline, load_batch
from ...errors import ConfigError
from ...nets import inference
from .. import baseline
from . import refined
from .fusion import Covariance, Fusion, make_fusion, val_rmse
from .teach import Route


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


# ----------------------------------------------------------------------------------------- one followed pair's source


@dataclass
class RefineCache:
    """What the pairs of one command share (follow --all): the decoded images (ImageCache.shared, image size ->
    cache), and with --refine the loaded refinement, its calibrations on the validation tables and each live run's
    refined VO steps: each is made once and reused by every pair that follows with it."""

    images: dict = field(default_factory=dict)
    stage: refined.Stage | None = None
    loc_calibration: dict | None = None
    vo_calibration: dict | None = None
    vo: dict[int, dict] = field(default_factory=dict)  # live run -> refine_vo's record, with its "drift"


def refine_stage(cache: RefineCache, refine, graph, loc_cfg, images: ImageCache) -> refined.Stage:
    """The refinement of workdir `refine` on `graph`'s dataset at loc_cfg's image size (decoding into `images`),
    loaded once into `cache` and reused by every pair that follows with it: its compiled programs, decoded images and
    taught points carry over from one pair to the next instead of being made again. Another refinement (or data, or
    image size) is loaded afresh, and what was calibrated or refined with the one before is dropped."""
    stage = cache.stage
    same = stage is not None and (
        stage.workdir == str(Path(refine).resolve())
        and stage.data.graph.root == graph.root
        and stage.data.images is images
    )
    if not same:
        stage = cache.stage = refined.load_stage(refine, graph, loc_cfg, images)
        cache.loc_calibration = cache.vo_calibration = None
        cache.vo = {}
    return stage


@dataclass
class Leg:
    """One followed (teach, repeat) pair and what its source runs with: the graph, both networks' configs and
    workdirs (loc: None for the classical localizer), the loaded VO network, the command's RefineCache and the
    variance heads' calibrations already known ({"loc": [3], "vo": [3]}; what is computed here is added)."""

    graph: object
    teach_run: int
    repeat_run: int
    vo_cfg: Config
    loc_cfg: Config | None
    vo_workdir: Path
    loc_workdir: Path | None
    vo_net: tuple
    cache: RefineCache
    scales: dict

    @property
    def cfg(self) -> Config:
        """The follow window, weights and gates, and the data: the localization network's config, else VO's."""
        return self.loc_cfg or self.vo_cfg

    def images(self, cfg: Config) -> ImageCache:
        return ImageCache.shared(self.cache.images, self.graph, cfg)

    @cached_property
    def route(self) -> Route:
        return Route.of(self.graph, self.teach_run, self.cfg.eval.follow_window, self.cfg.eval)

    @cached_property
    def vo_table(self) -> np.ndarray:
        """The live run's consecutive VO pairs, in order."""
        table = sampling.vo_pairs(self.graph, [self.repeat_run])
        live = self.graph.poses(self.repeat_run)
        if len(table) != len(live) - 1 or np.any(table["src_pose"] != live[:-1]):
            raise ConfigError(f"run {self.repeat_run}: its VO pairs are not consecutive keyframes in order")
        return table


@dataclass
class Odometry:
    """A live run's VO: steps [n-1, 3] T_{k, k-1}; variance [n-1, 3] each step's calibrated error variance for the
    bound (None: unknown); q [n-1, 3] the VO network's predicted variances (eval.follow_fusion "variance"; None);
    covariance [n-1, 3, 3] the refined steps' (follow --refine; None)."""

    steps: np.ndarray
    variance: np.ndarray | None
    q: np.ndarray | None = None
    covariance: np.ndarray | None = None


class Source:
    """A localization source for one pair: `odometry()` the live run's VO, `localizer(stack)` its Localizer (any
    pipeline it opens entered on `stack`), `fusion(odometry, localizer)` the rule fusing them, `records()`
    follow.json's account ("integrity" sigma fields and, for the refinement, "refine"). This base runs the VO
    network and fuses by the config's rule (make_fusion)."""

    name = "network"

    def __init__(self, leg: Leg):
        self.leg = leg
        self.sigma: dict = {}

    @property
    def by_variance(self) -> bool:
        """eval.follow_fusion "variance": fused by the networks' predicted variances."""
        return self.leg.cfg.eval.follow_fusion == "variance"

    def odometry(self) -> Odometry:
        """Every VO step of the live run in one batched pass (it does not depend on the teach keyframes chosen),
        with the VO head's variances calibrated on its validation table for the model-based bound."""
        leg = self.leg
        model, params, _ = leg.vo_net
        with Pipeline(leg.graph, leg.vo_cfg, cache=leg.images(leg.vo_cfg)) as pipe:
            steps, q = self._vo(pipe, self.by_variance or model.variance_head)
            if model.variance_head and "vo" not in leg.scales:
                val = sampling.task_tables(leg.graph, leg.vo_cfg)[1]
                sym, rows = leg.vo_cfg.eval.symmetric, leg.vo_cfg.train.max_eval_samples
                leg.scales["vo"] = variance_scale(model, params, pipe, val, sym, rows)
        var = q * np.asarray(leg.scales["vo"], np.float64) ** 2 if model.variance_head else None
        return Odometry(steps, var, q)

    def _vo(self, pipe: Pipeline, with_variance: bool):
        model, params, _ = self.leg.vo_net
        return vo_steps_and_variance(
            model, params, pipe, self.leg.vo_table, self.leg.vo_workdir, self.leg.vo_cfg.eval.symmetric, with_variance
        )

    def localizer(self, stack) -> Localizer:
        raise NotImplementedError

    def fusion(self, odometry: Odometry, localize: Localizer) -> Fusion:
        leg = self.leg
        return make_fusion(
            leg.cfg.eval,
            leg.vo_workdir,
            leg.loc_workdir,
            odometry.steps,
            odometry.q if self.by_variance else None,
            localize.variance,
        )

    def records(self) -> dict:
        """follow.json's additions: {"integrity": the sigma it claims, ...}."""
        sigma = dict(self.sigma)
        if "vo" in self.leg.scales:
            sigma["vo_variance_scale"] = dict(zip(("x", "y", "theta"), np.asarray(self.leg.scales["vo"]).tolist()))
        return {"integrity": sigma}


class NetworkSource(Source):
    """The localization network of leg.loc_workdir, its sigma from its variance head (calibrated) or its validation
    RMSE (with_sigma)."""

    def __init__(self, leg: Leg):
        super().__init__(leg)
        self.net = inference.load(leg.loc_workdir)
        if self.by_variance and not self.net[0].variance_head:
            raise ConfigError(
                f'eval.follow_fusion = "variance" needs a localization network trained with '
                f"model.variance_head = true ({leg.loc_workdir})"
            )

    def _pipeline(self, stack) -> Pipeline:
        leg = self.leg
        return stack.enter_context(Pipeline(leg.graph, leg.loc_cfg, cache=leg.images(leg.loc_cfg)))

    def _network(self, pipe: Pipeline, variance: bool) -> Localizer:
        leg, (model, params, _) = self.leg, self.net
        return network_localizer(
            leg.graph, model, params, pipe, leg.teach_run, leg.repeat_run, leg.loc_cfg.eval.symmetric, variance
        )

    def localizer(self, stack) -> Localizer:
        leg, pipe = self.leg, self._pipeline(stack)
        localize = self._network(pipe, self.net[0].variance_head)
        localize, self.sigma = with_sigma(
            localize, leg.graph, leg.loc_cfg, self.net, pipe, leg.loc_workdir, leg.scales.get("loc")
        )
        return localize


class BaselineSource(Source):
    """The classical stereo-feature localizer (evaluation.baseline, `features` sift|orb, the rig calibration from
    dataset.json or the named preset): it claims no error bound, so it is never tracking."""

    def __init__(self, leg: Leg, features: str, calibration=None):
        super().__init__(leg)
        self.features = features
        self.name = f"baseline ({features})"
        self.calib = baseline.load_calibration(leg.graph.root, calibration)
        if self.by_variance:
            raise ConfigError(
                'eval.follow_fusion = "variance" needs a localization network trained with '
                "model.variance_head = true (the classical localizer has none)"
            )

    def localizer(self, stack) -> Localizer:
        leg = self.leg
        self.sigma = {"sigma_source": "none: the classical localizer claims no error bound (never tracking)"}
        return Localizer(
            baseline.make_localizer(
                leg.graph, self.calib, leg.teach_run, leg.repeat_run, baseline.BaselineParams(features=self.features)
            ),
            variance=lambda k, c: np.full(3, np.inf),
        )


class RefinedSource(NetworkSource):
    """The network's localization of the chosen teach keyframe (and of its neighbours, for the protection level)
    and every VO step refined by the refinement of workdir `refine` (refined.py), fused by `Covariance` on the
    refinement's covariance calibrated on the validation tables (refined.calibrate; its sigma is what the
    protection level claims); a localization is the chosen keyframe's refinement combined with its neighbours' that
    agree with it (refined.combine); a refined pair that failed or has too few valid points
    (refined.accepted) is no localization. eval.follow_fusion is not used."""

    def __init__(self, leg: Leg, refine):
        self.stage = refine_stage(leg.cache, refine, leg.graph, leg.loc_cfg, leg.images(leg.loc_cfg))
        super().__init__(leg)

    @property
    def by_variance(self) -> bool:
        return False

    def odometry(self) -> Odometry:
        leg, cache = self.leg, self.leg.cache
        model, params, _ = leg.vo_net
        with Pipeline(leg.graph, leg.vo_cfg, cache=leg.images(leg.vo_cfg)) as pipe:
            steps, q = self._vo(pipe, model.variance_head)
            if cache.vo_calibration is None:
                cache.vo_calibration = refined.calibrate(self.stage, leg.graph, leg.vo_cfg, model, params, pipe)
        if leg.repeat_run not in cache.vo:
            vo = refined.refine_vo(self.stage, leg.vo_table, steps, cache.vo_calibration)
            vo["drift"] = refined.drift(
                leg.vo_table,
                {"network": steps, "refined": vo["steps"]},
                leg.repeat_run,
                leg.graph.run_name(leg.repeat_run),
            )
            cache.vo[leg.repeat_run] = vo
        self.vo = cache.vo[leg.repeat_run]
        return Odometry(
            self.vo["steps"], np.diagonal(self.vo["covariance"], axis1=1, axis2=2), q, self.vo["covariance"]
        )

    def localizer(self, stack) -> Localizer:
        leg, cache, (model, params, _) = self.leg, self.leg.cache, self.net
        pipe = self._pipeline(stack)
        first = self._network(pipe, False)
        if cache.loc_calibration is None:
            window, gates = leg.cfg.eval.follow_window, leg.cfg.eval
            cache.loc_calibration = refined.calibrate(
                self.stage,
                leg.graph,
                leg.loc_cfg,
                model,
                params,
                pipe,
                route_of=lambda run: Route.of(leg.graph, run, window, gates),
            )
        cal, route = cache.loc_calibration, leg.route
        self.pairs = refined.RefinedPairs(
            self.stage,
            first.search,
            leg.graph,
            leg.teach_run,
            leg.repeat_run,
            route.neighbours,
            route.T_0_teach,
            cal,
            with_neighbours=True,
        )
        self.sigma = {
            "sigma_source": "the covariance of the refinement combined with its agreeing neighbours', "
            "times its RMS error / sigma on the validation table (the same combination)",
            "variance_scale": dict(zip(("x", "y", "theta"), cal["scale"])),
        }
        return Localizer(self.pairs.one, self.pairs.many, self.pairs.variance, np.asarray(cal["scale"]))

    def fusion(self, odometry: Odometry, localize: Localizer) -> Fusion:
        return Covariance(odometry.covariance, self.pairs.covariance)

    def records(self) -> dict:
        cache = self.leg.cache
        return {
            **super().records(),
            "refine": {
                "workdir": self.stage.workdir,
                "calibration": {"loc": cache.loc_calibration, "vo": cache.vo_calibration},
                "min_points": refined.MIN_POINTS,
                "localizations_refined": self.pairs.refined,
                "localizations_rejected": self.pairs.rejected,
                "vo_steps_accepted": int(self.vo["accepted"].sum()),
                "vo_steps_retried": self.vo["retried"],
                "vo_drift": self.vo["drift"],
            },
        }
