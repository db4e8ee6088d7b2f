"""The synthetic multi-experience world: a stereo robot drives a procedural road loop many times under named
conditions (day to night, green to snow) and the runs are written in the UTIAS VT&R layout plus dataset.json.

Entry points: `generate(preset, out)`, `ensure_dataset(cfg.data)`, `preview(root)`; presets in PRESETS.
"""

from .dataset import GENERATOR_VERSION, cache_root, cached_path, ensure_dataset, generate
from .presets import PRESETS, Preset, RunSpec, get_preset
from .preview import preview


__all__ = ["GENERATOR_VERSION", "PRESETS", "Preset", "RunSpec", "cache_root", "cached_path", "ensure_dataset",
           "generate", "get_preset", "preview"]
