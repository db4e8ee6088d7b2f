"""The shipped recipe, small: configs/default.toml's own options (the variance head, its loss weights, the cosine
schedule with warm-up, swap and photometric augmentation, dropout, test-time symmetry, fusion by the predicted
variances) on the tiny world at reduced widths and steps. Trained, killed and resumed bit-identically, evaluated
and followed; the figures evaluate and follow write are recomputed here in numpy from `predict` on the same images
and from the pose graph, not read back from what they wrote."""

from __future__ import annotations

import json
import math
import signal

import numpy as np
import pytest
from reliability import faults_helpers as fh

from deepmel_jax import geometry, load, predict
from deepmel_jax.data import sampling
from deepmel_jax.data.pipeline import ImageCache, load_batch
from deepmel_jax.data.posegraph import PoseGraph
from deepmel_jax.evaluation import evaluate as ev
from deepmel_jax.evaluation import follow as fo

from conftest import metrics

# Only sizes change: every option below the sizes is default.toml's own (the test below checks they arrived).
SMALL = [
    "data.train_runs=[1]",
    "data.val_runs=[2]",
    "sampling.loc_train_size=96",
    "sampling.loc_val_size=24",
    "pipeline.cache_mb=256",
    "pipeline.workers=1",
    "model.conv_features=[8,8,16,16,8]",
    "model.fc_features=[32,32]",
    "train.batch_size=8",
    "train.max_steps=12",
    "train.warmup_steps=3",
    "train.eval_every=6",
    "train.checkpoint_every=3",
    "train.log_every=3",
    "train.max_eval_samples=16",
    "train.final_eval_samples=0",
    "eval.batch_size=16",
    "eval.follow_window=2",
]


def _args(workdir, data, task):
    return ["--config", "default", "--data", str(data), "--workdir", str(workdir), "--no-progress"] + [
        a for s in SMALL + [f'train.task="{task}"'] for a in ("--set", s)
    ]


def _train(workdir, data, task):
    rc, _, err = fh.finish(fh.start(_args(workdir, data, task)))
    assert rc == 0, err[-2000:]
    return workdir


@pytest.fixture(scope="module")
def recipe(tiny_synth, tmp_path_factory):
    """(data, VO workdir, localization workdir, the localization run killed once and resumed)."""
    base = tmp_path_factory.mktemp("recipe")
    vo = _train(base / "vo", tiny_synth, "vo")
    loc = _train(base / "loc", tiny_synth, "loc")
    killed = base / "loc-killed"
    proc = fh.start(_args(killed, tiny_synth, "loc"))
    assert fh.wait_for(lambda: fh.trained_past(killed, 4), proc, what="training past step 4")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert max(fh.steps_on_disk(killed)) < 12  # killed before the end, not after it
    _train(killed, tiny_synth, "loc")
    return tiny_synth, vo, loc, killed


def test_the_runs_train_default_toml_s_options(recipe):
    """The workdirs hold the recipe (a test of the recipe that ran the schema's defaults would prove nothing), and the
    logged learning rate is the cosine schedule with linear warm-up over 3 of 12 steps, peak 1e-3, computed here."""
    _, vo, loc, _ = recipe
    for w in (vo, loc):
        cfg = json.loads((w / "config.json").read_text())
        assert cfg["model"]["variance_head"] and cfg["model"]["dropout_rate"] == 0.1
        assert cfg["train"]["loss_weights"] == [80.0, 25.0, 125.0] and cfg["train"]["lr_schedule"] == "cosine"
        assert cfg["augment"]["swap"] and cfg["augment"]["photometric"]
        assert cfg["eval"]["symmetric"] and cfg["eval"]["follow_fusion"] == "variance"
        logged = {r["step"]: r["lr"] for r in metrics(w) if r["kind"] == "train"}
        assert sorted(logged) == [3, 6, 9, 12]
        for step, lr in logged.items():
            s = step - 1  # the rate the step's update used (optax counts updates from 0)
            want = 1e-3 * s / 3 if s < 3 else 1e-3 * 0.5 * (1 + math.cos(math.pi * (s - 3) / (12 - 3)))
            assert lr == pytest.approx(want, rel=1e-6, abs=1e-12), (step, lr, want)


def test_killed_and_resumed_the_recipe_ends_bit_identical(recipe):
    """SIGKILL mid-run, then a resume: the variance head's parameters, Adam's moments and the schedule's count come
    back from the checkpoint exactly, so the final parameters, every metrics line and the summary are the same."""
    _, _, loc, killed = recipe
    fh.assert_same_run(killed, loc)


@pytest.fixture(scope="module")
def evaluated(recipe, tmp_path_factory):
    data, vo, loc, _ = recipe
    out = tmp_path_factory.mktemp("recipe-eval")
    ev.evaluate(vo, loc, data_root=data, runs=[0, 3], out=out, progress=False)  # the teach run and the test run
    return out


def test_evaluate_s_rmse_is_numpy_s_from_predict_on_the_cells_images(recipe, evaluated):
    """Every cell of rmse.json (VO and localization): its RMSE per DOF equals the RMSE numpy computes from
    predict(symmetric=True) of that cell's network on load_batch of all the cell's pairs, against the labels the
    pose graph gives them."""
    data, vo, loc, _ = recipe
    graph = PoseGraph.from_dataset(data)
    nets = {"vo": load(vo), "loc": load(loc)}
    cache = ImageCache(graph, 128, 96, 1 << 26)
    cells = json.loads((evaluated / "rmse.json").read_text())["cells"]
    assert {c["kind"] for c in cells} == {"vo", "loc"}
    for c in cells:
        table = sampling.test_pairs(graph, c["repeat"], c["teach"])
        model, params, _ = nets[c["kind"]]
        pred = predict(model, params, load_batch(cache, table, np.arange(len(table)))["images"], symmetric=True)
        err = pred.astype(np.float64) - sampling.labels(table)
        err[:, 2] = np.degrees(np.arctan2(np.sin(err[:, 2]), np.cos(err[:, 2])))
        rmse = np.sqrt(np.mean(err**2, axis=0))
        got = [c["rmse"][k] for k in ("x_m", "y_m", "theta_deg")]
        np.testing.assert_allclose(got, rmse, rtol=1e-4, err_msg=f"cell {c['repeat']} on {c['teach']}")


def test_follow_fuses_by_variance_the_network_s_own_localizations(recipe, tmp_path):
    """Run 3 followed along the teach run with fusion by the variance heads: each keyframe's localization is
    predict(symmetric=True) of the localization network on (that live keyframe, the teach keyframe follow chose),
    its target is the pose graph's relative pose of the two, and follow.json's fused RMSE is numpy's on those."""
    data, vo, loc, _ = recipe
    res = fo.follow(vo, loc, teach_run=0, repeat_run=3, data_root=data, out=tmp_path, progress=False)
    saved = json.loads((tmp_path / "follow.json").read_text())
    assert saved["weight_loc"] == "variance" and res["n"] > 10
    path = np.load(tmp_path / "follow.npz")
    graph = PoseGraph.from_dataset(data)
    live, teach = graph.poses(3)[1:], graph.poses(0)[path["chosen_teach_index"]]
    pairs = np.zeros(len(live), dtype=sampling.PAIR_DTYPE)
    pairs["src_run"], pairs["src_pose"], pairs["tgt_run"], pairs["tgt_pose"] = 3, live, 0, teach
    model, params, _ = load(loc)
    images = load_batch(ImageCache(graph, 128, 96, 1 << 26), pairs, np.arange(len(pairs)))["images"]
    want = predict(model, params, images, symmetric=True)
    answered = np.isfinite(path["localized"]).all(axis=1)
    assert answered.mean() > 0.5
    np.testing.assert_allclose(path["localized"][answered], want[answered], rtol=1e-5, atol=1e-6)
    target = np.stack([geometry.se3_to_xytheta(graph.relative_transform((3, k), (0, c))) for k, c in zip(live, teach)])
    np.testing.assert_allclose(path["target"], target, atol=1e-9)
    err = path["fused"] - target
    err[:, 2] = np.degrees(np.arctan2(np.sin(err[:, 2]), np.cos(err[:, 2])))
    got = [saved["rmse_fused"][k] for k in ("x_m", "y_m", "theta_deg")]
    np.testing.assert_allclose(got, np.sqrt(np.mean(err**2, axis=0)), rtol=1e-6)
