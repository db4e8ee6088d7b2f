"""Run an exported DeepMEL network (`python -m deepmel_jax.export`) with OpenVINO or ONNX Runtime on the CPU.

`Localizer.open(dir).predict(images)` has deepmel_jax.predict's contract without JAX; it must not import JAX or
training code, so a deployment needs only numpy and one runtime (the optional `[deploy]` extra).
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Callable

import numpy as np

from .. import cpu
from ..errors import DeepMELError, read_json
from ..nets.chunks import checked_images, run_in_chunks

MODEL_FILE = "deepmel.onnx"  # the export writes the weights beside it as deepmel.onnx.data
META_FILE = "deepmel.json"
EXTRA_HINT = "pip install 'deepmel-jax[{extra}]'"
RUNTIMES = ("openvino", "onnxruntime")
PRECISIONS = ("auto", "f32", "bf16")


def auto_precision(runtime: str, machine: cpu.CPU | None = None) -> str:
    """The precision precision="auto" runs at: "bf16" on OpenVINO where the CPU has native bf16 (AMX or
    AVX-512-bf16), else "f32" (emulated bf16 is slower than f32; ONNX Runtime's CPU provider runs f32 only)."""
    machine = machine or cpu.this_cpu()
    return "bf16" if runtime == "openvino" and machine.native_bf16 else "f32"


def require(module: str, what: str, extra: str = "deploy"):
    """Import an optional package, or raise a one-line DeepMELError naming the extra that installs it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise DeepMELError(
            f"{what} needs the optional package '{module}', which is not installed: {EXTRA_HINT.format(extra=extra)}"
        ) from None


def read_meta(path: str | Path) -> dict:
    """The JSON that `python -m deepmel_jax.export` writes beside the ONNX file."""
    meta_path = Path(path) / META_FILE
    if not meta_path.is_file() or not (Path(path) / MODEL_FILE).is_file():
        raise DeepMELError(
            f"{path}: not an exported DeepMEL model (no {META_FILE} and {MODEL_FILE}); export one "
            f"with `python -m deepmel_jax.export --workdir RUN --out {path}`"
        )
    return read_json(meta_path, f"{meta_path}: missing", DeepMELError)


def _openvino_runner(model_path: Path, precision: str, threads: int | None) -> Callable[[np.ndarray], np.ndarray]:
    ov = require("openvino", "runtime='openvino'")
    # LATENCY: one inference request using every core, which is what one fixed-batch call at a time wants.
    config = {"INFERENCE_PRECISION_HINT": precision, "PERFORMANCE_HINT": "LATENCY"}
    if threads:
        config["INFERENCE_NUM_THREADS"] = int(threads)
    compiled = ov.Core().compile_model(str(model_path), "CPU", config)
    request = compiled.create_infer_request()
    return lambda x: np.array(request.infer({0: x})[compiled.output(0)], dtype=np.float32)


def _onnxruntime_runner(model_path: Path, precision: str, threads: int | None) -> Callable[[np.ndarray], np.ndarray]:
    ort = require("onnxruntime", "runtime='onnxruntime'")
    if precision != "f32":
        raise DeepMELError(
            f"precision={precision!r}: ONNX Runtime's CPU provider runs this model in float32 only; "
            "use precision='f32', or runtime='openvino' for bf16"
        )
    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = int(threads)
    session = ort.InferenceSession(str(model_path), opts, providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    return lambda x: np.asarray(session.run(None, {name: x})[0], dtype=np.float32)


_RUNNERS = {"openvino": _openvino_runner, "onnxruntime": _onnxruntime_runner}


class Localizer:
    """An exported network on one CPU runtime: `predict(images uint8 [B, H, W, 12]) -> np.float32 [B, 3]`.

    The ONNX graph has a fixed batch (the export's); any B is cut into chunks of it and the last one padded, as
    deepmel_jax.predict does. Outputs are (x_m, y_m, theta_rad) of T_tgt_src. A Localizer is itself a `predict`
    callable: `localizer(images)`.
    """

    def __init__(self, run: Callable[[np.ndarray], np.ndarray], meta: dict, runtime: str, precision: str):
        self._run = run
        self.meta = meta
        self.runtime = runtime
        self.precision = precision
        self.batch_size, self.height, self.width, self.channels = (int(n) for n in meta["input"]["shape"])

    @classmethod
    def open(
        cls, path: str | Path, runtime: str = "openvino", precision: str = "auto", threads: int | None = None
    ) -> "Localizer":
        """Compile the export in folder `path` for `runtime` ("openvino"|"onnxruntime") at `precision`
        ("f32"|"bf16": OpenVINO's INFERENCE_PRECISION_HINT, bf16 on AMX/AVX-512-bf16 where the CPU has it, emulated
        and slow where not; "auto": bf16 only where it is native, see auto_precision). `.precision` is the one
        chosen."""
        if runtime not in RUNTIMES:
            raise DeepMELError(f"runtime={runtime!r}: expected one of {', '.join(RUNTIMES)}")
        if precision not in PRECISIONS:
            raise DeepMELError(f"precision={precision!r}: expected one of {', '.join(PRECISIONS)}")
        if precision == "auto":
            precision = auto_precision(runtime)
        meta = read_meta(path)
        return cls(_RUNNERS[runtime](Path(path) / MODEL_FILE, precision, threads), meta, runtime, precision)

    def predict(self, images) -> np.ndarray:
        images = checked_images(
            images,
            self.height,
            self.width,
            self.channels,
            "Localizer.predict",
            "the export's size; resize the images or export at this size with --height/--width",
        )
        return run_in_chunks(lambda x: self._run(np.ascontiguousarray(x)), images, self.batch_size)

    __call__ = predict

    def __repr__(self) -> str:
        return (
            f"Localizer({self.runtime}, {self.precision}, batch {self.batch_size}, "
            f"{self.width}x{self.height}, step {self.meta.get('checkpoint_step')})"
        )
