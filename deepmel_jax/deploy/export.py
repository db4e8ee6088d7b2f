"""`python -m deepmel_jax.export --workdir RUN --out DIR`: a trained network as an ONNX graph plus a JSON beside it.

The graph is written node by node from the parameters with `onnx`'s helpers (the `[deploy]` extra, in the project's
own environment); the JSON says what deployment needs (input shape, dtype and channel order, output units, config,
checkpoint step, data fingerprint). deepmel_jax.deploy.Localizer runs the result. Export only: never trains.
"""

from __future__ import annotations

import datetime
import itertools
import json
from pathlib import Path

import jax
import numpy as np

from .. import atomic
from ..data import workdirs
from ..errors import DeepMELError
from ..nets.inference import load_checkpoint
from ..nets.model import DeepMEL, adaptive_bin_edges
from .runtime import META_FILE, MODEL_FILE, require

CHANNELS = [f"{frame}_{side}_{c}" for frame in ("source", "target") for side in ("left", "right") for c in "RGB"]
OPSET = 17  # the last opset with ReduceMax/ReduceMean axes as attributes; ONNX Runtime and OpenVINO both run it
LRN = dict(size=5, alpha=1e-4, beta=0.75, bias=2.0)  # model.local_response_norm's defaults


class _Graph:
    """The nodes and initializers of one exported network (NCHW inside), and each layer's output (`taps`)."""

    def __init__(self, onnx, params: dict):
        self.onnx, self.params, self.nodes, self.inits = onnx, params, [], []
        self.taps: list[tuple[str, str]] = []  # (Flax module name, ONNX tensor): conv outputs before ReLU, denses
        self._ids = itertools.count()

    def const(self, array) -> str:
        name = f"const_{next(self._ids)}"
        self.inits.append(self.onnx.numpy_helper.from_array(np.ascontiguousarray(array), name))
        return name

    def op(self, op_type: str, *inputs: str, **attrs) -> str:
        out = f"{op_type.lower()}_{next(self._ids)}"
        self.nodes.append(self.onnx.helper.make_node(op_type, list(inputs), [out], **attrs))
        return out

    def conv(self, name: str, x: str, stride: int, pad: int) -> str:
        p = self.params[name]
        kernel = np.asarray(p["kernel"], np.float32)  # Flax HWIO -> ONNX OIHW
        y = self.op(
            "Conv",
            x,
            self.const(kernel.transpose(3, 2, 0, 1)),
            self.const(np.asarray(p["bias"], np.float32)),
            kernel_shape=list(kernel.shape[:2]),
            strides=[stride, stride],
            pads=[pad] * 4,
        )
        self.taps.append((name, y))
        return y

    def dense(self, name: str, x: str) -> str:
        p = self.params[name]
        y = self.op(
            "Gemm", x, self.const(np.asarray(p["kernel"], np.float32)), self.const(np.asarray(p["bias"], np.float32))
        )
        self.taps.append((name, y))
        return y

    def slice(self, x: str, start: int, end: int, axis: int) -> str:
        return self.op("Slice", x, *(self.const(np.array([v], np.int64)) for v in (start, end, axis)))


def onnx_graph(model: DeepMEL, params, batch: int, height: int, width: int, taps: bool = False):
    """`model.apply(params, images)` (dropout off, the pose output) as an onnx.ModelProto, float32 throughout.

    The same layers as model.DeepMEL, op for op: uint8 NHWC in, normalised, transposed to NCHW; Conv (kernels
    HWIO -> OIHW), ReLU, LRN, MaxPool 3x3/2 VALID; the siamese fusions' local correlation as padded slices, products
    and channel means; the pyramid's PyTorch-adaptive bins as sliced ReduceMax, each level transposed back to
    [n, n, C] row-major; Gemm for every Dense. With `taps`, every conv and dense output (before its ReLU) is a graph
    output too, named after its Flax module, for op-by-op checks against `capture_intermediates`.
    """
    onnx = require("onnx", "python -m deepmel_jax.export", "deploy")
    helper, TensorProto = onnx.helper, onnx.TensorProto
    if model.fusion not in ("early", "correlation", "hybrid"):
        raise DeepMELError(f"export: model.fusion={model.fusion!r} has no ONNX form")
    g = _Graph(onnx, params["params"])
    x = g.op("Cast", "images", to=TensorProto.FLOAT)
    x = g.op("Sub", g.op("Mul", x, g.const(np.float32(1.0 / 255.0))), g.const(np.float32(0.5)))  # normalize_images
    x = g.op("Transpose", x, perm=[0, 3, 1, 2])
    h, w = height, width

    def relu_lrn(y):
        y = g.op("Relu", y)
        return g.op("LRN", y, **LRN) if model.use_lrn else y

    def pool(y):
        return g.op("MaxPool", y, kernel_shape=[3, 3], strides=[2, 2])

    def lower(y, prefix=""):  # conv1, (LRN,) pool, conv2 (, LRN): the map size after it is the same for every prefix
        return relu_lrn(g.conv(f"{prefix}conv2", pool(relu_lrn(g.conv(f"{prefix}conv1", y, 4, 2))), 1, 2))

    h, w = _conv_out(h, 11, 4, 2), _conv_out(w, 11, 4, 2)
    h, w = (h - 3) // 2 + 1, (w - 3) // 2 + 1  # conv2 keeps the size (5x5, pad 2)
    if model.fusion == "early":
        x = lower(x)
    else:
        halves = [g.slice(x, 0, 6, 1), g.slice(x, 6, 12, 1)]
        prefix = "pair_" if model.fusion == "hybrid" else ""
        src, tgt = (lower(half, prefix) for half in halves)
        d = model.corr_max_disp
        padded = g.op("Pad", tgt, g.const(np.array([0, 0, d, d, 0, 0, d, d], np.int64)))
        corr = [
            g.op(
                "ReduceMean",
                g.op("Mul", src, g.slice(g.slice(padded, dy, dy + h, 2), dx, dx + w, 3)),
                axes=[1],
                keepdims=1,
            )
            for dy in range(2 * d + 1)
            for dx in range(2 * d + 1)
        ]
        parts = corr + [src, tgt] + ([lower(x)] if model.fusion == "hybrid" else [])
        x = g.op("Concat", *parts, axis=1)
    x = pool(x)
    h, w = (h - 3) // 2 + 1, (w - 3) // 2 + 1
    for name in ("conv3", "conv4", "conv5"):
        x = g.op("Relu", g.conv(name, x, 1, 1))
    levels = tuple(model.spp_levels)
    if h < max(levels) or w < max(levels):
        raise DeepMELError(
            f"export at {width}x{height}: feature map {h}x{w} is smaller than the pyramid's finest "
            f"level {max(levels)}; use a larger input image"
        )
    feats = []
    for n in levels:
        rows = g.op(
            "Concat",
            *(g.op("ReduceMax", g.slice(x, r0, r1, 2), axes=[2], keepdims=1) for r0, r1 in adaptive_bin_edges(h, n)),
            axis=2,
        )  # [B, C, n, W]
        grid = g.op(
            "Concat",
            *(g.op("ReduceMax", g.slice(rows, c0, c1, 3), axes=[3], keepdims=1) for c0, c1 in adaptive_bin_edges(w, n)),
            axis=3,
        )  # [B, C, n, n]
        feats.append(
            g.op("Reshape", g.op("Transpose", grid, perm=[0, 2, 3, 1]), g.const(np.array([batch, -1], np.int64)))
        )
    x = g.op("Concat", *feats, axis=1)
    for i in range(len(model.fc_features)):
        x = g.op("Relu", g.dense(f"fc{i + 1}", x))
    g.nodes.append(helper.make_node("Identity", [g.dense("pose", x)], ["pose"]))
    graph = helper.make_graph(
        g.nodes,
        "deepmel",
        [helper.make_tensor_value_info("images", TensorProto.UINT8, [batch, height, width, 12])],
        [helper.make_tensor_value_info("pose", TensorProto.FLOAT, [batch, 3])],
        g.inits,
    )
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="deepmel_jax")
    proto.ir_version = 8  # what opset 17 needs; ONNX Runtime and OpenVINO read it
    onnx.checker.check_model(proto)
    if taps:  # after the check, which wants shapes that these extra outputs leave to the runtime
        proto.graph.output.extend(helper.make_tensor_value_info(t, TensorProto.FLOAT, None) for _, t in g.taps)
    return proto, g.taps


def _conv_out(size: int, kernel: int, stride: int, pad: int) -> int:
    return (size + 2 * pad - kernel) // stride + 1


def export_model(model, params, out: str | Path, batch: int, height: int, width: int, extra: dict) -> Path:
    """Write out/deepmel.onnx (+ .onnx.data, the weights) and out/deepmel.json for `model` with `params`; return
    `out`. The graph takes uint8 [batch, height, width, 12] and returns float32 [batch, 3] (onnx_graph); `extra`
    joins the JSON (config, checkpoint step, ...)."""
    onnx = require("onnx", "python -m deepmel_jax.export", "deploy")
    if batch < 1 or height < 1 or width < 1:
        raise DeepMELError(f"export: batch, height and width must be positive, got {batch}, {height}, {width}")
    proto, _ = onnx_graph(model, params, int(batch), int(height), int(width))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    shape = (int(batch), int(height), int(width), 12)
    for stale in (out / MODEL_FILE, out / f"{MODEL_FILE}.data"):  # save_model appends to an existing .data file
        stale.unlink(missing_ok=True)
    onnx.save_model(
        proto,
        str(out / MODEL_FILE),
        save_as_external_data=True,
        all_tensors_to_one_file=True,
        location=f"{MODEL_FILE}.data",
        size_threshold=1024,
    )
    meta = {
        "format": "deepmel-onnx/1",
        "model_file": MODEL_FILE,
        "input": {
            "name": "images",
            "shape": list(shape),
            "dtype": "uint8",
            "layout": "NHWC",
            "channels": CHANNELS,
            "range": [0, 255],
            "note": "RGB, resized to height x width; the network normalises to [-0.5, 0.5]",
        },
        "output": {
            "name": "pose",
            "shape": [int(batch), 3],
            "dtype": "float32",
            "fields": ["x_m", "y_m", "theta_rad"],
            "frame": "T_tgt_src: the source keyframe's planar pose in the target keyframe's frame",
        },
        **extra,
        "exported_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "jax_version": jax.__version__,
    }
    atomic.write_text(out / META_FILE, json.dumps(meta, indent=2) + "\n")
    return out


def export(
    workdir: str | Path, out: str | Path, batch: int = 8, height: int | None = None, width: int | None = None
) -> Path:
    """Export the workdir's best parameters (what deepmel_jax.load restores) at `batch` x `height` x `width`
    (default: the training size) into folder `out`; return `out`."""
    require("onnx", "python -m deepmel_jax.export", "deploy")
    workdir = Path(workdir)
    model, params, cfg, step = load_checkpoint(workdir)
    return export_model(
        model,
        params,
        out,
        batch,
        height or cfg.data.image_height,
        width or cfg.data.image_width,
        {
            "config": cfg.to_dict(),
            "checkpoint_step": step,
            # posegraph.dataset_fingerprint, as training wrote it; None for older workdirs
            "data_fingerprint": workdirs.read_summary(workdir).get("data_fingerprint"),
            "workdir": str(workdir.resolve()),
        },
    )
