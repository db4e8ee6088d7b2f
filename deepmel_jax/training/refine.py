"""Training the refinement stage (`python -m deepmel_jax.train --task refine`): the feature network and the
solver's damping, on localization and VO pairs, from true poses perturbed by noise the size of the first stage's
errors. Resumes from params.npz/opt_state.npz, logs metrics.jsonl, writes summary.json like the other tasks.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from .. import atomic
from ..config import Config
from ..data import sampling, workdirs
from ..data.calibration import load_calibration
from ..data.posegraph import PoseGraph
from ..data.workdirs import MetricsLog
from ..nets.refine.batches import (
    SUCCESS_PX,
    RefineData,
    flatten_params,
    init_poses,
    load_params,
    make_refine_fn,
    pair_errors,
    refine_table,
    settings_from,
)
from ..nets.refine.model import Refiner


def refine_tables(graph: PoseGraph, cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) pair tables: localization pairs with a vo_fraction share of VO pairs mixed in (seeded)."""
    rc = cfg.refine
    out = []
    for i, split in enumerate(("train", "val")):
        tables = {}
        for task in ("loc", "vo"):
            tables[task] = sampling.task_tables(graph, _with_task(cfg, task))[i]
        rng = np.random.default_rng([cfg.sampling.seed, 31, i])
        n_loc = len(tables["loc"])
        n_vo = min(len(tables["vo"]), int(round(n_loc * rc.vo_fraction / max(1e-9, 1.0 - rc.vo_fraction))))
        vo = tables["vo"][rng.choice(len(tables["vo"]), n_vo, replace=False)] if n_vo else tables["vo"][:0]
        both = np.concatenate([tables["loc"], vo])
        out.append(both[rng.permutation(len(both))])
    return out[0], out[1]


def _with_task(cfg: Config, task: str) -> Config:
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, task=task))


def make_train_step(refiner: Refiner, opt):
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
    res = refine_table(refine_fn, params, data, table, init, rc.batch_size)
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


def save_state(workdir: Path, params, opt_state, step: int) -> None:
    flat = flatten_params(jax.device_get(params))
    with atomic.replacing(workdir / "params.npz") as tmp:
        np.savez(tmp, **flat)
    leaves = [np.asarray(x) for x in jax.tree.leaves(jax.device_get(opt_state))]
    with atomic.replacing(workdir / "opt_state.npz") as tmp:
        np.savez(tmp, *leaves)
    atomic.write_text(workdir / "state.json", json.dumps({"step": int(step)}))


def train_and_evaluate(cfg: Config, workdir: str | Path | None = None, data_root=None, progress: bool = True) -> dict:
    """Train the refinement of cfg.refine on the dataset; resume an existing workdir; return the summary dict."""
    rc = cfg.refine  # checked when the config loaded (config.validate)
    workdir = Path(workdir or f"runs/{cfg.name}-refine")
    workdir.mkdir(parents=True, exist_ok=True)
    root = workdirs.data_root(cfg, data_root)
    graph = PoseGraph.from_dataset(root, check_images=cfg.data.check_images, drop_dangling=cfg.data.drop_dangling)
    workdirs.check_image_size(cfg, graph, "the config")
    data = RefineData(graph, load_calibration(root), cfg)
    refiner = Refiner(data.cam, settings_from(rc), (cfg.data.image_height, cfg.data.image_width))
    train_table, val_table = refine_tables(graph, cfg)
    val_table = val_table[: rc.val_pairs]
    params = refiner.init(jax.random.PRNGKey(cfg.train.seed))
    opt = optax.adam(optax.cosine_decay_schedule(rc.learning_rate, rc.max_steps))
    opt_state = opt.init(params)
    start = 0
    if (workdir / "state.json").exists():
        start = int(json.loads((workdir / "state.json").read_text())["step"])
        params = jax.tree.map(jnp.asarray, load_params(workdir / "params.npz"))
        with np.load(workdir / "opt_state.npz") as z:
            leaves = [jnp.asarray(z[f"arr_{i}"]) for i in range(len(z.files))]
        opt_state = jax.tree.unflatten(jax.tree.structure(opt_state), leaves)
    atomic.write_text(workdir / "config.json", cfg.to_json())
    log = MetricsLog(workdir / "metrics.jsonl", start, True)
    step_fn = make_train_step(refiner, opt)
    t0 = time.time()
    learned = rc.features == "learned"
    with tqdm(total=rc.max_steps, initial=start, desc="train refine", unit="step", disable=not progress) as bar:
        for step in range(start, rc.max_steps if learned else start):
            idx = np.random.default_rng([cfg.train.seed, step]).choice(len(train_table), rc.batch_size, replace=False)
            rows = train_table[idx]
            batch = data.batch(train_table, idx, init_poses(sampling.labels(rows), rc.init_noise, cfg.train.seed, step))
            params, opt_state, metrics = step_fn(params, opt_state, batch)
            if (step + 1) % rc.log_every == 0 or step + 1 == rc.max_steps:
                m = {k: float(v) for k, v in jax.device_get(metrics).items()}
                if not np.isfinite(m["loss"]):
                    raise FloatingPointError(f"refine: loss is {m['loss']} at step {step + 1}")
                log.write({"step": step + 1, **m})
                bar.set_postfix(loss=f"{m['loss']:.3f}", success=f"{m['success']:.2f}")
            if (step + 1) % rc.checkpoint_every == 0 or step + 1 == rc.max_steps:
                save_state(workdir, params, opt_state, step + 1)
            bar.update(1)
    train_s = time.time() - t0
    if not learned:
        save_state(workdir, params, opt_state, 0)
    ev = validate(make_refine_fn(refiner, multi_start=False), params, data, val_table, cfg)  # as trained: one start
    summary = {
        "config": cfg.name,
        "task": "refine",
        "features": rc.features,
        "workdir": str(workdir.resolve()),
        "data": str(root),
        "steps": rc.max_steps if learned else 0,
        "resumed_from": start,
        "train_pairs": len(train_table),
        "val_pairs": len(val_table),
        "train_seconds": train_s,
        **ev,
    }
    atomic.write_text(workdir / "summary.json", json.dumps(summary, indent=2))
    log.write({"step": summary["steps"], **ev})
    return summary


def format_summary(s: dict) -> str:
    return (
        f"[train] done: refine ({s['features']}), {s['steps']} steps in {s['train_seconds']:.0f} s; validation "
        f"({s['val_pairs']} pairs, noisy starts): success {100 * s['val_success']:.1f} % (< {SUCCESS_PX:g} px), "
        f"median {s['val_median_px']:.2f} px (from {s['val_init_median_px']:.2f}), RMSE x "
        f"{s['val_rmse_x_m']:.3f} m, y {s['val_rmse_y_m']:.3f} m, θ {s['val_rmse_theta_deg']:.2f}°"
    )
