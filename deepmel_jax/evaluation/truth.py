"""Errors against the labels and against the truth: where a dataset holds its exact poses (truth/, written by a
synthetic world with pose_noise), the same pairs' labels looked up in the truth graph, and each table's figures again.

The written labels stay the labels (training's, and every table's own figures); the truth is only ever compared
with. Nothing here reads the truth calibration: every stage runs on what a user would have.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .. import geometry
from ..data import sampling
from ..data.posegraph import PoseGraph
from ..nets import metrics
from . import tables

TRUTH_DIR = "truth"  # as the synthetic world writes it (data/synth/dataset.py)
WHAT = (
    "the same pairs against the exact poses of the dataset's truth/: the labels of the figures beside this section "
    "are the transforms files' (an estimator's poses); label_rmse is those labels' own RMSE against the truth"
)


def truth_graph(root: Path | str) -> PoseGraph | None:
    """The exact pose graph of ROOT/truth/ (PoseGraph.from_dataset(root, truth=True)), None when there is none."""
    root = Path(root)
    if not (root / TRUTH_DIR).is_dir():
        return None
    return PoseGraph.from_dataset(root, check_images=False, truth=True)


def truth_labels(truth: PoseGraph, pairs) -> np.ndarray:
    """float64 [N,3] (x_m, y_m, theta_rad): each row's (source, target) vertex pair looked up in the truth graph,
    the planar part of T_target_source as the written labels are. pairs: a PAIR_DTYPE table, or any columns
    src_run, src_pose, tgt_run, tgt_pose (a predictions.npz record)."""
    src, tgt = sampling.vertices(pairs)
    return geometry.se3_to_xytheta(truth.relative_transforms(src, tgt)).astype(np.float64)


# ----------------------------------------------------------------------------------------------- sections


def _label_rmse(target: np.ndarray, truth: np.ndarray, cell_ids: np.ndarray, S: int) -> tuple[np.ndarray, np.ndarray]:
    """([S,3] squared-error sums of the written labels against the truth, [S] counts) per cell."""
    sq = metrics.segment_sums(metrics.squared_errors(target, truth), cell_ids, S)
    return sq, np.bincount(np.asarray(cell_ids, np.int64), minlength=S)


def _pools(runs, sq, counts, mean_sq, label_sq, unseen) -> dict:
    """rmse.json's pooled sections (tables.POOLS) of the truth figures, each kind's with its labels' RMSE."""
    kinds = tables.cell_kinds(runs)
    selects = {"pooled": None}
    if unseen is not None and np.asarray(unseen).any():
        selects.update(pooled_seen=~np.asarray(unseen, bool), pooled_unseen=np.asarray(unseen, bool))
    out = {}
    for key, select in selects.items():
        pool = tables.pooled(runs, sq, counts, mean_sq, select)
        keep = np.ones(len(kinds), bool) if select is None else select
        for kind, fig in pool.items():
            sel = (kinds == kind) & keep
            fig["label_rmse"] = metrics.rmse_dict(metrics.rmse_from_sums(label_sq[sel].sum(0), counts[sel].sum()))
        out[key] = pool
    return out


def network_section(
    exact: PoseGraph,
    runs: Sequence[int],
    names: Mapping[int, str],
    predictions: Mapping[str, np.ndarray],
    mean_pred: np.ndarray,
    unseen: np.ndarray | None = None,
) -> dict:
    """rmse.json's "truth": the network's cells and pooled figures (evaluate's layout: rmse, mean_predictor_rmse,
    skill, n, and label_rmse) against the truth labels of `predictions`' rows (cell, vertices, pred, target);
    mean_pred [N,3]: each row's mean-predictor answer (its kind's training-label mean)."""
    S = len(tables.cell_index(runs))
    cell_ids, truth_target = predictions["cell"], truth_labels(exact, predictions)
    sq = metrics.segment_sums(metrics.squared_errors(predictions["pred"], truth_target), cell_ids, S)
    mean_sq = metrics.segment_sums(metrics.squared_errors(mean_pred, truth_target), cell_ids, S)
    label_sq, counts = _label_rmse(predictions["target"], truth_target, cell_ids, S)
    cells = tables.network_cells(runs, names, sq, counts, mean_sq)
    for c, v in zip(cells, metrics.rmse_from_sums(label_sq, counts)):
        c["label_rmse"] = metrics.rmse_dict(v)
    for c, flag in zip(cells, unseen if unseen is not None else []):
        c["unseen_condition"] = bool(flag)
    pools = _pools(runs, sq, counts, mean_sq, label_sq, unseen)
    return {"what": WHAT, "dir": str(exact.root / TRUTH_DIR), "cells": cells, **pools}


def baseline_section(
    exact: PoseGraph,
    runs: Sequence[int],
    names: Mapping[int, str],
    table: np.ndarray,
    pred: np.ndarray,
    success: np.ndarray,
    mean_pred: np.ndarray,
    cell_ids: np.ndarray,
) -> dict:
    """The baseline's rmse.json "truth": its cell records (tables.baseline_cells' layout, and label_rmse) against
    the truth labels of the table's rows."""
    S = len(tables.cell_index(runs))
    truth_target = truth_labels(exact, table)
    cells = tables.baseline_cells(runs, names, truth_target, pred, success, mean_pred, cell_ids)
    label_sq, counts = _label_rmse(sampling.labels(table), truth_target, cell_ids, S)
    for c, v in zip(cells, metrics.rmse_from_sums(label_sq, counts)):
        c["label_rmse"] = metrics.rmse_dict(v)
    return {"what": WHAT, "dir": str(exact.root / TRUTH_DIR), "cells": cells}
