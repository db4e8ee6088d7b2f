"""Evaluation: the segment-sum evaluator against numpy, RMSE tables and writers, the report in headless Chromium,
and the whole evaluate() on tiny untrained networks, recomputed from predictions.npz."""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from deepmel_jax import geometry
from deepmel_jax.data.pipeline import eval_indices, num_eval_batches
from deepmel_jax.errors import ConfigError
from deepmel_jax.evaluation import evaluate as ev
from deepmel_jax.evaluation import report, tables
from deepmel_jax.nets import inference, metrics

from conftest import chromium, random_workdir


def _toy_apply(params, images):
    """A stand-in network: per-sample channel means times a weight, so predictions depend on the images."""
    m = images.astype(jnp.float32).mean(axis=(1, 2))  # [B, 12]
    return m[:, :3] * params["w"] + params["b"]


def test_segment_sum_evaluator_matches_numpy():
    rng = np.random.default_rng(0)
    n, bs, S = 23, 8, 5
    images = rng.integers(0, 256, (n, 4, 5, 12), dtype=np.uint8)
    target = rng.normal(size=(n, 3)).astype(np.float32)
    target[:, 2] = rng.uniform(-np.pi, np.pi, n)  # theta errors cross the +-pi seam: must be wrapped
    cells = rng.integers(0, S - 1, n).astype(np.int32)  # cell S-1 stays empty
    params = {"w": np.array([0.01, -0.02, 0.03], np.float32), "b": np.array([0.1, 0.0, 3.0], np.float32)}
    batches = []
    for b in range(num_eval_batches(n, bs)):
        idx, mask = eval_indices(n, bs, b)
        batches.append({"images": images[idx], "labels": target[idx], "mask": mask, "index": idx})
    evaluator = inference.make_evaluator(_toy_apply, S)
    res = inference.run_table(evaluator, params, batches, cells, S)
    sums, counts, pred = res.sq_sums, res.counts, res.pred

    pred_np = images.astype(np.float64).mean(axis=(1, 2))[:, :3] * params["w"] + params["b"]
    np.testing.assert_allclose(pred, pred_np, rtol=1e-5, atol=1e-5)
    se = metrics.squared_errors(pred_np, target)
    want = np.zeros((S, 3))
    for i in range(n):
        want[cells[i]] += se[i]
    np.testing.assert_allclose(sums, want, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(counts, np.bincount(cells, minlength=S))
    assert counts[S - 1] == 0
    rmse = metrics.rmse_from_sums(sums, counts)
    assert np.isnan(rmse[S - 1]).all()
    np.testing.assert_allclose(rmse[: S - 1], np.sqrt(want[: S - 1] / counts[: S - 1, None]), rtol=1e-4)


def test_fmt_sig_is_positional_with_two_significant_digits():
    assert report.fmt_sig(0.0131) == "0.013"
    assert report.fmt_sig(0.00581) == "0.0058"
    assert report.fmt_sig(0.149) == "0.15"
    assert report.fmt_sig(12.3) == "12"
    assert report.fmt_sig(3e-6) == "0.000003"
    assert report.fmt_sig(None) == "-" and report.fmt_sig(float("nan")) == "-"
    assert report.cell_text({"x_m": 0.0131, "y_m": 0.00581, "theta_deg": 0.149}) == "x 0.013 / y 0.0058 / θ 0.15"


def fake_result(runs=(2, 5, 7), seed=0):
    """A result dict and predictions as evaluate() builds them, from random predictions per cell."""
    rng = np.random.default_rng(seed)
    names = {2: "Morning", 5: "Sun Flare", 7: "Snow / Sunny"}
    cells = tables.cell_index(runs)
    parts = {k: [] for k in ("cell", "repeat", "teach", "target", "pred")}
    for c, (r, m) in enumerate(cells):
        n = 12 + c
        target = np.stack([rng.uniform(0.5, 1.5, n), rng.normal(0, 0.3, n), rng.normal(0, 0.1, n)], 1)
        scale = 0.01 if r == m else 0.05
        parts["cell"].append(np.full(n, c))
        parts["repeat"].append(np.full(n, r))
        parts["teach"].append(np.full(n, m))
        parts["target"].append(target)
        parts["pred"].append(target + rng.normal(0, scale, (n, 3)))
    pr = {k: np.concatenate(v) for k, v in parts.items()}
    S = len(cells)
    sq = metrics.segment_sums(metrics.squared_errors(pr["pred"], pr["target"]), pr["cell"], S)
    counts = np.bincount(pr["cell"], minlength=S)
    mu = pr["target"].mean(axis=0)
    mean_sq = metrics.segment_sums(
        metrics.squared_errors(np.broadcast_to(mu, pr["target"].shape), pr["target"]), pr["cell"], S
    )
    cell_records = tables.network_cells(list(runs), names, sq, counts, mean_sq)
    result = {
        "runs": list(runs),
        "run_names": {str(r): names[r] for r in runs},
        "data_root": "/nowhere",
        "cells": cell_records,
        "column_mean_predictor_rmse": {str(m): v for m, v in tables.column_mean_predictor(cell_records, runs).items()},
        "vo": {"workdir": "/tmp/vo"},
        "loc": {"workdir": "/tmp/loc"},
        "follow_pair": [runs[0], runs[1]],
    }
    return result, pr


def test_rmse_markdown_has_every_row_and_column_with_names():
    result, _ = fake_result()
    md = tables.network_markdown(result)
    rows = [ln for ln in md.splitlines() if ln.startswith("| ")]
    header, body = rows[0], rows[1:]
    for name in ("Morning (run 2)", "Sun Flare (run 5)", "Snow / Sunny (run 7)"):
        assert name in header
    assert [r.split(" | ")[0][2:] for r in body] == [
        "Morning (run 2)",
        "Sun Flare (run 5)",
        "Snow / Sunny (run 7)",
        "mean predictor",
    ]
    cell_re = re.compile(r"x [0-9.]+ / y [0-9.]+ / θ [0-9.]+")
    for r in body:
        assert len(r.strip("|").split(" | ")) == 4
        assert len(cell_re.findall(r)) == 3
    assert sum(r.count("(VO)") for r in body) == 3
    # the cell text is the json's numbers, rounded
    c = result["cells"][1]
    assert report.cell_text(c["rmse"]) in body[0]


def test_csv_and_json_agree():
    import csv
    import io

    result, _ = fake_result()
    rows = list(csv.DictReader(io.StringIO(tables.cells_csv(result["cells"]))))
    assert len(rows) == 9
    for row, c in zip(rows, result["cells"]):
        assert int(row["repeat"]) == c["repeat"] and row["teach_name"] == c["teach_name"]
        assert float(row["rmse_y_m"]) == c["rmse"]["y_m"]
        assert float(row["skill_theta"]) == pytest.approx(
            c["rmse"]["theta_deg"] / c["mean_predictor_rmse"]["theta_deg"]
        )


def test_report_figures_are_pngs_and_html_is_self_contained(tmp_path):
    result, pr = fake_result()
    steps = np.tile([[0.5, 0.0, 0.1]], (6, 1))
    trajs = {"Morning": (geometry.integrate_steps(steps), geometry.integrate_steps(steps * 1.1))}
    path = report.write_report(tmp_path, result, pr, vo_trajectories=trajs)
    page = path.read_text()
    assert "http://" not in page and "https://" not in page and "<script" not in page
    imgs = re.findall(r'src="data:image/png;base64,([^"]+)"', page)
    assert len(imgs) == 4
    for b64 in imgs:
        assert base64.b64decode(b64)[:8] == b"\x89PNG\r\n\x1a\n"
    for name in ("rmse_heatmap.png", "error_cdf.png", "vo_trajectories.png", "cell_path.png"):
        assert (tmp_path / name).stat().st_size > 1000
    assert page.count("<tr") == 1 + 3 + 1  # header, three repeats, the mean-predictor row
    assert "Snow / Sunny (run 7)" in page


@pytest.mark.skipif(chromium() is None, reason="no chromium on PATH (apt-get install -y chromium)")
def test_report_renders_in_headless_chromium(tmp_path):
    import cv2

    result, pr = fake_result()
    path = report.write_report(tmp_path, result, pr)
    shot = tmp_path / "shot.png"
    cmd = [
        chromium(),
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--hide-scrollbars",
        f"--user-data-dir={tmp_path / 'profile'}",
        "--window-size=1400,2600",
        f"--screenshot={shot}",
        path.as_uri(),
    ]
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (2600, 1400)
    # the table: its skill-coloured cells (green..red pastel backgrounds) near the top
    top = img[:700].reshape(-1, 3).astype(int)
    greenish = (top[:, 1] > top[:, 2] + 40) & (top[:, 1] > 150)
    assert greenish.sum() > 500
    # the figures: viridis heatmap pixels (dark purple/teal) and many distinct colours below the table
    rest = img[500:].reshape(-1, 3)
    assert len(np.unique(rest // 8, axis=0)) > 200
    assert (rest.min(axis=1) < 200).mean() > 0.05


# ----------------------------------------------------------------------------------------------- end to end


def _loop_dataset_with_meta(root):
    """A closed teach loop with 4 named repeat runs and a train/val/test split in dataset.json."""
    from conftest import make_loop_world, write_world

    n_teach = 16
    W, loc = make_loop_world(n_teach=n_teach, n_repeats=4, n_repeat_keyframes=14, seed=3)
    write_world(root, W, loc, n_teach, image_size=(128, 96), seed=3)
    green, snow = {"season": "green", "weather": "sunny"}, {"season": "snow", "weather": "sunny"}
    runs = [
        {"run": 0, "name": "Teach", "split": "teach", **green},
        {"run": 1, "name": "Morning", "split": "train", **green},
        {"run": 2, "name": "Overcast", "split": "val", "season": "green", "weather": "overcast"},
        {"run": 3, "name": "Sun Flare", "split": "test", **green},
        {"run": 4, "name": "Snow / Sunny", "split": "test", **snow},
    ]  # snow: no training run has it
    (root / "dataset.json").write_text(json.dumps({"runs": runs}))
    return root


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    """evaluate() of two random tiny networks on the named loop dataset: (result, out folder, root, workdirs)."""
    base = tmp_path_factory.mktemp("evaluate")
    root = _loop_dataset_with_meta(base / "data")
    vo, _ = random_workdir(base / "vo", "vo", 1)  # its mean predictor is recomputed from its training table
    loc, _ = random_workdir(base / "loc", "loc", 2, label_mean={"x_m": 0.1, "y_m": -0.05, "theta_rad": 0.02})
    result = ev.evaluate(vo, loc, data_root=root, out=base / "eval", progress=False, example_cells=[(3, 3)])
    return result, base / "eval", root, (vo, loc)


def test_evaluate_rmse_json_matches_predictions_npz(evaluated):
    from deepmel_jax.config import config_from_dict
    from deepmel_jax.data import sampling
    from deepmel_jax.data.posegraph import PoseGraph

    result, out, root, (vo, _) = evaluated
    saved = json.loads((out / "rmse.json").read_text())
    pr = np.load(out / "predictions.npz")
    assert saved["runs"] == [3, 4] and len(saved["cells"]) == 4
    graph = PoseGraph.from_dataset(root)
    vo_cfg = config_from_dict(json.loads((vo / "config.json").read_text()))
    means = {
        "vo": sampling.labels(sampling.task_tables(graph, vo_cfg)[0]).astype(np.float64).mean(axis=0),
        "loc": np.array([0.1, -0.05, 0.02]),
    }
    for c in saved["cells"]:
        sel = (pr["repeat"] == c["repeat"]) & (pr["teach"] == c["teach"])
        assert sel.sum() == c["n"] > 0
        # the cell's pairs are the foundation's test-time pairs, in order
        want = sampling.test_pairs(graph, c["repeat"], c["teach"])
        np.testing.assert_array_equal(pr["src_pose"][sel], want["src_pose"])
        np.testing.assert_array_equal(pr["tgt_run"][sel], want["tgt_run"])
        np.testing.assert_allclose(pr["target"][sel], sampling.labels(want), atol=1e-6)
        d = pr["pred"][sel].astype(np.float64) - pr["target"][sel]
        d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
        rmse = np.sqrt((d**2).mean(axis=0))
        rmse[2] = np.degrees(rmse[2])
        np.testing.assert_allclose([c["rmse"][k] for k in metrics.DOF_KEYS], rmse, rtol=1e-4, atol=1e-7)
        m = pr["target"][sel].astype(np.float64) - means[c["kind"]]
        m[:, 2] = (m[:, 2] + np.pi) % (2 * np.pi) - np.pi
        mp = np.sqrt((m**2).mean(axis=0))
        mp[2] = np.degrees(mp[2])
        np.testing.assert_allclose([c["mean_predictor_rmse"][k] for k in metrics.DOF_KEYS], mp, rtol=1e-4)
        assert c["skill"]["y"] == pytest.approx(c["rmse"]["y_m"] / c["mean_predictor_rmse"]["y_m"])
        assert c["kind"] == ("vo" if c["repeat"] == c["teach"] else "loc")
    assert {c["repeat_name"] for c in saved["cells"]} == {"Sun Flare", "Snow / Sunny"}


def test_evaluate_writes_table_report_and_figures(evaluated):
    result, out, _, _ = evaluated
    md = (out / "rmse.md").read_text()
    assert "| Sun Flare (run 3) |" in md and "Snow / Sunny (run 4)" in md
    rmse_md = md.split("## Recall")[0]  # † marks the snow run's cells (no training run has snow)
    assert len(re.findall(r" \(VO\)( †)? \|", rmse_md)) == 2
    for name in (
        "rmse.csv",
        "report.html",
        "rmse_heatmap.png",
        "error_cdf.png",
        "vo_trajectories.png",
        "cell_path.png",
        "recall_by_condition.png",
    ):
        assert (out / name).stat().st_size > 0, name
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 5 and "eval-test" in page  # the config it came from
    assert tuple(result["follow_pair"]) in {(3, 4), (4, 3)}


def test_report_shows_each_test_runs_keyframes_and_the_worst_pairs_with_their_images(evaluated):
    import cv2

    from deepmel_jax.data.posegraph import PoseGraph, image_path

    result, out, root, _ = evaluated
    page = (out / "report.html").read_text()
    shown = re.findall(r'<img class="kf" alt="([^"]+)" src="data:image/jpeg;base64,([^"]+)"', page)
    runs = [a for a, _ in shown if " keyframe " in a and not a.startswith(("live", "taught"))]
    assert sum(a.startswith("Sun Flare (run 3) keyframe") for a in runs) == 4
    assert sum(a.startswith("Snow / Sunny (run 4) keyframe") for a in runs) == 4
    assert "day, snow" in page and "day, green" in page  # the runs' conditions beside them
    pairs = [a for a, _ in shown if a.startswith(("live", "taught"))]
    # the two localization cells (the three worst, of two) and the VO cell asked for: 4 pairs each, both images
    assert len(pairs) == 3 * 4 * 2
    graph = PoseGraph.from_dataset(root, check_images=False)
    for alt, b64 in shown:  # each is its keyframe's left image (as a JPEG): nearer it than any other of its run
        run, pose = (int(v) for v in re.search(r"run (\d+)\)? keyframe (\d+)", alt).groups())
        img = cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_COLOR).astype(int)
        dist = {
            p: np.abs(img - cv2.imread(str(image_path(root, (run, p), "left")), cv2.IMREAD_COLOR)).mean()
            for p in graph.poses(run)
        }
        assert min(dist, key=dist.get) == pose, alt
    assert "network" in page.split("The worst pairs")[1] and "Recall at pose-error thresholds" in page
    assert "http://" not in page and "https://" not in page  # every image embedded


def test_evaluate_pooled_figures_pool_every_pair_of_a_kind(evaluated):
    result, out, _, _ = evaluated
    pr = np.load(out / "predictions.npz")
    loc = pr["repeat"] != pr["teach"]
    se = metrics.squared_errors(pr["pred"][loc], pr["target"][loc])
    pool = result["pooled"]["loc"]
    assert pool["n"] == int(loc.sum())
    want = metrics.rmse_dict(np.sqrt(se.mean(axis=0)))
    for k in metrics.DOF_KEYS:
        assert pool["rmse"][k] == pytest.approx(want[k], rel=1e-4)
    assert pool["skill"]["x"] == pytest.approx(pool["rmse"]["x_m"] / pool["mean_predictor_rmse"]["x_m"])
    assert "pooled localization" in (out / "rmse.md").read_text()


def test_the_localization_network_alone_gives_the_same_loc_cells_and_pool(evaluated, tmp_path, capsys):
    """evaluate --loc W without --vo (bin/gpu-check trains no VO network): the full table's loc cells and pool."""
    from deepmel_jax import evaluate as cli

    result, _, root, (_, loc) = evaluated
    assert cli.main(["--loc", str(loc), "--data", str(root), "--out", str(tmp_path / "loc")]) == 0
    alone = json.loads((tmp_path / "loc" / "rmse.json").read_text())
    assert "pooled localization (" in capsys.readouterr().out
    assert alone["pooled"] == {"loc": result["pooled"]["loc"]}
    full = [{k: v for k, v in c.items() if k != "unseen_condition"} for c in result["cells"] if c["kind"] == "loc"]
    assert alone["cells"] == full and len(full) == 2
    with pytest.raises(SystemExit) as refused:
        cli.main(["--loc", str(loc), "--runtime", "openvino"])
    assert refused.value.code == 2 and "--cell and --refine need --vo" in capsys.readouterr().err


def test_cells_of_a_condition_no_training_run_has_are_marked_and_pooled_apart(evaluated):
    result, out, _, _ = evaluated
    flags = {(c["repeat"], c["teach"]): c["unseen_condition"] for c in result["cells"]}
    assert flags == {(3, 3): False, (3, 4): True, (4, 3): True, (4, 4): True}  # run 4 is the snow run
    n = {(c["repeat"], c["teach"]): c["n"] for c in result["cells"]}
    assert result["pooled_unseen"]["loc"]["n"] == n[3, 4] + n[4, 3] == result["pooled"]["loc"]["n"]
    assert result["pooled_unseen"]["vo"]["n"] == n[4, 4] and result["pooled_seen"]["vo"]["n"] == n[3, 3]
    assert "loc" not in result["pooled_seen"]  # every localization cell involves the snow run
    md = (out / "rmse.md").read_text()
    assert "pooled localization, conditions no training run has" in md and md.count(" †") == 3


def test_no_unseen_split_when_the_dataset_names_no_conditions(tmp_path):
    from deepmel_jax.data.posegraph import PoseGraph

    root = _loop_dataset_with_meta(tmp_path / "data")
    meta = json.loads((root / "dataset.json").read_text())
    meta["runs"] = [{k: v for k, v in r.items() if k not in ("season", "weather")} for r in meta["runs"]]
    (root / "dataset.json").write_text(json.dumps(meta))
    assert ev.run_conditions(PoseGraph.from_dataset(root, check_images=False)) == {}


def test_evaluate_writes_each_runs_vo_path_for_evo(evaluated):
    from deepmel_jax.evaluation import trajectories

    result, out, root, _ = evaluated
    pr = np.load(out / "predictions.npz")
    for d in result["vo_drift"]:
        files = result["trajectories"][str(d["run"])]
        t_est, est = trajectories.read_tum(files["est_tum"])
        t_gt, gt = trajectories.read_tum(files["gt_tum"])
        np.testing.assert_array_equal(t_est, t_gt)
        assert len(est) == d["steps"] + 1 == int(((pr["repeat"] == d["run"]) & (pr["teach"] == d["run"])).sum()) + 1
        np.testing.assert_allclose(trajectories.read_kitti(files["est_kitti"]), est, atol=1e-9)
        err = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
        assert d["end_error_m"] == pytest.approx(err[-1], abs=1e-6)
        assert d["position_rmse_m"] == pytest.approx(np.sqrt(np.mean(err**2)), abs=1e-6)
        evo_metrics = pytest.importorskip(
            "evo.core.metrics", reason="evo is an optional extra: pip install -e '.[evo]'"
        )
        from evo.tools import file_interface

        ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
        ape.process_data(
            (
                file_interface.read_tum_trajectory_file(files["gt_tum"]),
                file_interface.read_tum_trajectory_file(files["est_tum"]),
            )
        )
        assert ape.get_statistic(evo_metrics.StatisticsType.rmse) == pytest.approx(d["position_rmse_m"], rel=1e-6)
        assert ape.error[-1] == pytest.approx(d["end_error_m"], rel=1e-6)


def _evo_cli(tool: str, *args: str) -> str:
    """evo's command-line tool `tool` (ape, rpe) as README shows it, run through this interpreter."""
    code = f"import sys; from evo.cli.entry_points import {tool}; sys.argv = ['evo_{tool}'] + sys.argv[1:]; {tool}()"
    out = subprocess.run(
        [sys.executable, "-c", code, *args],
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ, MPLBACKEND="Agg"),
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def test_readme_evo_commands_give_the_projects_figures(evaluated):
    pytest.importorskip("evo", reason="evo is an optional extra: pip install -e '.[evo]'")
    result, _, _, _ = evaluated
    d = result["vo_drift"][0]
    files = result["trajectories"][str(d["run"])]
    for fmt in ("tum", "kitti"):
        text = _evo_cli("ape", fmt, files[f"gt_{fmt}"], files[f"est_{fmt}"])
        rmse = float(re.search(r"rmse\s+([0-9.eE+-]+)", text).group(1))
        assert rmse == pytest.approx(d["position_rmse_m"], rel=1e-4)
    text = _evo_cli("rpe", "tum", files["gt_tum"], files["est_tum"], "--delta", "1", "--delta_unit", "f")
    # RPE over one keyframe, in numpy from the two files: the translation of inv(gt step) @ (est step), RMSE
    steps = []
    for name in ("gt_tum", "est_tum"):
        rows = np.loadtxt(files[name], ndmin=2)
        T = np.tile(np.eye(4), (len(rows), 1, 1))
        T[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()  # TUM: qx qy qz qw, scipy's order
        T[:, :3, 3] = rows[:, 1:4]
        steps.append(np.linalg.inv(T[:-1]) @ T[1:])
    err = np.linalg.inv(steps[0]) @ steps[1]
    rpe = float(np.sqrt(np.mean(np.sum(err[:, :3, 3] ** 2, axis=1))))
    assert float(re.search(r"rmse\s+([0-9.eE+-]+)", text).group(1)) == pytest.approx(rpe, rel=1e-4)


def test_follow_end_to_end_on_random_networks(evaluated, tmp_path):
    from deepmel_jax.evaluation import follow as fo

    _, _, root, (vo, loc) = evaluated
    res = fo.follow(vo, loc, teach_run=3, repeat_run=4, data_root=root, out=tmp_path, progress=False)
    saved = json.loads((tmp_path / "follow.json").read_text())
    assert saved["n"] == 13 and saved["window"] == 2 and saved["weight_loc"] == pytest.approx(0.7)
    path = np.load(tmp_path / "follow.npz")
    # follow.json's RMSEs, in numpy from follow.npz's paths (every keyframe of a random network is answered)
    assert np.isfinite(path["localized"]).all()
    for key, est in (("rmse_loc", "localized"), ("rmse_fused", "fused")):
        d = path[est] - path["target"]
        d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
        want = np.sqrt((d**2).mean(axis=0)) * [1, 1, 180 / np.pi]
        np.testing.assert_allclose([saved[key][k] for k in metrics.DOF_KEYS], want, rtol=1e-9, err_msg=key)
    np.testing.assert_allclose(path["fused"], fo.fuse(path["propagated"], path["localized"], 0.7), atol=1e-12)
    assert res["teach_choice_differs_fraction"] == pytest.approx(
        np.mean(path["chosen_teach_index"] != path["gt_teach_index"])
    )
    assert (tmp_path / "follow_path.png").stat().st_size > 0 and (tmp_path / "follow_cdf.png").stat().st_size > 0
    # the detection's account: every keyframe has a status, and the settings it ran with (recovery off: the paper)
    assert sum(saved["status_counts"].values()) == saved["n"]
    assert saved["status_counts"]["lost"] == int(np.sum(path["status"] == fo.LOST))
    assert saved["detection"]["recovery"] is False and saved["relocalizations"] == 0
    # eval settings over the workdirs' own, from the command line; only eval.* ones
    again = fo.follow(
        vo,
        loc,
        teach_run=3,
        repeat_run=4,
        data_root=root,
        out=tmp_path / "rec",
        progress=False,
        overrides=["eval.follow_recovery=true", "eval.symmetric=true", "eval.follow_gate_m=1e-6"],
    )
    assert again["detection"]["recovery"] is True and sum(again["status_counts"].values()) == 13
    # a gate no network passes: lost from the third keyframe on, each one searching the teach run (batched)
    assert again["status_counts"]["lost"] == 11 and again["first_lost_keyframe"] == 3
    with pytest.raises(ConfigError, match="eval"):
        fo.follow(
            vo,
            loc,
            teach_run=3,
            repeat_run=4,
            data_root=root,
            out=tmp_path / "x",
            progress=False,
            overrides=["train.max_steps=3"],
        )
    # kalman fusion takes its noise from the workdirs' validation RMSE: none yet, so a clear error ...
    with pytest.raises(ConfigError, match="summary.json: no val_rmse"):
        fo.follow(
            vo,
            loc,
            teach_run=3,
            repeat_run=4,
            data_root=root,
            out=tmp_path / "k0",
            progress=False,
            overrides=['eval.follow_fusion="kalman"'],
        )
    # ... and with it, one weight per DOF from follow.steady_state_gains, used for every fused keyframe
    rmse = {"vo": {"x_m": 0.03, "y_m": 0.003, "theta_deg": 1.0}, "loc": {"x_m": 0.04, "y_m": 0.06, "theta_deg": 1.7}}
    copies = {}
    for name, w in (("vo", vo), ("loc", loc)):
        copies[name] = shutil.copytree(w, tmp_path / f"wd_{name}")
        summary = json.loads((w / "summary.json").read_text()) if (w / "summary.json").exists() else {}
        (copies[name] / "summary.json").write_text(json.dumps({**summary, "val_rmse": rmse[name]}))
    kal = fo.follow(
        copies["vo"],
        copies["loc"],
        teach_run=3,
        repeat_run=4,
        data_root=root,
        out=tmp_path / "k",
        progress=False,
        overrides=['eval.follow_fusion="kalman"'],
    )
    kp = np.load(tmp_path / "k" / "follow.npz")
    w = np.array([kal["weight_loc"][k] for k in ("x", "y", "theta")])
    assert np.all((w > 0) & (w < 1)) and w[1] < w[0]  # VO's lateral error is 10x smaller than its forward one
    np.testing.assert_allclose(kp["fused"], fo.fuse(kp["propagated"], kp["localized"], w), atol=1e-12)
    with pytest.raises(ConfigError, match="follow_fusion"):
        fo.follow(
            vo,
            loc,
            teach_run=3,
            repeat_run=4,
            data_root=root,
            out=tmp_path / "k1",
            progress=False,
            overrides=['eval.follow_fusion="best"'],
        )
    # the fused path and its ground truth as TUM files: the same errors as follow.json, in the teach frame
    from deepmel_jax.evaluation import trajectories

    _, est = trajectories.read_tum(saved["trajectories"]["follow_fused_est_tum"])
    _, gt = trajectories.read_tum(saved["trajectories"]["follow_fused_gt_tum"])
    assert len(est) == saved["n"]
    # the position error is frame-independent: |T_0c (fused - target)| = |fused - target| in the chosen frame
    np.testing.assert_allclose(
        np.linalg.norm(est[:, :2, 3] - gt[:, :2, 3], axis=1),
        np.hypot(*(path["fused"][:, :2] - path["target"][:, :2]).T),
        atol=1e-6,
    )


@pytest.fixture(scope="module")
def followed_all(evaluated, tmp_path_factory):
    """follow --all of the evaluated networks: (its result, its folder)."""
    from deepmel_jax.evaluation import follow as fo

    _, _, root, (vo, loc) = evaluated
    out = tmp_path_factory.mktemp("follow_all")
    return fo.follow_all(vo, loc, data_root=root, out=out, progress=False), out


def test_follow_all_writes_one_integrity_table(evaluated, followed_all, tmp_path):
    """follow --all: every ordered pair of the test runs, each in its own folder, pooled into one table."""
    from deepmel_jax.evaluation import follow as fo

    _, _, root, (vo, loc) = evaluated
    res, folder = followed_all
    assert [(r["teach"], r["repeat"]) for r in res["pairs"]] == [(3, 4), (4, 3)]
    p = res["pooled"]
    assert p["n"] == sum(r["n"] for r in res["pairs"]) and p["hmi"] == sum(r["hmi"] for r in res["pairs"])
    assert p["availability"] == pytest.approx(sum(r["tracking"] for r in res["pairs"]) / p["n"])
    # no variance head and no validation RMSE: these networks claim no bound, so they never say tracking
    assert p["availability"] == 0.0 and p["hmi"] == 0
    assert p["hmi_bound"] == pytest.approx(1 - 0.05 ** (1 / p["n"]))  # no event: the 95 % bound, about 3 / N
    saved = json.loads((folder / "3_on_4" / "follow.json").read_text())
    assert saved["integrity"]["sigma_source"].startswith("none") and saved["teach"] == 4
    assert (folder / "3_on_4" / "follow_stanford.png").read_bytes()[:4] == b"\x89PNG"
    table = (folder / "follow_all.md").read_text()
    assert table.count("\n| ") == 3 and "Pooled: 2 pairs" in table  # header and the two pairs
    # --repeats: only the pairs with that live run, the same figures as in the whole table
    one = fo.follow_all(vo, loc, data_root=root, out=tmp_path / "one", progress=False, repeats=[4])
    assert [(r["teach"], r["repeat"]) for r in one["pairs"]] == [(3, 4)] and one["pairs"][0] == res["pairs"][0]
    with pytest.raises(ConfigError, match="not all among the test runs"):
        fo.follow_all(vo, loc, data_root=root, out=tmp_path / "two", progress=False, repeats=[1])
    # --split val: the validation runs' pairs, where options are chosen; this dataset has one validation run
    with pytest.raises(ConfigError, match=r"two val runs or more; the config's split has \[2\]"):
        fo.follow_all(vo, loc, data_root=root, out=tmp_path / "three", progress=False, split="val")


def test_the_report_shows_follow_all_s_table_and_the_stanford_diagram_of_every_pair(evaluated, followed_all, tmp_path):
    """follow --all added to an evaluation's report.html: a row per pair with follow_all.json's figures, and every
    keyframe of every pair in the Stanford diagram with the error follow.json's integrity counts (the teach loop's
    wrap included); without the source it is evaluate's page again."""
    from deepmel_jax.evaluation import integrity, system_report

    _, out, _, _ = evaluated
    res, folder = followed_all
    for name in ("report.html", "rmse.json"):
        shutil.copy(out / name, tmp_path / name)
    first = (tmp_path / "report.html").read_text()
    page = system_report.update(tmp_path, follow_all=folder).read_text()
    table = re.search(r'<table class="rmse" id="follow-all">(.*?)</table>', page, re.S).group(1)
    rows = re.findall(r"<tr><th>(.*?)</th>(.*?)</tr>", table.split("<tbody>")[1])
    assert [name for name, _ in rows] == [
        f"{r['repeat_name']} ({r['repeat']}) on {r['teach_name']} ({r['teach']})" for r in res["pairs"]
    ]
    for (_, cells), r in zip(rows, res["pairs"]):
        c = r["hmi_per_component"]
        assert cells.startswith(
            f"<td>{r['n']}</td><td>{tables.pct(r['availability'], 1)}</td>"
            f"<td>{r['hmi']} ({c['lateral_m']} / {c['heading_deg']} / {c['along_keyframes']})</td><td>{r['lost']}</td>"
        )
    error, protection, tracking = system_report.stanford_arrays(folder, res)
    assert len(error) == len(protection) == len(tracking) == res["pooled"]["n"]
    assert tracking.sum() == sum(r["tracking"] for r in res["pairs"])
    at = 0
    for r in res["pairs"]:
        saved = json.loads((folder / f"{r['repeat']}_on_{r['teach']}" / "follow.json").read_text())["integrity"]
        status = np.load(folder / f"{r['repeat']}_on_{r['teach']}" / "follow.npz")["status"]
        e = error[at : at + r["n"]]
        for i, name in enumerate(integrity.STATUS_NAMES):
            if (status == i).any():
                got = e[status == i].max(axis=0)
                want = [saved["per_status"][name][dof]["max"] for dof in integrity.DOF]
                np.testing.assert_allclose(got, want, rtol=1e-9, err_msg=name)
        at += r["n"]
    png = (tmp_path / "follow_all_stanford.png").read_bytes()
    assert f'src="data:image/png;base64,{base64.b64encode(png).decode()}"' in page
    assert system_report.update(tmp_path, replace=True).read_text() == first  # the block is replaced, not added to


def test_evaluate_s_predictions_are_the_network_s_on_those_images(evaluated):
    """Sampled rows of every cell, VO and loc: predictions.npz's pred equals predict() of the workdir's network on
    load_batch of the same pairs (the RMSE checks above only read predictions.npz back)."""
    from deepmel_jax import load, predict
    from deepmel_jax.data import sampling
    from deepmel_jax.data.pipeline import ImageCache, load_batch
    from deepmel_jax.data.posegraph import PoseGraph

    result, out, root, (vo, loc) = evaluated
    pr = np.load(out / "predictions.npz")
    graph = PoseGraph.from_dataset(root)
    nets = {kind: load(w) for kind, w in (("vo", vo), ("loc", loc))}
    cache = ImageCache(graph, 128, 96, 1 << 26)
    kinds = set()
    for c in json.loads((out / "rmse.json").read_text())["cells"]:
        sel = np.flatnonzero((pr["repeat"] == c["repeat"]) & (pr["teach"] == c["teach"]))
        table = sampling.test_pairs(graph, c["repeat"], c["teach"])
        idx = np.random.default_rng(c["repeat"] * 10 + c["teach"]).choice(len(table), min(3, len(table)), replace=False)
        model, params, _ = nets[c["kind"]]
        want = predict(model, params, load_batch(cache, table, idx)["images"])
        np.testing.assert_allclose(pr["pred"][sel[idx]], want, rtol=1e-5, atol=1e-6)
        kinds.add(c["kind"])
    assert kinds == {"vo", "loc"}
