"""A dataset's stereo calibration: the rectified rig of its dataset.json, or a published UTIAS rig by name. Read by
the classical baseline, the refinement's depth and the refined localizer; never a silent default.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import geometry
from ..errors import ConfigError, DatasetError, read_json
from .synth.render import T_S_V as UTIAS_T_S_V  # the published real-rig transform, which the synthetic rig copies


@dataclass(frozen=True, eq=False)
class Calibration:
    """A rectified stereo rig: pinhole (f, cu, cv) in px for images of width x height, baseline in m, and
    T_s_v (left camera <- vehicle). `source` says where the numbers came from (a file or a named preset)."""

    width: int
    height: int
    f: float
    cu: float
    cv: float
    baseline_m: float
    T_s_v: np.ndarray
    source: str

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.f, 0.0, self.cu], [0.0, self.f, self.cv], [0.0, 0.0, 1.0]])

    def as_json(self) -> dict:
        return {
            "width": self.width,
            "height": self.height,
            "f": self.f,
            "cu": self.cu,
            "cv": self.cv,
            "baseline_m": self.baseline_m,
            "T_s_v": np.asarray(self.T_s_v).tolist(),
            "source": self.source,
        }


# The stereo intrinsics published with the UTIAS 2020 VT&R datasets (in no file of theirs), 512x384 images.
CALIBRATIONS = {
    "multiseason": Calibration(
        512,
        384,
        388.425,
        253.502,
        196.822,
        0.239946,
        UTIAS_T_S_V,
        "published UTIAS Multi Season calibration (--calibration multiseason)",
    ),
    "inthedark": Calibration(
        512,
        384,
        387.777,
        257.446,
        197.718,
        0.239965,
        UTIAS_T_S_V,
        "published UTIAS In The Dark calibration (--calibration inthedark)",
    ),
}


def calibration_from_meta(meta: dict, where: str) -> Calibration:
    """The rig of a dataset.json dict (keys "camera": {width, height, f, cu, cv, baseline_m} and "T_s_v")."""
    cam = meta.get("camera")
    missing = [] if isinstance(cam, dict) else ["camera"]
    if isinstance(cam, dict):
        missing = [f"camera.{k}" for k in ("width", "height", "f", "cu", "cv", "baseline_m") if k not in cam]
    if "T_s_v" not in meta:
        missing.append("T_s_v")
    if missing:
        raise DatasetError(
            f"{where}: no stereo calibration ({', '.join(missing)} missing); add them, or pass "
            f"--calibration NAME for a published rig ({', '.join(CALIBRATIONS)})"
        )
    try:
        vals = {k: float(cam[k]) for k in ("width", "height", "f", "cu", "cv", "baseline_m")}
        T = np.asarray(meta["T_s_v"], np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: camera / T_s_v must be numbers (a 4x4 list for T_s_v)") from None
    if T.shape != (4, 4) or not geometry.is_se3(T, 1e-4):
        raise DatasetError(f"{where}: T_s_v is not a 4x4 rigid transform")
    if not all(np.isfinite(v) and v > 0 for v in vals.values()):
        raise DatasetError(f"{where}: camera width, height, f, cu, cv and baseline_m must be positive numbers")
    return Calibration(
        int(vals["width"]), int(vals["height"]), vals["f"], vals["cu"], vals["cv"], vals["baseline_m"], T, where
    )


def load_calibration(root: Path | str, name: str | None = None, truth: bool = False) -> Calibration:
    """The named published rig when `name` is given, else the rig in `root`/dataset.json; a one-line error when
    there is neither (never a silent default).

    truth=True: the rig the images were made with, for evaluation: dataset.json's "calibration_truth" block (a
    synthetic world whose written calibration is off, docs/data.md), else the written calibration of a synthetic
    world without one (exact there); a one-line error for any other dataset, whose true rig nobody knows."""
    if name:
        if name not in CALIBRATIONS:
            raise ConfigError(f"--calibration {name!r}: unknown; choose one of {', '.join(CALIBRATIONS)}")
        return CALIBRATIONS[name]
    path = Path(root) / "dataset.json"
    meta = read_json(
        path,
        f"{root}: no dataset.json, so no stereo calibration; pass --calibration NAME "
        f"({', '.join(CALIBRATIONS)}: the published UTIAS rigs)",
    )
    meta = meta if isinstance(meta, dict) else {}
    if truth:
        block = meta.get("calibration_truth")
        if isinstance(block, dict):
            return calibration_from_meta(block, f"{path} (calibration_truth)")
        if meta.get("generator") != "deepmel_jax.synth":
            raise DatasetError(f"{path}: no calibration_truth block; only the synthetic world knows its true rig")
    return calibration_from_meta(meta, str(path))
