"""The paper's path-following experiment: VO propagation, teach-keyframe choice in a window, localization, fusion;
plus a per-keyframe status (tracking / uncertain / lost) and, as an option, recovery by a wide search of the teach run.

The algorithm is `follow_path` (networks passed in as arrays/callables, so a test can feed it perfect or broken ones);
`follow` loads the two workdirs, runs it and writes follow.json and the figures. It never trains anything.
"""

from __future__ import annotations


import contextlib
import json
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .. import atomic, geometry
from . import baseline, report, trajectories
from ..nets import inference, metrics
from ..data import sampling, workdirs
from ..config import EvalConfig, apply_overrides
from ..errors import ConfigError
from ..data.pipeline import Pipeline, load_batch

INITIAL_ESTIMATE = ("ground truth: the graph's relative pose from the first live keyframe to the teach keyframe "
                    "localized to the same teach vertex (the paper starts from a known first localization)")


def fuse(propagated: np.ndarray, localized: np.ndarray, weight_loc) -> np.ndarray:
    """Weighted average of planar poses [..., 3]: x, y linearly, theta on the circle (atan2 of weighted sin, cos).
    weight_loc: the localization's weight, one for all DOF (the paper's 0.7) or one per DOF (x, y, theta)."""
    p = np.asarray(propagated, np.float64)
    q = np.asarray(localized, np.float64)
    w = np.broadcast_to(np.asarray(weight_loc, np.float64), (3,))
    xy = (1.0 - w[:2]) * p[..., :2] + w[:2] * q[..., :2]
    s = (1.0 - w[2]) * np.sin(p[..., 2]) + w[2] * np.sin(q[..., 2])
    c = (1.0 - w[2]) * np.cos(p[..., 2]) + w[2] * np.cos(q[..., 2])
    return np.concatenate([xy, np.arctan2(s, c)[..., None]], axis=-1)


def steady_state_gains(vo_rmse: np.ndarray, loc_rmse: np.ndarray, step_m: float) -> np.ndarray:
    """Per-DOF weights of the localization (x, y, theta) for eval.follow_fusion = "kalman".

    Each DOF as a scalar random walk observed every keyframe: process noise Q = the VO network's per-step error
    variance, measurement noise R = the localization network's; the steady-state prior variance solves
    P = P R / (P + R) + Q, i.e. P = (Q + sqrt(Q^2 + 4 Q R)) / 2, and the gain is K = Q / P. The heading error left
    after fusing, P_theta (1 - K_theta), turns a step of length step_m into a lateral error, so y's Q adds
    step_m^2 times it. vo_rmse, loc_rmse: (x_m, y_m, theta_rad) RMSE, e.g. from validation.
    """
    q = np.asarray(vo_rmse, np.float64) ** 2
    r = np.asarray(loc_rmse, np.float64) ** 2
    if q.shape != (3,) or r.shape != (3,) or not (np.all(q > 0) and np.all(r > 0) and np.isfinite(q + r).all()):
        raise ConfigError(f"kalman fusion needs positive, finite VO and localization RMSEs per DOF; got {vo_rmse} "
                          f"and {loc_rmse}")

    def prior(q, r):
        return (q + np.sqrt(q * q + 4.0 * q * r)) / 2.0

    p = prior(q, r)
    q = q.copy()
    q[1] += float(step_m) ** 2 * (p[2] - q[2])  # the posterior heading variance P (1 - K) = P - Q
    return q / prior(q, r)


def fusion_weights(cfg_eval: EvalConfig, vo_workdir, loc_workdir, vo_steps: np.ndarray):
    """The localization's fusion weight: eval.follow_weight_loc ("fixed"), or steady_state_gains [3] from both
    workdirs' validation RMSE and the live run's median VO step ("kalman"). "variance" has no fixed weight: follow
    passes follow_path its noise instead."""
    if cfg_eval.follow_fusion == "fixed":
        return float(cfg_eval.follow_weight_loc)
    if loc_workdir is None:
        raise ConfigError("eval.follow_fusion = \"kalman\" needs the localization network's validation RMSE; the "
                          "classical localizer has none (use eval.follow_fusion = \"fixed\")")
    why = "training has not finished; eval.follow_fusion = \"kalman\" takes its noise from it"
    step = float(np.median(np.hypot(vo_steps[:, 0], vo_steps[:, 1]))) if len(vo_steps) else 0.0
    return steady_state_gains(val_rmse(vo_workdir, why), val_rmse(loc_workdir, why), step)


def val_rmse(workdir, why: str) -> np.ndarray:
    """A workdir's validation RMSE (x_m, y_m, theta_rad) from summary.json; a ConfigError saying `why` it is
    needed when there is none."""
    v = workdirs.read_summary(workdir).get("val_rmse")
    if not v:
        raise ConfigError(f"{Path(workdir) / workdirs.SUMMARY_FILE}: no val_rmse ({why})")
    return np.array([v["x_m"], v["y_m"], np.radians(v["theta_deg"])])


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


STATUS_NAMES = ("tracking", "uncertain", "lost")
TRACKING, UNCERTAIN, LOST = range(3)


def pose_gap(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(translation m, |heading| deg) between planar poses a and b [..., 3] expressed in the same frame."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return (np.hypot(a[..., 0] - b[..., 0], a[..., 1] - b[..., 1]),
            np.degrees(np.abs(geometry.wrap_angle(a[..., 2] - b[..., 2]))))


def teach_in_first_frame(graph, teach_run: int) -> np.ndarray:
    """[n, 3] T_{0, c}: every teach keyframe in the first teach keyframe's frame, through the teach chain."""
    teach = graph.poses(teach_run)
    a = np.stack([np.full(len(teach), teach_run), teach], 1)
    b = np.stack([np.full(len(teach), teach_run), np.full(len(teach), teach[0])], 1)
    return geometry.se3_to_xytheta(graph.relative_transforms(a, b))


def search_candidates(c: int, n: int, search_window: int, stride: int, loop: bool) -> np.ndarray:
    """Teach indices a relocalization tries: every `stride`-th of the whole run (search_window 0) or of c's
    neighbourhood (wrapping on a loop route)."""
    if search_window <= 0:
        return np.arange(0, n, max(1, stride))
    idx = c + np.arange(-search_window, search_window + 1, max(1, stride))
    return np.unique(idx % n) if loop else np.unique(idx[(idx >= 0) & (idx < n)])


def relocalize(T_0_teach: np.ndarray, cands: np.ndarray, loc: np.ndarray, loc_before: np.ndarray,
               prior_0: np.ndarray, tol_m: float, tol_deg: float, max_dist_m: float, neighbours: int,
               min_support: int, num_teach: int, loop: bool) -> tuple[int, int] | None:
    """The most self-consistent candidate of a wide search, or None: (row into cands, its support).

    loc [m, 3]: the localization network's T_{s, k} against each candidate teach keyframe s at this live keyframe;
    loc_before [m, 3]: its T_{s, k} from the previous live keyframe's search carried by VO (NaN where there was none).
    A candidate counts only when it claims to be near (translation <= max_dist_m: beyond that the network has no
    say) and agrees with itself across the two keyframes (within tol_m and tol_deg): a network that is right about
    s stays right as the vehicle moves, random answers almost never do, and a constant answer (blank images) does
    not follow the motion. Each candidate places the live keyframe in the teach frame (T_{0,s} T_{s,k}); its
    support is the number of counting candidates within `neighbours` teach keyframes that place it within tol_m
    and tol_deg of the same pose (tol_m is below the keyframe spacing, so a constant answer placed from two
    neighbours never agrees). The winner has the most support, ties broken by the placement nearest `prior_0` (the
    VO-propagated pose in the teach frame), and needs at least `min_support`.
    """
    steady_m, steady_deg = pose_gap(loc, loc_before)
    counts = (np.hypot(loc[:, 0], loc[:, 1]) <= max_dist_m) & (steady_m <= tol_m) & (steady_deg <= tol_deg)
    if not counts.any():
        return None
    placed = geometry.se2_compose(T_0_teach[cands], loc)
    d_m, d_deg = pose_gap(placed[:, None], placed[None, :])
    gap = np.abs(cands[:, None] - cands[None, :])
    if loop:
        gap = np.minimum(gap, num_teach - gap)
    agree = (d_m <= tol_m) & (d_deg <= tol_deg) & (gap <= neighbours) & counts[:, None] & counts[None, :]
    np.fill_diagonal(agree, False)
    support = np.where(counts, agree.sum(1), -1)
    to_prior = np.hypot(placed[:, 0] - prior_0[0], placed[:, 1] - prior_0[1])
    best = int(np.lexsort((to_prior, -support))[0])
    return (best, int(support[best])) if support[best] >= min_support else None


def pose_or_nan(z) -> np.ndarray:
    """A localizer's answer as a float64 (x, y, theta); None (no estimate) as NaNs."""
    return np.full(3, np.nan) if z is None else np.asarray(z, np.float64)


def follow_path(graph, teach_run: int, repeat_run: int, vo_steps: np.ndarray,
                localize: Callable[[int, int], np.ndarray], window: int, weight_loc: float,
                gates: EvalConfig | None = None,
                localize_many: Callable[[int, np.ndarray], np.ndarray] | None = None,
                noise: tuple[np.ndarray, Callable[[int, int], np.ndarray]] | None = None) -> dict:
    """Follow `repeat_run` (live) along `teach_run`; returns per-step arrays (keyframes 1..n-1 of the live run).

    vo_steps [n-1, 3]: the VO network's T_{k, k-1} (x_m, y_m, theta_rad) for consecutive live keyframes.
    localize(k, c) -> [3]: the localization network's T_{(teach, c), (live, k)} for live index k, teach index c;
    localize_many(k, cs) -> [m, 3] the same for many teach indices at once (default: localize in a loop).
    localize may return None for no estimate: the step keeps the propagated pose and `localized` holds NaN.
    Step k: propagate the last fused T_{c, k-1} by VO to T_{c, k}, move it to every teach keyframe c' within
    `window` of c through the teach chain, pick the c' with the smallest propagated translation, localize against
    it, and fuse (weight_loc on the localization).

    noise = (q [n-1, 3], r(k, c) -> [3]): fuse by variance instead of weight_loc (eval.follow_fusion = "variance"):
    a Kalman filter per DOF whose prior variance grows by q (the VO step's error variance, x m^2, y m^2, theta
    rad^2; y also by the step length^2 times the heading variance) and whose measurement variance is r, the
    localization's; the gains are recorded ("gain"). The initial estimate is exact (variance 0).
    gates (an EvalConfig; default: its defaults) sets the detection: each keyframe is tracking, uncertain or lost
    ("status", see EvalConfig.follow_gate_m). With gates.follow_recovery, a bad localization is not fused, and at a
    lost keyframe `relocalize` searches the teach run; when it finds a winner, the estimate restarts from that
    teach keyframe's localization. Without it (the paper) the estimates are the fused ones whatever the status.
    """
    g = gates if gates is not None else EvalConfig()
    live = graph.poses(repeat_run)
    teach = graph.poses(teach_run)
    n = len(live)
    if n < 2:
        raise ConfigError(f"run {repeat_run} has {n} keyframe(s); path following needs at least 2")
    vo_steps = np.asarray(vo_steps, np.float64).reshape(-1, 3)
    if len(vo_steps) != n - 1:
        raise ValueError(f"vo_steps has {len(vo_steps)} rows for {n} live keyframes")
    if localize_many is None:
        def localize_many(k: int, cs: np.ndarray) -> np.ndarray:
            return np.stack([pose_or_nan(localize(k, int(s))) for s in cs])
    gt_c = ground_truth_teach(graph, repeat_run, teach_run)
    cand_idx, cand_valid, cand_rel = teach_window(graph, teach_run, window)
    T_0_teach = teach_in_first_frame(graph, teach_run)
    spacing = np.hypot(*np.diff(T_0_teach[:, :2], axis=0).T)
    # below the keyframe spacing, so a constant answer placed from two neighbours never agrees with itself
    tol_m = min(g.follow_gate_m, 0.5 * float(np.median(spacing))) if len(spacing) else g.follow_gate_m

    def gt_rel(k_idx: np.ndarray, c_idx: np.ndarray) -> np.ndarray:
        a = np.stack([np.full(len(k_idx), repeat_run), live[k_idx]], 1)
        b = np.stack([np.full(len(c_idx), teach_run), teach[c_idx]], 1)
        return geometry.se3_to_xytheta(graph.relative_transforms(a, b))

    c = int(gt_c[0])
    est = gt_rel(np.array([0]), np.array([c]))[0]  # T_{c, live 0}: the initial estimate
    carried = est  # the last accepted localization, carried by VO: what the next localization should agree with
    bad_run = 0
    last_search: dict[int, np.ndarray] = {}  # the previous keyframe's search: teach index -> T_{s, k-1}
    out = {key: np.empty((n - 1, 3)) for key in ("propagated", "localized", "fused")}
    chosen = np.empty(n - 1, np.int64)
    status = np.empty(n - 1, np.int8)
    signals = {key: np.empty(n - 1) for key in ("innovation_m", "innovation_deg", "consistency_m",
                                                 "consistency_deg", "teach_distance_m")}
    relocalized = np.zeros(n - 1, bool)
    support = np.full(n - 1, -1, np.int64)
    var = np.zeros(3)  # the fused estimate's error variance per DOF (noise given)
    gains = np.full((n - 1, 3), np.nan)
    for k in range(1, n):
        step_back = geometry.se2_invert(vo_steps[k - 1])
        p = geometry.se2_compose(est, step_back)  # T_{c, k}
        cands = geometry.se2_compose(cand_rel[c], p[None])  # T_{c', k} for every candidate c'
        dist = np.where(cand_valid[c], np.hypot(cands[:, 0], cands[:, 1]), np.inf)
        o = int(np.argmin(dist))
        carried = geometry.se2_compose(cand_rel[c, o], geometry.se2_compose(carried, step_back))
        c = int(cand_idx[c, o])
        p = cands[o]
        z = localize(k, c)  # None: no estimate (a classical localizer's failure)
        loc = pose_or_nan(z)
        inn_m, inn_deg = pose_gap(loc, p)
        con_m, con_deg = pose_gap(loc, carried)
        far = max(float(dist[o]), float(np.hypot(loc[0], loc[1])))
        good = bool(np.isfinite(loc).all() and max(inn_m, con_m) <= g.follow_gate_m
                    and max(inn_deg, con_deg) <= g.follow_gate_deg and far <= g.follow_max_teach_distance_m)
        bad_run = 0 if good else bad_run + 1
        st = TRACKING if good else (LOST if bad_run >= g.follow_lost_after else UNCERTAIN)
        fused = (good or not g.follow_recovery) and bool(np.isfinite(loc).all())
        w = weight_loc
        if noise is not None:
            step_m = float(np.hypot(vo_steps[k - 1, 0], vo_steps[k - 1, 1]))
            var = var + np.asarray(noise[0][k - 1], np.float64) + np.array([0.0, step_m**2 * var[2], 0.0])
            if fused:
                r = np.asarray(noise[1](k, c), np.float64)
                w = gains[k - 1] = var / (var + r)
                var = (1.0 - w) * var
        # without an estimate the step keeps the propagated pose (VO alone), recovery or not
        est = fuse(p, loc, w) if fused else p
        if good:
            carried = loc
        searched, last_search = last_search, {}
        if g.follow_recovery and st == LOST:
            tries = search_candidates(c, len(teach), g.follow_search_window, g.follow_search_stride,
                                      graph.closed_loop)
            found_loc = np.asarray(localize_many(k, tries), np.float64).reshape(len(tries), 3)
            last_search = dict(zip(tries.tolist(), found_loc))
            before = np.stack([geometry.se2_compose(searched[s], step_back) if s in searched else np.full(3, np.nan)
                               for s in tries.tolist()])
            prior_0 = geometry.se2_compose(T_0_teach[c], p)
            found = relocalize(T_0_teach, tries, found_loc, before, prior_0, tol_m, g.follow_gate_deg,
                               g.follow_max_teach_distance_m, max(window, g.follow_search_stride),
                               g.follow_relocalize_support, len(teach), graph.closed_loop)
            if found is not None:
                row, support[k - 1] = found
                s = int(tries[row])
                # the propagated pose against the new teach keyframe, for the record: T_{s,k} = T_{0,s}^-1 T_{0,c} p
                p = geometry.se2_compose(geometry.se2_invert(T_0_teach[s]), prior_0)
                c, loc = s, found_loc[row]
                est = carried = loc
                bad_run = 0
                relocalized[k - 1] = True
                if noise is not None:
                    var = np.asarray(noise[1](k, c), np.float64)
        out["propagated"][k - 1], out["localized"][k - 1], out["fused"][k - 1] = p, loc, est
        chosen[k - 1], status[k - 1] = c, st
        for key, v in zip(signals, (inn_m, inn_deg, con_m, con_deg, float(dist[o]))):
            signals[key][k - 1] = v
    target = gt_rel(np.arange(1, n), chosen)
    return {"live_pose": live[1:], "chosen_teach_index": chosen, "chosen_teach_pose": teach[chosen],
            "gt_teach_index": gt_c[1:], "gt_teach_pose": teach[gt_c[1:]], **out, "target": target,
            "status": status, "relocalized": relocalized, "relocalize_support": support, **signals,
            **({"gain": gains} if noise is not None else {})}


def status_summary(path: dict) -> dict:
    """follow.json's account of the detection: keyframes per status, relocalizations, the first and longest loss."""
    st = np.asarray(path["status"])
    lost = st == LOST
    longest, run = 0, 0
    for flag in lost:
        run = run + 1 if flag else 0
        longest = max(longest, run)
    return {
        "status_counts": {name: int((st == i).sum()) for i, name in enumerate(STATUS_NAMES)},
        "lost_fraction": float(lost.mean()) if len(st) else 0.0,
        "first_lost_keyframe": int(np.argmax(lost)) + 1 if lost.any() else None,
        "longest_lost_run": int(longest),
        "relocalizations": int(np.sum(path["relocalized"])),
        "status_codes": {str(i): name for i, name in enumerate(STATUS_NAMES)},
    }


def weights_record(weight_loc) -> dict:
    """follow.json's weights: one number each (fixed fusion), {x, y, theta} each (kalman), or "variance" (a gain
    per keyframe: follow.npz "gain")."""
    if isinstance(weight_loc, str):
        return {"weight_loc": weight_loc, "weight_propagated": weight_loc}
    w = np.asarray(weight_loc, np.float64)
    if w.ndim == 0:
        return {"weight_loc": float(w), "weight_propagated": round(1.0 - float(w), 12)}
    return {"weight_loc": dict(zip(("x", "y", "theta"), w.tolist())),
            "weight_propagated": dict(zip(("x", "y", "theta"), (1.0 - w).round(12).tolist()))}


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
        "window": int(window), **weights_record(weight_loc),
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
        **(status_summary(path) if "status" in path else {}),
    }


def check_gates(gates: EvalConfig) -> None:
    """ConfigError naming the eval.follow_* detection setting that cannot work."""
    for key in ("follow_gate_m", "follow_gate_deg", "follow_max_teach_distance_m"):
        if not getattr(gates, key) > 0:
            raise ConfigError(f"eval.{key} must be > 0, got {getattr(gates, key)}")
    for key, low in (("follow_lost_after", 1), ("follow_search_stride", 1), ("follow_search_window", 0),
                     ("follow_relocalize_support", 0)):
        if getattr(gates, key) < low:
            raise ConfigError(f"eval.{key} must be >= {low}, got {getattr(gates, key)}")


def detection_settings(gates: EvalConfig) -> dict:
    """The eval.follow_* settings of the detection and recovery, as follow.json records them."""
    keys = ("follow_gate_m", "follow_gate_deg", "follow_max_teach_distance_m", "follow_lost_after", "follow_recovery",
            "follow_search_window", "follow_search_stride", "follow_relocalize_support")
    return {k.removeprefix("follow_"): getattr(gates, k) for k in keys}


def in_teach_frame(graph, teach_run: int, path: dict) -> dict[str, np.ndarray]:
    """The followed path as one trajectory in the first teach keyframe's frame: T_{0,k} = T_{0,c} T_{c,k} for the
    fused estimate, localization alone and the ground truth (each relative to the chosen teach keyframe c)."""
    T_0_c = teach_in_first_frame(graph, teach_run)[path["chosen_teach_index"]]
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
        out / "follow_path.png", marks={"lost": np.asarray(path["status"]) == LOST,
                                        "relocalized": np.asarray(path["relocalized"], bool)})}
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


def network_localizer(graph, model, params, pipe: Pipeline, teach_run: int, repeat_run: int,
                      symmetric: bool = False, variance: bool = False) -> tuple[Callable, Callable, Callable | None]:
    """(localize(k, c), localize_many(k, cs), r(k, c) or None) with the localization network: one fixed-shape call
    per step (the teach keyframe chosen at that step decides the pair), and one batch for a relocalization search.
    variance: r(k, c) -> [3] is the variance head's error variance of that localization; localize(k, c) computes
    both in one forward pass and r(k, c) right after it reuses it."""
    live, teach = graph.poses(repeat_run), graph.poses(teach_run)
    last: dict[tuple[int, int], np.ndarray] = {}  # the variance of the last single localization

    def images(k: int, cs) -> np.ndarray:
        pairs = np.zeros(len(cs), dtype=sampling.PAIR_DTYPE)
        pairs["src_run"], pairs["src_pose"] = repeat_run, live[k]
        pairs["tgt_run"], pairs["tgt_pose"] = teach_run, teach[np.asarray(cs)]
        return load_batch(pipe.cache, pairs, np.arange(len(cs)))["images"]

    def localize(k: int, c: int) -> np.ndarray:
        if not variance:
            return inference.predict(model, params, images(k, [c]), symmetric=symmetric)[0]
        pose, var = inference.predict_with_variance(model, params, images(k, [c]), symmetric=symmetric)
        last.clear()
        last[(k, c)] = var[0]
        return pose[0]

    def localize_many(k: int, cs: np.ndarray) -> np.ndarray:
        return inference.predict(model, params, images(k, cs), symmetric=symmetric)

    def r(k: int, c: int) -> np.ndarray:
        if (k, c) not in last:
            localize(k, c)
        return last[(k, c)]

    return localize, localize_many, (r if variance else None)


def vo_steps_and_variance(model, params, pipe: Pipeline, vo_table: np.ndarray, vo_workdir, symmetric: bool,
                          with_variance: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Every VO step of the live run [n-1, 3] and, with_variance, each step's error variance [n-1, 3]: the VO
    network's variance head (from the same forward pass), or without one its validation RMSE squared (summary.json)
    for every step; None without with_variance."""
    if not (with_variance and model.variance_head):
        steps = inference.predict_table(model, params, pipe, vo_table, symmetric)
        if not with_variance:
            return steps, None
        rmse = val_rmse(vo_workdir, "and the VO network has no variance head; eval.follow_fusion = \"variance\" "
                                    "needs one of them")
        return steps, np.tile(rmse**2, (len(vo_table), 1))
    steps, var = (np.empty((len(vo_table), 3), np.float32) for _ in range(2))
    for batch in pipe.eval_batches(vo_table):
        keep = np.asarray(batch["mask"], bool)
        pose, v = inference.predict_with_variance(model, params, batch["images"], symmetric=symmetric)
        steps[batch["index"][keep]], var[batch["index"][keep]] = pose[keep], v[keep]
    return steps, var


def follow(vo_workdir, loc_workdir=None, teach_run=None, repeat_run=None, data_root=None, out=None,
           progress: bool = True, localizer: str = "network", features: str = "sift", calibration=None,
           overrides: Sequence[str] = ()) -> dict:
    """Run path following of `repeat_run` along `teach_run` with the VO network and a localizer; write `out`.

    localizer: "network" (the localization network of `loc_workdir`) or "baseline" (the classical stereo-feature
    pipeline, `features` sift|orb, calibration from dataset.json or the named preset). Returns the follow.json dict
    plus "out". With teach_run/repeat_run None, the first two test runs are used.
    `overrides`: `eval.key=value` settings over the workdirs' own (e.g. eval.follow_recovery=true).
    """
    if localizer not in ("network", "baseline"):
        raise ConfigError(f"--localizer: expected network or baseline, got {localizer!r}")
    if localizer == "network" and loc_workdir is None:
        raise ConfigError("--loc WORKDIR is needed with the network localizer (or pass --localizer baseline)")
    for text in overrides:
        if not text.startswith("eval."):
            raise ConfigError(f"--set {text!r}: follow takes eval.* settings only (the networks are trained)")
    vo_cfg, loc_cfg, graph = workdirs.read_network_pair(vo_workdir, loc_workdir if localizer == "network" else None,
                                                        data_root)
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
    window = cfg.eval.follow_window
    weight_loc = cfg.eval.follow_weight_loc
    if window < 0 or not 0.0 <= weight_loc <= 1.0:
        raise ConfigError(f"eval.follow_window must be >= 0 and eval.follow_weight_loc in [0, 1]; "
                          f"got {window} and {weight_loc}")
    if cfg.eval.follow_fusion not in ("fixed", "kalman", "variance"):
        raise ConfigError(f"eval.follow_fusion: expected \"fixed\", \"kalman\" or \"variance\", got "
                          f"{cfg.eval.follow_fusion!r}")
    check_gates(cfg.eval)
    calib = baseline.load_calibration(graph.root, calibration) if loc_cfg is None else None
    vo_model, vo_params, _ = inference.load(vo_workdir)
    loc = inference.load(loc_workdir) if loc_cfg is not None else None
    home = Path(loc_workdir) if loc is not None else Path(vo_workdir)
    out = Path(out) if out else home / (f"follow_{repeat_run}_on_{teach_run}" + ("" if loc else "_baseline"))
    out.mkdir(parents=True, exist_ok=True)

    by_variance = cfg.eval.follow_fusion == "variance"
    if by_variance and (loc is None or not loc[0].variance_head):
        where = loc_workdir if loc is not None else "the classical localizer has none"
        raise ConfigError(f"eval.follow_fusion = \"variance\" needs a localization network trained with "
                          f"model.variance_head = true ({where})")

    # every VO step of the live run in one batched pass: it does not depend on the teach keyframes chosen
    vo_table = sampling.vo_pairs(graph, [repeat_run])
    with Pipeline(graph, vo_cfg) as pipe:
        vo_steps, q = vo_steps_and_variance(vo_model, vo_params, pipe, vo_table, vo_workdir, vo_cfg.eval.symmetric,
                                            by_variance)
    live = graph.poses(repeat_run)
    if len(vo_table) != len(live) - 1 or np.any(vo_table["src_pose"] != live[:-1]):
        raise ConfigError(f"run {repeat_run}: its VO pairs are not consecutive keyframes in order")
    weight_loc = ("variance" if by_variance
                  else fusion_weights(cfg.eval, vo_workdir, loc_workdir if loc is not None else None, vo_steps))
    noise = None

    with contextlib.ExitStack() as stack:
        if loc is not None:
            pipe = stack.enter_context(Pipeline(graph, loc_cfg))
            localize, localize_many, r = network_localizer(graph, loc[0], loc[1], pipe, teach_run, repeat_run,
                                                           loc_cfg.eval.symmetric, by_variance)
            noise = (q, r) if by_variance else None
        else:
            localize = baseline.make_localizer(graph, calib, teach_run, repeat_run,
                                               baseline.BaselineParams(features=features))
            localize_many = None
        path = follow_path(graph, teach_run, repeat_run, vo_steps, localize, window, weight_loc, cfg.eval,
                           localize_many, noise)

    names = {teach_run: graph.run_name(teach_run), repeat_run: graph.run_name(repeat_run)}
    summary = summarize(path, teach_run, repeat_run, names, window, weight_loc, len(graph.poses(teach_run)),
                        graph.closed_loop)
    summary["detection"] = detection_settings(cfg.eval)
    summary["localizer"] = "network" if loc is not None else f"baseline ({features})"
    summary["vo"] = str(Path(vo_workdir).resolve())
    summary["loc"] = str(Path(loc_workdir).resolve()) if loc is not None else None
    summary["data_root"] = str(graph.root)
    summary["trajectories"] = write_trajectories(out, graph, teach_run, repeat_run, path)
    atomic.write_text(out / "follow.json", json.dumps(summary, indent=2) + "\n")
    with atomic.replacing(out / "follow.npz") as tmp:
        np.savez_compressed(tmp, **path)
    write_figures(out, path, summary)
    if progress:
        f, lo = summary["rmse_fused"], summary["rmse_loc"]
        print(f"[follow] {summary['n']} keyframes ({summary['localizer']}); y RMSE fused {fmt(f['y_m'], '.4f')} m vs "
              f"loc {fmt(lo['y_m'], '.4f')} m; θ fused {fmt(f['theta_deg'], '.3f')}° vs loc "
              f"{fmt(lo['theta_deg'], '.3f')}°; "
              f"{summary['localization_failures']} without a localization; wrote {out / 'follow.json'}", flush=True)
        sc = summary["status_counts"]
        print(f"[follow] status: {sc['tracking']} tracking, {sc['uncertain']} uncertain, {sc['lost']} lost; "
              f"{summary['relocalizations']} relocalization(s) (eval.follow_recovery={cfg.eval.follow_recovery})",
              flush=True)
    return {**summary, "out": str(out)}


def fmt(v: float | None, spec: str) -> str:
    """A figure of follow.json formatted by `spec`; "-" where it is null (no keyframe had a localization)."""
    return "-" if v is None else format(v, spec)
