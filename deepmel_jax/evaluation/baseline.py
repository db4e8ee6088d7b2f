"""The hand-engineered baseline: classical VT&R localization (sparse stereo features, PnP + RANSAC) on evaluate's cells.

Writes rmse.json/.md/.csv and predictions.npz in evaluate's formats plus per-cell success rates. It never uses a
network or JAX, and never invents a pose: a pair the geometry cannot solve is a counted "no estimate".
"""

from __future__ import annotations

import collections
import multiprocessing
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from .. import geometry
from ..config import load_config
from ..data import sampling, workdirs
from ..data.calibration import CALIBRATIONS, Calibration, calibration_from_meta, load_calibration  # noqa: F401
from ..data.posegraph import image_path
from ..errors import ConfigError, DatasetError
from ..nets.metrics import dof_dict
from . import recall, tables, truth

FEATURES = ("sift", "orb")


# ----------------------------------------------------------------------------------------------- parameters


@dataclass(frozen=True)
class BaselineParams:
    """The pipeline's settings. Pixel tolerances are at the calibration's own resolution."""

    features: str = "sift"
    max_features: int = 2000
    sift_contrast: float = 0.02  # below OpenCV's 0.04: dusk and night frames have little contrast
    stereo_row_tol_px: float = 1.0  # rectified: a stereo match lies on the same row
    min_depth_m: float = 0.5  # disparity range of the rig: f * baseline / depth
    max_depth_m: float = 60.0
    stereo_ratio: float = 0.9  # ratio test among the candidates on the row (few, so it can be loose)
    match_ratio: float = 0.8  # Lowe's ratio test between the keyframes
    ransac_reproj_px: float = 1.5
    ransac_iterations: int = 1000
    ransac_confidence: float = 0.999
    min_inliers: int = 12
    seed: int = 0  # cv2's RNG is reseeded per pair: a result never depends on which worker solved it

    def __post_init__(self):
        if self.features not in FEATURES:
            raise ConfigError(f"--features {self.features!r}: choose one of {', '.join(FEATURES)}")
        if self.min_inliers < 4:
            raise ConfigError(f"min_inliers must be >= 4 (a PnP solve needs 4 points), got {self.min_inliers}")


# ----------------------------------------------------------------------------------------------- one keyframe


@dataclass(frozen=True, eq=False)
class StereoFrame:
    """A stereo keyframe's left-image features: uv [N,2] px, descriptors [N,D], xyz [N,3] in the left camera frame
    (NaN where the feature found no stereo partner)."""

    uv: np.ndarray
    desc: np.ndarray
    xyz: np.ndarray

    @property
    def nbytes(self) -> int:
        return self.uv.nbytes + self.desc.nbytes + self.xyz.nbytes


def make_detector(params: BaselineParams, width: int):
    if params.features == "sift":
        return cv2.SIFT_create(nfeatures=params.max_features, contrastThreshold=params.sift_contrast)
    patch = int(np.clip(width // 8, 15, 31))  # ORB's 31 px patch leaves little of a 128 px wide image
    return cv2.ORB_create(nfeatures=params.max_features, edgeThreshold=patch, patchSize=patch, fastThreshold=10)


def _detect(detector, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    kps, desc = detector.detectAndCompute(gray, None)
    uv = np.array([k.pt for k in kps], np.float64).reshape(-1, 2)
    if desc is None:
        desc = np.zeros(
            (0, detector.descriptorSize()), np.float32 if detector.descriptorType() == cv2.CV_32F else np.uint8
        )
    return uv, desc


def descriptor_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[Na, Nb] float32 distances: L2 for float descriptors (SIFT), Hamming for uint8 ones (ORB).

    The dot products go through cv2.gemm, which keeps to cv2.setNumThreads: numpy's OpenBLAS spins a thread per
    core, and on a shared machine a small product then waits far longer than it computes.
    """
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)), np.float32)
    if a.dtype == np.uint8:
        a, b = (np.unpackbits(x, axis=1).astype(np.float32) for x in (a, b))
        return a.sum(1)[:, None] + b.sum(1)[None, :] - 2.0 * cv2.gemm(a, b, 1.0, None, 0.0, flags=cv2.GEMM_2_T)
    a = np.ascontiguousarray(a, np.float32)
    b = np.ascontiguousarray(b, np.float32)
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * cv2.gemm(a, b, 1.0, None, 0.0, flags=cv2.GEMM_2_T)
    return np.sqrt(np.maximum(d2, 0.0))


def match_descriptors(
    a: np.ndarray, b: np.ndarray, ratio: float, allowed: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(ia, ib) of mutual nearest neighbours that pass the ratio test, among `allowed` [Na, Nb] pairs if given."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    D = descriptor_distances(a, b)
    if allowed is not None:
        D = np.where(allowed, D, np.inf)
    best = np.argmin(D, axis=1)
    rows = np.arange(len(a))
    d1 = D[rows, best]
    if D.shape[1] > 1:
        D2 = D.copy()
        D2[rows, best] = np.inf
        d2 = D2.min(axis=1)
    else:
        d2 = np.full(len(a), np.inf)
    mutual = np.argmin(D, axis=0)[best] == rows
    keep = np.isfinite(d1) & (d1 < ratio * d2) & mutual
    return rows[keep], best[keep]


def stereo_frame(
    left_gray: np.ndarray, right_gray: np.ndarray, calib: Calibration, params: BaselineParams, detector=None
) -> StereoFrame:
    """Detect in both images, match along rows within the rig's disparity range, triangulate in the left camera."""
    detector = detector or make_detector(params, calib.width)
    uv_l, d_l = _detect(detector, left_gray)
    uv_r, d_r = _detect(detector, right_gray)
    fb = calib.f * calib.baseline_m
    disp = uv_l[:, None, 0] - uv_r[None, :, 0]
    allowed = (
        (np.abs(uv_l[:, None, 1] - uv_r[None, :, 1]) <= params.stereo_row_tol_px)
        & (disp >= fb / params.max_depth_m)
        & (disp <= fb / params.min_depth_m)
    )
    il, ir = match_descriptors(d_l, d_r, params.stereo_ratio, allowed)
    xyz = np.full((len(uv_l), 3), np.nan)
    z = fb / (uv_l[il, 0] - uv_r[ir, 0])
    v = 0.5 * (uv_l[il, 1] + uv_r[ir, 1])
    xyz[il] = np.stack([(uv_l[il, 0] - calib.cu) * z / calib.f, (v - calib.cv) * z / calib.f, z], axis=1)
    return StereoFrame(uv=uv_l, desc=d_l, xyz=xyz)


def read_gray(path: Path, calib: Calibration) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise DatasetError(f"{path}: missing or not a readable image; restore it or regenerate the dataset")
    if img.shape != (calib.height, calib.width):
        raise DatasetError(
            f"{path}: {img.shape[1]}x{img.shape[0]} image, but the calibration ({calib.source}) is "
            f"for {calib.width}x{calib.height}; use the calibration of these images"
        )
    return img


class FrameCache:
    """StereoFrames of a dataset's vertices, computed on first use at the images' native resolution; LRU bounded
    by `budget_bytes`. One per process (cv2 detectors are not shared between processes)."""

    def __init__(self, root: Path | str, calib: Calibration, params: BaselineParams, budget_bytes: int = 512 << 20):
        self.root = Path(root)
        self.calib = calib
        self.params = params
        self.detector = make_detector(params, calib.width)
        self.budget_bytes = int(budget_bytes)
        self.nbytes = 0
        self._items: collections.OrderedDict[tuple[int, int], StereoFrame] = collections.OrderedDict()

    def __len__(self) -> int:
        return len(self._items)

    def get(self, v) -> StereoFrame:
        key = (int(v[0]), int(v[1]))
        frame = self._items.get(key)
        if frame is not None:
            self._items.move_to_end(key)
            return frame
        left, right = (read_gray(image_path(self.root, key, side), self.calib) for side in ("left", "right"))
        frame = stereo_frame(left, right, self.calib, self.params, self.detector)
        self._items[key] = frame
        self.nbytes += frame.nbytes
        while len(self._items) > 1 and self.nbytes > self.budget_bytes:
            _, old = self._items.popitem(last=False)
            self.nbytes -= old.nbytes
        return frame


# ----------------------------------------------------------------------------------------------- one pair


@dataclass(frozen=True)
class PairEstimate:
    """T_{target, source} in the vehicle frame as (x_m, y_m, theta_rad), or None with the reason it failed."""

    xytheta: np.ndarray | None
    matches: int
    inliers: int
    reason: str  # "ok", "too few matches", "too few inliers", "degenerate"


def estimate_pair(src: StereoFrame, tgt: StereoFrame, calib: Calibration, params: BaselineParams) -> PairEstimate:
    """The source keyframe's stereo points against the target's left image: PnP + RANSAC, then Levenberg-Marquardt
    on the inliers (re-selected once after refining), moved to the vehicle frame with the rig's T_s_v."""
    q = np.flatnonzero(np.isfinite(src.xyz[:, 0]))
    ia, ib = match_descriptors(src.desc[q], tgt.desc, params.match_ratio)
    n = len(ia)
    if n < params.min_inliers:
        return PairEstimate(None, n, 0, "too few matches")
    obj = np.ascontiguousarray(src.xyz[q[ia]], np.float64)
    img = np.ascontiguousarray(tgt.uv[ib], np.float64)
    K = calib.K
    cv2.setRNGSeed(params.seed)
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            obj,
            img,
            K,
            None,
            iterationsCount=params.ransac_iterations,
            reprojectionError=params.ransac_reproj_px,
            confidence=params.ransac_confidence,
            flags=cv2.SOLVEPNP_AP3P,
        )
    except cv2.error:
        return PairEstimate(None, n, 0, "degenerate")
    if not ok or inl is None or len(inl) < params.min_inliers:
        return PairEstimate(None, n, 0 if inl is None else len(inl), "too few inliers")
    inl = inl.ravel()
    try:
        for _ in range(2):  # refine on the inliers, re-select them with the refined pose, refine again
            rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
            proj = cv2.projectPoints(obj, rvec, tvec, K, None)[0].reshape(-1, 2)
            inl = np.flatnonzero(np.linalg.norm(proj - img, axis=1) < params.ransac_reproj_px)
            if len(inl) < params.min_inliers:
                return PairEstimate(None, n, len(inl), "too few inliers")
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
    except cv2.error:
        return PairEstimate(None, n, len(inl), "degenerate")
    # inliers on (nearly) one line leave a rotation about it unconstrained
    s = np.linalg.svd(obj[inl] - obj[inl].mean(0), compute_uv=False)
    if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))) or s[1] < 1e-2 * s[0]:
        return PairEstimate(None, n, len(inl), "degenerate")
    T_ct_cs = geometry.make_se3(cv2.Rodrigues(rvec)[0], np.ravel(tvec))
    T_vt_vs = geometry.invert(calib.T_s_v) @ T_ct_cs @ calib.T_s_v
    return PairEstimate(geometry.se3_to_xytheta(T_vt_vs), n, len(inl), "ok")


def make_localizer(
    graph, calib: Calibration, teach_run: int, repeat_run: int, params: BaselineParams | None = None
) -> Callable[[int, int], np.ndarray | None]:
    """A `localize(k, c)` for follow.follow_path: T_{(teach, c), (live, k)} as float64 [3] (x_m, y_m, theta_rad)
    for live index k into graph.poses(repeat_run) and teach index c into graph.poses(teach_run).

    Returns None where the baseline has no estimate (too few matches or inliers, or a degenerate solve): the
    caller must then keep its propagated pose, as VT&R dead-reckons on VO; it must not read None as zero.
    Features are computed once per keyframe and kept (LRU) for the localizer's lifetime.
    """
    params = params or BaselineParams()
    live = graph.poses(int(repeat_run))
    teach = graph.poses(int(teach_run))
    frames = FrameCache(graph.root, calib, params)

    def localize(k: int, c: int) -> np.ndarray | None:
        est = estimate_pair(frames.get((repeat_run, live[k])), frames.get((teach_run, teach[c])), calib, params)
        return None if est.xytheta is None else np.asarray(est.xytheta, np.float64)

    return localize


def localize_table(frames: FrameCache, table: np.ndarray) -> dict[str, np.ndarray]:
    """Baseline estimates for every row of a PAIR_DTYPE table: pred [N,3] (NaN where none), success [N],
    matches [N], inliers [N]."""
    n = len(table)
    out = {
        "pred": np.full((n, 3), np.nan),
        "success": np.zeros(n, bool),
        "matches": np.zeros(n, np.int32),
        "inliers": np.zeros(n, np.int32),
    }
    src, tgt = sampling.vertices(table)
    for i in range(n):
        est = estimate_pair(frames.get(src[i]), frames.get(tgt[i]), frames.calib, frames.params)
        out["matches"][i], out["inliers"][i] = est.matches, est.inliers
        if est.xytheta is not None:
            out["pred"][i] = est.xytheta
            out["success"][i] = True
    return out


# ----------------------------------------------------------------------------------------------- workers

_WORKER: dict = {}
_ONE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}


def _init_worker(root: str, calib: Calibration, params: BaselineParams, budget_bytes: int) -> None:
    cv2.setNumThreads(1)  # one process per core; OpenCV's own threads would only contend
    _WORKER["frames"] = FrameCache(root, calib, params, budget_bytes)


def _cell_task(task: tuple[int, np.ndarray]) -> tuple[int, dict]:
    c, table = task
    return c, localize_table(_WORKER["frames"], table)


def localize_cells(
    root: Path | str,
    calib: Calibration,
    params: BaselineParams,
    tasks: list[tuple[int, np.ndarray]],
    workers: int = 1,
    budget_bytes: int = 512 << 20,
    progress: Callable[[int, dict], None] | None = None,
) -> dict[int, dict]:
    """{cell: localize_table output} for (cell, table) tasks, over `workers` spawned processes (1: this one)."""
    results: dict[int, dict] = {}
    if workers <= 1 or len(tasks) <= 1:
        frames = FrameCache(root, calib, params, budget_bytes)
        for c, table in tasks:
            results[c] = localize_table(frames, table)
            if progress:
                progress(c, results[c])
        return results
    ctx = multiprocessing.get_context("spawn")  # not fork: a caller may hold JAX's threads
    saved = {k: os.environ.get(k) for k in _ONE_THREAD}
    os.environ.update(_ONE_THREAD)  # spawned workers read it when they import numpy: one BLAS thread each
    try:
        pool = ctx.Pool(
            min(workers, len(tasks)), initializer=_init_worker, initargs=(str(root), calib, params, budget_bytes)
        )
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    with pool:
        for c, res in pool.imap_unordered(_cell_task, tasks):
            results[c] = res
            if progress:
                progress(c, res)
    return results


# ----------------------------------------------------------------------------------------------- the table


MEAN_PREDICTOR = (
    "the training-label mean of the data's train split, per task as evaluate uses it: for VO cells the "
    "VO pairs of the train runs, for localization cells the localization pairs the config samples "
    "from them (sampling.task_tables)"
)


def train_label_means(graph, cfg) -> dict[str, np.ndarray]:
    """{"vo", "loc"}: mean (x_m, y_m, theta_rad) of each task's training labels under `cfg` (see MEAN_PREDICTOR)."""
    return {
        task: sampling.train_label_mean(graph, replace(cfg, train=replace(cfg.train, task=task)))
        for task in ("vo", "loc")
    }


# ----------------------------------------------------------------------------------------------- the whole job


def run_baseline(
    graph,
    cfg,
    calib: Calibration,
    params: BaselineParams,
    runs=None,
    out=None,
    workers: int | None = None,
    progress: bool = True,
) -> dict:
    """The baseline on every (repeat, teach) cell of the test runs; writes the outputs to `out` when given.

    Returns the rmse.json dict (with recall at cfg.eval's recall thresholds, a failure a miss). predictions.npz
    holds evaluate's keys (pred NaN where no estimate) plus success, matches, inliers and pred_fail_as_mean.
    """
    t0 = time.perf_counter()
    thresholds = recall.config_thresholds(cfg.eval)
    runs = sampling.test_runs(graph, cfg.data, runs)
    names = {r: graph.run_name(r) for r in runs}
    cells = tables.cell_index(runs)
    pairs = tables.cell_tables(graph, runs)
    means = train_label_means(graph, cfg)
    tasks = []
    for kind in ("vo", "loc"):
        table, ids = pairs[kind]
        tasks += [(int(c), table[ids == c]) for c in np.unique(ids)]
    tasks.sort(key=lambda t: t[0])
    workers = workers or os.cpu_count() or 1
    done = [0]

    def report(c: int, res: dict) -> None:
        done[0] += 1
        r, m = cells[c]
        if progress:
            print(
                f"[baseline] {done[0]}/{len(tasks)} cell repeat {r} / teach {m}: "
                f"{int(res['success'].sum())}/{len(res['success'])} estimated "
                f"({time.perf_counter() - t0:.0f} s)",
                flush=True,
            )

    res = localize_cells(graph.root, calib, params, tasks, workers, progress=report)
    table = np.concatenate([t for _, t in tasks]) if tasks else np.zeros(0, sampling.PAIR_DTYPE)
    cell_ids = np.concatenate([np.full(len(t), c, np.int32) for c, t in tasks]) if tasks else np.zeros(0, np.int32)
    parts = {
        k: np.concatenate([res[c][k] for c, _ in tasks]) if tasks else np.zeros(0)
        for k in ("pred", "success", "matches", "inliers")
    }
    target = sampling.labels(table).astype(np.float64)
    cell_arr = np.asarray(cells, np.int64).reshape(-1, 2)
    is_vo = cell_arr[cell_ids, 0] == cell_arr[cell_ids, 1]
    mean_pred = np.where(is_vo[:, None], means["vo"], means["loc"])
    success = parts["success"].astype(bool)
    records = tables.baseline_cells(runs, names, target, parts["pred"], success, mean_pred, cell_ids)
    exact = truth.truth_graph(graph.root)
    args = (runs, names, table, parts["pred"], success, mean_pred, cell_ids)
    against_truth = None if exact is None else truth.baseline_section(exact, *args)
    wall = time.perf_counter() - t0
    result = {
        "method": f"classical VT&R baseline: {params.features.upper()} features, stereo matching along rows, "
        f"keyframe matching (ratio test, mutual check), PnP + RANSAC + LM refinement, T_s_v to vehicle",
        "runs": runs,
        "run_names": {str(r): names[r] for r in runs},
        "data_root": str(graph.root),
        "units": {"rmse": "x_m, y_m in metres; theta_deg in degrees", "skill": "rmse / mean_predictor_rmse"},
        "failure": "no estimate: too few matches or inliers, or a degenerate solve; never replaced by zero or by "
        "the previous pose. 'rmse' is over the successes only; 'rmse_fail_as_mean' answers each "
        "failure with the mean predictor",
        "mean_predictor": {
            "what": MEAN_PREDICTOR,
            **{k: dof_dict(v, ("x_m", "y_m", "theta_rad")) for k, v in means.items()},
        },
        "params": asdict(params),
        "calibration": calib.as_json(),
        "cells": records,
        "column_mean_predictor_rmse": {str(m): v for m, v in tables.column_mean_predictor(records, runs).items()},
        # the same cells against the exact poses, where the data has them (truth/)
        **({"truth": against_truth} if against_truth is not None else {}),
        "summary": {
            "vo_success_rate": tables.pooled_success(records, "vo"),
            "loc_success_rate": tables.pooled_success(records, "loc"),
            "pairs": int(len(table)),
            "wall_time_s": round(wall, 2),
            "workers": int(workers),
            "pairs_per_s": round(len(table) / wall, 2) if wall > 0 else None,
        },
        "recall": recall.recall_section(
            {"baseline": parts["pred"]},
            target,
            cell_ids,
            runs,
            thresholds,
            conditions=recall.condition_names(graph.meta),
        ),
    }
    predictions = {
        **tables.pairs_record(table, cell_ids, cells, target, parts["pred"]),
        "success": success,
        "pred_fail_as_mean": np.where(success[:, None], np.nan_to_num(parts["pred"]), mean_pred).astype(np.float32),
        "matches": parts["matches"].astype(np.int32),
        "inliers": parts["inliers"].astype(np.int32),
    }
    if out is not None:
        tables.write_outputs(
            Path(out),
            result,
            predictions,
            tables.cells_csv(records, tables.BASELINE_COLUMNS),
            tables.baseline_markdown(result),
        )
    return result


def baseline(
    data_root=None,
    config: str = "default",
    runs=None,
    features: str = "sift",
    calibration=None,
    out=None,
    workers: int | None = None,
    progress: bool = True,
) -> dict:
    """Load the config and the data, then run_baseline; returns the rmse.json dict plus "out"."""
    cfg = load_config(config)
    graph = workdirs.load_graph(cfg, data_root)
    calib = load_calibration(graph.root, calibration)
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers: expected a positive number of processes, got {workers}")
    out = Path(out) if out else Path("runs") / f"baseline-{features}"
    result = run_baseline(
        graph, cfg, calib, BaselineParams(features=features), runs=runs, out=out, workers=workers, progress=progress
    )
    return {**result, "out": str(out)}
