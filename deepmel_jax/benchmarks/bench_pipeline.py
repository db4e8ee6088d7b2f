"""`python -m deepmel_jax.bench pipeline`: batch pipeline samples/s with a cold cache, then warm, per image size;
`--processes N`: N processes each decoding only its rows of the same global batches (as multi-process training does).

Writes its own dataset of realistic-entropy PNGs in a temp dir (every vertex used once, so the first pass decodes
every image from disk) and deletes it. It measures speed only; correctness lives in tests/test_pipeline.py.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from .. import geometry
from ..config import Config
from ..data.pipeline import Pipeline, steps_per_epoch
from ..data.posegraph import PoseGraph, image_path, write_run
from ..data.sampling import compound_pairs


def texture(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A BGR uint8 image that compresses like a camera frame: smooth shading at several scales, hard-edged
    regions, and sensor noise. Pure noise would decode unrealistically (PNG stores it raw); flat colour too fast."""
    img = np.zeros((height, width, 3), np.float32)
    for cells, amp, colour in ((4, 50.0, 0.4), (16, 25.0, 0.3), (64, 10.0, 0.2)):
        shape = (max(2, height * cells // width), cells)
        lum = rng.normal(0, amp, shape + (1,))
        small = (lum + colour * rng.normal(0, amp, shape + (3,))).astype(np.float32)
        img += cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    img += 110.0
    for _ in range(10):
        c = rng.uniform(0, 1, 2) * (width, height)
        pts = (c + rng.normal(0, 0.15, (4, 2)) * (width, height)).astype(np.int32)
        grey = rng.uniform(40, 220)
        cv2.fillConvexPoly(img, pts, (grey + rng.normal(0, 15, 3)).tolist(), lineType=cv2.LINE_AA)
    img = cv2.GaussianBlur(img, (0, 0), 0.7)
    img += rng.normal(0, 2.5, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def write_dataset(root: Path, num_pairs: int, width: int, height: int, distinct: int = 16, seed: int = 0):
    """A teach chain and one repeat run of num_pairs keyframes each; returns (graph, table, mean PNG bytes).

    The table pairs repeat keyframe i with teach keyframe i, so every image belongs to exactly one sample.
    `distinct` textures are encoded once and written to many files (decoding still happens once per file).
    """
    rng = np.random.default_rng(seed)
    step = geometry.xytheta_to_se3([1.0, 0.0, 0.02])
    write_run(root, 0, [geometry.invert(step)] * (num_pairs - 1))
    offsets = geometry.xytheta_to_se3(
        np.stack(
            [rng.uniform(-0.5, 0.5, num_pairs), rng.uniform(-0.5, 0.5, num_pairs), rng.uniform(-0.1, 0.1, num_pairs)],
            axis=-1,
        )
    )
    write_run(root, 1, None, spatial=[(i, offsets[i]) for i in range(num_pairs)])
    blobs = [cv2.imencode(".png", texture(rng, width, height))[1].tobytes() for _ in range(distinct)]
    for run in (0, 1):
        for side in ("left", "right"):
            image_path(root, (run, 0), side).parent.mkdir(parents=True, exist_ok=True)
        for i in range(num_pairs):
            for s, side in enumerate(("left", "right")):
                image_path(root, (run, i), side).write_bytes(blobs[(7 * i + 3 * run + s) % distinct])
    graph = PoseGraph.from_dataset(root)
    src = np.stack([np.ones(num_pairs, np.int64), np.arange(num_pairs)], axis=-1)
    tgt = np.stack([np.zeros(num_pairs, np.int64), np.arange(num_pairs)], axis=-1)
    table = compound_pairs(graph, src, tgt)
    return graph, table, float(np.mean([len(b) for b in blobs]))


def _epoch_rate(pipe: Pipeline, table: np.ndarray, start_step: int) -> float:
    spe = steps_per_epoch(len(table), pipe.batch_size)
    t0 = time.perf_counter()
    n = 0
    for _, batch in pipe.train_batches(table, start_step, spe):
        n += len(batch["mask"])
    return n / (time.perf_counter() - t0)


def measure(width: int, height: int, batches: int, batch_size: int, workers: int, prefetch: int) -> dict:
    cfg = Config()
    cfg.data.image_width, cfg.data.image_height = width, height
    cfg.train.batch_size = batch_size
    cfg.pipeline.workers, cfg.pipeline.prefetch = workers, prefetch
    num_pairs = batches * batch_size
    cfg.pipeline.cache_mb = int(np.ceil(4 * num_pairs * width * height * 3 / 2**20)) + 1  # holds the whole epoch
    with tempfile.TemporaryDirectory(prefix="deepmel-bench-pipeline-") as d:
        graph, table, png_bytes = write_dataset(Path(d), num_pairs, width, height)
        with Pipeline(graph, cfg) as pipe:
            cold = _epoch_rate(pipe, table, 0)
            decoded = pipe.cache.misses
            warm = _epoch_rate(pipe, table, batches)
        cfg.augment.swap = cfg.augment.photometric = True
        with Pipeline(graph, cfg) as pipe:
            _epoch_rate(pipe, table, 0)
            warm_aug = _epoch_rate(pipe, table, batches)
    assert decoded == 4 * num_pairs, "the first pass must decode every image exactly once"
    return {
        "cold": cold,
        "warm": warm,
        "warm_aug": warm_aug,
        "samples": num_pairs,
        "png_kb": png_bytes / 1024,
        "png_ratio": png_bytes / (width * height * 3),
    }


def _one_process(root: str, table: np.ndarray, cfg: Config, p: int, n: int, barrier, results) -> None:
    """Process p of n: one cold epoch of the global batches, decoding only rows [p/n, (p+1)/n) of each."""
    rows = lambda size: slice(p * size // n, (p + 1) * size // n)  # noqa: E731  (training.devices.local_rows of a 1-D mesh)
    with Pipeline(PoseGraph.from_dataset(root), cfg, rows) as pipe:
        barrier.wait()  # every process starts on the same batches at once
        t0 = time.perf_counter()
        samples = sum(len(batch["mask"]) for _, batch in pipe.train_batches(table, 0, len(table) // pipe.batch_size))
        results.put((p, samples, time.perf_counter() - t0, pipe.cache.misses))


def measure_processes(
    width: int, height: int, batches: int, batch_size: int, workers: int, prefetch: int, processes: int
) -> dict:
    """Cold-cache samples/s with `processes` processes sharing the global batches: per process (its own rows) and
    aggregate (global batch samples over the slowest process's time)."""
    cfg = Config()
    cfg.data.image_width, cfg.data.image_height = width, height
    cfg.train.batch_size = batch_size
    cfg.pipeline.workers, cfg.pipeline.prefetch = workers, prefetch
    num_pairs = batches * batch_size
    cfg.pipeline.cache_mb = int(np.ceil(4 * num_pairs * width * height * 3 / 2**20)) + 1
    ctx = multiprocessing.get_context("spawn")  # no fork of a process that holds threads
    with tempfile.TemporaryDirectory(prefix="deepmel-bench-pipeline-") as d:
        _, table, _ = write_dataset(Path(d), num_pairs, width, height)
        barrier, results = ctx.Barrier(processes), ctx.Queue()
        procs = [
            ctx.Process(target=_one_process, args=(d, table, cfg, p, processes, barrier, results))
            for p in range(processes)
        ]
        for proc in procs:
            proc.start()
        got = sorted(results.get(timeout=600) for _ in procs)
        for proc in procs:
            proc.join()
    assert sum(g[3] for g in got) == 4 * num_pairs, "together the processes must decode every image exactly once"
    return {
        "per_process": [g[1] / g[2] for g in got],
        "aggregate": sum(g[1] for g in got) / max(g[2] for g in got),
        "decoded": [g[3] for g in got],
    }


def main_processes(sizes, batches, args) -> int:
    print(
        f"pipeline, {args.processes} processes: batch {args.batch_size} (global), {args.workers} decode threads "
        f"and prefetch {args.prefetch} per process, cold cache, {os.cpu_count()} cores; "
        f"load average before {' '.join(f'{x:.2f}' for x in os.getloadavg())}"
    )
    for (w, h), nb in zip(sizes, batches):
        for n in range(1, args.processes + 1):
            r = measure_processes(w, h, nb, args.batch_size, args.workers, args.prefetch, n)
            print(
                f"  {w}x{h}, {n} process(es): per process {', '.join(f'{x:.1f}' for x in r['per_process'])} "
                f"samples/s (its own rows; images decoded {', '.join(map(str, r['decoded']))}) | aggregate "
                f"{r['aggregate']:.1f} samples/s of global batches   [load average "
                f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}]"
            )
    return 0


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m deepmel_jax.bench pipeline", description=__doc__)
    ap.add_argument("--sizes", default="128x96,512x384", help="comma-separated WxH model resolutions")
    ap.add_argument("--batches", default="16,6", help="cold batches per size (each sample's 4 images are new)")
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--workers", type=int, default=2, help="decode threads (pipeline.workers)")
    ap.add_argument("--prefetch", type=int, default=4)
    ap.add_argument(
        "--processes",
        type=int,
        default=0,
        help="measure 1..N processes, each decoding only its rows of the same global batches",
    )
    args = ap.parse_args(argv)
    sizes = [tuple(int(v) for v in s.lower().split("x")) for s in args.sizes.split(",")]
    batches = [int(b) for b in args.batches.split(",")]
    batches += [batches[-1]] * (len(sizes) - len(batches))
    if args.processes > 0:
        return main_processes(sizes, batches, args)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(
        f"pipeline: batch {args.batch_size}, {args.workers} decode threads, prefetch {args.prefetch}, "
        f"{cores} cores visible, cv2 {cv2.__version__} ({cv2.getNumThreads()} cv2 threads); "
        f"PNGs freshly written, so reads come from the OS page cache"
    )
    target = {(128, 96): 200.0, (512, 384): 40.0}
    for (w, h), nb in zip(sizes, batches):
        r = measure(w, h, nb, args.batch_size, args.workers, args.prefetch)
        goal = f" (target >= {target[(w, h)]:.0f})" if (w, h) in target else ""
        print(
            f"  {w}x{h}: cold {r['cold']:7.1f} samples/s{goal} | warm {r['warm']:7.1f} | warm + swap/photometric "
            f"{r['warm_aug']:7.1f}   [{r['samples']} samples, 4 PNGs each, {r['png_kb']:.0f} KiB/PNG = "
            f"{r['png_ratio']:.2f} of raw]"
        )
    return 0
