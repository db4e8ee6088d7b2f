"""The teach map a Follower follows: a teach run (its keyframes, poses and images) and what depends on it alone,
computed once: the route (the candidates' relative poses, each keyframe in the first one's frame), the variance
heads' and the refinement's calibrations, the refinement's taught points. `TeachMap.build` makes one from a
dataset, `save` writes it to one folder with a manifest, `TeachMap.load` reads it back.

Reads the dataset or the map folder; `save` is the only writer.
"""

from __future__ import annotations

import contextlib
import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ... import atomic
from ...config import Config, EvalConfig
from ...data import posegraph
from ...data.calibration import Calibration, load_calibration
from ...data.depth import KeyframePoints
from ...data.posegraph import PoseGraph
from ...errors import ConfigError, DatasetError, DeepMELError
from ...nets import inference
from ...nets.checkpoints import Checkpoints
from .live import open_live
from .teach import Route

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
ARRAYS = "map.npz"
ROUTE_KEYS = ("cand_idx", "cand_valid", "cand_rel", "T_0_teach", "spacing_m")


class MapGraph:
    """The pose graph a loaded map answers for: the teach run's keyframes and images in the map folder (the
    dataset layout, posegraph.image_path), nothing of any other run."""

    def __init__(self, root: Path, teach_run: int, poses: np.ndarray, name: str, closed_loop: bool):
        self.root, self.teach_run, self._poses, self.name, self.closed_loop = root, teach_run, poses, name, closed_loop
        self.meta = {"runs": [{"run": teach_run, "name": name}]}

    def run(self, run: int):
        if run != self.teach_run:
            raise DatasetError(f"{self.root}: a teach map holds run {self.teach_run} only, not run {run}")
        return self

    def poses(self, run: int) -> np.ndarray:
        self.run(run)
        return self._poses

    def run_name(self, run: int) -> str:
        self.run(run)
        return self.name

    def image_path(self, v, side: str) -> Path:
        return posegraph.image_path(self.root, v, side)


@dataclass
class TeachMap:
    """Teach run `teach_run` of `graph` (a dataset's PoseGraph, or a loaded map's MapGraph) for networks at width x
    height (None: any). What build computed: route (Route, None: Route.of at the follower's settings), scales (the
    variance heads' validation calibrations, {"loc": [3], "vo": [3]}), refine_calibration ({"loc", "vo"}:
    refined.calibrate's), points (the refinement's taught points per teach vertex) and the manifest."""

    graph: object
    teach_run: int = 0
    width: int | None = None
    height: int | None = None
    scales: dict = field(default_factory=dict)
    route: Route | None = None
    refine_calibration: dict | None = None
    points: dict = field(default_factory=dict)
    manifest: dict = field(default_factory=dict)

    @classmethod
    def of_dataset(cls, data_root, teach_run: int = 0) -> "TeachMap":
        """The teach run of the dataset at data_root as it is: nothing computed ahead (a Follower computes what it
        needs when it starts)."""
        graph = PoseGraph.from_dataset(Path(data_root), check_images=False)
        graph.run(teach_run)
        return cls(graph, int(teach_run))

    @classmethod
    def build(
        cls,
        data_root,
        teach_run: int,
        vo,
        loc,
        refine=None,
        config: Sequence[str] | EvalConfig | None = None,
        features: str = "sift",
    ) -> "TeachMap":
        """The map of teach run `teach_run` of the dataset at data_root for these workdirs (Follower's vo, loc,
        refine, config): the route at config's window and gates, the calibrations on the dataset's validation
        tables and the refinement's taught points of every teach keyframe, computed once."""
        plain = cls.of_dataset(data_root, teach_run)
        leg, source = open_live(plain, vo, loc, refine, config, features)
        source.live_odometry()  # the VO head's calibration
        with contextlib.ExitStack() as stack:
            source.localizer(stack)  # the localization's calibration
        cfg = leg.cfg
        stage = getattr(source, "stage", None)
        teach = plain.graph.poses(teach_run)
        points = {(teach_run, int(p)): stage.data.points.get((teach_run, int(p))) for p in teach} if stage else {}
        manifest = {
            "format_version": FORMAT_VERSION,
            "teach_run": int(teach_run),
            "teach_name": plain.graph.run_name(teach_run),
            "dataset": str(plain.graph.root),
            "image_size": [cfg.data.image_width, cfg.data.image_height],
            "calibration": _rig_or_none(plain.graph.root),
            "follow_window": int(cfg.eval.follow_window),
            "closed_loop": bool(leg.route.loop),
            "vo": _workdir(vo),
            "loc": _workdir(loc) if leg.loc_cfg is not None else "baseline",
            "refine": None if stage is None else _refinement(refine),
        }
        cal = None if stage is None else {"loc": leg.cache.loc_calibration, "vo": leg.cache.vo_calibration}
        scales = {k: np.asarray(v, np.float64) for k, v in leg.scales.items()}
        w, h = cfg.data.image_width, cfg.data.image_height
        return cls(plain.graph, int(teach_run), w, h, scales, leg.route, cal, points, manifest)

    def check_workdirs(self, vo, loc, refine) -> None:
        """A ConfigError in one line where a built map's calibrations were made with other workdirs than these."""
        if not self.manifest:
            return
        given = {
            "vo": str(Path(vo).resolve()),
            "loc": "baseline" if loc == "baseline" else str(Path(loc).resolve()),
            "refine": None if refine is None else str(Path(refine).resolve()),
        }
        for key, path in given.items():
            made = self.manifest.get(key)
            made = made["workdir"] if isinstance(made, dict) else made
            if made != path:
                raise ConfigError(
                    f"teach map {self.graph.root} was built with --{key} {made}, not {path}: build one for these"
                )

    def route_for(self, gates: EvalConfig) -> Route:
        """The map's route with gates' agreement tolerance; a ConfigError where gates ask for another window."""
        if gates.follow_window != self.route.window:
            raise ConfigError(
                f"teach map {self.graph.root} was built for eval.follow_window = {self.route.window}, not "
                f"{gates.follow_window}: build it again with that window"
            )
        return self.route.with_gate(gates.follow_gate_m)

    def check(self, cfg: Config) -> None:
        """A ConfigError in one line where cfg's networks run at another image size than the map's, or its dataset's
        rig is not the map's."""
        size = (cfg.data.image_width, cfg.data.image_height)
        if self.width is not None and size != (self.width, self.height):
            raise ConfigError(
                f"teach map {self.graph.root} (run {self.teach_run}) was made for {self.width}x{self.height} images, "
                f"not {size[0]}x{size[1]} (data.image_width/height): build a map for these networks"
            )

    def check_rig(self, calibration) -> None:
        """A ConfigError in one line where the live rig (a Calibration, or a dataset root with one) is not the
        map's."""
        ours = self.manifest.get("calibration") if self.manifest else _rig_or_none(self.graph.root)
        if ours is None:
            raise ConfigError(f"teach map {self.graph.root} records no rig (its dataset has no calibration)")
        theirs = rig(calibration)
        if theirs != ours:
            diff = ", ".join(f"{k} {ours[k]} not {theirs[k]}" for k in ours if ours[k] != theirs[k])
            raise ConfigError(
                f"teach map {self.graph.root} was made for another rig ({diff}): build a map for this one"
            )

    # ------------------------------------------------------------------------------------------------ save, load

    def save(self, path) -> Path:
        """One folder: manifest.json, map.npz (the teach poses, the route, the calibrations' arrays, the taught
        points), dataset.json (the rig) and the teach keyframes' images in the dataset layout, copied as they are."""
        if self.route is None or not self.manifest:
            raise ConfigError("TeachMap.save: only a map made by TeachMap.build can be saved")
        out = Path(path)
        if (out / MANIFEST).exists():
            raise ConfigError(f"{out}: holds a teach map already; save to a new folder")
        out.mkdir(parents=True, exist_ok=True)
        teach = self.graph.poses(self.teach_run)
        for p in teach:
            for side in ("left", "right"):
                dst = posegraph.image_path(out, (self.teach_run, int(p)), side)
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(self.graph.image_path((self.teach_run, int(p)), side), dst)
        if (Path(self.graph.root) / "dataset.json").exists():
            shutil.copyfile(Path(self.graph.root) / "dataset.json", out / "dataset.json")
        arrays = {"teach_poses": np.asarray(teach, np.int64)}
        arrays.update({f"route_{k}": np.asarray(getattr(self.route, k)) for k in ROUTE_KEYS})
        arrays.update({f"scale_{k}": np.asarray(v, np.float64) for k, v in self.scales.items()})
        if self.points:
            keys = sorted(self.points)
            arrays["points_pose"] = np.asarray([p for _, p in keys], np.int64)
            for name in ("xyz_v", "uv", "valid"):
                arrays[f"points_{name}"] = np.stack([getattr(self.points[v], name) for v in keys])
        with atomic.replacing(out / ARRAYS) as tmp:
            np.savez(tmp, **arrays)
        manifest = {**self.manifest, "refine_calibration": self.refine_calibration}
        atomic.write_text(out / MANIFEST, json.dumps(manifest, indent=2) + "\n")
        return out

    @classmethod
    def load(cls, path) -> "TeachMap":
        """A map saved by `save`; a ConfigError in one line for a folder that holds none or one of another format."""
        root = Path(path)
        try:
            manifest = json.loads((root / MANIFEST).read_text())
        except FileNotFoundError:
            raise ConfigError(f"{root}: no {MANIFEST}, not a teach map (TeachMap.build(...).save({root}))") from None
        if manifest.get("format_version") != FORMAT_VERSION:
            raise ConfigError(
                f"{root / MANIFEST}: teach map format {manifest.get('format_version')}, this code reads "
                f"{FORMAT_VERSION}: build the map again"
            )
        with np.load(root / ARRAYS) as z:
            a = {k: z[k] for k in z.files}
        run = int(manifest["teach_run"])
        loop = bool(manifest["closed_loop"])
        graph = MapGraph(root, run, a["teach_poses"], manifest["teach_name"], loop)
        fields = {k: a[f"route_{k}"] for k in ROUTE_KEYS}
        route = Route(
            fields["cand_idx"],
            fields["cand_valid"],
            fields["cand_rel"],
            fields["T_0_teach"],
            loop,
            0.0,
            fields["spacing_m"],
        )
        scales = {k.removeprefix("scale_"): v for k, v in a.items() if k.startswith("scale_")}
        points = {}
        if "points_pose" in a:
            for i, p in enumerate(a["points_pose"]):
                points[(run, int(p))] = KeyframePoints(a["points_xyz_v"][i], a["points_uv"][i], a["points_valid"][i])
        w, h = manifest["image_size"]
        cal = manifest.pop("refine_calibration", None)
        return cls(graph, run, w, h, scales, route, cal, points, manifest)


def rig(calibration) -> dict:
    """A rig (a Calibration, or a dataset root whose dataset.json has one) as the map records it: image size,
    focal length and principal point (px), baseline (m), T_s_v."""
    c = calibration if isinstance(calibration, Calibration) else load_calibration(calibration)
    out = {k: getattr(c, k) for k in ("width", "height", "f", "cu", "cv", "baseline_m")}
    return {
        **{k: (int(v) if k in ("width", "height") else float(v)) for k, v in out.items()},
        "T_s_v": np.asarray(c.T_s_v, np.float64).tolist(),
    }


def _rig_or_none(root) -> dict | None:
    """The dataset's rig, None where its dataset.json names none (the networks need none)."""
    try:
        return rig(root)
    except DeepMELError:
        return None


def _workdir(workdir) -> dict:
    """A network workdir as the manifest records it: its path and the checkpoint step follow loads."""
    step = inference.load_checkpoint(workdir)[3]
    return {"workdir": str(Path(workdir).resolve()), "step": int(step)}


def _refinement(workdir) -> dict:
    with Checkpoints(workdir, read_only=True) as ck:
        step = ck.latest.latest_step()
    return {"workdir": str(Path(workdir).resolve()), "step": None if step is None else int(step)}
