"""Pose-error metrics on the host: squared errors, per-cell sums, RMSE in reported units, skill, the mean predictor.

The one place an RMSE dict `{x_m, y_m, theta_deg}` or a skill dict is built; numpy only, no JAX and no files.
Device-side sums come from loss.py; everything that turns sums into reported figures goes through here.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .. import geometry

DOF_KEYS = ("x_m", "y_m", "theta_deg")  # reported units: metres, metres, degrees
SKILL_KEYS = ("x", "y", "theta")  # skill = RMSE / mean-predictor RMSE, unitless


def squared_errors(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """[N,3] squared errors (m^2, m^2, rad^2) with the theta difference wrapped: numpy twin of loss.squared_errors."""
    d = geometry.se2_difference(pred, target)
    return d * d


def segment_sums(values: np.ndarray, cell_ids: np.ndarray, num_cells: int) -> np.ndarray:
    """[S, D] sums of values [N, D] per cell id (vectorised)."""
    out = np.zeros((num_cells, values.shape[1]))
    np.add.at(out, np.asarray(cell_ids, np.int64), values)
    return out


def rmse_from_sums(sq_sums: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """[S,3] RMSE (m, m, rad) from squared-error sums [S,3] and counts [S]; NaN for empty cells."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(np.asarray(sq_sums, np.float64) / np.asarray(counts, np.float64)[..., None])


def to_reported_units(rmse_m_m_rad: np.ndarray) -> np.ndarray:
    """(x m, y m, theta rad) -> (x m, y m, theta deg) along the last axis."""
    out = np.array(rmse_m_m_rad, np.float64, copy=True)
    out[..., 2] = np.degrees(out[..., 2])
    return out


def dof_dict(v: np.ndarray, keys: Sequence[str] = DOF_KEYS) -> dict:
    """{key: float} for a 3-vector; non-finite values become None (JSON null)."""
    return {k: (float(x) if np.isfinite(x) else None) for k, x in zip(keys, np.asarray(v, np.float64))}


def rmse_dict(rmse_m_m_rad: np.ndarray) -> dict:
    """{x_m, y_m, theta_deg} of one RMSE vector in (m, m, rad)."""
    return dof_dict(to_reported_units(rmse_m_m_rad), DOF_KEYS)


def skill(rmse: np.ndarray, mean_rmse: np.ndarray) -> np.ndarray:
    """RMSE / mean-predictor RMSE, elementwise (same units in both); NaN where the mean predictor is exact."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.asarray(rmse, np.float64) / np.asarray(mean_rmse, np.float64)


def error_rmse(est: np.ndarray, target: np.ndarray) -> dict:
    """{x_m, y_m, theta_deg} RMSE of estimates [N,3] against targets [N,3] (theta difference wrapped); None per DOF
    when N is 0 (e.g. a path whose keyframes all went without a localization)."""
    sq = squared_errors(est, target).reshape(-1, 3)
    return rmse_dict(rmse_from_sums(sq.sum(axis=0), np.float64(len(sq))))


def mean_predictor_sums(
    label_mean: np.ndarray, target: np.ndarray, cell_ids: np.ndarray | None = None, num_cells: int = 1
) -> np.ndarray:
    """[S,3] squared-error sums of the constant predictor `label_mean` (x_m, y_m, theta_rad) on `target` [N,3]."""
    target = np.asarray(target, np.float64).reshape(-1, 3)
    se = squared_errors(np.broadcast_to(np.asarray(label_mean, np.float64), target.shape), target)
    ids = np.zeros(len(target), np.int64) if cell_ids is None else cell_ids
    return segment_sums(se, ids, num_cells)


def summarize_sums(sq_sums: np.ndarray, mean_sq_sums: np.ndarray, count: float) -> dict:
    """The figures of one pooled set of rows: {"rmse", "mean_predictor_rmse", "skill", "n"} (reported units)."""
    rmse = rmse_from_sums(np.asarray(sq_sums)[None], np.asarray([count]))[0]
    base = rmse_from_sums(np.asarray(mean_sq_sums)[None], np.asarray([count]))[0]
    return {
        "rmse": rmse_dict(rmse),
        "mean_predictor_rmse": rmse_dict(base),
        "skill": dof_dict(skill(rmse, base), SKILL_KEYS),
        "n": int(count),
    }


def weighted_loss(sq_sums: np.ndarray, count: float, loss_weights: Sequence[float]) -> float:
    """Mean of 0.5 e^T diag(W) e over `count` rows from per-DOF squared-error sums (the pose loss, on the host)."""
    return float(
        0.5 * np.dot(np.asarray(loss_weights, np.float64), np.asarray(sq_sums, np.float64)) / max(float(count), 1.0)
    )
