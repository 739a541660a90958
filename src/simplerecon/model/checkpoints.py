"""Loading and saving SimpleRecon models.

:func:`load_model` accepts

* an official Lightning checkpoint (``hero_model.ckpt``, ``dot_product_model.ckpt`` of SimpleRecon,
  ``simplerecon_model.ckpt`` of DoubleTake), read with ``torch.load(weights_only=True)``: only tensors,
  plain containers and stand-ins for the official ``Options`` dataclass / Lightning ``AttributeDict``
  (allowed through ``torch.serialization.safe_globals``) are accepted, so the official ``options``
  module is not needed and no code from the file runs;
* a plain state dict or a dict holding ``"state_dict"`` (file or in-memory; preset inferred from
  the keys and shapes);
* the project's own format written by :func:`save_model`: a ``.safetensors`` file whose metadata
  holds the JSON :class:`ModelConfig` (a sidecar ``config.json`` is also read);
* the name of fetched published weights (:mod:`simplerecon.model.registry`, ``simplerecon weights list``);
* a preset name (``hero``, ``dot_product``, ``lite``) for a randomly initialised model.

DoubleTake's SimpleRecon checkpoint has the module names and settings of the SimpleRecon release
(its ``sr_depth_model.DepthModel`` builds the same submodules with the same options); it differs in
the pickled options class (``doubletake.options.Options``, Lightning 2 ``AttributeDict``), an extra
parameter-free ``color_aug`` module, and ``model_type: depth_model`` in its options. DoubleTake's own
mesh-hint models (``cv_hint_depth_model``) are another architecture and are refused by name.

A state dict of another architecture raises :class:`CheckpointError` listing missing and
unexpected keys. :func:`convert_checkpoint` writes any of these as the project format with the
source recorded in the metadata; :func:`describe_checkpoint` reports architecture and provenance.
"""

from __future__ import annotations

import copyreg
import datetime
import json
import os
import pickle
import re
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from simplerecon.core.download import sha256_file
from simplerecon.core.errors import CheckpointError
from simplerecon.core.io import atomic_path, atomic_write_text
from simplerecon.model.depth_model import DepthModel
from simplerecon.model.encoders import build_image_encoder
from simplerecon.model.precision import bf16_check_holds
from simplerecon.model.presets import PRESET_ALIASES, PRESETS, ModelConfig, get_preset
from simplerecon.model.registry import REGISTRY, entry_for_file, is_weights_name, resolve_weights

__all__ = [
    "CheckpointError",
    "OfficialOptions",
    "build_model",
    "convert_checkpoint",
    "describe_checkpoint",
    "load_model",
    "read_weights",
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
    ("doubletake.options", "Options"): OfficialOptions,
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


# Official classes a Lightning checkpoint pickles, mapped to the harmless stand-ins, for
# ``torch.load(weights_only=True)``: ``options.Options`` (SimpleRecon), ``doubletake.options.Options``
# (DoubleTake), ``argparse.Namespace`` and Lightning 1.x / 2.x ``AttributeDict`` (``hyper_parameters``).
_SAFE_GLOBALS: list[Any] = [(cls, f"{m}.{n}") for (m, n), cls in _STAND_INS.items()]
_SAFE_GLOBALS += [copyreg._reconstructor, object]  # protocol-0/1 objects of the allowed classes, as SafeUnpickler


def _torch_safe_load(path: Path) -> Any:
    """``torch.load(weights_only=True)`` with the official classes allowed as stand-ins."""
    with torch.serialization.safe_globals(_SAFE_GLOBALS):
        return torch.load(path, map_location="cpu", weights_only=True)


def _refused_global(exc: BaseException) -> str | None:
    """The global torch's weights-only unpickler refused (``Unsupported global: GLOBAL a.b``), if any."""
    m = re.search(r"GLOBAL ([\w.]+)", str(exc))
    return m.group(1) if m else None


def read_checkpoint(path: str | os.PathLike) -> Any:
    """Read a torch checkpoint file safely (tensors on CPU). Raises CheckpointError naming the file.

    ``torch.load(weights_only=True)`` does the work, with ``torch.serialization.safe_globals`` mapping
    the official ``Options`` / ``AttributeDict`` classes of a Lightning checkpoint to stand-ins, so
    nothing from the file is imported or executed. Any other global is refused.
    """
    path = Path(path)
    if not hasattr(torch.serialization, "safe_globals"):
        return _read_with_safe_unpickler(path)
    try:
        return _torch_safe_load(path)
    except pickle.UnpicklingError as exc:
        name = _refused_global(exc)
        if name is None and "SETITEM" in str(exc):
            # torch's weights-only unpickler fills only exact dict / OrderedDict / Counter objects, so a
            # dict subclass (Lightning's AttributeDict as hyper-parameters) needs the restricted unpickler.
            return _read_with_safe_unpickler(path)
        if name is None:
            raise CheckpointError(f"{path}: not a readable torch checkpoint ({_short(exc)})") from exc
        raise CheckpointError(
            f"{path}: refusing to load global '{name}' (only tensors, OrderedDict and the official "
            "options.Options are allowed in a checkpoint)"
        ) from None
    except (AttributeError, TypeError) as exc:
        # torch 2.5 has safe_globals but not its (class, "module.name") form that maps an official
        # class to a stand-in: the restricted unpickler is the only safe way to read such a file there.
        if "safe_globals" not in str(exc) and "__module__" not in str(exc) and "tuple" not in str(exc):
            raise CheckpointError(f"{path}: not a readable torch checkpoint ({_short(exc)})") from exc
        return _read_with_safe_unpickler(path)
    except Exception as exc:  # corrupt zip, truncated file, not a torch file
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({_short(exc)})") from exc


def _read_with_safe_unpickler(path: Path) -> Any:
    """The restricted unpickler, only where torch cannot do the job: torch without ``safe_globals`` or
    its ``(class, "module.name")`` form (which maps an official class to a stand-in), and dict subclasses
    (Lightning ``AttributeDict``), which torch's weights-only unpickler cannot fill.

    :class:`SafeUnpickler` allows the same globals as :data:`_SAFE_GLOBALS` plus tensor rebuilds.
    """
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


# Modules of the official Lightning models that hold nothing of the network: DoubleTake's
# ``sr_depth_model.DepthModel`` adds ``color_aug`` (a kornia ColorJiggle, parameter-free in the kornia
# DoubleTake pins); its keys, should another kornia give it state, are dropped.
_TRAINING_ONLY_PREFIXES = ("color_aug.",)


def _strip_prefix(sd: Mapping[str, Any]) -> dict[str, Any]:
    sd = dict(sd)
    if not any(k.startswith("encoder.") for k in sd):
        for prefix in ("model.", "depth_model.", "module.", "net."):
            if sd and all(k.startswith(prefix) for k in sd):
                sd = {k[len(prefix) :]: v for k, v in sd.items()}
                break
    return {k: v for k, v in sd.items() if not k.startswith(_TRAINING_ONLY_PREFIXES)}


def _options_dict(hparams: Any) -> dict[str, Any]:
    """The official ``Options`` fields from Lightning ``hyper_parameters`` (``{"opts": Options}``), or {}."""
    if hparams is None:
        return {}
    opts = hparams.get("opts", hparams) if isinstance(hparams, Mapping) else hparams
    d = getattr(opts, "__dict__", opts if isinstance(opts, Mapping) else {})
    return dict(d) if isinstance(d, Mapping) else {}


def _check_official_options(opts: Mapping[str, Any], source: str) -> None:
    """Refuse DoubleTake's mesh-hint models: another architecture (their cost volume takes mesh hints)."""
    model_type = opts.get("model_type", "depth_model")
    volume = opts.get("feature_volume_type", "mlp_feature_volume")
    if model_type != "depth_model" or volume not in ("mlp_feature_volume", "simple_cost_volume"):
        raise CheckpointError(
            f"{source}: {opts.get('name', 'this model')!r} is a {model_type} with a {volume} (a DoubleTake "
            "mesh-hint model), not the SimpleRecon architecture; of the DoubleTake release only "
            "simplerecon_model.ckpt loads"
        )


# ----------------------------------------------------------------------------- public API
def _load_safetensors(path: Path) -> tuple[dict[str, torch.Tensor], ModelConfig | None, dict[str, str]]:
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
    return sd, cfg, dict(meta)


def _source_path(source: str | os.PathLike) -> Path | None:
    """The file ``source`` names (a registry name resolves to its fetched file); None for a preset name."""
    p = Path(source)
    if p.exists():
        if p.is_dir():
            cand = p / "model.safetensors"
            if not cand.is_file():
                raise CheckpointError(f"{p}: folder has no model.safetensors")
            return cand
        return p
    if isinstance(source, str) and is_weights_name(source):
        return resolve_weights(source)
    if isinstance(source, str) and PRESET_ALIASES.get(source, source) in PRESETS:
        return None
    raise CheckpointError(
        f"{p}: no such checkpoint file, preset ({', '.join(sorted(PRESETS))}) or published weights name "
        f"({', '.join(REGISTRY)}; fetch one with `simplerecon weights fetch NAME`)"
    )


def read_weights(source: Any) -> tuple[dict[str, torch.Tensor], ModelConfig | None, dict[str, Any]]:
    """The state dict of ``source`` (file, registry name, state dict, ``{"state_dict": ...}``), the config the
    file stores (None: infer it) and facts about it (``file``, ``format``, official ``options``, ``metadata``)."""
    info: dict[str, Any] = {"file": None, "format": "state dict", "options": {}, "metadata": {}}
    cfg = None
    name = "state dict"
    obj = source
    if isinstance(source, (str, os.PathLike)):
        p = _source_path(source)
        if p is None:
            raise CheckpointError(f"{source}: a preset name holds no weights")
        name = info["file"] = str(p)
        if p.suffix == ".safetensors":
            obj, cfg, info["metadata"] = _load_safetensors(p)
            info["format"] = info["metadata"].get("format", "safetensors")
        else:
            obj = read_checkpoint(p)
            info["format"] = "torch checkpoint"
    if isinstance(obj, Mapping) and "state_dict" in obj and isinstance(obj["state_dict"], Mapping):
        info["options"] = _options_dict(obj.get("hyper_parameters"))
        info["format"] += " (Lightning)" if info["options"] else ""
        sd = obj["state_dict"]
    elif isinstance(obj, Mapping):
        sd = obj
    else:
        raise CheckpointError(f"{name}: expected a state dict or a dict with 'state_dict', got {type(obj).__name__}")
    bad = [k for k, v in sd.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(f"{name}: state dict entries that are not tensors: {bad[:5]}")
    if info["options"]:
        _check_official_options(info["options"], name)
    return _strip_prefix(sd), cfg, info


def _model_config(sd: Mapping[str, torch.Tensor], cfg: ModelConfig | None, info: Mapping[str, Any]) -> ModelConfig:
    if cfg is not None:
        return cfg
    name = info.get("file") or "state dict"
    cfg = infer_config(sd, name)
    return _config_from_options(info["options"], cfg) if info.get("options") else cfg


def load_model(
    source: Any,
    device: str | torch.device = "cpu",
    *,
    config: ModelConfig | None = None,
    image_size: tuple[int, int] | None = None,
) -> DepthModel:
    """Build a :class:`DepthModel` (eval mode, on ``device``) from a checkpoint, state dict or preset.

    ``source``: path (``.ckpt``/``.pt``/``.pth`` torch file, ``.safetensors`` own format, or a folder
    holding ``model.safetensors``), the name of fetched published weights (``simplerecon-hero``, see
    ``simplerecon weights list``), an in-memory state dict / ``{"state_dict": ...}`` dict, a
    :class:`DepthModel`, or a preset name (random weights). ``config`` overrides the inferred
    architecture; ``image_size`` = (width, height) runs the model at another input size (buffers regenerated).
    """
    if isinstance(source, DepthModel):
        if image_size is not None:
            source.set_image_size(*image_size)
        return source.to(device).eval()
    if isinstance(source, (str, os.PathLike)) and _source_path(source) is None:
        cfg = config or get_preset(PRESET_ALIASES.get(str(source), str(source)))
        if image_size is not None:
            cfg = cfg.replace(image_width=int(image_size[0]), image_height=int(image_size[1]))
        return build_model(cfg, device)
    sd, file_cfg, info = read_weights(source)
    cfg = _model_config(sd, config or file_cfg, info)
    if image_size is not None:
        cfg = cfg.replace(image_width=int(image_size[0]), image_height=int(image_size[1]))
    model = _build_checked(sd, cfg, info["file"] or "state dict")
    model.bf16_validated = bf16_check_holds(info["metadata"])
    return model.to(device).eval()


def _build_checked(sd: Mapping[str, torch.Tensor], cfg: ModelConfig, name: str) -> DepthModel:
    """A :class:`DepthModel` of ``cfg`` holding ``sd``; CheckpointError listing the keys that do not fit."""
    with torch.device("meta"):
        probe = DepthModel(cfg)
    expected = {k: tuple(v.shape) for k, v in probe.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in sd.items()}
    if set(expected) != set(got) or any(expected[k] != got[k] for k in expected if not k.endswith("pix_coords_13N")):
        _raise_mismatch(name, cfg.name, expected, got)
    model = DepthModel(cfg)
    model.load_state_dict(sd, strict=True)
    return model.eval()


def save_model(model: DepthModel, path: str | os.PathLike, metadata: Mapping[str, str] | None = None) -> Path:
    """Write ``model`` in the project format: safetensors weights with the JSON config in the metadata.

    ``path`` ending in ``.safetensors`` is written as is; otherwise it is a folder receiving
    ``model.safetensors`` and ``config.json``. Written atomically (temp file + os.replace).
    ``metadata``: more string entries for the file's metadata (e.g. ``source_*`` of a conversion).
    """
    path = Path(path)
    folder_mode = path.suffix != ".safetensors"
    target = path / "model.safetensors" if folder_mode else path
    target.parent.mkdir(parents=True, exist_ok=True)
    sd = {k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()}
    meta = {str(k): str(v) for k, v in (metadata or {}).items()}
    meta.update({"format": FORMAT_TAG, "config": model.config.to_json()})
    with atomic_path(target) as tmp:
        save_file(sd, str(tmp), metadata=meta)
    if folder_mode:
        atomic_write_text(path / "config.json", json.dumps(model.config.to_dict(), indent=2, sort_keys=True))
    return target


# ----------------------------------------------------------------------------- convert / describe
def convert_checkpoint(src: str | os.PathLike, out: str | os.PathLike) -> Path:
    """Convert a checkpoint :func:`load_model` reads (e.g. an official pickle ``.ckpt``) to the project's
    safetensors format, once, so it never needs unpickling again. The metadata records the source:
    ``source_file``, ``source_sha256``, ``source_registry_name`` (when it is a published checkpoint),
    ``source_official_name`` (the ``name`` of the official options), ``converted_at``. Atomic."""
    src_path = _source_path(src)
    if src_path is None:
        raise CheckpointError(f"{src}: a preset name holds no weights to convert")
    sd, file_cfg, info = read_weights(src_path)
    model = _build_checked(sd, _model_config(sd, file_cfg, info), str(src_path))
    digest = sha256_file(src_path)
    entry = entry_for_file(src_path, digest) or (REGISTRY.get(str(src)) if is_weights_name(src) else None)
    meta = {k[len("source_") :]: v for k, v in info["metadata"].items() if k.startswith("source_")}
    meta.update(file=meta.get("file", src_path.name), sha256=meta.get("sha256", digest))
    if entry is not None:
        meta.setdefault("registry_name", entry.name)
        meta.setdefault("url", entry.url)
    if info["options"].get("name"):
        meta.setdefault("official_name", str(info["options"]["name"]))
    meta["converted_at"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    out = Path(out)
    if out.resolve() == src_path.resolve():
        raise CheckpointError(f"{out}: the output would overwrite the checkpoint being converted")
    return save_model(model, out, {f"source_{k}": v for k, v in meta.items()})


def describe_checkpoint(source: str | os.PathLike) -> dict[str, Any]:
    """Architecture, parameter count, image size and source metadata of a checkpoint file or registry name."""
    sd, file_cfg, info = read_weights(source)
    cfg = _model_config(sd, file_cfg, info)
    with torch.device("meta"):
        probe = DepthModel(cfg)
    n_params = sum(p.numel() for p in probe.parameters())
    path = Path(info["file"])
    d: dict[str, Any] = {
        "file": str(path),
        "file_size": path.stat().st_size,
        "format": info["format"],
        "architecture": cfg.name,
        "image_encoder": cfg.image_encoder,
        "volume": cfg.volume,
        "image_size": f"{cfg.image_width}x{cfg.image_height}",
        "depth_range_m": f"{cfg.min_depth:g}-{cfg.max_depth:g}",
        "num_views": cfg.num_views,
        "num_planes": cfg.num_planes,
        "parameters": n_params,
        "tensors": len(sd),
    }
    if info["options"].get("name"):
        d["official_name"] = str(info["options"]["name"])
    d.update({k: v for k, v in sorted(info["metadata"].items()) if k.startswith("source_")})
    entry = entry_for_file(path) if "source_registry_name" not in d else None
    if entry is not None:
        d["registry_name"] = entry.name
    return d
