"""`python -m deepmel_jax.bench train`: train-step samples/s at the default and paper sizes, per XLA flag set.

Each (size, flag set) runs in a fresh subprocess because XLA_FLAGS only take effect before JAX starts; random
uint8 batches, no data on disk. It measures the jitted update only (no input pipeline, no validation).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

from ..xla import FAST_CPU_FLAGS

FLAG_SETS = {
    "xla-default": "",
    "onednn": FAST_CPU_FLAGS,  # what deepmel_jax.xla applies
    "onednn-keep-ynn": "--xla_cpu_experimental_onednn_custom_call=true --xla_cpu_use_xnnpack=false",
}

SIZES = {
    # name: (config, batch) -- the config supplies image size and widths
    "default": ("default", 0),
    "paper": ("paper", 8),
}


def worker(config: str, batch: int, steps: int, overrides: list[str]) -> dict:
    import jax
    import numpy as np

    from ..config import load_config
    from ..model import count_params
    from ..train import create_model, create_train_state, make_train_step, task_loss_weights

    cfg = load_config(config, overrides)
    if batch:
        cfg.train.batch_size = batch
    b, h, w = cfg.train.batch_size, cfg.data.image_height, cfg.data.image_width
    model = create_model(cfg)
    state = create_train_state(cfg, model)
    step = jax.jit(make_train_step(task_loss_weights(cfg)), donate_argnums=(0,))
    rng = np.random.default_rng(0)
    batch_ = {"images": rng.integers(0, 256, (b, h, w, 12), dtype=np.uint8),
              "labels": rng.normal(size=(b, 3)).astype(np.float32), "mask": np.ones(b, bool)}
    t0 = time.perf_counter()
    state, m = step(state, batch_)
    jax.block_until_ready(m["loss"])
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(steps):
        state, m = step(state, batch_)
    jax.block_until_ready(m["loss"])
    dt = time.perf_counter() - t0
    return {"config": config, "image": f"{w}x{h}", "batch": b, "params": count_params(state.params),
            "conv": list(cfg.model.conv_features), "fc": list(cfg.model.fc_features),
            "first_step_s": round(compile_s, 2), "step_s": round(dt / steps, 4),
            "samples_per_s": round(b * steps / dt, 1), "devices": jax.device_count(), "backend": jax.default_backend()}


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m deepmel_jax.bench train", description=__doc__)
    p.add_argument("--sizes", default="default,paper", help="comma list of: " + ", ".join(SIZES))
    p.add_argument("--flags", default=",".join(FLAG_SETS), help="comma list of: " + ", ".join(FLAG_SETS))
    p.add_argument("--steps", type=int, default=10, help="timed steps per measurement (after one warm-up step)")
    p.add_argument("--paper-steps", type=int, default=3, help="timed steps at the paper size")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override for every size")
    p.add_argument("--worker", nargs=2, metavar=("CONFIG", "BATCH"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    if args.worker:
        print(json.dumps(worker(args.worker[0], int(args.worker[1]), args.steps, args.set)))
        return 0

    print(f"train-step throughput, {os.cpu_count()} CPU(s); XLA_FLAGS per row, fresh process each", flush=True)
    for size in args.sizes.split(","):
        config, batch = SIZES[size]
        steps = args.paper_steps if size == "paper" else args.steps
        for flag_name in args.flags.split(","):
            env = dict(os.environ, XLA_FLAGS=FLAG_SETS[flag_name], TF_CPP_MIN_LOG_LEVEL="3")
            cmd = [sys.executable, "-m", "deepmel_jax.bench", "train", "--worker", config, str(batch),
                   "--steps", str(steps)] + [a for s in args.set for a in ("--set", s)]
            out = subprocess.run(cmd, env=env, capture_output=True, text=True)
            lines = [ln for ln in out.stdout.splitlines() if ln.startswith("{")]
            if out.returncode or not lines:
                print(f"  {size:8s} {flag_name:16s} FAILED: {out.stderr.strip().splitlines()[-1:]}")
                continue
            r = json.loads(lines[-1])
            print(f"  {size:8s} {flag_name:16s} {r['image']:>8s} batch {r['batch']:3d} {r['params']:>11,} params  "
                  f"{r['samples_per_s']:8.1f} samples/s  ({r['step_s'] * 1000:.0f} ms/step, first step "
                  f"{r['first_step_s']:.1f} s)", flush=True)
    return 0
