"""deepmel_jax.atomic: a file is replaced whole or not at all."""

import numpy as np
import pytest

from deepmel_jax import atomic


def test_write_text_replaces_whole_file(tmp_path):
    p = tmp_path / "a.json"
    p.write_text("old")
    atomic.write_text(p, "new")
    assert p.read_text() == "new"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a.json"]


def test_error_mid_write_keeps_old_file_and_leaves_no_temporary(tmp_path):
    p = tmp_path / "predictions.npz"
    np.savez_compressed(p, a=np.arange(3))
    with pytest.raises(RuntimeError, match="killed"):
        with atomic.replacing(p) as tmp:
            assert tmp.suffix == ".npz" and tmp.parent == tmp_path
            np.savez_compressed(tmp, a=np.arange(5))
            raise RuntimeError("killed mid-write")
    np.testing.assert_array_equal(np.load(p)["a"], np.arange(3))
    assert sorted(x.name for x in tmp_path.iterdir()) == ["predictions.npz"]


def test_suffix_kept_for_writers_that_pick_a_format_by_it(tmp_path):
    p = tmp_path / "follow.npz"
    with atomic.replacing(p) as tmp:
        np.savez_compressed(tmp, b=np.ones(2))  # numpy would append .npz to a name without it
    np.testing.assert_array_equal(np.load(p)["b"], np.ones(2))
    assert sorted(x.name for x in tmp_path.iterdir()) == ["follow.npz"]
