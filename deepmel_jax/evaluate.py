"""The paper's evaluation: RMSE per DOF for every (repeat run, teach run) cell of the test runs, VO on the diagonal.

A jitted `params, batch -> sums` evaluator accumulates per-cell squared errors by segment sum; this module writes
rmse.json/.csv/.md and predictions.npz and asks report.py for the figures and HTML. It never trains anything.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from . import geometry
from .errors import ConfigError, DeepMELError

DOF_KEYS = ("x_m", "y_m", "theta_deg")
SKILL_KEYS = ("x", "y", "theta")


# ----------------------------------------------------------------------------------------------- the evaluator


def make_evaluator(apply_fn: Callable, num_cells: int) -> Callable:
    """A jitted `(params, batch) -> {"sq_sums": [S,3], "counts": [S], "pred": [B,3]}`.

    batch: {"images": uint8 [B,H,W,12], "labels": float32 [B,3], "mask": bool [B], "cell": int32 [B] in [0, S)}.
    Squared errors are in m^2, m^2 and rad^2 (theta difference wrapped); padded rows (mask False) add nothing.
    """
    import jax

    from . import loss

    def evaluate_batch(params, batch):
        pred = apply_fn(params, batch["images"])
        sums, counts = loss.segment_squared_error_sums(pred, batch["labels"], batch["mask"], batch["cell"], num_cells)
        return {"sq_sums": sums, "counts": counts, "pred": pred}

    return jax.jit(evaluate_batch)


def run_evaluator(evaluator: Callable, params, batches: Iterable[dict], cell_ids: np.ndarray,
                  num_cells: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Feed padded batches (in eval_indices order over a table) through `evaluator`.

    cell_ids [N] gives each table row's cell. Returns (sq_sums [S,3] float64, counts [S] int64, pred [N,3] float32).
    Sums stay on the device until the end; predictions are gathered once, not per sample.
    """
    import jax.numpy as jnp

    from .pipeline import eval_indices

    cell_ids = np.asarray(cell_ids, dtype=np.int32)
    n = len(cell_ids)
    sq_sums = jnp.zeros((num_cells, 3), jnp.float32)
    counts = jnp.zeros((num_cells,), jnp.float32)
    preds, masks = [], []
    for b, batch in enumerate(batches):
        bs = int(np.shape(batch["mask"])[0])
        idx, _ = eval_indices(n, bs, b)
        out = evaluator(params, {"images": batch["images"], "labels": batch["labels"], "mask": batch["mask"],
                                 "cell": cell_ids[idx]})
        sq_sums = sq_sums + out["sq_sums"]
        counts = counts + out["counts"]
        preds.append(out["pred"])
        masks.append(np.asarray(batch["mask"], bool))
    if not preds:
        return np.zeros((num_cells, 3)), np.zeros(num_cells, np.int64), np.zeros((0, 3), np.float32)
    pred = np.concatenate([np.asarray(p) for p in preds])[np.concatenate(masks)]
    if len(pred) != n:
        raise RuntimeError(f"evaluator saw {len(pred)} valid samples for a table of {n} rows")
    return np.asarray(sq_sums, np.float64), np.rint(np.asarray(counts)).astype(np.int64), pred.astype(np.float32)


def squared_errors_np(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """[N,3] squared errors (m^2, m^2, rad^2) with the theta difference wrapped: numpy twin of loss.squared_errors."""
    d = np.asarray(pred, np.float64) - np.asarray(target, np.float64)
    d[:, 2] = geometry.wrap_angle(d[:, 2])
    return d * d


def segment_sums_np(values: np.ndarray, cell_ids: np.ndarray, num_cells: int) -> np.ndarray:
    """[S, D] sums of values [N, D] per cell id (vectorised)."""
    out = np.zeros((num_cells, values.shape[1]))
    np.add.at(out, np.asarray(cell_ids, np.int64), values)
    return out


def rmse_from_sums(sq_sums: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """[S,3] RMSE (m, m, rad) from squared-error sums; NaN for empty cells."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(np.asarray(sq_sums, np.float64) / np.asarray(counts, np.float64)[:, None])


def to_reported_units(rmse_m_m_rad: np.ndarray) -> np.ndarray:
    """(x m, y m, theta rad) -> (x m, y m, theta deg) along the last axis."""
    out = np.array(rmse_m_m_rad, np.float64, copy=True)
    out[..., 2] = np.degrees(out[..., 2])
    return out


def integrate_steps(steps_T_next_this: np.ndarray) -> np.ndarray:
    """Poses [n+1,3] of keyframes 0..n in keyframe 0's frame from n planar steps T_{k+1,k} (x_m, y_m, theta_rad).

    The pose of k+1 is pose_k (+) inverse(T_{k+1,k}); written with cumulative sums, no Python loop.
    """
    d = geometry.se2_invert(np.asarray(steps_T_next_this, np.float64).reshape(-1, 3))  # T_{k,k+1}
    theta = np.concatenate([[0.0], np.cumsum(d[:, 2])])
    c, s = np.cos(theta[:-1]), np.sin(theta[:-1])
    dx = c * d[:, 0] - s * d[:, 1]
    dy = s * d[:, 0] + c * d[:, 1]
    xy = np.concatenate([np.zeros((1, 2)), np.cumsum(np.stack([dx, dy], 1), axis=0)])
    return np.concatenate([xy, geometry.wrap_angle(theta)[:, None]], axis=1)


# ----------------------------------------------------------------------------------------------- cells and tables


def cell_index(runs: Sequence[int]) -> list[tuple[int, int]]:
    """Row-major (repeat, teach) cells over `runs`; cell c = i * len(runs) + j."""
    return [(r, m) for r in runs for m in runs]


def cell_tables(graph, runs: Sequence[int]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{"vo": (table, cell ids), "loc": (table, cell ids)}: the test pairs of every cell, in cell order."""
    from . import sampling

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
    rmse = to_reported_units(rmse_from_sums(sq_sums, counts))
    mp = to_reported_units(rmse_from_sums(mean_sq_sums, counts))
    with np.errstate(invalid="ignore", divide="ignore"):
        skill = rmse / mp
    cells = []
    for c, (r, m) in enumerate(cell_index(runs)):
        cells.append({
            "repeat": int(r), "teach": int(m), "repeat_name": names[r], "teach_name": names[m],
            "kind": "vo" if r == m else "loc", "n": int(counts[c]),
            "rmse": _dof_dict(rmse[c], DOF_KEYS), "mean_predictor_rmse": _dof_dict(mp[c], DOF_KEYS),
            "skill": _dof_dict(skill[c], SKILL_KEYS),
        })
    return cells


def _dof_dict(v: np.ndarray, keys: Sequence[str]) -> dict:
    return {k: (float(x) if np.isfinite(x) else None) for k, x in zip(keys, v)}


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


def rmse_markdown(result: dict) -> str:
    """rmse.md: rows are repeat runs, columns teach runs (as the paper's tables), plus the mean-predictor row."""
    runs = result["runs"]
    names = {int(k): v for k, v in result["run_names"].items()}
    by = {(c["repeat"], c["teach"]): c for c in result["cells"]}
    head = ["repeat \\ teach"] + [run_label(m, names[m]) for m in runs]
    lines = [
        f"# RMSE per (repeat, teach) pair: x, y in m, θ in degrees",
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
            row.append(cell_text(c["rmse"]) + (" (VO)" if c["kind"] == "vo" else ""))
        lines.append("| " + " | ".join(row) + " |")
    mp = result["column_mean_predictor_rmse"]
    lines.append("| mean predictor | " + " | ".join(cell_text(mp[str(m)]) for m in runs) + " |")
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


def write_outputs(out: Path, result: dict, predictions: dict) -> None:
    """rmse.json, rmse.csv, rmse.md and predictions.npz in `out`."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "rmse.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / "rmse.csv").write_text(rmse_csv(result["cells"]))
    (out / "rmse.md").write_text(rmse_markdown(result))
    np.savez_compressed(out / "predictions.npz", **predictions)


# ----------------------------------------------------------------------------------------------- workdirs


def load_workdir(workdir: Path | str):
    """(model, params, cfg) of a trained workdir, with a one-line error when it is not one."""
    from . import load

    return load(Path(workdir))


def train_label_mean(workdir: Path | str, graph, cfg) -> np.ndarray:
    """The mean (x_m, y_m, theta_rad) of the workdir's training labels: the mean predictor's constant output.

    Read from summary.json (`train_label_mean`) when training stored it, else recomputed from the training table.
    """
    from . import sampling

    summary = Path(workdir) / "summary.json"
    if summary.is_file():
        try:
            mu = json.loads(summary.read_text()).get("train_label_mean")
        except ValueError:
            mu = None
        if isinstance(mu, (list, dict)) and len(mu) == 3:
            vals = [mu[k] for k in ("x_m", "y_m", "theta_rad")] if isinstance(mu, dict) else mu
            return np.asarray(vals, np.float64)
    train_table = sampling.task_tables(graph, cfg)[0]
    if len(train_table) == 0:
        raise ConfigError(f"{workdir}: its config gives an empty training table; cannot form the mean predictor")
    return sampling.labels(train_table).astype(np.float64).mean(axis=0)


def workdir_provenance(workdir: Path | str) -> dict:
    """What the report says about where a network came from: paths, config name, checkpoint step, val RMSE."""
    workdir = Path(workdir).resolve()
    info: dict = {"workdir": str(workdir), "checkpoints": str(workdir / "checkpoints")}
    try:
        info["config"] = json.loads((workdir / "config.json").read_text())
    except (OSError, ValueError):
        info["config"] = None
    try:
        summary = json.loads((workdir / "summary.json").read_text())
    except (OSError, ValueError):
        summary = {}
    for k in ("best_step", "steps", "val_rmse", "skill", "wall_time_s"):
        if k in summary:
            info[k] = summary[k]
    ck = workdir / "checkpoints"
    if ck.is_dir():
        # orbax step folders: checkpoints/best/<step>, checkpoints/latest/<step>; load() reads best
        info["checkpoint_steps"] = {sub.name: sorted(int(p.name) for p in sub.iterdir() if p.name.isdigit())
                                    for sub in sorted(ck.iterdir()) if sub.is_dir()}
    return info


def resolve_data(data_root, cfg):
    """The pose graph of `data_root` (else the config's dataset, generated if it is a synthetic preset)."""
    from .posegraph import PoseGraph

    if data_root:
        root = Path(data_root)
    else:
        from . import synth

        root = synth.ensure_dataset(cfg.data)
    return PoseGraph.from_dataset(root, check_images=cfg.data.check_images, drop_dangling=cfg.data.drop_dangling)


def test_runs(graph, cfg, runs=None) -> list[int]:
    from . import sampling

    if runs:
        out = [int(r) for r in runs]
    else:
        out = [int(r) for r in sampling.split_runs(graph, cfg.data)["test"]]
    if not out:
        raise ConfigError("no test runs: set data.test_runs in the config, give the dataset.json runs a "
                          "'test' split, or pass --runs")
    for r in out:
        graph.run(r)  # a DatasetError naming the run if it is not in the dataset
    return out


# ----------------------------------------------------------------------------------------------- the whole job


def predict_table(apply_jit: Callable, params, pipeline, table: np.ndarray) -> np.ndarray:
    """[N,3] network predictions for every row of `table` (padded batches, one compiled shape)."""
    if len(table) == 0:
        return np.zeros((0, 3), np.float32)
    preds, masks = [], []
    for batch in pipeline.eval_batches(table):
        preds.append(apply_jit(params, batch["images"]))
        masks.append(np.asarray(batch["mask"], bool))
    return np.concatenate([np.asarray(p) for p in preds])[np.concatenate(masks)].astype(np.float32)


def evaluate(vo_workdir, loc_workdir, data_root=None, runs=None, out=None, cell=None, progress: bool = True) -> dict:
    """Evaluate the VO and localization networks on every ordered pair of test runs; write the outputs to `out`.

    `cell` = (repeat, teach) picks the cell plotted along its path (default: the median localization cell).
    Returns the rmse.json dict plus "out" (the folder) and "follow_pair" ((teach, repeat) suggested for follow.py).
    """
    from .pipeline import Pipeline

    vo_model, vo_params, vo_cfg = load_workdir(vo_workdir)
    loc_model, loc_params, loc_cfg = load_workdir(loc_workdir)
    out = Path(out) if out else Path(loc_workdir) / "eval"
    graph = resolve_data(data_root, loc_cfg)
    runs = test_runs(graph, loc_cfg, runs)
    names = {r: graph.run_name(r) for r in runs}
    cells = cell_index(runs)
    S = len(cells)
    if cell is not None:
        cell = (int(cell[0]), int(cell[1]))
        if cell not in set(cells):
            raise ConfigError(f"--cell {cell[0]} {cell[1]}: not a (repeat, teach) pair of the test runs {runs}")
    tables = cell_tables(graph, runs)

    from . import sampling

    sq_sums = np.zeros((S, 3))
    counts = np.zeros(S, np.int64)
    mean_sq = np.zeros((S, 3))
    pred_parts = []
    for kind, model, params, cfg, wd in (("vo", vo_model, vo_params, vo_cfg, vo_workdir),
                                         ("loc", loc_model, loc_params, loc_cfg, loc_workdir)):
        table, cell_ids = tables[kind]
        if len(table) == 0:
            continue
        if progress:
            print(f"[evaluate] {kind}: {len(table)} pairs over {len(np.unique(cell_ids))} cells", flush=True)
        evaluator = make_evaluator(model.apply, S)
        with Pipeline(graph, cfg) as pipe:
            s, n, pred = run_evaluator(evaluator, params, pipe.eval_batches(table), cell_ids, S)
        sq_sums += s
        counts += n
        target = sampling.labels(table)
        mu = train_label_mean(wd, graph, cfg)
        mean_sq += segment_sums_np(squared_errors_np(np.broadcast_to(mu, target.shape), target), cell_ids, S)
        pred_parts.append((table, cell_ids, target, pred))

    table = np.concatenate([p[0] for p in pred_parts])
    cell_ids = np.concatenate([p[1] for p in pred_parts])
    order = np.argsort(cell_ids, kind="stable")  # cells in table order, VO and loc rows interleaved as the grid is
    cell_arr = np.asarray(cells, np.int64)
    predictions = {
        "cell": cell_ids[order].astype(np.int32),
        "repeat": cell_arr[cell_ids[order], 0].astype(np.int32),
        "teach": cell_arr[cell_ids[order], 1].astype(np.int32),
        "src_run": table["src_run"][order], "src_pose": table["src_pose"][order],
        "tgt_run": table["tgt_run"][order], "tgt_pose": table["tgt_pose"][order],
        "target": np.concatenate([p[2] for p in pred_parts])[order].astype(np.float32),
        "pred": np.concatenate([p[3] for p in pred_parts])[order].astype(np.float32),
    }
    cell_records = build_cells(runs, names, sq_sums, counts, mean_sq)
    loc_cells = [c for c in cell_records if c["kind"] == "loc" and c["n"] > 0]
    follow_pair = None
    if loc_cells:
        # the suggested path-following pair: the localization cell with the median y RMSE (typical, not best)
        ys = [c["rmse"]["y_m"] if c["rmse"]["y_m"] is not None else np.inf for c in loc_cells]
        med = loc_cells[int(np.argsort(ys)[len(ys) // 2])]
        follow_pair = (med["teach"], med["repeat"])
    result = {
        "runs": runs,
        "run_names": {str(r): names[r] for r in runs},
        "data_root": str(graph.root),
        "units": {"rmse": "x_m, y_m in metres; theta_deg in degrees", "skill": "rmse / mean_predictor_rmse"},
        "cells": cell_records,
        "column_mean_predictor_rmse": {str(m): v for m, v in column_mean_predictor(cell_records, runs).items()},
        "vo": workdir_provenance(vo_workdir),
        "loc": workdir_provenance(loc_workdir),
        "follow_pair": list(follow_pair) if follow_pair else None,
    }
    write_outputs(out, result, predictions)

    from . import report

    report.write_report(out, result, predictions, cell=cell)
    if progress:
        print(f"[evaluate] wrote {out / 'rmse.md'} and {out / 'report.html'}", flush=True)
    return {**result, "out": str(out), "follow_pair": follow_pair}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deepmel_jax.evaluate", description=__doc__)
    p.add_argument("--vo", required=True, metavar="WORKDIR", help="workdir of the trained VO network")
    p.add_argument("--loc", required=True, metavar="WORKDIR", help="workdir of the trained localization network")
    p.add_argument("--data", default=None, metavar="DIR", help="dataset root (default: the workdirs' config data)")
    p.add_argument("--runs", type=int, nargs="+", default=None, metavar="R",
                   help="test run ids (default: the config's test split)")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default: LOC_WORKDIR/eval)")
    p.add_argument("--cell", type=int, nargs=2, default=None, metavar=("REPEAT", "TEACH"),
                   help="the cell whose y and θ are plotted along the path (default: the median localization cell)")
    args = p.parse_args(argv)
    from .xla import configure_cpu_flags

    configure_cpu_flags()  # before JAX starts: the CPU flags training measured fastest, unless XLA_FLAGS is set
    try:
        res = evaluate(args.vo, args.loc, data_root=args.data, runs=args.runs, out=args.out, cell=args.cell)
    except DeepMELError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(Path(res["out"], "rmse.md").read_text())
    print(f"report: {Path(res['out'], 'report.html')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
