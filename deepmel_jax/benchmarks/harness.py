"""What `bench train` and `bench infer` share: one subprocess per figure, the machine's fp32 peak, the JSON records
and the table.

A figure runs in its own process so that XLA_FLAGS apply and its peak memory is its own (ru_maxrss: the largest
resident set of that whole process: interpreter, runtime, weights, buffers, compiled code). No JAX import here.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

from .. import atomic
from ..xla import FAST_CPU_FLAGS, runs_on_cpu

# name: (config in configs/, the image size and widths come from it)
SIZES = {"paper": "paper", "default": "default"}
RECORD_FIELDS = ("task", "backend", "height", "width", "batch", "dtype", "samples_per_s", "compile_s", "peak_mem_mb",
                 "max_abs_diff")


@functools.lru_cache(maxsize=None)
def cpuinfo_field(name: str) -> str | None:
    """The first /proc/cpuinfo value of `name` ("model name", "flags", "cpu MHz"), read once per process."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(name):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def cpu_model() -> str:
    return cpuinfo_field("model name") or platform.processor() or "unknown CPU"


def cpu_flags() -> set[str]:
    return set((cpuinfo_field("flags") or "").split())


def cpu_mhz() -> float | None:
    try:
        return float(cpuinfo_field("cpu MHz") or "")
    except ValueError:
        return None


@functools.lru_cache(maxsize=None)
def fp32_peak_gflops() -> tuple[float, str]:
    """(GFLOP/s, the assumption): cores x FMA units x fp32 lanes x 2 flops x the clock /proc/cpuinfo reports."""
    cores = os.cpu_count() or 1
    lanes = 16 if "avx512f" in cpu_flags() else 8
    units = 2  # two 512-bit FMA ports per core (Xeon Gold/Platinum, Sapphire Rapids); a 1-FMA SKU has half
    ghz = (cpu_mhz() or 2000.0) / 1000.0
    peak = cores * units * lanes * 2 * ghz
    return peak, (f"{cores} cores x {units} FMA units x {lanes} fp32 lanes x 2 flops x {ghz:.2f} GHz "
                  f"(/proc/cpuinfo clock, no turbo) = {peak:.0f} GFLOP/s")


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux reports KiB


def loadavg() -> str:
    return "/".join(f"{v:.1f}" for v in os.getloadavg())


def run_worker(subcommand: str, spec: dict, flags: str = FAST_CPU_FLAGS, timeout_s: float = 1800) -> dict:
    """Run `python -m deepmel_jax.bench SUBCOMMAND --worker SPEC` fresh; its last JSON line, or {"error": ...}.

    `flags` (CPU XLA flags) apply only where JAX computes on the CPU: on a GPU machine the worker gets the
    environment's own XLA_FLAGS (another jaxlib may not know the CPU flags, and XLA aborts on an unknown one).
    """
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
    if runs_on_cpu():
        env["XLA_FLAGS"] = flags
    cmd = [sys.executable, "-m", "deepmel_jax.bench", subcommand, "--worker", json.dumps(spec)]
    load = os.getloadavg()[0]
    try:
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout_s:.0f} s"}
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("{")]
    if out.returncode or not lines:
        tail = (out.stderr.strip().splitlines() or ["no output"])[-1]
        return {"error": f"exit {out.returncode}: {tail[:200]}"}
    r = json.loads(lines[-1])
    r["load_avg"] = f"{load:.1f}/{os.getloadavg()[0]:.1f}"  # 1-minute load at start/end of the figure
    return r


def timed(fn, min_iters: int, min_seconds: float) -> tuple[int, float, float]:
    """Call fn() (which must block until its result is ready) until both limits are reached; (iters, wall seconds,
    CPU seconds of this process, all threads: steadier than wall time when other jobs share the cores)."""
    iters, t0, c0 = 0, time.perf_counter(), time.process_time()
    while iters < min_iters or time.perf_counter() - t0 < min_seconds:
        fn()
        iters += 1
    return iters, time.perf_counter() - t0, time.process_time() - c0


def write_records(path: str | Path, task: str, records: list[dict]) -> None:
    """Put `records` into the JSON list at `path`, replacing that task's earlier records (so `bench train infer
    --json P` writes both into one file)."""
    for r in records:  # the fields issue readers and scripts rely on, in every record (None when not measured)
        missing = [f for f in RECORD_FIELDS if f not in r]
        if missing:
            raise ValueError(f"bench {task}: record {r.get('backend')} lacks {missing}")
    path = Path(path)
    old = []
    if path.is_file():
        try:
            old = [r for r in json.loads(path.read_text()) if r.get("task") != task]
        except ValueError:
            old = []
    atomic.write_text(path, json.dumps(old + records, indent=1) + "\n")


def banner(task: str) -> str:
    peak, assumption = fp32_peak_gflops()
    return (f"[bench {task}] {cpu_model()}, {os.cpu_count()} CPU(s), python {platform.python_version()}; fp32 peak "
            f"{assumption}; load average {loadavg()} (1/5/15 min) at start; figures are taken on a shared machine")


def fmt(v, spec: str = "") -> str:
    if v is None:
        return "-"
    return format(v, spec) if spec else str(v)


def print_table(records: list[dict], vs_torch: bool, header: bool = True) -> None:
    cols = [("backend", 13, ""), ("size", 8, ""), ("batch", 5, ""), ("dtype", 8, ""), ("samples/s", 9, ".2f"),
            ("per_cpu_s", 9, ".2f"),
            ("compile_s", 9, ".1f"), ("peak_MB", 7, ".0f"), ("GFLOP/s", 7, ".1f"), ("%peak", 5, ".1f"),
            ("max|diff|", 9, ".2e")]
    if vs_torch:
        cols += [("torch/s", 8, ".2f"), ("ratio", 5, ".2f"), ("cpu_ratio", 9, ".2f")]
    cols += [("load", 9, "")]
    if header:
        print("  ".join(f"{c:>{w}s}" for c, w, _ in cols), flush=True)
    for r in records:
        vals = {"backend": r["backend"], "size": f"{r['width']}x{r['height']}", "batch": r["batch"],
                "dtype": r["dtype"], "samples/s": r.get("samples_per_s"), "per_cpu_s": r.get("samples_per_cpu_s"),
                "compile_s": r.get("compile_s"),
                "peak_MB": r.get("peak_mem_mb"), "GFLOP/s": r.get("gflops_per_s"), "%peak": r.get("peak_fraction_pct"),
                "max|diff|": r.get("max_abs_diff"), "torch/s": r.get("torch_samples_per_s"), "ratio": r.get("ratio"),
                "cpu_ratio": r.get("cpu_ratio"),
                "load": r.get("load_avg")}
        if r.get("error"):
            print(f"{r['backend']:>13s}  {vals['size']:>8s}  {r['batch']:>5}  {r['dtype']:>8s}  FAILED: {r['error']}")
            continue
        print("  ".join(f"{fmt(vals[c], s):>{w}s}" for c, w, s in cols), flush=True)


def add_common_arguments(p) -> None:
    p.add_argument("--sizes", default="paper,default", help="comma list of: paper (512x384, AlexNet widths), "
                   "default (configs/default.toml: 128x96, reduced widths)")
    p.add_argument("--batches", default="8,64", help="comma list of batch sizes")
    p.add_argument("--dtypes", default="float32,bfloat16", help="comma list of float32, bfloat16")
    p.add_argument("--vs-torch", action="store_true", help="also time the PyTorch twin (the [bench] extra), "
                   "alternating with ours, and report ours/torch")
    p.add_argument("--json", metavar="PATH", help="write one record per figure to PATH (other tasks' kept)")
    p.add_argument("--min-seconds", type=float, default=3.0, help="timed seconds per figure at least")
    p.add_argument("--worker", metavar="SPEC", help=argparse.SUPPRESS)


def add_flops(r: dict, flops_per_sample: float | None) -> None:
    """GFLOP/s achieved at the figure's rate for `flops_per_sample` (XLA's count of the network's work), and its
    fraction of the CPU's fp32 peak where the figure ran on the CPU."""
    if flops_per_sample and r.get("samples_per_s"):
        peak, _ = fp32_peak_gflops()
        r["gflops_per_s"] = round(flops_per_sample * r["samples_per_s"] / 1e9, 1)
        if r.get("device", "cpu") == "cpu":
            r["peak_fraction_pct"] = round(100.0 * r["gflops_per_s"] / peak, 1)


def jax_device_fields() -> dict:
    """A JAX worker's device record: JAX's first device's platform ("cpu", "gpu") and kind (e.g. "NVIDIA H100
    80GB HBM3"), and the accelerator's peak MiB in use by this process (None on the CPU, where peak_rss_mb is the
    figure)."""
    import jax

    d = jax.devices()[0]
    stats = d.memory_stats() if d.platform != "cpu" else None
    peak = stats["peak_bytes_in_use"] / 2**20 if stats and "peak_bytes_in_use" in stats else None
    return {"device": d.platform, "device_kind": d.device_kind, "peak_device_mem_mb": peak}


def add_torch(rec: dict, t: dict) -> None:
    """The PyTorch twin's figure `t` beside ours in `rec`, and ours/torch for wall and CPU-time rates."""
    for k in ("samples_per_s", "samples_per_cpu_s", "peak_mem_mb", "max_abs_diff", "load_avg", "error"):
        rec[f"torch_{k}"] = t.get(k)
    for ratio, k in (("ratio", "samples_per_s"), ("cpu_ratio", "samples_per_cpu_s")):
        if rec.get(k) and t.get(k):
            rec[ratio] = round(rec[k] / t[k], 3)
