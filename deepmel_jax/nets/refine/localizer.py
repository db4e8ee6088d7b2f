"""The refined localizer: one call that regresses (the first stage: a trained network or a deployed Localizer) then
refines (this stage) a batch of keyframe pairs, with deepmel_jax.predict's contract.

    loc = RefinedLocalizer.open("runs/refine", "runs/default-loc", calibration=DATASET_ROOT)
    xi = loc.predict(images)        # float32 [B, 3], T_tgt_src = (x_m, y_m, theta_rad), as deepmel_jax.predict
    out = loc.localize(images)      # xi, first_stage, covariance [B, 3, 3], cost, num_valid, failed, start

images: uint8 [B, H, W, 12], channels [source left, source right, target left, target right] RGB each (the
networks' input). The taught (target) keyframe's points come from its own stereo pair in the same array.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from ...config import Config, RefineConfig, for_task
from ...data import depth, workdirs
from ...data.calibration import Calibration, load_calibration
from ...errors import ConfigError
from .. import inference
from ..chunks import checked_images
from .geometry import Camera
from .inputs import depth_params
from .model import Refiner
from .runtime import make_refine_fn, settings_from


class RefinedLocalizer:
    """A first stage (images [B, H, W, 12] -> [B, 3]) and a trained refinement at one image size and rig."""

    def __init__(self, first_stage: Callable, refiner: Refiner, params: dict, K: Calibration, rc, batch_size: int):
        self.first_stage = first_stage
        self.refiner = refiner
        self.params = params
        self.K = K
        self.depth = depth_params(rc)
        self.batch_size = int(batch_size)  # the pairs per call: as many as it trained on
        self.height, self.width = refiner.image_hw
        self._fn = make_refine_fn(refiner)

    @classmethod
    def open(cls, refine_workdir, first_stage, calibration, starts_deg=None) -> "RefinedLocalizer":
        """refine_workdir: `train --task refine`'s. first_stage: a localization network's workdir (loaded with
        deepmel_jax.load, run as evaluate runs it: with its eval.symmetric) or any callable images -> [B, 3] (a
        deploy.Localizer). calibration: a dataset root (its dataset.json) or a Calibration. starts_deg: the
        refinement's heading starts (default: the config default's refine.start_heading_deg)."""
        rc = RefineConfig()
        if starts_deg is not None:
            rc = dataclasses.replace(rc, start_heading_deg=[float(d) for d in starts_deg])
        rc, batch_size, data = workdirs.read_refinement(
            refine_workdir, rc, for_task(Config(), "refine").train.batch_size
        )
        if data is None:
            raise ConfigError(f"{Path(refine_workdir) / 'config.json'}: missing; the image size is not known")
        w, h = int(data["image_width"]), int(data["image_height"])
        calib = calibration if isinstance(calibration, Calibration) else load_calibration(calibration)
        K = depth.scaled_intrinsics(calib, w, h)
        refiner = Refiner(Camera.from_intrinsics(K), settings_from(rc), (h, w))
        if not callable(first_stage):
            model, net_params, net_cfg = inference.load(first_stage)
            if (net_cfg.data.image_width, net_cfg.data.image_height) != (w, h):
                raise ConfigError(
                    f"{first_stage}: a network of {net_cfg.data.image_width}x{net_cfg.data.image_height}, the "
                    f"refinement in {refine_workdir} was trained at {w}x{h}; use one size for both"
                )
            symmetric = net_cfg.eval.symmetric

            def first_stage(images, model=model, net_params=net_params):
                return inference.predict(model, net_params, images, symmetric=symmetric)

        return cls(first_stage, refiner, inference.load_refinement(refine_workdir, refiner), K, rc, batch_size)

    def _check(self, images) -> np.ndarray:
        return checked_images(
            images,
            self.height,
            self.width,
            12,
            "RefinedLocalizer",
            "the refinement's size; source left, source right, target left, target right",
            ConfigError,
        )

    def localize(self, images, first_stage: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Each pair regressed (or from first_stage [B, 3] where given) then refined: xi (the refined pose; the
        first stage's where the refinement failed), first_stage, covariance, cost, num_valid, failed, start."""
        images = self._check(images)
        init = np.asarray(self.first_stage(images) if first_stage is None else first_stage, np.float32)
        n, b = len(images), self.batch_size
        out: dict[str, list] = {}
        for i in range(0, n, b):
            part, x0 = images[i : i + b], init[i : i + b]
            k = len(part)
            pts = [depth.keyframe_points(im[..., 6:9], im[..., 9:12], self.K, self.depth) for im in part]
            batch = {
                "live": part[..., 0:3],
                "taught": part[..., 6:9],
                "points": np.stack([p.xyz_v for p in pts]),
                "valid": np.stack([p.valid for p in pts]),
                "uv": np.stack([p.uv for p in pts]),
                "init": x0,
            }
            if k < b:  # one compiled shape: the last chunk padded with its first pair
                batch = {key: np.concatenate([v, np.repeat(v[:1], b - k, 0)]) for key, v in batch.items()}
            for key, v in jax.device_get(self._fn(self.params, batch)).items():
                out.setdefault(key, []).append(np.asarray(v)[:k])
        if not n:
            return {"xi": np.empty((0, 3), np.float32), "first_stage": init.reshape(0, 3)}
        result = {key: np.concatenate(v) for key, v in out.items()}
        result["first_stage"] = init
        return result

    def predict(self, images) -> np.ndarray:
        return np.asarray(self.localize(images)["xi"], np.float32)

    __call__ = predict
