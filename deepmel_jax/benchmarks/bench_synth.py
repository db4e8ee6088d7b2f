"""`python -m deepmel_jax.bench synth`: stereo keyframes per second of the synthetic world at 512x384, PNGs included.

Measures (1) a whole `generate` (worker start-up, world build, rendering, PNG writing, rename) and (2) one
process's steady render+write rate. Writes under a temporary folder and removes it; never touches the cache.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2


def main(argv: list[str] | None = None) -> int:
    from ..data.synth import dataset, get_preset, render, world

    ap = argparse.ArgumentParser(prog="python -m deepmel_jax.bench synth", description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="default", help="world to render (default: the default preset's world)")
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--height", type=int, default=384)
    ap.add_argument("--path-m", type=float, default=20.0, help="loop length: ~4 keyframes per metre per run")
    ap.add_argument("--runs", default="Teach,Sun Flare,Night,Snow", help="comma-separated run names of the preset")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args(argv)

    base = get_preset(args.preset)
    names = [n.strip() for n in args.runs.split(",")]
    runs = tuple(r for r in base.runs if r.name in names) or base.runs[:4]
    preset = replace(
        base, name=f"bench-{base.name}", width=args.width, height=args.height, path_length_m=args.path_m, runs=runs
    )
    tmp = Path(tempfile.mkdtemp(prefix="deepmel-bench-synth-"))
    try:

        def cpu_s():  # this process and its finished children (the pool's workers): robust on a shared machine
            own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
            return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime

        t0, c0 = time.perf_counter(), cpu_s()
        out = dataset.generate(preset, tmp / "data", seed=0, workers=args.workers, progress=False)
        wall = time.perf_counter() - t0
        cpu = cpu_s() - c0
        n_kf = sum(len(list((out / f"run_{r:06d}" / "images" / "left").glob("*.png"))) for r in range(len(runs)))
        disk = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())

        # one process, after set-up: the rate each worker sustains
        w = world.build_world(preset, 0)
        ren = render.Renderer(w, render.make_rig(preset.width, preset.height))
        _, kfs = dataset.plan(preset, 0)
        n1 = 0
        t_render = 0.0
        c_render = 0.0
        for r in range(len(runs)):
            scene = render.make_run_scene(w, r)
            t1, c1 = time.perf_counter(), time.process_time()
            for k in range(0, len(kfs[r].s), 8):
                left, right = ren.render_stereo(scene, kfs[r].T_w_v[k], [0, r, k])
                for side, img in (("l", left), ("r", right)):
                    cv2.imwrite(
                        str(tmp / f"{side}.png"),
                        cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                        dataset.png_params(preset.png_compression),
                    )
                n1 += 1
            t_render += time.perf_counter() - t1
            c_render += time.process_time() - c1
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(
        f"synth bench: {preset.width}x{preset.height}, world of preset '{base.name}' with a {args.path_m:g} m loop, "
        f"runs {', '.join(r.name for r in runs)}; {os.cpu_count()} CPU cores, {args.workers} workers"
    )
    print(
        f"  generate end to end : {n_kf} stereo keyframes in {wall:.1f} s = {n_kf / wall:.1f} keyframes/s "
        f"(worker start-up and world build included), {disk / 2**20:.1f} MiB"
    )
    print(
        f"  CPU time            : {cpu / n_kf * 1000:.0f} ms per stereo keyframe over all processes, i.e. "
        f"{2 * n_kf / cpu:.1f} keyframes/s on 2 cores of its own"
    )
    print(
        f"  one process, steady : {n1 / t_render:.1f} keyframes/s wall, {n1 / c_render:.1f} per CPU-second "
        f"({1000 * c_render / n1:.0f} ms CPU per stereo keyframe incl. 2 PNG writes)"
    )
    print(f"  machine load average during the run: {os.getloadavg()[0]:.1f} (other jobs share the cores)")
    return 0
