"""Pictures of a generated dataset for people: one contact sheet (the same places under every run's condition,
labelled) and a top-down plot of the teach path with a few repeats. Reads the dataset; never writes into runs.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import matplotlib
import numpy as np

matplotlib.use("Agg")  # files only, never a window
import matplotlib.pyplot as plt  # noqa: E402

from ...errors import DatasetError
from ..posegraph import PoseGraph


def _cell(graph: PoseGraph, run: int, teach_pose: int, width: int) -> np.ndarray:
    """Left image of the keyframe of `run` localized nearest to `teach_pose`, resized to `width`."""
    d = graph.run(run)
    k = int(d.poses[np.argmin(graph.chain_distance(d.teach_pose, teach_pose))])
    img = cv2.imread(str(graph.image_path((run, k), "left")), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"{graph.image_path((run, k), 'left')}: cannot read image")
    h = int(round(img.shape[0] * width / img.shape[1]))
    return cv2.resize(img, (width, h), interpolation=cv2.INTER_CUBIC if width > img.shape[1] else cv2.INTER_AREA)


def contact_sheet(graph: PoseGraph, n_places: int = 4, width: int = 256) -> np.ndarray:
    """BGR image: one row per run (name, split), one column per place along the loop."""
    places = [int(graph.num_teach * (2 * i + 1) / (2 * n_places)) for i in range(n_places)]
    label_w = 250
    rows = []
    for r in graph.runs:
        cells = [_cell(graph, r, p, width) for p in places]
        h = cells[0].shape[0]
        label = np.full((h, label_w, 3), 255, np.uint8)
        meta = next((m for m in graph.meta.get("runs", []) if m.get("run") == r), {})
        lines = [
            f"{r}: {graph.run_name(r)}",
            f"split: {meta.get('split', '?')}",
            f"{meta.get('season', '')} / {meta.get('weather', '')}",
            f"{meta.get('time_of_day', 0):.1f} h" + ("  headlights" if meta.get("headlights") else ""),
        ]
        for i, text in enumerate(lines):
            cv2.putText(
                label,
                text,
                (8, 24 + 22 * i),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.5 if i else 0.55,
                (20, 20, 20),
                1 if i else 2,
                cv2.LINE_AA,
            )
        row = np.concatenate([label] + sum([[c, np.full((h, 4, 3), 255, np.uint8)] for c in cells], []), axis=1)
        rows.append(np.concatenate([row, np.full((4, row.shape[1], 3), 255, np.uint8)], axis=0))
    head = np.full((30, rows[0].shape[1], 3), 255, np.uint8)
    for i, p in enumerate(places):
        cv2.putText(
            head,
            f"place {i + 1} (teach keyframe {p})",
            (label_w + i * (width + 4) + 6, 21),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            (20, 20, 20),
            1,
            cv2.LINE_AA,
        )
    return np.concatenate([head] + rows, axis=0)


def path_plot(graph: PoseGraph, out_png: Path, n_repeats: int = 4) -> None:
    """Top-down plot in the first teach keyframe's frame: the teach loop and a few repeats."""

    fig, ax = plt.subplots(figsize=(8, 6), dpi=110)
    origin = (0, 0)

    def positions(run):
        poses = graph.poses(run)
        a = np.stack([np.full_like(poses, run), poses], 1)
        T = graph.relative_transforms(a, np.tile(origin, (len(poses), 1)))  # T_{origin, v}
        return T[:, 0, 3], T[:, 1, 3]

    x, y = positions(0)
    ax.plot(np.append(x, x[0]), np.append(y, y[0]), "k-", lw=2.0, label=f"teach ({len(x)} keyframes)")
    reps = graph.repeat_runs
    for r in reps[:: max(1, len(reps) // n_repeats)][:n_repeats]:
        xr, yr = positions(r)
        ax.plot(xr, yr, ".-", ms=2, lw=0.8, label=f"{r}: {graph.run_name(r)} ({len(xr)})")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m), frame of teach keyframe 0")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{graph.meta.get('preset', graph.root.name)}: teach path and repeats")
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_png)
    plt.close(fig)


def preview(root, out_dir=None) -> list[Path]:
    """Write preview_sheet.png and preview_paths.png for the dataset at `root` (into out_dir, default root)."""
    graph = PoseGraph.from_dataset(root, check_images=False)
    out_dir = Path(out_dir) if out_dir else Path(root)
    out_dir.mkdir(parents=True, exist_ok=True)
    sheet = out_dir / "preview_sheet.png"
    cv2.imwrite(str(sheet), contact_sheet(graph))
    paths = out_dir / "preview_paths.png"
    path_plot(graph, paths)
    return [sheet, paths]
