"""Which weights the pipeline runs (the shipped model, a checkpoint file, fetched published weights, or a
preset with random weights), and :func:`fetch_weights`, which downloads published weights into the cache."""

from __future__ import annotations

import logging
import os
import urllib.parse
from dataclasses import dataclass
from pathlib import Path

import torch

from simplerecon.core.download import download, drive_download_url, drive_file_id, sha256_file
from simplerecon.core.errors import CheckpointError, ScanError, UserError
from simplerecon.model import DepthModel, load_model, registry
from simplerecon.model.presets import PRESET_ALIASES, PRESETS
from simplerecon.model.runtimes import with_runtime  # noqa: F401  (re-exported here: the pipeline's model loading)

log = logging.getLogger(__name__)

__all__ = ["DEFAULT_WEIGHTS", "FetchResult", "default_weights_path", "fetch_weights", "load_pipeline_model"]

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
    official SimpleRecon checkpoint (``.ckpt``), the name of fetched published weights
    (``simplerecon weights list``; not fetched yet: the error says how), a preset name (random weights, for tests), or None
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
    if not path.exists() and registry.is_weights_name(str(weights)):
        try:
            path = registry.resolve_weights(str(weights))
        except CheckpointError as e:
            raise UserError(f"--weights {weights}: {e}") from None
    if not path.exists():
        if str(weights) in PRESETS or str(weights) in PRESET_ALIASES:
            log.warning("--weights %s is a preset name: the model has RANDOM weights (for testing only)", weights)
            return load_model(str(weights), device=device).eval()
        raise UserError(
            f"{path}: weights file not found (nor a published weights name: {', '.join(registry.REGISTRY)}; "
            "see `simplerecon weights list`)"
        )
    try:
        model = load_model(path, device=device)
    except (UserError, ScanError):
        raise
    except Exception as e:  # wrong architecture (CheckpointError), corrupt file, ...
        raise UserError(f"{path}: cannot load weights ({type(e).__name__}: {_short_message(e)})") from None
    return model.eval()


@dataclass
class FetchResult:
    """What :func:`fetch_weights` did: the stored file, its hash, and whether it was downloaded now."""

    path: Path
    sha256: str
    size: int
    downloaded: bool
    entry: registry.WeightsEntry | None


def fetch_weights(
    name_or_url: str,
    to: str | os.PathLike | None = None,
    *,
    accept_licence: bool = False,
    progress: bool = True,
    retries: int = 2,
) -> FetchResult:
    """Download published weights (a registry name) or any checkpoint URL into the cache (or ``to``).

    A registry entry under a non-commercial licence needs ``accept_licence=True`` once (the acceptance
    is remembered in the cache); without it a :class:`UserError` says so. The download resumes an
    interrupted one, is verified against the published or the first download's recorded size and
    SHA-256, and is renamed into place only when complete (:func:`simplerecon.core.download.download`).
    """
    entry = registry.REGISTRY.get(name_or_url)
    if entry is None:
        return _fetch_url(name_or_url, to, progress=progress, retries=retries)
    if not registry.licence_accepted(entry):
        if not accept_licence:
            raise UserError(
                f"{entry.name}: {entry.licence} ({entry.licence_url}); pass --accept-licence to accept it and download"
            )
        registry.accept_licence(entry)
    dest = registry.target_path(entry, to)
    size, sha = registry.expected_hash(entry)
    before = _stamp(dest)
    url = registry.entry_url(entry)
    path = download(url, dest, size=size, sha256=sha, progress=progress, retries=retries, on_retry=log.warning)
    digest = sha or sha256_file(path)
    registry.record_download(entry.name, digest, path.stat().st_size, url)
    return FetchResult(path, digest, path.stat().st_size, _stamp(path) != before, entry)


def _fetch_url(url: str, to: str | os.PathLike | None, *, progress: bool, retries: int) -> FetchResult:
    parts = urllib.parse.urlsplit(url)
    if parts.scheme not in ("http", "https", "file"):
        raise UserError(f"{url}: neither a published weights name ({', '.join(registry.REGISTRY)}) nor an http(s) URL")
    name = Path(urllib.parse.unquote(parts.path)).name or "weights.ckpt"
    file_id = drive_file_id(url)
    if file_id is not None:  # a Drive share link: its direct-download form, named by the file id
        url, name = drive_download_url(file_id), f"drive-{file_id}.ckpt"
    dest = Path(to or registry.weights_dir()) / name
    rec = registry.recorded_download(url) or {}
    before = _stamp(dest)
    path = download(
        url,
        dest,
        size=rec.get("size"),
        sha256=rec.get("sha256"),
        progress=progress,
        retries=retries,
        on_retry=log.warning,
    )
    digest = rec.get("sha256") or sha256_file(path)
    registry.record_download(url, digest, path.stat().st_size, url)
    return FetchResult(path, digest, path.stat().st_size, _stamp(path) != before, None)


def _stamp(path: Path) -> tuple[int, int] | None:
    """(inode, mtime) of a file, None when absent: a download replaces the file, so the stamp changes."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return st.st_ino, st.st_mtime_ns
