"""`python -m deepmel_jax.bench follow`: the latency of `Follower.step`, per live frame, over a whole repeat run.

For each image size (128x96, 512x384) and each of the first stage alone and with the refinement: a teach map of the
synthetic `tiny` world rendered at that size, a Follower of its test run from the known first pose, one pass to
compile, then a timed pass (after reset) over every frame; p50 and p99 of the per-frame wall time, one line per
setting, with the CPU named. Networks: the given trained workdirs where their image size matches, else untrained
parameters of configs/default.toml's network and configs/refine.toml's refinement (timing only: the answers mean
nothing). It measures only; it writes its worlds and workdirs to a temporary folder.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import tempfile
import time
from pathlib import Path

SIZES = ((128, 96), (512, 384))


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m deepmel_jax.bench follow", description=__doc__)
    p.add_argument("--sizes", default="128x96,512x384", help="image sizes, WxH,WxH")
    p.add_argument("--vo", default=None, metavar="WORKDIR", help="a trained VO network (used at its image size)")
    p.add_argument("--loc", default=None, metavar="WORKDIR", help="a trained localization network (with --vo)")
    p.add_argument("--refine", default=None, metavar="WORKDIR", help="a trained refinement (at its image size)")
    p.add_argument("--no-refine", action="store_true", help="the first stage alone only")
    p.add_argument("--keyframes", type=int, default=0, help="frames of the repeat timed (0: the whole run)")
    return p


def world(root: Path, width: int, height: int) -> Path:
    """The tiny synthetic world rendered at width x height (teach run 0, test run 3)."""
    from ..data import synth
    from ..data.synth.presets import get_preset

    preset = dataclasses.replace(get_preset("tiny"), name=f"tiny-{width}x{height}", width=width, height=height)
    return synth.generate(preset, root / f"tiny-{width}x{height}", seed=0, workers=1, progress=False)


def network_workdir(path: Path, task: str, width: int, height: int, seed: int) -> Path:
    """configs/default.toml's network at width x height, untrained, in a workdir deepmel_jax.load reads."""
    import jax

    from ..config import load_config
    from ..nets import checkpoints
    from ..nets.model import init_params, model_from_config

    cfg = load_config("default")
    cfg.train.task, cfg.data.image_width, cfg.data.image_height = task, width, height
    model = model_from_config(cfg.model)
    params = init_params(model, jax.random.key(seed), height, width)
    path.mkdir(parents=True)
    (path / "config.json").write_text(cfg.to_json())
    with checkpoints.Checkpoints(path) as ck:
        ck.save(ck.latest, 0, {"step": 0, "params": params}, {"config": cfg.to_dict()})
    return path


def refine_workdir(path: Path, data: Path, width: int, height: int) -> Path:
    """configs/refine.toml's refinement at width x height, untrained (its features' initial parameters)."""
    import jax

    from ..config import for_task, load_config
    from ..data import depth
    from ..data.calibration import load_calibration
    from ..nets import checkpoints
    from ..nets.refine.geometry import Camera
    from ..nets.refine.model import Refiner
    from ..nets.refine.runtime import settings_from

    cfg = load_config("refine")
    K = depth.scaled_intrinsics(load_calibration(data), width, height)
    refiner = Refiner(Camera.from_intrinsics(K), settings_from(cfg.refine), (height, width))
    path.mkdir(parents=True)
    saved = {
        "refine": dataclasses.asdict(cfg.refine),
        "train": {"batch_size": for_task(cfg, "refine").train.batch_size},
        "data": {"image_width": width, "image_height": height},
    }
    (path / "config.json").write_text(json.dumps(saved))
    with checkpoints.Checkpoints(path) as ck:
        ck.save(ck.latest, 0, {"params": refiner.init(jax.random.PRNGKey(0))}, {})
    return path


def size_of(workdir) -> tuple[int, int]:
    from ..data import workdirs

    cfg = workdirs.read_config(workdir)
    return cfg.data.image_width, cfg.data.image_height


def measure(data: Path, vo, loc, refine, keyframes: int) -> dict:
    """Follower.step's per-frame wall time (ms) over test run 3 on teach run 0: a compiling pass, then a timed one."""
    import cv2
    import numpy as np

    from ..evaluation import follow as fo

    tmap = fo.TeachMap.build(data, 0, vo, loc, refine)
    graph = tmap.graph
    _, c0, est0 = fo.loop.initial_estimate(graph, 0, 3)
    poses = graph.poses(3)[: keyframes or None]

    def rgb(p, side):  # a live frame as a camera gives it: uint8 RGB at the files' own size
        return cv2.cvtColor(cv2.imread(str(graph.image_path((3, p), side))), cv2.COLOR_BGR2RGB)

    frames = [(rgb(p, "left"), rgb(p, "right")) for p in poses]
    with fo.Follower(tmap, vo, loc, refine, start=(c0, est0)) as follower:
        for left, right in frames:  # compiles every shape the follower uses
            follower.step(left, right)
        follower.reset((c0, est0))
        ms, status = [], []
        for left, right in frames:
            t0 = time.perf_counter()
            est = follower.step(left, right)
            ms.append(1000 * (time.perf_counter() - t0))
            status.append(est.status)
    ms = np.asarray(ms[1:])  # the first frame is the start: nothing to compute
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "frames": len(ms),
        "tracking": status.count("tracking"),
    }


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    from ..xla import configure_cpu_flags

    flags = configure_cpu_flags()
    from .. import cpu

    machine = cpu.this_cpu()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else machine.cores
    print(f"[bench follow] {machine.model}, {cores} cores; XLA_FLAGS={flags!r}", flush=True)
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    with tempfile.TemporaryDirectory(prefix="deepmel-bench-follow-") as tmp:
        tmp = Path(tmp)
        for w, h in sizes:
            data = world(tmp, w, h)
            trained = args.vo and args.loc and size_of(args.vo) == (w, h)
            vo = args.vo if trained else network_workdir(tmp / f"vo-{w}", "vo", w, h, 1)
            loc = args.loc if trained else network_workdir(tmp / f"loc-{w}", "loc", w, h, 2)
            nets = "trained networks" if trained else "untrained configs/default.toml networks"
            for with_refine in (False,) if args.no_refine else (False, True):
                refine, what = None, "the first stage alone"
                if with_refine:
                    given = args.refine and size_of(args.refine) == (w, h)
                    refine = args.refine if given else refine_workdir(tmp / f"ref-{w}", data, w, h)
                    what = "with the refinement" + ("" if given else " (untrained configs/refine.toml)")
                r = measure(data, vo, loc, refine, args.keyframes)
                print(
                    f"[bench follow] {w}x{h}, {what}, {nets}: Follower.step p50 {r['p50_ms']:.1f} ms, "
                    f"p99 {r['p99_ms']:.1f} ms per frame over {r['frames']} frames of a repeat "
                    f"({r['tracking']} tracking); {machine.model}, {cores} cores",
                    flush=True,
                )
    return 0
