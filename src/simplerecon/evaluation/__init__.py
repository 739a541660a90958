"""Depth and mesh evaluation with the published protocols; ``simplerecon evaluate``.

* :func:`depth_metrics`, :func:`average_frames`, :func:`average_scenes` – SimpleRecon depth protocol.
* :func:`mesh_metrics` – TransformerFusion mesh protocol; :func:`evaluate_mesh` picks
  ``"transformerfusion" | "doubletake" | "atlas"``.
* :class:`VisibilityVolume` – DoubleTake-style visibility from GT depth, or TransformerFusion masks.
* :class:`GTCull` – ``--cull-gt``: the GT surface the scan's cameras saw (from GT mesh renders), for
  completion / recall against whole-room GT meshes.
* :func:`atlas_metrics` – ATLAS / NeuralRecon protocol (render, re-fuse, 2 cm downsampling).
* :func:`gt_point_set` – the GT point set of a GT mesh: its vertices, or surface samples when it is
  too coarse for the threshold (``gt_points="auto" | "vertices" | "surface"``).
"""

from __future__ import annotations

import importlib

# Names resolved on first use (importing the package stays cheap: the command line reads
# simplerecon.evaluation.protocols for --help without numpy, scipy or torch).
_LAZY = {
    "DEPTH_METRIC_KEYS": "simplerecon.evaluation.depth",
    "depth_metrics": "simplerecon.evaluation.depth",
    "average_frames": "simplerecon.evaluation.depth",
    "average_scenes": "simplerecon.evaluation.depth",
    "read_predicted_depth": "simplerecon.evaluation.depth",
    "mesh_metrics": "simplerecon.evaluation.mesh",
    "evaluate_mesh": "simplerecon.evaluation.mesh",
    "average_meshes": "simplerecon.evaluation.mesh",
    "MESH_METRIC_KEYS": "simplerecon.evaluation.mesh",
    "PROTOCOLS": "simplerecon.evaluation.protocols",
    "GT_POINT_MODES": "simplerecon.evaluation.protocols",
    "gt_point_set": "simplerecon.evaluation.points",
    "VisibilityVolume": "simplerecon.evaluation.visibility",
    "GTCull": "simplerecon.evaluation.visibility",
    "crop_to_observed": "simplerecon.evaluation.visibility",
    "atlas_metrics": "simplerecon.evaluation.atlas",
    "MeshRaycaster": "simplerecon.evaluation.raycast",
}

__all__ = list(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'simplerecon.evaluation' has no attribute {name!r}")
