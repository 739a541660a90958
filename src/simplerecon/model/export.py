"""Export the depth network: ONNX (onnxruntime, OpenVINO, TensorRT, ...) and ``torch.export`` programs (.pt2).

Graph contract (batch 1, a fixed number of views ``V`` chosen at export, reference view first)::

    inputs   images       float32 [1, V, 3, H, W]  ImageNet-normalised RGB at the model's size
             K            float32 [1, V, 4, 4]     intrinsics at H x W (pixels, centres at +0.5)
             world_T_cam  float32 [1, V, 4, 4]     camera-to-world poses (metres)
    outputs  depth        float32 [1, 1, H/2, W/2] metres
             log_depth    float32 [1, 1, H/2, W/2] natural log of ``depth``
             argmax_depth float32 [1, H/4, W/4]    depth of the best cost-volume plane (metres)
             mask         bool    [1, H/4, W/4]    cost-volume validity (metadata-MLP models only)

Sources are in the order :func:`~simplerecon.model.depth_model.order_sources` gives (what ``predict``
feeds the network); :mod:`simplerecon.model.runtimes` wraps an exported file in the ``predict`` API.

The graph is the model's straightforward path (``fast=False``: per-image matching encoder, per-plane cost
volume), which has no data-dependent Python and no C kernel; the world-to-camera poses and the inverse
reference intrinsics are computed in the graph in float64 (rigid inverse, closed-form inverse of the
upper-triangular K: ONNX has no general matrix inverse). The network is traced once with
:func:`torch.export.export`; the ``.pt2`` file is that program, the ONNX file its translation by
``torch.onnx.export(..., dynamo=True)`` (opset :data:`OPSET`).

``precision="fp16"``: the learned parts (image and matching encoders, cost-volume MLP, cost-volume encoder,
decoder) hold float16 weights and compute in float16; the cost-volume geometry, feature sampling and the
dot products stay float32 (casts at the boundaries of those modules), as in ``predict(precision="fp16")``
on CUDA. Inputs and outputs stay float32. (Autocast is not traced: its regions do not translate to ONNX.)

The model configuration (``ModelConfig`` JSON, with ``num_views = V``) and the precision are stored in the
file: ONNX ``metadata_props`` (:data:`META_CONFIG`, :data:`META_PRECISION`), or the ``.pt2`` archive's
extra file :data:`PT2_CONFIG_FILE`.
"""

from __future__ import annotations

import copy
import json
import os
import warnings
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn

from simplerecon.core import geometry
from simplerecon.core.errors import UserError
from simplerecon.core.io import atomic_path
from simplerecon.model.cost_volume import FeatureVolume
from simplerecon.model.depth_model import DepthModel
from simplerecon.model.presets import ModelConfig

__all__ = [
    "OPSET",
    "PRECISIONS",
    "INPUT_NAMES",
    "META_CONFIG",
    "META_PRECISION",
    "PT2_CONFIG_FILE",
    "ExportableDepthModel",
    "example_inputs",
    "trace_program",
    "export_onnx",
    "export_program",
    "export_model",
    "load_program",
]

OPSET = 18
PRECISIONS = ("fp32", "fp16")
INPUT_NAMES = ("images", "K", "world_T_cam")
META_CONFIG = "simplerecon.model_config"
META_PRECISION = "simplerecon.precision"
META_OUTPUTS = "simplerecon.outputs"
PT2_CONFIG_FILE = "simplerecon_export.json"


class _ConstantEpsProjection(nn.Module):
    """The cost volume's projection with its epsilon as a Python constant: the model reads its ``eps``
    buffer with ``float(...)``, which a traced program cannot do (the value is the same, 1e-8)."""

    def __init__(self, eps: float):
        super().__init__()
        self.eps_value = float(eps)

    def forward(
        self, points_b4n: torch.Tensor, K_b44: torch.Tensor, cam_T_world_b44: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return geometry.project_points(points_b4n, K_b44, cam_T_world_b44, eps=self.eps_value)


def _inverse_intrinsics(K_b44: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse of pinhole intrinsics [B, 4, 4] (upper-triangular 3x3 with skew, last row/column
    of the identity), in the input's dtype."""
    fx, s, cx = K_b44[:, 0, 0], K_b44[:, 0, 1], K_b44[:, 0, 2]
    fy, cy = K_b44[:, 1, 1], K_b44[:, 1, 2]
    z, o = torch.zeros_like(fx), torch.ones_like(fx)
    rows = [
        [1 / fx, -s / (fx * fy), (s * cy - cx * fy) / (fx * fy), z],
        [z, 1 / fy, -cy / fy, z],
        [z, z, o, z],
        [z, z, z, o],
    ]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def _cast_floats(x: Any, dtype: torch.dtype) -> Any:
    """``x`` (a tensor or nested lists / tuples / dicts of them) with its floating-point tensors in ``dtype``."""
    if isinstance(x, torch.Tensor):
        return x.to(dtype) if x.is_floating_point() else x
    if isinstance(x, (list, tuple)):
        return type(x)(_cast_floats(v, dtype) for v in x)
    if isinstance(x, dict):
        return {k: _cast_floats(v, dtype) for k, v in x.items()}
    return x


def _to_half(module: nn.Module) -> None:
    """float16 weights; float16 in, float32 out (hooks), so the code around the module sees float32."""
    module.half()
    module.register_forward_pre_hook(lambda _m, args: _cast_floats(args, torch.float16))
    module.register_forward_hook(lambda _m, _args, out: _cast_floats(out, torch.float32))


class ExportableDepthModel(nn.Module):
    """The network as a traceable module: ``(images, K, world_T_cam) -> (depth, log_depth, argmax_depth[, mask])``
    (shapes in the module docstring). Holds a copy of ``model`` (the original is untouched)."""

    def __init__(self, model: DepthModel, precision: str = "fp32"):
        super().__init__()
        if precision not in PRECISIONS:
            raise UserError(f"--precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        self.model = m = copy.deepcopy(model).float().cpu().eval()
        m.fast = False
        volume = m.cost_volume
        volume.projector = _ConstantEpsProjection(float(volume.projector.eps.flatten()[0]))
        self.precision = precision
        self.has_mask = isinstance(volume, FeatureVolume)
        if precision == "fp16":
            parts = [m.encoder, m.matching_model, m.cost_volume_net, m.depth_decoder]
            for part in parts + ([volume.mlp] if self.has_mask else []):
                _to_half(part)

    @property
    def output_names(self) -> list[str]:
        return ["depth", "log_depth", "argmax_depth"] + (["mask"] if self.has_mask else [])

    def forward(self, images: torch.Tensor, K: torch.Tensor, world_T_cam: torch.Tensor) -> tuple[torch.Tensor, ...]:
        m = self.model
        W, H = m.image_size
        cam_T_world = geometry.invert_pose(world_T_cam.double()).float()
        K_s1 = geometry.scale_intrinsics(K[:, 0].double(), (W, H), (W // 4, H // 4))
        ref_invK = _inverse_intrinsics(K_s1).float()
        out = m(
            images,
            K,
            world_T_cam,
            cam_T_world_bv44=cam_T_world,
            ref_invK_s1_b44=ref_invK,
            fast=False,
            return_mask=self.has_mask,
        )
        res = [out["depth_s0"].float(), out["log_depth_s0"].float(), out["argmax_depth"].float()]
        if self.has_mask:
            res.append(out["mask"])
        return tuple(res)


def _views(model: DepthModel, views: int | None) -> int:
    """The number of views of the exported graph (default: the model's)."""
    V = model.config.num_views if views is None else int(views)
    if V < 2:
        raise UserError(f"--views must be >= 2 (a reference and at least one source), got {V}")
    if isinstance(model.cost_volume, FeatureVolume) and V != model.config.num_views:
        raise UserError(
            f"--views {V}: the {model.config.name} model (metadata-MLP cost volume) takes exactly "
            f"{model.config.num_views} views"
        )
    return V


def example_inputs(config: ModelConfig, views: int | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Inputs of the graph contract for tracing: grey images, a centred camera, sources 5 cm apart along x."""
    V = config.num_views if views is None else int(views)
    W, H = config.image_width, config.image_height
    images = torch.zeros(1, V, 3, H, W)
    K = torch.eye(4).repeat(1, V, 1, 1)
    K[..., 0, 0] = K[..., 1, 1] = 0.9 * W
    K[..., 0, 2], K[..., 1, 2] = W / 2, H / 2
    T = torch.eye(4).repeat(1, V, 1, 1)
    T[0, :, 0, 3] = 0.05 * torch.arange(V, dtype=torch.float32)
    return images, K, T


def _metadata(model: DepthModel, views: int, precision: str, outputs: list[str]) -> dict[str, str]:
    return {
        META_CONFIG: model.config.replace(num_views=views).to_json(),
        META_PRECISION: precision,
        META_OUTPUTS: ",".join(outputs),
    }


def trace_program(model: DepthModel, views: int | None = None, precision: str = "fp32"):
    """``(ExportedProgram, metadata dict)`` of the network at ``views`` views (see the module docstring)."""
    V = _views(model, views)
    wrapper = ExportableDepthModel(model, precision)
    # traced without autograd: the model's `torch.no_grad()` block (argmax) is then no graph node
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        program = torch.export.export(wrapper, example_inputs(model.config, V))
    return program, _metadata(model, V, precision, wrapper.output_names)


def _onnx_available() -> None:
    try:
        # lazy: onnx / onnxscript are an optional extra (`pip install simplerecon[export]`)
        import onnx  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError as e:
        raise UserError(
            f"ONNX export needs the packages onnx and onnxscript ({e.name} is missing): "
            "pip install 'simplerecon[export]'"
        ) from None


def export_onnx(
    model: DepthModel,
    path: str | os.PathLike,
    views: int | None = None,
    precision: str = "fp32",
    optimize: bool = True,
    program: Any = None,
) -> Path:
    """Write the network as ONNX (opset :data:`OPSET`, weights inside the file) to ``path``, atomically.

    ``program``: a ``(program, metadata)`` pair of :func:`trace_program` to translate instead of tracing again.
    ``optimize``: run the ONNX optimiser (constant folding, fewer nodes; slower export, faster session start).
    """
    _onnx_available()
    program, meta = program if program is not None else trace_program(model, views, precision)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        onnx_program = torch.onnx.export(
            program,
            (),
            input_names=list(INPUT_NAMES),
            output_names=meta[META_OUTPUTS].split(","),
            opset_version=OPSET,
            dynamo=True,
            optimize=optimize,
            verbose=False,
        )
    onnx_program.model.metadata_props.update(meta)
    path = Path(path)
    with atomic_path(path) as tmp:
        onnx_program.save(tmp, external_data=False)
    return path


def export_program(
    model: DepthModel, path: str | os.PathLike, views: int | None = None, precision: str = "fp32", program: Any = None
) -> Path:
    """Write the network as a ``torch.export`` program (``.pt2``) to ``path``, atomically; load it with
    :func:`load_program`. ``program``: a ``(program, metadata)`` pair of :func:`trace_program`."""
    program, meta = program if program is not None else trace_program(model, views, precision)
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.export.save(program, tmp, extra_files={PT2_CONFIG_FILE: json.dumps(meta)})
    return path


def export_model(model: DepthModel, path: str | os.PathLike, views: int | None = None, precision: str = "fp32") -> Path:
    """:func:`export_onnx` for ``*.onnx``, :func:`export_program` for ``*.pt2``; UserError for other names."""
    suffix = Path(path).suffix.lower()
    if suffix == ".onnx":
        return export_onnx(model, path, views, precision)
    if suffix == ".pt2":
        return export_program(model, path, views, precision)
    raise UserError(f"{path}: the output must end in .onnx (ONNX) or .pt2 (torch.export program)")


def load_program(path: str | os.PathLike) -> tuple[Any, dict[str, str]]:
    """``(ExportedProgram, metadata)`` of a ``.pt2`` file written by :func:`export_program`.

    Call ``program.module()(images, K, world_T_cam)`` for the outputs. UserError for a file that is
    missing, not a program, or not written by this module.
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such exported program")
    extra = {PT2_CONFIG_FILE: ""}
    try:
        program = torch.export.load(path, extra_files=extra)
    except Exception as e:  # a corrupt or foreign archive: any error of the loader
        raise UserError(f"{path}: not a torch.export program ({type(e).__name__})") from None
    if not extra[PT2_CONFIG_FILE]:
        raise UserError(f"{path}: a torch.export program without the simplerecon model configuration")
    return program, json.loads(extra[PT2_CONFIG_FILE])
