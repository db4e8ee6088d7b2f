"""The deployment path for real: a tiny trained workdir exported to ONNX (deploy.export) and run by ONNX Runtime and
OpenVINO matches deepmel_jax.predict (f32 to float tolerance, OpenVINO bf16 within a stated bound); a missing
optional package gives the one-line `[deploy]` hint."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from deepmel_jax import load, predict
from deepmel_jax.config import load_config
from deepmel_jax.data.posegraph import dataset_fingerprint
from deepmel_jax.deploy import export
from deepmel_jax.deploy import runtime as deploy
from deepmel_jax.errors import DeepMELError
from deepmel_jax.training.train import train_and_evaluate

# OpenVINO's bf16 rounds activations and weights to 8 mantissa bits (~0.4 % each) through 8 layers; measured
# largest differences are ~1 % of the largest output (tiny net here, 0.7 % for the paper's net at 512x384).
BF16_BOUND_FRACTION = 0.03


def _needs_deploy_extra():
    for module in ("onnx", "onnxruntime", "openvino"):
        pytest.importorskip(
            module,
            reason=f"{module} missing: the [deploy] extra is not installed (DEEPMEL_EXTRAS=test,deploy bin/setup)",
        )


@pytest.fixture(scope="module")
def exported(tiny_synth, tmp_path_factory):
    """(workdir, export dir): the tiny preset trained for 2 steps and exported at batch 4 (so 11 rows pad)."""
    _needs_deploy_extra()
    workdir = tmp_path_factory.mktemp("deploy") / "run"
    cfg = load_config(
        "tiny", ["train.max_steps=2", "train.eval_every=2", "train.checkpoint_every=2", "train.max_eval_samples=16"]
    )
    train_and_evaluate(cfg, workdir, data_root=tiny_synth, progress=False)
    out = export.export(workdir, workdir.parent / "onnx", batch=4)
    return workdir, out


@pytest.fixture(scope="module")
def reference(exported):
    """(images uint8 [11, 96, 128, 12], deepmel_jax.predict's outputs on them)."""
    model, params, cfg = load(exported[0])
    images = np.random.default_rng(0).integers(
        0, 256, (11, cfg.data.image_height, cfg.data.image_width, 12), dtype=np.uint8
    )
    return images, predict(model, params, images)


@pytest.mark.parametrize("runtime", deploy.RUNTIMES)
def test_f32_runtimes_match_jax_predict(exported, reference, runtime):
    images, ref = reference
    localizer = deploy.Localizer.open(exported[1], runtime=runtime, precision="f32")
    out = localizer(images)  # a plain predict(images) callable
    assert out.dtype == np.float32 and out.shape == (11, 3)
    assert np.abs(ref).max() > 1e-3  # a network that outputs zeros would match anything
    np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(localizer.predict(images[:3]), ref[:3], rtol=1e-4, atol=1e-5)


def test_evaluate_through_the_runtime_matches_the_jax_table(exported, tiny_synth, tmp_path):
    """evaluate --runtime onnxruntime: the RMSE table of the export equals the JAX network's to float rounding."""
    from deepmel_jax.evaluation import evaluate

    from conftest import random_workdir

    workdir, onnx_dir = exported
    vo, _ = random_workdir(tmp_path / "vo", "vo", 1)
    export.export(vo, vo / evaluate.EXPORT_DIR, batch=4)
    (workdir / evaluate.EXPORT_DIR).symlink_to(onnx_dir, target_is_directory=True)
    kw = dict(data_root=tiny_synth, runs=[0, 3], progress=False)
    jax_res = evaluate.evaluate(vo, workdir, out=tmp_path / "jax", **kw)
    ort_res = evaluate.evaluate(vo, workdir, out=tmp_path / "ort", runtime="onnxruntime", **kw)
    assert ort_res["network_runtime"] == {"runtime": "onnxruntime", "precision": "f32"}
    for a, b in zip(jax_res["cells"], ort_res["cells"]):
        assert a["n"] == b["n"] > 0
        np.testing.assert_allclose([b["rmse"][k] for k in a["rmse"]], [a["rmse"][k] for k in a["rmse"]], rtol=1e-4)
    unexported, _ = random_workdir(tmp_path / "loc", "loc", 2)
    with pytest.raises(DeepMELError, match="python -m deepmel_jax.export"):
        evaluate.evaluate(vo, unexported, out=tmp_path / "x", runtime="openvino", **kw)


def test_openvino_bf16_within_bound(exported, reference):
    images, ref = reference
    out = deploy.Localizer.open(exported[1], runtime="openvino", precision="bf16").predict(images)
    err = np.abs(out - ref).max()
    assert err <= BF16_BOUND_FRACTION * np.abs(ref).max(), (err, np.abs(ref).max())


def test_export_json_describes_the_graph(exported):
    workdir, out = exported
    meta = json.loads((out / deploy.META_FILE).read_text())
    assert meta["input"]["shape"] == [4, 96, 128, 12] and meta["input"]["dtype"] == "uint8"
    assert meta["input"]["channels"][:3] == ["source_left_R", "source_left_G", "source_left_B"]
    assert meta["output"]["fields"] == ["x_m", "y_m", "theta_rad"]
    assert meta["checkpoint_step"] == 2
    assert meta["config"] == json.loads((workdir / "config.json").read_text())
    summary = json.loads((workdir / "summary.json").read_text())
    assert meta["data_fingerprint"] == summary["data_fingerprint"] == dataset_fingerprint(summary["data"])


def test_wrong_input_is_one_line_error(exported):
    localizer = deploy.Localizer.open(exported[1], runtime="onnxruntime")
    with pytest.raises(DeepMELError, match=r"expected images \[B, 96, 128, 12\]"):
        localizer(np.zeros((2, 64, 64, 12), np.uint8))
    with pytest.raises(DeepMELError, match="uint8"):
        localizer(np.zeros((2, 96, 128, 12), np.float32))
    with pytest.raises(DeepMELError, match="bf16"):
        deploy.Localizer.open(exported[1], runtime="onnxruntime", precision="bf16")


@pytest.mark.parametrize(
    "module, call, extra",
    [
        ("openvino", lambda d: deploy.Localizer.open(d, runtime="openvino"), "deploy"),
        ("onnxruntime", lambda d: deploy.Localizer.open(d, runtime="onnxruntime"), "deploy"),
        ("onnx", lambda d: export.export(d, d / "out"), "deploy"),
    ],
)
def test_missing_optional_package_gives_the_extra_hint(tmp_path, monkeypatch, module, call, extra):
    (tmp_path / deploy.META_FILE).write_text(json.dumps({"input": {"shape": [1, 96, 128, 12]}}))
    (tmp_path / deploy.MODEL_FILE).write_bytes(b"")
    monkeypatch.setitem(sys.modules, module, None)  # makes `import module` raise ImportError
    with pytest.raises(DeepMELError) as e:
        call(tmp_path)
    msg = str(e.value)
    assert "\n" not in msg and module in msg and f"pip install 'deepmel-jax[{extra}]'" in msg


def test_not_an_export_folder_names_the_command(tmp_path):
    with pytest.raises(DeepMELError, match="python -m deepmel_jax.export"):
        deploy.Localizer.open(tmp_path)
