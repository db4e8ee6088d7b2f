"""`python -m deepmel_jax.follow`: arguments in, one call of `deepmel_jax.evaluation.follow` (follow or follow_all)."""

from __future__ import annotations

if __name__ == "__main__":
    # As a command: the CPU XLA flags and the compilation cache before jax is imported. A library import changes
    # nothing.
    from deepmel_jax import xla as _xla

    _xla.configure_command()

import argparse
import json
import sys

from .errors import DeepMELError
from .evaluation import baseline
from .evaluation.follow import run as library


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deepmel_jax.follow", description=library.__doc__)
    p.add_argument("--vo", required=True, metavar="WORKDIR", help="workdir of the trained VO network")
    p.add_argument("--loc", default=None, metavar="WORKDIR", help="workdir of the trained localization network")
    p.add_argument(
        "--localizer",
        choices=("network", "baseline"),
        default="network",
        help="localize with the network (--loc) or the classical stereo-feature baseline",
    )
    p.add_argument("--features", choices=("sift", "orb"), default="sift", help="the baseline's features")
    p.add_argument(
        "--calibration",
        default=None,
        choices=sorted(baseline.CALIBRATIONS),
        help="the baseline's published rig calibration for real data without dataset.json",
    )
    p.add_argument("--teach", type=int, default=None, metavar="RUN", help="run used as the teach experience")
    p.add_argument("--repeat", type=int, default=None, metavar="RUN", help="run followed live")
    p.add_argument("--data", default=None, metavar="DIR", help="dataset root (default: the workdirs' config data)")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="eval.KEY=VALUE",
        help="an eval setting over the workdirs' own, e.g. --set eval.follow_recovery=true (repeatable)",
    )
    p.add_argument(
        "--refine",
        default=None,
        metavar="WORKDIR",
        help="refine the network's localizations and VO steps with this refinement (train --task refine) and fuse "
        "by its covariance",
    )
    p.add_argument(
        "--all",
        action="store_true",
        help="every ordered pair of the test runs (network localizer), one integrity table in --out",
    )
    p.add_argument(
        "--repeats",
        type=int,
        nargs="+",
        default=None,
        metavar="RUN",
        help="with --all: only the pairs whose live run is one of these (e.g. a held-out condition's runs)",
    )
    p.add_argument(
        "--split",
        choices=("test", "val"),
        default="test",
        help="with --all: the test runs' pairs (default) or the validation runs' (where options are chosen)",
    )
    args = p.parse_args(argv)
    if args.all:
        try:
            res = library.follow_all(
                args.vo,
                args.loc,
                data_root=args.data,
                out=args.out,
                overrides=args.set,
                refine=args.refine,
                repeats=args.repeats,
                split=args.split,
            )
        except DeepMELError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(json.dumps(res["pooled"], indent=2))
        return 0
    try:
        res = library.follow(
            args.vo,
            args.loc,
            args.teach,
            args.repeat,
            data_root=args.data,
            out=args.out,
            localizer=args.localizer,
            features=args.features,
            calibration=args.calibration,
            overrides=args.set,
            refine=args.refine,
        )
    except DeepMELError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(
        json.dumps(
            {
                k: res[k]
                for k in (
                    "teach",
                    "repeat",
                    "n",
                    "localizer",
                    "rmse_loc",
                    "rmse_fused",
                    "localization_failures",
                    "teach_choice_differs_fraction",
                    "teach_choice_offset_mean",
                    "status_counts",
                    "relocalizations",
                    "integrity",
                )
            },
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
