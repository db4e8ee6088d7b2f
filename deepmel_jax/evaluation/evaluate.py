"""The paper's evaluation: RMSE per DOF for every (repeat run, teach run) cell of the test runs, VO on the diagonal.

Runs both networks over the cells' test pairs through inference.run_table (a jitted segment-sum evaluator), writes
rmse.json/.csv/.md and predictions.npz and asks report.py for the figures and HTML. It never trains anything.
"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Sequence

import numpy as np

from .. import atomic, geometry
from ..data import sampling, workdirs
from ..data.pipeline import ImageCache, Pipeline
from ..data.posegraph import PoseGraph
from ..deploy import runtime as deploy
from ..errors import ConfigError, read_json
from ..nets import inference, metrics
from . import compare, examples, recall, report, system_report, tables, trajectories, truth
from . import refine as refine_stage
from .tables import cell_index, pooled, run_conditions, unseen_cells  # noqa: F401  (run_conditions: evaluate's API)

# ----------------------------------------------------------------------------------------------- the whole job


EXPORT_DIR = "onnx"  # where `python -m deepmel_jax.export --workdir W --out W/onnx` puts a workdir's export


def network_evaluator(workdir, model, num_cells: int, runtime: str | None, precision: str, symmetric: bool = False):
    """The jitted JAX evaluator of `model` (test-time symmetric if asked), or (runtime given) its ONNX export in
    WORKDIR/onnx run by that runtime: the evaluation of what will be deployed."""
    if runtime is None:
        return inference.model_evaluator(model, num_cells, symmetric)
    if symmetric:
        raise ConfigError(
            f"--runtime {runtime}: eval.symmetric is set in {workdir}'s config, but the exported "
            "graph runs one order only; evaluate it with JAX, or without eval.symmetric"
        )
    export_dir = Path(workdir) / EXPORT_DIR
    if not (export_dir / deploy.META_FILE).is_file():
        raise ConfigError(
            f"--runtime {runtime}: {workdir} has no export in {export_dir}; write it with "
            f"`python -m deepmel_jax.export --workdir {workdir} --out {export_dir}`"
        )
    return inference.host_evaluator(deploy.Localizer.open(export_dir, runtime=runtime, precision=precision), num_cells)


def run_kind(
    kind: str,
    graph: PoseGraph,
    workdir,
    model,
    params,
    cfg,
    table: np.ndarray,
    cell_ids: np.ndarray,
    num_cells: int,
    runtime: str | None = None,
    precision: str = "f32",
    images: ImageCache | None = None,
) -> dict:
    """One network (kind "vo" or "loc") over its cells' pairs: per-cell sums of the network and of its mean
    predictor, and predictions (images: the command's shared ImageCache at cfg's size, else one of its own)."""
    evaluator = network_evaluator(workdir, model, num_cells, runtime, precision, cfg.eval.symmetric)
    with Pipeline(graph, cfg, cache=images) as pipe:
        res = inference.run_table(evaluator, params, pipe.eval_batches(table), cell_ids, num_cells)
    target = sampling.labels(table)
    mu = workdirs.train_label_mean(workdir, graph, cfg)
    return {
        "kind": kind,
        "sq_sums": res.sq_sums,
        "counts": res.counts,
        "pred": res.pred,
        "target": target,
        "mean_sq_sums": metrics.mean_predictor_sums(mu, target, cell_ids, num_cells),
        "label_mean": np.asarray(mu, np.float64),
        "table": table,
        "cell_ids": cell_ids,
    }


def predictions_record(parts: list[dict], cells: list[tuple[int, int]]) -> dict:
    """predictions.npz: every evaluated pair in cell order (VO and loc rows interleaved as the grid is)."""
    cell_ids = np.concatenate([p["cell_ids"] for p in parts])
    order = np.argsort(cell_ids, kind="stable")
    return tables.pairs_record(
        np.concatenate([p["table"] for p in parts])[order],
        cell_ids[order],
        cells,
        np.concatenate([p["target"] for p in parts])[order],
        np.concatenate([p["pred"] for p in parts])[order],
    )


def truth_section(
    graph: PoseGraph, parts: list[dict], predictions: dict, runs: Sequence[int], unseen: np.ndarray | None = None
) -> dict | None:
    """rmse.json's "truth" (evaluation.truth.network_section, with the VO drift against the truth path) where the
    data holds its exact poses (truth/); None without them."""
    exact = truth.truth_graph(graph.root)
    if exact is None:
        return None
    names = {r: graph.run_name(r) for r in runs}
    means = {p["kind"]: p["label_mean"] for p in parts}  # each kind's mean predictor, as its label figures have it
    vo_rows = (predictions["repeat"] == predictions["teach"])[:, None]
    mean_pred = np.where(vo_rows, means.get("vo", np.nan), means.get("loc", np.nan))
    sec = truth.network_section(exact, runs, names, predictions, mean_pred, unseen)
    exact_path = {**predictions, "target": truth.truth_labels(exact, predictions)}
    sec["vo_drift"] = vo_drift(vo_paths(graph, exact_path, runs), names)
    return sec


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
        out[int(r)] = {
            "poses": poses,
            "t_ns": graph.timestamps_ns(r, poses),
            "gt": geometry.integrate_steps(tgt),
            "est": geometry.integrate_steps(est),
        }
    return out


def vo_drift(paths: dict[int, dict], names: dict[int, str]) -> list[dict]:
    """Per run, where its integrated VO lap ends against the ground truth: metres, % of the path length, degrees."""
    rows = []
    for r, p in paths.items():
        length = float(np.sum(np.hypot(*np.diff(p["gt"][:, :2], axis=0).T)))
        end = p["est"][-1] - p["gt"][-1]
        end_m = float(np.hypot(end[0], end[1]))
        rows.append(
            {
                "run": r,
                "name": names[r],
                "steps": len(p["gt"]) - 1,
                "path_length_m": length,
                "end_error_m": end_m,
                "end_error_pct": 100.0 * end_m / length if length > 0 else None,
                "end_heading_error_deg": float(np.degrees(abs(geometry.wrap_angle(end[2])))),
                "position_rmse_m": float(np.sqrt(np.mean(np.sum((p["est"][:, :2] - p["gt"][:, :2]) ** 2, 1)))),
            }
        )
    return rows


def write_vo_trajectories(out: Path, paths: dict[int, dict]) -> dict[int, dict]:
    """out/trajectories/run_<r>_vo_{est,gt}.{tum,kitti}: each run's integrated VO path and its ground truth."""
    return {
        r: {
            k: str(v)
            for k, v in trajectories.write_trajectory_pair(
                out / "trajectories", f"run_{r}_vo", p["t_ns"], p["est"], p["gt"]
            ).items()
        }
        for r, p in paths.items()
    }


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
    base = read_json(
        f,
        f"--baseline {path}: no rmse.json there; write one with "
        f"`python -m deepmel_jax.baseline --data {data_root} --out {path}`",
    )
    if [int(r) for r in base.get("runs", [])] != list(runs):
        raise ConfigError(
            f"{f}: the baseline was run on runs {base.get('runs')}, this evaluation on {list(runs)}; "
            f"rerun the baseline with --runs {' '.join(map(str, runs))}"
        )
    if Path(base.get("data_root", "")).resolve() != Path(data_root).resolve():
        raise ConfigError(f"{f}: the baseline was run on {base.get('data_root')}, this evaluation on {data_root}")
    return base


def baseline_answers(path, predictions: dict) -> np.ndarray:
    """The baseline's pred [N,3] row for row with the evaluation's predictions (NaN where it has no estimate), from
    its predictions.npz; a one-line error when it holds other pairs."""
    f = Path(path) / "predictions.npz"
    try:
        with np.load(f) as z:
            base = {k: z[k] for k in ("cell", "src_run", "src_pose", "tgt_run", "tgt_pose", "pred")}
    except (OSError, KeyError, ValueError) as e:
        raise ConfigError(
            f"{f}: not a baseline predictions.npz ({e}); rerun `python -m deepmel_jax.baseline` with --out {path}"
        ) from None
    same = all(
        len(base[k]) == len(predictions[k]) and np.array_equal(base[k], predictions[k])
        for k in ("cell", "src_run", "src_pose", "tgt_run", "tgt_pose")
    )
    if not same:
        raise ConfigError(f"{f}: the baseline's pairs are not this evaluation's; rerun the baseline on this data")
    return np.asarray(base["pred"], np.float64)


def baseline_comparison(result: dict, base: dict, conditions) -> tuple[str, str, bytes, str]:
    """(markdown, html, success-vs-condition png, the count line) of the network against the classical baseline,
    cell by cell."""
    rows = compare.side_by_side(result, base)
    png = compare.fig_success_vs_condition(base, conditions)
    body = (
        compare.side_by_side_html(result, base, rows) + '<p class="note">The baseline\'s success rate (pairs '
        f"with an estimate) against the change of condition between the two runs: {compare.CONDITION_CHANGE}.</p>"
        + report.img_html(png, "success_vs_condition.png")
    )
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
    table, cell_ids = tables.cell_tables(graph, runs)["loc"]
    if len(table) == 0:
        raise ConfigError(
            f"test runs {runs}: no localization pairs (one test run has only its VO cell); give two "
            "or more test runs (--runs)"
        )
    if progress:
        print(f"[evaluate] loc: {len(table)} pairs over {len(np.unique(cell_ids))} cells", flush=True)
    model, params, cfg = inference.load(loc_workdir)
    part = run_kind("loc", graph, loc_workdir, model, params, cfg, table, cell_ids, len(cell_index(runs)))
    cells = tables.network_cells(runs, names, part["sq_sums"], part["counts"], part["mean_sq_sums"])
    result = {
        "runs": runs,
        "run_names": {str(r): names[r] for r in runs},
        "data_root": str(graph.root),
        "units": {"rmse": "x_m, y_m in metres; theta_deg in degrees", "skill": "rmse / mean_predictor_rmse"},
        "cells": [c for c in cells if c["kind"] == "loc"],
        "pooled": pooled(runs, part["sq_sums"], part["counts"], part["mean_sq_sums"]),
        "network_runtime": {"runtime": "jax", "precision": "f32"},
        "loc": workdirs.provenance(loc_workdir),
    }
    against_truth = truth_section(graph, [part], predictions_record([part], cell_index(runs)), runs)
    if against_truth is not None:
        del against_truth["vo_drift"]  # no VO network, no drift
        against_truth["cells"] = [c for c in against_truth["cells"] if c["kind"] == "loc"]
        result["truth"] = against_truth
    out.mkdir(parents=True, exist_ok=True)
    atomic.write_text(out / "rmse.json", json.dumps(result, indent=2) + "\n")
    if progress:
        print(f"[evaluate] {tables.pooled_line(result)}\n[evaluate] wrote {out / 'rmse.json'}", flush=True)
    return {**result, "out": str(out)}


def pictures(
    graph: PoseGraph,
    result: dict,
    predictions: dict,
    answers: dict,
    example_cells,
    thresholds,
    conditions: dict[int, str],
) -> dict:
    """report.html's images: each test run's keyframes, and the worst pairs of the three worst localization cells
    (by the network's recall) and of the (repeat, teach) cells in `example_cells`."""
    cells = cell_index(result["runs"])
    shown = recall.worst_cells(result["recall"], result["cells"])
    shown += [c for c in (cells.index(rm) for rm in example_cells) if c not in shown]
    return {
        "runs": examples.run_keyframes(graph, result["runs"], conditions),
        "cells": [examples.cell_examples(graph, predictions, answers, c, cells[c], thresholds) for c in shown],
    }


def evaluate(
    vo_workdir,
    loc_workdir,
    data_root=None,
    runs=None,
    out=None,
    cell=None,
    progress: bool = True,
    baseline=None,
    runtime: str | None = None,
    precision: str = "auto",
    example_cells: Sequence[tuple[int, int]] = (),
    recall_thresholds=None,
    refine=None,
) -> dict:
    """Evaluate the VO and localization networks on every ordered pair of test runs; write the outputs to `out`.

    `cell` = (repeat, teach) picks the cell plotted along its path (default: the median localization cell).
    `baseline`: a classical-baseline output folder, put side by side with the network in rmse.md and report.html.
    `runtime` ("openvino" | "onnxruntime") evaluates each workdir's ONNX export (WORKDIR/onnx) at `precision`
    instead of the JAX network: the table of what will be deployed ("auto": bf16 only where the CPU runs it natively,
    deploy.auto_precision).
    Recall at `recall_thresholds` ([[m, deg], ...]; default: the localization workdir's eval.recall_*) is
    reported for the network and the baseline; report.html shows each test run's keyframes and the worst pairs of
    the three worst cells and of `example_cells`.
    `refine`: a trained refinement's workdir (train --task refine): every cell is also refined from the networks'
    own predictions, beside the baseline when given, into `out`/refine (refine.md, refine.json, alignment.png), and
    report.html shows it (system_report).
    Where the data holds its exact poses (truth/), rmse.json's "truth" has every cell and pooled figure against
    them too (evaluation.truth), and rmse.md and report.html show both.
    Returns the rmse.json dict plus "out" (the folder), "follow_pair" ((teach, repeat) suggested for follow.py)
    and, with `refine`, "refine" (evaluation.refine's result).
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
    example_cells = [(int(r), int(m)) for r, m in example_cells]
    for r, m in example_cells:
        if (r, m) not in set(cells):
            raise ConfigError(f"--examples {r} {m}: not a (repeat, teach) pair of the test runs {runs}")
    thresholds = (
        recall.config_thresholds(loc_cfg.eval)
        if recall_thresholds is None
        else recall.check_thresholds(recall_thresholds, "--recall")
    )
    pairs = tables.cell_tables(graph, runs)
    networks = {"vo": (vo_workdir, *inference.load(vo_workdir)), "loc": (loc_workdir, *inference.load(loc_workdir))}
    caches: dict = {}  # one ImageCache per image size: both networks and the refinement decode each image once
    # the refinement's programs compile and its taught points are computed while the networks run
    stage = (
        refine_stage.load_stage(refine, graph, loc_cfg, ImageCache.shared(caches, graph, loc_cfg)).prepare(
            np.concatenate([t for t, _ in pairs.values()])
        )
        if refine is not None
        else None
    )

    parts = []
    for kind, (wd, model, params, cfg) in networks.items():
        table, cell_ids = pairs[kind]
        if len(table) == 0:
            continue
        if progress:
            print(f"[evaluate] {kind}: {len(table)} pairs over {len(np.unique(cell_ids))} cells", flush=True)
        images = ImageCache.shared(caches, graph, cfg)
        parts.append(run_kind(kind, graph, wd, model, params, cfg, table, cell_ids, S, runtime, precision, images))
    sq_sums, counts, mean_sq = (sum(p[k] for p in parts) for k in ("sq_sums", "counts", "mean_sq_sums"))

    predictions = predictions_record(parts, cells)
    # the refinement needs only the predictions: it runs on a thread of its own while the report is written
    refining = None
    if refine is not None:
        background = ThreadPoolExecutor(1)
        refining = background.submit(
            refine_stage.evaluate_refinement,
            refine,
            graph.root,
            cfg=loc_cfg,
            vo_cfg=vo_cfg,
            runs=runs,
            predictions=(out / "predictions.npz", predictions),
            baseline=baseline,
            out=out / "refine",
            stage=stage,
            recall_thresholds=thresholds,
        )
        background.shutdown(wait=False)  # the refinement still runs; the thread ends with it
        if progress:
            print(f"[evaluate] refining every pair from the networks' predictions ({refine})", flush=True)
    cell_records = tables.network_cells(runs, names, sq_sums, counts, mean_sq)
    unseen = unseen_cells(graph, runs, vo_cfg, loc_cfg)
    for c, flag in zip(cell_records, unseen if unseen is not None else []):
        c["unseen_condition"] = bool(flag)
    follow_pair = suggested_follow_pair(cell_records)
    paths = vo_paths(graph, predictions, runs)
    against_truth = truth_section(graph, parts, predictions, runs, unseen)
    result = {
        "runs": runs,
        "run_names": {str(r): names[r] for r in runs},
        "data_root": str(graph.root),
        "units": {"rmse": "x_m, y_m in metres; theta_deg in degrees", "skill": "rmse / mean_predictor_rmse"},
        "cells": cell_records,
        "pooled": pooled(runs, sq_sums, counts, mean_sq),
        # cells with a condition no training run has, pooled apart from the rest (absent when there are none)
        **(
            {
                "pooled_seen": pooled(runs, sq_sums, counts, mean_sq, ~unseen),
                "pooled_unseen": pooled(runs, sq_sums, counts, mean_sq, unseen),
            }
            if unseen is not None and unseen.any()
            else {}
        ),
        "column_mean_predictor_rmse": {str(m): v for m, v in tables.column_mean_predictor(cell_records, runs).items()},
        "vo_drift": vo_drift(paths, names),
        # the same figures against the exact poses, where the data has them (truth/)
        **({"truth": against_truth} if against_truth is not None else {}),
        "trajectories": {str(r): v for r, v in write_vo_trajectories(out, paths).items()},
        "network_runtime": {"runtime": runtime or "jax", "precision": precision if runtime else "f32"},
        "vo": workdirs.provenance(vo_workdir),
        "loc": workdirs.provenance(loc_workdir),
        "follow_pair": list(follow_pair) if follow_pair else None,
    }
    sections, md = [], ""
    # every method's answers row for row with predictions (NaN: no answer); a further stage is one more entry
    answers = {"network": predictions["pred"]}
    if baseline is not None:
        base = read_baseline(baseline, runs, graph.root)
        answers["baseline"] = baseline_answers(baseline, predictions)
        md, body, png, beats = baseline_comparison(result, base, graph.meta.get("runs", []))
        result["baseline"] = {"dir": str(Path(baseline).resolve()), "summary": base.get("summary"), "beats": beats}
        out.mkdir(parents=True, exist_ok=True)
        atomic.write_bytes(out / "success_vs_condition.png", png)
        sections.append(("Network against the classical baseline", body))
    conditions = recall.condition_names(graph.meta)
    result["recall"] = recall.recall_section(
        answers, predictions["target"], predictions["cell"], runs, thresholds, unseen, conditions
    )
    md_text = tables.network_markdown(result) + ("\n" + md if md else "")
    tables.write_outputs(out, result, predictions, tables.cells_csv(result["cells"]), md_text)
    report.write_report(
        out,
        result,
        predictions,
        cell=cell,
        vo_trajectories={names[r]: (p["gt"], p["est"]) for r, p in paths.items()},
        extra_sections=sections,
        pictures=pictures(graph, result, predictions, answers, example_cells, thresholds, conditions),
    )
    extra = {} if refining is None else {"refine": refining.result()}
    # the report's system sections: this evaluation's refinement, or none (a report rewritten has no older ones)
    system_report.update(out, refine=out / "refine" if refining is not None else None, replace=True)
    if progress:
        print(f"[evaluate] wrote {out / 'rmse.md'} and {out / 'report.html'}", flush=True)
    return {**result, "out": str(out), "follow_pair": follow_pair, **extra}
