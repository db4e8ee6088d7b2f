"""XLA CPU flags: set only for a CPU run, never over the user's XLA_FLAGS, and only flags this jaxlib accepts."""

from __future__ import annotations

import json
import os

import pytest

from deepmel_jax import xla


@pytest.fixture
def clean_env(monkeypatch, tmp_path):
    """No XLA_FLAGS or opt-out, a fresh probe cache, and a process whose JAX backend counts as not started."""
    for var in ("XLA_FLAGS", "DEEPMEL_XLA_FLAGS", "JAX_PLATFORMS", "TF_CPP_MIN_LOG_LEVEL"):
        monkeypatch.setenv(var, "")  # recorded, so whatever configure_cpu_flags sets is undone after the test
        monkeypatch.delenv(var)
    monkeypatch.setenv("DEEPMEL_CACHE", str(tmp_path))
    monkeypatch.setattr(xla, "backend_started", lambda: False)
    return tmp_path


def test_cpu_sets_the_fast_flags_once_probed(clean_env, monkeypatch):
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    assert xla.configure_cpu_flags() == xla.FAST_CPU_FLAGS  # really probed: this jaxlib accepts them
    assert os.environ["XLA_FLAGS"] == xla.FAST_CPU_FLAGS
    (entry,) = json.loads((clean_env / "xla-flags.json").read_text()).items()
    assert entry[0].startswith("jaxlib ") and entry[1] == xla.FAST_CPU_FLAGS

    def no_probe(flags):
        raise AssertionError("the verdict for this jaxlib is cached")

    monkeypatch.setattr(xla, "cpu_client_starts", no_probe)
    monkeypatch.delenv("XLA_FLAGS")
    assert xla.configure_cpu_flags() == xla.FAST_CPU_FLAGS


def test_a_flag_this_jaxlib_rejects_is_left_out(clean_env, monkeypatch):
    assert not xla.cpu_client_starts("--xla_deepmel_no_such_flag=true")  # a real probe: XLA aborts on it
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    probed = []

    def fake_probe(flags):
        probed.append(flags)
        return "no_such" not in flags

    monkeypatch.setattr(xla, "cpu_client_starts", fake_probe)
    assert xla.configure_cpu_flags("--xla_cpu_use_xnnpack=false --xla_no_such_flag=1") == "--xla_cpu_use_xnnpack=false"
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_use_xnnpack=false"
    assert probed == [
        "--xla_cpu_use_xnnpack=false --xla_no_such_flag=1",
        "--xla_cpu_use_xnnpack=false",
        "--xla_no_such_flag=1",
    ]


@pytest.mark.parametrize("platforms", ["cuda", "gpu", "tpu", "cuda,cpu", "rocm"])
def test_a_non_cpu_platform_leaves_xla_flags_alone(clean_env, monkeypatch, platforms):
    monkeypatch.setenv("JAX_PLATFORMS", platforms)
    monkeypatch.setattr(xla, "cpu_client_starts", lambda flags: True)
    assert xla.configure_cpu_flags() == ""
    assert "XLA_FLAGS" not in os.environ


def test_an_installed_accelerator_plugin_counts_when_jax_platforms_is_unset(clean_env, monkeypatch):
    monkeypatch.setattr(xla, "cpu_client_starts", lambda flags: True)
    monkeypatch.setattr(xla, "accelerator_plugins", lambda: ["xla_cuda12"])
    assert xla.configure_cpu_flags() == "" and "XLA_FLAGS" not in os.environ
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")  # asking for the CPU wins over the plugin
    assert xla.configure_cpu_flags() == xla.FAST_CPU_FLAGS
    monkeypatch.delenv("JAX_PLATFORMS")
    monkeypatch.delenv("XLA_FLAGS")
    monkeypatch.setattr(xla, "accelerator_plugins", lambda: [])
    assert xla.configure_cpu_flags() == xla.FAST_CPU_FLAGS


def test_plugins_are_found_without_importing_jax(tmp_path, monkeypatch):
    plugin = tmp_path / "jax_plugins" / "xla_fakegpu"
    plugin.mkdir(parents=True)
    (plugin / "__init__.py").write_text("")
    assert "xla_fakegpu" not in xla.accelerator_plugins()
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "xla_fakegpu" in xla.accelerator_plugins()


@pytest.mark.parametrize(
    "name, version",
    [("jax-cuda12-pjrt", "0.10.2"), ("jax_cuda13_plugin", "0.10.2"), ("jaxlib", "0.10.2+cuda12.cudnn9")],
)
def test_a_gpu_build_without_a_plugin_entry_point_counts_too(clean_env, monkeypatch, name, version):
    class Dist:
        metadata = {"Name": name}

    Dist.version = version
    monkeypatch.setattr(xla.importlib.metadata, "distributions", lambda: [Dist()])
    monkeypatch.setattr(xla.importlib.metadata, "entry_points", lambda group: [])
    monkeypatch.setattr(xla.importlib.util, "find_spec", lambda name: None)
    assert xla.accelerator_plugins() == [f"{name.replace('_', '-')} {version}"]
    assert not xla.runs_on_cpu() and xla.configure_cpu_flags() == "" and "XLA_FLAGS" not in os.environ
    Dist.version = "0.10.2"
    assert name != "jaxlib" or xla.runs_on_cpu()  # the plain CPU jaxlib is no accelerator


@pytest.mark.parametrize("platforms", ["cpu", "cuda"])
def test_a_users_xla_flags_are_never_touched(clean_env, monkeypatch, platforms):
    monkeypatch.setenv("JAX_PLATFORMS", platforms)
    monkeypatch.setattr(xla, "cpu_client_starts", lambda flags: True)
    for users in ("--xla_cpu_use_thunk_runtime=true", ""):
        monkeypatch.setenv("XLA_FLAGS", users)
        assert xla.configure_cpu_flags() == users and os.environ["XLA_FLAGS"] == users
        assert xla.configure_cpu_flags("--xla_cpu_use_xnnpack=false") == users


def test_opting_out_probes_nothing(clean_env, monkeypatch):
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    monkeypatch.setenv("DEEPMEL_XLA_FLAGS", "")
    monkeypatch.setattr(xla, "cpu_client_starts", lambda flags: pytest.fail("nothing to probe"))
    assert xla.configure_cpu_flags() == "" and "XLA_FLAGS" not in os.environ


def test_the_compilation_cache_goes_under_the_cache_root_unless_the_user_chose(clean_env, monkeypatch):
    """A command's compiled programs are kept in <cache root>/xla-cache; the user's JAX_COMPILATION_CACHE_DIR
    stands; DEEPMEL_COMPILE_CACHE="" turns it off and another value names the folder."""
    for var in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "DEEPMEL_COMPILE_CACHE"):
        monkeypatch.setenv(var, "")
        monkeypatch.delenv(var)
    assert xla.configure_compilation_cache() == str(clean_env / "xla-cache")
    assert os.environ["JAX_COMPILATION_CACHE_DIR"] == str(clean_env / "xla-cache")
    assert float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]) == xla.COMPILE_CACHE_MIN_S
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", "/somewhere/else")
    assert xla.configure_compilation_cache() == "/somewhere/else"
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
    monkeypatch.setenv("DEEPMEL_COMPILE_CACHE", "")
    assert xla.configure_compilation_cache() == "" and "JAX_COMPILATION_CACHE_DIR" not in os.environ
    monkeypatch.setenv("DEEPMEL_COMPILE_CACHE", str(clean_env / "mine"))
    assert xla.configure_compilation_cache() == str(clean_env / "mine")
