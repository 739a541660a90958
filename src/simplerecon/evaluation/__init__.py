"""Depth and mesh evaluation with the published protocols; ``simplerecon evaluate``.

* :func:`depth_metrics`, :func:`average_frames`, :func:`average_scenes` – SimpleRecon depth protocol.
* :func:`mesh_metrics` – TransformerFusion mesh protocol; :func:`evaluate_mesh` picks
  ``"transformerfusion" | "doubletake" | "atlas"``.
* :class:`VisibilityVolume` – DoubleTake-style visibility from GT depth, or TransformerFusion masks.
* :func:`atlas_metrics` – ATLAS / NeuralRecon protocol (render, re-fuse, 2 cm downsampling).
"""

from __future__ import annotations

from simplerecon.evaluation.depth import DEPTH_METRIC_KEYS, average_frames, average_scenes, depth_metrics

_LAZY = {
    "mesh_metrics": "simplerecon.evaluation.mesh",
    "evaluate_mesh": "simplerecon.evaluation.mesh",
    "average_meshes": "simplerecon.evaluation.mesh",
    "MESH_METRIC_KEYS": "simplerecon.evaluation.mesh",
    "PROTOCOLS": "simplerecon.evaluation.mesh",
    "VisibilityVolume": "simplerecon.evaluation.visibility",
    "crop_to_observed": "simplerecon.evaluation.visibility",
    "atlas_metrics": "simplerecon.evaluation.atlas",
    "MeshRaycaster": "simplerecon.evaluation.raycast",
}

__all__ = ["DEPTH_METRIC_KEYS", "depth_metrics", "average_frames", "average_scenes", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'simplerecon.evaluation' has no attribute {name!r}")
