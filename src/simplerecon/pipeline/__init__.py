"""The user's path: reconstruct scans end to end, the built-in demo, live mode.

* :func:`reconstruct_scan` (``simplerecon.pipeline.reconstruct``) – one scan -> depth maps, mesh, scores.
* :func:`reconstruct_many` (``simplerecon.pipeline.many``) – many scans over processes / torchrun ranks.
* :class:`LiveReconstructor` (``simplerecon.pipeline.live``) – frames one at a time, incremental fusion.
* :func:`run_demo` (``simplerecon.pipeline.demo``) – synthetic room -> report.html.

Imported lazily so that ``simplerecon --help`` stays fast.
"""

from __future__ import annotations

_LAZY = {
    "reconstruct_scan": "simplerecon.pipeline.reconstruct",
    "load_pipeline_model": "simplerecon.pipeline.reconstruct",
    "ReconstructResult": "simplerecon.pipeline.reconstruct",
    "reconstruct_many": "simplerecon.pipeline.many",
    "LiveReconstructor": "simplerecon.pipeline.live",
    "run_demo": "simplerecon.pipeline.demo",
}

__all__ = list(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'simplerecon.pipeline' has no attribute {name!r}")
