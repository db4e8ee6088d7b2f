"""The paper's path-following experiment: VO propagation, teach-keyframe choice in a window, localization, fusion.

The algorithm is `follow_path` (networks passed in as arrays/callables, so a test can feed it perfect ones);
`follow` loads the two workdirs, runs it and writes follow.json and the figures. It never trains anything.
"""

from __future__ import annotations

if __name__ == "__main__":
    # As a command: the CPU XLA flags (and XLA's log level) before jax is imported. A library import changes nothing.
    from deepmel_jax import xla as _xla

    _xla.configure_cpu_flags()

import argparse
import contextlib
import json
import sys
from pathlib import Path
from typing import Callable

import numpy as np

from . import baseline, geometry, inference, metrics, report, sampling, trajectories, workdirs
from .errors import ConfigError, DeepMELError
from .pipeline import Pipeline, load_batch

INITIAL_ESTIMATE = ("ground truth: the graph's relative pose from the first live keyframe to the teach keyframe "
                    "localized to the same teach vertex (the paper starts from a known first localization)")


def fuse(propagated: np.ndarray, localized: np.ndarray, weight_loc: float) -> np.ndarray:
    """Weighted average of planar poses [..., 3]: x, y linearly, theta on the circle (atan2 of weighted sin, cos)."""
    p = np.asarray(propagated, np.float64)
    q = np.asarray(localized, np.float64)
    w = float(weight_loc)
    xy = (1.0 - w) * p[..., :2] + w * q[..., :2]
    s = (1.0 - w) * np.sin(p[..., 2]) + w * np.sin(q[..., 2])
    c = (1.0 - w) * np.cos(p[..., 2]) + w * np.cos(q[..., 2])
    return np.concatenate([xy, np.arctan2(s, c)[..., None]], axis=-1)


def teach_window(graph, teach_run: int, window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidates around each teach keyframe: (index [n, 2w+1], valid [n, 2w+1], T_{cand, c} planar [n, 2w+1, 3]).

    The teach experience's own motion between its keyframes (the map), from the graph in one vectorised call.
    On a closed-loop route indices wrap around: a repeat that drives the whole loop ends where it began, so its
    last keyframes neighbour its first. A wrapped candidate that is not near costs nothing: its relative pose
    comes from the graph, so it is simply not the nearest.
    """
    poses = graph.poses(teach_run)
    n = len(poses)
    offsets = np.arange(-window, window + 1)
    idx = np.arange(n)[:, None] + offsets[None, :]
    wrap = graph.closed_loop
    if wrap:
        valid = np.ones_like(idx, bool)
        idx = idx % n
    else:
        valid = (idx >= 0) & (idx < n)
        idx = np.clip(idx, 0, n - 1)
    a = np.stack([np.full(idx.size, teach_run), np.repeat(poses, len(offsets))], 1)
    b = np.stack([np.full(idx.size, teach_run), poses[idx.reshape(-1)]], 1)
    rel = geometry.se3_to_xytheta(graph.relative_transforms(a, b)).reshape(n, len(offsets), 3)
    return idx, valid, rel


def ground_truth_teach(graph, repeat_run: int, teach_run: int) -> np.ndarray:
    """Per live keyframe of `repeat_run` (in order), the index into graph.poses(teach_run) of the teach keyframe
    the test-time pairs match it with (same teach vertex, or the nearest along the chain)."""
    return np.searchsorted(graph.poses(teach_run), sampling.matched_poses(graph, repeat_run, teach_run))


def follow_path(graph, teach_run: int, repeat_run: int, vo_steps: np.ndarray,
                localize: Callable[[int, int], np.ndarray], window: int, weight_loc: float) -> dict:
    """Follow `repeat_run` (live) along `teach_run`; returns per-step arrays (keyframes 1..n-1 of the live run).

    vo_steps [n-1, 3]: the VO network's T_{k, k-1} (x_m, y_m, theta_rad) for consecutive live keyframes.
    localize(k, c) -> [3]: the localizer's T_{(teach, c), (live, k)} for live index k, teach index c, or None for no
    estimate (then the step keeps the propagated pose and `localized` holds NaN).
    Step k: propagate the last fused T_{c, k-1} by VO to T_{c, k}, move it to every teach keyframe c' within
    `window` of c through the teach chain, pick the c' with the smallest propagated translation, localize against
    it, and fuse (weight_loc on the localization).
    """
    live = graph.poses(repeat_run)
    teach = graph.poses(teach_run)
    n = len(live)
    if n < 2:
        raise ConfigError(f"run {repeat_run} has {n} keyframe(s); path following needs at least 2")
    vo_steps = np.asarray(vo_steps, np.float64).reshape(-1, 3)
    if len(vo_steps) != n - 1:
        raise ValueError(f"vo_steps has {len(vo_steps)} rows for {n} live keyframes")
    gt_c = ground_truth_teach(graph, repeat_run, teach_run)
    cand_idx, cand_valid, cand_rel = teach_window(graph, teach_run, window)

    def gt_rel(k_idx: np.ndarray, c_idx: np.ndarray) -> np.ndarray:
        a = np.stack([np.full(len(k_idx), repeat_run), live[k_idx]], 1)
        b = np.stack([np.full(len(c_idx), teach_run), teach[c_idx]], 1)
        return geometry.se3_to_xytheta(graph.relative_transforms(a, b))

    c = int(gt_c[0])
    est = gt_rel(np.array([0]), np.array([c]))[0]  # T_{c, live 0}: the initial estimate
    chosen = np.empty(n - 1, np.int64)
    prop = np.empty((n - 1, 3))
    loc = np.empty((n - 1, 3))
    fused = np.empty((n - 1, 3))
    for k in range(1, n):
        p = geometry.se2_compose(est, geometry.se2_invert(vo_steps[k - 1]))  # T_{c, k}
        cands = geometry.se2_compose(cand_rel[c], p[None])  # T_{c', k} for every candidate c'
        dist = np.where(cand_valid[c], np.hypot(cands[:, 0], cands[:, 1]), np.inf)
        o = int(np.argmin(dist))
        c = int(cand_idx[c, o])
        prop[k - 1] = cands[o]
        z = localize(k, c)
        if z is None:  # no estimate (a classical localizer's failure): carry on with VO alone, and say so
            loc[k - 1] = np.nan
            fused[k - 1] = est = cands[o]
        else:
            loc[k - 1] = np.asarray(z, np.float64)
            fused[k - 1] = est = fuse(cands[o], loc[k - 1], weight_loc)
        chosen[k - 1] = c
    target = gt_rel(np.arange(1, n), chosen)
    return {"live_pose": live[1:], "chosen_teach_index": chosen, "chosen_teach_pose": teach[chosen],
            "gt_teach_index": gt_c[1:], "gt_teach_pose": teach[gt_c[1:]], "propagated": prop, "localized": loc,
            "fused": fused, "target": target}


def summarize(path: dict, teach_run: int, repeat_run: int, names: dict, window: int, weight_loc: float,
              num_teach_keyframes: int | None = None, loop: bool = False) -> dict:
    differs = path["chosen_teach_index"] != path["gt_teach_index"]
    has_loc = np.isfinite(path["localized"]).all(axis=1)
    off = np.abs(path["chosen_teach_index"] - path["gt_teach_index"])
    if loop and num_teach_keyframes:
        off = np.minimum(off, num_teach_keyframes - off)
    return {
        "teach": int(teach_run), "repeat": int(repeat_run),
        "teach_name": names[teach_run], "repeat_name": names[repeat_run],
        "n": int(len(path["target"])),
        "initial_estimate": INITIAL_ESTIMATE,
        "window": int(window), "weight_loc": float(weight_loc), "weight_propagated": round(1.0 - float(weight_loc), 12),
        "rmse_loc": metrics.error_rmse(path["localized"][has_loc], path["target"][has_loc]),
        "localization_failures": int((~has_loc).sum()),
        "rmse_fused": metrics.error_rmse(path["fused"], path["target"]),
        "rmse_propagated": metrics.error_rmse(path["propagated"], path["target"]),
        "teach_choice_differs": int(differs.sum()),
        "teach_choice_differs_fraction": float(differs.mean()) if len(differs) else 0.0,
        # how far off, in the teach run's keyframes: ties between neighbours give 1, getting lost gives more
        "teach_choice_offset_mean": float(off.mean()) if len(off) else 0.0,
        "teach_choice_offset_max": int(off.max()) if len(off) else 0,
        "units": "x_m, y_m in metres; theta_deg in degrees; against the ground truth to the chosen teach keyframe",
    }


def in_teach_frame(graph, teach_run: int, path: dict) -> dict[str, np.ndarray]:
    """The followed path as one trajectory in the first teach keyframe's frame: T_{0,k} = T_{0,c} T_{c,k} for the
    fused estimate, localization alone and the ground truth (each relative to the chosen teach keyframe c)."""
    teach = graph.poses(teach_run)
    c = path["chosen_teach_pose"]
    a = np.stack([np.full(len(c), teach_run), c], 1)
    b = np.stack([np.full(len(c), teach_run), np.full(len(c), teach[0])], 1)
    T_0_c = geometry.se3_to_xytheta(graph.relative_transforms(a, b))
    return {k: geometry.se2_compose(T_0_c, path[k]) for k in ("fused", "localized", "target")}


def write_trajectories(out: Path, graph, teach_run: int, repeat_run: int, path: dict) -> dict[str, str]:
    """out/trajectories/follow_{fused,loc}_{est,gt}.{tum,kitti}: the followed paths for evo, in the teach frame."""
    traj = in_teach_frame(graph, teach_run, path)
    t_ns = graph.timestamps_ns(repeat_run, path["live_pose"])
    files = {}
    for stem, key in (("follow_fused", "fused"), ("follow_loc", "localized")):
        ok = np.isfinite(traj[key]).all(axis=1)  # localization alone: only the keyframes it gave an estimate for
        if not ok.any():
            continue
        written = trajectories.write_trajectory_pair(out / "trajectories", stem, t_ns[ok], traj[key][ok],
                                                     traj["target"][ok])
        files.update({f"{stem}_{k}": str(v) for k, v in written.items()})
    return files


def write_figures(out: Path, path: dict, summary: dict) -> dict[str, bytes]:
    title = (f"Path following: live {summary['repeat_name']} (run {summary['repeat']}) on teach "
             f"{summary['teach_name']} (run {summary['teach']})")
    figs = {"follow_path.png": report.fig_along_path(
        {"localization alone": path["localized"], "fused": path["fused"]}, path["target"], title,
        out / "follow_path.png")}
    groups = {}
    for label, key in (("localization alone", "localized"), ("fused", "fused")):
        d = path[key] - path["target"]
        groups[label] = (d[:, 1], np.degrees(geometry.wrap_angle(d[:, 2])))
    figs["follow_cdf.png"] = report.fig_error_cdf(groups, out / "follow_cdf.png",
                                                  title="Path following: cumulative distribution of errors")
    return figs


def default_pair(graph, cfg) -> tuple[int, int]:
    """(teach, repeat): the first two test runs of the config's split."""
    runs = sampling.test_runs(graph, cfg.data)
    if len(runs) < 2:
        raise ConfigError("path following needs two runs: pass --teach and --repeat")
    return runs[0], runs[1]


def network_localizer(graph, model, params, pipe: Pipeline, teach_run: int, repeat_run: int) -> Callable:
    """localize(k, c) with the localization network: one fixed-shape call per step (the teach keyframe chosen at
    that step decides the pair)."""
    live, teach = graph.poses(repeat_run), graph.poses(teach_run)
    one = np.zeros(1, dtype=sampling.PAIR_DTYPE)

    def localize(k: int, c: int) -> np.ndarray:
        one[0] = (repeat_run, live[k], teach_run, teach[c], 0.0, 0.0, 0.0)
        batch = load_batch(pipe.cache, one, np.zeros(1, np.int64))
        return inference.predict(model, params, batch["images"])[0]

    return localize


def follow(vo_workdir, loc_workdir=None, teach_run=None, repeat_run=None, data_root=None, out=None,
           progress: bool = True, localizer: str = "network", features: str = "sift", calibration=None) -> dict:
    """Run path following of `repeat_run` along `teach_run` with the VO network and a localizer; write `out`.

    localizer: "network" (the localization network of `loc_workdir`) or "baseline" (the classical stereo-feature
    pipeline, `features` sift|orb, calibration from dataset.json or the named preset). Returns the follow.json dict
    plus "out". With teach_run/repeat_run None, the first two test runs are used.
    """
    if localizer not in ("network", "baseline"):
        raise ConfigError(f"--localizer: expected network or baseline, got {localizer!r}")
    if localizer == "network" and loc_workdir is None:
        raise ConfigError("--loc WORKDIR is needed with the network localizer (or pass --localizer baseline)")
    vo_cfg, loc_cfg, graph = workdirs.read_network_pair(vo_workdir, loc_workdir if localizer == "network" else None,
                                                        data_root)
    cfg = loc_cfg or vo_cfg  # the follow window and weights, and the data
    if teach_run is None or repeat_run is None:
        teach_run, repeat_run = default_pair(graph, cfg)
    teach_run, repeat_run = int(teach_run), int(repeat_run)
    if teach_run == repeat_run:
        raise ConfigError(f"--teach and --repeat are both run {teach_run}; path following needs two runs")
    graph.run(teach_run), graph.run(repeat_run)
    window = cfg.eval.follow_window
    weight_loc = cfg.eval.follow_weight_loc
    if window < 0 or not 0.0 <= weight_loc <= 1.0:
        raise ConfigError(f"eval.follow_window must be >= 0 and eval.follow_weight_loc in [0, 1]; "
                          f"got {window} and {weight_loc}")
    calib = baseline.load_calibration(graph.root, calibration) if loc_cfg is None else None
    vo_model, vo_params, _ = inference.load(vo_workdir)
    loc = inference.load(loc_workdir) if loc_cfg is not None else None
    home = Path(loc_workdir) if loc is not None else Path(vo_workdir)
    out = Path(out) if out else home / (f"follow_{repeat_run}_on_{teach_run}" + ("" if loc else "_baseline"))
    out.mkdir(parents=True, exist_ok=True)

    # every VO step of the live run in one batched pass: it does not depend on the teach keyframes chosen
    vo_table = sampling.vo_pairs(graph, [repeat_run])
    with Pipeline(graph, vo_cfg) as pipe:
        vo_steps = inference.predict_table(vo_model, vo_params, pipe, vo_table)
    live = graph.poses(repeat_run)
    if len(vo_table) != len(live) - 1 or np.any(vo_table["src_pose"] != live[:-1]):
        raise ConfigError(f"run {repeat_run}: its VO pairs are not consecutive keyframes in order")

    with contextlib.ExitStack() as stack:
        if loc is not None:
            pipe = stack.enter_context(Pipeline(graph, loc[2]))
            localize = network_localizer(graph, loc[0], loc[1], pipe, teach_run, repeat_run)
        else:
            localize = baseline.make_localizer(graph, calib, teach_run, repeat_run,
                                               baseline.BaselineParams(features=features))
        path = follow_path(graph, teach_run, repeat_run, vo_steps, localize, window, weight_loc)

    names = {teach_run: graph.run_name(teach_run), repeat_run: graph.run_name(repeat_run)}
    summary = summarize(path, teach_run, repeat_run, names, window, weight_loc, len(graph.poses(teach_run)),
                        graph.closed_loop)
    summary["localizer"] = "network" if loc is not None else f"baseline ({features})"
    summary["vo"] = str(Path(vo_workdir).resolve())
    summary["loc"] = str(Path(loc_workdir).resolve()) if loc is not None else None
    summary["data_root"] = str(graph.root)
    summary["trajectories"] = write_trajectories(out, graph, teach_run, repeat_run, path)
    (out / "follow.json").write_text(json.dumps(summary, indent=2) + "\n")
    np.savez_compressed(out / "follow.npz", **path)
    write_figures(out, path, summary)
    if progress:
        f, lo = summary["rmse_fused"], summary["rmse_loc"]
        print(f"[follow] {summary['n']} keyframes ({summary['localizer']}); y RMSE fused {f['y_m']:.4f} m vs loc "
              f"{lo['y_m']:.4f} m; θ fused {f['theta_deg']:.3f}° vs loc {lo['theta_deg']:.3f}°; "
              f"{summary['localization_failures']} without a localization; wrote {out / 'follow.json'}", flush=True)
    return {**summary, "out": str(out)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deepmel_jax.follow", description=__doc__)
    p.add_argument("--vo", required=True, metavar="WORKDIR", help="workdir of the trained VO network")
    p.add_argument("--loc", default=None, metavar="WORKDIR", help="workdir of the trained localization network")
    p.add_argument("--localizer", choices=("network", "baseline"), default="network",
                   help="localize with the network (--loc) or the classical stereo-feature baseline")
    p.add_argument("--features", choices=("sift", "orb"), default="sift", help="the baseline's features")
    p.add_argument("--calibration", default=None, choices=sorted(baseline.CALIBRATIONS),
                   help="the baseline's published rig calibration for real data without dataset.json")
    p.add_argument("--teach", type=int, default=None, metavar="RUN", help="run used as the teach experience")
    p.add_argument("--repeat", type=int, default=None, metavar="RUN", help="run followed live")
    p.add_argument("--data", default=None, metavar="DIR", help="dataset root (default: the workdirs' config data)")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder")
    args = p.parse_args(argv)
    try:
        res = follow(args.vo, args.loc, args.teach, args.repeat, data_root=args.data, out=args.out,
                     localizer=args.localizer, features=args.features, calibration=args.calibration)
    except DeepMELError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({k: res[k] for k in ("teach", "repeat", "n", "localizer", "rmse_loc", "rmse_fused",
                                          "localization_failures", "teach_choice_differs_fraction",
                                          "teach_choice_offset_mean")}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
