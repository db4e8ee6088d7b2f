"""`python -m deepmel_jax.train`: arguments in, one call of `deepmel_jax.training.train`."""

from __future__ import annotations

if __name__ == "__main__":
    # As a command: the CPU XLA flags and the compilation cache before jax is imported. A library import changes
    # nothing.
    from deepmel_jax import xla as _xla

    _xla.configure_command()

import argparse
import shlex
import sys

from .config import load_config
from .errors import ConfigError, DeepMELError
from .training import refine as refine_training
from .training import train as library
from .training.control import Interrupted
from .training.train import train_and_evaluate


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m deepmel_jax.train",
        description=library.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--config", default="default", help="config name in configs/ or a TOML path (default: default)")
    p.add_argument(
        "--task",
        choices=("vo", "loc", "refine"),
        help="label table: VO (adjacent keyframes) or "
        "localization (default: the config's train.task); refine: the second stage ([refine], trained by "
        "[train] with [train.refine] over it)",
    )
    p.add_argument(
        "--data",
        help="dataset root in the UTIAS layout (default: the config's synthetic preset, "
        "generated once into ~/.cache/deepmel-jax/synth or $DEEPMEL_CACHE)",
    )
    p.add_argument("--workdir", help="output folder (default: runs/<config>-<task>); an existing one is resumed")
    p.add_argument("--init-from", help="start from another workdir's best parameters (e.g. loc from VO)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override, e.g. --set train.max_steps=100 (repeatable)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    try:
        overrides = list(args.set) + ([f'train.task="{args.task}"'] if args.task else [])
        cfg = load_config(args.config, overrides)
        if cfg.train.task == "refine":
            if args.init_from:
                raise ConfigError("--init-from: the refinement starts from its own initialisation (train.seed)")
            refine_training.train_and_evaluate(cfg, args.workdir, data_root=args.data, progress=not args.no_progress)
        else:
            train_and_evaluate(
                cfg, args.workdir, data_root=args.data, init_from=args.init_from, progress=not args.no_progress
            )
    except Interrupted as e:
        # the same command resumes: the workdir (given or default) holds the checkpoint just saved
        command = shlex.join(["python", "-m", "deepmel_jax.train", *(sys.argv[1:] if argv is None else argv)])
        print(f"error: {e}; resume with: {command}", file=sys.stderr)
        return 128 + e.signum
    except DeepMELError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
