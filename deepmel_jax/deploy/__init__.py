"""Deployment layer: the ONNX export of a workdir and the `Localizer` that runs it without JAX (OpenVINO, ONNX Runtime).

`from deepmel_jax.deploy import Localizer` is the runtime's entry point; the runtime module imports numpy only.
"""

from .runtime import Localizer

__all__ = ["Localizer"]
