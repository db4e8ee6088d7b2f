"""Multi-process training on localhost (2 processes, one CPU device each, gloo collectives): it ends bitwise equal to
one process with two devices, only process 0 writes the workdir, a killed process stops the other with an error
instead of a hang, and each process decodes only its own rows of a batch."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from deepmel_jax.config import load_config
from deepmel_jax.data import sampling
from deepmel_jax.data.pipeline import Pipeline, train_indices
from deepmel_jax.data.posegraph import PoseGraph
from deepmel_jax.nets import inference

from conftest import assert_trees_equal, metric_records
from test_train import cli, loop_data  # noqa: F401  (loop_data: the fixture)

# Two steps, a validation and a checkpoint at step 2, and a final evaluation on the whole validation table.
SHORT = ["train.max_steps=2", "train.eval_every=2", "train.checkpoint_every=2", "train.log_every=1"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def start_processes(workdir, data, *sets, heartbeat_s=100):
    """Two training processes of one run, process 0 the coordinator on a free localhost port."""
    port = free_port()
    dist = [
        "distributed.enabled=true",
        f'distributed.coordinator_address="localhost:{port}"',
        "distributed.num_processes=2",
        'distributed.cpu_collectives="gloo"',
        "distributed.initialization_timeout_s=120",
        f"distributed.heartbeat_timeout_s={heartbeat_s}",
        "distributed.shutdown_timeout_s=30",
    ]
    return [cli(workdir, data, *sets, *dist, f"distributed.process_id={i}") for i in range(2)]


def communicate_all(procs, timeout):
    """Every process's (stdout, stderr), read at once: one waiting on a full pipe would stall the other's collective."""
    with ThreadPoolExecutor(len(procs)) as pool:
        return list(pool.map(lambda p: p.communicate(timeout=timeout), procs))


def test_two_processes_end_bitwise_equal_to_one_process_with_two_devices(loop_data, tmp_path):
    # The same global batches and the same reduction tree (two partial sums, then one all-reduce of two), so the
    # same bits. One device sums the 8 rows in one reduction instead: ulp-level differences that Adam's normalised
    # update grows (test_train.test_two_devices_equal_one compares that within a tolerance).
    flags = os.environ.get("XLA_FLAGS", "")
    multi = start_processes(tmp_path / "two-processes", loop_data, *SHORT)
    single = cli(
        tmp_path / "two-devices",
        loop_data,
        *SHORT,
        env_extra={"XLA_FLAGS": flags + " --xla_force_host_platform_device_count=2"},
    )
    outs = communicate_all(multi + [single], timeout=600)
    for p, (_, err) in zip(multi + [single], outs):
        assert p.returncode == 0, err[-3000:]
    assert all("2 device(s)" in out for out, _ in (outs[0], outs[2]))

    for which in ("latest", "best"):
        assert_trees_equal(
            inference.load(tmp_path / "two-processes", which)[1], inference.load(tmp_path / "two-devices", which)[1]
        )
    got, want = metric_records(tmp_path / "two-processes"), metric_records(tmp_path / "two-devices")
    assert got == want  # losses and validation figures to the bit, no line twice
    assert [(m["kind"], m["step"]) for m in got] == [("train", 1), ("train", 2), ("eval", 2)]
    summary = json.loads((tmp_path / "two-processes" / "summary.json").read_text())
    assert summary["val_rmse"] == json.loads((tmp_path / "two-devices" / "summary.json").read_text())["val_rmse"]
    assert summary["val_samples_evaluated"] == 24 and summary["devices"] == 2
    # Only process 0 reports and writes: the summary is printed (and written) once.
    assert outs[0][0].count("[train] done") == 1 and "[train]" not in outs[1][0]


def test_a_killed_process_stops_the_other_with_an_error_not_a_hang(loop_data, tmp_path):
    workdir = tmp_path / "killed"
    procs = start_processes(workdir, loop_data, "train.max_steps=1000", "train.eval_every=1000", heartbeat_s=3)
    try:
        started = workdir / "config.json"  # written by process 0 once both have joined and read the data
        deadline = time.time() + 300
        while time.time() < deadline and all(p.poll() is None for p in procs) and not started.exists():
            time.sleep(0.05)
        assert all(p.poll() is None for p in procs), procs[0].communicate()[1][-3000:]
        procs[1].send_signal(signal.SIGKILL)  # mid-run: process 0 goes on to compile and to the first all-reduce
        procs[1].wait()
        try:
            _, err = procs[0].communicate(timeout=120)  # heartbeat 3 s: it must be gone well before this
        except subprocess.TimeoutExpired:
            pytest.fail("process 0 still runs 120 s after process 1 was killed: a hang")
        assert procs[0].returncode != 0
        assert "another task died" in err or "Gloo" in err, err[-3000:]
        assert not (workdir / "summary.json").exists()
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()


def test_each_process_decodes_only_its_rows_and_together_they_make_the_batch(loop_data):
    cfg = load_config(
        "tiny",
        [
            "data.train_runs=[1]",
            "data.val_runs=[2]",
            "sampling.loc_train_size=96",
            "sampling.loc_val_size=24",
            "augment.swap=true",
            "augment.photometric=true",
        ],
    )
    graph = PoseGraph.from_dataset(loop_data)
    train_table, val_table = sampling.task_tables(graph, cfg)
    bs, step = cfg.train.batch_size, 5
    rows = train_table[train_indices(len(train_table), bs, cfg.train.seed, step)]

    def stereo_images(pairs):  # distinct (vertex, side) images of some table rows
        return 2 * len({(int(r[f"{e}_run"]), int(r[f"{e}_pose"])) for r in pairs for e in ("src", "tgt")})

    with Pipeline(graph, cfg) as whole:
        want_train, want_eval = whole.train_batch(train_table, step), list(whole.eval_batches(val_table))
    parts = []
    for p in range(2):
        half = lambda size, p=p: slice(p * size // 2, (p + 1) * size // 2)  # noqa: E731
        with Pipeline(graph, cfg, half) as pipe:  # a process's own pipeline: its own cache and decode thread
            batch = pipe.train_batch(train_table, step)
            # one decode per distinct image of its own rows (tiny: one decode thread, so no two race on one)
            assert pipe.cache.misses == stereo_images(rows[half(bs)]) < stereo_images(rows)
            parts.append((batch, list(pipe.eval_batches(val_table))))
    for k in want_train:  # the halves (augmentation drawn by global position) are the batch's halves, to the bit
        np.testing.assert_array_equal(np.concatenate([b[k] for b, _ in parts]), want_train[k])
    for i, want in enumerate(want_eval):
        for k in ("images", "labels", "mask", "index"):
            np.testing.assert_array_equal(np.concatenate([e[i][k] for _, e in parts]), want[k])
