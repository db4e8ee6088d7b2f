"""Helpers of the reliability tests: mutations of valid files (hypothesis strategies), a hang guard, a case counter.

CI runs the fuzz properties with a fixed, small number of examples (hypothesis profile "ci", derandomized, so CI
never turns red on a case it did not see before); the `soak` variants (`pytest -m soak tests/reliability`) run
the same properties with SOAK_FACTOR times more cases, randomly. The count of cases per reader is printed at the
end of the session. (No conftest.py here: it would shadow tests/conftest.py for `from conftest import`.)

A mutation turns the bytes of a valid file into the kind of damage real files get: truncation, dropped or
extra columns, a value of another type, NaN/inf/1e308, negative or swapped ids, duplicate or missing rows,
blank lines, another separator, a BOM, CRLF line ends, random byte flips.
"""

from __future__ import annotations

import collections
import contextlib
import signal

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

FUZZ_CASES: collections.Counter = collections.Counter()

# 5 s per case: a reader takes milliseconds on these files, so only a pathological input gets near it.
settings.register_profile(
    "ci", derandomize=True, database=None, deadline=5000, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile("ci")


class _CaseReport:
    """A pytest plugin that prints the count of fuzz cases in the terminal summary (outside output capture)."""

    @staticmethod
    def pytest_terminal_summary(terminalreporter):
        if FUZZ_CASES:
            per = ", ".join(f"{k} {v}" for k, v in sorted(FUZZ_CASES.items()))
            terminalreporter.write_line(f"reader fuzzing: {sum(FUZZ_CASES.values())} cases ({per})")


@pytest.fixture(scope="session", autouse=True)
def report_fuzz_cases(request):
    """Register _CaseReport once per session (there is no conftest.py here to hold the hook)."""
    if not request.config.pluginmanager.has_plugin("deepmel-fuzz-cases"):
        request.config.pluginmanager.register(_CaseReport(), "deepmel-fuzz-cases")


SOAK_FACTOR = 25  # the soak variant of a property tries this many times the CI number of cases


def fuzz_settings(n: int, soak: bool) -> settings:
    """n cases, derandomized, for CI; SOAK_FACTOR * n random ones for the soak variant."""
    return settings(max_examples=n * SOAK_FACTOR if soak else n, derandomize=not soak)


# values that replace one field: other types, non-finite and huge numbers, negative, fractional, empty
ODD_VALUES = [
    "nan",
    "NaN",
    "inf",
    "-inf",
    "1e308",
    "-1e308",
    "1e309",
    "-1",
    "-0",
    "1.5",
    "0.5",
    "2147483648",
    "4294967296",
    "9223372036854775807",
    "1e19",
    "",
    " ",
    "abc",
    "0x10",
    "1_0",
    "true",
    "None",
    "1e-320",
    '"1"',
    "[1]",
    "{}",
    "1,2",
    "\x00",
    "\u00e9",
]
SEPARATORS = [";", "\t", " ", ", ", "|", ",,"]


class Hang(Exception):
    """A reader did not return within its time limit."""


@contextlib.contextmanager
def no_hang(seconds: float = 10.0):
    """Raise Hang in the main thread when the body runs longer than `seconds` (hypothesis's deadline only
    measures a call after it returns, so it cannot catch a reader that never does)."""

    def fire(signum, frame):
        raise Hang(f"still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _split_rows(text: str) -> list[str]:
    return text.split("\n")


def _apply_text(text: str, op: str, data) -> str:
    rows = _split_rows(text)
    n = len(rows)
    i = data.draw(st.integers(0, max(0, n - 1)), label="row")
    row = rows[i] if rows else ""
    sep = "," if "," in row else "="
    fields = row.split(sep)
    j = data.draw(st.integers(0, max(0, len(fields) - 1)), label="field")
    if op == "drop_field" and len(fields) > 1:
        del fields[j]
    elif op == "extra_field":
        fields.insert(j, data.draw(st.sampled_from(["0", "1", "0.0", "nan", ""]), label="extra"))
    elif op == "odd_value":
        fields[j] = data.draw(st.sampled_from(ODD_VALUES), label="value")
    elif op == "negate":
        fields[j] = "-" + fields[j].strip()
    elif op == "swap_fields" and len(fields) > 1:
        k = data.draw(st.integers(0, len(fields) - 1), label="other field")
        fields[j], fields[k] = fields[k], fields[j]
    elif op == "separator":
        sep2 = data.draw(st.sampled_from(SEPARATORS), label="separator")
        if data.draw(st.booleans(), label="whole file"):
            return text.replace(sep, sep2)
        rows[i] = row.replace(sep, sep2)
        return "\n".join(rows)
    elif op == "duplicate_row":
        rows.insert(i, row)
        return "\n".join(rows)
    elif op == "delete_row":
        del rows[i]
        return "\n".join(rows)
    elif op == "swap_rows" and n > 1:
        k = data.draw(st.integers(0, n - 1), label="other row")
        rows[i], rows[k] = rows[k], rows[i]
        return "\n".join(rows)
    elif op == "blank_line":
        rows.insert(i, data.draw(st.sampled_from(["", " ", "\t", "   "]), label="blank"))
        return "\n".join(rows)
    elif op == "bom":
        return "\ufeff" + text
    elif op == "crlf":
        return text.replace("\n", "\r\n")
    elif op == "text_insert":
        pos = data.draw(st.integers(0, len(text)), label="pos")
        return text[:pos] + data.draw(st.text(max_size=4), label="inserted") + text[pos:]
    rows[i] = sep.join(fields)
    return "\n".join(rows)


TEXT_OPS = [
    "drop_field",
    "extra_field",
    "odd_value",
    "negate",
    "swap_fields",
    "separator",
    "duplicate_row",
    "delete_row",
    "swap_rows",
    "blank_line",
    "bom",
    "crlf",
    "text_insert",
]
BYTE_OPS = ["truncate", "flip", "insert_bytes", "delete_bytes"]


def _apply_bytes(raw: bytes, op: str, data) -> bytes:
    if not raw:
        return raw
    pos = data.draw(st.integers(0, len(raw) - 1), label="byte pos")
    if op == "truncate":
        return raw[:pos]
    if op == "flip":
        bit = data.draw(st.integers(0, 7), label="bit")
        return raw[:pos] + bytes([raw[pos] ^ (1 << bit)]) + raw[pos + 1 :]
    if op == "insert_bytes":
        return raw[:pos] + data.draw(st.binary(min_size=1, max_size=8), label="bytes") + raw[pos:]
    if op == "delete_bytes":
        k = data.draw(st.integers(1, 16), label="count")
        return raw[:pos] + raw[pos + k :]
    raise ValueError(op)


def mutate_text_file(data, raw: bytes, max_ops: int = 3) -> tuple[bytes, list[str]]:
    """1..max_ops mutations (text- or byte-level) of a valid text file; returns (bytes, the ops applied)."""
    ops = data.draw(st.lists(st.sampled_from(TEXT_OPS + BYTE_OPS), min_size=1, max_size=max_ops), label="ops")
    out = raw
    for op in ops:
        if op in BYTE_OPS:
            out = _apply_bytes(out, op, data)
        else:
            text = out.decode("utf-8", errors="surrogateescape")
            out = _apply_text(text, op, data).encode("utf-8", errors="surrogateescape")
    return out, ops


def mutate_binary_file(data, raw: bytes, max_ops: int = 3) -> tuple[bytes, list[str]]:
    ops = data.draw(st.lists(st.sampled_from(BYTE_OPS), min_size=1, max_size=max_ops), label="ops")
    out = raw
    for op in ops:
        out = _apply_bytes(out, op, data)
    return out, ops


def one_line(msg: str) -> bool:
    return "\n" not in msg and "\r" not in msg and msg.strip() == msg and bool(msg)
