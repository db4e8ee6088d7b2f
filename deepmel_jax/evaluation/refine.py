"""The test table with and without refinement: every (repeat, teach) cell of the test runs, the first stage's
poses (an evaluate output's predictions.npz, or the truth plus seeded noise) refined by a trained (or the
unlearned) refinement, against the classical baseline on the pairs both answer, and the recall of all three.
Writes refine.json and refine.md; refining an evaluate output's predictions.npz also adds the refinement to that
evaluation's report.html (system_report.update).
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from .. import atomic, geometry
from ..config import Config, for_task, load_config
from ..data import sampling, workdirs
from ..data.calibration import load_calibration
from ..data.pipeline import ImageCache
from ..data.posegraph import PoseGraph
from ..errors import ConfigError
from ..nets import inference, metrics
from ..nets.refine.geometry import apply_pose, project, se2_invert
from ..nets.refine.inputs import RefineData
from ..nets.refine.metrics import SUCCESS_PX, init_poses, pair_errors
from ..nets.refine.model import Refiner
from ..nets.refine.runtime import make_refine_fn, refine_table, settings_from
from . import recall, system_report, tables, truth

# the basin: theta offsets of the initial pose (with x, y scaled)
BASINS_DEG = (0.5, 1.0, 2.0, 3.0, 5.0, 7.5, 10.0, 15.0, 20.0)


def _rmse(err: np.ndarray) -> dict:
    """{x_m, y_m, theta_deg} RMSE of errors [n, 3] (theta in rad); None where n = 0."""
    if len(err) == 0:
        return {k: None for k in metrics.DOF_KEYS}
    e = np.asarray(err, np.float64).copy()
    e[:, 2] = np.rad2deg(geometry.wrap_angle(e[:, 2]))
    return dict(zip(metrics.DOF_KEYS, np.sqrt(np.mean(e**2, 0)).tolist()))


def _median_abs(err: np.ndarray) -> dict:
    if len(err) == 0:
        return {k: None for k in metrics.DOF_KEYS}
    e = np.abs(np.asarray(err, np.float64))
    e[:, 2] = np.rad2deg(np.abs(geometry.wrap_angle(e[:, 2])))
    return dict(zip(metrics.DOF_KEYS, np.median(e, 0).tolist()))


def _skill(rmse: dict, mp: dict) -> dict:
    return {k: (rmse[k] / mp[k] if rmse[k] is not None and mp[k] else None) for k in metrics.DOF_KEYS}


def _initial(graph, cfg, table, pred_path, kind_seed, noise=None):
    """(initial poses [n, 3], source): the rows of an evaluate predictions.npz matched by vertices (or of such a
    record in memory, as (its path, its columns)), else the truth plus Gaussian noise of std `noise` (x_m, y_m,
    theta_deg; default refine.init_noise)."""
    if pred_path is None:
        noise = list(noise or cfg.refine.init_noise)
        return (
            init_poses(sampling.labels(table), noise, cfg.train.seed + 7, kind_seed),
            f"truth + Gaussian noise of std x {noise[0]:g} m, y {noise[1]:g} m, θ {noise[2]:g}°",
        )
    if isinstance(pred_path, tuple):
        pred_path, z = pred_path
    else:
        with np.load(pred_path) as f:
            z = {k: f[k] for k in ("src_run", "src_pose", "tgt_run", "tgt_pose", "pred")}
    keys = {
        (int(a), int(b), int(c), int(d)): i
        for i, (a, b, c, d) in enumerate(zip(z["src_run"], z["src_pose"], z["tgt_run"], z["tgt_pose"]))
    }
    pred = z["pred"]
    idx = [keys.get((int(r["src_run"]), int(r["src_pose"]), int(r["tgt_run"]), int(r["tgt_pose"]))) for r in table]
    if any(i is None for i in idx):
        raise ConfigError(
            f"{pred_path}: {sum(i is None for i in idx)} test pairs have no prediction; evaluate the "
            "same data and runs first"
        )
    return pred[np.asarray(idx)].astype(np.float32), f"network ({pred_path})"


def _baseline(path, table) -> np.ndarray | None:
    """The classical baseline's estimates [n, 3] per row (NaN where it gave none), from its predictions.npz."""
    if path is None:
        return None
    with np.load(Path(path) / "predictions.npz") as z:
        ok = z["success"] if "success" in z.files else np.all(np.isfinite(z["pred"]), 1)
        keys = {
            (int(a), int(b), int(c), int(d)): (p, bool(o))
            for a, b, c, d, p, o in zip(z["src_run"], z["src_pose"], z["tgt_run"], z["tgt_pose"], z["pred"], ok)
        }
    out = np.full((len(table), 3), np.nan)
    for i, r in enumerate(table):
        hit = keys.get((int(r["src_run"]), int(r["src_pose"]), int(r["tgt_run"]), int(r["tgt_pose"])))
        if hit is not None and hit[1]:
            out[i] = hit[0]
    return out


@dataclass(frozen=True)
class Stage:
    """A trained refinement, ready to run: its jitted function, parameters, images and taught points."""

    fn: Callable
    params: dict
    data: RefineData
    batch_size: int
    workdir: str
    cfg: Config  # the config it runs under: the caller's, with the [refine] section it was trained with
    fn_one_start: Callable  # fn from the initial pose only (refine(..., one_start=True))

    def refine(
        self, rows: np.ndarray, init: np.ndarray, batch_size: int | None = None, one_start: bool = False
    ) -> dict[str, np.ndarray]:
        """Each row (T_tgt_src, live = source) refined from init [n, 3]: xi, covariance, cost, num_valid, failed.
        one_start: from init alone, not from refine.start_heading_deg's turns of it (an init already as good as
        a refined pose: the starts are there for the first stage's errors)."""
        init = np.asarray(init, np.float32)
        fn = self.fn_one_start if one_start else self.fn
        return refine_table(fn, self.params, self.data, rows, init, batch_size or self.batch_size)

    def prepare(self, rows: np.ndarray) -> "Stage":
        """Start compiling the refinement and computing the taught points of `rows` in the background (RefineFn
        .prepare), for a refine of them later; returns self."""
        self.fn.prepare(self.params, self.data, rows, self.batch_size)
        return self


def load_stage(workdir, graph, cfg, images: ImageCache | None = None) -> Stage:
    """The refinement of `workdir` (train --task refine) on `graph`'s images at cfg's image size, with the
    [refine] settings and batch size it was trained with (its config.json) except workdirs.REFINE_RUN_KEYS, which
    come from cfg. images: the command's shared ImageCache at that size (ImageCache.shared), else one of its own."""
    wd = Path(workdir)
    rc, batch_size, _ = workdirs.read_refinement(wd, cfg.refine, for_task(cfg, "refine").train.batch_size)
    cfg = dataclasses.replace(cfg, refine=rc)
    data = RefineData(graph, load_calibration(graph.root), cfg, images=images)
    refiner = Refiner(data.cam, settings_from(rc), (cfg.data.image_height, cfg.data.image_width))
    return Stage(
        make_refine_fn(refiner),
        inference.load_refinement(wd, refiner),
        data,
        batch_size,
        str(wd.resolve()),
        cfg,
        make_refine_fn(refiner, multi_start=False),
    )


def evaluate_refinement(
    refine_workdir,
    data_root,
    config: str = "default",
    overrides=(),
    predictions=None,
    baseline=None,
    out=None,
    max_pairs: int = 0,
    basin_pairs: int = 0,
    init_noise=None,
    vo_init_noise=None,
    runs=None,
    cfg=None,
    vo_cfg=None,
    stage: Stage | None = None,
    recall_thresholds=None,
) -> dict:
    """The table with and without refinement (see the module docstring); `max_pairs` > 0 keeps an evenly spaced
    subset of each kind's pairs; `basin_pairs` > 0 also measures success against the initial error on that many
    localization pairs. `runs`: the test runs (default: the config's test split); `cfg`: a loaded Config to use
    instead of `config` + `overrides` (evaluate passes its localization network's; `vo_cfg` its VO network's, for
    which VO cells have a condition its training runs lack: default cfg). Where some cells have a condition no
    training run has, rows "pooled, unseen condition" and "pooled, seen conditions" come before "pooled".
    `stage`: the workdir's Stage loaded (and prepared) by the caller on the same data and cfg. `predictions`: an
    evaluate output's predictions.npz, or (its path, its columns) in memory. Recall at `recall_thresholds`
    ([[m, deg], ...]; default cfg's eval.recall_*) of the first stage, the refinement and the baseline is refine.json's
    "recall" (rmse.json's layout). Given the file (not the columns: evaluate adds its own) and `out`, the refinement
    becomes a source of that evaluation's report.html (system_report.update)."""
    wd = Path(refine_workdir)
    cfg = cfg if cfg is not None else load_config(config, list(overrides))
    graph = stage.data.graph if stage is not None else PoseGraph.from_dataset(Path(data_root), check_images=False)
    stage = stage or load_stage(wd, graph, cfg)  # the refinement as it was trained
    cfg, data, params, refine_fn = stage.cfg, stage.data, stage.params, stage.fn
    runs = sampling.test_runs(graph, cfg.data, runs)
    cells = tables.cell_index(runs)
    names = {r: graph.run_name(r) for r in runs}
    # the mean predictor of each kind: the mean of that network's training labels (as evaluate's)
    means = {
        k: sampling.labels(sampling.task_tables(graph, _task(cfg, k))[0]).astype(np.float64).mean(0)
        for k in ("vo", "loc")
    }
    unseen = tables.unseen_cells(graph, runs, vo_cfg or cfg, cfg)
    exact = truth.truth_graph(graph.root)  # the exact poses, where the data has them: each row's RMSE against them too
    result = {"runs": runs, "refine_workdir": str(wd.resolve()), "features": cfg.refine.features, "kinds": {}}
    md = [f"# Refinement ({cfg.refine.features} features, {wd})", ""]
    by_kind = tables.cell_tables(graph, runs)  # every test pair, once: the table, the basin and the figure draw on it
    if basin_pairs and not len(by_kind["loc"][0]):
        raise ConfigError(
            f"--basin-pairs {basin_pairs}: the basin is measured on localization pairs, and the test runs {runs} "
            "give none (a localization pair needs two runs)"
        )
    todo, answered = {}, []  # answered: per kind (target, cell ids, {method: answers}) for the recall
    for kind, (table, cell_ids) in by_kind.items():
        if len(table) == 0:
            continue
        if max_pairs:
            keep = np.linspace(0, len(table) - 1, min(max_pairs, len(table))).astype(int)
            table, cell_ids = table[keep], cell_ids[keep]
        init, source = _initial(
            graph,
            cfg,
            table,
            predictions,
            0 if kind == "loc" else 1,
            init_noise if kind == "loc" else (vo_init_noise or init_noise),
        )
        todo[kind] = (table, cell_ids, init, source)
    # both kinds refined as one table: each test keyframe through the features once, whichever tables use it
    t0 = time.perf_counter()
    refined = refine_fn.tables(params, data, [(t, i) for t, _, i, _ in todo.values()], stage.batch_size)
    result["seconds"] = time.perf_counter() - t0
    md += [f"Refinement of both tables: {result['seconds']:.0f} s (each keyframe's features computed once).", ""]
    for (kind, (table, cell_ids, init, source)), res in zip(todo.items(), refined):
        target = sampling.labels(table).astype(np.float64)
        exact_target = None if exact is None else truth.truth_labels(exact, table)
        base = _baseline(baseline, table)
        answers = {"first stage": init, "refined": res["xi"], **({} if base is None else {"baseline": base})}
        answered.append((target, cell_ids, answers))
        rows = []
        groups = [
            (f"{names[cells[c][0]]} on {names[cells[c][1]]}", cell_ids == c) for c in sorted(set(cell_ids.tolist()))
        ]
        if unseen is not None and unseen[cell_ids].any() and not unseen[cell_ids].all():
            # a condition no training run has (heldout.toml): its cells pooled apart from the others
            groups += [("pooled, unseen condition", unseen[cell_ids]), ("pooled, seen conditions", ~unseen[cell_ids])]
        for name, sel in groups + [("pooled", np.ones(len(table), bool))]:
            mp = _rmse(means[kind][None] - target[sel])
            row = {
                "cell": name,
                "n": int(sel.sum()),
                "first_stage": _rmse(init[sel] - target[sel]),
                "refined": _rmse(res["xi"][sel] - target[sel]),
                "mean_predictor": mp,
                "refine_failed": int(res["failed"][sel].sum()),
                "median_abs_first_stage": _median_abs(init[sel] - target[sel]),
                "median_abs_refined": _median_abs(res["xi"][sel] - target[sel]),
            }
            row["skill_first_stage"] = _skill(row["first_stage"], mp)
            row["skill_refined"] = _skill(row["refined"], mp)
            if base is not None:
                both = sel & np.isfinite(base).all(1)
                row["baseline_coverage"] = float(both.sum() / max(sel.sum(), 1))
                row["refine_coverage"] = float((sel & ~res["failed"]).sum() / max(sel.sum(), 1))
                row["on_baseline_pairs"] = {
                    "n": int(both.sum()),
                    "baseline": _rmse(base[both] - target[both]),
                    "refined": _rmse(res["xi"][both] - target[both]),
                    "first_stage": _rmse(init[both] - target[both]),
                }
            if exact_target is not None:
                row["truth"] = _truth_row(exact_target, sel, target, init, res["xi"], base)
            rows.append(row)
        result["kinds"][kind] = {"init": source, "pairs": len(table), "rows": rows}
        md += _markdown(kind, source, rows)
    thresholds = (
        recall.config_thresholds(cfg.eval)
        if recall_thresholds is None
        else recall.check_thresholds(recall_thresholds, "recall_thresholds")
    )
    result["run_names"] = {str(r): names[r] for r in runs}
    result["recall"] = recall.recall_section(
        {m: np.concatenate([a[m] for _, _, a in answered]) for m in answered[0][2]},
        np.concatenate([t for t, _, _ in answered]),
        np.concatenate([c for _, c, _ in answered]),
        runs,
        thresholds,
        unseen,
        recall.condition_names(graph.meta),
    )
    md += recall_markdown(result["recall"])
    if basin_pairs:
        result["basin"] = basin(refine_fn, params, data, by_kind["loc"][0], basin_pairs, cfg, stage.batch_size)
        md += [
            "## Basin (localization pairs, initial error = truth offset by +-a deg in theta and +-a/100 m in x "
            "and y, random signs)",
            "",
            "| theta offset (deg) | x, y offset (m) | success (< 1 px) |",
            "|---|---|---|",
        ]
        md += [f"| {b['theta_deg']:g} | {b['xy_m']:g} | {100 * b['success']:.1f} % |" for b in result["basin"]]
    if out:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        loc_table = by_kind["loc"][0]
        if len(loc_table):  # one test run gives VO pairs only: no localization pair to draw
            pick = loc_table[np.linspace(0, len(loc_table) - 1, 3).astype(int)]
            result["alignment_figure"] = alignment_figure(
                refine_fn,
                params,
                data,
                pick,
                _initial(graph, cfg, pick, None, 5)[0],
                out / "alignment.png",
                batch_size=stage.batch_size,
            )
        atomic.write_text(out / "refine.json", json.dumps(result, indent=2))
        atomic.write_text(out / "refine.md", "\n".join(md) + "\n")
        evaluation = Path(predictions).parent if isinstance(predictions, (str, Path)) else None
        if evaluation is not None and (evaluation / "rmse.json").is_file():
            result["report"] = str(system_report.update(evaluation, refine=out))
    return result


def _truth_row(exact_target, sel, target, init, refined, base) -> dict:
    """A refine.json row's RMSE against the truth labels of its pairs (evaluation.truth): the first stage, the
    refinement, the written labels themselves and, on the pairs it answered, the baseline beside the refinement."""
    t = exact_target[sel]
    out = {
        "first_stage": _rmse(init[sel] - t),
        "refined": _rmse(refined[sel] - t),
        "labels": _rmse(target[sel] - t),
    }
    if base is not None:
        both = sel & np.isfinite(base).all(1)
        t = exact_target[both]
        out["on_baseline_pairs"] = {
            "n": int(both.sum()),
            "baseline": _rmse(base[both] - t),
            "refined": _rmse(refined[both] - t),
        }
    return out


def _task(cfg, task: str):
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, task=task))


def basin(refine_fn, params, data: RefineData, table: np.ndarray, n: int, cfg, batch_size: int) -> list[dict]:
    """Success rate (median reprojection error < SUCCESS_PX) against the initial error on n evenly spaced pairs,
    refined batch_size pairs at a time."""
    table = table[np.linspace(0, len(table) - 1, min(n, len(table))).astype(int)]
    lab = sampling.labels(table)
    rng = np.random.default_rng([cfg.train.seed, 99])
    inits = []
    for deg in BASINS_DEG:
        signs = rng.choice([-1.0, 1.0], size=lab.shape)
        off = signs * np.array([deg / 10 * 0.1, deg / 10 * 0.1, np.deg2rad(deg)])  # 10 deg <-> 0.1 m
        inits.append((lab + off).astype(np.float32))
    # every offset's rows as one table: the pairs' keyframes through the features once
    results = refine_fn.tables(params, data, [(table, init) for init in inits], batch_size)
    out = []
    for deg, res in zip(BASINS_DEG, results):
        med = pair_errors(data.cam, data.batch(table, np.arange(len(table)), res["xi"]), res["xi"])
        out.append(
            {
                "theta_deg": deg,
                "xy_m": deg / 100,
                "success": float(np.mean(np.nan_to_num(med, nan=1e9) < SUCCESS_PX)),
                "n": len(table),
            }
        )
    return out


@jax.jit
def _projected(cam, xi: jax.Array, points: jax.Array) -> jax.Array:
    """Pixels [..., B, N, 2] of taught points [B, N, 3] under poses xi [..., B, 3] (T_tgt_src)."""
    points = jnp.broadcast_to(points, xi.shape[:-1] + points.shape[-2:])
    return project(cam, apply_pose(se2_invert(xi), points))[0]


def alignment_figure(
    refine_fn,
    params,
    data: RefineData,
    table: np.ndarray,
    init: np.ndarray,
    path: Path,
    scale: int = 4,
    batch_size: int | None = None,
) -> dict:
    """A PNG per pair side by side (live left image, enlarged): the taught points projected under the initial pose
    (red), the refined one (green) and the true one (white dots); returns the pairs' median errors (px).
    batch_size: the refinement's batch shape (the table's one, compiled already; default len(table))."""
    res = refine_table(refine_fn, params, data, table, init, batch_size or len(table))
    batch = data.batch(table, np.arange(len(table)), init)
    poses = np.stack([init, res["xi"], batch["labels"]]).astype(np.float32)  # [3, B, 3]
    uv_all = np.asarray(_projected(data.cam, poses, batch["points"]))  # [3, B, N, 2]
    before, after = (pair_errors(data.cam, batch, xi) for xi in (init, res["xi"]))
    tiles, errs = [], []
    for i in range(len(table)):
        img = cv2.resize(
            cv2.cvtColor(batch["live"][i], cv2.COLOR_RGB2BGR), None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST
        )
        for uv, colour, r in zip(uv_all[:, i], ((0, 0, 255), (0, 255, 0), (255, 255, 255)), (3, 3, 1)):
            for u, v in uv[batch["valid"][i]]:
                if np.isfinite(u) and np.isfinite(v):
                    cv2.circle(img, (int(round((u + 0.5) * scale)), int(round((v + 0.5) * scale))), r, colour, -1)
        tiles.append(img)
        errs.append({"init_px": float(before[i]), "refined_px": float(after[i])})
    cv2.imwrite(str(path), np.concatenate(tiles, axis=1))
    return {"pairs": errs}


def pooled_lines(result: dict) -> list[str]:
    """One line per kind: pooled skill of the first stage and of the refinement."""
    out = []
    for kind, k in result["kinds"].items():
        r = k["rows"][-1]
        s0, s1 = r["skill_first_stage"], r["skill_refined"]
        out.append(
            f"pooled {kind} skill ({r['n']} pairs): first stage x {_f(s0['x_m'])}, y {_f(s0['y_m'])}, "
            f"θ {_f(s0['theta_deg'])} -> refined x {_f(s1['x_m'])}, y {_f(s1['y_m'])}, "
            f"θ {_f(s1['theta_deg'])}"
        )
    return out


def _f(v, fmt=".3f"):
    return "-" if v is None else format(v, fmt)


def _markdown(kind, source, rows) -> list[str]:
    has_base, has_truth = "on_baseline_pairs" in rows[0], "truth" in rows[0]
    lines = [
        f"## {kind} ({rows[-1]['n']} pairs; initial poses: {source})",
        "",
        "| cell | n | first stage RMSE x / y / θ° | refined RMSE x / y / θ° | skill first | skill refined "
        "| refine failed |"
        + (" baseline coverage | on baseline's pairs: baseline / refined |" if has_base else "")
        + (" against the truth: first stage / refined | labels against the truth |" if has_truth else ""),
        "|---|---|---|---|---|---|---|" + ("---|---|" if has_base else "") + ("---|---|" if has_truth else ""),
    ]
    for r in rows:

        def tri(d):
            return f"{_f(d['x_m'])} / {_f(d['y_m'])} / {_f(d['theta_deg'], '.2f')}"

        line = (
            f"| {r['cell']} | {r['n']} | {tri(r['first_stage'])} | {tri(r['refined'])} | "
            f"{tri(r['skill_first_stage'])} | {tri(r['skill_refined'])} | {r['refine_failed']} |"
        )
        if has_base:
            b = r["on_baseline_pairs"]
            line += (
                f" {100 * r['baseline_coverage']:.0f} % | {tri(b['baseline'])} vs {tri(b['refined'])} (n {b['n']}) |"
            )
        if has_truth:
            t = r["truth"]
            line += f" {tri(t['first_stage'])} vs {tri(t['refined'])} | {tri(t['labels'])} |"
        lines.append(line)
    p = rows[-1]
    lines += [
        "",
        f"Pooled median absolute error x / y / θ°: first stage {_tri(p['median_abs_first_stage'])}, "
        f"refined {_tri(p['median_abs_refined'])}.",
    ]
    return lines + [""]


def recall_markdown(section: dict) -> list[str]:
    """refine.md's recall: each method's pooled recall, and by condition pair when the dataset names them."""
    keys = [th["key"] for th in section["thresholds"]]
    labels = [tables.threshold_label(th) for th in section["thresholds"]]
    lines = ["## Recall at pose-error thresholds (first stage, refined, baseline)", ""]
    lines += tables.md_table(
        ["method", "pairs", "n"] + labels,
        [
            [m, which, str(p["n"])] + [tables.pct(p["recall"][k], 1) for k in keys]
            for m, which, p in tables.recall_pools(section)
        ],
    )
    if section.get("by_condition"):
        lines += ["", "Localization cells by condition pair (mean over each pair's cells):", ""]
        lines += tables.md_table(
            ["conditions", "in training", "cells", "method"] + labels,
            [
                [g["condition_pair"], tables.SEEN[g["unseen"]], str(g["cells"]), m] + [tables.pct(r[k]) for k in keys]
                for g in section["by_condition"]
                for m, r in g["recall"].items()
            ],
        )
    return lines + [""]


def _tri(d):
    return f"{_f(d['x_m'], '.4f')} / {_f(d['y_m'], '.4f')} / {_f(d['theta_deg'], '.3f')}"
