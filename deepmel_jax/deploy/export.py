"""`python -m deepmel_jax.export --workdir RUN --out DIR`: a trained network as ONNX (jax2onnx) plus a JSON beside it.

The JSON says what deployment needs (input shape, dtype and channel order, output units, config, checkpoint step,
data fingerprint); deepmel_jax.deploy.Localizer runs the result. Export only: it never trains or evaluates.
"""

from __future__ import annotations

import datetime
import json
from pathlib import Path

import jax
import jax.numpy as jnp

from .. import atomic
from ..data import workdirs
from ..nets.inference import load_checkpoint
from .runtime import META_FILE, MODEL_FILE, require
from ..errors import DeepMELError

CHANNELS = [f"{frame}_{side}_{c}" for frame in ("source", "target") for side in ("left", "right") for c in "RGB"]


def export_model(model, params, out: str | Path, batch: int, height: int, width: int, extra: dict) -> Path:
    """Write out/deepmel.onnx (+ .onnx.data) and out/deepmel.json for `model` with `params`; return `out`.

    The graph takes uint8 [batch, height, width, 12] and returns float32 [batch, 3]; the uint8 normalisation is
    inside it, dropout is off. `extra` joins the JSON (config, checkpoint step, ...).
    """
    jax2onnx = require("jax2onnx", "python -m deepmel_jax.export", "export")
    require("onnx", "python -m deepmel_jax.export", "export")
    if batch < 1 or height < 1 or width < 1:
        raise DeepMELError(f"export: batch, height and width must be positive, got {batch}, {height}, {width}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    shape = (int(batch), int(height), int(width), 12)
    try:
        jax2onnx.to_onnx(lambda x: model.apply(params, x, train=False), [jax.ShapeDtypeStruct(shape, jnp.uint8)],
                         model_name="deepmel", return_mode="file", output_path=str(out / MODEL_FILE),
                         input_names=["images"], output_names=["pose"])
    except ValueError as e:  # e.g. an image too small for the pyramid's finest level
        raise DeepMELError(f"export at {width}x{height}: {e}") from None
    meta = {
        "format": "deepmel-onnx/1",
        "model_file": MODEL_FILE,
        "input": {"name": "images", "shape": list(shape), "dtype": "uint8", "layout": "NHWC", "channels": CHANNELS,
                  "range": [0, 255], "note": "RGB, resized to height x width; the network normalises to [-0.5, 0.5]"},
        "output": {"name": "pose", "shape": [int(batch), 3], "dtype": "float32", "fields": ["x_m", "y_m", "theta_rad"],
                   "frame": "T_tgt_src: the source keyframe's planar pose in the target keyframe's frame"},
        **extra,
        "exported_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "jax_version": jax.__version__,
    }
    atomic.write_text(out / META_FILE, json.dumps(meta, indent=2) + "\n")
    return out


def export(workdir: str | Path, out: str | Path, batch: int = 8, height: int | None = None,
           width: int | None = None) -> Path:
    """Export the workdir's best parameters (what deepmel_jax.load restores) at `batch` x `height` x `width`
    (default: the training size) into folder `out`; return `out`."""
    require("jax2onnx", "python -m deepmel_jax.export", "export")
    workdir = Path(workdir)
    model, params, cfg, step = load_checkpoint(workdir)
    return export_model(model, params, out, batch, height or cfg.data.image_height, width or cfg.data.image_width,
                        {"config": cfg.to_dict(), "checkpoint_step": step,
                         # posegraph.dataset_fingerprint, as training wrote it; None for older workdirs
                         "data_fingerprint": workdirs.read_summary(workdir).get("data_fingerprint"),
                         "workdir": str(workdir.resolve())})
