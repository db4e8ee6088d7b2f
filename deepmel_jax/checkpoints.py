"""A workdir's orbax checkpoints: `latest` (to resume) and `best` (lowest validation loss), each a step folder.

Reads and writes train-state pytrees and their JSON meta; knows nothing of optimizers or training loops, so that
loading a trained network (inference.load) needs only this module.
"""

from __future__ import annotations

from pathlib import Path

import jax
import orbax.checkpoint as ocp


class Checkpoints:
    """Two orbax CheckpointManagers under workdir/checkpoints: `latest` (resume) and `best` (lowest val loss).

    Each holds the train state pytree (step, params, opt state, rng) and a JSON `meta` (early-stopping state, config).
    Saves are synchronous and atomic (orbax finalises a step directory by rename), so a SIGKILL leaves the last good one.
    """

    def __init__(self, workdir: Path | str):
        root = (Path(workdir) / "checkpoints").resolve()
        opts = dict(create=True, enable_async_checkpointing=False)
        self.latest = ocp.CheckpointManager(root / "latest",
                                            options=ocp.CheckpointManagerOptions(max_to_keep=1, **opts))
        self.best = ocp.CheckpointManager(root / "best", options=ocp.CheckpointManagerOptions(max_to_keep=1, **opts))

    def save(self, manager, step: int, state_tree, meta: dict) -> None:
        if step in manager.all_steps():
            return  # a rerun after a kill recomputes the same step; what is on disk is already it
        manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state_tree),
                                                   meta=ocp.args.JsonSave(meta)))
        manager.wait_until_finished()

    def restore(self, manager, target_tree=None, step: int | None = None):
        """(state tree, meta) of `step` (default: the newest), or None when the manager has none."""
        step = manager.latest_step() if step is None else step
        if step is None:
            return None
        state_args = ocp.args.StandardRestore(target_tree) if target_tree is not None else ocp.args.StandardRestore()
        out = manager.restore(step, args=ocp.args.Composite(state=state_args, meta=ocp.args.JsonRestore()))
        return out["state"], out["meta"]

    def restore_params(self, manager, params_shape, step: int | None = None):
        """Only the `params` subtree of a saved state (no optimizer state read), on the first local device."""
        step = manager.latest_step() if step is None else step
        if step is None:
            return None
        abstract = {"params": jax.tree_util.tree_map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype), params_shape)}
        device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        restore_args = jax.tree_util.tree_map(lambda _: ocp.ArrayRestoreArgs(sharding=device), abstract)
        restored = manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.PyTreeRestore(item=abstract, restore_args=restore_args, partial_restore=True)))
        return restored["state"]["params"]

    def close(self) -> None:
        self.latest.close()
        self.best.close()

    def __enter__(self) -> "Checkpoints":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
