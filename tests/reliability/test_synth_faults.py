"""The synthetic generator under faults: SIGKILLed mid-write, or started twice on one cache folder at once, it still
gives one complete dataset, byte-identical to an undisturbed generation, and never a mix or a leftover."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import pytest

from deepmel_jax.config import DataConfig
from deepmel_jax.data import synth
from deepmel_jax.data.posegraph import PoseGraph
from deepmel_jax.data.synth import dataset

WAIT_S = 120  # far above the seconds the tiny preset takes: only a hang gets near it

# A generator process as a user starts it: ensure_dataset on a cache folder, default workers (a spawn pool).
# It prints one JSON line: the path it returned and how many times it rendered (0 when it reused a dataset).
GENERATOR = """
import json, sys
from deepmel_jax.data import synth
from deepmel_jax.config import DataConfig
from deepmel_jax.data.synth import dataset
calls = []
inner = dataset._generate_locked
dataset._generate_locked = lambda *a, **k: (calls.append(1), inner(*a, **k))[1]
out = synth.ensure_dataset(DataConfig(preset="tiny", cache_dir=sys.argv[1]))
print(json.dumps({"path": str(out), "rendered": len(calls)}))
"""


def start_generator(cache: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", GENERATOR, str(cache)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def assert_one_complete_dataset(out: Path, reference: Path) -> None:
    """`out` loads, every image decodes, its files are exactly the reference's, and nothing else is left."""
    g = PoseGraph.from_dataset(out)
    for r in g.runs:
        for p in g.poses(r):
            for side in ("left", "right"):
                assert cv2.imread(str(g.image_path((r, int(p)), side))) is not None
    assert digest(out) == digest(reference)
    assert sorted(p.name for p in out.parent.iterdir()) == [out.name], "leftovers beside the dataset"


def children_of(pid: int) -> list[int]:
    kids = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(d))
    return kids


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc to find the render workers")
def test_generator_killed_mid_write_then_ensure_dataset_finishes_it(tmp_path, tiny_synth):
    cache = tmp_path / "cache"
    out = synth.cached_path("tiny", 0, DataConfig(cache_dir=str(cache)))
    partial = out.parent / f".{out.name}.partial"
    proc = start_generator(cache)
    deadline = time.monotonic() + WAIT_S
    try:
        while len(list(partial.glob("run_*/images/*/*.png"))) < 20:  # mid-write: some images, not all
            assert proc.poll() is None, f"the generator ended before it could be killed: {proc.communicate()}"
            assert time.monotonic() < deadline, "the generator wrote no images"
            time.sleep(0.005)
        workers = children_of(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not out.exists() and partial.is_dir()  # killed with a half-written temporary folder
    # the render workers die with their generator: nothing keeps writing into the partial folder
    t0 = time.monotonic()
    while any(alive(w) for w in workers) and time.monotonic() - t0 < WAIT_S:
        time.sleep(0.05)
    assert not any(alive(w) for w in workers)
    assert synth.ensure_dataset(DataConfig(preset="tiny", cache_dir=str(cache))) == out
    assert_one_complete_dataset(out, tiny_synth)


def test_two_generators_on_one_cache_folder_give_one_dataset(tmp_path, tiny_synth):
    cache = tmp_path / "cache"
    procs = [start_generator(cache) for _ in range(2)]
    results = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=WAIT_S)
        assert p.returncode == 0, stderr
        results.append(json.loads(stdout.strip().splitlines()[-1]))
    out = Path(results[0]["path"])
    assert results[1]["path"] == str(out) == str(synth.cached_path("tiny", 0, DataConfig(cache_dir=str(cache))))
    assert sum(r["rendered"] for r in results) == 1  # the second waited on the lock and reused the first's
    assert_one_complete_dataset(out, tiny_synth)


def test_killed_between_the_last_write_and_the_rename(tmp_path, tiny_synth, monkeypatch):
    """Everything written, the rename not done: the rerun only renames (renders nothing)."""
    out = tmp_path / "tiny"
    partial = tmp_path / ".tiny.partial"
    shutil.copytree(tiny_synth, partial)
    (partial / ".chunks").mkdir()
    monkeypatch.setattr(dataset, "_render_task", lambda task: pytest.fail("rendered again"))
    assert synth.generate("tiny", out, seed=0, workers=1, progress=False) == out
    assert_one_complete_dataset(out, tiny_synth)


def test_a_waiter_on_a_removed_lock_file_does_not_run_beside_the_new_holder(tmp_path, monkeypatch):
    """A waiter that opened the lock file before its holder removed it on release gets the lock on that removed
    file; it must see the path now names another file and wait for that one's holder instead."""
    lock = tmp_path / ".x.lock"
    with dataset._exclusive(lock):
        stale = os.open(lock, os.O_RDWR)  # opened while the first holder still held it
    real_open = os.open
    opens = iter([stale])
    got = threading.Event()

    def waiter():
        with dataset._exclusive(lock):
            got.set()

    with dataset._exclusive(lock):  # the new holder, on a fresh file
        # the waiter's first open returns the removed file, as if it had opened it before the release
        monkeypatch.setattr(dataset.os, "open", lambda *a, **k: next(opens, None) or real_open(*a, **k))
        t = threading.Thread(target=waiter, daemon=True)
        t.start()
        assert not got.wait(0.5), "the waiter ran while another process held the lock"
    t.join(WAIT_S)
    assert got.is_set() and not lock.exists()
