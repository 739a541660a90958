"""Which weights the pipeline runs: the shipped model, a checkpoint file, or a preset (random weights)."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import torch

from simplerecon.core.errors import ScanError, UserError
from simplerecon.model import DepthModel, load_model
from simplerecon.model.presets import PRESET_ALIASES, PRESETS

log = logging.getLogger(__name__)

__all__ = ["DEFAULT_WEIGHTS", "default_weights_path", "load_pipeline_model"]

#: Shipped model: ``<package>/weights/default.safetensors`` (project format, see save_model).
DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "default.safetensors"


def default_weights_path() -> Path | None:
    """The shipped model file, or None when the package ships no weights.

    Looked up in ``<package>/weights/``: ``default.safetensors`` (project format, config in the
    metadata or in ``default.json`` beside it), else ``model.safetensors``.
    """
    folder = DEFAULT_WEIGHTS.parent
    for name in ("default.safetensors", "model.safetensors"):
        if (folder / name).is_file():
            return folder / name
    return None


def _short_message(e: BaseException, limit: int = 300) -> str:
    msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    return msg if len(msg) <= limit else msg[:limit] + " ..."


def load_pipeline_model(weights: str | os.PathLike | None = None, device: str = "cpu") -> DepthModel:
    """Load the depth model for the pipeline, in eval mode; every failure is one clear :class:`UserError`.

    ``weights`` is a project checkpoint (``.json`` + ``.safetensors`` or ``.safetensors``), an
    official SimpleRecon checkpoint (``.ckpt``), a preset name (random weights, for tests), or None
    for the shipped model (:data:`DEFAULT_WEIGHTS`). ``device`` "cpu" or "cuda[:N]".
    """
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"--device {device}: no CUDA GPU is visible to torch; use --device cpu")
    if weights is None:
        weights = default_weights_path()
        if weights is None:
            raise UserError(
                f"no shipped weights found (no default.safetensors in {DEFAULT_WEIGHTS.parent}); pass --weights PATH "
                "(a simplerecon checkpoint or an official SimpleRecon .ckpt)"
            )
    path = Path(weights)
    if not path.exists():
        if str(weights) in PRESETS or str(weights) in PRESET_ALIASES:
            log.warning("--weights %s is a preset name: the model has RANDOM weights (for testing only)", weights)
            return load_model(str(weights), device=device).eval()
        raise UserError(f"{path}: weights file not found")
    try:
        model = load_model(path, device=device)
    except (UserError, ScanError):
        raise
    except Exception as e:  # wrong architecture (CheckpointError), corrupt file, ...
        raise UserError(f"{path}: cannot load weights ({type(e).__name__}: {_short_message(e)})") from None
    return model.eval()
