"""A pose graph typed by hand in the public UTIAS layout (not written by write_run): both transform files, 12- and
16-value rows, and the relative transforms worked out on paper from where each keyframe stands in the world.

The world (x forward, y left; headings from +x, counter-clockwise):
  teach 0 at (0, 0) heading 0; teach 1 at (1, 0) heading 0; teach 2 at (2, 0) heading +90 deg (open chain);
  repeat 0 of run 1 at (1, 0.2) heading 0, localized to teach 1;
  repeat 1 of run 1 at (2, -0.1) heading 90 deg + 0.1 rad, localized to teach 2.
Each row stores T_next_this: it maps a point in the frame of (run, pose) into the frame of (next_run, next_pose).
"""

from __future__ import annotations

import numpy as np
import pytest

from deepmel_jax import geometry
from deepmel_jax.data.posegraph import PoseGraph

C, S = 0.9950041652780258, 0.09983341664682815  # cos 0.1, sin 0.1

# teach 0 seen from teach 1: 1 m behind, same heading -> R = I, t = (-1, 0, 0).
# teach 1 seen from teach 2 (heading +90): R = Rz(-90) = [[0, 1, 0], [-1, 0, 0], [0, 0, 1]]; teach 1 lies 1 m
#   away along world -x, which is teach 2's +y, so t = (0, 1, 0). (12 matrix values a row here, 16 in the spatial
#   file: both forms of the public files.)
TEACH_TEMPORAL = """\
0,0,0,1,1,0,0,-1,0,1,0,0,0,0,1,0
0,1,0,2,0,1,0,0,-1,0,0,1,0,0,1,0
"""
# repeat 0 seen from teach 1: 0.2 m to the left, same heading -> R = I, t = (0, 0.2, 0).
# repeat 1 seen from teach 2: it stands 0.1 m behind teach 2 along teach 2's heading (world (2, -0.1)), turned
#   0.1 rad further -> R = Rz(0.1), t = (-0.1, 0, 0).
REPEAT_SPATIAL = f"""\
1,0,0,1,1.0,0.0,0.0,0.0,0.0,1.0,0.0,0.2,0.0,0.0,1.0,0.0,0,0,0,1
1,1,0,2,{C},{-S},0,-0.1,{S},{C},0,0,0,0,1,0,0,0,0,1
"""
# repeat 0 seen from repeat 1 (heading phi = 90 deg + 0.1): the world offset (1 - 2, 0.2 + 0.1) = (-1, 0.3) rotated
#   by -phi: x = cos(phi) dx + sin(phi) dy = (-S)(-1) + C (0.3), y = -sin(phi) dx + cos(phi) dy = -C (-1) + (-S)(0.3);
#   heading 0 - phi.
R10_X, R10_Y, R10_TH = S + 0.3 * C, C - 0.3 * S, -(np.pi / 2 + 0.1)
REPEAT_TEMPORAL = (
    f"1,0,1,1,{np.cos(R10_TH)},{-np.sin(R10_TH)},0,{R10_X},{np.sin(R10_TH)},{np.cos(R10_TH)},0,{R10_Y},0,0,1,0\n"
)

EXPECTED = {  # (a, b): xytheta of T_b_a (a's pose in b's frame), from the world positions above
    ((0, 0), (0, 1)): (-1.0, 0.0, 0.0),
    ((0, 1), (0, 0)): (1.0, 0.0, 0.0),
    ((0, 0), (0, 2)): (0.0, 2.0, -np.pi / 2),  # teach 0 is 2 m to teach 2's left, turned -90 deg from it
    ((0, 2), (0, 0)): (2.0, 0.0, np.pi / 2),
    ((1, 0), (0, 0)): (1.0, 0.2, 0.0),
    ((1, 0), (0, 1)): (0.0, 0.2, 0.0),
    ((1, 1), (0, 2)): (-0.1, 0.0, 0.1),
    ((1, 1), (0, 0)): (2.0, -0.1, np.pi / 2 + 0.1),
    ((1, 0), (1, 1)): (R10_X, R10_Y, R10_TH),
    ((1, 1), (1, 0)): (2.0 - 1.0, -0.1 - 0.2, np.pi / 2 + 0.1),  # repeat 0 heads along world x
}


@pytest.fixture(scope="module")
def graph(tmp_path_factory):
    root = tmp_path_factory.mktemp("golden")
    for run, files in (
        (0, {"transforms_temporal.txt": TEACH_TEMPORAL}),
        (1, {"transforms_spatial.txt": REPEAT_SPATIAL, "transforms_temporal.txt": REPEAT_TEMPORAL}),
    ):
        d = root / f"run_{run:06d}"
        d.mkdir()
        for name, text in files.items():
            (d / name).write_text(text)
    return PoseGraph.from_dataset(root, check_images=False)


def test_hand_typed_utias_rows_read_as_an_open_teach_chain_and_one_repeat(graph):
    assert graph.runs == [0, 1] and not graph.closed_loop
    assert list(graph.poses(0)) == [0, 1, 2] and list(graph.poses(1)) == [0, 1]
    assert list(graph.localized_to(1, [0, 1])) == [1, 2]


@pytest.mark.parametrize("a, b", sorted(EXPECTED))
def test_relative_transform_equals_the_one_worked_out_by_hand(graph, a, b):
    got = geometry.se3_to_xytheta(graph.relative_transform(a, b))
    np.testing.assert_allclose(got, EXPECTED[(a, b)], atol=1e-12)


def test_the_repeat_s_own_temporal_row_agrees_with_the_chain_through_the_teach_run(graph):
    """run 1's transforms_temporal row (typed from the world positions) is what the teach chain gives too."""
    np.testing.assert_allclose(
        graph.relative_transform((1, 0), (1, 1)),
        np.array(
            [
                [np.cos(R10_TH), -np.sin(R10_TH), 0, R10_X],
                [np.sin(R10_TH), np.cos(R10_TH), 0, R10_Y],
                [0, 0, 1, 0],
                [0, 0, 0, 1],
            ]
        ),
        atol=1e-12,
    )
