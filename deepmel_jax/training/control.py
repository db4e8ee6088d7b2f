"""Run control, the same for every trainer (train.py's networks, refine.py's refinement): a workdir's lock, its config
pinned by its checkpoints, SIGINT/SIGTERM as a request to stop after a checkpoint, divergence, the summary, throughput.

Nothing here knows what is trained; the trainers ask these at the edges of their loops.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .. import atomic
from ..config import Config
from ..data import workdirs
from ..errors import ConfigError, DeepMELError

LOCK_FILE = "train.lock"


class WorkdirInUse(DeepMELError):
    """Another training process holds the workdir's lock."""


class Interrupted(DeepMELError):
    """SIGINT or SIGTERM stopped training after a checkpoint at the current step (`signum`, `step`)."""

    def __init__(self, message: str, signum: int, step: int):
        super().__init__(message)
        self.signum, self.step = signum, step

    @classmethod
    def at(cls, signum: int, step: int, checkpoints: Path) -> "Interrupted":
        """The stop after the checkpoint of `step` just saved in the folder `checkpoints`."""
        name = signal.Signals(signum).name
        return cls(f"interrupted by {name} at step {step}: checkpoint saved in {checkpoints}", signum, step)


class TrainingDiverged(DeepMELError):
    """A label, the loss or a norm became NaN or inf: the message names the step (and, where known, the batch's
    vertices); the last good checkpoint is kept."""


class Throughput:
    """Training samples/s over completed steps; compilation (before the first mark), validation and checkpoint
    time (inside `paused()`) are not training time."""

    def __init__(self, batch_size: int):
        self.batch_size, self.seconds, self.steps, self._mark = batch_size, 0.0, 0, None

    def mark(self, steps: int) -> None:
        """`steps` steps completed since the last mark (the caller blocked on their results)."""
        now = time.perf_counter()
        if self._mark is not None:
            self.seconds += now - self._mark
            self.steps += steps
        self._mark = now

    @contextlib.contextmanager
    def paused(self):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            if self._mark is not None:
                self._mark += time.perf_counter() - t0

    @property
    def samples_per_s(self) -> float | None:
        return self.batch_size * self.steps / self.seconds if self.seconds > 0 else None


@contextlib.contextmanager
def workdir_lock(workdir: Path, process_index: int = 0):
    """Hold workdir/train.lock (an exclusive fcntl.flock) for a run's life; a second run on the workdir is refused.

    The kernel drops the lock when the process dies, however it dies, so a killed run never leaves a stale one.
    """
    workdir.mkdir(parents=True, exist_ok=True)
    path = workdir / (LOCK_FILE if process_index == 0 else f"train-{process_index}.lock")
    f = open(path, "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "another process"
        f.close()
        raise WorkdirInUse(
            f"{workdir}: a training run is already using it ({holder}, holding {path}); wait for it "
            "to finish or stop it, or pick another --workdir"
        ) from None
    try:
        f.truncate(0)
        f.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
        f.flush()
        yield
    finally:
        f.close()  # releases the lock; the file stays (removing it would race a run that just opened it)


@dataclass
class StopRequest:
    """Set by SIGINT/SIGTERM while stop_signals() is active; the loop reads it after every step."""

    signum: int | None = None


@contextlib.contextmanager
def stop_signals():
    """SIGINT and SIGTERM ask the loop to stop after a checkpoint at the current step; a second one stops at once.

    Outside the main thread (where Python cannot set handlers) it changes nothing.
    """
    stop = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum, frame):
        if stop.signum is not None:  # asked twice: the signal's own default action, now
            signal.signal(signum, signal.SIG_DFL)
            signal.raise_signal(signum)
        stop.signum = signum

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def check_resumable(workdir: Path, cfg: Config, compared: Callable[[str], bool]) -> None:
    """A workdir with a checkpoint resumes only under the config it was trained with: a ConfigError naming the first
    keys (`compared(key)`: those that change what is computed) where its config.json and cfg differ. A workdir
    without a checkpoint pins nothing (a run that failed before training)."""
    cfg_path = workdir / workdirs.CONFIG_FILE
    latest_dir = workdir / "checkpoints" / "latest"
    if not (cfg_path.exists() and latest_dir.is_dir() and any(p.name.isdigit() for p in latest_dir.iterdir())):
        return
    try:
        saved = json.loads(cfg_path.read_text())
    except ValueError as e:
        raise ConfigError(
            f"{cfg_path}: not valid JSON ({e}); the checkpoints' meta holds the same config: "
            "restore the file, or delete it to resume under this run's config"
        ) from None
    # A key the saved config lacks (added to the schema since) was trained at its default value.
    a = {**_flatten(Config().to_dict()), **_flatten(saved)}
    b = _flatten(cfg.to_dict())
    diffs = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k) and compared(k))
    if diffs:
        shown = ", ".join(f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in diffs[:3])
        raise ConfigError(
            f"{workdir}: was trained with a different config ({shown}{', ...' if len(diffs) > 3 else ''}); "
            "rerun with the same config to resume, or pick a new --workdir"
        )


def write_summary(workdir: Path, summary: dict, text: str, draw: Callable[[Path], None] | None = None) -> None:
    """summary.json (atomically), then loss_curve.png by `draw(path)` where given (a plotting failure never loses a
    finished run: a warning), then `text` on stdout."""
    atomic.write_text(workdir / workdirs.SUMMARY_FILE, json.dumps(summary, indent=2) + "\n")
    if draw is not None:
        try:
            draw(workdir / "loss_curve.png")
        except Exception as e:  # noqa: BLE001
            print(f"[train] warning: loss curve not written ({e})", file=sys.stderr)
    print(text, flush=True)
