"""CPU XLA flags measured fastest for DeepMEL training (python -m deepmel_jax.bench train), set before JAX starts.

Only touches the XLA_FLAGS environment variable, and never when the user set it; it must run before any JAX backend
is initialised (command-line modules call it first thing).
"""

from __future__ import annotations

import os
import sys

# oneDNN custom calls for the convolutions and dense layers instead of XNNPACK/YNN fusions. Measured with
# `python -m deepmel_jax.bench train` on the shared 2-core CPU machine (fresh process per flag set, same minute):
# 128x96 default net 205 -> 264 samples/s (batch 32), 512x384 paper net 2.3 -> 3.8 samples/s (batch 8); keeping
# the YNN fusions on is slower than both (193 and 2.1). DEEPMEL_XLA_FLAGS="" opts out.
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
        # With YNN fusions switched off XLA logs "Unsupported fusion type: 0" at ERROR level once per fusion it
        # skips; that is the intended effect, not a fault, so keep it off the user's terminal.
        os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    return flags
