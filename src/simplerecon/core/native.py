"""Small CPU kernels in plain C, compiled once with the system C compiler and loaded with ctypes.

Hot loops that PyTorch would run as dozens of small ops (the fused dot-product cost volume, the TSDF
voxel update) are written as one C function each, in the ``.c`` files of
``simplerecon/core/kernels/`` (package data; :func:`kernel_source` reads them). No PyTorch headers
and no build step at install: the first call compiles the source (about a second) into a per-user
cache keyed on the source, the compiler, its flags and the CPU, and later calls load the cached
library. Without a compiler, or with ``SIMPLERECON_NO_CKERNEL=1``, :func:`load_kernel` returns None
and callers use their PyTorch implementation. ``SIMPLERECON_KERNEL_DIR`` chooses the cache folder
(default ``~/.cache/simplerecon/kernels``). ctypes releases the GIL during a call, so
:func:`run_parallel` splits work over Python threads.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import importlib.resources
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, wait

from simplerecon.core.paths import user_cache_dir

__all__ = [
    "compiler",
    "kernel_files",
    "kernel_source",
    "kernels_enabled",
    "load_kernel",
    "load_kernel_file",
    "run_parallel",
]

_cache: dict = {}
_pool = None


def kernels_enabled() -> bool:
    """False when ``SIMPLERECON_NO_CKERNEL`` is set (1 / true / yes)."""
    return os.environ.get("SIMPLERECON_NO_CKERNEL", "").lower() not in ("1", "true", "yes")


def _cache_dir() -> str:
    d = os.environ.get("SIMPLERECON_KERNEL_DIR")
    if not d:
        d = str(user_cache_dir("kernels"))  # the package's one cache root (XDG_CACHE_HOME honoured)
    try:
        os.makedirs(d, exist_ok=True)
        if not os.access(d, os.W_OK):
            raise OSError(f"{d} is not writable")
    except OSError:
        # per-user private fallback: a shared, predictable folder could hold someone else's .so
        d = os.path.join(tempfile.gettempdir(), f"simplerecon_kernels_{os.getuid()}")
        os.makedirs(d, mode=0o700, exist_ok=True)
        st = os.stat(d)
        if st.st_uid != os.getuid() or st.st_mode & 0o022:
            raise OSError(f"{d} is not a private folder of this user") from None
    return d


def _cpu_signature() -> str:
    """Machine and CPU feature flags (a library built with -march=native is only valid on such CPUs)."""
    sig = platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith(("flags", "Features")):  # x86 / Arm feature lists
                    sig += line.strip()
                    break
    except OSError:
        pass
    return sig


def compiler() -> list[str]:
    """The C compiler command: ``$CC`` split like a shell (e.g. ``ccache gcc``), else the first of
    ``cc``, ``gcc``, ``clang`` on the PATH; empty when there is none."""
    cc = shlex.split(os.environ.get("CC", ""))
    if not cc:
        cc = [c for c in (shutil.which("cc") or shutil.which("gcc") or shutil.which("clang"),) if c]
    return cc


def kernel_files() -> list[str]:
    """File names of the packaged C kernels (``simplerecon/core/kernels/*.c``), sorted."""
    folder = importlib.resources.files("simplerecon.core") / "kernels"
    return sorted(f.name for f in folder.iterdir() if f.name.endswith(".c"))


@functools.cache
def kernel_source(filename: str) -> str:
    """Text of the packaged C kernel ``filename`` (e.g. ``"tsdf.c"``), read once per process.

    Raises FileNotFoundError for a file that is not in ``simplerecon/core/kernels/``.
    """
    if os.path.basename(filename) != filename or not filename.endswith(".c"):
        raise FileNotFoundError(f"{filename!r} is not a kernel file name (a .c file of simplerecon/core/kernels)")
    return (importlib.resources.files("simplerecon.core") / "kernels" / filename).read_text(encoding="utf-8")


def _build(name: str, source: str, cc: list[str], flags: list[str], base: list[str]) -> str:
    """Path of the shared library of ``source`` in the cache folder, compiled if not there yet.

    Tries ``flags`` first, then the portable ``base`` flags; raises OSError when neither compiles.
    """
    digest = hashlib.sha256("\0".join([source, *cc, *flags, _cpu_signature()]).encode()).hexdigest()[:16]
    d = _cache_dir()
    so = os.path.join(d, f"{name}_{digest}.so")
    if os.path.isfile(so):
        return so
    with tempfile.TemporaryDirectory(dir=d) as tmp:
        src = os.path.join(tmp, f"{name}.c")
        with open(src, "w") as fh:
            fh.write(source)
        out = os.path.join(tmp, f"{name}.so")
        for fl in (flags, base):  # a compiler without -march=native / the extra options
            res = subprocess.run([*cc, *fl, src, "-o", out, "-lm"], capture_output=True, text=True, timeout=120)
            if res.returncode == 0:
                break
        if res.returncode != 0:
            raise OSError(res.stderr[-500:])
        os.replace(out, so)  # atomic: concurrent builders agree
    return so


def load_kernel(
    name: str,
    source: str,
    symbol: str,
    argtypes: Sequence,
    defines: dict | None = None,
    extra_flags: Sequence[str] = (),
    restype: type | None = None,
) -> Callable | None:
    """The ctypes function ``symbol`` of C ``source`` (built on first use), or None when unavailable.

    Args:
        name: file stem of the cached library.
        source: C source text.
        symbol: exported function name.
        argtypes: ctypes argument types of ``symbol``.
        defines: ``-D`` macros (part of the cache key).
        extra_flags: compiler flags tried first (e.g. a vector width); the build falls back to
            portable ``-O3`` if the compiler rejects them.
        restype: ctypes return type of ``symbol`` (None: void).
    """
    defs = tuple(f"-D{k}={v}" for k, v in sorted((defines or {}).items()))
    # (called per frame / forward: the source string itself is the key; str caches its hash)
    key = (name, symbol, source, defs, tuple(extra_flags), restype)
    if key in _cache:
        return _cache[key]
    fn = None
    if kernels_enabled():
        cc = compiler()
        base = ["-O3", "-fno-math-errno", "-fPIC", "-shared", *defs]
        flags = ["-march=native", *extra_flags, *base]
        try:
            if not cc:
                raise OSError("no C compiler")
            fn = getattr(ctypes.CDLL(_build(name, source, cc, flags, base)), symbol)
            fn.argtypes = list(argtypes)
            fn.restype = restype
        except (OSError, subprocess.SubprocessError, AttributeError):
            fn = None
    _cache[key] = fn
    return fn


def load_kernel_file(
    filename: str,
    symbol: str,
    argtypes: Sequence,
    defines: dict | None = None,
    extra_flags: Sequence[str] = (),
    restype: type | None = None,
) -> Callable | None:
    """:func:`load_kernel` of the packaged kernel ``filename`` (``simplerecon/core/kernels/``), cached
    under its stem; None when it cannot be built (or the file is missing)."""
    try:
        source = kernel_source(filename)
    except OSError:
        return None
    return load_kernel(filename[: -len(".c")], source, symbol, argtypes, defines, extra_flags, restype)


def run_parallel(jobs: Sequence[Callable[[], None]]) -> None:
    """Run callables on Python threads (ctypes releases the GIL); the pool is per process (fork-safe)."""
    global _pool
    if len(jobs) == 1:
        jobs[0]()
        return
    if _pool is None or _pool[0] != os.getpid() or _pool[1] < len(jobs):
        if _pool is not None and _pool[0] == os.getpid():
            _pool[2].shutdown(wait=False)
        _pool = (os.getpid(), len(jobs), ThreadPoolExecutor(max_workers=len(jobs), thread_name_prefix="sr-kernel"))
    futures = [_pool[2].submit(j) for j in jobs]
    try:
        for f in futures:
            f.result()
    finally:  # never return (e.g. on KeyboardInterrupt) while a job still reads the caller's buffers
        wait(futures)
