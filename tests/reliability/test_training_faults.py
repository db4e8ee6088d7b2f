"""Faults during training never lose work or give a silent wrong result: SIGKILL (also inside a save), SIGTERM and
SIGINT, a damaged checkpoint, a second run on the workdir, a full disk, and non-finite labels or loss, for the
networks' trainer (the refinement's, under the same run control, in test_refine_faults.py).

Each faulted run is rerun to the end and compared with one uninterrupted run: bitwise parameters, same metrics.
"""

from __future__ import annotations

import errno
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

try:
    import faults_helpers as fh
except ImportError:  # tests/reliability became a package
    from . import faults_helpers as fh
from deepmel_jax.config import load_config
from deepmel_jax.data import sampling
from deepmel_jax.data.pipeline import train_indices
from deepmel_jax.data.posegraph import PoseGraph
from deepmel_jax.nets import inference
from deepmel_jax.nets.checkpoints import CheckpointError, Checkpoints, CheckpointWarning
from deepmel_jax.training import control, train


@pytest.fixture(scope="module")
def loop_data(tmp_path_factory):
    return fh.make_loop_data(tmp_path_factory.mktemp("faults") / "loop")


@pytest.fixture(scope="module")
def reference(loop_data, tmp_path_factory):
    """The workdir of one uninterrupted run of the CLI."""
    workdir = tmp_path_factory.mktemp("faults") / "ref"
    rc, _, err = fh.finish(fh.start(fh.train_args(workdir, loop_data)))
    assert rc == 0, err[-2000:]
    return workdir


def test_sigkill_several_times_once_inside_a_save_resumes_identical(reference, loop_data, tmp_path):
    workdir = tmp_path / "killed"
    args = fh.train_args(workdir, loop_data)
    # 1: killed inside the save of latest step 6, after orbax wrote it and before it renamed it into place.
    mark = tmp_path / "in-save"
    proc = fh.start_paused_in_save(args, 6, mark)
    # While it runs, a second run on its workdir is refused at once and leaves it alone.
    busy = subprocess.run(
        [sys.executable, "-m", "deepmel_jax.train", *args],
        cwd=fh.REPO,
        env=fh.env_for(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert busy.returncode == 2
    assert "already using it" in fh.error_line(busy.stderr) and f"pid {proc.pid}" in busy.stderr
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert Path(mark.read_text()).exists()  # the half-finished step folder, under orbax's tmp name
    assert fh.steps_on_disk(workdir) == [3]
    # 2, 3: killed at random moments once the rerun has trained past where it resumed.
    rng = random.Random()
    for kill in range(2):
        fh.kill_at_random(args, workdir, rng)
    rc, out, err = fh.finish(fh.start(args))
    assert rc == 0, err[-2000:]
    assert not list((workdir / "checkpoints" / "latest").glob("*tmp*"))  # the killed save's folder was cleaned up
    fh.assert_same_run(workdir, reference)


def test_sigterm_and_sigint_save_the_current_step_then_a_truncated_one_falls_back(reference, loop_data, tmp_path):
    workdir = tmp_path / "stopped"
    args = fh.train_args(workdir, loop_data, "pipeline.prefetch=0")  # batch s is made while step s - 1 is done
    command = fh.stopped_by_sigterm(args, workdir)
    rc, out, err = fh.finish(fh.start(command[3:], "SIGINT", FAULT_STEP=10))
    assert rc == 128 + signal.SIGINT, err[-2000:]
    assert "resuming at step 8" in out and "interrupted by SIGINT at step 11" in fh.error_line(err)
    assert fh.steps_on_disk(workdir) == [9, 11]
    # The user's case: a truncated file in the newest checkpoint (a JSONDecodeError on resume, before).
    fh.truncate_meta(workdir, 11)
    rc, out, err = fh.finish(fh.start(command[3:]))
    assert rc == 0, err[-2000:]
    assert "resuming at step 9" in out
    assert "checkpoints/latest/11 does not read back (JSONDecodeError" in err and "using checkpoint" in err
    assert (workdir / "checkpoints" / "unreadable" / "latest-11").is_dir()  # set aside, not deleted
    # The log window open at the SIGTERM (steps 7-8) was saved with its checkpoint: the step-9 line matches too.
    fh.assert_same_run(workdir, reference)


def _corrupt_step(step_dir: Path) -> None:
    for f in (step_dir / "state").rglob("*"):
        if f.is_file() and f.parent.name == "d":
            f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])


def test_load_falls_back_to_the_previous_best_then_to_latest(reference, tmp_path):
    workdir = tmp_path / "copy"
    shutil.copytree(reference, workdir)
    assert fh.steps_on_disk(workdir, "best") == [6, 12] and fh.steps_on_disk(workdir, "latest") == [9, 12]
    _, best12, _ = inference.load(workdir)
    _corrupt_step(workdir / "checkpoints" / "best" / "12")
    with pytest.warns(CheckpointWarning) as caught:
        _, params, _ = inference.load(workdir)
    said = " | ".join(str(w.message) for w in caught)
    assert "best/12 does not read back" in said and "using checkpoint" in said and "best/6 instead" in said
    with pytest.raises(AssertionError):
        fh.assert_trees_equal(params, best12)  # step 6's parameters, not 12's
    _corrupt_step(workdir / "checkpoints" / "best" / "6")
    with pytest.warns(CheckpointWarning, match="using the latest parameters instead of the best"):
        _, params, _ = inference.load(workdir)
    fh.assert_trees_equal(params, fh.final_params(reference))  # latest 12
    for step in (9, 12):
        _corrupt_step(workdir / "checkpoints" / "latest" / str(step))
    with pytest.raises(CheckpointError, match=r"no checkpoint reads back \(step\(s\) \[12, 9\]") as e:
        with pytest.warns(CheckpointWarning):
            inference.load(workdir)
    assert "\n" not in str(e.value)


def test_a_flipped_byte_is_caught_by_the_checksum_not_restored_silently(tmp_path):
    tree = {"step": np.asarray(1, np.int32), "params": {"w": np.arange(4096, dtype=np.float32)}}
    with Checkpoints(tmp_path) as ck:
        ck.save(ck.latest, 1, tree, {})
        ck.save(ck.latest, 2, {**tree, "params": {"w": tree["params"]["w"] + 1}}, {})
    # the largest data file of step 2 holds w: one byte of it flipped reads back without any error from orbax
    data = max(
        (p for p in (tmp_path / "checkpoints" / "latest" / "2" / "state").rglob("*") if p.is_file()),
        key=lambda p: p.stat().st_size,
    )
    raw = bytearray(data.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    data.write_bytes(bytes(raw))
    with Checkpoints(tmp_path) as ck, pytest.warns(CheckpointWarning, match="checksum mismatch"):
        restored, _ = ck.restore(ck.latest, tree)
    np.testing.assert_array_equal(restored["params"]["w"], tree["params"]["w"])  # step 1


def test_a_resume_sets_unreadable_steps_aside_only_when_an_older_one_reads(tmp_path):
    tree = {"step": np.asarray(1, np.int32), "params": {"w": np.arange(64, dtype=np.float32)}}
    for name, broken in (("none-left", (2, 1)), ("one-left", (2,))):
        with Checkpoints(tmp_path / name) as ck:
            ck.save(ck.latest, 1, tree, {})
            ck.save(ck.latest, 2, tree, {})
        for step in broken:
            _corrupt_step(tmp_path / name / "checkpoints" / "latest" / str(step))
    with Checkpoints(tmp_path / "none-left") as ck, pytest.warns(CheckpointWarning):
        with pytest.raises(CheckpointError, match=r"latest: no checkpoint reads back \(step\(s\) \[2, 1\]"):
            ck.restore(ck.latest, tree, set_aside=True)
    assert fh.steps_on_disk(tmp_path / "none-left") == [1, 2]  # nothing moved: a rerun says so again, not afresh
    with Checkpoints(tmp_path / "one-left") as ck:
        with pytest.warns(CheckpointWarning, match=r"instead of the unreadable step\(s\) \[2\] \(moved to"):
            restored, _ = ck.restore(ck.latest, tree, set_aside=True)
        np.testing.assert_array_equal(restored["params"]["w"], tree["params"]["w"])
        assert ck.latest.all_steps() == [1]
    assert (tmp_path / "one-left" / "checkpoints" / "unreadable" / "latest-2").is_dir()


def test_a_second_run_is_refused_while_the_lock_is_held_and_never_after_its_holder_died(loop_data, tmp_path):
    workdir = tmp_path / "busy"
    cfg = load_config("tiny", fh.OVERRIDES)
    with control.workdir_lock(workdir):
        with pytest.raises(control.WorkdirInUse, match=r"already using it \(pid \d+ on .*train.lock"):
            train.train_and_evaluate(cfg, workdir, data_root=loop_data, progress=False)
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from pathlib import Path; "
            "from deepmel_jax.training.control import workdir_lock\n"
            "with workdir_lock(Path(sys.argv[1])): print('held', flush=True); time.sleep(300)",
            str(workdir),
        ],
        cwd=fh.REPO,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(control.WorkdirInUse, match=f"pid {holder.pid} "):
        with control.workdir_lock(workdir):
            pass
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    with control.workdir_lock(workdir):  # the kernel released it with the process: no stale lock
        pass


def test_after_a_failed_save_the_exit_adds_nothing_to_the_one_line():
    # A failed save leaves orbax's write coroutines unawaited; at exit Python would report each (seen in CI, now
    # and then, under the full-disk line below). The same situation, made certain: one unawaited coroutine at exit.
    code = (
        "import sys\nfrom deepmel_jax.nets import checkpoints\nasync def write_fragment(): pass\n"
        "left = write_fragment()\nif sys.argv[1] == 'failed': checkpoints._silence_orbax_for_good()\n"
    )
    run = lambda arg: subprocess.run([sys.executable, "-c", code, arg], capture_output=True, text=True)  # noqa: E731
    assert "was never awaited" in run("ok").stderr  # the check can fail: Python does report it otherwise
    assert run("failed").stderr == ""


def test_full_disk_during_a_save_is_one_line_and_keeps_the_previous_step(loop_data, tmp_path):
    workdir = tmp_path / "full"
    rc, _, err = fh.finish(fh.start(fh.train_args(workdir, loop_data), "disk_full", FAULT_STEP=6))
    line = fh.error_line(err)  # orbax's own ERROR log lines and tracebacks are kept off the terminal
    assert rc == 2
    assert "could not save step 6 (No space left on device); step 3 is intact" in line
    assert fh.steps_on_disk(workdir) == [3]
    _, params, _, step = inference.load_checkpoint(workdir, which="latest")  # step 3 loads, whole
    assert step == 3 and all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(params))


def test_full_disk_in_process_names_the_folder_and_keeps_the_step_before(tmp_path, monkeypatch):
    from orbax.checkpoint._src.handlers import json_checkpoint_handler as jch

    tree = {"step": np.asarray(1, np.int32), "params": {"w": np.ones(8, np.float32)}}
    with Checkpoints(tmp_path) as ck:
        ck.save(ck.latest, 1, tree, {})

        async def full(self, x, directory):
            raise OSError(errno.ENOSPC, "No space left on device", str(directory))

        monkeypatch.setattr(jch.JsonCheckpointHandler, "_save_fn", full)
        with pytest.raises(
            CheckpointError,
            match=r"latest: could not save step 2 \(No space left on device\); "
            r"step 1 is intact",
        ):
            ck.save(ck.latest, 2, tree, {})
        monkeypatch.undo()
        assert ck.latest.all_steps() == [1]
        restored, _ = ck.restore(ck.latest, tree)
        np.testing.assert_array_equal(restored["params"]["w"], tree["params"]["w"])


def _batch_rows(loop_data, step):
    cfg = load_config("tiny", fh.OVERRIDES)
    table = sampling.task_tables(PoseGraph.from_dataset(loop_data), cfg)[0]
    return table[train_indices(len(table), cfg.train.batch_size, cfg.train.seed, step)]


def _vertex(row) -> str:
    return f"({row['src_run']}, {row['src_pose']}) -> ({row['tgt_run']}, {row['tgt_pose']})"


@pytest.mark.parametrize("fault", ["nan_label", "huge_label"])
def test_a_non_finite_label_or_loss_stops_naming_the_step_and_vertices(fault, loop_data, tmp_path):
    workdir = tmp_path / fault
    rc, _, err = fh.finish(fh.start(fh.train_args(workdir, loop_data), fault, FAULT_STEP=7))
    line = fh.error_line(err)
    assert rc == 2
    rows = _batch_rows(loop_data, 7)
    if fault == "nan_label":  # caught before the step runs: the row whose label is NaN
        assert (
            "training stopped at step 7" in line
            and f"non-finite label(s) for (src run, pose) -> (tgt run, pose) {_vertex(rows[2])};" in line
        )
        assert fh.metric_records(workdir)[-1]["kind"] == "bad_labels"
    else:  # a finite label of 1e38 overflows the loss: the batch's vertices, first four
        assert "training diverged: loss is inf at step 7" in line
        assert ", ".join(_vertex(r) for r in rows[:4]) + " and 4 more" in line
    assert "the last good checkpoint is step 6" in line
    assert fh.steps_on_disk(workdir) == [3, 6]
    _, params, _ = inference.load(workdir, which="latest")
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(params))


@pytest.mark.soak
def test_soak_twenty_random_sigkills_end_identical(reference, loop_data, tmp_path):
    workdir = tmp_path / "soak"
    args = fh.train_args(workdir, loop_data)
    seed = random.randrange(2**32)
    rng = random.Random(seed)
    kills, landed = 0, []  # the newest latest step on disk after each kill (0: none yet)
    while kills < 20:
        proc = fh.start(args)
        time.sleep(rng.uniform(2.0, 12.0))  # anywhere: imports, data, restore, steps, saves, validation
        if proc.poll() is not None:  # it finished first: start again from scratch
            assert proc.returncode == 0, proc.communicate()[1][-2000:]
            fh.assert_same_run(workdir, reference)
            shutil.rmtree(workdir)
            continue
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        kills += 1
        landed.append(max(fh.steps_on_disk(workdir), default=0))
    print(f"soak seed {seed}: latest step after each kill {landed}")
    rc, _, err = fh.finish(fh.start(args))
    assert rc == 0, f"seed {seed}: {err[-2000:]}"
    fh.assert_same_run(workdir, reference)
