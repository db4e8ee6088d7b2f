"""README's commands run: every `python -m deepmel_jax.X` it shows answers --help, and every --config and --set it
passes loads. (bin/demo and bin/test are what CI and the demo run themselves.)"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from deepmel_jax.config import config_names, load_config
from deepmel_jax.errors import ConfigError

README = Path(__file__).resolve().parent.parent / "README.md"


def shell_commands() -> list[list[str]]:
    """The commands of README's ```bash blocks, comments dropped, each split into words."""
    blocks = re.findall(r"^```bash\n(.*?)^```", README.read_text(), flags=re.M | re.S)
    assert blocks, "README.md has no ```bash blocks"
    return [shlex.split(line, comments=True) for block in blocks for line in block.splitlines() if line.strip()]


def module_commands() -> list[tuple[str, list[str]]]:
    """(module, its arguments) for each `python -m deepmel_jax.X ...` command of README."""
    out = []
    for words in shell_commands():
        if "-m" in words and words[words.index("-m") + 1].startswith("deepmel_jax."):
            i = words.index("-m")
            out.append((words[i + 1], words[i + 2 :]))
    return out


def option_values(args: list[str], option: str) -> list[str]:
    return [args[i + 1] for i, a in enumerate(args[:-1]) if a == option]


def test_readme_shows_the_commands():
    modules = {m for m, _ in module_commands()}
    assert {"deepmel_jax.train", "deepmel_jax.evaluate", "deepmel_jax.follow", "deepmel_jax.synth"} <= modules
    assert ["bin/demo"] in shell_commands() and ["bin/test"] in shell_commands()


HELP_ALL = """
import contextlib, io, runpy, sys
for module in sys.argv[1:]:
    out, code = io.StringIO(), None
    sys.argv = [module, "--help"]
    with contextlib.redirect_stdout(out):
        try:
            runpy.run_module(module, run_name="__main__", alter_sys=True)
        except SystemExit as e:
            code = e.code
    print(module, code or 0, "usage:" in out.getvalue())
"""


def test_every_module_readme_names_answers_help():
    """`python -m MODULE --help` of each, as runpy runs it, in one interpreter (JAX imported once, not per module)."""
    env = dict(os.environ, XLA_FLAGS="")  # the flags are the trainer's business, not --help's: no probe
    modules = sorted({m for m, _ in module_commands()})
    proc = subprocess.run(
        [sys.executable, "-c", HELP_ALL, *modules], env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == [w for m in modules for w in (m, "0", "True")], proc.stdout + proc.stderr[-2000:]


def test_every_config_and_override_readme_passes_loads():
    names = config_names()
    checked, overrides = 0, 0
    for module, args in module_commands():
        for name in option_values(args, "--config"):
            assert name in names, f"README runs {module} --config {name}, which is not a shipped config ({names})"
        sets = option_values(args, "--set")
        for name in option_values(args, "--config") or ["default"]:
            load_config(name, sets)  # raises ConfigError naming a bad key or value
            checked += 1
            overrides += len(sets)
    assert checked and overrides  # README's commands were found, --set ones among them: the loop checked something


@pytest.mark.parametrize(
    "text, error, found",
    [("--config nosuch", AssertionError, "not a shipped config"), ("--set train.nosuch=1", ConfigError, "nosuch")],
)
def test_a_wrong_config_in_readme_would_be_caught(text, error, found, monkeypatch, tmp_path):
    bad = tmp_path / "README.md"
    bad.write_text(f"```bash\npython -m deepmel_jax.train {text}\n```\n")
    monkeypatch.setattr(sys.modules[__name__], "README", bad)
    with pytest.raises(error, match=found):
        test_every_config_and_override_readme_passes_loads()
