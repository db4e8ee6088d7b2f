"""Recall at pose-error thresholds: the share of pairs whose planar translation and heading errors are both within
(t_m, h_deg), per cell, per condition pair and pooled, for each method evaluated (eval.recall_translation_m and
eval.recall_heading_deg); the worst cells and pairs the report shows.

Pure arithmetic on predictions and targets: nothing here runs a method, reads a dataset or draws a figure.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np

from .. import geometry
from ..errors import ConfigError
from .tables import cell_index, cell_kinds

DEFINITION = (
    "recall at (t m, h°): the share of a set's pairs whose planar translation error "
    "sqrt(dx² + dy²) is at most t metres and whose heading error |wrap(dθ)| is at most h degrees; a pair "
    "a method gave no answer for (the classical baseline's failures) counts as a miss"
)


def check_thresholds(value, where: str = "--recall") -> tuple[tuple[float, float], ...]:
    """Thresholds given as [[m, deg], ...] (evaluate --recall) as ((t_m, h_deg), ...) in the order given;
    ConfigError naming `where` unless each is a pair of positive finite numbers and none repeats."""
    if not isinstance(value, (list, tuple)) or not value:
        raise ConfigError(f"{where}: expected a non-empty list of [metres, degrees] pairs, got {value!r}")
    out = []
    for i, pair in enumerate(value):
        ok = (
            isinstance(pair, (list, tuple))
            and len(pair) == 2
            and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0 for v in pair
            )
        )
        if not ok:
            raise ConfigError(f"{where}[{i}]: expected [metres, degrees], two positive numbers, got {pair!r}")
        out.append((float(pair[0]), float(pair[1])))
    if len(set(out)) != len(out):
        raise ConfigError(f"{where}: a threshold appears twice in {value!r}")
    return tuple(out)


def config_thresholds(eval_cfg) -> tuple[tuple[float, float], ...]:
    """The thresholds of a config's eval section (checked when it loaded): pairs (recall_translation_m[i],
    recall_heading_deg[i])."""
    return tuple((float(t), float(h)) for t, h in zip(eval_cfg.recall_translation_m, eval_cfg.recall_heading_deg))


def threshold_key(t_m: float, h_deg: float) -> str:
    """rmse.json's name of a threshold: "0.25m_2deg"."""
    return f"{t_m:g}m_{h_deg:g}deg"


def pose_errors(pred: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(planar translation error m [N], heading error deg [N]) of (x_m, y_m, theta_rad) rows; inf where pred has
    no answer (a NaN in its row)."""
    pred = np.asarray(pred, np.float64)
    target = np.asarray(target, np.float64)
    d = pred - target
    trans = np.hypot(d[:, 0], d[:, 1])
    head = np.degrees(np.abs(geometry.wrap_angle(d[:, 2])))
    missing = ~np.all(np.isfinite(pred), axis=1)
    trans[missing], head[missing] = np.inf, np.inf
    return trans, head


def hits(trans_m: np.ndarray, head_deg: np.ndarray, thresholds: Sequence[tuple[float, float]]) -> np.ndarray:
    """bool [N, T]: pair i within threshold j in both translation and heading."""
    t = np.array([th[0] for th in thresholds])
    h = np.array([th[1] for th in thresholds])
    return (trans_m[:, None] <= t[None]) & (head_deg[:, None] <= h[None])


def shares(k: np.ndarray, n, thresholds) -> dict:
    """{threshold key: k / n}, None when n is 0."""
    return {threshold_key(*th): (float(k[j] / n) if n else None) for j, th in enumerate(thresholds)}


def method_recall(
    pred: np.ndarray,
    target: np.ndarray,
    cell_ids: np.ndarray,
    runs: Sequence[int],
    thresholds,
    unseen: np.ndarray | None = None,
) -> dict:
    """One method's recall: {"cells": [{threshold key: share}] in cell_index order, "pooled": {"vo", "loc"}
    each {"n", "recall"}, and "pooled_seen" / "pooled_unseen" likewise when some cells are unseen}."""
    S = len(cell_index(runs))
    within = hits(*pose_errors(pred, target), thresholds)
    k = np.zeros((S, len(thresholds)), np.int64)
    np.add.at(k, np.asarray(cell_ids, np.int64), within.astype(np.int64))
    n = np.bincount(np.asarray(cell_ids, np.int64), minlength=S)
    kinds = cell_kinds(runs)

    def pool(select) -> dict:
        out = {}
        for kind in ("vo", "loc"):
            sel = (kinds == kind) & select
            if n[sel].sum() > 0:
                out[kind] = {"n": int(n[sel].sum()), "recall": shares(k[sel].sum(0), n[sel].sum(), thresholds)}
        return out

    res = {"cells": [shares(k[c], n[c], thresholds) for c in range(S)], "pooled": pool(np.ones(S, bool))}
    if unseen is not None and np.any(unseen):
        res["pooled_seen"], res["pooled_unseen"] = pool(~np.asarray(unseen)), pool(np.asarray(unseen))
    return res


# ----------------------------------------------------------------------------------------------- conditions


def lighting(cond: Mapping) -> str:
    """ "night" (headlights), "low sun" (before 9:00 or from 17:00) or "day", from a dataset.json run entry."""
    if cond.get("headlights"):
        return "night"
    tod = float(cond.get("time_of_day", 12.0))
    return "low sun" if tod < 9.0 or tod >= 17.0 else "day"


def condition_name(cond: Mapping) -> str:
    """A run's condition for the table by condition pair: its lighting and its season, "night, green"."""
    return f"{lighting(cond)}, {cond.get('season', '?')}"


def condition_names(meta) -> dict[int, str]:
    """Run id -> condition_name, from dataset.json's "runs" list; {} when the dataset does not describe its runs."""
    runs = meta.get("runs", []) if isinstance(meta, dict) else []
    return {int(e["run"]): condition_name(e) for e in runs if isinstance(e, dict) and "run" in e}


def condition_pair(a: str, b: str) -> str:
    """The unordered pair of two runs' conditions: "day, green – night, green" (alphabetical)."""
    return " – ".join(sorted((a, b)))


def by_condition(
    recalls: Mapping[str, dict],
    runs: Sequence[int],
    names: Mapping[int, str],
    unseen: np.ndarray | None,
    counts: np.ndarray,
) -> list[dict]:
    """Localization cells grouped by condition pair and by seen / unseen ("unseen": None when `unseen` is None, a
    method with no training runs): per group, the cell and pair counts and each method's recall as the mean over
    the group's cells (each cell weighs the same). names: run -> condition."""
    groups: dict[tuple[bool | None, str], list[int]] = {}
    for c, (r, m) in enumerate(cell_index(runs)):
        if r == m or counts[c] == 0:
            continue
        key = (bool(unseen[c]) if unseen is not None else None, condition_pair(names[r], names[m]))
        groups.setdefault(key, []).append(c)
    rows = []
    for (is_unseen, pair), cs in sorted(groups.items()):
        row = {
            "condition_pair": pair,
            "unseen": is_unseen,
            "cells": len(cs),
            "n": int(sum(counts[c] for c in cs)),
            "recall": {},
        }
        for method, rec in recalls.items():
            vals = [rec["cells"][c] for c in cs]
            row["recall"][method] = {k: float(np.mean([v[k] for v in vals])) for k in vals[0]}
        rows.append(row)
    return rows


# ----------------------------------------------------------------------------------------------- rmse.json's section


def recall_section(
    answers: Mapping[str, np.ndarray],
    target: np.ndarray,
    cell_ids: np.ndarray,
    runs: Sequence[int],
    thresholds,
    unseen: np.ndarray | None = None,
    conditions: Mapping[int, str] | None = None,
) -> dict:
    """rmse.json's "recall": each method's recall (answers: method -> pred [N,3] row for row with target, NaN where
    it has no answer; a further stage is one more entry), and the localization cells by condition pair when
    `conditions` (run -> condition_name) covers every run."""
    counts = np.bincount(np.asarray(cell_ids, np.int64), minlength=len(cell_index(runs)))
    methods = {name: method_recall(pred, target, cell_ids, runs, thresholds, unseen) for name, pred in answers.items()}
    out = {
        "definition": DEFINITION,
        "thresholds": [{"key": threshold_key(t, h), "translation_m": t, "heading_deg": h} for t, h in thresholds],
        "methods": methods,
    }
    if conditions and all(r in conditions for r in runs):
        out["run_conditions"] = {str(r): conditions[r] for r in runs}
        out["by_condition"] = by_condition(methods, runs, conditions, unseen, counts)
    return out


def reference_threshold(thresholds) -> tuple[float, float]:
    """The threshold the worst pairs are ranked by: the middle one of the list (by default the benchmark's
    (0.25 m, 2°))."""
    return tuple(thresholds[len(thresholds) // 2])


def worst_cells(section: dict, cells: Sequence[dict], k: int = 3, method: str = "network") -> list[int]:
    """Indices of the k localization cells where `method` does worst: the lowest recall averaged over the
    thresholds, then the largest position RMSE."""
    rec = section["methods"][method]["cells"]

    def score(c: int):
        vals = [v for v in rec[c].values() if v is not None]
        pos = np.hypot(cells[c]["rmse"]["x_m"] or 0.0, cells[c]["rmse"]["y_m"] or 0.0)
        return (float(np.mean(vals)) if vals else 1.0, -pos)

    loc = [c for c, rec_c in enumerate(cells) if rec_c["kind"] == "loc" and rec_c["n"] > 0]
    return sorted(loc, key=score)[:k]


def worst_pairs(pred: np.ndarray, target: np.ndarray, rows: np.ndarray, thresholds, k: int = 4) -> np.ndarray:
    """The k rows (of `rows`, indices into pred and target) with the largest error measured in the reference
    threshold: max(translation / t, heading / h); rows without an answer first."""
    t, h = reference_threshold(thresholds)
    trans, head = pose_errors(pred[rows], target[rows])
    score = np.maximum(trans / t, head / h)
    return np.asarray(rows)[np.argsort(-score, kind="stable")[:k]]
