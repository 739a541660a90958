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

REFERENCE_CPU = {"hero": 13.9, "hero_fast_official": 11.8, "dot_product": 3.1}  # official code, a 2-core Xeon (s)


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

    from simplerecon.core.runtime import tune_cpu_allocator

    torch.set_num_threads(threads)
    if device == "cpu":
        tune_cpu_allocator()  # as the CLI does (cli.options.prepare_cpu): no fresh mmap per large activation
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


def network_flops(preset: str) -> dict:
    """Arithmetic of one forward of the dense network (FLOP = 2 x multiply-adds), counted with
    ``torch.utils.flop_counter`` on the straightforward path, where every convolution and matrix product is
    a visible aten op (the fast path calls oneDNN directly, which the counter cannot see). The decoder
    heads that only training reads (``all_heads``) are subtracted, so this is the work the fast path must
    do; the fast path's plane-constant split of the first MLP layer is counted as a saving, not removed."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    model, (images, K, T) = _load(preset, "cpu")
    model.eval()
    grabbed = {}
    model.depth_decoder.register_forward_pre_hook(lambda _m, args: grabbed.setdefault("feats", args[0]))
    with torch.inference_mode():
        with FlopCounterMode(display=False) as total:
            model(images, K, T, fast=False)
        per_part = {
            name.split(".")[-1]: sum(v.values()) for name, v in total.get_flop_counts().items() if name.count(".") == 1
        }
        with FlopCounterMode(display=False) as all_heads:
            model.depth_decoder(grabbed["feats"], all_heads=True)
        with FlopCounterMode(display=False) as used_heads:
            model.depth_decoder(grabbed["feats"], all_heads=False)
    unused = all_heads.get_total_flops() - used_heads.get_total_flops()
    per_part["depth_decoder"] -= unused
    return {
        "preset": preset,
        "gflop": (total.get_total_flops() - unused) / 1e9,
        "parts_gflop": {k: v / 1e9 for k, v in per_part.items()},
    }


def gemm_rate(device: str, precision: str, threads: int, seconds: float = 2.0) -> dict:
    """Best sustained rate of a large square matrix product (GFLOP/s) in ``precision`` on ``device``:
    the machine's dense-maths ceiling the network's rows are compared with (sizes 2048 and 4096)."""
    import torch

    torch.set_num_threads(threads)
    dt = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}[precision]
    if device == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = False
    best = 0.0
    for n in (2048, 4096):
        a = torch.randn(n, n, device=device).to(dt)
        b = torch.randn(n, n, device=device).to(dt)
        c = torch.mm(a, b)
        reps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds or reps < 2:
            torch.mm(a, b, out=c)
            if device == "cuda":
                torch.cuda.synchronize()
            reps += 1
        best = max(best, 2 * n**3 * reps / (time.perf_counter() - t0) / 1e9)
    return {"device": device, "precision": precision, "gflops": best}


def run_official(perf_script: str, preset: str, fast: bool, threads: int, repeats: int) -> dict | None:
    """Time the official implementation with an external timing script (one that prints a last line
    ``RESULT {json}`` with ``median_s``, e.g. a harness that imports an unmodified official checkout).
    The environment (its ``SR_ROOT`` / ``PYTHONPATH`` ...) is passed through; ``$OFFICIAL_PYTHON`` picks
    its interpreter (default: this one)."""
    config = {"hero": "hero_model", "dot_product": "dot_product_model"}[preset]
    cmd = [os.environ.get("OFFICIAL_PYTHON", sys.executable), perf_script, "--config", config]
    cmd += ["--warmup", "1", "--runs", str(repeats), "--threads", str(threads)] + (["--fast"] if fast else [])
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=str(Path(perf_script).resolve().parent))
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith("RESULT ")]
    if res.returncode != 0 or not lines:
        print(f"official {preset}{' --fast' if fast else ''}: failed\n{res.stderr[-2000:]}", file=sys.stderr)
        return None
    r = json.loads(lines[-1][len("RESULT ") :])
    print(f"  measured official {preset}{' fast' if fast else ''}: {r['median_s']:.3f} s", file=sys.stderr, flush=True)
    return {"preset": preset, "fast": fast, "latency_s": r["median_s"], "peak_gb": r.get("ru_maxrss_MiB", 0) / 1024}


def _parse_args(argv=None) -> argparse.Namespace:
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
    ap.add_argument(
        "--official",
        default=None,
        metavar="PERF_SCRIPT",
        help="timing script of the official implementation (prints 'RESULT {json}' with median_s); timed in "
        "this run for each preset (hero: default and --fast), so the 'vs official' ratios are same-run",
    )
    ap.add_argument("--no-flops", action="store_true", help="skip the FLOP count and the matrix-product rate")
    ap.add_argument("--one", nargs=3, metavar=("PRESET", "PATH", "PRECISION"), help=argparse.SUPPRESS)
    ap.add_argument("--one-flops", metavar="PRESET", help=argparse.SUPPRESS)
    ap.add_argument("--one-gemm", metavar="PRECISION", help=argparse.SUPPRESS)
    return ap.parse_args(argv)


def _subprocess_json(args, extra: list[str], label: str, src=None) -> dict | None:
    """Run this script with ``extra`` flags in a fresh process; its last stdout line is JSON."""
    cmd = [sys.executable, __file__, "--device", args.device, "--threads", str(args.threads)]
    cmd += ["--repeats", str(args.repeats), *extra]
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    if src is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(Path(src) / "src"), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        env["SR_BENCH_CACHE"] = str(Path(src))  # its own straightforward reference
    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if res.returncode != 0:
        print(f"{label}: failed\n{res.stderr[-2000:]}", file=sys.stderr)
        return None
    return json.loads(res.stdout.strip().splitlines()[-1])


def _rows_to_run(args) -> list[tuple[str, str, str]]:
    if args.rows:
        return [tuple(r.split(":")) for r in args.rows.split(",")]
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
    return [(preset, path, prec) for preset in args.presets.split(",") for path, prec in paths]


def _measure_all(args, todo) -> tuple[list[dict], dict, dict]:
    """Network rows (and baseline-src rows), then the official rows, all in this run."""
    rows, base_rows, official = [], {}, {}
    for preset, path, prec in todo:
        label = f"{preset} {path} {prec}"
        if args.baseline_src:
            b = _subprocess_json(args, ["--one", preset, path, prec], label + " (baseline)", args.baseline_src)
            if b is not None:
                base_rows[(preset, path, prec)] = b
        r = _subprocess_json(args, ["--one", preset, path, prec], label)
        if r is not None:
            rows.append(r)
            print(f"  measured {label}: {r['latency_s']:.3f} s, CPU {r['cpu_s']:.2f} s", file=sys.stderr, flush=True)
    if args.official:
        for preset in dict.fromkeys(p for p, _, _ in todo if p == "hero"):  # the fixture holds hero weights
            for fast in (False, True):
                o = run_official(args.official, preset, fast, args.threads, args.repeats)
                if o is not None:
                    official[(preset, fast)] = o
    return rows, base_rows, official


def _machine_and_flops(args, todo) -> tuple[dict, dict]:
    if args.no_flops:
        return {}, {}
    flops = {}
    for preset in dict.fromkeys(p for p, _, _ in todo):
        f = _subprocess_json(args, ["--one-flops", preset], f"FLOP count {preset}")
        if f is not None:
            flops[preset] = f
    rates = {}
    for prec in dict.fromkeys(p for _, _, p in todo):
        g = _subprocess_json(args, ["--one-gemm", prec], f"matrix product rate {prec}")
        if g is not None:
            rates[prec] = g["gflops"]
    return flops, rates


def _row_gflop(f: dict | None, path: str) -> float | None:
    """The dense FLOP count of a row: streaming encodes 1 of the 8 views' matching features."""
    if not f:
        return None
    if path == "streaming":
        return f["gflop"] - f["parts_gflop"]["matching_model"] * 7 / 8
    return f["gflop"]


def _print_table(args, rows, base_rows, official, flops, rates) -> None:
    extra_h = " baseline latency (s) | baseline CPU s | speed-up vs baseline |" if base_rows else ""
    off_h = " vs official (same run) |" if official else ""
    print(
        "| model | path | precision | latency (s) | vs straightforward |" + off_h + " CPU s | GFLOP/s | % of matrix "
        f"product | load (1 min) | peak mem (GB) | max abs Δ log depth vs fp32 | argmax equal |{extra_h}"
    )
    print("|---" * (12 + bool(official)) + "|" + ("---|---|---|" if base_rows else ""))
    for r in rows:
        base = next((b for b in rows if b["preset"] == r["preset"] and b["path"] == "straightforward"), None)
        ratio = f"{base['latency_s'] / r['latency_s']:.2f}x faster" if base else "-"
        off = official.get((r["preset"], False))
        off_c = (f" **{r['latency_s'] / off['latency_s']:.2f}x** |" if off else " - |") if official else ""
        gf = _row_gflop(flops.get(r["preset"]), r["path"])
        rate = f"{gf / r['latency_s']:.0f}" if gf else "-"
        pct = f"{100 * gf / r['latency_s'] / rates[r['precision']]:.0f} %" if gf and rates.get(r["precision"]) else "-"
        extra = ""
        if base_rows:
            b = base_rows.get((r["preset"], r["path"], r["precision"]))
            extra = (
                f" {b['latency_s']:.3f} | {b['cpu_s']:.2f} | {b['latency_s'] / r['latency_s']:.2f}x wall, "
                f"{b['cpu_s'] / r['cpu_s']:.2f}x CPU |"
                if b
                else " - | - | - |"
            )
        mem_kind = "GPU alloc" if r["device"] == "cuda" else "RSS"
        print(
            f"| {r['preset']} | {r['path']} | {r['precision']} | {r['latency_s']:.3f} | {ratio} |{off_c} "
            f"{r['cpu_s']:.2f} | {rate} | {pct} | {r['load1']:.1f} | {r['peak_gb']:.2f} ({mem_kind}) "
            f"| {r['max_abs_dlogdepth']:.2e} | {100 * r['argmax_equal']:.2f} % |{extra}"
        )
    for (preset, fast), o in official.items():
        gf = flops.get(preset, {}).get("gflop")
        rate = f"{gf / o['latency_s']:.0f}" if gf else "-"
        pct = f"{100 * gf / o['latency_s'] / rates['fp32']:.0f} %" if gf and rates.get("fp32") else "-"
        print(
            f"| {preset} | official{' --fast' if fast else ''} | fp32 | {o['latency_s']:.3f} | - | 1.00x | - "
            f"| {rate} | {pct} | - | {o['peak_gb']:.2f} (RSS) | - | - |"
        )


def main(argv=None) -> int:
    args = _parse_args(argv)
    if args.one:
        print(json.dumps(run_one(*args.one, device=args.device, repeats=args.repeats, threads=args.threads)))
        return 0
    if args.one_flops:
        print(json.dumps(network_flops(args.one_flops)))
        return 0
    if args.one_gemm:
        print(json.dumps(gemm_rate(args.device, args.one_gemm, args.threads)))
        return 0
    todo = _rows_to_run(args)
    load_before = os.getloadavg()
    rows, base_rows, official = _measure_all(args, todo)
    flops, rates = _machine_and_flops(args, todo)
    import torch

    dev_name = torch.cuda.get_device_name(0) if args.device == "cuda" else f"CPU, {args.threads} threads"
    load_after = os.getloadavg()
    print(
        f"\nSimpleRecon depth latency, 512x384, 8 views, batch 1, {dev_name}, median of {args.repeats}; "
        f"load average (1/5/15 min) before {'/'.join(f'{x:.1f}' for x in load_before)}, "
        f"after {'/'.join(f'{x:.1f}' for x in load_after)}\n"
    )
    for preset, f in flops.items():
        parts = ", ".join(f"{k} {v:.1f}" for k, v in f["parts_gflop"].items())
        print(f"{preset}: {f['gflop']:.1f} GFLOP per forward ({parts})")
    for prec, g in rates.items():
        print(f"matrix product ({prec}, {args.device}, {args.threads} threads, n=2048/4096, best): {g:.0f} GFLOP/s")
    print(
        "\nCPU s: process CPU time of the forward (all threads); under load, wall time inflates but CPU time much "
        "less. GFLOP/s: the dense network's FLOP count over the latency; % of matrix product: that rate over the "
        "machine's measured matrix-product rate in the same precision.\n"
    )
    _print_table(args, rows, base_rows, official, flops, rates)
    if args.device == "cpu" and not official:
        print(
            f"\nOfficial implementation, measured earlier on a 2-core Intel Xeon (no AMX): hero {REFERENCE_CPU['hero']} s, "
            f"its fast path {REFERENCE_CPU['hero_fast_official']} s, dot-product {REFERENCE_CPU['dot_product']} s "
            "(pass --official to time it in this run)."
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
