"""The SimpleRecon depth network (official architecture, exact with the official weights).

* :class:`DepthModel` – low-level forward ``model(images_bv3hw, K_bv44, world_T_cam_bv44)`` and
  ``model.predict(...)`` / ``model.predict_batch(...)``.
* :class:`ModelConfig`, presets ``hero``, ``dot_product``, ``lite`` (:func:`get_preset`).
* :func:`build_model`, :func:`load_model`, :func:`save_model`.
"""

from simplerecon.model.checkpoints import CheckpointError, build_model, load_model, save_model
from simplerecon.model.depth_model import (
    DepthModel,
    DepthPrediction,
    MatchingFeatureCache,
    order_sources,
    prepare_image,
)
from simplerecon.model.presets import PRESETS, ModelConfig, get_preset

__all__ = [
    "DepthModel",
    "DepthPrediction",
    "MatchingFeatureCache",
    "ModelConfig",
    "PRESETS",
    "CheckpointError",
    "build_model",
    "get_preset",
    "load_model",
    "save_model",
    "order_sources",
    "prepare_image",
]
