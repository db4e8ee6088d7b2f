"""The localization sources of path following behind one small interface: a `Source` per kind (the network, the
classical baseline, the refinement) gives a follower its VO (a recorded run's in batches, or live pair by pair),
its Localizer, its fusion rule and follow.json's account of them; a `Leg` is what they run with.

Loads networks through nets.inference and images through the data pipeline; writes nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Callable

import numpy as np

from ...config import Config
from ...data import sampling
from ...data.pipeline import ImageCache, Pipeline
from ...errors import ConfigError
from ...nets import inference
from .. import baseline
from . import refined
from .fusion import Covariance, Fusion, make_fusion, val_rmse
from .localizers import (
    Localizer,
    NetworkOdometry,
    baseline_localizer,
    network_localizer,
    variance_scale,
    vo_steps_and_variance,
    with_sigma,
)
from .teach import Route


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
    image size) is loaded afresh, and what was calibrated or refined with the one before is dropped (what the cache
    held before any stage, a teach map's calibrations, is kept)."""
    stage = cache.stage
    same = stage is not None and (
        stage.workdir == str(Path(refine).resolve())
        and stage.data.graph.root == graph.root
        and stage.data.images is images
    )
    if not same:
        if stage is not None:
            cache.loc_calibration = cache.vo_calibration = None
            cache.vo = {}
        stage = cache.stage = refined.load_stage(refine, graph, loc_cfg, images)
    return stage


@dataclass
class Leg:
    """What a source runs with: the graph and its teach run, the live run (repeat_run: a recorded one of the same
    graph; None for a live follower, whose frames `live_vertex(k)` names), both networks' configs and workdirs (loc:
    None for the classical localizer), the loaded VO network, the command's RefineCache and the variance heads'
    calibrations already known ({"loc": [3], "vo": [3]}; what is computed here is added)."""

    graph: object
    teach_run: int
    repeat_run: int | None
    vo_cfg: Config
    loc_cfg: Config | None
    vo_workdir: Path
    loc_workdir: Path | None
    vo_net: tuple
    cache: RefineCache
    scales: dict
    live_vertex: Callable[[int], tuple[int, int]] | None = None
    stereo: baseline.FrameCache | None = None  # the classical localizer's frames (default: read from graph.root)

    def __post_init__(self):
        if self.live_vertex is None:
            live = self.graph.poses(self.repeat_run)
            self.live_vertex = lambda k: (self.repeat_run, live[k])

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
        """The recorded live run's consecutive VO pairs, in order."""
        table = sampling.vo_pairs(self.graph, [self.repeat_run])
        live = self.graph.poses(self.repeat_run)
        if len(table) != len(live) - 1 or np.any(table["src_pose"] != live[:-1]):
            raise ConfigError(f"run {self.repeat_run}: its VO pairs are not consecutive keyframes in order")
        return table


@dataclass
class Odometry:
    """A recorded live run's VO: steps [n-1, 3] T_{k, k-1}; variance [n-1, 3] each step's calibrated error variance
    for the bound (None: unknown); q [n-1, 3] the VO network's predicted variances (None); covariance [n-1, 3, 3]
    the refined steps' (follow --refine; None)."""

    steps: np.ndarray
    variance: np.ndarray | None
    q: np.ndarray | None = None
    covariance: np.ndarray | None = None

    def __post_init__(self):
        as64 = lambda a: None if a is None else np.asarray(a, np.float64)  # noqa: E731
        self._steps, self._var = as64(self.steps).reshape(-1, 3), as64(self.variance)
        self._noise = as64(self.covariance) if self.covariance is not None else as64(self.q)

    @property
    def has_variance(self) -> bool:
        return self._var is not None

    def step(self, k: int, a=None, b=None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Live keyframe k's (T_{k, k-1}, the bound's variance, the fusion's noise: the covariance, else q) as a
        live odometry answers."""
        var = None if self._var is None else self._var[k - 1]
        return self._steps[k - 1], var, None if self._noise is None else self._noise[k - 1]


class Source:
    """A localization source: `odometry()` a recorded live run's VO (in batches), `live_odometry()` one that
    answers pair by pair (a Follower's), `localizer(stack)` its Localizer (any pipeline it opens entered on
    `stack`), `fusion(step_m, localizer)` the rule fusing them, `records()` follow.json's account ("integrity"
    sigma fields and, for the refinement, "refine"). This base runs the VO network and fuses by the config's rule
    (make_fusion; step_m: Kalman's step length)."""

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
            self._vo_scale(pipe)
        var = q * np.asarray(leg.scales["vo"], np.float64) ** 2 if model.variance_head else None
        return Odometry(steps, var, q)

    def _vo_scale(self, pipe: Pipeline) -> None:
        """The VO head's calibration on its validation table (variance_scale), once."""
        leg = self.leg
        model, params, _ = leg.vo_net
        if model.variance_head and "vo" not in leg.scales:
            val = sampling.task_tables(leg.graph, leg.vo_cfg)[1]
            sym, rows = leg.vo_cfg.eval.symmetric, leg.vo_cfg.train.max_eval_samples
            leg.scales["vo"] = variance_scale(model, params, pipe, val, sym, rows)

    def _vo(self, pipe: Pipeline, with_variance: bool):
        model, params, _ = self.leg.vo_net
        return vo_steps_and_variance(
            model, params, pipe, self.leg.vo_table, self.leg.vo_workdir, self.leg.vo_cfg.eval.symmetric, with_variance
        )

    def live_odometry(self) -> NetworkOdometry:
        """The VO network pair by pair on leg.images (a Follower's live frames), its head calibrated as odometry's."""
        leg = self.leg
        model, params, _ = leg.vo_net
        with Pipeline(leg.graph, leg.vo_cfg, cache=leg.images(leg.vo_cfg)) as pipe:
            self._vo_scale(pipe)
        why = 'and the VO network has no variance head; eval.follow_fusion = "variance" needs one of them'
        rmse_var = val_rmse(leg.vo_workdir, why) ** 2 if self.by_variance and not model.variance_head else None
        images = leg.images(leg.vo_cfg)
        scale = leg.scales.get("vo")
        return NetworkOdometry(model, params, images, leg.vo_cfg.eval.symmetric, scale, rmse_var, self.by_variance)

    def localizer(self, stack) -> Localizer:
        raise NotImplementedError

    def fusion(self, step_m: float, localize: Localizer) -> Fusion:
        """The config's rule (a Variance or Covariance rule takes each VO step's noise with the step)."""
        leg = self.leg
        return make_fusion(leg.cfg.eval, leg.vo_workdir, leg.loc_workdir, step_m, None, localize.variance)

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
            leg.graph,
            model,
            params,
            pipe,
            leg.teach_run,
            leg.repeat_run,
            leg.loc_cfg.eval.symmetric,
            variance,
            leg.live_vertex,
        )

    def localizer(self, stack) -> Localizer:
        leg, pipe = self.leg, self._pipeline(stack)
        localize = self._network(pipe, self.net[0].variance_head)
        localize, self.sigma = with_sigma(
            localize, leg.graph, leg.loc_cfg, self.net, pipe, leg.loc_workdir, leg.scales.get("loc")
        )
        if "variance_scale" in self.sigma:
            leg.scales["loc"] = np.asarray(localize.variance_scale, np.float64)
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
        params = baseline.BaselineParams(features=self.features)
        frames = leg.stereo if leg.stereo is not None else baseline.FrameCache(leg.graph.root, self.calib, params)
        return baseline_localizer(frames, leg.teach_run, leg.graph.poses(leg.teach_run), leg.live_vertex, params)


class RefinedSource(NetworkSource):
    """The network's localization of the chosen teach keyframe (and of its neighbours, for the protection level)
    and every VO step refined by the refinement of workdir `refine` (refined.py), fused by `Covariance` on the
    refinement's covariance calibrated on the validation tables (refined.calibrate; its sigma is what the
    protection level claims); a localization is the chosen keyframe's refinement combined with its neighbours' that
    agree with it (refined.combine); a refined pair that failed or has too few valid points (refined.accepted) is
    no localization. eval.follow_fusion is not used."""

    def __init__(self, leg: Leg, refine):
        self.stage = refine_stage(leg.cache, refine, leg.graph, leg.loc_cfg, leg.images(leg.loc_cfg))
        super().__init__(leg)

    @property
    def by_variance(self) -> bool:
        return False

    def _vo_calibration(self, pipe: Pipeline) -> dict:
        leg, cache = self.leg, self.leg.cache
        model, params, _ = leg.vo_net
        if cache.vo_calibration is None:
            cache.vo_calibration = refined.calibrate(self.stage, leg.graph, leg.vo_cfg, model, params, pipe)
        return cache.vo_calibration

    def odometry(self) -> Odometry:
        leg, cache = self.leg, self.leg.cache
        model, params, _ = leg.vo_net
        with Pipeline(leg.graph, leg.vo_cfg, cache=leg.images(leg.vo_cfg)) as pipe:
            steps, q = self._vo(pipe, model.variance_head)
            cal = self._vo_calibration(pipe)
        if leg.repeat_run not in cache.vo:
            vo = refined.refine_vo(self.stage, leg.vo_table, steps, cal)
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

    def live_odometry(self) -> "RefinedOdometry":
        leg = self.leg
        model, params, _ = leg.vo_net
        with Pipeline(leg.graph, leg.vo_cfg, cache=leg.images(leg.vo_cfg)) as pipe:
            cal = self._vo_calibration(pipe)
        network = NetworkOdometry(model, params, leg.images(leg.vo_cfg), leg.vo_cfg.eval.symmetric, None)
        return RefinedOdometry(network, self.stage, cal)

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
            live_vertex=leg.live_vertex,
        )
        self.sigma = {
            "sigma_source": "the covariance of the refinement combined with its agreeing neighbours', "
            "times its RMS error / sigma on the validation table (the same combination)",
            "variance_scale": dict(zip(("x", "y", "theta"), cal["scale"])),
        }
        return Localizer(self.pairs.one, self.pairs.many, self.pairs.variance, np.asarray(cal["scale"]))

    def fusion(self, step_m: float, localize: Localizer) -> Fusion:
        return Covariance(None, self.pairs.covariance)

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


class RefinedOdometry:
    """The VO network's step of each live pair refined (refined.refine_vo, its retries included) with its calibrated
    covariance `cal`: step(k, a, b) -> (T_{b, a}, its variance, its covariance)."""

    def __init__(self, network: NetworkOdometry, stage: refined.Stage, cal: dict):
        self.network, self.stage, self.cal = network, stage, cal
        self.accepted = self.retried = 0

    has_variance = True

    def step(self, k: int, a, b) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pose, _, _ = self.network.step(k, a, b)
        rows = np.zeros(1, dtype=sampling.PAIR_DTYPE)
        (rows["src_run"], rows["src_pose"]), (rows["tgt_run"], rows["tgt_pose"]) = a, b
        out = refined.refine_vo(self.stage, rows, pose[None], self.cal, live=True)
        self.accepted += int(out["accepted"][0])
        self.retried += out["retried"]
        cov = np.asarray(out["covariance"][0], np.float64)
        return np.asarray(out["steps"][0], np.float64), np.diagonal(cov).copy(), cov


def make_source(leg: Leg, localizer: str, features: str, calibration, refine) -> Source:
    """The pair's source: the classical baseline, the localization network, or the network refined by `refine`."""
    if localizer == "baseline":
        return BaselineSource(leg, features, calibration)
    return NetworkSource(leg) if refine is None else RefinedSource(leg, refine)
