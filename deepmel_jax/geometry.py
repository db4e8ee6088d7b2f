"""SE(3) and SE(2) helpers in numpy (and jnp for the model side), written in the `T_b_a` convention.

`T_b_a` maps points in frame a into frame b, so `T_c_a = T_c_b @ T_b_a`. Nothing here reads files.
"""

from __future__ import annotations

import numpy as np

ROTATION_TOL = 1e-5


def compose(T_c_b: np.ndarray, T_b_a: np.ndarray) -> np.ndarray:
    """T_c_a = T_c_b @ T_b_a; both may carry leading batch axes."""
    return np.matmul(T_c_b, T_b_a)


def invert(T_b_a: np.ndarray) -> np.ndarray:
    """T_a_b from T_b_a using R^T, exact for rigid transforms; supports leading batch axes."""
    T_b_a = np.asarray(T_b_a, dtype=np.float64)
    R = T_b_a[..., :3, :3]
    t = T_b_a[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T_b_a)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def rotation_error(R: np.ndarray) -> np.ndarray:
    """max |R^T R - I| per matrix, plus |det R - 1|: zero for a proper rotation."""
    R = np.asarray(R, dtype=np.float64)
    eye = np.eye(3)
    ortho = np.abs(np.matmul(np.swapaxes(R, -1, -2), R) - eye).max(axis=(-1, -2))
    return ortho + np.abs(np.linalg.det(R) - 1.0)


def is_rotation(R: np.ndarray, tol: float = ROTATION_TOL) -> np.ndarray:
    """True where R is orthonormal within tol and has det +1 (elementwise over batch axes)."""
    return rotation_error(R) <= tol


def is_se3(T: np.ndarray, tol: float = ROTATION_TOL) -> np.ndarray:
    """True where T is a finite homogeneous rigid transform (bottom row 0 0 0 1, proper rotation)."""
    T = np.asarray(T, dtype=np.float64)
    finite = np.isfinite(T).all(axis=(-1, -2))
    bottom = np.abs(T[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=-1) <= tol
    return finite & bottom & is_rotation(T[..., :3, :3], tol)


def se3_to_xytheta(T_b_a: np.ndarray) -> np.ndarray:
    """Planar part of T_b_a: (x, y, theta_rad) with x = T[0,3], y = T[1,3], theta = atan2(T[1,0], T[0,0])."""
    T_b_a = np.asarray(T_b_a)
    return np.stack([T_b_a[..., 0, 3], T_b_a[..., 1, 3], np.arctan2(T_b_a[..., 1, 0], T_b_a[..., 0, 0])], axis=-1)


def xytheta_to_se3(xytheta: np.ndarray) -> np.ndarray:
    """A planar pose (x, y, theta_rad) as a 4x4 SE(3) matrix (rotation about z); batch axes allowed."""
    xytheta = np.asarray(xytheta, dtype=np.float64)
    x, y, th = xytheta[..., 0], xytheta[..., 1], xytheta[..., 2]
    c, s = np.cos(th), np.sin(th)
    T = np.zeros(xytheta.shape[:-1] + (4, 4))
    T[..., 0, 0], T[..., 0, 1], T[..., 1, 0], T[..., 1, 1] = c, -s, s, c
    T[..., 2, 2] = T[..., 3, 3] = 1.0
    T[..., 0, 3], T[..., 1, 3] = x, y
    return T


def wrap_angle(theta_rad):
    """Wrap angles into [-pi, pi)."""
    return (np.asarray(theta_rad) + np.pi) % (2.0 * np.pi) - np.pi


def se2_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[..., 3] a - b per DOF of planar poses (x, y, theta) in the same frame, float64, the heading wrapped."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    d[..., 2] = wrap_angle(d[..., 2])
    return d


def se2_compose(xi_c_b: np.ndarray, xi_b_a: np.ndarray) -> np.ndarray:
    """SE(2) composition of planar poses (x, y, theta_rad): xi_c_a = xi_c_b (+) xi_b_a."""
    xi_c_b = np.asarray(xi_c_b, dtype=np.float64)
    xi_b_a = np.asarray(xi_b_a, dtype=np.float64)
    c, s = np.cos(xi_c_b[..., 2]), np.sin(xi_c_b[..., 2])
    x = xi_c_b[..., 0] + c * xi_b_a[..., 0] - s * xi_b_a[..., 1]
    y = xi_c_b[..., 1] + s * xi_b_a[..., 0] + c * xi_b_a[..., 1]
    th = wrap_angle(xi_c_b[..., 2] + xi_b_a[..., 2])
    return np.stack([x, y, th], axis=-1)


def se2_invert(xi_b_a: np.ndarray) -> np.ndarray:
    """SE(2) inverse of a planar pose (x, y, theta_rad): xi_a_b."""
    xi_b_a = np.asarray(xi_b_a, dtype=np.float64)
    c, s = np.cos(xi_b_a[..., 2]), np.sin(xi_b_a[..., 2])
    x, y = xi_b_a[..., 0], xi_b_a[..., 1]
    return np.stack([-(c * x + s * y), s * x - c * y, wrap_angle(-xi_b_a[..., 2])], axis=-1)


def se2_between(xi_0_a: np.ndarray, xi_0_b: np.ndarray) -> np.ndarray:
    """xi_a_b of two planar poses given in one frame 0: xi_0_a^-1 (+) xi_0_b (broadcasting)."""
    return se2_compose(se2_invert(xi_0_a), xi_0_b)


def rotation_to_quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternions [..., 4] as (qx, qy, qz, qw) with qw >= 0 from rotation matrices [..., 3, 3].

    Uses 4 q q^T (w, x, y, z order), whose entries are sums and differences of R's entries, and reads q off the row
    with the largest diagonal entry, so no division by a small component (Shepperd's method).
    """
    R = np.asarray(R, dtype=np.float64)
    m = [[R[..., i, j] for j in range(3)] for i in range(3)]
    diag = [
        1 + m[0][0] + m[1][1] + m[2][2],
        1 + m[0][0] - m[1][1] - m[2][2],
        1 - m[0][0] + m[1][1] - m[2][2],
        1 - m[0][0] - m[1][1] + m[2][2],
    ]
    wx, wy, wz = m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1]
    xy, xz, yz = m[0][1] + m[1][0], m[0][2] + m[2][0], m[1][2] + m[2][1]
    Q = np.stack(
        [
            np.stack(row, axis=-1)
            for row in ([diag[0], wx, wy, wz], [wx, diag[1], xy, xz], [wy, xy, diag[2], yz], [wz, xz, yz, diag[3]])
        ],
        axis=-2,
    )
    i = np.argmax(np.stack(diag, axis=-1), axis=-1)[..., None, None]
    q_wxyz = np.take_along_axis(Q, np.broadcast_to(i, i.shape[:-2] + (1, 4)), axis=-2)[..., 0, :]
    q_wxyz /= np.linalg.norm(q_wxyz, axis=-1, keepdims=True)
    q_wxyz *= np.where(q_wxyz[..., :1] < 0, -1.0, 1.0)
    return np.concatenate([q_wxyz[..., 1:], q_wxyz[..., :1]], axis=-1)


def quaternion_xyzw_to_rotation(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] from quaternions [..., 4] (qx, qy, qz, qw), normalised first."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def rot_z(theta_rad: float) -> np.ndarray:
    c, s = np.cos(theta_rad), np.sin(theta_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_se3(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def integrate_steps(steps_T_next_this: np.ndarray) -> np.ndarray:
    """Poses [n+1,3] of keyframes 0..n in keyframe 0's frame from n planar steps T_{k+1,k} (x_m, y_m, theta_rad).

    The pose of k+1 is pose_k (+) inverse(T_{k+1,k}); written with cumulative sums, no Python loop.
    """
    d = se2_invert(np.asarray(steps_T_next_this, np.float64).reshape(-1, 3))  # T_{k,k+1}
    theta = np.concatenate([[0.0], np.cumsum(d[:, 2])])
    c, s = np.cos(theta[:-1]), np.sin(theta[:-1])
    dx = c * d[:, 0] - s * d[:, 1]
    dy = s * d[:, 0] + c * d[:, 1]
    xy = np.concatenate([np.zeros((1, 2)), np.cumsum(np.stack([dx, dy], 1), axis=0)])
    return np.concatenate([xy, wrap_angle(theta)[:, None]], axis=1)
