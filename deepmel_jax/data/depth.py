"""Depth of a keyframe from its own stereo pair, as a fixed number of 3D points in its vehicle frame.

OpenCV SGBM with a left-right check, the rig's calibration scaled to the model's image size, one point per grid
cell (static shapes, a validity mask for cells without depth). No JAX and no networks here.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from .. import geometry
from ..errors import ConfigError
from .calibration import Calibration


@dataclass(frozen=True)
class DepthParams:
    """SGBM and point-selection settings, in pixels of the model's image size."""

    num_disparities: int = 32  # a multiple of 16
    block_size: int = 5
    lr_tolerance_px: float = 1.0  # left and right disparities must agree to this
    grid_rows: int = 16
    grid_cols: int = 16  # one point per cell: N = grid_rows * grid_cols
    min_depth_m: float = 0.5
    max_depth_m: float = 40.0
    border_px: int = 2  # no point this close to the image edge
    edge_radius_px: int = 2  # no point where the depth within this radius (or a hole) varies more than
    edge_rel_depth: float = 0.1  # this fraction

    def __post_init__(self):
        if self.num_disparities < 16 or self.num_disparities % 16:
            raise ConfigError(
                f"refine depth: num_disparities must be a positive multiple of 16, got {self.num_disparities}"
            )
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ConfigError(f"refine depth: block_size must be odd and >= 1, got {self.block_size}")
        if self.grid_rows < 1 or self.grid_cols < 1:
            raise ConfigError(
                f"refine depth: the point grid must be at least 1x1, got {self.grid_rows}x{self.grid_cols}"
            )

    @property
    def num_points(self) -> int:
        return self.grid_rows * self.grid_cols


def scaled_intrinsics(calib, width: int, height: int) -> Calibration:
    """The rig `calib` (fields width, height, f, cu, cv, baseline_m, T_s_v) as a Calibration for images resized to
    width x height (cv2.resize maps pixel centres: u_new = (u + 0.5) * s - 0.5)."""
    sx, sy = width / calib.width, height / calib.height
    if abs(sx - sy) > 1e-6:
        raise ConfigError(
            f"refine: images of {width}x{height} do not keep the aspect of the calibration's "
            f"{calib.width}x{calib.height}"
        )
    return Calibration(
        int(width),
        int(height),
        calib.f * sx,
        (calib.cu + 0.5) * sx - 0.5,
        (calib.cv + 0.5) * sy - 0.5,
        float(calib.baseline_m),
        np.asarray(calib.T_s_v, np.float64),
        f"{getattr(calib, 'source', 'the rig')}, scaled to {width}x{height}",
    )


def _gray(img: np.ndarray) -> np.ndarray:
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def disparity(left: np.ndarray, right: np.ndarray, params: DepthParams) -> np.ndarray:
    """Left-image disparity (px) float32 [H,W], NaN where SGBM finds none or the right-to-left match disagrees.

    Both images are padded on the left by num_disparities columns, so the leftmost columns get a search range too.
    """
    L, R = _gray(left), _gray(right)
    nd, bs = params.num_disparities, params.block_size
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=nd,
        blockSize=bs,
        P1=8 * bs * bs,
        P2=32 * bs * bs,
        disp12MaxDiff=-1,
        uniquenessRatio=5,
        speckleWindowSize=0,
        mode=cv2.STEREO_SGBM_MODE_SGBM,
    )

    def pad(x):
        return cv2.copyMakeBorder(x, 0, 0, nd, 0, cv2.BORDER_REPLICATE)

    d_l = sgbm.compute(pad(L), pad(R))[:, nd:].astype(np.float32) / 16.0
    # the right image's disparity: the same matcher on both images mirrored and exchanged
    d_r = sgbm.compute(pad(R[:, ::-1].copy()), pad(L[:, ::-1].copy()))[:, nd:][:, ::-1].astype(np.float32) / 16.0
    H, W = L.shape
    u = np.arange(W, dtype=np.float32)[None, :]
    ur = np.rint(u - d_l).astype(np.int64)
    inside = (d_l > 0) & (ur >= 0) & (ur < W)
    back = np.take_along_axis(d_r, np.clip(ur, 0, W - 1), axis=1)
    ok = inside & (back > 0) & (np.abs(back - d_l) <= params.lr_tolerance_px)
    return np.where(ok, d_l, np.nan).astype(np.float32)


def depth_map(left: np.ndarray, right: np.ndarray, K: Calibration, params: DepthParams) -> np.ndarray:
    """Depth along the optical axis (m) float32 [H,W] from the stereo pair; NaN where unknown or out of range."""
    if _gray(left).shape != (K.height, K.width) or _gray(right).shape != (K.height, K.width):
        raise ConfigError(f"refine depth: images of {_gray(left).shape[::-1]} for intrinsics at {K.width}x{K.height}")
    d = disparity(left, right, params)
    z = K.f * K.baseline_m / np.where(d > 0, d, np.nan)
    return np.where((z >= params.min_depth_m) & (z <= params.max_depth_m), z, np.nan).astype(np.float32)


@dataclass(frozen=True)
class KeyframePoints:
    """N points of one keyframe: xyz_v float32 [N,3] in its vehicle frame, uv float32 [N,2] in its left image
    (px at the model's size), valid bool [N] (False: the grid cell had no depth; its xyz and uv are zero)."""

    xyz_v: np.ndarray
    uv: np.ndarray
    valid: np.ndarray


def select_points(depth: np.ndarray, left: np.ndarray, K: Calibration, params: DepthParams) -> KeyframePoints:
    """The pixel of largest grey-gradient magnitude with a depth in each cell of a grid_rows x grid_cols grid,
    back-projected through K and T_s_v into the vehicle frame."""
    g = cv2.GaussianBlur(_gray(left).astype(np.float32), (0, 0), 1.0)
    score = np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1))
    H, W = depth.shape
    b = params.border_px
    ok = np.isfinite(depth)
    # no point on a depth edge, where the matcher's window straddles two surfaces
    k = np.ones((2 * params.edge_radius_px + 1,) * 2, np.uint8)
    hi = cv2.dilate(np.where(ok, depth, 0.0).astype(np.float32), k)
    lo = cv2.erode(np.where(ok, depth, 1e6).astype(np.float32), k)
    ok &= hi <= lo * (1.0 + params.edge_rel_depth)
    ok[:b], ok[H - b :], ok[:, :b], ok[:, W - b :] = False, False, False, False
    score = np.where(ok, score, -1.0)
    rows = np.linspace(0, H, params.grid_rows + 1).astype(int)
    cols = np.linspace(0, W, params.grid_cols + 1).astype(int)
    # every cell at once: each cell's pixels padded to the largest cell (padding scores below any real one), in
    # row-major order within the cell, so argmax picks what a loop over the cells would
    ri, rok = _cell_index(rows)
    ci, cok = _cell_index(cols)
    cells = np.where(rok[:, :, None, None] & cok[None, None], score[ri[:, :, None, None], ci[None, None]], -2.0)
    R, hm, C, wm = cells.shape
    flat = cells.transpose(0, 2, 1, 3).reshape(R, C, hm * wm)
    pick = flat.argmax(-1)
    best = np.take_along_axis(flat, pick[..., None], -1)[..., 0]
    r, c = np.divmod(pick, wm)
    v_ = np.take_along_axis(ri, r, 1)  # [R, C]: the row of each cell's pick
    u_ = ci[np.arange(C)[None, :], c]
    valid = (best >= 0).reshape(-1)
    uv = np.stack([u_, v_], -1).reshape(-1, 2).astype(np.float32)
    z = np.where(valid, depth[v_.reshape(-1), u_.reshape(-1)], 0.0).astype(np.float64)
    uv[~valid] = 0.0
    n = params.num_points
    p_s = np.stack([(uv[:, 0] - K.cu) * z / K.f, (uv[:, 1] - K.cv) * z / K.f, z, np.ones(n)], axis=1)
    xyz_v = (geometry.invert(K.T_s_v) @ p_s.T).T[:, :3]
    xyz_v[~valid] = 0.0
    return KeyframePoints(xyz_v.astype(np.float32), uv, valid)


def _cell_index(edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For cells [edges[i], edges[i + 1]): (their pixel indices [cells, largest], which are real) padded with the
    cell's first pixel."""
    size = np.diff(edges)
    m = max(int(size.max()), 1)
    off = np.arange(m)[None, :]
    ok = off < size[:, None]
    return np.where(ok, edges[:-1, None] + off, edges[:-1, None]).clip(0, max(edges[-1] - 1, 0)), ok


def keyframe_points(left: np.ndarray, right: np.ndarray, K: Calibration, params: DepthParams) -> KeyframePoints:
    """A keyframe's stereo pair (RGB or grey at K's size) -> its N points."""
    return select_points(depth_map(left, right, K, params), left, K, params)


class PointCache:
    """KeyframePoints per vertex, computed once from an ImageCache's decoded images (thread-safe, unbounded: a
    keyframe's points are a few kB)."""

    def __init__(self, images, K: Calibration, params: DepthParams):
        self.images = images
        self.K = K
        self.params = params
        self._items: dict[tuple[int, int], KeyframePoints] = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._items)

    def get(self, v) -> KeyframePoints:
        key = (int(v[0]), int(v[1]))
        with self._lock:
            hit = self._items.get(key)
        if hit is not None:
            return hit
        pts = keyframe_points(self.images.get(key, "left"), self.images.get(key, "right"), self.K, self.params)
        with self._lock:
            self._items[key] = pts
        return pts

    def put_all(self, items: dict) -> None:
        """Points already computed (vertex -> KeyframePoints), e.g. a saved teach map's."""
        with self._lock:
            self._items.update({(int(v[0]), int(v[1])): pts for v, pts in items.items()})

    def forget(self, v) -> None:
        """Drop vertex v's points (a live frame that will not be asked for again)."""
        with self._lock:
            self._items.pop((int(v[0]), int(v[1])), None)

    def prefetch(self, vertices, workers: int | None = None) -> None:
        """Compute the points of every vertex not cached yet, on `workers` threads (default: one per CPU; OpenCV
        releases the GIL while it decodes and matches)."""
        todo = list(dict.fromkeys((int(v[0]), int(v[1])) for v in vertices))
        with self._lock:
            todo = [v for v in todo if v not in self._items]
        workers = workers or os.cpu_count() or 1
        if workers == 1 or len(todo) < 2:
            for v in todo:
                self.get(v)
            return
        with ThreadPoolExecutor(workers) as pool:
            list(pool.map(self.get, todo))
