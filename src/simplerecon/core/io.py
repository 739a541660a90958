"""Atomic file writes: the one place that writes "temporary file in the same folder, then ``os.replace``".

A file written through this module appears under its final name only once it is complete: a
reader (another worker, a resumed run, a user) sees either the old content or the new one,
never a half-written file, and an interrupted or failing write leaves no temporary file behind.

* :func:`atomic_path` -- a context manager yielding a temporary path in the target's folder, for
  libraries that want a file name (``PIL.Image.save``, ``np.savez``, imageio, ...). The temporary
  name keeps the target's extension (or ``suffix``) for libraries that pick the format from it.
* :func:`atomic_write_bytes`, :func:`atomic_write_text`, :func:`atomic_write_json` -- one call
  for data already in memory.

The parent folder is created if needed. Files get the usual permissions, ``0o666`` minus the
process umask (e.g. ``0o644``), not the ``0o600`` of :func:`tempfile.mkstemp`. ``fsync=True``
flushes the data to disk before the rename (durability across power loss; off by default).
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_text", "atomic_write_json", "file_mode"]


def _umask() -> int:
    """The process umask, read without changing it where the OS allows (thread-safe on Linux)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """Mode of a newly created regular file: ``0o666`` minus the current umask."""
    return 0o666 & ~_umask()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None, *, fsync: bool = False) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it is moved onto ``path``.

    The temporary file (``.<name>.<random>.tmp<ext>`` in the same folder, created empty) may be
    overwritten or reopened freely by the body. When the body returns, the file gets the
    umask-derived mode (:func:`file_mode`), is optionally fsync'ed, and is ``os.replace``'d onto
    ``path``. When the body raises, the temporary file is removed and ``path`` is untouched.

    Args:
        path: final file name; its parent folder is created if missing.
        suffix: extension of the temporary name; default ``path``'s own extension (e.g. ``.npz``),
            so libraries that choose the format from the name (or append one) behave as for ``path``.
        fsync: flush the file's data to disk before the rename.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ext = path.suffix if suffix is None else suffix
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{ext}", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, file_mode())
        if fsync:
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes | Iterable[bytes], *, fsync: bool = False) -> Path:
    """Write ``data`` (bytes, or an iterable of byte chunks) to ``path`` atomically; returns ``Path(path)``."""
    path = Path(path)
    chunks = [data] if isinstance(data, (bytes, bytearray, memoryview)) else data
    with atomic_path(path, fsync=fsync) as tmp, open(tmp, "wb") as f:
        for c in chunks:
            f.write(c)
    return path


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8", *, fsync: bool = False) -> Path:
    """Write ``text`` to ``path`` atomically (``encoding``, no newline translation); returns ``Path(path)``."""
    return atomic_write_bytes(path, text.encode(encoding), fsync=fsync)


def atomic_write_json(
    path: str | os.PathLike, obj: Any, indent: int | None = 2, *, fsync: bool = False, **dumps_kwargs: Any
) -> Path:
    """Write ``obj`` as JSON (``json.dumps(obj, indent=indent, **dumps_kwargs)`` plus a final newline) atomically."""
    return atomic_write_text(path, json.dumps(obj, indent=indent, **dumps_kwargs) + "\n", fsync=fsync)
