"""`python -m deepmel_jax.bench posegraph`: load time of a paper-sized pose graph and relative_transform speed.

Generates the transform files (no images) of a teach loop and many repeats into a temp folder, then times
`PoseGraph.from_dataset(check_images=False)`, scalar `relative_transform` calls and the vectorised
`relative_transforms`. It measures only; it never changes the library's behaviour.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from .. import geometry
from ..data.posegraph import PoseGraph, run_dir

LOAD_TARGET_S = 5.0
SCALAR_TARGET_S = 5.0


def _planar(x, y, th) -> np.ndarray:
    """[N,4,4] planar poses (exact rotations about z) from x, y, theta_rad arrays."""
    return geometry.xytheta_to_se3(np.stack([x, y, th], axis=-1))


def _write_rows(path: Path, run: int, pose: np.ndarray, nrun: int, npose: np.ndarray, T: np.ndarray) -> None:
    """Write transform rows in one savetxt call (one %-format per row, no per-value Python formatting)."""
    n = len(pose)
    ids = np.stack([np.full(n, run), pose, np.full(n, nrun), npose], axis=1).astype(np.int64)
    vals = T[:, :3, :].reshape(n, 12)
    fmt = ",".join(["%d"] * 4 + ["%.12g"] * 12)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        # an object array keeps the ids integral for %d while the matrix entries use %.12g
        np.savetxt(f, np.concatenate([ids.astype(object), vals.astype(object)], axis=1), fmt=fmt)


def _write_timestamps(path: Path, poses: np.ndarray) -> None:
    t_ns = (poses.astype(np.int64) * 250_000_000) + 1_500_000_000_000_000_000
    np.savetxt(path, np.stack([poses, t_ns], axis=1).astype(np.int64), fmt="%d", delimiter=",")


def write_paper_graph(
    root: Path,
    n_teach: int = 1000,
    n_repeats: int = 140,
    n_per_repeat: int = 1000,
    repeat_temporal: bool = False,
    seed: int = 0,
) -> int:
    """Write a teach loop of n_teach keyframes and n_repeats repeats of ~n_per_repeat keyframes; returns #vertices.

    Real UTIAS repeat runs carry only spatial edges, so repeat temporal files are off by default.
    """
    rng = np.random.default_rng(seed)
    radius_m = n_teach * 0.5 / (2 * np.pi)  # ~0.5 m between keyframes
    a = 2 * np.pi * np.arange(n_teach) / n_teach
    W = _planar(radius_m * np.cos(a), radius_m * np.sin(a), a + np.pi / 2)  # T_w_k
    W_inv = geometry.invert(W)
    nxt = (np.arange(n_teach) + 1) % n_teach
    T_next = W_inv[nxt] @ W  # T_{k+1,k}, the last one closes the loop
    d0 = run_dir(root, 0)
    _write_rows(d0 / "transforms_temporal.txt", 0, np.arange(n_teach), 0, nxt, T_next)
    _write_timestamps(d0 / "timestamps_images.txt", np.arange(n_teach))
    total = n_teach
    for r in range(1, n_repeats + 1):
        m = int(n_per_repeat + rng.integers(-20, 21))
        j = np.minimum((np.arange(m) * n_teach) // m + rng.integers(0, 2, m), n_teach - 1)
        S = _planar(rng.uniform(-0.3, 0.3, m), rng.uniform(-0.5, 0.5, m), rng.uniform(-0.1, 0.1, m))  # T_{j,k}
        d = run_dir(root, r)
        poses = np.arange(m)
        _write_rows(d / "transforms_spatial.txt", r, poses, 0, j, S)
        if repeat_temporal:
            Wr = W[j] @ S
            _write_rows(d / "transforms_temporal.txt", r, poses[:-1], r, poses[1:], geometry.invert(Wr[1:]) @ Wr[:-1])
        _write_timestamps(d / "timestamps_images.txt", poses)
        total += m
    return total


def _random_vertices(graph: PoseGraph, n: int, rng: np.random.Generator) -> np.ndarray:
    runs = np.asarray(graph.runs)
    r = runs[rng.integers(0, len(runs), n)]
    out = np.empty((n, 2), dtype=np.int64)
    out[:, 0] = r
    for run in np.unique(r):
        sel = r == run
        poses = graph.poses(int(run))
        out[sel, 1] = poses[rng.integers(0, len(poses), int(sel.sum()))]
    return out


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m deepmel_jax.bench posegraph", description=__doc__)
    p.add_argument("--teach", type=int, default=1000, help="teach loop keyframes")
    p.add_argument("--repeats", type=int, default=140, help="repeat runs")
    p.add_argument("--per-repeat", type=int, default=1000, help="keyframes per repeat (about)")
    p.add_argument("--calls", type=int, default=100_000, help="random relative_transform calls")
    p.add_argument("--repeat-temporal", action="store_true", help="also write repeat transforms_temporal.txt")
    args = p.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="deepmel-bench-posegraph-") as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        n_vertices = write_paper_graph(root, args.teach, args.repeats, args.per_repeat, args.repeat_temporal)
        t_write = time.perf_counter() - t0
        print(
            f"generated {n_vertices} vertices (teach loop {args.teach}, {args.repeats} repeats of ~"
            f"{args.per_repeat}{', with repeat temporal files' if args.repeat_temporal else ''}) "
            f"in {t_write:.1f} s"
        )

        t0 = time.perf_counter()
        graph = PoseGraph.from_dataset(root, check_images=False)
        t_load = time.perf_counter() - t0
        assert graph.num_vertices() == n_vertices

    rng = np.random.default_rng(0)
    A = _random_vertices(graph, args.calls, rng)
    B = _random_vertices(graph, args.calls, rng)
    a_list = [(int(r), int(k)) for r, k in A]
    b_list = [(int(r), int(k)) for r, k in B]
    t0 = time.perf_counter()
    for a, b in zip(a_list, b_list):
        graph.relative_transform(a, b)
    t_scalar = time.perf_counter() - t0

    t0 = time.perf_counter()
    T_vec = graph.relative_transforms(A, B)
    t_vec = time.perf_counter() - t0
    # the two APIs must agree (a cheap sanity check on a few pairs, not a test)
    for i in range(0, args.calls, max(1, args.calls // 50)):
        assert np.allclose(T_vec[i], graph.relative_transform(a_list[i], b_list[i]), atol=1e-9)

    ok = lambda t, target: "OK" if t <= target else "OVER TARGET"  # noqa: E731
    print(
        f"PoseGraph.from_dataset(check_images=False): {t_load:.2f} s   (target <= {LOAD_TARGET_S:.0f} s) "
        f"{ok(t_load, LOAD_TARGET_S)}"
    )
    print(
        f"{args.calls} scalar relative_transform calls:  {t_scalar:.2f} s   (target <= {SCALAR_TARGET_S:.0f} s) "
        f"{ok(t_scalar, SCALAR_TARGET_S)}  [{1e6 * t_scalar / args.calls:.1f} us/call]"
    )
    print(
        f"vectorised relative_transforms, {args.calls} pairs: {t_vec:.3f} s "
        f"[{args.calls / max(t_vec, 1e-9) / 1e6:.2f} M pairs/s]"
    )
    return 0
