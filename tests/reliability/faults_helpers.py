"""Helpers for the training-fault tests: a tiny 12-step run on the loop dataset, the CLI in a subprocess (optionally
through a driver that injects one fault), and the comparison of a faulted run with an uninterrupted one.

Every subprocess shares the session's persistent XLA compilation cache (tests/conftest.py), so only the first run
of a session compiles.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from deepmel_jax.nets import inference

from conftest import assert_trees_equal, make_loop_world, metric_records, write_world

REPO = Path(__file__).resolve().parents[2]
# 12 steps of batch 8, a checkpoint every 3, validation every 6, a log line every 3 (the loop dataset has no
# dataset.json: its splits come from the config).
OVERRIDES = [
    "data.train_runs=[1]",
    "data.val_runs=[2]",
    "train.max_steps=12",
    "train.eval_every=6",
    "train.checkpoint_every=3",
    "train.log_every=3",
    "sampling.loc_train_size=96",
    "sampling.loc_val_size=24",
    "train.max_eval_samples=16",
    "train.final_eval_samples=0",
]
# Runs the training CLI with one fault injected from outside the library (FAULT, FAULT_STEP): a signal sent to
# itself while batch FAULT_STEP is made, a non-finite or huge label in that batch, a save of latest step FAULT_STEP
# that pauses just before orbax renames it into place (FAULT_MARK is written then), or one that finds the disk full.
DRIVER = r"""
import asyncio, errno, os, signal, sys, time
from pathlib import Path
from deepmel_jax import xla
xla.configure_cpu_flags()
import numpy as np
from orbax.checkpoint._src.handlers import json_checkpoint_handler as jch
from orbax.checkpoint._src.path import atomicity
from deepmel_jax import train
from deepmel_jax.data import pipeline

fault, at = os.environ.get("FAULT", ""), int(os.environ.get("FAULT_STEP", "-1"))
real_batch = pipeline.Pipeline._train_batch  # what the prefetching train_batches calls

def train_batch(self, table, step):
    batch, bad = real_batch(self, table, step)
    if step == at and fault in ("SIGTERM", "SIGINT"):
        os.kill(os.getpid(), getattr(signal, fault))
    if step == at and fault in ("nan_label", "huge_label"):
        batch["labels"] = batch["labels"].copy()
        batch["labels"][2, 1] = np.nan if fault == "nan_label" else 1e38
    return batch, bad

pipeline.Pipeline._train_batch = train_batch
real_finalize = atomicity.AtomicRenameTemporaryPath.finalize

async def finalize(self):
    final = self._final_path
    if fault == "pause_in_save" and final.name == str(at) and final.parent.name == "latest":
        Path(os.environ["FAULT_MARK"]).write_text(str(self.get()))
        time.sleep(300)
    return await real_finalize(self)

atomicity.AtomicRenameTemporaryPath.finalize = finalize
real_save_fn = jch.JsonCheckpointHandler._save_fn

async def save_fn(self, x, directory):
    if fault == "disk_full" and f"/latest/{at}." in str(directory):
        raise OSError(errno.ENOSPC, "No space left on device", str(directory))
    return await real_save_fn(self, x, directory)

jch.JsonCheckpointHandler._save_fn = save_fn
sys.exit(train.main(sys.argv[1:]))
"""


def make_loop_data(root: Path) -> Path:
    W, loc = make_loop_world(n_teach=16, n_repeats=2, n_repeat_keyframes=14)
    write_world(root, W, loc, 16)
    return root


def train_args(workdir, data, *sets) -> list[str]:
    return ["--config", "tiny", "--data", str(data), "--workdir", str(workdir), "--no-progress"] + [
        a for s in OVERRIDES + list(sets) for a in ("--set", s)
    ]


def env_for(**extra) -> dict:
    """This process's environment, with its XLA flags (so numerics match across runs) and the session's compilation
    cache (tests/conftest.py)."""
    env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", ""))
    env.update({k: str(v) for k, v in extra.items()})
    return env


def start(args: list[str], fault: str | None = None, **fault_env) -> subprocess.Popen:
    """`python -m deepmel_jax.train ARGS`, or the fault driver with the same ARGS when `fault` is given."""
    head = [sys.executable, "-c", DRIVER] if fault else [sys.executable, "-m", "deepmel_jax.train"]
    env = env_for(**({"FAULT": fault, **fault_env} if fault else {}))
    return subprocess.Popen(head + args, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(proc: subprocess.Popen, timeout: float = 300) -> tuple[int, str, str]:
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


def steps_on_disk(workdir: Path, which: str = "latest") -> list[int]:
    d = Path(workdir) / "checkpoints" / which
    return sorted(int(p.name) for p in d.iterdir() if p.name.isdigit()) if d.is_dir() else []


def wait_for(condition, proc: subprocess.Popen, timeout: float = 240, what: str = "") -> bool:
    """Poll `condition()` until it holds; False when the process ended first."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        if condition():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.02)
    proc.kill()
    raise AssertionError(f"timed out waiting for {what}")


def trained_past(workdir: Path, step: int) -> bool:
    """Whether metrics.jsonl has a line past `step` (read while a run appends to it)."""
    try:
        return any(
            json.loads(line).get("step", 0) > step
            for line in (Path(workdir) / "metrics.jsonl").read_text().splitlines()
        )
    except (OSError, ValueError):
        return False


def final_params(workdir: Path):
    return inference.load(workdir, which="latest")[1]


def assert_same_run(workdir: Path, reference: Path) -> None:
    """Bitwise the same final parameters, the same metrics lines and the same summary figures as `reference`."""
    assert_trees_equal(final_params(workdir), final_params(reference))
    assert metric_records(workdir) == metric_records(reference)
    s, r = (json.loads((Path(w) / "summary.json").read_text()) for w in (workdir, reference))
    assert (s["steps"], s["best_step"], s["val_rmse"], s["skill"]) == (
        r["steps"],
        r["best_step"],
        r["val_rmse"],
        r["skill"],
    )
