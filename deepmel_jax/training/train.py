"""Training a DeepMEL network (VO or localization): jitted Adam steps, validation, early stopping, orbax checkpoints.

`train_and_evaluate(cfg, workdir)` owns the loop and the workdir; the CLI (`python -m deepmel_jax.train`) only parses
arguments; devices.py holds the mesh and multi-process plumbing, control.py the run control it shares with the
refinement's trainer (refine.py): the lock, the pinned config, signals, divergence, the summary, throughput.
Reruns resume; a run is a pure function of (config, data), so a killed run rerun ends identically. A run holds its
workdir's lock for its life, and SIGINT/SIGTERM stop it after a checkpoint at the current step.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh
from tqdm import tqdm

from .. import atomic, cpu
from ..config import Config
from ..config import validate as validate_config
from ..data import sampling, workdirs
from ..data.pipeline import Pipeline, eval_indices, eval_subset, train_indices
from ..data.posegraph import PoseGraph, dataset_fingerprint
from ..data.workdirs import MetricsLog, default_workdir
from ..errors import ConfigError
from ..evaluation import report
from ..nets import inference, metrics
from ..nets.checkpoints import Checkpoints
from ..nets.loss import gaussian_nll, pose_loss, squared_errors
from ..nets.model import DeepMEL, count_params, init_params, model_from_config
from . import control
from .control import Interrupted, StopRequest, Throughput, TrainingDiverged, stop_signals, workdir_lock
from .devices import local_rows, make_mesh_for, replicate, shard_batch, sync_processes
from .optimizer import make_optimizer, make_schedule

DOFS = metrics.SKILL_KEYS


_clock = time.monotonic  # train.max_minutes' clock (a test steps it)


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


def create_train_state(cfg: Config, model: DeepMEL, params=None, label_variance=None) -> TrainState:
    """A fresh state: parameters initialised from train.seed (or the given ones), Adam state zero, step 0.

    label_variance [3] (x m^2, y m^2, theta rad^2), with model.variance_head: its log starts the head's bias, so
    the predicted variance starts at the mean predictor's error (the labels' spread) instead of 1 m^2 and 1 rad^2,
    which it would take thousands of Adam steps to come down from. Nothing else depends on it.
    """
    key = jax.random.key(cfg.train.seed)
    if params is None:
        params = init_params(model, jax.random.fold_in(key, 0x1417), cfg.data.image_height, cfg.data.image_width)
        if label_variance is not None and "log_var" in params["params"]:
            head = dict(params["params"]["log_var"])
            head["bias"] = jnp.log(jnp.maximum(jnp.asarray(label_variance, jnp.float32), 1e-12))
            params = {**params, "params": {**params["params"], "log_var": head}}
    tx = make_optimizer(cfg)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        opt_state=tx.init(params),
        rng=jax.random.key_data(key),
        apply_fn=model.apply,
        tx=tx,
    )


# --------------------------------------------------------------------------------------------------- steps


def task_loss_weights(cfg: Config) -> list[float]:
    """The loss's W for the task being trained: train.vo_loss_weights for the VO network when set, else
    train.loss_weights (the paper uses one W for both networks)."""
    t = cfg.train
    return list(t.vo_loss_weights) if t.task == "vo" and t.vo_loss_weights else list(t.loss_weights)


def make_train_step(loss_weights, variance_head: bool = False):
    """The update `(state, batch) -> (state, metrics)`; dropout key = fold_in(run key, step), so a step is repeatable.

    variance_head (model.variance_head): the loss adds the log-variance head's Gaussian NLL of the detached squared
    errors, logged as "nll"; "loss" stays the pose loss.
    """
    weights = tuple(float(w) for w in loss_weights)

    def train_step(state: TrainState, batch):
        dropout_key = jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step)

        def loss_fn(params):  # (the loss differentiated, the step's logged losses)
            out = state.apply_fn(
                params, batch["images"], train=True, with_variance=variance_head, rngs={"dropout": dropout_key}
            )
            pred, log_var = out if variance_head else (out, None)
            pose = pose_loss(pred, batch["labels"], weights, batch["mask"])
            if not variance_head:
                return pose, {"loss": pose}
            nll = gaussian_nll(log_var, jax.lax.stop_gradient(squared_errors(pred, batch["labels"])), batch["mask"])
            return pose + nll, {"loss": pose, "nll": nll}

        (_, logged), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        updates, opt_state = state.tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        # grad_norm rides on the g^2 that Adam computes anyway. The parameter norm is logged at validation
        # (validate): in the step, it and the update's norm each cost another pass over all parameters (measured,
        # see docs/experiments.md, 2026-12-15, the parameter norm).
        metrics = {**logged, "grad_norm": optax.tree.norm(grads)}
        return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics

    return train_step


# --------------------------------------------------------------------------------------------------- resuming


def _state_tree(state: TrainState) -> dict:
    return {"step": state.step, "params": state.params, "opt_state": state.opt_state, "rng": state.rng}


# Fields that may change between a run and its resumption: they do not change what is computed.
_RESUMABLE_DIFFS = {
    "train.max_steps",
    "train.max_minutes",
    "train.patience",
    "train.log_every",
    "train.checkpoint_every",
    "train.final_eval_samples",
    "data.path",
    "data.cache_dir",
    "data.check_images",
    "name",
}
# ... and sections that do not either ([train.refine] is the refinement's)
_RESUMABLE_SECTIONS = ("pipeline.", "eval.", "distributed.", "train.refine.")


def check_resumable(workdir: Path, cfg: Config) -> None:
    """A workdir with a checkpoint resumes only under the config it was trained with, but for _RESUMABLE_DIFFS."""
    free = set(_RESUMABLE_DIFFS)
    if cfg.train.lr_schedule != "constant":
        free.discard("train.max_steps")  # the cosine decay is laid out over max_steps
    control.check_resumable(workdir, cfg, lambda k: k not in free and not k.startswith(_RESUMABLE_SECTIONS))


# --------------------------------------------------------------------------------------------------- validation


def evaluate_params(
    evaluator, params, batches: Iterable[dict], table: np.ndarray, label_mean: np.ndarray, loss_weights, mesh: Mesh
) -> dict:
    """Val loss, RMSE (x m, y m, theta deg), mean-predictor RMSE and skill of `params` over every row of `table`
    (`batches`: its padded eval batches)."""
    if len(table) == 0:
        raise ConfigError("validation table is empty: check data.val_runs / the dataset's val split")
    res = inference.run_table(
        evaluator, params, batches, np.zeros(len(table), np.int32), 1, put=lambda b: shard_batch(b, mesh)
    )
    mean_sq = metrics.mean_predictor_sums(label_mean, sampling.labels(table))
    fig = metrics.summarize_sums(res.sq_sums[0], mean_sq[0], res.counts[0])
    return {
        "val_loss": metrics.weighted_loss(res.sq_sums[0], res.counts[0], loss_weights),
        "count": fig["n"],
        "val_rmse": fig["rmse"],
        "mean_rmse": fig["mean_predictor_rmse"],
        "skill": fig["skill"],
    }


@dataclass
class EarlyStopping:
    """Early stopping on validation loss: the best step so far and the evaluations since; saved in checkpoint meta."""

    best_val_loss: float | None = None
    best_step: int = -1
    evals_since_best: int = 0
    stopped_early: bool = False
    best_eval: dict | None = None

    def update(self, ev: dict, step: int, patience: int) -> bool:
        """Record an evaluation; True when it is the best so far."""
        if self.best_val_loss is None or ev["val_loss"] < self.best_val_loss:
            self.best_val_loss, self.best_step, self.evals_since_best, self.best_eval = ev["val_loss"], step, 0, ev
            return True
        self.evals_since_best += 1
        self.stopped_early = self.evals_since_best >= patience
        return False


def batch_vertices(rows: np.ndarray, limit: int = 4) -> str:
    """'(1, 3) -> (0, 5), ... and 6 more': the (run, pose) vertices of label-table rows, for messages."""
    shown = ", ".join(f"({r['src_run']}, {r['src_pose']}) -> ({r['tgt_run']}, {r['tgt_pose']})" for r in rows[:limit])
    return shown + (f" and {len(rows) - limit} more" if len(rows) > limit else "")


def check_batch_labels(run: "Run", step: int, labels: np.ndarray) -> None:
    """A non-finite label stops training before the step runs, naming the rows' vertices (their labels are wrong)."""
    bad = ~np.all(np.isfinite(labels), axis=1)
    if bad.any():
        rows = run.train_rows(step)[bad]
        run.log.write(
            {
                "kind": "bad_labels",
                "step": step,
                "vertices": [[int(r[k]) for k in ("src_run", "src_pose", "tgt_run", "tgt_pose")] for r in rows],
            }
        )
        raise TrainingDiverged(
            f"training stopped at step {step} ({run.workdir}): non-finite label(s) for (src run, pose) -> "
            f"(tgt run, pose) {batch_vertices(rows)}; the last good checkpoint is step {run.last_checkpoint()}; "
            "fix those vertices' transforms in the dataset"
        )


# --------------------------------------------------------------------------------------------------- the run


@dataclass
class Run:
    """What one training run holds while it runs: the data, the state, and the workdir's writers."""

    cfg: Config
    workdir: Path
    root: Path
    graph: PoseGraph
    train_table: np.ndarray
    val_table: np.ndarray
    label_mean: np.ndarray
    mesh: Mesh
    model: DeepMEL
    state: TrainState
    start_step: int
    ckpt: Checkpoints
    pipe: Pipeline
    log: MetricsLog
    es: EarlyStopping
    primary: bool
    t_start: float
    throughput: Throughput
    evaluator: Any = None
    window: list = field(default_factory=list)  # fetched train metrics of the current log window (saved in meta)
    last_loss: float = float("nan")
    out_of_time: bool = False  # this session's loop ended at train.max_minutes

    @property
    def done(self) -> bool:
        return self.es.stopped_early or self.start_step >= self.cfg.train.max_steps

    def meta(self) -> dict:
        es = {
            k: getattr(self.es, k)
            for k in ("best_val_loss", "best_step", "evals_since_best", "stopped_early", "best_eval")
        }
        return {"early_stopping": es, "log_window": self.window, "config": self.cfg.to_dict()}

    def train_rows(self, step: int) -> np.ndarray:
        """The training-table rows batch `step` is made of (before augmentation)."""
        t = self.cfg.train
        return self.train_table[train_indices(len(self.train_table), t.batch_size, t.seed, step)]

    def last_checkpoint(self) -> int | str:
        step = self.ckpt.latest.latest_step()
        return step if step is not None else "none"

    def close(self) -> None:
        self.pipe.close()
        self.ckpt.close()


def initial_state(cfg: Config, model: DeepMEL, init_from, label_variance=None) -> TrainState:
    """A fresh state, from train.seed or from another workdir's best parameters (same architecture only);
    label_variance: see create_train_state."""
    init = None
    if init_from is not None:
        _, init, src_cfg = inference.load(init_from)
        if src_cfg.model != cfg.model:
            raise ConfigError(
                f"--init-from {init_from}: its [model] section differs from this config's; "
                "initialise only from a network of the same architecture"
            )
    return create_train_state(cfg, model, init, label_variance)


def resume(state: TrainState, ckpt: Checkpoints, es: EarlyStopping) -> tuple[TrainState, list]:
    """The newest readable latest checkpoint's state, early-stopping record and log window if the workdir has one,
    else (`state`, []). Unreadable newer steps are set aside (with a warning) and best steps past it dropped: the
    resumed run computes those steps again."""
    resumed = ckpt.restore(
        ckpt.latest, jax.tree_util.tree_map(np.asarray, jax.device_get(_state_tree(state))), set_aside=True
    )
    if resumed is None:
        return state, []
    tree, meta = resumed
    for k, v in meta["early_stopping"].items():
        setattr(es, k, v)
    ckpt.discard_after(ckpt.best, int(tree["step"]))
    return state.replace(
        step=jnp.asarray(tree["step"], jnp.int32),
        params=tree["params"],
        opt_state=tree["opt_state"],
        rng=jnp.asarray(tree["rng"]),
    ), meta.get("log_window", [])


def setup_run(cfg: Config, mesh: Mesh, workdir: Path, data_root, init_from) -> Run:
    """Read the data, build or resume the state; write config.json. Nothing trains yet."""
    t_start = time.time()
    primary = jax.process_index() == 0
    cfg_path = workdir / workdirs.CONFIG_FILE
    check_resumable(workdir, cfg)

    if not primary:
        sync_processes("deepmel dataset")  # process 0 generates a missing synthetic preset; the others then read it
    root = workdirs.data_root(cfg, data_root)
    if primary:
        sync_processes("deepmel dataset")
    graph = PoseGraph.from_dataset(root, check_images=cfg.data.check_images, drop_dangling=cfg.data.drop_dangling)
    workdirs.check_image_size(cfg, graph, "the config")
    train_table, val_table = sampling.task_tables(graph, cfg)
    if len(train_table) < cfg.train.batch_size:
        raise ConfigError(
            f"training table has {len(train_table)} pairs, fewer than train.batch_size="
            f"{cfg.train.batch_size}; lower the batch size or add training runs"
        )
    if len(val_table) == 0:
        raise ConfigError("validation table is empty: check data.val_runs / the dataset's val split")
    model = create_model(cfg)
    train_labels = sampling.labels(train_table).astype(np.float64)
    state = initial_state(cfg, model, init_from, train_labels.var(axis=0))
    workdir.mkdir(parents=True, exist_ok=True)
    if primary:
        atomic.write_text(cfg_path, cfg.to_json())
    ckpt = Checkpoints(workdir)
    es = EarlyStopping()
    try:
        state, window = resume(state, ckpt, es)
    except BaseException:
        ckpt.close()
        raise
    start_step = int(state.step)
    return Run(
        cfg=cfg,
        workdir=workdir,
        root=root,
        graph=graph,
        train_table=train_table,
        val_table=val_table,
        label_mean=train_labels.mean(axis=0),
        mesh=mesh,
        model=model,
        state=replicate(state, mesh),
        start_step=start_step,
        ckpt=ckpt,
        pipe=Pipeline(graph, cfg, lambda batch_size: local_rows(mesh, batch_size)),
        log=MetricsLog(workdir / workdirs.METRICS_FILE, start_step, primary),
        es=es,
        primary=primary,
        t_start=t_start,
        throughput=Throughput(cfg.train.batch_size),
        evaluator=inference.model_evaluator(model, 1, cfg.eval.symmetric),
        window=window,
    )


def say(run: Run, text: str) -> None:
    if run.primary:
        tqdm.write(text)


_param_norm = jax.jit(optax.tree.norm)


def validate(run: Run, step: int) -> dict:
    """Evaluate on the (bounded) validation table, keep the best parameters, log the evaluation."""
    t = run.cfg.train
    table = eval_subset(run.val_table, t.max_eval_samples)
    ev = evaluate_params(
        run.evaluator,
        run.state.params,
        run.pipe.eval_batches(table),
        table,
        run.label_mean,
        task_loss_weights(run.cfg),
        run.mesh,
    )
    improved = run.es.update(ev, step, t.patience)
    if improved:
        run.ckpt.save(run.ckpt.best, step, _state_tree(run.state), run.meta())
    run.log.write(
        {
            "kind": "eval",
            "step": step,
            **{k: ev[k] for k in ("val_loss", "val_rmse", "skill")},
            "param_norm": float(_param_norm(run.state.params)),
            "best": improved,
            "time_s": round(time.time() - run.t_start, 3),
        }
    )
    return ev


def flush_metrics(run: Run, pending: list[tuple[int, dict]], step_now: int, schedule, last: bool = False) -> None:
    """Fetch queued step metrics, stop on the first non-finite loss or norm, write a train line per log window
    (and for the partial window of the `last` step)."""
    t = run.cfg.train
    for (s, _), m in zip(pending, jax.device_get([m for _, m in pending])):
        bad = sorted((k for k, v in m.items() if not np.isfinite(v)), key=lambda k: k != "loss")  # loss first
        if bad:
            run.log.write({"kind": "diverged", "step": s, "loss": float(m["loss"])})
            raise TrainingDiverged(
                f"training diverged: {bad[0]} is {float(m[bad[0]])} at step {s} ({run.workdir}), batch (src run, "
                f"pose) -> (tgt run, pose) {batch_vertices(run.train_rows(s))}; the last good checkpoint is step "
                f"{run.last_checkpoint()}; lower train.learning_rate (now {t.learning_rate}) or check the labels"
            )
        run.window.append({k: float(v) for k, v in m.items()})
        run.last_loss = run.window[-1]["loss"]
    pending.clear()
    if run.window and (step_now % t.log_every == 0 or step_now == t.max_steps or last):
        rec = {k: float(np.mean([w[k] for w in run.window])) for k in run.window[0]}
        rate = run.throughput.samples_per_s
        run.log.write(
            {
                "kind": "train",
                "step": step_now,
                **rec,
                "lr": float(schedule(step_now - 1)),
                "samples_per_s": round(rate or 0.0, 2),
                "time_s": round(time.time() - run.t_start, 3),
            }
        )
        run.window = []


def train_loop(run: Run, progress: bool, stop: StopRequest | None = None) -> None:
    """Steps start_step .. max_steps: update, log, validate every eval_every, checkpoint, stop early or at
    train.max_minutes (validated and checkpointed as at max_steps); on a stop request (stop_signals) checkpoint the
    current step and raise Interrupted."""
    t = run.cfg.train
    t0 = _clock()
    train_step = jax.jit(make_train_step(task_loss_weights(run.cfg), run.cfg.model.variance_head), donate_argnums=(0,))
    schedule = make_schedule(run.cfg)
    pending: list[tuple[int, dict]] = []  # device metrics not yet fetched (fetching every step would stall a GPU)
    with tqdm(
        total=t.max_steps,
        initial=run.start_step,
        desc=f"train {t.task}",
        unit="step",
        disable=not (progress and run.primary),
        dynamic_ncols=True,
        mininterval=1.0,
    ) as bar:
        for step_idx, batch in run.pipe.train_batches(run.train_table, run.start_step, t.max_steps - run.start_step):
            check_batch_labels(run, step_idx, batch["labels"])
            run.state, step_metrics = train_step(run.state, shard_batch(batch, run.mesh))
            pending.append((step_idx, step_metrics))
            step = step_idx + 1
            run.out_of_time = t.max_minutes > 0 and _clock() - t0 >= 60.0 * t.max_minutes
            is_eval = step % t.eval_every == 0 or step == t.max_steps or run.out_of_time
            is_ckpt = step % t.checkpoint_every == 0 or step == t.max_steps or run.out_of_time
            if step % t.log_every == 0 or is_eval or is_ckpt:
                jax.block_until_ready(step_metrics["loss"])
                run.throughput.mark(len(pending))
                flush_metrics(run, pending, step, schedule, last=run.out_of_time)
                bar.set_postfix(
                    loss=f"{run.last_loss:.4g}", samples_s=f"{run.throughput.samples_per_s or 0:.0f}", refresh=False
                )
            bar.update(1)
            if is_eval:
                with run.throughput.paused():
                    ev = validate(run, step)
                bar.set_postfix(
                    val_loss=f"{ev['val_loss']:.4g}",
                    skill="/".join(f"{ev['skill'][d]:.2f}" for d in DOFS),
                    refresh=False,
                )
            stopping = stop is not None and stop.signum is not None
            if stopping:
                flush_metrics(run, pending, step, schedule)  # a NaN is reported, not saved; the window is kept
            if is_ckpt or run.es.stopped_early or stopping:
                with run.throughput.paused():
                    run.ckpt.save(run.ckpt.latest, step, _state_tree(run.state), run.meta())
            if run.es.stopped_early:
                say(
                    run,
                    f"[train] early stop at step {step}: no validation improvement in {t.patience} "
                    f"evaluations (best step {run.es.best_step})",
                )
                break
            if run.out_of_time:
                say(
                    run,
                    f"[train] train.max_minutes={t.max_minutes:g} reached at step {step}: validated and "
                    f"checkpointed; rerun the same command to train another {t.max_minutes:g} min",
                )
                break
            if stopping:
                raise Interrupted.at(stop.signum, step, run.workdir / "checkpoints" / "latest")


def counted(batches: Iterable[dict], n: int, batch_size: int, bar) -> Iterator[dict]:
    """The eval batches of an n-row table, advancing `bar` by each batch's valid rows of the global batch (a process
    holds only its own rows of each)."""
    for i, batch in enumerate(batches):
        bar.update(int(eval_indices(n, batch_size, i)[1].sum()))
        yield batch


def final_evaluation(run: Run, progress: bool) -> dict | None:
    """The best parameters' figures for the summary: the selection's own evaluation, or a new one on the
    validation rows train.final_eval_samples asks for (-1: as selection did; 0: every row; N: N rows)."""
    t = run.cfg.train
    best = run.es.best_eval
    n_final = t.max_eval_samples if t.final_eval_samples == -1 else t.final_eval_samples
    table = eval_subset(run.val_table, n_final)
    if best is None or len(table) == best["count"]:
        return best
    say(
        run,
        f"[train] final evaluation of the best parameters (step {run.es.best_step}) on {len(table):,} "
        f"validation pairs (train.final_eval_samples={t.final_eval_samples})",
    )
    best_tree, _ = run.ckpt.restore(
        run.ckpt.best, jax.tree_util.tree_map(np.asarray, jax.device_get(_state_tree(run.state)))
    )
    with tqdm(
        total=len(table),
        desc="final eval",
        unit="pair",
        disable=not (progress and run.primary),
        dynamic_ncols=True,
        mininterval=1.0,
    ) as bar:
        batches = counted(run.pipe.eval_batches(table), len(table), run.cfg.eval.batch_size, bar)
        return evaluate_params(
            run.evaluator,
            replicate(best_tree["params"], run.mesh),
            batches,
            table,
            run.label_mean,
            task_loss_weights(run.cfg),
            run.mesh,
        )


def make_summary(run: Run, final: dict | None) -> dict:
    best, cfg = final or {}, run.cfg
    rate = run.throughput.samples_per_s
    return {
        "config": cfg.name,
        "task": cfg.train.task,
        "workdir": str(run.workdir.resolve()),
        "data": str(run.root),
        "data_fingerprint": dataset_fingerprint(run.root),
        "steps": int(run.state.step),
        "resumed_from_step": run.start_step,
        "best_step": run.es.best_step,
        "stopped_early": run.es.stopped_early,
        "time_budget_reached": run.out_of_time,
        "val_loss": best.get("val_loss"),
        "val_rmse": best.get("val_rmse"),
        "skill": best.get("skill"),
        "mean_predictor_val_rmse": best.get("mean_rmse"),
        "val_samples_evaluated": best.get("count"),
        "best_val_loss_selection": run.es.best_val_loss,
        "train_label_mean": workdirs.label_dict(run.label_mean),
        "train_pairs": len(run.train_table),
        "val_pairs": len(run.val_table),
        "num_params": count_params(run.state.params),
        "devices": int(run.mesh.devices.size),
        "batch_size": cfg.train.batch_size,
        "samples_per_s": round(rate, 2) if rate else None,
        "wall_s": round(time.time() - run.t_start, 2),
        "backend": jax.default_backend(),
        "device_kind": jax.devices()[0].device_kind,
        **cpu.this_cpu().record(),
        # data.skip_bad_images: the unreadable images met and the samples dropped for them (this session)
        "bad_images": [b.to_json() for b in run.pipe.bad_images],
        "skipped_samples": run.pipe.skipped_samples,
    }


def write_summary(run: Run, summary: dict) -> None:
    """summary.json and loss_curve.png (process 0 only); a plotting failure never loses a finished run."""
    if not run.primary:
        return
    title = f"{run.cfg.name} {run.cfg.train.task}"
    control.write_summary(
        run.workdir, summary, format_summary(summary), lambda path: report.plot_loss_curve(run.log.read(), path, title)
    )


def train_and_evaluate(
    cfg: Config,
    workdir: str | Path | None = None,
    data_root: str | Path | None = None,
    init_from: str | Path | None = None,
    progress: bool = True,
) -> dict:
    """Train `cfg.train.task` ("vo"|"loc") on the dataset, validating and checkpointing; return the summary dict.

    Rerunning on a workdir resumes from its latest checkpoint (or only rewrites the summary when training is over).
    `init_from` starts a fresh run from another workdir's best parameters (same architecture and input size).
    """
    validate_config(cfg)  # a Config built in code has not been through load_config's check
    mesh = make_mesh_for(cfg)
    workdir = Path(workdir) if workdir is not None else default_workdir(cfg)
    with (
        workdir_lock(workdir, jax.process_index()),
        contextlib.closing(setup_run(cfg, mesh, workdir, data_root, init_from)) as run,
    ):
        where = f"resuming at step {run.start_step}" if run.start_step else "fresh"
        say(
            run,
            f"[train] {cfg.name} {cfg.train.task}: {len(run.train_table)} train / {len(run.val_table)} val "
            f"pairs, {count_params(run.state.params):,} params, {run.mesh.devices.size} device(s), data "
            f"{run.root}, workdir {run.workdir} ({where})",
        )
        if not run.done:
            with stop_signals() as stop:
                train_loop(run, progress, stop)
        summary = make_summary(run, final_evaluation(run, progress))
        write_summary(run, summary)
        return summary


def format_summary(s: dict) -> str:
    lines = [
        f"[train] done: {s['config']} {s['task']}, {s['steps']} steps (best {s['best_step']}"
        f"{', stopped early' if s['stopped_early'] else ''}), {s['wall_s']:.0f} s wall, "
        f"{s['samples_per_s'] or 0:.0f} samples/s"
    ]
    if s.get("val_rmse"):
        r, k = s["val_rmse"], s["skill"]
        lines.append(
            f"[train] val RMSE x {r['x_m']:.3f} m, y {r['y_m']:.3f} m, theta {r['theta_deg']:.2f} deg; "
            f"skill (RMSE / mean-predictor RMSE) x {k['x']:.2f}, y {k['y']:.2f}, theta {k['theta']:.2f} "
            f"({s['val_samples_evaluated']} val pairs)"
        )
    lines.append(f"[train] workdir {s['workdir']} (summary.json, metrics.jsonl, loss_curve.png, checkpoints/)")
    return "\n".join(lines)
