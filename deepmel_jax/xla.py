"""CPU XLA flags measured fastest for DeepMEL training (python -m deepmel_jax.bench train), set before JAX starts.

Only touches the XLA_FLAGS environment variable: never when the user set it, never when JAX will run on a GPU or
TPU, and only with flags the installed jaxlib accepts. It must run before any JAX backend is initialised
(command-line modules call it first thing), so it never imports jax itself.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import json
import os
import pkgutil
import subprocess
import sys

from . import atomic
from .config import cache_root

# oneDNN custom calls for the convolutions and dense layers instead of XNNPACK/YNN fusions: measured faster than
# XLA's defaults and than the YNN fusions with `python -m deepmel_jax.bench train` (docs/experiments.md,
# 2026-12-15, XLA CPU flags). DEEPMEL_XLA_FLAGS="" opts out.
# What makes it faster is the YNN fusions turned off: on jaxlib 0.10.2 (not built with XLA's oneDNN rewriter) the
# train step's compiled HLO has no custom call with or without the oneDNN flag (only XLA's own convolutions and
# dots). The flag stays for jaxlibs built with oneDNN, where it routes convolutions and dots to it; it costs
# nothing here.
FAST_CPU_FLAGS = (
    "--xla_cpu_experimental_onednn_custom_call=true --xla_cpu_use_xnnpack=false "
    "--xla_cpu_experimental_ynn_fusion_type=invalid"
)

PROBE_TIMEOUT_S = 300  # importing jax and starting the CPU client on 2 busy cores takes seconds, not minutes


def backend_started() -> bool:
    """Whether a JAX backend already exists in this process (then XLA_FLAGS can no longer change anything)."""
    xb = sys.modules.get("jax._src.xla_bridge")
    return bool(xb is not None and getattr(xb, "_backends", None))


def accelerator_plugins() -> list[str]:
    """The GPU/TPU PJRT plugins JAX would find (jax_plugins modules and entry points, libtpu), without importing
    jax: any of them makes the accelerator JAX's default platform."""
    found = [ep.name for ep in importlib.metadata.entry_points(group="jax_plugins")]
    spec = importlib.util.find_spec("jax_plugins")
    if spec is not None and spec.submodule_search_locations:
        found += [m.name for m in pkgutil.iter_modules(spec.submodule_search_locations)]
    if importlib.util.find_spec("libtpu") is not None:
        found.append("libtpu")
    # a GPU build installed as a distribution whose plugin registers no entry point here, or a jaxlib built with
    # CUDA/ROCm inside (container builds): its CPU-only flags must not reach a GPU run either
    for dist in importlib.metadata.distributions():
        name = (dist.metadata["Name"] or "").lower().replace("_", "-")
        if name.startswith(("jax-cuda", "jax-rocm")) or (
            name == "jaxlib" and ("cuda" in dist.version or "rocm" in dist.version)
        ):
            found.append(f"{name} {dist.version}")
    return sorted(set(found))


def runs_on_cpu() -> bool:
    """Whether JAX will compute on the CPU: JAX_PLATFORMS names only cpu, or it is unset and no accelerator
    plugin is installed."""
    named = [p.strip().lower() for p in os.environ.get("JAX_PLATFORMS", "").split(",") if p.strip()]
    if named:
        return all(p == "cpu" for p in named)
    return not accelerator_plugins()


def cpu_client_starts(flags: str) -> bool:
    """Whether a fresh process starts JAX's CPU client with XLA_FLAGS=flags (XLA aborts on a flag it does not know
    or a value it cannot parse)."""
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu", TF_CPP_MIN_LOG_LEVEL="3")
    proc = subprocess.run(
        [sys.executable, "-c", "import jax; jax.devices()"], env=env, capture_output=True, timeout=PROBE_TIMEOUT_S
    )
    return proc.returncode == 0


def accepted_flags(flags: str) -> str:
    """The flags of `flags` that the installed jaxlib accepts; probed in fresh processes once per jaxlib version
    and flag set, and remembered in <cache>/xla-flags.json."""
    if not flags.split():
        return ""
    cache = cache_root() / "xla-flags.json"
    key = f"jaxlib {importlib.metadata.version('jaxlib')}: {flags}"
    try:
        known = json.loads(cache.read_text())
    except (OSError, ValueError):
        known = {}
    if isinstance(known, dict) and isinstance(known.get(key), str):
        return known[key]
    try:
        if cpu_client_starts(flags):
            accepted = flags
        else:
            accepted = " ".join(f for f in flags.split() if cpu_client_starts(f))
            print(
                f"deepmel_jax.xla: this jaxlib rejects {sorted(set(flags.split()) - set(accepted.split()))}; "
                f"running without them",
                file=sys.stderr,
            )
    except subprocess.TimeoutExpired:
        return ""  # no verdict: run with XLA's defaults this time and probe again next time
    known = dict(known) if isinstance(known, dict) else {}
    known[key] = accepted
    try:
        cache.parent.mkdir(parents=True, exist_ok=True)
        atomic.write_text(cache, json.dumps(known, indent=1, sort_keys=True) + "\n")
    except OSError:
        pass  # a read-only cache only costs the probe again next time
    return accepted


def configure_cpu_flags(flags: str | None = None) -> str:
    """Set XLA_FLAGS to the measured-fastest CPU flags, when JAX will run on the CPU and the user did not set
    XLA_FLAGS; return the value in effect ("" when none).

    `flags` overrides the built-in set; so does the DEEPMEL_XLA_FLAGS environment variable. Flags the installed
    jaxlib does not accept are left out.
    """
    if "XLA_FLAGS" in os.environ:
        return os.environ["XLA_FLAGS"]
    if flags is None:
        flags = os.environ.get("DEEPMEL_XLA_FLAGS", FAST_CPU_FLAGS)
    if backend_started() or not runs_on_cpu():
        return ""
    flags = accepted_flags(flags)
    if flags:
        os.environ["XLA_FLAGS"] = flags
        # With YNN fusions switched off XLA logs "Unsupported fusion type: 0" at ERROR level once per fusion it
        # skips; that is the intended effect, not a fault, so keep it off the user's terminal.
        os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    return flags


COMPILE_CACHE_MIN_S = 0.5  # a program that compiles faster than this is not worth a file


def configure_compilation_cache() -> str:
    """Point JAX's persistent compilation cache at <cache_root>/xla-cache, so a command run again loads its
    compiled programs instead of compiling them anew (JAX keys each by the program, the jaxlib and the flags);
    return the folder ("" when off). Never overrides the user's JAX_COMPILATION_CACHE_DIR; DEEPMEL_COMPILE_CACHE=""
    turns it off, another value names the folder. Like configure_cpu_flags, it only sets environment variables
    and must run before jax is imported."""
    if "JAX_COMPILATION_CACHE_DIR" in os.environ:
        return os.environ["JAX_COMPILATION_CACHE_DIR"]
    where = os.environ.get("DEEPMEL_COMPILE_CACHE", str(cache_root() / "xla-cache"))
    if not where or backend_started():
        return ""
    os.environ["JAX_COMPILATION_CACHE_DIR"] = where
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", str(COMPILE_CACHE_MIN_S))
    return where


def configure_command() -> None:
    """What a command (`python -m deepmel_jax.X` that runs JAX) sets before jax is imported: the CPU XLA flags (and
    XLA's log level) and the compilation cache. A library import calls neither."""
    configure_cpu_flags()
    configure_compilation_cache()
