"""Per-cell tables of an evaluation: the (repeat, teach) cells, pooled figures, rmse.md, rmse.csv and the output files.

The one place evaluate, baseline and compare build their tables and write rmse.json/.csv/.md and predictions.npz;
each method only says which columns it has. Nothing here runs a network or a feature pipeline, or draws a figure.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from .. import atomic
from ..data import sampling
from ..nets import metrics
from ..nets.metrics import DOF_KEYS, SKILL_KEYS

# ----------------------------------------------------------------------------------------------- text of a cell


def fmt_sig(v: float | None, digits: int = 2) -> str:
    """A number with `digits` significant digits, positional (0.0058, 0.15, 12), '-' for missing."""
    if v is None or not np.isfinite(v):
        return "-"
    return np.format_float_positional(float(v), precision=digits, unique=False, fractional=False, trim="-")


def cell_text(rmse: dict) -> str:
    """The paper's cell: 'x 0.013 / y 0.0058 / θ 0.15' (x, y in m; θ in degrees)."""
    return f"x {fmt_sig(rmse['x_m'])} / y {fmt_sig(rmse['y_m'])} / θ {fmt_sig(rmse['theta_deg'])}"


def run_label(run: int, name: str) -> str:
    return f"{name} (run {run})" if name != f"run {run}" else name


# ----------------------------------------------------------------------------------------------- cells


def cell_index(runs: Sequence[int]) -> list[tuple[int, int]]:
    """Row-major (repeat, teach) cells over `runs`; cell c = i * len(runs) + j."""
    return [(r, m) for r in runs for m in runs]


def run_conditions(graph) -> dict[int, str]:
    """Run id -> its condition, "season / weather", from dataset.json's runs list (the synthetic world writes
    both); {} when the dataset does not describe its runs' conditions."""
    runs = graph.meta.get("runs", []) if isinstance(graph.meta, dict) else []
    return {
        int(r["run"]): f"{r.get('season', '?')} / {r.get('weather', '?')}"
        for r in runs
        if isinstance(r, dict) and "run" in r and ("season" in r or "weather" in r)
    }


def unseen_cells(graph, runs: Sequence[int], vo_cfg, loc_cfg) -> np.ndarray | None:
    """Per cell (cell_index order), whether one of its runs has a condition that none of the training runs of the
    cell's network has (VO cells: the VO network's training runs; localization cells: the localization
    network's, the teach run included when it trains on it). None when the dataset names no conditions."""
    cond = run_conditions(graph)
    if not cond or any(r not in cond for r in runs):
        return None
    seen = {
        kind: {cond[r] for r in sampling.training_runs(graph, cfg.data) if r in cond}
        for kind, cfg in (("vo", vo_cfg), ("loc", loc_cfg))
    }
    return np.array([not {cond[r], cond[m]} <= seen["vo" if r == m else "loc"] for r, m in cell_index(runs)])


def cell_kinds(runs: Sequence[int]) -> np.ndarray:
    """Per cell (cell_index order), "vo" on the diagonal and "loc" elsewhere."""
    return np.array(["vo" if r == m else "loc" for r, m in cell_index(runs)])


def cell_tables(graph, runs: Sequence[int]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{"vo": (table, cell ids), "loc": (table, cell ids)}: the test pairs of every cell, in cell order."""
    parts: dict[str, list] = {"vo": [], "loc": []}
    for c, (r, m) in enumerate(cell_index(runs)):
        table = sampling.test_pairs(graph, r, m)
        parts["vo" if r == m else "loc"].append((table, np.full(len(table), c, np.int32)))
    out = {}
    for kind, items in parts.items():
        if items:
            out[kind] = (np.concatenate([t for t, _ in items]), np.concatenate([i for _, i in items]))
        else:
            out[kind] = (np.zeros(0, dtype=sampling.PAIR_DTYPE), np.zeros(0, np.int32))
    return out


def dof_rows(values: np.ndarray, keys: Sequence[str] = DOF_KEYS) -> list[dict]:
    """One {key: value} dict per row of values [S, 3] (None where not finite)."""
    return [metrics.dof_dict(v, keys) for v in values]


def cell_records(
    runs: Sequence[int], names: Mapping[int, str], counts: np.ndarray, columns: Mapping[str, Sequence]
) -> list[dict]:
    """rmse.json's cell records: each cell's runs, kind and pair count, then each column's value for the cell
    (columns: name -> one value per cell, in cell_index order; the records keep the columns' order)."""
    cells = []
    for c, (r, m) in enumerate(cell_index(runs)):
        cells.append(
            {
                "repeat": int(r),
                "teach": int(m),
                "repeat_name": names[r],
                "teach_name": names[m],
                "kind": "vo" if r == m else "loc",
                "n": int(counts[c]),
                **{k: v[c] for k, v in columns.items()},
            }
        )
    return cells


def network_cells(
    runs: Sequence[int], names: Mapping[int, str], sq_sums: np.ndarray, counts: np.ndarray, mean_sq_sums: np.ndarray
) -> list[dict]:
    """The network's cell records from per-cell squared-error sums of the network and of the mean predictor."""
    rmse = metrics.rmse_from_sums(sq_sums, counts)
    mp = metrics.rmse_from_sums(mean_sq_sums, counts)
    return cell_records(
        runs,
        names,
        counts,
        {
            "rmse": [metrics.rmse_dict(v) for v in rmse],
            "mean_predictor_rmse": [metrics.rmse_dict(v) for v in mp],
            "skill": dof_rows(metrics.skill(rmse, mp), SKILL_KEYS),
        },
    )


def baseline_cells(
    runs: Sequence[int],
    names: Mapping[int, str],
    target: np.ndarray,
    pred: np.ndarray,
    success: np.ndarray,
    mean_pred: np.ndarray,
    cell_ids: np.ndarray,
) -> list[dict]:
    """The baseline's cell records: RMSE over successes, RMSE with failures answered by the mean predictor, and the
    mean predictor's own RMSE, all in x_m, y_m, theta_deg. mean_pred [N,3] is the mean predictor's answer per row."""
    S = len(cell_index(runs))
    filled = np.where(success[:, None], np.nan_to_num(pred), mean_pred)
    n = np.bincount(cell_ids, minlength=S)
    n_ok = np.bincount(cell_ids, weights=success, minlength=S).astype(np.int64)
    ok = success.astype(bool)

    def rmse_of(est, rows, count):
        sums = metrics.segment_sums(metrics.squared_errors(est, target[rows]), cell_ids[rows], S)
        return metrics.to_reported_units(metrics.rmse_from_sums(sums, count))

    every = np.ones(len(target), bool)
    rmse, fam, mp = rmse_of(pred[ok], ok, n_ok), rmse_of(filled, every, n), rmse_of(mean_pred, every, n)
    with np.errstate(invalid="ignore", divide="ignore"):
        skill, skill_fam = rmse / mp, fam / mp
    return cell_records(
        runs,
        names,
        n,
        {
            "n_success": [int(v) for v in n_ok],
            "success_rate": [float(n_ok[c] / n[c]) if n[c] else None for c in range(S)],
            "rmse": dof_rows(rmse),
            "rmse_fail_as_mean": dof_rows(fam),
            "mean_predictor_rmse": dof_rows(mp),
            "skill": dof_rows(skill, SKILL_KEYS),
            "skill_fail_as_mean": dof_rows(skill_fam, SKILL_KEYS),
        },
    )


# ----------------------------------------------------------------------------------------------- pooled figures


# rmse.json's pooled figures: the whole table, and (when some cells have a condition no training run has) apart
POOLS = {"pooled": "", "pooled_seen": "conditions seen in training", "pooled_unseen": "conditions no training run has"}


def pooled(
    runs: Sequence[int],
    sq_sums: np.ndarray,
    counts: np.ndarray,
    mean_sq_sums: np.ndarray,
    select: np.ndarray | None = None,
) -> dict:
    """{"vo": ..., "loc": ...}: RMSE, mean-predictor RMSE and skill over all pairs of each kind's cells together
    (the pooled skill: one figure per DOF for the whole table, n-weighted, not a mean of per-cell skills).
    `select` (a bool per cell) pools only those cells."""
    kinds = cell_kinds(runs)
    keep = np.ones(len(kinds), bool) if select is None else np.asarray(select, bool)
    out = {}
    for kind in ("vo", "loc"):
        sel = (kinds == kind) & keep
        if counts[sel].sum() > 0:
            out[kind] = metrics.summarize_sums(sq_sums[sel].sum(0), mean_sq_sums[sel].sum(0), counts[sel].sum())
    return out


def pooled_success(cells: list[dict], kind: str) -> float | None:
    """The share of a kind's pairs, over all its cells, that the baseline estimated."""
    n = sum(c["n"] for c in cells if c["kind"] == kind)
    return sum(c["n_success"] for c in cells if c["kind"] == kind) / n if n else None


def column_mean_predictor(cells: list[dict], runs: Sequence[int]) -> dict[int, dict]:
    """Per teach run, the mean predictor's RMSE pooled (n-weighted) over that column's localization cells: the
    table's scale row. A column with no localization cell (a single test run) pools its VO cell instead."""
    out = {}
    for m in runs:
        col = [c for c in cells if c["teach"] == m and c["n"] > 0 and c["mean_predictor_rmse"]["x_m"] is not None]
        if any(c["kind"] == "loc" for c in col):
            col = [c for c in col if c["kind"] == "loc"]
        n = sum(c["n"] for c in col)
        vals = {}
        for k in DOF_KEYS:
            vals[k] = float(np.sqrt(sum(c["n"] * c["mean_predictor_rmse"][k] ** 2 for c in col) / n)) if n else None
        out[m] = vals
    return out


def pooled_line(result: dict, key: str = "pooled", kind: str = "loc") -> str | None:
    """One line for result[key][kind] (key in POOLS, kind "loc" or "vo"): pairs, RMSE and skill; None if absent."""
    pool = result.get(key, {}).get(kind)
    if not pool:
        return None
    which = POOLS[key]
    sk = pool["skill"]
    return (
        f"pooled {'localization' if kind == 'loc' else 'VO'}{', ' + which if which else ''} ({pool['n']} pairs): "
        f"{cell_text(pool['rmse'])}; skill (RMSE / mean-predictor RMSE) x {fmt_sig(sk['x'])}, "
        f"y {fmt_sig(sk['y'])}, θ {fmt_sig(sk['theta'])}"
    )


# ----------------------------------------------------------------------------------------------- markdown


def md_table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    """A markdown table's lines: the head, its rule, one line per row."""
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + ["| " + " | ".join(r) + " |" for r in rows]


def grid(
    result: dict,
    text: Callable[[dict], str],
    last: Sequence[str] | None = None,
    mark: Callable[[dict], str] = lambda c: "",
) -> list[str]:
    """The paper's grid as markdown lines: rows repeat runs, columns teach runs; each cell's text(cell), " (VO)" on
    the diagonal, then mark(cell); `last`: a final row (its label first)."""
    runs = result["runs"]
    names = {int(k): v for k, v in result["run_names"].items()}
    by = {(c["repeat"], c["teach"]): c for c in result["cells"]}
    head = ["repeat \\ teach"] + [run_label(m, names[m]) for m in runs]
    rows = [
        [run_label(r, names[r])] + [text(by[(r, m)]) + (" (VO)" if r == m else "") + mark(by[(r, m)]) for m in runs]
        for r in runs
    ]
    return md_table(head, rows + ([list(last)] if last else []))


def mean_predictor_row(result: dict) -> list[str]:
    """The grid's last row: the mean predictor's RMSE pooled over each column's localization cells."""
    mp = result["column_mean_predictor_rmse"]
    return ["mean predictor"] + [cell_text(mp[str(m)]) for m in result["runs"]]


def network_markdown(result: dict) -> str:
    """evaluate's rmse.md: rows are repeat runs, columns teach runs (as the paper's tables), plus the
    mean-predictor row, the pooled figures, the VO drift per run and the recall sections (when computed)."""
    lines = [
        "# RMSE per (repeat, teach) pair: x, y in m, θ in degrees",
        "",
        "Diagonal (VO): the VO network on the run's adjacent keyframes; elsewhere the localization network.",
        "",
    ]
    lines += grid(
        result,
        lambda c: cell_text(c["rmse"]),
        mean_predictor_row(result),
        mark=lambda c: " †" if c.get("unseen_condition") else "",
    )
    if any(c.get("unseen_condition") for c in result["cells"]):
        lines += [
            "",
            "†: a run of the cell has a condition (season / weather) that no training run of its network has.",
        ]
    for key in POOLS:
        for kind in ("loc", "vo"):
            line = pooled_line(result, key, kind)
            if line:
                lines += ["", line]
    lines += drift_lines(result.get("vo_drift"), "the ground truth")
    lines += [
        "",
        "mean predictor: predicting the localization network's training-label mean, pooled over each "
        "column's localization cells (for scale; rmse.json has it per cell, VO cells included).",
        "",
    ]
    lines += truth_markdown(result, "rmse")
    return "\n".join(lines) + ("\n" + recall_markdown(result) if result.get("recall") else "")


def drift_lines(drift: list[dict] | None, against: str) -> list[str]:
    """rmse.md's lines of rmse.json's vo_drift: where each run's integrated VO ends against `against`."""
    if not drift:
        return []
    lines = ["", f"VO integrated over each test run (end error against {against}):", ""]
    return lines + [
        f"- {run_label(d['run'], d['name'])}: {d['steps']} steps over {d['path_length_m']:.1f} m, ends "
        f"{d['end_error_m']:.2f} m ({d['end_error_pct']:.1f} % of the path) and "
        f"{d['end_heading_error_deg']:.1f}° off"
        for d in drift
    ]


def baseline_markdown(result: dict) -> str:
    """baseline's rmse.md: three grids (rows repeat runs, columns teach runs): success rate, RMSE over successes,
    and RMSE with failures answered by the mean predictor; then the recall sections (when computed)."""

    def pct(c: dict) -> str:
        return "-" if c["success_rate"] is None else f"{100 * c['success_rate']:.0f}% of {c['n']}"

    s = result["summary"]
    lines = [
        f"# Classical baseline ({result['params']['features'].upper()} stereo features, PnP + RANSAC): "
        f"x, y in m, θ in degrees",
        "",
        f"Diagonal (VO): each run's adjacent keyframes; elsewhere localization against the other run's keyframe. "
        f"Success: a pose estimate with >= {result['params']['min_inliers']} inliers; otherwise no estimate. "
        f"Pooled success: VO {fmt_sig(100 * (s['vo_success_rate'] or 0))}%, localization "
        f"{fmt_sig(100 * (s['loc_success_rate'] or 0))}%.",
        "",
        "## Success rate",
        "",
    ] + grid(result, pct)
    lines += ["", "## RMSE over the successful pairs", ""] + grid(result, lambda c: cell_text(c["rmse"]))
    lines += ["", "## RMSE with each failure answered by the mean predictor", ""]
    lines += grid(result, lambda c: cell_text(c["rmse_fail_as_mean"]), mean_predictor_row(result))
    lines += [
        "",
        f"mean predictor: {result['mean_predictor']['what']}; the last row pools it over each column's "
        f"localization cells.",
        "",
    ]
    lines += truth_markdown(result, "rmse_fail_as_mean")
    return "\n".join(lines) + ("\n" + recall_markdown(result) if result.get("recall") else "")


TRUTH_NOTE = (
    "The dataset holds its exact poses (truth/) beside the transforms files, whose poses an estimator made. The "
    "other figures are against those written labels, these against the truth, for the same pairs; the labels' own "
    "error is the written labels' RMSE against the truth."
)


def truth_view(result: dict) -> dict:
    """A result's grid (runs, names, cells, the mean-predictor row) with its cells against the truth."""
    cells = result["truth"]["cells"]
    scale = {str(m): v for m, v in column_mean_predictor(cells, result["runs"]).items()}
    return {**result, "cells": cells, "column_mean_predictor_rmse": scale}


def truth_markdown(result: dict, key: str) -> list[str]:
    """rmse.md's section against the truth (evaluation.truth; none without truth/): the grid of each cell's
    `key` RMSE with the mean-predictor row, the pooled figures when rmse.json has them, and the labels' own
    error pooled over each kind's cells."""
    sec = result.get("truth")
    if not sec:
        return []
    view = truth_view(result)
    lines = ["## Against the truth: x, y in m, θ in degrees", "", TRUTH_NOTE, ""]
    lines += grid(view, lambda c: cell_text(c[key]), mean_predictor_row(view))
    for pool in POOLS:
        for kind in ("loc", "vo"):
            line = pooled_line(sec, pool, kind)
            if line:
                lines += ["", line]
    for kind in ("loc", "vo"):
        cells = [c for c in sec["cells"] if c["kind"] == kind and c["n"]]
        n = sum(c["n"] for c in cells)
        if n:
            rms = {k: np.sqrt(sum(c["n"] * c["label_rmse"][k] ** 2 for c in cells) / n) for k in DOF_KEYS}
            what = "localization" if kind == "loc" else "VO"
            lines += ["", f"the labels' own error, {what} ({n} pairs): {cell_text(rms)}"]
    return lines + drift_lines(sec.get("vo_drift"), "the truth") + [""]


def threshold_label(th: dict) -> str:
    """A recall threshold of rmse.json's "recall" section as text: "0.25 m, 2°"."""
    return f"{th['translation_m']:g} m, {th['heading_deg']:g}°"


def pct(v: float | None, digits: int = 0) -> str:
    return "-" if v is None else f"{100 * v:.{digits}f}%"


def recall_pools(section: dict) -> list[tuple[str, str, dict]]:
    """(method, which pairs, {"n", "recall"}) for each method's pooled recalls: localization (all, seen, unseen
    conditions), then VO."""
    rows = []
    for method, rec in section["methods"].items():
        for key, kind in (("pooled", "loc"), ("pooled_seen", "loc"), ("pooled_unseen", "loc"), ("pooled", "vo")):
            pool = rec.get(key, {}).get(kind)
            if pool:
                which = POOLS[key]
                rows.append(
                    (method, f"{'localization' if kind == 'loc' else 'VO'}{', ' + which if which else ''}", pool)
                )
    return rows


SEEN = {False: "seen", True: "unseen", None: "-"}  # a group's "unseen" flag as text (None: no training runs)
UNSEEN_NOTE = " Unseen: a run of the cell has a condition (season / weather) that no training run of its network has."


def recall_markdown(result: dict) -> str:
    """rmse.md's recall sections: pooled recall per method, recall by condition pair (seen and unseen apart) and
    each method's recall per cell."""
    sec = result["recall"]
    keys = [th["key"] for th in sec["thresholds"]]
    labels = [threshold_label(th) for th in sec["thresholds"]]
    lines = ["## Recall at pose-error thresholds", "", sec["definition"] + ".", ""]
    lines += md_table(
        ["method", "pairs", "n"] + labels,
        [[m, which, str(p["n"])] + [pct(p["recall"][k], 1) for k in keys] for m, which, p in recall_pools(sec)],
    )
    if sec.get("by_condition"):
        split = any(g["unseen"] is not None for g in sec["by_condition"])
        lines += [
            "",
            "## Recall by condition pair",
            "",
            "Localization cells grouped by the conditions (lighting, season) of their two runs; each figure is "
            "the mean over the group's cells." + (UNSEEN_NOTE if split else ""),
            "",
        ]
        body = [
            [g["condition_pair"], SEEN[g["unseen"]], str(g["cells"]), str(g["n"]), m] + [pct(rec[k]) for k in keys]
            for g in sec["by_condition"]
            for m, rec in g["recall"].items()
        ]
        lines += md_table(["conditions", "in training", "cells", "pairs", "method"] + labels, body)
    for method, rec in sec["methods"].items():
        per_cell = {(c["repeat"], c["teach"]): r for c, r in zip(result["cells"], rec["cells"])}
        lines += ["", f"## Recall per cell, {method}: {' / '.join(labels)}", ""]
        lines += grid(result, lambda c: " / ".join(pct(per_cell[(c["repeat"], c["teach"])][k]) for k in keys))
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------- CSV


HEAD_FIELDS = ("repeat", "teach", "repeat_name", "teach_name", "kind", "n")
# (a cell's own fields, then (group, keys): the group's dict flattened to group_key columns)
NETWORK_COLUMNS = (HEAD_FIELDS, (("rmse", DOF_KEYS), ("mean_predictor_rmse", DOF_KEYS), ("skill", SKILL_KEYS)))
BASELINE_COLUMNS = (
    HEAD_FIELDS + ("n_success", "success_rate"),
    (
        ("rmse", DOF_KEYS),
        ("rmse_fail_as_mean", DOF_KEYS),
        ("mean_predictor_rmse", DOF_KEYS),
        ("skill", SKILL_KEYS),
        ("skill_fail_as_mean", SKILL_KEYS),
    ),
)


def csv_fields(columns=NETWORK_COLUMNS) -> list[str]:
    scalars, groups = columns
    return list(scalars) + [f"{g}_{k}" for g, keys in groups for k in keys]


def _csv_value(v):
    """Empty for missing, repr for floats (every digit, so the CSV reads back to the JSON's value), else as is."""
    return "" if v is None else repr(v) if isinstance(v, float) else v


def cells_csv(cells: list[dict], columns=NETWORK_COLUMNS) -> str:
    """rmse.csv: one row per cell; `columns` is (scalar fields, (group, keys) pairs), e.g. NETWORK_COLUMNS."""
    scalars, groups = columns
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(csv_fields(columns))
    for c in cells:
        w.writerow([_csv_value(c[s]) for s in scalars] + [_csv_value(c[g][k]) for g, keys in groups for k in keys])
    return buf.getvalue()


# ----------------------------------------------------------------------------------------------- files


def pairs_record(
    table: np.ndarray, cell_ids: np.ndarray, cells: Sequence[tuple[int, int]], target: np.ndarray, pred: np.ndarray
) -> dict:
    """predictions.npz's columns, row for row: cell index, its repeat and teach run, the pair's vertices, target
    and prediction (float32; the baseline adds its own columns)."""
    cell_arr = np.asarray(cells, np.int64).reshape(-1, 2)
    return {
        "cell": cell_ids.astype(np.int32),
        "repeat": cell_arr[cell_ids, 0].astype(np.int32),
        "teach": cell_arr[cell_ids, 1].astype(np.int32),
        "src_run": table["src_run"],
        "src_pose": table["src_pose"],
        "tgt_run": table["tgt_run"],
        "tgt_pose": table["tgt_pose"],
        "target": np.asarray(target, np.float32),
        "pred": np.asarray(pred, np.float32),
    }


def write_outputs(out: Path, result: dict, predictions: dict, csv_text: str, md_text: str) -> None:
    """rmse.json, rmse.csv, rmse.md and predictions.npz in `out`, each written whole or not at all."""
    out.mkdir(parents=True, exist_ok=True)
    atomic.write_text(out / "rmse.json", json.dumps(result, indent=2) + "\n")
    atomic.write_text(out / "rmse.csv", csv_text)
    atomic.write_text(out / "rmse.md", md_text)
    with atomic.replacing(out / "predictions.npz") as tmp:
        np.savez_compressed(tmp, **predictions)
