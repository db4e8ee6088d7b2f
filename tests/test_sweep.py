"""The sweep's control: cells planned, a half-finished cell resumed at its first unfinished stage, a finished one
kept, another recipe's folder refused, and the table pooled from the cells (the recipe's stages are the demo's;
here they are replaced by recording ones, so that the control is tested without training anything)."""

from __future__ import annotations

import json

import pytest

from deepmel_jax.errors import ConfigError
from deepmel_jax.recipes import sweep

STAGE_NAMES = ("data", "vo", "loc", "refine", "baseline", "evaluate", "refine_eval", "follow_all")


def fake_figures(cell: sweep.Cell) -> dict:
    """The figures each stage would keep, different per cell so the table's pooling can be checked."""
    n, hmi, lost = 100 * (cell.route + 1), cell.route, cell.seed
    return {
        "refine_eval": {
            "n": 50,
            "skill_first_stage": {"x_m": 0.4, "y_m": 0.4, "theta_deg": 0.3},
            "skill_refined": {"x_m": 0.05 + 0.04 * cell.seed, "y_m": 0.06, "theta_deg": 0.05 * (cell.route + 1)},
            "refine_failed": 0,
        },
        "follow_all": {"pairs": 2, "n": n, "hmi": hmi, "availability": 0.99, "lost": lost},
    }


def recording_stages(calls: list, fail_at: tuple[str, str] | None = None):
    def make(name):
        def run(c: sweep.CellRun) -> dict:
            if (c.cell.name, name) == fail_at:
                raise KeyboardInterrupt  # the process killed in the middle of this stage
            calls.append((c.cell.name, name, tuple(c.overrides), c.data_root))
            if name == "data":
                return {"data_root": f"/data/route{c.cell.route}"}
            return fake_figures(c.cell).get(name, {"ok": True})

        return sweep.Stage(name, run)

    return [make(n) for n in STAGE_NAMES]


def test_the_plan_runs_every_seed_on_the_first_route_and_one_seed_on_the_others():
    cells = sweep.plan_cells([0, 1, 2, 3], [0, 1, 2])
    assert [c.name for c in cells] == [
        "route0-seed0",
        "route0-seed1",
        "route0-seed2",
        "route1-seed0",
        "route2-seed0",
        "route3-seed0",
    ]
    assert len(sweep.plan_cells([0, 1], [0, 1, 2], full_grid=True)) == 6
    assert cells[4].overrides() == ["data.synth_seed=2", "train.seed=0"]
    with pytest.raises(ConfigError, match="must not repeat"):
        sweep.plan_cells([0, 0], [1])
    assert [s.name for s in sweep.RECIPE] == list(STAGE_NAMES)  # the real recipe has the stages tested here


def test_a_half_finished_cell_resumes_and_a_finished_one_is_kept(tmp_path):
    cells = sweep.plan_cells([0, 1], [0, 1])  # route0-seed0, route0-seed1, route1-seed0
    calls: list = []
    # the first run is killed in route0-seed1's refinement: route0-seed0 finished, route0-seed1 half done
    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(
            tmp_path,
            cells,
            "refine",
            ["eval.x=1"],
            1000,
            recording_stages(calls, ("route0-seed1", "refine")),
            say=lambda _: None,
        )
    assert (tmp_path / "route0-seed0" / "cell.json").exists()
    half = tmp_path / "route0-seed1"
    assert not (half / "cell.json").exists()
    assert sorted(p.stem for p in (half / "stages").glob("*.json")) == ["data", "loc", "vo"]
    assert calls[0][2] == ("eval.x=1", "data.synth_seed=0", "train.seed=0")  # the cell's overrides after the recipe's

    calls.clear()
    lines: list[str] = []
    table = sweep.run_sweep(tmp_path, cells, "refine", ["eval.x=1"], 1000, recording_stages(calls), say=lines.append)
    # route0-seed0 was not touched; route0-seed1 starts at its refinement, with the data root its data stage kept
    assert [(c, s) for c, s, _, _ in calls[:5]] == [("route0-seed1", s) for s in STAGE_NAMES[3:]]
    assert all(str(root) == "/data/route0" for c, _, _, root in calls if c == "route0-seed1")
    assert [s for c, s, _, _ in calls[5:]] == list(STAGE_NAMES) and {c for c, *_ in calls[5:]} == {"route1-seed0"}
    assert any("route0-seed0" in line and "finished, kept" in line for line in lines)
    assert any("route0-seed1" in line and "3/8 stages done" in line for line in lines)
    assert [r["cell"] for r in table["rows"]] == [c.name for c in cells]

    calls.clear()
    sweep.run_sweep(tmp_path, cells, "refine", ["eval.x=1"], 1000, recording_stages(calls), say=lines.append)
    assert calls == []  # everything finished: nothing runs again
    assert json.loads((tmp_path / "sweep_table.json").read_text()) == table


def test_a_folder_of_another_recipe_is_refused(tmp_path):
    sweep.check_sweep_folder(tmp_path, "refine", [], 1000)
    sweep.check_sweep_folder(tmp_path, "refine", [], 1000)  # the same recipe: fine
    with pytest.raises(ConfigError, match="sweep.json.*pick another --out"):
        sweep.check_sweep_folder(tmp_path, "refine", ["train.seed=3"], 1000)


def test_the_estimate_uses_the_sweeps_own_stage_times(tmp_path):
    cells = sweep.plan_cells([0], [0, 1])
    stages = recording_stages([])
    assert sweep.estimate_seconds(tmp_path, cells, stages, None) == {"seconds": 0.0, "stages_unknown": 16}
    assert sweep.estimate_seconds(tmp_path, cells, stages, 800.0)["seconds"] == pytest.approx(1600.0)
    rec = tmp_path / "route0-seed0" / "stages"
    rec.mkdir(parents=True)
    (rec / "vo.json").write_text(json.dumps({"seconds": 300.0, "result": {}}))
    est = sweep.estimate_seconds(tmp_path, cells, stages, None)
    assert est == {"seconds": 300.0, "stages_unknown": 14}  # route0-seed1's vo at route0-seed0's time


def test_the_table_pools_hmi_with_its_bound_and_names_the_misses():
    cells = sweep.plan_cells([0, 1, 2], [0, 1, 2])  # 5 cells
    summaries = [{"cell": c.name, "route": c.route, "seed": c.seed, "stages": fake_figures(c)} for c in cells]
    t = sweep.sweep_table(summaries)
    p = t["pooled"]
    # keyframes 100 x 3 (route 0) + 200 + 300; HMI 0 + 0 + 0 + 1 + 2; lost 0 + 1 + 2 + 0 + 0
    assert p["n"] == 800 and p["hmi"] == 3 and p["lost"] == 3 and p["lost_share"] == pytest.approx(3 / 800)
    assert p["hmi_bound"] == pytest.approx(sweep.integrity.rate_upper_bound(3, 800))
    assert p["availability"] == pytest.approx(0.99)
    rows = {r["cell"]: r for r in t["rows"]}
    assert rows["route0-seed0"]["misses"] == []
    assert rows["route0-seed2"]["misses"] == ["refined x_m skill 0.130 > 0.1"]
    assert rows["route2-seed0"]["misses"] == ["refined theta_deg skill 0.150 > 0.1", "2 HMI"]
    assert "pooled: 0.375% of keyframes lost > 0.1%" in t["misses"]
    assert any(m.startswith("pooled: HMI bound") for m in t["misses"])
    sp = t["refined_skill_spread"]
    assert sp["x_m"]["median"] == pytest.approx(0.05) and sp["x_m"]["worst"] == "route0-seed2"
    assert sp["theta_deg"]["worst"] == "route2-seed0" and sp["theta_deg"]["worst_skill"] == pytest.approx(0.15)
    md = sweep.sweep_markdown(t)
    assert md.count("\n| route") == 5 and "3 HMI in 800 keyframes (95 % bound" in md
