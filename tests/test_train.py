"""The training loop for real at tiny sizes: a step lowers the loss, resume is bitwise identical (SIGKILL, SIGTERM
and corrupt checkpoints: tests/reliability/test_training_faults.py),
two devices match one, a NaN stops training naming its step; load/predict and the CLI's one-line errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import deepmel_jax
from deepmel_jax import cpu, xla
from deepmel_jax.config import Config, load_config, validate
from deepmel_jax.data.posegraph import dataset_fingerprint
from deepmel_jax.errors import ConfigError
from deepmel_jax.nets import inference
from deepmel_jax.nets.loss import pose_loss
from deepmel_jax.training import train

from conftest import assert_trees_equal, leaves, make_loop_world, metrics, write_world

REPO = Path(__file__).resolve().parent.parent
# The loop dataset has no dataset.json: splits come from the config. 40 steps, a checkpoint every 10.
OVERRIDES = [
    "data.train_runs=[1]",
    "data.val_runs=[2]",
    "train.max_steps=40",
    "train.eval_every=20",
    "train.checkpoint_every=10",
    "train.log_every=5",
    "sampling.loc_train_size=96",
    "sampling.loc_val_size=24",
    "train.max_eval_samples=16",
    "train.final_eval_samples=0",
]


def tiny_cfg(*extra):
    return load_config("tiny", OVERRIDES + list(extra))


def cli(workdir, data, *sets, env_extra=None, **popen):
    """The training CLI in a subprocess with this process's XLA flags, so its numerics match in-process runs."""
    env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", ""))
    env.update(env_extra or {})
    args = [
        sys.executable,
        "-m",
        "deepmel_jax.train",
        "--config",
        "tiny",
        "--data",
        str(data),
        "--workdir",
        str(workdir),
        "--no-progress",
    ] + [a for s in OVERRIDES + list(sets) for a in ("--set", s)]
    return subprocess.Popen(args, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **popen)


@pytest.fixture(scope="module")
def loop_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("train") / "loop"
    W, loc = make_loop_world(n_teach=16, n_repeats=2, n_repeat_keyframes=14)
    write_world(root, W, loc, 16)
    return root


@pytest.fixture(scope="module")
def reference(loop_data, tmp_path_factory):
    """One uninterrupted in-process run: (workdir, summary, final params)."""
    workdir = tmp_path_factory.mktemp("train") / "ref"
    summary = train.train_and_evaluate(tiny_cfg(), workdir, data_root=loop_data, progress=False)
    return workdir, summary, inference.load(workdir, which="latest")[1]


def tiny_state_and_batch(lr=1e-3, b=8):
    cfg = load_config("tiny", [f"train.learning_rate={lr}", f"train.batch_size={b}"])
    model = train.create_model(cfg)
    state = train.create_train_state(cfg, model)
    rng = np.random.default_rng(0)
    batch = {
        "images": rng.integers(0, 256, (b, 96, 128, 12), dtype=np.uint8),
        "labels": rng.normal(size=(b, 3)).astype(np.float32),
        "mask": np.ones(b, bool),
    }
    return cfg, state, batch


def test_the_vo_network_has_its_own_loss_weights_when_given():
    cfg = Config()
    cfg.train.loss_weights = [1.0, 2.0, 3.0]
    for task in ("vo", "loc"):  # unset: one W for both (the paper)
        cfg.train.task = task
        assert train.task_loss_weights(cfg) == [1.0, 2.0, 3.0]
    cfg.train.vo_loss_weights = [4.0, 5.0, 6.0]
    assert train.task_loss_weights(cfg) == [1.0, 2.0, 3.0]  # still loc
    cfg.train.task = "vo"
    assert train.task_loss_weights(cfg) == [4.0, 5.0, 6.0]
    validate(cfg)
    cfg.train.vo_loss_weights = [4.0, 5.0]
    with pytest.raises(ConfigError, match="train.vo_loss_weights"):
        validate(cfg)


def test_one_train_step_lowers_the_loss_on_a_fixed_batch():
    cfg, state, batch = tiny_state_and_batch()
    step = jax.jit(train.make_train_step(cfg.train.loss_weights), donate_argnums=(0,))
    loss = jax.jit(lambda p: pose_loss(state.apply_fn(p, batch["images"]), batch["labels"]))
    before = float(loss(state.params))
    state, m = step(state, batch)
    after = float(loss(state.params))
    assert int(state.step) == 1
    assert after < before
    assert set(m) == {"loss", "grad_norm"}  # the parameter norm is logged at validation, off the step


def test_the_variance_head_leaves_the_pose_network_untouched_and_learns_the_error_variance():
    """model.variance_head: the pose head and the trunk take exactly the steps they take without it (its
    gradient stops at the features), while its own NLL falls towards the batch's squared errors."""
    cfg, state, batch = tiny_state_and_batch(lr=3e-3)
    vcfg = load_config("tiny", ["train.learning_rate=3e-3", "train.batch_size=8", "model.variance_head=true"])
    vstate = train.create_train_state(vcfg, train.create_model(vcfg))
    assert set(vstate.params["params"]) == set(state.params["params"]) | {"log_var"}
    for name, p in state.params["params"].items():  # the same initial values: flax seeds each layer by its name
        assert_trees_equal(p, vstate.params["params"][name])
    step = jax.jit(train.make_train_step(cfg.train.loss_weights))
    vstep = jax.jit(train.make_train_step(vcfg.train.loss_weights, variance_head=True))
    nll = []
    for _ in range(25):
        state, m = step(state, batch)
        vstate, vm = vstep(vstate, batch)
        assert float(vm["loss"]) == pytest.approx(float(m["loss"]), rel=1e-6)  # "loss" is the pose loss
        nll.append(float(vm["nll"]))
    for name, p in state.params["params"].items():
        for a, b in zip(jax.tree.leaves(p), jax.tree.leaves(vstate.params["params"][name])):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
    assert nll[-1] < nll[0] - 1.0
    model = train.create_model(vcfg)
    pose, log_var = jax.jit(lambda p, x: model.apply(p, x, with_variance=True))(vstate.params, batch["images"])
    np.testing.assert_allclose(inference.predict(model, vstate.params, batch["images"]), pose, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        inference.predict_variance(model, vstate.params, batch["images"]), np.exp(log_var), rtol=1e-5
    )
    # one forward pass for both, symmetric too: the pose as predict gives it, the variance of the (a, b) order
    sym_pose, sym_var = inference.predict_with_variance(model, vstate.params, batch["images"], symmetric=True)
    np.testing.assert_allclose(
        sym_pose, inference.predict(model, vstate.params, batch["images"], symmetric=True), rtol=1e-5, atol=1e-6
    )
    np.testing.assert_allclose(sym_var, np.exp(log_var), rtol=1e-5)
    with pytest.raises(ValueError, match="variance head"):
        inference.predict_variance(train.create_model(cfg), state.params, batch["images"])
    # training starts the head at the labels' spread (the mean predictor's error), every other value as before
    spread = np.array([0.01, 0.04, 0.008])
    started = train.create_train_state(vcfg, model, label_variance=spread).params["params"]
    np.testing.assert_allclose(np.asarray(started["log_var"]["bias"]), np.log(spread), rtol=1e-6)
    fresh = train.create_train_state(vcfg, model).params["params"]
    for name in fresh:
        for key in fresh[name]:
            if (name, key) != ("log_var", "bias"):
                np.testing.assert_array_equal(np.asarray(started[name][key]), np.asarray(fresh[name][key]))


def test_run_writes_the_workdir_and_load_predict_reuse_it(reference):
    workdir, summary, _ = reference
    for name in ("config.json", "metrics.jsonl", "summary.json", "loss_curve.png"):
        assert (workdir / name).is_file(), name
    on_disk = json.loads((workdir / "summary.json").read_text())
    assert on_disk["steps"] == summary["steps"] == 40
    assert set(on_disk["val_rmse"]) == {"x_m", "y_m", "theta_deg"} and set(on_disk["skill"]) == {"x", "y", "theta"}
    assert on_disk["samples_per_s"] > 0 and on_disk["wall_s"] > 0
    assert on_disk["data_fingerprint"] == dataset_fingerprint(on_disk["data"])  # export copies it (test_deploy)
    assert on_disk["val_samples_evaluated"] == 24  # selection on 16, the summary on the whole table
    # skill = val RMSE / RMSE of the train-mean predictor, per DOF
    r, base = on_disk["val_rmse"], on_disk["mean_predictor_val_rmse"]
    np.testing.assert_allclose(on_disk["skill"]["theta"], r["theta_deg"] / base["theta_deg"], rtol=1e-5)
    kinds = [m["kind"] for m in metrics(workdir)]
    assert kinds.count("eval") == 2 and kinds.count("train") == 8

    model, params, cfg = deepmel_jax.load(workdir)
    _, best, _, best_step = deepmel_jax.nets.inference.load_checkpoint(workdir, "best")
    logged = {m["step"]: m["param_norm"] for m in metrics(workdir) if m["kind"] == "eval"}
    norm = np.sqrt(sum(float(np.sum(np.square(np.asarray(v, np.float64)))) for v in jax.tree_util.tree_leaves(best)))
    np.testing.assert_allclose(logged[best_step], norm, rtol=1e-5)  # validation logs the norm it evaluated
    assert cfg.model.conv_features == [8, 8, 16, 16, 8]
    images = np.random.default_rng(1).integers(0, 256, (5, 96, 128, 12), dtype=np.uint8)
    pred = deepmel_jax.predict(model, params, images, batch_size=4)  # 5 = one full chunk + a padded one
    assert pred.shape == (5, 3) and pred.dtype == np.float32
    np.testing.assert_allclose(pred, np.asarray(model.apply(params, images)), rtol=1e-5, atol=1e-6)


def test_save_and_resume_is_identical(reference, loop_data, tmp_path):
    workdir = tmp_path / "resumed"
    train.train_and_evaluate(tiny_cfg("train.max_steps=20"), workdir, data_root=loop_data, progress=False)
    summary = train.train_and_evaluate(tiny_cfg(), workdir, data_root=loop_data, progress=False)
    assert summary["resumed_from_step"] == 20 and summary["steps"] == 40
    assert_trees_equal(inference.load(workdir, which="latest")[1], reference[2])
    assert summary["val_rmse"] == reference[1]["val_rmse"]
    steps = [(m["kind"], m["step"]) for m in metrics(workdir)]
    assert steps == [(m["kind"], m["step"]) for m in metrics(reference[0])]  # no duplicated lines after resume
    # A finished workdir rerun trains nothing more.
    again = train.train_and_evaluate(tiny_cfg(), workdir, data_root=loop_data, progress=False)
    assert again["resumed_from_step"] == 40 and again["steps"] == 40
    # Resuming with a config that changes the result is refused.
    with pytest.raises(ConfigError, match="different config"):
        train.train_and_evaluate(tiny_cfg("train.learning_rate=0.5"), workdir, data_root=loop_data, progress=False)


def test_two_devices_equal_one(reference, loop_data, tmp_path):
    workdir = tmp_path / "two"
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    proc = cli(workdir, loop_data, env_extra={"XLA_FLAGS": flags})
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-2000:]
    assert "2 device(s)" in out
    one = [m for m in metrics(reference[0]) if m["kind"] == "train"]
    two = [m for m in metrics(workdir) if m["kind"] == "train"]
    assert [m["step"] for m in one] == [m["step"] for m in two]
    # The all-reduce sums the two halves' gradients in another order (~1e-7 relative on one step); over ~30 steps
    # Adam amplifies that in this 29k-parameter net until the runs decorrelate, so compare the first 25 steps and
    # the step-20 parameters (the best of both runs) to a tenth of one Adam step (lr 1e-3).
    early = [i for i, m in enumerate(one) if m["step"] <= 25]
    np.testing.assert_allclose([two[i]["loss"] for i in early], [one[i]["loss"] for i in early], rtol=2e-4)
    _, p_two, _, s_two = inference.load_checkpoint(workdir, "best")
    _, p_one, _, s_one = inference.load_checkpoint(reference[0], "best")
    assert s_one == s_two == 20
    for a, b in zip(leaves(p_two), leaves(p_one)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-4)


def test_nan_loss_stops_naming_the_step_and_keeps_the_last_good_checkpoint(loop_data, tmp_path, monkeypatch):
    from deepmel_jax.data import pipeline

    real = pipeline.Pipeline._train_batch  # what the prefetching train_batches calls

    def poisoned(self, table, step):
        batch, bad = real(self, table, step)
        if step == 12:  # a NaN label (a corrupt row) at step index 12
            batch["labels"] = batch["labels"].copy()
            batch["labels"][3, 1] = np.nan
        return batch, bad

    monkeypatch.setattr(pipeline.Pipeline, "_train_batch", poisoned)
    workdir = tmp_path / "nan"
    with pytest.raises(train.TrainingDiverged, match="at step 12") as e:
        train.train_and_evaluate(tiny_cfg(), workdir, data_root=loop_data, progress=False)
    assert "last good checkpoint is step 10" in str(e.value)
    _, params, _, step = inference.load_checkpoint(workdir, "latest")
    assert step == 10  # nothing saved after the poisoned batch: the checkpoint the message names is the last
    assert all(np.all(np.isfinite(x)) for x in leaves(params))
    # caught in the batch, before the step: the record names the one poisoned row's (src run, pose, tgt run, pose)
    last = metrics(workdir)[-1]
    assert last["kind"] == "bad_labels" and last["step"] == 12 and len(last["vertices"]) == 1
    assert "non-finite label(s) for (src run, pose) -> (tgt run, pose) (" in str(e.value)


def test_cli_reports_config_errors_in_one_line(loop_data, tmp_path):
    proc = cli(tmp_path / "bad", loop_data, "train.no_such_key=1")
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 2
    assert err.strip().splitlines() == [err.strip()] and "no_such_key" in err


def test_xla_flags_leave_a_users_setting_alone(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_thunk_runtime=true")
    assert xla.configure_cpu_flags() == "--xla_cpu_use_thunk_runtime=true"
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_use_thunk_runtime=true"
    monkeypatch.delenv("XLA_FLAGS")
    jnp.zeros(1).block_until_ready()  # the backend is up: setting flags now would be a silent no-op
    xla.configure_cpu_flags()
    assert "XLA_FLAGS" not in os.environ


def test_init_from_starts_at_the_other_runs_best_params(reference, loop_data, tmp_path):
    # One step at a vanishing learning rate: the result is the source's best parameters to float precision.
    cfg = tiny_cfg("train.max_steps=1", "train.learning_rate=1e-12")
    # (with progress on: the bars, the final evaluation's included, run as a user sees them)
    train.train_and_evaluate(cfg, tmp_path / "ft", data_root=loop_data, init_from=reference[0], progress=True)
    _, src, _ = inference.load(reference[0])
    for a, b in zip(leaves(inference.load(tmp_path / "ft", which="latest")[1]), leaves(src)):
        np.testing.assert_allclose(a, b, atol=1e-6)
    with pytest.raises(ConfigError, match="init-from"):
        train.train_and_evaluate(
            tiny_cfg("model.fc_features=[16]"),
            tmp_path / "ft2",
            data_root=loop_data,
            init_from=reference[0],
            progress=False,
        )


def test_early_stopping_stops_after_patience_evaluations_and_keeps_the_best(loop_data, tmp_path):
    # With a vanishing learning rate (1e-30: updates are absorbed by float32 rounding of every activation), no
    # evaluation after the first improves on it.
    workdir = tmp_path / "early"
    summary = train.train_and_evaluate(
        tiny_cfg(
            "train.learning_rate=1e-30",
            "train.max_steps=100",
            "train.eval_every=10",
            "train.patience=2",
            "train.final_eval_samples=-1",
        ),
        workdir,
        data_root=loop_data,
        progress=False,
    )
    assert summary["stopped_early"] is True
    assert summary["steps"] == 30  # evals at 10 (best), 20 and 30 (no improvement: patience 2 reached)
    evals = [m for m in metrics(workdir) if m["kind"] == "eval"]
    assert [m["step"] for m in evals] == [10, 20, 30]
    assert [m["best"] for m in evals] == [True, False, False]
    assert summary["best_step"] == 10
    # final_eval_samples=-1: the summary reports the selection's own figures, on the bounded validation rows
    assert summary["val_samples_evaluated"] == 16 and summary["val_loss"] == evals[0]["val_loss"]


def test_max_minutes_ends_the_run_validated_and_checkpointed_at_the_first_step_past_it(
    loop_data, tmp_path, monkeypatch
):
    clock = iter(range(0, 6000, 60))  # one minute per reading: t0, then one reading after every step
    monkeypatch.setattr(train, "_clock", lambda: next(clock))
    workdir = tmp_path / "budget"
    summary = train.train_and_evaluate(
        tiny_cfg("train.max_steps=100", "train.eval_every=50", "train.max_minutes=2.5"),
        workdir,
        data_root=loop_data,
        progress=False,
    )
    assert summary["steps"] == 3 and summary["time_budget_reached"] is True and summary["stopped_early"] is False
    lines = metrics(workdir)
    assert [(m["kind"], m["step"]) for m in lines if m["kind"] in ("eval", "train")] == [("train", 3), ("eval", 3)]
    _, latest, _, latest_step = inference.load_checkpoint(workdir, "latest")
    _, best, _, best_step = inference.load_checkpoint(workdir, "best")
    assert latest_step == best_step == summary["best_step"] == 3
    assert_trees_equal(latest, best)
    # the machine the figures were measured on
    assert summary["cpu_model"] == cpu.this_cpu().model and summary["cpu_cores"] == len(os.sched_getaffinity(0))
    with pytest.raises(ConfigError, match="train.max_minutes"):
        tiny_cfg("train.max_minutes=-1")


def test_load_imports_neither_the_trainer_nor_optax(reference):
    code = (
        "import sys, deepmel_jax; m, p, c = deepmel_jax.load(sys.argv[1]); "
        "print(sorted(k for k in sys.modules if k == 'optax' or k.startswith(('optax.', 'deepmel_jax.training'))))"
    )
    out = subprocess.run([sys.executable, "-c", code, str(reference[0])], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]"


def test_final_evaluation_progress_passes_every_batch_through_and_counts_valid_rows():
    class Bar:  # tqdm's update returns True when it redrew: the batches must not become that
        n = 0

        def update(self, k):
            self.n += k
            return True

    batches = [{"i": 0}, {"i": 1}, {"i": 2}]
    bar = Bar()
    assert list(train.counted(iter(batches), 10, 4, bar)) == batches
    assert bar.n == 10  # 4 + 4 + 2 valid rows; the last batch's padding is not counted


def test_the_summary_s_validation_figures_recomputed_in_numpy_from_predict(reference, loop_data):
    """summary.json's val RMSE, val loss, mean predictor and label mean, from deepmel_jax.predict of the best
    parameters on load_batch of the validation pairs (final_eval_samples=0: all of them), in numpy."""
    from deepmel_jax.data import sampling
    from deepmel_jax.data.pipeline import ImageCache, load_batch
    from deepmel_jax.data.posegraph import PoseGraph

    workdir, summary, _ = reference
    cfg = tiny_cfg()
    graph = PoseGraph.from_dataset(loop_data)
    train_table, val_table = sampling.task_tables(graph, cfg)
    model, params, _ = deepmel_jax.load(workdir)  # the best step's parameters, which the summary describes
    images = load_batch(
        ImageCache(graph, cfg.data.image_width, cfg.data.image_height, 1 << 26), val_table, np.arange(len(val_table))
    )["images"]
    labels = sampling.labels(val_table).astype(np.float64)
    d = deepmel_jax.predict(model, params, images).astype(np.float64) - labels
    d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
    rmse = np.sqrt((d**2).mean(axis=0)) * [1, 1, 180 / np.pi]
    assert summary["val_samples_evaluated"] == len(val_table) == 24
    np.testing.assert_allclose([summary["val_rmse"][k] for k in ("x_m", "y_m", "theta_deg")], rmse, rtol=1e-4)
    w = np.asarray(cfg.train.loss_weights, np.float64)
    assert summary["val_loss"] == pytest.approx(np.mean(0.5 * (d**2) @ w), rel=1e-4)
    mean = sampling.labels(train_table).astype(np.float64).mean(axis=0)
    np.testing.assert_allclose(
        [summary["train_label_mean"][k] for k in ("x_m", "y_m", "theta_rad")], mean, rtol=1e-5, atol=1e-9
    )
    m = labels - mean
    m[:, 2] = (m[:, 2] + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(
        [summary["mean_predictor_val_rmse"][k] for k in ("x_m", "y_m", "theta_deg")],
        np.sqrt((m**2).mean(axis=0)) * [1, 1, 180 / np.pi],
        rtol=1e-4,
    )
