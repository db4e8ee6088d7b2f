"""follow's summary figures recomputed from the pose graph: with VO that overshoots and no localization, the teach
keyframe chosen drifts off the one the live keyframe really localized to, and the summary counts exactly those."""

from __future__ import annotations

import numpy as np
import pytest

from deepmel_jax import geometry
from deepmel_jax.config import EvalConfig
from deepmel_jax.data.posegraph import PoseGraph
from deepmel_jax.evaluation import follow as fo

from conftest import make_loop_world, write_world


def test_teach_choice_differs_counts_the_keyframes_chosen_off_the_ground_truth(tmp_path):
    n_teach = 16
    W, loc = make_loop_world(n_teach=n_teach)
    write_world(tmp_path / "loop", W, loc, n_teach, images=False)
    graph = PoseGraph.from_dataset(tmp_path / "loop", check_images=False)
    live = graph.poses(1)
    a = np.stack([np.ones(len(live) - 1, int), live[:-1]], 1)
    b = np.stack([np.ones(len(live) - 1, int), live[1:]], 1)
    vo = geometry.se3_to_xytheta(graph.relative_transforms(a, b)) * [1.6, 1.0, 1.0]  # 60 % too far each step
    path = fo.follow_path(
        graph, 0, 1, vo, lambda k, c: None, fo.Fixed(0.7), window=3, gates=EvalConfig(follow_max_teach_distance_m=10.0)
    )
    gt = graph.localized_to(1, live[1:])
    np.testing.assert_array_equal(path["gt_teach_index"], gt)
    differs = path["chosen_teach_index"] != gt
    assert 0 < differs.sum() < len(gt)  # the overshoot shows after a few steps, not at the first
    s = fo.summarize(path, 0, 1, {0: "t", 1: "r"}, 3, fo.Fixed(0.7))
    assert s["teach_choice_differs"] == int(differs.sum())
    assert s["teach_choice_differs_fraction"] == pytest.approx(differs.mean())
