"""A workdir's orbax checkpoints: `latest` (to resume) and `best` (lowest validation loss), two step folders each.

Reads and writes train-state pytrees and their JSON meta; knows nothing of optimizers or training loops, so that
loading a trained network (inference.load) needs only this module. A step that does not read back whole (truncated,
corrupted, missing files) is skipped with a CheckpointWarning for the one before it; nothing here trains.
"""

from __future__ import annotations

import contextlib
import gc
import hashlib
import logging
import shutil
import sys
import warnings
from pathlib import Path
from typing import Callable, TypeVar

import jax
import numpy as np
import orbax.checkpoint as ocp

from ..errors import DeepMELError

T = TypeVar("T")
KEEP = 2  # steps kept per manager: the newest and one to fall back on when the newest does not read back
DIGESTS = "sha256"  # meta key: per top-level subtree, a digest of the saved arrays (bit flips restore silently)

# What orbax, tensorstore and json raise on a truncated, corrupted or half-deleted step folder (found by breaking
# each file of a saved step in turn: JSONDecodeError/UnicodeDecodeError and tensorstore's DATA_LOSS, OUT_OF_RANGE
# and NOT_FOUND are ValueErrors, a missing file a FileNotFoundError).
UNREADABLE = (ValueError, OSError, KeyError, TypeError)


class CheckpointError(DeepMELError):
    """A checkpoint could not be written, or none that reads back is left: names the folder, the step and the fix."""


class CheckpointWarning(UserWarning):
    """A checkpoint step was skipped because it does not read back whole; the message names it and what was used."""


def tree_digests(tree: dict) -> dict[str, str]:
    """{top-level key: sha256 over its leaves' shapes and bytes} of a state tree (host copies of the arrays)."""
    out = {}
    for key, sub in tree.items():
        h = hashlib.sha256()
        for leaf in jax.tree_util.tree_leaves(jax.device_get(sub)):
            a = np.ascontiguousarray(leaf)
            h.update(repr(a.shape).encode())
            h.update(a.tobytes())
        out[key] = h.hexdigest()
    return out


def _check_digests(meta: dict, tree: dict, where: str) -> None:
    saved = meta.get(DIGESTS) if isinstance(meta, dict) else None
    if not saved:  # written before digests were recorded, or by another writer: usable, but nothing vouches for it
        warnings.warn(
            f"checkpoint {where} records no array digests, so its arrays are used unchecked (a flipped bit "
            f"would go unnoticed); saving it again records them",
            CheckpointWarning,
            stacklevel=4,
        )
        return
    for key, digest in tree_digests(tree).items():
        if key in saved and saved[key] != digest:
            raise ValueError(f"{where}: the {key!r} arrays read back differ from those saved (checksum mismatch)")


@contextlib.contextmanager
def _orbax_quiet():
    """Orbax logs each failed read or write as an ERROR with a traceback (and asyncio the futures it left failed);
    ours is the one-line message instead."""
    logs = [logging.getLogger(name) for name in ("absl", "asyncio")]
    levels = [log.level for log in logs]
    for log in logs:
        log.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        for log, level in zip(logs, levels):
            log.setLevel(level)


def _silence_orbax_for_good() -> None:
    """After a failed save the process is about to end with our message, but orbax's other writer threads are still
    running: their own failures (ERROR logs with tracebacks, tensorstore's callbacks into a closed event loop,
    reported as unraisable, and, at exit, a RuntimeWarning for each write coroutine the failure left unawaited)
    would bury it. Silence those three, and only those, for the rest of the process."""
    logging.getLogger("absl").setLevel(logging.CRITICAL)
    warnings.filterwarnings("ignore", message=r"coroutine '.*' was never awaited", category=RuntimeWarning)
    previous = sys.unraisablehook
    if getattr(previous, "drops_closed_loop_reports", False):
        return

    def hook(unraisable):
        if not (isinstance(unraisable.exc_value, RuntimeError) and str(unraisable.exc_value) == "Event loop is closed"):
            previous(unraisable)

    hook.drops_closed_loop_reports = True
    sys.unraisablehook = hook


def _reason(e: BaseException) -> str:
    """A short cause for a message: 'No space left on device' rather than tensorstore's paragraph."""
    text = getattr(e, "strerror", None) or str(e)
    for known in ("No space left on device", "Disk quota exceeded", "Read-only file system", "Permission denied"):
        if known in text:
            return known
    text = " ".join(text.split())
    return f"{type(e).__name__}: {text[:200]}{'...' if len(text) > 200 else ''}"


class Checkpoints:
    """Two orbax CheckpointManagers under workdir/checkpoints: `latest` (resume) and `best` (lowest val loss).

    Each holds the train state pytree (step, params, opt state, rng) and a JSON `meta` (early-stopping state, config,
    the arrays' digests). Saves are synchronous and atomic (orbax finalises a step directory by rename), so a SIGKILL
    leaves the last good one; the step before it is kept too, for a newest one damaged later. `read_only` (loading
    a network) never creates, cleans or moves anything, so it is safe beside a training run.
    """

    def __init__(self, workdir: Path | str, read_only: bool = False):
        self.root = (Path(workdir) / "checkpoints").resolve()
        self.read_only = read_only
        # A training run holds the workdir's lock, so orbax tmp folders it finds are a killed save's: clean them.
        opts = dict(
            max_to_keep=None if read_only else KEEP,
            save_interval_steps=0 if read_only else 1,
            enable_async_checkpointing=False,
            read_only=read_only,
            create=not read_only,
            cleanup_tmp_directories=not read_only,
        )
        with _orbax_quiet():  # read-only managers warn that they are read-only
            self.latest = ocp.CheckpointManager(self.root / "latest", options=ocp.CheckpointManagerOptions(**opts))
            self.best = ocp.CheckpointManager(self.root / "best", options=ocp.CheckpointManagerOptions(**opts))

    def save(self, manager, step: int, state_tree, meta: dict) -> None:
        """Write `step`; a failed write (a full disk) is a CheckpointError and leaves the previous steps intact."""
        if step in manager.all_steps():
            return  # a rerun after a kill recomputes the same step; what is on disk is already it
        meta = {**meta, DIGESTS: tree_digests(state_tree)}
        try:
            with _orbax_quiet():
                manager.save(
                    step, args=ocp.args.Composite(state=ocp.args.StandardSave(state_tree), meta=ocp.args.JsonSave(meta))
                )
                manager.wait_until_finished()
        except (OSError, ValueError) as e:
            _silence_orbax_for_good()
            # The half-written step stays under orbax's tmp name (its writers may still run); the next run's
            # manager removes it before anything else.
            manager.reload()
            kept = manager.latest_step()
            raise CheckpointError(
                f"{manager.directory}: could not save step {step} ({_reason(e)}); "
                f"{f'step {kept} is intact and a rerun resumes from it' if kept is not None else 'no earlier step'}: "
                f"free space (or fix the folder) and rerun the same command"
            ) from None

    def newest_readable(self, manager, read: Callable[[int], T], set_aside: bool = False) -> tuple[int, T] | None:
        """(step, read(step)) for the newest step of `manager` that reads back whole, or None when it has none.

        Steps that do not read are skipped with a CheckpointWarning; with `set_aside`, once an older step has read,
        they are moved to checkpoints/unreadable/ (the resumed run saves those steps again). A CheckpointError when
        steps exist but none reads (then nothing is moved).
        """
        skipped = []
        for step in sorted(manager.all_steps(), reverse=True):
            where = Path(manager.directory) / str(step)
            try:
                with _orbax_quiet():
                    out = read(step)
            except UNREADABLE as e:
                with _orbax_quiet():
                    gc.collect()  # the failed read's futures report themselves when collected: now, quietly
                skipped.append(step)
                warnings.warn(
                    f"checkpoint {where} does not read back ({_reason(e)}); skipped it", CheckpointWarning, stacklevel=3
                )
                continue
            if skipped:
                moved = ""
                if set_aside and not self.read_only:
                    for s in skipped:
                        dest = self.root / "unreadable" / f"{where.parent.name}-{s}"
                        shutil.rmtree(dest, ignore_errors=True)
                        dest.parent.mkdir(parents=True, exist_ok=True)
                        shutil.move(str(where.parent / str(s)), dest)
                    manager.reload()
                    moved = f" (moved to {self.root / 'unreadable'})"
                warnings.warn(
                    f"using checkpoint {where} instead of the unreadable step(s) {skipped}{moved}",
                    CheckpointWarning,
                    stacklevel=3,
                )
            return step, out
        if skipped:
            raise CheckpointError(
                f"{manager.directory}: no checkpoint reads back (step(s) {skipped} are truncated or "
                f"corrupted); restore the folder from a backup or train again in a new workdir"
            )
        return None

    def restore(self, manager, target_tree=None, set_aside: bool = False):
        """(state tree, meta) of the newest step that reads back whole; None when the manager has none."""
        state_args = ocp.args.StandardRestore(target_tree) if target_tree is not None else ocp.args.StandardRestore()

        def read(s: int):
            out = manager.restore(s, args=ocp.args.Composite(state=state_args, meta=ocp.args.JsonRestore()))
            _check_digests(out["meta"], out["state"], f"{manager.directory}/{s}")
            return out["state"], out["meta"]

        found = self.newest_readable(manager, read, set_aside)
        return None if found is None else found[1]

    def restore_params(self, manager, params_shape):
        """(step, params) of the newest step that reads back whole, only the `params` subtree (no optimizer state
        read), on the first local device; None when the manager has no step."""
        abstract = {"params": jax.tree_util.tree_map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype), params_shape)}
        device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        restore_args = jax.tree_util.tree_map(lambda _: ocp.ArrayRestoreArgs(sharding=device), abstract)

        def read(s: int):
            out = manager.restore(
                s,
                args=ocp.args.Composite(
                    state=ocp.args.PyTreeRestore(item=abstract, restore_args=restore_args, partial_restore=True),
                    meta=ocp.args.JsonRestore(),
                ),
            )
            _check_digests(out["meta"], out["state"], f"{manager.directory}/{s}")
            return out["state"]["params"]

        return self.newest_readable(manager, read)

    def discard_after(self, manager, step: int) -> None:
        """Delete the steps newer than `step` (a resumed run recomputes them; a save would skip an existing one)."""
        for s in manager.all_steps():
            if s > step:
                manager.delete(s)

    def close(self) -> None:
        self.latest.close()
        self.best.close()

    def __enter__(self) -> "Checkpoints":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
