"""The classical baseline: a rendered pose recovered, failure reported instead of a pose, calibration read from
dataset.json, the whole table on the tiny world recomputed from its outputs, and compare.py on fake results."""

from __future__ import annotations

import json
import re

import cv2
import numpy as np
import pytest

from deepmel_jax import baseline as baseline_cli
from deepmel_jax import geometry
from deepmel_jax.config import load_config
from deepmel_jax.data import synth
from deepmel_jax.data.posegraph import PoseGraph, image_path, write_run
from deepmel_jax.data.synth import dataset, render, world
from deepmel_jax.errors import ConfigError, DatasetError
from deepmel_jax.evaluation import baseline as bl
from deepmel_jax.evaluation import compare, tables
from deepmel_jax.evaluation.tables import cell_tables


@pytest.fixture(scope="module")
def tiny_world():
    """The tiny preset's world and keyframes, and a pair with a known pose: repeat run 1's keyframe 14 (about 20 cm
    to the side and 4 degrees turned) against the teach keyframe it localizes to."""
    preset = synth.get_preset("tiny")
    w = world.build_world(preset, 0)
    _, kfs = dataset.plan(preset, 0)
    j, _ = world.localize(kfs[0], kfs[1])
    T_w_src, T_w_tgt = kfs[1].T_w_v[14], kfs[0].T_w_v[j[14]]
    return w, T_w_src, T_w_tgt


def _rig_calib(width: int, height: int) -> tuple[render.Rig, bl.Calibration]:
    rig = render.make_rig(width, height)
    return rig, bl.Calibration(width, height, rig.f, rig.cu, rig.cv, rig.baseline_m, rig.T_s_v, "test rig")


def _render_gray(w, rig, T_w_v, seed, run: int = 0):
    """Both images of a stereo keyframe, grey; run 0's daylight for every pose (this checks geometry)."""
    ren = render.Renderer(w, rig)
    return [cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in ren.render_stereo(render.make_run_scene(w, run), T_w_v, seed)]


def test_recovers_a_rendered_pose(tiny_world):
    """At the default data's 128x96, SIFT within 2 cm and 0.5 deg on a pair with a real offset (it gives 0.2 cm (x),
    0.4 cm (y), 0.14 deg there from 27 inliers; ORB at 128x96 errs up to 5 cm and 1.2 deg, so it is not held to it)."""
    w, T_w_src, T_w_tgt = tiny_world
    label = geometry.se3_to_xytheta(geometry.invert(T_w_tgt) @ T_w_src)  # T_tgt_src, the network's label
    assert np.hypot(label[0], label[1]) > 0.15 and abs(label[2]) > np.deg2rad(3)  # a real offset to recover
    rig, calib = _rig_calib(128, 96)
    params = bl.BaselineParams(features="sift")
    src, tgt = (
        bl.stereo_frame(*lr, calib, params)
        for lr in (_render_gray(w, rig, T, s) for T, s in ((T_w_src, 1), (T_w_tgt, 2)))
    )
    est = bl.estimate_pair(src, tgt, calib, params)
    assert est.reason == "ok", est
    err = est.xytheta - label
    assert np.abs(err[:2]).max() < 0.02, f"{est.xytheta} vs label {label}"
    assert abs(np.degrees(geometry.wrap_angle(err[2]))) < 0.5, f"{est.xytheta} vs {label}"


def test_same_condition_pairs_at_512x384_within_half_a_centimetre_and_a_tenth_of_a_degree():
    """Five repeat keyframes of run 1 against the teach keyframes they localize to, both in run 0's daylight, at the
    paper's 512x384: SIFT and ORB each within 0.5 cm and 0.1 deg of the label (they reach 0.03-0.3 cm and
    0.004-0.04 deg): catches a stereo baseline or focal length off by a few percent, which 2 cm / 0.3 deg did not."""
    preset = synth.get_preset("tiny")
    w = world.build_world(preset, 0)
    _, kfs = dataset.plan(preset, 0)
    j, _ = world.localize(kfs[0], kfs[1])
    rig, calib = _rig_calib(512, 384)
    for i in (6, 10, 14, 18, 22):
        T_w_src, T_w_tgt = kfs[1].T_w_v[i], kfs[0].T_w_v[j[i]]
        label = geometry.se3_to_xytheta(geometry.invert(T_w_tgt) @ T_w_src)
        images = (_render_gray(w, rig, T_w_src, 1), _render_gray(w, rig, T_w_tgt, 2))
        for features in ("sift", "orb"):
            params = bl.BaselineParams(features=features)
            src, tgt = (bl.stereo_frame(*lr, calib, params) for lr in images)
            est = bl.estimate_pair(src, tgt, calib, params)
            what = f"run 1 keyframe {i}, {features}"
            assert est.reason == "ok", f"{what}: {est}"
            err = est.xytheta - label
            assert np.abs(err[:2]).max() < 0.005, f"{what}: {est.xytheta} vs label {label}"
            assert abs(np.degrees(geometry.wrap_angle(err[2]))) < 0.1, f"{what}: {est.xytheta} vs {label}"


def test_images_that_share_nothing_give_no_estimate(tiny_world):
    w, T_w_src, _ = tiny_world
    rig, calib = _rig_calib(256, 192)
    params = bl.BaselineParams()
    scene = bl.stereo_frame(*_render_gray(w, rig, T_w_src, 1), calib, params)
    rng = np.random.default_rng(0)
    noise = bl.stereo_frame(*(rng.integers(0, 256, (192, 256), dtype=np.uint8) for _ in range(2)), calib, params)
    black = bl.stereo_frame(np.zeros((192, 256), np.uint8), np.zeros((192, 256), np.uint8), calib, params)
    assert np.isfinite(scene.xyz[:, 0]).sum() >= 50  # the rendered frame itself is rich in stereo points
    assert len(black.uv) == 0
    for a, b, what in (
        (scene, noise, "scene vs noise"),
        (noise, scene, "noise vs scene"),
        (scene, black, "scene vs black"),
        (black, scene, "black vs scene"),
    ):
        est = bl.estimate_pair(a, b, calib, params)
        assert est.xytheta is None and est.reason != "ok", f"{what}: {est}"
    assert bl.estimate_pair(scene, scene, calib, params).reason == "ok"  # and the same frame does solve


def _write_two_vertex_dataset(root, w, T_w_src, T_w_tgt, width, height, black_repeat_1=True):
    """Teach run 0 = keyframes (tgt, tgt'), repeat run 1 = (src, a black frame), both localized to teach 0; with
    dataset.json holding the rig. Returns the rig."""
    rig, _ = _rig_calib(width, height)
    T_w_t1 = T_w_tgt @ geometry.xytheta_to_se3([0.25, 0.0, 0.0])
    write_run(root, 0, [geometry.invert(T_w_t1) @ T_w_tgt])
    write_run(root, 1, None, spatial=[(0, geometry.invert(T_w_tgt) @ T_w_src)] * 2)
    ren = render.Renderer(w, rig)
    scene = render.make_run_scene(w, 0)
    for v, T in (((0, 0), T_w_tgt), ((0, 1), T_w_t1), ((1, 0), T_w_src), ((1, 1), None)):
        imgs = ren.render_stereo(scene, T, list(v)) if T is not None else [np.zeros((height, width, 3), np.uint8)] * 2
        for side, img in zip(("left", "right"), imgs):
            p = image_path(root, v, side)
            p.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(p), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    meta = {"camera": rig.as_json(), "T_s_v": rig.T_s_v.tolist()}
    (root / "dataset.json").write_text(json.dumps(meta))
    return rig


def test_calibration_comes_from_dataset_json(tiny_world, tmp_path):
    w, T_w_src, T_w_tgt = tiny_world
    root = tmp_path / "pair"
    rig = _write_two_vertex_dataset(root, w, T_w_src, T_w_tgt, 256, 192)
    graph = PoseGraph.from_dataset(root)
    label = geometry.se3_to_xytheta(graph.relative_transform((1, 0), (0, 0)))

    calib = bl.load_calibration(root)
    assert calib.source == str(root / "dataset.json") and calib.f == rig.f and calib.baseline_m == rig.baseline_m
    localize = bl.make_localizer(graph, calib, teach_run=0, repeat_run=1)
    est = localize(0, 0)
    assert np.abs(est[:2] - label[:2]).max() < 0.02 and abs(est[2] - label[2]) < np.deg2rad(0.3)
    assert localize(1, 0) is None  # the black repeat keyframe: no estimate, not a zero pose

    # the same images with a dataset.json claiming twice the baseline: twice the depth, so another translation
    meta = json.loads((root / "dataset.json").read_text())
    meta["camera"]["baseline_m"] = 2 * rig.baseline_m
    (root / "dataset.json").write_text(json.dumps(meta))
    calib2 = bl.load_calibration(root)
    assert calib2.baseline_m == 2 * rig.baseline_m
    est2 = bl.make_localizer(graph, calib2, 0, 1)(0, 0)
    assert np.abs(est2[:2] - label[:2]).max() > 0.1  # the file's (wrong) baseline was used, not a constant
    assert abs(est2[2] - est[2]) < np.deg2rad(0.1)  # a uniformly scaled structure leaves the rotation alone

    # no calibration anywhere is a one-line error naming the fix; a preset is only ever taken by name
    meta.pop("camera")
    (root / "dataset.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="camera.*--calibration"):
        bl.load_calibration(root)
    (root / "dataset.json").unlink()
    with pytest.raises(ConfigError, match="no dataset.json.*--calibration"):
        bl.load_calibration(root)
    itd = bl.load_calibration(root, "inthedark")
    assert (itd.f, itd.baseline_m, itd.width) == (387.777, 0.239965, 512)
    with pytest.raises(DatasetError, match="256x192 image, but the calibration"):
        bl.make_localizer(graph, itd, 0, 1)(0, 0)  # 512x384 intrinsics on 256x192 images
    assert baseline_cli.main(["--data", str(root), "--out", str(tmp_path / "out")]) == 2


@pytest.fixture(scope="module")
def tiny_table(tiny_synth, tmp_path_factory):
    """The baseline over runs 0 and 3 of the tiny world (128x96, 4 cells), two worker processes: (result, out)."""
    graph = PoseGraph.from_dataset(tiny_synth, check_images=False)
    out = tmp_path_factory.mktemp("baseline") / "tiny"
    res = bl.run_baseline(
        graph,
        load_config("tiny"),
        bl.load_calibration(tiny_synth),
        bl.BaselineParams(),
        runs=[0, 3],
        out=out,
        workers=2,
        progress=False,
    )
    return res, out


def test_the_whole_table_on_the_tiny_world(tiny_synth, tiny_table):
    """Every figure recomputed from predictions.npz, failures counted and never a pose."""
    graph = PoseGraph.from_dataset(tiny_synth, check_images=False)
    calib = bl.load_calibration(tiny_synth)
    params = bl.BaselineParams()
    res, out = tiny_table
    for name in ("rmse.json", "rmse.md", "rmse.csv", "predictions.npz"):
        assert (out / name).is_file()
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == []  # no temporary file left
    assert (out / "rmse.md").read_text() == tables.baseline_markdown(res)  # the baseline's own tables, written once
    assert json.loads((out / "rmse.json").read_text())["cells"] == res["cells"]
    p = dict(np.load(out / "predictions.npz"))
    ok = p["success"]
    assert np.isnan(p["pred"][~ok]).all() and np.isfinite(p["pred"][ok]).all()
    assert ((p["inliers"] >= params.min_inliers) == ok).all()
    mu = {k: np.array([v["x_m"], v["y_m"], v["theta_rad"]]) for k, v in res["mean_predictor"].items() if k != "what"}
    for c, cell in enumerate(res["cells"]):
        rows = p["cell"] == c
        assert cell["n"] == rows.sum() > 20 and cell["n_success"] == ok[rows].sum()
        assert cell["success_rate"] == pytest.approx(ok[rows].mean())
        d = p["pred"][rows & ok] - p["target"][rows & ok]
        if len(d):
            assert cell["rmse"]["x_m"] == pytest.approx(np.sqrt((d[:, 0] ** 2).mean()), rel=1e-4)
        # a failure is answered by that cell's mean predictor in the fail-as-mean RMSE
        mean = mu[cell["kind"]]
        filled = np.where(ok[rows, None], p["pred"][rows], mean)
        np.testing.assert_allclose(p["pred_fail_as_mean"][rows], filled, atol=1e-6)
        e = geometry.wrap_angle(filled[:, 2] - p["target"][rows, 2])
        assert cell["rmse_fail_as_mean"]["theta_deg"] == pytest.approx(np.degrees(np.sqrt((e**2).mean())), rel=1e-4)
    by = {(c["repeat"], c["teach"]): c for c in res["cells"]}
    vo = by[(0, 0)]
    assert vo["kind"] == "vo" and vo["success_rate"] > 0.6 and vo["rmse"]["x_m"] < 0.05  # same conditions
    assert res["summary"]["workers"] == 2
    # a result does not depend on which worker process solved it
    table = cell_tables(graph, [0, 3])["loc"]
    rows3_0 = table[0][table[1] == 2]  # cell 2 = (repeat 3, teach 0)
    direct = bl.localize_table(bl.FrameCache(tiny_synth, calib, params), rows3_0)
    np.testing.assert_array_equal(direct["success"], p["success"][p["cell"] == 2])
    np.testing.assert_allclose(direct["pred"], p["pred"][p["cell"] == 2], atol=1e-6)


def test_evaluate_and_follow_put_the_baseline_beside_the_network(tiny_synth, tiny_table, tmp_path):
    """evaluate --baseline DIR: the side-by-side table, the winner count line and the success figure; follow
    --localizer baseline: the classical pipeline steers, and a step without an estimate keeps the VO pose."""
    from deepmel_jax.evaluation import evaluate, follow

    from conftest import random_workdir

    graph = PoseGraph.from_dataset(tiny_synth, check_images=False)
    base_out = tiny_table[1]
    vo, _ = random_workdir(tmp_path / "vo", "vo", 1)
    loc, _ = random_workdir(tmp_path / "loc", "loc", 2)
    res = evaluate.evaluate(
        vo, loc, data_root=tiny_synth, runs=[0, 3], out=tmp_path / "eval", progress=False, baseline=base_out
    )
    md = (tmp_path / "eval" / "rmse.md").read_text()
    assert md.startswith(tables.network_markdown(res))  # the network's tables, then the comparison section
    assert md.count("# The network against the classical baseline") == 1
    k = int(re.search(r"network beats baseline in (\d+) of 2 localization cells", md).group(1))
    assert res["baseline"]["beats"] == f"network beats baseline in {k} of 2 localization cells"
    page = (tmp_path / "eval" / "report.html").read_text()
    assert "Network against the classical baseline" in page and "success_vs_condition.png" in page
    assert (tmp_path / "eval" / "success_vs_condition.png").read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ConfigError, match="runs"):
        evaluate.evaluate(
            vo, loc, data_root=tiny_synth, runs=[0, 1], out=tmp_path / "eval2", progress=False, baseline=base_out
        )

    # the whole command with a random VO network: it drifts, so the baseline often has nothing to match
    fo = follow.follow(
        vo,
        None,
        teach_run=0,
        repeat_run=3,
        data_root=tiny_synth,
        out=tmp_path / "follow",
        progress=True,
        localizer="baseline",
    )  # prints null figures too
    path = np.load(tmp_path / "follow" / "follow.npz")
    failed = ~np.isfinite(path["localized"]).all(axis=1)
    assert fo["localizer"] == "baseline (sift)" and fo["localization_failures"] == int(failed.sum())
    np.testing.assert_allclose(path["fused"][failed], path["propagated"][failed])

    # with exact VO steps the baseline localizes most keyframes and the fused path stays on the taught one
    live = graph.poses(3)
    steps = geometry.se3_to_xytheta(
        graph.relative_transforms(
            np.stack([np.full(len(live) - 1, 3), live[:-1]], 1), np.stack([np.full(len(live) - 1, 3), live[1:]], 1)
        )
    )
    localize = bl.make_localizer(graph, bl.load_calibration(tiny_synth), 0, 3)
    p = follow.follow_path(graph, 0, 3, steps, localize, follow.Fixed(0.7), window=2)
    ok = np.isfinite(p["localized"]).all(axis=1)
    assert ok.sum() >= 5  # run 3 is another condition of the tiny world: the baseline finds some of it
    np.testing.assert_allclose(p["fused"][ok], follow.fuse(p["propagated"][ok], p["localized"][ok], 0.7), atol=1e-12)
    err = p["fused"] - p["target"]
    assert np.abs(err[:, 1]).max() < 0.05 and np.degrees(np.abs(geometry.wrap_angle(err[:, 2]))).max() < 1.0


def _fake(kind_rmse: dict, success=None) -> dict:
    names = {"1": "Day", "2": "Night"}
    cells = []
    for (r, m), rmse in kind_rmse.items():
        c = {
            "repeat": r,
            "teach": m,
            "repeat_name": names[str(r)],
            "teach_name": names[str(m)],
            "kind": "vo" if r == m else "loc",
            "n": 10,
            "rmse": dict(zip(("x_m", "y_m", "theta_deg"), rmse)),
        }
        if success is not None:
            c["success_rate"] = success[(r, m)]
            c["rmse_fail_as_mean"] = dict(zip(("x_m", "y_m", "theta_deg"), [2 * v for v in rmse]))
        cells.append(c)
    return {"runs": [1, 2], "run_names": names, "cells": cells}


def test_compare_side_by_side_on_fake_results(tmp_path):
    net = _fake(
        {(1, 1): (0.01, 0.01, 0.1), (1, 2): (0.05, 0.06, 1.0), (2, 1): (0.05, 0.06, 1.0), (2, 2): (0.01, 0.01, 0.1)}
    )
    # baseline fail-as-mean RMSE = 2x its success RMSE in _fake: (1,2) -> 0.04/0.2/0.4 (baseline wins x and θ),
    # (2,1) -> 0.2/0.2/4 (network wins all three)
    base = _fake(
        {(1, 1): (0.004, 0.004, 0.04), (1, 2): (0.02, 0.1, 0.2), (2, 1): (0.1, 0.1, 2.0), (2, 2): (0.02, 0.02, 0.2)},
        success={(1, 1): 1.0, (1, 2): 0.9, (2, 1): 0.2, (2, 2): 0.8},
    )
    md = compare.side_by_side_markdown(net, base)
    assert "network beats baseline in 1 of 2 localization cells" in md
    rows = {(r["repeat"], r["teach"]): r for r in compare.side_by_side(net, base)}
    assert rows[(1, 2)]["winner"] == "baseline" and rows[(2, 1)]["winner"] == "network"
    assert rows[(1, 1)]["winner"] == "baseline" and rows[(2, 2)]["winner"] == "network"
    line = next(x for x in md.splitlines() if x.startswith("| Night (run 2) | Day (run 1) |"))
    assert "x 0.05 / y 0.06 / θ 1" in line and "x 0.1 / y 0.1 / θ 2" in line and "20%" in line
    assert line.rstrip(" |").endswith("network")
    page = compare.side_by_side_html(net, base)
    assert page.startswith('<table class="rmse">') and page.count("<tr") == 5 and "1 of 2 localization" in page

    day = {"run": 1, "time_of_day": 12.0, "season": "green", "weather": "sunny", "headlights": False}
    night = {"run": 2, "time_of_day": 23.0, "season": "green", "weather": "clear", "headlights": True}
    assert compare.condition_change(day, day) == 0
    assert compare.condition_change(day, night) == 3  # day -> night (2 steps) + weather
    assert compare.condition_change(day, dict(day, season="snow", time_of_day=18.0)) == 2
    png = compare.fig_success_vs_condition(base, [day, night], tmp_path / "success.png")
    assert png.startswith(b"\x89PNG") and (tmp_path / "success.png").read_bytes() == png
