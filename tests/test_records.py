"""Measurements live in docs/experiments.md: config headers stay short, code comments carry no timings.

Static checks of the tree (no JAX, no data): each config's opening comment is at most 12 lines, no comment or
docstring in deepmel_jax/ (nor comment in bin/) quotes a timing or a measured figure, and every dated pointer
into the log has its entry.
"""

from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PKG = ROOT / "deepmel_jax"
LOG = ROOT / "docs" / "experiments.md"
MAX_HEADER_LINES = 12

# A number with a unit of time or rate, or a percentage: "205 samples/s", "~0.7 s", "28 ms", "+21 %".
_UNIT = r"(?:ms|s|sec|seconds?|min|minutes?|samples/s|steps/s|pairs/s|keyframes/s|it/s|%)"
TIMING = re.compile(
    r"(?<![\w.])~?\d+(?:\.\d+)?\s*" + _UNIT + r"(?![\w/])"
    # a measured speed-up: "~20x slower", "5x faster", "1.3x the samples/s"
    r"|\b\d+(?:\.\d+)?x\s+(?:faster|slower|the\s+(?:samples|step|speed|throughput))"
    # a quoted result: "RMSE 0.05-0.07 m", "skill x 0.32"
    r"|\b(?:RMSE|RMS|skill)\b[^.;:]{0,24}?\d\.\d+"
    # a before -> after figure: "0.46 -> 0.43", "1e-4 -> 5e-3" (not a chain of vertices such as "1 -> 6 -> 0")
    r"|(?<![\w.])\d+(?:\.\d+|(?:\.\d+)?e-?\d+)\s*->\s*\d"
)


def comments_and_docstrings(path: Path):
    """(line, text) of every comment and every module, class and function docstring of a Python file."""
    src = path.read_text(encoding="utf-8")
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT:
            yield tok.start[0], tok.string
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            doc = ast.get_docstring(node, clean=False)
            if doc:
                yield node.body[0].lineno, doc


# A limit is a setting, not a measurement: "in under 10 minutes", "within 5 s", "this call's 10 minutes".
LIMIT = re.compile(r"(?:under|within|at most|budget|limit|timeout|call's)\W{1,3}(?:of\s+)?~?$")


def timings(text: str) -> list[str]:
    return [m.group() for m in TIMING.finditer(text) if not LIMIT.search(text[max(0, m.start() - 24) : m.start()])]


@pytest.mark.parametrize(
    "text",
    [
        "# 128x96 default net 205 -> 264 samples/s (batch 32)",
        "# update's norm: 1.61 -> 1.45 s per step at 512x384",
        "# the generator's dependencies cost ~0.7 s at every process start.",
        "# fc1 at 512x384, batch 8: 600 -> 28 ms single-core",
        "# dense_dot_general: +21 % train samples/CPU-s",
        "# XLA's CPU dot runs the [B, N] x [K, N]^T form ~20x slower than this",
        "# the demo stays near 10 minutes on 2 cores",
        "# ~3x the RMS gap with the default networks (x, y RMSE 0.05-0.07 m each side)",
        "# grows the difference ~50x (1e-4 -> 5e-3 after 40 steps)",
        "# skill 0.46 / 0.45 / 0.40 to 0.43 / 0.42 / 0.37; loss 0.162 -> 0.165",
    ],
)
def test_timing_pattern_catches_measured_figures(text):
    assert timings(text), text


@pytest.mark.parametrize(
    "text",
    [
        "# metres",
        "# the paper's W = diag(1, 1, 10): theta in radians is ~10x smaller than x, y in m",
        "# images uint8 [B, H, W, 12] -> [B, 3] (m, m, rad)",
        "# 128x96 is the smallest input whose conv5 map still feeds the 5x5 pyramid level",
        "# j1 -> n-1 -> 0 -> j2",
        "# 1 -> 6: forward is 5 steps, the other way (6 -> 7 -> 0 -> 1) is 3 steps",
        "# keep 2 steps; timestamps in seconds; PROBE_TIMEOUT_S = 300",
        "# measured faster, see docs/experiments.md 2026-12-15",
        "# decoded 512x384 images are 0.6 MB each",
        "# the GPU check in one call of under 10 minutes; this call's 10 minutes leave no room",
    ],
)
def test_timing_pattern_spares_units_and_shapes(text):
    assert not timings(text), timings(text)


def shell_comments(path: Path):
    """(line, text) of every comment line of a shell script (bin/)."""
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if line.lstrip().startswith("#"):
            yield n, line


def test_code_comments_carry_no_timings():
    texts = [(path, comments_and_docstrings(path)) for path in sorted(PKG.rglob("*.py"))]
    texts += [(path, shell_comments(path)) for path in sorted((ROOT / "bin").iterdir()) if path.is_file()]
    found = [
        f"{path.relative_to(ROOT)}:{line}: {hit!r}"
        for path, lines in texts
        for line, text in lines
        for hit in timings(text)
    ]
    assert not found, "measured figures in comments (move them to docs/experiments.md):\n" + "\n".join(found)


def header(path: Path) -> list[str]:
    lines = path.read_text(encoding="utf-8").splitlines()
    n = next((i for i, line in enumerate(lines) if not line.startswith("#")), len(lines))
    return lines[:n]


@pytest.mark.parametrize("path", sorted((ROOT / "configs").glob("*.toml")), ids=lambda p: p.name)
def test_config_header_is_short(path):
    head = header(path)
    assert head, f"{path.name}: no opening comment (what it is for, the command, how long, what it reaches)"
    assert len(head) <= MAX_HEADER_LINES, (
        f"{path.name}: header of {len(head)} lines, at most "
        f"{MAX_HEADER_LINES}; measurements belong in docs/experiments.md"
    )


def test_dated_pointers_have_a_log_entry():
    dates = set(re.findall(r"^## (\d{4}-\d{2}-\d{2})\b", LOG.read_text(encoding="utf-8"), re.M))
    assert dates, "docs/experiments.md has no dated entry"
    sources = [*sorted((ROOT / "configs").glob("*.toml")), *sorted(PKG.rglob("*.py")), ROOT / "README.md"]
    missing = [
        f"{p.relative_to(ROOT)}: {d}"
        for p in sources
        for d in re.findall(r"docs/experiments\.md\)?[^\n]{0,3}?(\d{4}-\d{2}-\d{2})", p.read_text("utf-8"))
        if d not in dates
    ]
    assert not missing, "pointers into docs/experiments.md without an entry of that date:\n" + "\n".join(missing)


# The log's entries: one heading style, `## YYYY-MM-DD (Nth session): topic`, the session where it is known.
ENTRY = re.compile(r"^## (\d{4}-\d{2}-\d{2})(?: \((\w+) session\))?: \S.*$")
SESSIONS = "first second third fourth fifth sixth seventh eighth ninth tenth eleventh twelfth".split()
INDEX_ROW = re.compile(r"^\| (\d{4}-\d{2}-\d{2}(?: \(\w+ session\))?) \| [^|]*\S[^|]* \| [^|]*\S[^|]* \|$")
# a script an entry cites: one it ran besides the package's commands
SCRIPT = re.compile(r"(?<![\w/.-])((?:runs/scripts|experiments|/tmp)/[\w./-]*\w\.(?:py|sh))\b")


def log_problems(text: str) -> list[str]:
    """What keeps the log from being navigated and replayed: no index first, an index that does not list the entries
    in their order, a heading in another style, entries out of date order (newest first, sessions in order within a
    date), and a cited script that is neither committed nor declared not replayable."""
    found = []
    sections = re.split(r"^(?=## )", text, flags=re.M)[1:]
    if not sections or sections[0].splitlines()[0] != "## Index":
        return ["the log does not open with '## Index'"]
    rows = [m.group(1) for line in sections[0].splitlines() if (m := INDEX_ROW.match(line))]
    labels, keys = [], []
    for section in sections[1:]:
        head = section.splitlines()[0]
        m = ENTRY.match(head)
        if not m:
            found.append(f"heading not in the log's style: {head[:80]}")
            continue
        labels.append(head[3:].split(": ", 1)[0])
        keys.append((m.group(1), SESSIONS.index(m.group(2)) if m.group(2) in SESSIONS else None))
        for script in SCRIPT.findall(section):
            path = ROOT / script.lstrip("/") if not script.startswith("/") else Path(script)
            if not (script.startswith(("runs/", "experiments/")) and path.exists()) and "Not replayable" not in section:
                found.append(f"{head[:60]}: cites {script}, not committed, and does not say it cannot be replayed")
    if rows != labels:
        found.append(f"the index lists {len(rows)} entries, the log has {len(labels)}, or in another order")
    for (d1, s1), (d2, s2), label in zip(keys, keys[1:], labels[1:]):
        if d2 > d1 or (d2 == d1 and s1 is not None and s2 is not None and s2 > s1):
            found.append(f"{label} is newer than the entry above it")
    return found


def test_log_opens_with_an_index_and_can_be_replayed():
    assert not log_problems(LOG.read_text(encoding="utf-8")), log_problems(LOG.read_text(encoding="utf-8"))


GOOD_LOG = """# Experiments

## Index

| date | topic | verdict |
| --- | --- | --- |
| 2026-12-18 (second session) | b | kept |
| 2026-12-18 (first session) | a | kept |
| 2026-12-15 | c | not kept |

## 2026-12-18 (second session): b

Not replayable: the script it cites (runs/scripts/b.py) was never committed.

## 2026-12-18 (first session): a

- `python -m deepmel_jax.train`, then tests/test_records.py.

## 2026-12-15: c
"""


@pytest.mark.parametrize(
    "changes, found",
    [
        ([("## Index\n", "## Contents\n")], "does not open"),
        ([("| 2026-12-15 | c | not kept |\n", "")], "the index lists 2 entries"),
        ([("## 2026-12-15: c", "## 2026-12-15 — c")], "not in the log's style"),
        ([("## 2026-12-15: c", "## 2026-12-19: c"), ("| 2026-12-15 |", "| 2026-12-19 |")], "newer than"),
        ([("(first session)", "(third session)")], "newer than"),
        ([("Not replayable: the script it cites", "The script")], "cites runs/scripts/b.py"),
        ([("then tests/test_records.py", "then /tmp/check.py")], "cites /tmp/check.py"),
    ],
)
def test_log_problems_are_found(changes, found):
    assert not log_problems(GOOD_LOG), log_problems(GOOD_LOG)
    bad = GOOD_LOG
    for old, new in changes:
        assert old in bad
        bad = bad.replace(old, new)
    assert any(found in p for p in log_problems(bad)), log_problems(bad)
