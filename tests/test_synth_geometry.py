"""The synthetic world's geometry held to what it must be exactly: the written pose graph is the poses the renderer
drew (to 1e-9, every run), and the stereo pairs are rectified (features found in the left image lie on the same row
of the right one, shifted right-to-left by a positive disparity), and a run's condition changes how the world looks,
not where it is."""

from __future__ import annotations

import cv2
import numpy as np

from deepmel_jax import geometry
from deepmel_jax.data.posegraph import PoseGraph
from deepmel_jax.data.synth import render
from deepmel_jax.data.synth.dataset import plan
from deepmel_jax.data.synth.presets import get_preset
from deepmel_jax.data.synth.world import build_world


def test_the_written_pose_graph_is_the_rendered_poses(tiny_synth):
    g = PoseGraph.from_dataset(tiny_synth, check_images=False)
    _, kfs = plan(get_preset("tiny"), seed=0)  # what generate handed the renderer (tiny_synth: seed 0)
    T_w = {(r, k): kfs[r].T_w_v[i] for r in g.runs for i, k in enumerate(g.poses(r))}
    assert [len(kfs[r].T_w_v) for r in g.runs] == [len(g.poses(r)) for r in g.runs]
    verts = sorted(T_w)
    rng = np.random.default_rng(0)
    pairs = [(a, b) for a, b in zip(verts[:-1], verts[1:])]  # every consecutive vertex, runs joined
    pairs += [(verts[i], verts[j]) for i, j in rng.integers(0, len(verts), (200, 2))]  # across runs and the loop
    a, b = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
    want = np.stack([geometry.invert(T_w[tuple(q)]) @ T_w[tuple(p)] for p, q in zip(a, b)])
    np.testing.assert_allclose(g.relative_transforms(a, b), want, rtol=0, atol=1e-9)


def test_stereo_rows_align_and_disparity_is_positive(tiny_synth):
    g = PoseGraph.from_dataset(tiny_synth, check_images=False)
    for r in g.runs:
        k = int(g.poses(r)[len(g.poses(r)) // 3])
        left, right = (cv2.imread(str(g.image_path((r, k), side)), cv2.IMREAD_GRAYSCALE) for side in ("left", "right"))
        pts = cv2.goodFeaturesToTrack(left, 200, 0.01, 4)
        found, status, _ = cv2.calcOpticalFlowPyrLK(left, right, pts, None, winSize=(9, 9), maxLevel=2)
        d = (found - pts).reshape(-1, 2)[status.ravel() == 1]
        assert len(d) > 30, f"run {r}: too few features tracked into the right image"
        assert np.median(d[:, 0]) < -1.0, f"run {r}: the right image's features should lie left of the left's"
        # the tracker's own noise is a few tenths of a pixel per feature; a row offset moves the median by itself
        assert abs(np.median(d[:, 1])) < 0.1, f"run {r}: median vertical disparity {np.median(d[:, 1]):.3f} px"


def test_conditions_change_appearance_and_leave_the_geometry():
    """Every run of the tiny world rendered at two teach poses: its image is far from the teach run's (the lighting,
    season, snow, weather), while its depth, the ray cast the image is shaded from, is the teach run's to the bit on
    at least 85 % of the pixels: everything but the run's own changes (parked cars moved, foliage grown) stays where
    it was. Catches a condition that moves the ground, a building or the camera."""
    preset = get_preset("tiny")
    w = build_world(preset, 0)
    _, kfs = plan(preset, seed=0)
    ren = render.Renderer(w, render.make_rig(256, 192))
    teach = render.make_run_scene(w, 0)
    for i in (5, 20):
        T = kfs[0].T_w_v[i]
        depth0 = ren.depth(teach, T)
        grey0 = cv2.cvtColor(ren.render_stereo(teach, T, 0)[0], cv2.COLOR_RGB2GRAY).astype(np.float32)
        for r in range(1, len(preset.runs)):
            scene = render.make_run_scene(w, r)
            depth = ren.depth(scene, T)
            grey = cv2.cvtColor(ren.render_stereo(scene, T, 0)[0], cv2.COLOR_RGB2GRAY).astype(np.float32)
            name = f"run {r} ({preset.runs[r].name}) at teach keyframe {i}"
            assert np.abs(grey - grey0).mean() > 20, f"{name}: looks like the teach run"
            same = (depth == depth0) | (np.isinf(depth) & np.isinf(depth0))
            assert same.mean() > 0.85, f"{name}: depth differs on {1 - same.mean():.0%} of the pixels"
