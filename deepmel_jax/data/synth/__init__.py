"""The synthetic multi-experience world: a stereo robot drives a procedural road loop many times under named
conditions (day to night, green to snow) and the runs are written in the UTIAS VT&R layout plus dataset.json.

Entry points: `generate(preset, out)`, `ensure_dataset(cfg.data)`, `preview(root)`; presets in PRESETS.
"""

import importlib

# Loaded on first use (PEP 562): training, evaluation and the baseline import this package for a name or two, and
# the generator's dependencies (scipy's KD-tree, matplotlib for the preview) would slow every process start.
_LAZY = {
    "GENERATOR_VERSION": "dataset",
    "cache_root": "dataset",
    "cached_path": "dataset",
    "ensure_dataset": "dataset",
    "generate": "dataset",
    "PRESETS": "presets",
    "Preset": "presets",
    "RunSpec": "presets",
    "get_preset": "presets",
    "preview": "preview",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
