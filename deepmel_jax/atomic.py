"""Files written whole or not at all: a sibling temporary renamed over the target, so a kill mid-write leaves the
old file (or none), never a half-written one.

Standard library only: deepmel_jax.xla uses it before JAX is imported.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def replacing(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `path` (same suffix, so writers that pick a format by it still do); when the
    block ends without an error, it is renamed over `path`; on an error it is removed and `path` is untouched.
    The process id in its name keeps two writers of the same file from sharing one temporary."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text(path: str | Path, text: str) -> None:
    with replacing(path) as tmp:
        tmp.write_text(text)


def write_bytes(path: str | Path, data: bytes) -> None:
    with replacing(path) as tmp:
        tmp.write_bytes(data)
