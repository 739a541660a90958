"""Depth accuracy of reduced precision on held-out scans, part by part: which parts must stay fp32 under bf16.

For trained weights (default: the shipped model) on the default keyframes of held-out scans, every keyframe
is predicted in fp32 and under bf16 autocast with different sets of parts kept in fp32 (the parts of
:data:`simplerecon.model.precision.PARTS`): all parts bf16, the shipped policy
(:data:`~simplerecon.model.precision.BF16_FP32_PARTS`) and that policy with each of its parts in bf16 (with
``--each-part`` also one part at a time kept fp32). Depth metrics (abs_rel, δ<1.05) against GT
depth at the output resolution, the relative rise of abs_rel over fp32, and |Δ log depth| against fp32.

    .venv/bin/python benchmarks/precision_accuracy.py [--weights W] [--scans data_cache/synth_test]
        [--keyframes 8] [--record]

``--record`` writes the shipped policy's result into the weights file's metadata
(``simplerecon.bf16_check``; tensors unchanged), which lets ``precision="auto"`` pick bf16 on CPUs with native
bf16 when the rise is at most 2 %. On a CPU without avx512_bf16 / AMX, bf16 is emulated: the numbers are the
same as natively (bf16 operands, fp32 accumulation), only slower.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from simplerecon import load_scan
from simplerecon.core.tables import format_table
from simplerecon.evaluation.depth import average_frames, depth_metrics
from simplerecon.model import load_model
from simplerecon.model.precision import BF16_FP32_PARTS, META_BF16_CHECK, PARTS, PrecisionChoice
from simplerecon.pipeline.engine import model_input
from simplerecon.pipeline.reconstruct import plan_tuples

ROOT = Path(__file__).resolve().parents[1]


def policies(each_part: bool = False) -> dict[str, PrecisionChoice]:
    """fp32, bf16 everywhere, the shipped bf16 policy and that policy with each of its fp32 parts in bf16;
    ``each_part``: also bf16 with one part at a time kept fp32."""
    bf = torch.bfloat16
    out = {"fp32": PrecisionChoice("fp32", None, frozenset(), "reference")}
    out["bf16, all parts"] = PrecisionChoice("bf16-all", bf, frozenset(), "")
    if each_part:
        for part in PARTS:
            out[f"bf16, {part} fp32"] = PrecisionChoice("bf16", bf, frozenset({part}), "")
    for part in sorted(BF16_FP32_PARTS):
        rest = BF16_FP32_PARTS - {part}
        out[f"bf16, {' + '.join(sorted(rest)) or 'nothing'} fp32 ({part} bf16)"] = PrecisionChoice("bf16", bf, rest, "")
    out[f"bf16, {' + '.join(sorted(BF16_FP32_PARTS))} fp32 (shipped)"] = PrecisionChoice(
        "bf16", bf, BF16_FP32_PARTS, ""
    )
    return out


def keyframe_samples(model, scans_root: Path, per_scan: int, max_scans: int = 0) -> list[tuple]:
    """(scan, inputs, GT depth at the output size) for up to ``per_scan`` evenly spread default keyframes."""
    size = model.image_size
    out = []
    dirs = sorted(p for p in scans_root.iterdir() if p.is_dir())
    for scan_dir in dirs[:max_scans] if max_scans else dirs:
        scan = load_scan(scan_dir)
        tuples = plan_tuples(scan, "default", model.config.num_sources)
        picks = np.unique(np.linspace(0, len(tuples) - 1, min(per_scan, len(tuples))).round().astype(int))
        for t in (tuples[i] for i in picks):
            views = [model_input(scan[scan.index_of(fid)], size) for fid in (t.ref, *t.sources)]
            gt, _ = scan[scan.index_of(t.ref)].load_depth(size=(size[0] // 2, size[1] // 2))
            out.append((scan.name, views, gt))
    return out


def predict(model, views, choice: PrecisionChoice) -> np.ndarray:
    ref, src = views[0], views[1:]
    res = model.predict(
        ref.image,
        ref.K,
        ref.world_T_cam,
        [v.image for v in src],
        [v.K for v in src],
        [v.world_T_cam for v in src],
        precision=choice,
    )
    return res.depth.cpu().numpy().astype(np.float32)


def evaluate(model, samples, choices: dict[str, PrecisionChoice]) -> list[dict]:
    preds = {name: [] for name in choices}
    times = dict.fromkeys(choices, 0.0)
    for i, (scan, views, _gt) in enumerate(samples):
        for name, choice in choices.items():
            t0 = time.perf_counter()
            preds[name].append(predict(model, views, choice))
            times[name] += time.perf_counter() - t0
        print(f"  keyframe {i + 1}/{len(samples)} ({scan}) done", file=sys.stderr, flush=True)
    rows = []
    for name in choices:
        frames = [depth_metrics(p, gt) for p, (_s, _v, gt) in zip(preds[name], samples)]
        avg = average_frames(frames)
        dl = np.concatenate([np.abs(np.log(p) - np.log(r)).ravel() for p, r in zip(preds[name], preds["fp32"])])
        rows.append(
            {
                "policy": name,
                "fp32_parts": sorted(choices[name].fp32_parts) if choices[name].dtype is not None else list(PARTS),
                "abs_rel": avg["abs_rel"],
                "a5": avg["a5"],
                "mean_dlog": float(dl.mean()),
                "max_dlog": float(dl.max()),
                "s_per_keyframe": times[name] / len(samples),
            }
        )
    base = rows[0]["abs_rel"]
    for r in rows:
        r["abs_rel_rise"] = r["abs_rel"] / base - 1.0
    return rows


def record(weights: Path, row: dict, fp32_abs_rel: float, scans: str, n: int) -> None:
    """Store the shipped policy's check in the weights file's metadata (tensors and config unchanged)."""
    from safetensors import safe_open  # lazy: benchmark-only write path
    from safetensors.torch import save_file  # lazy: benchmark-only write path

    with safe_open(str(weights), "pt") as f:
        meta = dict(f.metadata() or {})
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    meta[META_BF16_CHECK] = json.dumps(
        {
            "fp32_abs_rel": round(fp32_abs_rel, 6),
            "bf16_abs_rel": round(row["abs_rel"], 6),
            "fp32_parts": row["fp32_parts"],
            "scans": scans,
            "keyframes": n,
            "date": time.strftime("%Y-%m-%d"),
        },
        sort_keys=True,
    )
    tmp = weights.with_name(weights.name + ".tmp")
    save_file(tensors, str(tmp), metadata=meta)
    tmp.chmod(weights.stat().st_mode & 0o777)
    tmp.replace(weights)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=str(ROOT / "src/simplerecon/weights/default.safetensors"))
    ap.add_argument("--scans", default=str(ROOT / "data_cache/synth_test"))
    ap.add_argument("--keyframes", type=int, default=8, help="keyframes per scan (evenly spread)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--scans-max", type=int, default=0, help="only the first N scans (0: all)")
    ap.add_argument("--each-part", action="store_true", help="also bf16 with one part at a time kept fp32")
    ap.add_argument("--record", action="store_true", help="write the shipped policy's check into the weights file")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = load_model(args.weights).optimize_for_inference()
    samples = keyframe_samples(model, Path(args.scans), args.keyframes, args.scans_max)
    rows = evaluate(model, samples, policies(args.each_part))
    print(
        f"{Path(args.weights).name} ({model.config.name}, {model.image_size[0]}x{model.image_size[1]}) on "
        f"{len(samples)} keyframes of {args.scans}; {args.threads} threads\n"
    )
    table = [
        {
            "precision": r["policy"],
            "abs_rel": f"{r['abs_rel']:.4f}",
            "abs_rel vs fp32": f"{100 * r['abs_rel_rise']:+.2f} %",
            "δ<1.05 %": f"{r['a5']:.1f}",
            "mean |Δ log d|": f"{r['mean_dlog']:.1e}",
            "max |Δ log d|": f"{r['max_dlog']:.1e}",
            "s / keyframe": f"{r['s_per_keyframe']:.2f}",
        }
        for r in rows
    ]
    print(format_table(table, markdown=True))
    if args.record:
        shipped = rows[-1]
        record(Path(args.weights), shipped, rows[0]["abs_rel"], str(args.scans), len(samples))
        print(f"\nrecorded in {args.weights}: {META_BF16_CHECK}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
