"""Damage the fuzzing found (or is unlikely to hit by chance), one case each: the reader's one-line error names the
file and the row, or, for harmless variants, the data loads unchanged. Timestamps: one integer per vertex,
increasing, matching the run's vertices."""

from __future__ import annotations

import json
import shutil
import warnings

import numpy as np
import pytest

from deepmel_jax.data.posegraph import PoseGraph, run_dir
from deepmel_jax.errors import ConfigError, DatasetError, read_json

from conftest import make_loop_world, write_world


@pytest.fixture(scope="module")
def clean_root(tmp_path_factory):
    W, loc = make_loop_world(n_teach=10, n_repeats=2, n_repeat_keyframes=8)
    root = tmp_path_factory.mktemp("errors") / "clean"
    write_world(root, W, loc, 10, images=False)
    return root


@pytest.fixture
def root(clean_root, tmp_path):
    out = tmp_path / "data"
    shutil.copytree(clean_root, out)
    return out


def _edit(path, fn):
    rows = path.read_text().splitlines()
    path.write_text("\n".join(fn(rows)) + "\n")


def _set(row: str, col: int, value: str) -> str:
    f = row.split(",")
    f[col] = value
    return ",".join(f)


def _load(root):
    return PoseGraph.from_dataset(root, check_images=False)


TS = "timestamps_images.txt"

CASES = {
    # name: (run, file, edit of the rows, (1-based line or None), words the message must hold)
    "translation 1e308": (
        0,
        "transforms_temporal.txt",
        lambda r: r[:3] + [_set(r[3], 7, "1e308")] + r[4:],
        4,
        "translation",
    ),
    "pose id beyond 2^31": (
        1,
        "transforms_spatial.txt",
        lambda r: r[:2] + [_set(r[2], 1, str(2**32 + 2))] + r[3:],
        3,
        "ids must be integers",
    ),
    "negative pose id": (1, "transforms_spatial.txt", lambda r: [_set(r[0], 1, "-1")] + r[1:], 1, "ids"),
    "rotation 1e308": (
        2,
        "transforms_temporal.txt",
        lambda r: [_set(_set(r[0], 4, "1e308"), 9, "1e308")] + r[1:],
        1,
        "rotation is not orthonormal",
    ),
    "blank line only": (0, "transforms_temporal.txt", lambda r: [""], None, "empty file"),
    "fractional id": (1, "transforms_spatial.txt", lambda r: [_set(r[0], 3, "2.5")] + r[1:], 1, "ids"),
    "ts float time": (1, TS, lambda r: [_set(r[0], 1, "1.5e9")] + r[1:], 1, "integer"),
    "ts negative pose": (1, TS, lambda r: [_set(r[0], 0, "-1")] + r[1:], 1, "non-negative integer"),
    "ts extra column": (0, TS, lambda r: [r[0] + ",7"] + r[1:], 1, "expected 2"),
    "ts duplicate pose": (1, TS, lambda r: r + [r[3]], 9, "second timestamp"),
    "ts not increasing": (1, TS, lambda r: r[:4] + [_set(r[4], 1, "0")] + r[5:], 5, "not after"),
    "ts equal times": (0, TS, lambda r: r[:2] + [_set(r[2], 1, r[1].split(",")[1])] + r[3:], 3, "not after"),
    "ts vertex without time": (1, TS, lambda r: r[:-1], None, "vertex (1, 7) has no timestamp"),
    "ts time for no vertex": (2, TS, lambda r: r + ["8,99000000000"], 9, "pose 8 is not a vertex of run 2"),
    "ts empty": (0, TS, lambda r: [""], None, "empty file"),
    "ts NaN": (2, TS, lambda r: [_set(r[0], 1, "nan")] + r[1:], 1, "integer"),
    "ts huge time": (2, TS, lambda r: r[:-1] + [_set(r[-1], 1, str(2**64))], 8, "out of range"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_damage_is_reported_with_file_and_line(root, case):
    run, name, edit, line, words = CASES[case]
    path = run_dir(root, run) / name
    _edit(path, edit)
    with warnings.catch_warnings(), pytest.raises(DatasetError) as e:
        warnings.simplefilter("error")  # no numpy warning before our message
        _load(root)
    msg = str(e.value)
    where = f"{path}:{line}:" if line is not None else f"{path}:"
    assert msg.startswith(where) and words in msg and "\n" not in msg, msg


def test_timestamps_are_read_per_vertex(root):
    """Rows in any order, blank lines and spaces allowed; t_ns is int64 (ns beyond float64's exact range)."""
    path = run_dir(root, 1) / TS
    rows = path.read_text().splitlines()
    big = [f"{k}, {1591743600000000001 + 375000001 * k}" for k in range(len(rows))]
    path.write_text("\n".join(big[::-1]) + "\n\n")
    g = _load(root)
    assert g.run(1).t_ns.dtype == np.int64
    assert g.run(1).t_ns.tolist() == [1591743600000000001 + 375000001 * k for k in range(len(rows))]
    assert g.run(0).t_ns.tolist() == [int(k * 1e9) for k in range(10)]


def test_timestamps_of_dropped_dangling_vertices_are_not_an_error(root):
    path = run_dir(root, 1) / "transforms_spatial.txt"
    _edit(path, lambda r: r[:-1] + [_set(r[-1], 3, "50")])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        g = PoseGraph.from_dataset(root, check_images=False, drop_dangling=True)
    assert g.poses(1).tolist() == list(range(7)) and len(g.run(1).t_ns) == 7


def test_a_run_without_timestamps_still_loads(root):
    (run_dir(root, 2) / TS).unlink()
    assert _load(root).run(2).t_ns is None


def test_non_canonical_run_folder_is_ignored_not_read_as_a_run(root):
    """run_0 would have been read as run 0 and replaced the teach run."""
    shutil.copytree(run_dir(root, 1), root / "run_0")
    with pytest.warns(UserWarning, match="run_0: ignored"):
        g = _load(root)
    assert g.runs == [0, 1, 2] and g.num_teach == 10


@pytest.mark.parametrize(
    "doc", [[1, 2], None, "text", {"runs": 5}, {"runs": [3]}, {"runs": [{"run": "1"}]}, {"runs": [{"name": "x"}]}]
)
def test_dataset_json_of_the_wrong_shape(root, doc):
    (root / "dataset.json").write_text(json.dumps(doc))
    with pytest.raises(DatasetError, match="dataset.json"):
        _load(root)


def test_dataset_json_with_a_bom_loads(root):
    (root / "dataset.json").write_text("\ufeff" + json.dumps({"runs": [{"run": 1, "name": "Night"}]}))
    assert _load(root).run_name(1) == "Night"


def test_the_shared_json_reader_accepts_a_bom_as_the_pose_graph_does(tmp_path):
    # dataset.json with a BOM loads into the graph (posegraph) and must read the same through read_json (the
    # baseline's calibration, deploy's meta, a workdir's config)
    p = tmp_path / "dataset.json"
    p.write_bytes(b"\xef\xbb\xbf" + json.dumps({"camera": {"width": 128}}).encode())
    assert read_json(p, "missing") == {"camera": {"width": 128}}
    with pytest.raises(ConfigError, match="no such file here"):
        read_json(tmp_path / "absent.json", "no such file here")
    p.write_text("{not json")
    with pytest.raises(DatasetError, match="dataset.json: not readable JSON"):
        read_json(p, "missing", DatasetError)
