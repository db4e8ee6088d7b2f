"""The teach map a Follower follows: the teach run of a dataset (its keyframes, poses and images) and what depends on
it alone, at the image size and rig it was made for.

Reads the dataset's pose graph; writes nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ...config import Config
from ...data.posegraph import PoseGraph
from ...errors import ConfigError


@dataclass
class TeachMap:
    """The teach run `teach_run` of `graph` (its dataset), for networks at width x height (None: any); scales the
    variance heads' validation calibrations already known ({"loc": [3], "vo": [3]})."""

    graph: PoseGraph
    teach_run: int = 0
    width: int | None = None
    height: int | None = None
    scales: dict = field(default_factory=dict)

    @classmethod
    def of_dataset(cls, data_root, teach_run: int = 0) -> "TeachMap":
        """The teach run of the dataset at data_root, read as it is (no copy)."""
        graph = PoseGraph.from_dataset(Path(data_root), check_images=False)
        graph.run(teach_run)
        return cls(graph, int(teach_run))

    def check(self, cfg: Config) -> None:
        """A ConfigError in one line where cfg's networks run at another image size than the map's."""
        size = (cfg.data.image_width, cfg.data.image_height)
        if self.width is not None and size != (self.width, self.height):
            raise ConfigError(
                f"teach map {self.graph.root} (run {self.teach_run}) was made for {self.width}x{self.height} images, "
                f"not {size[0]}x{size[1]} (data.image_width/height): build a map for these networks"
            )
