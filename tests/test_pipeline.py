"""Batch pipeline: indices, shapes, masks, determinism across a restart, cache budget, resize, channel order,
augmentations and corrupt images, on the small written loop dataset."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest

from deepmel_jax import geometry
from deepmel_jax.config import AugmentConfig, Config
from deepmel_jax.data.pipeline import (
    ImageCache,
    Pipeline,
    eval_indices,
    load_batch,
    num_eval_batches,
    steps_per_epoch,
    train_indices,
)
from deepmel_jax.data.posegraph import PoseGraph
from deepmel_jax.data.sampling import compound_pairs
from deepmel_jax.data.sampling import labels as table_labels
from deepmel_jax.errors import ConfigError, DatasetError

W, H = 128, 96


@pytest.fixture
def data(loop_dataset):
    """(graph, table): every repeat keyframe paired with the teach keyframe it localized to, plus teach VO pairs."""
    root, _, loc, n_teach = loop_dataset
    graph = PoseGraph.from_dataset(root)
    src = [v for v in sorted(loc)] + [(0, k) for k in range(n_teach - 1)]
    tgt = [(0, loc[v]) for v in sorted(loc)] + [(0, k + 1) for k in range(n_teach - 1)]
    return graph, compound_pairs(graph, np.array(src), np.array(tgt))


def make_cfg(batch_size=8, width=W, height=H, **augment) -> Config:
    cfg = Config()
    cfg.data.image_width, cfg.data.image_height = width, height
    cfg.train.batch_size = cfg.eval.batch_size = batch_size
    cfg.train.seed = 3
    cfg.pipeline.workers, cfg.pipeline.prefetch, cfg.pipeline.cache_mb = 2, 2, 8
    for k, v in augment.items():
        setattr(cfg.augment, k, v)
    return cfg


def rgb(graph, v, side, size=None):
    img = cv2.imread(str(graph.image_path(v, side)), cv2.IMREAD_COLOR)
    if size is not None:
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


# ----------------------------------------------------------------------------------------------- indices


def test_train_indices_drop_remainder_and_reshuffle_per_epoch():
    n, bs, seed = 43, 8, 5
    spe = steps_per_epoch(n, bs)
    assert spe == 5
    epochs = []
    for e in range(3):
        idx = np.concatenate([train_indices(n, bs, seed, e * spe + i) for i in range(spe)])
        assert idx.dtype == np.int64 and idx.shape == (spe * bs,)
        assert len(np.unique(idx)) == spe * bs and idx.min() >= 0 and idx.max() < n  # no repeats
        epochs.append(idx)
    assert not np.array_equal(epochs[0], epochs[1]) and not np.array_equal(epochs[1], epochs[2])
    assert np.array_equal(train_indices(n, bs, seed, 7), train_indices(n, bs, seed, 7))
    assert not np.array_equal(train_indices(n, bs, seed, 0), train_indices(n, bs, seed + 1, 0))


def test_train_indices_table_smaller_than_a_batch_is_a_config_error():
    with pytest.raises(ConfigError, match="batch_size"):
        train_indices(5, 8, 0, 0)


def test_eval_indices_cover_every_row_once_and_pad_the_last_batch():
    n, bs = 43, 8
    nb = num_eval_batches(n, bs)
    assert nb == 6
    parts = [eval_indices(n, bs, i) for i in range(nb)]
    for idx, mask in parts:
        assert idx.shape == mask.shape == (bs,) and idx.dtype == np.int64 and mask.dtype == bool
    assert np.array_equal(np.concatenate([i[m] for i, m in parts]), np.arange(n))
    idx, mask = parts[-1]
    assert mask.sum() == n % bs and np.all(idx[~mask] == 0)
    assert all(m.all() for _, m in parts[:-1])
    assert num_eval_batches(40, 8) == 5 and eval_indices(40, 8, 4)[1].all()
    with pytest.raises(IndexError):
        eval_indices(n, bs, nb)


# ----------------------------------------------------------------------------------------------- batches


def test_train_batch_shapes_dtypes_and_labels(data):
    graph, table = data
    with Pipeline(graph, make_cfg()) as pipe:
        batch = pipe.train_batch(table, 2)
    assert batch["images"].shape == (8, H, W, 12) and batch["images"].dtype == np.uint8
    assert batch["labels"].shape == (8, 3) and batch["labels"].dtype == np.float32
    assert batch["mask"].shape == (8,) and batch["mask"].dtype == bool and batch["mask"].all()
    idx = train_indices(len(table), 8, 3, 2)
    np.testing.assert_array_equal(batch["labels"], table_labels(table[idx]))


def test_channel_order_is_src_left_src_right_tgt_left_tgt_right_rgb(data):
    graph, table = data
    cache = ImageCache(graph, W, H, 2**24)
    idx = np.array([0, 20, len(table) - 1])
    batch = load_batch(cache, table, idx)
    for b, row in enumerate(table[idx]):
        src, tgt = (row["src_run"], row["src_pose"]), (row["tgt_run"], row["tgt_pose"])
        want = [rgb(graph, src, "left"), rgb(graph, src, "right"), rgb(graph, tgt, "left"), rgb(graph, tgt, "right")]
        np.testing.assert_array_equal(batch["images"][b], np.concatenate(want, axis=-1))


def test_restart_gives_the_same_batch_for_the_same_step(data):
    graph, table = data
    for aug in ({}, {"swap": True, "photometric": True}):
        with Pipeline(graph, make_cfg(**aug)) as first:
            streamed = dict(first.train_batches(table, 0, 8))
        assert sorted(streamed) == list(range(8))
        with Pipeline(graph, make_cfg(**aug)) as fresh:  # a restart: new cache, new threads
            again = fresh.train_batch(table, 6)
            resumed = dict(fresh.train_batches(table, 6, 2))
        for got in (again, resumed[6]):
            for k in ("images", "labels", "mask"):
                np.testing.assert_array_equal(got[k], streamed[6][k])
        assert not np.array_equal(streamed[6]["labels"], streamed[7]["labels"])


def test_eval_batches_are_padded_masked_and_in_table_order(data):
    graph, table = data
    with Pipeline(graph, make_cfg()) as pipe:
        batches = list(pipe.eval_batches(table))
        subset = list(pipe.eval_batches(table, max_samples=10))
    assert len(batches) == num_eval_batches(len(table), 8)
    assert all(b["images"].shape == (8, H, W, 12) for b in batches)
    labels = np.concatenate([b["labels"][b["mask"]] for b in batches])
    np.testing.assert_array_equal(labels, table_labels(table))
    last = batches[-1]
    assert last["mask"].sum() == len(table) % 8
    np.testing.assert_array_equal(last["images"][~last["mask"]][0], batches[0]["images"][0])  # padding = row 0
    assert sum(int(b["mask"].sum()) for b in subset) == 10 and len(subset) == 2


@pytest.mark.parametrize("prefetch", [0, 3])
def test_prefetch_stops_cleanly_when_the_consumer_breaks(data, prefetch):
    graph, table = data
    cfg = make_cfg()
    cfg.pipeline.prefetch = prefetch
    with Pipeline(graph, cfg) as pipe:
        it = pipe.train_batches(table, 4, None)
        got = [next(it) for _ in range(3)]
        it.close()
        np.testing.assert_array_equal(got[2][1]["images"], pipe.train_batch(table, 6)["images"])
    assert [s for s, _ in got] == [4, 5, 6]


def test_a_table_smaller_than_a_batch_fails_when_asked_not_in_a_worker(data):
    graph, table = data
    with Pipeline(graph, make_cfg()) as pipe:
        with pytest.raises(ConfigError, match="fewer than one batch"):
            pipe.train_batches(table[:5], 0, 10)


# ----------------------------------------------------------------------------------------------- cache


def test_cache_respects_its_byte_budget_and_evicts_least_recently_used(data):
    graph, _ = data
    per_image = W * H * 3
    cache = ImageCache(graph, W, H, 5 * per_image + per_image // 2)
    vertices = [(0, k) for k in range(10)]
    cache.get(vertices[0], "left")
    for v in vertices[1:]:
        cache.get(vertices[0], "left")  # keep vertex 0 the most recently used
        cache.get(v, "left")
        assert cache.nbytes <= cache.budget_bytes
    assert len(cache) == 5 and cache.nbytes == 5 * per_image and cache.evictions == 5
    hits = cache.hits
    cache.get(vertices[0], "left")
    cache.get(vertices[9], "left")
    assert cache.hits == hits + 2
    misses = cache.misses
    cache.get(vertices[1], "left")  # evicted long ago
    assert cache.misses == misses + 1
    img = cache.get(vertices[0], "left")
    with pytest.raises(ValueError, match="read-only"):
        img[0, 0, 0] = 0  # cached arrays are shared and read-only


def test_cache_is_thread_safe_under_a_tight_budget(data):
    graph, _ = data
    cache = ImageCache(graph, W, H, 7 * W * H * 3)
    vertices = [(0, k) for k in range(16)] + [(1, k) for k in range(14)]
    want = {v: rgb(graph, v, "right") for v in vertices}
    errors, over = [], []

    def worker(seed):
        rng = np.random.default_rng(seed)
        for i in rng.integers(0, len(vertices), 60):
            v = vertices[i]
            if not np.array_equal(cache.get(v, "right"), want[v]):
                errors.append(v)
            if cache.nbytes > cache.budget_bytes:
                over.append(cache.nbytes)

    threads = [threading.Thread(target=worker, args=(s,)) for s in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and not over
    assert cache.nbytes == sum(a.nbytes for a in cache._items.values()) <= cache.budget_bytes


def test_zero_budget_caches_nothing(data):
    graph, table = data
    cache = ImageCache(graph, W, H, 0)
    load_batch(cache, table, [0, 1])
    assert len(cache) == 0 and cache.nbytes == 0 and cache.misses == 8


def test_pipelines_sharing_a_cache_decode_each_image_once(data):
    graph, table = data
    caches = {}
    cfg = make_cfg()
    shared = ImageCache.shared(caches, graph, cfg)
    assert ImageCache.shared(caches, graph, make_cfg(batch_size=4)) is shared  # the same size: the same cache
    assert ImageCache.shared(caches, graph, make_cfg(width=64, height=48)) is not shared
    assert shared.budget_bytes == cfg.pipeline.cache_mb * 2**20
    rows = table[:8]
    with Pipeline(graph, cfg, cache=shared) as a, Pipeline(graph, cfg, cache=shared) as b:
        assert a.cache is b.cache is shared
        first = next(iter(a.eval_batches(rows)))
        again = next(iter(b.eval_batches(rows)))
    np.testing.assert_array_equal(first["images"], again["images"])
    decoded = len({(int(r[f"{e}_run"]), int(r[f"{e}_pose"])) for r in rows for e in ("src", "tgt")}) * 2
    assert shared.misses == decoded and shared.hits >= decoded
    with pytest.raises(ValueError, match="64x48 image cache for a 128x96 config"):
        Pipeline(graph, cfg, cache=caches[(64, 48)])


# ----------------------------------------------------------------------------------------------- resize


@pytest.mark.parametrize("size", [(64, 48), (100, 75)])
def test_resize_to_the_model_resolution_uses_inter_area(data, size):
    graph, table = data
    w, h = size
    cache = ImageCache(graph, w, h, 2**24)
    got = cache.get((1, 3), "left")
    np.testing.assert_array_equal(got, rgb(graph, (1, 3), "left", size=(w, h)))
    nearest = cv2.cvtColor(
        cv2.resize(cv2.imread(str(graph.image_path((1, 3), "left"))), (w, h), interpolation=cv2.INTER_NEAREST),
        cv2.COLOR_BGR2RGB,
    )
    assert not np.array_equal(got, nearest)  # the comparison above can tell the interpolations apart
    with Pipeline(graph, make_cfg(width=w, height=h)) as pipe:
        assert pipe.train_batch(table, 0)["images"].shape == (8, h, w, 12)


# ----------------------------------------------------------------------------------------------- augmentation


def test_augmentations_are_off_by_default(data):
    graph, table = data
    cfg = make_cfg()
    assert not cfg.augment.swap and not cfg.augment.photometric
    with Pipeline(graph, cfg) as pipe:
        batch = pipe.train_batch(table, 1)
    idx = train_indices(len(table), 8, cfg.train.seed, 1)
    np.testing.assert_array_equal(batch["images"], load_batch(pipe.cache, table, idx)["images"])
    np.testing.assert_array_equal(batch["labels"], table_labels(table[idx]))


def plain_and_augmented(data, **augment):
    """(cache, every row, the plain batch, the batch augmented by AugmentConfig(**augment) at seed 1, step 4)."""
    graph, table = data
    cache = ImageCache(graph, W, H, 2**24)
    idx = np.arange(len(table))
    return (
        cache,
        idx,
        load_batch(cache, table, idx),
        load_batch(cache, table, idx, augment=AugmentConfig(**augment), seed=1, step=4),
    )


def test_swap_inverts_the_label_exactly_and_swaps_the_image_halves(data):
    graph, table = data
    cache, idx, plain, swapped = plain_and_augmented(data, swap=True)
    flipped = np.any(swapped["labels"] != plain["labels"], axis=1)
    assert 0 < flipped.sum() < len(idx)  # some swapped, some not
    label64 = np.stack([table["x_m"], table["y_m"], table["theta_rad"]], axis=-1)
    np.testing.assert_array_equal(swapped["labels"][flipped], geometry.se2_invert(label64[flipped]).astype(np.float32))
    np.testing.assert_array_equal(swapped["labels"][~flipped], plain["labels"][~flipped])
    # the inverse is the label of T_src_tgt from the graph (the loop world is planar)
    rows = table[flipped]
    T_src_tgt = graph.relative_transforms(
        np.stack([rows["tgt_run"], rows["tgt_pose"]], 1), np.stack([rows["src_run"], rows["src_pose"]], 1)
    )
    np.testing.assert_allclose(swapped["labels"][flipped], geometry.se3_to_xytheta(T_src_tgt), atol=1e-5)
    np.testing.assert_array_equal(swapped["images"][flipped][..., :6], plain["images"][flipped][..., 6:])
    np.testing.assert_array_equal(swapped["images"][flipped][..., 6:], plain["images"][flipped][..., :6])
    np.testing.assert_array_equal(swapped["images"][~flipped], plain["images"][~flipped])


def test_photometric_jitter_is_deterministic_per_seed_and_step(data):
    graph, table = data
    cache = ImageCache(graph, W, H, 2**24)
    idx = np.arange(8)
    plain = load_batch(cache, table, idx)
    aug = AugmentConfig(photometric=True)
    a = load_batch(cache, table, idx, augment=aug, seed=2, step=5)
    b = load_batch(ImageCache(graph, W, H, 2**24), table, idx, augment=aug, seed=2, step=5)
    c = load_batch(cache, table, idx, augment=aug, seed=2, step=6)
    np.testing.assert_array_equal(a["images"], b["images"])
    assert not np.array_equal(a["images"], c["images"])
    assert not np.array_equal(a["images"], plain["images"])
    np.testing.assert_array_equal(a["labels"], plain["labels"])
    # per image: the four slots of one sample get different jitter
    diff = (a["images"].astype(np.int16) - plain["images"]).reshape(8, -1, 4, 3).mean(axis=1)
    assert len(np.unique(np.round(diff[0], 3))) > 1
    # the cache still holds the undistorted images
    np.testing.assert_array_equal(load_batch(cache, table, idx)["images"], plain["images"])
    # zero strength is the identity, so the jitter is nothing but the configured distortion
    none = AugmentConfig(photometric=True, brightness=0.0, contrast=0.0, color=0.0)
    np.testing.assert_array_equal(
        load_batch(cache, table, idx, augment=none, seed=2, step=5)["images"], plain["images"]
    )
    # turning photometric on does not change which samples swap
    s1 = load_batch(cache, table, idx, augment=AugmentConfig(swap=True), seed=2, step=5)
    s2 = load_batch(cache, table, idx, augment=AugmentConfig(swap=True, photometric=True), seed=2, step=5)
    np.testing.assert_array_equal(s1["labels"], s2["labels"])


def test_mirror_flips_and_exchanges_each_pair_and_negates_y_and_theta(data):
    graph, table = data
    cache, idx, plain, mir = plain_and_augmented(data, mirror=True)
    m = mir["labels"][:, 1] != plain["labels"][:, 1]
    assert 0 < m.sum() < len(idx) and np.all(plain["labels"][:, 1] != 0)
    np.testing.assert_array_equal(mir["labels"][m], plain["labels"][m] * np.float32([1, -1, -1]))
    np.testing.assert_array_equal(mir["labels"][~m], plain["labels"][~m])
    # slot by slot: new source left = old source right flipped left-right, and so on
    for new_slot, old_slot in enumerate((1, 0, 3, 2)):
        np.testing.assert_array_equal(
            mir["images"][m][..., 3 * new_slot : 3 * new_slot + 3],
            plain["images"][m][:, :, ::-1, 3 * old_slot : 3 * old_slot + 3],
        )
    np.testing.assert_array_equal(mir["images"][~m], plain["images"][~m])
    # with the swap: the mirror of the inverse (they commute), and turning the mirror on changes no swap
    both = load_batch(cache, table, idx, augment=AugmentConfig(swap=True, mirror=True), seed=1, step=4)
    swap = load_batch(cache, table, idx, augment=AugmentConfig(swap=True), seed=1, step=4)
    np.testing.assert_array_equal(both["labels"][m], swap["labels"][m] * np.float32([1, -1, -1]))
    np.testing.assert_array_equal(both["labels"][~m], swap["labels"][~m])
    # nor any photometric draw
    jit = load_batch(cache, table, idx, augment=AugmentConfig(photometric=True), seed=1, step=4)
    jit_mir = load_batch(cache, table, idx, augment=AugmentConfig(photometric=True, mirror=True), seed=1, step=4)
    np.testing.assert_array_equal(jit_mir["images"][~m], jit["images"][~m])
    with Pipeline(graph, make_cfg(mirror=True)) as pipe:  # the mirror alone turns augmentation on
        got = pipe.train_batch(table, 3)
    step3 = train_indices(len(table), 8, 3, 3)  # make_cfg's seed 3
    want = load_batch(cache, table, step3, augment=AugmentConfig(mirror=True), seed=3, step=3)
    np.testing.assert_array_equal(got["labels"], want["labels"])
    assert not np.array_equal(got["labels"], table_labels(table[step3]))  # some of the batch is mirrored


def test_mirror_is_the_mirrored_world_for_the_synthetic_rig():
    """What the pipeline's comment claims, from the rig's numbers (the image op and the label are tested above):
    a point reflected in the vehicle's x-z plane lands, in the other camera, where the flipped image puts it."""
    from deepmel_jax.data.synth.render import make_rig

    rig = make_rig(W, H)
    rng = np.random.default_rng(0)
    p = np.stack([rng.uniform(2, 20, 2000), rng.uniform(-5, 5, 2000), rng.uniform(0, 3, 2000), np.ones(2000)], 1)
    reflect = np.diag([1.0, -1.0, 1.0, 1.0])

    def project(side, pts):
        pc = pts @ rig.T_cam_v(side).T
        return rig.f * pc[:, 0] / pc[:, 2] + rig.cu, rig.f * pc[:, 1] / pc[:, 2] + rig.cv

    for side, other in (("left", "right"), ("right", "left")):
        u, v = project(side, p)
        u_m, v_m = project(other, p @ reflect.T)
        seen = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        assert seen.sum() > 500
        shift = (W - 1 - u[seen]) - u_m[seen]  # where the flip puts it minus where the mirrored world is seen
        # one constant pixel from cu = W/2 (the flip axis is (W-1)/2), a tenth or two from the rig's 0.046 deg yaw
        assert 2 * rig.cu - (W - 1) == 1.0
        assert np.all(np.abs(np.abs(shift) - 1.0) < 0.3) and np.ptp(shift) < 0.15
        assert np.abs(v[seen] - v_m[seen]).max() < 0.15
    # and the label: the relative pose of two reflected vehicle poses is (x, -y, -theta)
    a, b = rng.uniform(-3, 3, (2, 50, 3))
    T = geometry.invert(reflect @ geometry.xytheta_to_se3(b) @ reflect) @ (
        reflect @ geometry.xytheta_to_se3(a) @ reflect
    )
    want = geometry.se3_to_xytheta(geometry.invert(geometry.xytheta_to_se3(b)) @ geometry.xytheta_to_se3(a))
    np.testing.assert_allclose(geometry.se3_to_xytheta(T), want * [1, -1, -1], atol=1e-9)


# ----------------------------------------------------------------------------------------------- bad images


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty", "missing"])
def test_unreadable_png_is_a_dataset_error_naming_file_and_vertex(data, damage):
    graph, table = data
    v = (int(table["tgt_run"][0]), int(table["tgt_pose"][0]))
    path = graph.image_path(v, "right")
    raw = path.read_bytes()
    if damage == "garbage":
        path.write_bytes(b"not a png at all" * 10)
    elif damage == "truncated":
        path.write_bytes(raw[: len(raw) // 3])
    elif damage == "empty":
        path.write_bytes(b"")
    else:
        path.unlink()
    cache = ImageCache(graph, W, H, 2**24)
    with pytest.raises(DatasetError) as e:
        load_batch(cache, table, [0])
    msg = str(e.value)
    assert str(path) in msg and f"vertex ({v[0]}, {v[1]})" in msg and "\n" not in msg
    with Pipeline(graph, make_cfg()) as pipe:  # raised in a worker thread, re-raised to the consumer
        with pytest.raises(DatasetError, match="vertex"):
            list(pipe.eval_batches(table[:1]))
