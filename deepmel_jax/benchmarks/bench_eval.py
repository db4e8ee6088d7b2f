"""`python -m deepmel_jax.bench eval`: samples/s of the jitted segment-sum evaluator at the default and paper sizes.

Random parameters (model init only) and random uint8 batches already in memory: it times the network and the
per-cell sums, not image decoding (`bench pipeline` measures that). It measures only; it changes nothing.
"""

from __future__ import annotations

import argparse
import time


def _sizes(paper_batch: int = 64):
    """(label, ModelConfig, width, height, batch): configs/default.toml's network, and the paper's at 512x384."""
    from ..config import Config, ModelConfig, load_config
    from ..errors import ConfigError

    try:
        cfg = load_config("default")
        label = "default (configs/default.toml)"
    except ConfigError:
        cfg = Config()
        label = "default (configs/default.toml missing: schema defaults)"
    return [
        (label, cfg.model, cfg.data.image_width, cfg.data.image_height, cfg.eval.batch_size),
        ("paper widths", ModelConfig(), 512, 384, paper_batch),
    ]


def measure(model_cfg, width: int, height: int, batch: int, num_cells: int, seconds: float, min_iters: int) -> dict:
    import jax
    import numpy as np

    from ..evaluation.evaluate import make_evaluator
    from ..nets.model import count_params, init_params, model_from_config

    model = model_from_config(model_cfg)
    params = init_params(model, jax.random.key(0), height, width)
    rng = np.random.default_rng(0)
    batch_arrays = {
        "images": jax.device_put(rng.integers(0, 256, (batch, height, width, 12), dtype=np.uint8)),
        "labels": jax.device_put(rng.normal(size=(batch, 3)).astype(np.float32)),
        "mask": jax.device_put(np.ones(batch, bool)),
        "cell": jax.device_put(rng.integers(0, num_cells, batch).astype(np.int32)),
    }
    evaluator = make_evaluator(model.apply, num_cells)
    t0 = time.perf_counter()
    jax.block_until_ready(evaluator(params, batch_arrays))
    compile_s = time.perf_counter() - t0
    iters = 0
    t0 = time.perf_counter()
    while iters < min_iters or time.perf_counter() - t0 < seconds:
        # wait for each batch: dispatch is asynchronous, and an unbounded queue would overrun the time budget
        jax.block_until_ready(evaluator(params, batch_arrays))
        iters += 1
    dt = time.perf_counter() - t0
    return {
        "params": count_params(params),
        "compile_s": compile_s,
        "iters": iters,
        "samples_per_s": iters * batch / dt,
        "ms_per_batch": 1000 * dt / iters,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deepmel_jax.bench eval", description=__doc__)
    p.add_argument("--seconds", type=float, default=5.0, help="timing budget per size after compilation")
    p.add_argument("--paper-batch", type=int, default=64, help="batch size at 512x384 (the paper's: 64)")
    p.add_argument("--min-iters", type=int, default=2)
    p.add_argument("--cells", type=int, default=49, help="segments (cells) of the sums: 7 test runs -> 49")
    p.add_argument("--only", choices=("default", "paper"), default=None)
    args = p.parse_args(argv)

    from ..xla import configure_cpu_flags

    flags = configure_cpu_flags()
    import jax

    print(
        f"[bench eval] backend {jax.default_backend()}, {jax.device_count()} device(s), "
        f"{jax.devices()[0].device_kind}; XLA_FLAGS={flags!r}"
    )
    for i, (label, mcfg, w, h, b) in enumerate(_sizes(args.paper_batch)):
        if args.only and args.only != ("default", "paper")[i]:
            continue
        r = measure(mcfg, w, h, b, args.cells, args.seconds, args.min_iters)
        print(
            f"[bench eval] {label}: {w}x{h}, conv {list(mcfg.conv_features)}, fc {list(mcfg.fc_features)}, "
            f"{r['params']:,} params, batch {b}: {r['samples_per_s']:.1f} samples/s "
            f"({r['ms_per_batch']:.1f} ms/batch over {r['iters']} batches; compile {r['compile_s']:.1f} s)",
            flush=True,
        )
    return 0
