"""The streaming follower: deepmel_jax.Follower fed one stereo frame at a time gives the offline follow's estimates
(its VO from one pair at a time instead of the run's batches, so its poses agree to float32 rounding), starts again
on reset, and refuses frames and maps it cannot use."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import deepmel_jax
from deepmel_jax import geometry
from deepmel_jax.errors import ConfigError
from deepmel_jax.evaluation import follow as fo

from conftest import make_loop_world, random_workdir, write_world


def _frame(graph, v):
    return [cv2.cvtColor(cv2.imread(str(graph.image_path(v, side))), cv2.COLOR_BGR2RGB) for side in ("left", "right")]


def test_a_stream_of_frames_gives_the_offline_follow_and_starts_again_on_reset(tmp_path):
    n_teach = 16
    W, loc = make_loop_world(n_teach=n_teach, n_repeats=2, n_repeat_keyframes=14, seed=3)
    write_world(tmp_path / "loop", W, loc, n_teach, seed=3)
    vo, _ = random_workdir(tmp_path / "vo", "vo", 1)
    loc_wd, _ = random_workdir(tmp_path / "loc", "loc", 2)
    teach, repeat = 1, 2
    offline = fo.follow(vo, loc_wd, teach, repeat, data_root=tmp_path / "loop", out=tmp_path / "off", progress=False)
    path = np.load(tmp_path / "off" / "follow.npz")

    tmap = deepmel_jax.TeachMap.of_dataset(tmp_path / "loop", teach_run=teach)
    graph = tmap.graph
    _, c0, est0 = fo.loop.initial_estimate(graph, teach, repeat)
    live = graph.poses(repeat)
    with deepmel_jax.Follower(tmap, vo, loc_wd, start=(c0, est0)) as follower:
        stream = [follower.step(*_frame(graph, (repeat, p)), t_ns=int(i)) for i, p in enumerate(live)]
        first, rest = stream[0], stream[1:]
        assert first.teach_index == c0 and first.status == "tracking" and first.step is None
        np.testing.assert_array_equal(first.T_teach_live, est0)
        assert len(rest) == offline["n"] and [e.frame for e in rest] == list(range(1, len(live)))
        np.testing.assert_array_equal([e.teach_index for e in rest], path["chosen_teach_index"])
        np.testing.assert_array_equal([fo.STATUS_NAMES.index(e.status) for e in rest], path["status"])
        for key, got in (("fused", "T_teach_live"), ("localized", "localized"), ("protection", "protection")):
            np.testing.assert_allclose([getattr(e, got) for e in rest], path[key], rtol=1e-5, atol=1e-6, err_msg=key)
        # the pose in the teach run's first frame is the chosen keyframe's pose composed with the estimate
        T_0 = fo.teach_in_first_frame(graph, teach)
        np.testing.assert_allclose(
            [e.T_first_live for e in rest],
            geometry.se2_compose(T_0[path["chosen_teach_index"]], path["fused"]),
            atol=1e-5,
        )
        # a reset starts the run again: the same frames give the same estimates, bit for bit
        follower.reset((c0, est0))
        again = [follower.step(*_frame(graph, (repeat, p))) for p in live[:4]]
        for a, b in zip(again, stream[:4]):
            assert a.frame == b.frame and a.teach_index == b.teach_index and a.status == b.status
            np.testing.assert_array_equal(a.T_teach_live, b.T_teach_live)
        with pytest.raises(ConfigError, match=r"uint8 RGB \[H, W, 3\], got float32 \[96, 128, 3\]"):
            follower.step(np.zeros((96, 128, 3), np.float32), np.zeros((96, 128, 3), np.float32))
    # a map made for another image size is refused in one line
    small = fo.TeachMap(graph, teach, width=64, height=48)
    with pytest.raises(ConfigError, match="made for 64x48 images, not 128x96"):
        deepmel_jax.Follower(small, vo, loc_wd)
