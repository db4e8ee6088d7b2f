"""Running a trained network: `load(workdir)`, `predict(model, params, images)`, and the one table evaluator.

The single path that runs a network over a (padded, masked) label table: training's validation, evaluate, follow
and the deployment comparison all call `run_table`. Imports no optimizer and no trainer.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import jax
import jax.numpy as jnp
import numpy as np

from . import loss, workdirs
from .checkpoints import Checkpoints
from .config import Config
from .errors import ConfigError
from .model import DeepMEL, init_params, model_from_config
from .pipeline import eval_indices


def load(workdir: str | Path, which: str = "best") -> tuple[DeepMEL, dict, Config]:
    """(model, params, cfg) of a trained workdir: the best parameters (`which="latest"`: the last saved ones)."""
    if which not in ("best", "latest"):
        raise ValueError(f"load: which must be 'best' or 'latest', got {which!r}")
    workdir = Path(workdir)
    cfg = workdirs.read_config(workdir)
    model = model_from_config(cfg.model)
    shapes = jax.eval_shape(lambda: init_params(model, jax.random.key(0), cfg.data.image_height,
                                                cfg.data.image_width))
    with Checkpoints(workdir) as ckpt:
        manager = ckpt.best if which == "best" else ckpt.latest
        if manager.latest_step() is None:
            manager = ckpt.latest  # no validation ran yet: fall back to the last parameters
        params = ckpt.restore_params(manager, shapes)
    if params is None:
        raise ConfigError(f"{workdir}: holds no checkpoint yet; train it with "
                          f"`python -m deepmel_jax.train --workdir {workdir}`")
    return model, params, cfg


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
    """`(params, images) -> [B, 3]` averaged with the inverted prediction of the swapped pairs (one call of 2B)."""

    def apply(params, images):
        b = images.shape[0]
        both = apply_fn(params, jnp.concatenate([images, swap_pairs(images)], axis=0))
        return average_with_swapped(both[:b], both[b:])

    return apply


def _apply_eval(model: DeepMEL, params, images):
    return model.apply(params, images, train=False)


def _apply_eval_symmetric(model: DeepMEL, params, images):
    return symmetrized(lambda p, x: _apply_eval(model, p, x))(params, images)


# jax's own compilation cache keys these on the (hashable) module and the input shape: no cache of ours
_jit_apply = jax.jit(_apply_eval, static_argnums=0)
_jit_apply_symmetric = jax.jit(_apply_eval_symmetric, static_argnums=0)


def predict(model: DeepMEL, params, images, batch_size: int = 64, symmetric: bool = False) -> np.ndarray:
    """np.float32 [B, 3] = (x_m, y_m, theta_rad) for uint8 images [B, H, W, 12]; any B (padded to a fixed shape).

    symmetric: average with the inverted prediction of the swapped pairs (eval.symmetric; the paper: off).
    """
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 12:
        raise ValueError(f"predict: expected images [B, H, W, 12], got shape {images.shape}")
    fn = _jit_apply_symmetric if symmetric else _jit_apply
    return predict_batches(lambda x: fn(model, params, x), images, batch_size)


def predict_batches(forward: Callable[[np.ndarray], np.ndarray], images: np.ndarray, batch_size: int) -> np.ndarray:
    """Run `forward` over `images` in chunks of one fixed size (the last chunk padded), return float32 [B, 3]."""
    n = images.shape[0]
    bs = max(1, min(batch_size, n))
    out = []
    for i in range(0, n, bs):
        chunk = images[i:i + bs]
        if len(chunk) < bs:  # pad the last chunk so one compiled shape serves every call
            chunk = np.concatenate([chunk, np.repeat(chunk[:1], bs - len(chunk), axis=0)])
        out.append(np.asarray(forward(chunk))[: min(bs, n - i)])
    return np.concatenate(out).astype(np.float32) if out else np.zeros((0, 3), np.float32)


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


def run_table(evaluator: Callable, params, batches: Iterable[dict], cell_ids: np.ndarray, num_cells: int,
              put: Callable[[dict], dict] | None = None) -> TableResult:
    """Feed a table's padded batches (in eval_indices order, as Pipeline.eval_batches gives them) through `evaluator`.

    cell_ids [N] gives each table row's cell. `put` places a host batch on the devices (e.g. sharded over a mesh).
    Sums stay on the device until the end; predictions are gathered once, not per sample.
    """
    cell_ids = np.asarray(cell_ids, dtype=np.int32)
    n = len(cell_ids)
    sq_sums = jnp.zeros((num_cells, 3), jnp.float32)
    counts = jnp.zeros((num_cells,), jnp.float32)
    preds, masks = [], []
    for b, batch in enumerate(batches):
        bs = int(np.shape(batch["mask"])[0])
        idx, _ = eval_indices(n, bs, b)
        host = {"images": batch["images"], "labels": batch["labels"], "mask": batch["mask"], "cell": cell_ids[idx]}
        out = evaluator(params, put(host) if put is not None else host)
        sq_sums = sq_sums + out["sq_sums"]
        counts = counts + out["counts"]
        preds.append(out["pred"])
        masks.append(np.asarray(batch["mask"], bool))
    if not preds:
        return TableResult(np.zeros((num_cells, 3)), np.zeros(num_cells, np.int64), np.zeros((0, 3), np.float32))
    pred = np.concatenate([np.asarray(p) for p in preds])[np.concatenate(masks)]
    if len(pred) != n:
        raise RuntimeError(f"evaluator saw {len(pred)} valid samples for a table of {n} rows")
    return TableResult(np.asarray(sq_sums, np.float64), np.rint(np.asarray(counts)).astype(np.int64),
                       pred.astype(np.float32))


def predict_table(model: DeepMEL, params, pipeline, table: np.ndarray, symmetric: bool = False) -> np.ndarray:
    """[N,3] predictions for every row of a label table (one cell; the sums are not needed)."""
    if len(table) == 0:
        return np.zeros((0, 3), np.float32)
    return run_table(model_evaluator(model, 1, symmetric), params, pipeline.eval_batches(table),
                     np.zeros(len(table), np.int32), 1).pred
