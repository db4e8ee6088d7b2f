"""`python -m deepmel_jax.refine`: arguments in, one call of `deepmel_jax.evaluation.refine`."""

from __future__ import annotations

if __name__ == "__main__":
    # As a command: the CPU XLA flags and the compilation cache before jax is imported. A library import changes
    # nothing.
    from deepmel_jax import xla as _xla

    _xla.configure_command()

import argparse
import sys
from pathlib import Path

from .errors import DeepMELError
from .evaluation import refine as library
from .evaluation.refine import evaluate_refinement


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deepmel_jax.refine", description=library.__doc__)
    p.add_argument("--refine", required=True, help="the refinement's workdir (train --task refine)")
    p.add_argument("--data", required=True, help="dataset root")
    p.add_argument(
        "--predictions",
        help="an evaluate output's predictions.npz: the first stage's poses "
        "(default: the truth plus refine.init_noise)",
    )
    p.add_argument("--baseline", help="a classical-baseline output folder (its predictions.npz)")
    p.add_argument("--out", required=True)
    p.add_argument("--max-pairs", type=int, default=0, help="an evenly spaced subset of each kind's pairs")
    p.add_argument("--basin-pairs", type=int, default=0)
    p.add_argument(
        "--init-noise",
        type=float,
        nargs=3,
        metavar=("X_M", "Y_M", "THETA_DEG"),
        help="without --predictions: the std of the noise added to the truth (default: refine.init_noise)",
    )
    p.add_argument(
        "--vo-init-noise",
        type=float,
        nargs=3,
        metavar=("X_M", "Y_M", "THETA_DEG"),
        help="the same for the VO pairs (default: --init-noise)",
    )
    p.add_argument("--config", default="default", help="the config whose split and sizes to use (default: default)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)
    try:
        evaluate_refinement(
            args.refine,
            args.data,
            config=args.config,
            overrides=args.set,
            predictions=args.predictions,
            baseline=args.baseline,
            out=args.out,
            max_pairs=args.max_pairs,
            basin_pairs=args.basin_pairs,
            init_noise=args.init_noise,
            vo_init_noise=args.vo_init_noise,
        )
    except DeepMELError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print((Path(args.out) / "refine.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
