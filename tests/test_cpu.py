"""The CPU reader on canned /proc/cpuinfo excerpts (Intel with AMX, AMD Zen 1, AMD Zen 4), and what asks it: the
deployed Localizer's precision="auto" (bf16 only where native) and the records that name the machine."""

from __future__ import annotations

import json
import os

import pytest

from deepmel_jax import cpu
from deepmel_jax.deploy import runtime as deploy

# Short excerpts: the fields the reader uses, flags cut to the ones that matter plus a few neighbours.
INTEL_SPR = """\
processor\t: 0
vendor_id\t: GenuineIntel
model name\t: Intel(R) Xeon(R) Platinum 8480+
cpu MHz\t\t: 2000.000
flags\t\t: fpu sse sse2 avx avx2 fma avx512f avx512bw avx512_bf16 amx_bf16 avx512_fp16 amx_tile amx_int8

processor\t: 1
vendor_id\t: GenuineIntel
model name\t: Intel(R) Xeon(R) Platinum 8480+
cpu MHz\t\t: 2000.000
flags\t\t: fpu sse sse2 avx avx2 fma avx512f avx512bw avx512_bf16 amx_bf16 avx512_fp16 amx_tile amx_int8
"""
AMD_ZEN1 = """\
processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC 7601 32-Core Processor
cpu MHz\t\t: 2199.998
flags\t\t: fpu sse sse2 ssse3 fma sse4_1 sse4_2 avx f16c avx2 sha_ni clzero
"""
AMD_ZEN4 = """\
processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC 9654 96-Core Processor
cpu MHz\t\t: 2400.000
flags\t\t: fpu sse sse2 avx avx2 fma avx512f avx512dq avx512_bf16 avx512vl avx512_vnni
"""
CANNED = {"intel-amx": INTEL_SPR, "amd-zen1": AMD_ZEN1, "amd-zen4": AMD_ZEN4}


def test_the_reader_finds_model_cores_and_features():
    intel, zen1, zen4 = (cpu.parse_cpuinfo(CANNED[k]) for k in ("intel-amx", "amd-zen1", "amd-zen4"))
    assert intel.model == "Intel(R) Xeon(R) Platinum 8480+" and intel.cores == 2 and intel.mhz == 2000.0
    assert intel.amx_bf16 and intel.avx512f and intel.native_bf16 and intel.vector_isa == "AMX"
    assert zen1.model == "AMD EPYC 7601 32-Core Processor" and zen1.cores == 1
    assert zen1.avx2 and not zen1.avx512f and not zen1.avx512_bf16 and not zen1.native_bf16
    assert zen1.vector_isa == "AVX2"
    assert zen1.describe() == "AMD EPYC 7601 32-Core Processor, 1 core, AVX2, no native bf16"
    assert zen4.avx512_bf16 and not zen4.amx_bf16 and zen4.native_bf16 and zen4.vector_isa == "AVX-512-bf16"
    # amx_bf16 without the tile unit's flag is not AMX (a hypervisor can hide one of them)
    assert not cpu.parse_cpuinfo(INTEL_SPR.replace("amx_tile", "").replace("avx512_bf16", "")).native_bf16
    assert cpu.parse_cpuinfo(AMD_ZEN4, cores=2).record() == {
        "cpu_model": "AMD EPYC 9654 96-Core Processor",
        "cpu_cores": 2,
        "cpu_native_bf16": True,
    }


def test_an_unreadable_cpuinfo_assumes_no_native_bf16():
    c = cpu.parse_cpuinfo("")
    assert c.model == "unknown CPU" and c.cores == 1 and not c.native_bf16 and c.mhz is None


def test_this_cpu_counts_the_cores_this_process_may_use_and_names_the_model():
    """This machine: the logical CPUs of the process's affinity mask (a container's share, not the host's), and the
    model /proc/cpuinfo names."""
    assert cpu.this_cpu().cores == len(os.sched_getaffinity(0))
    names = [ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")]
    if names:  # x86; other CPUs name the model elsewhere
        assert cpu.this_cpu().model == names[0]


def _fake_export(tmp_path):
    (tmp_path / deploy.MODEL_FILE).write_bytes(b"")
    (tmp_path / deploy.META_FILE).write_text(json.dumps({"input": {"shape": [1, 96, 128, 12]}}))
    return tmp_path


@pytest.mark.parametrize("name, want", [("intel-amx", "bf16"), ("amd-zen1", "f32"), ("amd-zen4", "bf16")])
def test_localizer_auto_precision_is_bf16_only_where_native(monkeypatch, tmp_path, name, want):
    """Localizer.open(..., precision="auto") on each canned CPU asks the runtime for bf16 only on AMX and
    AVX-512-bf16; the runner is a stand-in that records what it was asked (OpenVINO need not be installed)."""
    monkeypatch.setattr(cpu, "this_cpu", lambda: cpu.parse_cpuinfo(CANNED[name]))
    asked = []
    monkeypatch.setitem(deploy._RUNNERS, "openvino", lambda path, precision, threads: asked.append(precision))
    localizer = deploy.Localizer.open(_fake_export(tmp_path))  # the defaults: openvino, precision="auto"
    assert asked == [want] and localizer.precision == want
    assert deploy.auto_precision("onnxruntime", cpu.parse_cpuinfo(CANNED[name])) == "f32"  # ORT runs f32 only
    asked.clear()
    assert deploy.Localizer.open(tmp_path, precision="bf16").precision == "bf16" and asked == ["bf16"]
