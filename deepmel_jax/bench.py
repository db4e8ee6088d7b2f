"""`python -m deepmel_jax.bench SUBCOMMAND [SUBCOMMAND ...] [args]`: one entry point, a subcommand per measured figure.

Each subcommand lives in deepmel_jax/benchmarks/bench_<name>.py as `main(argv)` and prints its figures; several
subcommands in one run (`bench train infer --vs-torch --json P`) each get the same arguments, in order.
Benchmarks measure speed and memory; tests never time anything.
"""

from __future__ import annotations

import importlib
import sys

from .benchmarks import harness

SUBCOMMANDS = {
    "posegraph": "load time of a paper-sized graph and 100k random relative_transform calls",
    "pipeline": "batch pipeline samples/s, cold cache, at 128x96 and 512x384; --processes N: per process and aggregate",
    "synth": "synthetic world stereo keyframes/s at 512x384 including PNG writing",
    "train": "train-step samples/s at the paper and default sizes, fp32/bf16, [--vs-torch]",
    "infer": "inference samples/s per backend (JAX, ONNX Runtime, OpenVINO f32/bf16), [--vs-torch]",
    "eval": "jitted evaluator samples/s at the default size and at 512x384",
    "baseline": "classical baseline keyframe pairs/s on the default data (128x96) and rendered at 512x384",
    "follow": "Follower.step latency per live frame (p50, p99) at 128x96 and 512x384, with and without the refinement",
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    names = []
    while argv and argv[0] in SUBCOMMANDS:
        names.append(argv.pop(0))
    if not names:
        print("usage: python -m deepmel_jax.bench SUBCOMMAND [SUBCOMMAND ...] [args]\n\nsubcommands:")
        for name, what in SUBCOMMANDS.items():
            print(f"  {name:10s} {what}")
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    modules = [importlib.import_module(f"deepmel_jax.benchmarks.bench_{name}") for name in names]
    unknown = unknown_arguments([m.parser() for m in modules if hasattr(m, "parser")], argv)
    if unknown:
        print(
            f"python -m deepmel_jax.bench {' '.join(names)}: unrecognized arguments: {' '.join(unknown)}",
            file=sys.stderr,
        )
        return 2
    plans = [(name, m.plan_lines(list(argv))) for name, m in zip(names, modules) if hasattr(m, "plan_lines")]
    if plans:
        total = sum(harness.print_plan(name, lines) for name, lines in plans)
        harness.split_budget([(name, sum(e for _, e in lines)) for name, lines in plans])
        args, _ = modules[0].parser().parse_known_args(list(argv))
        harness.settle_options(args)
        print(f"[bench] ~{total / 60:.1f} min estimated in all; {harness.estimate_note(args)}", flush=True)
        if args.plan:
            return 0
    rc = 0
    for module in modules:
        rc = max(rc, int(module.main(list(argv)) or 0))
    return rc


def unknown_arguments(parsers: list, argv: list[str]) -> list[str]:
    """The arguments of argv that none of the parsers accepts (subcommands that share one command line parse it
    leniently; a mistyped option must still be an error, not silently ignored)."""
    if not parsers:
        return []
    left = [p.parse_known_args(argv)[1] for p in parsers]
    return [a for a in left[0] if all(a in rest for rest in left[1:])]


if __name__ == "__main__":
    sys.exit(main())
