"""`python -m deepmel_jax.export`: arguments in, one call of `deepmel_jax.deploy.export`."""

from __future__ import annotations

import argparse
import sys

from .deploy import export as library
from .deploy.export import export
from .deploy.runtime import META_FILE, MODEL_FILE
from .errors import DeepMELError


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deepmel_jax.export", description=library.__doc__)
    p.add_argument("--workdir", required=True, help="a training workdir (its best checkpoint is exported)")
    p.add_argument("--out", required=True, help="output folder for deepmel.onnx, deepmel.onnx.data, deepmel.json")
    p.add_argument("--batch", type=int, default=8, help="the graph's fixed batch (Localizer pads to it; default 8)")
    p.add_argument("--height", type=int, help="input height (default: the training config's)")
    p.add_argument("--width", type=int, help="input width (default: the training config's)")
    args = p.parse_args(argv)
    try:
        out = export(args.workdir, args.out, args.batch, args.height, args.width)
    except DeepMELError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"[export] {out / MODEL_FILE} and {out / META_FILE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
