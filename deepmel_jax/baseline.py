"""`python -m deepmel_jax.baseline`: arguments in, one call of `deepmel_jax.evaluation.baseline`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import DeepMELError
from .evaluation import baseline as library
from .evaluation.baseline import CALIBRATIONS, FEATURES, baseline


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deepmel_jax.baseline", description=library.__doc__)
    p.add_argument("--data", default=None, metavar="DIR", help="dataset root (default: the config's data)")
    p.add_argument("--config", default="default", help="config name or path: the splits and the mean predictor")
    p.add_argument(
        "--runs", type=int, nargs="+", default=None, metavar="R", help="test run ids (default: the config's test split)"
    )
    p.add_argument("--features", choices=FEATURES, default="sift")
    p.add_argument(
        "--calibration",
        choices=sorted(CALIBRATIONS),
        default=None,
        help="a published rig for real data without dataset.json (default: the data's dataset.json)",
    )
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default: runs/baseline-FEATURES)")
    p.add_argument("--workers", type=int, default=None, metavar="N", help="processes (default: one per core)")
    args = p.parse_args(argv)
    try:
        res = baseline(args.data, args.config, args.runs, args.features, args.calibration, args.out, args.workers)
    except DeepMELError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(Path(res["out"], "rmse.md").read_text())
    s = res["summary"]
    print(
        f"[baseline] {s['pairs']} pairs in {s['wall_time_s']:.1f} s ({s['pairs_per_s']} pairs/s, "
        f"{s['workers']} workers); wrote {res['out']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
