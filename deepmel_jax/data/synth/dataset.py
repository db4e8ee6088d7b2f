"""Write a preset of the synthetic world to disk in the UTIAS VT&R layout, safely and in parallel.

Generation fills a hidden temporary folder next to the target and renames it at the end, so an interrupted run
never leaves a half dataset that loads; rerunning finishes the job. An flock on a hidden lock file (released by
the kernel when its holder dies) makes a second generator of the same folder wait and reuse the first one's
result; render workers die with their parent. Rendering itself lives in render.py.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import multiprocessing
import os
import shutil
import signal
import sys
from pathlib import Path

import cv2
import numpy as np

from ... import config, geometry
from ...errors import ConfigError, DatasetError
from ..posegraph import image_path, write_run
from . import nuisances
from . import world as world_mod
from .conditions import make_look
from .presets import Preset, get_preset
from .render import Frame, Renderer, make_rig, make_run_scene

# Bump when the written images or labels change (tests/test_synth.py's golden render fails until you do): the
# cache key is this number and the preset's fields, so a change that renders differently must say so here.
GENERATOR_VERSION = 5
_DONE = ".chunks"
_STATE = ".state.json"


def _resolve(preset: str | Preset) -> Preset:
    return preset if isinstance(preset, Preset) else get_preset(preset)


def fingerprint(preset: Preset) -> str:
    """A digest of the preset's fields (its description aside) and GENERATOR_VERSION, so a changed preset or
    generator never reuses or resumes files written by another, while an edited comment changes nothing."""
    fields = dataclasses.asdict(preset)
    del fields["description"]
    del fields["nuisances"]
    if preset.nuisances.on():  # only when one is on: a preset without nuisances keeps its fingerprint
        fields["nuisances"] = preset.nuisances.on()
    key = json.dumps({"generator_version": GENERATOR_VERSION, "preset": fields}, sort_keys=True)
    return hashlib.sha1(key.encode()).hexdigest()[:16]


def plan(preset: Preset, seed: int) -> tuple[world_mod.LoopPath, list[world_mod.Keyframes]]:
    """The loop and every run's keyframes (cheap: no ground texture, no objects)."""
    path = world_mod.make_path(preset.path_length_m, preset.path_aspect, np.random.default_rng([seed, 7]))
    kfs = [world_mod.run_keyframes(path, preset, spec, r, seed) for r, spec in enumerate(preset.runs)]
    return path, kfs


def metadata(preset: Preset, seed: int, kfs: list[world_mod.Keyframes], path_length_m: float) -> dict:
    rig = make_rig(preset.width, preset.height)
    meta = {
        "generator": "deepmel_jax.synth",
        "generator_version": GENERATOR_VERSION,
        "preset": preset.name,
        "preset_fingerprint": fingerprint(preset),
        "seed": int(seed),
        "description": preset.description,
        "camera": rig.as_json(),
        "T_s_v": rig.T_s_v.tolist(),
        "T_s_v_right": rig.T_cam_v("right").tolist(),
        "path_length_m": round(float(path_length_m), 3),
        "keyframe_dist_m": preset.keyframe_dist_m,
        "keyframe_angle_deg": preset.keyframe_angle_deg,
        "runs": [dict(spec.as_json(r), num_keyframes=len(kfs[r].s)) for r, spec in enumerate(preset.runs)],
    }
    nz = preset.nuisances
    if nz.on():
        meta["nuisances"] = nz.on()
    if nz.motion_blur is not None:
        for r, entry in enumerate(meta["runs"]):
            gain = make_look(preset.runs[r], r, seed).exposure
            entry["exposure_ms"] = round(nuisances.exposure_s(nz.motion_blur, gain) * 1e3, 3)
    if nz.calibration_error is not None:
        # the user's calibration is off by the drawn error; the rendered rig is written apart as the truth
        camera, T_right, error = nuisances.calibration_error(nz.calibration_error, meta["camera"], rig.T_s_v, seed)
        meta["calibration_truth"] = {
            "camera": meta["camera"],
            "T_s_v": meta["T_s_v"],
            "T_s_v_right": meta["T_s_v_right"],
            "error": error,
        }
        meta["camera"], meta["T_s_v_right"] = camera, T_right.tolist()
    return meta


TRUTH = "truth"  # with pose_noise: the exact pose graph, in the same layout (no images)


def _write_transforms(root: Path, kfs: list[world_mod.Keyframes], preset: Preset | None = None, seed: int = 0) -> None:
    """Every run's transforms and timestamps: the exact edges, or with pose_noise an estimator's edges and the
    exact ones in truth/."""
    noise = preset.nuisances.pose_noise if preset is not None else None
    teach = kfs[0]
    Tw = teach.T_w_v
    n = len(Tw)
    temporal = np.stack([geometry.invert(Tw[(k + 1) % n]) @ Tw[k] for k in range(n)])  # closed loop: last -> 0
    s_loop = np.append(teach.s, teach.s[-1] + np.linalg.norm(Tw[0, :3, 3] - Tw[-1, :3, 3]))  # the closing edge's end
    runs = [(0, temporal, None, teach, 0.5 * (s_loop[:-1] + s_loop[1:]))]
    for r in range(1, len(kfs)):
        j, T = world_mod.localize(teach, kfs[r])
        Tr = kfs[r].T_w_v
        temporal = np.stack([geometry.invert(Tr[k + 1]) @ Tr[k] for k in range(len(Tr) - 1)])
        runs.append((r, temporal, (j, T), kfs[r], 0.5 * (kfs[r].s[:-1] + kfs[r].s[1:])))
    for r, temporal, spatial, kf, s_edges in runs:
        targets = [(root, temporal, spatial)]
        if noise is not None:
            rng = nuisances.pose_noise_rng(seed, r)
            est_t = nuisances.noisy_edges(noise, temporal, s_edges, rng)
            est_s = None if spatial is None else (spatial[0], nuisances.noisy_edges(noise, spatial[1], kf.s, rng))
            targets = [(root / TRUTH, temporal, spatial), (root, est_t, est_s)]
        for where, t_edges, s_pairs in targets:
            sp = None if s_pairs is None else list(zip(s_pairs[0].tolist(), s_pairs[1]))
            write_run(where, r, list(t_edges), spatial=sp, t_ns=kf.t_ns.tolist(), closed_loop=r == 0)


def _is_complete(out: Path, preset: Preset, seed: int) -> bool:
    try:
        meta = json.loads((out / "dataset.json").read_text())
    except (OSError, ValueError):
        return False
    return (
        meta.get("preset") == preset.name
        and meta.get("seed") == seed
        and meta.get("generator_version") == GENERATOR_VERSION
        and meta.get("preset_fingerprint") == fingerprint(preset)
    )


# ----------------------------------------------------------------------------------------------- workers

_WORKER: dict = {}


def _die_with_parent(parent_pid: int) -> None:
    """Have the kernel kill this worker when its parent dies (Linux), so a generator killed mid-write leaves no
    orphan still writing into the folder that the next generator resumes."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # not Linux: an orphan finishes its chunk at most; its images are rewritten identically
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)


def _pool_init(preset: Preset, seed: int, parent_pid: int) -> None:
    _die_with_parent(parent_pid)
    cv2.setNumThreads(1)  # one process per core; OpenCV's own threads would only contend
    _init_worker(preset, seed)


def _init_worker(preset: Preset, seed: int) -> None:
    w = world_mod.build_world(preset, seed)
    _WORKER.clear()
    _WORKER.update(world=w, renderer=Renderer(w, make_rig(preset.width, preset.height)), scenes={})


def png_params(compression: int) -> list[int]:
    """PNG settings: Huffman-only coding of SUB-filtered rows, measured faster than zlib's default on noisy
    images and no larger."""
    return [
        cv2.IMWRITE_PNG_COMPRESSION,
        int(compression),
        cv2.IMWRITE_PNG_STRATEGY,
        cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
        cv2.IMWRITE_PNG_FILTER,
        cv2.IMWRITE_PNG_FILTER_SUB,
    ]


def _render_task(task) -> int:
    root, run, k0, T_w_v, seed, compression, frames = task
    scenes = _WORKER["scenes"]
    if run not in scenes:
        scenes.clear()  # tasks arrive run by run; keep one run's scene (its ground texture is large)
        scenes[run] = make_run_scene(_WORKER["world"], run)
    scene = scenes[run]
    renderer = _WORKER["renderer"]
    params = png_params(compression)
    for i, T in enumerate(T_w_v):
        k = k0 + i
        left, right = renderer.render_stereo(scene, T, [seed, run, k], frames[i])
        for side, img in (("left", left), ("right", right)):
            p = image_path(root, (run, k), side)
            if not cv2.imwrite(str(p), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), params):
                raise OSError(f"{p}: cv2.imwrite failed")
    (Path(root) / _DONE / f"{run:06d}_{k0:06d}").write_text("")
    return len(T_w_v)


# ----------------------------------------------------------------------------------------------- entry point


def generate(
    preset: str | Preset, out: str | Path, seed: int = 0, workers: int | None = None, progress: bool = True
) -> Path:
    """Render `preset` with `seed` into `out` (UTIAS layout + dataset.json) and return `out`.

    Reuses a finished dataset at `out`; resumes an interrupted one. `workers` processes render in parallel
    (default: one per CPU core; 1 renders in this process). The same seed gives identical files.
    """
    preset = _resolve(preset)
    if workers is not None and workers < 1:
        raise ConfigError(f"synth workers: expected a positive number of processes, got {workers}")
    out = Path(out)
    if _is_complete(out, preset, seed):
        return out
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise DatasetError(f"{out.parent}: cannot create the output folder ({e})") from None
    with _exclusive(out.parent / f".{out.name}.lock"):  # another process generating the same folder: wait
        # checked under the lock: a generator that just finished renamed its complete folder into place
        if _is_complete(out, preset, seed):
            return out
        if out.exists():
            raise DatasetError(
                f"{out}: exists but is not a finished '{preset.name}' seed {seed} dataset of synth "
                f"version {GENERATOR_VERSION}; remove it or choose another --out"
            )
        try:
            _generate_locked(preset, out, seed, workers, progress)
        except OSError as e:  # a full disk, a read-only folder: the partial folder stays for a rerun
            raise DatasetError(
                f"{out}: cannot write the dataset ({e.__class__.__name__}: {e}); fix it and rerun to finish"
            ) from None
    return out


@contextlib.contextmanager
def _exclusive(lock_path: Path):
    """Hold an exclusive flock on `lock_path`, waiting for any other holder; the file is removed on release.

    The kernel drops the lock when its holder dies, however it dies. Removing the file while still holding it
    is safe because a waiter that then gets the lock checks that the path still names the file it locked, and
    starts over on a fresh file when it does not.
    """
    while True:
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise DatasetError(f"{lock_path}: cannot create the generator's lock file ({e})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            try:
                current = os.stat(lock_path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                current = False
        except BaseException:
            os.close(fd)
            raise
        if current:
            break
        os.close(fd)  # the previous holder removed this file on release: lock the new one
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            lock_path.unlink()
        os.close(fd)


@contextlib.contextmanager
def _without_main_module():
    """Start spawn workers without re-importing the caller's __main__ (e.g. the trainer, which imports jax: seconds
    per worker); the workers only need this module, and nothing they run lives in __main__."""
    main = sys.modules.get("__main__")
    saved = {k: main.__dict__[k] for k in ("__spec__", "__file__") if main is not None and k in main.__dict__}
    try:
        if main is not None:
            main.__dict__["__spec__"] = None
            main.__dict__.pop("__file__", None)
        yield
    finally:
        if main is not None:
            main.__dict__.update(saved)
            if "__spec__" not in saved:
                main.__dict__.pop("__spec__", None)


def _generate_locked(preset: Preset, out: Path, seed: int, workers: int | None, progress: bool) -> None:
    tmp = out.parent / f".{out.name}.partial"
    state = {
        "preset": preset.name,
        "seed": seed,
        "generator_version": GENERATOR_VERSION,
        "preset_fingerprint": fingerprint(preset),
    }
    if _is_complete(tmp, preset, seed):  # dataset.json is written last: killed while tidying up or renaming
        _finish(tmp, out)
        return
    if tmp.exists():
        try:
            same = json.loads((tmp / _STATE).read_text()) == state
        except (OSError, ValueError):
            same = False
        if not same:
            shutil.rmtree(tmp)
    (tmp / _DONE).mkdir(parents=True, exist_ok=True)
    (tmp / _STATE).write_text(json.dumps(state))
    path, kfs = plan(preset, seed)
    _write_transforms(tmp, kfs, preset, seed)
    done = set(p.name for p in (tmp / _DONE).iterdir())
    tasks = []
    for r, kf in enumerate(kfs):
        for side in ("left", "right"):
            (tmp / f"run_{r:06d}" / "images" / side).mkdir(parents=True, exist_ok=True)
        for k0 in range(0, len(kf.s), preset.chunk):
            if f"{r:06d}_{k0:06d}" not in done:
                ks = range(k0, min(k0 + preset.chunk, len(kf.s)))
                frames = [Frame(t_s=(int(kf.t_ns[k]) - int(kf.t_ns[0])) * 1e-9, twist=kf.twist[k]) for k in ks]
                tasks.append((str(tmp), r, k0, kf.T_w_v[k0 : k0 + preset.chunk], seed, preset.png_compression, frames))
    total = sum(len(t[3]) for t in tasks)
    n_workers = max(1, min(workers or os.cpu_count() or 1, len(tasks) or 1))
    from tqdm import tqdm

    with tqdm(total=total, unit="kf", desc=f"synth {preset.name}", disable=not progress or total == 0) as bar:
        if n_workers == 1:
            if tasks:
                _init_worker(preset, seed)
            for t in tasks:
                bar.update(_render_task(t))
        else:
            ctx = multiprocessing.get_context("spawn")
            with _without_main_module():
                pool = ctx.Pool(n_workers, initializer=_pool_init, initargs=(preset, seed, os.getpid()))
            with pool:
                for n in pool.imap_unordered(_render_task, tasks):
                    bar.update(n)
    meta = metadata(preset, seed, kfs, path.length)
    (tmp / "dataset.json").write_text(json.dumps(meta, indent=1) + "\n")
    _finish(tmp, out)


def _finish(tmp: Path, out: Path) -> None:
    """Remove the resume bookkeeping from a complete temporary folder and rename it into place (atomic)."""
    shutil.rmtree(tmp / _DONE, ignore_errors=True)
    (tmp / _STATE).unlink(missing_ok=True)
    os.rename(tmp, out)


def cache_root(data_cfg=None) -> Path:
    """Where generated presets live: data.cache_dir, else $DEEPMEL_CACHE, else ~/.cache/deepmel-jax."""
    return config.cache_root(getattr(data_cfg, "cache_dir", "") if data_cfg is not None else "")


def cached_path(preset: str, seed: int, data_cfg=None) -> Path:
    """The cache folder of a preset: named by the generator version and fingerprint, so a changed generator
    writes a new folder and never deletes one that a running job may be reading."""
    p = _resolve(preset)
    return cache_root(data_cfg) / "synth" / f"{p.name}-seed{seed}-v{GENERATOR_VERSION}-{fingerprint(p)[:8]}"


def ensure_dataset(data_cfg) -> Path:
    """The dataset a config names: data.path if set (it must exist), else data.preset generated into the cache
    on first use (and reused afterwards)."""
    if data_cfg.path:
        p = Path(data_cfg.path).expanduser()
        if not p.is_dir():
            raise DatasetError(
                f"{p}: data.path does not exist (point --data / data.path at a dataset root, or "
                f"leave it empty to generate the synthetic preset {data_cfg.preset!r})"
            )
        return p
    preset = _resolve(data_cfg.preset)
    out = cached_path(preset.name, data_cfg.synth_seed, data_cfg)
    if _is_complete(out, preset, data_cfg.synth_seed):
        return out
    print(
        f"synth: generating the '{preset.name}' preset (seed {data_cfg.synth_seed}) into {out} "
        f"(first use; reused afterwards)",
        flush=True,
    )
    return generate(preset, out, seed=data_cfg.synth_seed)
