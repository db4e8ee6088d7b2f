"""The offline commands of path following: `follow` (one teach/repeat pair of a dataset, with the network, the
classical baseline or the refinement as its source) and `follow_all` (every ordered pair of the test or validation
runs, one integrity table). They load the workdirs, run the loop and write follow.json, follow.npz, the figures and
the trajectories; they never train anything.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np

from ... import atomic
from ...config import EvalConfig, apply_overrides
from ...data import sampling, workdirs
from ...errors import ConfigError
from ...nets import inference
from .. import integrity
from .follower import Follower
from .fusion import median_step_m
from .loop import check_settings, initial_estimate, path_arrays
from .sources import Leg, RefineCache, Source, make_source
from .summary import all_pairs_markdown, fmt, pair_row, summarize, write_figures, write_trajectories


def detection_settings(gates: EvalConfig) -> dict:
    """The eval.follow_* settings of the detection and recovery, as follow.json records them."""
    keys = (
        "follow_gate_m",
        "follow_gate_deg",
        "follow_max_teach_distance_m",
        "follow_lost_after",
        "follow_recovery",
        "follow_search_window",
        "follow_search_stride",
        "follow_relocalize_support",
    )
    return {k.removeprefix("follow_"): getattr(gates, k) for k in keys}


def bound_settings(gates: EvalConfig, fused_available: bool) -> dict:
    """How the status's bound was formed, as follow.json's integrity records it: the eval.follow_* settings of the
    bound, and the one it rested on ("fused" needs both networks' variances, else the localization's own)."""
    used = gates.follow_protection if fused_available else "localization"
    return {
        "protection": gates.follow_protection,
        "protection_used": used,
        **(
            {
                "vo_walk": list(gates.follow_vo_walk),
                "shadow": gates.follow_shadow,
                "observed_coupling": gates.follow_observed_coupling,
            }
            if used == "fused"
            else {}
        ),
    }


def default_pair(graph, cfg) -> tuple[int, int]:
    """(teach, repeat): the first two test runs of the config's split."""
    runs = sampling.test_runs(graph, cfg.data)
    if len(runs) < 2:
        raise ConfigError("path following needs two runs: pass --teach and --repeat")
    return runs[0], runs[1]


def open_leg(
    vo_workdir,
    loc_workdir,
    teach_run,
    repeat_run,
    data_root,
    overrides: Sequence[str],
    cache: RefineCache,
    variance_scales: dict | None,
) -> Leg:
    """Both workdirs' configs (`overrides`: eval.* settings over them) and the graph, the pair (default: the first
    two test runs), checked, and the VO network loaded."""
    for text in overrides:
        if not text.startswith("eval."):
            raise ConfigError(f"--set {text!r}: follow takes eval.* settings only (the networks are trained)")
    vo_cfg, loc_cfg, graph = workdirs.read_network_pair(vo_workdir, loc_workdir, data_root)
    cfg = loc_cfg or vo_cfg  # the follow window, weights and gates, and the data
    apply_overrides(vo_cfg, overrides)
    if loc_cfg is not None:
        apply_overrides(loc_cfg, overrides)
    if teach_run is None or repeat_run is None:
        teach_run, repeat_run = default_pair(graph, cfg)
    teach_run, repeat_run = int(teach_run), int(repeat_run)
    if teach_run == repeat_run:
        raise ConfigError(f"--teach and --repeat are both run {teach_run}; path following needs two runs")
    graph.run(teach_run), graph.run(repeat_run)
    check_settings(cfg.eval)
    return Leg(
        graph,
        teach_run,
        repeat_run,
        vo_cfg,
        loc_cfg,
        Path(vo_workdir),
        Path(loc_workdir) if loc_workdir is not None else None,
        inference.load(vo_workdir),
        cache,
        dict(variance_scales or {}),
    )


def follow_leg(leg: Leg, source: Source) -> tuple[dict, dict]:
    """(follow.npz's arrays, follow.json's dict without the trajectories) of one recorded pair: a Follower of it,
    stepped keyframe by keyframe, its VO computed for the whole run in batches (it does not depend on the teach
    keyframes chosen); the first keyframe's estimate is the ground truth (the paper's known first localization)."""
    cfg, graph = leg.cfg, leg.graph
    n = len(graph.poses(leg.repeat_run))
    if n < 2:
        raise ConfigError(f"run {leg.repeat_run} has {n} keyframe(s); path following needs at least 2")
    odometry = source.odometry()
    gt_c, c, est = initial_estimate(graph, leg.teach_run, leg.repeat_run)
    with Follower.recorded(leg, source, odometry, median_step_m(odometry.steps), (c, est)) as follower:
        steps = [follower.step_recorded().step for _ in range(n)][1:]
    path = path_arrays(
        graph, leg.teach_run, leg.repeat_run, gt_c, steps, odometry.variance is not None, follower.fusion
    )
    names = {r: graph.run_name(r) for r in (leg.teach_run, leg.repeat_run)}
    num_teach = len(graph.poses(leg.teach_run))
    limits = integrity.Limits.of(cfg.eval)
    summary = summarize(
        path,
        leg.teach_run,
        leg.repeat_run,
        names,
        cfg.eval.follow_window,
        follower.fusion,
        num_teach,
        graph.closed_loop,
        limits,
    )
    records = source.records()
    summary["integrity"].update(records.pop("integrity"))
    fused_available = odometry.variance is not None and follower.localizer.variance is not None
    summary["integrity"]["bound"] = bound_settings(cfg.eval, fused_available)
    summary["detection"] = detection_settings(cfg.eval)
    summary["localizer"] = source.name
    summary["vo"] = str(leg.vo_workdir.resolve())
    summary["loc"] = str(leg.loc_workdir.resolve()) if leg.loc_workdir is not None else None
    summary["data_root"] = str(graph.root)
    summary.update(records)
    return path, summary


def write_follow(out: Path, leg: Leg, path: dict, summary: dict) -> None:
    """out/follow.json (with the trajectories written), out/follow.npz and the figures."""
    graph = leg.graph
    summary["trajectories"] = write_trajectories(out, graph, leg.teach_run, leg.repeat_run, path)
    atomic.write_text(out / "follow.json", json.dumps(summary, indent=2) + "\n")
    with atomic.replacing(out / "follow.npz") as tmp:
        np.savez_compressed(tmp, **path)
    write_figures(out, path, summary, len(graph.poses(leg.teach_run)), graph.closed_loop)


def print_follow(summary: dict, out: Path, recovery: bool) -> None:
    f, lo = summary["rmse_fused"], summary["rmse_loc"]
    print(
        f"[follow] {summary['n']} keyframes ({summary['localizer']}); y RMSE fused {fmt(f['y_m'], '.4f')} m vs "
        f"loc {fmt(lo['y_m'], '.4f')} m; θ fused {fmt(f['theta_deg'], '.3f')}° vs loc "
        f"{fmt(lo['theta_deg'], '.3f')}°; "
        f"{summary['localization_failures']} without a localization; wrote {out / 'follow.json'}",
        flush=True,
    )
    sc, it = summary["status_counts"], summary["integrity"]
    print(
        f"[follow] status: {sc['tracking']} tracking, {sc['uncertain']} uncertain, {sc['lost']} lost; "
        f"{summary['relocalizations']} relocalization(s) (eval.follow_recovery={recovery})",
        flush=True,
    )
    print(
        f"[follow] integrity: availability {it['availability']:.1%}, {integrity.hmi_text(it)} "
        f"at alert limits {it['alert_lateral_m']} m / {it['alert_heading_deg']}° / "
        f"{it['alert_along_keyframes']} keyframe(s)",
        flush=True,
    )


def follow(
    vo_workdir,
    loc_workdir=None,
    teach_run=None,
    repeat_run=None,
    data_root=None,
    out=None,
    progress: bool = True,
    localizer: str = "network",
    features: str = "sift",
    calibration=None,
    overrides: Sequence[str] = (),
    variance_scales: dict | None = None,
    refine=None,
    refine_cache: RefineCache | None = None,
) -> dict:
    """Run path following of `repeat_run` along `teach_run` with the VO network and a localizer; write `out`.

    localizer: "network" (the localization network of `loc_workdir`) or "baseline" (the classical stereo-feature
    pipeline, `features` sift|orb, calibration from dataset.json or the named preset). Returns the follow.json dict
    plus "out". With teach_run/repeat_run None, the first two test runs are used.
    `overrides`: `eval.key=value` settings over the workdirs' own (e.g. eval.follow_recovery=true).
    variance_scales: {"loc": [3], "vo": [3]}, the variance heads' validation calibrations (variance_scale) when
    already known (follow_all).
    refine: a refinement's workdir (train --task refine): the network's localizations and VO steps refined and
    fused by their calibrated covariance (sources.RefinedSource); eval.follow_fusion is not used then.
    refine_cache: a RefineCache holding what earlier pairs of the same command loaded and computed (follow_all).
    """
    if localizer not in ("network", "baseline"):
        raise ConfigError(f"--localizer: expected network or baseline, got {localizer!r}")
    if localizer == "network" and loc_workdir is None:
        raise ConfigError("--loc WORKDIR is needed with the network localizer (or pass --localizer baseline)")
    if refine is not None and localizer != "network":
        raise ConfigError("--refine refines the localization network's answers: it needs --localizer network")
    cache = refine_cache if refine_cache is not None else RefineCache()
    loc_workdir = loc_workdir if localizer == "network" else None
    leg = open_leg(vo_workdir, loc_workdir, teach_run, repeat_run, data_root, overrides, cache, variance_scales)
    source = make_source(leg, localizer, features, calibration, refine)
    home = Path(loc_workdir) if loc_workdir is not None else Path(vo_workdir)
    suffix = "" if loc_workdir is not None else "_baseline"
    out = Path(out) if out else home / f"follow_{leg.repeat_run}_on_{leg.teach_run}{suffix}"
    out.mkdir(parents=True, exist_ok=True)
    path, summary = follow_leg(leg, source)
    write_follow(out, leg, path, summary)
    if progress:
        print_follow(summary, out, leg.cfg.eval.follow_recovery)
    return {**summary, "out": str(out)}


def follow_all(
    vo_workdir,
    loc_workdir,
    data_root=None,
    out=None,
    progress: bool = True,
    overrides: Sequence[str] = (),
    refine=None,
    repeats: Sequence[int] | None = None,
    split: str = "test",
) -> dict:
    """Follow every ordered (teach, repeat) pair of the config's test runs with both networks (each pair's own
    folder under `out`, default LOC/follow_all) and write one table of their integrity: follow_all.json and
    follow_all.md; `refine`: with that refinement (follow's), calibrated once; `repeats`: only the pairs whose live
    run is one of these (e.g. the runs of a held-out condition); `split` "val": the validation runs' pairs instead
    (where options are chosen). Returns the follow_all.json dict plus "out"."""
    if loc_workdir is None:
        raise ConfigError("follow --all needs --loc WORKDIR (it follows with the localization network)")
    if split not in ("test", "val"):
        raise ConfigError(f"follow --all --split {split!r}: 'test' or 'val'")
    _, loc_cfg, graph = workdirs.read_network_pair(vo_workdir, loc_workdir, data_root)
    runs = (
        sampling.test_runs(graph, loc_cfg.data) if split == "test" else sampling.split_runs(graph, loc_cfg.data)["val"]
    )
    if len(runs) < 2:
        raise ConfigError(f"follow --all needs two {split} runs or more; the config's split has {runs}")
    if repeats is not None:
        repeats = [int(r) for r in repeats]
        if not set(repeats) <= set(runs):
            raise ConfigError(f"--repeats {repeats}: not all among the {split} runs {runs}")
    out = Path(out) if out else Path(loc_workdir) / "follow_all"
    cache = RefineCache()
    pairs = [(t, r) for t in runs for r in runs if t != r and (repeats is None or r in repeats)]
    rows = follow_pairs(vo_workdir, loc_workdir, graph.root, out, pairs, overrides, refine, cache, progress)
    result = {
        "vo": str(Path(vo_workdir).resolve()),
        "loc": str(Path(loc_workdir).resolve()),
        "data_root": str(graph.root),
        "overrides": list(overrides),
        "split": split,
        "test_runs": [int(r) for r in runs],
        "repeats": repeats,
        "limits": {k: v for k, v in rows[0].items() if k.startswith(("alert_", "integrity_", "kappa"))},
        "pooled": pooled(rows),
        "pairs": rows,
    }
    if refine is not None:
        result["refine"] = {
            "workdir": str(Path(refine).resolve()),
            "calibration": {"loc": cache.loc_calibration, "vo": cache.vo_calibration},
            "vo_drift": [v["drift"] for v in cache.vo.values()],
        }
    out.mkdir(parents=True, exist_ok=True)
    atomic.write_text(out / "follow_all.json", json.dumps(result, indent=2) + "\n")
    atomic.write_text(out / "follow_all.md", all_pairs_markdown(result))
    if progress:
        p = result["pooled"]
        print(
            f"[follow --all] {len(rows)} pairs: {integrity.hmi_text(p)}, availability "
            f"{p['availability']:.1%} (lowest pair {p['availability_min']:.1%}); wrote "
            f"{out / 'follow_all.md'}",
            flush=True,
        )
    return {**result, "out": str(out)}


def follow_pairs(vo_workdir, loc_workdir, data_root, out: Path, pairs, overrides, refine, cache, progress) -> list:
    """follow() of each (teach, repeat) pair into out/{repeat}_on_{teach}, sharing `cache` and the variance heads'
    calibrations (computed by the first pair); their pair_row's."""
    rows, scales = [], {}
    for teach, repeat in pairs:
        res = follow(
            vo_workdir,
            loc_workdir,
            teach,
            repeat,
            data_root=data_root,
            out=out / f"{repeat}_on_{teach}",
            progress=False,
            overrides=overrides,
            variance_scales=scales,
            refine=refine,
            refine_cache=cache,
        )
        it = res["integrity"]
        for key, name in (("loc", "variance_scale"), ("vo", "vo_variance_scale")):  # computed once
            if name in it:
                scales[key] = np.array([it[name][k] for k in ("x", "y", "theta")])
        rows.append(pair_row(res))
        if progress:
            r = rows[-1]
            print(
                f"[follow --all] {r['repeat_name']} on {r['teach_name']}: availability "
                f"{r['availability']:.1%}, {r['hmi']} HMI of {r['n']}",
                flush=True,
            )
    return rows


def pooled(rows: list[dict]) -> dict:
    """follow_all.json's "pooled": HMI and availability over every pair's keyframes."""
    n = sum(r["n"] for r in rows)
    return {
        "pairs": len(rows),
        "n": n,
        **integrity.hmi_record(sum(r["hmi"] for r in rows), n),
        "availability": sum(r["tracking"] for r in rows) / n if n else 0.0,
        "availability_min": min(r["availability"] for r in rows),
    }
