"""Run control: a workdir's lock, SIGINT/SIGTERM as a request to stop after a checkpoint, training throughput.

Nothing here knows what is trained; train.py asks these at the edges of its loop.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import signal
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from ..errors import DeepMELError

LOCK_FILE = "train.lock"


class WorkdirInUse(DeepMELError):
    """Another training process holds the workdir's lock."""


class Interrupted(DeepMELError):
    """SIGINT or SIGTERM stopped training after a checkpoint at the current step (`signum`, `step`)."""

    def __init__(self, message: str, signum: int, step: int):
        super().__init__(message)
        self.signum, self.step = signum, step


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
