"""Watch a reconstruction grow in the Rerun viewer (optional extra ``rerun``: ``pip install 'simplerecon[rerun]'``).

:class:`RerunLogger` is an observer of :class:`~simplerecon.pipeline.engine.ReconstructionEngine`:
the engine calls :meth:`~RerunLogger.on_keyframe` after fusing each keyframe and
:meth:`~RerunLogger.on_mesh` after each mesh extraction, so ``reconstruct`` and ``live`` log the
same thing. Entities (timeline ``keyframe``, one step per fused keyframe):

* ``world/camera``: ``Transform3D`` of ``world_T_cam`` (camera-to-world);
* ``world/camera/image``: ``Pinhole`` (OpenCV axes, ``ViewCoordinates.RDF``) at the depth resolution,
  with ``rgb`` (``Image``) and ``depth`` (``DepthImage``, metres, 0 = invalid) below it;
* ``world/trajectory``: the camera path so far (``LineStrips3D``); ``world/keyframes``: keyframe centres;
* ``world/mesh``: the mesh (``Mesh3D``, vertex colours when fused with colour), decimated for display;
* ``latency/depth_ms``, ``latency/fusion_ms``: per-keyframe times (``Scalars``).

``spawn=True`` starts (or connects to) a viewer; ``save=PATH`` records to an ``.rrd`` file instead.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from simplerecon.core.errors import UserError
from simplerecon.pipeline.engine import KeyframeResult, color_for_depth
from simplerecon.viz.viewer import decimate_for_display

__all__ = ["RERUN_MESH_FACES", "RerunLogger", "open_rerun"]

#: Faces of the mesh logged to Rerun at most (decimated above, as in the report's viewer).
RERUN_MESH_FACES = 400_000


def _import_rerun():
    try:
        import rerun as rr  # lazy: rerun-sdk is an optional extra (simplerecon[rerun])
    except ImportError:
        raise UserError(
            "--rerun / --rerun-save need the Rerun SDK: pip install 'simplerecon[rerun]' (or pip install rerun-sdk)"
        ) from None
    return rr


class RerunLogger:
    """Logs keyframes, depth, cameras and meshes of one reconstruction to a Rerun recording.

    Args:
        name: recording id (the scan's name).
        spawn: start or connect to a Rerun viewer.
        save: ``.rrd`` file to record to (written as logged; complete after :meth:`close`).
        up: the world's up direction (sets the 3D view's orientation), or None.
        max_faces: faces of logged meshes at most.
    """

    def __init__(
        self,
        name: str,
        spawn: bool = False,
        save: str | os.PathLike | None = None,
        up: np.ndarray | None = None,
        max_faces: int = RERUN_MESH_FACES,
    ) -> None:
        rr = self.rr = _import_rerun()
        self.rec = rr.RecordingStream("simplerecon", recording_id=str(name))
        self.path = None
        if save is not None:
            self.path = Path(save)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(str(self.path))
        elif spawn:
            self.rec.spawn()
        self.max_faces = int(max_faces)
        self.n = 0
        self.centres: list[np.ndarray] = []
        if up is not None:
            axis = int(np.argmax(np.abs(up)))
            names = {(2, 1): "RIGHT_HAND_Z_UP", (2, -1): "RIGHT_HAND_Z_DOWN", (1, 1): "RIGHT_HAND_Y_UP"}
            names.update({(1, -1): "RIGHT_HAND_Y_DOWN", (0, 1): "RIGHT_HAND_X_UP", (0, -1): "RIGHT_HAND_X_DOWN"})
            vc = getattr(rr.ViewCoordinates, names[(axis, int(np.sign(up[axis]) or 1))], None)
            if vc is not None:
                self.rec.log("world", vc, static=True)

    def _time(self) -> None:
        if hasattr(self.rec, "set_time"):
            self.rec.set_time("keyframe", sequence=self.n)
        else:  # rerun-sdk < 0.23
            self.rec.set_time_sequence("keyframe", self.n)

    def _scalar(self, path: str, value: float | None) -> None:
        if value is None:
            return
        rr = self.rr
        arch = rr.Scalars(float(value)) if hasattr(rr, "Scalars") else rr.Scalar(float(value))
        self.rec.log(path, arch)

    def on_keyframe(self, kf: KeyframeResult, image: np.ndarray | None = None) -> None:
        """Log a fused keyframe: its camera, colour (at the depth resolution), depth and times."""
        rr, rec = self.rr, self.rec
        self._time()
        T = np.asarray(kf.world_T_cam, np.float64)
        h, w = kf.depth.shape
        rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        rec.log(
            "world/camera/image",
            rr.Pinhole(
                image_from_camera=np.asarray(kf.K, np.float64), resolution=[w, h], camera_xyz=rr.ViewCoordinates.RDF
            ),
        )
        rgb = kf.color if kf.color is not None else (None if image is None else color_for_depth(image, (h, w)))
        if rgb is not None:
            rec.log("world/camera/image/rgb", rr.Image(np.ascontiguousarray(rgb, np.uint8)))
        depth = np.nan_to_num(np.asarray(kf.depth, np.float32), nan=0.0)
        rec.log("world/camera/image/depth", rr.DepthImage(depth, meter=1.0))
        self.centres.append(T[:3, 3].astype(np.float32))
        path = np.stack(self.centres)
        rec.log("world/trajectory", rr.LineStrips3D([path], colors=[[30, 90, 240]]))
        rec.log("world/keyframes", rr.Points3D(path, colors=[[240, 120, 20]], radii=0.02))
        self._scalar("latency/depth_ms", kf.depth_ms)
        self._scalar("latency/fusion_ms", kf.fusion_ms)
        self.n += 1

    def on_mesh(self, mesh: Any) -> None:
        """Log the current mesh (decimated to ``max_faces``) at the current keyframe."""
        if mesh is None or not len(mesh.faces):
            return
        rr = self.rr
        self._time()
        d = decimate_for_display(mesh, self.max_faces, "mesh")
        kw: dict[str, Any] = {"vertex_positions": d.vertices, "triangle_indices": np.asarray(d.faces, np.uint32)}
        if d.colors is not None:
            kw["vertex_colors"] = d.colors
        self.rec.log("world/mesh", rr.Mesh3D(**kw))

    def close(self) -> None:
        """Flush and close the recording (the ``.rrd`` file is complete afterwards)."""
        try:
            self.rec.flush()
        finally:
            if hasattr(self.rec, "disconnect"):
                self.rec.disconnect()


def open_rerun(
    spawn: bool, save: str | os.PathLike | None, name: str, up: np.ndarray | None = None
) -> RerunLogger | None:
    """A :class:`RerunLogger` when ``spawn`` or ``save`` asks for one (``{scan}`` in ``save`` becomes
    ``name``), else None."""
    if not spawn and save is None:
        return None
    if save is not None:
        save = str(save).replace("{scan}", str(name))
    return RerunLogger(name, spawn=spawn, save=save, up=up)
