"""`python -m deepmel_jax.bench infer [--vs-torch]`: inference samples/s per backend, size, batch and dtype, with the
largest prediction difference to JAX float32 on the same input.

Backends: jax (jitted model.apply, fp32 and bf16 compute), and, where the [deploy] extra is installed, the exported
ONNX graph through deploy.Localizer on onnxruntime (f32) and openvino (f32, bf16). refine: the second stage alone
(the config's [refine] U-Net on the live and taught left images, then its unrolled solver from each of the
config's refine.start_heading_deg starts, the lowest-cost one kept), pairs per second, jitted, the taught
keyframe's stereo points given (computed once per teach keyframe).
Random initial parameters (the same for all: init key 0; the ONNX graph is exported from them), random uint8
batches in memory; a fresh subprocess per figure. --vs-torch: the PyTorch twin holding the same weights,
channels_last (bf16: autocast).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from . import harness

# (backend, dtype the row is in, the torch dtype it is compared with)
ROWS = [
    ("jax", "float32"),
    ("onnxruntime", "float32"),
    ("openvino", "float32"),
    ("jax", "bfloat16"),
    ("openvino", "bfloat16"),
    ("refine", "float32"),
]


def _model(spec: dict, dtype: str = "float32"):
    import jax

    from ..config import load_config
    from ..nets.model import init_params, model_from_config

    cfg = load_config(spec["config"], [f'model.dtype="{dtype}"'])
    model = model_from_config(cfg.model)
    h, w = cfg.data.image_height, cfg.data.image_width
    return model, init_params(model, jax.random.key(0), h, w), h, w


def _images(spec: dict, h: int, w: int) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (spec["batch"], h, w, 12), dtype=np.uint8)


def export_worker(spec: dict) -> dict:
    from ..deploy.export import export_model

    model, params, h, w = _model(spec)
    export_model(model, params, spec["onnx_dir"], spec["batch"], h, w, {"config_name": spec["config"]})
    return {"peak_mem_mb": harness.peak_rss_mb()}


def jax_worker(spec: dict) -> dict:
    import time

    import jax

    model, params, h, w = _model(spec, spec["dtype"])
    x = jax.device_put(_images(spec, h, w))
    t0 = time.perf_counter()
    fn = jax.jit(lambda p, x: model.apply(p, x, train=False)).lower(params, x).compile()
    compile_s = time.perf_counter() - t0
    cost = fn.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    np.save(spec["pred_path"], np.asarray(fn(params, x)))  # also the warm-up
    iters, dt, cpu = harness.timed(lambda: jax.block_until_ready(fn(params, x)), spec["min_iters"], spec["min_seconds"])
    return {
        "samples_per_s": spec["batch"] * iters / dt,
        "samples_per_cpu_s": spec["batch"] * iters / cpu,
        "compile_s": compile_s,
        "iters": iters,
        "flops_per_sample": float(cost.get("flops", 0.0)) / spec["batch"],
        "peak_mem_mb": harness.peak_rss_mb(),
        **harness.jax_device_fields(),
    }


def refine_worker(spec: dict) -> dict:
    """The refinement of `batch` pairs: random initial parameters and images, the taught points back-projected from
    pixels of the config's grid at 3-15 m, every point valid, initial poses near the identity."""
    import time

    import jax
    import jax.numpy as jnp

    from ..config import load_config
    from ..data import depth
    from ..data.synth import render
    from ..nets.refine import geometry as G
    from ..nets.refine import runtime
    from ..nets.refine.model import Refiner

    cfg = load_config(spec["config"])
    h, w, b, rc = cfg.data.image_height, cfg.data.image_width, spec["batch"], cfg.refine
    cam = G.Camera.from_intrinsics(depth.scaled_intrinsics(render.make_rig(w, h), w, h))
    refiner = Refiner(cam, runtime.settings_from(rc), (h, w))
    params = refiner.init(jax.random.key(0))
    rng = np.random.default_rng(0)
    n = rc.grid_rows * rc.grid_cols
    uv = np.stack([rng.uniform(2, w - 3, (b, n)), rng.uniform(2, h - 3, (b, n))], -1).astype(np.float32)
    left = rng.integers(0, 256, (2, b, h, w, 3), dtype=np.uint8)
    batch = {
        "live": left[0],
        "taught": left[1],
        "points": np.asarray(G.backproject(cam, jnp.asarray(uv), jnp.asarray(rng.uniform(3, 15, (b, n)), jnp.float32))),
        "valid": np.ones((b, n), bool),
        "uv": uv,
        "init": rng.normal(0, [0.03, 0.05, 0.02], (b, 3)).astype(np.float32),
    }
    batch = jax.device_put(batch)
    t0 = time.perf_counter()
    fn = runtime.make_refine_fn(refiner).batch.lower(params, batch).compile()  # every start, the best one kept
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(fn(params, batch))  # warm-up
    iters, dt, cpu = harness.timed(
        lambda: jax.block_until_ready(fn(params, batch)), spec["min_iters"], spec["min_seconds"]
    )
    return {
        "samples_per_s": b * iters / dt,
        "samples_per_cpu_s": b * iters / cpu,
        "compile_s": compile_s,
        "iters": iters,
        "peak_mem_mb": harness.peak_rss_mb(),
        **harness.jax_device_fields(),
    }


def deploy_worker(spec: dict) -> dict:
    import time

    from ..deploy.runtime import Localizer

    t0 = time.perf_counter()
    loc = Localizer.open(
        spec["onnx_dir"], runtime=spec["backend"], precision="bf16" if spec["dtype"] == "bfloat16" else "f32"
    )
    x = _images(spec, loc.height, loc.width)
    np.save(spec["pred_path"], loc.predict(x))  # also the warm-up
    compile_s = time.perf_counter() - t0
    iters, dt, cpu = harness.timed(lambda: loc.predict(x), spec["min_iters"], spec["min_seconds"])
    return {
        "samples_per_s": spec["batch"] * iters / dt,
        "samples_per_cpu_s": spec["batch"] * iters / cpu,
        "compile_s": compile_s,
        "iters": iters,
        "peak_mem_mb": harness.peak_rss_mb(),
        "device": "cpu",
    }  # Localizer runs the CPU runtimes


def torch_worker(spec: dict) -> dict:
    import time

    import torch

    from .torch_deepmel import device, from_flax, peak_device_mb

    dev = device()
    model, params, h, w = _model(spec)
    net = from_flax(model, params).to(dev).eval()
    del params
    x = torch.from_numpy(_images(spec, h, w)).to(dev)
    bf16 = spec["dtype"] == "bfloat16"

    def run():
        with torch.inference_mode(), torch.autocast(dev, dtype=torch.bfloat16, enabled=bf16):
            return net(x).float().cpu().numpy()

    t0 = time.perf_counter()
    np.save(spec["pred_path"], run())  # warm-up: oneDNN primitive creation
    compile_s = time.perf_counter() - t0
    iters, dt, cpu = harness.timed(run, spec["min_iters"], spec["min_seconds"])
    return {
        "samples_per_s": spec["batch"] * iters / dt,
        "samples_per_cpu_s": spec["batch"] * iters / cpu,
        "compile_s": compile_s,
        "iters": iters,
        "peak_mem_mb": harness.peak_rss_mb(),
        "device": dev,
        "peak_device_mem_mb": peak_device_mb(dev),
    }


def _installed(backend: str) -> bool:
    need = {
        "jax": [],
        "refine": [],
        "onnxruntime": ["onnx", "onnxruntime"],
        "openvino": ["onnx", "openvino"],
        "torch": ["torch"],
    }[backend]
    return all(importlib.util.find_spec(m) is not None for m in need)


def plan(args) -> list[dict]:
    """The figure groups this run starts, one per (size, batch): its backend rows in order (bfloat16 left out where
    it is not native: harness.keep_row; the runtimes always run on the CPU) and each row's estimated seconds, the
    torch twin's included."""
    from ..config import load_config
    from ..xla import runs_on_cpu

    on_cpu, groups = runs_on_cpu(), []
    for size in args.sizes.split(","):
        config = harness.SIZES[size]
        cfg = load_config(config)
        fwd = harness.forward_flops_per_sample(cfg)
        for batch in (int(b) for b in args.batches.split(",")):
            rows, torch_dtypes = [], set()
            export = _installed("onnxruntime") or _installed("openvino")
            for backend, dtype in ROWS:
                where_cpu = on_cpu or backend not in ("jax", "torch")
                if (
                    dtype not in args.dtypes.split(",")
                    or not _installed(backend)
                    or not harness.keep_row(args, dtype, where_cpu)
                ):
                    continue
                start = ("jax-paper" if size == "paper" else "jax") if backend in ("jax", "refine") else "runtime"
                est = harness.estimate_s(fwd * batch, dtype, where_cpu, start, args.min_iters, args.min_seconds)
                twin = args.vs_torch and _installed("torch") and dtype not in torch_dtypes and backend != "refine"
                if twin:  # the torch twin right after our first row of this dtype: alternating, same minute
                    torch_dtypes.add(dtype)
                    est += harness.estimate_s(fwd * batch, dtype, on_cpu, "torch", args.min_iters, args.min_seconds)
                rows.append(
                    {
                        "backend": backend,
                        "dtype": dtype,
                        "torch": twin,
                        "estimate_s": est,
                        "label": f"{backend}{'+torch' if twin else ''} {size} b{batch} {dtype}",
                    }
                )
            if rows:
                if export:
                    rows[0]["estimate_s"] += harness.ASSUMED_START_S["runtime"]
                groups.append(
                    {"size": size, "config": config, "cfg": cfg, "batch": batch, "export": export, "rows": rows}
                )
    return groups


def plan_lines(argv: list[str]) -> list[tuple[str, float]]:
    """(figure, estimated s) of what `main(argv)` will run: bench prints every subcommand's plan first."""
    args, _ = parser().parse_known_args(argv)
    harness.settle_options(args)
    return [(r["label"], r["estimate_s"]) for g in plan(args) for r in g["rows"]]


def _row_record(cfg, batch: int, backend: str, dtype: str, r: dict) -> dict:
    return {
        "task": "infer",
        "backend": backend,
        "height": cfg.data.image_height,
        "width": cfg.data.image_width,
        "batch": batch,
        "dtype": dtype,
        "samples_per_s": r.get("samples_per_s"),
        "samples_per_cpu_s": r.get("samples_per_cpu_s"),
        "compile_s": r.get("compile_s"),
        "peak_mem_mb": r.get("peak_mem_mb"),
        "max_abs_diff": None,
        "load_avg": r.get("load_avg"),
        "error": r.get("error"),
        "flops_per_sample": r.get("flops_per_sample"),
        "device": r.get("device"),
        "device_kind": r.get("device_kind"),
        "peak_device_mem_mb": r.get("peak_device_mem_mb"),
        "bf16_native": harness.bf16_native(r.get("device", "cpu") == "cpu") if dtype == "bfloat16" else None,
    }


def figures(args, tmp: Path, groups: list[dict]) -> list[dict]:
    records = []
    for g in groups:
        size, config, cfg, batch = g["size"], g["config"], g["cfg"], g["batch"]
        base = {
            "config": config,
            "batch": batch,
            "min_iters": args.min_iters,
            "min_seconds": args.min_seconds,
            "onnx_dir": str(tmp / f"{size}-b{batch}"),
        }
        if g["export"] and not harness.skip_for_budget(args, g["rows"][0]["estimate_s"]):
            e = harness.run_worker(
                "infer", dict(base, backend="export", dtype="float32"), timeout_s=harness.worker_timeout_s(args)
            )
            if e.get("error"):
                print(f"  export {size} batch {batch} FAILED: {e['error']}")
        ref_path = tmp / f"{size}-b{batch}-jax-float32.npy"
        torch_rate = {}
        group = []
        for row in g["rows"]:
            backend, dtype = row["backend"], row["dtype"]
            pred = tmp / f"{size}-b{batch}-{backend}-{dtype}.npy"
            skipped = harness.skip_for_budget(args, row["estimate_s"])
            r = (
                {"error": skipped}
                if skipped
                else harness.run_worker(
                    "infer",
                    dict(base, backend=backend, dtype=dtype, pred_path=str(pred)),
                    timeout_s=harness.worker_timeout_s(args),
                )
            )
            rec = _row_record(cfg, batch, backend, dtype, r)
            if row["torch"]:
                tpred = tmp / f"{size}-b{batch}-torch-{dtype}.npy"
                t = (
                    {"error": skipped}
                    if skipped
                    else harness.run_worker(
                        "infer",
                        dict(base, backend="torch", dtype=dtype, pred_path=str(tpred)),
                        timeout_s=harness.worker_timeout_s(args),
                    )
                )
                torch_rate[dtype] = t
                if ref_path.is_file() and tpred.is_file() and not t.get("error"):
                    t["max_abs_diff"] = float(np.abs(np.load(tpred) - np.load(ref_path)).max())
            if ref_path.is_file() and pred.is_file() and not r.get("error"):
                rec["max_abs_diff"] = float(np.abs(np.load(pred) - np.load(ref_path)).max())
            group.append(rec)
        flops = next(
            (
                r["flops_per_sample"]
                for r in group[::-1]
                if r.get("flops_per_sample") and r["backend"] == "jax" and r["dtype"] == "float32"
            ),
            None,
        )
        for rec in group:
            t = torch_rate.get(rec["dtype"], {})
            if t:
                harness.add_torch(rec, t)
            # the network's work (XLA's fp32 count) at each backend's rate; the refinement is other work
            harness.add_flops(rec, flops if rec["backend"] != "refine" else None)
            for k, nd in (("samples_per_s", 3), ("samples_per_cpu_s", 3), ("compile_s", 1), ("peak_mem_mb", 0)):
                if rec.get(k) is not None:
                    rec[k] = round(rec[k], nd)
        records += group
        harness.print_table(group, args.vs_torch, header=False)
        for dtype, t in torch_rate.items():
            print(
                f"  {'torch':>11s}  {cfg.data.image_width}x{cfg.data.image_height} batch {batch} {dtype}: "
                f"{t.get('samples_per_s') or 0:.2f} samples/s, peak {t.get('peak_mem_mb') or 0:.0f} MB, "
                f"max|diff| to jax fp32 {t.get('max_abs_diff') or 0:.2e}, load {t.get('load_avg')}"
                + (f" FAILED: {t['error']}" if t.get("error") else ""),
                flush=True,
            )
    return records


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m deepmel_jax.bench infer", description=__doc__)
    harness.add_common_arguments(p)
    p.add_argument("--min-iters", type=int, default=2, help="timed batches per figure at least (after a warm-up)")
    return p


def main(argv: list[str]) -> int:
    # `bench train infer` passes train's options too; bench.main rejects what neither knows
    args, _ = parser().parse_known_args(argv)

    if args.worker:
        spec = json.loads(args.worker)
        workers = {"export": export_worker, "jax": jax_worker, "torch": torch_worker, "refine": refine_worker}
        fn = workers.get(spec["backend"], deploy_worker)
        print(json.dumps(fn(spec)))
        return 0

    harness.settle_options(args)
    harness.begin("infer")
    print(harness.banner("infer"), flush=True)
    groups = plan(args)
    print(
        "infer: samples/s of one fixed-batch call on in-memory uint8 images; compile_s = XLA compile (jax) or "
        "model compile + first call (runtimes, torch); max|diff| = largest |prediction - jax float32| on the "
        f"same batch; GFLOP/s = XLA's fp32 count of the network at the row's rate; {os.cpu_count()} CPU(s)",
        flush=True,
    )
    harness.print_table([], args.vs_torch, header=True)
    with tempfile.TemporaryDirectory(prefix="deepmel-bench-infer-") as tmp:
        records = figures(args, Path(tmp), groups)
    if args.json:
        harness.write_records(args.json, "infer", records)
    return 0
