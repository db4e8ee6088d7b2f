"""The bench entry point's argument handling (no benchmark runs here: tests never time anything)."""

from __future__ import annotations

import os

from deepmel_jax import bench
from deepmel_jax.benchmarks import bench_infer as infer
from deepmel_jax.benchmarks import bench_train as train


def test_a_mistyped_option_is_an_error_even_when_subcommands_share_the_command_line(capsys):
    assert bench.main(["train", "infer", "--vs-torhc", "--sizes", "default"]) == 2
    assert "unrecognized arguments: --vs-torhc" in capsys.readouterr().err


def test_an_option_of_the_other_subcommand_is_accepted_only_when_that_subcommand_runs():
    argv = ["--min-iters", "3", "--loop-steps", "10", "--vs-torch"]
    assert bench.unknown_arguments([train.parser(), infer.parser()], argv) == []
    assert bench.unknown_arguments([train.parser()], argv) == ["--min-iters", "3"]
    assert bench.unknown_arguments([infer.parser()], argv) == ["--loop-steps", "10"]


def test_a_worker_gets_the_cpu_flags_on_a_cpu_and_the_environment_s_own_on_a_gpu(monkeypatch):
    import subprocess

    from deepmel_jax.benchmarks import harness

    seen = []

    def fake_run(cmd, env, **kw):
        seen.append(env.get("XLA_FLAGS"))
        return subprocess.CompletedProcess(cmd, 0, stdout='{"samples_per_s": 1.0}\n', stderr="")

    monkeypatch.setattr(harness.subprocess, "run", fake_run)
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/nowhere")
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    assert harness.run_worker("train", {}, flags="--a_cpu_flag=true")["samples_per_s"] == 1.0
    monkeypatch.setenv("JAX_PLATFORMS", "cuda")
    harness.run_worker("train", {}, flags="--a_cpu_flag=true")
    assert seen == ["--a_cpu_flag=true", "--xla_dump_to=/tmp/nowhere"]


def _plan(capsys, monkeypatch, cpuinfo, *argv):
    """What `bench train infer --vs-torch --plan ARGV` prints on a CPU described by the canned `cpuinfo` text."""
    from deepmel_jax import cpu
    from deepmel_jax.benchmarks import harness

    monkeypatch.setattr(cpu, "this_cpu", lambda: cpu.parse_cpuinfo(cpuinfo, cores=2))
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    monkeypatch.setattr(harness, "_said_bf16", set())
    assert bench.main(["train", "infer", "--vs-torch", "--plan", *argv]) == 0
    return capsys.readouterr().out


def test_the_default_plan_leaves_bf16_out_only_where_it_is_emulated_and_says_so(capsys, monkeypatch):
    from test_cpu import AMD_ZEN1, AMD_ZEN4, INTEL_SPR

    zen1 = _plan(capsys, monkeypatch, AMD_ZEN1)
    assert zen1.count("bfloat16 rows left out: AMD EPYC 7601") == 1 and " bfloat16," not in zen1
    assert "budget 10 min" in zen1 and "jax paper b64 float32" in zen1 and "min estimated in all" in zen1
    for native in (AMD_ZEN4, INTEL_SPR):
        out = _plan(capsys, monkeypatch, native)
        assert "left out" not in out and "jax paper b64 bfloat16" in out and "torch default b8 bfloat16" in out
    # named on the command line, bf16 runs even where emulated, and says so; no sizes given: no budget
    forced = _plan(capsys, monkeypatch, AMD_ZEN1, "--dtypes", "bfloat16", "--sizes", "default")
    assert "bfloat16 rows run emulated" in forced and "jax default b8 bfloat16" in forced and "no budget" in forced
    assert "budget 2 min" in _plan(capsys, monkeypatch, AMD_ZEN1, "--quick")


def test_a_figure_that_would_end_after_the_budget_is_skipped_and_every_record_names_the_cpu(tmp_path, monkeypatch):
    import json
    from types import SimpleNamespace

    from deepmel_jax.benchmarks import harness

    monkeypatch.setattr(harness, "START", harness.time.monotonic() - 540)  # 9 of the 10 minutes gone
    monkeypatch.setattr(harness, "SHARES", {})
    args = SimpleNamespace(budget_minutes=10.0)
    harness.begin("train")
    assert harness.skip_for_budget(args, 30.0) is None
    assert "skipped" in harness.skip_for_budget(args, 90.0) and harness.worker_timeout_s(args) <= 60
    # two subcommands share the budget by their estimates: train's part ends at 6 of the 10 minutes
    harness.split_budget([("train", 60.0), ("infer", 40.0)])
    assert "skipped" in harness.skip_for_budget(args, 1.0)
    harness.begin("infer")
    assert harness.skip_for_budget(args, 30.0) is None
    assert harness.skip_for_budget(SimpleNamespace(budget_minutes=0.0), 1e9) is None
    rec = {k: None for k in harness.RECORD_FIELDS if k != "cpu_model"}
    harness.write_records(tmp_path / "b.json", "train", [dict(rec, task="train", backend="jax")])
    (written,) = json.loads((tmp_path / "b.json").read_text())
    assert written["cpu_model"] == harness.cpu.this_cpu().model
    assert written["cpu_cores"] == len(os.sched_getaffinity(0))  # the cores this process may use, not the host's
