"""A dataset's refinement inputs at the model's size: decoded images and taught (stereo) points per keyframe, cached,
and the fixed-shape batch of a pair table's rows (live = source left image, taught = target left image and its
points). No model and no files written here.
"""

from __future__ import annotations

import numpy as np

from ...data import depth, sampling
from ...data.pipeline import ImageCache
from .geometry import Camera


def depth_params(rc) -> depth.DepthParams:
    return depth.DepthParams(num_disparities=rc.num_disparities, grid_rows=rc.grid_rows, grid_cols=rc.grid_cols)


class RefineData:
    """Decoded images and taught points of one dataset at the model's size (both cached per keyframe; `images`: an
    ImageCache shared with the command's other consumers, ImageCache.shared)."""

    def __init__(self, graph, calib, cfg, cache_mb: int | None = None, images: ImageCache | None = None):
        w, h = cfg.data.image_width, cfg.data.image_height
        self.graph = graph
        self.images = (
            images.check_size(w, h, "RefineData")
            if images is not None
            else ImageCache(graph, w, h, (cache_mb if cache_mb is not None else cfg.pipeline.cache_mb) << 20)
        )
        self.K = depth.scaled_intrinsics(calib, w, h)
        self.cam = Camera.from_intrinsics(self.K)
        self.points = depth.PointCache(self.images, self.K, depth_params(cfg.refine))

    def batch(self, table: np.ndarray, idx: np.ndarray, init: np.ndarray, mask: np.ndarray | None = None) -> dict:
        """The rows idx of table with initial poses init [B, 3] (T_tgt_src)."""
        rows = table[np.asarray(idx)]
        src, tgt = sampling.vertices(rows)
        pts = [self.points.get(v) for v in tgt.tolist()]
        return {
            "live": np.stack([self.images.get(v, "left") for v in src.tolist()]),
            "taught": np.stack([self.images.get(v, "left") for v in tgt.tolist()]),
            "points": np.stack([p.xyz_v for p in pts]),
            "valid": np.stack([p.valid for p in pts]),
            "uv": np.stack([p.uv for p in pts]),
            "labels": sampling.labels(rows),
            "init": np.asarray(init, np.float32),
            "mask": np.ones(len(rows), bool) if mask is None else np.asarray(mask, bool),
        }
