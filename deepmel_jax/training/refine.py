"""Training the refinement stage (`python -m deepmel_jax.train --task refine`): the feature network and the solver's
damping, on localization and VO pairs, from true poses perturbed by noise the size of the first stage's errors.

Only what is the refinement's own is here: its pair tables, its batch, its update and its validation. The run control
is the networks' (control.py, nets/checkpoints.py): the workdir's lock, orbax checkpoints with digests that a rerun
resumes from bit-identically (a corrupt newest step skipped with a warning), SIGINT/SIGTERM as a stop after a
checkpoint at the current step, TrainingDiverged, metrics.jsonl and summary.json. It trains by [train] with
[train.refine]'s values over it (config.for_task); nets.inference.load_refinement reads what it trained.
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from .. import atomic
from ..config import REFINE_TRAIN_KEYS, Config, for_task
from ..config import validate as validate_config
from ..data import sampling, workdirs
from ..data.calibration import load_calibration
from ..data.posegraph import PoseGraph
from ..data.workdirs import MetricsLog
from ..errors import ConfigError
from ..nets.checkpoints import Checkpoints
from ..nets.refine.inputs import RefineData
from ..nets.refine.metrics import SUCCESS_PX, init_poses, pair_errors
from ..nets.refine.model import Refiner
from ..nets.refine.runtime import make_refine_fn, refine_table, settings_from
from . import control
from .control import Interrupted, TrainingDiverged, stop_signals, workdir_lock
from .optimizer import make_optimizer

# What a resumed refinement must share with its checkpoint's run: the data, the sampling, [refine] and the [train]
# keys it trains by, except these, which change nothing it computes (RUN_KEYS: how the stage runs afterwards).
_COMPARED_SECTIONS = ("data.", "sampling.", "refine.")
_COMPARED_TRAIN = {"train.task", *(f"train.{k}" for k in REFINE_TRAIN_KEYS)}
_RESUMABLE_DIFFS = {
    "data.path",
    "data.cache_dir",
    "data.check_images",
    "train.checkpoint_every",
    "train.log_every",
    "refine.enabled",
    "refine.val_pairs",
    *(f"refine.{k}" for k in workdirs.REFINE_RUN_KEYS),
}


def _compared(key: str) -> bool:
    return key not in _RESUMABLE_DIFFS and (key.startswith(_COMPARED_SECTIONS) or key in _COMPARED_TRAIN)


def refine_tables(graph: PoseGraph, cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) pair tables: localization pairs with a vo_fraction share of VO pairs mixed in (seeded)."""
    rc = cfg.refine
    out = []
    for i, split in enumerate(("train", "val")):
        tables = {}
        for task in ("loc", "vo"):
            tables[task] = sampling.task_tables(graph, for_task(cfg, task))[i]
        rng = np.random.default_rng([cfg.sampling.seed, 31, i])
        n_loc = len(tables["loc"])
        n_vo = min(len(tables["vo"]), int(round(n_loc * rc.vo_fraction / max(1e-9, 1.0 - rc.vo_fraction))))
        vo = tables["vo"][rng.choice(len(tables["vo"]), n_vo, replace=False)] if n_vo else tables["vo"][:0]
        both = np.concatenate([tables["loc"], vo])
        out.append(both[rng.permutation(len(both))])
    return out[0], out[1]


def train_batch(data: RefineData, table: np.ndarray, cfg: Config, step: int) -> dict:
    """Batch `step`: train.batch_size rows of `table` and their initial poses (the labels plus refine.init_noise),
    both drawn from (train.seed, step), so a rerun makes the same batch."""
    t = cfg.train
    idx = np.random.default_rng([t.seed, step]).choice(len(table), t.batch_size, replace=False)
    return data.batch(table, idx, init_poses(sampling.labels(table[idx]), cfg.refine.init_noise, t.seed, step))


def make_train_step(refiner: Refiner, opt):
    """The update `(params, opt_state, batch) -> (params, opt_state, metrics)` on Refiner.loss (both donated)."""

    def step(params, opt_state, batch):
        (loss, metrics), g = jax.value_and_grad(refiner.loss, has_aux=True)(params, batch)
        upd, opt_state = opt.update(g, opt_state, params)
        gnorm = optax.global_norm(g)
        return optax.apply_updates(params, upd), opt_state, {**metrics, "grad_norm": gnorm}

    return jax.jit(step, donate_argnums=(0, 1))


def validate(refine_fn, params, data: RefineData, table: np.ndarray, cfg: Config) -> dict:
    """Success rate and errors on the validation pairs from noisy initial poses (fixed by the seed)."""
    rc = cfg.refine
    init = init_poses(sampling.labels(table), rc.init_noise, cfg.train.seed + 1, 0)
    res = refine_table(refine_fn, params, data, table, init, cfg.train.batch_size)
    all_rows = data.batch(table, np.arange(len(table)), res["xi"])
    med = pair_errors(data.cam, all_rows, res["xi"])
    med0 = pair_errors(data.cam, all_rows, init)
    lab = sampling.labels(table)
    err = res["xi"] - lab
    err[:, 2] = np.rad2deg((err[:, 2] + np.pi) % (2 * np.pi) - np.pi)
    return {
        "val_success": float(np.mean(np.nan_to_num(med, nan=1e9) < SUCCESS_PX)),
        "val_median_px": float(np.nanmedian(med)),
        "val_init_median_px": float(np.nanmedian(med0)),
        "val_failed": float(np.mean(res["failed"])),
        "val_rmse_x_m": float(np.sqrt(np.mean(err[:, 0] ** 2))),
        "val_rmse_y_m": float(np.sqrt(np.mean(err[:, 1] ** 2))),
        "val_rmse_theta_deg": float(np.sqrt(np.mean(err[:, 2] ** 2))),
    }


def _state(step: int, params, opt_state) -> dict:
    return {"step": jnp.asarray(step, jnp.int32), "params": params, "opt_state": opt_state}


def _fetched(metrics, step: int, workdir: Path, ckpt: Checkpoints, log: MetricsLog, lr: float) -> dict:
    """A step's metrics on the host; TrainingDiverged (logged) at a non-finite loss or norm, before any save."""
    m = {k: float(v) for k, v in jax.device_get(metrics).items()}
    bad = sorted((k for k, v in m.items() if not np.isfinite(v)), key=lambda k: k != "loss")  # loss first
    if bad:
        log.write({"kind": "diverged", "step": step, "loss": m["loss"]})
        last = ckpt.latest.latest_step()
        raise TrainingDiverged(
            f"training diverged: {bad[0]} is {m[bad[0]]} at step {step} ({workdir}); the last good checkpoint is "
            f"step {'none' if last is None else last}; lower train.refine.learning_rate (now {lr})"
        )
    return m


def train_and_evaluate(cfg: Config, workdir: str | Path | None = None, data_root=None, progress: bool = True) -> dict:
    """Train the refinement of cfg.refine by [train] with [train.refine] over it; resume an existing workdir (only
    validate and rewrite the summary when training is over); return the summary dict."""
    cfg = validate_config(for_task(cfg, "refine"))  # a Config built in code has not been through load_config's check
    t, rc = cfg.train, cfg.refine
    workdir = Path(workdir) if workdir is not None else workdirs.default_workdir(cfg)
    with workdir_lock(workdir), Checkpoints(workdir) as ckpt:
        if (workdir / "params.npz").is_file() and not workdirs.has_checkpoint(workdir):
            raise ConfigError(
                f"{workdir}: holds a refinement trained by an earlier version (params.npz, no checkpoints/), which "
                "this one neither resumes nor reads; pick a new --workdir, or delete params.npz to train it again"
            )
        control.check_resumable(workdir, cfg, _compared)
        root = workdirs.data_root(cfg, data_root)
        graph = PoseGraph.from_dataset(root, check_images=cfg.data.check_images, drop_dangling=cfg.data.drop_dangling)
        workdirs.check_image_size(cfg, graph, "the config")
        data = RefineData(graph, load_calibration(root), cfg)
        refiner = Refiner(data.cam, settings_from(rc), (cfg.data.image_height, cfg.data.image_width))
        train_table, val_table = refine_tables(graph, cfg)
        val_table = val_table[: rc.val_pairs]
        if len(train_table) < t.batch_size:
            raise ConfigError(
                f"the refinement's training table has {len(train_table)} pairs, fewer than train.refine.batch_size="
                f"{t.batch_size}; lower it or add training runs"
            )
        params = refiner.init(jax.random.PRNGKey(t.seed))
        opt = make_optimizer(cfg)
        opt_state = opt.init(params)
        start = 0
        fresh = jax.tree_util.tree_map(np.asarray, jax.device_get(_state(0, params, opt_state)))
        resumed = ckpt.restore(ckpt.latest, fresh, set_aside=True)
        if resumed is not None:
            tree, _ = resumed
            start = int(tree["step"])
            params = jax.tree_util.tree_map(jnp.asarray, tree["params"])
            opt_state = jax.tree_util.tree_map(jnp.asarray, tree["opt_state"])
        atomic.write_text(workdir / workdirs.CONFIG_FILE, cfg.to_json())
        log = MetricsLog(workdir / workdirs.METRICS_FILE, start, True)
        learned = rc.features == "learned"
        steps = t.max_steps if learned else 0
        where = f"resuming at step {start}" if start else "fresh"
        tqdm.write(
            f"[train] {cfg.name} refine ({rc.features} features): {len(train_table)} train / {len(val_table)} val "
            f"pairs, data {root}, workdir {workdir} ({where})"
        )
        meta = {"config": cfg.to_dict()}
        step_fn = make_train_step(refiner, opt)
        t0 = time.time()
        with (
            stop_signals() as stop,
            tqdm(total=steps, initial=start, desc="train refine", unit="step", disable=not progress) as bar,
        ):
            for step_idx in range(start, steps):
                params, opt_state, metrics = step_fn(params, opt_state, train_batch(data, train_table, cfg, step_idx))
                step = step_idx + 1
                is_log = step % t.log_every == 0 or step == steps
                is_ckpt = step % t.checkpoint_every == 0 or step == steps
                stopping = stop.signum is not None
                if is_log or is_ckpt or stopping:  # a NaN is reported, never saved
                    m = _fetched(metrics, step, workdir, ckpt, log, t.learning_rate)
                    if is_log:
                        log.write({"kind": "train", "step": step, **m})
                        bar.set_postfix(loss=f"{m['loss']:.3f}", success=f"{m['success']:.2f}")
                if is_ckpt or stopping:
                    ckpt.save(ckpt.latest, step, _state(step, params, opt_state), meta)
                bar.update(1)
                if stopping:
                    raise Interrupted.at(stop.signum, step, workdir / "checkpoints" / "latest")
        train_s = time.time() - t0
        if not learned:
            ckpt.save(ckpt.latest, 0, _state(0, params, opt_state), meta)  # nothing to train: the parameters as set
        ev = validate(make_refine_fn(refiner, multi_start=False), params, data, val_table, cfg)  # as trained: one start
        summary = {
            "config": cfg.name,
            "task": "refine",
            "features": rc.features,
            "workdir": str(workdir.resolve()),
            "data": str(root),
            "steps": steps,
            "resumed_from": start,
            "train_pairs": len(train_table),
            "val_pairs": len(val_table),
            "train_seconds": train_s,
            **ev,
        }
        if not any(r.get("kind") == "eval" for r in log.read()):  # a rerun of a finished run logged it already
            log.write({"kind": "eval", "step": steps, **ev})
        control.write_summary(workdir, summary, format_summary(summary))
        return summary


def format_summary(s: dict) -> str:
    return (
        f"[train] done: refine ({s['features']}), {s['steps']} steps in {s['train_seconds']:.0f} s; validation "
        f"({s['val_pairs']} pairs, noisy starts): success {100 * s['val_success']:.1f} % (< {SUCCESS_PX:g} px), "
        f"median {s['val_median_px']:.2f} px (from {s['val_init_median_px']:.2f}), RMSE x "
        f"{s['val_rmse_x_m']:.3f} m, y {s['val_rmse_y_m']:.3f} m, θ {s['val_rmse_theta_deg']:.2f}°"
    )
