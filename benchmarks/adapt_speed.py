"""Time of ``reconstruct --adapt`` against plain ``reconstruct`` on the same scan, in the same process.

Both runs go through :class:`simplerecon.pipeline.reconstruct.Reconstructor` with the same model and
settings (report and scoring off, so the table shows the network work); the adapted run adds the
self-supervised fine-tune (frames, cost volumes, steps). Prints the wall times, their ratio (the budget
is 3x), the adaptation's share and the self-supervised loss before and after.

    .venv/bin/python benchmarks/adapt_speed.py [SCAN] [--steps N] [--threads 2] [--frames 60]

Without SCAN a synthetic scan is rendered (``--frames`` frames at 640x480). Pass a real capture, for example
the DeepVideoMVS HoloLens sample (``sample-data/hololens-dataset/000``), to time it.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch


def _run(model, scan, out: Path, adapt):
    from simplerecon.pipeline.reconstruct import ReconstructConfig, Reconstructor

    cfg = ReconstructConfig(report=False, evaluate=False, progress=False, resume=False, exports=(), adapt=adapt)
    t0 = time.perf_counter()
    res = Reconstructor(model, cfg).run(scan, out)
    return time.perf_counter() - t0, res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scan", nargs="?", default=None)
    ap.add_argument("--steps", type=int, default=None, help="adaptation steps (default: AdaptConfig's)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=60)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    from simplerecon import load_scan
    from simplerecon.core.tables import format_table
    from simplerecon.data.synthetic import generate_scan
    from simplerecon.pipeline.weights import load_pipeline_model
    from simplerecon.selfsup.config import AdaptConfig

    adapt = AdaptConfig() if args.steps is None else AdaptConfig(steps=args.steps)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.scan) if args.scan else generate_scan(Path(tmp) / "scan", seed=3, n_frames=args.frames)
        model = load_pipeline_model(None)
        # warm-up: kernels built, caches and allocator filled, so neither timed run pays for them
        warm_s, _ = _run(model, load_scan(root), Path(tmp) / "warm", None)
        plain_s, plain = _run(model, load_scan(root), Path(tmp) / "plain", None)
        adapt_s, adapted = _run(model, load_scan(root), Path(tmp) / "adapt", adapt)
    a = adapted.adaptation
    rows = [
        {"run": "reconstruct", "keyframes": plain.n_keyframes, "seconds": round(plain_s, 1), "ratio": 1.0},
        {
            "run": f"reconstruct --adapt ({a['steps']} steps)",
            "keyframes": adapted.n_keyframes,
            "seconds": round(adapt_s, 1),
            "ratio": round(adapt_s / plain_s, 2),
        },
    ]
    print(format_table(rows, markdown=True))
    print(f"\n(warm-up run, not counted: {warm_s:.1f} s)")
    print(
        f"\nadaptation {a['seconds']:.1f} s (setup {a['setup_seconds']:.1f} s: frames and cost volumes), "
        f"self-supervised loss {a['loss_before']:.4f} -> {a['loss_after']:.4f}; budget: 3x plain "
        f"(threads {args.threads}; {torch.__version__})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
