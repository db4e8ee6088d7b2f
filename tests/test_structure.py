"""The package's import graph is the architecture: module-level imports only, running one way, no cycles."""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parent.parent / "deepmel_jax"

# Function-local imports that are there on purpose, each for a reason an import at the top cannot serve:
# the package's lazy reuse API (import deepmel_jax must not start JAX before a CLI sets XLA's flags), and the
# command-line modules' `if __name__ == "__main__"` blocks that set those flags before jax loads.
ALLOWED_LOCAL = {
    ("deepmel_jax", "deepmel_jax.nets"),
    ("deepmel_jax", "deepmel_jax.nets.inference"),
    ("deepmel_jax", "deepmel_jax.evaluation"),
    ("deepmel_jax", "deepmel_jax.evaluation.follow"),
}


def module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def resolve(mod: str, is_pkg: bool, node: ast.ImportFrom) -> list[str]:
    if node.level == 0:
        base = node.module or ""
    else:
        parts = mod.split(".") if is_pkg else mod.split(".")[:-1]
        parts = parts[: len(parts) - node.level + 1]
        base = ".".join(parts + ([node.module] if node.module else []))
    names = [base]
    names += [f"{base}.{a.name}" for a in node.names]
    return [n for n in names if n.startswith("deepmel_jax")]


def package_imports():
    """{module: [(imported module, is_module_level, lineno)]} over deepmel_jax's own modules."""
    modules = {module_name(p): p for p in PKG.rglob("*.py")}
    out = {}
    for mod, path in modules.items():
        tree = ast.parse(path.read_text())
        is_pkg = path.name == "__init__.py"
        top = set(id(n) for n in tree.body)
        main_block = set()
        for n in tree.body:  # `if __name__ == "__main__":` at module level
            if isinstance(n, ast.If) and "__main__" in ast.unparse(n.test):
                main_block |= {id(x) for x in ast.walk(n)}
        edges = []
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                targets = resolve(mod, is_pkg, node)
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names if a.name.startswith("deepmel_jax")]
            else:
                continue
            for t in targets:
                if t in modules:
                    edges.append((t, id(node) in top or id(node) in main_block, node.lineno))
        out[mod] = edges
    return out


def test_package_imports_form_no_cycle():
    graph = {m: sorted({t for t, _, _ in e if t != m}) for m, e in package_imports().items()}
    # a package importing its own submodules is not a cycle of modules; drop package -> child edges
    graph = {m: [t for t in ts if not t.startswith(m + ".")] for m, ts in graph.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in graph.get(m, []):
            if state.get(t) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(t) :] + [t]))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m)
    assert "deepmel_jax.training.train" in graph and "deepmel_jax.nets.inference" in graph  # the walk saw the package


def test_package_modules_import_each_other_at_module_level():
    # deepmel_jax.benchmarks is left out: a benchmark worker imports JAX only after it has set the XLA flags of
    # the flag set it measures, in a subprocess of its own.
    local = [
        (m, t, line)
        for m, edges in package_imports().items()
        for t, top, line in edges
        if not top and t != m and (m, t) not in ALLOWED_LOCAL and not m.startswith("deepmel_jax.benchmarks")
    ]
    assert local == [], f"function-local imports of package modules (move them to the top): {local}"


# The layers, lowest first: a module imports only from its own layer or a lower one. The tree is the map: every
# subpackage is one layer, and the top level holds the foundation and the command-line modules.
LAYERS = [
    (
        "foundation",
        {
            "deepmel_jax.errors",
            "deepmel_jax.atomic",
            "deepmel_jax.config",
            "deepmel_jax.geometry",
            "deepmel_jax.xla",
            "deepmel_jax.cpu",
            "deepmel_jax.configs",
        },
    ),
    ("data", {"deepmel_jax.data"}),
    ("nets", {"deepmel_jax.nets"}),
    ("deploy", {"deepmel_jax.deploy"}),
    ("evaluation", {"deepmel_jax.evaluation"}),
    ("training", {"deepmel_jax.training"}),
    ("recipes", {"deepmel_jax.recipes"}),
    (
        "command line",
        {
            "deepmel_jax",
            "deepmel_jax.train",
            "deepmel_jax.evaluate",
            "deepmel_jax.follow",
            "deepmel_jax.baseline",
            "deepmel_jax.synth",
            "deepmel_jax.export",
            "deepmel_jax.bench",
            "deepmel_jax.refine",
            "deepmel_jax.demo",
            "deepmel_jax.sweep",
        },
    ),
]


def layer_of(mod: str) -> int | None:
    for i, (_, roots) in enumerate(LAYERS):
        if mod in roots or any(mod.startswith(r + ".") for r in roots if r != "deepmel_jax"):
            return i
    return None


def test_every_module_belongs_to_a_layer():
    graph = package_imports()
    unplaced = [m for m in graph if layer_of(m) is None and not m.startswith("deepmel_jax.benchmarks")]
    assert unplaced == [], f"modules in no layer (put them in a subpackage, or name them in LAYERS): {unplaced}"


def test_library_layers_run_one_way():
    """No import reaches up a layer: data never imports a network, networks never the evaluation or the trainer."""
    graph = package_imports()
    ups = []
    for mod, edges in graph.items():
        low = layer_of(mod)
        if low is None:  # the benchmarks: measurement harnesses over any layer, in subprocesses of their own
            continue
        for target, _, line in edges:
            high = layer_of(target)
            if high is not None and high > low and target != "deepmel_jax":  # `from .. import x` names the root too
                ups.append(f"{mod}:{line} ({LAYERS[low][0]}) imports {target} ({LAYERS[high][0]})")
    assert ups == [], "imports that run up the layers:\n" + "\n".join(ups)
    assert layer_of("deepmel_jax.nets.inference") < layer_of("deepmel_jax.training.train")  # the order is the map's


def test_command_line_modules_only_parse_and_call():
    """Each `python -m deepmel_jax.X` module is argparse plus one library call: no library code defined there."""
    for name in ("train", "evaluate", "follow", "baseline", "synth", "export", "refine", "sweep"):
        tree = ast.parse((PKG / f"{name}.py").read_text())
        defs = [n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))]
        assert defs == ["main"], f"deepmel_jax/{name}.py defines {defs}: library code belongs in a subpackage"
