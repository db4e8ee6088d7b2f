"""The network against the classical baseline, cell by cell: a markdown table, an HTML table and a figure.

Pure presentation of two rmse.json dicts (evaluate's and baseline's) and dataset.json's run conditions: nothing
here runs a network or a feature pipeline, reads a dataset, or imports cv2 or JAX.
"""

from __future__ import annotations

import html
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..nets.metrics import DOF_KEYS
from . import recall
from .report import plt, save_png
from .tables import cell_text, fmt_sig, md_table, run_label

WIN_RULE = (
    "the lower RMSE in at least 2 of x, y, θ, the baseline's with each failure answered by the mean "
    "predictor, so that both cover every pair of the cell"
)
CONDITION_CHANGE = (
    "condition change between a repeat and a teach run = lighting steps (day / low sun / night: "
    "0, 1 or 2) + 1 if the season differs + 1 if the weather differs, from dataset.json's "
    "time_of_day, headlights, season and weather; low sun is before 9:00 or from 17:00"
)


def _cells(result: dict) -> dict[tuple[int, int], dict]:
    return {(int(c["repeat"]), int(c["teach"])): c for c in result["cells"]}


def winner(net_rmse: dict, base_rmse: dict) -> str | None:
    """ "network", "baseline" (see WIN_RULE), or None when a DOF is missing on either side."""
    a = [net_rmse.get(k) for k in DOF_KEYS]
    b = [base_rmse.get(k) for k in DOF_KEYS]
    if any(v is None for v in a + b):
        return None
    return "network" if sum(x < y for x, y in zip(a, b)) >= 2 else "baseline"


def side_by_side(net_result: dict, base_result: dict) -> list[dict]:
    """One row per cell of the network's table: both RMSEs, the baseline's success rate, and the winner."""
    base = _cells(base_result)
    rows = []
    for key, c in _cells(net_result).items():
        b = base.get(key)
        rows.append(
            {
                "repeat": key[0],
                "teach": key[1],
                "repeat_name": c["repeat_name"],
                "teach_name": c["teach_name"],
                "kind": c["kind"],
                "n": c["n"],
                "network_rmse": c["rmse"],
                "baseline_rmse": b["rmse"] if b else None,
                "baseline_rmse_fail_as_mean": b["rmse_fail_as_mean"] if b else None,
                "baseline_success_rate": b["success_rate"] if b else None,
                "winner": winner(c["rmse"], b["rmse_fail_as_mean"]) if b else None,
            }
        )
    return rows


def beats_line(rows: list[dict]) -> str:
    loc = [r for r in rows if r["kind"] == "loc"]
    k = sum(r["winner"] == "network" for r in loc)
    return f"network beats baseline in {k} of {len(loc)} localization cells"


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.0f}%"


def side_by_side_markdown(net_result: dict, base_result: dict, rows: list[dict] | None = None) -> str:
    """Per cell: the network's RMSE, the baseline's RMSE (over its successes and with failures answered by the mean
    predictor) and success rate, and which one wins; then the count of localization cells the network wins.
    `rows`: side_by_side(net_result, base_result), when already at hand."""
    rows = side_by_side(net_result, base_result) if rows is None else rows
    names = {int(k): v for k, v in net_result["run_names"].items()}
    head = [
        "repeat",
        "teach",
        "kind",
        "n",
        "network",
        "baseline (successes)",
        "baseline success",
        "baseline (failures as mean)",
        "winner",
    ]
    body = [
        [
            run_label(r["repeat"], names.get(r["repeat"], r["repeat_name"])),
            run_label(r["teach"], names.get(r["teach"], r["teach_name"])),
            r["kind"].upper(),
            str(r["n"]),
            cell_text(r["network_rmse"]),
            cell_text(r["baseline_rmse"]) if r["baseline_rmse"] else "-",
            _pct(r["baseline_success_rate"]),
            cell_text(r["baseline_rmse_fail_as_mean"]) if r["baseline_rmse_fail_as_mean"] else "-",
            r["winner"] or "-",
        ]
        for r in rows
    ]
    lines = [
        "# The network against the classical baseline: x, y in m, θ in degrees",
        "",
        f"Winner: {WIN_RULE}.",
        "",
    ] + md_table(head, body)
    lines += ["", beats_line(rows) + ".", ""]
    return "\n".join(lines)


def _dof_html(rmse: dict | None) -> str:
    if not rmse:
        return "-"
    return "<br>".join(
        f"{sym} {fmt_sig(rmse[k])}{unit}"
        for k, sym, unit in (("x_m", "x", "m"), ("y_m", "y", "m"), ("theta_deg", "θ", "°"))
    )


def side_by_side_html(net_result: dict, base_result: dict, rows: list[dict] | None = None) -> str:
    """The side-by-side table for report.html (report.PAGE_CSS's table.rmse style), the count line below it.
    `rows`: side_by_side(net_result, base_result), when already at hand."""
    rows = side_by_side(net_result, base_result) if rows is None else rows
    names = {int(k): v for k, v in net_result["run_names"].items()}
    h = [
        '<table class="rmse"><thead><tr><th>repeat</th><th>teach</th><th>kind</th><th>n</th><th>network</th>'
        "<th>baseline (successes)</th><th>baseline success</th><th>baseline (failures as mean)</th>"
        "<th>winner</th></tr></thead><tbody>"
    ]
    for r in rows:
        win = r["winner"] or "-"
        style = {"network": "#d8f0d8", "baseline": "#f6dcd0"}.get(win, "#eeeeee")
        h.append(
            f'<tr class="{r["kind"]}"><th>{html.escape(run_label(r["repeat"], names[r["repeat"]]))}</th>'
            f"<th>{html.escape(run_label(r['teach'], names[r['teach']]))}</th><td>{r['kind'].upper()}</td>"
            f"<td>{r['n']}</td><td>{_dof_html(r['network_rmse'])}</td><td>{_dof_html(r['baseline_rmse'])}</td>"
            f"<td>{_pct(r['baseline_success_rate'])}</td><td>{_dof_html(r['baseline_rmse_fail_as_mean'])}</td>"
            f'<td style="background:{style}">{win}</td></tr>'
        )
    h.append("</tbody></table>")
    h.append(f'<p class="note">Winner: {html.escape(WIN_RULE)}. {html.escape(beats_line(rows))}.</p>')
    return "".join(h)


# ----------------------------------------------------------------------------------------------- conditions


LIGHTING_STEPS = {"day": 0, "low sun": 1, "night": 2}


def _lighting(cond: Mapping) -> int:
    """0 day, 1 low sun, 2 night (headlights): recall.lighting as a step count."""
    return LIGHTING_STEPS[recall.lighting(cond)]


def condition_change(a: Mapping, b: Mapping) -> int:
    """The condition change between two runs' dataset.json entries (see CONDITION_CHANGE): 0 (same) to 4."""
    return (
        abs(_lighting(a) - _lighting(b))
        + int(a.get("season") != b.get("season"))
        + int(a.get("weather") != b.get("weather"))
    )


def _by_run(run_conditions) -> dict[int, Mapping]:
    if isinstance(run_conditions, Mapping):
        return {int(k): v for k, v in run_conditions.items()}
    return {int(e["run"]): e for e in run_conditions}


def fig_success_vs_condition(
    base_result: dict, run_conditions: Sequence[Mapping] | Mapping[int, Mapping], path: Path | str | None = None
) -> bytes:
    """The baseline's success rate per localization cell against the condition change of its two runs (PNG bytes;
    also written to `path`); colour: the season differs, triangles: one run is at night. run_conditions:
    dataset.json's "runs" list, or a dict run id -> that entry."""
    conds = _by_run(run_conditions)
    xs, ys, season, night = [], [], [], []
    for c in base_result["cells"]:
        if c["kind"] != "loc" or c["success_rate"] is None:
            continue
        r, m = int(c["repeat"]), int(c["teach"])
        if r not in conds or m not in conds:
            continue
        xs.append(condition_change(conds[r], conds[m]))
        ys.append(100.0 * c["success_rate"])
        season.append(conds[r].get("season") != conds[m].get("season"))
        night.append(_lighting(conds[r]) == 2 or _lighting(conds[m]) == 2)
    fig, ax = plt.subplots(figsize=(6.4, 4.2), layout="constrained")
    xs_a, ys_a = np.asarray(xs, float), np.asarray(ys, float)
    season_a, night_a = np.asarray(season, bool), np.asarray(night, bool)
    xj = xs_a + np.random.default_rng(0).uniform(-0.12, 0.12, len(xs_a))  # fixed jitter: the same figure each time
    for s_diff, colour in ((False, "tab:blue"), (True, "tab:orange")):
        for is_night, marker in ((False, "o"), (True, "^")):
            sel = (season_a == s_diff) & (night_a == is_night)
            if sel.any():
                label = ("season differs" if s_diff else "same season") + (", a night run" if is_night else "")
                ax.scatter(xj[sel], ys_a[sel], s=24, alpha=0.75, c=colour, marker=marker, label=label)
    levels = np.unique(xs_a)
    if len(levels):
        ax.plot(levels, [ys_a[xs_a == v].mean() for v in levels], "k-", lw=1.5, label="mean over cells")
    ax.set_xticks(range(0, 5))
    ax.set_xlim(-0.5, 4.5)
    ax.set_ylim(-3, 103)
    ax.set_xlabel("condition change (lighting steps + season differs + weather differs)")
    ax.set_ylabel("baseline success rate (%)")
    ax.set_title("Classical baseline: localization success against condition change", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    return save_png(fig, Path(path) if path is not None else None)
