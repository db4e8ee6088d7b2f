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

from .. import atomic, cpu
from ..xla import FAST_CPU_FLAGS, runs_on_cpu

# name: (config in configs/, the image size and widths come from it)
SIZES = {"paper": "paper", "default": "default"}
# What `bench train|infer` runs when no --sizes/--batches/--dtypes is given: the cheaper size first, so a budget
# that runs out leaves out the dearest figures, not the cheap ones; --quick: a check that takes a few minutes.
DEFAULTS = {"sizes": "default,paper", "batches": "8,64", "dtypes": "float32,bfloat16"}
QUICK = {"sizes": "default,paper", "batches": "8", "dtypes": "float32,bfloat16"}
DEFAULT_BUDGET_MIN, QUICK_BUDGET_MIN = 10.0, 2.0
# The plan's time estimate: the network's arithmetic at this fraction of the CPU's fp32 peak (emulated bf16: this
# factor slower again), plus this start-up and compile per figure (a fresh process imports JAX or torch and
# compiles). Assumptions for a rough forecast, printed with it; the budget, not the estimate, bounds the run.
ASSUMED_PEAK_FRACTION = 0.4
ASSUMED_EMULATED_BF16_SLOWDOWN = 20.0
ASSUMED_START_S = {"jax": 15.0, "jax-paper": 25.0, "torch": 8.0, "runtime": 15.0}
# on an accelerator: the device's start (CUDA context, autotuning) and compile dominate a figure
ASSUMED_ACCEL_START_S = {"jax": 40.0, "jax-paper": 45.0, "torch": 20.0}
RECORD_FIELDS = (
    "task",
    "backend",
    "height",
    "width",
    "batch",
    "dtype",
    "samples_per_s",
    "compile_s",
    "peak_mem_mb",
    "max_abs_diff",
    "cpu_model",
)
START = time.monotonic()  # the bench process's start: --budget-minutes counts from here, across its subcommands


@functools.lru_cache(maxsize=None)
def fp32_peak_gflops() -> tuple[float, str]:
    """(GFLOP/s, the assumption): cores x FMA units x fp32 lanes x 2 flops x the clock /proc/cpuinfo reports."""
    machine = cpu.this_cpu()
    cores = machine.cores
    lanes = 16 if machine.avx512f else 8
    units = 2  # two 512-bit FMA ports per core (Xeon Gold/Platinum, Sapphire Rapids); a 1-FMA SKU has half
    ghz = (machine.mhz or 2000.0) / 1000.0
    peak = cores * units * lanes * 2 * ghz
    return peak, (
        f"{cores} cores x {units} FMA units x {lanes} fp32 lanes x 2 flops x {ghz:.2f} GHz "
        f"(/proc/cpuinfo clock, no turbo) = {peak:.0f} GFLOP/s"
    )


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux reports KiB


def loadavg() -> str:
    return "/".join(f"{v:.1f}" for v in os.getloadavg())


def run_worker(subcommand: str, spec: dict, flags: str = FAST_CPU_FLAGS, timeout_s: float = 1800.0) -> dict:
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
    --json P` writes both into one file). Every record names the CPU it was measured on (cpu.this_cpu().record())."""
    for r in records:
        for k, v in cpu.this_cpu().record().items():
            r.setdefault(k, v)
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
    return (
        f"[bench {task}] {cpu.this_cpu().describe()}, python {platform.python_version()}; fp32 peak "
        f"{assumption}; load average {loadavg()} (1/5/15 min) at start; figures are taken on a shared machine"
    )


def fmt(v, spec: str = "") -> str:
    if v is None:
        return "-"
    return format(v, spec) if spec else str(v)


def print_table(records: list[dict], vs_torch: bool, header: bool = True) -> None:
    cols = [
        ("backend", 13, ""),
        ("size", 8, ""),
        ("batch", 5, ""),
        ("dtype", 8, ""),
        ("samples/s", 9, ".2f"),
        ("per_cpu_s", 9, ".2f"),
        ("compile_s", 9, ".1f"),
        ("peak_MB", 7, ".0f"),
        ("GFLOP/s", 7, ".1f"),
        ("%peak", 5, ".1f"),
        ("max|diff|", 9, ".2e"),
    ]
    if vs_torch:
        cols += [("torch/s", 8, ".2f"), ("ratio", 5, ".2f"), ("cpu_ratio", 9, ".2f")]
    cols += [("load", 9, "")]
    if header:
        print("  ".join(f"{c:>{w}s}" for c, w, _ in cols), flush=True)
    for r in records:
        vals = {
            "backend": r["backend"],
            "size": f"{r['width']}x{r['height']}",
            "batch": r["batch"],
            "dtype": r["dtype"],
            "samples/s": r.get("samples_per_s"),
            "per_cpu_s": r.get("samples_per_cpu_s"),
            "compile_s": r.get("compile_s"),
            "peak_MB": r.get("peak_mem_mb"),
            "GFLOP/s": r.get("gflops_per_s"),
            "%peak": r.get("peak_fraction_pct"),
            "max|diff|": r.get("max_abs_diff"),
            "torch/s": r.get("torch_samples_per_s"),
            "ratio": r.get("ratio"),
            "cpu_ratio": r.get("cpu_ratio"),
            "load": r.get("load_avg"),
        }
        if r.get("error"):
            print(f"{r['backend']:>13s}  {vals['size']:>8s}  {r['batch']:>5}  {r['dtype']:>8s}  FAILED: {r['error']}")
            continue
        print("  ".join(f"{fmt(vals[c], s):>{w}s}" for c, w, s in cols), flush=True)


def add_common_arguments(p) -> None:
    p.add_argument(
        "--sizes",
        help="comma list of: paper (512x384, AlexNet widths), default (configs/default.toml: "
        f"128x96, reduced widths); default {DEFAULTS['sizes']}",
    )
    p.add_argument("--batches", help=f"comma list of batch sizes; default {DEFAULTS['batches']}")
    p.add_argument(
        "--dtypes",
        help="comma list of float32, bfloat16; default both, bfloat16 only where it is native "
        "(a GPU, or a CPU with AMX / AVX-512-bf16); given, bfloat16 runs anyway and is marked emulated",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"a short check: sizes {QUICK['sizes']}, batch "
        f"{QUICK['batches']}, 1 timed second per figure, a {QUICK_BUDGET_MIN:.0f}-minute budget",
    )
    p.add_argument("--plan", action="store_true", help="print the plan and its estimated time, run nothing")
    p.add_argument(
        "--budget-minutes",
        type=float,
        help="start no figure that would end after this many minutes "
        f"of the bench run (0: no limit); default {DEFAULT_BUDGET_MIN:.0f} without --sizes/--batches/"
        "--dtypes, else no limit",
    )
    p.add_argument(
        "--vs-torch",
        action="store_true",
        help="also time the PyTorch twin (the [bench] extra), alternating with ours, and report ours/torch",
    )
    p.add_argument("--json", metavar="PATH", help="write one record per figure to PATH (other tasks' kept)")
    p.add_argument("--min-seconds", type=float, default=3.0, help="timed seconds per figure at least")
    p.add_argument("--worker", metavar="SPEC", help=argparse.SUPPRESS)


def settle_options(args) -> None:
    """Fill in the options `args` leaves open: the size, batch and dtype lists, the timed seconds and the budget
    (DEFAULTS, or QUICK with --quick). `args.dtypes_given` records whether bfloat16 was asked for by name."""
    chosen = any(getattr(args, k) is not None for k in DEFAULTS)
    args.dtypes_given = args.dtypes is not None
    for k, v in (QUICK if args.quick else DEFAULTS).items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    if args.quick:
        args.min_seconds = min(args.min_seconds, 1.0)
    if args.budget_minutes is None:
        args.budget_minutes = QUICK_BUDGET_MIN if args.quick else (0.0 if chosen else DEFAULT_BUDGET_MIN)


def bf16_native(on_cpu: bool) -> bool:
    """Whether a bf16 figure runs natively: on an accelerator always, on the CPU only with AMX or AVX-512-bf16."""
    return not on_cpu or cpu.this_cpu().native_bf16


_said_bf16: set[str] = set()


def keep_row(args, dtype: str, on_cpu: bool) -> bool:
    """Whether a figure in `dtype` runs: bfloat16 where it is not native only when --dtypes named it. Says why,
    once per process, the first time a bf16 figure is left out or runs emulated."""
    if dtype != "bfloat16" or bf16_native(on_cpu):
        return True
    line = (
        f"bfloat16 rows run emulated (marked bf16_native=false): {cpu.this_cpu().describe()} (no AMX, no AVX-512-bf16)"
        if args.dtypes_given
        else f"bfloat16 rows left out: {cpu.this_cpu().describe()} (no AMX, no AVX-512-bf16), where bf16 is emulated "
        "and slower than float32; --dtypes float32,bfloat16 times them anyway"
    )
    if line not in _said_bf16:
        _said_bf16.add(line)
        print(line, flush=True)
    return args.dtypes_given


# subcommand -> the fraction of the budget by whose end it must be done: bench.main splits the budget between the
# subcommands of one run in proportion to their estimates (cumulative, so time one leaves over passes to the next)
SHARES: dict[str, float] = {}
RESERVE_S = 10.0  # of the budget kept for the last records, the table and the JSON
_current = [""]


def begin(task: str) -> None:
    """The subcommand whose figures run now (its share of the budget applies)."""
    _current[0] = task


def split_budget(plans: list[tuple[str, float]]) -> None:
    """SHARES from (subcommand, estimated s) in run order."""
    total, done = sum(e for _, e in plans) or 1.0, 0.0
    for task, est in plans:
        done += est
        SHARES[task] = done / total


def time_left_s(args) -> float | None:
    """Seconds left of the current subcommand's share of --budget-minutes (None: no budget)."""
    if not args.budget_minutes:
        return None
    end_s = args.budget_minutes * 60.0 * SHARES.get(_current[0], 1.0) - RESERVE_S
    return end_s - (time.monotonic() - START)


def skip_for_budget(args, estimate_s: float) -> str | None:
    """Why a figure estimated at `estimate_s` does not start (it would end after the budget), or None."""
    left = time_left_s(args)
    if left is None or left >= estimate_s:
        return None
    return (
        f"skipped: ~{estimate_s:.0f} s estimated, {max(left, 0):.0f} s left of this subcommand's share of the "
        f"{args.budget_minutes:g}-minute budget (--budget-minutes 0: no limit)"
    )


def worker_timeout_s(args, default: float = 1800.0) -> float:
    left = time_left_s(args)
    return default if left is None else max(1.0, min(default, left))


def forward_flops_per_sample(cfg) -> float:
    """The early-fusion network's multiply-adds x 2 for one sample at the config's size (convolutions and dense
    layers; the plan's estimate, not a measurement: the records carry XLA's own count)."""
    m, h, w = cfg.model, cfg.data.image_height, cfg.data.image_width
    c1, c2, c3, c4, c5 = m.conv_features

    def pool(n):
        return (n - 3) // 2 + 1

    h, w = (h + 4 - 11) // 4 + 1, (w + 4 - 11) // 4 + 1
    flops = 2 * h * w * c1 * 11 * 11 * 12
    h, w = pool(h), pool(w)
    flops += 2 * h * w * c2 * 25 * c1
    h, w = pool(h), pool(w)
    flops += 2 * h * w * 9 * (c3 * c2 + c4 * c3 + c5 * c4)
    width = c5 * sum(n * n for n in m.spp_levels)
    for f in list(m.fc_features) + [3]:
        flops += 2 * width * f
        width = f
    return float(flops)


def estimate_s(
    flops_per_step: float, dtype: str, on_cpu: bool, start: str, min_steps: int, min_seconds: float
) -> float:
    """A figure's forecast wall time: start-up and compile, one warm-up step, then the timed steps (at least
    `min_steps` and `min_seconds`), at ASSUMED_PEAK_FRACTION of the fp32 peak; on an accelerator, its start-up and
    the timed seconds. `start`: the kind of figure, a key of ASSUMED_START_S."""
    if not on_cpu:
        return ASSUMED_ACCEL_START_S.get(start, ASSUMED_START_S[start]) + min_seconds
    start_s = ASSUMED_START_S[start]
    step_s = flops_per_step / (fp32_peak_gflops()[0] * 1e9 * ASSUMED_PEAK_FRACTION)
    if dtype == "bfloat16" and not cpu.this_cpu().native_bf16:
        step_s *= ASSUMED_EMULATED_BF16_SLOWDOWN
    timed_steps = max(min_steps, int(min_seconds / step_s) + 1)
    return start_s + (1 + timed_steps) * step_s


def print_plan(task: str, plan: list[tuple[str, float]]) -> float:
    """One line: the figures a subcommand will run and their estimated total; returns the total seconds."""
    total = sum(e for _, e in plan)
    print(
        f"[bench {task}] plan: {len(plan)} figure(s), ~{total / 60:.1f} min estimated "
        f"({', '.join(n for n, _ in plan)})",
        flush=True,
    )
    return total


def estimate_note(args) -> str:
    return f"estimates assume {ASSUMED_PEAK_FRACTION:.0%} of the fp32 peak and a start-up and compile per figure; " + (
        f"budget {args.budget_minutes:g} min, shared between the subcommands in proportion to their "
        "estimates: a figure that would end after its subcommand's share is skipped"
        if args.budget_minutes
        else "no budget"
    )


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
