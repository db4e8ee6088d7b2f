"""Helpers for the training-fault tests, for both trainers (NETWORK: a tiny 12-step run on the loop dataset; REFINE:
the refinement's, 12 steps on the tiny synthetic world): the CLI in a subprocess (optionally through a driver that
injects one fault), and the comparison of a faulted run with an uninterrupted one.

Every subprocess shares the session's persistent XLA compilation cache (tests/conftest.py), so only the first run
of a session compiles.
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import jax.numpy as jnp

from deepmel_jax.data import workdirs
from deepmel_jax.nets import inference
from deepmel_jax.nets.refine.geometry import Camera
from deepmel_jax.nets.refine.model import Refiner
from deepmel_jax.nets.refine.runtime import settings_from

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
# The refinement's: the same 12 steps, checkpoints and log lines, at 64x48 with the narrowest U-Net, 2 pairs a batch
# and a 6-pair validation (the tiny world has the calibration the refinement needs).
REFINE_OVERRIDES = [
    "data.image_width=64",
    "data.image_height=48",
    "refine.widths=[4,4,4]",
    "refine.out_features=[4,4]",
    "refine.iterations=[2,2]",
    "refine.grid_rows=6",
    "refine.grid_cols=6",
    "refine.num_disparities=16",
    "refine.val_pairs=6",
    "train.refine.batch_size=2",
    "train.refine.max_steps=12",
    "train.refine.checkpoint_every=3",
    "train.refine.log_every=3",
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
from deepmel_jax.training import refine

fault, at = os.environ.get("FAULT", ""), int(os.environ.get("FAULT_STEP", "-1"))
real_batch = pipeline.Pipeline._train_batch  # what the prefetching train_batches calls
real_refine_batch = refine.train_batch  # the refinement's

def faulted(batch, step):
    if step == at and fault in ("SIGTERM", "SIGINT"):
        os.kill(os.getpid(), getattr(signal, fault))
    if step == at and fault in ("nan_label", "huge_label"):
        batch["labels"] = batch["labels"].copy()
        batch["labels"][min(2, len(batch["labels"]) - 1), 1] = np.nan if fault == "nan_label" else 1e38
    return batch

def train_batch(self, table, step):
    batch, bad = real_batch(self, table, step)
    return faulted(batch, step), bad

pipeline.Pipeline._train_batch = train_batch
refine.train_batch = lambda data, table, cfg, step: faulted(real_refine_batch(data, table, cfg, step), step)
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


@dataclass(frozen=True)
class Trainer:
    """One trainer under test: the CLI arguments of its tiny run, and what two runs of it must share to the bit."""

    name: str
    overrides: tuple[str, ...]
    task: tuple[str, ...]  # the CLI's --task, if any
    figures: tuple[str, ...]  # summary.json keys

    def args(self, workdir, data, *sets) -> list[str]:
        head = ["--config", "tiny", *self.task, "--data", str(data), "--workdir", str(workdir), "--no-progress"]
        return head + [a for s in [*self.overrides, *sets] for a in ("--set", s)]

    def final_params(self, workdir: Path):
        if self.name == "network":
            return inference.load(workdir, which="latest")[1]
        cfg = workdirs.read_config(workdir)  # the refinement's one reader, for a Refiner of its settings and size
        hw = (cfg.data.image_height, cfg.data.image_width)
        return inference.load_refinement(
            workdir, Refiner(Camera(1.0, 0.0, 0.0, jnp.eye(4)), settings_from(cfg.refine), hw)
        )


NETWORK = Trainer("network", tuple(OVERRIDES), (), ("steps", "best_step", "val_rmse", "skill"))
REFINE = Trainer(
    "refine",
    tuple(REFINE_OVERRIDES),
    ("--task", "refine"),
    ("steps", "val_success", "val_median_px", "val_rmse_x_m", "val_rmse_y_m", "val_rmse_theta_deg"),
)


def train_args(workdir, data, *sets) -> list[str]:
    return NETWORK.args(workdir, data, *sets)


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


def final_params(workdir: Path, trainer: Trainer = NETWORK):
    return trainer.final_params(workdir)


def assert_same_run(workdir: Path, reference: Path, trainer: Trainer = NETWORK) -> None:
    """Bitwise the same final parameters, the same metrics lines and the same summary figures as `reference`."""
    assert_trees_equal(final_params(workdir, trainer), final_params(reference, trainer))
    assert metric_records(workdir) == metric_records(reference)
    s, r = (json.loads((Path(w) / "summary.json").read_text()) for w in (workdir, reference))
    assert [s[k] for k in trainer.figures] == [r[k] for k in trainer.figures]


def start_paused_in_save(args: list[str], step: int, mark: Path) -> subprocess.Popen:
    """A run that pauses inside its save of latest `step` (after orbax wrote it, before it renamed it into place),
    returned once it is there."""
    proc = start(args, "pause_in_save", FAULT_STEP=step, FAULT_MARK=mark)
    assert wait_for(mark.exists, proc, what=f"the save of step {step}"), proc.communicate()[1][-2000:]
    return proc


def kill_at_random(args: list[str], workdir: Path, rng) -> None:
    """A run SIGKILLed at a random moment (from `rng`) once it has trained past the step it resumed from."""
    before = max(steps_on_disk(workdir), default=0)
    proc = start(args)
    trained = wait_for(lambda: trained_past(workdir, before), proc, what="training to go on")
    time.sleep(rng.uniform(0.0, 0.6))
    proc.send_signal(signal.SIGKILL)  # the lock dies with it: the next run starts
    proc.wait()
    assert trained or proc.returncode == 0, proc.communicate()[1][-2000:]


def truncate_meta(workdir: Path, step: int) -> None:
    """The user's case: a truncated file in a checkpoint (its JSON meta cut short)."""
    meta = Path(workdir) / "checkpoints" / "latest" / str(step) / "meta" / "metadata"
    meta.write_bytes(meta.read_bytes()[:40])


def error_line(err: str) -> str:
    """The one line a failed CLI run printed, checked to be the only one."""
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1, err[-3000:]
    return lines[0]


def stopped_by_sigterm(args: list[str], workdir: Path) -> list[str]:
    """Run the trainer with `args`, SIGTERM while batch 7 is made: step 8 runs, is saved (no scheduled checkpoint:
    the signal's own) and the run exits 143 with one line naming the command that resumes; returns that command."""
    rc, _, err = finish(start(args, "SIGTERM", FAULT_STEP=7))
    line = error_line(err)
    assert rc == 128 + signal.SIGTERM, err[-2000:]
    assert "interrupted by SIGTERM at step 8" in line
    assert steps_on_disk(workdir) == [6, 8]
    command = shlex.split(line.split("resume with: ", 1)[1])
    assert command == ["python", "-m", "deepmel_jax.train", *args]
    return command
