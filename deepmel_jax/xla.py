"""CPU XLA flags measured fastest for DeepMEL training (python -m deepmel_jax.bench train), set before JAX starts.

Only touches the XLA_FLAGS environment variable, and never when the user set it; it must run before any JAX backend
is initialised (command-line modules call it first thing).
"""

from __future__ import annotations

import os
import sys

# oneDNN custom calls for the convolutions and dense layers instead of XNNPACK/YNN fusions. Measured by
# `python -m deepmel_jax.bench train` on the 2-core CPU machine (figures in configs/default.toml's header and the
# training report); the fallback `DEEPMEL_XLA_FLAGS=""` restores XLA's own defaults.
FAST_CPU_FLAGS = ("--xla_cpu_experimental_onednn_custom_call=true --xla_cpu_use_xnnpack=false "
                  "--xla_cpu_experimental_ynn_fusion_type=invalid")


def backend_started() -> bool:
    """Whether a JAX backend already exists in this process (then XLA_FLAGS can no longer change anything)."""
    xb = sys.modules.get("jax._src.xla_bridge")
    return bool(xb is not None and getattr(xb, "_backends", None))


def configure_cpu_flags(flags: str | None = None) -> str:
    """Set XLA_FLAGS to the measured-fastest CPU flags unless the user set XLA_FLAGS; return the value in effect.

    `flags` overrides the built-in set; so does the DEEPMEL_XLA_FLAGS environment variable. Harmless on GPU/TPU:
    the flags name CPU-only options.
    """
    if "XLA_FLAGS" in os.environ:
        return os.environ["XLA_FLAGS"]
    if flags is None:
        flags = os.environ.get("DEEPMEL_XLA_FLAGS", FAST_CPU_FLAGS)
    if backend_started():
        return os.environ.get("XLA_FLAGS", "")
    if flags:
        os.environ["XLA_FLAGS"] = flags
    return flags
