"""The one exception type a user's bad input raises: a one-line message naming the place and the fix.

Library code converts numpy/cv2/TOML failures on user input into these; it never lets them escape raw.
"""

from __future__ import annotations

import json
from pathlib import Path


class DeepMELError(Exception):
    """Base class: a problem the user can fix (bad data, bad config). The message is one line."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


class DatasetError(DeepMELError):
    """A dataset on disk is malformed: the message names the file and row (or vertex) and what is wrong."""


class ConfigError(DeepMELError):
    """A config file or --set override is malformed: the message names the key and what is expected."""


class TrajectoryError(DeepMELError):
    """A trajectory file (TUM, KITTI) or the poses given to its writer are malformed: names the file and line."""


def read_json(path: Path, if_missing: str, error: type[DeepMELError] = ConfigError):
    """The JSON in `path`, or a one-line `error` naming the file: `if_missing` says what to do when it is absent."""
    if not path.is_file():
        raise error(if_missing)
    try:
        return json.loads(path.read_text(encoding="utf-8-sig"))  # BOM too (posegraph)
    except (OSError, ValueError) as e:
        raise error(f"{path}: not readable JSON ({e})") from None
