"""The user's path: reconstruct scans end to end, the built-in demo, live mode.

* :class:`ReconstructionEngine` (``simplerecon.pipeline.engine``) – the per-keyframe step every mode runs:
  sources -> predict -> clean -> fuse -> latency.
* :class:`Reconstructor` / :func:`reconstruct_scan` (``simplerecon.pipeline.reconstruct``) – one scan ->
  depth maps, mesh, scores, with a :class:`ReconstructConfig` (``simplerecon.pipeline.config``).
* :func:`reconstruct_many` (``simplerecon.pipeline.many``) – many scans over processes / torchrun ranks.
* :class:`LiveReconstructor` (``simplerecon.pipeline.live``) – frames one at a time, incremental fusion.
* :func:`run_demo` (``simplerecon.pipeline.demo``) – synthetic room -> report.html.

Imported lazily so that ``simplerecon --help`` stays fast.
"""

from __future__ import annotations

import importlib

_LAZY = {
    "ReconstructionEngine": "simplerecon.pipeline.engine",
    "Reconstructor": "simplerecon.pipeline.reconstruct",
    "ReconstructConfig": "simplerecon.pipeline.config",
    "LiveConfig": "simplerecon.pipeline.config",
    "DemoConfig": "simplerecon.pipeline.config",
    "reconstruct_scan": "simplerecon.pipeline.reconstruct",
    "load_pipeline_model": "simplerecon.pipeline.weights",
    "ReconstructResult": "simplerecon.pipeline.reconstruct",
    "reconstruct_many": "simplerecon.pipeline.many",
    "LiveReconstructor": "simplerecon.pipeline.live",
    "run_demo": "simplerecon.pipeline.demo",
}

__all__ = list(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'simplerecon.pipeline' has no attribute {name!r}")
