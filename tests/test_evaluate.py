"""Evaluation: the segment-sum evaluator against numpy, RMSE tables and writers, the report in headless Chromium,
and the whole evaluate() on tiny untrained networks, recomputed from predictions.npz."""

from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess

import numpy as np
import pytest

from deepmel_jax import evaluate as ev
from deepmel_jax import geometry, report
from deepmel_jax.pipeline import eval_indices, num_eval_batches


def _toy_apply(params, images):
    """A stand-in network: per-sample channel means times a weight, so predictions depend on the images."""
    import jax.numpy as jnp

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
        batches.append({"images": images[idx], "labels": target[idx], "mask": mask})
    evaluator = ev.make_evaluator(_toy_apply, S)
    sums, counts, pred = ev.run_evaluator(evaluator, params, batches, cells, S)

    pred_np = images.astype(np.float64).mean(axis=(1, 2))[:, :3] * params["w"] + params["b"]
    np.testing.assert_allclose(pred, pred_np, rtol=1e-5, atol=1e-5)
    se = ev.squared_errors_np(pred_np, target)
    want = np.zeros((S, 3))
    for i in range(n):
        want[cells[i]] += se[i]
    np.testing.assert_allclose(sums, want, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(counts, np.bincount(cells, minlength=S))
    assert counts[S - 1] == 0
    rmse = ev.rmse_from_sums(sums, counts)
    assert np.isnan(rmse[S - 1]).all() and np.isfinite(rmse[:S - 1]).all()


def test_integrate_steps_matches_se2_composition():
    rng = np.random.default_rng(1)
    steps = np.stack([rng.uniform(0.5, 1.5, 30), rng.normal(0, 0.1, 30), rng.normal(0, 0.2, 30)], 1)
    poses = ev.integrate_steps(steps)
    pose = np.zeros(3)
    for k in range(len(steps)):
        pose = geometry.se2_compose(pose, geometry.se2_invert(steps[k]))
        np.testing.assert_allclose(poses[k + 1], pose, atol=1e-9)
    np.testing.assert_array_equal(poses[0], 0.0)


def test_fmt_sig_is_positional_with_two_significant_digits():
    assert ev.fmt_sig(0.0131) == "0.013"
    assert ev.fmt_sig(0.00581) == "0.0058"
    assert ev.fmt_sig(0.149) == "0.15"
    assert ev.fmt_sig(12.3) == "12"
    assert ev.fmt_sig(3e-6) == "0.000003"
    assert ev.fmt_sig(None) == "-" and ev.fmt_sig(float("nan")) == "-"
    assert ev.cell_text({"x_m": 0.0131, "y_m": 0.00581, "theta_deg": 0.149}) == "x 0.013 / y 0.0058 / θ 0.15"


def fake_result(runs=(2, 5, 7), seed=0):
    """A result dict and predictions as evaluate() builds them, from random predictions per cell."""
    rng = np.random.default_rng(seed)
    names = {2: "Morning", 5: "Sun Flare", 7: "Snow / Sunny"}
    cells = ev.cell_index(runs)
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
    sq = ev.segment_sums_np(ev.squared_errors_np(pr["pred"], pr["target"]), pr["cell"], S)
    counts = np.bincount(pr["cell"], minlength=S)
    mu = pr["target"].mean(axis=0)
    mean_sq = ev.segment_sums_np(ev.squared_errors_np(np.broadcast_to(mu, pr["target"].shape), pr["target"]),
                                 pr["cell"], S)
    cell_records = ev.build_cells(list(runs), names, sq, counts, mean_sq)
    result = {"runs": list(runs), "run_names": {str(r): names[r] for r in runs}, "data_root": "/nowhere",
              "cells": cell_records,
              "column_mean_predictor_rmse": {str(m): v for m, v in ev.column_mean_predictor(cell_records, runs).items()},
              "vo": {"workdir": "/tmp/vo"}, "loc": {"workdir": "/tmp/loc"}, "follow_pair": [runs[0], runs[1]]}
    return result, pr


def test_rmse_markdown_has_every_row_and_column_with_names():
    result, _ = fake_result()
    md = ev.rmse_markdown(result)
    rows = [ln for ln in md.splitlines() if ln.startswith("| ")]
    header, body = rows[0], rows[1:]
    for name in ("Morning (run 2)", "Sun Flare (run 5)", "Snow / Sunny (run 7)"):
        assert name in header
    assert [r.split(" | ")[0][2:] for r in body] == ["Morning (run 2)", "Sun Flare (run 5)",
                                                     "Snow / Sunny (run 7)", "mean predictor"]
    cell_re = re.compile(r"x [0-9.]+ / y [0-9.]+ / θ [0-9.]+")
    for r in body:
        assert len(r.strip("|").split(" | ")) == 4
        assert len(cell_re.findall(r)) == 3
    assert sum(r.count("(VO)") for r in body) == 3
    # the cell text is the json's numbers, rounded
    c = result["cells"][1]
    assert ev.cell_text(c["rmse"]) in body[0]


def test_csv_and_json_agree():
    import csv
    import io

    result, _ = fake_result()
    rows = list(csv.DictReader(io.StringIO(ev.rmse_csv(result["cells"]))))
    assert len(rows) == 9
    for row, c in zip(rows, result["cells"]):
        assert int(row["repeat"]) == c["repeat"] and row["teach_name"] == c["teach_name"]
        assert float(row["rmse_y_m"]) == c["rmse"]["y_m"]
        assert float(row["skill_theta"]) == pytest.approx(c["rmse"]["theta_deg"] / c["mean_predictor_rmse"]["theta_deg"])


def test_report_figures_are_pngs_and_html_is_self_contained(tmp_path):
    result, pr = fake_result()
    path = report.write_report(tmp_path, result, pr)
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


def _chromium():
    for name in ("chromium", "chromium-browser", "google-chrome"):
        p = shutil.which(name)
        if p:
            return p
    return None


@pytest.mark.skipif(_chromium() is None, reason="no chromium on PATH (apt-get install -y chromium)")
def test_report_renders_in_headless_chromium(tmp_path):
    import cv2

    result, pr = fake_result()
    path = report.write_report(tmp_path, result, pr)
    shot = tmp_path / "shot.png"
    cmd = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
           f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1400,2600", f"--screenshot={shot}",
           path.as_uri()]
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
    dom = subprocess.run([_chromium(), "--headless", "--no-sandbox", "--disable-gpu",
                          f"--user-data-dir={tmp_path / 'profile2'}", "--dump-dom", path.as_uri()],
                         check=True, capture_output=True, timeout=120, text=True).stdout
    assert dom.count("<img") == 4 and "mean predictor" in dom
