"""The streaming follower: deepmel_jax.Follower fed one stereo frame at a time gives the offline follow's estimates
(its VO from one pair at a time instead of the run's batches, so its poses agree to float32 rounding), starts again
on reset, and refuses frames and maps it cannot use; a TeachMap saved and loaded in a new process follows as the map
built in memory."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest

import deepmel_jax
from deepmel_jax import geometry
from deepmel_jax.errors import ConfigError
from deepmel_jax.evaluation import follow as fo

from conftest import make_loop_world, random_workdir, write_world

TEACH, REPEAT = 1, 2
RIG = {"camera": {"width": 128, "height": 96, "f": 100.0, "cu": 64.0, "cv": 48.0, "baseline_m": 0.24}}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """(dataset root with a rig in dataset.json, VO workdir, localization workdir): the tiny loop, random networks."""
    base = tmp_path_factory.mktemp("stream")
    W, loc = make_loop_world(n_teach=16, n_repeats=2, n_repeat_keyframes=14, seed=3)
    write_world(base / "loop", W, loc, 16, seed=3)
    (base / "loop" / "dataset.json").write_text(json.dumps({**RIG, "T_s_v": np.eye(4).tolist()}))
    vo, _ = random_workdir(base / "vo", "vo", 1)
    loc_wd, _ = random_workdir(base / "loc", "loc", 2)
    return base / "loop", vo, loc_wd


def _frame(graph, v):
    return [cv2.cvtColor(cv2.imread(str(graph.image_path(v, side))), cv2.COLOR_BGR2RGB) for side in ("left", "right")]


def test_a_stream_of_frames_gives_the_offline_follow_and_starts_again_on_reset(world, tmp_path):
    root, vo, loc_wd = world
    offline = fo.follow(vo, loc_wd, TEACH, REPEAT, data_root=root, out=tmp_path / "off", progress=False)
    path = np.load(tmp_path / "off" / "follow.npz")
    tmap = deepmel_jax.TeachMap.of_dataset(root, teach_run=TEACH)
    graph = tmap.graph
    _, c0, est0 = fo.loop.initial_estimate(graph, TEACH, REPEAT)
    live = graph.poses(REPEAT)
    with deepmel_jax.Follower(tmap, vo, loc_wd, start=(c0, est0)) as follower:
        stream = [follower.step(*_frame(graph, (REPEAT, p)), t_ns=int(i)) for i, p in enumerate(live)]
        first, rest = stream[0], stream[1:]
        assert first.teach_index == c0 and first.status == "tracking" and first.step is None
        np.testing.assert_array_equal(first.T_teach_live, est0)
        assert len(rest) == offline["n"] and [e.frame for e in rest] == list(range(1, len(live)))
        np.testing.assert_array_equal([e.teach_index for e in rest], path["chosen_teach_index"])
        np.testing.assert_array_equal([fo.STATUS_NAMES.index(e.status) for e in rest], path["status"])
        for key, got in (("fused", "T_teach_live"), ("localized", "localized"), ("protection", "protection")):
            np.testing.assert_allclose([getattr(e, got) for e in rest], path[key], rtol=1e-5, atol=1e-6, err_msg=key)
        # the pose in the teach run's first frame is the chosen keyframe's pose composed with the estimate
        T_0 = fo.teach_in_first_frame(graph, TEACH)
        np.testing.assert_allclose(
            [e.T_first_live for e in rest],
            geometry.se2_compose(T_0[path["chosen_teach_index"]], path["fused"]),
            atol=1e-5,
        )
        # a reset starts the run again: the same frames give the same estimates, bit for bit
        follower.reset((c0, est0))
        again = [follower.step(*_frame(graph, (REPEAT, p))) for p in live[:4]]
        for a, b in zip(again, stream[:4]):
            assert a.frame == b.frame and a.teach_index == b.teach_index and a.status == b.status
            np.testing.assert_array_equal(a.T_teach_live, b.T_teach_live)
        with pytest.raises(ConfigError, match=r"uint8 RGB \[H, W, 3\], got float32 \[96, 128, 3\]"):
            follower.step(np.zeros((96, 128, 3), np.float32), np.zeros((96, 128, 3), np.float32))
    # a map made for another image size is refused in one line
    small = fo.TeachMap(graph, TEACH, width=64, height=48)
    with pytest.raises(ConfigError, match="made for 64x48 images, not 128x96"):
        deepmel_jax.Follower(small, vo, loc_wd)


FOLLOW_SAVED = """
import sys
import cv2
import numpy as np
import deepmel_jax

tmap = deepmel_jax.TeachMap.load(sys.argv[1])
start = np.load(sys.argv[3])
frames = np.load(sys.argv[4])
with deepmel_jax.Follower(tmap, sys.argv[5], sys.argv[6], start=(int(start[0]), start[1:])) as follower:
    est = [follower.step(left, right) for left, right in frames]
np.savez(sys.argv[2], pose=[e.T_teach_live for e in est], c=[e.teach_index for e in est],
         protection=[e.protection for e in est], first=[e.T_first_live for e in est])
"""


def test_a_teach_map_saved_and_loaded_in_a_new_process_follows_as_the_map_built_in_memory(world, tmp_path):
    root, vo, loc_wd = world
    built = deepmel_jax.TeachMap.build(root, TEACH, vo, loc_wd)
    assert built.manifest["image_size"] == [128, 96] and built.manifest["vo"]["step"] == 0
    _, c0, est0 = fo.loop.initial_estimate(built.graph, TEACH, REPEAT)
    frames = np.stack([_frame(built.graph, (REPEAT, p)) for p in built.graph.poses(REPEAT)[:5]])
    with deepmel_jax.Follower(built, vo, loc_wd, start=(c0, est0)) as follower:
        here = [follower.step(left, right) for left, right in frames]
    built.save(tmp_path / "map")
    np.save(tmp_path / "start.npy", np.concatenate([[c0], est0]))
    np.save(tmp_path / "frames.npy", frames)
    args = [tmp_path / "map", tmp_path / "there.npz", tmp_path / "start.npy", tmp_path / "frames.npy", vo, loc_wd]
    run = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(FOLLOW_SAVED), *map(str, args)], capture_output=True, text=True
    )
    assert run.returncode == 0, run.stderr[-2000:]
    there = np.load(tmp_path / "there.npz")
    np.testing.assert_array_equal(there["c"], [e.teach_index for e in here])
    for key, got in (("pose", "T_teach_live"), ("protection", "protection"), ("first", "T_first_live")):
        np.testing.assert_array_equal(there[key], [getattr(e, got) for e in here], err_msg=key)
    # the loaded map refuses another rig and networks of another image size, in one line
    loaded = deepmel_jax.TeachMap.load(tmp_path / "map")
    other = tmp_path / "other"
    other.mkdir()
    moved = {**RIG, "camera": {**RIG["camera"], "f": 101.0}, "T_s_v": np.eye(4).tolist()}
    (other / "dataset.json").write_text(json.dumps(moved))
    with pytest.raises(ConfigError, match=r"made for another rig \(f 100.0 not 101.0\)"):
        loaded.check_rig(other)
    loaded.check_rig(root)
    loaded.width, loaded.height = 64, 48
    with pytest.raises(ConfigError, match="made for 64x48 images"):
        deepmel_jax.Follower(loaded, vo, loc_wd)
    with pytest.raises(ConfigError, match="not a teach map"):
        deepmel_jax.TeachMap.load(tmp_path)
