"""The images behind an evaluation's numbers: example keyframes of each test run and the worst pairs of a cell,
as small JPEGs with what report.html prints beside them.

Reads the dataset's left images and shrinks them; it never runs a method and never writes a file.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import cv2
import numpy as np

from ..data.posegraph import PoseGraph
from ..errors import DatasetError
from . import recall

THUMB_WIDTH_PX = 192  # wider images are shrunk to this (INTER_AREA); narrower ones kept at their size
JPEG_QUALITY = 80


def thumbnail(graph: PoseGraph, vertex, side: str = "left", width_px: int = THUMB_WIDTH_PX) -> bytes:
    """JPEG bytes of a keyframe's image, at most `width_px` wide."""
    path = graph.image_path((int(vertex[0]), int(vertex[1])), side)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"{path}: missing or not a readable image; restore it or regenerate the dataset")
    if img.shape[1] > width_px:
        h = max(1, round(img.shape[0] * width_px / img.shape[1]))
        img = cv2.resize(img, (width_px, h), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise DatasetError(f"{path}: could not be encoded as JPEG")
    return buf.tobytes()


def run_keyframes(
    graph: PoseGraph, runs: Sequence[int], conditions: Mapping[int, str] | None = None, per_run: int = 4
) -> list[dict]:
    """Per run: {"run", "name", "condition", "frames": [(pose, jpeg)]}, `per_run` keyframes spread along it."""
    out = []
    for r in runs:
        poses = graph.poses(r)
        at = np.unique(np.linspace(0, len(poses) - 1, per_run + 2)[1:-1].round().astype(int)) if len(poses) else []
        out.append(
            {
                "run": int(r),
                "name": graph.run_name(r),
                "condition": (conditions or {}).get(int(r)),
                "frames": [(int(poses[i]), thumbnail(graph, (r, poses[i]))) for i in at],
            }
        )
    return out


def cell_examples(
    graph: PoseGraph,
    predictions: dict,
    answers: Mapping[str, np.ndarray],
    cell: int,
    runs: tuple[int, int],
    thresholds,
    k: int = 4,
) -> dict:
    """The k worst pairs of one cell by the network's error (recall.worst_pairs): per pair the live (repeat) and
    taught (teach) left images, the label and each method's answer, each with its errors."""
    rows = np.flatnonzero(predictions["cell"] == cell)
    target = np.asarray(predictions["target"], np.float64)
    worst = recall.worst_pairs(answers["network"], target, rows, thresholds, k)
    pairs = []
    for i in worst:
        live = (int(predictions["src_run"][i]), int(predictions["src_pose"][i]))
        taught = (int(predictions["tgt_run"][i]), int(predictions["tgt_pose"][i]))
        ans = {}
        for name, pred in answers.items():
            t, h = recall.pose_errors(pred[i : i + 1], target[i : i + 1])
            ans[name] = {
                "xytheta": None if not np.all(np.isfinite(pred[i])) else [float(v) for v in pred[i]],
                "translation_error_m": float(t[0]),
                "heading_error_deg": float(h[0]),
            }
        pairs.append(
            {
                "live": live,
                "taught": taught,
                "label": [float(v) for v in target[i]],
                "answers": ans,
                "live_jpeg": thumbnail(graph, live),
                "taught_jpeg": thumbnail(graph, taught),
            }
        )
    return {
        "cell": int(cell),
        "repeat": int(runs[0]),
        "teach": int(runs[1]),
        "pairs": pairs,
        "ranked_by": recall.reference_threshold(thresholds),
    }
