"""`python -m deepmel_jax.bench baseline`: keyframe pairs/s of the classical baseline, one process, one cv2 thread.

On the default data (native 128x96): pairs of one VO and one localization cell, cold (stereo features computed
for each new keyframe, as in a table) and warm (features cached: matching and PnP only). At 512x384: pairs of
keyframes rendered from the tiny world (rendering not timed). It measures only; tests/test_baseline.py checks.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from ..data import sampling
from ..evaluation import baseline as bl


def time_table(frames: bl.FrameCache, table: np.ndarray) -> tuple[float, float]:
    """(seconds, success fraction) of localize_table over `table` with `frames` as it is (cold or warm)."""
    t0 = time.perf_counter()
    res = bl.localize_table(frames, table)
    return time.perf_counter() - t0, float(res["success"].mean()) if len(table) else 0.0


def on_data(root, features: str, num_pairs: int, runs: tuple[int, int]) -> None:
    from ..data.posegraph import PoseGraph

    graph = PoseGraph.from_dataset(root, check_images=False)
    calib = bl.load_calibration(root)
    params = bl.BaselineParams(features=features)
    for r, m in ((runs[0], runs[0]), runs):
        table = sampling.test_pairs(graph, r, m)[:num_pairs]
        frames = bl.FrameCache(root, calib, params)
        cold, ok = time_table(frames, table)
        warm, _ = time_table(frames, table)
        kind = "VO" if r == m else "loc"
        print(
            f"[bench baseline] {calib.width}x{calib.height} {features} {kind} cell (repeat {r}, teach {m}): "
            f"{len(table)} pairs, {100 * ok:.0f}% estimated; cold {len(table) / cold:.1f} pairs/s (features of "
            f"{len(frames)} keyframes included), warm {len(table) / warm:.1f} pairs/s (matching + PnP)",
            flush=True,
        )


def rendered(features: str, width: int, height: int, num_pairs: int) -> None:
    from ..data import synth
    from ..data.synth import dataset, render, world

    preset = synth.get_preset("tiny")
    w = world.build_world(preset, 0)
    _, kfs = dataset.plan(preset, 0)
    rig = render.make_rig(width, height)
    ren = render.Renderer(w, rig)
    scene = render.make_run_scene(w, 0)
    calib = bl.Calibration(width, height, rig.f, rig.cu, rig.cv, rig.baseline_m, rig.T_s_v, "synthetic rig")
    params = bl.BaselineParams(features=features)
    n = min(num_pairs + 1, len(kfs[0].s))
    grey = [
        [cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in ren.render_stereo(scene, kfs[0].T_w_v[k], k)] for k in range(n)
    ]
    t0 = time.perf_counter()
    frames = [bl.stereo_frame(left, right, calib, params) for left, right in grey]
    t_feat = time.perf_counter() - t0
    t0 = time.perf_counter()
    ok = [bl.estimate_pair(frames[k], frames[k + 1], calib, params).reason == "ok" for k in range(n - 1)]
    t_pair = time.perf_counter() - t0
    print(
        f"[bench baseline] {width}x{height} {features} rendered VO pairs: {n - 1} pairs, {100 * np.mean(ok):.0f}% "
        f"estimated; {(n - 1) / (t_feat + t_pair):.1f} pairs/s with one keyframe's features per pair "
        f"({1000 * t_feat / n:.0f} ms per stereo keyframe, {1000 * t_pair / (n - 1):.1f} ms matching + PnP)",
        flush=True,
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deepmel_jax.bench baseline", description=__doc__)
    p.add_argument("--data", default=None, metavar="DIR", help="dataset root (default: the default config's data)")
    p.add_argument("--features", choices=bl.FEATURES, default="sift")
    p.add_argument("--pairs", type=int, default=100, help="pairs per measured cell")
    p.add_argument(
        "--runs",
        type=int,
        nargs=2,
        default=(1, 3),
        metavar=("REPEAT", "TEACH"),
        help="the localization cell (the VO cell is REPEAT's)",
    )
    p.add_argument("--only", choices=("data", "rendered"), default=None)
    args = p.parse_args(argv)
    cv2.setNumThreads(1)  # as in the baseline's workers: one process per core
    if args.only != "rendered":
        root = args.data
        if root is None:
            from ..config import load_config
            from ..data import synth

            root = synth.ensure_dataset(load_config("default").data)
        on_data(root, args.features, args.pairs, tuple(args.runs))
    if args.only != "data":
        rendered(args.features, 512, 384, min(args.pairs, 30))
    return 0
