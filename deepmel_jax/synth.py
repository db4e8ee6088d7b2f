"""`python -m deepmel_jax.synth --preset NAME --out DIR [--seed N] [--workers N] [--nuisances A,B]` or `--preview DIR`.

Parses arguments and calls one library function of `deepmel_jax.data.synth` (generate or preview); prints where
the result is.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

from .data.synth import generate, preview
from .data.synth.presets import NUISANCES, PRESETS, get_preset, with_nuisances
from .errors import DeepMELError


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deepmel_jax.synth", description=__doc__.splitlines()[0])
    ap.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default="default",
        help="; ".join(f"{k}: {p.description}" for k, p in PRESETS.items()),
    )
    ap.add_argument("--out", help="dataset folder to create (must not exist, or be a finished/interrupted run)")
    ap.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    ap.add_argument(
        "--size",
        metavar="WxH",
        help="render the preset's world, runs and pose graph at this image size "
        "instead of its own (e.g. 512x384, the paper's)",
    )
    ap.add_argument(
        "--nuisances",
        metavar="A,B",
        default="",
        help=f"turn these nuisances of a real robot's data on (docs/data.md): {', '.join(NUISANCES)}",
    )
    ap.add_argument("--workers", type=int, default=None, help="render processes (default: one per CPU core)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--preview", metavar="DIR", help="write the contact sheet and path plot of dataset DIR")
    args = ap.parse_args(argv)
    try:
        if args.preview:
            for p in preview(args.preview):
                print(p)
            return 0
        if not args.out:
            ap.error("--out DIR is required (or --preview DIR)")
        preset = with_nuisances(get_preset(args.preset), *[n for n in args.nuisances.split(",") if n])
        if args.size:
            try:
                w, h = (int(v) for v in args.size.lower().split("x"))
            except ValueError:
                ap.error(f"--size {args.size}: expected WIDTHxHEIGHT, e.g. 512x384")
            if w < 32 or h < 32:
                ap.error(f"--size {args.size}: images of at least 32x32")
            preset = replace(preset, width=w, height=h, name=f"{preset.name}-{w}x{h}")
        t0 = time.time()
        out = generate(preset, args.out, seed=args.seed, workers=args.workers, progress=not args.no_progress)
        print(f"synth: '{preset.name}' seed {args.seed} in {out} ({time.time() - t0:.1f} s)")
        return 0
    except DeepMELError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
