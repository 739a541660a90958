"""simplerecon: posed RGB video to metric depth maps and 3D meshes (SimpleRecon, ECCV 2022).

Top-level entry points are imported lazily so that ``import simplerecon`` stays fast:

* :func:`load_scan` – read any supported capture into a :class:`~simplerecon.data.scan.Scan`.
* :func:`load_model` – build the depth network from a checkpoint, state dict or preset.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_LAZY = {
    "load_scan": ("simplerecon.data.formats", "load_scan"),
    "Scan": ("simplerecon.data.scan", "Scan"),
    "Frame": ("simplerecon.data.scan", "Frame"),
    "ScanError": ("simplerecon.data.scan", "ScanError"),
    "load_model": ("simplerecon.model.checkpoints", "load_model"),
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        mod, attr = _LAZY[name]
        return getattr(importlib.import_module(mod), attr)
    raise AttributeError(f"module 'simplerecon' has no attribute {name!r}")
