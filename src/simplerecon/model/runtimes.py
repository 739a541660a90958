"""Exported depth networks behind the ``predict`` API: onnxruntime, OpenVINO and ``torch.export`` programs.

    model = OnnxDepthModel("lite.onnx")                 # simplerecon export lite.onnx
    pred = model.predict(ref_image, ref_K, ref_world_T_cam, src_images, src_Ks, src_world_T_cams)

Every wrapper has :class:`~simplerecon.model.depth_model.DepthModel`'s ``predict`` / ``predict_batch``
(same arguments, same :class:`~simplerecon.model.depth_model.DepthPrediction`), ``.config`` (the exported
:class:`ModelConfig`, ``num_views`` = the graph's views), ``.image_size`` and ``.device`` (CPU), so the
pipeline runs it in place of the torch model. The input preparation is ``DepthModel``'s own code (resizing,
intrinsics scaling, source ordering and filling); only the network runs elsewhere. Differences:

* ``precision`` is fixed at export: ``"fp32"`` (the default) or the file's own precision run the file as
  exported, another value is a UserError.
* ``fast`` and ``feature_cache`` are accepted and ignored: the graph encodes all views of every tuple.
* ``flip_average`` runs the graph twice (batch 1 graphs; batches run one tuple at a time).

:func:`with_runtime` turns a loaded ``DepthModel`` into one of these (exported once per weights into
``$SIMPLERECON_EXPORT_DIR``, default ``~/.cache/simplerecon/exported``); :func:`load_runtime_model`
opens an exported file.

Threads: ``threads`` (default ``torch.get_num_threads()``, what ``--threads`` sets). onnxruntime's threads
wait passively (no spinning), like the package's OpenMP setting: on a shared CPU spinning threads are
several times slower. OpenVINO runs float32 (its default on CPUs with bf16 units is bf16).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from simplerecon.core.errors import UserError
from simplerecon.core.paths import user_cache_dir
from simplerecon.model.depth_model import DepthModel, DepthPrediction, ImageLike, MatchingFeatureCache
from simplerecon.model.export import INPUT_NAMES, META_CONFIG, META_OUTPUTS, META_PRECISION, OPSET, export_onnx
from simplerecon.model.export import load_program as _load_program
from simplerecon.model.presets import ModelConfig

log = logging.getLogger(__name__)

__all__ = [
    "RUNTIMES",
    "ExportedDepthModel",
    "OnnxDepthModel",
    "OpenVinoDepthModel",
    "ProgramDepthModel",
    "load_runtime_model",
    "with_runtime",
    "cached_export_path",
    "export_cache_dir",
    "weights_fingerprint",
]

#: ``--runtime`` choices: the torch model itself, or its ONNX export on onnxruntime / OpenVINO.
RUNTIMES = ("torch", "onnxruntime", "openvino")


class ExportedDepthModel:
    """Base of the exported-network wrappers: ``predict`` of DepthModel; subclasses define :meth:`_run`."""

    def __init__(self, path: str | os.PathLike, metadata: dict[str, str]):
        self.path = Path(path)
        if META_CONFIG not in metadata:
            raise UserError(
                f"{self.path}: no simplerecon model configuration in the file (export it with `simplerecon export`)"
            )
        self.config = ModelConfig.from_dict(json.loads(metadata[META_CONFIG]))
        self.precision = metadata.get(META_PRECISION, "fp32")
        self.output_names = metadata.get(META_OUTPUTS, "depth,log_depth,argmax_depth").split(",")

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) of the network input."""
        return self.config.image_width, self.config.image_height

    @property
    def device(self) -> torch.device:
        """Where inputs are prepared (the runtimes take host arrays)."""
        return torch.device("cpu")

    def eval(self) -> ExportedDepthModel:
        """No-op (an exported graph is always in inference mode); returns the model."""
        return self

    def _run(self, images: np.ndarray, K: np.ndarray, world_T_cam: np.ndarray) -> list[np.ndarray]:
        """Graph outputs (in ``output_names`` order) of one tuple: float32 [1, V, 3, H, W], [1, V, 4, 4] x2."""
        raise NotImplementedError

    # The input preparation of DepthModel, its own code (the functions use only image_size, config, device
    # and _predict_forward of the object they run on).
    _tuple_views = DepthModel._tuple_views

    # DepthModel.predict itself: it only calls predict_batch (below) on the object it runs on.
    predict = DepthModel.predict

    def predict_batch(
        self,
        ref_images: Sequence[ImageLike],
        ref_Ks: Any,
        ref_world_T_cams: Any,
        src_images: Sequence[Sequence[ImageLike]],
        src_Ks: Any,
        src_world_T_cams: Any,
        *,
        precision: str = "auto",
        fast: bool = True,
        feature_cache: MatchingFeatureCache | None = None,
        frame_ids: Sequence[Sequence[Any]] | None = None,
        flip_average: bool = False,
    ) -> DepthPrediction:
        """:meth:`DepthModel.predict_batch <simplerecon.model.depth_model.DepthModel.predict_batch>` on the
        exported network, one tuple at a time (``precision`` "auto": the file's own)."""
        precision = self.precision if precision in (None, "auto") else precision
        if precision not in ("fp32", self.precision):
            raise UserError(
                f"{self.path}: exported in {self.precision}, cannot run in {precision}; export it again with "
                f"`simplerecon export --precision {precision}`"
            )
        return DepthModel.predict_batch(
            self,
            ref_images,
            ref_Ks,
            ref_world_T_cams,
            src_images,
            src_Ks,
            src_world_T_cams,
            precision=precision,
            fast=fast,
            feature_cache=feature_cache,
            frame_ids=frame_ids,
            flip_average=flip_average,
        )

    def _predict_forward(self, images_bv3hw, K_bv44, T_bv44, ids, feature_cache, precision, fast) -> dict:
        """The network step of ``predict_batch``: the graph on every tuple, outputs as torch tensors."""
        del ids, feature_cache, precision, fast
        V = images_bv3hw.shape[1]
        if V != self.config.num_views:
            raise UserError(f"{self.path}: the graph takes {self.config.num_views} views, got {V}")
        rows = []
        for b in range(images_bv3hw.shape[0]):
            arrays = [x[b : b + 1].detach().float().cpu().numpy() for x in (images_bv3hw, K_bv44, T_bv44)]
            rows.append(dict(zip(self.output_names, self._run(*arrays))))
        out = {k: torch.from_numpy(np.concatenate([r[k] for r in rows])) for k in self.output_names}
        return {
            "depth_s0": out["depth"],
            "log_depth_s0": out["log_depth"],
            "argmax_depth": out["argmax_depth"],
            "mask": out.get("mask"),
        }

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.path)!r}, {self.config.name}, {self.precision})"


def _check_file(path: str | os.PathLike) -> Path:
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such exported model file")
    return path


def _threads(threads: int | None) -> int:
    return int(threads) if threads else torch.get_num_threads()


class OnnxDepthModel(ExportedDepthModel):
    """An ONNX export of :mod:`simplerecon.model.export` on onnxruntime.

    ``providers``: onnxruntime execution providers (default ``["CPUExecutionProvider"]``); ``threads``:
    intra-op threads (default ``torch.get_num_threads()``).
    """

    def __init__(self, path: str | os.PathLike, providers: Sequence[str] | None = None, threads: int | None = None):
        path = _check_file(path)
        try:
            # lazy: onnxruntime is an optional extra (`pip install simplerecon[export]`)
            import onnxruntime as ort
        except ImportError:
            raise UserError(f"{path}: running ONNX needs onnxruntime: pip install 'simplerecon[export]'") from None
        so = ort.SessionOptions()
        so.intra_op_num_threads = _threads(threads)
        so.inter_op_num_threads = 1
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        so.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(path), so, providers=list(providers or ["CPUExecutionProvider"]))
        except Exception as e:  # onnxruntime raises its own error types for unreadable or invalid models
            raise UserError(f"{path}: onnxruntime cannot load it ({type(e).__name__}: {str(e)[:200]})") from None
        super().__init__(path, self.session.get_modelmeta().custom_metadata_map)

    def _run(self, images, K, world_T_cam):
        return self.session.run(self.output_names, dict(zip(INPUT_NAMES, (images, K, world_T_cam))))


def _onnx_metadata(path: Path) -> dict[str, str]:
    """``metadata_props`` of an ONNX file (weights not loaded)."""
    # lazy: onnx is an optional extra (`pip install simplerecon[export]`)
    import onnx

    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception as e:  # protobuf decode errors
        raise UserError(f"{path}: not an ONNX file ({type(e).__name__})") from None
    return {p.key: p.value for p in proto.metadata_props}


class OpenVinoDepthModel(ExportedDepthModel):
    """An ONNX export on OpenVINO (CPU plugin). ``inference_precision``: ``"f32"`` (default) or ``"bf16"``
    (only fast on CPUs with avx512_bf16 / AMX); ``threads`` as for :class:`OnnxDepthModel`."""

    def __init__(self, path: str | os.PathLike, threads: int | None = None, inference_precision: str = "f32"):
        path = _check_file(path)
        try:
            # lazy: openvino is an optional extra (`pip install openvino`)
            import openvino as ov
        except ImportError:
            raise UserError(f"{path}: --runtime openvino needs the openvino package: pip install openvino") from None
        if inference_precision not in ("f32", "bf16"):
            raise UserError(f"OpenVINO inference precision must be f32 or bf16, got {inference_precision!r}")
        super().__init__(path, _onnx_metadata(path))
        core = ov.Core()
        props = {"INFERENCE_NUM_THREADS": _threads(threads), "INFERENCE_PRECISION_HINT": inference_precision}
        self.compiled = core.compile_model(core.read_model(str(path)), "CPU", props)
        self.inference_precision = inference_precision

    def _run(self, images, K, world_T_cam):
        res = self.compiled(dict(zip(INPUT_NAMES, (images, K, world_T_cam))))
        return [np.asarray(res[self.compiled.output(name)]) for name in self.output_names]


class ProgramDepthModel(ExportedDepthModel):
    """A ``torch.export`` program (``.pt2``) of :func:`~simplerecon.model.export.export_program`, run by torch."""

    def __init__(self, path: str | os.PathLike):
        path = _check_file(path)
        program, meta = _load_program(path)
        super().__init__(path, meta)
        self.module = program.module()

    def _run(self, images, K, world_T_cam):
        with torch.inference_mode():
            out = self.module(*(torch.from_numpy(x) for x in (images, K, world_T_cam)))
        return [o.numpy() for o in out]


def load_runtime_model(path: str | os.PathLike, runtime: str = "onnxruntime", threads: int | None = None):
    """An exported file in the ``predict`` API: ``.pt2`` on torch, ``.onnx`` on ``runtime`` (onnxruntime | openvino)."""
    path = Path(path)
    if path.suffix.lower() == ".pt2":
        return ProgramDepthModel(path)
    if path.suffix.lower() != ".onnx":
        raise UserError(f"{path}: an exported model ends in .onnx or .pt2")
    if runtime == "openvino":
        return OpenVinoDepthModel(path, threads=threads)
    if runtime == "onnxruntime":
        return OnnxDepthModel(path, threads=threads)
    raise UserError(f"--runtime must be onnxruntime or openvino for {path}, got {runtime!r}")


def export_cache_dir() -> Path:
    """Where :func:`with_runtime` keeps its exports: ``$SIMPLERECON_EXPORT_DIR`` or ``~/.cache/simplerecon/exported``."""
    env = os.environ.get("SIMPLERECON_EXPORT_DIR")
    return Path(env) if env else user_cache_dir("exported")


def weights_fingerprint(model: DepthModel | ExportedDepthModel) -> str:
    """16 hex digits that identify what ``model`` predicts with: its configuration and its weights (a
    DepthModel's tensors, an exported model's file; other stand-ins: their class). Saved depth maps
    carry it, so that a resumed run reuses only depth that the same network produced."""
    h = hashlib.sha256()
    h.update(model.config.to_json().encode())
    h.update(type(model).__qualname__.encode())
    if isinstance(model, torch.nn.Module):
        for name, t in sorted(model.state_dict().items()):
            h.update(name.encode())
            h.update(t.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    elif getattr(model, "path", None) is not None:  # an exported network: its file holds the weights
        with open(model.path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 22), b""):
                h.update(chunk)
    return h.hexdigest()[:16]


def _export_key(model: DepthModel) -> str:
    """Hash of what determines the export: weights, configuration, exporter versions."""
    key = f"{weights_fingerprint(model)} {torch.__version__} opset {OPSET}"
    return hashlib.sha256(key.encode()).hexdigest()[:16]


def cached_export_path(model: DepthModel) -> Path:
    """The file :func:`with_runtime` exports ``model`` to (and reuses): named by preset, size and a hash of the
    weights, configuration and exporter versions, in :func:`export_cache_dir`."""
    cfg = model.config
    return export_cache_dir() / f"{cfg.name}-{cfg.image_width}x{cfg.image_height}-{_export_key(model)}.onnx"


def with_runtime(model: DepthModel, runtime: str = "torch", threads: int | None = None):
    """``model`` itself for ``runtime="torch"``, else its fp32 ONNX export on ``runtime`` (exported once per
    weights and configuration to :func:`cached_export_path`; later calls reuse the file)."""
    if runtime == "torch":
        return model
    if runtime not in RUNTIMES:
        raise UserError(f"--runtime must be one of {', '.join(RUNTIMES)}, got {runtime!r}")
    path = cached_export_path(model)
    if not path.is_file():
        log.info("exporting the depth network to %s for --runtime %s (once per weights)", path, runtime)
        export_onnx(model, path)
    return load_runtime_model(path, runtime, threads)
