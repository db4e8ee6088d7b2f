"""The tested environment: constraints.txt pins every package deepmel-jax needs, direct or not, at a version that
meets pyproject.toml's bounds, and this venv (made by bin/setup from those pins) has exactly those versions."""

from __future__ import annotations

import tomllib
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

REPO = Path(__file__).resolve().parent.parent


def pins() -> dict[str, str]:
    out = {}
    for n, line in enumerate((REPO / "constraints.txt").read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if line:
            name, sep, version = line.partition("==")
            assert sep and version, f"constraints.txt:{n}: expected name==version, got {line!r}"
            out[canonicalize_name(name)] = version
    return out


def _installed(req: Requirement) -> bool:
    try:
        metadata.version(req.name)
        return True
    except metadata.PackageNotFoundError:
        return False


def project_requirements(installed_only: bool = False) -> list[Requirement]:
    """pyproject's core and extra requirements; with installed_only, an optional extra other than `test` only when
    every one of its packages is installed (bin/setup installs the extras DEEPMEL_EXTRAS names, CI all of them)."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    for extra, texts in project.get("optional-dependencies", {}).items():
        extra_reqs = [Requirement(r) for r in texts]
        if not installed_only or extra == "test" or all(_installed(r) for r in extra_reqs):
            reqs += extra_reqs
    return reqs


def test_constraints_meet_the_lower_bounds():
    pinned = pins()
    assert "deepmel-jax" not in pinned  # the project itself is installed from the checkout
    for req in project_requirements():
        name = canonicalize_name(req.name)
        assert name in pinned, f"{req.name} is required by pyproject.toml but not pinned in constraints.txt"
        assert req.specifier.contains(pinned[name], prereleases=True), (
            f"constraints.txt's {name}=={pinned[name]} does not meet pyproject.toml's {req}"
        )


def test_every_needed_package_is_pinned_and_installed_at_its_pin():
    pinned = pins()
    todo = [(req, "pyproject.toml") for req in project_requirements(installed_only=True)]
    seen = set()
    while todo:
        req, via = todo.pop()
        name = canonicalize_name(req.name)
        if name in seen:
            continue
        seen.add(name)
        assert name in pinned, f"{name} (needed by {via}) is not pinned in constraints.txt"
        installed = metadata.version(req.name)
        assert installed == pinned[name], (
            f"{name}: installed {installed}, constraints.txt pins {pinned[name]}: "
            f"run bin/setup, or regenerate constraints.txt as its header says"
        )
        for text in metadata.requires(req.name) or []:
            sub = Requirement(text)
            if sub.marker is None or any(sub.marker.evaluate({"extra": e}) for e in req.extras | {""}):
                todo.append((sub, name))
    assert {"jax", "jaxlib", "flax", "optax", "numpy", "pytest"} <= seen
