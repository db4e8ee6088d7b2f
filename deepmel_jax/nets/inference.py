"""Running a trained network: `load(workdir)`, `predict(model, params, images)`, and the one table evaluator;
`load_refinement(workdir, refiner)`, the one reader of a trained refinement's parameters.

The single path that runs a network over a (padded, masked) label table: training's validation, evaluate, follow
and the deployment comparison all call `run_table`. Imports no optimizer and no trainer.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils

from ..config import Config
from ..data import workdirs
from ..errors import ConfigError
from . import chunks, loss, metrics
from .checkpoints import CheckpointError, Checkpoints, CheckpointWarning
from .model import DeepMEL, init_params, model_from_config


def load(workdir: str | Path, which: str = "best") -> tuple[DeepMEL, dict, Config]:
    """(model, params, cfg) of a trained workdir: the best parameters (`which="latest"`: the last saved ones).

    A step that does not read back is skipped for the one before it (a CheckpointWarning says which); when no best
    step reads, the latest parameters are used, with a warning saying so.
    """
    model, params, cfg, _ = load_checkpoint(workdir, which)
    return model, params, cfg


def load_checkpoint(workdir: str | Path, which: str = "best") -> tuple[DeepMEL, dict, Config, int]:
    """`load`, plus the checkpoint step the parameters were restored from."""
    if which not in ("best", "latest"):
        raise ValueError(f"load: which must be 'best' or 'latest', got {which!r}")
    workdir = Path(workdir)
    cfg = workdirs.read_config(workdir)
    model = model_from_config(cfg.model)
    shapes = jax.eval_shape(lambda: init_params(model, jax.random.key(0), cfg.data.image_height, cfg.data.image_width))
    with Checkpoints(workdir, read_only=True) as ckpt:  # read-only: safe beside a run still training it
        found = None
        if which == "best":
            try:
                found = ckpt.restore_params(ckpt.best, shapes)  # None: no validation ran yet
            except CheckpointError as e:
                warnings.warn(f"{e}; using the latest parameters instead of the best", CheckpointWarning, stacklevel=2)
        if found is None:
            found = ckpt.restore_params(ckpt.latest, shapes)
    if found is None:
        raise ConfigError(
            f"{workdir}: holds no checkpoint yet; train it with `python -m deepmel_jax.train --workdir {workdir}`"
        )
    return model, found[1], cfg, found[0]


def load_refinement(workdir: str | Path, refiner) -> dict:
    """The parameters of a trained refinement (`train --task refine`'s workdir) for `refiner` (a nets.refine
    Refiner of the settings it was trained with: workdirs.read_refinement): its newest latest checkpoint that reads
    back whole, read-only (safe beside the run still training it). A corrupt newest step is skipped with a
    CheckpointWarning for the one before it."""
    shapes = jax.eval_shape(refiner.init, jax.random.PRNGKey(0))
    with Checkpoints(workdir, read_only=True) as ckpt:
        found = ckpt.restore_params(ckpt.latest, shapes)
    if found is None:
        raise ConfigError(
            f"{workdir}: holds no refinement checkpoint yet; train it with "
            f"`python -m deepmel_jax.train --task refine --workdir {workdir}`"
        )
    return found[1]


def swap_pairs(images: jax.Array) -> jax.Array:
    """Images [..., 12] with source and target exchanged: channels 6:12 (target left, right) first."""
    return jnp.concatenate([images[..., 6:12], images[..., 0:6]], axis=-1)


def average_with_swapped(pred_ab: jax.Array, pred_ba: jax.Array) -> jax.Array:
    """Test-time symmetry: the mean of T_b_a predicted from (a, b) and the SE(2) inverse of T_a_b predicted from
    (b, a); x, y averaged linearly, theta on the circle. [B, 3] (x_m, y_m, theta_rad) each."""
    x, y, th = pred_ba[..., 0], pred_ba[..., 1], pred_ba[..., 2]
    c, s = jnp.cos(th), jnp.sin(th)
    inv_x, inv_y, inv_th = -(c * x + s * y), s * x - c * y, -th
    a_th = pred_ab[..., 2]
    theta = jnp.arctan2(jnp.sin(a_th) + jnp.sin(inv_th), jnp.cos(a_th) + jnp.cos(inv_th))
    return jnp.stack([0.5 * (pred_ab[..., 0] + inv_x), 0.5 * (pred_ab[..., 1] + inv_y), theta], axis=-1)


def symmetrized(apply_fn: Callable) -> Callable:
    """`(params, images) -> [B, 3]` averaged with the inverted prediction of the swapped pairs (one call of 2B).
    Columns past the pose (apply_fn's [2B, 3 + k], e.g. the variance) are kept from the (a, b) order."""

    def apply(params, images):
        b = images.shape[0]
        both = apply_fn(params, jnp.concatenate([images, swap_pairs(images)], axis=0))
        pose = average_with_swapped(both[:b, :3], both[b:, :3])
        return pose if both.shape[-1] == 3 else jnp.concatenate([pose, both[:b, 3:]], axis=-1)

    return apply


def _apply_eval(model: DeepMEL, params, images):
    return model.apply(params, images, train=False)


def _apply_eval_symmetric(model: DeepMEL, params, images):
    return symmetrized(lambda p, x: _apply_eval(model, p, x))(params, images)


def _apply_with_variance(model: DeepMEL, params, images):
    pose, log_var = model.apply(params, images, train=False, with_variance=True)
    return jnp.concatenate([pose, jnp.exp(log_var)], axis=-1)


def _apply_with_variance_symmetric(model: DeepMEL, params, images):
    return symmetrized(lambda p, x: _apply_with_variance(model, p, x))(params, images)


# jax's own compilation cache keys these on the (hashable) module and the input shape: no cache of ours
_jit_apply = jax.jit(_apply_eval, static_argnums=0)
_jit_apply_symmetric = jax.jit(_apply_eval_symmetric, static_argnums=0)
_jit_with_variance = jax.jit(_apply_with_variance, static_argnums=0)
_jit_with_variance_symmetric = jax.jit(_apply_with_variance_symmetric, static_argnums=0)


def _run(fn, model: DeepMEL, params, images, batch_size: int, who: str) -> np.ndarray:
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 12:
        raise ValueError(f"{who}: expected images [B, H, W, 12], got shape {images.shape}")
    # a small call is not padded up to batch_size: its own (smaller) shape compiles once
    return chunks.run_in_chunks(lambda x: fn(model, params, x), images, max(1, min(batch_size, len(images))))


def predict(model: DeepMEL, params, images, batch_size: int = 64, symmetric: bool = False) -> np.ndarray:
    """np.float32 [B, 3] = (x_m, y_m, theta_rad) for uint8 images [B, H, W, 12]; any B (padded to a fixed shape).

    symmetric: average with the inverted prediction of the swapped pairs (eval.symmetric; the paper: off).
    """
    return _run(_jit_apply_symmetric if symmetric else _jit_apply, model, params, images, batch_size, "predict")


def predict_with_variance(
    model: DeepMEL, params, images, batch_size: int = 64, symmetric: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """(predict's [B, 3], the variance head's error variance per DOF [B, 3]: x m^2, y m^2, theta rad^2) from one
    forward pass; the variance is the (a, b) order's also when symmetric. A ValueError for a network trained
    without model.variance_head."""
    if not getattr(model, "variance_head", False):
        raise ValueError(
            "predict_variance: this network has no variance head (train it with --set model.variance_head=true)"
        )
    fn = _jit_with_variance_symmetric if symmetric else _jit_with_variance
    both = _run(fn, model, params, images, batch_size, "predict_with_variance")
    return (both, both.copy()) if len(both) == 0 else (both[:, :3], both[:, 3:])


def predict_variance(model: DeepMEL, params, images, batch_size: int = 64) -> np.ndarray:
    """np.float32 [B, 3]: the variance head's error variance per DOF for uint8 images [B, H, W, 12], one order
    (a, b); see predict_with_variance."""
    return predict_with_variance(model, params, images, batch_size)[1]


# ----------------------------------------------------------------------------------------------- table evaluator


def make_evaluator(apply_fn: Callable, num_cells: int) -> Callable:
    """A jitted `(params, batch) -> {"sq_sums": [S,3], "counts": [S], "pred": [B,3]}`.

    batch: {"images": uint8 [B,H,W,12], "labels": float32 [B,3], "mask": bool [B], "cell": int32 [B] in [0, S)}.
    Squared errors are in m^2, m^2 and rad^2 (theta difference wrapped); padded rows (mask False) add nothing.
    """

    def evaluate_batch(params, batch):
        pred = apply_fn(params, batch["images"])
        sums, counts = loss.segment_squared_error_sums(pred, batch["labels"], batch["mask"], batch["cell"], num_cells)
        return {"sq_sums": sums, "counts": counts, "pred": pred}

    return jax.jit(evaluate_batch)


def host_evaluator(predict_fn: Callable[[np.ndarray], np.ndarray], num_cells: int) -> Callable:
    """make_evaluator's contract for a network run outside JAX (e.g. deploy.Localizer): `predict_fn(images) -> [B,3]`
    on the host, the same squared-error sums in numpy (float64). `params` is ignored."""

    def evaluate_batch(params, batch):
        pred = np.asarray(predict_fn(np.asarray(batch["images"])), np.float32)
        mask = np.asarray(batch["mask"], bool)
        cell = np.asarray(batch["cell"], np.int64)
        se = metrics.squared_errors(pred, batch["labels"]) * mask[:, None]
        return {
            "sq_sums": metrics.segment_sums(se, cell, num_cells),
            "pred": pred,
            "counts": np.bincount(cell, weights=mask.astype(np.float64), minlength=num_cells),
        }

    return evaluate_batch


def model_evaluator(model: DeepMEL, num_cells: int, symmetric: bool = False) -> Callable:
    """make_evaluator for a DeepMEL module in inference mode (no dropout); `symmetric`: see `symmetrized`."""

    def apply_fn(params, images):
        return model.apply(params, images, train=False)

    return make_evaluator(symmetrized(apply_fn) if symmetric else apply_fn, num_cells)


@dataclass
class TableResult:
    """Per-cell squared-error sums [S,3] (m^2, m^2, rad^2), counts [S] and predictions [N,3] of one table."""

    sq_sums: np.ndarray
    counts: np.ndarray
    pred: np.ndarray


def run_table(
    evaluator: Callable,
    params,
    batches: Iterable[dict],
    cell_ids: np.ndarray,
    num_cells: int,
    put: Callable[[dict], dict] | None = None,
) -> TableResult:
    """Feed a table's padded batches (as Pipeline.eval_batches gives them: each with its rows' table "index")
    through `evaluator`.

    cell_ids [N] gives each table row's cell. `put` places a host batch on the devices (e.g. sharded over a mesh);
    with several processes each passes only its own rows and `put` assembles the global batch, so the sums (reduced
    on the devices) and the predictions (gathered once at the end, not per sample) are the whole table's everywhere.
    """
    cell_ids = np.asarray(cell_ids, dtype=np.int32)
    n = len(cell_ids)
    sq_sums = counts = None
    preds, masks = [], []
    for batch in batches:
        host = {
            "images": batch["images"],
            "labels": batch["labels"],
            "mask": batch["mask"],
            "cell": cell_ids[batch["index"]],
        }
        placed = put(host) if put is not None else host
        out = evaluator(params, placed)
        sq_sums = out["sq_sums"] if sq_sums is None else sq_sums + out["sq_sums"]
        counts = out["counts"] if counts is None else counts + out["counts"]
        preds.append(out["pred"])
        masks.append(placed["mask"])
    if not preds:
        return TableResult(np.zeros((num_cells, 3)), np.zeros(num_cells, np.int64), np.zeros((0, 3), np.float32))
    preds, masks, sq_sums, counts = fetch_global((preds, masks, sq_sums, counts))
    pred = np.concatenate(preds)[np.concatenate(masks)]
    if len(pred) != n:
        raise RuntimeError(f"evaluator saw {len(pred)} valid samples for a table of {n} rows")
    return TableResult(np.asarray(sq_sums, np.float64), np.rint(counts).astype(np.int64), pred.astype(np.float32))


def fetch_global(tree):
    """A pytree of (global) arrays as numpy, whole: arrays spread over several processes are all-gathered (every
    process must call this), the others are fetched."""
    if all(getattr(x, "is_fully_addressable", True) for x in jax.tree_util.tree_leaves(tree)):
        return jax.tree_util.tree_map(np.asarray, tree)
    return multihost_utils.process_allgather(tree, tiled=True)


def predict_table(model: DeepMEL, params, pipeline, table: np.ndarray, symmetric: bool = False) -> np.ndarray:
    """[N,3] predictions for every row of a label table (one cell; the sums are not needed)."""
    if len(table) == 0:
        return np.zeros((0, 3), np.float32)
    return run_table(
        model_evaluator(model, 1, symmetric), params, pipeline.eval_batches(table), np.zeros(len(table), np.int32), 1
    ).pred
