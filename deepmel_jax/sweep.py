"""`python -m deepmel_jax.sweep`: the demo's recipe over routes and training seeds (deepmel_jax.recipes.sweep)."""

from __future__ import annotations

if __name__ == "__main__":
    # As a command: the CPU XLA flags and the compilation cache before jax is imported. A library import changes
    # nothing.
    from deepmel_jax import xla as _xla

    _xla.configure_command()

import argparse
import sys

from .errors import DeepMELError
from .recipes import sweep as library


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deepmel_jax.sweep", description=library.__doc__)
    p.add_argument("--config", default="refine", help="the recipe's config (default: refine, the demo's)")
    p.add_argument("--routes", type=int, nargs="+", default=[0], help="data.synth_seed of each route (default: 0)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="train.seed of each cell (default: 0)")
    p.add_argument(
        "--full-grid",
        action="store_true",
        help="every (route, seed); default: every seed on the first route, the first seed on the others",
    )
    p.add_argument(
        "--out", default="runs/sweep", help="the sweep's folder, one subfolder per cell (default: %(default)s)"
    )
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    p.add_argument("--vo-steps", type=int, default=1000, help="train.max_steps of the VO network, as bin/demo's")
    p.add_argument(
        "--cell-minutes",
        type=float,
        default=30.0,
        help="the estimate's time per cell until this sweep has timed a stage of its own (default: %(default)s, "
        "about bin/demo's on 2 CPU cores)",
    )
    p.add_argument("--plan", action="store_true", help="print the plan and the estimate, run nothing")
    args = p.parse_args(argv)
    try:
        cells = library.plan_cells(args.routes, args.seeds, args.full_grid)
        if args.plan:
            library.print_plan(args.out, cells, args.config, args.cell_minutes * 60)
            return 0
        table = library.run_sweep(args.out, cells, args.config, args.set, args.vo_steps, prior_s=args.cell_minutes * 60)
    except DeepMELError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(library.sweep_markdown(table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
