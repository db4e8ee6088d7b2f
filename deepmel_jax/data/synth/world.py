"""The procedural world: a closed road loop, the objects beside it, the textured ground and each run's keyframes.

Everything here is a pure function of (preset, seed, run). Rendering lives in render.py, files in generate.py.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from ... import geometry
from . import nuisances
from .presets import Preset, RunSpec

if TYPE_CHECKING:
    from scipy.spatial import cKDTree


def _kdtree(points: np.ndarray) -> "cKDTree":
    """scipy's KD-tree (scipy ships with jax), imported on first use: start-up time that no process outside the
    generator needs."""
    from scipy.spatial import cKDTree

    return cKDTree(points)


PATH_DS_M = 0.02  # arc-length spacing of the sampled loop

# primitive kinds
BUILDING, CAR, FENCE, HEDGE, SHED, PLAIN = 0, 1, 2, 3, 4, 5  # boxes (PLAIN: one colour, e.g. a bicycle)
TRUNK, POLE, PERSON = 0, 1, 2  # cylinders (PERSON: a body, trousers below the jacket)
CROWN, BUSH, LAMP, HEAD = 0, 1, 2, 3  # ellipsoids


# ----------------------------------------------------------------------------------------------- hashing / noise


def hash01(seed: int, *ints) -> np.ndarray:
    """A float32 in [0, 1) per element from integer lattice coordinates: deterministic, platform independent."""
    h = np.full(
        np.broadcast(*ints).shape if ints else (), (seed * 0x9E3779B1 + 0x7F4A7C15) & 0xFFFFFFFF, dtype=np.uint32
    )
    for k, a in enumerate(ints):
        a = np.asarray(a).astype(np.int64).astype(np.uint32)
        h = h ^ (a * np.uint32((0x85EBCA6B + 0x3C6EF372 * k) & 0xFFFFFFFF))
        h = h ^ (h >> np.uint32(15))
        h = h * np.uint32(0x2C1B3C6D)
        h = h ^ (h >> np.uint32(12))
        h = h * np.uint32(0x297A2D39)
        h = h ^ (h >> np.uint32(15))
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def value_noise(x: np.ndarray, y: np.ndarray, cell: float, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1) over world coordinates (metres), one octave of size `cell`."""
    gx = x / cell
    gy = y / cell
    ix = np.floor(gx)
    iy = np.floor(gy)
    fx = (gx - ix).astype(np.float32)
    fy = (gy - iy).astype(np.float32)
    fx = fx * fx * (3 - 2 * fx)
    fy = fy * fy * (3 - 2 * fy)
    ix = ix.astype(np.int64)
    iy = iy.astype(np.int64)
    a = hash01(seed, ix, iy)
    b = hash01(seed, ix + 1, iy)
    c = hash01(seed, ix, iy + 1)
    d = hash01(seed, ix + 1, iy + 1)
    top = a + (b - a) * fx
    bot = c + (d - c) * fx
    return top + (bot - top) * fy


def _aa_band(dist: np.ndarray, half_width: float, soft: float) -> np.ndarray:
    """Coverage of a band |dist| < half_width with an anti-aliased edge `soft` wide."""
    return np.clip((half_width - np.abs(dist)) / soft + 0.5, 0.0, 1.0).astype(np.float32)


# ----------------------------------------------------------------------------------------------- the loop


@dataclass
class LoopPath:
    """A closed, counter-clockwise loop sampled every PATH_DS_M metres of arc length."""

    xy: np.ndarray  # [M,2]
    heading: np.ndarray  # [M] rad, unwrapped
    kappa: np.ndarray  # [M] curvature 1/m (positive turning left)
    length: float

    def sample(self, s: np.ndarray):
        """(xy [n,2], heading [n], left normal [n,2]) at arc lengths s (wrapped around the loop)."""
        s = np.asarray(s, dtype=np.float64)
        m = len(self.xy)
        g = np.mod(s, self.length) / PATH_DS_M
        i0 = np.floor(g).astype(np.int64) % m
        i1 = (i0 + 1) % m
        w = (g - np.floor(g))[..., None]
        xy = self.xy[i0] * (1 - w) + self.xy[i1] * w
        c = np.cos(self.heading)
        sn = np.sin(self.heading)
        hc = c[i0] * (1 - w[..., 0]) + c[i1] * w[..., 0]
        hs = sn[i0] * (1 - w[..., 0]) + sn[i1] * w[..., 0]
        h = np.arctan2(hs, hc)
        normal = np.stack([-np.sin(h), np.cos(h)], axis=-1)
        return xy, h, normal

    def kappa_at(self, s: np.ndarray) -> np.ndarray:
        g = np.mod(np.asarray(s, dtype=np.float64), self.length) / PATH_DS_M
        return self.kappa[np.floor(g).astype(np.int64) % len(self.kappa)]


def _resample_closed(xy: np.ndarray, ds: float) -> np.ndarray:
    seg = np.hypot(*(np.roll(xy, -1, axis=0) - xy).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = s[-1]
    n = int(round(total / ds))
    q = np.arange(n) * (total / n)
    closed = np.concatenate([xy, xy[:1]])
    return np.stack([np.interp(q, s, closed[:, 0]), np.interp(q, s, closed[:, 1])], axis=1)


def make_path(length_m: float, aspect: float, rng: np.random.Generator) -> LoopPath:
    """A rounded-rectangle-like loop (a superellipse with a gentle wiggle), `length_m` long, long side along x."""
    phi = np.linspace(0.0, 2 * np.pi, 8192, endpoint=False)
    n = 4.0 + rng.uniform(-0.5, 0.8)
    c, s = np.cos(phi), np.sin(phi)
    x = aspect * np.sign(c) * np.abs(c) ** (2 / n)
    y = np.sign(s) * np.abs(s) ** (2 / n)
    wig = 1.0
    for k in (2, 3, 5):
        wig = wig + 0.025 * rng.normal() * np.cos(k * phi + rng.uniform(0, 2 * np.pi))
    xy = np.stack([x * wig, y * wig], axis=1)
    per = np.hypot(*(np.roll(xy, -1, axis=0) - xy).T).sum()
    xy = xy * (length_m / per)
    xy = _resample_closed(xy, PATH_DS_M)
    # circular Gaussian smoothing so curvature is continuous, then exact arc-length resampling
    sigma = max(0.4, 0.01 * length_m) / PATH_DS_M
    k = np.arange(-int(4 * sigma), int(4 * sigma) + 1)
    kern = np.exp(-0.5 * (k / sigma) ** 2)
    kern /= kern.sum()
    pad = len(k) // 2
    ext = np.concatenate([xy[-pad:], xy, xy[:pad]])
    xy = np.stack([np.convolve(ext[:, i], kern, mode="valid") for i in range(2)], axis=1)
    xy = xy * (length_m / np.hypot(*(np.roll(xy, -1, axis=0) - xy).T).sum())
    xy = _resample_closed(xy, PATH_DS_M)
    d = (np.roll(xy, -1, axis=0) - np.roll(xy, 1, axis=0)) / 2
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    dh = np.roll(heading, -1) - np.roll(heading, 1)
    dh = (dh + np.pi) % (2 * np.pi) - np.pi
    kappa = dh / (2 * PATH_DS_M)
    length = float(len(xy) * PATH_DS_M)
    return LoopPath(xy=xy, heading=heading, kappa=kappa, length=length)


# ----------------------------------------------------------------------------------------------- runs


@dataclass
class Keyframes:
    """One run's keyframes: world poses T_w_v, timestamps (ns) and arc length along the loop."""

    T_w_v: np.ndarray  # [n,4,4]
    t_ns: np.ndarray  # [n] int64
    s: np.ndarray  # [n]
    lateral_m: np.ndarray  # [n] offset from the taught path
    twist: np.ndarray | None = None  # [n,6] body velocity (vx, vy, vz m/s, wx, wy, wz rad/s) in the vehicle frame


def lateral_profile(s: np.ndarray, path: LoopPath, rng: np.random.Generator, std: float, max_m: float) -> np.ndarray:
    """A repeat's smooth lateral offset (left positive) from the taught path: wander, excursions, corner cutting."""
    d = np.zeros_like(s)
    for _ in range(4):
        lam = rng.uniform(8.0, 30.0)
        d += rng.normal() * np.sin(2 * np.pi * s / lam + rng.uniform(0, 2 * np.pi))
    d *= std / 1.41  # four unit sinusoids of random amplitude: std about `std`
    d += rng.normal(0.0, std * 0.5)  # a per-run bias: some runs drive consistently off to one side
    for _ in range(rng.poisson(1.0)):
        c = rng.uniform(s[0], s[-1])
        d += rng.choice([-1.0, 1.0]) * rng.uniform(0.2, 0.35) * np.exp(-0.5 * ((s - c) / rng.uniform(1.5, 3.0)) ** 2)
    # cut the corners: drift toward the inside of turns, smoothed so heading deviates smoothly
    kap = path.kappa_at(s)
    ker = np.exp(-0.5 * (np.arange(-150, 151) / 60.0) ** 2)
    kap = np.convolve(kap, ker / ker.sum(), mode="same")
    d += np.clip(rng.uniform(0.1, 0.4) * kap, -0.15, 0.15)
    return np.clip(d, -max_m, max_m)


def run_keyframes(path: LoopPath, preset: Preset, spec: RunSpec, run: int, seed: int) -> Keyframes:
    """Drive one lap at a varying speed, take a keyframe past keyframe_dist_m or keyframe_angle_deg.

    The teach run follows the loop exactly; repeats follow it with the lateral offsets of `lateral_profile`, so
    their heading deviates by atan(d'(s)) as a real vehicle's does.
    """
    rng = np.random.default_rng([seed, run, 101])
    s0 = 0.0 if run == 0 else rng.uniform(-0.12, 0.12)
    s_end = s0 + path.length - (0.12 if run == 0 else 0.05)
    sg = np.arange(s0 - 0.5, s_end + 0.5, 0.01)
    P, _, N = path.sample(sg)
    d = np.zeros_like(sg) if run == 0 else lateral_profile(sg, path, rng, preset.lateral_std_m, preset.lateral_max_m)
    p = P + d[:, None] * N
    dp = np.gradient(p, axis=0)
    h = np.unwrap(np.arctan2(dp[:, 1], dp[:, 0]))

    vmin, vmax = preset.speed_mps
    base = rng.uniform(0.0, 1.0)
    lam, ph = rng.uniform(6.0, 20.0), rng.uniform(0, 2 * np.pi)
    frames = []
    s = s0
    while s < s_end:
        frames.append(s)
        u = np.clip(base * 0.6 + 0.4 * (0.5 + 0.5 * np.sin(2 * np.pi * s / lam + ph)), 0.0, 1.0)
        s += (vmin + (vmax - vmin) * u) / preset.fps
    frames = np.asarray(frames)
    fx = np.interp(frames, sg, p[:, 0])
    fy = np.interp(frames, sg, p[:, 1])
    fh = np.interp(frames, sg, h)
    fd = np.interp(frames, sg, d)

    keep = [0]
    ang = np.deg2rad(preset.keyframe_angle_deg)
    for i in range(1, len(frames)):
        k = keep[-1]
        if np.hypot(fx[i] - fx[k], fy[i] - fy[k]) >= preset.keyframe_dist_m or abs(fh[i] - fh[k]) >= ang:
            keep.append(i)
    keep = np.asarray(keep)
    body = preset.nuisances.body_motion
    if body is None:
        T = geometry.xytheta_to_se3(np.stack([fx[keep], fy[keep], fh[keep]], axis=1))
        twist = _twist(fx, fy, fh, preset.fps)[keep]
    else:  # on the ground's height field, pitched, rolled and heaved by the suspension: every frame, for the twists
        terrain = nuisances.make_terrain(body, seed)
        T_all = nuisances.body_poses(body, terrain, fx, fy, fh, frames, seed, run)
        T, twist = T_all[keep], nuisances.twists(T_all, preset.fps)[keep]
    day_ns = (int(spec.day_of_year) * 86400 + int(round(spec.time_of_day * 3600))) * 1_000_000_000
    frame_ns = int(round(1e9 / preset.fps))
    t_ns = 1_577_836_800_000_000_000 + day_ns + keep.astype(np.int64) * frame_ns  # 2020-01-01 epoch
    return Keyframes(T_w_v=T, t_ns=t_ns, s=frames[keep], lateral_m=fd[keep], twist=twist)


def _twist(x: np.ndarray, y: np.ndarray, h: np.ndarray, fps: float) -> np.ndarray:
    """[n,6] body velocities of planar camera frames (x, y, heading) taken at `fps`: each frame's motion to the next
    (the last frame's from the one before), in its own frame."""
    d = np.stack([np.diff(x), np.diff(y), np.diff(h)], axis=1)
    d = np.concatenate([d, d[-1:]]) if len(d) else np.zeros((len(x), 3))
    c, s = np.cos(h), np.sin(h)
    out = np.zeros((len(x), 6))
    out[:, 0] = (c * d[:, 0] + s * d[:, 1]) * fps
    out[:, 1] = (-s * d[:, 0] + c * d[:, 1]) * fps
    out[:, 5] = d[:, 2] * fps
    return out


def localize(teach: Keyframes, rep: Keyframes) -> tuple[np.ndarray, np.ndarray]:
    """Each repeat keyframe's nearest teach keyframe j (by position) and the exact spatial edge T_{(0,j),(r,k)}."""
    tree = _kdtree(teach.T_w_v[:, :2, 3])
    _, j = tree.query(rep.T_w_v[:, :2, 3])
    T = geometry.invert(teach.T_w_v[j]) @ rep.T_w_v
    return j.astype(np.int64), T


# ----------------------------------------------------------------------------------------------- objects


@dataclass
class Prims:
    """Primitives of one type as arrays: boxes (cx,cy,yaw,hx,hy,hz), cylinders (cx,cy,r,z0,z1), ellipsoids
    (cx,cy,cz,rxy,rz). `color` is a linear albedo, `seed` an integer for textures, `extra` kind-specific."""

    geom: np.ndarray  # [n, 6] (boxes), [n, 5] (cylinders, ellipsoids)
    kind: np.ndarray  # [n] int
    color: np.ndarray  # [n, 3] float32
    seed: np.ndarray  # [n] int64
    extra: np.ndarray  # [n, 4] float32
    z0: np.ndarray | None = None  # [n] height (m) of the ground each stands on; None: the plane z = 0

    @staticmethod
    def empty(ncols: int) -> "Prims":
        return Prims(
            np.zeros((0, ncols)),
            np.zeros(0, np.int64),
            np.zeros((0, 3), np.float32),
            np.zeros(0, np.int64),
            np.zeros((0, 4), np.float32),
        )

    @staticmethod
    def from_rows(rows: list, ncols: int) -> "Prims":
        if not rows:
            return Prims.empty(ncols)
        return Prims(
            np.array([r[0] for r in rows], dtype=np.float64),
            np.array([r[1] for r in rows], np.int64),
            np.array([r[2] for r in rows], np.float32),
            np.array([r[3] for r in rows], np.int64),
            np.array([r[4] for r in rows], np.float32),
        )

    def __len__(self) -> int:
        return len(self.kind)

    def take(self, idx) -> "Prims":
        z0 = None if self.z0 is None else self.z0[idx]
        return Prims(self.geom[idx], self.kind[idx], self.color[idx], self.seed[idx], self.extra[idx], z0)


@dataclass
class Ground:
    """The ground texture: linear albedo RGB and (veg, snow threshold, retroreflective) as uint8 mip pyramids."""

    x0: float
    y0: float
    texel_m: float
    albedo: list[np.ndarray]  # levels of [H,W,3] uint8
    props: list[np.ndarray]  # levels of [H,W,3] uint8


@dataclass
class World:
    preset: Preset
    seed: int
    path: LoopPath
    boxes: Prims
    cylinders: Prims
    ellipsoids: Prims
    lamps: np.ndarray  # [n,3] lamp light positions
    ground: Ground
    skyline: np.ndarray  # [4, 8] harmonic amplitudes/phases of the distant hills
    terrain: nuisances.Terrain | None = None  # the ground's height field (body_motion); None: the plane z = 0

    @property
    def kerb_m(self) -> float:
        return self.preset.road_half_width_m + 0.18


class _Occupancy:
    """A 0.25 m grid of taken ground, so objects do not overlap each other or the road."""

    def __init__(self, path: LoopPath, clear_m: float, margin: float):
        lo = path.xy.min(0) - margin
        hi = path.xy.max(0) + margin
        self.lo = lo
        self.res = 0.25
        shape = np.ceil((hi - lo) / self.res).astype(int)[::-1]
        self.grid = np.zeros(shape, np.uint8)
        self.tree = _kdtree(path.xy)
        self.clear_m = clear_m

    def _poly(self, corners: np.ndarray) -> np.ndarray:
        return np.round((corners - self.lo) / self.res * 16).astype(np.int32)[None]

    def try_take(self, corners: np.ndarray, clear_m: float | None = None) -> bool:
        """Take the footprint polygon (corners [k,2]) if it is clear of the road and of earlier objects."""
        clear = self.clear_m if clear_m is None else clear_m
        c = corners.mean(0)
        r = np.max(np.hypot(*(corners - c).T)) + clear
        near = self.tree.query_ball_point(c, r)
        if near:
            # a sampled path point inside the footprint grown by `clear` rejects it
            pts = self.tree.data[near]
            if _min_dist_to_polygon(pts, corners) < clear:
                return False
        mask = np.zeros_like(self.grid)
        cv2.fillPoly(mask, self._poly(corners), 1, lineType=cv2.LINE_8, shift=4)
        if np.any(mask & self.grid):
            return False
        self.grid |= mask
        return True


def _min_dist_to_polygon(pts: np.ndarray, poly: np.ndarray) -> float:
    """Smallest distance from points to a convex polygon (0 inside)."""
    inside = np.ones(len(pts), bool)
    dmin = np.full(len(pts), np.inf)
    n = len(poly)
    area = 0.5 * np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        e = b - a
        w = pts - a
        cross = e[0] * w[:, 1] - e[1] * w[:, 0]
        inside &= (cross * np.sign(area)) >= 0
        t = np.clip((w @ e) / (e @ e), 0, 1)
        dmin = np.minimum(dmin, np.hypot(*(w - t[:, None] * e).T))
    dmin[inside] = 0.0
    return float(dmin.min()) if len(dmin) else np.inf


def _box_corners(cx, cy, yaw, hx, hy) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    loc = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    return np.stack([cx + c * loc[:, 0] - s * loc[:, 1], cy + s * loc[:, 0] + c * loc[:, 1]], axis=1)


_WALLS = np.array(
    [
        [0.55, 0.42, 0.32],
        [0.42, 0.22, 0.16],
        [0.62, 0.6, 0.55],
        [0.35, 0.36, 0.4],
        [0.6, 0.52, 0.36],
        [0.25, 0.27, 0.3],
        [0.7, 0.68, 0.62],
        [0.45, 0.3, 0.22],
    ],
    np.float32,
)
_CARS = np.array(
    [
        [0.5, 0.04, 0.03],
        [0.05, 0.1, 0.35],
        [0.6, 0.6, 0.62],
        [0.04, 0.04, 0.05],
        [0.75, 0.75, 0.72],
        [0.08, 0.25, 0.1],
        [0.6, 0.45, 0.1],
    ],
    np.float32,
)


def build_objects(path: LoopPath, preset: Preset, rng: np.random.Generator):
    """Place buildings, trees, lamps, parked cars, fences, hedges and bushes along both sides of the loop."""
    kerb = preset.road_half_width_m + 0.18
    occ = _Occupancy(path, clear_m=kerb + 0.5, margin=preset.margin_m)
    boxes, cyls, ells, lamps = [], [], [], []
    L = path.length
    dens = preset.object_density

    def place_box(s_c, side, setback, length, depth, height, kind, color, extra, clear=None):
        P, h, N = path.sample(np.array([s_c]))
        centre = P[0] + side * (setback + depth / 2) * N[0]
        yaw = float(h[0]) + rng.normal(0, 0.03)
        corners = _box_corners(centre[0], centre[1], yaw, length / 2, depth / 2)
        if not occ.try_take(corners, clear):
            return False
        boxes.append(
            (
                [centre[0], centre[1], yaw, length / 2, depth / 2, height / 2],
                kind,
                color,
                int(rng.integers(1 << 30)),
                extra,
            )
        )
        return True

    # lamps first (they sit at fixed spacing on the left sidewalk's outer edge)
    s = rng.uniform(0, 5)
    while s < L - 3:
        P, h, N = path.sample(np.array([s]))
        side = 1.0 if int(s / 13.0) % 2 == 0 else -1.0
        pos = P[0] + side * (kerb + (1.9 if side > 0 else 2.7)) * N[0]
        if occ.try_take(_box_corners(pos[0], pos[1], 0.0, 0.2, 0.2), clear_m=kerb + 0.3):
            top = 4.2
            cyls.append(
                ([pos[0], pos[1], 0.08, 0.0, top], POLE, [0.3, 0.31, 0.33], int(rng.integers(1 << 30)), [0, 0, 0, 0])
            )
            ells.append(([pos[0], pos[1], top + 0.1, 0.28, 0.14], LAMP, [0.5, 0.5, 0.5], 0, [0, 0, 0, 0]))
            lamps.append([pos[0], pos[1], top])
        s += rng.uniform(11.0, 16.0) / dens

    # parked cars on the gravel strip at the right (outer) side
    s = rng.uniform(0, 4)
    while s < L - 3:
        if rng.random() < 0.65:
            length, width = rng.uniform(3.9, 4.6), rng.uniform(1.7, 1.9)
            place_box(
                s,
                -1.0,
                kerb + 0.25,
                length,
                width,
                rng.uniform(1.4, 1.6),
                CAR,
                _CARS[rng.integers(len(_CARS))],
                [0, 0, 0, 0],
                clear=kerb + 0.2,
            )
        s += rng.uniform(5.0, 11.0) / dens

    # trees and bushes between the road and the buildings (two passes fill the gaps)
    for side in (1.0, -1.0, 1.0, -1.0):
        s = rng.uniform(0, 4)
        while s < L:
            P, h, N = path.sample(np.array([s]))
            if rng.random() < 0.65:
                r_crown = rng.uniform(1.1, 2.0)
                setback = kerb + (2.6 if side < 0 else 1.8) + rng.uniform(0.3, 3.0) + r_crown * 0.5
                pos = P[0] + side * setback * N[0]
                if occ.try_take(_box_corners(pos[0], pos[1], 0.0, 0.3, 0.3), clear_m=kerb + r_crown * 0.6):
                    trunk_h = rng.uniform(1.8, 3.0)
                    rz = r_crown * rng.uniform(0.8, 1.1)
                    cyls.append(
                        (
                            [pos[0], pos[1], rng.uniform(0.1, 0.22), 0.0, trunk_h + rz],
                            TRUNK,
                            [0.14, 0.09, 0.06],
                            int(rng.integers(1 << 30)),
                            [0, 0, 0, 0],
                        )
                    )
                    ells.append(
                        (
                            [pos[0], pos[1], trunk_h + rz * 0.8, r_crown, rz],
                            CROWN,
                            [0.07, 0.2, 0.05],
                            int(rng.integers(1 << 30)),
                            [rng.uniform(0.8, 1.2), 0, 0, 0],
                        )
                    )
            else:
                r = rng.uniform(0.45, 0.9)
                pos = P[0] + side * (kerb + (2.6 if side < 0 else 1.8) + rng.uniform(0.2, 1.5) + r) * N[0]
                if occ.try_take(_box_corners(pos[0], pos[1], 0.0, r, r), clear_m=kerb + 0.4):
                    ells.append(
                        (
                            [pos[0], pos[1], r * 0.55, r, r * 0.75],
                            BUSH,
                            [0.06, 0.16, 0.05],
                            int(rng.integers(1 << 30)),
                            [rng.uniform(0.8, 1.2), 0, 0, 0],
                        )
                    )
            s += rng.uniform(1.5, 3.5) / dens

    # buildings: a near row and a far row on both sides; where one does not fit, try shorter and further out
    for side in (1.0, -1.0):
        for lo, hi in [(0.6, 4.0), (4.0, 9.0), (9.0, 18.0)]:
            s = rng.uniform(0, 6)
            while s < L:
                length = rng.uniform(5.0, 13.0)
                depth = rng.uniform(4.0, 9.0)
                height = rng.uniform(3.5, 6.5) if rng.random() < 0.4 else rng.uniform(6.5, 13.0)
                kind = SHED if height < 4.5 else BUILDING
                extra = [rng.uniform(1.6, 2.8), rng.uniform(2.8, 3.4), rng.uniform(0.35, 0.6), rng.integers(3)]
                color = _WALLS[rng.integers(len(_WALLS))] * rng.uniform(0.85, 1.1)
                setback = kerb + (2.6 if side < 0 else 1.8) + rng.uniform(lo, hi)
                placed = False
                for attempt in range(4):
                    placed = place_box(
                        s + length / 2,
                        side,
                        setback + 1.5 * attempt,
                        length * 0.75**attempt,
                        depth,
                        height,
                        kind,
                        color,
                        extra,
                    )
                    if placed:
                        break
                s += (length * 0.75**attempt if placed else 2.0) + rng.uniform(1.0, 6.0) / dens

    # fences and hedges in stretches, made of short straight segments that follow the curve
    for side in (1.0, -1.0):
        s = rng.uniform(0, 10)
        while s < L - 4:
            stretch = rng.uniform(6.0, 16.0)
            hedge = rng.random() < 0.4
            setback = kerb + (2.6 if side < 0 else 1.8) + rng.uniform(0.1, 0.8)
            seg = 2.0
            for a in np.arange(s, min(s + stretch, L - 1), seg):
                depth = 0.8 if hedge else 0.06
                place_box(
                    a + seg / 2,
                    side,
                    setback,
                    seg - 0.02,
                    depth,
                    1.0 if hedge else 1.1,
                    HEDGE if hedge else FENCE,
                    [0.04, 0.12, 0.04] if hedge else [0.28, 0.2, 0.12],
                    [0.14, 0, 0, 0],
                    clear=kerb + 0.8,
                )
            s += stretch + rng.uniform(8.0, 25.0) / dens

    return (
        Prims.from_rows(boxes, 6),
        Prims.from_rows(cyls, 5),
        Prims.from_rows(ells, 5),
        np.array(lamps, np.float64).reshape(-1, 3),
    )


# ----------------------------------------------------------------------------------------------- ground


def _path_coords(path: LoopPath, x: np.ndarray, y: np.ndarray, tree: cKDTree):
    """Arc length s and signed lateral distance d (left positive) of world points to the loop."""
    q = np.stack([x.ravel(), y.ravel()], axis=1)
    _, i = tree.query(q)
    P = path.xy[i]
    h = path.heading[i]
    d = (q[:, 0] - P[:, 0]) * -np.sin(h) + (q[:, 1] - P[:, 1]) * np.cos(h)
    s = i * PATH_DS_M + (q[:, 0] - P[:, 0]) * np.cos(h) + (q[:, 1] - P[:, 1]) * np.sin(h)
    return s.reshape(x.shape), d.reshape(x.shape)


def _transverse_profile(path: LoopPath, rng: np.random.Generator, res: float = 0.005):
    """1-D profiles along the loop: expansion joints (dark), crossings/stop bars (white), repair patches."""
    n = int(np.ceil(path.length / res)) + 1
    grid = np.arange(n) * res
    joint = np.zeros(n, np.float32)
    s = rng.uniform(0, 1)
    while s < path.length:
        joint[np.abs(grid - s) < 0.03] = 1.0
        s += rng.uniform(1.0, 3.0)
    # peripheral transverse bars ("optical speed bars") at the lane edges over stretches of the loop: painted,
    # irregularly spaced, they show forward motion near the robot in every light
    periph = np.zeros(n, np.float32)
    s = rng.uniform(0, 3)
    while s < path.length:
        end = s + rng.uniform(12.0, 30.0)
        while s < min(end, path.length):
            periph[(grid >= s) & (grid < s + 0.12)] = 1.0
            s += rng.uniform(0.45, 1.1)
        s = end + rng.uniform(0.5, 2.0)
    bar = np.zeros(n, np.float32)
    zebra = np.zeros(n, np.float32)
    n_cross = max(2, int(path.length // 18))
    for c in (np.arange(n_cross) + rng.uniform(0.2, 0.8)) * path.length / n_cross:
        zebra[np.abs(grid - c) < 1.2] = 1.0
        bar[np.abs(grid - (c - 1.7)) < 0.18] = 1.0
    patch = np.zeros(n, np.float32)
    s = rng.uniform(0, 3)
    while s < path.length:
        w = rng.uniform(0.6, 2.0)
        patch[(grid > s) & (grid < s + w)] = rng.choice([-1.0, 1.0]) * rng.uniform(0.4, 1.0)
        s += w + rng.uniform(2.0, 7.0)
    return grid, joint, bar, zebra, patch, periph


def build_ground(path: LoopPath, preset: Preset, rng: np.random.Generator, levels: int = 7) -> Ground:
    """Rasterise the ground: road with markings and joints, kerbs, sidewalk tiles, gravel, grass and soil."""
    texel = preset.texel_m
    lo = path.xy.min(0) - preset.margin_m
    hi = path.xy.max(0) + preset.margin_m
    W = int(np.ceil((hi[0] - lo[0]) / texel))
    H = int(np.ceil((hi[1] - lo[1]) / texel))
    tree = _kdtree(path.xy)
    nseed = int(rng.integers(1 << 30))
    grid, joint, bar, zebra, patch, periph = _transverse_profile(path, rng)
    rw = preset.road_half_width_m
    kerb = rw + 0.18
    albedo = np.empty((H, W, 3), np.uint8)
    props = np.empty((H, W, 3), np.uint8)
    # the (s, d) fields are smooth: compute them on a coarse grid and interpolate (sin/cos for the wrap of s)
    coarse = 0.125
    cW = int(np.ceil(W * texel / coarse)) + 2
    cH = int(np.ceil(H * texel / coarse)) + 2
    cx = lo[0] + (np.arange(cW) - 0.5) * coarse
    cy = lo[1] + (np.arange(cH) - 0.5) * coarse
    CX, CY = np.meshgrid(cx, cy)
    cs, cd = _path_coords(path, CX, CY, tree)
    ang = 2 * np.pi * cs / path.length
    # the low-frequency noise octaves are smooth too: evaluate them on the coarse grid as well
    fields = np.stack(
        [cd, np.cos(ang), np.sin(ang), value_noise(CX, CY, 3.0, nseed), value_noise(CX, CY, 0.7, nseed + 1)], axis=-1
    ).astype(np.float32)
    band = 256
    xs = (lo[0] + (np.arange(W) + 0.5) * texel).astype(np.float32)
    for r0 in range(0, H, band):
        r1 = min(H, r0 + band)
        ys = (lo[1] + (np.arange(r0, r1) + 0.5) * texel).astype(np.float32)
        X, Y = np.meshgrid(xs, ys)
        # bilinear lookup into the coarse fields
        mx = (X - np.float32(lo[0])) * np.float32(1 / coarse) + np.float32(0.5)
        my = (Y - np.float32(lo[1])) * np.float32(1 / coarse) + np.float32(0.5)
        f = cv2.remap(fields, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        d = f[..., 0]
        s = (np.arctan2(f[..., 2], f[..., 1]) % (2 * np.pi)) * np.float32(path.length / (2 * np.pi))
        a, p = _ground_band(
            X, Y, s, d, f[..., 3], f[..., 4], rw, kerb, texel, nseed, grid, joint, bar, zebra, patch, periph
        )
        albedo[r0:r1] = a
        props[r0:r1] = p
    alb_levels, prop_levels = [albedo], [props]
    for _ in range(levels - 1):
        alb_levels.append(cv2.pyrDown(alb_levels[-1]))
        prop_levels.append(cv2.pyrDown(prop_levels[-1]))
    return Ground(x0=float(lo[0]), y0=float(lo[1]), texel_m=texel, albedo=alb_levels, props=prop_levels)


def _ground_band(X, Y, s, d, n_big, n1, rw, kerb, texel, nseed, grid, joint, bar, zebra, patch, periph):
    f32 = np.float32
    n2 = value_noise(X, Y, 0.17, nseed + 2)
    n3 = hash01(nseed + 3, np.floor(X / 0.03), np.floor(Y / 0.03))  # fine grit
    ad = np.abs(d)
    soft = texel * 1.0
    road = _aa_band(d, rw, soft)
    kerb_m = np.clip(_aa_band(d, kerb, soft) - road, 0, 1)
    side_l = (d > 0).astype(f32)
    walk = _aa_band(d - (kerb + 0.8), 0.8, soft) * side_l
    gravel = _aa_band(d + (kerb + 1.2), 1.2, soft) * (1 - side_l)
    grass = np.clip(1 - road - kerb_m - walk - gravel, 0, 1)

    # asphalt with repair patches and expansion joints
    si = np.clip((s * (1.0 / (grid[1] - grid[0]))).astype(np.int64), 0, len(grid) - 1)
    pj = joint[si]
    pp = patch[si]
    asphalt = 0.085 + 0.035 * (n2 - 0.5) + 0.05 * (n3 - 0.5) + 0.03 * (n_big - 0.5)
    asphalt = asphalt * (1 + 0.35 * pp * (ad < rw - 0.3)) * (1 - 0.65 * pj)
    # worn asphalt: repair patches in (s, d) cells, tar-sealed cracks and stains. They are unique, high-contrast
    # and fixed to the world, so they show the along-track offset x in every condition (grit alone drowns in noise)
    cs = np.floor(s * f32(1 / 1.6))
    cd = np.floor(d * f32(1 / 1.2))
    fs = s * f32(1 / 1.6) - cs
    fd = d * f32(1 / 1.2) - cd
    a0 = 0.4 * hash01(nseed + 6, cs, cd)
    b0 = 0.4 * hash01(nseed + 7, cs, cd)
    a1 = a0 + 0.3 + 0.3 * hash01(nseed + 8, cs, cd)
    b1 = b0 + 0.3 + 0.3 * hash01(nseed + 9, cs, cd)
    inside = (hash01(nseed + 5, cs, cd) < 0.5) & (fs > a0) & (fs < a1) & (fd > b0) & (fd < b1)
    tone = np.where(inside, 0.5 + 1.1 * hash01(nseed + 10, cs, cd), f32(1.0))
    crack = np.clip(1 - np.abs(value_noise(X, Y, 0.9, nseed + 11) - 0.5) * f32(1 / 0.012), 0, 1) * (n_big > 0.35)
    stain = np.clip((value_noise(X, Y, 0.3, nseed + 12) - 0.72) * 7, 0, 1)
    asphalt = asphalt * tone * (1 - 0.65 * crack) * (1 - 0.5 * stain)
    # markings: solid edge lines, the dashed centre line the robot follows, stop bars and a zebra crossing
    edge = _aa_band(ad - (rw - 0.22), 0.06, soft)
    dash = _aa_band(d, 0.06, soft) * (np.mod(s, 1.2) < 0.6)  # period > 2x the along-track label range
    pb = bar[si] * (ad < rw - 0.3)
    pz = zebra[si] * (np.mod(d + 0.2, 0.8) < 0.4) * (ad < rw - 0.3)
    pe = periph[si] * (ad > rw - 0.85) * (ad < rw - 0.35)
    mark = np.clip(edge + dash + pb + pz + pe, 0, 1) * (0.7 + 0.3 * n2)
    # kerb stones 1 m long, sidewalk tiles 0.5 m, gravel and grass with soil patches
    kerb_c = 0.42 + 0.08 * (n2 - 0.5) - 0.25 * (np.mod(s, 1.0) < 0.03)
    tile = (np.mod(s, 0.5) < 0.02) | (np.mod(d - kerb, 0.5) < 0.02)
    walk_c = (0.3 + 0.12 * (hash01(nseed + 4, np.floor(s / 0.5), np.floor((d - kerb) / 0.5)) - 0.5)) * np.where(
        tile, 0.45, 1.0
    )
    grav_c = 0.2 + 0.16 * (n3 - 0.5) + 0.05 * (n2 - 0.5)
    soil = np.clip((n_big - 0.62) * 6, 0, 1) * grass
    veg = grass - soil
    lum = 0.6 + 0.8 * n1 * (0.7 + 0.6 * n3)

    rgb = np.zeros(X.shape + (3,), f32)
    grey = road * asphalt + kerb_m * kerb_c + walk * walk_c
    rgb += grey[..., None] * np.array([1.0, 1.0, 1.04], f32)
    rgb += (gravel * grav_c)[..., None] * np.array([1.05, 0.95, 0.8], f32)
    rgb += (veg * lum)[..., None] * np.array([0.09, 0.2, 0.05], f32)
    rgb += (soil * (0.7 + 0.6 * n2))[..., None] * np.array([0.2, 0.14, 0.08], f32)
    rgb = (
        rgb * (1 - mark[..., None])
        + (mark * road)[..., None] * np.array([0.8, 0.8, 0.78], f32)
        + (mark * (1 - road))[..., None] * rgb
    )
    # snow threshold: snow lies where the season's cover exceeds it; wheel tracks on the road stay clear
    tracks = _aa_band(ad - 0.65, 0.22, 0.1) * road
    snowf = (
        road * (0.88 + 0.12 * n1)
        + kerb_m * 0.45
        + walk * (0.45 + 0.25 * n1)
        + gravel * (0.3 + 0.3 * n2)
        + grass * (0.12 + 0.35 * n1)
    )
    snowf = np.where(ad > rw - 0.4, np.minimum(snowf, 0.55 + 0.2 * n2), snowf) * (1 - tracks) + tracks * 1.2
    albedo = np.clip(rgb * 255 + 0.5, 0, 255).astype(np.uint8)
    props = np.stack([veg * 255, np.clip(snowf / 1.2, 0, 1) * 255, mark * road * 255], axis=-1)
    return albedo, np.clip(props + 0.5, 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------------- the world


def build_world(preset: Preset, seed: int) -> World:
    """The static world of (preset, seed): loop, objects, ground texture and distant skyline."""
    rng = np.random.default_rng([seed, 7])
    path = make_path(preset.path_length_m, preset.path_aspect, rng)
    boxes, cyls, ells, lamps = build_objects(path, preset, np.random.default_rng([seed, 11]))
    ground = build_ground(path, preset, np.random.default_rng([seed, 13]))
    srng = np.random.default_rng([seed, 17])
    skyline = np.stack(
        [
            srng.uniform(0.2, 1.0, 8) / np.arange(1, 9) ** 0.7,
            srng.uniform(0, 2 * np.pi, 8),
            srng.uniform(0.3, 1.0, 8),
            srng.uniform(0, 2 * np.pi, 8),
        ]
    )
    return World(
        preset=preset,
        seed=seed,
        path=path,
        boxes=boxes,
        cylinders=cyls,
        ellipsoids=ells,
        lamps=lamps,
        ground=ground,
        skyline=skyline,
        terrain=None
        if preset.nuisances.body_motion is None
        else nuisances.make_terrain(preset.nuisances.body_motion, seed),
    )


def all_keyframes(world: World) -> list[Keyframes]:
    """Every run's keyframes, run 0 (teach) first."""
    return [run_keyframes(world.path, world.preset, spec, r, world.seed) for r, spec in enumerate(world.preset.runs)]
