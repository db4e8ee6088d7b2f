"""The VT&R spatio-temporal pose graph of a dataset in the UTIAS layout: read, validate, compound, write.

Vertices are (run, pose) tuples. Run 0 is the teach chain (possibly a closed loop); repeat keyframes hang off
it by spatial edges. `relative_transform` matches the public vtr-dataset-tools `Graph.get_transform`.
This module does no learning and no image decoding beyond size checks.
"""

from __future__ import annotations

import hashlib
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from .. import geometry
from ..errors import DatasetError

Vertex = tuple[int, int]
TEACH_RUN = 0
MAX_ID = 2**31 - 1  # run and pose ids: the flat vertex table packs (run << 32 | pose), and image names are 6+ digits
MAX_TRANSLATION_M = 1e6  # a keyframe edge longer than 1000 km is a corrupt value, not a robot's step


def run_dir(root: Path | str, run: int) -> Path:
    return Path(root) / f"run_{run:06d}"


def image_path(root: Path | str, v: Vertex, side: str) -> Path:
    """The PNG of vertex v = (run, pose) for side 'left' or 'right'."""
    return run_dir(root, v[0]) / "images" / side / f"{v[1]:06d}.png"


# ----------------------------------------------------------------------------------------------- writer


def format_transform_rows(rows: Iterable[tuple[int, int, int, int, np.ndarray]]) -> str:
    """Rows (run, pose, next_run, next_pose, T_next_this 4x4) as the layout's CSV text (12 values per T)."""
    lines = []
    for run, pose, nrun, npose, T in rows:
        vals = ",".join(repr(float(v)) for v in np.asarray(T, dtype=np.float64)[:3, :].reshape(-1))
        lines.append(f"{int(run)},{int(pose)},{int(nrun)},{int(npose)},{vals}")
    return "\n".join(lines) + ("\n" if lines else "")


def write_transforms(path: Path | str, rows: Iterable[tuple[int, int, int, int, np.ndarray]]) -> None:
    """Write a transforms_temporal.txt / transforms_spatial.txt file."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(format_transform_rows(rows))


def write_timestamps(path: Path | str, pose_ids: Sequence[int], t_ns: Sequence[int]) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text("".join(f"{int(p)},{int(t)}\n" for p, t in zip(pose_ids, t_ns)))


def write_run(
    root: Path | str,
    run: int,
    temporal: Sequence[np.ndarray] | None,
    spatial: Sequence[tuple[int, np.ndarray]] | None = None,
    t_ns: Sequence[int] | None = None,
    closed_loop: bool = False,
) -> Path:
    """Write one run's transform files (not its images).

    temporal: T_{k+1,k} for k = 0..n-2 (plus T_{0,n-1} as the last entry when closed_loop).
    spatial: for a repeat run, per keyframe k in order, (teach pose j, T_{(0,j),(run,k)}).
    t_ns: per keyframe timestamps in nanoseconds.
    """
    d = run_dir(root, run)
    d.mkdir(parents=True, exist_ok=True)
    n = len(spatial) if spatial is not None else (len(temporal) + (0 if closed_loop else 1))
    if temporal is not None:
        rows = []
        for k, T in enumerate(temporal):
            nxt = 0 if (closed_loop and k == len(temporal) - 1) else k + 1
            rows.append((run, k, run, nxt, T))
        write_transforms(d / "transforms_temporal.txt", rows)
    if spatial is not None:
        write_transforms(d / "transforms_spatial.txt", [(run, k, TEACH_RUN, j, T) for k, (j, T) in enumerate(spatial)])
    if t_ns is None:
        t_ns = [int(k * 1e9) for k in range(n)]
    write_timestamps(d / "timestamps_images.txt", range(n), t_ns)
    return d


# ----------------------------------------------------------------------------------------------- reader


def _read_text(path: Path) -> str:
    """A text file as str; a UTF-8 byte-order mark (some editors write one) is dropped; DatasetError if unreadable."""
    try:
        return path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: cannot read ({e.__class__.__name__}: {e})") from None


def dataset_fingerprint(root: str | Path) -> str:
    """ "sha256:<hex>" over the dataset's pose graph as stored: dataset.json (when there is one) and the text files
    of every run folder (transforms, timestamps), each by its path relative to root. Images are not read, so a
    re-encoded image set keeps its fingerprint; any changed edge, pose id or timestamp changes it."""
    root = Path(root)
    files = [root / "dataset.json"] if (root / "dataset.json").is_file() else []
    files += sorted(p for d in sorted(root.glob("run_*")) if d.is_dir() for p in d.glob("*.txt") if p.is_file())
    h = hashlib.sha256()
    for p in files:
        h.update(p.relative_to(root).as_posix().encode() + b"\0" + hashlib.sha256(p.read_bytes()).digest())
    return "sha256:" + h.hexdigest()


def _parse_transform_file(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parse one transform file into (ids [n,4] int64, T [n,4,4] float64, 1-based line [n]), validating rows.

    Raises DatasetError naming the file and 1-based line for: an empty file, a wrong column count,
    a value that is not a number, NaN/inf, an id that is not an integer in [0, MAX_ID], a translation
    beyond MAX_TRANSLATION_M, a rotation that is not orthonormal with det +1.
    """
    text = _read_text(path)
    lines = text.splitlines()
    vals = _fast_parse(text, len(lines))
    if vals is not None:
        return _check_rows(path, vals, np.arange(1, len(vals) + 1, dtype=np.int64))
    keep = [(i + 1, ln) for i, ln in enumerate(lines) if ln.strip()]
    if not keep:
        raise DatasetError(f"{path}: empty file (expected one edge per row: run,pose,next_run,next_pose,T00..T23)")
    lineno = np.fromiter((k for k, _ in keep), dtype=np.int64, count=len(keep))
    fields = [ln.split(",") for _, ln in keep]
    counts = np.fromiter((len(f) for f in fields), dtype=np.int64, count=len(fields))
    bad = np.flatnonzero((counts != 16) & (counts != 20))
    if bad.size:
        i = bad[0]
        raise DatasetError(
            f"{path}:{lineno[i]}: expected 16 or 20 comma-separated values "
            f"(4 ids + 12 or 16 matrix entries), found {counts[i]}"
        )
    if np.any(counts != counts[0]):
        i = int(np.flatnonzero(counts != counts[0])[0])
        raise DatasetError(f"{path}:{lineno[i]}: {counts[i]} values where earlier rows have {counts[0]}")
    try:
        vals = np.array(fields, dtype=np.float64)
    except ValueError:
        for i, f in enumerate(fields):
            for c, s in enumerate(f):
                try:
                    float(s)
                except ValueError:
                    raise DatasetError(f"{path}:{lineno[i]}: column {c + 1} is not a number: {s.strip()!r}") from None
        raise DatasetError(f"{path}: a value is not a plain decimal number") from None
    return _check_rows(path, vals, lineno)


def _fast_parse(text: str, n_lines: int) -> np.ndarray | None:
    """The whole file via numpy's C parser when it is well formed with no blank lines, else None.

    Any irregularity (blank line, ragged rows, a non-number) returns None so the slow path can name the line.
    """
    import io

    if n_lines == 0:
        return None
    try:
        with warnings.catch_warnings():  # "input contained no data" for a file of blank lines: the slow path says it
            warnings.simplefilter("ignore")
            vals = np.loadtxt(io.StringIO(text), delimiter=",", comments=None, ndmin=2, dtype=np.float64)
    except ValueError:
        return None
    if len(vals) != n_lines or vals.shape[1] not in (16, 20):
        return None
    return vals


def _check_rows(path: Path, vals: np.ndarray, lineno: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate parsed rows [n,16|20] (finite, integer ids, proper rigid transforms) and split them."""
    nonfinite = ~np.isfinite(vals).all(axis=1)
    if nonfinite.any():
        i = int(np.flatnonzero(nonfinite)[0])
        raise DatasetError(f"{path}:{lineno[i]}: NaN or inf in the row")
    ids_f = vals[:, :4]
    with np.errstate(invalid="ignore"):  # huge ids overflow the cast; the comparison below reports them
        ids = ids_f.astype(np.int64)
    badid = np.any((ids != ids_f) | (ids < 0) | (ids > MAX_ID), axis=1)
    if badid.any():
        i = int(np.flatnonzero(badid)[0])
        raise DatasetError(
            f"{path}:{lineno[i]}: run and pose ids must be integers from 0 to {MAX_ID}, found "
            f"{', '.join(f'{x:g}' for x in ids_f[i])}"
        )
    far = np.abs(vals[:, [7, 11, 15]]).max(axis=1) > MAX_TRANSLATION_M
    if far.any():
        i = int(np.flatnonzero(far)[0])
        raise DatasetError(
            f"{path}:{lineno[i]}: translation {np.abs(vals[i, [7, 11, 15]]).max():.3g} m is beyond "
            f"{MAX_TRANSLATION_M:g} m (T03, T13, T23 are metres between nearby keyframes)"
        )
    T = np.zeros((len(vals), 4, 4))
    T[:, :3, :] = vals[:, 4:16].reshape(-1, 3, 4)
    T[:, 3, 3] = 1.0
    if vals.shape[1] == 20:
        bottom = vals[:, 16:20]
        badb = np.abs(bottom - np.array([0, 0, 0, 1.0])).max(axis=1) > 1e-6
        if badb.any():
            i = int(np.flatnonzero(badb)[0])
            raise DatasetError(f"{path}:{lineno[i]}: the matrix's bottom row must be 0,0,0,1")
    with np.errstate(over="ignore", invalid="ignore"):  # entries like 1e308 overflow; they fail the check below
        err = geometry.rotation_error(T[:, :3, :3])
    badr = ~(err <= 1e-4)  # NaN (from overflowing entries) fails too
    if badr.any():
        i = int(np.flatnonzero(badr)[0])
        raise DatasetError(f"{path}:{lineno[i]}: rotation is not orthonormal with det +1 (error {err[i]:.3g})")
    return ids, T, lineno


def _check_duplicates(path: Path, ids: np.ndarray, lineno: np.ndarray) -> None:
    key = ids[:, 1]
    order = np.argsort(key, kind="stable")
    dup = np.flatnonzero(np.diff(key[order]) == 0)
    if dup.size:
        i = order[dup[0] + 1]
        raise DatasetError(
            f"{path}:{lineno[i]}: duplicate vertex ({ids[i, 0]}, {ids[i, 1]}): "
            f"it already has an edge on line {lineno[order[dup[0]]]}"
        )


def _parse_timestamps(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """timestamps_images.txt -> (pose ids [n] int64, t_ns [n] int64, 1-based line [n]), sorted by pose id.

    Each row is `pose_id, t_ns`, both plain non-negative integers (nanoseconds exceed float64's exact range, so
    no float is accepted); a pose appears once and its time is later than the time of every smaller pose id.
    """
    text = _read_text(path)
    poses, times, lines = [], [], []
    for k, ln in enumerate(text.splitlines(), start=1):
        if not ln.strip():
            continue
        fields = [f.strip() for f in ln.split(",")]
        if len(fields) != 2:
            raise DatasetError(f"{path}:{k}: expected 2 comma-separated values (pose_id, t_ns), found {len(fields)}")
        for c, f in enumerate(fields):
            if not (f.isascii() and f.isdigit()):
                raise DatasetError(
                    f"{path}:{k}: column {c + 1} must be a non-negative integer "
                    f"({'pose id' if c == 0 else 'time in ns'}), found {f!r}"
                )
        pose, t = int(fields[0]), int(fields[1])
        if pose > MAX_ID or t >= 2**63:
            raise DatasetError(
                f"{path}:{k}: {'pose id' if pose > MAX_ID else 'time'} {fields[pose <= MAX_ID]} is out of range"
            )
        poses.append(pose)
        times.append(t)
        lines.append(k)
    if not poses:
        raise DatasetError(f"{path}: empty file (expected one row per keyframe: pose_id, t_ns)")
    poses_a, times_a, lines_a = (np.array(x, dtype=np.int64) for x in (poses, times, lines))
    order = np.argsort(poses_a, kind="stable")
    poses_a, times_a, lines_a = poses_a[order], times_a[order], lines_a[order]
    dup = np.flatnonzero(np.diff(poses_a) == 0)
    if dup.size:
        i = dup[0] + 1
        raise DatasetError(
            f"{path}:{lines_a[i]}: pose {poses_a[i]} has a second timestamp (first on line "
            f"{lines_a[i - 1]}); keep one row per keyframe"
        )
    back = np.flatnonzero(np.diff(times_a) <= 0)
    if back.size:
        i = back[0] + 1
        raise DatasetError(
            f"{path}:{lines_a[i]}: time {times_a[i]} ns of pose {poses_a[i]} is not after "
            f"{times_a[i - 1]} ns of pose {poses_a[i - 1]} (line {lines_a[i - 1]}); timestamps "
            f"must increase with the pose id"
        )
    return poses_a, times_a, lines_a


def _run_timestamps(d: Path, run: int, poses: np.ndarray, dropped: np.ndarray | None) -> np.ndarray | None:
    """t_ns [n] of a run's vertices `poses` from its timestamps_images.txt (None if the run has none).

    Every vertex needs exactly one row; a row for a pose that is no vertex is an error, except for vertices
    dropped with their dangling spatial edges (drop_dangling).
    """
    path = d / "timestamps_images.txt"
    if not path.is_file():
        return None
    tp, tt, tl = _parse_timestamps(path)
    extra = ~np.isin(tp, poses)
    if dropped is not None:
        extra &= ~np.isin(tp, dropped)
    if extra.any():
        i = int(np.flatnonzero(extra)[0])
        raise DatasetError(
            f"{path}:{tl[i]}: pose {tp[i]} is not a vertex of run {run} ({int(extra.sum())} such "
            f"row(s)); the run's transform files have poses {poses[0]}..{poses[-1]} ({len(poses)})"
        )
    missing = ~np.isin(poses, tp)
    if missing.any():
        raise DatasetError(
            f"{path}: vertex ({run}, {int(poses[np.flatnonzero(missing)[0]])}) has no timestamp "
            f"({int(missing.sum())} of {len(poses)} vertices have none); one row per keyframe"
        )
    return tt[np.searchsorted(tp, poses)]


def _check_meta(path: Path, meta) -> dict:
    """dataset.json must be an object; its "runs", when present, a list of objects with an integer "run"."""
    if not isinstance(meta, dict):
        raise DatasetError(f"{path}: expected a JSON object at the top level, found {type(meta).__name__}")
    runs = meta.get("runs", [])
    if not isinstance(runs, list):
        raise DatasetError(f'{path}: "runs" must be a list of per-run objects, found {type(runs).__name__}')
    for i, r in enumerate(runs):
        if not isinstance(r, dict) or not isinstance(r.get("run"), int) or isinstance(r.get("run"), bool):
            raise DatasetError(f'{path}: "runs"[{i}] must be an object with an integer "run", found {r!r:.80}')
    return meta


def _png_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from a PNG header without decoding; None if not a PNG."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError:
        return None
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


@dataclass
class RunData:
    """One run's vertices. For the teach run `teach_pose` is the pose itself and `T_teach_this` is I."""

    run: int
    poses: np.ndarray  # [n] int64, sorted
    teach_pose: np.ndarray  # [n] int64: the teach keyframe each vertex localized to
    T_teach_this: np.ndarray  # [n,4,4] spatial edge T_{(0,j),(run,k)}
    temporal: tuple[np.ndarray, np.ndarray, np.ndarray] | None  # (src pose, dst pose, T_dst_src) if on disk
    t_ns: np.ndarray | None = None  # [n] int64 image time of each vertex (timestamps_images.txt), if on disk

    def index(self, pose) -> np.ndarray:
        pose = np.asarray(pose)
        i = np.searchsorted(self.poses, pose)
        i = np.minimum(i, len(self.poses) - 1)
        if np.any(self.poses[i] != pose):
            missing = np.atleast_1d(pose)[np.atleast_1d(self.poses[i] != pose)][0]
            raise KeyError(f"vertex ({self.run}, {int(missing)}) is not in the graph")
        return i


class PoseGraph:
    """The spatio-temporal pose graph of one dataset root. Build with `PoseGraph.from_dataset(root)`."""

    def __init__(
        self,
        root: Path,
        runs: dict[int, RunData],
        teach_T_next: np.ndarray,
        closed_loop: bool,
        meta: dict | None = None,
        image_size: tuple[int, int] | None = None,
    ):
        self.root = Path(root)
        self._runs = runs
        self.meta = meta or {}
        self.image_size = image_size  # (width, height) when images were checked
        self.closed_loop = closed_loop
        teach = runs[TEACH_RUN]
        n = len(teach.poses)
        self.num_teach = n
        # F[k] = T_{k,0}: the teach chain's cumulative poses, so chain walks are O(1) per query.
        F = np.empty((n, 4, 4))
        F[0] = np.eye(4)
        for k in range(1, n):
            F[k] = teach_T_next[k - 1] @ F[k - 1]
        self._F = F
        self._F_inv = geometry.invert(F)
        # closing edge T_{0,n-1} when the teach path is a loop;
        # _wrap[k] = T_{0,k} going forward from k past n-1 and through the closing edge to 0
        self._C = teach_T_next[n - 1] if closed_loop else None
        self._wrap = self._C @ F[n - 1] @ self._F_inv if closed_loop else None
        self._wrap_inv = geometry.invert(self._wrap) if closed_loop else None
        # One flat table of all vertices (runs ascending, poses ascending within a run): sorted keys
        # run << 32 | pose for vectorised lookups, a dict for scalar ones, and per-vertex spatial edges.
        order = sorted(runs)
        self._keys = np.concatenate([(np.int64(r) << 32) | runs[r].poses for r in order])
        self._v_teach = np.concatenate([runs[r].teach_pose for r in order])
        self._v_S = np.concatenate([runs[r].T_teach_this for r in order])  # T_{(0,j),v}
        self._v_S_inv = geometry.invert(self._v_S)  # T_{v,(0,j)}
        self._index = dict(
            zip(
                zip(
                    np.repeat(order, [len(runs[r].poses) for r in order]).tolist(),
                    np.concatenate([runs[r].poses for r in order]).tolist(),
                ),
                range(len(self._keys)),
            )
        )
        self._v_teach_list = self._v_teach.tolist()

    # ------------------------------------------------------------------ queries

    @property
    def runs(self) -> list[int]:
        return sorted(self._runs)

    @property
    def repeat_runs(self) -> list[int]:
        return [r for r in self.runs if r != TEACH_RUN]

    def run(self, run: int) -> RunData:
        try:
            return self._runs[run]
        except KeyError:
            raise DatasetError(f"{self.root}: run {run} is not in the dataset (runs: {self.runs})") from None

    def poses(self, run: int) -> np.ndarray:
        return self.run(run).poses

    def num_vertices(self) -> int:
        return sum(len(d.poses) for d in self._runs.values())

    def localized_to(self, run: int, pose) -> np.ndarray:
        """The teach pose id(s) that (run, pose) localized to (the pose itself for the teach run)."""
        d = self.run(run)
        return d.teach_pose[d.index(pose)]

    def run_name(self, run: int) -> str:
        for r in self.meta.get("runs", []):
            if isinstance(r, dict) and r.get("run") == run and r.get("name"):
                return str(r["name"])
        return "Teach" if run == TEACH_RUN else f"run {run}"

    def image_path(self, v: Vertex, side: str) -> Path:
        return image_path(self.root, v, side)

    def chain_distance(self, j1, j2) -> np.ndarray:
        """Number of teach edges between teach poses j1 and j2 along the shorter way around."""
        d = np.abs(np.asarray(j2) - np.asarray(j1))
        return np.minimum(d, self.num_teach - d) if self.closed_loop else d

    def _chain(self, j1, j2) -> np.ndarray:
        """T_{j2,j1} along the teach chain, as vtr-dataset-tools' get_path/get_transform compose it.

        The tools walk `next` pointers forward from j1 to j2 and forward from j2 to j1 (then invert), and
        keep the shorter walk, the forward one on a tie. On an open chain only one walk exists. With the
        cumulative poses F[k] = T_{k,0} every case is one product `left[j2] @ right[j1]`.
        """
        j1 = np.asarray(j1, dtype=np.int64)
        j2 = np.asarray(j2, dtype=np.int64)
        if not self.closed_loop:
            return self._F[j2] @ self._F_inv[j1]
        n = self.num_teach
        use_fwd = (j2 - j1) % n <= (j1 - j2) % n
        cross_fwd = use_fwd & (j2 < j1)  # j1 -> n-1 -> 0 -> j2
        cross_bwd = ~use_fwd & (j1 < j2)  # inverse of j2 -> n-1 -> 0 -> j1
        left = np.where(cross_bwd[..., None, None], self._wrap_inv[j2], self._F[j2])
        right = np.where(cross_fwd[..., None, None], self._wrap[j1], self._F_inv[j1])
        return left @ right

    def _chain_one(self, j1: int, j2: int) -> np.ndarray:
        """Scalar twin of _chain (plain ints, no array temporaries): the hot path of relative_transform."""
        if self.closed_loop:
            n = self.num_teach
            if (j2 - j1) % n <= (j1 - j2) % n:
                if j2 < j1:
                    return self._F[j2] @ self._wrap[j1]
            elif j1 < j2:
                return self._wrap_inv[j2] @ self._F_inv[j1]
        return self._F[j2] @ self._F_inv[j1]

    def _vertex_index(self, v) -> int:
        try:
            return self._index[(int(v[0]), int(v[1]))]
        except KeyError:
            raise DatasetError(f"{self.root}: vertex ({int(v[0])}, {int(v[1])}) is not in the graph") from None
        except (TypeError, ValueError, IndexError):
            raise DatasetError(f"vertex {v!r}: expected a (run, pose) pair of integers") from None

    def _vertex_indices(self, v: np.ndarray) -> np.ndarray:
        """Flat-table indices of vertices v [N,2]; DatasetError naming the first vertex not in the graph."""
        keys = (v[:, 0] << 32) | v[:, 1]
        i = np.minimum(np.searchsorted(self._keys, keys), len(self._keys) - 1)
        missing = (self._keys[i] != keys) | (v[:, 0] < 0) | (v[:, 1] < 0) | (v[:, 1] >= 1 << 32)
        if missing.any():
            r, k = v[np.flatnonzero(missing)[0]]
            raise DatasetError(
                f"{self.root}: vertex ({int(r)}, {int(k)}) is not in the graph "
                f"({int(missing.sum())} of {len(v)} queried vertices are missing)"
            )
        return i

    def relative_transform(self, a: Vertex, b: Vertex) -> np.ndarray:
        """T_b_a (4x4): maps points in vertex a's frame into vertex b's frame, via the teach chain."""
        ia = self._vertex_index(a)
        ib = self._vertex_index(b)
        C = self._chain_one(self._v_teach_list[ia], self._v_teach_list[ib])
        return self._v_S_inv[ib] @ C @ self._v_S[ia]

    def relative_transforms(self, a: Sequence[Vertex] | np.ndarray, b: Sequence[Vertex] | np.ndarray) -> np.ndarray:
        """Vectorised relative_transform over pairs: a and b are [N,2] (run, pose); returns [N,4,4] T_b_a."""
        a = np.asarray(a, dtype=np.int64).reshape(-1, 2)
        b = np.asarray(b, dtype=np.int64).reshape(-1, 2)
        if len(a) != len(b):
            raise ValueError(f"relative_transforms: {len(a)} source vertices but {len(b)} targets")
        ia = self._vertex_indices(a)
        ib = self._vertex_indices(b)
        return self._v_S_inv[ib] @ self._chain(self._v_teach[ia], self._v_teach[ib]) @ self._v_S[ia]

    def temporal_edges(self, run: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(src pose [n], dst pose [n], T_dst_src [n,4,4]) for each keyframe and the next one of `run`.

        Uses the run's own transforms_temporal.txt when present (the teach run always has one), else
        compounds consecutive keyframes through the graph.
        """
        d = self.run(run)
        if d.temporal is not None:
            return d.temporal
        src, dst = d.poses[:-1], d.poses[1:]
        a = np.stack([np.full_like(src, run), src], 1)
        b = np.stack([np.full_like(dst, run), dst], 1)
        return src, dst, self.relative_transforms(a, b)

    def timestamps_ns(self, run: int, poses=None) -> np.ndarray:
        """Image timestamps (int64 ns) of `run`'s keyframes `poses` (default: all, in `poses(run)` order), as
        validated when the graph was read; DatasetError when the run has no timestamps_images.txt."""
        d = self.run(run)
        if d.t_ns is None:
            raise DatasetError(
                f"{run_dir(self.root, run) / 'timestamps_images.txt'}: missing (each keyframe's "
                f"image timestamp, `pose_id,t_ns` per row)"
            )
        if poses is None:
            return d.t_ns
        try:
            return d.t_ns[d.index(np.asarray(poses, np.int64).reshape(-1))]
        except KeyError as e:
            raise DatasetError(f"{run_dir(self.root, run) / 'timestamps_images.txt'}: {e.args[0]}") from None

    # ------------------------------------------------------------------ loading

    @classmethod
    def from_dataset(
        cls, root: Path | str, check_images: bool = True, drop_dangling: bool = False, truth: bool = False
    ) -> "PoseGraph":
        """Read and validate a dataset root in the UTIAS VT&R layout (docs/data.md).

        truth=True: the exact poses of root/truth/ (same layout, no images: a synthetic world whose transforms files
        carry an estimator's noise writes them) with root's images and dataset.json, for evaluation."""
        import json

        root = Path(root)
        if not root.is_dir():
            raise DatasetError(f"{root}: dataset folder does not exist")
        graph_root = root / "truth" if truth else root
        if truth and not graph_root.is_dir():
            raise DatasetError(
                f"{graph_root}: no exact poses (only a synthetic world with pose_noise writes truth/); read "
                f"{root} without truth"
            )
        teach_dir = run_dir(graph_root, TEACH_RUN)
        if not teach_dir.is_dir():
            raise DatasetError(
                f"{graph_root}: missing run_000000 (the teach run); is --data pointing at the dataset root?"
            )
        meta = {}
        meta_path = root / "dataset.json"
        if meta_path.is_file():
            try:
                meta = json.loads(_read_text(meta_path))
            except (ValueError, RecursionError) as e:
                raise DatasetError(f"{meta_path}: not valid JSON ({e})") from None
            meta = _check_meta(meta_path, meta)

        # teach chain
        tpath = teach_dir / "transforms_temporal.txt"
        if not tpath.is_file():
            raise DatasetError(f"{tpath}: missing (the teach run needs its temporal edges)")
        ids, T, lineno = _parse_transform_file(tpath)
        _check_duplicates(tpath, ids, lineno)
        if np.any(ids[:, 0] != TEACH_RUN) or np.any(ids[:, 2] != TEACH_RUN):
            i = int(np.flatnonzero((ids[:, 0] != TEACH_RUN) | (ids[:, 2] != TEACH_RUN))[0])
            raise DatasetError(
                f"{tpath}:{lineno[i]}: teach edges must join run 0 to run 0, found "
                f"({ids[i, 0]},{ids[i, 1]}) -> ({ids[i, 2]},{ids[i, 3]})"
            )
        order = np.argsort(ids[:, 1])
        ids, T, lineno = ids[order], T[order], lineno[order]
        src, dst = ids[:, 1], ids[:, 3]
        n_rows = len(src)
        if np.any(src != np.arange(n_rows)):
            i = int(np.flatnonzero(src != np.arange(n_rows))[0])
            raise DatasetError(
                f"{tpath}:{lineno[i]}: teach pose ids must run 0,1,2,... without gaps; expected {i}, found {src[i]}"
            )
        closed = bool(dst[-1] == 0)
        expect = np.arange(1, n_rows + 1)
        if closed:
            expect[-1] = 0
        if np.any(dst != expect):
            i = int(np.flatnonzero(dst != expect)[0])
            raise DatasetError(
                f"{tpath}:{lineno[i]}: teach edge from pose {src[i]} must lead to pose {expect[i]}, found {dst[i]}"
            )
        n_teach = n_rows if closed else n_rows + 1
        teach_poses = np.arange(n_teach, dtype=np.int64)
        teach_T = np.concatenate([T, np.eye(4)[None]]) if not closed else T
        runs: dict[int, RunData] = {
            TEACH_RUN: RunData(
                TEACH_RUN,
                teach_poses,
                teach_poses.copy(),
                np.broadcast_to(np.eye(4), (n_teach, 4, 4)).copy(),
                (src.copy(), dst.copy(), T.copy()),
                _run_timestamps(teach_dir, TEACH_RUN, teach_poses, None),
            )
        }

        # repeat runs
        for d in sorted(graph_root.glob("run_*")):
            if not d.is_dir() or d == teach_dir:
                continue
            digits = d.name[4:]
            if not (digits.isascii() and digits.isdigit()):
                continue
            r = int(digits)
            if d.name != run_dir(root, r).name:  # e.g. run_0 or run_0000001: not a run folder of the layout
                warnings.warn(
                    f"{d}: ignored; run folders are named run_ and 6 digits ({run_dir(root, r).name})", stacklevel=2
                )
                continue
            spath = d / "transforms_spatial.txt"
            if not spath.is_file():
                raise DatasetError(f"{spath}: missing (a repeat run needs its spatial edges to the teach run)")
            ids, T, lineno = _parse_transform_file(spath)
            if np.any(ids[:, 0] != r):
                i = int(np.flatnonzero(ids[:, 0] != r)[0])
                raise DatasetError(f"{spath}:{lineno[i]}: row names run {ids[i, 0]} but the file is run {r}'s")
            _check_duplicates(spath, ids, lineno)
            dangling = (ids[:, 2] != TEACH_RUN) | (ids[:, 3] >= n_teach)
            dropped = None
            if dangling.any():
                i = int(np.flatnonzero(dangling)[0])
                msg = (
                    f"{spath}:{lineno[i]}: {int(dangling.sum())} spatial edge(s) point to teach vertices that do "
                    f"not exist; first: ({ids[i, 0]},{ids[i, 1]}) -> ({ids[i, 2]},{ids[i, 3]}) "
                    f"(the teach run has poses 0..{n_teach - 1})"
                )
                if not drop_dangling:
                    raise DatasetError(msg + "; pass drop_dangling=True to drop them")
                warnings.warn(msg + "; dropped them (drop_dangling=True)", stacklevel=2)
                keep = ~dangling
                dropped = ids[dangling, 1]
                ids, T, lineno = ids[keep], T[keep], lineno[keep]
                if not len(ids):
                    raise DatasetError(f"{spath}: no spatial edges left after dropping dangling ones")
            order = np.argsort(ids[:, 1])
            ids, T = ids[order], T[order]
            temporal = None
            tpath_r = d / "transforms_temporal.txt"
            if tpath_r.is_file():
                tids, tT, tline = _parse_transform_file(tpath_r)
                _check_duplicates(tpath_r, tids, tline)
                known = ids[:, 1]
                if dropped is not None:
                    # edges touching a vertex dropped above go with it, like the vertex itself
                    touch = np.isin(tids[:, 1], dropped) | np.isin(tids[:, 3], dropped)
                    if touch.any():
                        warnings.warn(
                            f"{tpath_r}: dropped {int(touch.sum())} temporal edge(s) that touch the dropped vertices",
                            stacklevel=2,
                        )
                        tids, tT, tline = tids[~touch], tT[~touch], tline[~touch]
                bad = np.flatnonzero(
                    (tids[:, 0] != r) | (tids[:, 2] != r) | ~np.isin(tids[:, 1], known) | ~np.isin(tids[:, 3], known)
                )
                if bad.size:
                    i = int(bad[0])
                    raise DatasetError(
                        f"{tpath_r}:{tline[i]}: temporal edge ({tids[i, 0]},{tids[i, 1]}) -> "
                        f"({tids[i, 2]},{tids[i, 3]}) joins vertices that are not run {r}'s keyframes"
                    )
                o = np.argsort(tids[:, 1])
                temporal = (tids[o, 1], tids[o, 3], tT[o])
            runs[r] = RunData(
                r, ids[:, 1].copy(), ids[:, 3].copy(), T, temporal, _run_timestamps(d, r, ids[:, 1], dropped)
            )

        image_size = _check_images(root, runs) if check_images else None
        return cls(root, runs, teach_T, closed, meta=meta, image_size=image_size)


def _check_images(root: Path, runs: dict[int, RunData]) -> tuple[int, int]:
    """Every vertex has a left and right PNG, all of one size; returns (width, height)."""
    size = None
    first = None
    for r in sorted(runs):
        for side in ("left", "right"):
            folder = run_dir(root, r) / "images" / side
            present = set(p.name for p in folder.iterdir()) if folder.is_dir() else set()
            for pose in runs[r].poses:
                name = f"{int(pose):06d}.png"
                path = folder / name
                if name not in present:
                    raise DatasetError(f"{path}: image missing for vertex ({r}, {int(pose)})")
                s = _png_size(path)
                if s is None:
                    raise DatasetError(f"{path}: not a PNG image (vertex ({r}, {int(pose)}))")
                if size is None:
                    size, first = s, path
                elif s != size:
                    raise DatasetError(
                        f"{path}: image is {s[0]}x{s[1]} but {first} is {size[0]}x{size[1]}; "
                        f"all images of a dataset must have one size"
                    )
    return size
