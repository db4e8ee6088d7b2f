"""What this machine's CPU is (model, cores, AVX2 / AVX-512 / AMX, native bf16), read once from /proc/cpuinfo.

The one place asked by everything that picks a precision or a backend (bench's bf16 rows, the deployed Localizer's
precision="auto") and by every record that names the machine (bench records, training's summary.json). Pure
parsing plus one cached read; it imports no JAX and no runtime, so the deployment can use it.
"""

from __future__ import annotations

import functools
import os
import platform
from dataclasses import dataclass
from pathlib import Path

CPUINFO = Path("/proc/cpuinfo")


@dataclass(frozen=True)
class CPU:
    """One machine's CPU: `model` ("model name"), `cores` (logical CPUs this process may run on), `flags` (the
    feature flags /proc/cpuinfo lists: "avx2", "avx512f", "amx_bf16", ...), `mhz` (the clock it reports, or None)."""

    model: str
    cores: int
    flags: frozenset[str] = frozenset()
    mhz: float | None = None

    @property
    def avx2(self) -> bool:
        return "avx2" in self.flags

    @property
    def avx512f(self) -> bool:
        return "avx512f" in self.flags

    @property
    def amx_bf16(self) -> bool:
        """Intel AMX tiles with bf16 matrix multiply (Sapphire Rapids and later)."""
        return "amx_bf16" in self.flags and "amx_tile" in self.flags

    @property
    def avx512_bf16(self) -> bool:
        """AVX-512 bf16 dot products (Cooper Lake, Sapphire Rapids, AMD Zen 4 and later)."""
        return "avx512_bf16" in self.flags

    @property
    def native_bf16(self) -> bool:
        """Whether bf16 matrix arithmetic runs in hardware here (AMX or AVX-512-bf16); without it, bf16 is emulated
        in fp32 with conversions on every operand, slower than fp32 itself."""
        return self.amx_bf16 or self.avx512_bf16

    @property
    def vector_isa(self) -> str:
        """The widest bf16 / fp32 feature present, for one-line descriptions: "AMX", "AVX-512-bf16", "AVX-512",
        "AVX2" or "SSE"."""
        if self.amx_bf16:
            return "AMX"
        if self.avx512_bf16:
            return "AVX-512-bf16"
        if self.avx512f:
            return "AVX-512"
        return "AVX2" if self.avx2 else "SSE"

    def describe(self) -> str:
        """One line: "AMD EPYC, 2 cores, AVX2, no native bf16"."""
        return (
            f"{self.model}, {self.cores} core{'s' if self.cores != 1 else ''}, {self.vector_isa}, "
            f"{'native bf16' if self.native_bf16 else 'no native bf16'}"
        )

    def record(self) -> dict:
        """The fields a bench record or a summary.json carries about the machine it was measured on."""
        return {"cpu_model": self.model, "cpu_cores": self.cores, "cpu_native_bf16": self.native_bf16}


def parse_cpuinfo(text: str, cores: int | None = None) -> CPU:
    """The CPU described by a /proc/cpuinfo text (its first processor's fields; x86 "flags", Arm "Features").

    `cores`: the logical CPUs available (default: the number of "processor" entries in the text, at least 1).
    """
    fields: dict[str, str] = {}
    processors = 0
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            continue
        key = key.strip()
        if key == "processor":
            processors += 1
        fields.setdefault(key, value.strip())
    model = fields.get("model name") or fields.get("Model") or fields.get("Hardware") or "unknown CPU"
    flags = frozenset((fields.get("flags") or fields.get("Features") or "").split())
    try:
        mhz = float(fields["cpu MHz"])
    except (KeyError, ValueError):
        mhz = None
    return CPU(model=model, cores=cores if cores is not None else max(processors, 1), flags=flags, mhz=mhz)


def available_cores() -> int:
    """Logical CPUs this process may run on (its affinity mask: a container's or taskset's share, not the host's)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


@functools.lru_cache(maxsize=None)
def this_cpu() -> CPU:
    """This machine's CPU, read once per process; where /proc/cpuinfo is unreadable (not Linux), the model
    platform.processor() names and no flags (so no native bf16 is assumed)."""
    try:
        text = CPUINFO.read_text()
    except OSError:
        text = ""
    cpu = parse_cpuinfo(text, available_cores())
    if cpu.model == "unknown CPU" and platform.processor():
        cpu = CPU(platform.processor(), cpu.cores, cpu.flags, cpu.mhz)
    return cpu
