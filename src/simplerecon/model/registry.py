"""The published SimpleRecon weights: what they are, where they come from, where the fetched files live.

This module only describes and finds files; it never touches the network (the download is
:func:`simplerecon.core.download.download`, driven by :func:`simplerecon.pipeline.weights.fetch_weights`).

* :data:`REGISTRY` -- the known checkpoints (architecture preset, training data, published scores,
  licence, URL; size and SHA-256 where published, else recorded at the first download).
* :func:`weights_dir` -- the cache: ``$SIMPLERECON_WEIGHTS_DIR``, else ``$XDG_CACHE_HOME/simplerecon/weights``
  (``~/.cache/simplerecon/weights``). A fetched ``NAME`` is ``<cache>/NAME.ckpt``; ``NAME.safetensors``
  (written by ``simplerecon weights convert``) is preferred when present.
* :func:`entry_url` -- the download URL; ``SIMPLERECON_WEIGHTS_URL_<NAME>`` (name upper-cased,
  ``-`` as ``_``) replaces it (a mirror, a local server, a ``file://`` copy).
* :func:`resolve_weights` -- the fetched file of a name; an unknown or not yet fetched name raises
  :class:`CheckpointError` saying how to fetch it and listing the known names.
* ``hashes.json`` in the cache records the SHA-256 and size of a first download, so later downloads
  of the same entry are verified; ``licences.json`` records the licences the user accepted.
"""

from __future__ import annotations

import datetime
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from simplerecon.core.download import drive_download_url
from simplerecon.core.errors import CheckpointError
from simplerecon.core.io import atomic_write_json
from simplerecon.core.paths import user_cache_dir

__all__ = [
    "REGISTRY",
    "WeightsEntry",
    "accept_licence",
    "cached_file",
    "entry_for_file",
    "entry_url",
    "expected_hash",
    "get_entry",
    "is_weights_name",
    "licence_accepted",
    "record_download",
    "recorded_download",
    "resolve_weights",
    "target_path",
    "weights_dir",
]

SIMPLERECON_LICENCE_URL = "https://github.com/nianticlabs/simplerecon/blob/main/LICENSE"
DOUBLETAKE_LICENCE_URL = "https://github.com/nianticlabs/doubletake/blob/main/LICENSE"
SCORE_KEYS = ("abs_diff", "sq_rel", "delta_105", "chamfer_cm", "fscore")


@dataclass(frozen=True)
class WeightsEntry:
    """One published checkpoint. ``scores``: ScanNetv2 test, keys :data:`SCORE_KEYS` (``delta_105`` in %,
    ``chamfer_cm`` in cm) as published in ``scores_source``; ``size`` bytes / ``sha256`` None when unknown."""

    name: str
    title: str
    url: str
    preset: str
    training_data: str
    licence: str
    licence_url: str
    non_commercial: bool
    source: str
    filename: str
    config: str = ""
    scores: dict[str, float] = field(default_factory=dict)
    scores_source: str = ""
    size: int | None = None
    sha256: str | None = None
    notes: str = ""

    @property
    def licence_id(self) -> str:
        """Key of the licence in ``licences.json`` (entries under one licence share an acceptance)."""
        return self.licence_url


_SR_TRAINING = "ScanNetv2 train split (official SimpleRecon training, 2022-12-31 bug-fix release)"
_SR_SCORES = "SimpleRecon README, ScanNetv2 test, online default keyframes"
_SR_LICENCE = "SimpleRecon licence: non-commercial use only"

REGISTRY: dict[str, WeightsEntry] = {
    e.name: e
    for e in (
        WeightsEntry(
            name="simplerecon-hero",
            title="SimpleRecon hero model (metadata MLP feature volume + ResNet matching); 'Ours' in the paper",
            url=drive_download_url("1hCuKZjEq-AghrYAmFxJs_4eeixIlP488"),
            preset="hero",
            training_data=_SR_TRAINING,
            licence=_SR_LICENCE,
            licence_url=SIMPLERECON_LICENCE_URL,
            non_commercial=True,
            source="https://github.com/nianticlabs/simplerecon#-models",
            filename="hero_model.ckpt",
            config="configs/models/hero_model.yaml (nianticlabs/simplerecon)",
            scores={"abs_diff": 0.0868, "sq_rel": 0.0127, "delta_105": 74.26, "chamfer_cm": 5.69, "fscore": 0.680},
            scores_source=_SR_SCORES,
        ),
        WeightsEntry(
            name="simplerecon-dot-product",
            title="SimpleRecon dot-product model (dot-product cost volume + ResNet matching)",
            url=drive_download_url("13lW-VPgsl2eAo95E87RKWoK8KUZelkUK"),
            preset="dot_product",
            training_data=_SR_TRAINING,
            licence=_SR_LICENCE,
            licence_url=SIMPLERECON_LICENCE_URL,
            non_commercial=True,
            source="https://github.com/nianticlabs/simplerecon#-models",
            filename="dot_product_model.ckpt",
            config="configs/models/dot_product_model.yaml (nianticlabs/simplerecon)",
            scores={"abs_diff": 0.0910, "sq_rel": 0.0134, "delta_105": 71.90, "chamfer_cm": 5.92, "fscore": 0.667},
            scores_source=_SR_SCORES,
        ),
        WeightsEntry(
            name="doubletake-simplerecon",
            title="SimpleRecon (hero architecture) retrained by the DoubleTake authors, the DoubleTake baseline",
            url="https://storage.googleapis.com/niantic-lon-static/research/doubletake/simplerecon_model.ckpt",
            preset="hero",
            training_data="ScanNetv2 train split (DoubleTake release, trained with Lightning 2)",
            licence="DoubleTake licence: non-commercial use only",
            licence_url=DOUBLETAKE_LICENCE_URL,
            non_commercial=True,
            source="https://github.com/nianticlabs/doubletake#-trained-models-and-precomputed-meshesscores",
            filename="simplerecon_model.ckpt",
            config="configs/models/simplerecon_model.yaml (nianticlabs/doubletake)",
            scores={"abs_diff": 0.0873, "sq_rel": 0.0128, "delta_105": 74.12, "chamfer_cm": 5.29, "fscore": 0.668},
            scores_source="DoubleTake README, ScanNetv2 test, online tuples (test_no_hint)",
            notes="pickles doubletake.options.Options; same module names and settings as the SimpleRecon release",
        ),
    )
}


def weights_dir() -> Path:
    """The weights cache: ``$SIMPLERECON_WEIGHTS_DIR`` or ``$XDG_CACHE_HOME/simplerecon/weights``."""
    override = os.environ.get("SIMPLERECON_WEIGHTS_DIR")
    return Path(override).expanduser() if override else user_cache_dir("weights")


def _env_key(name: str) -> str:
    return "SIMPLERECON_WEIGHTS_URL_" + re.sub(r"[^0-9A-Za-z]", "_", name).upper()


def is_weights_name(name: Any) -> bool:
    """Whether ``name`` is a registry name (a string naming no existing file is not enough)."""
    return isinstance(name, str) and name in REGISTRY


def get_entry(name: str) -> WeightsEntry:
    """The entry of ``name``; CheckpointError listing the known names when there is none."""
    try:
        return REGISTRY[name]
    except KeyError:
        raise CheckpointError(f"unknown weights name {name!r}; known: {', '.join(REGISTRY)}") from None


def entry_url(entry: WeightsEntry) -> str:
    """The entry's download URL, or the ``SIMPLERECON_WEIGHTS_URL_<NAME>`` environment override."""
    return os.environ.get(_env_key(entry.name)) or entry.url


def target_path(entry: WeightsEntry, folder: str | os.PathLike | None = None) -> Path:
    """Where a fetch stores ``entry``: ``<folder or cache>/<name>.ckpt``."""
    return Path(folder or weights_dir()) / f"{entry.name}.ckpt"


def cached_file(name: str) -> Path | None:
    """The fetched (or converted) file of registry name ``name`` in the cache, None when not there."""
    folder = weights_dir()
    for cand in (folder / f"{name}.safetensors", folder / f"{name}.ckpt"):
        if cand.is_file():
            return cand
    return None


def resolve_weights(name: str) -> Path:
    """The cached file of a registry name; CheckpointError (how to fetch it, the known names) otherwise."""
    entry = get_entry(name)
    path = cached_file(entry.name)
    if path is None:
        raise CheckpointError(
            f"weights {name!r} are not fetched yet: run `simplerecon weights fetch {name}` "
            f"(or download {entry_url(entry)} by other means and put it at {target_path(entry)}); "
            f"known: {', '.join(REGISTRY)}"
        )
    return path


# ----------------------------------------------------------------------------- small JSON records
def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def recorded_download(key: str) -> dict[str, Any] | None:
    """The ``{"sha256", "size", "url", "date"}`` recorded at the first download of ``key`` (a name or URL)."""
    rec = _read_json(weights_dir() / "hashes.json").get(key)
    return rec if isinstance(rec, dict) else None


def record_download(key: str, sha256: str, size: int, url: str) -> None:
    """Remember the hash and size of a first download of ``key`` (kept if already recorded)."""
    path = weights_dir() / "hashes.json"
    data = _read_json(path)
    if key not in data:
        data[key] = {"sha256": sha256, "size": size, "url": url, "date": _now()}
        atomic_write_json(path, data, sort_keys=True)


def expected_hash(entry: WeightsEntry) -> tuple[int | None, str | None]:
    """(size, sha256) a download of ``entry`` must have: published, else recorded, else (None, None)."""
    if entry.sha256:
        return entry.size, entry.sha256
    rec = recorded_download(entry.name) or {}
    return entry.size or rec.get("size"), rec.get("sha256")


def licence_accepted(entry: WeightsEntry) -> bool:
    """Whether the user accepted ``entry``'s licence before (or it needs no acceptance)."""
    return not entry.non_commercial or entry.licence_id in _read_json(weights_dir() / "licences.json")


def accept_licence(entry: WeightsEntry) -> None:
    """Record that the user accepted ``entry``'s licence."""
    path = weights_dir() / "licences.json"
    data = _read_json(path)
    data.setdefault(entry.licence_id, {"licence": entry.licence, "accepted": _now()})
    atomic_write_json(path, data, sort_keys=True)


def entry_for_file(path: str | os.PathLike, sha256: str | None = None) -> WeightsEntry | None:
    """The registry entry a file is: by its published or recorded SHA-256, else by its name in the cache
    (``<cache>/<name>.ckpt`` or ``.safetensors``); None when unknown (a file name alone elsewhere proves nothing)."""
    p = Path(path)
    for entry in REGISTRY.values():
        _, known = expected_hash(entry)
        if sha256 and known and sha256.lower() == known.lower():
            return entry
    try:
        in_cache = p.resolve().parent == weights_dir().resolve()
    except OSError:
        in_cache = False
    if in_cache and p.suffix in (".ckpt", ".safetensors"):
        return REGISTRY.get(p.stem)
    return None


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
