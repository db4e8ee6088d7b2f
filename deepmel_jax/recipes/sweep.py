"""The demo's recipe over routes of the world and training seeds, one cell each, resumable, pooled into one table.

A cell is one route (`data.synth_seed`: a new loop with new objects) and one training seed (`train.seed`). Each
runs the demo's stages in order (the data, the VO, localization and refinement networks, the classical baseline,
the test table, the table with the refinement, `follow --all --refine`) in a folder of its own; a stage that ends
writes `stages/NAME.json` (its figures and its seconds), so a killed cell starts again at its first unfinished
stage (the trainers resume inside theirs from their checkpoints) and a finished cell (`cell.json`) is kept as it
is. No figure here is chosen: the recipe is the config's, fixed before the sweep starts.
"""

from __future__ import annotations

import json
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from .. import atomic
from ..config import load_config
from ..data import synth
from ..errors import ConfigError
from ..evaluation import baseline, evaluate, follow, integrity, system_report
from ..evaluation import refine as refine_eval
from ..training import refine as refine_training
from ..training import train

# The goals a cell and the pool are held to (issue 37's): no HMI and refined localization skill at most SKILL_GOAL
# per DOF in every cell; over all cells a lost share at most LOST_SHARE_GOAL and an HMI bound at most HMI_BOUND_GOAL.
SKILL_GOAL = 0.10
LOST_SHARE_GOAL = 1e-3
HMI_BOUND_GOAL = 2e-4
DOFS = ("x_m", "y_m", "theta_deg")
SWEEP_FILE = "sweep.json"
CELL_FILE = "cell.json"


@dataclass(frozen=True)
class Cell:
    """One route of the world (`data.synth_seed`) and one training seed (`train.seed`)."""

    route: int
    seed: int

    @property
    def name(self) -> str:
        return f"route{self.route}-seed{self.seed}"

    def overrides(self) -> list[str]:
        return [f"data.synth_seed={self.route}", f"train.seed={self.seed}"]


def plan_cells(routes: Sequence[int], seeds: Sequence[int], full_grid: bool = False) -> list[Cell]:
    """Every seed on the first route and the first seed on every other route; `full_grid`: every (route, seed)."""
    if not routes or not seeds:
        raise ConfigError("sweep: give at least one route and one seed")
    if len(set(routes)) < len(routes) or len(set(seeds)) < len(seeds):
        raise ConfigError(f"sweep: routes {list(routes)} and seeds {list(seeds)} must not repeat")
    if full_grid:
        return [Cell(r, s) for r in routes for s in seeds]
    return [Cell(routes[0], s) for s in seeds] + [Cell(r, seeds[0]) for r in routes[1:]]


@dataclass
class CellRun:
    """What a stage sees: the cell, its folder, the recipe's config name and overrides (the cell's included)."""

    cell: Cell
    folder: Path
    config: str
    overrides: list[str]
    vo_steps: int
    data_root: Path | None = None

    def cfg(self, *more: str):
        return load_config(self.config, self.overrides + list(more))


@dataclass(frozen=True)
class Stage:
    """One step of the recipe: `run(cell_run)` does the work and returns the small dict of figures kept."""

    name: str
    run: Callable[[CellRun], dict]


def _data(c: CellRun) -> dict:
    return {"data_root": str(synth.ensure_dataset(c.cfg().data))}


def _vo(c: CellRun) -> dict:
    more = ['train.task="vo"'] + ([f"train.max_steps={c.vo_steps}"] if c.vo_steps else [])
    s = train.train_and_evaluate(c.cfg(*more), c.folder / "vo", data_root=c.data_root)
    return {"steps": s.get("steps"), "best_step": s.get("best_step")}


def _loc(c: CellRun) -> dict:
    s = train.train_and_evaluate(c.cfg('train.task="loc"'), c.folder / "loc", data_root=c.data_root)
    return {"steps": s.get("steps"), "best_step": s.get("best_step")}


def _refine(c: CellRun) -> dict:
    s = refine_training.train_and_evaluate(c.cfg(), c.folder / "refine", data_root=c.data_root)
    return {k: s[k] for k in ("steps", "val_success", "val_median_px") if k in s}


def _baseline(c: CellRun) -> dict:
    r = baseline.baseline(data_root=c.data_root, config=c.config, out=c.folder / "baseline")
    return {"out": r["out"]}


def _evaluate(c: CellRun) -> dict:
    f = c.folder
    ev = evaluate.evaluate(f / "vo", f / "loc", data_root=c.data_root, out=f / "eval", baseline=f / "baseline")
    return {"skill_first_stage": ev["pooled"]["loc"]["skill"]}


def _refine_eval(c: CellRun) -> dict:
    f = c.folder
    rv = refine_eval.evaluate_refinement(
        f / "refine",
        c.data_root,
        c.config,
        c.overrides,
        predictions=f / "eval" / "predictions.npz",
        baseline=f / "baseline",
        out=f / "refine_eval",
    )
    pooled = rv["kinds"]["loc"]["rows"][-1]
    return {
        "n": pooled["n"],
        "skill_first_stage": pooled["skill_first_stage"],
        "skill_refined": pooled["skill_refined"],
        "refine_failed": pooled["refine_failed"],
    }


def _follow_all(c: CellRun) -> dict:
    f = c.folder
    evals = [o for o in c.overrides if o.startswith("eval.")]  # follow takes these; the rest shaped the training
    res = follow.follow_all(
        f / "vo", f / "loc", data_root=c.data_root, out=f / "follow_all", refine=f / "refine", overrides=evals
    )
    system_report.update(f / "eval", follow_all=f / "follow_all")  # the cell's report.html shows them too
    p = res["pooled"]
    return {
        "pairs": p["pairs"],
        "n": p["n"],
        "hmi": p["hmi"],
        "availability": p["availability"],
        "lost": sum(r["lost"] for r in res["pairs"]),
    }


RECIPE = (
    Stage("data", _data),
    Stage("vo", _vo),
    Stage("loc", _loc),
    Stage("refine", _refine),
    Stage("baseline", _baseline),
    Stage("evaluate", _evaluate),
    Stage("refine_eval", _refine_eval),
    Stage("follow_all", _follow_all),
)


def check_sweep_folder(out: Path, config: str, overrides: Sequence[str], vo_steps: int) -> None:
    """Write sweep.json on first use; refuse a folder that holds a sweep of another recipe (its cells would mix)."""
    want = {"config": config, "overrides": list(overrides), "vo_steps": vo_steps}
    path = out / SWEEP_FILE
    if path.exists():
        have = json.loads(path.read_text())
        if {k: have.get(k) for k in want} != want:
            raise ConfigError(
                f"{path}: this folder holds a sweep of config {have.get('config')!r} with overrides "
                f"{have.get('overrides')} and vo_steps {have.get('vo_steps')}, not {want}; pick another --out"
            )
        return
    out.mkdir(parents=True, exist_ok=True)
    atomic.write_text(path, json.dumps(want, indent=2) + "\n")


def stage_record(folder: Path, name: str) -> dict | None:
    path = folder / "stages" / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def cell_done(out: Path, cell: Cell) -> dict | None:
    path = out / cell.name / CELL_FILE
    return json.loads(path.read_text()) if path.exists() else None


def run_cell(
    out: Path,
    cell: Cell,
    config: str,
    overrides: Sequence[str] = (),
    vo_steps: int = 0,
    stages: Sequence[Stage] = RECIPE,
    say: Callable[[str], None] = print,
) -> dict:
    """Run `cell`'s unfinished stages in order, keeping each finished one's record; returns cell.json's dict."""
    done = cell_done(out, cell)
    if done is not None:
        return done
    folder = out / cell.name
    (folder / "stages").mkdir(parents=True, exist_ok=True)
    run = CellRun(cell, folder, config, list(overrides) + cell.overrides(), vo_steps)
    records = {}
    for i, stage in enumerate(stages):
        rec = stage_record(folder, stage.name)
        if rec is None:
            say(f"[sweep] {cell.name}: stage {i + 1}/{len(stages)} {stage.name}")
            t0 = time.perf_counter()
            result = stage.run(run)
            rec = {"seconds": time.perf_counter() - t0, "result": result}
            atomic.write_text(folder / "stages" / f"{stage.name}.json", json.dumps(rec, indent=2) + "\n")
            say(f"[sweep] {cell.name}: {stage.name} done in {rec['seconds']:.0f} s")
        records[stage.name] = rec
        if stage.name == "data":
            run.data_root = Path(rec["result"]["data_root"])
    summary = {
        "cell": cell.name,
        "route": cell.route,
        "seed": cell.seed,
        "overrides": run.overrides,
        "seconds": sum(r["seconds"] for r in records.values()),
        "stages": {k: r["result"] for k, r in records.items()},
    }
    atomic.write_text(folder / CELL_FILE, json.dumps(summary, indent=2) + "\n")
    return summary


def estimate_seconds(out: Path, cells: Sequence[Cell], stages: Sequence[Stage], prior_s: float | None) -> dict:
    """Seconds left: each unfinished stage at the median of that stage's finished runs in this sweep, else at
    `prior_s` per cell spread evenly over the stages (None: unknown until a stage has finished)."""
    seen: dict[str, list[float]] = {}
    for c in cells:
        for s in stages:
            rec = stage_record(out / c.name, s.name)
            if rec is not None:
                seen.setdefault(s.name, []).append(rec["seconds"])
    left, unknown = 0.0, 0
    for c in cells:
        if cell_done(out, c) is not None:
            continue
        for s in stages:
            if stage_record(out / c.name, s.name) is not None:
                continue
            if s.name in seen:
                left += statistics.median(seen[s.name])
            elif prior_s is not None:
                left += prior_s / len(stages)
            else:
                unknown += 1
    return {"seconds": left, "stages_unknown": unknown}


def print_plan(
    out: str | Path,
    cells: Sequence[Cell],
    config: str,
    prior_s: float | None,
    stages: Sequence[Stage] = RECIPE,
    say: Callable[[str], None] = print,
) -> dict:
    """The cells, which are finished, and the time left; returns estimate_seconds' dict."""
    out = Path(out)
    say(f"[sweep] {len(cells)} cells of config {config!r} in {out}, stages {', '.join(s.name for s in stages)}:")
    for c in cells:
        done = sum(stage_record(out / c.name, s.name) is not None for s in stages)
        state = "finished, kept" if cell_done(out, c) else f"{done}/{len(stages)} stages done"
        say(f"[sweep]   {c.name} ({' '.join(c.overrides())}): {state}")
    est = estimate_seconds(out, cells, stages, prior_s)
    unknown = f" and {est['stages_unknown']} stages not yet timed" if est["stages_unknown"] else ""
    say(f"[sweep] estimate: about {est['seconds'] / 3600:.1f} h on this machine{unknown}")
    return est


def run_sweep(
    out: str | Path,
    cells: Sequence[Cell],
    config: str,
    overrides: Sequence[str] = (),
    vo_steps: int = 0,
    stages: Sequence[Stage] = RECIPE,
    prior_s: float | None = None,
    say: Callable[[str], None] = print,
) -> dict:
    """Every cell of the plan (finished ones kept), then sweep.md and sweep_table.json; returns the table."""
    out = Path(out)
    check_sweep_folder(out, config, overrides, vo_steps)
    print_plan(out, cells, config, prior_s, stages, say)
    for i, c in enumerate(cells):
        est = estimate_seconds(out, cells, stages, prior_s)
        unknown = f" (+{est['stages_unknown']} stages not yet timed)" if est["stages_unknown"] else ""
        say(f"[sweep] cell {i + 1}/{len(cells)} {c.name}; about {est['seconds'] / 60:.0f} min left{unknown}")
        run_cell(out, c, config, overrides, vo_steps, stages, say)
    table = sweep_table([cell_done(out, c) for c in cells])
    atomic.write_text(out / "sweep_table.json", json.dumps(table, indent=2) + "\n")
    atomic.write_text(out / "sweep.md", sweep_markdown(table))
    return table


def cell_row(summary: dict) -> dict:
    """A cell's row: pooled first-stage and refined localization skill, HMI, availability, lost, and its goals."""
    st = summary["stages"]
    fa, rv = st["follow_all"], st["refine_eval"]
    skill = rv["skill_refined"]
    row = {
        "cell": summary["cell"],
        "route": summary["route"],
        "seed": summary["seed"],
        "skill_first_stage": rv["skill_first_stage"],
        "skill_refined": skill,
        "refine_failed": rv["refine_failed"],
        "n": fa["n"],
        "availability": fa["availability"],
        "lost": fa["lost"],
        **integrity.hmi_record(fa["hmi"], fa["n"]),
    }
    misses = [f"refined {d} skill {skill[d]:.3f} > {SKILL_GOAL}" for d in DOFS if not skill[d] <= SKILL_GOAL]
    if fa["hmi"]:
        misses.append(f"{fa['hmi']} HMI")
    row["misses"] = misses
    return row


def sweep_table(summaries: Sequence[dict]) -> dict:
    """Per-cell rows, the pool over all cells (HMI with its upper bound, availability, lost share), the median and
    the worst cell per refined DOF, and the goals each misses."""
    rows = [cell_row(s) for s in summaries]
    n = sum(r["n"] for r in rows)
    lost = sum(r["lost"] for r in rows)
    pooled = {
        "cells": len(rows),
        "n": n,
        **integrity.hmi_record(sum(r["hmi"] for r in rows), n),
        "availability": sum(r["availability"] * r["n"] for r in rows) / n if n else 0.0,
        "lost": lost,
        "lost_share": lost / n if n else 0.0,
    }
    misses = [f"{r['cell']}: {m}" for r in rows for m in r["misses"]]
    if not pooled["lost_share"] <= LOST_SHARE_GOAL:
        misses.append(f"pooled: {pooled['lost_share']:.3%} of keyframes lost > {LOST_SHARE_GOAL:.1%}")
    if not pooled["hmi_bound"] <= HMI_BOUND_GOAL:
        misses.append(f"pooled: HMI bound {pooled['hmi_bound']:.1e} > {HMI_BOUND_GOAL:.0e}")
    spread = {
        d: {
            "median": statistics.median(r["skill_refined"][d] for r in rows),
            "worst": max(rows, key=lambda r: r["skill_refined"][d])["cell"],
            "worst_skill": max(r["skill_refined"][d] for r in rows),
        }
        for d in DOFS
    }
    return {"rows": rows, "pooled": pooled, "refined_skill_spread": spread, "misses": misses}


def sweep_markdown(table: dict) -> str:
    p = table["pooled"]
    lines = [
        "# The recipe over routes and training seeds",
        "",
        "| cell | route | seed | first stage skill x / y / θ | refined skill x / y / θ | refine failed | "
        "keyframes | HMI (95 % bound) | availability | lost | misses |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in table["rows"]:
        s0, s1 = r["skill_first_stage"], r["skill_refined"]
        lines.append(
            f"| {r['cell']} | {r['route']} | {r['seed']} | {' / '.join(f'{s0[d]:.3f}' for d in DOFS)} | "
            f"{' / '.join(f'{s1[d]:.3f}' for d in DOFS)} | {r['refine_failed']} | {r['n']} | "
            f"{r['hmi']} ({r['hmi_bound']:.1e}) | {r['availability']:.2%} | {r['lost']} | "
            f"{'; '.join(r['misses']) or '-'} |"
        )
    sp = table["refined_skill_spread"]
    lines += [
        "",
        f"Pooled over {p['cells']} cells: {integrity.hmi_text(p)}, availability {p['availability']:.2%}, "
        f"{p['lost']} lost ({p['lost_share']:.3%}).",
        "Refined skill, median (worst cell): "
        + ", ".join(f"{d} {sp[d]['median']:.3f} ({sp[d]['worst']}, {sp[d]['worst_skill']:.3f})" for d in DOFS)
        + ".",
        "",
        "Goals missed: " + ("; ".join(table["misses"]) if table["misses"] else "none") + ".",
        "",
    ]
    return "\n".join(lines)
