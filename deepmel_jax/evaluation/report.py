"""Figures (matplotlib Agg PNGs) and the one self-contained report.html of an evaluation or path-following run.

Pure presentation of arrays and result dicts computed elsewhere: nothing here runs a network or reads a dataset.
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path
from typing import Sequence

import matplotlib
import numpy as np

matplotlib.use("Agg")  # files only, never a window: this module is imported by headless command-line jobs
import matplotlib.pyplot as plt  # noqa: E402  (after the backend choice)

from .. import atomic, geometry  # noqa: E402
from .tables import SEEN, UNSEEN_NOTE, cell_text, fmt_sig, pct, recall_pools, run_label, threshold_label  # noqa: E402,F401

DOF_TITLES = {"x_m": "x RMSE (m)", "y_m": "y RMSE (m)", "theta_deg": "θ RMSE (deg)"}
# where report.html keeps the sections of the later stages (system_report renders them in place, after the table)
SYSTEM_BEGIN, SYSTEM_END = "<!-- system sections -->", "<!-- end of the system sections -->"


def save_png(fig, path: Path | None) -> bytes:
    """PNG bytes of a figure (also written to `path` when given); the figure is closed."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    data = buf.getvalue()
    if path is not None:
        atomic.write_bytes(path, data)
    return data


def short_name(name: str, width: int = 14) -> str:
    return name if len(name) <= width else name[: width - 1] + "…"


# ----------------------------------------------------------------------------------------------- figures


def fig_heatmap(rmse: np.ndarray, labels: Sequence[str], path: Path | None = None) -> bytes:
    """RMSE per DOF over the table: rmse [R, R, 3] (x m, y m, theta deg), rows repeats, columns teach runs."""
    R = len(labels)
    size = max(3.2, 0.55 * R + 1.8)
    fig, axes = plt.subplots(1, 3, figsize=(3.4 * size, size), squeeze=False, layout="constrained")
    for d, (key, title) in enumerate(DOF_TITLES.items()):
        ax = axes[0, d]
        vals = np.ma.masked_invalid(rmse[:, :, d])
        # colour scale from the localization cells: the much smaller VO diagonal would flatten them otherwise
        off = rmse[:, :, d][~np.eye(R, dtype=bool) & np.isfinite(rmse[:, :, d])]
        lim = dict(vmin=float(off.min()), vmax=float(off.max())) if off.size and off.max() > off.min() else {}
        im = ax.imshow(vals, cmap="viridis", interpolation="nearest", **lim)
        ax.set_title(title)
        ax.set_xticks(range(R), [short_name(s) for s in labels], rotation=60, ha="right", fontsize=7)
        ax.set_yticks(range(R), [short_name(s) for s in labels], fontsize=7)
        ax.set_xlabel("teach run")
        if d == 0:
            ax.set_ylabel("repeat run")
        if R <= 10:
            for i in range(R):
                for j in range(R):
                    v = rmse[i, j, d]
                    if np.isfinite(v):
                        ax.text(j, i, f"{v:.2g}", ha="center", va="center", fontsize=6, color="w")
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    fig.suptitle("RMSE per (repeat, teach) pair; diagonal: VO (colour scale set by the localization cells)")
    return save_png(fig, path)


def fig_error_cdf(
    groups: dict[str, tuple[np.ndarray, np.ndarray]],
    path: Path | None = None,
    title: str = "Cumulative distribution of absolute errors",
) -> bytes:
    """CDFs of |y| (m) and |θ| (deg) errors; groups: label -> (abs y errors m, abs theta errors deg)."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for label, (ey, et) in groups.items():
        for ax, e in zip(axes, (ey, et)):
            e = np.sort(np.abs(np.asarray(e, np.float64)))
            if len(e):
                ax.step(e, np.arange(1, len(e) + 1) / len(e), where="post", label=f"{label} (n={len(e)})")
    axes[0].set_xlabel("|y error| (m)")
    axes[1].set_xlabel("|θ error| (deg)")
    for ax in axes:
        ax.set_ylabel("fraction of keyframes")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, loc="lower right")
    fig.suptitle(title)
    return save_png(fig, path)


def fig_trajectories(trajs: dict[str, tuple[np.ndarray, np.ndarray]], path: Path | None = None) -> bytes:
    """Integrated VO against ground truth per run; trajs: label -> (true poses [n,3], VO poses [n,3])."""
    k = max(1, len(trajs))
    cols = min(k, 3)
    rows = (k + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.0 * rows), squeeze=False, layout="constrained")
    for ax in axes.ravel():
        ax.set_visible(False)
    for ax, (label, (true, est)) in zip(axes.ravel(), trajs.items()):
        ax.set_visible(True)
        ax.plot(true[:, 0], true[:, 1], "k-", lw=1.5, label="ground truth")
        ax.plot(est[:, 0], est[:, 1], "-", color="tab:red", lw=1.2, label="integrated VO")
        ax.plot(true[0, 0], true[0, 1], "ko", ms=4)
        end = float(np.hypot(*(true[-1, :2] - est[-1, :2])))
        length = float(np.sum(np.hypot(*np.diff(true[:, :2], axis=0).T))) if len(true) > 1 else 0.0
        ax.set_title(f"{label}\nend error {end:.2f} m over {length:.0f} m", fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("Integrated VO trajectories (first keyframe's frame)")
    return save_png(fig, path)


def fig_along_path(
    series: dict[str, np.ndarray],
    target: np.ndarray,
    title: str,
    path: Path | None = None,
    xlabel: str = "live keyframe",
    marks: dict[str, np.ndarray] | None = None,
) -> bytes:
    """y (m) and θ (deg) along a path: target [n,3] (x m, y m, theta rad) against each estimate in `series`.

    marks: {label: bool [n]} keyframes to shade (the first label, e.g. "lost") or to draw a line at (the others).
    """
    fig, axes = plt.subplots(2, 1, figsize=(10, 5.2), sharex=True)
    k = np.arange(len(target))
    for i, (label, flags) in enumerate((marks or {}).items()):
        at = k[np.asarray(flags, bool)]
        for ax in axes:
            for j, x in enumerate(at):
                kw = {"label": f"{label} ({len(at)})"} if j == 0 and ax is axes[0] else {}
                if i == 0:
                    ax.axvspan(x - 0.5, x + 0.5, color="tab:red", alpha=0.15, lw=0, **kw)
                else:
                    ax.axvline(x, color="tab:purple", ls="--", lw=0.8, **kw)
    axes[0].plot(k, target[:, 1], "k-", lw=1.8, label="target")
    axes[1].plot(k, np.degrees(target[:, 2]), "k-", lw=1.8, label="target")
    for (label, est), color in zip(series.items(), ("tab:blue", "tab:red", "tab:green", "tab:orange")):
        axes[0].plot(k, est[:, 1], "-", color=color, lw=1.0, label=label)
        axes[1].plot(k, np.degrees(est[:, 2]), "-", color=color, lw=1.0, label=label)
    axes[0].set_ylabel("y (m)")
    axes[1].set_ylabel("θ (deg)")
    axes[1].set_xlabel(xlabel)
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(title)
    return save_png(fig, path)


def fig_stanford(
    error: np.ndarray,
    protection: np.ndarray,
    tracking: np.ndarray,
    limits: Sequence[float],
    path: Path | None = None,
    title: str = "Stanford diagram",
    labels: Sequence[str] = ("lateral (m)", "heading (deg)", "along track (teach keyframes)"),
) -> bytes:
    """Error against the protection level claimed, one panel per component: error [n, k], protection [n, k]
    (inf: no bound), tracking bool [n], limits [k] (the alert limits). Points right of the limit with a protection
    level within it while tracking are hazardously misleading (HMI, counted in the legend); points below the
    diagonal claimed less than their error. Infinite protection levels are drawn at the top edge."""
    error, protection = np.asarray(error, np.float64), np.asarray(protection, np.float64)
    tracking = np.asarray(tracking, bool)
    fig, axes = plt.subplots(1, len(limits), figsize=(4.4 * len(limits), 4.2), squeeze=False, layout="constrained")
    for i, (ax, al, label) in enumerate(zip(axes[0], limits, labels)):
        e, pl = error[:, i], protection[:, i]
        finite = pl[np.isfinite(pl)]
        top = max(
            3.0 * al,
            float(np.percentile(finite, 99)) * 1.05 if len(finite) else 0.0,
            float(e.max()) * 1.05 if len(e) else 0.0,
        )
        pl_drawn = np.where(np.isfinite(pl), np.minimum(pl, top), top)
        hmi = tracking & (e > al)
        for flags, color, name in (
            (~tracking, "tab:gray", "not tracking"),
            (tracking & ~hmi, "tab:blue", "tracking"),
            (hmi, "tab:red", "HMI"),
        ):
            ax.scatter(
                np.minimum(e[flags], top),
                pl_drawn[flags],
                s=8,
                color=color,
                alpha=0.6,
                label=f"{name} ({int(flags.sum())})",
            )
        ax.plot([0, top], [0, top], "k-", lw=0.8)
        ax.axvline(al, color="tab:red", ls="--", lw=0.8)
        ax.axhline(al, color="tab:red", ls="--", lw=0.8)
        ax.set_xlim(0, top)
        ax.set_ylim(0, top * 1.02)
        ax.set_xlabel(f"error, {label}")
        ax.set_ylabel(f"protection level, {label}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle(title)
    return save_png(fig, path)


def fig_recall_by_condition(section: dict, path: Path | None = None) -> bytes:
    """Recall by condition pair (rmse.json's recall.by_condition): one panel per threshold, a bar per method and
    group (mean over the group's cells; the cell count in the label), seen conditions above unseen ones."""
    groups = section["by_condition"]
    methods = list(section["methods"])
    ths = section["thresholds"]
    labels = [f"{g['condition_pair']} ({g['cells']} cells){' · unseen' if g['unseen'] else ''}" for g in groups]
    y = np.arange(len(groups))
    height = 0.8 / max(1, len(methods))
    fig, axes = plt.subplots(
        1,
        len(ths),
        figsize=(2.3 * len(ths) + 3.2, 0.32 * len(groups) * len(methods) + 1.6),
        sharey=True,
        squeeze=False,
        layout="constrained",
    )
    for ax, th in zip(axes[0], ths):
        for i, m in enumerate(methods):
            vals = [100 * g["recall"][m][th["key"]] for g in groups]
            ax.barh(y + (i - (len(methods) - 1) / 2) * height, vals, height, label=m, color=f"C{i}")
        ax.set_xlim(0, 100)
        ax.set_title(threshold_label(th), fontsize=9)
        ax.set_xlabel("recall (%)")
        ax.grid(axis="x", alpha=0.3)
    axes[0, 0].invert_yaxis()  # the first group on top (the axes share y)
    axes[0, 0].set_yticks(y, labels, fontsize=7)
    axes[0, -1].legend(fontsize=7, loc="lower right")
    fig.suptitle("Recall by condition pair of the localization cells (mean over the cells of each pair)", fontsize=10)
    return save_png(fig, path)


# ----------------------------------------------------------------------------------------------- HTML


def skill_color(skill: float | None) -> str:
    """Cell background by skill (RMSE / mean-predictor RMSE): green at 0, yellow at 0.5, red at >= 1."""
    if skill is None or not np.isfinite(skill):
        return "#eeeeee"
    s = float(np.clip(skill, 0.0, 1.0))
    r, g, b = 255 * min(1.0, 2 * s), 255 * min(1.0, 2 * (1 - s)), 60.0
    # blended halfway to white so the black text stays readable
    return "rgb({:d},{:d},{:d})".format(*(int((2 * v + 255) / 3) for v in (r, g, b)))


def img_html(png: bytes, alt: str, mime: str = "image/png", cls: str = "") -> str:
    klass = f' class="{cls}"' if cls else ""
    return f'<img{klass} alt="{html.escape(alt)}" src="data:{mime};base64,{base64.b64encode(png).decode()}">'


def table_html(result: dict) -> str:
    """The RMSE table: rows repeats, columns teach runs, each DOF coloured by its skill; mean-predictor row last."""
    runs = result["runs"]
    names = {int(k): v for k, v in result["run_names"].items()}
    by = {(c["repeat"], c["teach"]): c for c in result["cells"]}
    h = ['<table class="rmse"><thead><tr><th>repeat \\ teach</th>']
    h += [f"<th>{html.escape(run_label(m, names[m]))}</th>" for m in runs]
    h.append("</tr></thead><tbody>")
    for r in runs:
        h.append(f"<tr><th>{html.escape(run_label(r, names[r]))}</th>")
        for m in runs:
            c = by[(r, m)]
            parts = []
            for key, sk, sym, unit in (
                ("x_m", "x", "x", "m"),
                ("y_m", "y", "y", "m"),
                ("theta_deg", "theta", "θ", "°"),
            ):
                parts.append(
                    f'<div style="background:{skill_color(c["skill"][sk])}" '
                    f'title="skill {fmt_sig(c["skill"][sk])}">{sym} {fmt_sig(c["rmse"][key])}{unit}</div>'
                )
            kind = "VO" if c["kind"] == "vo" else "loc"
            h.append(f'<td class="{c["kind"]}">{"".join(parts)}<small>{kind}, n={c["n"]}</small></td>')
        h.append("</tr>")
    mp = result["column_mean_predictor_rmse"]
    h.append('<tr class="mp"><th>mean predictor</th>')
    for m in runs:
        v = mp[str(m)]
        h.append(
            f"<td><div>x {fmt_sig(v['x_m'])}m</div><div>y {fmt_sig(v['y_m'])}m</div>"
            f"<div>θ {fmt_sig(v['theta_deg'])}°</div></td>"
        )
    h.append("</tr></tbody></table>")
    return "".join(h)


def recall_html(result: dict) -> str:
    """Pooled recall per method (rows) at each threshold (columns)."""
    sec = result["recall"]
    h = ['<table class="rmse"><thead><tr><th>method</th><th>pairs</th><th>n</th>']
    h += [f"<th>{html.escape(threshold_label(th))}</th>" for th in sec["thresholds"]]
    h.append("</tr></thead><tbody>")
    for method, which, pool in recall_pools(sec):
        h.append(f"<tr><th>{html.escape(method)}</th><td>{html.escape(which)}</td><td>{pool['n']}</td>")
        h += [f"<td>{pct(pool['recall'][th['key']], 1)}</td>" for th in sec["thresholds"]]
        h.append("</tr>")
    h.append("</tbody></table>")
    h.append(f'<p class="note">{html.escape(sec["definition"])}.</p>')
    return "".join(h)


def condition_html(result: dict) -> str:
    """Recall by condition pair: one row per (group, method), the mean over the group's localization cells."""
    sec = result["recall"]
    h = [
        '<table class="rmse"><thead><tr><th>conditions</th><th>in training</th><th>cells</th><th>pairs</th>'
        "<th>method</th>"
    ]
    h += [f"<th>{html.escape(threshold_label(th))}</th>" for th in sec["thresholds"]]
    h.append("</tr></thead><tbody>")
    for g in sec["by_condition"]:
        for i, (method, rec) in enumerate(g["recall"].items()):
            head = (
                ""
                if i
                else (
                    f'<th rowspan="{len(g["recall"])}">{html.escape(g["condition_pair"])}</th>'
                    f'<td rowspan="{len(g["recall"])}">{SEEN[g["unseen"]]}</td>'
                    f'<td rowspan="{len(g["recall"])}">{g["cells"]}</td>'
                    f'<td rowspan="{len(g["recall"])}">{g["n"]}</td>'
                )
            )
            h.append(f"<tr>{head}<td>{html.escape(method)}</td>")
            h += [f"<td>{pct(rec[th['key']])}</td>" for th in sec["thresholds"]]
            h.append("</tr>")
    h.append("</tbody></table>")
    conds = sec.get("run_conditions", {})
    names = {int(k): v for k, v in result["run_names"].items()}
    h.append(
        '<p class="note">Conditions (lighting, season) of the test runs: '
        + "; ".join(html.escape(f"{run_label(int(r), names[int(r)])}: {c}") for r, c in conds.items())
        + "."
        + (UNSEEN_NOTE if any(g["unseen"] is not None for g in sec["by_condition"]) else "")
        + "</p>"
    )
    return "".join(h)


def _jpeg(data: bytes, alt: str) -> str:
    return img_html(data, alt, "image/jpeg", "kf")


def keyframes_html(runs: list[dict]) -> str:
    """One row of example left images per test run, with its name and condition."""
    h = ['<table class="kf">']
    for r in runs:
        name = run_label(r["run"], r["name"])
        label = name + (f" — {r['condition']}" if r.get("condition") else "")
        frames = "".join(
            f"<figure>{_jpeg(jpg, f'{name} keyframe {p}')}<figcaption>keyframe {p}</figcaption></figure>"
            for p, jpg in r["frames"]
        )
        h.append(f"<tr><th>{html.escape(label)}</th><td>{frames}</td></tr>")
    h.append("</table>")
    return "".join(h)


def _pose_text(xytheta) -> str:
    if xytheta is None:
        return "no answer"
    return f"x {xytheta[0]:.3f} m, y {xytheta[1]:.3f} m, θ {np.degrees(xytheta[2]):.2f}°"


def worst_pairs_html(cells: list[dict], names: dict[int, str]) -> str:
    """Per cell, its worst pairs: the live and taught images side by side, the label and each method's answer."""
    h = []
    for c in cells:
        t, d = c["ranked_by"]
        h.append(
            f"<h3>repeat {html.escape(run_label(c['repeat'], names[c['repeat']]))} against teach "
            f"{html.escape(run_label(c['teach'], names[c['teach']]))}</h3>"
            f'<p class="note">Its {len(c["pairs"])} worst pairs by the network&#39;s error: the larger of '
            f"translation error / {t:g} m and heading error / {d:g}°.</p>"
            '<table class="kf"><thead><tr><th>live (repeat)</th><th>taught (teach)</th><th>label</th>'
            "<th>answers</th></tr></thead><tbody>"
        )
        for p in c["pairs"]:
            answers = "".join(
                f"<div><b>{html.escape(m)}</b>: {html.escape(_pose_text(a['xytheta']))}"
                + (
                    ""
                    if a["xytheta"] is None
                    else f" <small>(off by {a['translation_error_m']:.3f} m, {a['heading_error_deg']:.2f}°)</small>"
                )
                + "</div>"
                for m, a in p["answers"].items()
            )
            (lr, lk), (tr, tk) = p["live"], p["taught"]
            h.append(
                f"<tr><td>{_jpeg(p['live_jpeg'], f'live run {lr} keyframe {lk}')}<br><small>run {lr}, "
                f"keyframe {lk}</small></td><td>{_jpeg(p['taught_jpeg'], f'taught run {tr} keyframe {tk}')}"
                f"<br><small>run {tr}, keyframe {tk}</small></td>"
                f"<td>{html.escape(_pose_text(p['label']))}</td><td>{answers}</td></tr>"
            )
        h.append("</tbody></table>")
    return "".join(h)


PAGE_CSS = """
body{font-family:system-ui,sans-serif;margin:24px;max-width:1400px;color:#222}
h1{font-size:1.5em} h2{font-size:1.15em;margin-top:1.6em} h3{font-size:1em}
table.rmse{border-collapse:collapse;font-size:12px}
table.rmse th,table.rmse td{border:1px solid #bbb;padding:3px 5px;vertical-align:top;text-align:left}
table.rmse td div{padding:1px 3px;margin:1px 0;border-radius:2px;white-space:nowrap}
table.rmse td small{color:#666}
table.rmse td.vo{outline:2px solid #555}
table.rmse tr.mp td,table.rmse tr.mp th{background:#f4f4f4;font-style:italic}
table.rmse tr.pooled th{background:#f4f4f4;font-style:italic}
img{max-width:100%;border:1px solid #ddd;margin:6px 0}
pre{background:#f6f6f6;padding:8px;font-size:11px;overflow:auto;max-height:360px}
.note{color:#555;font-size:0.9em}
table.kf{border-collapse:collapse;font-size:12px}
table.kf th,table.kf td{border:1px solid #ddd;padding:3px 6px;vertical-align:top;text-align:left}
table.kf figure{display:inline-block;margin:0 4px 0 0;text-align:center}
table.kf figcaption{font-size:10px;color:#666}
img.kf{width:192px;margin:2px 0;border:1px solid #ccc}
"""


def sections_html(sections: list[tuple[str, str]]) -> str:
    """(heading, html body) sections one after the other; an empty heading: the body alone."""
    return "".join(f"<h2>{html.escape(h)}</h2>{b}" if h else b for h, b in sections)


def html_page(title: str, sections: list[tuple[str, str]]) -> str:
    """One self-contained page: (heading, html body) sections, no external resources."""
    body = sections_html(sections)
    return (
        f'<!DOCTYPE html><html><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
        f"<style>{PAGE_CSS}</style></head><body><h1>{html.escape(title)}</h1>{body}</body></html>\n"
    )


def provenance_html(info: dict, label: str) -> str:
    cfg = info.get("config")
    facts = {
        k: info[k]
        for k in ("workdir", "checkpoints", "best_step", "steps", "val_rmse", "skill", "checkpoint_steps")
        if k in info
    }
    return (
        f"<h3>{html.escape(label)}</h3><pre>{html.escape(json.dumps(facts, indent=2))}</pre>"
        f"<details><summary>config</summary><pre>{html.escape(json.dumps(cfg, indent=2))}</pre></details>"
    )


def plot_loss_curve(records: list[dict], path: Path, title: str) -> None:
    """loss_curve.png of a training run from its metrics.jsonl records (train windows and validations)."""
    tr = [(r["step"], r["loss"]) for r in records if r.get("kind") == "train"]
    va = [(r["step"], r["val_loss"]) for r in records if r.get("kind") == "eval"]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    if tr:
        ax.plot(*zip(*tr), label="train loss (mean over log window)", lw=1)
    if va:
        ax.plot(*zip(*va), "o-", label="validation loss", lw=1.5)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("0.5 e^T W e")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    with atomic.replacing(path) as tmp:  # the loss curve is redrawn while training: a kill must not leave half
        fig.savefig(tmp)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------- evaluation report


def evaluation_figures(
    result: dict,
    predictions: dict,
    out: Path | None = None,
    cell: tuple[int, int] | None = None,
    vo_trajectories: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
) -> dict[str, bytes]:
    """The evaluation's PNGs (written to `out` too when given): heatmap, CDFs, VO trajectories, one cell's path.

    vo_trajectories: {run name: (ground truth [n,3], VO estimate [n,3])} integrated paths, plotted when given.
    """
    runs = result["runs"]
    names = {int(k): v for k, v in result["run_names"].items()}
    R = len(runs)
    rmse = np.full((R, R, 3), np.nan)
    for c in result["cells"]:
        i, j = runs.index(c["repeat"]), runs.index(c["teach"])
        rmse[i, j] = [np.nan if c["rmse"][k] is None else c["rmse"][k] for k in DOF_TITLES]
    path = (lambda name: Path(out) / name) if out is not None else (lambda name: None)
    figs = {"rmse_heatmap.png": fig_heatmap(rmse, [names[r] for r in runs], path("rmse_heatmap.png"))}

    err = np.asarray(predictions["pred"], np.float64) - np.asarray(predictions["target"], np.float64)
    err[:, 2] = np.degrees(geometry.wrap_angle(err[:, 2]))
    is_vo = predictions["repeat"] == predictions["teach"]
    groups = {}
    for r in runs:
        sel = (predictions["repeat"] == r) & ~is_vo
        if sel.any():
            groups[f"loc, repeat {short_name(names[r], 18)}"] = (err[sel, 1], err[sel, 2])
    if is_vo.any():
        groups["VO (all diagonal cells)"] = (err[is_vo, 1], err[is_vo, 2])
    figs["error_cdf.png"] = fig_error_cdf(groups, path("error_cdf.png"))

    if vo_trajectories:
        figs["vo_trajectories.png"] = fig_trajectories(vo_trajectories, path("vo_trajectories.png"))

    if cell is None:
        fp = result.get("follow_pair")
        cell = (fp[1], fp[0]) if fp else (runs[0], runs[0])
    r, m = cell
    sel = (predictions["repeat"] == r) & (predictions["teach"] == m)
    if sel.any():
        kind = "VO" if r == m else "localization"
        figs["cell_path.png"] = fig_along_path(
            {"prediction": predictions["pred"][sel]},
            predictions["target"][sel],
            f"{kind}: repeat {names[r]} (run {r}) against teach {names[m]} (run {m})",
            path("cell_path.png"),
            xlabel="repeat keyframe (in order along the run)",
        )
    return figs


def write_report(
    out: Path | str,
    result: dict,
    predictions: dict,
    cell: tuple[int, int] | None = None,
    vo_trajectories: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
    extra_sections: list[tuple[str, str]] = (),
    pictures: dict | None = None,
) -> Path:
    """Write the evaluation figures and report.html into `out`; returns the report's path.

    `cell` = (repeat, teach) is the one plotted along its path (default: the suggested path-following pair).
    `pictures`: {"runs": examples.run_keyframes(...), "cells": [examples.cell_examples(...)]}, shown when given.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    figs = evaluation_figures(result, predictions, out, cell=cell, vo_trajectories=vo_trajectories)
    captions = {
        "rmse_heatmap.png": "RMSE per DOF over the table (rows: repeat runs, columns: teach runs; diagonal: VO).",
        "error_cdf.png": "Cumulative distributions of |y| and |θ| errors per repeat run (localization) and for VO.",
        "vo_trajectories.png": "Each test run's VO steps integrated from its first keyframe against the ground "
        "truth (as the paper's Figs. 5-6).",
        "cell_path.png": "One cell, y and θ along the path: the target against the network's prediction.",
    }
    fig_html = "".join(f'<p class="note">{html.escape(captions[k])}</p>{img_html(v, k)}' for k, v in figs.items())
    n_total = sum(c["n"] for c in result["cells"])
    intro = (
        f'<p class="note">Data: {html.escape(str(result.get("data_root", "")))}; '
        f"{len(result['runs'])} test runs, {n_total} pairs. Cells give the RMSE of x and y in metres and θ in "
        f"degrees; colour is the skill, RMSE divided by the RMSE of predicting the training labels' mean "
        f"(green 0, yellow 0.5, red 1 or more). The last row is that mean predictor's RMSE pooled over each "
        f"column's localization cells, for scale.</p>"
    )
    names = {int(k): v for k, v in result["run_names"].items()}
    recall_sections = []
    if result.get("recall"):
        recall_sections.append(("Recall at pose-error thresholds", recall_html(result)))
        if result["recall"].get("by_condition"):
            png = fig_recall_by_condition(result["recall"], out / "recall_by_condition.png")
            recall_sections.append(
                ("Recall by condition pair", condition_html(result) + img_html(png, "recall_by_condition.png"))
            )
    if pictures:
        recall_sections.append(("Example keyframes of each test run (left images)", keyframes_html(pictures["runs"])))
        if pictures.get("cells"):
            recall_sections.append(
                (
                    "The worst pairs of the three worst localization cells (and of any asked for)",
                    worst_pairs_html(pictures["cells"], names),
                )
            )
    sections = [
        ("", intro),
        ("RMSE table", table_html(result)),
        ("", SYSTEM_BEGIN + SYSTEM_END),
        *recall_sections,
        *extra_sections,
        ("Figures", fig_html),
        (
            "Where the networks came from",
            provenance_html(result.get("vo", {}), "VO network")
            + provenance_html(result.get("loc", {}), "Localization network"),
        ),
    ]
    page = html_page("DeepMEL evaluation", sections)
    path = out / "report.html"
    atomic.write_text(path, page)
    return path
