"""The built-in demo: a synthetic room -> shipped model -> depth, mesh, scores -> ``report.html``.

The synthetic scan (:func:`simplerecon.data.synthetic.generate_scan`) is rendered once and
cached (``$SIMPLERECON_CACHE``, else the package cache ``$XDG_CACHE_HOME/simplerecon`` =
``~/.cache/simplerecon`` by default, else ``<out>/cache`` when that cannot be written). The
reconstruction is a :class:`~simplerecon.pipeline.reconstruct.Reconstructor` run
into ``<out>/recon``; ``<out>/report.html`` is the report every reconstruction writes
(:func:`simplerecon.pipeline.report.write_report`), titled for the demo, with the model named.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from simplerecon.core.errors import UserError
from simplerecon.core.paths import user_cache_dir
from simplerecon.data.formats import detect_format, load_scan
from simplerecon.data.synthetic import generate_scan
from simplerecon.fusion.config import FusionConfig
from simplerecon.pipeline.config import DemoConfig, ReconstructConfig
from simplerecon.pipeline.outputs import output_folder
from simplerecon.pipeline.reconstruct import Reconstructor
from simplerecon.pipeline.report import write_report
from simplerecon.pipeline.weights import load_pipeline_model

log = logging.getLogger(__name__)

__all__ = ["DEMO_SEED", "cache_root", "demo_scan", "run_demo", "write_report"]

_DEFAULTS = DemoConfig()
DEMO_SEED = _DEFAULTS.seed
DEMO_FRAMES = _DEFAULTS.frames
DEMO_SIZE = _DEFAULTS.size  # rendered colour/depth resolution (width, height)
DEMO_MAX_DEPTH = _DEFAULTS.max_depth  # fusion depth cut, metres (see DemoConfig)
DEMO_MESH_EVAL_POINTS = _DEFAULTS.mesh_eval_points


def cache_root(out_dir: Path | None = None) -> Path:
    """Writable cache folder for demo data (see module docstring)."""
    cands = []
    if os.environ.get("SIMPLERECON_CACHE"):
        cands.append(Path(os.environ["SIMPLERECON_CACHE"]))
    cands.append(user_cache_dir())  # the package's one cache root (XDG_CACHE_HOME honoured, as for weights)
    if out_dir is not None:
        cands.append(Path(out_dir) / "cache")
    for c in cands:
        try:
            c.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=c)
            os.close(fd)
            os.unlink(tmp)
            return c
        except OSError:
            continue
    raise UserError(f"no writable cache folder for the demo data (tried {', '.join(map(str, cands))})")


def demo_scan(
    n_frames: int = DEMO_FRAMES, size: tuple[int, int] = DEMO_SIZE, seed: int = DEMO_SEED, cache: Path | None = None
) -> Path:
    """Folder of the cached synthetic demo scan, rendering it first if needed (atomically)."""
    cache = cache or cache_root()
    # "-gt2": scans whose GT mesh is the observed part (older caches hold the whole room)
    key = f"demo_seed{seed}_n{n_frames}_{size[0]}x{size[1]}-gt2"
    final = cache / key
    if final.is_dir():
        found = [p for p in final.iterdir() if p.is_dir() and detect_format(p)]
        if found:
            return found[0]
        shutil.rmtree(final, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{key}.", dir=cache))
    try:
        log.info("rendering the synthetic demo scan (%d frames, %dx%d) into %s", n_frames, size[0], size[1], final)
        scene = Path(generate_scan(tmp, seed=seed, n_frames=n_frames, width=size[0], height=size[1]))
        rel = scene.relative_to(tmp)
        try:
            os.replace(tmp, final)
        except OSError:  # another process finished first
            shutil.rmtree(tmp, ignore_errors=True)
        return final / rel
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def run_demo(
    out_dir: str | os.PathLike = "outputs/demo",
    n_frames: int = DEMO_FRAMES,
    weights: str | os.PathLike | None = None,
    size: tuple[int, int] = DEMO_SIZE,
    device: str = "cpu",
    mesh_eval_points: int = DEMO_MESH_EVAL_POINTS,
    progress: bool = True,
    exports: tuple[str, ...] = ("glb",),
) -> dict[str, Any]:
    """Run the demo; returns ``{"report": Path, "result": ReconstructResult, "scan": Path, "time": s,
    "times": {"model": s, "scene": s, "reconstruct": s, "report": s}}`` (``reconstruct`` is the report's
    total time; ``scene`` renders the room, cached after the first run)."""
    t0 = time.perf_counter()
    DemoConfig(frames=n_frames, size=size).validate()
    times: dict[str, float] = {}
    with output_folder(out_dir) as out:
        model = load_pipeline_model(weights, device)
        times["model"] = time.perf_counter() - t0
        scan_dir = demo_scan(n_frames, size, cache=cache_root(out))
        scan = load_scan(scan_dir)
        times["scene"] = time.perf_counter() - t0 - times["model"]
        config = ReconstructConfig(
            fusion=FusionConfig(max_depth=DEMO_MAX_DEPTH),
            device=device,
            color=True,  # the viewer shows the mesh in the room's colours
            keep_predictions=True,
            mesh_eval_points=mesh_eval_points,
            progress=progress,
            exports=tuple(exports),
            report=False,  # the demo's report is written below, with the model named
        )
        res = Reconstructor(model, config).run(scan, out / "recon")
        times["reconstruct"] = res.total_time
        t_report = time.perf_counter()
        report = write_report(
            scan,
            res,
            out / "report.html",
            title="SimpleRecon demo",
            extra_text=f"Model: {getattr(model.config, 'name', '?')} at "
            f"{model.image_size[0]}x{model.image_size[1]}; weights: "
            f"{weights or 'shipped default'}.",
        )
        times["report"] = time.perf_counter() - t_report
    return {"report": report, "result": res, "scan": scan_dir, "time": time.perf_counter() - t0, "times": times}
