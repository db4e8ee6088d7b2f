"""Pose graph: loading, compounding against known world poses and a step-by-step walk with the public tools'
rules (both ways around the loop, shorter wins), writer round trip, and one-line errors for every malformed case."""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest

from deepmel_jax import geometry
from deepmel_jax.data.posegraph import PoseGraph, dataset_fingerprint, image_path, run_dir, write_run, write_transforms
from deepmel_jax.errors import DatasetError

from conftest import make_loop_world, write_world

# ------------------------------------------------------------------ an independent reference


def read_edges(root):
    """{(run, pose): ((next_run, next_pose), T_next_this)} straight from the files, one Python row at a time."""
    edges = {}
    files = [run_dir(root, 0) / "transforms_temporal.txt"] + sorted(root.glob("run_*/transforms_spatial.txt"))
    for f in files:
        for line in f.read_text().splitlines():
            v = [float(x) for x in line.split(",")]
            T = np.eye(4)
            T[:3, :] = np.reshape(v[4:16], (3, 4))
            edges[(int(v[0]), int(v[1]))] = ((int(v[2]), int(v[3])), T)
    return edges


def walk_transform(edges, v1, v2):
    """T_{v2,v1} as vtr-dataset-tools composes it: follow `next` pointers from v1 to v2's teach vertex and from
    v2 to v1's teach vertex, keep the shorter walk (the first on a tie), compose edge by edge."""

    def walk(start, goal_vertex):
        goal = goal_vertex if goal_vertex[0] == 0 else edges[goal_vertex][0]
        path, T, v = [start], np.eye(4), start
        while v != goal:
            if v not in edges:
                return None, None
            v, T_step = edges[v][0], edges[v][1]
            T = T_step @ T
            path.append(v)
            if len(path) > len(edges) + 2:
                return None, None
        if path[-1] != goal_vertex:  # finish with the inverse spatial edge of a repeat vertex
            T = np.linalg.inv(edges[goal_vertex][1]) @ T
            path.append(goal_vertex)
        return path, T

    if v1 == v2:
        return np.eye(4)
    fwd_path, T_fwd = walk(v1, v2)
    bwd_path, T_bwd = walk(v2, v1)
    if fwd_path is not None and (bwd_path is None or len(fwd_path) <= len(bwd_path)):
        return T_fwd
    return np.linalg.inv(T_bwd)


def world_T(W, a, b):
    return geometry.invert(W[b]) @ W[a]


# ------------------------------------------------------------------ small datasets


def small_world(tmp_path, n_teach=8, n_repeats=2, n_kf=7, images=False, repeat_temporal=True, name="ds"):
    W, loc = make_loop_world(n_teach=n_teach, n_repeats=n_repeats, n_repeat_keyframes=n_kf, seed=3)
    root = tmp_path / name
    write_world(root, W, loc, n_teach, image_size=(32, 24), images=images, repeat_temporal=repeat_temporal)
    return root, W, loc


def assert_one_line(excinfo, path, line=None):
    msg = str(excinfo.value)
    assert "\n" not in msg
    assert str(path) in msg, msg
    if line is not None:
        assert f"{path}:{line}:" in msg, msg
    assert type(excinfo.value) is DatasetError
    return msg


def edit_line(path, lineno, fn):
    lines = path.read_text().splitlines()
    lines[lineno - 1] = fn(lines[lineno - 1])
    path.write_text("\n".join(lines) + "\n")


def set_field(col, value):
    def fn(line):
        f = line.split(",")
        f[col] = value
        return ",".join(f)

    return fn


# ------------------------------------------------------------------ loading and compounding


def test_loads_the_written_loop_dataset(loop_dataset):
    root, W, loc, n_teach = loop_dataset
    g = PoseGraph.from_dataset(root)
    assert g.runs == [0, 1, 2] and g.repeat_runs == [1, 2]
    assert g.num_teach == n_teach and g.closed_loop
    assert g.image_size == (128, 96)
    assert g.num_vertices() == len(W)
    assert np.array_equal(g.poses(0), np.arange(n_teach))
    for r in (1, 2):
        ks = g.poses(r)
        assert np.array_equal(ks, np.arange(14))
        assert list(g.localized_to(r, ks)) == [loc[(r, int(k))] for k in ks]
        assert int(g.localized_to(r, 3)) == loc[(r, 3)]
    assert np.array_equal(g.localized_to(0, [2, 5]), [2, 5])
    assert g.image_path((1, 4), "left") == image_path(root, (1, 4), "left")
    assert g.run_name(0) == "Teach" and g.run_name(2) == "run 2"
    with pytest.raises(DatasetError, match="run 7"):
        g.run(7)


def test_relative_transform_matches_world_poses_for_every_pair(loop_dataset):
    root, W, loc, n_teach = loop_dataset
    g = PoseGraph.from_dataset(root, check_images=False)
    verts = sorted(W)
    pairs = list(itertools.product(verts, verts))
    A = np.array([a for a, _ in pairs])
    B = np.array([b for _, b in pairs])
    want = np.stack([world_T(W, a, b) for a, b in pairs])
    got = g.relative_transforms(A, B)
    assert got.shape == (len(pairs), 4, 4)
    assert np.abs(got - want).max() < 1e-9
    for i in range(0, len(pairs), 37):  # the scalar API agrees
        assert np.allclose(g.relative_transform(pairs[i][0], pairs[i][1]), want[i], atol=1e-9)


def test_closed_loop_both_ways_across_the_seam(loop_dataset):
    root, W, loc, n_teach = loop_dataset
    g = PoseGraph.from_dataset(root, check_images=False)
    seam_pairs = [
        ((0, 1), (0, n_teach - 2)),
        ((0, n_teach - 2), (0, 1)),
        ((0, 0), (0, n_teach - 1)),
        ((0, n_teach - 1), (0, 0)),
    ]
    # repeat vertices localized near either side of the seam
    near_end = [v for v in W if v[0] == 1 and loc[v] >= n_teach - 2]
    near_start = [v for v in W if v[0] == 2 and loc[v] <= 2]
    assert near_end and near_start
    seam_pairs += [(near_end[0], near_start[0]), (near_start[0], near_end[0])]
    for a, b in seam_pairs:
        assert np.allclose(g.relative_transform(a, b), world_T(W, a, b), atol=1e-9), (a, b)
    assert g.chain_distance(1, n_teach - 2) == 3
    assert np.array_equal(
        g.chain_distance(np.array([0, 0, 3]), np.array([n_teach - 1, n_teach // 2, 5])), [1, n_teach // 2, 2]
    )


def drift_dataset(tmp_path, n_teach=8):
    """A loop whose closing edge disagrees with the rest of the chain (odometry drift), so the forward and the
    wrap-around paths between two teach vertices give different matrices."""
    root, W, loc = small_world(tmp_path, n_teach=n_teach, name="drift")
    temporal = [geometry.invert(W[(0, (k + 1) % n_teach)]) @ W[(0, k)] for k in range(n_teach)]
    temporal[-1] = geometry.xytheta_to_se3([0.3, -0.2, 0.1]) @ temporal[-1]
    write_run(root, 0, temporal, closed_loop=True)
    return root, W, loc, temporal


def test_drifting_loop_uses_the_shorter_way_around(tmp_path):
    n = 8
    root, W, loc, temporal = drift_dataset(tmp_path, n)
    g = PoseGraph.from_dataset(root, check_images=False)
    T_next = lambda k: temporal[k]  # noqa: E731  T_{k+1,k}, the last one T_{0,n-1}

    # 1 -> 6: forward is 5 steps, the other way (6 -> 7 -> 0 -> 1) is 3 steps through the drifting closing edge
    through_seam = np.linalg.inv(T_next(0) @ T_next(7) @ T_next(6))
    direct = T_next(5) @ T_next(4) @ T_next(3) @ T_next(2) @ T_next(1)
    assert not np.allclose(through_seam, direct, atol=1e-3)
    assert np.allclose(g.relative_transform((0, 1), (0, 6)), through_seam, atol=1e-9)
    # 6 -> 1: forward through the seam is 3 steps
    assert np.allclose(g.relative_transform((0, 6), (0, 1)), T_next(0) @ T_next(7) @ T_next(6), atol=1e-9)
    # 2 -> 4: the short way does not touch the seam
    assert np.allclose(g.relative_transform((0, 2), (0, 4)), T_next(3) @ T_next(2), atol=1e-9)
    # a tie (4 steps either way) takes the forward walk, as the public tools do
    assert np.allclose(g.relative_transform((0, 6), (0, 2)), T_next(1) @ T_next(0) @ T_next(7) @ T_next(6), atol=1e-9)
    assert np.allclose(g.relative_transform((0, 2), (0, 6)), T_next(5) @ T_next(4) @ T_next(3) @ T_next(2), atol=1e-9)


def test_drifting_loop_matches_the_step_by_step_walk_for_every_pair(tmp_path):
    root, W, loc, _ = drift_dataset(tmp_path, 8)
    g = PoseGraph.from_dataset(root, check_images=False)
    edges = read_edges(root)
    verts = sorted(edges) + [(0, k) for k in range(8) if (0, k) not in edges]
    pairs = list(itertools.product(verts, verts))
    got = g.relative_transforms(np.array([a for a, _ in pairs]), np.array([b for _, b in pairs]))
    want = np.stack([walk_transform(edges, a, b) for a, b in pairs])
    assert np.abs(got - want).max() < 1e-9


def test_open_teach_chain_has_no_closing_edge_and_matches_the_world_poses(tmp_path):
    n_teach = 7
    W, loc = make_loop_world(n_teach=n_teach, n_repeats=1, n_repeat_keyframes=6, seed=1)
    # keep the world, but write the teach run as an open chain (no closing edge)
    root = tmp_path / "open"
    write_world(root, W, loc, n_teach, images=False)
    temporal = [geometry.invert(W[(0, k + 1)]) @ W[(0, k)] for k in range(n_teach - 1)]
    (run_dir(root, 0) / "transforms_temporal.txt").unlink()
    write_run(root, 0, temporal, closed_loop=False)
    g = PoseGraph.from_dataset(root, check_images=False)
    assert not g.closed_loop and g.num_teach == n_teach
    assert np.array_equal(g.poses(0), np.arange(n_teach))
    assert g.chain_distance(0, n_teach - 1) == n_teach - 1
    verts = sorted(W)
    for a, b in itertools.product(verts, verts):
        assert np.allclose(g.relative_transform(a, b), world_T(W, a, b), atol=1e-9), (a, b)
    src, dst, T = g.temporal_edges(0)
    assert np.array_equal(src, np.arange(n_teach - 1)) and np.array_equal(dst, np.arange(1, n_teach))


def test_temporal_edges_read_the_repeat_runs_own_file(tmp_path):
    root, W, loc = small_world(tmp_path)
    # a repeat temporal file that deliberately disagrees with the graph: temporal_edges must return the file
    ks = list(range(7))
    marked = [geometry.xytheta_to_se3([0.5 + 0.01 * k, 0.0, 0.0]) for k in ks[:-1]]
    write_run(root, 1, marked, spatial=[(loc[(1, k)], geometry.invert(W[(0, loc[(1, k)])]) @ W[(1, k)]) for k in ks])
    g = PoseGraph.from_dataset(root, check_images=False)
    src, dst, T = g.temporal_edges(1)
    assert np.array_equal(src, ks[:-1]) and np.array_equal(dst, ks[1:])
    assert np.allclose(T, np.stack(marked))
    # without a temporal file the edges are compounded through the graph (and agree with the world)
    (run_dir(root, 2) / "transforms_temporal.txt").unlink()
    g = PoseGraph.from_dataset(root, check_images=False)
    assert g.run(2).temporal is None
    src, dst, T = g.temporal_edges(2)
    assert np.allclose(T, np.stack([world_T(W, (2, int(a)), (2, int(b))) for a, b in zip(src, dst)]), atol=1e-9)
    # the teach run's temporal edges include the loop-closing edge
    src, dst, T = g.temporal_edges(0)
    assert src[-1] == 7 and dst[-1] == 0


def test_timestamps_ns_follow_the_runs_keyframes_exactly(tmp_path):
    root, W, loc = small_world(tmp_path)
    t_ns = 1_577_836_800_000_000_000 + np.arange(7) * 250_000_001 + 7  # past float64's exact integers
    # the layout's `pose_id, t_ns` rows, here shuffled and with a space after the comma
    path = run_dir(root, 1) / "timestamps_images.txt"
    path.write_text("".join(f"{k}, {t_ns[k]}\n" for k in (3, 0, 6, 1, 5, 2, 4)))
    g = PoseGraph.from_dataset(root, check_images=False)
    got = g.timestamps_ns(1)
    assert got.dtype == np.int64 and np.array_equal(got, t_ns)
    assert np.array_equal(g.timestamps_ns(1, [5, 2]), t_ns[[5, 2]])
    assert np.array_equal(g.timestamps_ns(0), np.arange(8) * 1_000_000_000)  # write_run's default: 1 s apart
    with pytest.raises(DatasetError) as e:
        g.timestamps_ns(1, [5, 99])
    assert "99" in str(e.value)
    # the file is validated when the graph is read: a missing row or a non-integer names the file (and line)
    path.write_text("".join(f"{k},{t_ns[k]}\n" for k in range(6)))
    with pytest.raises(DatasetError) as e:
        PoseGraph.from_dataset(root, check_images=False)
    assert str(path) in str(e.value) and "\n" not in str(e.value)
    path.write_text("0,1\n1,2.5\n")
    with pytest.raises(DatasetError) as e:
        PoseGraph.from_dataset(root, check_images=False)
    assert_one_line(e, path, 2)
    path.unlink()  # a run without the file loads; asking for its timestamps names the file
    with pytest.raises(DatasetError) as e:
        PoseGraph.from_dataset(root, check_images=False).timestamps_ns(1)
    assert_one_line(e, path)


def test_write_then_read_round_trips_including_16_value_matrices(tmp_path):
    rng = np.random.default_rng(0)
    root = tmp_path / "rt"
    n = 5
    temporal = [
        geometry.xytheta_to_se3([rng.uniform(0.5, 1), rng.uniform(-0.1, 0.1), rng.uniform(-0.2, 0.2)])
        for _ in range(n - 1)
    ]
    spatial = [(int(j), geometry.xytheta_to_se3(rng.uniform(-0.3, 0.3, 3))) for j in [0, 1, 1, 3, 4]]
    write_run(root, 0, temporal)
    write_run(root, 1, None, spatial=spatial)
    g = PoseGraph.from_dataset(root, check_images=False)
    assert not g.closed_loop and g.num_teach == n
    assert np.allclose(g.run(0).temporal[2], np.stack(temporal))
    assert np.array_equal(g.localized_to(1, np.arange(5)), [0, 1, 1, 3, 4])
    assert np.allclose(g.run(1).T_teach_this, np.stack([T for _, T in spatial]))
    # now the same matrices written with all 16 values per row (the 0,0,0,1 tail included)
    root16 = tmp_path / "rt16"
    rows0 = [(0, k, 0, k + 1, T) for k, T in enumerate(temporal)]
    rows1 = [(1, k, 0, j, T) for k, (j, T) in enumerate(spatial)]
    for path, rows in (
        (run_dir(root16, 0) / "transforms_temporal.txt", rows0),
        (run_dir(root16, 1) / "transforms_spatial.txt", rows1),
    ):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(
            "".join(
                f"{a},{b},{c},{d}," + ",".join(repr(float(x)) for x in T.reshape(-1)) + "\n" for a, b, c, d, T in rows
            )
        )
    g16 = PoseGraph.from_dataset(root16, check_images=False)
    pairs_a = [(0, 0), (1, 2), (1, 4), (0, 3)]
    pairs_b = [(1, 3), (0, 4), (1, 0), (1, 1)]
    assert np.allclose(g16.relative_transforms(pairs_a, pairs_b), g.relative_transforms(pairs_a, pairs_b), atol=1e-12)


def test_blank_lines_and_crlf_are_tolerated_with_true_line_numbers(tmp_path):
    root, W, loc = small_world(tmp_path)
    p = run_dir(root, 1) / "transforms_spatial.txt"
    lines = p.read_text().splitlines()
    p.write_text("\r\n".join(lines[:3] + [""] + lines[3:]) + "\r\n")
    g = PoseGraph.from_dataset(root, check_images=False)
    assert len(g.poses(1)) == 7
    edit_line(p, 6, set_field(5, "oops"))  # line 6 is the 5th row after the blank line
    with pytest.raises(DatasetError) as e:
        PoseGraph.from_dataset(root, check_images=False)
    assert_one_line(e, p, 6)


def test_unknown_vertex_is_our_error(tmp_path):
    root, W, loc = small_world(tmp_path)
    g = PoseGraph.from_dataset(root, check_images=False)
    with pytest.raises(DatasetError, match=r"\(1, 99\)"):
        g.relative_transform((1, 99), (0, 0))
    with pytest.raises(DatasetError, match=r"\(5, 0\)"):
        g.relative_transforms([(0, 0), (5, 0)], [(0, 1), (0, 2)])


# ------------------------------------------------------------------ malformed datasets


def spatial_file(root, r=1):
    return run_dir(root, r) / "transforms_spatial.txt"


def teach_file(root):
    return run_dir(root, 0) / "transforms_temporal.txt"


MALFORMED = {
    # name: (file picker, edit on line 3, message fragment)
    "too few columns": (spatial_file, lambda ln: ",".join(ln.split(",")[:-1]), "found 15"),
    "too many columns": (spatial_file, lambda ln: ln + ",1", "found 17"),
    "not a number": (spatial_file, set_field(6, "abc"), "not a number"),
    "empty field": (teach_file, set_field(7, ""), "not a number"),
    "nan": (spatial_file, set_field(7, "nan"), "NaN or inf"),
    "inf": (teach_file, set_field(11, "inf"), "NaN or inf"),
    "non-orthonormal": (spatial_file, set_field(4, "1.5"), "orthonormal"),
    "reflection": (
        teach_file,
        lambda ln: ",".join(ln.split(",")[:4] + [str(-float(x)) for x in ln.split(",")[4:7]] + ln.split(",")[7:]),
        "det +1",
    ),
    "fractional id": (spatial_file, set_field(1, "2.5"), "integers"),
    "duplicate vertex": (spatial_file, set_field(1, "0"), "duplicate vertex"),
    "duplicate teach vertex": (teach_file, set_field(1, "0"), "duplicate vertex"),
    "wrong run in row": (spatial_file, set_field(0, "2"), "run 1"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_row_gives_one_line_naming_file_and_line(tmp_path, case):
    pick, edit, fragment = MALFORMED[case]
    root, W, loc = small_world(tmp_path)
    path = pick(root)
    edit_line(path, 3, edit)
    with pytest.raises(DatasetError) as e:
        PoseGraph.from_dataset(root, check_images=False)
    msg = assert_one_line(e, path, 3)
    assert fragment in msg


def test_bottom_row_of_16_value_matrix_is_checked(tmp_path):
    root, W, loc = small_world(tmp_path)
    p = spatial_file(root)
    lines = p.read_text().splitlines()
    lines = [ln + ",0,0,0,1" for ln in lines]
    lines[1] = lines[1][: lines[1].rindex(",0,0,0,1")] + ",0,0.5,0,1"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError) as e:
        PoseGraph.from_dataset(root, check_images=False)
    assert "bottom row" in assert_one_line(e, p, 2)


def test_mixed_12_and_16_value_rows_are_rejected(tmp_path):
    root, W, loc = small_world(tmp_path)
    p = spatial_file(root)
    edit_line(p, 4, lambda ln: ln + ",0,0,0,1")
    with pytest.raises(DatasetError) as e:
        PoseGraph.from_dataset(root, check_images=False)
    assert_one_line(e, p, 4)


@pytest.mark.parametrize("which", ["teach", "spatial"])
def test_empty_transforms_file_is_one_line_saying_empty(tmp_path, which):
    root, W, loc = small_world(tmp_path)
    p = teach_file(root) if which == "teach" else spatial_file(root, 2)
    p.write_text("\n  \n")
    with pytest.raises(DatasetError) as e:
        PoseGraph.from_dataset(root, check_images=False)
    assert "empty" in assert_one_line(e, p)


def test_dangling_spatial_edges_are_counted_or_dropped(tmp_path):
    root, W, loc = small_world(tmp_path)
    p = spatial_file(root)
    edit_line(p, 2, set_field(3, "40"))
    edit_line(p, 5, set_field(3, "41"))
    with pytest.raises(DatasetError) as e:
        PoseGraph.from_dataset(root, check_images=False)
    msg = assert_one_line(e, p, 2)
    assert "2 spatial edge(s)" in msg and "(1,1) -> (0,40)" in msg and "drop_dangling" in msg
    with pytest.warns(UserWarning) as rec:
        g = PoseGraph.from_dataset(root, check_images=False, drop_dangling=True)
    texts = [str(w.message) for w in rec]
    assert any("2 spatial edge(s)" in t and "dropped them" in t for t in texts), texts
    assert any("dropped 4 temporal edge(s)" in t for t in texts), texts
    assert list(g.poses(1)) == [0, 2, 3, 5, 6]  # lines 2 and 5 were poses 1 and 4
    # the repeat run's temporal edges that touch the dropped poses go with them
    src, dst, _ = g.temporal_edges(1)
    assert list(zip(src.tolist(), dst.tolist())) == [(2, 3), (5, 6)]


def test_spatial_edge_to_a_repeat_run_is_a_dangling_edge_error(tmp_path):
    root, W, loc = small_world(tmp_path, repeat_temporal=False)
    p = spatial_file(root, 2)
    edit_line(p, 1, set_field(2, "1"))
    with pytest.raises(DatasetError) as e:
        PoseGraph.from_dataset(root, check_images=False)
    assert "1 spatial edge(s)" in assert_one_line(e, p, 1)


def test_missing_teach_run_or_root_is_one_line_naming_it(tmp_path):
    root, W, loc = small_world(tmp_path)
    for f in run_dir(root, 0).iterdir():
        f.unlink()
    run_dir(root, 0).rmdir()
    with pytest.raises(DatasetError) as e:
        PoseGraph.from_dataset(root)
    assert "run_000000" in assert_one_line(e, root)
    with pytest.raises(DatasetError) as e:
        PoseGraph.from_dataset(tmp_path / "nowhere")
    assert_one_line(e, tmp_path / "nowhere")


def test_missing_spatial_file_is_one_line_naming_it(tmp_path):
    root, W, loc = small_world(tmp_path)
    spatial_file(root, 2).unlink()
    with pytest.raises(DatasetError) as e:
        PoseGraph.from_dataset(root, check_images=False)
    assert "missing" in assert_one_line(e, spatial_file(root, 2))


def test_teach_chain_with_a_gap_is_one_line_naming_file_and_line(tmp_path):
    root, W, loc = small_world(tmp_path)
    p = teach_file(root)
    edit_line(p, 4, set_field(3, "5"))
    with pytest.raises(DatasetError) as e:
        PoseGraph.from_dataset(root, check_images=False)
    assert_one_line(e, p, 4)


def test_repeat_temporal_edge_to_an_unknown_vertex_is_one_line_naming_file_and_line(tmp_path):
    root, W, loc = small_world(tmp_path)
    p = run_dir(root, 2) / "transforms_temporal.txt"
    edit_line(p, 2, set_field(3, "70"))
    with pytest.raises(DatasetError) as e:
        PoseGraph.from_dataset(root, check_images=False)
    assert_one_line(e, p, 2)


def test_missing_image_names_file_and_vertex_unless_images_are_not_checked(tmp_path):
    root, W, loc = small_world(tmp_path, images=True)
    missing = image_path(root, (2, 3), "right")
    missing.unlink()
    with pytest.raises(DatasetError) as e:
        PoseGraph.from_dataset(root)
    assert "(2, 3)" in assert_one_line(e, missing)
    g = PoseGraph.from_dataset(root, check_images=False)  # the image check is skippable
    assert g.image_size is None


def test_image_of_another_size_names_file_and_size_unless_images_are_not_checked(tmp_path):
    import cv2

    root, W, loc = small_world(tmp_path, images=True)
    odd = image_path(root, (1, 2), "left")
    cv2.imwrite(str(odd), np.zeros((20, 30, 3), np.uint8))
    with pytest.raises(DatasetError) as e:
        PoseGraph.from_dataset(root)
    assert "30x20" in assert_one_line(e, odd)
    assert PoseGraph.from_dataset(root, check_images=False).num_vertices() == len(W)


def test_image_that_is_not_a_png_is_one_line_naming_it(tmp_path):
    root, W, loc = small_world(tmp_path, images=True)
    bad = image_path(root, (0, 1), "left")
    bad.write_bytes(b"not an image at all, just text")
    with pytest.raises(DatasetError) as e:
        PoseGraph.from_dataset(root)
    assert_one_line(e, bad)


def test_dataset_json_that_is_not_json_is_one_line_naming_it(tmp_path):
    root, W, loc = small_world(tmp_path)
    (root / "dataset.json").write_text("{not json")
    with pytest.raises(DatasetError) as e:
        PoseGraph.from_dataset(root, check_images=False)
    assert_one_line(e, root / "dataset.json")


def test_transforms_file_of_undecodable_bytes_is_one_line_naming_it(tmp_path):
    root, W, loc = small_world(tmp_path)
    p = spatial_file(root)
    p.write_bytes(b"\xff\xfe\x00garbage\n")
    with pytest.raises(DatasetError) as e:
        PoseGraph.from_dataset(root, check_images=False)
    assert_one_line(e, p)


def test_no_warnings_on_a_clean_dataset(tmp_path):
    root, W, loc = small_world(tmp_path, images=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        PoseGraph.from_dataset(root)


def test_write_transforms_creates_folders_and_writes_ids_then_the_top_three_rows(tmp_path):
    p = tmp_path / "a" / "b" / "t.txt"
    T = geometry.make_se3(geometry.rot_z(0.3), [1.0, 2.0, 3.0])
    write_transforms(p, [(1, 4, 0, 2, T)])
    (row,) = p.read_text().splitlines()
    v = [float(x) for x in row.split(",")]
    assert v[:4] == [1, 4, 0, 2]  # this run, this pose, next run, next pose
    np.testing.assert_allclose(np.reshape(v[4:], (3, 4)), T[:3], rtol=0, atol=1e-12)  # row-major, 12 values


def test_dataset_fingerprint_follows_the_graph_files_not_the_images(loop_dataset):
    root = loop_dataset[0]
    before = dataset_fingerprint(root)
    assert before.startswith("sha256:") and dataset_fingerprint(root) == before
    image = next((root / "run_000001").rglob("*.png"))
    image.write_bytes(image.read_bytes() + b"\0")  # the images are not part of it
    assert dataset_fingerprint(root) == before
    edges = run_dir(root, 1) / "transforms_spatial.txt"
    lines = edges.read_text().splitlines()
    edges.write_text("\n".join(lines[:-1]) + "\n")  # one spatial edge fewer
    assert dataset_fingerprint(root) != before
