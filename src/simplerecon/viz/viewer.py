"""An interactive mesh viewer for the HTML report: plain WebGL (``viz/assets/viewer.js``), inlined.

The page needs no network and no external file: the script and the meshes (base64 little-endian
typed arrays) are embedded, so it works from ``file://``, mailed or on a phone. Meshes above a face
budget are decimated for display by vertex clustering (:func:`decimate_for_display`) and the
page says so. Camera conventions as everywhere: ``world_T_cam`` camera-to-world, OpenCV axes.
"""

from __future__ import annotations

import base64
import html
import json
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources

import numpy as np
import trimesh

__all__ = [
    "DISPLAY_MAX_FACES",
    "DisplayMesh",
    "decimate_for_display",
    "frustum_lines",
    "viewer_html",
    "viewer_script",
]

#: Faces drawn per mesh at most; larger meshes are decimated for display (not in the files written).
DISPLAY_MAX_FACES = 400_000

_MESH_TINTS = {"prediction": (0.80, 0.80, 0.84), "ground truth": (0.62, 0.78, 0.66)}


@dataclass
class DisplayMesh:
    """A mesh as drawn: vertices float32 [N, 3], faces int [M, 3], colours uint8 [N, 3] or None, and
    the face count of the mesh it was made from."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None
    source_faces: int

    @property
    def decimated(self) -> bool:
        return len(self.faces) < self.source_faces


def _vertex_colors(mesh: trimesh.Trimesh) -> np.ndarray | None:
    vis = getattr(mesh, "visual", None)
    if vis is None or getattr(vis, "kind", None) != "vertex":
        return None
    c = np.asarray(vis.vertex_colors)
    if c.shape != (len(mesh.vertices), 4):
        return None
    return np.ascontiguousarray(c[:, :3], dtype=np.uint8)


def _cluster(v: np.ndarray, f: np.ndarray, c: np.ndarray | None, cell: float):
    """One vertex-clustering pass on a grid of ``cell`` metres: vertices of a cell merge into their mean."""
    q = np.floor((v - v.min(0)) / cell).astype(np.int64)
    dims = q.max(0) + 1
    key = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
    uniq, inv = np.unique(key, return_inverse=True)
    inv = inv.reshape(-1)
    cnt = np.bincount(inv, minlength=len(uniq)).astype(np.float64)[:, None]
    nv = np.stack([np.bincount(inv, weights=v[:, k], minlength=len(uniq)) for k in range(3)], 1) / cnt
    nc = None
    if c is not None:
        nc = np.stack([np.bincount(inv, weights=c[:, k], minlength=len(uniq)) for k in range(3)], 1) / cnt
        nc = np.clip(np.round(nc), 0, 255).astype(np.uint8)
    nf = inv[f]
    ok = (nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])
    nf = nf[ok]
    if len(nf):
        _, first = np.unique(np.sort(nf, axis=1), axis=0, return_index=True)
        nf = nf[np.sort(first)]
    return nv.astype(np.float32), nf, nc


def decimate_for_display(mesh: trimesh.Trimesh, max_faces: int = DISPLAY_MAX_FACES, name: str = "mesh") -> DisplayMesh:
    """``mesh`` with at most ``max_faces`` faces: unchanged when small enough, else vertex-clustered on
    a grid coarse enough (vertex colours averaged per cell). Unreferenced vertices are dropped."""
    v = np.asarray(mesh.vertices, np.float64)
    f = np.asarray(mesh.faces, np.int64).reshape(-1, 3)
    c = _vertex_colors(mesh)
    n_src = len(f)
    if n_src > max_faces and len(v):
        edge = np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1)
        cell = max(float(np.median(edge)), 1e-6) * np.sqrt(n_src / max_faces)
        vv, ff, cc = _cluster(v, f, c, cell)
        while len(ff) > max_faces:
            cell *= 1.3
            vv, ff, cc = _cluster(v, f, c, cell)
        v, f, c = vv, ff, cc
    used = np.zeros(len(v), bool)
    used[f.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    f = remap[f]
    return DisplayMesh(name, v[used].astype(np.float32), f, None if c is None else c[used], n_src)


def frustum_lines(world_T_cam: Sequence[np.ndarray], K_33: np.ndarray, size: tuple[int, int], depth: float):
    """Line segments [S, 2, 3] of camera frustum glyphs (apex to the image corners at ``depth``)."""
    w, h = size
    Kinv = np.linalg.inv(np.asarray(K_33, np.float64))
    corners = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], np.float64) @ Kinv.T * depth
    segs = []
    for T in world_T_cam:
        T = np.asarray(T, np.float64)
        cw = corners @ T[:3, :3].T + T[:3, 3]
        o = T[:3, 3]
        for i in range(4):
            segs.append((o, cw[i]))
            segs.append((cw[i], cw[(i + 1) % 4]))
    return np.asarray(segs, np.float32).reshape(-1, 2, 3)


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).astype(np.asarray(a).dtype.newbyteorder("<")).tobytes()).decode()


def _mesh_json(m: DisplayMesh, visible: bool) -> dict:
    idx = np.asarray(m.faces).reshape(-1)
    small = len(m.vertices) < 65536
    d = {
        "name": m.name,
        "visible": visible,
        "positions": _b64(np.asarray(m.vertices, np.float32)),
        "indices": _b64(idx.astype(np.uint16 if small else np.uint32)),
        "index_type": "uint16" if small else "uint32",
        "tint": _MESH_TINTS.get(m.name, (0.8, 0.8, 0.84)),
    }
    if m.colors is not None:
        d["colors"] = _b64(np.asarray(m.colors, np.uint8))
    return d


def viewer_script() -> str:
    """The viewer's JavaScript (``viz/assets/viewer.js``)."""
    return resources.files("simplerecon.viz").joinpath("assets/viewer.js").read_text(encoding="utf-8")


def _scene_frame(meshes: Sequence[DisplayMesh], cam_centres: np.ndarray, up: np.ndarray | None):
    pts = [m.vertices for m in meshes[:1] if len(m.vertices)]  # frame the first mesh (the prediction)
    if len(cam_centres):
        pts.append(np.asarray(cam_centres, np.float32))
    allp = np.concatenate(pts) if pts else np.zeros((1, 3), np.float32)
    lo, hi = np.percentile(allp, 1, axis=0), np.percentile(allp, 99, axis=0)
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 0.1)
    if up is None or not np.all(np.isfinite(up)) or np.linalg.norm(up) < 1e-6:
        up = np.array([0.0, 0.0, 1.0])
    return centre, radius, np.asarray(up, np.float64) / np.linalg.norm(up)


def viewer_html(
    meshes: Sequence[DisplayMesh],
    trajectory: np.ndarray | None = None,
    frustums: np.ndarray | None = None,
    up: np.ndarray | None = None,
    height: int = 560,
) -> str:
    """The HTML of one viewer: a canvas, its toggles, the scene data and the inlined script.

    ``meshes``: the first is shown, the others (e.g. the GT mesh) can be switched on. ``trajectory``:
    camera centres [N, 3] in capture order (a polyline); ``frustums``: keyframe glyph segments
    [S, 2, 3] (:func:`frustum_lines`); ``up``: the world's up direction (default +z).
    """
    traj = np.zeros((0, 3)) if trajectory is None else np.asarray(trajectory, np.float64).reshape(-1, 3)
    centre, radius, up = _scene_frame(meshes, traj, up)
    lines = []
    if len(traj) >= 2:
        lines.append({"name": "camera path", "strip": True, "positions": _b64(traj.astype(np.float32)),
                      "color": [0.1, 0.35, 0.95]})  # fmt: skip
    if frustums is not None and len(frustums):
        lines.append({"name": "keyframes", "positions": _b64(np.asarray(frustums, np.float32).reshape(-1, 3)),
                      "color": [0.95, 0.45, 0.05]})  # fmt: skip
    data = {
        "meshes": [_mesh_json(m, i == 0) for i, m in enumerate(meshes)],
        "lines": lines,
        "center": [float(x) for x in centre],
        "radius": radius,
        "up": [float(x) for x in up],
    }
    notes = []
    for m in meshes:
        if m.decimated:
            notes.append(f"{m.name}: decimated from {m.source_faces:,} to {len(m.faces):,} faces for display")
        else:
            notes.append(f"{m.name}: {len(m.faces):,} faces")
    payload = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    note = html.escape("; ".join(notes) + ". The files written keep every face.") if notes else ""
    return (
        '<div class="sr-viewer-root">'
        f'<canvas class="sr-viewer" style="width:100%;height:{int(height)}px" tabindex="0"></canvas>'
        '<div class="sr-viewer-controls"></div>'
        '<p class="sr-viewer-help">Drag: orbit &middot; right or shift drag: pan &middot; wheel or pinch: zoom '
        "&middot; double click: reset</p>"
        f'<p class="sr-viewer-note">{note}</p><p class="sr-viewer-error"></p>'
        f'<script type="application/json" class="sr-viewer-data">{payload}</script>'
        f"<script>{viewer_script()}</script></div>"
    )
