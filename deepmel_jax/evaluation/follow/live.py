"""What a live follower runs with: its frames filed in the image caches (run LIVE_RUN: LiveImages for the networks,
LiveStereo for the classical localizer) and `open_live`, the Leg and Source of a teach map and workdirs.

Loads the workdirs' configs and the VO network; writes nothing.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from ...config import EvalConfig, apply_overrides
from ...data import workdirs
from ...data.pipeline import ImageCache
from ...errors import ConfigError
from ...nets import inference
from .. import baseline
from .loop import check_settings
from .sources import Leg, RefineCache, Source, make_source

LIVE_RUN = -1  # the run id a Follower files its live frames under, in its image caches


class LiveImages(ImageCache):
    """An ImageCache that also holds a Follower's live frames (vertices of run LIVE_RUN), resized to its size as
    ImageCache decodes a file (INTER_AREA), the teach run's images decoded from their files as usual."""

    def __init__(self, graph, width: int, height: int, budget_bytes: int):
        super().__init__(graph, width, height, budget_bytes)
        self.live: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    def put(self, v, left: np.ndarray, right: np.ndarray) -> None:
        self.live[(int(v[0]), int(v[1]))] = tuple(self._fit(img) for img in (left, right))

    def _fit(self, img: np.ndarray) -> np.ndarray:
        if img.shape[0] != self.height or img.shape[1] != self.width:
            img = cv2.resize(img, (self.width, self.height), interpolation=cv2.INTER_AREA)
        img = np.ascontiguousarray(img)
        img.setflags(write=False)
        return img

    def drop(self, v) -> None:
        self.live.pop((int(v[0]), int(v[1])), None)

    def get(self, v, side: str) -> np.ndarray:
        frame = self.live.get((int(v[0]), int(v[1])))
        return super().get(v, side) if frame is None else frame[0 if side == "left" else 1]


class LiveStereo(baseline.FrameCache):
    """The classical localizer's stereo frames: the teach run's from their files, a Follower's live frames from the
    images it was handed (grey, at the calibration's size)."""

    def __init__(self, root, calib: baseline.Calibration, params: baseline.BaselineParams):
        super().__init__(root, calib, params)
        self.live: dict[tuple[int, int], baseline.StereoFrame] = {}

    def put(self, v, left: np.ndarray, right: np.ndarray) -> None:
        gray = [cv2.cvtColor(np.asarray(img), cv2.COLOR_RGB2GRAY) for img in (left, right)]
        if gray[0].shape != (self.calib.height, self.calib.width):
            raise ConfigError(
                f"a {gray[0].shape[1]}x{gray[0].shape[0]} live frame for the classical localizer, whose calibration "
                f"({self.calib.source}) is for {self.calib.width}x{self.calib.height}; pass frames at that size"
            )
        self.live[(int(v[0]), int(v[1]))] = baseline.stereo_frame(*gray, self.calib, self.params, self.detector)

    def drop(self, v) -> None:
        self.live.pop((int(v[0]), int(v[1])), None)

    def get(self, v):
        frame = self.live.get((int(v[0]), int(v[1])))
        return super().get(v) if frame is None else frame


def open_live(
    map,
    vo,
    loc,
    refine=None,
    config: Sequence[str] | EvalConfig | None = None,
    features: str = "sift",
    live_vertex: Callable[[int], tuple[int, int]] | None = None,
) -> tuple[Leg, Source]:
    """(Leg, Source) of teach map `map` with the VO network of workdir `vo`, the localization network of workdir
    `loc` or loc = "baseline" (the classical localizer, `features` sift|orb), the refinement of workdir `refine`,
    and eval.* settings `config` over the workdirs' (overrides, or an EvalConfig); the caches hold live frames
    (LiveImages, LiveStereo) named by live_vertex(k). What the map already holds (calibrations, taught points, the
    route) is used as it is."""
    kind = "baseline" if isinstance(loc, str) and loc == "baseline" else "network"
    map.check_workdirs(vo, loc, refine)
    vo_cfg = workdirs.read_config(vo)
    workdirs.check_task(vo_cfg, vo, "vo", "vo")
    loc_cfg = workdirs.read_config(loc) if kind == "network" else None
    if loc_cfg is not None:
        workdirs.check_task(loc_cfg, loc, "loc", "loc")
    for cfg in (vo_cfg, loc_cfg):
        if cfg is None:
            continue
        if isinstance(config, EvalConfig):
            cfg.eval = config
        else:
            apply_overrides(cfg, list(config or ()))
        map.check(cfg)
    check_settings((loc_cfg or vo_cfg).eval)
    cache = RefineCache()
    for cfg in (vo_cfg, loc_cfg):
        size = None if cfg is None else (cfg.data.image_width, cfg.data.image_height)
        if size is not None and size not in cache.images:
            cache.images[size] = LiveImages(map.graph, *size, cfg.pipeline.cache_mb << 20)
    if map.refine_calibration is not None:
        cache.loc_calibration, cache.vo_calibration = map.refine_calibration["loc"], map.refine_calibration["vo"]
    leg = Leg(
        map.graph,
        map.teach_run,
        None,
        vo_cfg,
        loc_cfg,
        Path(vo),
        Path(loc) if loc_cfg is not None else None,
        inference.load(vo),
        cache,
        dict(map.scales),
        live_vertex=live_vertex or (lambda k: (LIVE_RUN, k)),
    )
    if map.route is not None:
        leg.route = map.route_for(leg.cfg.eval)
    if kind == "baseline":
        params = baseline.BaselineParams(features=features)
        leg.stereo = LiveStereo(map.graph.root, baseline.load_calibration(map.graph.root), params)
    source = make_source(leg, kind, features, None, refine)
    stage = getattr(source, "stage", None)
    if stage is not None and map.points:
        stage.data.points.put_all(map.points)
    return leg, source
