"""Trajectories in the field's text formats, TUM and KITTI, so that evo_ape / evo_rpe read the project's paths.

Writers and readers of keyframe poses T_w_k (keyframe k in the path's first frame) and nothing else: numpy only,
no JAX, no plotting, no metrics (evo computes those from the files).

TUM: `timestamp tx ty tz qx qy qz qw`, one pose per row, space-separated, timestamp in seconds.
KITTI: the top 3x4 of each 4x4 pose, row-major, 12 values per row, space-separated, no timestamps.
Planar poses (x_m, y_m, theta_rad) are written as z = 0 with a rotation about z by theta_rad.
"""

from __future__ import annotations

import decimal
from pathlib import Path

import numpy as np

from .. import atomic, geometry
from ..errors import TrajectoryError

TUM_HEADER = "# timestamp tx ty tz qx qy qz qw"
NS_PER_S = 1_000_000_000
ROTATION_TOL = 1e-4  # what files printed with ~6 significant digits still meet
QUATERNION_NORM_TOL = 1e-3


# ----------------------------------------------------------------------------------------------- conversions


def as_se3(poses: np.ndarray, what: str = "poses") -> np.ndarray:
    """Poses [N,4,4] from planar poses [N,3] (x_m, y_m, theta_rad) or SE(3) poses [N,4,4], checked rigid."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim == 2 and poses.shape[1] == 3:
        T = geometry.xytheta_to_se3(poses)
    elif poses.ndim == 3 and poses.shape[1:] == (4, 4):
        T = poses
    else:
        raise TrajectoryError(
            f"{what}: expected planar poses [N,3] (x_m, y_m, theta_rad) or SE(3) poses [N,4,4], got shape {poses.shape}"
        )
    if len(T) == 0:
        raise TrajectoryError(f"{what}: no poses to write")
    bad = ~geometry.is_se3(T, ROTATION_TOL)
    if bad.any():
        raise TrajectoryError(
            f"{what}: pose {int(np.flatnonzero(bad)[0])} is not a finite rigid transform "
            f"(rotation orthonormal with det +1, bottom row 0 0 0 1)"
        )
    return T


def _check_timestamps_ns(timestamps_ns, n: int) -> np.ndarray:
    """Integer nanoseconds [n], strictly increasing (evo pairs TUM files by timestamp)."""
    t = np.asarray(timestamps_ns)
    if t.ndim != 1 or len(t) != n:
        raise TrajectoryError(f"timestamps_ns: expected {n} timestamps (one per pose), got shape {t.shape}")
    if t.dtype.kind not in "iu":
        if t.dtype.kind != "f" or not np.all(np.isfinite(t)) or np.any(t != np.round(t)):
            raise TrajectoryError(
                f"timestamps_ns: expected integer nanoseconds (as timestamps_images.txt holds), got dtype {t.dtype}"
            )
    t = t.astype(np.int64)
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        i = int(back[0]) + 1
        raise TrajectoryError(f"timestamps_ns: must increase strictly; pose {i} has {t[i]} ns after {t[i - 1]} ns")
    return t


def format_seconds(t_ns: int) -> str:
    """Integer nanoseconds as exact decimal seconds: 1577836800123456789 -> '1577836800.123456789'."""
    t_ns = int(t_ns)
    sign = "-" if t_ns < 0 else ""
    s, ns = divmod(abs(t_ns), NS_PER_S)
    return f"{sign}{s}.{ns:09d}"


def parse_seconds(text: str) -> int:
    """Decimal seconds text ('1577836800.123456789', '1.5e9') as integer nanoseconds, rounded to the nearest."""
    return int((decimal.Decimal(text) * NS_PER_S).to_integral_value(decimal.ROUND_HALF_EVEN))


# ----------------------------------------------------------------------------------------------- writers


def _write_lines(path: Path | str, lines: list[str]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_text(path, "\n".join(lines) + "\n")
    return path


def _row(values) -> str:
    # repr of a Python float is its shortest exact round trip
    return " ".join(repr(float(v)) for v in values)


def write_tum(path: Path | str, timestamps_ns, poses: np.ndarray) -> Path:
    """Write a TUM trajectory: a `# timestamp tx ty tz qx qy qz qw` header, then one row per pose.

    poses: planar [N,3] (x_m, y_m, theta_rad) or SE(3) [N,4,4] T_w_k; timestamps_ns: [N] integer nanoseconds.
    """
    T = as_se3(poses)
    t = _check_timestamps_ns(timestamps_ns, len(T))
    q = geometry.rotation_to_quaternion_xyzw(T[:, :3, :3])
    lines = [TUM_HEADER] + [f"{format_seconds(tk)} {_row(T[k, :3, 3])} {_row(q[k])}" for k, tk in enumerate(t)]
    return _write_lines(path, lines)


def write_kitti(path: Path | str, poses: np.ndarray) -> Path:
    """Write a KITTI pose file: the top 3x4 of each pose, row-major, 12 values per row, no header.

    poses: planar [N,3] (x_m, y_m, theta_rad) or SE(3) [N,4,4] T_w_k.
    """
    T = as_se3(poses)
    return _write_lines(path, [_row(Tk[:3, :].reshape(-1)) for Tk in T])


def trajectory_paths(out_dir: Path | str, stem: str) -> dict[str, Path]:
    """{'est_tum', 'gt_tum', 'est_kitti', 'gt_kitti'}: `<stem>_est.tum`, `<stem>_gt.tum`, ... in out_dir.

    The suffixes are the ones evo itself writes (`evo_traj --save_as_tum / --save_as_kitti`); evo reads any name.
    """
    out_dir = Path(out_dir)
    return {f"{who}_{fmt}": out_dir / f"{stem}_{who}.{fmt}" for fmt in ("tum", "kitti") for who in ("est", "gt")}


def write_trajectory_pair(
    out_dir: Path | str, stem: str, timestamps_ns, est_xytheta: np.ndarray, gt_xytheta: np.ndarray
) -> dict[str, Path]:
    """Write one run's estimated path and its ground truth as TUM and KITTI files; returns trajectory_paths.

    est_xytheta, gt_xytheta: [N,3] poses (x_m, y_m, theta_rad) of the same N keyframes in one frame (e.g. the
    first keyframe's, as evaluate.integrate_steps returns them); [N,4,4] poses are accepted too.
    """
    est = as_se3(est_xytheta, "est_xytheta")
    gt = as_se3(gt_xytheta, "gt_xytheta")
    if len(est) != len(gt):
        raise TrajectoryError(f"{stem}: {len(est)} estimated poses but {len(gt)} ground-truth poses")
    paths = trajectory_paths(out_dir, stem)
    for who, T in (("est", est), ("gt", gt)):
        write_tum(paths[f"{who}_tum"], timestamps_ns, T)
        write_kitti(paths[f"{who}_kitti"], T)
    return paths


# ----------------------------------------------------------------------------------------------- readers


def _read_rows(path: Path | str, n_cols: int, fmt: str) -> tuple[Path, list[int], list[list[str]]]:
    """(path, 1-based line numbers, fields) of the rows of a space-separated file; '#' lines and blanks skipped."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise TrajectoryError(f"{path}: cannot read ({e.__class__.__name__}: {e})") from None
    lines, rows = [], []
    for i, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        fields = line.split()
        if len(fields) != n_cols:
            raise TrajectoryError(f"{path}:{i}: a {fmt} row has {n_cols} space-separated values, found {len(fields)}")
        lines.append(i)
        rows.append(fields)
    if not rows:
        raise TrajectoryError(f"{path}: no poses (expected {n_cols} space-separated values per row)")
    return path, lines, rows


def _floats(path: Path, lines: list[int], rows: list[list[str]]) -> np.ndarray:
    try:
        vals = np.array(rows, dtype=np.float64)
    except ValueError:
        for i, fields in zip(lines, rows):
            for c, s in enumerate(fields):
                try:
                    float(s)
                except ValueError:
                    raise TrajectoryError(f"{path}:{i}: column {c + 1} is not a number: {s!r}") from None
        raise
    bad = ~np.isfinite(vals).all(axis=1)
    if bad.any():
        raise TrajectoryError(f"{path}:{lines[int(np.flatnonzero(bad)[0])]}: NaN or inf in the row")
    return vals


def read_tum(path: Path | str) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps_ns [N] int64, T_w_k [N,4,4]) from a TUM trajectory file; quaternions are normalised."""
    path, lines, rows = _read_rows(path, 8, "TUM")
    vals = _floats(path, lines, rows)  # also checks the timestamp column is a number
    t_ns = np.array([parse_seconds(r[0]) for r in rows], dtype=np.int64)
    norm = np.linalg.norm(vals[:, 4:8], axis=1)
    bad = np.abs(norm - 1.0) > QUATERNION_NORM_TOL
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise TrajectoryError(f"{path}:{lines[i]}: quaternion qx qy qz qw has norm {norm[i]:.6g}, not 1")
    T = np.broadcast_to(np.eye(4), (len(vals), 4, 4)).copy()
    T[:, :3, :3] = geometry.quaternion_xyzw_to_rotation(vals[:, 4:8])
    T[:, :3, 3] = vals[:, 1:4]
    return t_ns, T


def read_kitti(path: Path | str) -> np.ndarray:
    """T_w_k [N,4,4] from a KITTI pose file (12 values per row, the top 3x4 row-major)."""
    path, lines, rows = _read_rows(path, 12, "KITTI")
    vals = _floats(path, lines, rows)
    T = np.broadcast_to(np.eye(4), (len(vals), 4, 4)).copy()
    T[:, :3, :] = vals.reshape(-1, 3, 4)
    err = geometry.rotation_error(T[:, :3, :3])
    bad = err > ROTATION_TOL
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise TrajectoryError(f"{path}:{lines[i]}: rotation is not orthonormal with det +1 (error {err[i]:.3g})")
    return T
