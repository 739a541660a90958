"""Loading and saving SimpleRecon models.

:func:`load_model` accepts

* an official Lightning checkpoint (``hero_model.ckpt``, ``dot_product_model.ckpt``), read with a
  restricted unpickler: only tensor-rebuild functions, ``collections.OrderedDict`` and stand-ins
  for the official ``options.Options`` / Lightning ``AttributeDict`` are allowed, so the official
  ``options`` module is not needed and no arbitrary code runs;
* a plain state dict or a dict holding ``"state_dict"`` (file or in-memory; preset inferred from
  the keys and shapes);
* the project's own format written by :func:`save_model`: a ``.safetensors`` file whose metadata
  holds the JSON :class:`ModelConfig` (a sidecar ``config.json`` is also read);
* a preset name (``hero``, ``dot_product``, ``lite``) for a randomly initialised model.

A state dict of another architecture raises :class:`CheckpointError` listing missing and
unexpected keys.
"""

from __future__ import annotations

import copyreg
import json
import os
import pickle
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from simplerecon.core.errors import CheckpointError
from simplerecon.core.io import atomic_path, atomic_write_text
from simplerecon.model.depth_model import DepthModel
from simplerecon.model.encoders import build_image_encoder
from simplerecon.model.presets import PRESET_ALIASES, PRESETS, ModelConfig, get_preset

__all__ = [
    "CheckpointError",
    "OfficialOptions",
    "build_model",
    "load_model",
    "save_model",
    "infer_config",
    "read_checkpoint",
]

FORMAT_TAG = "simplerecon-model-v1"


def build_model(config: str | ModelConfig = "hero", device: str | torch.device = "cpu", **overrides: Any) -> DepthModel:
    """A randomly initialised :class:`DepthModel` (eval mode) from a preset name or a :class:`ModelConfig`."""
    cfg = (
        get_preset(config, **overrides)
        if isinstance(config, str)
        else (config.replace(**overrides) if overrides else config)
    )
    return DepthModel(cfg).to(device).eval()


# ----------------------------------------------------------------------------- safe unpickling
class OfficialOptions:
    """Harmless stand-in for the official ``options.Options`` dataclass: just holds its attributes."""

    def __init__(self, **kw: Any):
        self.__dict__.update(kw)

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2:  # (dict, slots)
            state = {**(state[0] or {}), **(state[1] or {})}
        if isinstance(state, dict):
            self.__dict__.update(state)

    def __repr__(self) -> str:
        return f"OfficialOptions({self.__dict__!r})"


class _AttributeDictStandIn(dict):
    """Stand-in for Lightning's ``AttributeDict`` (a plain dict)."""


_TORCH_REBUILD = {
    "_rebuild_tensor",
    "_rebuild_tensor_v2",
    "_rebuild_tensor_v3",
    "_rebuild_parameter",
    "_rebuild_parameter_with_state",
    "_rebuild_device_tensor_from_numpy",
}
_STAND_INS = {
    ("options", "Options"): OfficialOptions,
    ("argparse", "Namespace"): OfficialOptions,
    ("pytorch_lightning.utilities.parsing", "AttributeDict"): _AttributeDictStandIn,
    ("lightning_fabric.utilities.data", "AttributeDict"): _AttributeDictStandIn,
    ("lightning.fabric.utilities.data", "AttributeDict"): _AttributeDictStandIn,
}


class SafeUnpickler(pickle.Unpickler):
    """Unpickler that resolves only tensor rebuilds, OrderedDict, dtypes and the stand-ins above."""

    def find_class(self, module: str, name: str) -> Any:
        """The allowed global ``module.name``; UnpicklingError for anything else."""
        if module == "torch._utils" and name in _TORCH_REBUILD:
            return getattr(torch._utils, name)
        if module == "collections" and name == "OrderedDict":
            return OrderedDict
        if module == "torch" and isinstance(getattr(torch, name, None), torch.dtype):
            return getattr(torch, name)
        if module == "torch" and name in ("Size", "device"):
            return getattr(torch, name)
        if (module, name) in _STAND_INS:
            return _STAND_INS[(module, name)]
        if module == "builtins" and name in ("set", "frozenset", "object"):
            return {"set": set, "frozenset": frozenset, "object": object}[name]
        if module == "copyreg" and name == "_reconstructor":
            return copyreg._reconstructor
        raise pickle.UnpicklingError(
            f"refusing to load global '{module}.{name}' (only tensors, OrderedDict and the official "
            "options.Options are allowed in a checkpoint)"
        )


class _SafePickleModule:
    """Module-like object for ``torch.load(pickle_module=...)``."""

    Unpickler = SafeUnpickler
    UnpicklingError = pickle.UnpicklingError

    @staticmethod
    def load(f, **kw):
        return SafeUnpickler(f, **kw).load()


def read_checkpoint(path: str | os.PathLike) -> Any:
    """Read a torch checkpoint file safely (tensors on CPU). Raises CheckpointError naming the file."""
    path = Path(path)
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        pass  # needs the options.Options stand-in
    except (RuntimeError, EOFError, OSError, ValueError) as exc:
        if "weights_only" not in str(exc) and "Unsupported global" not in str(exc):
            raise CheckpointError(f"{path}: not a readable torch checkpoint ({_short(exc)})") from exc
    except Exception as exc:  # pragma: no cover - unexpected torch errors
        if "Unsupported global" not in str(exc) and "weights_only" not in str(exc):
            raise CheckpointError(f"{path}: not a readable torch checkpoint ({_short(exc)})") from exc
    try:
        return torch.load(path, map_location="cpu", weights_only=False, pickle_module=_SafePickleModule)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(f"{path}: {exc}") from exc
    except Exception as exc:
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({_short(exc)})") from exc


def _short(exc: BaseException) -> str:
    s = str(exc).strip().splitlines()
    return s[0][:300] if s else type(exc).__name__


# ----------------------------------------------------------------------------- config inference
_ENCODER_CANDIDATES = ("tf_efficientnetv2_s", "efficientnet_lite0")
_ENCODER_KEYS: dict[str, dict[str, tuple]] = {}


def _encoder_signature(name: str) -> dict[str, tuple]:
    if name not in _ENCODER_KEYS:
        with torch.device("meta"):
            enc = build_image_encoder(name)
        _ENCODER_KEYS[name] = {f"encoder.{k}": tuple(v.shape) for k, v in enc.state_dict().items()}
    return _ENCODER_KEYS[name]


def _size_from_pixels(n_s1: int, default: tuple[int, int]) -> tuple[int, int] | None:
    """Image (w, h) from the number of matching-grid pixels, assuming the default or a 4:3 aspect."""
    dw, dh = default
    if (dw // 4) * (dh // 4) == n_s1:
        return default
    for aspect in (4 / 3, 16 / 9, 3 / 2, 1.0):
        h4 = round((n_s1 / aspect) ** 0.5)
        for hh in (h4 - 1, h4, h4 + 1):
            if hh > 0 and n_s1 % hh == 0:
                ww = n_s1 // hh
                if (ww * 4) % 32 == 0 and (hh * 4) % 32 == 0 and abs(ww / hh - aspect) < 1e-6:
                    return ww * 4, hh * 4
    return None


def infer_config(state_dict: Mapping[str, torch.Tensor], source: str = "state dict") -> ModelConfig:
    """Guess the :class:`ModelConfig` of a SimpleRecon state dict from its keys and shapes."""
    sd = state_dict
    if "cost_volume.linear_ramp_1d11" not in sd or "matching_model.net.8.weight" not in sd:
        ref = DepthModel.__name__
        hero_keys = _reference_keys("hero")
        _raise_mismatch(source, "hero", hero_keys, {k: tuple(v.shape) for k, v in sd.items()}, ref)
    enc_keys = {k: tuple(v.shape) for k, v in sd.items() if k.startswith("encoder.")}
    encoder = None
    for name in _ENCODER_CANDIDATES:
        if _encoder_signature(name) == enc_keys:
            encoder = name
            break
    if encoder is None:
        best = min(_ENCODER_CANDIDATES, key=lambda n: len(set(_encoder_signature(n)) ^ set(enc_keys)))
        _raise_mismatch(source, f"image encoder {best}", _encoder_signature(best), enc_keys, "")
    base = get_preset("hero" if encoder == "tf_efficientnetv2_s" else "lite")
    mlp = "cost_volume.mlp.net.0.weight" in sd
    num_planes = int(sd["cost_volume.linear_ramp_1d11"].shape[1])
    matching_dim = int(sd["matching_model.net.8.weight"].shape[0])
    kw: dict[str, Any] = dict(
        image_encoder=encoder,
        volume="mlp" if mlp else "dot_product",
        num_planes=num_planes,
        matching_dim=matching_dim,
        cv_channels=tuple(int(sd[f"cost_volume_net.convs.ds_conv_{i}.conv1.weight"].shape[0]) for i in range(4)),
        dec_channels=tuple(int(sd[f"depth_decoder.convs.output_{i}.1.weight"].shape[1]) for i in range(4)),
    )
    if mlp:
        width = int(sd["cost_volume.mlp.net.0.weight"].shape[1])
        C = matching_dim
        M, rem = divmod(width - C - 4, C + 10)
        if rem or M < 1:
            raise CheckpointError(f"{source}: cost_volume.mlp input width {width} fits no number of source views")
        kw["num_views"] = M + 1
        hidden, i = [], 0
        while f"cost_volume.mlp.net.{2 * i}.weight" in sd:
            hidden.append(int(sd[f"cost_volume.mlp.net.{2 * i}.weight"].shape[0]))
            i += 1
        kw["mlp_hidden"] = tuple(hidden[:-1])
    name = ("hero" if mlp else "dot_product") if encoder == "tf_efficientnetv2_s" else "lite"
    kw["name"] = name
    pix = sd.get("cost_volume.backprojector.pix_coords_13N")
    size = (base.image_width, base.image_height)
    if pix is not None:
        guessed = _size_from_pixels(int(pix.shape[-1]), size)
        if guessed is not None:
            size = guessed
    kw["image_width"], kw["image_height"] = size
    return base.replace(**kw)


def _config_from_options(opts: Any, sd_config: ModelConfig) -> ModelConfig:
    """Refine an inferred config with the official pickled options (image size, depth range)."""
    d = getattr(opts, "__dict__", opts if isinstance(opts, dict) else {})
    kw: dict[str, Any] = {}
    for ours, theirs in (
        ("image_width", "image_width"),
        ("image_height", "image_height"),
        ("min_depth", "min_matching_depth"),
        ("max_depth", "max_matching_depth"),
    ):
        if isinstance(d.get(theirs), (int, float)):
            kw[ours] = type(getattr(sd_config, ours))(d[theirs])
    return sd_config.replace(**kw) if kw else sd_config


_REF_KEYS: dict[str, dict[str, tuple]] = {}


def _reference_keys(preset: str) -> dict[str, tuple]:
    if preset not in _REF_KEYS:
        with torch.device("meta"):
            m = DepthModel(get_preset(preset))
        _REF_KEYS[preset] = {k: tuple(v.shape) for k, v in m.state_dict().items()}
    return _REF_KEYS[preset]


def _raise_mismatch(
    source: str, what: str, expected: Mapping[str, tuple], got: Mapping[str, tuple], _: str = ""
) -> None:
    missing = [k for k in expected if k not in got]
    unexpected = [k for k in got if k not in expected]
    shapes = [
        f"{k} {got[k]} != {expected[k]}"
        for k in expected
        if k in got and tuple(got[k]) != tuple(expected[k]) and not k.endswith("pix_coords_13N")
    ]
    parts = [f"{source}: not a SimpleRecon {what} state dict:"]

    def fmt(lst, n=8):
        return ", ".join(lst[:n]) + (f", ... ({len(lst) - n} more)" if len(lst) > n else "")

    if missing:
        parts.append(f"{len(missing)} missing keys ({fmt(missing)})")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected keys ({fmt(unexpected)})")
    if shapes:
        parts.append(f"{len(shapes)} shape mismatches ({fmt(shapes, 4)})")
    raise CheckpointError(" ".join(parts) if len(parts) > 1 else parts[0] + " unknown mismatch")


def _strip_prefix(sd: Mapping[str, Any]) -> dict[str, Any]:
    sd = dict(sd)
    if not any(k.startswith("encoder.") for k in sd):
        for prefix in ("model.", "depth_model.", "module.", "net."):
            if sd and all(k.startswith(prefix) for k in sd):
                return {k[len(prefix) :]: v for k, v in sd.items()}
    return sd


# ----------------------------------------------------------------------------- public API
def _load_safetensors(path: Path) -> tuple[dict[str, torch.Tensor], ModelConfig | None]:
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            meta = f.metadata() or {}
            sd = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as exc:
        raise CheckpointError(f"{path}: not a readable safetensors file ({_short(exc)})") from exc
    cfg_json = meta.get("config")
    side = path.with_name("config.json")
    if cfg_json is None and side.is_file():
        cfg_json = side.read_text()
    cfg = None
    if cfg_json is not None:
        try:
            cfg = ModelConfig.from_dict(json.loads(cfg_json))
        except (ValueError, TypeError) as exc:
            raise CheckpointError(f"{path}: bad model config in metadata: {exc}") from exc
    return sd, cfg


def load_model(
    source: Any,
    device: str | torch.device = "cpu",
    *,
    config: ModelConfig | None = None,
    image_size: tuple[int, int] | None = None,
) -> DepthModel:
    """Build a :class:`DepthModel` (eval mode, on ``device``) from a checkpoint, state dict or preset.

    ``source``: path (``.ckpt``/``.pt``/``.pth`` torch file, ``.safetensors`` own format, or a folder
    holding ``model.safetensors``), an in-memory state dict / ``{"state_dict": ...}`` dict, a
    :class:`DepthModel`, or a preset name. ``config`` overrides the inferred architecture;
    ``image_size`` = (width, height) runs the model at another input size (buffers regenerated).
    """
    name = "state dict"
    hparams = None
    cfg = config
    if isinstance(source, DepthModel):
        model = source
        if image_size is not None:
            model.set_image_size(*image_size)
        return model.to(device).eval()
    if isinstance(source, (str, os.PathLike)):
        p = Path(source)
        if not p.exists():
            key = PRESET_ALIASES.get(str(source), str(source))
            if isinstance(source, str) and key in PRESETS:
                cfg = cfg or get_preset(key)
                if image_size is not None:
                    cfg = cfg.replace(image_width=int(image_size[0]), image_height=int(image_size[1]))
                return build_model(cfg, device)
            raise CheckpointError(f"{p}: no such checkpoint file (or preset; presets are {sorted(PRESETS)})")
        if p.is_dir():
            cand = p / "model.safetensors"
            if not cand.is_file():
                raise CheckpointError(f"{p}: folder has no model.safetensors")
            p = cand
        name = str(p)
        if p.suffix == ".safetensors":
            sd, file_cfg = _load_safetensors(p)
            cfg = cfg or file_cfg
            obj: Any = sd
        else:
            obj = read_checkpoint(p)
    else:
        obj = source
    if isinstance(obj, Mapping) and "state_dict" in obj and isinstance(obj["state_dict"], Mapping):
        hparams = obj.get("hyper_parameters")
        sd = obj["state_dict"]
    elif isinstance(obj, Mapping):
        sd = obj
    else:
        raise CheckpointError(f"{name}: expected a state dict or a dict with 'state_dict', got {type(obj).__name__}")
    bad = [k for k, v in sd.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(f"{name}: state dict entries that are not tensors: {bad[:5]}")
    sd = _strip_prefix(sd)
    if cfg is None:
        cfg = infer_config(sd, name)
        if hparams is not None:
            opts = hparams.get("opts", hparams) if isinstance(hparams, Mapping) else hparams
            cfg = _config_from_options(opts, cfg)
    if image_size is not None:
        cfg = cfg.replace(image_width=int(image_size[0]), image_height=int(image_size[1]))
    with torch.device("meta"):
        probe = DepthModel(cfg)
    expected = {k: tuple(v.shape) for k, v in probe.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in sd.items()}
    if set(expected) != set(got) or any(expected[k] != got[k] for k in expected if not k.endswith("pix_coords_13N")):
        _raise_mismatch(name, cfg.name, expected, got)
    model = DepthModel(cfg)
    model.load_state_dict(sd, strict=True)
    return model.to(device).eval()


def save_model(model: DepthModel, path: str | os.PathLike) -> Path:
    """Write ``model`` in the project format: safetensors weights with the JSON config in the metadata.

    ``path`` ending in ``.safetensors`` is written as is; otherwise it is a folder receiving
    ``model.safetensors`` and ``config.json``. Written atomically (temp file + os.replace).
    """
    path = Path(path)
    folder_mode = path.suffix != ".safetensors"
    target = path / "model.safetensors" if folder_mode else path
    target.parent.mkdir(parents=True, exist_ok=True)
    sd = {k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()}
    meta = {"format": FORMAT_TAG, "config": model.config.to_json()}
    with atomic_path(target) as tmp:
        save_file(sd, str(tmp), metadata=meta)
    if folder_mode:
        atomic_write_text(path / "config.json", json.dumps(model.config.to_dict(), indent=2, sort_keys=True))
    return target
