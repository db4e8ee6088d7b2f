"""The batch pipeline: (label table, seed, step) -> fixed-shape uint8 [B,H,W,12] images, float32 labels, bool mask.

A batch is a pure function of its inputs (the cache and the thread pools only make it faster). This module
decodes and stacks images; it must not sample pairs (sampling.py), touch JAX, or keep state a batch depends on.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import itertools
import threading
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from typing import Callable, Iterator

import cv2
import numpy as np

from .. import geometry
from ..errors import ConfigError, DatasetError
from . import sampling

SIDES = ("left", "right")
_MIX_12 = [i for c in range(12) for i in (c, c)]  # cv2.mixChannels pairs: input channel c -> output channel c


# ----------------------------------------------------------------------------------------------- indices


def steps_per_epoch(n: int, batch_size: int) -> int:
    """Full training batches in one pass over n pairs (the remainder is dropped)."""
    if batch_size < 1:
        raise ConfigError(f"batch size must be >= 1, got {batch_size}")
    return int(n) // int(batch_size)


@functools.lru_cache(maxsize=4)
def _epoch_permutation(n: int, seed: int, epoch: int) -> np.ndarray:
    # cached because every step of an epoch slices the same permutation; read-only so no caller can corrupt it
    perm = np.random.default_rng([seed, epoch]).permutation(n)
    perm.setflags(write=False)
    return perm


def train_indices(n: int, batch_size: int, seed: int, step: int) -> np.ndarray:
    """Table rows of training batch `step`: int64 [batch_size], a fresh permutation of range(n) every epoch."""
    spe = steps_per_epoch(n, batch_size)
    if spe == 0:
        raise ConfigError(
            f"the training table has {n} pairs, fewer than one batch of {batch_size}; "
            f"lower train.batch_size or sample more pairs"
        )
    if seed < 0:
        raise ConfigError(f"train.seed must be >= 0, got {seed}")
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    epoch, i = divmod(int(step), spe)
    perm = _epoch_permutation(int(n), int(seed), epoch)
    return perm[i * batch_size : (i + 1) * batch_size].astype(np.int64)


def num_eval_batches(n: int, batch_size: int) -> int:
    """Batches that cover n rows once, the last one padded."""
    if batch_size < 1:
        raise ConfigError(f"batch size must be >= 1, got {batch_size}")
    return -(-int(n) // int(batch_size))


def eval_indices(n: int, batch_size: int, batch_idx: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows int64 [batch_size], mask bool [batch_size]) of evaluation batch `batch_idx`, in table order.

    The last batch is padded with row 0 and mask False, so every batch has one static shape.
    """
    nb = num_eval_batches(n, batch_size)
    if not 0 <= batch_idx < nb:
        raise IndexError(f"evaluation batch {batch_idx} out of range: {n} rows make {nb} batches of {batch_size}")
    idx = np.arange(batch_idx * batch_size, (batch_idx + 1) * batch_size, dtype=np.int64)
    mask = idx < n
    idx[~mask] = 0
    return idx, mask


# ----------------------------------------------------------------------------------------------- images


def eval_subset(table: np.ndarray, max_samples: int) -> np.ndarray:
    """`max_samples` evenly spaced rows of `table`, in table order (all of it when max_samples is 0 or larger)."""
    if 0 < max_samples < len(table):
        return table[np.linspace(0, len(table) - 1, max_samples).astype(np.int64)]
    return table


class ImageCache:
    """Decoded RGB images at the model resolution, keyed by (vertex, side); LRU bounded by `budget_bytes`.

    Thread-safe: decoding happens outside the lock so several threads decode at once (cv2 releases the GIL).
    Returned arrays are read-only and shared, so callers copy before modifying.
    """

    def __init__(self, graph, width: int, height: int, budget_bytes: int):
        if width < 1 or height < 1:
            raise ConfigError(f"image size must be positive, got {width}x{height} (data.image_width/height)")
        self.graph = graph
        self.width = int(width)
        self.height = int(height)
        self.budget_bytes = max(0, int(budget_bytes))
        self._items: collections.OrderedDict[tuple[int, int, str], np.ndarray] = collections.OrderedDict()
        self._lock = threading.Lock()
        self.nbytes = 0
        self.hits = 0
        self.misses = 0
        self.evictions = 0

    @classmethod
    def shared(cls, caches: dict, graph, cfg) -> "ImageCache":
        """The one cache in `caches` (image size -> ImageCache) for cfg's image size, made at cfg's budget when
        missing: the consumers of one command (both networks' pipelines, the refinement) then decode each image
        once between them."""
        size = (cfg.data.image_width, cfg.data.image_height)
        if size not in caches:
            caches[size] = cls(graph, *size, cfg.pipeline.cache_mb * 2**20)
        return caches[size]

    def check_size(self, width: int, height: int, user: str) -> "ImageCache":
        """self, or ValueError where `user` (a consumer of width x height images) was handed it at another size."""
        if (self.width, self.height) != (width, height):
            raise ValueError(f"{user}: a {self.width}x{self.height} image cache for a {width}x{height} config")
        return self

    def __len__(self) -> int:
        return len(self._items)

    def get(self, v, side: str) -> np.ndarray:
        """uint8 [H,W,3] RGB of vertex v = (run, pose), side 'left' or 'right'; DatasetError if unreadable."""
        if side not in SIDES:
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        key = (int(v[0]), int(v[1]), side)
        with self._lock:
            img = self._items.get(key)
            if img is not None:
                self._items.move_to_end(key)
                self.hits += 1
                return img
            self.misses += 1
        img = self._decode(key)
        return self._put(key, img)

    def _decode(self, key: tuple[int, int, str]) -> np.ndarray:
        run, pose, side = key
        path = self.graph.image_path((run, pose), side)
        where = f"vertex ({run}, {pose}) {side} image"
        try:
            data = np.fromfile(path, dtype=np.uint8)
        except FileNotFoundError:
            raise DatasetError(f"{path}: missing ({where}); restore the file or regenerate the dataset") from None
        except OSError as e:
            raise DatasetError(f"{path}: cannot read ({where}): {e.__class__.__name__}: {e}") from None
        try:
            img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
        except cv2.error:
            img = None
        if img is None:
            raise DatasetError(
                f"{path}: not a readable PNG ({where}, {data.size} bytes); the file is corrupt "
                f"or truncated: restore it or regenerate the dataset"
            )
        if img.shape[0] != self.height or img.shape[1] != self.width:
            # INTER_AREA: the antialiased choice for downsizing camera images (the paper's input is 512x384)
            img = cv2.resize(img, (self.width, self.height), interpolation=cv2.INTER_AREA)
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        img.setflags(write=False)
        return img

    def _put(self, key, img: np.ndarray) -> np.ndarray:
        nb = img.nbytes
        if nb > self.budget_bytes:
            return img
        with self._lock:
            have = self._items.get(key)
            if have is not None:  # another thread decoded the same image meanwhile; keep one copy
                self._items.move_to_end(key)
                return have
            while self._items and self.nbytes + nb > self.budget_bytes:
                _, old = self._items.popitem(last=False)
                self.nbytes -= old.nbytes
                self.evictions += 1
            self._items[key] = img
            self.nbytes += nb
        return img

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self.nbytes = 0


# ----------------------------------------------------------------------------------------------- batches


@dataclasses.dataclass(frozen=True)
class BadImage:
    """An image that could not be read: its vertex (run, pose), side, file and the DatasetError's message."""

    vertex: tuple[int, int]
    side: str
    path: str
    error: str

    def to_json(self) -> dict:
        return {"vertex": list(self.vertex), "side": self.side, "path": self.path, "error": self.error}


def _check_table(table: np.ndarray) -> None:
    names = getattr(getattr(table, "dtype", None), "names", None) or ()
    missing = [f for f in sampling.PAIR_DTYPE.names if f not in names]
    if missing:
        raise ValueError(f"label table lacks fields {missing}; build it with deepmel_jax.data.sampling (PAIR_DTYPE)")


def _photometric_luts(u: np.ndarray, augment) -> np.ndarray:
    """uint8 [B, 4, 1, 256, 3] look-up tables, one per image slot, from uniforms u in [-1, 1) of shape [B, 4, 5]:
    colour gain per channel, then contrast about mid-grey, then brightness. A LUT keeps the jitter exact in
    uint8 and costs one cv2.LUT pass per image."""
    u = u.astype(np.float32)
    brightness = 255.0 * augment.brightness * u[..., 0]
    contrast = 1.0 + augment.contrast * u[..., 1]
    gain = 1.0 + augment.color * u[..., 2:5]
    v = np.arange(256, dtype=np.float32)[:, None]
    out = v * gain[..., None, :]  # [B, 4, 256, 3]
    out -= 127.5
    out *= contrast[..., None, None]
    out += (127.5 + brightness)[..., None, None]
    np.rint(out, out=out)
    np.clip(out, 0, 255, out=out)
    return out.astype(np.uint8)[:, :, None]


def _enabled(augment) -> bool:
    return augment is not None and (augment.swap or augment.photometric or augment.mirror)


def _draw_augmentations(augment, seed: int, step: int, batch: int, first: int = 0):
    """Per sample: swap flag, mirror flag and photometric LUTs, from an RNG seeded by (seed, step, sample position
    in the global batch: first + b). All 22 uniforms are drawn whatever is enabled, so turning one augmentation on
    never changes the others (the mirror's is the 22nd: the first 21 are what they were before it existed), and a
    process loading only some rows of a batch draws what one process loading all would."""
    swap = np.zeros(batch, dtype=bool)
    mirror = np.zeros(batch, dtype=bool)
    if not _enabled(augment):
        return swap, mirror, None
    u = np.stack([np.random.default_rng([int(seed), int(step), first + b]).random(22) for b in range(batch)])
    if augment.swap:
        swap = u[:, 0] < 0.5
    if augment.mirror:
        mirror = u[:, 21] < 0.5
    luts = _photometric_luts(2.0 * u[:, 1:21].reshape(batch, 4, 5) - 1.0, augment) if augment.photometric else None
    return swap, mirror, luts


# The horizontal mirror: the world reflected in the vehicle's x-z plane, seen by the same rig, is the four images
# flipped left-right with left and right exchanged, and T_tgt_src = (x, y, theta) becomes (x, -y, -theta). That
# holds when the rig is symmetric about that plane with a central principal point. The synthetic rig
# (synth/render.py make_rig, T_S_V): cameras at y = +-0.120 m (to 1e-6 m), x 0.159 m (to 0.2 mm), 1.528 m up,
# yawed 0.046 deg; principal point cu = W/2 with pixel centres at integer u, half a pixel right of the flip axis
# (W-1)/2. So a mirrored sample is the mirrored world seen through a rig whose image is shifted by 1.1-1.2 px
# (1 px from cu, the rest from the yaw; rows agree to 0.1 px; tests/test_pipeline.py checks it): the same shift in
# source and target, a slightly different camera, not a wrong label. On real data, check the calibration first.


def load_batch(
    cache: ImageCache,
    table: np.ndarray,
    idx,
    mask=None,
    augment=None,
    seed: int = 0,
    step: int = 0,
    executor: Executor | None = None,
    first: int = 0,
    bad_images: list | None = None,
) -> dict[str, np.ndarray]:
    """{"images": uint8 [B,H,W,12], "labels": float32 [B,3], "mask": bool [B]} for table rows `idx`.

    Channels are [source left, source right, target left, target right], RGB each. `augment` (an
    AugmentConfig, or None) may swap source and target (label -> its SE(2) inverse), mirror both pairs (label y and
    theta negated) and jitter each image; all are decided by (seed, step, position in the batch), where idx[0] sits
    at position `first` (a process loading rows 8..15 of a batch passes first=8). `executor` spreads the decoding
    over threads. An unreadable image raises DatasetError naming the vertex and file; when `bad_images` is a list,
    its sample is masked out instead (images zero, mask False: the batch keeps its shape and depends only on the
    files) and a BadImage is appended to the list, in batch order.
    """
    _check_table(table)
    idx = np.asarray(idx, dtype=np.int64).reshape(-1)
    B = len(idx)
    rows = table[idx]
    mask = np.ones(B, dtype=bool) if mask is None else np.array(mask, dtype=bool).reshape(-1)
    if mask.shape != (B,):
        raise ValueError(f"mask has {mask.size} entries for {B} rows")
    swap, mirror, luts = _draw_augmentations(augment, seed, step, B, first)
    # float64 until the end so the swapped label is the exact inverse (sampling.labels rounds to float32 first)
    labels = np.stack([rows["x_m"], rows["y_m"], rows["theta_rad"]], axis=-1).astype(np.float64)
    if swap.any():
        # planar labels: the SE(2) inverse is exactly the label of T_src_tgt
        labels[swap] = geometry.se2_invert(labels[swap])
    labels[mirror, 1:] *= -1.0  # reflected in the x-z plane (commutes with the swap's inverse)
    src, tgt = (v.tolist() for v in sampling.vertices(rows))
    images = np.empty((B, cache.height, cache.width, 12), dtype=np.uint8)

    failed: dict[int, BadImage] = {}

    def fill(b: int) -> None:
        one, two = (tgt[b], src[b]) if swap[b] else (src[b], tgt[b])
        four = []
        for v, side in ((one, "left"), (one, "right"), (two, "left"), (two, "right")):
            try:
                four.append(cache.get(v, side))
            except DatasetError as e:
                if bad_images is None:
                    raise
                failed[b] = BadImage((int(v[0]), int(v[1])), side, str(cache.graph.image_path(v, side)), str(e))
                images[b] = 0
                return
        if mirror[b]:
            four = [cv2.flip(four[k], 1) for k in (1, 0, 3, 2)]
        if luts is not None:
            four = [cv2.LUT(img, luts[b, k]) for k, img in enumerate(four)]
        # one pass writing all 12 channels in place: measured faster than four strided numpy slice copies
        cv2.mixChannels(four, [images[b]], _MIX_12)

    if executor is None:
        for b in range(B):
            fill(b)
    else:
        for f in [executor.submit(fill, b) for b in range(B)]:
            f.result()
    for b in sorted(failed):
        if mask[b]:  # a padding row (already masked) is no sample lost
            mask[b] = False
            bad_images.append(failed[b])
    return {"images": images, "labels": labels.astype(np.float32), "mask": mask}


# ----------------------------------------------------------------------------------------------- pipeline


class Pipeline:
    """Batches for training and evaluation from one dataset: an ImageCache plus decode and prefetch threads.

    Sizes come from the full Config: data.image_width/height, train.batch_size and train.seed (training),
    eval.batch_size (evaluation), pipeline.cache_mb/workers/prefetch, augment (training only).

    An unreadable image stops the consumer with a DatasetError naming the vertex and file (raised in the
    prefetch thread, re-raised by the iterator). With data.skip_bad_images its sample is masked out instead;
    `bad_images` then lists each bad image once (BadImage, in the order the consumer met them) and
    `skipped_samples` counts the samples dropped, both updated as batches are handed out, not as prefetched.
    `local_rows(batch_size) -> slice` names the rows of each global batch this process loads (several processes
    each decode only their own share); the batches hold those rows only. None: every row. `cache`: an ImageCache at
    cfg's image size shared with other consumers (ImageCache.shared), instead of one of its own.
    """

    def __init__(self, graph, cfg, local_rows: Callable[[int], slice] | None = None, cache: ImageCache | None = None):
        p = cfg.pipeline
        if p.workers < 1:
            raise ConfigError(f"pipeline.workers must be >= 1, got {p.workers}")
        if p.prefetch < 0:
            raise ConfigError(f"pipeline.prefetch must be >= 0, got {p.prefetch}")
        if p.cache_mb < 0:
            raise ConfigError(f"pipeline.cache_mb must be >= 0, got {p.cache_mb}")
        self.graph = graph
        self.cfg = cfg
        self.batch_size = cfg.train.batch_size
        self.eval_batch_size = cfg.eval.batch_size
        self.seed = cfg.train.seed
        self.augment = cfg.augment if _enabled(cfg.augment) else None
        self.prefetch = p.prefetch
        self.skip_bad_images = bool(cfg.data.skip_bad_images)
        self.bad_images: list[BadImage] = []
        self.skipped_samples = 0
        self._bad_seen: set[tuple[tuple[int, int], str]] = set()
        self.local_rows = local_rows or (lambda batch_size: slice(0, batch_size))
        w, h = cfg.data.image_width, cfg.data.image_height
        self.cache = (
            cache.check_size(w, h, "Pipeline") if cache is not None else ImageCache(graph, w, h, p.cache_mb * 2**20)
        )
        self._decode_pool = ThreadPoolExecutor(p.workers, thread_name_prefix="deepmel-decode")
        # one assembler thread: batches come out in order, each using every decode thread
        self._batch_pool = ThreadPoolExecutor(1, thread_name_prefix="deepmel-batch")

    def train_batch(self, table: np.ndarray, step: int) -> dict[str, np.ndarray]:
        """This process's rows of training batch `step` (augmented per cfg.augment): the same arrays whenever and
        by however many processes it is asked for."""
        batch, bad = self._train_batch(table, step)
        self._count_bad(bad)
        return batch

    def _train_batch(self, table: np.ndarray, step: int) -> tuple[dict[str, np.ndarray], list[BadImage] | None]:
        rows = self.local_rows(self.batch_size)
        idx = train_indices(len(table), self.batch_size, self.seed, step)[rows]
        bad = [] if self.skip_bad_images else None
        return load_batch(
            self.cache,
            table,
            idx,
            augment=self.augment,
            seed=self.seed,
            step=step,
            executor=self._decode_pool,
            first=rows.start,
            bad_images=bad,
        ), bad

    def _count_bad(self, bad: list[BadImage] | None) -> None:
        for b in bad or ():
            self.skipped_samples += 1
            if (b.vertex, b.side) not in self._bad_seen:
                self._bad_seen.add((b.vertex, b.side))
                self.bad_images.append(b)

    def train_batches(self, table: np.ndarray, start_step: int, num_steps: int | None) -> Iterator[tuple[int, dict]]:
        """(step, batch) for steps start_step .. start_step + num_steps - 1 (forever if None), prefetched."""
        _check_table(table)
        train_indices(len(table), self.batch_size, self.seed, start_step)  # fail now, not in a worker
        end = None if num_steps is None else start_step + num_steps
        steps = iter(range(start_step, end)) if end is not None else itertools.count(start_step)
        return self._prefetched(((s, (self._train_batch, table, s)) for s in steps))

    def eval_batches(
        self, table: np.ndarray, max_samples: int = 0, batch_size: int | None = None
    ) -> Iterator[dict[str, np.ndarray]]:
        """Padded, masked, unaugmented batches covering the table once, in order, prefetched; each also holds
        "index", int64 [B]: the table row of each of its rows (padding: row 0), as this process loads only its own.

        max_samples > 0 keeps an evenly spaced subset of that many rows (still in table order).
        """
        _check_table(table)
        bs = self.eval_batch_size if batch_size is None else batch_size
        table = eval_subset(table, max_samples)
        n = len(table)

        rows = self.local_rows(bs)

        def job(i):
            idx, mask = eval_indices(n, bs, i)
            bad = [] if self.skip_bad_images else None
            batch = load_batch(self.cache, table, idx[rows], mask[rows], executor=self._decode_pool, bad_images=bad)
            return {**batch, "index": idx[rows]}, bad

        jobs = ((i, (job, i)) for i in range(num_eval_batches(n, bs)))
        return (batch for _, batch in self._prefetched(jobs))

    def _prefetched(self, jobs: Iterator[tuple[int, tuple[Callable, ...]]]) -> Iterator[tuple[int, dict]]:
        """Run jobs (each returning (batch, bad images)) ahead on the batch thread; yield (key, batch) in order."""
        pending: collections.deque[tuple[int, Future]] = collections.deque()
        try:
            while True:
                while len(pending) < self.prefetch + 1:
                    job = next(jobs, None)
                    if job is None:
                        break
                    key, (fn, *args) = job
                    pending.append((key, self._batch_pool.submit(fn, *args)))
                if not pending:
                    return
                key, fut = pending.popleft()
                batch, bad = fut.result()
                self._count_bad(bad)
                yield key, batch
        finally:
            for _, fut in pending:
                fut.cancel()

    def close(self) -> None:
        self._batch_pool.shutdown(wait=True, cancel_futures=True)
        self._decode_pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> "Pipeline":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
