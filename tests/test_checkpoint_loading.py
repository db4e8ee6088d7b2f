"""The loading path (inference.load -> Checkpoints.restore_params) against damaged checkpoints: a flipped byte in
the best step's parameters falls back to the step before it with a warning naming both, and a checkpoint without
array digests is loaded with a warning that nothing checked it, never silently."""

from __future__ import annotations

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from deepmel_jax import load
from deepmel_jax.nets.checkpoints import Checkpoints, CheckpointWarning

from conftest import assert_trees_equal, random_workdir


def _flip_a_byte_of_the_params(step_dir):
    """One byte in the middle of the largest array file of the step: orbax reads it back without an error."""
    data = max((p for p in (step_dir / "state").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    raw = bytearray(data.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    data.write_bytes(bytes(raw))


def test_load_falls_back_past_a_flipped_byte_in_the_best_params(tmp_path):
    workdir, cfg = random_workdir(tmp_path / "run", "loc", 0)
    _, params0, _ = load(workdir, which="latest")
    params = [params0, jax.tree_util.tree_map(lambda a: np.asarray(a) + 1.0, params0)]
    with Checkpoints(workdir) as ck:
        for step, p in ((1, params[0]), (2, params[1])):
            ck.save(ck.best, step, {"step": np.asarray(step, np.int32), "params": p}, {"config": cfg.to_dict()})
    _, best, _ = load(workdir)
    assert_trees_equal(best, params[1])
    _flip_a_byte_of_the_params(workdir / "checkpoints" / "best" / "2")
    with pytest.warns(CheckpointWarning) as caught:
        _, got, _ = load(workdir)
    said = " | ".join(str(w.message) for w in caught)
    assert "best/2 does not read back" in said and "checksum mismatch" in said and "best/1 instead" in said, said
    assert_trees_equal(got, params[0])


def test_a_checkpoint_without_digests_loads_with_a_warning(tmp_path):
    workdir, cfg = random_workdir(tmp_path / "run", "loc", 0)
    _, params, _ = load(workdir)
    with Checkpoints(workdir) as ck:  # what a writer that records no digests leaves (meta without "sha256")
        ck.best.save(
            3,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave({"step": np.asarray(3, np.int32), "params": params}),
                meta=ocp.args.JsonSave({"config": cfg.to_dict()}),
            ),
        )
        ck.best.wait_until_finished()
    with pytest.warns(CheckpointWarning, match=r"best/3 records no array digests, so its arrays are used unchecked"):
        _, got, _ = load(workdir)
    assert_trees_equal(got, params)
