"""Names of the mesh evaluation protocols and options (a light module: the command line reads it for ``--help``)."""

from __future__ import annotations

__all__ = ["PROTOCOLS", "GT_POINT_MODES"]

#: "transformerfusion" (SimpleRecon's main table), "doubletake" (visibility volume from GT depth),
#: "atlas" (re-fusion into the GT cameras); see :func:`simplerecon.evaluation.evaluate_mesh`.
PROTOCOLS: tuple[str, ...] = ("transformerfusion", "doubletake", "atlas")

#: The GT point set of the mesh protocols: "auto" (the GT mesh's vertices unless it is too coarse for
#: the threshold, then surface samples), "vertices" (the protocols exactly), "surface" (always
#: samples); see :func:`simplerecon.evaluation.points.gt_point_set`.
GT_POINT_MODES: tuple[str, ...] = ("auto", "vertices", "surface")
