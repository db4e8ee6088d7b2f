"""The stereo renderer: vectorised ray casting of the ground, boxes, cylinders and ellipsoids with a depth buffer,
then deferred lighting (sun, sky, headlights, street lamps), fog, lens flare, the nuisances a preset turns on
(movers, motion blur, lens dirt) and a sensor model.

Left and right images are cast from their true camera centres: the ground from per-camera tables while the rig
stands on the plane z = 0, per frame for any pose (body_motion: pitch, roll, a terrain). No file I/O here; no
per-pixel Python loops.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from ... import geometry
from . import movers, nuisances
from .conditions import Look, make_look, run_objects
from .world import (
    BUILDING,
    BUSH,
    CAR,
    CROWN,
    FENCE,
    HEAD,
    LAMP,
    PERSON,
    PLAIN,
    POLE,
    SHED,
    Prims,
    World,
    _kdtree,
    hash01,
    run_keyframes,
)

# Left-camera-from-vehicle transform of the real rig (docs/data.md): 1.5 m up, pitched down ~19 degrees.
T_S_V = np.array(
    [
        [0.000796327, -1.0, 0.0, 0.119873],
        [-0.330472, -0.000263164, -0.943816, 1.49473],
        [0.943815, 0.000751586, -0.330472, 0.354804],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
F_512_PX = 388.0
BASELINE_M = 0.24
NEAR_M = 0.05
f32 = np.float32


@dataclass(frozen=True)
class Rig:
    """A rectified stereo pair: pinhole (f, cu, cv) for both, right camera `baseline_m` along the left's +x."""

    width: int
    height: int
    f: float
    cu: float
    cv: float
    baseline_m: float = BASELINE_M

    @property
    def T_s_v(self) -> np.ndarray:
        return T_S_V.copy()

    def T_cam_v(self, side: str) -> np.ndarray:
        """T_c_v for side 'left' (T_s_v) or 'right' (a point's x is baseline_m smaller in the right camera)."""
        T = T_S_V.copy()
        if side == "right":
            T[0, 3] -= self.baseline_m
        return T

    def as_json(self) -> dict:
        return {
            "width": self.width,
            "height": self.height,
            "f": self.f,
            "cu": self.cu,
            "cv": self.cv,
            "baseline_m": self.baseline_m,
        }


def make_rig(width: int, height: int) -> Rig:
    """The real rig's optics scaled to width x height (f = 388 px at 512 wide), principal point at the centre."""
    return Rig(width=width, height=height, f=F_512_PX * width / 512.0, cu=width / 2.0, cv=height / 2.0)


@dataclass(frozen=True)
class Frame:
    """What a keyframe's image depends on beside its pose, for the nuisances that a preset turns on."""

    t_s: float = 0.0  # time since the run's first keyframe
    twist: np.ndarray | None = None  # [6] body velocity (vx, vy, vz m/s, wx, wy, wz rad/s) in the vehicle frame


# ----------------------------------------------------------------------------------------------- per-camera tables


class _Camera:
    """Per-pixel tables of one camera of the rig: ray directions, and where each pixel meets the flat ground
    in the vehicle frame (fixed, since the vehicle stands on the ground plane), with a mip level per row."""

    def __init__(self, rig: Rig, side: str, n_levels: int, texel_m: float):
        H, W = rig.height, rig.width
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        dcam = np.stack([(u - rig.cu) / rig.f, (v - rig.cv) / rig.f, np.ones_like(u)])  # z = 1: t is the depth
        self.dcam = dcam.astype(f32)
        self.dnorm = np.sqrt((dcam**2).sum(0)).astype(f32)
        self.dunit = (dcam / self.dnorm).astype(f32)
        self.T_c_v = rig.T_cam_v(side)
        self.T_v_c = geometry.invert(self.T_c_v)
        R, c = self.T_v_c[:3, :3], self.T_v_c[:3, 3]
        dv = np.einsum("ij,jhw->ihw", R, dcam)
        down = dv[2] < -1e-6
        t = np.where(down, -c[2] / np.where(down, dv[2], -1.0), np.inf)
        tt = np.where(down, t, 0.0)
        self.gx = np.where(down, c[0] + tt * dv[0], 1e7).astype(f32)
        self.gy = np.where(down, c[1] + tt * dv[1], 1e7).astype(f32)
        self.ground_t = t.astype(f32)
        norm = np.sqrt((dv**2).sum(0))
        sin_graze = np.where(down, -dv[2] / norm, 1.0)
        fp = tt * norm / rig.f / np.sqrt(np.maximum(sin_graze, 1e-4))
        col = W // 2
        lev = np.where(down[:, col], np.round(np.log2(np.maximum(fp[:, col], 1e-9) / texel_m) - 0.2), n_levels - 1)
        lev = np.clip(lev, 0, n_levels - 1).astype(int)
        lev = np.maximum.accumulate(lev[::-1])[::-1]  # coarser toward the horizon, so bands are contiguous
        first = int(np.argmax(down.any(1))) if down.any() else H
        self.bands = []
        r = first
        while r < H:
            r1 = r
            while r1 < H and lev[r1] == lev[r]:
                r1 += 1
            self.bands.append((int(lev[r]), r, r1))
            r = r1
        yy, xx = np.mgrid[0:H, 0:W].astype(f32)
        self.xx, self.yy = xx, yy


# ----------------------------------------------------------------------------------------------- scene of a run


_BOX_EDGES = np.array([[0, 1], [1, 3], [3, 2], [2, 0], [4, 5], [5, 7], [7, 6], [6, 4], [0, 4], [1, 5], [2, 6], [3, 7]])


def _corners_from_aabb(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """[n,8,3] corners of axis-aligned boxes; bit i of the corner index selects hi on axis i."""
    k = np.arange(8)
    sel = np.stack([(k >> 0) & 1, (k >> 1) & 1, (k >> 2) & 1], axis=1).astype(bool)
    return np.where(sel[None], hi[:, None, :], lo[:, None, :])


@dataclass
class RunScene:
    """The world as one run sees it: objects after the run's changes, lighting, and the ground texture with the
    run's season, snow and sun shadows baked in (RGB + aux: retroreflectance at night, sunlit fraction by day)."""

    run: int
    look: Look
    boxes: Prims
    cylinders: Prims
    ellipsoids: Prims
    corners: list[np.ndarray]  # per primitive type, [n,8,3] bounding-box corners
    ground: list[np.ndarray]  # mip levels of [H,W,4] uint8
    aux_objects: float  # the aux value of object pixels (no paint, no cast shadow)
    movers: movers.MoverPlan | None = None  # the movers nuisance: what moves during the run
    lens: dict | None = None  # the lens_dirt nuisance: side -> nuisances.LensPlan


def _prim_corners(boxes: Prims, cyls: Prims, ells: Prims) -> list[np.ndarray]:
    """Per primitive type, [n,8,3] corners of each primitive's axis-aligned bounding box."""
    corners = _flat_corners(boxes, cyls, ells)
    for i, p in enumerate((boxes, cyls, ells)):
        if p.z0 is not None:
            corners[i] = corners[i] + np.stack([0 * p.z0, 0 * p.z0, p.z0], 1)[:, None, :]
    return corners


def _flat_corners(boxes: Prims, cyls: Prims, ells: Prims) -> list[np.ndarray]:
    corners = []
    g = boxes.geom
    r = np.hypot(g[:, 3], g[:, 4])
    corners.append(
        _corners_from_aabb(
            np.stack([g[:, 0] - r, g[:, 1] - r, 0 * r], 1), np.stack([g[:, 0] + r, g[:, 1] + r, 2 * g[:, 5]], 1)
        )
    )
    g = cyls.geom
    corners.append(
        _corners_from_aabb(
            np.stack([g[:, 0] - g[:, 2], g[:, 1] - g[:, 2], g[:, 3]], 1),
            np.stack([g[:, 0] + g[:, 2], g[:, 1] + g[:, 2], g[:, 4]], 1),
        )
    )
    g = ells.geom
    corners.append(
        _corners_from_aabb(
            np.stack([g[:, 0] - g[:, 3], g[:, 1] - g[:, 3], g[:, 2] - g[:, 4]], 1),
            np.stack([g[:, 0] + g[:, 3], g[:, 1] + g[:, 3], g[:, 2] + g[:, 4]], 1),
        )
    )
    return corners


def make_run_scene(world: World, run: int) -> RunScene:
    spec = world.preset.runs[run]
    look = make_look(spec, run, world.seed)
    boxes, cyls, ells = run_objects(world, run)
    if world.terrain is not None:
        boxes, cyls, ells = _on_ground(world.terrain, boxes, cyls, ells)
    corners = _prim_corners(boxes, cyls, ells)
    plan, lens = None, None
    nz = world.preset.nuisances
    if nz.movers is not None or nz.lens_dirt is not None:
        kf = run_keyframes(world.path, world.preset, spec, run, world.seed)
        t_s = (kf.t_ns - kf.t_ns[0]) * 1e-9
        if nz.movers is not None:
            plan = movers.plan(nz.movers, world.preset.road_half_width_m, world.path.length, kf.s, t_s, world.seed, run)
        if nz.lens_dirt is not None:
            lens = {
                side: nuisances.lens_plan(nz.lens_dirt, look.snowing, float(t_s[-1]), world.seed, run, i)
                for i, side in enumerate(("left", "right"))
            }
    shadow, scale = _shadow_raster(world, look, boxes, cyls, ells)
    ground = _run_ground(world, look, shadow, scale)
    return RunScene(
        run=run,
        look=look,
        boxes=boxes,
        cylinders=cyls,
        ellipsoids=ells,
        corners=corners,
        ground=ground,
        aux_objects=0.0 if look.headlights > 0 else 1.0,
        movers=plan,
        lens=lens,
    )


def _concat(a: Prims, b: Prims) -> Prims:
    out = Prims(*(np.concatenate([getattr(a, k), getattr(b, k)]) for k in ("geom", "kind", "color", "seed", "extra")))
    if a.z0 is not None or b.z0 is not None:
        out.z0 = np.concatenate([np.zeros(len(p)) if p.z0 is None else p.z0 for p in (a, b)])
    return out


def _on_ground(terrain, boxes: Prims, cyls: Prims, ells: Prims) -> tuple[Prims, Prims, Prims]:
    """The primitives standing on `terrain`: a box on the lowest ground under its footprint (so that no side
    floats), a trunk, pole, crown or bush on the ground at its centre."""
    g = boxes.geom
    c, s = np.cos(g[:, 2]), np.sin(g[:, 2])
    low = np.full(len(g), np.inf)
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        x = g[:, 0] + c * sx * g[:, 3] - s * sy * g[:, 4]
        y = g[:, 1] + s * sx * g[:, 3] + c * sy * g[:, 4]
        low = np.minimum(low, terrain.height(x, y))
    out = []
    for p, z0 in ((boxes, low), (cyls, terrain.height(cyls.geom[:, 0], cyls.geom[:, 1]))):
        out.append(replace(p, z0=np.asarray(z0, np.float64)))
    out.append(replace(ells, z0=np.asarray(terrain.height(ells.geom[:, 0], ells.geom[:, 1]), np.float64)))
    return tuple(out)


GRASS_REF = np.array([0.09, 0.2, 0.05], f32)  # the grass colour the world's ground raster was painted with


def _run_ground(world: World, look: Look, shadow, scale: int) -> list[np.ndarray]:
    gr = world.ground
    A = gr.albedo[0]
    P = gr.props[0]
    H, W = A.shape[:2]
    out = np.empty((H, W, 4), np.uint8)
    ratio = (look.grass_rgb / GRASS_REF).astype(f32) - 1
    band = 512
    for r0 in range(0, H, band):
        r1 = min(H, r0 + band)
        a = A[r0:r1].astype(f32)
        veg = P[r0:r1, :, 0].astype(f32) * f32(1 / 255.0)
        a *= 1 + veg[..., None] * ratio
        if look.snow_cover > 0:
            snowf = P[r0:r1, :, 1].astype(f32) * f32(1.2 / 255.0)
            snow = np.clip((look.snow_cover - snowf) * 8.0, 0, 1)
            a += snow[..., None] * (f32(0.85 * 255) - a)
        out[r0:r1, :, :3] = np.clip(a + 0.5, 0, 255).astype(np.uint8)
    if look.headlights > 0:
        out[..., 3] = P[..., 2]
    elif shadow is not None:
        up = cv2.resize(shadow, (shadow.shape[1] * scale, shadow.shape[0] * scale), interpolation=cv2.INTER_LINEAR)
        out[..., 3] = up[:H, :W]
    else:
        out[..., 3] = 255
    levels = [out]
    for _ in range(len(gr.albedo) - 1):
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


def _shadow_raster(world: World, look: Look, boxes: Prims, cyls: Prims, ells: Prims):
    """Ground shadows of every object for this run's sun, drawn as polygons on a coarse copy of the ground grid."""
    if look.sun_rgb.max() <= 0 or look.sun_dir[2] <= 0.02:
        return None, 1
    gr = world.ground
    scale = max(1, int(round(0.06 / gr.texel_m)))
    H, W = gr.albedo[0].shape[:2]
    Hs, Ws = (H + scale - 1) // scale, (W + scale - 1) // scale
    res = gr.texel_m * scale
    shade = np.zeros((Hs, Ws), np.uint8)
    # a point at height z casts its shadow displaced by -z * (sun_xy / sun_z)
    push = -look.sun_dir[:2] / max(look.sun_dir[2], 0.05)

    def px(pts):
        return np.round(((np.asarray(pts) - [gr.x0, gr.y0]) / res - 0.5) * 16).astype(np.int32)

    for cx, cy, yaw, hx, hy, hz in boxes.geom:
        c, s = np.cos(yaw), np.sin(yaw)
        loc = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
        foot = np.stack([cx + c * loc[:, 0] - s * loc[:, 1], cy + s * loc[:, 0] + c * loc[:, 1]], 1)
        hull = cv2.convexHull(px(np.concatenate([foot, foot + push * 2 * hz])))
        cv2.fillConvexPoly(shade, hull, 255, lineType=cv2.LINE_AA, shift=4)
    for cx, cy, r, z0, z1 in cyls.geom:
        a, b = px([[cx, cy]])[0], px(np.array([[cx, cy]]) + push * z1)[0]
        cv2.line(
            shade,
            (int(a[0]), int(a[1])),
            (int(b[0]), int(b[1])),
            255,
            thickness=max(1, int(round(2 * r / res))),
            lineType=cv2.LINE_AA,
            shift=4,
        )
    sun_az = float(np.degrees(np.arctan2(push[1], push[0])))
    horiz = float(np.hypot(*look.sun_dir[:2]))
    for (cx, cy, cz, rxy, rz), kind in zip(ells.geom, ells.kind):
        if kind == LAMP:
            continue
        c = px(np.array([[cx, cy]]) + push * cz)[0]
        long = np.hypot(rxy, rz * horiz / max(look.sun_dir[2], 0.05))
        axes = (int(round(long / res * 16)), int(round(rxy / res * 16)))
        colour = int(255 * (1 - 0.7 * look.crown_holes))
        cv2.ellipse(shade, (int(c[0]), int(c[1])), axes, sun_az, 0, 360, colour, -1, cv2.LINE_AA, 4)
    shade = cv2.GaussianBlur(shade, (0, 0), 0.7)
    return (255 - shade).astype(np.uint8), scale


# ----------------------------------------------------------------------------------------------- primitives
# Each returns None (nothing visible) or (mask of the pixel rectangle that this primitive wins in the depth test,
# then per won pixel: depth t, normal (3,n), albedo (3,n), emissive (3,n) or None, snow threshold). Textures are
# computed only on won pixels. Inputs: the ray origin O, the direction planes and the depth buffer of the rectangle.


def _col(rgb) -> np.ndarray:
    return np.asarray(rgb, f32)[:, None]


def _shade_box(kind, g, color, seed, extra, look: Look, O, Dx, Dy, Dz, tz):
    cx, cy, yaw, hx, hy, hz = (float(v) for v in g)
    c, s = f32(np.cos(yaw)), f32(np.sin(yaw))
    ox, oy, oz = O[0] - cx, O[1] - cy, O[2] - hz
    lo = (f32(c * ox + s * oy), f32(-s * ox + c * oy), f32(oz))
    ld = (c * Dx + s * Dy, -s * Dx + c * Dy, Dz)
    half = (hx, hy, hz)
    tn_ax, tf, tn = [], None, None
    for k in range(3):
        inv = 1.0 / np.where(np.abs(ld[k]) < 1e-7, f32(1e-7), ld[k])
        a = (-half[k] - lo[k]) * inv
        b = (half[k] - lo[k]) * inv
        n_k = np.minimum(a, b)
        tn_ax.append(n_k)
        tn = n_k if tn is None else np.maximum(tn, n_k)
        tf = np.maximum(a, b) if tf is None else np.minimum(tf, np.maximum(a, b))
    m = (tf >= tn) & (tn > NEAR_M) & (tn < tz)
    if not m.any():
        return None
    t = tn[m]
    ldm = [d[m] for d in ld]
    ax0 = t == tn_ax[0][m]
    ax1 = (t == tn_ax[1][m]) & ~ax0
    roof = ~ax0 & ~ax1
    px = lo[0] + t * ldm[0]
    py = lo[1] + t * ldm[1]
    pz = lo[2] + t * ldm[2]
    nlx = np.where(ax0, -np.sign(ldm[0]), 0).astype(f32)
    nly = np.where(ax1, -np.sign(ldm[1]), 0).astype(f32)
    normal = np.stack([c * nlx - s * nly, s * nlx + c * nly, roof.astype(f32)])
    u = np.where(ax0, py + hy, px + hx)
    v = pz + hz
    face = np.where(ax0, 1 + (nlx > 0), np.where(ax1, 3 + (nly > 0), 0))
    col = _col(color)
    emis = None
    snowf = f32(2.0)
    seed = int(seed)
    if kind in (BUILDING, SHED):
        sp, fh, ww = float(extra[0]), float(extra[1]), float(extra[2])
        cu = u / sp
        ci = np.floor(cu)
        fu = cu - ci
        cj = np.floor(v / fh)
        fv = v / fh - cj
        top = v < 2 * hz - 0.5
        win = (np.abs(fu - 0.5) < ww / 2) & (fv > 0.3) & (fv < 0.82) & top
        frame = (np.abs(fu - 0.5) < ww / 2 + 0.06) & (fv > 0.25) & (fv < 0.87) & ~win & top
        door = (cj == 0) & (hash01(seed, ci, face) < 0.3) & (np.abs(fu - 0.5) < 0.22) & (v < 2.2)
        panel = 0.8 + 0.35 * hash01(seed + 1, np.floor(u / 0.9), np.floor(v / 0.7), face)
        slab = (fv < 0.05) & (cj > 0)
        wall = col * np.where(slab, f32(0.55), panel)
        glass = _col([0.03, 0.04, 0.06]) * (1 + hash01(seed + 2, ci, cj, face))
        alb = np.where(win, glass, np.where(frame, f32(0.6), wall))
        alb = np.where(door, _col([0.12, 0.07, 0.04]), alb)
        alb = np.where(roof, _col([0.12, 0.11, 0.11]), alb)
        if look.window_lit_p > 0:
            hl = hash01(seed + 3, ci, cj, face)
            lit = win & ~door & ~roof & (hl < look.window_lit_p)
            if lit.any():
                emis = np.where(lit, _col(look.window_rgb) * (0.5 + 1.2 * hl / look.window_lit_p), f32(0))
        snowf = np.where(roof, f32(0.15), f32(2.0))
    elif kind == CAR:
        Hc = 2 * hz
        band = (v > 0.55 * Hc) & (v < 0.93 * Hc)
        cabin = band & ((~ax0 & ~roof & (u > 0.5 * hx) & (u < 1.6 * hx)) | ax0)
        wheel = (v < 0.36) & ax1 & ((np.abs(u - 0.8) < 0.36) | (np.abs(u - (2 * hx - 0.8)) < 0.36))
        alb = np.where(cabin, _col([0.02, 0.025, 0.03]), col)
        alb = np.where(wheel | (v < 0.2), f32(0.02), alb)
        snowf = np.where(roof, f32(0.25), f32(2.0))
    elif kind == FENCE:
        picket = np.mod(u, 0.14) < 0.08
        keep = picket | (np.abs(v - 0.25) < 0.05) | (np.abs(v - 0.95) < 0.05) | ~ax1
        keep &= v < np.where(picket, f32(1.1), f32(1.0))
        if not keep.any():
            return None
        m[m] = keep  # see through the gaps between pickets
        t, normal, u = t[keep], normal[:, keep], u[keep]
        alb = col * (0.8 + 0.4 * hash01(seed, np.floor(u / 0.14)))
    elif kind == PLAIN:
        alb = col
    else:  # HEDGE
        h = hash01(seed, np.floor(px * 7.0), np.floor(py * 7.0), np.floor(pz * 7.0))
        alb = col * (0.5 + 1.0 * h)
        snowf = np.where(roof, f32(0.2), f32(0.7) + 0.3 * h)
    return m, t, normal, np.broadcast_to(alb, normal.shape), emis, snowf


def _shade_cylinder(kind, g, color, seed, look: Look, O, Dx, Dy, Dz, tz):
    cx, cy, r, z0, z1 = (float(v) for v in g)
    ox, oy = f32(O[0] - cx), f32(O[1] - cy)
    a = Dx * Dx + Dy * Dy
    b = 2 * (ox * Dx + oy * Dy)
    c = ox * ox + oy * oy - r * r
    disc = b * b - 4 * a * c
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * np.maximum(a, f32(1e-9)))
    z = O[2] + t * Dz
    m = (disc > 0) & (t > NEAR_M) & (z >= z0) & (z <= z1) & (t < tz)
    if not m.any():
        return None
    t, z = t[m], z[m]
    px = ox + t * Dx[m]
    py = oy + t * Dy[m]
    normal = np.stack([px / r, py / r, np.zeros_like(px)])
    col = _col(color)
    if kind == POLE:
        alb = np.where(z < 0.4, f32(0.08), col)
    elif kind == PERSON:
        alb = np.where(z < z0 + 0.45 * (z1 - z0), _col([0.05, 0.05, 0.07]), col)  # trousers, then the jacket
    else:
        alb = col * (0.6 + 0.8 * hash01(int(seed), np.floor(np.arctan2(py, px) * 3), np.floor(z * 2.5)))
    return m, t, normal, np.broadcast_to(alb, normal.shape), None, f32(2.0)


def _shade_ellipsoid(kind, g, color, seed, look: Look, O, Dx, Dy, Dz, tz):
    cx, cy, cz, rxy, rz = (float(v) for v in g)
    o = (f32((O[0] - cx) / rxy), f32((O[1] - cy) / rxy), f32((O[2] - cz) / rz))
    d = (Dx * f32(1 / rxy), Dy * f32(1 / rxy), Dz * f32(1 / rz))
    a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    b = 2 * (d[0] * o[0] + d[1] * o[1] + d[2] * o[2])
    c = o[0] * o[0] + o[1] * o[1] + o[2] * o[2] - 1
    disc = b * b - 4 * a * c
    sq = np.sqrt(np.maximum(disc, 0))
    t0 = (-b - sq) / (2 * a)
    t1 = (-b + sq) / (2 * a)
    m = (disc > 0) & (t1 > NEAR_M) & (np.where(t0 > NEAR_M, t0, t1) < tz)
    if not m.any():
        return None
    t0, t1 = t0[m], t1[m]
    dm = [dk[m] for dk in d]
    t = np.where(t0 > NEAR_M, t0, t1)
    p = [o[k] + t * dm[k] for k in range(3)]
    emis = None
    snowf = f32(2.0)
    if kind == LAMP:
        alb = np.full((3, len(t)), 0.3, f32)
        if look.lamps > 0:
            emis = np.broadcast_to(_col(look.lamp_rgb * look.lamps * 0.4), alb.shape)
    elif kind == HEAD:
        alb = np.broadcast_to(_col(color), (3, len(t)))
    else:
        # leaves: a cell pattern in the crown's own frame; holes let the ray reach the back or pass through
        sc = 5.0 if kind == CROWN else 4.0
        h = hash01(int(seed), np.floor(p[0] * sc), np.floor(p[1] * sc), np.floor(p[2] * sc))
        holes = look.crown_holes
        hole = h < holes
        if hole.any():
            pb = [o[k] + t1 * dm[k] for k in range(3)]
            hb = hash01(int(seed), np.floor(pb[0] * sc), np.floor(pb[1] * sc), np.floor(pb[2] * sc))
            back = hole & (t0 > NEAR_M) & (hb >= holes)
            keep = ~hole | back
            if not keep.any():
                return None
            t = np.where(back, t1, t)
            p = [np.where(back, pb[k], p[k]) for k in range(3)]
            h = np.where(back, hb, h)
            m[m] = keep
            t, h, p = t[keep], h[keep], [pk[keep] for pk in p]
        shade = (h - holes) / max(1e-3, 1 - holes)
        alb = _col(look.crown_rgb) * (0.5 + 0.9 * shade) * f32(0.8 if kind == BUSH else 1.0)
        snowf = (0.35 + 0.5 * h).astype(f32)
    n = np.stack([p[0] / rxy, p[1] / rxy, p[2] / rz])
    normal = n / np.maximum(np.sqrt((n * n).sum(0)), f32(1e-6))
    return m, t, normal.astype(f32), np.broadcast_to(alb, normal.shape), emis, snowf


# ----------------------------------------------------------------------------------------------- the renderer


class Renderer:
    """Renders stereo keyframes of one world with one rig. Build once per process; `render_stereo` per keyframe."""

    def __init__(self, world: World, rig: Rig):
        self.world = world
        self.rig = rig
        self._path_tree = None  # a KD-tree of the loop, for the movers nuisance
        # body_motion: the camera leaves the pose the per-camera ground tables are for; cast the ground per frame
        self._any_pose = world.preset.nuisances.body_motion is not None
        n_lev = len(world.ground.albedo)
        self.cams = {side: _Camera(rig, side, n_lev, world.ground.texel_m) for side in ("left", "right")}
        far = world.ground.albedo[-1].reshape(-1, 3).mean(0)
        self._far = (float(far[0]), float(far[1]), float(far[2]), 255.0)
        H, W = rig.height, rig.width
        # a fixed field of sensor noise; each image reads it at a random offset (cheaper than fresh draws)
        self._noise = np.random.default_rng(12345).standard_normal((3, H + 64, W + 64), dtype=f32)
        r2 = ((self.cams["left"].xx - W / 2) ** 2 + (self.cams["left"].yy - H / 2) ** 2) / ((W / 2) ** 2 + (H / 2) ** 2)
        self._vignette = (1 - 0.3 * r2).astype(f32)
        # the distant hills' elevation (rad) as a table over azimuth
        az = np.linspace(-np.pi, np.pi, 8192, endpoint=False)[:, None]
        k = np.arange(1, 9)[None]
        sl = world.skyline
        self._skyline = np.deg2rad(
            1.2
            + 2.2 * (sl[0][None] * np.sin(k * az + sl[1][None])).sum(1)
            + 0.6 * (sl[2][None] * np.sin(3 * k * az + sl[3][None])).sum(1) / 8
        ).astype(f32)

    def render_stereo(
        self, scene: RunScene, T_w_v: np.ndarray, frame_seed, frame: Frame | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(left, right) RGB uint8 images of the rig at vehicle pose T_w_v; sensor noise drawn from frame_seed.
        `frame` (the keyframe's time and motion) feeds the nuisances the world's preset turns on."""
        rng = np.random.default_rng(frame_seed)
        scene = self._with_movers(scene, T_w_v, frame)
        left = self.sensor(scene.look, self._frame_radiance(scene, T_w_v, "left", frame), rng)
        right = self.sensor(scene.look, self._frame_radiance(scene, T_w_v, "right", frame), rng)
        return left, right

    def _with_movers(self, scene: RunScene, T_w_v: np.ndarray, frame: Frame | None) -> RunScene:
        """The scene with the movers of the frame's instant, nearest first while together they cover no more than
        the option's share of either image (counted against the bare ground: buildings in front only cover less)."""
        if scene.movers is None or frame is None:
            return scene
        budget = self.world.preset.nuisances.movers.max_cover * self.rig.width * self.rig.height
        if self._path_tree is None:
            self._path_tree = _kdtree(self.world.path.xy)
        parts = movers.at(scene.movers, self.world.path, frame.t_s, self._path_tree, self.world.kerb_m)
        if not parts:
            return scene
        cams = []
        for side in ("left", "right"):
            cam = self.cams[side]
            T_w_c = T_w_v @ cam.T_v_c
            R = T_w_c[:3, :3].astype(f32)
            D = [R[i, 0] * cam.dcam[0] + R[i, 1] * cam.dcam[1] + R[i, 2] for i in range(3)]
            ground_t = self._ground_hit(T_w_c[:3, 3], D)[0] if self._any_pose else cam.ground_t
            cams.append((T_w_c, D, ground_t, np.zeros(ground_t.shape, bool)))
        gb = np.zeros((11,) + cams[0][2].shape, f32)
        rows = ([], [], [])
        boxes = np.stack([p[1] for p in parts])
        view = self.world.preset.view_dist_m
        seen = np.zeros(len(parts), bool)
        for T_w_c, *_ in cams:
            seen |= _project_rects(boxes, geometry.invert(T_w_c), self.rig, T_w_c[:3, 3], view)[:, 0] >= 0
        near_first = np.argsort(np.linalg.norm(boxes.mean(1)[:, :2] - T_w_v[:2, 3], axis=1))
        for i in near_first[seen[near_first]]:
            _, _, *prims = parts[i]
            new = [Prims.from_rows(r, n) for r, n in zip(prims, (6, 5, 5))]
            if self.world.terrain is not None:
                new = list(_on_ground(self.world.terrain, *new))
            alone = replace(scene, boxes=new[0], cylinders=new[1], ellipsoids=new[2], corners=_prim_corners(*new))
            masks = []
            for T_w_c, D, ground_t, covered in cams:
                t = ground_t.copy()
                self._objects(alone, T_w_c, T_w_c[:3, 3], D, t, gb)
                masks.append(covered | (t < ground_t))
            if any(m.sum() > budget for m in masks):
                continue
            for (*_, covered), m in zip(cams, masks):
                covered |= m
            for acc, p in zip(rows, prims):
                acc += p
        if not any(rows):
            return scene
        new = [Prims.from_rows(r, n) for r, n in zip(rows, (6, 5, 5))]
        if self.world.terrain is not None:
            new = list(_on_ground(self.world.terrain, *new))
        return replace(
            scene,
            boxes=_concat(scene.boxes, new[0]),
            cylinders=_concat(scene.cylinders, new[1]),
            ellipsoids=_concat(scene.ellipsoids, new[2]),
            corners=[np.concatenate([a, b]) for a, b in zip(scene.corners, _prim_corners(*new))],
        )

    def _frame_radiance(self, scene: RunScene, T_w_v: np.ndarray, side: str, frame: Frame | None) -> np.ndarray:
        rad, depth = self._radiance(scene, T_w_v, side)
        blur = self.world.preset.nuisances.motion_blur
        if blur is not None and frame is not None and frame.twist is not None:
            cam, rig = self.cams[side], self.rig
            rad = nuisances.motion_blur(
                rad,
                depth,
                cam.dcam,
                rig.f,
                rig.cu,
                rig.cv,
                cam.T_c_v,
                frame.twist,
                nuisances.exposure_s(blur, scene.look.exposure),
                blur.readout_ms * 1e-3,
                blur.samples,
            )
        if scene.lens is not None and frame is not None:
            rad = nuisances.lens(rad, scene.lens[side], frame.t_s)
        return rad

    # -- geometry

    def depth(self, scene: RunScene, T_w_v: np.ndarray, side: str = "left") -> np.ndarray:
        """True depth (m, along the optical axis) [H,W] float32 of camera `side` at vehicle pose T_w_v; inf on sky."""
        cam = self.cams[side]
        T_w_c = T_w_v @ cam.T_v_c
        R = T_w_c[:3, :3].astype(f32)
        D = [R[i, 0] * cam.dcam[0] + R[i, 1] * cam.dcam[1] + R[i, 2] for i in range(3)]
        t = self._ground_hit(T_w_c[:3, 3], D)[0] if self._any_pose else cam.ground_t.copy()
        self._objects(scene, T_w_c, T_w_c[:3, 3], D, t, np.zeros((11,) + t.shape, f32))
        return t

    def radiance(self, scene: RunScene, T_w_v: np.ndarray, side: str) -> np.ndarray:
        """Linear radiance planes [3,H,W] float32 seen by camera `side` of the rig at vehicle pose T_w_v."""
        return self._radiance(scene, T_w_v, side)[0]

    def _radiance(self, scene: RunScene, T_w_v: np.ndarray, side: str) -> tuple[np.ndarray, np.ndarray]:
        """(radiance [3,H,W], depth [H,W], inf on sky) of camera `side` at vehicle pose T_w_v."""
        cam = self.cams[side]
        T_w_c = T_w_v @ cam.T_v_c
        R = T_w_c[:3, :3].astype(f32)
        O = T_w_c[:3, 3]
        dx, dy = cam.dcam[0], cam.dcam[1]
        D = [R[i, 0] * dx + R[i, 1] * dy + R[i, 2] for i in range(3)]
        t = cam.ground_t.copy()
        H, W = t.shape
        # G-buffer planes: normal 0-2, albedo 3-5, emissive 6-8, snow threshold 9, aux 10 (paint / sunlit)
        gb = np.zeros((11, H, W), f32)
        gb[2] = 1.0
        gb[9] = 2.0
        if self._any_pose:
            t = self._ground_any(scene, O, D, cam, gb)
        else:
            self._ground(scene, T_w_v, cam, gb)
        self._objects(scene, T_w_c, O, D, t, gb)
        return self._shade(scene, T_w_v, T_w_c, O, D, t, gb, cam), t

    def _ground_hit(self, O: np.ndarray, D: list[np.ndarray]):
        """(depth [H,W], inf where the ray misses, and the hit's x, y) of rays O + t D (D with camera z = 1) on the
        world's ground: the plane z = 0 or the terrain (Newton's method on the height along each ray)."""
        Dz = D[2]
        down = Dz < -1e-6
        terrain = self.world.terrain
        h0 = 0.0 if terrain is None else float(terrain.height(O[0], O[1]))
        t = np.where(down, (f32(O[2] - h0)) / np.where(down, -Dz, f32(1)), f32(np.inf))
        tt = np.where(down, t, f32(0))
        if terrain is not None:
            for _ in range(6):
                x, y = f32(O[0]) + tt * D[0], f32(O[1]) + tt * D[1]
                gx, gy = terrain.gradient(x, y)
                f = f32(O[2]) + tt * Dz - terrain.height(x, y)
                slope = Dz - gx * D[0] - gy * D[1]  # d f / d t: negative while the ray comes down onto the ground
                tt = tt - f / np.minimum(slope, f32(-1e-6))
            x, y = f32(O[0]) + tt * D[0], f32(O[1]) + tt * D[1]
            f = f32(O[2]) + tt * Dz - terrain.height(x, y)
            down &= (tt > 0) & (np.abs(f) < 1e-3)
            t = np.where(down, tt, f32(np.inf)).astype(f32)
        tt = np.where(down, t, f32(0))
        return t, f32(O[0]) + tt * D[0], f32(O[1]) + tt * D[1], down

    def _ground_any(self, scene: RunScene, O: np.ndarray, D: list[np.ndarray], cam: _Camera, gb: np.ndarray):
        """The ground seen from any camera pose (`_ground`'s tables hold for the rig on the plane only): its depth
        [H,W] (inf where no ray meets it), texture and normal into the G-buffer, each pixel at its own mip level."""
        gr = self.world.ground
        t, x, y, hit = self._ground_hit(O, D)
        terrain = self.world.terrain
        if terrain is not None:
            gx, gy = terrain.gradient(x, y)
            n = np.sqrt(gx * gx + gy * gy + 1)
            gb[0], gb[1], gb[2] = np.where(hit, -gx / n, 0), np.where(hit, -gy / n, 0), np.where(hit, 1 / n, 1)
        # the texel footprint, as the tables compute it: distance over focal length, stretched by the grazing angle
        norm = cam.dnorm
        sin_graze = np.where(hit, -(gb[0] * D[0] + gb[1] * D[1] + gb[2] * D[2]) / norm, 1)
        fp = np.where(hit, t, 0) * norm / self.rig.f / np.sqrt(np.maximum(sin_graze, 1e-4))
        n_lev = len(scene.ground)
        lev = np.round(np.log2(np.maximum(fp, 1e-9) / gr.texel_m) - 0.2)
        lev = np.where(hit, np.clip(lev, 0, n_lev - 1), -1).astype(int)
        for level in np.unique(lev[lev >= 0]):
            rows = np.flatnonzero((lev == level).any(1))
            r0, r1 = int(rows[0]), int(rows[-1]) + 1
            sc = f32(1.0 / (gr.texel_m * (1 << int(level))))
            mx = ((x[r0:r1] - f32(gr.x0)) * sc - f32(0.5)).astype(f32)
            my = ((y[r0:r1] - f32(gr.y0)) * sc - f32(0.5)).astype(f32)
            tex = cv2.remap(
                scene.ground[level], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=self._far
            )
            planes = np.moveaxis(tex, -1, 0).astype(f32) * f32(1 / 255.0)
            m = lev[r0:r1] == level
            gb[3:6, r0:r1][:, m] = planes[:3][:, m]
            gb[10, r0:r1][m] = planes[3][m]
        return t

    def _ground(self, scene: RunScene, T_w_v, cam: _Camera, gb: np.ndarray) -> None:
        gr = self.world.ground
        c, s = f32(T_w_v[0, 0]), f32(T_w_v[1, 0])
        px, py = f32(T_w_v[0, 3]), f32(T_w_v[1, 3])
        for lev, r0, r1 in cam.bands:
            gx, gy = cam.gx[r0:r1], cam.gy[r0:r1]
            sc = f32(1.0 / (gr.texel_m * (1 << lev)))
            mx = (c * gx - s * gy + (px - f32(gr.x0))) * sc - f32(0.5)
            my = (s * gx + c * gy + (py - f32(gr.y0))) * sc - f32(0.5)
            tex = cv2.remap(
                scene.ground[lev], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=self._far
            )
            planes = np.moveaxis(tex, -1, 0).astype(f32) * f32(1 / 255.0)
            gb[3:6, r0:r1] = planes[:3]
            gb[10, r0:r1] = planes[3]

    def _objects(self, scene: RunScene, T_w_c, O, D, t, gb) -> None:
        T_c_w = geometry.invert(T_w_c)
        view = self.world.preset.view_dist_m
        look = scene.look
        aux = f32(scene.aux_objects)
        for ptype, (prims, corners) in enumerate(zip((scene.boxes, scene.cylinders, scene.ellipsoids), scene.corners)):
            if not len(prims):
                continue
            rects = _project_rects(corners, T_c_w, self.rig, O, view)
            for i in np.flatnonzero(rects[:, 0] >= 0):
                u0, u1, v0, v1 = rects[i]
                Ds = [d[v0:v1, u0:u1] for d in D]
                tz = t[v0:v1, u0:u1]
                Oi = O if prims.z0 is None else O - np.array([0.0, 0.0, prims.z0[i]])  # on its ground
                if ptype == 0:
                    res = _shade_box(
                        prims.kind[i], prims.geom[i], prims.color[i], prims.seed[i], prims.extra[i], look, Oi, *Ds, tz
                    )
                elif ptype == 1:
                    res = _shade_cylinder(
                        prims.kind[i], prims.geom[i], prims.color[i], prims.seed[i], look, Oi, *Ds, tz
                    )
                else:
                    res = _shade_ellipsoid(
                        prims.kind[i], prims.geom[i], prims.color[i], prims.seed[i], look, Oi, *Ds, tz
                    )
                if res is None:
                    continue
                m, th, normal, alb, emis, snowf = res
                tz[m] = th
                g = gb[:, v0:v1, u0:u1]
                g[0:3, m] = normal
                g[3:6, m] = alb
                g[6:9, m] = 0.0 if emis is None else emis
                g[9, m] = snowf
                g[10, m] = aux

    # -- lighting

    def _shade(self, scene: RunScene, T_w_v, T_w_c, O, D, t, gb, cam: _Camera) -> np.ndarray:
        look = scene.look
        fin = np.isfinite(t)
        tt = np.where(fin, t, f32(0))
        P = [f32(O[k]) + tt * D[k] for k in range(3)]
        nx, ny, nz = gb[0], gb[1], gb[2]
        alb = gb[3:6]
        if look.snow_cover > 0:
            snow = np.clip((look.snow_cover - gb[9]) * 8.0, 0, 1) * np.clip(nz * 1.5, 0, 1)
            alb = alb + snow * (f32(0.85) - alb)
        aux = gb[10]
        sun = look.sun_dir.astype(f32)
        E = (0.62 + 0.38 * nz) * look.amb_rgb.astype(f32)[:, None, None]
        if look.sun_rgb.max() > 0:
            ndl = np.maximum(nx * sun[0] + ny * sun[1] + nz * sun[2], 0) * aux
            E = E + ndl * look.sun_rgb.astype(f32)[:, None, None]
        if look.headlights > 0:
            fwd = T_w_v[:3, 0]
            left = T_w_v[:3, 1]
            up = T_w_v[:3, 2]  # the vehicle's: the lamps pitch and roll with it
            axis = (fwd * np.cos(0.12) - up * np.sin(0.12)).astype(f32)
            Eh = np.zeros(t.shape, f32)
            for sy in (-0.45, 0.45):
                Hp = (T_w_v[:3, 3] + 0.5 * fwd + sy * left + 0.7 * up).astype(f32)
                vx, vy, vz = P[0] - Hp[0], P[1] - Hp[1], P[2] - Hp[2]
                d2 = vx * vx + vy * vy + vz * vz
                inv = 1.0 / (np.sqrt(d2) + f32(1e-3))
                cosang = (vx * axis[0] + vy * axis[1] + vz * axis[2]) * inv
                spot = np.clip((cosang - 0.80) * f32(1 / 0.16), 0, 1) ** 1.5 + f32(0.02)
                lam = np.clip(-(nx * vx + ny * vy + nz * vz) * inv, 0, 1)
                Eh += look.headlights * spot * lam / (d2 + f32(0.5))
            Eh *= 1.0 + 4.0 * aux  # road paint is retroreflective
            E = E + Eh * np.array([1.0, 0.97, 0.9], f32)[:, None, None]
        if look.lamps > 0 and len(self.world.lamps):
            d2l = ((self.world.lamps[:, :2] - T_w_v[:2, 3]) ** 2).sum(1)
            for k in np.argsort(d2l)[:4]:
                if d2l[k] > 40.0**2:
                    break
                L = self.world.lamps[k].astype(f32)
                vx, vy, vz = L[0] - P[0], L[1] - P[1], L[2] - P[2]
                d2 = vx * vx + vy * vy + vz * vz
                inv = 1.0 / (np.sqrt(d2) + f32(1e-3))
                # a pool of light under the lamp: inverse square, fading out by 14 m
                reach = np.clip(1 - d2 * f32(1 / 14.0**2), 0, 1)
                El = look.lamps * np.clip((nx * vx + ny * vy + nz * vz) * inv, 0, 1) * reach * reach / (d2 + f32(1.0))
                E = E + El * look.lamp_rgb.astype(f32)[:, None, None]
        rad = alb * E + gb[6:9]
        horizon = look.sky_horizon.astype(f32)
        # aerial perspective: far surfaces fade to the horizon colour (thick in snowfall)
        fog = np.where(fin, 1 - np.exp(-(tt * cam.dnorm) * f32(1 / look.fog_m)), f32(0))
        rad = rad + fog * (horizon[:, None, None] - rad)
        sky = ~fin
        if sky.any():
            rad[:, sky] = self._sky(look, [d[sky] / cam.dnorm[sky] for d in D]).T
        if look.flare > 0:
            fl = self._flare(look, T_w_c, cam, fin)
            if fl is not None:
                rad = rad + fl
        return rad

    def _sky(self, look: Look, ds) -> np.ndarray:
        """Sky colour [n,3] for unit directions ds (3 arrays): gradient, sun glow and disk, distant hills."""
        el = np.arcsin(np.clip(ds[2], -1, 1))
        az = np.arctan2(ds[1], ds[0])
        hills = self._skyline[((az + np.pi) * (len(self._skyline) / (2 * np.pi))).astype(np.int64) % len(self._skyline)]
        horizon = look.sky_horizon.astype(f32)
        w = (np.clip(el / 0.5, 0, 1) ** 0.6)[:, None]
        col = horizon * (1 - w) + look.sky_zenith.astype(f32) * w
        sun = look.sun_dir.astype(f32)
        if look.sun_glow > 0 and sun[2] > -0.1:
            cs = ds[0] * sun[0] + ds[1] * sun[1] + ds[2] * sun[2]
            col = col + (look.sun_glow * np.exp((cs - 1) / 0.015) + 40.0 * (cs > 0.99996))[:, None] * (
                look.sun_rgb / max(look.sun_rgb.max(), 1e-3)
            ).astype(f32)
        hill_col = look.hill_rgb.astype(f32) * (look.amb_rgb + 0.4 * look.sun_rgb).astype(f32) * 0.8
        hill_col = hill_col * 0.5 + horizon * 0.5
        return np.where((el < hills)[:, None], hill_col, col).astype(f32)

    def _flare(self, look: Look, T_w_c, cam: _Camera, fin):
        """Glare toward the sun and ghost discs along the line through the image centre."""
        rig = self.rig
        H, W = rig.height, rig.width
        s_c = (T_w_c[:3, :3].T @ look.sun_dir).astype(f32)
        # the brightest point of the glare: the image point nearest the sun's direction
        if s_c[2] < np.cos(np.deg2rad(75)):
            return None
        cosang = cam.dunit[0] * s_c[0] + cam.dunit[1] * s_c[1] + cam.dunit[2] * s_c[2]
        if cosang.max() < np.cos(np.deg2rad(50)):
            return None
        k = look.flare * float(look.sun_rgb.max() / 3.0)
        us = rig.f * s_c[0] / s_c[2] + rig.cu
        vs = rig.f * s_c[1] / s_c[2] + rig.cv
        occl = 1.0
        if 0 <= us < W and 0 <= vs < H and fin[int(vs), int(us)]:
            occl = 0.15  # the sun is behind a building or a tree
        x = 1 - cosang
        glare = k * occl * (3.0 * np.exp(-x * f32(500)) + 0.8 * np.exp(-x * f32(50)) + 0.25 * np.exp(-x * f32(8)))
        out = glare * np.array([1.0, 0.9, 0.75], f32)[:, None, None]
        if occl > 0.5 and -W < us < 2 * W and -H < vs < 2 * H:
            cu, cv = rig.cu, rig.cv
            for frac, rad, col in (
                (0.5, 0.05, (0.3, 0.6, 1.0)),
                (-0.3, 0.09, (1.0, 0.5, 0.2)),
                (-0.8, 0.04, (0.4, 1.0, 0.5)),
                (-1.3, 0.13, (0.6, 0.4, 1.0)),
            ):
                gx = cu + frac * (us - cu)
                gy = cv + frac * (vs - cv)
                r = np.sqrt((cam.xx - gx) ** 2 + (cam.yy - gy) ** 2) * f32(1 / (rad * W))
                out = out + (0.25 * k * np.clip(1.2 - r, 0, 1) ** 2) * np.array(col, f32)[:, None, None]
        return out

    # -- sensor

    def sensor(self, look: Look, rad: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Exposure, white balance, vignetting, a filmic curve, gamma 2, noise and (in snowfall) flakes -> uint8."""
        H, W = rad.shape[1:]
        x = rad * ((look.exposure * look.gamma_contrast) * look.wb).astype(f32)[:, None, None] * self._vignette
        y = np.sqrt(np.maximum(x - f32(0.008), 0) / (1 + x))  # a black level: what the sensor cannot see
        oy, ox = rng.integers(0, 64, 2)
        y += self._noise[:, oy : oy + H, ox : ox + W] * f32(look.noise_std)
        planes = [np.clip(y[k] * 255 + 0.5, 0, 255).astype(np.uint8) for k in range(3)]
        img = cv2.merge(planes)
        if look.snowing:
            n = int(H * W / 600)
            xs = rng.integers(0, W, n)
            ys = rng.integers(0, H, n)
            rs = rng.uniform(0.5, 2.0, n) * W / 512
            for x0, y0, r in zip(xs, ys, rs):
                cv2.circle(img, (int(x0), int(y0)), max(1, int(round(r))), (200, 200, 205), -1, cv2.LINE_AA)
        return img


def _project_rects(corners: np.ndarray, T_c_w: np.ndarray, rig: Rig, O: np.ndarray, view: float) -> np.ndarray:
    """Pixel rectangles [n,4] (u0,u1,v0,v1) covering each bounding box; u0 = -1 where not visible."""
    n = len(corners)
    out = np.full((n, 4), -1, np.int64)
    centre = corners.mean(1)
    near = np.linalg.norm(centre[:, :2] - O[:2], axis=1) < view
    pc = corners @ T_c_w[:3, :3].T + T_c_w[:3, 3]
    z = pc[..., 2]
    front = z >= NEAR_M
    ok = near & front.any(1)
    # clip the box's edges to the near plane so partly visible boxes get a tight rectangle
    a, b = pc[:, _BOX_EDGES[:, 0]], pc[:, _BOX_EDGES[:, 1]]
    za, zb = a[..., 2], b[..., 2]
    cross = (za - NEAR_M) * (zb - NEAR_M) < 0
    w = np.where(cross, (NEAR_M - za) / np.where(cross, zb - za, 1.0), 0.0)
    e = a + w[..., None] * (b - a)
    pts = np.concatenate([pc, e], axis=1)
    valid = np.concatenate([front, cross], axis=1)
    zz = np.maximum(pts[..., 2], NEAR_M)
    u = rig.f * pts[..., 0] / zz + rig.cu
    v = rig.f * pts[..., 1] / zz + rig.cv
    big = 1e9
    u0 = np.clip(np.floor(np.where(valid, u, big).min(1)) - 1, 0, rig.width)
    u1 = np.clip(np.ceil(np.where(valid, u, -big).max(1)) + 2, 0, rig.width)
    v0 = np.clip(np.floor(np.where(valid, v, big).min(1)) - 1, 0, rig.height)
    v1 = np.clip(np.ceil(np.where(valid, v, -big).max(1)) + 2, 0, rig.height)
    ok &= (u1 > u0) & (v1 > v0)
    out[ok] = np.stack([u0, u1, v0, v1], axis=1)[ok].astype(np.int64)
    return out
