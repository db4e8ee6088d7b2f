"""The synthetic world's nuisances (docs/data.md): each one, turned on, changes what it should and nothing else,
compared with the same world (preset, seed) with it off; each draws from its own random stream; the readers keep
reading what a user would have and expose the truth beside it."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from deepmel_jax import geometry
from deepmel_jax.data import synth
from deepmel_jax.data.calibration import load_calibration
from deepmel_jax.data.posegraph import PoseGraph
from deepmel_jax.data.synth import dataset, movers, nuisances, render, world
from deepmel_jax.data.synth.presets import (
    NUISANCES,
    BodyMotion,
    CalibrationError,
    LensDirt,
    MotionBlur,
    Movers,
    Nuisances,
    PoseNoise,
    RunSpec,
    get_preset,
    with_nuisances,
)
from deepmel_jax.errors import ConfigError, DatasetError

# the smallest world worth rendering: two runs (a sunny teach, a snowy night) of a 20 m loop, keyframes a metre
# apart, 32x24 images
BASE = replace(
    get_preset("tiny"),
    name="nuisance-test",
    width=32,
    height=24,
    path_length_m=20.0,
    keyframe_dist_m=1.0,
    keyframe_angle_deg=30.0,
    margin_m=8.0,
    view_dist_m=20.0,
    runs=(
        RunSpec("Teach", 12.0, "green", "sunny", split="teach"),
        RunSpec("Night / Snow", 22.0, "snow", "snowing", headlights=True, split="train", day_of_year=25),
    ),
)


@pytest.fixture(scope="module")
def worlds(tmp_path_factory):
    """worlds(*names, **options): BASE generated (seed 0) with the named nuisances on at their default sizes and
    those of `options` (name=option) at theirs, once per module and set.

    The static world (loop, objects, ground texture: most of a generation's time) is built once and handed to every
    generation with its own preset, which is what build_world would return: no nuisance here changes it."""
    root = tmp_path_factory.mktemp("nuisances")
    cache = {}
    static = {}
    real = world.build_world

    def build_once(preset, seed):
        if seed not in static:
            static[seed] = real(replace(preset, nuisances=Nuisances()), seed)
        body = preset.nuisances.body_motion
        return replace(static[seed], preset=preset, terrain=body and nuisances.make_terrain(body, seed))

    def get(*names, **options):
        key = tuple(sorted(names)) + tuple(sorted(options.items(), key=str))
        if key not in cache:
            preset = with_nuisances(BASE, *names)
            preset = replace(preset, nuisances=replace(preset.nuisances, **options))
            out = root / f"world{len(cache)}"
            cache[key] = synth.generate(preset, out, seed=0, workers=1, progress=False)
        return cache[key]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(world, "build_world", build_once)
        yield get


def _files(root):
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())


def _meta(root) -> dict:
    return json.loads((root / "dataset.json").read_text())


def _same_except(a: dict, b: dict, keys: set) -> None:
    """dataset.json dicts a and b agree on every key but `keys` (and what names the preset)."""
    skip = keys | {"preset", "preset_fingerprint", "nuisances"}
    assert {k: v for k, v in a.items() if k not in skip} == {k: v for k, v in b.items() if k not in skip}


def test_nuisances_are_named_options_off_by_default():
    assert set(NUISANCES) == {f.name for f in dataclasses.fields(Nuisances)}
    assert all(not p.nuisances.on() for p in synth.PRESETS.values())
    on = get_preset("tiny+calibration_error")
    assert on.name == "tiny+calibration_error" and on.nuisances.calibration_error == CalibrationError()
    assert with_nuisances(on, "calibration_error") is on
    with pytest.raises(ConfigError, match="unknown nuisance 'rain'"):
        get_preset("tiny+rain")
    # a preset with nothing on keeps the fingerprint (so the cache folder and dataset.json) it had before
    tiny = get_preset("tiny")
    fields = dataclasses.asdict(tiny)
    del fields["description"], fields["nuisances"]
    key = json.dumps({"generator_version": synth.GENERATOR_VERSION, "preset": fields}, sort_keys=True)
    assert dataset.fingerprint(tiny) == hashlib.sha1(key.encode()).hexdigest()[:16]
    assert dataset.fingerprint(on) != dataset.fingerprint(tiny)
    assert synth.cached_path(on, 0) != synth.cached_path(tiny, 0)


def test_calibration_error_changes_only_the_written_calibration(worlds):
    off, on = worlds(), worlds("calibration_error")
    assert _files(off) == _files(on)
    for rel in _files(off):
        if rel.name != "dataset.json":
            assert (off / rel).read_bytes() == (on / rel).read_bytes(), rel
    a, b = _meta(off), _meta(on)
    _same_except(a, b, {"camera", "T_s_v_right", "calibration_truth"})
    truth = b["calibration_truth"]
    assert (truth["camera"], truth["T_s_v"], truth["T_s_v_right"]) == (a["camera"], a["T_s_v"], a["T_s_v_right"])
    # the errors a user's calibration has: each 0.5-1.5 times its size (rounded as a calibration file writes them)
    opts, cam, true = CalibrationError(), b["camera"], a["camera"]
    assert 0.5 * opts.focal_rel - 1e-4 <= abs(cam["f"] / true["f"] - 1) <= 1.5 * opts.focal_rel + 1e-4
    assert 0.5 * opts.baseline_rel - 1e-5 <= abs(cam["baseline_m"] / true["baseline_m"] - 1) <= 1.5 * opts.baseline_rel
    pp_px = opts.principal_point_px * true["width"] / 512
    assert 0.5 * pp_px - 2e-3 <= np.hypot(cam["cu"] - true["cu"], cam["cv"] - true["cv"]) <= 1.5 * pp_px + 2e-3
    T_w, T_t = np.array(b["T_s_v_right"]), np.array(truth["T_s_v_right"])
    angle_deg = np.rad2deg(np.arccos(np.clip((np.trace(T_w[:3, :3] @ T_t[:3, :3].T) - 1) / 2, -1, 1)))
    assert 0.5 * opts.right_rotation_deg - 1e-6 <= angle_deg <= 1.5 * opts.right_rotation_deg + 1e-6
    assert geometry.is_se3(T_w)
    # the right camera written where the written baseline puts it: its centre is the left's plus the baseline
    left_c = geometry.invert(np.array(b["T_s_v"]))[:3, 3]
    right_c = geometry.invert(T_w)[:3, 3]
    assert np.linalg.norm(right_c - left_c) == pytest.approx(cam["baseline_m"], abs=1e-6)
    # the reader gives what a user would have, and the truth when asked; a world without the error is exact
    user, exact = load_calibration(on), load_calibration(on, truth=True)
    assert (user.f, user.cu, user.cv, user.baseline_m) == (cam["f"], cam["cu"], cam["cv"], cam["baseline_m"])
    assert (exact.f, exact.baseline_m) == (true["f"], true["baseline_m"])
    assert load_calibration(off, truth=True).f == load_calibration(off).f == true["f"]
    # seeded: the same error for the same seed, another for another
    again = dataset.metadata(with_nuisances(BASE, "calibration_error"), 0, dataset.plan(BASE, 0)[1], 8.0)
    other = dataset.metadata(with_nuisances(BASE, "calibration_error"), 1, dataset.plan(BASE, 1)[1], 8.0)
    assert again["camera"] == cam and other["camera"] != cam


def test_only_a_synthetic_world_knows_its_true_rig(worlds, tmp_path):
    meta = _meta(worlds())
    del meta["generator"]
    (tmp_path / "dataset.json").write_text(json.dumps(meta))
    assert load_calibration(tmp_path).f == meta["camera"]["f"]
    with pytest.raises(DatasetError, match="no calibration_truth"):
        load_calibration(tmp_path, truth=True)


def _edge_errors(T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """[n, 6] errors E = T_est @ inv(T_true) of edges: translation (m) and rotation vector (rad, small angles)."""
    E = T_est @ geometry.invert(T_true)
    R = E[:, :3, :3]
    phi = 0.5 * np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    return np.concatenate([E[:, :3, 3], phi], axis=1)


def test_pose_noise_labels_are_an_estimators_and_truth_is_exact(worlds):
    off, on = worlds(), worlds("pose_noise")
    # what a user would have: the same images and calibration; the exact edges apart in truth/, as the world
    # without noise writes them
    txt = [rel for rel in _files(off) if rel.suffix == ".txt"]
    assert _files(on) == sorted(_files(off) + [Path("truth") / rel for rel in txt])
    for rel in _files(off):
        if rel.suffix == ".png":
            assert (off / rel).read_bytes() == (on / rel).read_bytes(), rel
    assert all((on / "truth" / rel).read_bytes() == (off / rel).read_bytes() for rel in txt)
    assert any((on / rel).read_bytes() != (off / rel).read_bytes() for rel in txt)
    _same_except(_meta(off), _meta(on), set())
    # the reader reads the estimator's graph; truth=True the exact one, with the same images and dataset.json
    g, t = PoseGraph.from_dataset(on), PoseGraph.from_dataset(on, truth=True)
    assert g.runs == t.runs and t.image_path((1, 2), "left") == g.image_path((1, 2), "left") and t.meta == g.meta
    with pytest.raises(DatasetError, match="no exact poses"):
        PoseGraph.from_dataset(off, truth=True)
    # each edge is off by the noise's size, and the errors of neighbouring edges go together
    opts = PoseNoise()
    scale = np.array([opts.translation_m] * 3 + [np.deg2rad(opts.rotation_deg)] * 3)
    z, lag1 = [], []
    for r in g.runs:
        edges = [(g.temporal_edges(r)[2], t.temporal_edges(r)[2])]
        if r:
            edges.append((g.run(r).T_teach_this, t.run(r).T_teach_this))
        for est, true in edges:
            e = _edge_errors(est, true) / scale
            z.append(e)
            lag1.append((e[:-1] * e[1:]).sum(0) / (e**2).sum(0))
    # keyframes a metre apart, errors correlated by 1/e over 2 m: about 0.6 expected, 0 if they were independent
    assert np.mean(lag1) > 0.35, np.mean(lag1)
    z = np.concatenate(z)
    rms = np.sqrt(np.mean(z[:, :3] ** 2)), np.sqrt(np.mean(z[:, 3:] ** 2))  # in units of the sizes asked for
    assert 0.6 < rms[0] < 1.5 and 0.6 < rms[1] < 1.5, rms
    # so a training label (repeat keyframe -> its teach keyframe) differs from the truth by that much
    r = g.repeat_runs[0]
    a = np.stack([np.full(len(g.poses(r)), r), g.poses(r)], 1)
    b = np.stack([np.zeros_like(g.poses(r)), g.localized_to(r, g.poses(r))], 1)
    d = geometry.se3_to_xytheta(g.relative_transforms(a, b)) - geometry.se3_to_xytheta(t.relative_transforms(a, b))
    assert 0.3 * opts.translation_m < np.abs(d[:, :2]).mean() < 2 * opts.translation_m


def test_each_nuisance_draws_from_its_own_stream(worlds, tmp_path):
    """Turning one nuisance on changes nothing that another draws: the same written calibration with the pose
    noise on or off, the same estimator's edges with the calibration error on or off."""
    path, kfs = dataset.plan(BASE, 0)
    out = {}
    for names in (("calibration_error",), ("pose_noise",), ("calibration_error", "pose_noise")):
        preset = with_nuisances(BASE, *names)
        root = tmp_path / "+".join(names)
        dataset._write_transforms(root, kfs, preset, 0)
        meta = dataset.metadata(preset, 0, kfs, path.length)
        out[names] = (meta, {rel: (root / rel).read_bytes() for rel in _files(root)})
    both = out[("calibration_error", "pose_noise")]
    assert both[1] == out[("pose_noise",)][1]
    assert both[0]["camera"] == out[("calibration_error",)][0]["camera"]
    assert both[0]["calibration_truth"] == out[("calibration_error",)][0]["calibration_truth"]
    # and the movers and the lens dirt a run's scene holds are the same with the other nuisances on or off
    w = world.build_world(BASE, 0)
    scenes = {}
    for names in (("movers",), ("lens_dirt",), tuple(NUISANCES)):
        scenes[names] = render.make_run_scene(replace(w, preset=with_nuisances(BASE, *names)), 1)
    every = scenes[tuple(NUISANCES)]
    assert all(
        np.array_equal(a, b) for a, b in zip(vars(every.movers).values(), vars(scenes[("movers",)].movers).values())
    )
    assert all(np.array_equal(every.lens[s].drops, scenes[("lens_dirt",)].lens[s].drops) for s in ("left", "right"))


def test_motion_blur_changes_the_images_by_their_exposure(worlds):
    off, on = worlds(), worlds("motion_blur")
    for rel in _files(off):
        if rel.suffix != ".png":
            assert rel.name == "dataset.json" or (off / rel).read_bytes() == (on / rel).read_bytes(), rel
    a, b = _meta(off), _meta(on)
    _same_except(a, b, {"runs"})
    assert [{k: v for k, v in r.items() if k != "exposure_ms"} for r in b["runs"]] == a["runs"]
    day, night = (r["exposure_ms"] for r in b["runs"])
    assert night > 2 * day  # the night's auto-exposure needs the longer exposure
    pngs = [rel for rel in _files(off) if rel.suffix == ".png"]
    changed = [not np.array_equal(*(cv2.imread(str(x / rel)) for x in (off, on))) for rel in pngs]
    assert np.mean(changed) > 0.9


def test_blur_grows_with_speed_and_exposure(worlds):
    """The blurred radiance moves further from the sharp one as speed or exposure grows; only their product
    counts; with a rolling shutter the middle row is the sharp image's and the top and bottom rows are not."""
    w = world.build_world(BASE, 0)
    rig = render.make_rig(64, 48)
    ren = render.Renderer(w, rig)
    scene = render.make_run_scene(w, 0)
    _, kfs = dataset.plan(BASE, 0)
    k = int(np.argmax(np.abs(kfs[0].twist[:, 5])))  # turning: the image sweeps sideways
    rad, depth = ren._radiance(scene, kfs[0].T_w_v[k], "left")
    cam = ren.cams["left"]

    def blur(speed, exposure_s, readout_s=0.0):
        twist = kfs[0].twist[k] * speed
        args = (cam.dcam, rig.f, rig.cu, rig.cv, cam.T_c_v, twist, exposure_s, readout_s, 8)
        return nuisances.motion_blur(rad, depth, *args)

    d = [np.abs(blur(v, e) - rad).mean() for v, e in [(0.5, 0.01), (1, 0.01), (2, 0.01), (1, 0.02), (1, 0.04)]]
    assert d[0] < d[1] < d[2] and d[1] < d[3] < d[4], d
    np.testing.assert_allclose(blur(2, 0.01), blur(1, 0.02), atol=1e-6)
    assert np.array_equal(blur(0, 0.02), blur(1, 0.0))
    rs = np.abs(blur(1, 0.0, readout_s=0.05) - rad).mean(axis=(0, 2))  # per row
    H = len(rs)
    assert rs[(H - 1) // 2] < 0.2 * rs[:4].mean() and rs[(H - 1) // 2] < 0.2 * rs[-4:].mean(), rs
    # the exposure time follows the auto-exposure's gain, up to its limit
    opts = MotionBlur()
    assert nuisances.exposure_s(opts, 1.0) < nuisances.exposure_s(opts, 5.0) <= opts.max_exposure_ms * 1e-3


def test_movers_come_and_go_and_cover_at_most_their_share(worlds):
    opts = Movers(per_100m=400.0, max_cover=0.05)  # crowded, and a small share, so that the limit binds
    off, on = worlds(), worlds(movers=opts)
    for rel in _files(off):
        if rel.suffix == ".txt":
            assert (off / rel).read_bytes() == (on / rel).read_bytes(), rel
    _same_except(_meta(off), _meta(on), set())
    # the same sensor noise on and off: the pixels that differ are the movers'
    g = PoseGraph.from_dataset(on, check_images=False)
    cover = {}
    for r in g.runs:
        for k in g.poses(r):
            for side in ("left", "right"):
                a, b = (cv2.imread(str(x / g.image_path((r, k), side).relative_to(on))) for x in (off, on))
                cover[r, int(k), side] = float((a != b).any(axis=2).mean())
    values = np.array(list(cover.values()))
    assert values.max() <= opts.max_cover and (values > 0).mean() > 0.1, values
    # other movers in every run, moving between frames
    w = world.build_world(BASE, 0)
    _, kfs = dataset.plan(BASE, 0)
    plans = [
        movers.plan(opts, BASE.road_half_width_m, w.path.length, kf.s, (kf.t_ns - kf.t_ns[0]) * 1e-9, 0, r)
        for r, kf in enumerate(kfs)
    ]
    assert len(plans[0].kind) != len(plans[1].kind) or not np.allclose(plans[0].s0, plans[1].s0)
    assert set(plans[0].kind) | set(plans[1].kind) == {movers.PEDESTRIAN, movers.CYCLIST, movers.CAR_AHEAD}
    tree = world._kdtree(w.path.xy)
    now, later = ({i: c.mean(0) for i, c, *_ in movers.at(plans[1], w.path, t, tree, w.kerb_m)} for t in (4.0, 4.5))
    both = sorted(set(now) & set(later))
    assert len(both) > 3 and np.median([np.linalg.norm(now[i] - later[i]) for i in both]) > 0.3
    # never in the robot's way: no mover's footprint within 5 cm of the robot (about 1.3 x 0.9 m) at any keyframe
    for r, kf in enumerate(kfs):
        for k, t in enumerate((kf.t_ns - kf.t_ns[0]) * 1e-9):
            T_v_w = geometry.invert(kf.T_w_v[k])
            for _, _, boxes, cyls, _ in movers.at(plans[r], w.path, t, tree, w.kerb_m):
                pts = [_footprint(g) for g, *_ in boxes + cyls]
                xy = np.concatenate(pts) @ T_v_w[:2, :2].T + T_v_w[:2, 3]
                inside = (xy[:, 0] > -0.55) & (xy[:, 0] < 0.85) & (np.abs(xy[:, 1]) < 0.5)
                assert not inside.any(), (r, k, xy[inside])


def _footprint(g) -> np.ndarray:
    """Points [n,2] on the outline of a box (cx, cy, yaw, hx, hy, hz) or a cylinder (cx, cy, r, z0, z1)."""
    a = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    if len(g) == 5:
        return np.stack([g[0] + g[2] * np.cos(a), g[1] + g[2] * np.sin(a)], 1)
    u = np.clip(np.stack([np.cos(a), np.sin(a)], 1) * 1.5, -1, 1) * [g[3], g[4]]
    c, s = np.cos(g[2]), np.sin(g[2])
    return np.stack([g[0] + c * u[:, 0] - s * u[:, 1], g[1] + s * u[:, 0] + c * u[:, 1]], 1)


def test_lens_dirt_dims_every_image_and_drops_come_with_snowfall(worlds):
    off, on = worlds(), worlds("lens_dirt")
    for rel in _files(off):
        if rel.suffix == ".txt":
            assert (off / rel).read_bytes() == (on / rel).read_bytes(), rel
    _same_except(_meta(off), _meta(on), set())
    pngs = [rel for rel in _files(off) if rel.suffix == ".png"]
    assert all(not np.array_equal(*(cv2.imread(str(x / rel)) for x in (off, on))) for rel in pngs)
    # dirt stays on a lens for the run, other dirt on the other lens and in the other run; drops only in snowfall
    opts = LensDirt()
    _, kfs = dataset.plan(BASE, 0)
    plans = {
        (r, side): nuisances.lens_plan(opts, BASE.runs[r].weather == "snowing", 20.0, 0, r, side)
        for r in (0, 1)
        for side in (0, 1)
    }
    dirt = [p.dirt.tobytes() for p in plans.values()]
    assert len(set(dirt)) == 4
    assert len(plans[0, 0].drops) == 0 and len(plans[1, 0].drops) > 5
    alive = [((p.drops[:, 3] <= t) & (t < p.drops[:, 4])).sum() for p in [plans[1, 0]] for t in (5.0, 15.0)]
    assert all(a > 0 for a in alive) and not np.array_equal(*[plans[1, 0].drops[:, 3] <= t for t in (5.0, 15.0)])
    # each blob acts where it lies: a flat scene stays flat far from every spot and drop, changes at their centres
    flat = np.full((3, 48, 64), 0.5, np.float32)
    plan = nuisances.LensPlan(dirt=np.array([[0.25, 0.5, 0.05, 0.6]]), drops=np.array([[0.75, 0.5, 0.05, 0.0, 1.0]]))
    out = nuisances.lens(flat, plan, 0.5)
    assert out[:, 24, 16].mean() < 0.4 and abs(out[:, 24, 48].mean() - 0.5) > 0.05
    assert np.allclose(out[:, :8], 0.5, atol=1e-3) and np.allclose(out[:, -8:], 0.5, atol=1e-3)
    assert np.allclose(nuisances.lens(flat, plan, 2.0)[:, :, 40:], 0.5, atol=1e-3)  # the drop is gone


def _pitch_roll_deg(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R = T[:, :3, :3]
    return np.rad2deg(np.arcsin(-R[:, 2, 0])), np.rad2deg(np.arctan2(R[:, 2, 1], R[:, 2, 2]))


def test_body_motion_moves_the_vehicle_in_6_dof_on_a_ground_that_is_not_a_plane(worlds):
    off, on = worlds(), worlds("body_motion")
    _same_except(_meta(off), _meta(on), set())
    for rel in _files(off):
        if rel.name == "timestamps_images.txt":
            assert (off / rel).read_bytes() == (on / rel).read_bytes(), rel
    pngs = [rel for rel in _files(off) if rel.suffix == ".png"]
    assert np.mean([not np.array_equal(*(cv2.imread(str(x / rel)) for x in (off, on))) for rel in pngs]) > 0.9
    # the same keyframes at the same places, now with height, pitch and roll; the labels carry them
    opts = BodyMotion()
    (_, flat), (_, body) = dataset.plan(BASE, 0), dataset.plan(with_nuisances(BASE, "body_motion"), 0)
    g = PoseGraph.from_dataset(on, check_images=False)
    for r, (a, b) in enumerate(zip(flat, body)):
        assert np.array_equal(a.T_w_v[:, :2, 3], b.T_w_v[:, :2, 3])
        src, dst, T = g.temporal_edges(r)
        assert np.abs(T[:, 2, 3]).max() > 0.005 and np.abs(T[:, 2, 0]).max() > np.deg2rad(0.2)  # dz, pitch
        assert np.abs(T[:, 2, 1]).max() > np.deg2rad(0.2)  # roll
    # the suspension alone: within its bounds, smooth between keyframes, another in every run
    still = with_nuisances(BASE, "body_motion")
    still = replace(still, nuisances=replace(still.nuisances, body_motion=replace(opts, grade=0.0)))
    _, susp = dataset.plan(still, 0)
    for kf in susp:
        pitch, roll = _pitch_roll_deg(kf.T_w_v)
        assert np.abs(pitch).max() <= opts.pitch_deg + 1e-9 and np.abs(pitch).max() > 0.3 * opts.pitch_deg
        assert np.abs(roll).max() <= opts.roll_deg + 1e-9 and np.abs(roll).max() > 0.3 * opts.roll_deg
        assert np.abs(kf.T_w_v[:, 2, 3]).max() <= opts.heave_m + 1e-9
        assert np.abs(np.diff(pitch)).max() < opts.pitch_deg  # keyframes a metre apart, waves of 2-8 m
    assert not np.allclose(_pitch_roll_deg(susp[0].T_w_v)[0][:10], _pitch_roll_deg(susp[1].T_w_v)[0][:10])
    # the ground: grade and camber of a few per cent under the keyframes, the vehicle standing on it
    terrain = nuisances.make_terrain(opts, 0)
    for kf in body:
        x, y = kf.T_w_v[:, 0, 3], kf.T_w_v[:, 1, 3]
        gx, gy = terrain.gradient(x, y)
        slope = np.hypot(gx, gy)
        assert 0.3 * opts.grade < np.sqrt(np.mean(slope**2)) < 3 * opts.grade
        assert np.abs(kf.T_w_v[:, 2, 3] - terrain.height(x, y)).max() <= opts.heave_m + 1e-9
    # and so does everything on it: a trunk or pole at its foot's height, a box down to its lowest corner's
    scene = render.make_run_scene(world.build_world(with_nuisances(BASE, "body_motion"), 0), 0)
    c = scene.cylinders.geom
    assert np.allclose(scene.cylinders.z0, terrain.height(c[:, 0], c[:, 1]))
    b = scene.boxes.geom
    for sx, sy in ((1, 1), (-1, -1)):
        x = b[:, 0] + np.cos(b[:, 2]) * sx * b[:, 3] - np.sin(b[:, 2]) * sy * b[:, 4]
        y = b[:, 1] + np.sin(b[:, 2]) * sx * b[:, 3] + np.cos(b[:, 2]) * sy * b[:, 4]
        assert np.all(scene.boxes.z0 <= terrain.height(x, y) + 1e-9)


def test_the_ground_is_right_under_pitch_and_roll(worlds):
    """The road's disparity in a stereo pair rendered pitched by 3 deg and rolled by 2 deg equals f * baseline over
    the true depth, found here without the renderer: on the plane, and on the terrain by bisection along each ray;
    and the renderer's depth is that depth wherever it sees the ground."""
    w = world.build_world(BASE, 0)
    _, kfs = dataset.plan(BASE, 0)
    rig = render.make_rig(128, 96)
    K = np.array([[rig.f, 0, rig.cu], [0, rig.f, rig.cv], [0, 0, 1.0]])
    tilt = np.eye(4)
    tilt[:3, :3] = nuisances.so3_exp([np.deg2rad(2.0), np.deg2rad(3.0), 0.0])
    for grade in (0.0, 0.05):
        preset = with_nuisances(BASE, "body_motion")
        preset = replace(preset, nuisances=replace(preset.nuisances, body_motion=replace(BodyMotion(), grade=grade)))
        terrain = nuisances.make_terrain(preset.nuisances.body_motion, 0)
        wt = replace(w, preset=preset, terrain=terrain)
        ren = render.Renderer(wt, rig)
        scene = render.make_run_scene(wt, 0)
        T = kfs[0].T_w_v[3] @ tilt
        T[2, 3] += 0.0 if terrain is None else float(terrain.height(T[0, 3], T[1, 3]))
        left, right = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in ren.render_stereo(scene, T, 0))
        # the true ground depth of every pixel of the left camera
        T_w_c = T @ geometry.invert(rig.T_s_v)
        v, u = np.mgrid[0:96, 0:128].astype(float)
        ray = T_w_c[:3, :3] @ (np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)]))
        O = T_w_c[:3, 3]
        lo, hi = np.zeros(u.size), np.full(u.size, 200.0)
        for _ in range(60):  # bisection on O + t ray being above the ground
            mid = (lo + hi) / 2
            p = O[:, None] + mid * ray
            ground = 0.0 if terrain is None else terrain.height(p[0], p[1])
            above = p[2] > ground
            lo, hi = np.where(above, mid, lo), np.where(above, hi, mid)
        true = np.where(hi < 199.0, hi, np.inf).reshape(96, 128)
        depth = ren.depth(scene, T)
        both = np.isfinite(true) & np.isfinite(depth)
        err = np.where(both, np.abs(np.where(both, depth, 0) - np.where(both, true, 0)), np.inf)
        on_ground = err < 0.01 * true  # elsewhere an object stands in front of the ground
        assert on_ground.mean() > 0.4 and np.median(err[on_ground] / true[on_ground]) < 1e-4
        road = np.zeros((96, 128), np.uint8)
        road[60:93, 25:103] = 255
        road[~on_ground] = 0
        pts = cv2.goodFeaturesToTrack(left, 300, 0.005, 3, mask=road)
        found, status, _ = cv2.calcOpticalFlowPyrLK(left, right, pts, None, winSize=(9, 9), maxLevel=2)
        ok = status.ravel() == 1
        uv = pts.reshape(-1, 2)[ok]
        disparity = uv[:, 0] - found.reshape(-1, 2)[ok, 0]
        z = true[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)]
        assert ok.sum() > 20
        ratio = float(np.median(disparity * z / (rig.f * rig.baseline_m)))
        assert abs(ratio - 1) < 0.03, f"grade {grade}: measured/true disparity {ratio:.4f}"
