"""TUM and KITTI trajectory files: exact rows, write/read round trips, one-line errors, and evo's APE on the
written files equal to the project's own position RMSE, end error and heading RMSE."""

from __future__ import annotations

import numpy as np
import pytest

from deepmel_jax import geometry
from deepmel_jax.errors import TrajectoryError
from deepmel_jax.evaluation import trajectories
from deepmel_jax.geometry import integrate_steps

T0_NS = 1_577_836_800_000_000_000  # the synthetic world's epoch; float64 seconds cannot hold its nanoseconds


def random_poses(rng, n):
    """SE(3) poses with random rotations, plus the cases a quaternion conversion gets wrong: identity, half turns."""
    q = rng.normal(size=(n, 4))
    R = geometry.quaternion_xyzw_to_rotation(q)
    R[:4] = [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    T = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    T[:, :3, :3] = R
    T[:, :3, 3] = rng.normal(scale=50.0, size=(n, 3))
    return T


def loop_pair(n=60, seed=0):
    """(t_ns, est, gt): a circular teach loop's ground-truth keyframe poses and a noisy VO path integrated from it."""
    rng = np.random.default_rng(seed)
    a = np.linspace(0.0, 2 * np.pi, n)
    world = np.stack([5 * np.sin(a), 5 - 5 * np.cos(a), a], axis=1)  # starts at the origin facing +x
    T_w = geometry.xytheta_to_se3(world)
    steps = geometry.se3_to_xytheta(geometry.invert(T_w[1:]) @ T_w[:-1])  # T_{k+1,k}
    noisy = steps + rng.normal(scale=[0.02, 0.01, 0.01], size=steps.shape)
    t_ns = T0_NS + np.arange(n, dtype=np.int64) * 250_000_001 + 3
    return t_ns, integrate_steps(noisy), integrate_steps(steps)


# ------------------------------------------------------------------ rows and round trips (numpy only)


def test_rows_are_the_formats_columns(tmp_path):
    t_ns = [T0_NS + 123_456_789, T0_NS + 1_000_000_000]
    poses = [[1.0, 2.0, np.pi / 2], [-3.0, 0.5, -0.25]]
    lines = trajectories.write_tum(tmp_path / "a.tum", t_ns, poses).read_text().splitlines()
    assert lines[0] == "# timestamp tx ty tz qx qy qz qw"
    fields = lines[1].split(" ")
    assert fields[0] == "1577836800.123456789"
    s = np.sqrt(0.5)
    assert np.allclose([float(v) for v in fields[1:]], [1.0, 2.0, 0.0, 0.0, 0.0, s, s], atol=1e-15)
    assert lines[2].split(" ")[0] == "1577836801.000000000"
    assert np.allclose([float(v) for v in lines[2].split(" ")[4:]], [0, 0, np.sin(-0.125), np.cos(-0.125)])

    rows = trajectories.write_kitti(tmp_path / "a.kitti", poses).read_text().splitlines()
    assert len(rows) == 2  # no header: KITTI files have none
    assert np.allclose([float(v) for v in rows[0].split(" ")], [0, -1, 0, 1, 1, 0, 0, 2, 0, 0, 1, 0], atol=1e-15)


def test_se3_round_trip_is_exact_in_time_and_tight_in_pose(tmp_path):
    rng = np.random.default_rng(1)
    T = random_poses(rng, 50)
    t_ns = T0_NS + np.cumsum(rng.integers(1, 10**9, size=50))
    t_back, T_tum = trajectories.read_tum(trajectories.write_tum(tmp_path / "x.tum", t_ns, T))
    assert t_back.dtype == np.int64 and np.array_equal(t_back, t_ns)
    assert np.abs(T_tum - T).max() < 1e-12
    assert np.array_equal(trajectories.read_kitti(trajectories.write_kitti(tmp_path / "x.kitti", T)), T)
    q = geometry.rotation_to_quaternion_xyzw(T[:, :3, :3])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0) and np.all(q[:, 3] >= 0)


def test_pair_writes_four_files_that_read_back_as_the_planar_poses(tmp_path):
    t_ns, est, gt = loop_pair(n=20)
    paths = trajectories.write_trajectory_pair(tmp_path / "trajectories", "run_3_vo", t_ns, est, gt)
    assert {k: p.name for k, p in paths.items()} == {
        "est_tum": "run_3_vo_est.tum",
        "gt_tum": "run_3_vo_gt.tum",
        "est_kitti": "run_3_vo_est.kitti",
        "gt_kitti": "run_3_vo_gt.kitti",
    }
    for who, xyt in (("est", est), ("gt", gt)):
        t_back, T = trajectories.read_tum(paths[f"{who}_tum"])
        assert np.array_equal(t_back, t_ns)
        for T_read in (T, trajectories.read_kitti(paths[f"{who}_kitti"])):
            assert np.allclose(T_read[:, 2, 3], 0.0) and np.allclose(T_read[:, 2, :3], [0, 0, 1])
            back = geometry.se3_to_xytheta(T_read)
            assert np.allclose(back[:, :2], xyt[:, :2], atol=1e-12)
            assert np.allclose(geometry.wrap_angle(back[:, 2] - xyt[:, 2] + 1.0), 1.0, atol=1e-12)


def test_seconds_text_parses_to_nanoseconds():
    assert trajectories.parse_seconds("1577836800.123456789") == T0_NS + 123_456_789
    assert trajectories.parse_seconds("1305031102.1753") == 1_305_031_102_175_300_000  # TUM benchmark style
    assert trajectories.parse_seconds("1.5e9") == 1_500_000_000 * 10**9
    assert trajectories.format_seconds(-1) == "-0.000000001"
    assert trajectories.parse_seconds(trajectories.format_seconds(-1)) == -1


BAD_FILES = {
    # name: (reader, text, 1-based line the message names, fragment)
    "tum columns": (trajectories.read_tum, "# header\n0.0 1 2 3 0 0 0 1\n1.0 1 2 3 0 0 1\n", 3, "found 7"),
    "tum number": (trajectories.read_tum, "0.0 1 2 x 0 0 0 1\n", 1, "column 4"),
    "tum quaternion": (trajectories.read_tum, "0.0 1 2 3 0 0 0 2\n", 1, "norm 2"),
    "kitti rotation": (trajectories.read_kitti, "2 0 0 0 0 1 0 0 0 0 1 0\n", 1, "orthonormal"),
    "kitti nan": (trajectories.read_kitti, "1 0 0 0 0 1 0 0 0 0 1 nan\n", 1, "NaN"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_malformed_file_is_one_line_naming_file_and_line(tmp_path, case):
    reader, text, line, fragment = BAD_FILES[case]
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(TrajectoryError) as e:
        reader(path)
    msg = str(e.value)
    assert f"{path}:{line}:" in msg and fragment in msg and "\n" not in msg, msg


def test_writer_rejects_what_evo_could_not_pair(tmp_path):
    with pytest.raises(TrajectoryError, match="increase strictly; pose 2"):
        trajectories.write_tum(tmp_path / "a.tum", [0, 5, 5], np.zeros((3, 3)))
    with pytest.raises(TrajectoryError, match="expected 3 timestamps"):
        trajectories.write_tum(tmp_path / "a.tum", [0, 5], np.zeros((3, 3)))
    with pytest.raises(TrajectoryError, match="integer nanoseconds"):
        trajectories.write_tum(tmp_path / "a.tum", [0.0, 0.5, 1.0], np.zeros((3, 3)))
    with pytest.raises(TrajectoryError, match="shape"):
        trajectories.write_kitti(tmp_path / "a.kitti", np.zeros((3, 6)))
    with pytest.raises(TrajectoryError, match="3 estimated poses but 2"):
        trajectories.write_trajectory_pair(tmp_path, "r", [0, 1, 2], np.zeros((3, 3)), np.zeros((2, 3)))
    assert not list(tmp_path.iterdir())


# ------------------------------------------------------------------ evo reads the files as we mean them


def test_evo_ape_on_the_written_files_equals_our_figures(tmp_path):
    pytest.importorskip("evo", reason="evo is not installed (the optional extra: pip install -e '.[evo]')")
    from evo.core import metrics
    from evo.tools import file_interface

    t_ns, est, gt = loop_pair()
    paths = trajectories.write_trajectory_pair(tmp_path, "run_3_vo", t_ns, est, gt)
    err_m = np.linalg.norm(est[:, :2] - gt[:, :2], axis=1)
    rmse_m = float(np.sqrt(np.mean(err_m**2)))
    end_m = float(np.linalg.norm(est[-1, :2] - gt[-1, :2]))
    dtheta_deg = np.degrees(np.abs(geometry.wrap_angle(est[:, 2] - gt[:, 2])))
    assert end_m > 0.05  # the noise drifts: a real difference for evo to measure

    ref = file_interface.read_tum_trajectory_file(str(paths["gt_tum"]))
    traj = file_interface.read_tum_trajectory_file(str(paths["est_tum"]))
    assert np.allclose(ref.timestamps, t_ns / 1e9, rtol=0, atol=1e-6)
    kitti = (
        file_interface.read_kitti_poses_file(str(paths["gt_kitti"])),
        file_interface.read_kitti_poses_file(str(paths["est_kitti"])),
    )
    # evo's poses are ours (a swapped quaternion order or a transposed rotation changes neither APE below)
    for evo_ref, evo_est in ((ref, traj), kitti):
        assert np.allclose(np.stack(evo_ref.poses_se3), geometry.xytheta_to_se3(gt), atol=1e-12)
        assert np.allclose(np.stack(evo_est.poses_se3), geometry.xytheta_to_se3(est), atol=1e-12)
    for data in ((ref, traj), kitti):  # no alignment: both paths start at the first keyframe
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data(data)
        assert ape.get_statistic(metrics.StatisticsType.rmse) == pytest.approx(rmse_m, rel=1e-9)
        assert ape.error[-1] == pytest.approx(end_m, rel=1e-9)
        rot = metrics.APE(metrics.PoseRelation.rotation_angle_deg)
        rot.process_data(data)
        assert np.allclose(rot.error, dtheta_deg, atol=1e-6)
    # evo_rpe over one keyframe: the translation error of each VO step, T_{k+1,k} of gt against est's T_{k,k+1}
    T_est, T_gt = geometry.xytheta_to_se3(est), geometry.xytheta_to_se3(gt)
    step_err = geometry.invert(T_gt[1:]) @ T_gt[:-1] @ geometry.invert(T_est[:-1]) @ T_est[1:]
    rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=1, delta_unit=metrics.Unit.frames)
    rpe.process_data((ref, traj))
    assert np.allclose(rpe.error, np.linalg.norm(step_err[:, :3, 3], axis=1), atol=1e-9)
