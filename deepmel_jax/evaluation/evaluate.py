"""The paper's evaluation: RMSE per DOF for every (repeat run, teach run) cell of the test runs, VO on the diagonal.

Runs both networks over the cells' test pairs through inference.run_table (a jitted segment-sum evaluator), writes
rmse.json/.csv/.md and predictions.npz and asks report.py for the figures and HTML. It never trains anything.
"""

from __future__ import annotations


import csv
import io
import json
from pathlib import Path
from typing import Sequence

import numpy as np

from .. import atomic, geometry
from . import compare, report, trajectories
from ..deploy import runtime as deploy
from ..nets import inference, metrics
from ..data import sampling, workdirs
from ..errors import ConfigError, read_json
from ..nets.metrics import DOF_KEYS, SKILL_KEYS
from ..data.pipeline import Pipeline
from ..data.posegraph import PoseGraph
from .report import cell_text, run_label


# ----------------------------------------------------------------------------------------------- cells and tables


def cell_index(runs: Sequence[int]) -> list[tuple[int, int]]:
    """Row-major (repeat, teach) cells over `runs`; cell c = i * len(runs) + j."""
    return [(r, m) for r in runs for m in runs]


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


def build_cells(runs: Sequence[int], names: dict[int, str], sq_sums: np.ndarray, counts: np.ndarray,
                mean_sq_sums: np.ndarray) -> list[dict]:
    """The rmse.json cell records from per-cell squared-error sums of the network and of the mean predictor."""
    rmse = metrics.rmse_from_sums(sq_sums, counts)
    mp = metrics.rmse_from_sums(mean_sq_sums, counts)
    skill = metrics.skill(rmse, mp)
    cells = []
    for c, (r, m) in enumerate(cell_index(runs)):
        cells.append({
            "repeat": int(r), "teach": int(m), "repeat_name": names[r], "teach_name": names[m],
            "kind": "vo" if r == m else "loc", "n": int(counts[c]),
            "rmse": metrics.rmse_dict(rmse[c]), "mean_predictor_rmse": metrics.rmse_dict(mp[c]),
            "skill": metrics.dof_dict(skill[c], SKILL_KEYS),
        })
    return cells


def pooled(runs: Sequence[int], sq_sums: np.ndarray, counts: np.ndarray, mean_sq_sums: np.ndarray,
           select: np.ndarray | None = None) -> dict:
    """{"vo": ..., "loc": ...}: RMSE, mean-predictor RMSE and skill over all pairs of each kind's cells together
    (the pooled skill: one figure per DOF for the whole table, n-weighted, not a mean of per-cell skills).
    `select` (a bool per cell) pools only those cells."""
    kinds = np.array(["vo" if r == m else "loc" for r, m in cell_index(runs)])
    keep = np.ones(len(kinds), bool) if select is None else np.asarray(select, bool)
    out = {}
    for kind in ("vo", "loc"):
        sel = (kinds == kind) & keep
        if counts[sel].sum() > 0:
            out[kind] = metrics.summarize_sums(sq_sums[sel].sum(0), mean_sq_sums[sel].sum(0), counts[sel].sum())
    return out


def run_conditions(graph: PoseGraph) -> dict[int, str]:
    """Run id -> its condition, "season / weather", from dataset.json's runs list (the synthetic world writes
    both); {} when the dataset does not describe its runs' conditions."""
    runs = graph.meta.get("runs", []) if isinstance(graph.meta, dict) else []
    return {int(r["run"]): f"{r.get('season', '?')} / {r.get('weather', '?')}" for r in runs
            if isinstance(r, dict) and "run" in r and ("season" in r or "weather" in r)}


def unseen_cells(graph: PoseGraph, runs: Sequence[int], vo_cfg, loc_cfg) -> np.ndarray | None:
    """Per cell (cell_index order), whether one of its runs has a condition that none of the training runs of the
    cell's network has (VO cells: the VO network's training runs; localization cells: the localization
    network's, the teach run included when it trains on it). None when the dataset names no conditions."""
    cond = run_conditions(graph)
    if not cond or any(r not in cond for r in runs):
        return None
    seen = {kind: {cond[r] for r in sampling.training_runs(graph, cfg.data) if r in cond}
            for kind, cfg in (("vo", vo_cfg), ("loc", loc_cfg))}
    return np.array([not {cond[r], cond[m]} <= seen["vo" if r == m else "loc"] for r, m in cell_index(runs)])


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


# ----------------------------------------------------------------------------------------------- writers


# rmse.json's pooled figures: the whole table, and (when some cells have a condition no training run has) apart
POOLS = {"pooled": "", "pooled_seen": "conditions seen in training", "pooled_unseen": "conditions no training run has"}


def pooled_line(result: dict, key: str = "pooled", kind: str = "loc") -> str | None:
    """One line for result[key][kind] (key in POOLS, kind "loc" or "vo"): pairs, RMSE and skill; None if absent."""
    pool = result.get(key, {}).get(kind)
    if not pool:
        return None
    which = POOLS[key]
    sk = pool["skill"]
    return (f"pooled {'localization' if kind == 'loc' else 'VO'}{', ' + which if which else ''} ({pool['n']} pairs): "
            f"{cell_text(pool['rmse'])}; skill (RMSE / mean-predictor RMSE) x {report.fmt_sig(sk['x'])}, "
            f"y {report.fmt_sig(sk['y'])}, θ {report.fmt_sig(sk['theta'])}")


def rmse_markdown(result: dict) -> str:
    """rmse.md: rows are repeat runs, columns teach runs (as the paper's tables), plus the mean-predictor row."""
    runs = result["runs"]
    names = {int(k): v for k, v in result["run_names"].items()}
    by = {(c["repeat"], c["teach"]): c for c in result["cells"]}
    head = ["repeat \\ teach"] + [run_label(m, names[m]) for m in runs]
    lines = [
        "# RMSE per (repeat, teach) pair: x, y in m, θ in degrees",
        "",
        "Diagonal (VO): the VO network on the run's adjacent keyframes; elsewhere the localization network.",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for r in runs:
        row = [run_label(r, names[r])]
        for m in runs:
            c = by[(r, m)]
            row.append(cell_text(c["rmse"]) + (" (VO)" if c["kind"] == "vo" else "")
                       + (" †" if c.get("unseen_condition") else ""))
        lines.append("| " + " | ".join(row) + " |")
    mp = result["column_mean_predictor_rmse"]
    lines.append("| mean predictor | " + " | ".join(cell_text(mp[str(m)]) for m in runs) + " |")
    if any(c.get("unseen_condition") for c in result["cells"]):
        lines += ["", "†: a run of the cell has a condition (season / weather) that no training run of its network "
                  "has."]
    for key in POOLS:
        for kind in ("loc", "vo"):
            line = pooled_line(result, key, kind)
            if line:
                lines += ["", line]
    drift = result.get("vo_drift") or []
    if drift:
        lines += ["", "VO integrated over each test run (end error against the ground truth):", ""]
        lines += [f"- {run_label(d['run'], d['name'])}: {d['steps']} steps over {d['path_length_m']:.1f} m, ends "
                  f"{d['end_error_m']:.2f} m ({d['end_error_pct']:.1f} % of the path) and "
                  f"{d['end_heading_error_deg']:.1f}° off" for d in drift]
    lines += ["", "mean predictor: predicting the localization network's training-label mean, pooled over each "
              "column's localization cells (for scale; rmse.json has it per cell, VO cells included).", ""]
    return "\n".join(lines)


CSV_FIELDS = (["repeat", "teach", "repeat_name", "teach_name", "kind", "n"]
              + [f"rmse_{k}" for k in DOF_KEYS] + [f"mean_predictor_rmse_{k}" for k in DOF_KEYS]
              + [f"skill_{k}" for k in SKILL_KEYS])


def rmse_csv(cells: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_FIELDS)
    for c in cells:
        w.writerow([c["repeat"], c["teach"], c["repeat_name"], c["teach_name"], c["kind"], c["n"]]
                   + ["" if c["rmse"][k] is None else repr(c["rmse"][k]) for k in DOF_KEYS]
                   + ["" if c["mean_predictor_rmse"][k] is None else repr(c["mean_predictor_rmse"][k])
                      for k in DOF_KEYS]
                   + ["" if c["skill"][k] is None else repr(c["skill"][k]) for k in SKILL_KEYS])
    return buf.getvalue()


def write_outputs(out: Path, result: dict, predictions: dict, csv_text: str | None = None,
                  md_text: str | None = None) -> None:
    """rmse.json, rmse.csv, rmse.md and predictions.npz in `out`, each written whole or not at all; csv_text and
    md_text replace evaluate's own tables (the baseline writes its own; evaluate --baseline adds a section)."""
    out.mkdir(parents=True, exist_ok=True)
    atomic.write_text(out / "rmse.json", json.dumps(result, indent=2) + "\n")
    atomic.write_text(out / "rmse.csv", rmse_csv(result["cells"]) if csv_text is None else csv_text)
    atomic.write_text(out / "rmse.md", rmse_markdown(result) if md_text is None else md_text)
    with atomic.replacing(out / "predictions.npz") as tmp:
        np.savez_compressed(tmp, **predictions)


# ----------------------------------------------------------------------------------------------- the whole job


EXPORT_DIR = "onnx"  # where `python -m deepmel_jax.export --workdir W --out W/onnx` puts a workdir's export


def network_evaluator(workdir, model, num_cells: int, runtime: str | None, precision: str,
                      symmetric: bool = False):
    """The jitted JAX evaluator of `model` (test-time symmetric if asked), or (runtime given) its ONNX export in
    WORKDIR/onnx run by that runtime: the evaluation of what will be deployed."""
    if runtime is None:
        return inference.model_evaluator(model, num_cells, symmetric)
    if symmetric:
        raise ConfigError(f"--runtime {runtime}: eval.symmetric is set in {workdir}'s config, but the exported "
                          "graph runs one order only; evaluate it with JAX, or without eval.symmetric")
    export_dir = Path(workdir) / EXPORT_DIR
    if not (export_dir / deploy.META_FILE).is_file():
        raise ConfigError(f"--runtime {runtime}: {workdir} has no export in {export_dir}; write it with "
                          f"`python -m deepmel_jax.export --workdir {workdir} --out {export_dir}`")
    return inference.host_evaluator(deploy.Localizer.open(export_dir, runtime=runtime, precision=precision),
                                    num_cells)


def run_kind(graph: PoseGraph, workdir, model, params, cfg, table: np.ndarray, cell_ids: np.ndarray,
             num_cells: int, runtime: str | None = None, precision: str = "f32") -> dict:
    """One network over its cells' pairs: per-cell sums of the network and of its mean predictor, and predictions."""
    evaluator = network_evaluator(workdir, model, num_cells, runtime, precision, cfg.eval.symmetric)
    with Pipeline(graph, cfg) as pipe:
        res = inference.run_table(evaluator, params, pipe.eval_batches(table), cell_ids, num_cells)
    target = sampling.labels(table)
    mu = workdirs.train_label_mean(workdir, graph, cfg)
    return {"sq_sums": res.sq_sums, "counts": res.counts, "pred": res.pred, "target": target,
            "mean_sq_sums": metrics.mean_predictor_sums(mu, target, cell_ids, num_cells),
            "table": table, "cell_ids": cell_ids}


def pairs_record(table: np.ndarray, cell_ids: np.ndarray, cells: Sequence[tuple[int, int]], target: np.ndarray,
                 pred: np.ndarray) -> dict:
    """predictions.npz's columns, row for row: cell index, its repeat and teach run, the pair's vertices, target
    and prediction (float32; the baseline adds its own columns)."""
    cell_arr = np.asarray(cells, np.int64).reshape(-1, 2)
    return {
        "cell": cell_ids.astype(np.int32),
        "repeat": cell_arr[cell_ids, 0].astype(np.int32),
        "teach": cell_arr[cell_ids, 1].astype(np.int32),
        "src_run": table["src_run"], "src_pose": table["src_pose"],
        "tgt_run": table["tgt_run"], "tgt_pose": table["tgt_pose"],
        "target": np.asarray(target, np.float32), "pred": np.asarray(pred, np.float32),
    }


def predictions_record(parts: list[dict], cells: list[tuple[int, int]]) -> dict:
    """predictions.npz: every evaluated pair in cell order (VO and loc rows interleaved as the grid is)."""
    cell_ids = np.concatenate([p["cell_ids"] for p in parts])
    order = np.argsort(cell_ids, kind="stable")
    return pairs_record(np.concatenate([p["table"] for p in parts])[order], cell_ids[order], cells,
                        np.concatenate([p["target"] for p in parts])[order],
                        np.concatenate([p["pred"] for p in parts])[order])


def vo_paths(graph: PoseGraph, predictions: dict, runs: Sequence[int]) -> dict[int, dict]:
    """Per test run with VO pairs: its VO steps integrated from its first keyframe, and the ground truth.

    {run: {"poses": keyframe ids [n+1], "t_ns": [n+1], "gt": [n+1,3], "est": [n+1,3]}} (x_m, y_m, theta_rad in the
    first keyframe's frame): the paper's Figs. 5-6, and the files evo reads.
    """
    out = {}
    for r in runs:
        sel = (predictions["repeat"] == r) & (predictions["teach"] == r)
        if not sel.any():
            continue
        tgt, est = predictions["target"][sel], predictions["pred"][sel]
        src, dst = predictions["src_pose"][sel], predictions["tgt_pose"][sel]
        if src[0] > dst[0]:  # pairs stored as T_{k,k+1}: integrate the inverse steps T_{k+1,k}
            tgt, est = geometry.se2_invert(tgt), geometry.se2_invert(est)
        poses = np.append(np.minimum(src, dst), max(src[-1], dst[-1]))
        out[int(r)] = {"poses": poses, "t_ns": graph.timestamps_ns(r, poses),
                       "gt": geometry.integrate_steps(tgt), "est": geometry.integrate_steps(est)}
    return out


def vo_drift(paths: dict[int, dict], names: dict[int, str]) -> list[dict]:
    """Per run, where its integrated VO lap ends against the ground truth: metres, % of the path length, degrees."""
    rows = []
    for r, p in paths.items():
        length = float(np.sum(np.hypot(*np.diff(p["gt"][:, :2], axis=0).T)))
        end = p["est"][-1] - p["gt"][-1]
        end_m = float(np.hypot(end[0], end[1]))
        rows.append({"run": r, "name": names[r], "steps": len(p["gt"]) - 1, "path_length_m": length,
                     "end_error_m": end_m, "end_error_pct": 100.0 * end_m / length if length > 0 else None,
                     "end_heading_error_deg": float(np.degrees(abs(geometry.wrap_angle(end[2])))),
                     "position_rmse_m": float(np.sqrt(np.mean(np.sum((p["est"][:, :2] - p["gt"][:, :2]) ** 2, 1))))})
    return rows


def write_vo_trajectories(out: Path, paths: dict[int, dict]) -> dict[int, dict]:
    """out/trajectories/run_<r>_vo_{est,gt}.{tum,kitti}: each run's integrated VO path and its ground truth."""
    return {r: {k: str(v) for k, v in trajectories.write_trajectory_pair(
        out / "trajectories", f"run_{r}_vo", p["t_ns"], p["est"], p["gt"]).items()} for r, p in paths.items()}


def suggested_follow_pair(cell_records: list[dict]) -> tuple[int, int] | None:
    """(teach, repeat) of the localization cell with the median y RMSE: a typical pair to follow, not the best."""
    loc_cells = [c for c in cell_records if c["kind"] == "loc" and c["n"] > 0]
    if not loc_cells:
        return None
    ys = [c["rmse"]["y_m"] if c["rmse"]["y_m"] is not None else np.inf for c in loc_cells]
    med = loc_cells[int(np.argsort(ys)[len(ys) // 2])]
    return med["teach"], med["repeat"]


def read_baseline(path, runs: Sequence[int], data_root: Path) -> dict:
    """A baseline output's rmse.json (python -m deepmel_jax.baseline --out DIR), checked to hold the same cells."""
    f = Path(path) / "rmse.json"
    base = read_json(f, f"--baseline {path}: no rmse.json there; write one with "
                                 f"`python -m deepmel_jax.baseline --data {data_root} --out {path}`")
    if [int(r) for r in base.get("runs", [])] != list(runs):
        raise ConfigError(f"{f}: the baseline was run on runs {base.get('runs')}, this evaluation on {list(runs)}; "
                          f"rerun the baseline with --runs {' '.join(map(str, runs))}")
    if Path(base.get("data_root", "")).resolve() != Path(data_root).resolve():
        raise ConfigError(f"{f}: the baseline was run on {base.get('data_root')}, this evaluation on {data_root}")
    return base


def baseline_comparison(result: dict, base: dict, conditions) -> tuple[str, str, bytes, str]:
    """(markdown, html, success-vs-condition png, the count line) of the network against the classical baseline,
    cell by cell."""
    rows = compare.side_by_side(result, base)
    png = compare.fig_success_vs_condition(base, conditions)
    body = (compare.side_by_side_html(result, base, rows) + "<p class=\"note\">The baseline's success rate (pairs "
            f"with an estimate) against the change of condition between the two runs: {compare.CONDITION_CHANGE}.</p>"
            + report.img_html(png, "success_vs_condition.png"))
    return compare.side_by_side_markdown(result, base, rows), body, png, compare.beats_line(rows)


def evaluate_loc(loc_workdir, data_root=None, runs=None, out=None, progress: bool = True) -> dict:
    """The localization network alone over every (repeat, teach) cell of the test runs, repeat != teach: rmse.json
    in `out` (default LOC_WORKDIR/eval) with its cells and pooled figures; no VO network, so no diagonal, no VO
    drift and no report. Returns the rmse.json dict plus "out"."""
    cfg = workdirs.read_config(loc_workdir)
    workdirs.check_task(cfg, loc_workdir, "loc", "--loc")
    graph = workdirs.load_graph(cfg, data_root)
    workdirs.check_image_size(cfg, graph, f"--loc {loc_workdir}")
    out = Path(out) if out else Path(loc_workdir) / "eval"
    runs = sampling.test_runs(graph, cfg.data, runs)
    names = {r: graph.run_name(r) for r in runs}
    table, cell_ids = cell_tables(graph, runs)["loc"]
    if len(table) == 0:
        raise ConfigError(f"test runs {runs}: no localization pairs (one test run has only its VO cell); give two "
                          "or more test runs (--runs)")
    if progress:
        print(f"[evaluate] loc: {len(table)} pairs over {len(np.unique(cell_ids))} cells", flush=True)
    model, params, cfg = inference.load(loc_workdir)
    part = run_kind(graph, loc_workdir, model, params, cfg, table, cell_ids, len(cell_index(runs)))
    cells = build_cells(runs, names, part["sq_sums"], part["counts"], part["mean_sq_sums"])
    result = {
        "runs": runs, "run_names": {str(r): names[r] for r in runs}, "data_root": str(graph.root),
        "units": {"rmse": "x_m, y_m in metres; theta_deg in degrees", "skill": "rmse / mean_predictor_rmse"},
        "cells": [c for c in cells if c["kind"] == "loc"],
        "pooled": pooled(runs, part["sq_sums"], part["counts"], part["mean_sq_sums"]),
        "network_runtime": {"runtime": "jax", "precision": "f32"}, "loc": workdirs.provenance(loc_workdir),
    }
    out.mkdir(parents=True, exist_ok=True)
    atomic.write_text(out / "rmse.json", json.dumps(result, indent=2) + "\n")
    if progress:
        print(f"[evaluate] {pooled_line(result)}\n[evaluate] wrote {out / 'rmse.json'}", flush=True)
    return {**result, "out": str(out)}


def evaluate(vo_workdir, loc_workdir, data_root=None, runs=None, out=None, cell=None, progress: bool = True,
             baseline=None, runtime: str | None = None, precision: str = "auto") -> dict:
    """Evaluate the VO and localization networks on every ordered pair of test runs; write the outputs to `out`.

    `cell` = (repeat, teach) picks the cell plotted along its path (default: the median localization cell).
    `baseline`: a classical-baseline output folder, put side by side with the network in rmse.md and report.html.
    `runtime` ("openvino" | "onnxruntime") evaluates each workdir's ONNX export (WORKDIR/onnx) at `precision`
    instead of the JAX network: the table of what will be deployed ("auto": bf16 only where the CPU runs it natively,
    deploy.auto_precision).
    Returns the rmse.json dict plus "out" (the folder) and "follow_pair" ((teach, repeat) suggested for follow.py).
    """
    if runtime is not None and precision == "auto":
        precision = deploy.auto_precision(runtime)
    vo_cfg, loc_cfg, graph = workdirs.read_network_pair(vo_workdir, loc_workdir, data_root)
    out = Path(out) if out else Path(loc_workdir) / "eval"
    runs = sampling.test_runs(graph, loc_cfg.data, runs)
    names = {r: graph.run_name(r) for r in runs}
    cells = cell_index(runs)
    S = len(cells)
    if cell is not None:
        cell = (int(cell[0]), int(cell[1]))
        if cell not in set(cells):
            raise ConfigError(f"--cell {cell[0]} {cell[1]}: not a (repeat, teach) pair of the test runs {runs}")
    tables = cell_tables(graph, runs)
    networks = {"vo": (vo_workdir, *inference.load(vo_workdir)), "loc": (loc_workdir, *inference.load(loc_workdir))}

    parts = []
    for kind, (wd, model, params, cfg) in networks.items():
        table, cell_ids = tables[kind]
        if len(table) == 0:
            continue
        if progress:
            print(f"[evaluate] {kind}: {len(table)} pairs over {len(np.unique(cell_ids))} cells", flush=True)
        parts.append(run_kind(graph, wd, model, params, cfg, table, cell_ids, S, runtime, precision))
    sq_sums, counts, mean_sq = (sum(p[k] for p in parts) for k in ("sq_sums", "counts", "mean_sq_sums"))

    predictions = predictions_record(parts, cells)
    cell_records = build_cells(runs, names, sq_sums, counts, mean_sq)
    unseen = unseen_cells(graph, runs, vo_cfg, loc_cfg)
    for c, flag in zip(cell_records, unseen if unseen is not None else []):
        c["unseen_condition"] = bool(flag)
    follow_pair = suggested_follow_pair(cell_records)
    paths = vo_paths(graph, predictions, runs)
    result = {
        "runs": runs,
        "run_names": {str(r): names[r] for r in runs},
        "data_root": str(graph.root),
        "units": {"rmse": "x_m, y_m in metres; theta_deg in degrees", "skill": "rmse / mean_predictor_rmse"},
        "cells": cell_records,
        "pooled": pooled(runs, sq_sums, counts, mean_sq),
        # cells with a condition no training run has, pooled apart from the rest (absent when there are none)
        **({"pooled_seen": pooled(runs, sq_sums, counts, mean_sq, ~unseen),
            "pooled_unseen": pooled(runs, sq_sums, counts, mean_sq, unseen)}
           if unseen is not None and unseen.any() else {}),
        "column_mean_predictor_rmse": {str(m): v for m, v in column_mean_predictor(cell_records, runs).items()},
        "vo_drift": vo_drift(paths, names),
        "trajectories": {str(r): v for r, v in write_vo_trajectories(out, paths).items()},
        "network_runtime": {"runtime": runtime or "jax", "precision": precision if runtime else "f32"},
        "vo": workdirs.provenance(vo_workdir),
        "loc": workdirs.provenance(loc_workdir),
        "follow_pair": list(follow_pair) if follow_pair else None,
    }
    sections = []
    if baseline is not None:
        base = read_baseline(baseline, runs, graph.root)
        md, body, png, beats = baseline_comparison(result, base, graph.meta.get("runs", []))
        result["baseline"] = {"dir": str(Path(baseline).resolve()), "summary": base.get("summary"), "beats": beats}
        out.mkdir(parents=True, exist_ok=True)
        atomic.write_bytes(out / "success_vs_condition.png", png)
        sections.append(("Network against the classical baseline", body))
    write_outputs(out, result, predictions,
                  md_text=None if baseline is None else rmse_markdown(result) + "\n" + md)
    report.write_report(out, result, predictions, cell=cell,
                        vo_trajectories={names[r]: (p["gt"], p["est"]) for r, p in paths.items()},
                        extra_sections=sections)
    if progress:
        print(f"[evaluate] wrote {out / 'rmse.md'} and {out / 'report.html'}", flush=True)
    return {**result, "out": str(out), "follow_pair": follow_pair}
