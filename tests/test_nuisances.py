"""The synthetic world's nuisances (docs/data.md): each one, turned on, changes what it should and nothing else,
compared with the same world (preset, seed) with it off; each draws from its own random stream; the readers keep
reading what a user would have and expose the truth beside it."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import replace

import numpy as np
import pytest

from deepmel_jax import geometry
from deepmel_jax.data import synth
from deepmel_jax.data.calibration import load_calibration
from deepmel_jax.data.synth import dataset, world
from deepmel_jax.data.synth.presets import NUISANCES, CalibrationError, Nuisances, RunSpec, get_preset, with_nuisances
from deepmel_jax.errors import ConfigError, DatasetError

# the smallest world worth rendering: two runs of the tiny loop (a sunny teach, a snowy night), 32x24 images
BASE = replace(
    get_preset("tiny"),
    name="nuisance-test",
    width=32,
    height=24,
    keyframe_dist_m=0.5,
    margin_m=8.0,
    view_dist_m=20.0,
    runs=(
        RunSpec("Teach", 12.0, "green", "sunny", split="teach"),
        RunSpec("Night / Snow", 22.0, "snow", "snowing", headlights=True, split="train", day_of_year=25),
    ),
)


@pytest.fixture(scope="module")
def worlds(tmp_path_factory):
    """worlds(*names): BASE generated (seed 0) with the named nuisances on, once per module and set of names.

    The static world (loop, objects, ground texture: most of a generation's time) is built once and handed to every
    generation with its own preset, which is what build_world would return: no nuisance here changes it."""
    root = tmp_path_factory.mktemp("nuisances")
    cache = {}
    static = {}
    real = world.build_world

    def build_once(preset, seed):
        if seed not in static:
            static[seed] = real(replace(preset, nuisances=Nuisances()), seed)
        return replace(static[seed], preset=preset)

    def get(*names):
        key = tuple(sorted(names))
        if key not in cache:
            out = root / ("+".join(key) or "off")
            cache[key] = synth.generate(with_nuisances(BASE, *key), out, seed=0, workers=1, progress=False)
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
