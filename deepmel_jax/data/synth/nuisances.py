"""The nuisances of a real robot's data, drawn for the synthetic world: a calibration that is off from the rig,
an estimator's pose graph instead of the exact one, motion blur, dirt and drops on the lenses, a ground that is not
a plane and a vehicle that pitches, rolls and heaves on it.

Pure functions of (options, rig or keyframes, seed, run), each from its own random stream so that one nuisance
turned on changes nothing another draws. Presets say which are on (presets.Nuisances); no files, no rendering here.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .presets import BodyMotion, CalibrationError, LensDirt, MotionBlur, PoseNoise

# the random streams: np.random.default_rng([seed, ..., tag]) with a tag of its own per nuisance
_CALIBRATION_TAG = 601
_POSE_NOISE_TAG = 701
_LENS_TAG = 1001
_BODY_TAG = 1101
_TERRAIN_TAG = 1103


def so3_exp(phi_rad: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] of rotation vectors phi_rad [..., 3] (Rodrigues' formula)."""
    phi = np.asarray(phi_rad, np.float64)
    angle = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = np.zeros(phi.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -phi[..., 2], phi[..., 1], -phi[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    small = angle < 1e-12
    a = np.where(small, 1.0, angle)
    A = np.where(small, 1.0, np.sin(a) / a)
    B = np.where(small, 0.5, (1 - np.cos(a)) / a**2)
    return np.eye(3) + A * K + B * (K @ K)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Rigid motions [..., 4, 4] of twists xi [..., 6] = (translational v, rotational w) integrated for unit time."""
    xi = np.asarray(xi, np.float64)
    v, w = xi[..., :3], xi[..., 3:]
    angle = np.linalg.norm(w, axis=-1)[..., None, None]
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    small = angle < 1e-9
    a = np.where(small, 1.0, angle)
    B = np.where(small, 0.5, (1 - np.cos(a)) / a**2)
    C = np.where(small, 1.0 / 6.0, (a - np.sin(a)) / a**3)
    T = np.zeros(xi.shape[:-1] + (4, 4))
    T[..., :3, :3] = so3_exp(w)
    T[..., :3, 3] = np.einsum("...ij,...j->...i", np.eye(3) + B * K + C * (K @ K), v)
    T[..., 3, 3] = 1.0
    return T


def _signed(rng: np.random.Generator, size: float) -> float:
    """A value of magnitude 0.5-1.5 times `size` with a random sign."""
    return float(rng.choice([-1.0, 1.0]) * size * rng.uniform(0.5, 1.5))


def calibration_error(opts: CalibrationError, camera: dict, T_s_v: np.ndarray, seed: int):
    """(camera, T_s_v_right, error) as a user would have them: the rendered rig's `camera` dict (f, cu, cv,
    baseline_m, ...) with the drawn errors applied, the right camera (T_s_v, the left camera, shifted by the written
    baseline and rotated by the drawn error), and the errors drawn (for the truth block)."""
    rng = np.random.default_rng([seed, _CALIBRATION_TAG])
    f_rel = _signed(rng, opts.focal_rel)
    b_rel = _signed(rng, opts.baseline_rel)
    pp = abs(_signed(rng, opts.principal_point_px)) * camera["width"] / 512.0
    pp_dir = rng.uniform(0.0, 2 * np.pi)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    rot_deg = abs(_signed(rng, opts.right_rotation_deg))
    written = dict(camera)
    written["f"] = round(camera["f"] * (1 + f_rel), 4)
    written["cu"] = round(camera["cu"] + pp * np.cos(pp_dir), 3)
    written["cv"] = round(camera["cv"] + pp * np.sin(pp_dir), 3)
    written["baseline_m"] = round(camera["baseline_m"] * (1 + b_rel), 6)
    T = np.array(T_s_v, np.float64)
    T[0, 3] -= written["baseline_m"]  # as the rig writes its right camera: x smaller by the baseline
    T_written = T.copy()
    T_written[:3] = so3_exp(np.deg2rad(rot_deg) * axis) @ T[:3]
    error = {
        "f_rel": round(written["f"] / camera["f"] - 1, 6),
        "baseline_rel": round(written["baseline_m"] / camera["baseline_m"] - 1, 6),
        "cu_px": round(written["cu"] - camera["cu"], 3),
        "cv_px": round(written["cv"] - camera["cv"], 3),
        "right_rotation_deg": round(rot_deg, 6),
        "right_rotation_axis": [round(float(a), 6) for a in axis],
    }
    return written, T_written, error


def correlated_normal(s_m: np.ndarray, correlation_m: float, dims: int, rng: np.random.Generator) -> np.ndarray:
    """[n, dims] standard normal samples at arc lengths s_m (ascending) whose correlation between two samples is
    exp(-distance / correlation_m): a first-order autoregressive process along the run."""
    out = rng.standard_normal((len(s_m), dims))
    a = np.exp(-np.diff(np.asarray(s_m, np.float64)) / max(correlation_m, 1e-9))
    for k in range(1, len(out)):
        out[k] = a[k - 1] * out[k - 1] + np.sqrt(1 - a[k - 1] ** 2) * out[k]
    return out


def noisy_edges(opts: PoseNoise, edges: np.ndarray, s_m: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The estimator's edges [n, 4, 4] for exact `edges` T_b_a at arc lengths s_m along the run: each is
    E @ T_b_a with E a small rigid motion (rotation vector, translation) of the sizes of `opts`."""
    xi = correlated_normal(s_m, opts.correlation_m, 6, rng)
    E = np.zeros((len(edges), 4, 4))
    E[:, :3, :3] = so3_exp(np.deg2rad(opts.rotation_deg) * xi[:, 3:])
    E[:, :3, 3] = opts.translation_m * xi[:, :3]
    E[:, 3, 3] = 1.0
    return E @ np.asarray(edges, np.float64)


def pose_noise_rng(seed: int, run: int) -> np.random.Generator:
    """Run `run`'s stream of estimator errors: its temporal edges are drawn first, then its spatial ones."""
    return np.random.default_rng([seed, run, _POSE_NOISE_TAG])


def exposure_s(opts: MotionBlur, exposure_gain: float) -> float:
    """The exposure time (s) of a run whose auto-exposure gain is `exposure_gain` (conditions.Look.exposure)."""
    return min(opts.exposure_ms * exposure_gain, opts.max_exposure_ms) * 1e-3


def motion_blur(
    rad: np.ndarray,
    depth: np.ndarray,
    dcam: np.ndarray,
    f: float,
    cu: float,
    cv: float,
    T_c_v: np.ndarray,
    twist: np.ndarray,
    exposure: float,
    readout: float,
    samples: int,
) -> np.ndarray:
    """The radiance [3,H,W] a camera gathers over `exposure` seconds centred on the instant `rad` was rendered at,
    while the vehicle moves with body velocity `twist` [6]: the mean of `samples` instants, each the image at
    that instant warped from `rad` by the camera's motion and the rendered `depth` (inf: sky, moved by rotation
    only). readout > 0: row v is exposed `readout` * (v / (H-1) - 1/2) seconds later (a rolling shutter)."""
    H, W = depth.shape
    fin = np.isfinite(depth)
    P = dcam * np.where(fin, depth, 1.0).astype(np.float32)  # the point seen at each pixel (camera frame)
    row_t = (np.arange(H) / max(H - 1, 1) - 0.5) * readout
    T_v_c = np.linalg.inv(T_c_v)
    img = np.ascontiguousarray(np.moveaxis(rad, 0, -1), np.float32)
    acc = np.zeros_like(img)
    for i in range(samples):
        tau = ((i + 0.5) / samples - 0.5) * exposure + row_t  # [H] per row
        M = T_c_v @ se3_exp(tau[:, None] * np.asarray(twist, np.float64)[None]) @ T_v_c  # [H,4,4] T_c0_ctau
        R, t = M[:, :3, :3].astype(np.float32), M[:, :3, 3].astype(np.float32)
        X = np.einsum("hij,jhw->ihw", R, P) + fin * t.T[:, :, None]
        z = np.maximum(X[2], np.float32(1e-3))
        mx = (f * X[0] / z + cu).astype(np.float32)
        my = (f * X[1] / z + cv).astype(np.float32)
        acc += cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.moveaxis(acc / np.float32(samples), -1, 0)


@dataclass
class LensPlan:
    """What is on one lens during one run: dirt spots (u, v as fractions of the width and height, radius as a
    fraction of the width, opacity) and drops (u, v, radius, landed at s, gone at s)."""

    dirt: np.ndarray  # [n, 4]
    drops: np.ndarray  # [m, 5]


def lens_plan(opts: LensDirt, snowing: bool, duration_s: float, seed: int, run: int, side: int) -> LensPlan:
    """The dirt and drops on lens `side` (0 left, 1 right) during a run of `duration_s` seconds."""
    rng = np.random.default_rng([seed, run, side, _LENS_TAG])
    n = 1 + int(rng.poisson(max(opts.dirt_spots - 1, 0.0)))
    dirt = np.stack(
        [
            rng.uniform(0, 1, n),
            rng.uniform(0, 1, n),
            opts.dirt_size * rng.uniform(0.5, 1.5, n),
            np.clip(opts.dirt_opacity * rng.uniform(0.5, 1.5, n), 0, 1),
        ],
        axis=1,
    )
    drops = np.zeros((0, 5))
    if snowing:
        m = int(rng.poisson(opts.drops_per_s * (duration_s + opts.drop_life_s)))
        born = rng.uniform(-opts.drop_life_s, duration_s, m)
        life = opts.drop_life_s * rng.uniform(0.5, 1.5, m)
        drops = np.stack(
            [rng.uniform(0, 1, m), rng.uniform(0, 1, m), opts.drop_size * rng.uniform(0.5, 1.5, m), born, born + life],
            axis=1,
        )
    return LensPlan(dirt=dirt, drops=drops)


def lens(rad: np.ndarray, plan: LensPlan, t_s: float) -> np.ndarray:
    """Radiance [3,H,W] through a lens with `plan`'s dirt and the drops on it at time t_s. Dirt: a soft blob that
    dims the scene and veils it with its own scattered light. Drop: a disc showing the defocused scene inverted
    about its centre and magnified out, with a dark rim."""
    H, W = rad.shape[1:]
    img = np.ascontiguousarray(np.moveaxis(rad, 0, -1), np.float32)
    veil = cv2.GaussianBlur(img, (0, 0), W / 10.0)
    soft = cv2.GaussianBlur(img, (0, 0), max(W / 128.0, 0.5))
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    out = img
    for u, v, r, a in plan.dirt:
        cx, cy, rp = u * W, v * H, r * W
        m = (a * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / np.float32(rp * rp)))[..., None]
        out = out * (1 - m) + m * np.float32(0.5) * veil
    alive = plan.drops[(plan.drops[:, 3] <= t_s) & (t_s < plan.drops[:, 4])]
    for u, v, r, _, _ in alive:
        cx, cy, rp = u * W, v * H, max(r * W, 1.0)
        d = np.sqrt((xx - cx) ** 2 + (yy - cy) ** 2)
        m = np.clip((rp - d) / np.float32(0.2 * rp) + 0.5, 0, 1)[..., None]
        if not m.any():
            continue
        k = np.float32(min(6.0, 0.25 * W / rp))
        mx, my = (cx - (xx - cx) * k).astype(np.float32), (cy - (yy - cy) * k).astype(np.float32)
        seen = cv2.remap(soft, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        rim = np.float32(1) - np.float32(0.6) * np.exp(-(((d - 0.85 * rp) / np.float32(0.12 * rp)) ** 2))[..., None]
        out = out * (1 - m) + m * np.float32(0.85) * seen * rim
    return np.moveaxis(out, -1, 0)


@dataclass
class Terrain:
    """The ground's height z = h(x, y) (m): a sum of plane waves, smooth everywhere and closed around any loop."""

    amp: np.ndarray  # [k] m
    kx: np.ndarray  # [k] rad/m
    ky: np.ndarray  # [k] rad/m
    phase: np.ndarray  # [k] rad

    def height(self, x, y):
        x, y = np.asarray(x), np.asarray(y)
        out = np.zeros(np.broadcast(x, y).shape, np.result_type(x, y, np.float32))
        for a, kx, ky, ph in zip(self.amp, self.kx, self.ky, self.phase):
            out += a * np.sin(kx * x + ky * y + ph)
        return out

    def gradient(self, x, y):
        """(dh/dx, dh/dy) at (x, y)."""
        x, y = np.asarray(x), np.asarray(y)
        gx = np.zeros(np.broadcast(x, y).shape, np.result_type(x, y, np.float32))
        gy = np.zeros_like(gx)
        for a, kx, ky, ph in zip(self.amp, self.kx, self.ky, self.phase):
            c = a * np.cos(kx * x + ky * y + ph)
            gx += kx * c
            gy += ky * c
        return gx, gy


def make_terrain(opts: BodyMotion, seed: int, waves: int = 6) -> Terrain | None:
    """The world's ground for `opts` (None when its grade is 0: the plane z = 0). The waves' directions are random
    and their lengths 0.6-1.4 times ground_wavelength_m; the RMS of the slope's magnitude is opts.grade."""
    if opts.grade <= 0:
        return None
    rng = np.random.default_rng([seed, _TERRAIN_TAG])
    lam = opts.ground_wavelength_m * rng.uniform(0.6, 1.4, waves)
    ang = rng.uniform(0, 2 * np.pi, waves)
    k = 2 * np.pi / lam
    amp = opts.grade * np.sqrt(2.0 / waves) / k  # each wave's slope has RMS amp * k / sqrt(2)
    return Terrain(amp=amp, kx=k * np.cos(ang), ky=k * np.sin(ang), phase=rng.uniform(0, 2 * np.pi, waves))


def _smooth_wave(s_m: np.ndarray, size: float, rng: np.random.Generator) -> np.ndarray:
    """A smooth signal of arc length bounded by +-size: three sines of wavelengths 2-8 m with random weights."""
    lam = rng.uniform(2.0, 8.0, 3)
    w = rng.uniform(0.3, 1.0, 3)
    ph = rng.uniform(0, 2 * np.pi, 3)
    return size * (w[None] * np.sin(2 * np.pi * np.asarray(s_m)[:, None] / lam[None] + ph[None])).sum(1) / w.sum()


def body_poses(opts: BodyMotion, terrain: Terrain | None, x, y, heading, s_m, seed: int, run: int) -> np.ndarray:
    """Vehicle poses T_w_v [n,4,4] at planar positions (x, y, heading) and arc lengths s_m: standing on `terrain`
    (its height, grade and camber) and moved by the run's suspension (pitch, roll, heave)."""
    rng = np.random.default_rng([seed, run, _BODY_TAG])
    pitch = np.deg2rad(_smooth_wave(s_m, opts.pitch_deg, rng))
    roll = np.deg2rad(_smooth_wave(s_m, opts.roll_deg, rng))
    z = _smooth_wave(s_m, opts.heave_m, rng)
    c, s = np.cos(heading), np.sin(heading)
    if terrain is not None:
        gx, gy = terrain.gradient(x, y)
        z = z + terrain.height(x, y)
        pitch = pitch - np.arctan(gx * c + gy * s)  # uphill ahead: nose up (a negative rotation about y)
        roll = roll + np.arctan(-gx * s + gy * c)  # ground rising to the left: left side up
    yaw = np.stack([c, -s, 0 * c, s, c, 0 * c, 0 * c, 0 * c, 1 + 0 * c], -1).reshape(-1, 3, 3)
    R = yaw @ so3_exp(np.stack([0 * pitch, pitch, 0 * pitch], -1)) @ so3_exp(np.stack([roll, 0 * roll, 0 * roll], -1))
    T = np.zeros((len(R), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = np.stack([x, y, z], -1)
    T[:, 3, 3] = 1.0
    return T


def twists(T_w_v: np.ndarray, fps: float) -> np.ndarray:
    """[n,6] body velocities of frames T_w_v taken at `fps`: each frame's motion to the next (the last frame's from
    the one before) in its own frame, to first order."""
    if len(T_w_v) < 2:
        return np.zeros((len(T_w_v), 6))
    D = np.linalg.inv(T_w_v[:-1]) @ T_w_v[1:]
    D = np.concatenate([D, D[-1:]])
    R = D[:, :3, :3]
    w = 0.5 * np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    return np.concatenate([D[:, :3, 3], w], 1) * fps
