"""Atomic file writes: the one place that writes "temporary file in the same folder, then ``os.replace``".

A file written through this module appears under its final name only once it is complete: a
reader (another worker, a resumed run, a user) sees either the old content or the new one,
never a half-written file, and an interrupted or failing write leaves no temporary file behind.

* :func:`atomic_path` -- a context manager yielding a temporary path in the target's folder, for
  libraries that want a file name (``PIL.Image.save``, ``np.savez``, imageio, ...). The temporary
  name keeps the target's extension (or ``suffix``) for libraries that pick the format from it.
* :func:`atomic_write_bytes`, :func:`atomic_write_text`, :func:`atomic_write_json` -- one call
  for data already in memory.
* :func:`remove_stale_temp_files` -- remove the temporary files that writers killed mid-write
  (SIGKILL, power loss: no ``except`` runs) left in a folder.

The parent folder is created if needed. Files get the usual permissions, ``0o666`` minus the
process umask (e.g. ``0o644``), not the ``0o600`` of :func:`tempfile.mkstemp`. ``fsync=True``
flushes the data to disk before the rename (durability across power loss; off by default).

Temporary names are ``.<name>.tmp-<writer>-<pid>-<random><ext>``: ``writer`` is 8 hex digits
identifying the host and PID namespace of the writing process, ``pid`` its process id. That is
what makes a leftover safe to remove: a file of this host whose process is gone (or whose PID now
belongs to a process started after the file was last written) can have no live writer. The
first atomic write into a folder in a process removes such leftovers there; a live concurrent
writer's temporary file is never touched.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import io
import json
import logging
import os
import re
import socket
import stat
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

__all__ = [
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "file_mode",
    "temp_path_for",
    "is_stale_temp_file",
    "remove_stale_temp_files",
    "EmbeddedImage",
]

log = logging.getLogger(__name__)

#: ``.<name>.tmp-<writer tag>-<pid>-<anything>``: the temporary names this module gives.
TEMP_NAME_RE = re.compile(r"\.(?P<name>.+)\.tmp-(?P<writer>[0-9a-f]{8})-(?P<pid>\d+)-.+")
#: Names of earlier versions without a writer tag (``.<name>.<random>.tmp<ext>`` of ``atomic_path``,
#: ``.<name>.<pid>.tmp`` of the training checkpoint writer): removed only when older than a given time.
LEGACY_TEMP_NAME_RE = re.compile(r"\.(?P<name>.+)\.(?:[a-z0-9_]{8}|\d+)\.tmp(?:\..*)?")
# A PID's process that started this long after the temporary file was last written is not its writer
# (the PID was reused). The margin covers wall-clock steps and the 1 s granularity of the boot time.
_REUSED_PID_MARGIN_S = 60.0

_swept: set[tuple[int, str]] = set()  # (pid, folder) already swept by this process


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


@functools.lru_cache(maxsize=1)
def _writer_tag() -> str:
    """8 hex digits naming this host and PID namespace: PIDs are comparable only between equal tags."""
    try:
        pid_ns = os.readlink("/proc/self/ns/pid")  # containers on one host: other namespaces, other PIDs
    except OSError:
        pid_ns = ""
    return hashlib.sha1(f"{socket.gethostname()}|{pid_ns}".encode()).hexdigest()[:8]


def _temp_prefix(path: Path) -> str:
    return f".{path.name}.tmp-{_writer_tag()}-{os.getpid()}-"


def temp_path_for(path: str | os.PathLike, suffix: str | None = None) -> Path:
    """A fresh temporary name next to ``path`` in this module's pattern (the file is not created).

    For writers that must hand a name to code that creates the file itself; :func:`atomic_path`
    is the usual way. ``suffix``: as in :func:`atomic_path`.
    """
    path = Path(path)
    ext = path.suffix if suffix is None else suffix
    return path.with_name(f"{_temp_prefix(path)}{os.urandom(4).hex()}{ext}")


def _boot_time() -> float | None:
    try:
        with open("/proc/stat", encoding="ascii") as f:
            for line in f:
                if line.startswith("btime "):
                    return float(line.split()[1])
    except (OSError, ValueError):
        pass
    return None


def _process_start_time(pid: int) -> float | None:
    """Wall-clock start time of process ``pid`` (Linux ``/proc``), or None where unknown."""
    boot = _boot_time()
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        ticks = int(fields[19])  # field 22 of stat(5), "starttime", in clock ticks since boot
        return None if boot is None else boot + ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _writer_alive(pid: int, last_written: float) -> bool:
    """Whether process ``pid`` of this host may still be writing a file last modified at ``last_written``.

    Unsure means yes: the file is then kept.
    """
    if pid != os.getpid():
        if os.name != "posix":
            return True  # (os.kill(pid, 0) would terminate the process on Windows)
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except (OSError, OverflowError):
            pass  # PermissionError: it exists, under another user
    started = _process_start_time(pid)
    return started is None or started <= last_written + _REUSED_PID_MARGIN_S


def is_stale_temp_file(path: str | os.PathLike, older_than: float | None = None) -> bool:
    """Whether ``path`` is a temporary file of this module that no live writer can still be writing.

    True for a regular file named in this module's pattern by a process of this host that has ended
    (or whose PID was reused since); for one of another host or PID namespace, or one named in an
    earlier version's pattern, only when it was last modified before ``older_than`` (a ``time.time()``
    value; None: never). Any other file: False.
    """
    path = Path(path)
    m = TEMP_NAME_RE.fullmatch(path.name)
    if m is None and LEGACY_TEMP_NAME_RE.fullmatch(path.name) is None:
        return False
    try:
        st = path.lstat()
    except OSError:
        return False
    if not stat.S_ISREG(st.st_mode):
        return False
    if m is not None and m["writer"] == _writer_tag():
        return not _writer_alive(int(m["pid"]), st.st_mtime)
    return older_than is not None and st.st_mtime < older_than


def remove_stale_temp_files(folder: str | os.PathLike, older_than: float | None = None) -> list[Path]:
    """Remove the files of ``folder`` (not its sub-folders) that :func:`is_stale_temp_file` calls stale.

    ``older_than``: also remove leftovers of other hosts and of earlier versions last modified before
    this time (e.g. the start of a run that alone writes into the folder). Returns the removed paths.
    """
    removed = []
    try:
        entries = [Path(e.path) for e in os.scandir(folder) if e.name.startswith(".") and ".tmp" in e.name]
    except OSError:
        return removed
    for p in entries:
        if is_stale_temp_file(p, older_than):
            with contextlib.suppress(FileNotFoundError):  # (removed meanwhile by another sweeper)
                p.unlink()
                removed.append(p)
    if removed:
        log.info("removed %d temporary file(s) of interrupted writes in %s", len(removed), folder)
    return removed


def _sweep_once(folder: Path) -> None:
    """:func:`remove_stale_temp_files` of ``folder``, the first time this process writes there."""
    key = (os.getpid(), os.path.abspath(folder))
    if key not in _swept:
        _swept.add(key)
        with contextlib.suppress(OSError):
            remove_stale_temp_files(folder)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None, *, fsync: bool = False) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it is moved onto ``path``.

    The temporary file (``.<name>.tmp-<writer>-<pid>-<random><ext>`` in the same folder, created
    empty) may be overwritten or reopened freely by the body. When the body returns, the file gets
    the umask-derived mode (:func:`file_mode`), is optionally fsync'ed, and is ``os.replace``'d onto
    ``path``. When the body raises, the temporary file is removed and ``path`` is untouched. The first
    call for a folder in a process removes the leftovers of killed writers there
    (:func:`remove_stale_temp_files`).

    Args:
        path: final file name; its parent folder is created if missing.
        suffix: extension of the temporary name; default ``path``'s own extension (e.g. ``.npz``),
            so libraries that choose the format from the name (or append one) behave as for ``path``.
        fsync: flush the file's data to disk before the rename.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _sweep_once(path.parent)
    ext = path.suffix if suffix is None else suffix
    fd, name = tempfile.mkstemp(prefix=_temp_prefix(path), suffix=ext, dir=path.parent)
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


@dataclasses.dataclass(frozen=True)
class EmbeddedImage:
    """An image stored inside a larger file (a frame of a ScanNet ``.sens`` stream), read on demand.

    Stands where a frame's ``color_path`` / ``depth_path`` would be: image readers open it with
    :meth:`open`. ``codec``: "encoded" (a PNG/JPEG byte string), "zlib_ushort" or "raw_ushort" (uint16
    [H, W] of ``shape``, zlib-compressed or not).
    """

    file: Path
    offset: int
    size: int
    codec: str = "encoded"
    shape: tuple[int, int] | None = None
    label: str = ""

    @property
    def name(self) -> str:
        return f"{self.file.name}#{self.label}"

    @property
    def suffix(self) -> str:
        return ""

    @property
    def parent(self) -> Path:
        return self.file.parent

    @property
    def cache_key(self) -> str:
        """A string naming exactly these bytes (for caches keyed on file names)."""
        return f"{self.file.resolve()}@{self.offset}+{self.size}"

    def read_bytes(self) -> bytes:
        """The stored bytes (not decoded)."""
        with open(self.file, "rb") as f:
            f.seek(self.offset)
            data = f.read(self.size)
        if len(data) != self.size:
            raise OSError(f"{self}: file ends {self.size - len(data)} bytes early")
        return data

    def open(self) -> io.BytesIO:
        """A file object of the encoded image (``codec`` "encoded")."""
        return io.BytesIO(self.read_bytes())

    def __str__(self) -> str:
        return f"{self.file}#{self.label}" if self.label else f"{self.file}@{self.offset}"
