"""The synthetic world's presets: image size, path size, every run's named condition and split, and the nuisances
that make the world less kind than a perfect one (each off unless a preset turns it on).

Pure data: no rendering and no files here. Each preset is a function of nothing; the seed only varies the world.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from ...errors import ConfigError

SPLITS = ("teach", "train", "val", "test")
SEASONS = ("green", "autumn", "bare", "spring", "some snow", "snow")
WEATHERS = ("sunny", "overcast", "clear", "snowing")


@dataclass(frozen=True)
class RunSpec:
    """One run's conditions. time_of_day in hours [0, 24); day_of_year drives foliage growth between runs."""

    name: str
    time_of_day: float
    season: str = "green"
    weather: str = "sunny"
    headlights: bool = False
    split: str = "train"
    day_of_year: int = 160
    sun_azimuth_deg: float | None = None  # None: from the time of day; set to aim a low sun along the path

    def as_json(self, run: int) -> dict:
        return {
            "run": run,
            "name": self.name,
            "time_of_day": round(float(self.time_of_day), 3),
            "season": self.season,
            "weather": self.weather,
            "headlights": bool(self.headlights),
            "split": self.split,
            "day_of_year": int(self.day_of_year),
        }


# ----------------------------------------------------------------------------------------------- nuisances
# Each nuisance is an option of a preset, None (off) by default, drawn from its own random stream of (seed, run): one
# turned on changes nothing another draws. Sizes are one standard deviation or a typical magnitude, as each says.


@dataclass(frozen=True)
class CalibrationError:
    """The calibration written to dataset.json is off from the rig the images were rendered with. Each error is
    drawn once per dataset, with a random sign (direction) and 0.5-1.5 times the size given here."""

    focal_rel: float = 0.01  # relative error of f
    baseline_rel: float = 0.02  # relative error of the baseline
    principal_point_px: float = 1.0  # offset of (cu, cv) in pixels at 512 px wide, scaled with the image
    right_rotation_deg: float = 0.1  # the written right camera is rotated by this about a random axis


@dataclass(frozen=True)
class PoseNoise:
    """The transforms files carry an estimator's edges, as the UTIAS datasets do (VT&R's own odometry and
    localization); the exact edges go to truth/. Each edge's error is a small rigid motion with these standard
    deviations per axis, correlated along a run: errors of edges `correlation_m` apart correlate by 1/e."""

    translation_m: float = 0.01
    rotation_deg: float = 0.1
    correlation_m: float = 2.0


@dataclass(frozen=True)
class MotionBlur:
    """Each image gathers light over its exposure while the vehicle moves, so it blurs by speed times exposure time.
    The auto-exposure's time is `exposure_ms` per unit of its gain (so longer under overcast skies and longest at
    night), at most `max_exposure_ms`. readout_ms > 0: a rolling shutter reading the rows top to bottom in that time."""

    exposure_ms: float = 4.0
    max_exposure_ms: float = 30.0
    readout_ms: float = 0.0
    samples: int = 8  # instants the exposure is integrated over


@dataclass(frozen=True)
class Movers:
    """Pedestrians, cyclists and cars that move during every run (movers.py), `per_100m` of them per 100 m driven in
    these proportions, other ones in each run; their bounding boxes never cover more than `max_cover` of an image."""

    per_100m: float = 20.0
    pedestrians: float = 0.5
    cyclists: float = 0.3
    cars: float = 0.2
    max_cover: float = 0.2


@dataclass(frozen=True)
class LensDirt:
    """Dirt on each lens, other dirt in each run, and in falling snow the melted flakes on it: drops that land at
    `drops_per_s` and stay `drop_life_s`. Both are out of focus: dirt dims and veils the light behind it, a drop
    shows a blurred, inverted view of the scene (nuisances.lens)."""

    dirt_spots: float = 5.0  # per lens and run (at least one)
    dirt_size: float = 0.08  # a spot's radius as a fraction of the image width (0.5-1.5 times)
    dirt_opacity: float = 0.5  # at a spot's centre (0.5-1.5 times)
    drops_per_s: float = 1.0
    drop_life_s: float = 6.0
    drop_size: float = 0.04  # a drop's radius as a fraction of the image width (0.5-1.5 times)


@dataclass(frozen=True)
class BodyMotion:
    """The vehicle moves in 6 DOF: it stands on a ground that is not a plane (a smooth height field whose slope, the
    road's grade and camber, is `grade` in RMS, over `ground_wavelength_m`) and its suspension pitches, rolls and
    heaves it by up to these amounts, smoothly over 2-8 m, differently in every run."""

    pitch_deg: float = 2.0
    roll_deg: float = 1.5
    heave_m: float = 0.03
    grade: float = 0.03
    ground_wavelength_m: float = 30.0


@dataclass(frozen=True)
class Nuisances:
    """Which nuisances a preset's world has (None: off) and their sizes. `+name` after a preset's name turns one on
    with its default sizes (get_preset("tiny+calibration_error"))."""

    calibration_error: CalibrationError | None = None
    pose_noise: PoseNoise | None = None
    motion_blur: MotionBlur | None = None
    movers: Movers | None = None
    lens_dirt: LensDirt | None = None
    body_motion: BodyMotion | None = None

    def on(self) -> dict:
        """{name: options} of the nuisances that are on (what the fingerprint and dataset.json record)."""
        return {f.name: asdict(v) for f in fields(self) if (v := getattr(self, f.name)) is not None}


# each nuisance's name and its options' class (the field of Nuisances of that name)
NUISANCES = {
    "calibration_error": CalibrationError,
    "pose_noise": PoseNoise,
    "motion_blur": MotionBlur,
    "movers": Movers,
    "lens_dirt": LensDirt,
    "body_motion": BodyMotion,
}


@dataclass(frozen=True)
class Preset:
    name: str
    description: str
    width: int
    height: int
    path_length_m: float  # the closed teach loop's length
    path_aspect: float  # long side / short side of the rounded-rectangle loop
    runs: tuple[RunSpec, ...]
    road_half_width_m: float = 1.7
    keyframe_dist_m: float = 0.25  # a new keyframe when the motion since the last exceeds this ...
    keyframe_angle_deg: float = 6.0  # ... or this rotation
    fps: float = 16.0  # camera rate; keyframes are the first frame past the thresholds
    speed_mps: tuple[float, float] = (0.6, 1.4)
    lateral_std_m: float = 0.12  # smooth lateral offset of repeats from the taught path
    lateral_max_m: float = 0.4
    margin_m: float = 22.0  # ground raster extends this far beyond the path's bounding box
    texel_m: float = 0.025
    view_dist_m: float = 60.0
    object_density: float = 1.0  # objects per metre of path relative to the default
    png_compression: int = 1
    chunk: int = 48  # keyframes per worker task
    nuisances: Nuisances = Nuisances()

    def __post_init__(self):
        for r in self.runs:
            if r.split not in SPLITS or r.season not in SEASONS or r.weather not in WEATHERS:
                raise ConfigError(f"preset {self.name}: run {r.name!r} has an unknown split/season/weather")
        if self.runs[0].split != "teach" or any(r.split == "teach" for r in self.runs[1:]):
            raise ConfigError(f"preset {self.name}: run 0 and only run 0 must have split 'teach'")


def _default_runs() -> tuple[RunSpec, ...]:
    R = RunSpec
    return (
        R("Teach", 12.0, "green", "sunny", split="teach"),
        # held out: the paper's In The Dark test names, plus snow
        R("Morning", 8.3, "green", "sunny", split="test"),
        R("Sun Flare", 7.1, "green", "sunny", split="test", sun_azimuth_deg=0.0),
        R("Day", 13.5, "green", "overcast", split="test"),
        R("Evening", 19.6, "green", "clear", split="test"),
        R("Night", 23.5, "green", "clear", headlights=True, split="test"),
        R("Snow", 11.0, "snow", "overcast", split="test", day_of_year=30),
        # validation: mixed conditions, each with a close twin in training
        R("Afternoon / Some Snow", 15.5, "some snow", "sunny", split="val", day_of_year=70),
        R("Night / Autumn", 22.0, "autumn", "clear", headlights=True, split="val", day_of_year=290),
        R("Dawn", 6.6, "green", "overcast", split="val"),
        # training: every condition, several times
        R("Noon", 12.5, "green", "sunny", split="train"),
        R("Late Morning", 10.0, "green", "sunny", split="train"),
        R("Overcast Noon", 12.0, "green", "overcast", split="train"),
        R("Dusk", 19.0, "green", "clear", split="train"),
        R("Night 2", 1.5, "green", "clear", headlights=True, split="train"),
        R("Night 3", 3.5, "green", "clear", headlights=True, split="train"),
        R("Snow / Sunny", 10.5, "snow", "sunny", split="train", day_of_year=35),
        R("Snow / Overcast", 14.5, "snow", "overcast", split="train", day_of_year=40),
        R("Some Snow / Overcast", 14.0, "some snow", "overcast", split="train", day_of_year=75),
        R("Some Snow / Sunny", 16.2, "some snow", "sunny", split="train", day_of_year=72),
        R("Autumn / Evening", 18.7, "autumn", "sunny", split="train", day_of_year=285),
        R("Autumn / Night", 23.0, "autumn", "clear", headlights=True, split="train", day_of_year=295),
        R("Night / Snow", 21.0, "snow", "snowing", headlights=True, split="train", day_of_year=25),
        R("Sun Flare 2", 17.4, "green", "sunny", split="train", sun_azimuth_deg=90.0),
        R("Spring / Morning", 9.0, "spring", "overcast", split="train", day_of_year=120),
        R("Dawn 2", 6.4, "green", "overcast", split="train"),
    )


def _tiny_runs() -> tuple[RunSpec, ...]:
    return (
        RunSpec("Teach", 12.0, "green", "sunny", split="teach"),
        RunSpec("Night", 23.0, "green", "clear", headlights=True, split="train"),
        RunSpec("Snow", 11.0, "snow", "overcast", split="val", day_of_year=30),
        RunSpec("Evening", 19.5, "autumn", "clear", split="test", day_of_year=290),
    )


# The same lab's published splits (docs/data.md), applied to the run ids of the paper-scale analogues.
_ITD_TEST = {2, 11, 16, 17, 23, 28, 35}
_ITD_VAL = {3, 7, 9, 12, 15, 19, 25, 32, 37}
_MS_TEST = {3, 5, 29, 43, 64, 105, 125}
_MS_VAL = {8, 13, 17, 23, 27, 33, 46, 52, 58, 66, 82, 85, 88, 90, 99, 100, 103, 109, 112, 117, 120, 122, 127, 132}


def _in_the_dark_runs(n_repeats: int = 45) -> tuple[RunSpec, ...]:
    """About 45 repeats over 24 hours starting at noon: the light changes, the season does not."""
    runs = [RunSpec("Teach", 12.0, "green", "sunny", split="teach")]
    for i in range(1, n_repeats + 1):
        tod = (12.5 + 24.0 * (i - 1) / n_repeats) % 24.0
        dark = tod < 6.0 or tod > 20.0
        weather = "clear" if dark else ("overcast" if i % 4 == 0 else "sunny")
        split = "test" if i in _ITD_TEST else "val" if i in _ITD_VAL else "train"
        runs.append(RunSpec(f"{_tod_name(tod)} {i}", round(tod, 2), "green", weather, headlights=dark, split=split))
    return tuple(runs)


def _multi_season_runs(n_repeats: int = 138) -> tuple[RunSpec, ...]:
    """About 138 daytime repeats from January to May: snow, some snow, bare ground, green."""
    runs = [RunSpec("Teach", 12.0, "snow", "overcast", split="teach", day_of_year=15)]
    rng = np.random.default_rng(1234)  # fixed: the schedule is part of the preset, not of the seed
    for i in range(1, n_repeats + 1):
        day = int(15 + 135 * i / n_repeats)
        season = (
            "snow"
            if day < 60
            else "some snow"
            if day < 85
            else "bare"
            if day < 110
            else "spring"
            if day < 135
            else "green"
        )
        weather = ["sunny", "overcast", "snowing" if day < 85 else "overcast"][int(rng.integers(3))]
        tod = float(rng.uniform(9.0, 17.0))
        split = "test" if i in _MS_TEST else "val" if i in _MS_VAL else "train"
        name = f"{season.title()} / {weather.title()} {i}"
        runs.append(RunSpec(name, round(tod, 2), season, weather, split=split, day_of_year=day))
    return tuple(runs)


def _tod_name(tod: float) -> str:
    if tod < 5.5 or tod >= 21.0:
        return "Night"
    if tod < 9.0:
        return "Morning"
    if tod < 16.0:
        return "Day"
    return "Evening"


PRESETS: dict[str, Preset] = {
    "tiny": Preset(
        name="tiny",
        description="tests: 4 runs of ~30 keyframes at 128x96, generates in seconds",
        width=128,
        height=96,
        path_length_m=8.0,
        path_aspect=1.4,
        runs=_tiny_runs(),
        keyframe_angle_deg=12.0,
        margin_m=14.0,
        texel_m=0.04,
        view_dist_m=40.0,
        chunk=64,
    ),
    "default": Preset(
        name="default",
        description="the embedded default: teach + 25 repeats over a day-night cycle and two "
        "seasons, 128x96, ~36 m loop",
        width=128,
        height=96,
        path_length_m=36.0,
        path_aspect=2.0,
        runs=_default_runs(),
        margin_m=18.0,
        texel_m=0.03,
    ),
    "in-the-dark": Preset(
        name="in-the-dark",
        description="paper-scale analogue of UTIAS In The Dark: 45 repeats over 24 hours, ~250 m path, 512x384",
        width=512,
        height=384,
        path_length_m=250.0,
        path_aspect=2.5,
        runs=_in_the_dark_runs(),
        road_half_width_m=2.2,
        margin_m=30.0,
        texel_m=0.03,
        view_dist_m=80.0,
        chunk=32,
    ),
    "multi-season": Preset(
        name="multi-season",
        description="paper-scale analogue of UTIAS Multi Season: 138 repeats from winter "
        "to spring, ~160 m path, 512x384",
        width=512,
        height=384,
        path_length_m=160.0,
        path_aspect=1.8,
        runs=_multi_season_runs(),
        margin_m=30.0,
        texel_m=0.03,
        view_dist_m=80.0,
        chunk=32,
    ),
}

# The same world, runs and pose graph as "default" (the renderer's size changes nothing else), at twice the side:
# more pixels per degree for configs/long.toml, 4x the per-step cost of the default's 128x96.
PRESETS["default-256"] = replace(
    PRESETS["default"],
    name="default-256",
    width=256,
    height=192,
    description="the default world, runs and pose graph rendered at 256x192",
)


def with_nuisances(preset: Preset, *names: str) -> Preset:
    """`preset` with the named nuisances turned on at their default sizes, named `preset+name+...`."""
    unknown = [n for n in names if n not in NUISANCES]
    if unknown:
        raise ConfigError(
            f"synthetic preset {preset.name}: unknown nuisance {unknown[0]!r} (choose from: {', '.join(NUISANCES)})"
        )
    on = {n: NUISANCES[n]() for n in names if getattr(preset.nuisances, n) is None}
    if not on:
        return preset
    return replace(preset, name="+".join([preset.name, *on]), nuisances=replace(preset.nuisances, **on))


def get_preset(name: str, **overrides) -> Preset:
    """The named preset, optionally with fields replaced (benchmarks and tests use other sizes). `NAME+nuisance+...`
    is preset NAME with those nuisances on (NUISANCES lists them)."""
    base, *extra = name.split("+")
    if base not in PRESETS:
        raise ConfigError(f"synthetic preset {base!r} does not exist (choose one of: {', '.join(PRESETS)})")
    preset = with_nuisances(PRESETS[base], *extra) if extra else PRESETS[base]
    return replace(preset, **overrides) if overrides else preset


__all__ = [
    "NUISANCES",
    "PRESETS",
    "BodyMotion",
    "CalibrationError",
    "LensDirt",
    "MotionBlur",
    "Movers",
    "Nuisances",
    "PoseNoise",
    "Preset",
    "RunSpec",
    "get_preset",
    "with_nuisances",
]
