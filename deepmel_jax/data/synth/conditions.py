"""A run's named condition (time of day, season, weather, headlights) turned into lighting and camera parameters,
and the per-run changes of the world (a parked car moves, foliage grows). Pure functions of (spec, run, seed).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .presets import RunSpec
from .world import BUSH, CAR, CROWN, Prims, World


@dataclass
class Look:
    sun_dir: np.ndarray  # [3] world, unit, z up (below the horizon at night)
    sun_rgb: np.ndarray  # direct irradiance (0 when overcast or down)
    amb_rgb: np.ndarray  # sky irradiance
    sky_zenith: np.ndarray
    sky_horizon: np.ndarray
    sun_glow: float  # sky brightness around the sun
    flare: float  # lens flare strength when the sun is near the view
    exposure: float
    wb: np.ndarray  # white balance gains
    noise_std: float  # sensor noise in display units
    headlights: float  # headlight intensity (0 = off)
    lamps: float  # street lamp intensity (0 = off)
    lamp_rgb: np.ndarray
    window_lit_p: float
    window_rgb: np.ndarray
    snow_cover: float  # 0 none ... 1 full cover
    grass_rgb: np.ndarray  # season colour of grass
    crown_rgb: np.ndarray
    crown_holes: float  # fraction of a crown that lets light through (bare trees)
    crown_scale: float
    hill_rgb: np.ndarray
    fog_m: float
    snowing: bool
    gamma_contrast: float


def _sun(spec: RunSpec) -> tuple[float, float]:
    """(elevation, azimuth) in radians from the time of day; a set azimuth means a low sun aimed along the path."""
    tod = spec.time_of_day
    el = np.deg2rad(58.0) * np.sin(np.pi * (tod - 6.3) / 13.0)
    az = np.deg2rad(90.0 + 180.0 * (tod - 6.3) / 13.0)
    if spec.sun_azimuth_deg is not None:
        el, az = np.deg2rad(3.0), np.deg2rad(spec.sun_azimuth_deg)
    return float(el), float(az)


def make_look(spec: RunSpec, run: int, seed: int) -> Look:
    rng = np.random.default_rng([seed, run, 303])
    el, az = _sun(spec)
    sun_dir = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    day = float(np.clip((np.rad2deg(el) + 6.0) / 12.0, 0.0, 1.0))  # 0 night ... 1 day (civil twilight ramp)
    low = float(np.clip(1.0 - np.rad2deg(max(el, 0.0)) / 20.0, 0.0, 1.0))  # how golden the light is
    overcast = spec.weather in ("overcast", "snowing")
    warm = np.array([1.0, 0.78, 0.5])
    white = np.array([1.0, 0.97, 0.92])
    sun_col = white * (1 - low) + warm * low
    sun_irr = 3.0 * max(np.sin(el), 0.0) ** 0.5 * (0.0 if overcast else 1.0)
    amb = (0.45 + (0.45 if overcast else 0.0)) * day + 0.0008
    amb_rgb = amb * (np.array([0.8, 0.88, 1.0]) if not overcast else np.array([0.95, 0.96, 1.0]))
    if spec.weather == "snowing":
        amb_rgb = amb_rgb * 0.8
    zen = np.array([0.18, 0.35, 0.85]) * day + np.array([0.0005, 0.0008, 0.002])
    hor = (np.array([0.75, 0.85, 1.0]) * (1 - low) + np.array([1.0, 0.6, 0.35]) * low) * day + np.array(
        [0.002, 0.0018, 0.0015]
    )
    if overcast:
        zen = hor = np.array([0.75, 0.77, 0.8]) * max(day, 0.002)
    snow = {"snow": 0.97, "some snow": 0.6}.get(spec.season, 0.0)
    grass = {
        "green": [0.09, 0.2, 0.05],
        "spring": [0.12, 0.22, 0.06],
        "autumn": [0.16, 0.15, 0.06],
        "bare": [0.14, 0.12, 0.07],
        "some snow": [0.13, 0.12, 0.07],
        "snow": [0.13, 0.12, 0.07],
    }[spec.season]
    crown = {
        "green": [0.06, 0.2, 0.05],
        "spring": [0.2, 0.35, 0.1],
        "autumn": [0.45, 0.2, 0.04],
        "bare": [0.16, 0.12, 0.09],
        "some snow": [0.16, 0.12, 0.09],
        "snow": [0.16, 0.12, 0.09],
    }[spec.season]
    holes = {"green": 0.05, "spring": 0.3, "autumn": 0.2}.get(spec.season, 0.7)
    # foliage grows between runs: leaf-out in spring, full in summer
    growth = (
        float(np.clip((spec.day_of_year - 100) / 60.0, 0.55, 1.0))
        if spec.season in ("spring", "green")
        else (0.95 if spec.season == "autumn" else 0.85)
    )
    hill = np.array([0.75, 0.78, 0.82]) if snow > 0.5 else np.array(grass) * 0.9 + 0.03
    # exposure: auto-exposure towards a mid-grey scene, limited at night (hence dark and noisy images)
    scene = 0.2 * (amb + sun_irr * 0.55)
    exposure = float(np.clip(0.5 / scene, 0.2, 5.0)) * float(np.exp(rng.normal(0.0, 0.12)))
    night = day < 0.25
    wb = np.exp(rng.normal(0.0, 0.05, 3)) * (np.array([1.0, 0.97, 0.93]) if night else 1.0)
    return Look(
        sun_dir=sun_dir,
        sun_rgb=sun_col * sun_irr,
        amb_rgb=amb_rgb,
        sky_zenith=zen,
        sky_horizon=hor,
        sun_glow=0.0 if overcast else 2.5 * day,
        flare=(2.5 if spec.sun_azimuth_deg is not None else 0.6) * (0.0 if overcast or el < 0 else 1.0),
        exposure=exposure,
        wb=wb,
        noise_std=float(0.005 + 0.02 * (1 - day) + rng.uniform(0, 0.004)),
        headlights=4.0 if spec.headlights else 0.0,
        lamps=2.0 if day < 0.6 else 0.0,
        lamp_rgb=np.array([1.0, 0.7, 0.4]) if rng.random() < 0.5 else np.array([0.9, 0.95, 1.0]),
        window_lit_p=float(np.clip(0.65 - 0.5 * day, 0.0, 0.65)) if day < 0.9 else 0.0,
        window_rgb=np.array([1.0, 0.78, 0.5]) * 0.09,
        snow_cover=snow,
        grass_rgb=np.array(grass),
        crown_rgb=np.array(crown),
        crown_holes=holes,
        crown_scale=growth,
        hill_rgb=hill,
        fog_m=45.0 if spec.weather == "snowing" else 160.0 if overcast else 500.0,
        snowing=spec.weather == "snowing",
        gamma_contrast=0.9 if overcast else 1.05,
    )


def run_objects(world: World, run: int) -> tuple[Prims, Prims, Prims]:
    """The world's objects as they stand during `run`: parked cars come and go or move; foliage grows."""
    rng = np.random.default_rng([world.seed, run, 505])
    boxes = world.boxes.take(np.arange(len(world.boxes)))
    keep = np.ones(len(boxes), bool)
    for i in np.flatnonzero(boxes.kind == CAR):
        if run != 0 and rng.random() < 0.15:
            keep[i] = False
            continue
        if run != 0:
            c, s = np.cos(boxes.geom[i, 2]), np.sin(boxes.geom[i, 2])
            shift = rng.uniform(-0.3, 0.3)
            boxes.geom[i, 0] += c * shift
            boxes.geom[i, 1] += s * shift
    boxes = boxes.take(np.flatnonzero(keep))
    spec = world.preset.runs[run]
    look_growth = make_look(spec, run, world.seed).crown_scale
    ells = world.ellipsoids.take(np.arange(len(world.ellipsoids)))
    leafy = (ells.kind == CROWN) | (ells.kind == BUSH)
    scale = look_growth * (1.0 + rng.uniform(-0.04, 0.04, leafy.sum()))
    ells.geom[leafy, 3] *= scale * ells.extra[leafy, 0] ** 0.2
    ells.geom[leafy, 4] *= scale
    bush = ells.kind == BUSH
    ells.geom[bush, 2] = ells.geom[bush, 4] * 0.7
    return boxes, world.cylinders, ells
