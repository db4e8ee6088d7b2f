"""report.html's system sections: the RMSE table against the truth (where the data has its exact poses), the
refinement's table and recall beside the first stage's and the baseline's, its alignment figure, and follow --all's
integrity table with a Stanford diagram of every pair's keyframes.

Rendered from files only (rmse.json, refine.json, alignment.png, follow_all.json and the pairs' follow.npz) into the
block report.write_report leaves after the RMSE table; nothing here runs a network or the refinement.

The wiring: report.html is written by evaluate, and the later stages are computed after it, so each one that writes
next to an evaluation records its output folder as a source of that report and re-renders the block from every
source recorded (EVAL/report_sources.json), leaving the first stage's sections as evaluate wrote them:
- evaluate: update(out, replace=True, refine=out/refine when --refine): a fresh evaluation has only its own sources;
- evaluate_refinement (python -m deepmel_jax.refine, the demo) given EVAL/predictions.npz: update(EVAL, refine=out);
- follow --all: update(EVAL, follow_all=out) by whoever knows the evaluation it follows.
"""

from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

from .. import atomic
from ..data.posegraph import PoseGraph
from ..errors import ConfigError, read_json
from . import integrity, report, tables
from .report import SYSTEM_BEGIN, SYSTEM_END, img_html, skill_color
from .tables import fmt_sig, pct

SOURCES = "report_sources.json"
KINDS = {"loc": "Localization", "vo": "VO"}
DOF = (("x_m", "x", "m"), ("y_m", "y", "m"), ("theta_deg", "θ", "°"))


def update(eval_dir, refine=None, follow_all=None, replace: bool = False) -> Path:
    """Record `refine` (an evaluate_refinement output) and `follow_all` (a follow --all output) as sources of
    EVAL_DIR/report.html (replace: they are its only ones, for a fresh evaluation) and render its system sections
    from every source recorded; returns the report's path."""
    eval_dir = Path(eval_dir)
    known = {} if replace else sources(eval_dir)
    for key, folder in (("refine", refine), ("follow_all", follow_all)):
        if folder is not None:
            known[key] = str(Path(folder).resolve())
    if known:
        atomic.write_text(eval_dir / SOURCES, json.dumps(known, indent=2) + "\n")
    else:
        (eval_dir / SOURCES).unlink(missing_ok=True)
    return render(eval_dir)


def sources(eval_dir) -> dict[str, str]:
    """{"refine": folder, "follow_all": folder}, those recorded for EVAL_DIR/report.html."""
    f = Path(eval_dir) / SOURCES
    return read_json(f, "") if f.is_file() else {}


def render(eval_dir) -> Path:
    """Rewrite EVAL_DIR/report.html's system block from its recorded sources; the rest of the page is unchanged."""
    eval_dir = Path(eval_dir)
    path = eval_dir / "report.html"
    if not path.is_file():
        raise ConfigError(f"{eval_dir}: no report.html; write the evaluation first (python -m deepmel_jax.evaluate)")
    page = path.read_text(encoding="utf-8")
    if SYSTEM_BEGIN not in page or SYSTEM_END not in page:
        raise ConfigError(f"{path}: written by an older evaluate, without a place for the later stages; rerun evaluate")
    src = sources(eval_dir)
    sections = truth_sections(eval_dir)
    if "refine" in src:
        sections += refine_sections(Path(src["refine"]), eval_dir)
    if "follow_all" in src:
        sections += follow_all_sections(Path(src["follow_all"]), eval_dir)
    head, rest = page.split(SYSTEM_BEGIN, 1)
    tail = rest.split(SYSTEM_END, 1)[1]
    atomic.write_text(path, head + SYSTEM_BEGIN + report.sections_html(sections) + SYSTEM_END + tail)
    return path


# ----------------------------------------------------------------------------------------------- the refinement


def _dofs(rmse: dict, skill: dict | None = None) -> str:
    """x, y, θ RMSE as report.table_html writes them, each coloured by its skill (refine.json's) when given."""
    return "".join(
        f'<div style="background:{skill_color(skill[k]) if skill else "#f4f4f4"}">{sym} {fmt_sig(rmse[k])}{unit}</div>'
        for k, sym, unit in DOF
    )


def refine_table_html(kind: str, entry: dict) -> str:
    """One kind's rows of refine.json (its cells, then the pooled rows): the first stage and the refinement on all
    pairs, on the pairs the baseline answered the baseline beside both and, where the data has its exact poses,
    both against the truth."""
    rows = entry["rows"]
    has_base, has_truth = "on_baseline_pairs" in rows[0], "truth" in rows[0]
    h = [
        f"<h3>{KINDS[kind]} cells ({entry['pairs']} pairs)</h3>"
        f'<p class="note">The first stage: {html.escape(entry["init"])}.</p>'
        f'<table class="rmse" id="refine-{kind}"><thead><tr><th rowspan="2">cell</th>'
        '<th colspan="4">all pairs</th>'
        + ('<th colspan="4">the pairs the baseline answered</th>' if has_base else "")
        + ('<th colspan="3">against the truth</th>' if has_truth else "")
        + "</tr><tr><th>n</th><th>first stage</th><th>refined</th><th>refinement failed</th>"
        + ("<th>n</th><th>baseline</th><th>first stage</th><th>refined</th>" if has_base else "")
        + ("<th>first stage</th><th>refined</th><th>the labels</th>" if has_truth else "")
        + "</tr></thead><tbody>"
    ]
    for r in rows:
        cls = ' class="pooled"' if r["cell"].startswith("pooled") else ""
        h.append(
            f"<tr{cls}><th>{html.escape(r['cell'])}</th><td>{r['n']}</td>"
            f"<td>{_dofs(r['first_stage'], r['skill_first_stage'])}</td>"
            f"<td>{_dofs(r['refined'], r['skill_refined'])}</td><td>{r['refine_failed']}</td>"
        )
        if has_base:
            b = r["on_baseline_pairs"]
            h.append(
                f"<td>{b['n']} ({pct(r['baseline_coverage'])})</td><td>{_dofs(b['baseline'])}</td>"
                f"<td>{_dofs(b['first_stage'])}</td><td>{_dofs(b['refined'])}</td>"
            )
        if has_truth:
            t = r["truth"]
            h.append(f"<td>{_dofs(t['first_stage'])}</td><td>{_dofs(t['refined'])}</td><td>{_dofs(t['labels'])}</td>")
        h.append("</tr>")
    h.append("</tbody></table>")
    return "".join(h)


def refine_sections(folder: Path, eval_dir: Path) -> list[tuple[str, str]]:
    """The refinement's table, the recall of the first stage, the refinement and the baseline (pooled and by
    condition pair) and its alignment figure, from FOLDER's refine.json and alignment.png."""
    ref = read_json(folder / "refine.json", f"{folder}: no refine.json; rerun python -m deepmel_jax.refine there")
    if "recall" not in ref:
        raise ConfigError(f"{folder / 'refine.json'}: written by an older version, without its recall; rerun it")
    intro = (
        f'<p class="note">The first stage refined by {html.escape(ref["refine_workdir"])} '
        f"({ref['features']} features), from {html.escape(str(folder / 'refine.json'))}. RMSE of x and y in "
        "metres and θ in degrees, coloured by skill as in the table above; the baseline columns hold the pairs the "
        "classical baseline answered, with the first stage and the refinement on the same pairs.</p>"
    )
    kinds = sorted(ref["kinds"], key=lambda k: k != "loc")  # localization first, as the table above
    body = intro + "".join(refine_table_html(k, ref["kinds"][k]) for k in kinds)
    sections = [("The system: first stage, refinement and baseline", body)]
    result = {"recall": ref["recall"], "run_names": ref["run_names"]}
    rec = report.recall_html(result)
    if ref["recall"].get("by_condition"):
        png = report.fig_recall_by_condition(ref["recall"], eval_dir / "refine_recall_by_condition.png")
        rec += "<h3>By condition pair</h3>" + report.condition_html(result)
        rec += img_html(png, "refine_recall_by_condition.png")
    sections.append(("Recall of the first stage, the refinement and the baseline", rec))
    fig = folder / "alignment.png"
    if fig.is_file():
        pairs = ref.get("alignment_figure", {}).get("pairs", [])
        errs = "; ".join(f"{p['init_px']:.1f} px → {p['refined_px']:.1f} px" for p in pairs)
        sections.append(
            (
                "The refinement's alignment",
                '<p class="note">Three localization pairs, each the live left image enlarged: the taught points '
                "projected under an initial pose (red; the truth plus refine.init_noise), under its "
                f"refinement (green) and under the truth (white). Median reprojection error per pair: {errs}.</p>"
                + img_html(fig.read_bytes(), "alignment.png"),
            )
        )
    return sections


# ----------------------------------------------------------------------------------------------- follow --all


def stanford_arrays(folder: Path, result: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(error [n, 3], protection level [n, 3], tracking [n]) of every keyframe of every pair of a follow --all output
    (its result: follow_all.json), from the pairs' follow.npz: the error as follow.json's integrity counts it."""
    graph = PoseGraph.from_dataset(Path(result["data_root"]), check_images=False)
    errors, protection, tracking = [], [], []
    for r in result["pairs"]:
        f = folder / f"{r['repeat']}_on_{r['teach']}" / "follow.npz"
        try:
            with np.load(f) as z:
                path = {k: z[k] for k in ("fused", "target", "chosen_teach_index", "gt_teach_index", "protection")}
                status = z["status"]
        except (OSError, KeyError, ValueError) as e:
            raise ConfigError(f"{f}: not a follow.npz with protection levels ({e}); rerun follow --all") from None
        errors.append(integrity.errors(path, len(graph.poses(r["teach"])), graph.closed_loop))
        protection.append(path["protection"])
        tracking.append(status == integrity.TRACKING)
    return np.concatenate(errors), np.concatenate(protection), np.concatenate(tracking)


def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def follow_all_table_html(result: dict) -> str:
    """follow_all.md's table: one row per ordered pair, the pooled figures below."""
    h = [
        '<table class="rmse" id="follow-all"><thead><tr><th>repeat on teach</th><th>keyframes</th>'
        "<th>availability</th><th>HMI (lateral / heading / along)</th><th>lost</th><th>relocalizations</th>"
        "<th>fused y RMSE</th><th>fused θ RMSE</th><th>max tracking error</th></tr></thead><tbody>"
    ]
    for r in result["pairs"]:
        c, f, m = r["hmi_per_component"], r["rmse_fused"], r["tracking_error_max"]
        h.append(
            f"<tr><th>{html.escape(r['repeat_name'])} ({r['repeat']}) on {html.escape(r['teach_name'])} "
            f"({r['teach']})</th><td>{r['n']}</td><td>{pct(r['availability'], 1)}</td>"
            f"<td>{r['hmi']} ({c['lateral_m']} / {c['heading_deg']} / {c['along_keyframes']})</td><td>{r['lost']}</td>"
            f"<td>{r['relocalizations']}</td><td>{_fmt(f['y_m'], '.3f')} m</td><td>{_fmt(f['theta_deg'], '.2f')}°</td>"
            f"<td>{_fmt(m['lateral_m'], '.3f')} m / {_fmt(m['heading_deg'], '.2f')}° / "
            f"{_fmt(m['along_keyframes'], '.0f')} kf</td></tr>"
        )
    h.append("</tbody></table>")
    p, lim = result["pooled"], result["limits"]
    h.append(
        f'<p class="note">Pooled: {p["pairs"]} pairs, {p["n"]} keyframes, {p["hmi"]} HMI ({p["hmi_rate"]:.3%}), '
        f"availability {p['availability']:.1%} (lowest pair {p['availability_min']:.1%}). Alert limits "
        f"{lim['alert_lateral_m']} m lateral, {lim['alert_heading_deg']}° heading, {lim['alert_along_keyframes']} "
        f"teach keyframe(s) along track; HMI: an error above its alert limit while tracking.</p>"
    )
    return "".join(h)


def follow_all_sections(folder: Path, eval_dir: Path) -> list[tuple[str, str]]:
    """follow --all's table and the Stanford diagram of all its pairs' keyframes, from FOLDER's follow_all.json."""
    result = read_json(folder / "follow_all.json", f"{folder}: no follow_all.json; rerun follow --all --out {folder}")
    lim = result["limits"]
    limits = (lim["alert_lateral_m"], lim["alert_heading_deg"], lim["alert_along_keyframes"])
    p = result["pooled"]
    png = report.fig_stanford(
        *stanford_arrays(folder, result),
        limits,
        eval_dir / "follow_all_stanford.png",
        title=f"Every ordered pair ({p['pairs']} pairs, {p['n']} keyframes): error against protection level",
    )
    refined = f", refined by {html.escape(result['refine']['workdir'])}" if "refine" in result else ""
    body = (
        f'<p class="note">Every ordered pair of the test runs followed by the networks{refined} '
        f"({html.escape(str(folder / 'follow_all.json'))}).</p>"
        + follow_all_table_html(result)
        + '<p class="note">Stanford diagram of every keyframe of every pair: the error against the protection level '
        "claimed, per component; points below the diagonal claimed less than their error, points right of the "
        "dashed alert limit while tracking are hazardously misleading (HMI); no bound is drawn at the top edge.</p>"
        + img_html(png, "follow_all_stanford.png")
    )
    return [("Path following on every pair: integrity (follow --all)", body)]


# ----------------------------------------------------------------------------------------------- the truth


def truth_sections(eval_dir: Path) -> list[tuple[str, str]]:
    """The section of EVAL_DIR/rmse.json's "truth", none when it has none (data without truth/)."""
    f = eval_dir / "rmse.json"
    result = read_json(f, "") if f.is_file() else {}
    return [truth_section_html(result)] if isinstance(result, dict) and result.get("truth") else []


def truth_section_html(result: dict) -> tuple[str, str]:
    """evaluate's report.html section of rmse.json's "truth" (evaluation.truth): the RMSE table against the truth,
    as the one against the labels (coloured by skill against the truth), and each pooled kind's figures against
    both and its labels' own error."""
    sec = result["truth"]
    lines = []
    for key in tables.POOLS:
        for kind in ("loc", "vo"):
            pool = sec.get(key, {}).get(kind)
            if pool:
                labels = result.get(key, {}).get(kind)
                lines.append(
                    f"<li>{html.escape(tables.pooled_line(sec, key, kind))}"
                    + (f"; against the labels {html.escape(tables.cell_text(labels['rmse']))}" if labels else "")
                    + f"; the labels' own error {html.escape(tables.cell_text(pool['label_rmse']))}</li>"
                )
    note = f'<p class="note">{html.escape(tables.TRUTH_NOTE)}</p>'
    return "RMSE against the truth", note + report.table_html(tables.truth_view(result)) + f"<ul>{''.join(lines)}</ul>"
