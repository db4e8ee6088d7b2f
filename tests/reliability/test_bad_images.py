"""A corrupt, truncated or missing image met by the batch pipeline: by default a DatasetError naming the vertex and
the file reaches the consumer of the prefetch queue promptly (no worker traceback, no hang); with
data.skip_bad_images its samples are masked out, the batches keep their shape and stay deterministic, and
Pipeline.bad_images / Pipeline.skipped_samples count what was dropped."""

from __future__ import annotations

import queue
import re
import shutil
import threading

import numpy as np
import pytest

from deepmel_jax.config import Config, load_config
from deepmel_jax.data.pipeline import Pipeline, train_indices
from deepmel_jax.data.posegraph import PoseGraph
from deepmel_jax.data.sampling import compound_pairs, vertices
from deepmel_jax.errors import DatasetError
from deepmel_jax.training import train

from conftest import make_loop_world, write_world
from reliability_helpers import no_hang

W, H = 32, 24
CONSUMER_TIMEOUT_S = 60  # far above the milliseconds a batch takes here: only a hang gets near it


@pytest.fixture(scope="module")
def clean_root(tmp_path_factory):
    Wd, loc = make_loop_world(n_teach=12, n_repeats=2, n_repeat_keyframes=10)
    root = tmp_path_factory.mktemp("bad_images") / "clean"
    write_world(root, Wd, loc, 12, image_size=(W, H))
    return root, loc


@pytest.fixture
def data(clean_root, tmp_path):
    """(graph, table) on a private copy of the dataset, so a test may damage its files."""
    src, loc = clean_root
    root = tmp_path / "data"
    shutil.copytree(src, root)
    graph = PoseGraph.from_dataset(root)
    s = sorted(loc)
    return graph, compound_pairs(graph, np.array(s), np.array([(0, loc[v]) for v in s]))


def make_cfg(skip: bool, prefetch: int = 2) -> Config:
    cfg = Config()
    cfg.data.image_width, cfg.data.image_height = W, H
    cfg.data.skip_bad_images = skip
    cfg.train.batch_size = cfg.eval.batch_size = 4
    cfg.train.seed = 1
    cfg.pipeline.workers, cfg.pipeline.prefetch, cfg.pipeline.cache_mb = 2, prefetch, 1
    return cfg


def damage(graph, v, side, how):
    path = graph.image_path(v, side)
    raw = path.read_bytes()
    if how == "truncated":
        path.write_bytes(raw[: len(raw) // 2])
    elif how == "flipped":  # one bit in the compressed pixels: the zlib checksum fails
        b = bytearray(raw)
        b[len(b) // 2] ^= 0x10
        path.write_bytes(bytes(b))
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "missing":
        path.unlink()
    elif how == "directory":
        path.unlink()
        path.mkdir()
    return path


def consume(iterator, limit_s=CONSUMER_TIMEOUT_S):
    """Drain `iterator` on a helper thread; return (items, exception or None); fail if it does not finish."""
    out: queue.Queue = queue.Queue()
    items = []

    def run():
        try:
            for x in iterator:
                items.append(x)
            out.put(None)
        except BaseException as e:  # noqa: BLE001 - handed to the test thread
            out.put(e)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    try:
        err = out.get(timeout=limit_s)
    except queue.Empty:
        pytest.fail(f"the consumer got neither a batch nor an error within {limit_s} s")
    return items, err


def rows_touching(table, v):
    src, tgt = vertices(table)
    return np.flatnonzero(np.all(src == v, axis=1) | np.all(tgt == v, axis=1))


def first_bad_step(table, v, bs, seed):
    hit = set(rows_touching(table, v).tolist())
    for step in range(1000):
        if hit & set(train_indices(len(table), bs, seed, step).tolist()):
            return step
    raise AssertionError("vertex never sampled")


@pytest.mark.parametrize("how", ["truncated", "flipped", "empty", "missing", "directory"])
def test_bad_image_stops_training_with_the_vertex_and_file(data, how):
    graph, table = data
    v = tuple(int(x) for x in vertices(table[5:6])[1][0])  # a teach vertex some rows share
    cfg = make_cfg(skip=False)
    k = first_bad_step(table, v, cfg.train.batch_size, cfg.train.seed)
    path = damage(graph, v, "left", how)
    with Pipeline(graph, cfg) as pipe:
        items, err = consume(pipe.train_batches(table, 0, k + 5))
    assert isinstance(err, DatasetError), repr(err)
    msg = str(err)
    assert str(path) in msg and f"vertex ({v[0]}, {v[1]}) left image" in msg and "\n" not in msg, msg
    assert [s for s, _ in items] == list(range(k))  # every batch before the bad one, in order, then the error


def test_bad_image_stops_evaluation_promptly(data):
    graph, table = data
    v = tuple(int(x) for x in vertices(table[-1:])[0][0])  # a vertex of the last evaluation batch
    path = damage(graph, v, "right", "truncated")
    with Pipeline(graph, make_cfg(skip=False, prefetch=4)) as pipe:
        items, err = consume(pipe.eval_batches(table))
    assert isinstance(err, DatasetError) and str(path) in str(err), repr(err)
    assert len(items) == -(-len(table) // 4) - 1


def test_skipped_samples_are_masked_counted_and_the_rest_is_unchanged(data):
    graph, table = data
    cfg = make_cfg(skip=True)
    steps = 12
    with Pipeline(graph, cfg) as pipe:
        clean = [b for _, b in pipe.train_batches(table, 0, steps)]
        clean_eval = list(pipe.eval_batches(table))
    v = tuple(int(x) for x in vertices(table[5:6])[1][0])
    path = damage(graph, v, "left", "truncated")
    hit = set(rows_touching(table, v).tolist())

    def run():
        with Pipeline(graph, cfg) as pipe:
            batches = [b for _, b in pipe.train_batches(table, 0, steps)]
            return batches, list(pipe.bad_images), pipe.skipped_samples

    batches, bad, skipped = run()
    expected = 0
    for step, (b, c) in enumerate(zip(batches, clean)):
        idx = train_indices(len(table), cfg.train.batch_size, cfg.train.seed, step)
        drop = np.isin(idx, list(hit))
        expected += int(drop.sum())
        assert b["images"].shape == c["images"].shape and b["mask"].shape == (4,)
        np.testing.assert_array_equal(b["mask"], ~drop)
        np.testing.assert_array_equal(b["images"][~drop], c["images"][~drop])
        assert not b["images"][drop].any()
        np.testing.assert_array_equal(b["labels"], c["labels"])
    assert expected > 0 and skipped == expected
    assert [(x.vertex, x.side, x.path) for x in bad] == [(v, "left", str(path))]
    assert "not a readable PNG" in bad[0].error and bad[0].to_json()["vertex"] == list(v)
    # the same files give the same batches and the same count: nothing depends on thread timing
    again, bad2, skipped2 = run()
    for b, c in zip(again, batches):
        for key in b:
            np.testing.assert_array_equal(b[key], c[key])
    assert bad2 == bad and skipped2 == skipped
    # evaluation masks the same rows out of the count instead of failing
    with Pipeline(graph, cfg) as pipe:
        ev = list(pipe.eval_batches(table))
        assert pipe.skipped_samples == len(hit)
    mask = np.concatenate([b["mask"] for b in ev])
    clean_mask = np.concatenate([b["mask"] for b in clean_eval])
    assert mask.sum() == clean_mask.sum() - len(hit)


def test_counts_follow_the_consumer_not_the_prefetch(data):
    """A bad image in a batch that was prefetched but never handed out is not counted."""
    graph, table = data
    cfg = make_cfg(skip=True, prefetch=4)
    v = tuple(int(x) for x in vertices(table[5:6])[1][0])
    k = first_bad_step(table, v, cfg.train.batch_size, cfg.train.seed)
    damage(graph, v, "left", "missing")
    with Pipeline(graph, cfg) as pipe:
        it = pipe.train_batches(table, 0, None)
        for _ in range(k):
            next(it)
        assert pipe.skipped_samples == 0 and pipe.bad_images == []
        next(it)
        assert pipe.skipped_samples >= 1 and len(pipe.bad_images) == 1
        it.close()


def test_a_bad_image_in_evaluation_padding_is_not_counted(data):
    """The last evaluation batch is padded with copies of row 0 (mask False): losing one loses no sample."""
    graph, table = data
    n = (len(table) - 1) // 4 * 4 + 1  # one real row in the last batch, three padding rows
    sub = table[:n]
    v = tuple(int(x) for x in vertices(sub[:1])[0][0])  # row 0's repeat vertex: in no other row
    assert len(rows_touching(sub, v)) == 1 and n % 4 == 1
    damage(graph, v, "left", "empty")
    with Pipeline(graph, make_cfg(skip=True)) as pipe:
        batches = list(pipe.eval_batches(sub))
        assert pipe.skipped_samples == 1 and len(pipe.bad_images) == 1  # row 0 itself, once
    assert sum(int(b["mask"].sum()) for b in batches) == n - 1


def test_training_stops_on_truncated_images_naming_the_vertex_and_file(tiny_synth, tmp_path):
    """train_and_evaluate itself: the error of the prefetch thread ends the run as our one line, no hang."""
    root = tmp_path / "tiny"
    shutil.copytree(tiny_synth, root)
    for p in (root / "run_000001" / "images" / "left").glob("*.png"):  # run 1 is the tiny preset's train run
        p.write_bytes(p.read_bytes()[:200])
    cfg = load_config(
        "tiny", [f"data.path={root}", "sampling.loc_train_size=64", "sampling.loc_val_size=16", "train.max_steps=2"]
    )
    with no_hang(CONSUMER_TIMEOUT_S), pytest.raises(DatasetError) as e:
        train.train_and_evaluate(cfg, tmp_path / "work")
    msg = str(e.value)
    assert re.search(r"run_000001/images/left/\d{6}\.png: not a readable PNG \(vertex \(1, \d+\) left image", msg)
    assert "\n" not in msg
    # data.skip_bad_images: the run finishes and its summary counts what it dropped and names the files
    with no_hang(CONSUMER_TIMEOUT_S):
        summary = train.train_and_evaluate(
            load_config(
                "tiny",
                [
                    f"data.path={root}",
                    "sampling.loc_train_size=64",
                    "sampling.loc_val_size=16",
                    "train.max_steps=2",
                    "data.skip_bad_images=true",
                ],
            ),
            tmp_path / "skip",
            progress=False,
        )
    assert summary["skipped_samples"] > 0 and summary["bad_images"]
    assert all("run_000001/images/left/" in b["path"] for b in summary["bad_images"])
