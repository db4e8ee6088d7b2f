"""README's commands run: every `python -m deepmel_jax.X` (and `bin/demo`) that it or docs/ shows answers --help, and
every --config and --set they pass loads. README stays a page for users: at most 250 lines, no commit hash, every
relative link resolves. (bin/demo and bin/test are what CI and the demo run themselves.)"""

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

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
# the user documentation whose commands must run (docs/experiments.md is a log: its commands are as they were run)
DOCS = [p for p in sorted((ROOT / "docs").glob("*.md")) if p.name != "experiments.md"]
MAX_README_LINES = 250


def shell_commands(paths: list[Path] | None = None) -> list[list[str]]:
    """The commands of the ```bash blocks of `paths` (default README), comments dropped, each split into words."""
    out = []
    for path in paths or [README]:
        blocks = re.findall(r"^```bash\n(.*?)^```", path.read_text(), flags=re.M | re.S)
        assert blocks or path != README, "README.md has no ```bash blocks"
        out += [shlex.split(line, comments=True) for block in blocks for line in block.splitlines() if line.strip()]
    return out


def module_commands(paths: list[Path] | None = None) -> list[tuple[str, list[str]]]:
    """(module, its arguments) for each `python -m deepmel_jax.X ...` and `bin/demo ...` command of `paths`."""
    out = []
    for words in shell_commands(paths):
        if "-m" in words and words[words.index("-m") + 1].startswith("deepmel_jax."):
            i = words.index("-m")
            out.append((words[i + 1], words[i + 2 :]))
        elif words and words[0] == "bin/demo":
            out.append(("deepmel_jax.demo", words[1:]))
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
    modules = sorted({m for m, _ in module_commands([README, *DOCS])})
    proc = subprocess.run(
        [sys.executable, "-c", HELP_ALL, *modules], env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == [w for m in modules for w in (m, "0", "True")], proc.stdout + proc.stderr[-2000:]


def test_every_config_and_override_readme_passes_loads():
    names = config_names()
    checked, overrides = 0, 0
    for module, args in module_commands([README, *DOCS]):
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
    monkeypatch.setattr(sys.modules[__name__], "DOCS", [])
    with pytest.raises(error, match=found):
        test_every_config_and_override_readme_passes_loads()


def test_readme_runs_the_demo_with_a_shipped_config():
    """The two stages are `bin/demo`, the first stage alone `bin/demo --config default`; both configs ship."""
    demo = [args for module, args in module_commands() if module == "deepmel_jax.demo"]
    assert [] in demo and ["--config", "default"] in demo, demo


# A commit hash: 7 to 40 hex digits with a digit and a letter, not part of a longer word, path or number.
HASH = re.compile(r"(?<![\w./-])(?=[0-9a-f]*[0-9])(?=[0-9a-f]*[a-f])[0-9a-f]{7,40}(?![\w/-])")


def readme_problems(text: str) -> list[str]:
    """What keeps a README from being a page for users: its length, commit hashes (history belongs in
    docs/experiments.md) and relative links to files that do not exist."""
    lines = text.splitlines()
    found = [f"{len(lines)} lines, more than {MAX_README_LINES}"] if len(lines) > MAX_README_LINES else []
    found += [f"line {n}: commit hash {m.group()}" for n, line in enumerate(lines, 1) for m in HASH.finditer(line)]
    for target in re.findall(r"\]\(([^)#\s]+)[^)]*\)", text):
        if "://" not in target and not (ROOT / target).exists():
            found.append(f"link to {target}, which does not exist")
    return found


def test_readme_is_a_page_for_users():
    assert not readme_problems(README.read_text()), readme_problems(README.read_text())


@pytest.mark.parametrize(
    "text, found",
    [
        ("x\n" * (MAX_README_LINES + 1), "more than"),
        ("measured at `4e880c0`, then", "commit hash 4e880c0"),
        ("see [the log](docs/nosuch.md)", "docs/nosuch.md"),
    ],
)
def test_readme_problems_are_found(text, found):
    assert any(found in p for p in readme_problems(text)), readme_problems(text)


@pytest.mark.parametrize("text", ["10.0.0.1:12345", "61,543,907 parameters", "deadbeef", "run_000000/", "12345678"])
def test_readme_problems_spare_addresses_and_numbers(text):
    assert not readme_problems(text), readme_problems(text)
