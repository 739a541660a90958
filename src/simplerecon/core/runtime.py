"""Process-wide CPU tuning, explicit and opt-in: library calls never change these settings themselves.

The command line calls :func:`configure_threads` and :func:`tune_cpu_allocator` before running the
network; library users may call them too. Measured effect (AMD EPYC, 2 cores, 512x384 hero forward):
keeping large freed buffers in the heap removes the page faults of fresh mappings, about 7 % of the
CPU time of a forward, with the same peak memory.
"""

from __future__ import annotations

import ctypes
import logging
import os
import sys

import torch

from simplerecon.core.errors import UserError

__all__ = ["configure_threads", "tune_cpu_allocator", "allocator_tuned"]

log = logging.getLogger(__name__)

_ALLOCATOR_TUNED = False


def configure_threads(threads: int | None = None) -> int:
    """Set torch's CPU thread count; returns it.

    ``threads`` given: used as is. None: torch's default, except on a machine already busy
    (1-minute load average >= the usable cores), where OpenMP threads that wait for each other
    are many times slower than one thread; then 1 thread is used.
    """
    if threads is not None:
        if threads < 1:
            raise UserError(f"--threads must be >= 1, got {threads}")
        torch.set_num_threads(int(threads))
        return int(threads)
    try:
        cores = len(os.sched_getaffinity(0))
        busy = os.getloadavg()[0] >= cores
    except (AttributeError, OSError):
        busy = False
    if busy and torch.get_num_threads() > 1:
        log.info("machine busy (load average >= %d cores): using 1 CPU thread (set --threads to override)", cores)
        torch.set_num_threads(1)
    return torch.get_num_threads()


def tune_cpu_allocator(threshold_bytes: int = 1 << 30) -> bool:
    """Let glibc's malloc serve buffers up to ``threshold_bytes`` (default 1 GiB) from its heap and keep
    freed ones (mallopt M_MMAP_THRESHOLD / M_TRIM_THRESHOLD).

    By default glibc maps every buffer over 32 MB afresh and returns it on free; the depth network
    allocates many such activations per frame, and each fresh mapping costs page faults. Process-wide
    and idempotent; a no-op off glibc or with ``SIMPLERECON_NO_MALLOC_TUNING=1``. Returns whether the
    setting is applied.
    """
    global _ALLOCATOR_TUNED
    if _ALLOCATOR_TUNED:
        return True
    if not sys.platform.startswith("linux") or os.environ.get("SIMPLERECON_NO_MALLOC_TUNING", "") in (
        "1",
        "true",
        "yes",
    ):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
        value = max(0, min(int(threshold_bytes), (1 << 31) - 1))  # mallopt takes a C int
        ok = libc.mallopt(M_MMAP_THRESHOLD, value) == 1
        ok = ok and libc.mallopt(M_TRIM_THRESHOLD, value) == 1
    except (OSError, AttributeError, ctypes.ArgumentError):
        return False
    _ALLOCATOR_TUNED = ok
    return ok


def allocator_tuned() -> bool:
    """Whether :func:`tune_cpu_allocator` has applied its setting in this process."""
    return _ALLOCATOR_TUNED
