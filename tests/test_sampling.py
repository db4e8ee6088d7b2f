"""Label tables: determinism, label correctness against known world poses, sampling rules, test cells, splits."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deepmel_jax import geometry
from deepmel_jax.config import Config
from deepmel_jax.data import sampling
from deepmel_jax.data.posegraph import PoseGraph, write_run
from deepmel_jax.errors import ConfigError, DatasetError

from conftest import make_loop_world, write_world

N_TEACH = 16


@pytest.fixture
def world(tmp_path):
    """(graph, W, loc): a 16-keyframe teach loop and 4 repeats of 14 keyframes, no images."""
    W, loc = make_loop_world(n_teach=N_TEACH, n_repeats=4, n_repeat_keyframes=14, seed=5)
    root = tmp_path / "w"
    write_world(root, W, loc, N_TEACH, images=False)
    return PoseGraph.from_dataset(root, check_images=False), W, loc


def world_labels(W, table):
    src, tgt = sampling.vertices(table)
    T = np.stack([geometry.invert(W[tuple(b)]) @ W[tuple(a)] for a, b in zip(src.tolist(), tgt.tolist())])
    return geometry.se3_to_xytheta(T)


def assert_labels_match_world(W, table):
    want = world_labels(W, table)
    got = sampling.labels(table).astype(np.float64)
    assert np.allclose(got[:, :2], want[:, :2], atol=1e-5)
    assert np.allclose(geometry.wrap_angle(got[:, 2] - want[:, 2]), 0, atol=1e-5)
    # the float64 columns are exact
    assert np.allclose(table["x_m"], want[:, 0], atol=1e-9) and np.allclose(table["y_m"], want[:, 1], atol=1e-9)


def teach_of(graph, run, pose):
    return np.array([int(graph.localized_to(int(r), int(p))) for r, p in zip(run, pose)])


def test_labels_shape_and_dtype(world):
    g, W, loc = world
    t = sampling.vo_pairs(g, [1])
    assert t.dtype == sampling.PAIR_DTYPE
    lab = sampling.labels(t)
    assert lab.shape == (len(t), 3) and lab.dtype == np.float32


def test_vo_pairs_are_adjacent_in_order_with_world_labels(world):
    g, W, loc = world
    t = sampling.vo_pairs(g, [2, 0])
    assert len(t) == 13 + (N_TEACH - 1)  # the teach loop's closing edge is not a VO pair
    r2, r0 = t[:13], t[13:]
    assert (r2["src_run"] == 2).all() and (r2["tgt_run"] == 2).all()
    assert np.array_equal(r2["src_pose"], np.arange(13)) and np.array_equal(r2["tgt_pose"], np.arange(1, 14))
    assert (r0["src_run"] == 0).all() and np.array_equal(r0["src_pose"], np.arange(N_TEACH - 1))
    assert np.array_equal(r0["tgt_pose"], np.arange(1, N_TEACH))
    assert_labels_match_world(W, t)
    # driving forward, the source keyframe lies behind the next one: T_tgt_src has x < 0
    assert (r0["x_m"] < 0).all()
    assert len(sampling.vo_pairs(g, [])) == 0


def test_loc_pairs_are_deterministic_per_seed(world):
    g, W, loc = world
    a = sampling.loc_pairs(g, [0, 1, 2, 3], 500, seed=7)
    b = sampling.loc_pairs(g, [0, 1, 2, 3], 500, seed=7)
    c = sampling.loc_pairs(g, [0, 1, 2, 3], 500, seed=8)
    assert len(a) == 500 and a.dtype == sampling.PAIR_DTYPE
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_loc_pairs_in_time_join_runs_localized_to_the_same_teach_vertex(world):
    g, W, loc = world
    t = sampling.loc_pairs(g, [0, 1, 3], 800, seed=0)
    assert (t["src_run"] != t["tgt_run"]).all()
    assert set(t["src_run"]) | set(t["tgt_run"]) <= {0, 1, 3}
    assert {0, 1, 3} <= set(t["src_run"].tolist())  # every run gets drawn
    j_src = teach_of(g, t["src_run"], t["src_pose"])
    j_tgt = teach_of(g, t["tgt_run"], t["tgt_pose"])
    assert np.array_equal(j_src, j_tgt)
    # the teach run takes part as an experience localized to itself
    teach_rows = t[t["tgt_run"] == 0]
    assert len(teach_rows) and np.array_equal(
        teach_rows["tgt_pose"], teach_of(g, teach_rows["src_run"], teach_rows["src_pose"])
    )
    assert_labels_match_world(W, t)


def test_loc_pairs_in_space_stay_within_space_k_teach_vertices_and_wrap_the_seam(world):
    g, W, loc = world
    k = 2
    t = sampling.loc_pairs(g, [1, 2, 3], 1500, seed=1, space_k=k)
    assert (t["src_run"] != t["tgt_run"]).all()
    d = g.chain_distance(teach_of(g, t["src_run"], t["src_pose"]), teach_of(g, t["tgt_run"], t["tgt_pose"]))
    assert d.max() <= k
    assert (d > 0).mean() > 0.3  # it does move along the chain
    assert_labels_match_world(W, t)
    j_src = teach_of(g, t["src_run"], t["src_pose"])
    j_tgt = teach_of(g, t["tgt_run"], t["tgt_pose"])
    assert (np.abs(j_src - j_tgt) > k).any()  # some pairs wrap around the loop's seam


def test_loc_pairs_space_fraction_offers_the_move_to_that_share_of_draws(world):
    g, W, loc = world
    k = 2

    def moved(t):
        j_src, j_tgt = teach_of(g, t["src_run"], t["src_pose"]), teach_of(g, t["tgt_run"], t["tgt_pose"])
        return g.chain_distance(j_src, j_tgt) > 0

    every = sampling.loc_pairs(g, [1, 2, 3], 1500, seed=1, space_k=k)
    np.testing.assert_array_equal(
        sampling.loc_pairs(g, [1, 2, 3], 1500, seed=1, space_k=k, space_fraction=1.0), every
    )  # 1 is space_k alone, to the bit
    half = sampling.loc_pairs(g, [1, 2, 3], 1500, seed=1, space_k=k, space_fraction=0.5)
    none = sampling.loc_pairs(g, [1, 2, 3], 1500, seed=1, space_k=k, space_fraction=0.0)
    assert_labels_match_world(W, half)
    assert not moved(none).any()  # every pair in time
    # a draw moves with probability 4/5 (offsets -2..2); half of the draws are offered the move
    assert 0.25 < moved(half).mean() < 0.55 < moved(every).mean()
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ConfigError, match="space_fraction"):
            sampling.loc_pairs(g, [1, 2], 10, seed=0, space_k=1, space_fraction=bad)


def test_loc_pairs_refuse_bad_runs_sizes_and_repeats_with_no_common_teach_vertex(world, tmp_path):
    g, W, loc = world
    with pytest.raises(ConfigError, match="at least two runs"):
        sampling.loc_pairs(g, [1], 10, seed=0)
    with pytest.raises(ConfigError, match="space_k"):
        sampling.loc_pairs(g, [1, 2], 10, seed=0, space_k=-1)
    with pytest.raises(ConfigError, match="number of pairs must be a non-negative integer, got -5"):
        sampling.loc_pairs(g, [1, 2], -5, seed=0)
    with pytest.raises(DatasetError, match="run 9"):
        sampling.loc_pairs(g, [1, 9], 10, seed=0)
    assert len(sampling.loc_pairs(g, [1, 2], 0, seed=0)) == 0
    # two repeats that never localize to a common teach vertex cannot be paired in time
    root = tmp_path / "disjoint"
    W2, loc2 = make_loop_world(n_teach=N_TEACH, n_repeats=0)
    write_world(root, W2, loc2, N_TEACH, images=False)
    eye = np.eye(4)
    write_run(root, 1, None, spatial=[(j, eye) for j in (0, 1, 2, 3)])
    write_run(root, 2, None, spatial=[(j, eye) for j in (8, 9, 10)])
    g2 = PoseGraph.from_dataset(root, check_images=False)
    with pytest.raises(DatasetError, match="too few teach vertices"):
        sampling.loc_pairs(g2, [1, 2], 20, seed=0)
    # ... but they can in space once the window reaches across the gap
    t = sampling.loc_pairs(g2, [1, 2], 20, seed=0, space_k=6)
    assert len(t) == 20 and (t["src_run"] != t["tgt_run"]).all()


def brute_force_match(g, r, m):
    """Per keyframe of r: m's keyframes with the smallest chain distance, then the smallest metric distance."""
    out = []
    for k in g.poses(r):
        j = int(g.localized_to(r, k))
        best = None
        for km in g.poses(m):
            d = int(g.chain_distance(j, int(g.localized_to(m, km))))
            dist = float(np.linalg.norm(g.relative_transform((r, int(k)), (m, int(km)))[:3, 3]))
            key = (d, dist, int(km))
            best = key if best is None or key < best else best
        out.append(best)
    return out


def test_test_pairs_against_the_teach_run(world):
    g, W, loc = world
    t = sampling.test_pairs(g, 3, 0)
    assert np.array_equal(t["src_pose"], g.poses(3)) and (t["src_run"] == 3).all() and (t["tgt_run"] == 0).all()
    assert np.array_equal(t["tgt_pose"], [loc[(3, int(k))] for k in g.poses(3)])
    assert_labels_match_world(W, t)


def test_test_pairs_between_repeats_with_nearest_fallback(world):
    g, W, loc = world
    t = sampling.test_pairs(g, 1, 3)
    assert np.array_equal(t["src_pose"], g.poses(1)) and (t["tgt_run"] == 3).all()
    want = brute_force_match(g, 1, 3)
    assert t["tgt_pose"].tolist() == [km for _, _, km in want]
    chain = [d for d, _, _ in want]
    assert 0 in chain and max(chain) > 0  # both exact matches and nearest-along-the-chain fallbacks occur
    assert_labels_match_world(W, t)


def test_test_pairs_same_run_is_vo(world):
    g, W, loc = world
    assert np.array_equal(sampling.test_pairs(g, 2, 2), sampling.vo_pairs(g, [2]))


# ------------------------------------------------------------------ splits and task tables


def with_meta(g, splits):
    meta = {"runs": [{"run": r, "name": f"R{r}", "split": s} for r, s in splits.items()]}
    (g.root / "dataset.json").write_text(json.dumps(meta))
    return PoseGraph.from_dataset(g.root, check_images=False)


def test_split_runs_from_dataset_json_and_config(world):
    g, W, loc = world
    g = with_meta(g, {0: "teach", 1: "train", 2: "val", 3: "test"})
    cfg = Config()
    assert sampling.split_runs(g, cfg.data) == {"train": [1], "val": [2], "test": [3]}
    cfg.data.train_runs = [1, 2]
    cfg.data.val_runs = [3]
    cfg.data.test_runs = [3]
    with pytest.raises(ConfigError, match="share run"):
        sampling.split_runs(g, cfg.data)
    cfg.data.test_runs = []
    cfg.data.val_runs = [3]
    cfg.data.train_runs = [1]
    # test falls back to dataset.json (run 3), which now collides with the configured val run 3
    with pytest.raises(ConfigError, match="share run"):
        sampling.split_runs(g, cfg.data)
    cfg.data.test_runs = [2]
    assert sampling.split_runs(g, cfg.data) == {"train": [1], "val": [3], "test": [2]}


def test_split_runs_train_is_the_rest_when_only_held_out_runs_are_listed(world):
    g, W, loc = world  # no dataset.json, like a downloaded real dataset
    cfg = Config()
    cfg.data.val_runs = [2]
    cfg.data.test_runs = [3]
    assert sampling.split_runs(g, cfg.data) == {"train": [1, 4], "val": [2], "test": [3]}


def test_split_runs_errors(world):
    g, W, loc = world
    cfg = Config()
    # nothing anywhere: empty splits, and whoever needs one says how to fill it
    assert sampling.split_runs(g, cfg.data) == {"train": [], "val": [], "test": []}
    with pytest.raises(ConfigError, match="data.train_runs"):
        sampling.task_tables(g, cfg)
    cfg.data.test_runs = [3]  # evaluation alone needs only test runs
    assert sampling.split_runs(g, cfg.data) == {"train": [1, 2, 4], "val": [], "test": [3]}
    with pytest.raises(ConfigError, match="data.val_runs"):
        sampling.task_tables(g, cfg)
    cfg.data.train_runs, cfg.data.val_runs, cfg.data.test_runs = [1], [2, 105], [3]
    with pytest.raises(ConfigError) as e:
        sampling.split_runs(g, cfg.data)
    assert "data.val_runs" in str(e.value) and "105" in str(e.value) and "\n" not in str(e.value)
    cfg.data.val_runs = [0]
    with pytest.raises(ConfigError, match="teach run"):
        sampling.split_runs(g, cfg.data)
    g2 = with_meta(g, {1: "train", 2: "val", 3: "test", 44: "test"})
    with pytest.raises(DatasetError, match="dataset.json"):
        sampling.split_runs(g2, Config().data)


def test_task_tables_draw_train_and_val_pairs_from_their_splits_per_task(world):
    g, W, loc = world
    g = with_meta(g, {0: "teach", 1: "train", 2: "train", 3: "val", 4: "test"})
    cfg = Config()
    cfg.sampling.loc_train_size, cfg.sampling.loc_val_size, cfg.sampling.seed = 300, 40, 3
    train, val = sampling.task_tables(g, cfg)
    assert len(train) == 300 and len(val) == 40
    assert set(train["src_run"]) | set(train["tgt_run"]) == {0, 1, 2}  # the teach run trains too (default)
    assert set(val["src_run"]) | set(val["tgt_run"]) == {0, 3}
    assert np.array_equal(train, sampling.loc_pairs(g, [0, 1, 2], 300, seed=3))
    assert np.array_equal(val, sampling.loc_pairs(g, [0, 3], 40, seed=4))
    cfg.data.include_teach_in_train = False
    train, _ = sampling.task_tables(g, cfg)
    assert set(train["src_run"]) | set(train["tgt_run"]) == {1, 2}
    cfg.data.train_runs = [2]  # one run alone cannot make localization pairs
    with pytest.raises(ConfigError, match="at least two runs"):
        sampling.task_tables(g, cfg)
    cfg.train.task = "vo"
    train, val = sampling.task_tables(g, cfg)
    assert np.array_equal(train, sampling.vo_pairs(g, [2]))
    assert np.array_equal(val, sampling.vo_pairs(g, [3]))
    cfg.data.include_teach_in_train = True
    train, _ = sampling.task_tables(g, cfg)
    assert np.array_equal(train, sampling.vo_pairs(g, [0, 2]))
    cfg.train.task = "odometry"
    with pytest.raises(ConfigError, match="train.task"):
        sampling.task_tables(g, cfg)
