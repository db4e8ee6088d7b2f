"""Run a fixed-batch forward function over any number of samples, and check the images a deployed localizer is
given: numpy only, so the JAX path (`inference.predict`), the exported-runtime path (`deploy.Localizer`) and the
refined one (`RefinedLocalizer`) share them.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from ..errors import DeepMELError


def run_in_chunks(forward: Callable[[np.ndarray], np.ndarray], images: np.ndarray, chunk: int) -> np.ndarray:
    """float32 [B, D] (D = the forward's output width, 3 for a pose): `forward` over `images` in chunks of exactly
    `chunk` rows, the last one padded with copies of its first row (their outputs dropped), so one compiled shape
    serves every call. No images: [0, 3]."""
    n = images.shape[0]
    out = np.empty((0, 3), np.float32)  # allocated [n, D] once the first chunk shows D
    for i in range(0, n, chunk):
        part = images[i : i + chunk]
        k = len(part)
        if k < chunk:
            part = np.concatenate([part, np.repeat(part[:1], chunk - k, axis=0)])
        y = np.asarray(forward(part))[:k]
        if i == 0:
            out = np.empty((n,) + y.shape[1:], np.float32)
        out[i : i + k] = y
    return out


def checked_images(
    images, height: int, width: int, channels: int, who: str, size_hint: str, error: type = DeepMELError
) -> np.ndarray:
    """images as an array, or `error` naming `who`: they must be uint8 [B, height, width, channels] (size_hint says
    whose size that is and what to do about another)."""
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[1:] != (height, width, channels):
        raise error(
            f"{who}: expected images [B, {height}, {width}, {channels}] ({size_hint}), got shape {images.shape}"
        )
    if images.dtype != np.uint8:
        raise error(f"{who}: expected uint8 images (0-255, normalised inside the network), got {images.dtype}")
    return images
