"""The refinement's trainer under the networks' run control (training/control.py), faulted as the networks' is in
test_training_faults.py: SIGKILL at random moments and inside saves, a second run on its workdir, SIGTERM, a
truncated newest checkpoint; each faulted run rerun to the end and compared with one uninterrupted run, bit for bit.
A file of its own so that pytest-xdist runs it beside the networks' faults, not after them.
"""

from __future__ import annotations

import random
import signal

import pytest

try:
    import faults_helpers as fh
except ImportError:  # tests/reliability became a package
    from . import faults_helpers as fh

from deepmel_jax.config import load_config
from deepmel_jax.training import control, refine


@pytest.fixture(scope="module")
def refine_reference(tiny_synth, tmp_path_factory):
    """The workdir of one uninterrupted refinement run, in this process (the CLI's XLA flags and compilation cache:
    the same numerics)."""
    workdir = tmp_path_factory.mktemp("faults") / "refine-ref"
    refine.train_and_evaluate(load_config("tiny", fh.REFINE.overrides), workdir, data_root=tiny_synth, progress=False)
    return workdir


def test_the_refinement_killed_five_times_twice_inside_a_save_resumes_identical(refine_reference, tiny_synth, tmp_path):
    """The refinement's trainer, SIGKILLed inside its saves of latest steps 6 and 9 (a second run on its workdir
    refused meanwhile) and at three random moments (seeded), then rerun: the uninterrupted run's parameters, bit for
    bit, and its metrics."""
    workdir = tmp_path / "killed"
    args = fh.REFINE.args(workdir, tiny_synth)
    for step, kept in ((6, [3]), (9, [3, 6])):
        proc = fh.start_paused_in_save(args, step, tmp_path / f"in-save-{step}")
        if step == 6:
            with pytest.raises(control.WorkdirInUse, match=rf"already using it \(pid {proc.pid} on "):
                refine.train_and_evaluate(
                    load_config("tiny", fh.REFINE.overrides), workdir, data_root=tiny_synth, progress=False
                )
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        assert fh.steps_on_disk(workdir) == kept  # the step being saved is not there; the one before it is whole
    rng = random.Random(40)
    for kill in range(3):
        fh.kill_at_random(args, workdir, rng)
    rc, out, err = fh.finish(fh.start(args))
    assert rc == 0, err[-2000:]
    assert not list((workdir / "checkpoints" / "latest").glob("*tmp*"))
    fh.assert_same_run(workdir, refine_reference, fh.REFINE)


def test_the_refinement_saves_its_step_on_sigterm_then_a_truncated_one_falls_back(
    refine_reference, tiny_synth, tmp_path
):
    workdir = tmp_path / "stopped"
    args = fh.REFINE.args(workdir, tiny_synth)
    command = fh.stopped_by_sigterm(args, workdir)
    fh.truncate_meta(workdir, 8)
    rc, out, err = fh.finish(fh.start(command[3:]))
    assert rc == 0, err[-2000:]
    assert "resuming at step 6" in out
    assert "checkpoints/latest/8 does not read back (JSONDecodeError" in err and "using checkpoint" in err
    assert (workdir / "checkpoints" / "unreadable" / "latest-8").is_dir()
    fh.assert_same_run(workdir, refine_reference, fh.REFINE)
