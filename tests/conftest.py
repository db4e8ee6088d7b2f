"""Shared fixtures: a small written dataset with known world poses, and the synthetic `tiny` preset."""

from __future__ import annotations

import atexit
import json
import os
import shutil
import tempfile
from pathlib import Path

# One persistent XLA compilation cache for this test session, set before JAX is imported: the many subprocess runs
# of the same tiny configs (CLI, faults, determinism, multi-process) then compile each program once. The cache key
# holds the XLA flags and the program, so a hit is the same executable (the same numerics); the folder goes at exit.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _xla_cache = tempfile.mkdtemp(prefix="deepmel-tests-xla-cache-")
    atexit.register(shutil.rmtree, _xla_cache, ignore_errors=True)
    os.environ.update(
        JAX_COMPILATION_CACHE_DIR=_xla_cache,
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
    )

# The suite's programs each run once or a few times, so XLA's compile time is most of its time, and LLVM's
# optimisation passes are most of that: the tests compile with them off. What the tests check (values within
# tolerances, bit-identity between runs of one build, subprocesses included, which inherit the flag) holds at
# either level; the last bits of a float can differ between levels, which no test compares. A user's XLA_FLAGS
# are kept as they are.
os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0")

import cv2  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from deepmel_jax import geometry  # noqa: E402
from deepmel_jax.config import Config  # noqa: E402
from deepmel_jax.data.posegraph import image_path, write_run  # noqa: E402
from deepmel_jax.nets import checkpoints
from deepmel_jax.nets.model import init_params, model_from_config  # noqa: E402


def leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def assert_trees_equal(a, b):
    """Two pytrees (parameters, states) with the same leaves, bit for bit."""
    la, lb = leaves(a), leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(x, y)


TIMING_KEYS = {"time_s", "samples_per_s"}  # the wall-clock fields of metrics.jsonl lines


def metrics(workdir):
    """A workdir's metrics.jsonl, one dict per line."""
    return [json.loads(line) for line in (Path(workdir) / "metrics.jsonl").read_text().splitlines()]


def metric_records(workdir) -> list[dict]:
    """metrics.jsonl without its wall-clock fields: what two runs of one config must share to the bit."""
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in metrics(workdir)]


def make_loop_world(n_teach=16, n_repeats=2, n_repeat_keyframes=14, seed=0):
    """World poses T_w_v of a closed teach loop and repeats near it, plus which teach vertex each localizes to."""
    rng = np.random.default_rng(seed)
    radius = 4.0
    W = {}
    for k in range(n_teach):
        a = 2 * np.pi * k / n_teach
        W[(0, k)] = geometry.xytheta_to_se3([radius * np.cos(a), radius * np.sin(a), a + np.pi / 2])
    loc = {}
    for r in range(1, n_repeats + 1):
        for k in range(n_repeat_keyframes):
            j = int((k * n_teach) // n_repeat_keyframes + r) % n_teach
            off = geometry.xytheta_to_se3([rng.uniform(-0.1, 0.1), rng.uniform(-0.2, 0.2), rng.uniform(-0.05, 0.05)])
            W[(r, k)] = W[(0, j)] @ off
            loc[(r, k)] = j
    return W, loc


def write_world(root, W, loc, n_teach, image_size=(128, 96), images=True, repeat_temporal=True, seed=0):
    """Write the UTIAS layout for world poses W (closed teach loop) with random-texture PNGs."""
    temporal = [geometry.invert(W[(0, (k + 1) % n_teach)]) @ W[(0, k)] for k in range(n_teach)]
    write_run(root, 0, temporal, closed_loop=True)
    runs = sorted({r for r, _ in W if r != 0})
    for r in runs:
        ks = sorted(k for rr, k in W if rr == r)
        spatial = [(loc[(r, k)], geometry.invert(W[(0, loc[(r, k)])]) @ W[(r, k)]) for k in ks]
        temp = [geometry.invert(W[(r, k + 1)]) @ W[(r, k)] for k in ks[:-1]] if repeat_temporal else None
        write_run(root, r, temp, spatial=spatial)
    if images:
        rng = np.random.default_rng(seed)
        w, h = image_size
        for v in W:
            for side in ("left", "right"):
                p = image_path(root, v, side)
                p.parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(p), rng.integers(0, 256, (h, w, 3), dtype=np.uint8))


@pytest.fixture
def loop_dataset(tmp_path):
    """(root, W, loc, n_teach): a closed teach loop of 16 keyframes, 2 repeats of 14, random 128x96 PNGs."""
    n_teach = 16
    W, loc = make_loop_world(n_teach=n_teach)
    root = tmp_path / "loop"
    write_world(root, W, loc, n_teach)
    return root, W, loc, n_teach


@pytest.fixture(scope="session")
def tiny_synth(tmp_path_factory):
    """The synthetic world's `tiny` preset, generated once per test session."""
    from deepmel_jax.data import synth

    out = tmp_path_factory.mktemp("synth") / "tiny"
    return synth.generate("tiny", out, seed=0, workers=1, progress=False)


def chromium() -> str | None:
    """The headless browser the report tests open report.html in (CI installs it; the one skip allowed)."""
    return next((p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None)


def random_workdir(path, task, seed, label_mean=None):
    """A workdir in the format deepmel_jax.load reads, holding randomly initialised tiny parameters."""
    cfg = Config()
    cfg.name, cfg.train.task = "eval-test", task
    cfg.model.conv_features, cfg.model.fc_features = [8, 8, 8, 8, 8], [16, 16]
    cfg.data.image_width, cfg.data.image_height = 128, 96
    cfg.sampling.loc_train_size, cfg.sampling.loc_val_size = 300, 50
    cfg.eval.batch_size, cfg.eval.follow_window = 8, 2
    cfg.pipeline.workers, cfg.pipeline.prefetch = 1, 1
    model = model_from_config(cfg.model)
    params = init_params(model, jax.random.key(seed), 96, 128)
    path.mkdir(parents=True)
    (path / "config.json").write_text(cfg.to_json())
    if label_mean is not None:
        (path / "summary.json").write_text(json.dumps({"train_label_mean": label_mean}))
    ck = checkpoints.Checkpoints(path)
    try:
        ck.save(ck.latest, 0, {"step": 0, "params": params}, {"config": cfg.to_dict()})
    finally:
        ck.close()
    return path, cfg
