"""Errors against the labels and against the truth (evaluation/truth.py) on a small synthetic world with pose_noise
and calibration_error: evaluate, the baseline and the refinement's table report both, the truth labels are the same
pairs looked up in truth/, and every stage runs on the written calibration, never the true one."""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import replace

import numpy as np
import pytest

from deepmel_jax import geometry
from deepmel_jax.config import load_config
from deepmel_jax.data import depth, sampling
from deepmel_jax.data.calibration import load_calibration
from deepmel_jax.data.posegraph import PoseGraph
from deepmel_jax.data.synth import dataset
from deepmel_jax.data.synth.presets import PoseNoise, get_preset, with_nuisances
from deepmel_jax.evaluation import baseline as bl
from deepmel_jax.evaluation import evaluate as ev
from deepmel_jax.evaluation import refine as rv
from deepmel_jax.evaluation import truth
from deepmel_jax.nets import metrics
from deepmel_jax.nets.refine.localizer import RefinedLocalizer

from conftest import random_workdir

NOISY = with_nuisances(get_preset("tiny"), "pose_noise", "calibration_error")
# the same world with the estimator's noise at zero: its labels are exact, and truth/ is still written
EXACT = replace(NOISY, nuisances=replace(NOISY.nuisances, pose_noise=PoseNoise(translation_m=0.0, rotation_deg=0.0)))
RUNS = [0, 3]  # the teach run and the test run: two VO cells and two localization cells


def _link_images(src: str, dst: str) -> None:
    """copytree's copy: an image linked (never written again), any other file copied (written over next)."""
    if src.endswith(".png"):
        os.link(src, dst)
    else:
        shutil.copy2(src, dst)


def _with_nuisances(tiny, preset, out):
    """The tiny world generated with `preset`'s nuisances, from the session's tiny world: pose_noise and
    calibration_error change no image (test_nuisances), so the images are linked and only the transforms files,
    truth/ and dataset.json are written, as synth.generate writes them."""
    shutil.copytree(tiny, out, copy_function=_link_images)
    path, kfs = dataset.plan(preset, 0)
    dataset._write_transforms(out, kfs, preset, 0)
    (out / "dataset.json").write_text(json.dumps(dataset.metadata(preset, 0, kfs, path.length), indent=1) + "\n")
    return out


@pytest.fixture(scope="module")
def evaluated(tiny_synth, tmp_path_factory):
    """evaluate() of two random tiny networks on the tiny world with pose_noise and calibration_error, and that world
    with the noise at zero: (result, out folder, {"noisy"|"exact": root}, (vo, loc))."""
    base = tmp_path_factory.mktemp("truth")
    roots = {k: _with_nuisances(tiny_synth, p, base / k) for k, p in (("noisy", NOISY), ("exact", EXACT))}
    vo, _ = random_workdir(base / "vo", "vo", 1)
    loc, _ = random_workdir(base / "loc", "loc", 2)
    res = ev.evaluate(vo, loc, data_root=roots["noisy"], runs=RUNS, out=base / "eval", progress=False)
    return res, base / "eval", roots, (vo, loc)


def _truth_targets(root, pr) -> np.ndarray:
    """The exact (x, y, theta) of predictions.npz's pairs, read here from truth/'s files."""
    exact = PoseGraph.from_dataset(root, truth=True, check_images=False)
    src = np.stack([pr["src_run"], pr["src_pose"]], 1)
    tgt = np.stack([pr["tgt_run"], pr["tgt_pose"]], 1)
    return geometry.se3_to_xytheta(exact.relative_transforms(src, tgt))


def _rmse(est: np.ndarray, target: np.ndarray) -> list[float]:
    """RMSE (x_m, y_m, theta_deg) of est against target, computed here."""
    return metrics.to_reported_units(np.sqrt(np.mean(metrics.squared_errors(est, target), 0))).tolist()


def _dofs(d: dict) -> list:
    return [d[k] for k in metrics.DOF_KEYS]


def test_evaluate_reports_every_cell_against_the_labels_and_the_truth(evaluated):
    _, out, roots, _ = evaluated
    root = roots["noisy"]
    saved = json.loads((out / "rmse.json").read_text())
    sec = saved["truth"]
    assert sec["dir"] == str(root / "truth")
    pr = np.load(out / "predictions.npz")
    exact_xi = _truth_targets(root, pr)
    noise = PoseNoise()
    size = np.array([noise.translation_m, noise.translation_m, noise.rotation_deg])
    for i, (c, t) in enumerate(zip(saved["cells"], sec["cells"])):
        assert (t["repeat"], t["teach"], t["kind"], t["n"]) == (c["repeat"], c["teach"], c["kind"], c["n"])
        rows = pr["cell"] == i
        assert rows.sum() == t["n"] > 20
        # the same rows, against the truth of their vertex pairs
        assert _dofs(t["rmse"]) == pytest.approx(_rmse(pr["pred"][rows], exact_xi[rows]), rel=1e-4)
        assert _dofs(t["label_rmse"]) == pytest.approx(_rmse(pr["target"][rows], exact_xi[rows]), rel=1e-4)
        # the written labels are off from the truth by about the noise's size ...
        lab = np.array(_dofs(t["label_rmse"]))
        assert np.all((0.3 * size < lab) & (lab < 3 * size)), (c["repeat"], c["teach"], lab)
        # ... so each figure against the truth is within that of the one against the labels, and not equal to it
        diff = np.abs(np.array(_dofs(t["rmse"])) - _dofs(c["rmse"]))
        assert np.all(diff <= lab * 1.001) and diff.min() > 0, diff
        assert t["skill"]["y"] == pytest.approx(t["rmse"]["y_m"] / t["mean_predictor_rmse"]["y_m"])
    for kind in ("vo", "loc"):
        pool, rows = sec["pooled"][kind], (pr["repeat"] == pr["teach"]) == (kind == "vo")
        assert pool["n"] == saved["pooled"][kind]["n"] == rows.sum()
        assert _dofs(pool["rmse"]) == pytest.approx(_rmse(pr["pred"][rows], exact_xi[rows]), rel=1e-4)
    # the VO laps against the truth's path, and rmse.md and report.html say both
    assert [d["run"] for d in sec["vo_drift"]] == [d["run"] for d in saved["vo_drift"]] == RUNS
    assert sec["vo_drift"][1]["end_error_m"] != saved["vo_drift"][1]["end_error_m"]
    md = (out / "rmse.md").read_text()
    assert md.count("## Against the truth") == 1 and md.index("## Against the truth") < md.index("## Recall")
    assert "the labels' own error, localization" in md and "end error against the truth" in md
    page = (out / "report.html").read_text()
    assert page.count("<h2>RMSE against the truth</h2>") == 1 and "the labels' own error" in page


def test_with_the_noise_at_zero_the_truth_figures_are_the_label_figures(evaluated, tiny_synth, tmp_path):
    noisy, _, roots, (_, loc) = evaluated
    # the localization network alone (evaluate --loc), on the world whose labels are exact
    exact = ev.evaluate_loc(loc, data_root=roots["exact"], runs=RUNS, out=tmp_path / "exact", progress=False)
    assert [c["n"] for c in exact["truth"]["cells"]] == [c["n"] for c in noisy["cells"] if c["kind"] == "loc"]
    for c, t in zip(exact["cells"], exact["truth"]["cells"]):
        assert _dofs(t["rmse"]) == pytest.approx(_dofs(c["rmse"]), rel=1e-4)
        assert max(_dofs(t["label_rmse"])) < 1e-5
    # a VO pair's label is its run's own edge, its truth the same pair looked up in the truth graph: the same pose
    graph = PoseGraph.from_dataset(roots["exact"], check_images=False)
    vo_pairs = sampling.test_pairs(graph, 3, 3)
    exact_graph = truth.truth_graph(roots["exact"])
    np.testing.assert_allclose(truth.truth_labels(exact_graph, vo_pairs), sampling.labels(vo_pairs), atol=1e-6)
    # without truth/ there is no such section
    plain = ev.evaluate_loc(loc, data_root=tiny_synth, runs=RUNS, out=tmp_path / "plain", progress=False)
    assert "truth" not in plain and truth.truth_graph(tiny_synth) is None


class _OntoTheLabels:
    """A stand-in for the refinement's jitted function (test_refine and test_follow_refine run the real one): every
    pair refined exactly onto its written label."""

    def tables(self, params, data, parts, batch_size):
        return [{"xi": sampling.labels(t), "failed": np.zeros(len(t), bool)} for t, _ in parts]


def test_the_baseline_and_the_refinement_report_both_on_the_written_calibration(evaluated, tmp_path):
    result, out, roots, _ = evaluated
    root = roots["noisy"]
    written, true = load_calibration(root), load_calibration(root, truth=True)
    assert written.f != true.f and written.baseline_m != true.baseline_m  # the world's calibration is off
    # the classical baseline: its camera is the written one, its cells against both
    base = bl.baseline(root, "tiny", runs=RUNS, out=tmp_path / "baseline", workers=1, progress=False)
    saved = json.loads((tmp_path / "baseline" / "rmse.json").read_text())
    assert saved["calibration"] == written.as_json() != true.as_json()
    pr = np.load(tmp_path / "baseline" / "predictions.npz")
    exact_xi = _truth_targets(root, pr)
    net = result["truth"]["cells"]
    for c, (label_cell, t) in enumerate(zip(saved["cells"], saved["truth"]["cells"])):
        assert (t["n"], t["n_success"]) == (label_cell["n"], label_cell["n_success"])
        ok = (pr["cell"] == c) & pr["success"]
        if ok.any():
            assert _dofs(t["rmse"]) == pytest.approx(_rmse(pr["pred"][ok], exact_xi[ok]), rel=1e-4)
            assert t["rmse"] != label_cell["rmse"]
        # the same pairs as evaluate's: the labels' own error is theirs
        assert _dofs(t["label_rmse"]) == pytest.approx(_dofs(net[c]["label_rmse"]), rel=1e-5)
    assert sum(c["n_success"] for c in saved["cells"]) > 10 and base["truth"] == saved["truth"]
    assert "## Against the truth" in (tmp_path / "baseline" / "rmse.md").read_text()

    # the refinement: its camera is the written one, in the table's stage and in the deployed localizer
    from test_follow_refine import refine_workdir  # an unlearned refinement's workdir, as train writes it

    cfg = load_config("tiny")
    ref = refine_workdir(tmp_path / "ref")
    stage = rv.load_stage(ref, PoseGraph.from_dataset(root, check_images=False), cfg)
    w, h = cfg.data.image_width, cfg.data.image_height
    assert stage.data.K.as_json() == depth.scaled_intrinsics(written, w, h).as_json()
    assert stage.data.K.as_json() != depth.scaled_intrinsics(true, w, h).as_json()
    deployed = RefinedLocalizer.open(ref, lambda images: np.zeros((len(images), 3), np.float32), calibration=root)
    assert deployed.K.as_json() == stage.data.K.as_json()
    # its table's rows against both: from the network's predictions, first stage as evaluate has it against the truth
    res = rv.evaluate_refinement(
        ref,
        root,
        cfg=cfg,
        runs=RUNS,
        predictions=out / "predictions.npz",
        stage=replace(stage, fn=_OntoTheLabels()),
    )
    names = {r: n for r, n in zip(RUNS, ("Teach", "Evening"))}
    by_name = {f"{names[c['repeat']]} on {names[c['teach']]}": c for c in net}
    pooled = result["truth"]["pooled"]
    for kind, entry in res["kinds"].items():
        for row in entry["rows"]:
            t = row["truth"]
            assert set(t) == {"first_stage", "refined", "labels"}
            # each cell, and all pairs pooled (the seen / unseen pools follow the refinement's own config's runs)
            want = by_name.get(row["cell"], pooled[kind] if row["cell"] == "pooled" else None)
            if want is None:
                continue
            assert row["n"] == want["n"]
            assert _dofs(t["first_stage"]) == pytest.approx(_dofs(want["rmse"]), rel=1e-4)
            assert _dofs(t["labels"]) == pytest.approx(_dofs(want["label_rmse"]), rel=1e-4)
            # refined onto the labels: no error against them, the labels' own against the truth
            assert max(_dofs(row["refined"])) < 1e-6
            assert _dofs(t["refined"]) == pytest.approx(_dofs(t["labels"]), rel=1e-4)
    md = rv._markdown("loc", "network", res["kinds"]["loc"]["rows"])
    assert "against the truth: first stage / refined" in md[2] and md[4].count(" vs ") == 1
