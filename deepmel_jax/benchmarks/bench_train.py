"""`python -m deepmel_jax.bench train [--vs-torch]`: samples/s of the real jitted update step per size, batch, dtype.

Each figure runs in a fresh subprocess (XLA_FLAGS apply before JAX starts; peak RSS is the figure's own) on random
uint8 batches already in memory: it times train.make_train_step's update only (no input pipeline, no validation),
after compilation, which is reported apart. --vs-torch alternates each figure with the PyTorch twin at its best.
--loop adds, per figure, the real training loop (train.train_and_evaluate on the config's data: input pipeline,
augmentation, label checks, metrics) for --loop-steps steps, and its rate as a fraction of the bare step's.
"""

from __future__ import annotations

import argparse
import functools
import json
import os

from ..xla import FAST_CPU_FLAGS
from . import harness

FLAG_SETS = {
    "onednn": FAST_CPU_FLAGS,  # what deepmel_jax.xla applies
    "xla-default": "",
    "onednn-keep-ynn": "--xla_cpu_experimental_onednn_custom_call=true --xla_cpu_use_xnnpack=false",
}


def _config(spec: dict):
    from ..config import load_config

    cfg = load_config(spec["config"], list(spec.get("set", [])) + [f'model.dtype="{spec["dtype"]}"'])
    cfg.train.batch_size = int(spec["batch"])
    return cfg


def _batch(b: int, h: int, w: int):
    import numpy as np

    rng = np.random.default_rng(0)
    return {
        "images": rng.integers(0, 256, (b, h, w, 12), dtype=np.uint8),
        "labels": (0.1 * rng.normal(size=(b, 3))).astype(np.float32),
        "mask": np.ones(b, bool),
    }


def jax_worker(spec: dict) -> dict:
    import time

    import jax

    from ..training.train import create_model, create_train_state, make_train_step, task_loss_weights

    cfg = _config(spec)
    b, h, w = cfg.train.batch_size, cfg.data.image_height, cfg.data.image_width
    state = create_train_state(cfg, create_model(cfg))
    batch = jax.device_put(_batch(b, h, w))
    t0 = time.perf_counter()
    # the step training runs, the variance head included when the config has one (a 3-wide Dense: no cost to see)
    step = (
        jax.jit(make_train_step(task_loss_weights(cfg), cfg.model.variance_head), donate_argnums=(0,))
        .lower(state, batch)
        .compile()
    )
    compile_s = time.perf_counter() - t0
    cost = step.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    # warm-up: first-run allocations stay out of the timing. Block on it: JAX dispatches asynchronously, and an
    # unfinished warm-up step would be timed as part of the first timed one.
    box = {"state": jax.block_until_ready(step(state, batch)[0])}

    def one():
        box["state"], m = step(box["state"], batch)
        jax.block_until_ready(m["loss"])

    iters, dt, cpu = harness.timed(one, spec["min_steps"], spec["min_seconds"])
    return {
        "samples_per_s": b * iters / dt,
        "samples_per_cpu_s": b * iters / cpu,
        "compile_s": compile_s,
        "steps": iters,
        "flops_per_sample": float(cost.get("flops", 0.0)) / b,
        "peak_mem_mb": harness.peak_rss_mb(),
        **harness.jax_device_fields(),
    }


def loop_worker(spec: dict) -> dict:
    """The training loop's own samples/s (training.control.Throughput: after the first logged steps, so compilation
    and the validation/checkpoint at the end are not counted) on the config's data, from a cold image cache."""
    import tempfile
    from pathlib import Path

    from ..training.train import train_and_evaluate

    cfg = _config(spec)
    t = cfg.train
    t.max_steps = int(spec["loop_steps"])
    t.eval_every = t.checkpoint_every = t.max_steps  # one validation and one save, at the end (paused, not timed)
    t.log_every, t.max_eval_samples, t.final_eval_samples = 25, 64, -1
    with tempfile.TemporaryDirectory() as d:
        summary = train_and_evaluate(cfg, Path(d) / "loop", progress=False)
    return {"samples_per_s": summary["samples_per_s"], "steps": summary["steps"], "peak_mem_mb": harness.peak_rss_mb()}


def torch_worker(spec: dict) -> dict:
    import time

    import torch

    from .torch_deepmel import TorchDeepMEL, device, make_train_step, peak_device_mb

    torch.manual_seed(0)
    dev = device()
    cfg = _config(dict(spec, dtype="float32"))
    b, h, w = cfg.train.batch_size, cfg.data.image_height, cfg.data.image_width
    m = cfg.model  # torch's own initialisation: the timing does not depend on the weights' values
    net = TorchDeepMEL(m.conv_features, m.fc_features, m.spp_levels, m.dropout_rate)
    net = net.to(dev, memory_format=torch.channels_last).train()
    step = make_train_step(
        net, cfg.train.loss_weights, cfg.train.learning_rate, bf16=spec["dtype"] == "bfloat16", dev=dev
    )
    batch = _batch(b, h, w)
    images, labels = torch.from_numpy(batch["images"]).to(dev), torch.from_numpy(batch["labels"]).to(dev)
    t0 = time.perf_counter()
    step(images, labels)  # warm-up: oneDNN primitive creation (torch's "compile")
    warm_s = time.perf_counter() - t0
    iters, dt, cpu = harness.timed(lambda: step(images, labels).item(), spec["min_steps"], spec["min_seconds"])
    return {
        "samples_per_s": b * iters / dt,
        "samples_per_cpu_s": b * iters / cpu,
        "compile_s": warm_s,
        "steps": iters,
        "threads": torch.get_num_threads(),
        "peak_mem_mb": harness.peak_rss_mb(),
        "device": dev,
        "peak_device_mem_mb": peak_device_mb(dev),
    }


def plan(args) -> list[dict]:
    """The figures this run starts, in order: one group per (size, batch, dtype) with bfloat16 left out where it is
    not native (harness.keep_row), each figure's kind ("jax", "torch", "loop"), flag set, spec and estimated s."""
    from ..config import load_config
    from ..xla import runs_on_cpu

    on_cpu, out = runs_on_cpu(), []
    for size in args.sizes.split(","):
        config = harness.SIZES[size]
        fwd = harness.forward_flops_per_sample(load_config(config, list(args.set)))
        for batch in (int(b) for b in args.batches.split(",")):
            for dtype in args.dtypes.split(","):
                if not harness.keep_row(args, dtype, on_cpu):
                    continue
                spec = {
                    "config": config,
                    "batch": batch,
                    "dtype": dtype,
                    "set": args.set,
                    "min_steps": args.steps,
                    "min_seconds": args.min_seconds,
                }
                step_flops = 3.0 * fwd * batch  # forward and the two products of the backward pass

                def est(start: str, steps: int = args.steps) -> float:
                    return harness.estimate_s(step_flops, dtype, on_cpu, start, steps, args.min_seconds)

                jax_start = "jax-paper" if size == "paper" else "jax"
                for flag_name in args.flags.split(","):
                    out.append(
                        {
                            "kind": "jax",
                            "flags": flag_name,
                            "spec": spec,
                            "estimate_s": est(jax_start),
                            "label": f"jax {size} b{batch} {dtype}"
                            + ("" if flag_name == "onednn" else f" [{flag_name}]"),
                        }
                    )
                    if flag_name != "onednn":
                        continue
                    if args.vs_torch:
                        out.append(
                            {
                                "kind": "torch",
                                "flags": flag_name,
                                "spec": spec,
                                "estimate_s": est("torch"),
                                "label": f"torch {size} b{batch} {dtype}",
                            }
                        )
                    if args.loop:
                        out.append(
                            {
                                "kind": "loop",
                                "flags": flag_name,
                                "spec": spec,
                                "estimate_s": est(jax_start, args.loop_steps),
                                "label": f"loop {size} b{batch} {dtype}",
                            }
                        )
    return out


def plan_lines(argv: list[str]) -> list[tuple[str, float]]:
    """(figure, estimated s) of what `main(argv)` will run: bench prints every subcommand's plan first."""
    args, _ = parser().parse_known_args(argv)
    harness.settle_options(args)
    return [(f["label"], f["estimate_s"]) for f in plan(args)]


def figures(args, planned: list[dict]) -> list[dict]:
    """Run the planned figures (a figure that would end after the budget is recorded as skipped, not run)."""
    records = []
    for i, fig in enumerate(planned):
        spec, kind = fig["spec"], fig["kind"]
        skipped = harness.skip_for_budget(args, fig["estimate_s"])
        if kind == "torch":
            t = (
                {"error": skipped}
                if skipped
                else harness.run_worker("train", dict(spec, backend="torch"), timeout_s=harness.worker_timeout_s(args))
            )
            rec = records[-1]
            harness.add_torch(rec, t)
            harness.print_table([rec], args.vs_torch, header=False)
            continue
        if kind == "loop":
            r = (
                {"error": skipped}
                if skipped
                else harness.run_worker(
                    "train",
                    dict(spec, backend="loop", loop_steps=args.loop_steps),
                    FLAG_SETS[fig["flags"]],
                    timeout_s=harness.worker_timeout_s(args),
                )
            )
            loop = _record(spec, "jax loop", r)
            jax_rec = next(x for x in records[::-1] if x["backend"] == "jax")
            if loop["samples_per_s"] and jax_rec["samples_per_s"]:
                loop["loop_ratio"] = round(loop["samples_per_s"] / jax_rec["samples_per_s"], 3)
            records.append(loop)
            harness.print_table([loop], args.vs_torch, header=False)
            if loop.get("loop_ratio"):
                print(
                    f"{'':>13s}  loop / step = {loop['loop_ratio']:.2f} ({args.loop_steps} steps, cold image cache)",
                    flush=True,
                )
            continue
        r = (
            {"error": skipped}
            if skipped
            else harness.run_worker(
                "train", dict(spec, backend="jax"), FLAG_SETS[fig["flags"]], timeout_s=harness.worker_timeout_s(args)
            )
        )
        rec = _record(spec, "jax" if fig["flags"] == "onednn" else f"jax[{fig['flags']}]", r)
        records.append(rec)
        if i + 1 == len(planned) or planned[i + 1]["kind"] != "torch":  # else printed with its torch twin's
            harness.print_table([rec], args.vs_torch, header=False)
    return records


@functools.lru_cache(maxsize=None)
def _image_size(config: str, sets: tuple[str, ...]) -> tuple[int, int]:
    from ..config import load_config

    cfg = load_config(config, list(sets))
    return cfg.data.image_height, cfg.data.image_width


def _record(spec: dict, backend: str, r: dict) -> dict:
    h, w = _image_size(spec["config"], tuple(spec.get("set", [])))
    rec = {
        "task": "train",
        "backend": backend,
        "height": h,
        "width": w,
        "batch": spec["batch"],
        "dtype": spec["dtype"],
        "samples_per_s": r.get("samples_per_s"),
        "bf16_native": harness.bf16_native(r.get("device", "cpu") == "cpu") if spec["dtype"] == "bfloat16" else None,
        "samples_per_cpu_s": r.get("samples_per_cpu_s"),
        "compile_s": r.get("compile_s"),
        "peak_mem_mb": r.get("peak_mem_mb"),
        "max_abs_diff": None,
        "steps": r.get("steps"),
        "load_avg": r.get("load_avg"),
        "error": r.get("error"),
        "device": r.get("device"),
        "device_kind": r.get("device_kind"),
        "peak_device_mem_mb": r.get("peak_device_mem_mb"),
    }
    for k in ("samples_per_s", "samples_per_cpu_s", "compile_s", "peak_mem_mb"):
        if rec[k] is not None:
            rec[k] = round(rec[k], 3 if k.startswith("samples") else 1)
    harness.add_flops(rec, r.get("flops_per_sample"))
    return rec


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m deepmel_jax.bench train", description=__doc__)
    harness.add_common_arguments(p)
    p.add_argument("--flags", default="onednn", help="comma list of XLA flag sets: " + ", ".join(FLAG_SETS))
    p.add_argument("--steps", type=int, default=1, help="timed steps per figure at least (after one warm-up step)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override for every size")
    p.add_argument(
        "--loop",
        action="store_true",
        help="also run the real training loop on the config's data and report its samples/s against the bare step's",
    )
    p.add_argument("--loop-steps", type=int, default=300, help="steps of the --loop run")
    return p


def main(argv: list[str]) -> int:
    # `bench train infer` passes infer's options too; bench.main rejects what neither knows
    args, _ = parser().parse_known_args(argv)

    if args.worker:
        spec = json.loads(args.worker)
        workers = {"torch": torch_worker, "loop": loop_worker, "jax": jax_worker}
        print(json.dumps(workers[spec["backend"]](spec)))
        return 0

    harness.settle_options(args)
    harness.begin("train")
    print(harness.banner("train") + f"; XLA_FLAGS of row 'jax': {FAST_CPU_FLAGS!r}", flush=True)
    planned = plan(args)
    print(
        "train: samples/s of one jitted Adam update (state donated) on in-memory uint8 batches; compile_s is XLA's "
        "compile (torch: its first step); peak_MB = the figure's process max RSS; GFLOP/s from XLA's cost "
        f"analysis of the step; {os.cpu_count()} CPU(s)",
        flush=True,
    )
    harness.print_table([], args.vs_torch, header=True)
    records = figures(args, planned)
    if args.json:
        harness.write_records(args.json, "train", records)
    return 0
