"""Where runs live and what they are run on: workdir files (config.json, summary.json, metrics.jsonl) and datasets.

Resolves `--data` (or the config's synthetic preset, generated once) into a pose graph, and reads what a trained
workdir recorded about itself. No model code, no JAX.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from .. import atomic
from ..config import Config, RefineConfig, config_from_dict
from ..errors import ConfigError, read_json
from . import sampling, synth
from .posegraph import PoseGraph

CONFIG_FILE = "config.json"
SUMMARY_FILE = "summary.json"
METRICS_FILE = "metrics.jsonl"


def default_workdir(cfg: Config) -> Path:
    return Path("runs") / f"{cfg.name}-{cfg.train.task}"


def data_root(cfg: Config, root: str | Path | None = None) -> Path:
    """`root` if given (it must exist), else the config's dataset: data.path, or its synthetic preset (generated)."""
    if root is None:
        return Path(synth.ensure_dataset(cfg.data))
    root = Path(root)
    if not root.is_dir():
        raise ConfigError(f"--data {root}: no such folder; point it at a dataset in the UTIAS layout")
    return root


def load_graph(cfg: Config, root: str | Path | None = None) -> PoseGraph:
    """The pose graph of `root` (else the config's dataset), read as the config's data section asks."""
    return PoseGraph.from_dataset(
        data_root(cfg, root), check_images=cfg.data.check_images, drop_dangling=cfg.data.drop_dangling
    )


def data_image_size(graph: PoseGraph) -> tuple[int, int, str] | None:
    """(width, height, what says so) of a dataset's images: dataset.json's camera, else the PNGs' headers when the
    graph checked them; None when the data does not say."""
    cam = graph.meta.get("camera") if isinstance(graph.meta, dict) else None
    if isinstance(cam, dict) and isinstance(cam.get("width"), int) and isinstance(cam.get("height"), int):
        return cam["width"], cam["height"], f"{graph.root / 'dataset.json'} (camera)"
    if graph.image_size is not None:
        return graph.image_size[0], graph.image_size[1], f"the images under {graph.root}"
    return None


def check_image_size(cfg: Config, graph: PoseGraph, what: str) -> None:
    """The network's input (data.image_width x image_height) must have the width/height ratio of the dataset's images
    when the data says what they are: the pipeline resizes every image to the input, and another ratio stretches it."""
    size = data_image_size(graph)
    if size is None:
        return
    w, h, source = size
    W, H = cfg.data.image_width, cfg.data.image_height
    if abs(W * h - H * w) > 0.01 * H * w:
        raise ConfigError(
            f"{what} takes {W}x{H} images (data.image_width/height) but {source} says the images are "
            f"{w}x{h}: resizing would stretch them (width/height {W / H:.3f} vs {w / h:.3f}); use data "
            f"of the network's aspect ratio, or a network trained with data.image_width/height in "
            f"the ratio {w}:{h}"
        )


def read_config(workdir: Path | str) -> Config:
    """The Config a workdir was trained with, with a one-line error when it is not a training workdir."""
    workdir = Path(workdir)
    return config_from_dict(
        read_json(
            workdir / CONFIG_FILE,
            f"{workdir}: not a training workdir (no {CONFIG_FILE}); "
            f"train one with `python -m deepmel_jax.train --workdir {workdir}`",
        )
    )


def check_task(cfg: Config, workdir: Path | str, task: str, flag: str) -> None:
    """A workdir given as --vo must hold a VO network and one given as --loc a localization network."""
    if cfg.train.task != task:
        raise ConfigError(
            f"{flag} {workdir}: holds a {cfg.train.task!r} network (train.task), not a {task!r} one; "
            f"pass the {task} workdir to {flag}"
        )


def read_network_pair(vo_workdir, loc_workdir, data_root=None) -> tuple[Config, Config | None, PoseGraph]:
    """(VO config, localization config or None, the graph evaluated on) of an --vo/--loc pair, checked before
    anything is loaded or computed: each workdir holds the network its flag names, and both take the data's image
    shape. loc_workdir None (a classical localizer): the VO config names the data."""
    vo_cfg = read_config(vo_workdir)
    check_task(vo_cfg, vo_workdir, "vo", "--vo")
    loc_cfg = None
    if loc_workdir is not None:
        loc_cfg = read_config(loc_workdir)
        check_task(loc_cfg, loc_workdir, "loc", "--loc")
    graph = load_graph(loc_cfg or vo_cfg, data_root)
    for flag, workdir, cfg in (("--vo", vo_workdir, vo_cfg), ("--loc", loc_workdir, loc_cfg)):
        if cfg is not None:
            check_image_size(cfg, graph, f"{flag} {workdir}")
    return vo_cfg, loc_cfg, graph


# [refine] keys of how the stage runs: the caller's, not the trained workdir's
REFINE_RUN_KEYS = ("start_heading_deg", "carry_starts")


def has_checkpoint(workdir: Path | str) -> bool:
    """Whether the workdir holds a latest checkpoint step (orbax's step folders under checkpoints/latest)."""
    latest = Path(workdir) / "checkpoints" / "latest"
    return latest.is_dir() and any(p.name.isdigit() for p in latest.iterdir())


def read_refinement(workdir: Path | str, rc: RefineConfig, batch_size: int) -> tuple[RefineConfig, int, dict | None]:
    """(the [refine] section a refinement workdir was trained with, except REFINE_RUN_KEYS taken from rc; the batch
    size it trained with, which it runs with too; its config.json's data section or None): rc and batch_size
    themselves where it has no config.json. ConfigError where it holds no trained refinement."""
    wd = Path(workdir)
    if not has_checkpoint(wd):
        earlier = (wd / "params.npz").is_file()
        raise ConfigError(
            f"{wd}: "
            + (
                "a refinement trained by an earlier version (params.npz, no checkpoints/); retrain it"
                if earlier
                else "no trained refinement there (no checkpoints/latest)"
            )
            + f" with python -m deepmel_jax.train --task refine --workdir {wd}"
        )
    if not (wd / CONFIG_FILE).is_file():
        return rc, batch_size, None
    saved = read_json(wd / CONFIG_FILE, f"{wd / CONFIG_FILE}: unreadable")
    known = {f.name for f in dataclasses.fields(rc)}
    unknown = sorted(set(saved.get("refine", {})) - known)
    if unknown:
        raise ConfigError(
            f"{wd / CONFIG_FILE}: [refine] {', '.join(unknown)} unknown to this version of deepmel-jax (a workdir "
            "trained by another version: retrain it, or remove the key if it only said how the stage ran)"
        )
    run = {k: getattr(rc, k) for k in REFINE_RUN_KEYS}
    trained_batch = saved.get("train", {}).get("batch_size", batch_size)
    return type(rc)(**{**saved.get("refine", {}), **run}), int(trained_batch), saved.get("data")


def read_summary(workdir: Path | str) -> dict:
    """summary.json of a workdir, {} when training has not finished (or the file is unreadable)."""
    try:
        return json.loads((Path(workdir) / SUMMARY_FILE).read_text())
    except (OSError, ValueError):
        return {}


def train_label_mean(workdir: Path | str, graph: PoseGraph, cfg: Config) -> np.ndarray:
    """The mean (x_m, y_m, theta_rad) of the workdir's training labels: the mean predictor's constant output.

    Read from summary.json (`train_label_mean`) when training stored it, else recomputed from the training table.
    """
    mu = read_summary(workdir).get("train_label_mean")
    if isinstance(mu, dict) and len(mu) == 3:
        return np.asarray([mu[k] for k in ("x_m", "y_m", "theta_rad")], np.float64)
    return sampling.train_label_mean(graph, cfg, str(workdir))


def label_dict(v) -> dict:
    """A planar pose as JSON: {x_m, y_m, theta_rad}."""
    return {"x_m": float(v[0]), "y_m": float(v[1]), "theta_rad": float(v[2])}


def provenance(workdir: Path | str) -> dict:
    """What a report says about where a network came from: paths, config, checkpoint steps, val RMSE."""
    workdir = Path(workdir).resolve()
    info: dict = {"workdir": str(workdir), "checkpoints": str(workdir / "checkpoints")}
    try:
        info["config"] = json.loads((workdir / CONFIG_FILE).read_text())
    except (OSError, ValueError):
        info["config"] = None
    summary = read_summary(workdir)
    for k in ("best_step", "steps", "val_rmse", "skill", "wall_s"):
        if k in summary:
            info[k] = summary[k]
    ck = workdir / "checkpoints"
    if ck.is_dir():
        # orbax step folders: checkpoints/best/<step>, checkpoints/latest/<step>; load() reads best
        info["checkpoint_steps"] = {
            sub.name: sorted(int(p.name) for p in sub.iterdir() if p.name.isdigit())
            for sub in sorted(ck.iterdir())
            if sub.is_dir()
        }
    return info


class MetricsLog:
    """metrics.jsonl: one JSON object per line. On resume, lines past the resumed step are dropped (they get redone)."""

    def __init__(self, path: Path, resume_step: int, primary: bool):
        self.path, self.primary = path, primary
        if primary and path.exists():
            kept = [line for line, rec in self._records() if rec.get("step", 0) <= resume_step]
            atomic.write_text(path, "".join(f"{k}\n" for k in kept))  # a kill here must not empty the log

    def _records(self):
        if self.path.exists():
            for line in self.path.read_text().splitlines():
                try:
                    yield line, json.loads(line)
                except ValueError:
                    continue  # a half-written line from a kill

    def write(self, record: dict) -> None:
        if self.primary:
            with self.path.open("a") as f:
                f.write(json.dumps(record) + "\n")

    def read(self) -> list[dict]:
        return [rec for _, rec in self._records()]
