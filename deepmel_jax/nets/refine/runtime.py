"""The refinement at run time: `RefineFn`, a Refiner's jitted refinement of a batch or of a whole pair table (one
feature pass per keyframe, the passes and solves in flight on threads), and the [refine] section's settings.
What it runs on is inputs.RefineData's; no training and no files written here.
"""

from __future__ import annotations

import collections
import math
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

from ...data import depth, sampling
from .inputs import RefineData
from .model import ANSWER_POINTS, Refiner, RefineSettings, select

MAP_BUDGET_MB = 2048  # RefineFn.table keeps at most this much of live keyframes' feature maps between passes
# RefineFn.table's feature passes and solves in flight at once: XLA runs much of each on one core, and JAX releases
# the GIL while a call runs, so two overlap
THREADS = 2
# the solve's XLA options: LLVM's optimization level 1 compiles it faster than the default, to the same answers
SOLVE_COMPILER_OPTIONS: dict = {"xla_backend_optimization_level": 1}


def settings_from(rc) -> RefineSettings:
    """RefineSettings of a config's [refine] section."""
    return RefineSettings(
        features=rc.features,
        widths=tuple(rc.widths),
        out_features=tuple(rc.out_features),
        iterations=tuple(rc.iterations),
        gradient_sigmas=tuple(rc.gradient_sigmas),
        start_heading_deg=tuple(float(d) for d in rc.start_heading_deg),
        carry_starts=int(rc.carry_starts),
    )


class RefineFn:
    """A Refiner's jitted refinement. `fn(params, batch)` refines a batch dict (RefineData.batch's);
    `fn.table(params, data, table, init, batch_size)` refines a whole table with one feature pass per keyframe,
    whether it is live, taught or both (a live keyframe's maps are kept up to MAP_BUDGET_MB, a taught keyframe's
    features at its points always), instead of one per pair; `fn.tables` refines several tables that way at once
    (evaluate's VO and localization tables share their keyframes), `threads` calls in flight at once (the same
    answers as one). All give
    xi, covariance, cost, num_valid, failed, start (the index into settings.start_heading_deg of the start
    kept; 0 with a single start) and agree (how many of the starts carried through every level, the kept one
    included, ended at its pose: settings.carry_starts).
    multi_start=False: the first stage's pose only (training's validation)."""

    def __init__(self, refiner: Refiner, multi_start: bool = True):
        self.refiner = refiner
        offsets = refiner.settings.start_offsets if multi_start else None

        def finish(r):
            if offsets is None:
                start = jnp.zeros(r.cost.shape, jnp.int32)
                agree = (~r.failed).astype(jnp.int32)
            else:
                every, carried = r
                r, k = select(every, ANSWER_POINTS)
                start = jnp.take_along_axis(carried, k[:, None], 1)[:, 0]
                agree = jnp.sum(~every.failed & same_pose(every.xi, r.xi[:, None]), -1).astype(jnp.int32)
            return {
                "xi": r.xi,
                "covariance": r.covariance,
                "cost": r.cost,
                "num_valid": r.num_valid,
                "failed": r.failed,
                "start": start.astype(jnp.int32),
                "agree": agree,
            }

        def solve(params, live, idx, taught, points, valid, init):
            live = [(jnp.take(f, idx, 0), jnp.take(c, idx, 0)) for f, c in live]
            return finish(refiner.solve(params, live, taught, points, valid, init, offsets))

        chunked = lambda params, images: _in_chunks(refiner.live_levels, params, images)  # noqa: E731
        self.batch = jax.jit(lambda params, batch: finish(refiner.apply(params, batch, offsets, chunked)))
        self._live = jax.jit(chunked)
        self._keyframes = jax.jit(lambda params, images, uv: _in_chunks(refiner.keyframe_levels, params, images, uv))
        self._solve = jax.jit(solve)
        self.encoded = 0  # keyframes passed through the features by `table` (each once where the maps fit)
        # table's two programs, compiled on a thread of their own while the stereo points and the feature pass run
        self._compiler = ThreadPoolExecutor(1)
        self._compiled: dict = {}
        self._prefetching: dict = {}  # id(RefineData) -> prepare's points, computing

    def prepare(self, params, data: "RefineData", table: np.ndarray, batch_size: int) -> None:
        """Start what `table` will need, and return: its two programs compiling and every taught keyframe's points
        computing, on threads of their own, so they overlap the caller's work (evaluate: the first stage's)."""
        src, tgt = (np.asarray(v) for v in sampling.vertices(table))
        taught = list(dict.fromkeys(map(tuple, tgt.tolist())))
        self._start(params, data, tuple(src[0].tolist()), taught[0], batch_size)
        self._prefetching[id(data)] = self._compiler.submit(data.points.prefetch, taught)

    def _start(self, params, data: "RefineData", live, taught, batch_size: int):
        """(feature pass, solve) futures (_programs) for data's image size and points, and the taught points of
        `taught` (computed here)."""
        first = data.points.get(taught)
        image = data.images.get(live, "left")
        images = jax.ShapeDtypeStruct((batch_size, *image.shape), image.dtype)
        return (*self._programs(params, images, first), first)

    def _programs(self, params, images: jax.ShapeDtypeStruct, first: "depth.KeyframePoints"):
        """(feature pass, solve) compiled for batches of `images` and points like `first`, as futures: started
        once per shape and run on the compiler's thread, so their tracing and compiling overlap other work."""
        B = images.shape[0]
        key = (images.shape, first.uv.shape, first.uv.dtype, first.xyz_v.dtype, first.valid.dtype)
        if key not in self._compiled:
            uv = jax.ShapeDtypeStruct((B, *first.uv.shape), first.uv.dtype)

            def solve():
                live, taught = jax.eval_shape(self._keyframes, params, images, uv)
                return self._solve.lower(
                    params,
                    live,
                    jax.ShapeDtypeStruct((B,), np.int32),
                    taught,
                    jax.ShapeDtypeStruct((B, *first.xyz_v.shape), first.xyz_v.dtype),
                    jax.ShapeDtypeStruct((B, *first.valid.shape), first.valid.dtype),
                    jax.ShapeDtypeStruct((B, 3), np.float32),
                ).compile(SOLVE_COMPILER_OPTIONS or None)

            self._compiled[key] = (
                self._compiler.submit(lambda: self._keyframes.lower(params, images, uv).compile()),
                self._compiler.submit(solve),
            )
        return self._compiled[key]

    def __call__(self, params, batch: dict) -> dict:
        return self.batch(params, batch)

    def table(
        self,
        params,
        data: "RefineData",
        table: np.ndarray,
        init: np.ndarray,
        batch_size: int,
        map_budget_mb: int = MAP_BUDGET_MB,
        threads: int = THREADS,
    ) -> dict:
        n = len(table)
        src, tgt = (np.asarray(v) for v in sampling.vertices(table))
        order = np.lexsort((src[:, 1], src[:, 0]))  # rows by live keyframe
        live_keys = list(dict.fromkeys(map(tuple, src[order].tolist())))
        taught_set = set(map(tuple, tgt.tolist()))
        # one feature pass per keyframe, live and taught roles both, in chunks of batch_size: the live keyframes
        # first, so chunk g holds the live keyframes of solve group g. A taught keyframe keeps its features at its
        # points (small); a chunk keeps its maps, as the pass returned them, while they fit map_budget_mb (the
        # others are encoded again, once, when their rows are solved)
        taught: dict[tuple[int, int], list] = {}
        chunk_maps: dict[int, list] = {}
        budget = map_budget_mb << 20
        keys = list(dict.fromkeys(live_keys + [tuple(v) for v in tgt.tolist()]))
        keyframes, solve, first = self._start(params, data, keys[0], next(iter(taught_set)), batch_size)
        prepared = self._prefetching.pop(id(data), None)
        if prepared is not None:
            prepared.result()  # prepare's points
        data.points.prefetch(taught_set)
        no_points = np.zeros_like(first.uv)

        def encode(images, uv):
            lv, tv = keyframes.result()(params, images, uv)
            return lv, jax.device_get(tv)

        def chunks():
            for i in range(0, len(keys), batch_size):
                part = _padded(keys[i : i + batch_size], batch_size)
                images = np.stack([data.images.get(v, "left") for v in part])
                uv = np.stack([data.points.get(v).uv if v in taught_set else no_points for v in part])
                yield (images, uv)

        with ThreadPoolExecutor(max(1, threads)) as pool:
            for g, (lv, tv) in enumerate(_in_order(pool, encode, chunks(), 2 * threads)):
                i = g * batch_size
                real = keys[i : i + batch_size]
                self.encoded += len(real)
                for j, v in enumerate(real):
                    if v in taught_set:
                        taught[v] = [(f[j], c[j]) for f, c in tv]
                size = sum(f.nbytes + c.nbytes for f, c in lv)
                if i < len(live_keys) and size <= budget:
                    chunk_maps[g], budget = lv, budget - size
            # rows by live keyframe, solved in batches of batch_size rows over one group's live keyframes
            row_key = [tuple(v) for v in src.tolist()]
            rows_of: list[np.ndarray] = []

            def batches():
                pos = 0
                for g, i in enumerate(range(0, len(live_keys), batch_size)):
                    group = live_keys[i : i + batch_size]
                    live = chunk_maps.pop(g, None)
                    if live is None:
                        images = np.stack([data.images.get(v, "left") for v in _padded(group, batch_size)])
                        live = self._live(params, images)
                        self.encoded += len(group)
                    slot = {v: j for j, v in enumerate(group)}
                    rows = []
                    while pos < n and row_key[order[pos]] in slot:
                        rows.append(order[pos])
                        pos += 1
                    for i in range(0, len(rows), batch_size):
                        r = np.asarray(rows[i : i + batch_size])
                        rows_of.append(r)
                        r = np.concatenate([r, np.repeat(r[:1], batch_size - len(r))])
                        t = [tuple(v) for v in tgt[r].tolist()]
                        pts = [data.points.get(v) for v in t]
                        lv = [
                            (np.stack([taught[v][lvl][0] for v in t]), np.stack([taught[v][lvl][1] for v in t]))
                            for lvl in range(len(taught[t[0]]))
                        ]
                        yield (
                            live,
                            np.asarray([slot[row_key[j]] for j in r], np.int32),
                            lv,
                            np.stack([p.xyz_v for p in pts]),
                            np.stack([p.valid for p in pts]),
                            np.asarray(init[r], np.float32),
                        )

            out: dict[str, np.ndarray] = {}
            run = lambda *a: jax.device_get(solve.result()(params, *a))  # noqa: E731
            for b, res in enumerate(_in_order(pool, run, batches(), 2 * threads)):
                rows = rows_of[b]
                for key, v in res.items():
                    v = np.asarray(v)
                    if key not in out:
                        out[key] = np.zeros((n,) + v.shape[1:], v.dtype)
                    out[key][rows] = v[: len(rows)]
        return out

    def tables(
        self,
        params,
        data: "RefineData",
        parts,
        batch_size: int,
        map_budget_mb: int = MAP_BUDGET_MB,
        threads: int = THREADS,
    ) -> list[dict]:
        """Several (table, init) parts refined as one table (`table`): a keyframe in several parts (a VO pair's and
        a localization pair's, live in one and taught in another) is encoded once; one result per part."""
        parts = [(np.asarray(t), np.asarray(i, np.float32)) for t, i in parts]
        whole = self.table(
            params,
            data,
            np.concatenate([t for t, _ in parts]),
            np.concatenate([i for _, i in parts]),
            batch_size,
            map_budget_mb,
            threads,
        )
        cuts = np.cumsum([0] + [len(t) for t, _ in parts])
        return [{k: v[a:b] for k, v in whole.items()} for a, b in zip(cuts[:-1], cuts[1:])]


AGREE_M, AGREE_RAD = 0.02, math.radians(0.3)  # two starts that ended this close reached the same pose


def same_pose(a: jax.Array, b: jax.Array) -> jax.Array:
    """[...] bool: poses a and b [..., 3] within AGREE_M in x and y and AGREE_RAD in heading."""
    d = a - b
    dth = jnp.arctan2(jnp.sin(d[..., 2]), jnp.cos(d[..., 2]))
    return (jnp.abs(d[..., 0]) < AGREE_M) & (jnp.abs(d[..., 1]) < AGREE_M) & (jnp.abs(dth) < AGREE_RAD)


ENCODE_CHUNK = 4  # the feature pass runs over this many images at a time (its full-size activations stay small)


def _in_chunks(fn, params, *arrays):
    """fn(params, *arrays) over the leading axis ENCODE_CHUNK (or the largest divisor below it) at a time, in
    sequence (lax.map): the same values as one call, with the activations of a few images alive at once."""
    B = arrays[0].shape[0]
    k = max(d for d in range(1, min(ENCODE_CHUNK, B) + 1) if B % d == 0)
    if k == B:
        return fn(params, *arrays)
    out = jax.lax.map(lambda a: fn(params, *a), tuple(x.reshape(B // k, k, *x.shape[1:]) for x in arrays))
    return jax.tree_util.tree_map(lambda x: x.reshape(B, *x.shape[2:]), out)


def _in_order(pool, fn, arg_tuples, depth: int):
    """fn(*args) for each args of the iterable on pool's threads, at most `depth` submitted ahead; the results in
    order. JAX releases the GIL while a jitted call runs, so small calls XLA keeps on one core overlap."""
    pending: collections.deque = collections.deque()
    for args in arg_tuples:
        pending.append(pool.submit(fn, *args))
        if len(pending) > depth:
            yield pending.popleft().result()
    while pending:
        yield pending.popleft().result()


def _padded(items: list, size: int) -> list:
    """items with its first one repeated up to size (one compiled shape for every chunk)."""
    return items + [items[0]] * (size - len(items))


def make_refine_fn(refiner: Refiner, multi_start: bool = True) -> RefineFn:
    return RefineFn(refiner, multi_start)


def refine_table(
    refine_fn: RefineFn, params, data: RefineData, table: np.ndarray, init: np.ndarray, batch_size: int
) -> dict[str, np.ndarray]:
    """Every row of table refined from init [n, 3]: xi [n, 3], covariance [n, 3, 3], cost [n], num_valid [n],
    failed [n], start [n], and seconds (the refinement's wall time, features and batches included)."""
    t0 = time.perf_counter()
    result = refine_fn.table(params, data, table, np.asarray(init, np.float32), batch_size)
    result["seconds"] = np.float64(time.perf_counter() - t0)
    return result
