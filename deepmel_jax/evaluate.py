"""`python -m deepmel_jax.evaluate`: arguments in, one call of `deepmel_jax.evaluation.evaluate`."""

from __future__ import annotations

if __name__ == "__main__":
    # As a command: the CPU XLA flags and the compilation cache before jax is imported. A library import changes
    # nothing.
    from deepmel_jax import xla as _xla

    _xla.configure_command()

import argparse
import sys
from pathlib import Path

from .deploy import runtime as deploy
from .errors import DeepMELError
from .evaluation import evaluate as library
from .evaluation.evaluate import evaluate
from .evaluation.refine import pooled_lines as refine_lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deepmel_jax.evaluate", description=library.__doc__)
    p.add_argument(
        "--vo",
        metavar="WORKDIR",
        help="workdir of the trained VO network (without it: the localization "
        "network alone, rmse.json of its cells and pooled figures only)",
    )
    p.add_argument("--loc", required=True, metavar="WORKDIR", help="workdir of the trained localization network")
    p.add_argument("--data", default=None, metavar="DIR", help="dataset root (default: the workdirs' config data)")
    p.add_argument(
        "--runs", type=int, nargs="+", default=None, metavar="R", help="test run ids (default: the config's test split)"
    )
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default: LOC_WORKDIR/eval)")
    p.add_argument(
        "--cell",
        type=int,
        nargs=2,
        default=None,
        metavar=("REPEAT", "TEACH"),
        help="the cell whose y and θ are plotted along the path (default: the median localization cell)",
    )
    p.add_argument(
        "--examples",
        type=int,
        nargs=2,
        action="append",
        default=[],
        metavar=("REPEAT", "TEACH"),
        help="also show this cell's worst pairs in report.html (repeatable; default: the three worst cells)",
    )
    p.add_argument(
        "--recall",
        type=float,
        nargs=2,
        action="append",
        default=None,
        metavar=("M", "DEG"),
        help="a recall threshold, translation m and heading deg (repeatable; default: the localization "
        "workdir's eval.recall_translation_m and recall_heading_deg)",
    )
    p.add_argument(
        "--baseline",
        default=None,
        metavar="DIR",
        help="a `python -m deepmel_jax.baseline` output folder to put side by side with the network",
    )
    p.add_argument(
        "--runtime",
        choices=deploy.RUNTIMES,
        default=None,
        help="evaluate each workdir's ONNX export (WORKDIR/onnx) with this runtime instead of JAX",
    )
    p.add_argument(
        "--precision",
        choices=deploy.PRECISIONS,
        default="auto",
        help="the runtime's precision (auto: bf16 only where the CPU has native bf16)",
    )
    p.add_argument(
        "--refine",
        default=None,
        metavar="WORKDIR",
        help="a trained refinement (train --task refine): every cell also refined from the networks' predictions, "
        "written to OUT/refine",
    )
    args = p.parse_args(argv)
    try:
        if args.vo is None:
            if args.baseline or args.runtime or args.cell or args.refine:
                p.error("--baseline, --runtime, --cell and --refine need --vo (the whole table and its report)")
            library.evaluate_loc(args.loc, data_root=args.data, runs=args.runs, out=args.out)
            return 0
        res = evaluate(
            args.vo,
            args.loc,
            data_root=args.data,
            runs=args.runs,
            out=args.out,
            cell=args.cell,
            baseline=args.baseline,
            runtime=args.runtime,
            precision=args.precision,
            example_cells=[tuple(c) for c in args.examples],
            recall_thresholds=args.recall,
            refine=args.refine,
        )
    except DeepMELError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(Path(res["out"], "rmse.md").read_text())
    print(f"report: {Path(res['out'], 'report.html')}")
    if "refine" in res:
        print("\n".join(refine_lines(res["refine"])))
        print(f"refinement table: {Path(res['out'], 'refine', 'refine.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
