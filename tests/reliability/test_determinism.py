"""Two training runs with the same seed are bit-identical on CPU: every metrics.jsonl value except the timing
fields, and every array of every checkpoint (parameters, optimizer state, step, PRNG key).

The runs are fresh processes (as a user reruns a config) calling train.train_and_evaluate(cfg, workdir), and
they differ in what must not matter: decode threads (pipeline.workers 1 vs 2) and prefetch depth (0 vs 4).

What does change the last bits of the losses (measured on the tiny config, 4 steps): XLA_FLAGS (the CLI sets
xla.FAST_CPU_FLAGS, oneDNN kernels; a library call keeps XLA's defaults, so `python -m deepmel_jax.train` and
train_and_evaluate from Python differ from step 2), and the number of CPU cores the process may use (taskset -c 0
differs from step 1, with or without XNNPACK). --xla_cpu_multi_thread_eigen=false changes nothing. So a run is
bit-reproducible with the same flags, software, CPU and core count; both runs here share this process's.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np

from conftest import metric_records

RUN = """
import json, sys
from deepmel_jax.training import train
from deepmel_jax.config import load_config
train.train_and_evaluate(load_config("tiny", json.loads(sys.argv[2])), sys.argv[1])
"""
COMMON = [
    "train.max_steps=4",
    "train.eval_every=2",
    "train.checkpoint_every=2",
    "train.log_every=1",
    "sampling.loc_train_size=64",
    "sampling.loc_val_size=16",
    "train.seed=7",
]
WAIT_S = 900  # two compilations and a few steps take well under a minute on 2 idle cores


def checkpoint_arrays(workdir: Path) -> dict[str, np.ndarray]:
    import orbax.checkpoint as ocp

    out = {}
    for d in sorted((workdir / "checkpoints").glob("*/*/state")):
        tree = ocp.PyTreeCheckpointer().restore(d.resolve())
        for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
            out[f"{d.relative_to(workdir)}{jax.tree_util.keystr(path)}"] = np.asarray(leaf)
    return out


def test_same_seed_gives_bit_identical_metrics_and_parameters(tiny_synth, tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    variants = [["pipeline.workers=1", "pipeline.prefetch=0"], ["pipeline.workers=2", "pipeline.prefetch=4"]]
    workdirs = [tmp_path / f"run{i}" for i in range(2)]
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", RUN, str(w), json.dumps([f"data.path={tiny_synth}"] + COMMON + v)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for w, v in zip(workdirs, variants)
    ]
    for p in procs:  # both at once: the two compilations share the cores
        out, err = p.communicate(timeout=WAIT_S)
        assert p.returncode == 0, err[-3000:]
    m0, m1 = (metric_records(w) for w in workdirs)
    assert [r["kind"] for r in m0].count("eval") == 2 and len(m0) == 6
    assert m0 == m1
    a0, a1 = (checkpoint_arrays(w) for w in workdirs)
    assert len(a0) > 20 and sorted(a0) == sorted(a1)
    for k in a0:
        assert a0[k].dtype == a1[k].dtype and a0[k].tobytes() == a1[k].tobytes(), k
