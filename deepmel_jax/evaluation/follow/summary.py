"""follow's report: follow.json's figures of a followed path (summarize), the all-pairs table of follow --all
(pair_row, all_pairs_markdown), the figures and the trajectories for evo. Reads the arrays follow_path returns;
runs no network.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ... import geometry
from ...config import EvalConfig
from ...nets import metrics
from .. import integrity, report, trajectories
from ..integrity import LOST, STATUS_NAMES, TRACKING
from .fusion import Fusion
from .teach import teach_in_first_frame

INITIAL_ESTIMATE = (
    "ground truth: the graph's relative pose from the first live keyframe to the teach keyframe "
    "localized to the same teach vertex (the paper starts from a known first localization)"
)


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


def summarize(
    path: dict,
    teach_run: int,
    repeat_run: int,
    names: dict,
    window: int,
    fusion: Fusion,
    num_teach_keyframes: int | None = None,
    loop: bool = False,
    limits: integrity.Limits | None = None,
) -> dict:
    """follow.json's figures of a followed path (fusion: the rule it was fused by, for its weights; limits: the
    alert limits its "integrity" is judged against, default EvalConfig's)."""
    differs = path["chosen_teach_index"] != path["gt_teach_index"]
    has_loc = np.isfinite(path["localized"]).all(axis=1)
    off = np.abs(path["chosen_teach_index"] - path["gt_teach_index"])
    if loop and num_teach_keyframes:
        off = np.minimum(off, num_teach_keyframes - off)
    return {
        "teach": int(teach_run),
        "repeat": int(repeat_run),
        "teach_name": names[teach_run],
        "repeat_name": names[repeat_run],
        "n": int(len(path["target"])),
        "initial_estimate": INITIAL_ESTIMATE,
        "window": int(window),
        **fusion.record(),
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
        **(
            {
                "integrity": integrity.summary(
                    path, limits or integrity.Limits.of(EvalConfig()), num_teach_keyframes or 0, loop
                )
            }
            if "protection" in path
            else {}
        ),
    }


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
        written = trajectories.write_trajectory_pair(
            out / "trajectories", stem, t_ns[ok], traj[key][ok], traj["target"][ok]
        )
        files.update({f"{stem}_{k}": str(v) for k, v in written.items()})
    return files


def write_figures(out: Path, path: dict, summary: dict, num_teach: int = 0, loop: bool = False) -> dict[str, bytes]:
    title = (
        f"Path following: live {summary['repeat_name']} (run {summary['repeat']}) on teach "
        f"{summary['teach_name']} (run {summary['teach']})"
    )
    figs = {
        "follow_path.png": report.fig_along_path(
            {"localization alone": path["localized"], "fused": path["fused"]},
            path["target"],
            title,
            out / "follow_path.png",
            marks={"lost": np.asarray(path["status"]) == LOST, "relocalized": np.asarray(path["relocalized"], bool)},
        )
    }
    groups = {}
    for label, key in (("localization alone", "localized"), ("fused", "fused")):
        d = path[key] - path["target"]
        groups[label] = (d[:, 1], np.degrees(geometry.wrap_angle(d[:, 2])))
    figs["follow_cdf.png"] = report.fig_error_cdf(
        groups, out / "follow_cdf.png", title="Path following: cumulative distribution of errors"
    )
    if "protection" in path:
        it = summary["integrity"]
        figs["follow_stanford.png"] = report.fig_stanford(
            integrity.errors(path, num_teach, loop),
            path["protection"],
            np.asarray(path["status"]) == TRACKING,
            (it["alert_lateral_m"], it["alert_heading_deg"], it["alert_along_keyframes"]),
            out / "follow_stanford.png",
            title=f"{title}: error against protection level ({it['hmi']} HMI, availability {it['availability']:.1%})",
        )
    return figs


def pair_row(res: dict) -> dict:
    """One row of follow --all's table from a follow.json dict."""
    it = res["integrity"]
    return {
        "teach": res["teach"],
        "repeat": res["repeat"],
        "teach_name": res["teach_name"],
        "repeat_name": res["repeat_name"],
        "n": it["n"],
        "tracking": res["status_counts"]["tracking"],
        "availability": it["availability"],
        **{k: it[k] for k in ("hmi", "hmi_rate", "hmi_bound", "hmi_bound_confidence")},
        "hmi_per_component": it["hmi_per_component"],
        "lost": res["status_counts"]["lost"],
        "relocalizations": res["relocalizations"],
        "rmse_fused": res["rmse_fused"],
        "tracking_error_max": {k: v["max"] for k, v in it["per_status"]["tracking"].items() if k != "n"},
        **{
            k: it[k]
            for k in ("alert_lateral_m", "alert_heading_deg", "alert_along_keyframes", "integrity_risk", "kappa")
        },
    }


def all_pairs_markdown(result: dict) -> str:
    """follow_all.md: one row per ordered pair and the pooled figures."""
    p = result["pooled"]
    lim = result["limits"]
    lines = [
        f"# Path-following integrity, every ordered pair of {result.get('split', 'test')} runs {result['test_runs']}",
        "",
        f"Alert limits {lim['alert_lateral_m']} m lateral, {lim['alert_heading_deg']}° heading, "
        f"{lim['alert_along_keyframes']} teach keyframe(s) along track; kappa {lim['kappa']:.3f} "
        f"(integrity risk {lim['integrity_risk']}). HMI: an error above its alert limit while `tracking`.",
        "",
        "| repeat on teach | keyframes | availability | HMI (lat / head / along) | lost | reloc. | "
        "fused y RMSE (m) | fused θ RMSE (°) | max tracking error (m / ° / kf) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["pairs"]:
        c, f, m = r["hmi_per_component"], r["rmse_fused"], r["tracking_error_max"]
        worst = " / ".join(
            fmt(m[k], s) for k, s in (("lateral_m", ".3f"), ("heading_deg", ".2f"), ("along_keyframes", ".0f"))
        )
        lines.append(
            f"| {r['repeat_name']} ({r['repeat']}) on {r['teach_name']} ({r['teach']}) | {r['n']} | "
            f"{r['availability']:.1%} | {r['hmi']} ({c['lateral_m']} / {c['heading_deg']} / "
            f"{c['along_keyframes']}) | {r['lost']} | {r['relocalizations']} | {fmt(f['y_m'], '.3f')} | "
            f"{fmt(f['theta_deg'], '.2f')} | {worst} |"
        )
    lines += [
        "",
        f"Pooled: {p['pairs']} pairs, {integrity.hmi_text(p)}, "
        f"availability {p['availability']:.1%} (lowest pair {p['availability_min']:.1%}).",
        "",
    ]
    if "refine" in result:
        ref = result["refine"]
        lines += [f"Refined by {ref['workdir']}; sigma scale on the validation tables (x / y / θ):"]
        for kind, cal in ref["calibration"].items():
            lines.append(
                f"{kind} {' / '.join(f'{v:.2f}' for v in cal['scale'])} ({cal['accepted']} of {cal['rows']} "
                "validation pairs accepted)."
            )
        lines += ["", "| VO lap | length (m) | end error, network | end error, refined |", "|---|---|---|---|"]
        for d in ref["vo_drift"]:
            a, b = d["network"], d["refined"]
            lines.append(
                f"| {a['name']} ({a['run']}) | {a['path_length_m']:.1f} | {a['end_error_m']:.3f} m "
                f"({fmt(a['end_error_pct'], '.2f')} %) | {b['end_error_m']:.3f} m "
                f"({fmt(b['end_error_pct'], '.2f')} %) |"
            )
        lines.append("")
    return "\n".join(lines)


def fmt(v: float | None, spec: str) -> str:
    """A figure of follow.json formatted by `spec`; "-" where it is null (no keyframe had a localization)."""
    return "-" if v is None else format(v, spec)
