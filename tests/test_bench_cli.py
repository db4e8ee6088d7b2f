"""The bench entry point's argument handling (no benchmark runs here: tests never time anything)."""

from __future__ import annotations

from deepmel_jax import bench
from deepmel_jax.benchmarks import bench_infer as infer, bench_train as train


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
