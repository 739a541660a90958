"""Names that moved in the restructure keep working from their old places (the same objects)."""

from __future__ import annotations

import importlib

import pytest

MOVED = [
    ("simplerecon.geometry", "scale_intrinsics", "simplerecon.core.geometry"),
    ("simplerecon.io", "atomic_write_bytes", "simplerecon.core.io"),
    ("simplerecon.native", "load_kernel", "simplerecon.core.native"),
    ("simplerecon.cli", "UserError", "simplerecon.core.errors"),
    ("simplerecon.data.scan", "ScanError", "simplerecon.core.errors"),
    ("simplerecon.data.scan", "FrameDroppedWarning", "simplerecon.core.errors"),
    ("simplerecon.data.scan", "resize_nearest", "simplerecon.core.image"),
    ("simplerecon.data.scan", "read_depth_raw", "simplerecon.core.image"),
    ("simplerecon.data.formats.writers", "write_depth_png", "simplerecon.core.image"),
    ("simplerecon.model", "CheckpointError", "simplerecon.core.errors"),
    ("simplerecon.model.depth_model", "tune_cpu_allocator", "simplerecon.core.runtime"),
    ("simplerecon.training.config", "ConfigError", "simplerecon.core.errors"),
    ("simplerecon.evaluation.mesh", "load_mesh", "simplerecon.core.mesh"),
    ("simplerecon.evaluation.mesh", "sample_surface", "simplerecon.core.mesh"),
    ("simplerecon.evaluation.visibility", "crop_to_observed", "simplerecon.core.mesh"),
    ("simplerecon.evaluation.visibility", "observed_vertex_mask", "simplerecon.core.mesh"),
    ("simplerecon.pipeline.reconstruct", "format_table", "simplerecon.core.tables"),
    ("simplerecon.pipeline.reconstruct", "configure_threads", "simplerecon.core.runtime"),
    ("simplerecon.pipeline.reconstruct", "load_pipeline_model", "simplerecon.pipeline.weights"),
    ("simplerecon.pipeline.reconstruct", "save_depth", "simplerecon.pipeline.outputs"),
    ("simplerecon.pipeline.reconstruct", "load_depth_npz", "simplerecon.pipeline.outputs"),
    ("simplerecon.pipeline", "load_pipeline_model", "simplerecon.pipeline.weights"),
    ("simplerecon", "load_scan", "simplerecon.data.formats"),
    ("simplerecon", "load_model", "simplerecon.model.checkpoints"),
    ("simplerecon.fusion", "TSDFFuser", "simplerecon.fusion.fuser"),
    ("simplerecon.evaluation", "mesh_metrics", "simplerecon.evaluation.mesh"),
    ("simplerecon.evaluation", "depth_metrics", "simplerecon.evaluation.depth"),
]


@pytest.mark.parametrize("old, name, new", MOVED, ids=[f"{o}.{n}" for o, n, _ in MOVED])
def test_old_name_is_the_new_object(old: str, name: str, new: str):
    assert getattr(importlib.import_module(old), name) is getattr(importlib.import_module(new), name)


def test_old_module_names_are_the_core_modules():
    import simplerecon.core.geometry
    import simplerecon.geometry

    assert simplerecon.geometry is simplerecon.core.geometry


def test_every_error_kind_is_one_hierarchy():
    from simplerecon.core import errors

    kinds = [errors.UserError, errors.ScanError, errors.CheckpointError, errors.ConfigError, errors.OutputError]
    assert all(issubclass(k, errors.SimpleReconError) for k in kinds)
    assert all(issubclass(k, ValueError) for k in kinds[:4])  # callers that caught ValueError keep working
