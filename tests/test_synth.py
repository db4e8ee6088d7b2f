"""The synthetic world: stereo geometry, labels against image evidence, layout, determinism and safe writing."""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import replace

import cv2
import numpy as np
import pytest

from deepmel_jax import geometry
from deepmel_jax.config import DataConfig
from deepmel_jax.data import synth
from deepmel_jax.data.posegraph import PoseGraph
from deepmel_jax.data.synth import dataset, render, world
from deepmel_jax.errors import ConfigError, DatasetError


def _files(root):
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())


def _ground_depth(meta, us, vs):
    """Depth (camera z) of the flat ground seen at pixels (us, vs), from dataset.json's intrinsics and T_s_v."""
    cam = meta["camera"]
    T_v_s = geometry.invert(np.array(meta["T_s_v"]))
    ray = np.stack([(us - cam["cu"]) / cam["f"], (vs - cam["cv"]) / cam["f"], np.ones_like(us, float)]).reshape(3, -1)
    dv = T_v_s[:3, :3] @ ray
    return (-T_v_s[2, 3] / dv[2]).reshape(np.shape(us))


def test_tiny_loads_with_metadata(tiny_synth):
    g = PoseGraph.from_dataset(tiny_synth)
    meta = g.meta
    assert len(g.runs) >= 3 and g.closed_loop
    assert g.image_size == (meta["camera"]["width"], meta["camera"]["height"]) == (128, 96)
    assert all(20 <= len(g.poses(r)) <= 60 for r in g.runs)
    assert meta["preset"] == "tiny" and meta["seed"] == 0 and meta["generator_version"] == synth.GENERATOR_VERSION
    assert [m["run"] for m in meta["runs"]] == g.runs
    assert meta["runs"][0]["split"] == "teach"
    assert {m["split"] for m in meta["runs"][1:]} <= {"train", "val", "test"}
    cam = meta["camera"]
    assert cam["f"] == pytest.approx(388 * 128 / 512) and cam["baseline_m"] == pytest.approx(0.24)
    assert np.allclose(meta["T_s_v"], render.T_S_V)
    for r in g.repeat_runs:  # repeats carry their own temporal file, consistent with the graph
        src, dst, T = g.temporal_edges(r)
        a = np.stack([np.full_like(src, r), src], 1)
        b = np.stack([np.full_like(dst, r), dst], 1)
        assert np.allclose(T, g.relative_transforms(a, b), atol=1e-9)
    # no half-written leftovers next to or inside the dataset
    assert not any(p.name.startswith(".") for p in tiny_synth.parent.iterdir())
    assert not any(p.name.startswith(".") for p in tiny_synth.rglob("*"))


def test_spatial_edges_go_to_the_nearest_teach_keyframe(tiny_synth):
    g = PoseGraph.from_dataset(tiny_synth, check_images=False)
    n = g.num_teach
    for r in g.repeat_runs:
        d = g.run(r)
        dist = np.linalg.norm(d.T_teach_this[:, :2, 3], axis=1)
        for step in (-1, 1):
            nb = (d.teach_pose + step) % n
            a = np.stack([np.full_like(d.poses, r), d.poses], 1)
            b = np.stack([np.zeros_like(nb), nb], 1)
            other = np.linalg.norm(g.relative_transforms(a, b)[:, :2, 3], axis=1)
            assert np.all(dist <= other + 1e-9)
        # labels: lateral offsets and heading deviations of a real repeat, keyframes ~0.25 m apart
        xyt = geometry.se3_to_xytheta(d.T_teach_this)
        assert np.abs(xyt[:, 0]).max() < 0.3 and np.abs(xyt[:, 1]).max() <= 0.45
        assert np.abs(xyt[:, 2]).max() < np.deg2rad(30)
    src, dst, T = g.temporal_edges(0)
    step = np.linalg.norm(T[:, :2, 3], axis=1)
    assert np.median(step) == pytest.approx(0.25, abs=0.06)


def test_ground_disparity_matches_the_rig_within_3_percent(tiny_synth):
    """The road's disparity, tracked to sub-pixel precision from the left image into the right, equals
    f * baseline / depth (analytic ground depth from dataset.json) within 3 % at the median, every condition:
    catches a right camera placed off the stated baseline or a focal length off by a few percent."""
    meta = json.loads((tiny_synth / "dataset.json").read_text())
    cam = meta["camera"]
    W, H = cam["width"], cam["height"]
    road = np.zeros((H, W), np.uint8)
    road[int(H * 0.62) : H - 3, int(W * 0.2) : int(W * 0.8)] = 255
    g = PoseGraph.from_dataset(tiny_synth, check_images=False)
    for r in g.runs:
        k = int(g.poses(r)[len(g.poses(r)) // 2])
        left, right = (cv2.imread(str(g.image_path((r, k), s)), cv2.IMREAD_GRAYSCALE) for s in ("left", "right"))
        pts = cv2.goodFeaturesToTrack(left, 300, 0.005, 3, mask=road)
        assert pts is not None and len(pts) > 30, f"run {r}: too few corners on the road"
        stop = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3)
        found, status, _ = cv2.calcOpticalFlowPyrLK(left, right, pts, None, winSize=(9, 9), maxLevel=2, criteria=stop)
        ok = status.ravel() == 1
        uv = pts.reshape(-1, 2)[ok]
        disparity = uv[:, 0] - found.reshape(-1, 2)[ok, 0]
        expected = cam["f"] * cam["baseline_m"] / _ground_depth(meta, uv[:, 0], uv[:, 1])
        assert ok.sum() > 30, f"run {r}: too few road corners tracked into the right image"
        ratio = float(np.median(disparity / expected))
        assert abs(ratio - 1) < 0.03, f"run {r}: measured/analytic disparity {ratio:.4f}"


def _stereo_points(left, right, rig, sift):
    kl, dl = sift.detectAndCompute(left, None)
    kr, dr = sift.detectAndCompute(right, None)
    pts = {}
    for m in cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(dl, dr):
        (ul, vl), (ur, vr) = kl[m.queryIdx].pt, kr[m.trainIdx].pt
        if abs(vl - vr) < 0.8 and ul - ur > 0.5:
            z = rig.f * rig.baseline_m / (ul - ur)
            pts[m.queryIdx] = ((ul - rig.cu) * z / rig.f, (vl - rig.cv) * z / rig.f, z)
    return kl, dl, pts


def test_labels_agree_with_pnp_on_rendered_images(tiny_synth):
    """Features matched between two rendered keyframes (stereo depth + PnP) give the labelled relative pose."""
    g = PoseGraph.from_dataset(tiny_synth, check_images=False)
    preset = synth.get_preset("tiny")
    w = world.build_world(preset, 0)
    _, kfs = dataset.plan(preset, 0)
    rig = render.make_rig(384, 288)  # larger than the dataset's images so SIFT finds enough features
    ren = render.Renderer(w, rig)
    day = render.make_run_scene(w, 0)  # render both in daylight: this checks geometry, not appearance
    K = np.array([[rig.f, 0, rig.cu], [0, rig.f, rig.cv], [0, 0, 1.0]])
    sift = cv2.SIFT_create()
    r = g.repeat_runs[0]
    pairs = [((0, 4), (0, 5)), ((r, 10), (0, int(g.localized_to(r, 10)))), ((r, 20), (0, int(g.localized_to(r, 20))))]
    for a, b in pairs:
        la, ra = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in ren.render_stereo(day, kfs[a[0]].T_w_v[a[1]], 0))
        lb = cv2.cvtColor(ren.render_stereo(day, kfs[b[0]].T_w_v[b[1]], 1)[0], cv2.COLOR_RGB2GRAY)
        kl, dl, pts = _stereo_points(la, ra, rig, sift)
        kb, db = sift.detectAndCompute(lb, None)
        ms = [m for m in cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(dl, db) if m.queryIdx in pts]
        obj = np.array([pts[m.queryIdx] for m in ms])
        img = np.array([kb[m.trainIdx].pt for m in ms])
        assert len(ms) >= 12, f"{a}->{b}: only {len(ms)} matches"
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            obj, img, K, None, reprojectionError=1.5, iterationsCount=300, flags=cv2.SOLVEPNP_EPNP
        )
        ok, rvec, tvec = cv2.solvePnP(obj[inl[:, 0]], img[inl[:, 0]], K, None, rvec, tvec, useExtrinsicGuess=True)
        T_cb_ca = geometry.make_se3(cv2.Rodrigues(rvec)[0], tvec.ravel())
        est = geometry.se3_to_xytheta(geometry.invert(render.T_S_V) @ T_cb_ca @ render.T_S_V)
        label = geometry.se3_to_xytheta(g.relative_transform(a, b))
        # PnP reaches 0.05-0.25 cm and 0.005-0.05 deg on these pairs: 1 cm / 0.2 deg leaves it room, not a label
        # off by a centimetre (4 cm / 0.5 deg did)
        assert np.abs(est[:2] - label[:2]).max() < 0.01, f"{a}->{b}: PnP {est} vs label {label}"
        assert abs(est[2] - label[2]) < np.deg2rad(0.2), f"{a}->{b}: PnP {est} vs label {label}"


def test_same_seed_is_identical_and_parallel_equals_serial(tiny_synth, tmp_path):
    again = synth.generate("tiny", tmp_path / "tiny2", seed=0, workers=2, progress=False)
    files = _files(tiny_synth)
    assert files == _files(again)
    for rel in files:
        if rel.suffix == ".txt" or rel.name == "dataset.json":
            assert (tiny_synth / rel).read_bytes() == (again / rel).read_bytes(), rel
    for rel in [f for f in files if f.suffix == ".png"][::7]:
        a = cv2.imread(str(tiny_synth / rel), cv2.IMREAD_UNCHANGED)
        b = cv2.imread(str(again / rel), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(a, b), rel
    # a finished dataset is reused as it is
    assert synth.generate("tiny", again, seed=0, workers=1, progress=False) == again


def test_different_seed_gives_a_different_world(tiny_synth, tmp_path):
    small = replace(synth.get_preset("tiny"), runs=synth.get_preset("tiny").runs[:1])
    other = synth.generate(small, tmp_path / "s1", seed=1, workers=1, progress=False)
    a = cv2.imread(str(tiny_synth / "run_000000/images/left/000005.png"))
    b = cv2.imread(str(other / "run_000000/images/left/000005.png"))
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 5


def test_interrupted_generation_leaves_no_dataset_and_rerun_finishes(tmp_path, monkeypatch):
    base = synth.get_preset("tiny")
    small = replace(base, runs=base.runs[:2], chunk=16)
    out = tmp_path / "small"
    real = dataset._render_task
    calls = []

    def dying(task):
        if len(calls) == 2:
            raise KeyboardInterrupt  # like Ctrl-C in the middle of a run
        calls.append(task[1:3])
        return real(task)

    monkeypatch.setattr(dataset, "_render_task", dying)
    with pytest.raises(KeyboardInterrupt):
        synth.generate(small, out, seed=0, workers=1, progress=False)
    assert not out.exists()
    with pytest.raises(DatasetError, match="dataset folder does not exist"):
        PoseGraph.from_dataset(out)
    monkeypatch.setattr(dataset, "_render_task", real)
    done = synth.generate(small, out, seed=0, workers=1, progress=False)
    g = PoseGraph.from_dataset(done)
    assert g.runs == [0, 1]
    fresh = synth.generate(small, tmp_path / "fresh", seed=0, workers=1, progress=False)
    for rel in _files(fresh):
        if rel.suffix == ".png":
            assert np.array_equal(cv2.imread(str(fresh / rel)), cv2.imread(str(done / rel))), rel
        else:
            assert (fresh / rel).read_bytes() == (done / rel).read_bytes(), rel


def test_existing_foreign_folder_is_refused(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match="exists"):
        synth.generate("tiny", tmp_path / "x", progress=False)
    with pytest.raises(ConfigError, match="choose one of"):
        synth.generate("no-such-preset", tmp_path / "y", progress=False)


def test_ensure_dataset_uses_path_or_cache(tiny_synth, tmp_path, monkeypatch):
    assert synth.ensure_dataset(DataConfig(path=str(tiny_synth))) == tiny_synth
    with pytest.raises(DatasetError, match="does not exist"):
        synth.ensure_dataset(DataConfig(path=str(tmp_path / "missing")))
    monkeypatch.setenv("DEEPMEL_CACHE", str(tmp_path / "cache"))
    cached = synth.cached_path("tiny", 0)
    assert cached.parent == tmp_path / "cache" / "synth"
    assert cached.name.startswith(f"tiny-seed0-v{synth.GENERATOR_VERSION}-")
    cached.parent.mkdir(parents=True)
    shutil.copytree(tiny_synth, cached)

    def no_generation(*a, **k):
        raise AssertionError("a finished cached dataset must be reused")

    monkeypatch.setattr(dataset, "generate", no_generation)
    assert synth.ensure_dataset(DataConfig(preset="tiny", synth_seed=0)) == cached
    # data.cache_dir wins over $DEEPMEL_CACHE
    assert synth.cached_path("tiny", 0, DataConfig(cache_dir=str(tmp_path / "c2"))).parent.parent == tmp_path / "c2"
    # another generator (or preset) gets its own folder: nothing a running job reads is ever replaced
    other = replace(synth.get_preset("tiny"), width=64)
    assert synth.cached_path(other, 0) != cached


def test_night_is_dark_beyond_the_headlights_and_snow_is_bright(tiny_synth):
    """At the same places: night is dark beyond the headlights but lit near the robot, snow is bright."""
    g = PoseGraph.from_dataset(tiny_synth, check_images=False)
    stats = {}
    for m in g.meta["runs"]:
        r = m["run"]
        top, bottom, whole = [], [], []
        for place in (5, 10, 20):
            k = int(g.poses(r)[np.argmin(g.chain_distance(g.run(r).teach_pose, place))])
            img = cv2.imread(str(g.image_path((r, k), "left")))
            h = img.shape[0]
            top.append(img[: int(0.4 * h)].mean())
            bottom.append(img[int(0.75 * h) :].mean())
            whole.append(img.mean())
        stats[m["name"]] = (np.mean(top), np.mean(bottom), np.mean(whole))
    assert stats["Night"][0] < 0.5 * stats["Teach"][0]
    assert stats["Night"][1] > 40  # the headlight cone lights the near ground: dark, not black
    assert stats["Snow"][2] > 1.3 * stats["Teach"][2]


def test_preview_writes_sheet_and_plot(tiny_synth, tmp_path):
    sheet, plot = synth.preview(tiny_synth, tmp_path)
    img = cv2.imread(str(sheet))
    n_runs = len(PoseGraph.from_dataset(tiny_synth, check_images=False).runs)
    assert img is not None and img.shape[0] > n_runs * 150
    assert cv2.imread(str(plot)) is not None


def test_cli_refuses_an_unknown_preset_and_a_taken_folder(tmp_path, capsys):
    from deepmel_jax.synth import main

    with pytest.raises(SystemExit) as e:
        main(["--preset", "nope", "--out", str(tmp_path / "a")])
    assert e.value.code == 2 and "nope" in capsys.readouterr().err
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "f").write_text("")
    assert main(["--preset", "tiny", "--out", str(tmp_path / "taken")]) == 2
    assert "error:" in capsys.readouterr().err


def test_presets_are_what_the_issue_asks():
    from deepmel_jax.data.synth import PRESETS

    d = PRESETS["default"]
    names = [r.name for r in d.runs if r.split == "test"]
    assert {"Morning", "Sun Flare", "Day", "Evening", "Night"} <= set(names) and len(names) >= 5
    assert len(d.runs) - 1 >= 12 and (d.width, d.height) == (128, 96)
    assert {r.season for r in d.runs} >= {"green", "snow"} and any(r.headlights for r in d.runs)
    train = {(r.season, r.headlights) for r in d.runs if r.split == "train"}
    assert all((r.season, r.headlights) in train for r in d.runs if r.split == "val")
    itd, ms = PRESETS["in-the-dark"], PRESETS["multi-season"]
    assert len(itd.runs) - 1 == 45 and itd.path_length_m == 250 and (itd.width, itd.height) == (512, 384)
    assert len(ms.runs) - 1 == 138 and ms.path_length_m == 160 and (ms.width, ms.height) == (512, 384)
    assert [r.season for r in ms.runs][1] == "snow" and ms.runs[-1].season == "green"
    assert len({r.time_of_day for r in itd.runs[1:]}) == 45  # a day-night cycle, one repeat every ~30 min


def test_default_256_is_the_default_world_at_twice_the_side():
    import dataclasses

    from deepmel_jax.data.synth import PRESETS

    d, hr = PRESETS["default"], PRESETS["default-256"]
    assert (hr.width, hr.height) == (2 * d.width, 2 * d.height)
    same = {f.name for f in dataclasses.fields(d)} - {"name", "description", "width", "height"}
    assert {k: getattr(hr, k) for k in same} == {k: getattr(d, k) for k in same}
    # the renderer's size changes neither the keyframes nor the labels
    (_, kd), (_, kh) = dataset.plan(d, 0), dataset.plan(hr, 0)
    assert len(kd) == len(kh) and all(np.array_equal(a.T_w_v, b.T_w_v) for a, b in zip(kd, kh))


def _golden_digest() -> str:
    """sha256 of what the generator decides for the `tiny` preset: every run's keyframe poses and localization
    labels, and one 16x12 stereo pair per run (so each run's conditions are rendered)."""
    preset = synth.get_preset("tiny")
    w = world.build_world(preset, 0)
    _, kfs = dataset.plan(preset, 0)
    ren = render.Renderer(w, render.make_rig(16, 12))
    h = hashlib.sha256()
    for r, kf in enumerate(kfs):
        h.update(np.round(kf.T_w_v, 9).tobytes())
        for img in ren.render_stereo(render.make_run_scene(w, r), kf.T_w_v[3], [0, r, 3]):
            h.update(np.ascontiguousarray(img).tobytes())
    return h.hexdigest()


GOLDEN_VERSION, GOLDEN_DIGEST = 5, "2a69c1524b0758a8986b9f82c5aa6cfab7c2e6e6ef9ac5254db09bd16d159baf"


def test_generator_output_matches_its_version():
    """The cache key is GENERATOR_VERSION, not the source: a change to what the generator writes must bump it."""
    digest = _golden_digest()
    assert (synth.GENERATOR_VERSION, digest) == (GOLDEN_VERSION, GOLDEN_DIGEST), (
        "the synthetic generator's output changed: bump GENERATOR_VERSION in deepmel_jax/data/synth/dataset.py (so "
        "caches of the old output are not reused), then set this test's GOLDEN_VERSION to it and GOLDEN_DIGEST to "
        f"{digest!r}"
    )


def test_cache_key_is_the_preset_and_the_version(monkeypatch):
    tiny = synth.get_preset("tiny")
    assert synth.cached_path(replace(tiny, description="reworded"), 0) == synth.cached_path(tiny, 0)
    assert synth.cached_path(replace(tiny, texel_m=0.05), 0) != synth.cached_path(tiny, 0)
    before = dataset.fingerprint(tiny)
    monkeypatch.setattr(dataset, "GENERATOR_VERSION", synth.GENERATOR_VERSION + 1)
    assert dataset.fingerprint(tiny) != before
