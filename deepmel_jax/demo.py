"""`bin/demo`: the system end to end on the embedded synthetic world, printing its figures and where results are.

Generate (or reuse) the data, train the VO network (shorter than the config's steps so the demo stays short on a
CPU), train the localization network, run the classical baseline, evaluate every test (repeat, teach) pair, train
the refinement and evaluate with it, and follow one pair with and without it. The default config, `refine`, is
both stages; `--config default` is the first stage alone (the paper's pipeline at CPU size). No library logic
lives here.
"""

from __future__ import annotations

if __name__ == "__main__":
    # As a command: the CPU XLA flags and the compilation cache before jax is imported. A library import changes
    # nothing.
    from deepmel_jax import xla as _xla

    _xla.configure_command()

import argparse
import sys
import time
from pathlib import Path

from .config import load_config
from .data import synth
from .errors import DeepMELError
from .evaluation import baseline, evaluate, follow, integrity, tables
from .evaluation import refine as refine_eval
from .training import refine as refine_training
from .training import train


def headline(ev: dict, fo: dict) -> list[str]:
    """The figures a user looks at first: pooled localization skill, VO drift per run, path following."""
    lines = []
    if ev.get("baseline"):
        lines.append(ev["baseline"]["beats"] + " (evaluate's rmse.md and report.html have the table)")
    lines += [line for key in ("pooled", "pooled_unseen") if (line := tables.pooled_line(ev, key, "loc"))]
    for d in ev.get("vo_drift", []):
        lines.append(
            f"VO drift, {d['name']} (run {d['run']}): {d['end_error_m']:.2f} m after {d['path_length_m']:.1f} m "
            f"({d['end_error_pct']:.1f} %), heading {d['end_heading_error_deg']:.1f}°"
        )
    f, lo = fo["rmse_fused"], fo["rmse_loc"]
    lines.append(
        f"path following, {fo['repeat_name']} on {fo['teach_name']} ({fo['n']} keyframes): fused y "
        f"{follow.fmt(f['y_m'], '.3f')} m / θ {follow.fmt(f['theta_deg'], '.2f')}° vs localization alone "
        f"y {follow.fmt(lo['y_m'], '.3f')} m / θ {follow.fmt(lo['theta_deg'], '.2f')}°"
    )
    return lines


def refined_follow_line(fo: dict) -> str:
    """Path following with the refinement: its fused error and its integrity (availability, HMI, lost)."""
    f, it = fo["rmse_fused"], fo["integrity"]
    return (
        f"path following with refinement, {fo['repeat_name']} on {fo['teach_name']}: fused y "
        f"{follow.fmt(f['y_m'], '.3f')} m / θ {follow.fmt(f['theta_deg'], '.2f')}°, tracking {it['availability']:.1%}, "
        f"{integrity.hmi_text(it)}, {fo['status_counts'].get('lost', 0)} lost"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bin/demo", description=__doc__)
    p.add_argument(
        "--config",
        default="refine",
        help="config name in configs/ or a TOML path (default: refine, both stages; default: the first stage alone)",
    )
    p.add_argument("--out", default="runs/demo", help="folder for both workdirs, the evaluation and path following")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    p.add_argument(
        "--vo-steps",
        type=int,
        default=1000,
        help="train.max_steps for the VO network (default 1000, about 3.5 min on 2 cores; 0 = the config's)",
    )
    args = p.parse_args(argv)
    out = Path(args.out)
    t0 = time.time()
    try:
        cfg = load_config(args.config, args.set)
        data_root = synth.ensure_dataset(cfg.data)
        print(f"[demo] data: {data_root}", flush=True)

        vo_over = list(args.set) + ['train.task="vo"']
        if args.vo_steps:
            vo_over.append(f"train.max_steps={args.vo_steps}")
        vo_cfg = load_config(args.config, vo_over)
        print("[demo] 1/4 training the VO network", flush=True)
        train.train_and_evaluate(vo_cfg, out / "vo", data_root=data_root)

        loc_cfg = load_config(args.config, list(args.set) + ['train.task="loc"'])
        print("[demo] 2/4 training the localization network", flush=True)
        train.train_and_evaluate(loc_cfg, out / "loc", data_root=data_root)

        results = {
            "VO workdir": out / "vo",
            "localization workdir": out / "loc",
            "loss curves": out / "loc" / "loss_curve.png",
        }
        print(
            "[demo] 3/4 the classical baseline, then both networks, on every (repeat, teach) pair of the test runs",
            flush=True,
        )
        baseline.baseline(data_root=data_root, config=args.config, out=out / "baseline")
        ev = evaluate.evaluate(
            out / "vo", out / "loc", data_root=data_root, out=out / "eval", baseline=out / "baseline"
        )
        results.update(
            {
                "RMSE table": out / "eval" / "rmse.md",
                "report": out / "eval" / "report.html",
                "classical baseline": out / "baseline" / "rmse.md",
            }
        )
        if cfg.refine.enabled:
            print("[demo] 3b: the refinement stage (train, then the test table with and without it)", flush=True)
            refine_training.train_and_evaluate(cfg, out / "refine", data_root=data_root)  # prints its summary line
            rv = refine_eval.evaluate_refinement(
                out / "refine",
                data_root,
                args.config,
                args.set,
                predictions=out / "eval" / "predictions.npz",
                baseline=out / "baseline",
                out=out / "refine_eval",
            )
            results["refinement table"] = out / "refine_eval" / "refine.md"
            refined = refine_eval.pooled_lines(rv)
        else:
            refined = []
        print("[demo] 4/4 path following", flush=True)
        teach, repeat = ev.get("follow_pair") or (None, None)
        fo = follow.follow(
            out / "vo", out / "loc", teach_run=teach, repeat_run=repeat, data_root=data_root, out=out / "follow"
        )
        figures = headline(ev, fo) + refined
        results["path following"] = out / "follow" / "follow.json"
        results["path-following plots"] = out / "follow" / "follow_path.png"
        if cfg.refine.enabled:
            print("[demo] 4b: path following with the refinement", flush=True)
            fr = follow.follow(
                out / "vo",
                out / "loc",
                teach_run=teach,
                repeat_run=repeat,
                data_root=data_root,
                out=out / "follow_refined",
                refine=out / "refine",
            )
            figures.append(refined_follow_line(fr))
            results["refined path following"] = out / "follow_refined" / "follow.json"
    except DeepMELError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"[demo] done in {time.time() - t0:.0f} s.")
    for line in figures:
        print(f"  {line}")
    print("Results:")
    for what, where in results.items():
        print(f"  {what:22s} {where}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
