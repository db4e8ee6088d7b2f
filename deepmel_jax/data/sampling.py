"""Label tables: pure, seeded functions from (pose graph, runs, config) to numpy structured arrays of vertex pairs.

Each row holds a source vertex, a target vertex and the label (x_m, y_m, theta_rad) = se3_to_xytheta(T_tgt_src).
Nothing here reads images or files beyond the graph, and nothing keeps state between calls.
"""

from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np

from .. import geometry
from ..errors import ConfigError, DatasetError
from .posegraph import TEACH_RUN, PoseGraph

PAIR_DTYPE = np.dtype(
    [
        ("src_run", "<i4"),
        ("src_pose", "<i4"),
        ("tgt_run", "<i4"),
        ("tgt_pose", "<i4"),
        ("x_m", "<f8"),
        ("y_m", "<f8"),
        ("theta_rad", "<f8"),
    ]
)
SPLITS = ("train", "val", "test")
_MAX_ROUNDS = 200  # rejection-sampling rounds before loc_pairs gives up on a graph with too few overlaps


def labels(table: np.ndarray) -> np.ndarray:
    """float32 [N,3] (x_m, y_m, theta_rad) of a pair table."""
    return np.stack([table["x_m"], table["y_m"], table["theta_rad"]], axis=-1).astype(np.float32)


def vertices(table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(src [N,2], tgt [N,2]) int64 (run, pose) of a pair table."""
    src = np.stack([table["src_run"], table["src_pose"]], axis=-1).astype(np.int64)
    tgt = np.stack([table["tgt_run"], table["tgt_pose"]], axis=-1).astype(np.int64)
    return src, tgt


def pair_table(src: np.ndarray, tgt: np.ndarray, T_tgt_src: np.ndarray) -> np.ndarray:
    """A PAIR_DTYPE table from vertices src/tgt [N,2] and their transforms T_tgt_src [N,4,4]."""
    src = np.asarray(src, dtype=np.int64).reshape(-1, 2)
    tgt = np.asarray(tgt, dtype=np.int64).reshape(-1, 2)
    xi = geometry.se3_to_xytheta(np.asarray(T_tgt_src).reshape(-1, 4, 4))
    table = np.empty(len(src), dtype=PAIR_DTYPE)
    table["src_run"], table["src_pose"] = src[:, 0], src[:, 1]
    table["tgt_run"], table["tgt_pose"] = tgt[:, 0], tgt[:, 1]
    table["x_m"], table["y_m"], table["theta_rad"] = xi[:, 0], xi[:, 1], xi[:, 2]
    return table


def compound_pairs(graph: PoseGraph, src: np.ndarray, tgt: np.ndarray) -> np.ndarray:
    """A table for the given vertex pairs with labels compounded through the graph (vectorised)."""
    return pair_table(src, tgt, graph.relative_transforms(src, tgt))


def _run_list(graph: PoseGraph, runs: Iterable[int], what: str) -> list[int]:
    out = []
    for r in runs:
        if isinstance(r, (bool, np.bool_)) or not isinstance(r, (int, np.integer)):
            raise ConfigError(f"{what}: run ids must be integers, got {r!r}")
        graph.run(int(r))  # DatasetError naming the dataset if absent
        if int(r) not in out:
            out.append(int(r))
    return out


# ----------------------------------------------------------------------------------------------- VO


def vo_pairs(graph: PoseGraph, runs: Sequence[int]) -> np.ndarray:
    """Every temporally adjacent keyframe pair of each run, runs in the given order, keyframes in time order.

    Labels come from the run's own temporal edges when on disk (the teach run always; repeats when present),
    else they are compounded through the graph. The teach loop's closing edge (last keyframe -> keyframe 0) is
    not a pair: its images are a whole run apart in time.
    """
    parts = []
    for r in _run_list(graph, runs, "vo_pairs runs"):
        src, dst, T = graph.temporal_edges(r)
        if r == TEACH_RUN and graph.closed_loop and len(src):
            src, dst, T = src[:-1], dst[:-1], T[:-1]
        parts.append(pair_table(np.stack([np.full_like(src, r), src], 1), np.stack([np.full_like(dst, r), dst], 1), T))
    return np.concatenate(parts) if parts else np.empty(0, dtype=PAIR_DTYPE)


# ----------------------------------------------------------------------------------------------- localization


class _Pool:
    """All vertices of `runs`, grouped by the teach vertex they localized to, then by run (for O(log n) draws)."""

    def __init__(self, graph: PoseGraph, runs: list[int]):
        self.R = len(runs)
        sizes = [len(graph.poses(r)) for r in runs]
        self.run = np.repeat(np.asarray(runs, dtype=np.int64), sizes)
        self.run_idx = np.repeat(np.arange(self.R, dtype=np.int64), sizes)
        self.pose = np.concatenate([graph.poses(r) for r in runs]).astype(np.int64)
        self.teach = np.concatenate([graph.run(r).teach_pose for r in runs]).astype(np.int64)
        key = self.teach * self.R + self.run_idx
        self.order = np.argsort(key, kind="stable")
        self.skey = key[self.order]

    def draw_partner(self, run_idx: np.ndarray, j: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For each (run_idx, teach vertex j), a uniform pick (from u in [0,1)) among vertices of OTHER runs
        localized to j. Returns (pool index, valid mask); invalid where no other run has a vertex at j."""
        R = self.R
        start = np.searchsorted(self.skey, j * R, side="left")
        end = np.searchsorted(self.skey, (j + 1) * R, side="left")
        lo = np.searchsorted(self.skey, j * R + run_idx, side="left")
        hi = np.searchsorted(self.skey, j * R + run_idx, side="right")
        n_own = hi - lo
        n_other = (end - start) - n_own
        valid = n_other > 0
        k = np.minimum((u * np.maximum(n_other, 1)).astype(np.int64), np.maximum(n_other - 1, 0))
        # skip over this run's own block [lo, hi) inside the bucket [start, end)
        pos = start + k
        pos = np.where(pos >= lo, pos + n_own, pos)
        pos = np.minimum(pos, len(self.order) - 1)
        return self.order[pos], valid


def loc_pairs(
    graph: PoseGraph, runs: Sequence[int], n: int, seed: int, space_k: int = 0, space_fraction: float = 1.0
) -> np.ndarray:
    """n localization pairs sampled in time (the paper) or, with space_k > 0, in space.

    Time: pick a vertex of `runs` uniformly at random, take the teach vertex j it localized to, then pick
    uniformly a vertex of ANOTHER run of `runs` localized to j. The teach run, when in `runs`, is an experience
    whose vertex j localized to itself. Space: before the second pick, move j by a uniform offset in [-k, k]
    teach keyframes (wrapping around a closed loop; off the ends of an open chain the draw is repeated); with
    space_fraction < 1 only that fraction of the draws is moved, the others are sampled in time (1: all, the
    table space_k alone gives, to the bit). Draws with no partner are repeated, so the table has exactly n rows.
    Pure: same inputs, same table.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ConfigError(f"loc_pairs: the number of pairs must be a non-negative integer, got {n!r}")
    if isinstance(space_k, bool) or not isinstance(space_k, (int, np.integer)) or space_k < 0:
        raise ConfigError(f"sampling.space_k: expected a non-negative integer, got {space_k!r}")
    if not 0.0 <= space_fraction <= 1.0:
        raise ConfigError(f"sampling.space_fraction: expected a fraction in [0, 1], got {space_fraction!r}")
    runs = _run_list(graph, runs, "loc_pairs runs")
    if len(runs) < 2:
        raise ConfigError(
            f"loc_pairs needs at least two runs (experiences) to pair, got {runs}; check the run "
            f"splits (data.train_runs / data.val_runs) and data.include_teach_in_train"
        )
    if n == 0:
        return np.empty(0, dtype=PAIR_DTYPE)
    pool = _Pool(graph, runs)
    rng = np.random.default_rng(seed)
    n_pool = len(pool.run)
    num_teach = graph.num_teach
    src_idx, tgt_idx, have = [], [], 0
    for _ in range(_MAX_ROUNDS):
        need = n - have
        m = need + need // 4 + 64  # a little extra per round: most draws succeed on a VT&R graph
        s = rng.integers(0, n_pool, m)
        j = pool.teach[s]
        if space_k:
            offset = rng.integers(-space_k, space_k + 1, m)
            if space_fraction < 1.0:  # drawn only then: space_fraction = 1 keeps the old stream
                offset = np.where(rng.random(m) < space_fraction, offset, 0)
            j = j + offset
            if graph.closed_loop:
                j = j % num_teach
        on_chain = (j >= 0) & (j < num_teach)
        t, valid = pool.draw_partner(pool.run_idx[s], np.clip(j, 0, num_teach - 1), rng.random(m))
        ok = np.flatnonzero(valid & on_chain)[:need]
        src_idx.append(s[ok])
        tgt_idx.append(t[ok])
        have += len(ok)
        if have == n:
            break
    else:
        raise DatasetError(
            f"{graph.root}: only {have} of {n} localization pairs found after {_MAX_ROUNDS} rounds: "
            f"too few teach vertices are shared by two of the runs {runs}"
            + (f" within +-{space_k} keyframes" if space_k else "")
        )
    s = np.concatenate(src_idx)
    t = np.concatenate(tgt_idx)
    src = np.stack([pool.run[s], pool.pose[s]], axis=1)
    tgt = np.stack([pool.run[t], pool.pose[t]], axis=1)
    return compound_pairs(graph, src, tgt)


# ----------------------------------------------------------------------------------------------- test cells


def matched_poses(graph: PoseGraph, repeat_run: int, teach_run: int) -> np.ndarray:
    """For each keyframe of repeat_run in order, the keyframe of teach_run localized to the same teach vertex;
    where none is, the one localized nearest along the chain. Among several, the metrically closest
    (then the lowest pose id). For teach_run 0 that is the teach vertex itself."""
    poses_r = graph.poses(repeat_run)
    j_r = graph.localized_to(repeat_run, poses_r)
    if teach_run == TEACH_RUN:
        return j_r.astype(np.int64)
    poses_m = graph.poses(teach_run)
    j_m = graph.run(teach_run).teach_pose
    rows_all, cols_all = [], []
    chunk = max(1, 4_000_000 // max(1, len(j_m)))  # bounds the [rows, len(m)] distance matrix
    for lo in range(0, len(j_r), chunk):
        D = graph.chain_distance(j_r[lo : lo + chunk, None], j_m[None, :])
        rows, cols = np.nonzero(D == D.min(axis=1, keepdims=True))
        rows_all.append(rows + lo)
        cols_all.append(cols)
    rows = np.concatenate(rows_all)
    cols = np.concatenate(cols_all)
    a = np.stack([np.full(len(rows), repeat_run), poses_r[rows]], axis=1)
    b = np.stack([np.full(len(rows), teach_run), poses_m[cols]], axis=1)
    dist = np.linalg.norm(graph.relative_transforms(a, b)[:, :3, 3], axis=-1)
    order = np.lexsort((cols, dist, rows))  # by row, then distance, then pose
    first = np.ones(len(order), dtype=bool)
    first[1:] = rows[order][1:] != rows[order][:-1]
    pick = order[first]
    return poses_m[cols[pick]].astype(np.int64)


def test_pairs(graph: PoseGraph, repeat_run: int, teach_run: int) -> np.ndarray:
    """The pairs of one evaluation cell (repeat run r localized against experience m).

    r == m: the run's VO pairs. Otherwise, for each keyframe of r in order, source = (r, k) and target = the
    keyframe of m localized to the same teach vertex (or the nearest along the chain, see matched_poses).
    """
    repeat_run, teach_run = int(repeat_run), int(teach_run)
    if repeat_run == teach_run:
        return vo_pairs(graph, [repeat_run])
    poses_r = graph.poses(repeat_run)
    tgt_poses = matched_poses(graph, repeat_run, teach_run)
    src = np.stack([np.full(len(poses_r), repeat_run), poses_r], axis=1)
    tgt = np.stack([np.full(len(poses_r), teach_run), tgt_poses], axis=1)
    return compound_pairs(graph, src, tgt)


test_pairs.__test__ = False  # not a pytest test, despite the name


# ----------------------------------------------------------------------------------------------- splits, tasks


def split_runs(graph: PoseGraph, data_cfg) -> dict[str, list[int]]:
    """{"train", "val", "test"} -> repeat run ids.

    Each split comes from the config list (data.train_runs, ...) when given, else from dataset.json's per-run
    "split" field. With val/test listed in the config and no train list anywhere, train is every remaining
    repeat run (the published real-data splits are written that way). Run 0 (the teach run) is never in a
    split: data.include_teach_in_train decides whether training uses it. A split may come back empty; its
    user checks (require_split), since evaluation needs only "test" and training only "train" and "val".
    """
    meta_path = graph.root / "dataset.json"
    from_meta: dict[str, list[int]] = {s: [] for s in SPLITS}
    for entry in graph.meta.get("runs", []) if isinstance(graph.meta, dict) else []:
        if isinstance(entry, dict) and entry.get("split") in SPLITS and isinstance(entry.get("run"), int):
            from_meta[entry["split"]].append(int(entry["run"]))
    present = set(graph.runs)
    out: dict[str, list[int]] = {}
    for split in SPLITS:
        key = f"data.{split}_runs"
        listed = list(getattr(data_cfg, f"{split}_runs"))
        source, runs = (key, listed) if listed else (f'{meta_path} ("split": "{split}")', from_meta[split])
        for r in runs:
            if r == TEACH_RUN:
                raise ConfigError(
                    f"{source}: run 0 is the teach run, not a split member; "
                    f"use data.include_teach_in_train to train on it"
                )
            if r not in present:
                err = ConfigError if listed else DatasetError
                raise err(
                    f"{source}: run {r} is not in the dataset at {graph.root} (runs present: "
                    f"{_ranges(sorted(present))}); download it or remove it from {key}"
                )
        out[split] = sorted(set(runs))
    if not out["train"] and not from_meta["train"] and (data_cfg.val_runs or data_cfg.test_runs):
        held_out = set(out["val"]) | set(out["test"])
        out["train"] = [r for r in graph.repeat_runs if r not in held_out]
    for a, b in ((0, 1), (0, 2), (1, 2)):
        both = sorted(set(out[SPLITS[a]]) & set(out[SPLITS[b]]))
        if both:
            raise ConfigError(
                f"data.{SPLITS[a]}_runs and data.{SPLITS[b]}_runs share run(s) {both}; a run belongs to one split"
            )
    return out


def test_runs(graph: PoseGraph, data_cfg, runs: Sequence[int] | None = None) -> list[int]:
    """The runs evaluated: `runs` if given, else the config's (or dataset.json's) test split; each must exist."""
    out = [int(r) for r in runs] if runs else [int(r) for r in split_runs(graph, data_cfg)["test"]]
    if not out:
        raise ConfigError(
            "no test runs: set data.test_runs in the config, give the dataset.json runs a 'test' split, or pass --runs"
        )
    for r in out:
        graph.run(r)  # a DatasetError naming the run if it is not in the dataset
    return out


def require_split(graph: PoseGraph, splits: dict[str, list[int]], split: str) -> list[int]:
    """splits[split], or a ConfigError saying how to give that split runs when it is empty."""
    if not splits.get(split):
        raise ConfigError(
            f"data.{split}_runs: no {split} runs (the config list is empty and "
            f"{graph.root / 'dataset.json'} gives none); set data.{split}_runs = [...] to repeat "
            f"run ids of the dataset"
        )
    return splits[split]


def _ranges(ids: list[int]) -> str:
    """[0,1,2,3,7,9,10] -> '0-3, 7, 9-10' (short, readable run lists in messages)."""
    parts, i = [], 0
    while i < len(ids):
        k = i
        while k + 1 < len(ids) and ids[k + 1] == ids[k] + 1:
            k += 1
        parts.append(str(ids[i]) if k == i else f"{ids[i]}-{ids[k]}")
        i = k + 1
    return ", ".join(parts)


def training_runs(graph: PoseGraph, data_cfg, splits: dict[str, list[int]] | None = None) -> list[int]:
    """The runs a network trains on: the teach run when data.include_teach_in_train, then the train split (a
    ConfigError when it is empty). `splits`: split_runs(graph, data_cfg), when already at hand."""
    train = require_split(graph, splits if splits is not None else split_runs(graph, data_cfg), "train")
    return ([TEACH_RUN] if data_cfg.include_teach_in_train else []) + train


def train_label_mean(graph: PoseGraph, cfg, where: str = "") -> np.ndarray:
    """The mean (x_m, y_m, theta_rad, float64) of cfg.train.task's training labels: the mean predictor's constant
    answer. `where` prefixes the error for an empty training table (e.g. the workdir)."""
    table = task_tables(graph, cfg)[0]
    if len(table) == 0:
        raise ConfigError(
            f"{where + ': ' if where else ''}the {cfg.train.task} training table is empty; the mean "
            "predictor needs training runs"
        )
    return labels(table).astype(np.float64).mean(axis=0)


def task_tables(graph: PoseGraph, cfg) -> tuple[np.ndarray, np.ndarray]:
    """(train_table, val_table) for cfg.train.task.

    "vo": vo_pairs of the train runs (plus the teach run if data.include_teach_in_train) and of the val runs.
    "loc": loc_pairs over the train runs (+ teach run 0 if data.include_teach_in_train), sampling.loc_train_size
    pairs with sampling.seed; and over the val runs + teach run 0, sampling.loc_val_size pairs with seed + 1.
    """
    task = cfg.train.task
    if task not in ("vo", "loc"):
        raise ConfigError(f'train.task: expected "vo" or "loc", got {task!r}')
    splits = split_runs(graph, cfg.data)
    train_runs = training_runs(graph, cfg.data, splits)
    val_runs = require_split(graph, splits, "val")
    if task == "vo":
        return vo_pairs(graph, train_runs), vo_pairs(graph, val_runs)
    s = cfg.sampling
    train = loc_pairs(graph, train_runs, s.loc_train_size, s.seed, s.space_k, s.space_fraction)
    val = loc_pairs(graph, [TEACH_RUN] + val_runs, s.loc_val_size, s.seed + 1, s.space_k, s.space_fraction)
    return train, val
