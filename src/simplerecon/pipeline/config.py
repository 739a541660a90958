"""Reconstruction settings: the single source of the defaults of ``reconstruct``, ``live`` and ``demo``.

Torch-free on purpose: the command line builds its flags from these dataclasses.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any

from simplerecon.core.errors import UserError
from simplerecon.evaluation.protocols import PROTOCOLS
from simplerecon.fusion.config import FusionConfig
from simplerecon.selfsup.config import AdaptConfig

__all__ = [
    "TUPLE_CHOICES",
    "DEPTH_SOURCES",
    "MESH_EXPORTS",
    "ReconstructConfig",
    "LiveConfig",
    "split_fusion_kwargs",
]

#: Tuple types chosen on the fly from the poses (a tuple file path is the other choice).
TUPLE_CHOICES = ("default", "dense", "offline", "dense_offline")
#: "model": predict; "gt": fuse the scan's GT depth (the upper bound of fusion and protocol).
DEPTH_SOURCES = ("model", "gt")
#: Where the depth network runs (onnxruntime / openvino: the network exported once, CPU only).
RUNTIMES = ("torch", "onnxruntime", "openvino")
#: Network precisions (the names of ``simplerecon.model.precision.PRECISIONS``, here without importing torch).
PRECISIONS = ("auto", "fp32", "bf16", "bf16-all", "fp16")
#: Mesh formats written next to ``mesh.ply`` (through trimesh): "glb" (vertex colours; web, phones, Blender), "obj".
MESH_EXPORTS = ("glb", "obj")
#: Faces per mesh the report's viewer draws at most (larger meshes are decimated for display only).
REPORT_MAX_FACES = 400_000


def _check_rerun(save: str | None, mesh_every: int, what: str) -> None:
    if save is not None and not str(save).endswith(".rrd"):
        raise UserError(f"--rerun-save {save}: the recording file must end in .rrd")
    if int(mesh_every) < 0:
        raise UserError(f"{what} must be >= 0, got {mesh_every}")


def _adapt_setting(value: Any) -> AdaptConfig | None:
    """``adapt=`` as given to :meth:`ReconstructConfig.from_kwargs`: an AdaptConfig, True (its defaults),
    a number of steps, or False / None / 0 (off)."""
    if isinstance(value, AdaptConfig) or value is None:
        return value
    if isinstance(value, bool):
        return AdaptConfig() if value else None
    if isinstance(value, int):
        return AdaptConfig(steps=value) if value > 0 else None
    raise UserError(f"adapt must be an AdaptConfig, True/False or a number of steps, got {value!r}")


def split_fusion_kwargs(kwargs: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Split keyword arguments into fusion settings and the rest; ``fuser=`` is the fusion ``backend``."""
    kwargs = dict(kwargs)
    if "fuser" in kwargs:
        kwargs["backend"] = kwargs.pop("fuser")
    names = set(FusionConfig.field_names())
    return {k: v for k, v in kwargs.items() if k in names}, {k: v for k, v in kwargs.items() if k not in names}


@dataclass(frozen=True)
class ReconstructConfig:
    """What :class:`~simplerecon.pipeline.reconstruct.Reconstructor` does with a scan.

    Attributes:
        tuples: one of :data:`TUPLE_CHOICES` (chosen from the poses) or the path of a tuple file.
        scan_format: capture format of the scans ("auto": detected; see ``simplerecon.data.formats.FORMATS``).
        runtime: one of :data:`RUNTIMES`; applied by whoever loads the model (the CLI, many-scan workers).
        fusion: TSDF settings (voxel size, max depth, truncation, backend).
        device: torch device of the fuser ("cpu", "cuda"); the model stays on its own device.
        color: fuse colour and write a coloured mesh.
        points: also write ``points.ply`` (multi-view consistent point-cloud fusion).
        video: also write ``depth.mp4``.
        evaluate: write ``scores.json`` when GT depth or a GT mesh exists.
        mesh_eval_points: points sampled on the predicted mesh for the mesh metrics.
        mesh_protocol: one of :data:`~simplerecon.evaluation.protocols.PROTOCOLS`.
        cull_gt: score completion / recall on the GT surface the scan's cameras saw within the fusion's
            ``max_depth`` only (whole-room synthetic / Replica GT meshes; off: the published protocols).
        progress: show a progress bar (only when stderr is a terminal).
        resume: reuse depth ``.npz`` files already in ``<out>/depth``.
        keep_predictions: keep the depth maps in memory (``result.predictions``) for reports.
        depth_source: one of :data:`DEPTH_SOURCES`.
        flip_average: also predict each keyframe mirrored and keep the geometric mean (twice the work).
        precision: network precision (``simplerecon.model.precision.PRECISIONS``; "auto": bf16 only on a CPU
            with native bf16 for weights whose bf16 accuracy was validated, else fp32).
        exports: mesh formats written next to ``mesh.ply`` (of :data:`MESH_EXPORTS`; ``mesh.glb`` by default).
        report: write ``report.html`` (viewer, depth strips, metrics, latency).
        report_max_faces: faces per mesh the report's viewer draws at most (decimated above).
        rerun: stream keyframes, depth, cameras and the growing mesh to a spawned Rerun viewer.
        rerun_save: record the same to this ``.rrd`` file instead (no viewer); ``{scan}`` is
            replaced by the scan's name.
        rerun_mesh_every: with Rerun, re-extract and log the mesh every N keyframes (0: at the end).
        adapt: self-supervised adaptation of a copy of the network to the scan before it predicts
            (None: off; ``from_kwargs(adapt=True)`` or ``adapt=N`` steps give :class:`AdaptConfig`'s defaults);
            reads colour and poses only, never depth.
        save_adapted: write the adapted weights to this ``.safetensors`` file (with ``adapt``).
    """

    tuples: str = "default"
    scan_format: str = "auto"
    runtime: str = "torch"
    fusion: FusionConfig = field(default_factory=FusionConfig)
    device: str = "cpu"
    color: bool = False
    points: bool = False
    video: bool = False
    evaluate: bool = True
    mesh_eval_points: int = 200_000
    mesh_protocol: str = "transformerfusion"
    cull_gt: bool = False
    progress: bool = True
    resume: bool = True
    keep_predictions: bool = False
    depth_source: str = "model"
    flip_average: bool = False
    precision: str = "auto"
    exports: tuple[str, ...] = ("glb",)
    report: bool = True
    report_max_faces: int = REPORT_MAX_FACES
    rerun: bool = False
    rerun_save: str | None = None
    rerun_mesh_every: int = 10
    adapt: AdaptConfig | None = None
    save_adapted: str | None = None

    @property
    def rerun_enabled(self) -> bool:
        """Whether keyframes are streamed to Rerun (a viewer or a recording)."""
        return bool(self.rerun or self.rerun_save)

    @classmethod
    def from_kwargs(cls, base: ReconstructConfig | None = None, **kwargs: Any) -> ReconstructConfig:
        """``base`` (default: the defaults) with keyword changes; fusion settings may be given flat
        (``voxel_size=``, ``max_depth=``, ``trunc_voxels=``, ``fuser=``)."""
        base = base or cls()
        fusion_kw, rest = split_fusion_kwargs(kwargs)
        unknown = sorted(set(rest) - {f.name for f in fields(cls)})
        if unknown:
            raise TypeError(f"unknown reconstruction setting(s): {', '.join(unknown)}")
        if "tuples" in rest:
            rest["tuples"] = str(rest["tuples"])
        if "exports" in rest:
            rest["exports"] = tuple(rest["exports"])
        if rest.get("rerun_save") is not None:
            rest["rerun_save"] = str(rest["rerun_save"])
        if "adapt" in rest:
            rest["adapt"] = _adapt_setting(rest["adapt"])
        if rest.get("save_adapted") is not None:
            rest["save_adapted"] = str(rest["save_adapted"])
        return replace(base, fusion=base.fusion.replace(**fusion_kw), **rest)

    def replace(self, **changes: Any) -> ReconstructConfig:
        """A copy with ``changes`` (flat fusion settings allowed, as in :meth:`from_kwargs`)."""
        return ReconstructConfig.from_kwargs(self, **changes)

    def validate(self) -> ReconstructConfig:
        """Raise :class:`UserError` naming the first bad value; returns self."""
        self.fusion.validate()
        if self.mesh_protocol not in PROTOCOLS:
            raise UserError(f"unknown mesh protocol {self.mesh_protocol!r}; use one of {', '.join(PROTOCOLS)}")
        if self.depth_source not in DEPTH_SOURCES:
            raise UserError(f"unknown depth source {self.depth_source!r}; use one of {', '.join(DEPTH_SOURCES)}")
        if self.runtime not in RUNTIMES:
            raise UserError(f"unknown runtime {self.runtime!r}; use one of {', '.join(RUNTIMES)}")
        _check_precision(self.precision)
        if self.runtime != "torch" and str(self.device).startswith("cuda"):
            raise UserError(f"--runtime {self.runtime} runs on the CPU; use --device cpu (or --runtime torch on CUDA)")
        if int(self.mesh_eval_points) <= 0:
            raise UserError(f"mesh_eval_points must be positive, got {self.mesh_eval_points}")
        bad = [e for e in self.exports if e not in MESH_EXPORTS]
        if bad:
            raise UserError(f"--export {bad[0]}: unknown mesh format; use one of {', '.join(MESH_EXPORTS)}")
        if int(self.report_max_faces) < 1000:
            raise UserError(f"report_max_faces must be >= 1000, got {self.report_max_faces}")
        _check_rerun(self.rerun_save, self.rerun_mesh_every, "rerun_mesh_every")
        self._check_adapt()
        return self

    @property
    def adapting(self) -> bool:
        """Whether the network is adapted to each scan before it predicts."""
        return self.adapt is not None and self.adapt.enabled

    def _check_adapt(self) -> None:
        if self.adapt is not None:
            self.adapt.validate()
        if self.save_adapted is not None and not str(self.save_adapted).endswith(".safetensors"):
            raise UserError(f"--save-adapted {self.save_adapted}: the weights file must end in .safetensors")
        if self.save_adapted is not None and not self.adapting:
            raise UserError("--save-adapted needs --adapt (or --adapt-steps N > 0)")
        if self.adapting and self.runtime != "torch":
            raise UserError(f"--adapt trains the network in PyTorch; use --runtime torch, not {self.runtime}")
        if self.adapting and self.depth_source != "model":
            raise UserError("--adapt changes the network; it has no effect with --depth-source gt")


@dataclass(frozen=True)
class LiveConfig:
    """What :class:`~simplerecon.pipeline.live.LiveReconstructor` does with a stream of frames.

    Attributes:
        fusion: TSDF settings.
        device: fuser device.
        mesh_every: re-extract the mesh every N keyframes (0: only at the end).
        use_feature_cache: reuse the matching features of earlier frames (off only to measure it).
        color: fuse colour.
        rerun: stream keyframes, depth, cameras and each mesh update to a spawned Rerun viewer.
        rerun_save: record the same to this ``.rrd`` file instead (no viewer).
        exports: mesh formats written next to ``mesh.ply`` by ``finish(out_dir)``.
        workers: keyframes whose depth is predicted at the same time (1: one after another, each
            ``add_frame`` returns its keyframe's depth; N > 1: N worker threads predict while the
            caller's thread fuses in keyframe order, results arrive in ``completed``; give each
            worker one intra-op thread, e.g. ``--threads 1 --workers 2`` on 2 cores).
        precision: network precision, as :attr:`ReconstructConfig.precision`.
    """

    fusion: FusionConfig = field(default_factory=FusionConfig)
    device: str = "cpu"
    mesh_every: int = 10
    use_feature_cache: bool = True
    color: bool = False
    rerun: bool = False
    rerun_save: str | None = None
    exports: tuple[str, ...] = ("glb",)
    workers: int = 1
    precision: str = "auto"

    @property
    def rerun_enabled(self) -> bool:
        """Whether keyframes are streamed to Rerun (a viewer or a recording)."""
        return bool(self.rerun or self.rerun_save)

    @classmethod
    def from_kwargs(cls, base: LiveConfig | None = None, **kwargs: Any) -> LiveConfig:
        """``base`` with keyword changes; fusion settings may be given flat, as for :class:`ReconstructConfig`."""
        base = base or cls()
        fusion_kw, rest = split_fusion_kwargs(kwargs)
        if "exports" in rest:
            rest["exports"] = tuple(rest["exports"])
        if rest.get("rerun_save") is not None:
            rest["rerun_save"] = str(rest["rerun_save"])
        return replace(base, fusion=base.fusion.replace(**fusion_kw), **rest)

    def validate(self) -> LiveConfig:
        """Raise :class:`UserError` naming the first bad value; returns self."""
        self.fusion.validate()
        _check_rerun(self.rerun_save, self.mesh_every, "--every")
        bad = [e for e in self.exports if e not in MESH_EXPORTS]
        if bad:
            raise UserError(f"--export {bad[0]}: unknown mesh format; use one of {', '.join(MESH_EXPORTS)}")
        if not (isinstance(self.workers, int) and 1 <= self.workers <= 64):
            raise UserError(f"--workers must be an integer from 1 to 64, got {self.workers!r}")
        _check_precision(self.precision)
        return self


def _check_precision(precision: str) -> None:
    if precision not in PRECISIONS:
        raise UserError(f"--precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")


@dataclass(frozen=True)
class DemoConfig:
    """The built-in demo: a synthetic room rendered once (cached), reconstructed and reported.

    Attributes:
        frames: frames of the synthetic scan.
        size: rendered colour/depth resolution (width, height), pixels.
        seed: the room's seed.
        max_depth: fusion depth cut, metres. The model's 5 m range rather than ScanNet's 3 m: the
            synthetic rooms are 3-8 m wide, and far walls cut at 3 m cost more mesh F-score than their
            less accurate depth (docs/experiments.md).
        mesh_eval_points: points sampled on the predicted mesh for the mesh metrics.
    """

    frames: int = 60
    size: tuple[int, int] = (320, 240)
    seed: int = 0
    max_depth: float = 5.0
    mesh_eval_points: int = 100_000

    def validate(self) -> DemoConfig:
        """Raise :class:`UserError` naming the first bad value; returns self."""
        if self.frames < 3:
            raise UserError(f"--frames must be >= 3, got {self.frames}")
        return self
