"""Path following: the fusion's weights and circular mean, perfect networks giving zero error, and the teach choice."""

from __future__ import annotations

import numpy as np
import pytest

from deepmel_jax import follow as fo
from deepmel_jax import geometry
from deepmel_jax.posegraph import PoseGraph


def test_fuse_weights_and_circular_mean():
    p = np.array([1.0, -2.0, 0.2])
    q = np.array([2.0, 4.0, 0.4])
    np.testing.assert_allclose(fo.fuse(p, q, 0.7)[:2], 0.3 * p[:2] + 0.7 * q[:2])
    np.testing.assert_allclose(fo.fuse(p, q, 0.0), p)
    np.testing.assert_allclose(fo.fuse(p, q, 1.0), q)
    # equal weights of two small angles: their mean
    assert fo.fuse(p, q, 0.5)[2] == pytest.approx(0.3)
    # across the seam: 179 deg and -179 deg average to 180 deg, not 0
    a = np.array([0.0, 0.0, np.radians(179.0)])
    b = np.array([0.0, 0.0, np.radians(-179.0)])
    assert abs(geometry.wrap_angle(fo.fuse(a, b, 0.5)[2] - np.pi)) < 1e-9
    # weighted across the seam: 0.3 * 170 deg + 0.7 * (-170 deg) on the circle = -176 deg
    a[2], b[2] = np.radians(170.0), np.radians(-170.0)
    want = np.arctan2(0.3 * np.sin(a[2]) + 0.7 * np.sin(b[2]), 0.3 * np.cos(a[2]) + 0.7 * np.cos(b[2]))
    assert fo.fuse(a, b, 0.7)[2] == pytest.approx(want)
    assert np.degrees(want) == pytest.approx(-176.0, abs=0.1)
    # batched
    assert fo.fuse(np.stack([p, q]), np.stack([q, p]), 0.7).shape == (2, 3)


def _perfect(graph, teach_run, repeat_run):
    live = graph.poses(repeat_run)
    teach = graph.poses(teach_run)
    a = np.stack([np.full(len(live) - 1, repeat_run), live[:-1]], 1)
    b = np.stack([np.full(len(live) - 1, repeat_run), live[1:]], 1)
    vo = geometry.se3_to_xytheta(graph.relative_transforms(a, b))  # T_{k, k-1}

    def localize(k, c):
        return geometry.se3_to_xytheta(graph.relative_transform((repeat_run, live[k]), (teach_run, teach[c])))

    return vo, localize


@pytest.mark.parametrize("teach_run,repeat_run", [(0, 1), (1, 2), (2, 1)])
def test_perfect_networks_give_zero_error(loop_dataset, teach_run, repeat_run):
    root, W, loc, n_teach = loop_dataset
    graph = PoseGraph.from_dataset(root, check_images=False)
    vo, localize = _perfect(graph, teach_run, repeat_run)
    path = fo.follow_path(graph, teach_run, repeat_run, vo, localize, window=3, weight_loc=0.7)
    n = len(graph.poses(repeat_run)) - 1
    assert path["target"].shape == (n, 3)
    for key in ("propagated", "localized", "fused"):
        d = path[key] - path["target"]
        d[:, 2] = geometry.wrap_angle(d[:, 2])
        assert np.abs(d).max() < 1e-9, key
    s = fo.summarize(path, teach_run, repeat_run, {teach_run: "t", repeat_run: "r"}, 3, 0.7)
    assert s["rmse_fused"]["y_m"] < 1e-9 and s["rmse_loc"]["theta_deg"] < 1e-7
    # the chosen teach keyframe is the one nearest the live keyframe among the window around the last choice
    teach = graph.poses(teach_run)
    live = graph.poses(repeat_run)
    for k in range(n):
        c = path["chosen_teach_index"][k]
        prev = path["chosen_teach_index"][k - 1] if k else fo.ground_truth_teach(graph, repeat_run, teach_run)[0]
        dists = {}
        for cc in range(len(teach)):
            if graph.closed_loop:  # on a loop route the window wraps around
                off = min(abs(cc - prev), len(teach) - abs(cc - prev))
            else:
                off = abs(cc - prev)
            if off <= 3:
                T = graph.relative_transform((repeat_run, live[k + 1]), (teach_run, teach[cc]))
                dists[cc] = np.hypot(T[0, 3], T[1, 3])
        assert c == min(dists, key=dists.get)


def test_fusion_beats_noisy_localization_with_good_vo(loop_dataset):
    root, W, loc, n_teach = loop_dataset
    graph = PoseGraph.from_dataset(root, check_images=False)
    vo, perfect_loc = _perfect(graph, 0, 1)
    rng = np.random.default_rng(0)
    noise = rng.normal(0.0, [0.05, 0.05, 0.02], size=(64, 3))

    def noisy(k, c):
        return perfect_loc(k, c) + noise[k]

    path = fo.follow_path(graph, 0, 1, vo, noisy, window=2, weight_loc=0.7)
    s = fo.summarize(path, 0, 1, {0: "t", 1: "r"}, 2, 0.7)
    assert s["rmse_fused"]["y_m"] < s["rmse_loc"]["y_m"]
    assert s["rmse_fused"]["theta_deg"] < s["rmse_loc"]["theta_deg"]
    assert 0 <= s["teach_choice_differs_fraction"] <= 1
