"""Per-keyframe latency and peak memory of the SimpleRecon depth network.

hero and dot_product at 512x384, 8 views, batch 1: straightforward path (official-like: one image
at a time through the matching encoder, per-plane cost volume, all decoder heads) vs fast path
(batched matching encoder, chunked cost volume with split first MLP layer, channels-last, no
discarded heads) vs reduced precision (bf16 autocast on CPU; fp16 / bf16 on CUDA), plus the
streaming case (7 source features cached, only the new frame is encoded). Every configuration
runs in a fresh subprocess so that peak memory (CPU: max RSS of the process; CUDA:
max_memory_allocated) is its own. Accuracy: max |Δ log depth| (s0) against the fp32
straightforward output on the official fixture inputs (hero: the official random weights).

    python benchmarks/depth_latency.py                # CPU, 2 threads
    python benchmarks/depth_latency.py --device cuda  # GPU rows (and CPU baseline row)
    python benchmarks/depth_latency.py --rows hero:straightforward:fp32,hero:fast:fp32   # chosen rows

``--baseline-src DIR`` also runs every row with another checkout's ``src`` (e.g. ``git archive <commit> src |
tar -x -C DIR``) first on ``PYTHONPATH``, interleaved with the current code, and adds its latency / CPU time
and the speed-up, so that both are measured under the same load.

Set OMP_WAIT_POLICY=PASSIVE on a shared machine (busy-waiting OpenMP threads are 10-30x slower under
load). The table also prints process CPU time and the load average, since wall time on a loaded
machine says more about the other jobs than about the network.

bf16 on CPU: autocast bf16 is only fast with AMX / avx512_bf16; on CPUs without them (the project's
2-core machine has AVX-512 but neither) oneDNN emulates bf16 and the bf16 row is slower than fp32.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "model"))

REFERENCE_CPU = {"hero": 13.9, "hero_fast_official": 11.8, "dot_product": 3.1}  # official code, this 2-core machine (s)


def _load(preset: str, device: str):

    from fixture_weights import load_fixture, normalised_images, official_state_dict

    from simplerecon.model import build_model, load_model

    fx = load_fixture()
    sd = official_state_dict(fx["weights"])
    if preset == "hero":
        model = load_model(sd, device=device)
    else:
        model = build_model("dot_product", device=device)
        model.load_state_dict({k: v for k, v in sd.items() if not k.startswith("cost_volume.mlp")})
    I = fx["inputs"]
    inputs = (
        normalised_images(I["images_u8"])[None].to(device),
        I["K_full"][None].to(device),
        I["world_T_cam"][None].to(device),
    )
    return model, inputs


def run_one(preset: str, path: str, precision: str, device: str, repeats: int, threads: int) -> dict:
    import contextlib

    import torch

    torch.set_num_threads(threads)
    model, (images, K, T) = _load(preset, device)
    fast = path in ("fast", "streaming")
    if fast:
        model.optimize_for_inference()
    dt = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(precision)
    ctx = (lambda: torch.autocast(device_type=device, dtype=dt)) if dt else contextlib.nullcontext
    cached = None
    if path == "streaming":
        with torch.inference_mode():
            cached = model.matching_features(images[0]).unsqueeze(0)

    def step():
        with torch.inference_mode(), ctx():
            if cached is not None:
                new = model.matching_features(images[0, :1])  # the new keyframe's features
                feats = torch.cat([new[None], cached[:, 1:]], 1)
                out = model(images, K, T, matching_feats_bvchw=feats, fast=True)
            else:
                out = model(images, K, T, fast=fast)
        return out

    if device == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    out = step()  # warm-up
    times, cpu_times = [], []
    for _ in range(repeats):
        if device == "cuda":
            torch.cuda.synchronize()
        t0, c0 = time.perf_counter(), time.process_time()
        out = step()
        if device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
        cpu_times.append(time.process_time() - c0)
    peak = (
        (torch.cuda.max_memory_allocated() / 1024**3)
        if device == "cuda"
        else (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2)
    )
    cache = Path(os.environ.get("SR_BENCH_CACHE", "/tmp")) / f"sr_bench_ref_{preset}_{device}.pt"
    if path == "straightforward" and precision == "fp32":
        ref = {k: out[k].float().cpu() for k in ("log_depth_s0", "argmax_depth")}
        torch.save(ref, cache)
    elif cache.is_file():
        ref = torch.load(cache, weights_only=True)
    else:
        with torch.inference_mode():
            ref = model(images, K, T, fast=False)
    err = (out["log_depth_s0"].float().cpu() - ref["log_depth_s0"].cpu()).abs().max().item()
    arg = (out["argmax_depth"].cpu() == ref["argmax_depth"].cpu()).float().mean().item()
    return {
        "preset": preset,
        "path": path,
        "precision": precision,
        "device": device,
        "latency_s": sorted(times)[len(times) // 2],
        "cpu_s": sorted(cpu_times)[len(cpu_times) // 2],
        "load1": os.getloadavg()[0],
        "peak_gb": peak,
        "rss_before_gb": rss0,
        "max_abs_dlogdepth": err,
        "argmax_equal": arg,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--presets", default="hero,dot_product")
    ap.add_argument("--skip-straightforward", action="store_true", help="omit the slow baseline rows")
    ap.add_argument(
        "--rows",
        default=None,
        help="only these rows, e.g. 'hero:straightforward:fp32,hero:fast:fp32' (PRESET:PATH:PRECISION)",
    )
    ap.add_argument(
        "--baseline-src",
        default=None,
        help="directory whose src/ holds a baseline simplerecon: each row also runs with it (same run)",
    )
    ap.add_argument("--one", nargs=3, metavar=("PRESET", "PATH", "PRECISION"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(run_one(*args.one, device=args.device, repeats=args.repeats, threads=args.threads)))
        return 0
    if args.device == "cpu":
        paths = [("straightforward", "fp32"), ("fast", "fp32"), ("fast", "bf16"), ("streaming", "fp32")]
    else:
        paths = [
            ("straightforward", "fp32"),
            ("fast", "fp32"),
            ("fast", "fp16"),
            ("fast", "bf16"),
            ("streaming", "fp16"),
        ]
    if args.skip_straightforward:
        paths = [p for p in paths if p[0] != "straightforward"]
    todo = [(preset, path, prec) for preset in args.presets.split(",") for path, prec in paths]
    if args.rows:
        todo = [tuple(r.split(":")) for r in args.rows.split(",")]
    load_before = os.getloadavg()
    rows, base_rows = [], {}

    def measure(preset, path, prec, src=None):
        cmd = [
            sys.executable,
            __file__,
            "--device",
            args.device,
            "--threads",
            str(args.threads),
            "--repeats",
            str(args.repeats),
            "--one",
            preset,
            path,
            prec,
        ]
        env = {**os.environ, "HF_HUB_OFFLINE": "1"}
        if src is not None:
            env["PYTHONPATH"] = os.pathsep.join([str(Path(src) / "src"), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
            env["SR_BENCH_CACHE"] = str(Path(src))  # its own straightforward reference
        res = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if res.returncode != 0:
            print(
                f"{preset} {path} {prec}{' (baseline)' if src else ''}: failed\n{res.stderr[-2000:]}", file=sys.stderr
            )
            return None
        r = json.loads(res.stdout.strip().splitlines()[-1])
        print(
            f"  measured {preset} {path} {prec}{' (baseline)' if src else ''}: {r['latency_s']:.3f} s, "
            f"CPU {r['cpu_s']:.2f} s",
            file=sys.stderr,
            flush=True,
        )
        return r

    for preset, path, prec in todo:
        if args.baseline_src:
            b = measure(preset, path, prec, args.baseline_src)
            if b is not None:
                base_rows[(preset, path, prec)] = b
        r = measure(preset, path, prec)
        if r is not None:
            rows.append(r)
    import torch

    dev_name = torch.cuda.get_device_name(0) if args.device == "cuda" else f"CPU, {args.threads} threads"
    load_after = os.getloadavg()
    print(
        f"\nSimpleRecon depth latency, 512x384, 8 views, batch 1, {dev_name}, median of {args.repeats}; "
        f"load average (1/5/15 min) before {'/'.join(f'{x:.1f}' for x in load_before)}, "
        f"after {'/'.join(f'{x:.1f}' for x in load_after)}\n"
    )
    print(
        "CPU s: process CPU time of the forward (all threads); under load, wall time inflates but CPU time much less.\n"
    )
    extra_h = " baseline latency (s) | baseline CPU s | speed-up vs baseline |" if base_rows else ""
    print(
        "| model | path | precision | latency (s) | vs straightforward | CPU s | load (1 min) | peak mem (GB) "
        f"| max abs Δ log depth vs fp32 | argmax equal |{extra_h}"
    )
    print("|---|---|---|---|---|---|---|---|---|---|" + ("---|---|---|" if base_rows else ""))
    for r in rows:
        base = next((b for b in rows if b["preset"] == r["preset"] and b["path"] == "straightforward"), None)
        ratio = f"{base['latency_s'] / r['latency_s']:.2f}x faster" if base else "-"
        mem_kind = "GPU alloc" if r["device"] == "cuda" else "RSS"
        extra = ""
        if base_rows:
            b = base_rows.get((r["preset"], r["path"], r["precision"]))
            extra = (
                (
                    f" {b['latency_s']:.3f} | {b['cpu_s']:.2f} | {b['latency_s'] / r['latency_s']:.2f}x wall, "
                    f"{b['cpu_s'] / r['cpu_s']:.2f}x CPU |"
                )
                if b
                else " - | - | - |"
            )
        print(
            f"| {r['preset']} | {r['path']} | {r['precision']} | {r['latency_s']:.3f} | {ratio} | {r['cpu_s']:.2f} "
            f"| {r['load1']:.1f} | {r['peak_gb']:.2f} ({mem_kind}) "
            f"| {r['max_abs_dlogdepth']:.2e} | {100 * r['argmax_equal']:.2f} % |{extra}"
        )
    if args.device == "cpu":
        print(
            f"\nOfficial implementation, measured earlier on a 2-core Intel Xeon (no AMX): hero {REFERENCE_CPU['hero']} s, "
            f"its fast path {REFERENCE_CPU['hero_fast_official']} s, dot-product {REFERENCE_CPU['dot_product']} s."
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
