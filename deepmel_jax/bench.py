"""`python -m deepmel_jax.bench SUBCOMMAND [args]`: one entry point, a subcommand per measured figure.

Each subcommand lives in deepmel_jax/benchmarks/<name>.py as `main(argv)` and prints its figures.
Benchmarks measure speed and memory; tests never time anything.
"""

from __future__ import annotations

import importlib
import sys

SUBCOMMANDS = {
    "posegraph": "load time of a paper-sized graph and 100k random relative_transform calls",
    "pipeline": "batch pipeline samples/s, cold cache, at 128x96 and 512x384; --processes N: per process and aggregate",
    "synth": "synthetic world stereo keyframes/s at 512x384 including PNG writing",
    "train": "train-step samples/s at the default and paper sizes, XLA flag sets compared",
    "eval": "jitted evaluator samples/s at the default size and at 512x384",
    "baseline": "classical baseline keyframe pairs/s on the default data (128x96) and rendered at 512x384",
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in SUBCOMMANDS:
        print("usage: python -m deepmel_jax.bench SUBCOMMAND [args]\n\nsubcommands:")
        for name, what in SUBCOMMANDS.items():
            print(f"  {name:10s} {what}")
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    module = importlib.import_module(f"deepmel_jax.benchmarks.{argv[0]}")
    return int(module.main(argv[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main())
