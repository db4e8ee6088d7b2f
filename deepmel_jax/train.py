"""Training a DeepMEL network (VO or localization): jitted Adam steps, validation, early stopping, orbax checkpoints.

`train_and_evaluate(cfg, workdir)` owns the loop and the workdir; the CLI (`python -m deepmel_jax.train`) only parses
arguments. Reruns resume; a run is a pure function of (config, data), so a killed run rerun ends identically.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Iterator

if __name__ == "__main__":
    # As a command, set the CPU XLA flags (and XLA's log level) before jax is imported: the log level is read
    # when jaxlib loads, the flags when the backend starts. Importing this module as a library changes nothing.
    from deepmel_jax import xla as _xla

    _xla.configure_cpu_flags()

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from .config import Config, config_from_dict, load_config
from .errors import ConfigError, DeepMELError
from .loss import pose_loss, squared_error_sums
from .model import DeepMEL, count_params, init_params, model_from_config

DOFS = ("x", "y", "theta")


class TrainingDiverged(DeepMELError):
    """The loss became NaN or inf: the message names the step; the last good checkpoint is kept."""


# --------------------------------------------------------------------------------------------------- state


@flax.struct.dataclass
class TrainState:
    """Everything an update needs: the step, parameters, optimizer state and the run's base PRNG key (raw uint32)."""

    step: jax.Array
    params: Any
    opt_state: Any
    rng: jax.Array
    apply_fn: Any = flax.struct.field(pytree_node=False)
    tx: Any = flax.struct.field(pytree_node=False)


def create_model(cfg: Config) -> DeepMEL:
    return model_from_config(cfg.model)


def make_schedule(cfg: Config) -> optax.Schedule:
    """Learning rate per step: constant (the paper) or warm-up + cosine decay to 0 at train.max_steps."""
    t = cfg.train
    if t.learning_rate <= 0 or not math.isfinite(t.learning_rate):
        # lr=inf is a config error; a merely huge lr is allowed (it diverges and the NaN stop reports it).
        raise ConfigError(f"train.learning_rate: expected a positive finite number, got {t.learning_rate}")
    if t.warmup_steps < 0:
        raise ConfigError(f"train.warmup_steps: expected >= 0, got {t.warmup_steps}")
    if t.lr_schedule == "cosine":
        return optax.warmup_cosine_decay_schedule(0.0, t.learning_rate, t.warmup_steps,
                                                  max(t.max_steps, t.warmup_steps + 1))
    if t.lr_schedule != "constant":
        raise ConfigError(f"train.lr_schedule: expected \"constant\" or \"cosine\", got {t.lr_schedule!r}")
    if t.warmup_steps == 0:
        return optax.constant_schedule(t.learning_rate)
    return optax.join_schedules([optax.linear_schedule(0.0, t.learning_rate, t.warmup_steps),
                                 optax.constant_schedule(t.learning_rate)], [t.warmup_steps])


def make_optimizer(cfg: Config) -> optax.GradientTransformation:
    """Adam (the paper's optimizer) on make_schedule's learning rate, with optional global-norm clipping."""
    adam = optax.adam(make_schedule(cfg))
    clip = cfg.train.grad_clip_norm
    return optax.chain(optax.clip_by_global_norm(clip), adam) if clip > 0 else adam


def create_train_state(cfg: Config, model: DeepMEL, params=None) -> TrainState:
    """A fresh state: parameters initialised from train.seed (or the given ones), Adam state zero, step 0."""
    key = jax.random.key(cfg.train.seed)
    if params is None:
        params = init_params(model, jax.random.fold_in(key, 0x1417), cfg.data.image_height, cfg.data.image_width)
    tx = make_optimizer(cfg)
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params),
                      rng=jax.random.key_data(key), apply_fn=model.apply, tx=tx)


# --------------------------------------------------------------------------------------------------- steps


def make_train_step(loss_weights):
    """The update `(state, batch) -> (state, metrics)`; dropout key = fold_in(run key, step), so a step is repeatable."""
    weights = tuple(float(w) for w in loss_weights)

    def train_step(state: TrainState, batch):
        dropout_key = jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step)

        def loss_fn(params):
            pred = state.apply_fn(params, batch["images"], train=True, rngs={"dropout": dropout_key})
            return pose_loss(pred, batch["labels"], weights, batch["mask"])

        loss, grads = jax.value_and_grad(loss_fn)(state.params)
        updates, opt_state = state.tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads), "param_norm": optax.tree.norm(params),
                   "update_norm": optax.tree.norm(updates)}
        return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics

    return train_step


def make_eval_step(apply_fn, loss_weights):
    """`(params, batch, label_mean) -> sums` over valid rows: loss, squared errors (model and mean predictor), count."""
    weights = tuple(float(w) for w in loss_weights)

    def eval_step(params, batch, label_mean):
        pred = apply_fn(params, batch["images"], train=False)
        mask = batch["mask"]
        count = jnp.sum(mask.astype(jnp.float32))
        mean_pred = jnp.broadcast_to(label_mean, batch["labels"].shape)
        return {"loss_sum": pose_loss(pred, batch["labels"], weights, mask) * count,
                "se_sum": squared_error_sums(pred, batch["labels"], mask),
                "mean_se_sum": squared_error_sums(mean_pred, batch["labels"], mask),
                "count": count}

    return eval_step


# --------------------------------------------------------------------------------------------------- devices


def make_mesh() -> Mesh:
    """A 1-D mesh over every JAX device (all hosts): the batch is split along 'data', parameters are replicated."""
    return Mesh(np.asarray(jax.devices()), ("data",))


def shard_batch(batch: dict, mesh: Mesh) -> dict:
    """Host batch -> global arrays sharded on 'data'. Each process fills only its addressable shards (multi-host)."""
    sharding = NamedSharding(mesh, P("data"))
    return {k: jax.make_array_from_callback(v.shape, sharding, lambda idx, v=v: v[idx]) for k, v in batch.items()}


def replicate(tree, mesh: Mesh):
    return jax.device_put(tree, NamedSharding(mesh, P()))


def maybe_initialize_distributed(cfg: Config) -> None:
    d = cfg.distributed
    if not d.enabled:
        return
    kwargs = {}
    if d.coordinator_address:
        kwargs["coordinator_address"] = d.coordinator_address
    if d.num_processes > 0:
        kwargs["num_processes"] = d.num_processes
    if d.process_id >= 0:
        kwargs["process_id"] = d.process_id
    try:
        jax.distributed.initialize(**kwargs)
    except RuntimeError as e:
        if "already" not in str(e):  # a second call in one process (e.g. VO then loc in the demo) is fine
            raise ConfigError(f"distributed: jax.distributed.initialize failed ({e}); check "
                              "distributed.coordinator_address, num_processes and process_id") from None


# --------------------------------------------------------------------------------------------------- checkpoints


class Checkpoints:
    """Two orbax CheckpointManagers under workdir/checkpoints: `latest` (resume) and `best` (lowest val loss).

    Each holds the train state pytree (step, params, opt state, rng) and a JSON `meta` (early-stopping state, config).
    Saves are synchronous and atomic (orbax finalises a step directory by rename), so a SIGKILL leaves the last good one.
    """

    def __init__(self, workdir: Path):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        root = (workdir / "checkpoints").resolve()
        opts = dict(create=True, enable_async_checkpointing=False)
        self.latest = ocp.CheckpointManager(root / "latest",
                                            options=ocp.CheckpointManagerOptions(max_to_keep=1, **opts))
        self.best = ocp.CheckpointManager(root / "best", options=ocp.CheckpointManagerOptions(max_to_keep=1, **opts))

    def save(self, manager, step: int, state_tree, meta: dict) -> None:
        if step in manager.all_steps():
            return  # a rerun after a kill recomputes the same step; what is on disk is already it
        ocp = self._ocp
        manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state_tree),
                                                   meta=ocp.args.JsonSave(meta)))
        manager.wait_until_finished()

    def restore(self, manager, target_tree=None, step: int | None = None):
        """(state tree, meta) of `step` (default: the newest), or None when the manager has none."""
        step = manager.latest_step() if step is None else step
        if step is None:
            return None
        ocp = self._ocp
        state_args = ocp.args.StandardRestore(target_tree) if target_tree is not None else ocp.args.StandardRestore()
        out = manager.restore(step, args=ocp.args.Composite(state=state_args, meta=ocp.args.JsonRestore()))
        return out["state"], out["meta"]

    def close(self) -> None:
        self.latest.close()
        self.best.close()


def _state_tree(state: TrainState) -> dict:
    return {"step": state.step, "params": state.params, "opt_state": state.opt_state, "rng": state.rng}


# Fields that may change between a run and its resumption: they do not change what is computed.
_RESUMABLE_DIFFS = {"train.max_steps", "train.patience", "train.log_every", "train.checkpoint_every",
                    "data.path", "data.cache_dir", "data.check_images", "name"}
_RESUMABLE_SECTIONS = ("pipeline.", "eval.", "distributed.")


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def check_resumable(saved: dict, cfg: Config, workdir: Path) -> None:
    a, b = _flatten(saved), _flatten(cfg.to_dict())
    free = set(_RESUMABLE_DIFFS)
    if cfg.train.lr_schedule != "constant":
        free.discard("train.max_steps")  # the cosine decay is laid out over max_steps
    diffs = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k)
                   and k not in free and not k.startswith(_RESUMABLE_SECTIONS))
    if diffs:
        shown = ", ".join(f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in diffs[:3])
        raise ConfigError(f"{workdir}: was trained with a different config ({shown}{', ...' if len(diffs) > 3 else ''}); "
                          "rerun with the same config to resume, or pick a new --workdir")


# --------------------------------------------------------------------------------------------------- loading


def load(workdir: str | Path, which: str = "best"):
    """(model, params, cfg) of a trained workdir: the best parameters (`which="latest"`: the last saved ones)."""
    workdir = Path(workdir)
    cfg_path = workdir / "config.json"
    if not cfg_path.is_file():
        raise ConfigError(f"{workdir}: not a training workdir (no config.json); train one with "
                          f"`python -m deepmel_jax.train --workdir {workdir}`")
    try:
        cfg = config_from_dict(json.loads(cfg_path.read_text()))
    except ValueError as e:
        raise ConfigError(f"{cfg_path}: not valid JSON ({e})") from None
    model = create_model(cfg)
    target = jax.eval_shape(lambda: init_params(model, jax.random.key(0), cfg.data.image_height,
                                                cfg.data.image_width))
    ckpt = Checkpoints(workdir)
    try:
        manager = ckpt.best if which == "best" else ckpt.latest
        if manager.latest_step() is None:
            manager = ckpt.latest  # no validation ran yet: fall back to the last parameters
        step = manager.latest_step()
        if step is None:
            raise ConfigError(f"{workdir}: holds no checkpoint yet; train it with "
                              f"`python -m deepmel_jax.train --workdir {workdir}`")
        ocp = ckpt._ocp
        abstract = {"params": jax.tree_util.tree_map(
            lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype), target)}
        restored = manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.PyTreeRestore(item=abstract, restore_args=jax.tree_util.tree_map(
                lambda _: ocp.ArrayRestoreArgs(sharding=jax.sharding.SingleDeviceSharding(jax.devices()[0])),
                abstract), partial_restore=True)))
        params = restored["state"]["params"]
    finally:
        ckpt.close()
    return model, params, cfg


_PREDICT_CACHE: dict = {}


def predict(model: DeepMEL, params, images, batch_size: int = 64) -> np.ndarray:
    """np.float32 [B, 3] = (x_m, y_m, theta_rad) for uint8 images [B, H, W, 12]; any B (padded to a fixed shape)."""
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 12:
        raise ValueError(f"predict: expected images [B, H, W, 12], got shape {images.shape}")
    fn = _PREDICT_CACHE.get(model)
    if fn is None:
        fn = _PREDICT_CACHE[model] = jax.jit(lambda p, x: model.apply(p, x, train=False))
    n = images.shape[0]
    bs = max(1, min(batch_size, n))
    out = []
    for i in range(0, n, bs):
        chunk = images[i:i + bs]
        if len(chunk) < bs:  # pad the last chunk so one compiled shape serves every call
            chunk = np.concatenate([chunk, np.repeat(chunk[:1], bs - len(chunk), axis=0)])
        out.append(np.asarray(fn(params, chunk))[: min(bs, n - i)])
    return np.concatenate(out).astype(np.float32) if out else np.zeros((0, 3), np.float32)


# --------------------------------------------------------------------------------------------------- the run


def default_workdir(cfg: Config) -> Path:
    return Path("runs") / f"{cfg.name}-{cfg.train.task}"


def _host(tree):
    return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))


def evaluate_params(eval_step, params, batches: Iterator[dict], label_mean: np.ndarray, mesh: Mesh) -> dict:
    """Val loss, RMSE (x m, y m, theta rad -> deg) and skill (RMSE / mean-predictor RMSE) over all batches."""
    mu = replicate(jnp.asarray(label_mean, jnp.float32), mesh)
    totals = None
    for batch in batches:
        sums = eval_step(params, shard_batch(batch, mesh), mu)
        totals = sums if totals is None else jax.tree_util.tree_map(jnp.add, totals, sums)
    if totals is None:
        raise ConfigError("validation table is empty: check data.val_runs / the dataset's val split")
    t = _host(totals)
    n = max(float(t["count"]), 1.0)
    rmse = np.sqrt(t["se_sum"] / n)
    base = np.sqrt(t["mean_se_sum"] / n)
    return {"val_loss": float(t["loss_sum"] / n), "count": int(t["count"]),
            "val_rmse": {"x_m": float(rmse[0]), "y_m": float(rmse[1]), "theta_deg": float(np.degrees(rmse[2]))},
            "mean_rmse": {"x_m": float(base[0]), "y_m": float(base[1]), "theta_deg": float(np.degrees(base[2]))},
            "skill": {d: float(rmse[i] / base[i]) if base[i] > 0 else float("nan") for i, d in enumerate(DOFS)}}


class MetricsLog:
    """metrics.jsonl: one JSON object per line. On resume, lines past the resumed step are dropped (they get redone)."""

    def __init__(self, path: Path, resume_step: int, primary: bool):
        self.path, self.primary = path, primary
        if primary and path.exists():
            kept = []
            for line in path.read_text().splitlines():
                try:
                    rec = json.loads(line)
                except ValueError:
                    continue  # a half-written line from a kill
                if rec.get("step", 0) <= resume_step:
                    kept.append(line)
            path.write_text("".join(f"{k}\n" for k in kept))

    def write(self, record: dict) -> None:
        if self.primary:
            with self.path.open("a") as f:
                f.write(json.dumps(record) + "\n")

    def read(self) -> list[dict]:
        out = []
        if self.path.exists():
            for line in self.path.read_text().splitlines():
                try:
                    out.append(json.loads(line))
                except ValueError:
                    pass
        return out


def plot_loss_curve(records: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = [(r["step"], r["loss"]) for r in records if r.get("kind") == "train"]
    va = [(r["step"], r["val_loss"]) for r in records if r.get("kind") == "eval"]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    if tr:
        ax.plot(*zip(*tr), label="train loss (mean over log window)", lw=1)
    if va:
        ax.plot(*zip(*va), "o-", label="validation loss", lw=1.5)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("0.5 e^T W e")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _resolve_data(cfg: Config, data_root) -> Path:
    if data_root is not None:
        root = Path(data_root)
        if not root.is_dir():
            raise ConfigError(f"--data {root}: no such folder; point it at a dataset in the UTIAS layout")
        return root
    from . import synth

    return Path(synth.ensure_dataset(cfg.data))


def _label_dict(v) -> dict:
    return {"x_m": float(v[0]), "y_m": float(v[1]), "theta_rad": float(v[2])}


def train_and_evaluate(cfg: Config, workdir: str | Path | None = None, data_root: str | Path | None = None,
                       init_from: str | Path | None = None, progress: bool = True) -> dict:
    """Train `cfg.train.task` ("vo"|"loc") on the dataset, validating and checkpointing; return the summary dict.

    Rerunning on a workdir resumes from its latest checkpoint (or only rewrites the summary when training is over).
    `init_from` starts a fresh run from another workdir's best parameters (same architecture and input size).
    """
    from . import pipeline, sampling
    from .posegraph import PoseGraph

    t_start = time.time()
    t = cfg.train
    if t.task not in ("vo", "loc"):
        raise ConfigError(f"train.task: expected \"vo\" or \"loc\", got {t.task!r}")
    for key in ("max_steps", "eval_every", "checkpoint_every", "log_every", "batch_size"):
        if getattr(t, key) < 1:
            raise ConfigError(f"train.{key}: expected a positive integer, got {getattr(t, key)}")
    if len(t.loss_weights) != 3:
        raise ConfigError(f"train.loss_weights: expected 3 weights (x, y, theta), got {t.loss_weights}")
    maybe_initialize_distributed(cfg)
    mesh = make_mesh()
    ndev = mesh.devices.size
    for key, bs in (("train.batch_size", t.batch_size), ("eval.batch_size", cfg.eval.batch_size)):
        if bs % ndev:
            raise ConfigError(f"{key}={bs} is not divisible by the {ndev} devices; pick a multiple of {ndev}")
    primary = jax.process_index() == 0

    workdir = Path(workdir) if workdir is not None else default_workdir(cfg)
    cfg_path = workdir / "config.json"
    latest_dir = workdir / "checkpoints" / "latest"
    if cfg_path.exists() and latest_dir.is_dir() and any(p.name.isdigit() for p in latest_dir.iterdir()):
        # Only a workdir with a checkpoint pins its config; a run that failed before training did not.
        check_resumable(json.loads(cfg_path.read_text()), cfg, workdir)

    root = _resolve_data(cfg, data_root)
    graph = PoseGraph.from_dataset(root, check_images=cfg.data.check_images, drop_dangling=cfg.data.drop_dangling)
    train_table, val_table = sampling.task_tables(graph, cfg)
    if len(train_table) < t.batch_size:
        raise ConfigError(f"training table has {len(train_table)} pairs, fewer than train.batch_size="
                          f"{t.batch_size}; lower the batch size or add training runs")
    if len(val_table) == 0:
        raise ConfigError("validation table is empty: check data.val_runs / the dataset's val split")
    label_mean = sampling.labels(train_table).astype(np.float64).mean(axis=0)
    workdir.mkdir(parents=True, exist_ok=True)
    if primary:
        cfg_path.write_text(cfg.to_json())

    model = create_model(cfg)
    init = None
    if init_from is not None:
        _, init, src_cfg = load(init_from)
        if (src_cfg.model != cfg.model):
            raise ConfigError(f"--init-from {init_from}: its [model] section differs from this config's; "
                              "initialise only from a network of the same architecture")
    state = create_train_state(cfg, model, init)
    ckpt = Checkpoints(workdir)
    es = {"best_val_loss": None, "best_step": -1, "evals_since_best": 0, "stopped_early": False,
          "best_eval": None}
    resumed = ckpt.restore(ckpt.latest, _host(_state_tree(state)))
    if resumed is not None:
        tree, meta = resumed
        state = state.replace(step=jnp.asarray(tree["step"], jnp.int32), params=tree["params"],
                              opt_state=tree["opt_state"], rng=jnp.asarray(tree["rng"]))
        es.update(meta["early_stopping"])
    start_step = int(state.step)
    state = replicate(state, mesh)

    log = MetricsLog(workdir / "metrics.jsonl", start_step, primary)
    num_params = count_params(state.params)
    where = "resuming at step %d" % start_step if start_step else "fresh"
    if primary:
        print(f"[train] {cfg.name} {t.task}: {len(train_table)} train / {len(val_table)} val pairs, {num_params:,} "
              f"params, {ndev} device(s), data {root}, workdir {workdir} ({where})", flush=True)

    train_step = jax.jit(make_train_step(t.loss_weights), donate_argnums=(0,))
    eval_step = jax.jit(make_eval_step(model.apply, t.loss_weights))
    pipe = pipeline.Pipeline(graph, cfg)
    schedule = make_schedule(cfg)

    def meta() -> dict:
        return {"early_stopping": es, "config": cfg.to_dict()}

    def run_eval(step: int) -> dict:
        ev = evaluate_params(eval_step, state.params, pipe.eval_batches(val_table, t.max_eval_samples),
                             label_mean, mesh)
        improved = es["best_val_loss"] is None or ev["val_loss"] < es["best_val_loss"]
        if improved:
            es.update(best_val_loss=ev["val_loss"], best_step=step, evals_since_best=0, best_eval=ev)
            ckpt.save(ckpt.best, step, _state_tree(state), meta())
        else:
            es["evals_since_best"] += 1
            if es["evals_since_best"] >= t.patience:
                es["stopped_early"] = True
        log.write({"kind": "eval", "step": step, **{k: ev[k] for k in ("val_loss", "val_rmse", "skill")},
                   "best": improved, "time_s": round(time.time() - t_start, 3)})
        return ev

    pending: list[tuple[int, dict]] = []  # device metrics not yet fetched (fetching every step would stall a GPU)
    window: list[dict] = []
    train_time = 0.0
    steps_timed = 0
    last_ev = None
    last_loss = float("nan")

    def flush(step_now: int) -> None:
        """Fetch queued metrics, stop on the first non-finite loss, write a train line per log window."""
        nonlocal pending, window, last_loss
        fetched = jax.device_get([m for _, m in pending])
        for (s, _), m in zip(pending, fetched):
            if not np.isfinite(m["loss"]):
                good = ckpt.latest.latest_step()
                log.write({"kind": "diverged", "step": s, "loss": float(m["loss"])})
                raise TrainingDiverged(
                    f"training diverged: loss is {float(m['loss'])} at step {s} ({workdir}); the last good "
                    f"checkpoint is step {good if good is not None else 'none'}; lower train.learning_rate "
                    f"(now {t.learning_rate}) or check the labels")
            window.append({k: float(v) for k, v in m.items()})
            last_loss = window[-1]["loss"]
        pending = []
        if window and (step_now % t.log_every == 0 or step_now == t.max_steps):
            rec = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
            rate = t.batch_size * steps_timed / train_time if train_time > 0 else 0.0
            log.write({"kind": "train", "step": step_now, **rec, "lr": float(schedule(step_now - 1)),
                       "samples_per_s": round(rate, 2), "time_s": round(time.time() - t_start, 3)})
            window = []

    bar = None
    try:
        done = es["stopped_early"] or start_step >= t.max_steps
        if not done:
            from tqdm import tqdm

            bar = tqdm(total=t.max_steps, initial=start_step, desc=f"train {t.task}", unit="step",
                       disable=not (progress and primary), dynamic_ncols=True, mininterval=1.0)
            step = start_step
            t_mark = None
            for step_idx, batch in pipe.train_batches(train_table, start_step, t.max_steps - start_step):
                state, metrics = train_step(state, shard_batch(batch, mesh))
                pending.append((step_idx, metrics))
                step = step_idx + 1
                is_eval = step % t.eval_every == 0 or step == t.max_steps
                is_ckpt = step % t.checkpoint_every == 0 or step == t.max_steps
                if step % t.log_every == 0 or is_eval or is_ckpt:
                    jax.block_until_ready(metrics["loss"])
                    now = time.time()
                    # The first window includes compilation: time from the first completed step instead.
                    if t_mark is not None:
                        train_time += now - t_mark
                        steps_timed += len(pending)
                    t_mark = now
                    flush(step)
                    rate = t.batch_size * steps_timed / train_time if train_time > 0 else 0.0
                    bar.set_postfix(loss=f"{last_loss:.4g}",
                                    samples_s=f"{rate:.0f}", refresh=False)
                bar.update(1)
                if is_eval:
                    t_eval = time.time()
                    last_ev = run_eval(step)
                    bar.set_postfix(val_loss=f"{last_ev['val_loss']:.4g}",
                                    skill="/".join(f"{last_ev['skill'][d]:.2f}" for d in DOFS), refresh=False)
                    if t_mark is not None:
                        t_mark += time.time() - t_eval  # validation time is not training throughput
                if is_ckpt or es["stopped_early"]:
                    t_ck = time.time()
                    ckpt.save(ckpt.latest, step, _state_tree(state), meta())
                    if t_mark is not None:
                        t_mark += time.time() - t_ck
                if es["stopped_early"]:
                    if primary:
                        bar.write(f"[train] early stop at step {step}: no validation improvement in "
                                  f"{t.patience} evaluations (best step {es['best_step']})")
                    break
            bar.close()
            bar = None
        final = es.get("best_eval")
        if final is not None and 0 < t.max_eval_samples < len(val_table):
            # Model selection used a fixed subset; report the best parameters on the whole validation table.
            best_tree, _ = ckpt.restore(ckpt.best, _host(_state_tree(state)))
            final = evaluate_params(eval_step, replicate(best_tree["params"], mesh), pipe.eval_batches(val_table),
                                    label_mean, mesh)
        summary = _summary(cfg, workdir, root, es, final, state, num_params, len(train_table), len(val_table),
                           label_mean, ndev, t_start, train_time, steps_timed, start_step)
        if primary:
            (workdir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
            try:
                plot_loss_curve(log.read(), workdir / "loss_curve.png", f"{cfg.name} {t.task}")
            except Exception as e:  # a plotting failure must not lose a finished run
                print(f"[train] warning: loss curve not written ({e})", file=sys.stderr)
            print(format_summary(summary), flush=True)
        return summary
    finally:
        if bar is not None:
            bar.close()
        pipe.close()
        ckpt.close()


def _summary(cfg, workdir, root, es, final, state, num_params, n_train, n_val, label_mean, ndev, t_start,
             train_time, steps_timed, start_step) -> dict:
    best = final or {}
    return {
        "config": cfg.name, "task": cfg.train.task, "workdir": str(Path(workdir).resolve()), "data": str(root),
        "steps": int(state.step), "resumed_from_step": start_step, "best_step": es["best_step"],
        "stopped_early": es["stopped_early"],
        "val_loss": best.get("val_loss"), "val_rmse": best.get("val_rmse"), "skill": best.get("skill"),
        "mean_predictor_val_rmse": best.get("mean_rmse"), "val_samples_evaluated": best.get("count"),
        "best_val_loss_selection": es["best_val_loss"],
        "train_label_mean": _label_dict(label_mean),
        "train_pairs": n_train, "val_pairs": n_val, "num_params": num_params, "devices": ndev,
        "batch_size": cfg.train.batch_size,
        "samples_per_s": round(cfg.train.batch_size * steps_timed / train_time, 2) if train_time > 0 else None,
        "wall_s": round(time.time() - t_start, 2), "backend": jax.default_backend(),
    }


def format_summary(s: dict) -> str:
    lines = [f"[train] done: {s['config']} {s['task']}, {s['steps']} steps (best {s['best_step']}"
             f"{', stopped early' if s['stopped_early'] else ''}), {s['wall_s']:.0f} s wall, "
             f"{s['samples_per_s'] or 0:.0f} samples/s"]
    if s.get("val_rmse"):
        r, k = s["val_rmse"], s["skill"]
        lines.append(f"[train] val RMSE x {r['x_m']:.3f} m, y {r['y_m']:.3f} m, theta {r['theta_deg']:.2f} deg; "
                     f"skill (RMSE / mean-predictor RMSE) x {k['x']:.2f}, y {k['y']:.2f}, theta {k['theta']:.2f}")
    lines.append(f"[train] workdir {s['workdir']} (summary.json, metrics.jsonl, loss_curve.png, checkpoints/)")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------- CLI


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deepmel_jax.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="default", help="config name in configs/ or a TOML path (default: default)")
    p.add_argument("--task", choices=("vo", "loc"), help="label table: VO (adjacent keyframes) or localization "
                   "(default: the config's train.task)")
    p.add_argument("--data", help="dataset root in the UTIAS layout (default: the config's synthetic preset, "
                   "generated once into ~/.cache/deepmel-jax/synth or $DEEPMEL_CACHE)")
    p.add_argument("--workdir", help="output folder (default: runs/<config>-<task>); an existing one is resumed")
    p.add_argument("--init-from", help="start from another workdir's best parameters (e.g. loc from VO)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. --set train.max_steps=100 (repeatable)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)

    from . import xla

    xla.configure_cpu_flags()
    try:
        overrides = list(args.set) + ([f'train.task="{args.task}"'] if args.task else [])
        cfg = load_config(args.config, overrides)
        train_and_evaluate(cfg, args.workdir, data_root=args.data, init_from=args.init_from,
                           progress=not args.no_progress)
    except DeepMELError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
