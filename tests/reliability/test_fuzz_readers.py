"""Readers under fuzzing: every file the project reads, damaged, gives a valid result or our one-line error.

Each property takes a valid file, applies random damage (reliability_helpers.mutate_*) and reads it with the
project's reader. The reader must return a result that passes its own invariants or raise DatasetError /
ConfigError with a one-line message naming the file; any other exception, or a call that does not return,
fails the test. The soak variants run the same properties with SOAK_FACTOR times more cases.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from deepmel_jax import geometry
from deepmel_jax.config import REFINE_TRAIN_KEYS, Config, DataConfig, load_config
from deepmel_jax.data import sampling
from deepmel_jax.data.pipeline import ImageCache
from deepmel_jax.data.posegraph import PoseGraph, image_path, run_dir
from deepmel_jax.errors import ConfigError, DatasetError

from conftest import make_loop_world, write_world
from reliability_helpers import (
    FUZZ_CASES,
    fuzz_settings,
    mutate_binary_file,
    mutate_text_file,
    no_hang,
    one_line,
    report_fuzz_cases,  # noqa: F401 (an autouse fixture)
)

N_TEACH = 12


@pytest.fixture(scope="module")
def loop_root(tmp_path_factory):
    """A closed teach loop of 12 keyframes and 2 repeats of 10, with images, timestamps and a dataset.json."""
    W, loc = make_loop_world(n_teach=N_TEACH, n_repeats=2, n_repeat_keyframes=10)
    root = tmp_path_factory.mktemp("fuzz") / "loop"
    write_world(root, W, loc, N_TEACH, image_size=(32, 24))
    meta = {
        "generator": "test",
        "camera": {"width": 32, "height": 24, "f": 24.0, "cu": 16.0, "cv": 12.0, "baseline_m": 0.24},
        "runs": [
            {"run": 0, "name": "Teach", "split": "teach"},
            {"run": 1, "name": "Night", "split": "train"},
            {"run": 2, "name": "Snow", "split": "val", "time_of_day": 22.5, "headlights": True},
        ],
    }
    (root / "dataset.json").write_text(json.dumps(meta, indent=1) + "\n")
    return root


@pytest.fixture(scope="module")
def loop_graph(loop_root):
    return PoseGraph.from_dataset(loop_root)


def _file_kinds(root):
    return {
        "teach transforms_temporal": run_dir(root, 0) / "transforms_temporal.txt",
        "teach timestamps": run_dir(root, 0) / "timestamps_images.txt",
        "repeat transforms_spatial": run_dir(root, 1) / "transforms_spatial.txt",
        "repeat transforms_temporal": run_dir(root, 2) / "transforms_temporal.txt",
        "repeat timestamps": run_dir(root, 1) / "timestamps_images.txt",
        "dataset.json": root / "dataset.json",
    }


def check_graph(g: PoseGraph) -> None:
    """Invariants of a graph that loaded: finite rigid transforms everywhere, coherent vertex sets, names."""
    assert g.runs[0] == 0 and g.num_teach >= 1
    for r in g.runs:
        d = g.run(r)
        assert d.poses.dtype == np.int64 and np.all(np.diff(d.poses) > 0) and d.poses.min() >= 0
        assert np.all((d.teach_pose >= 0) & (d.teach_pose < g.num_teach))
        assert np.isfinite(d.T_teach_this).all()
        assert isinstance(g.run_name(r), str)
        src, dst, T = g.temporal_edges(r)
        assert np.isfinite(T).all()
        if d.t_ns is not None:
            assert d.t_ns.dtype == np.int64 and len(d.t_ns) == len(d.poses) and np.all(np.diff(d.t_ns) > 0)
    a = np.array([(r, int(p)) for r in g.runs for p in g.poses(r)])
    b = a[::-1]
    T = g.relative_transforms(a, b)
    assert np.isfinite(T).all()
    assert geometry.rotation_error(T[:, :3, :3]).max() < 1e-3
    sampling.split_runs(g, DataConfig())  # the metadata reader of the splits must not crash either


def _read_mutated(root, path, raw: bytes, check_images: bool = False):
    orig = path.read_bytes()
    path.write_bytes(raw)
    try:
        with no_hang(), warnings.catch_warnings():
            warnings.simplefilter("error")  # a bare numpy warning is not our one-line message either
            g = PoseGraph.from_dataset(root, check_images=check_images)
            check_graph(g)
            return g
    except DatasetError as e:
        assert one_line(str(e)), str(e)
        assert str(root) in str(e), f"the message names no file of the dataset: {e}"
        return e
    except ConfigError as e:  # a split in dataset.json naming a run that is no repeat
        assert one_line(str(e)) and "dataset.json" in str(e), str(e)
        return e
    finally:
        path.write_bytes(orig)


def _posegraph_property(n: int, soak: bool = False):
    kinds = sorted(_file_kinds(Path(".")))

    @fuzz_settings(n, soak)
    @given(kind=st.sampled_from(kinds), data=st.data())
    def prop(loop_root, kind, data):
        path = _file_kinds(loop_root)[kind]
        raw, _ = mutate_text_file(data, path.read_bytes())
        FUZZ_CASES[kind] += 1
        _read_mutated(loop_root, path, raw)

    return pytest.mark.soak(prop) if soak else prop


test_posegraph_files_fuzzed = _posegraph_property(700)
test_posegraph_files_fuzzed_soak = _posegraph_property(700, soak=True)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-3, 2**40) | st.floats() | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=6,
)


def _json_structure_property(n: int, soak: bool = False):
    """dataset.json that is valid JSON of the wrong shape: any subtree replaced by any JSON value."""

    @fuzz_settings(n, soak)
    @given(data=st.data(), value=json_values)
    def prop(loop_root, data, value):
        path = loop_root / "dataset.json"
        doc = json.loads(path.read_text())
        keys = []
        node = doc
        while isinstance(node, (dict, list)) and node and data.draw(st.booleans(), label="descend"):
            k = data.draw(st.sampled_from(sorted(node) if isinstance(node, dict) else range(len(node))), label="key")
            keys.append(k)
            node = node[k]
        if keys:
            parent = doc
            for k in keys[:-1]:
                parent = parent[k]
            parent[keys[-1]] = value
        else:
            doc = value
        FUZZ_CASES["dataset.json shape"] += 1
        _read_mutated(loop_root, path, json.dumps(doc).encode())

    return pytest.mark.soak(prop) if soak else prop


test_dataset_json_shapes_fuzzed = _json_structure_property(200)
test_dataset_json_shapes_fuzzed_soak = _json_structure_property(200, soak=True)


@pytest.mark.parametrize("damage", ["crlf", "bom", "trailing_blank_lines", "spaces", "20_columns", "shuffled"])
def test_harmless_variants_give_the_same_graph(loop_root, loop_graph, damage):
    """What editors and other tools do to a valid file changes nothing: same vertices, same transforms."""
    paths = [p for k, p in _file_kinds(loop_root).items() if k != "dataset.json"]
    originals = {p: p.read_bytes() for p in paths}
    try:
        for p, raw in originals.items():
            text = raw.decode()
            rows = text.splitlines()
            if damage == "crlf":
                text = text.replace("\n", "\r\n")
            elif damage == "bom":
                text = "\ufeff" + text
            elif damage == "trailing_blank_lines":
                text += "\n\n  \n"
            elif damage == "spaces":
                text = "\n".join(" " + r.replace(",", " , ") + " " for r in rows) + "\n"
            elif damage == "20_columns":
                text = "\n".join(r + (",0,0,0,1" if r.count(",") == 15 else "") for r in rows) + "\n"
            elif damage == "shuffled" and "transforms" in p.name:
                text = "\n".join(rows[::-1]) + "\n"
            p.write_text(text, newline="")
        g = PoseGraph.from_dataset(loop_root)
    finally:
        for p, raw in originals.items():
            p.write_bytes(raw)
    assert g.runs == loop_graph.runs
    for r in g.runs:
        np.testing.assert_array_equal(g.poses(r), loop_graph.poses(r))
        np.testing.assert_array_equal(g.run(r).t_ns, loop_graph.run(r).t_ns)
    a = np.array([(r, int(p)) for r in g.runs for p in g.poses(r)])
    np.testing.assert_array_equal(g.relative_transforms(a, a[::-1]), loop_graph.relative_transforms(a, a[::-1]))


# ------------------------------------------------------------------ images


def _image_property(n: int, soak: bool = False):
    @fuzz_settings(n, soak)
    @given(data=st.data())
    def prop(loop_root, loop_graph, data):
        v = (1, 3)
        path = image_path(loop_root, v, "left")
        orig = path.read_bytes()
        raw, _ = mutate_binary_file(data, orig)
        FUZZ_CASES["png"] += 1
        path.write_bytes(raw)
        try:
            with no_hang():
                cache = ImageCache(loop_graph, 32, 24, 0)
                try:
                    img = cache.get(v, "left")
                except DatasetError as e:
                    assert one_line(str(e)) and str(path) in str(e) and "(1, 3)" in str(e), str(e)
                else:
                    assert img.shape == (24, 32, 3) and img.dtype == np.uint8
                try:
                    PoseGraph.from_dataset(loop_root, check_images=True)
                except DatasetError as e:
                    assert one_line(str(e)) and str(path) in str(e), str(e)
        finally:
            path.write_bytes(orig)

    return pytest.mark.soak(prop) if soak else prop


test_png_fuzzed = _image_property(250)
test_png_fuzzed_soak = _image_property(250, soak=True)


# ------------------------------------------------------------------ configs


def check_config(cfg: Config) -> None:
    """Every field holds its declared type; floats are finite."""

    def walk(obj, where):
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            tp = typing.get_type_hints(type(obj))[f.name]
            if dataclasses.is_dataclass(tp):
                walk(v, f"{where}{f.name}.")
                continue
            if typing.get_origin(tp) is dict:  # [train.refine]: some of the same dataclass's keys, each of its type
                assert isinstance(v, dict) and set(v) <= set(REFINE_TRAIN_KEYS), f"{where}{f.name}: {v!r}"
                hints = typing.get_type_hints(type(obj))
                for key, x in v.items():
                    check_value(x, hints[key], f"{where}{f.name}.{key}")
                continue
            check_value(v, tp, f"{where}{f.name}")

    def check_value(v, tp, where):
        items = v if typing.get_origin(tp) is list else [v]
        item_tp = typing.get_args(tp)[0] if typing.get_origin(tp) is list else tp
        assert isinstance(items, list)
        for x in items:
            assert type(x) is item_tp, f"{where}: {x!r} is not {item_tp}"
            if item_tp is float:
                assert math.isfinite(x), f"{where}: {x!r}"

    walk(cfg, "")


CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"  # the checkout's configs, as files to mutate
CONFIG_FILES = sorted(p.name for p in CONFIG_DIR.glob("*.toml"))


def _config_property(n: int, soak: bool = False):
    @fuzz_settings(n, soak)
    @given(name=st.sampled_from(CONFIG_FILES), data=st.data())
    def prop(tmp_path_factory, name, data):
        raw, _ = mutate_text_file(data, (CONFIG_DIR / name).read_bytes())
        FUZZ_CASES["toml config"] += 1
        path = tmp_path_factory.getbasetemp() / f"fuzzed-{name}"
        path.write_bytes(raw)
        with no_hang():
            try:
                cfg = load_config(path)
            except ConfigError as e:
                assert one_line(str(e)) and str(path) in str(e), str(e)
            else:
                check_config(cfg)

    return pytest.mark.soak(prop) if soak else prop


test_config_files_fuzzed = _config_property(400)
test_config_files_fuzzed_soak = _config_property(400, soak=True)


def _known_keys() -> list[str]:
    out = []
    for name, tp in typing.get_type_hints(Config).items():
        out += [f"{name}.{k}" for k in typing.get_type_hints(tp)] if dataclasses.is_dataclass(tp) else [name]
    return out


KEYS = _known_keys()
VALUES = [
    "1",
    "0",
    "-1",
    "1.5",
    "nan",
    "inf",
    "-inf",
    "1e308",
    "1e309",
    "true",
    "false",
    '"x"',
    "x",
    "",
    "[1, 2]",
    '[1, "a"]',
    "[]",
    "[[1]]",
    "{a = 1}",
    "9223372036854775808",
    "1_000",
    "0x10",
    "1e3",
    "2024-01-01",
    "'''a'''",
    '"unterminated',
    '1\nname = "other"',
    "[1,",
    "=",
    "==1",
]


def _override_property(n: int, soak: bool = False):
    key = st.one_of(
        st.sampled_from(KEYS),
        st.sampled_from(KEYS).map(lambda k: k.upper()),
        st.text(max_size=12),
        st.sampled_from(["data", "data.", ".data", "data..path", "a.b.c", ""]),
    )
    value = st.one_of(st.sampled_from(VALUES), st.text(max_size=12))

    @fuzz_settings(n, soak)
    @given(key=key, value=value, eq=st.sampled_from(["=", " = ", "", "=="]))
    def prop(key, value, eq):
        FUZZ_CASES["--set override"] += 1
        text = f"{key}{eq}{value}"
        with no_hang():
            try:
                cfg = load_config("tiny", [text])
            except ConfigError as e:
                assert one_line(str(e)), str(e)
            else:
                check_config(cfg)

    return pytest.mark.soak(prop) if soak else prop


test_set_overrides_fuzzed = _override_property(300)
test_set_overrides_fuzzed_soak = _override_property(300, soak=True)


def test_non_finite_numbers_are_refused():
    for v in ("nan", "inf", "-inf"):
        with pytest.raises(ConfigError, match="train.learning_rate"):
            load_config("tiny", [f"train.learning_rate={v}"])


def test_override_with_a_second_line_is_not_a_silent_second_setting():
    with pytest.raises(ConfigError, match="train.max_steps"):
        load_config("tiny", ['train.max_steps=1\nname = "other"'])


def test_config_file_errors_name_the_file(tmp_path):
    p = tmp_path / "typed.toml"
    p.write_text("[train]\nlearning_rate = nan\n")
    with pytest.raises(ConfigError, match=f"^{p}: train.learning_rate: expected a finite number"):
        load_config(p)
    p.write_bytes(b"[train]\nmax_steps = 3 # \xff\n")
    with pytest.raises(ConfigError, match=f"^{p}: not valid TOML"):
        load_config(p)


def test_config_with_a_bom_or_crlf_reads_the_same(tmp_path):
    text = (CONFIG_DIR / "tiny.toml").read_text()
    p = tmp_path / "tiny.toml"
    p.write_text("\ufeff" + text.replace("\n", "\r\n"), newline="")
    assert load_config(p) == load_config("tiny")
