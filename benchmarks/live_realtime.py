"""Live mode in real time: keyframe lag and dropped keyframes of a handheld walk replayed at 30 fps, by camera speed.

A 640x480 synthetic room (seed 3, the generator's room, renderer and camera effects) is rendered along its
handheld walk resampled to a constant 1 cm per frame, which is 0.3 m/s at 30 fps. The view direction is the
walk's, smoothed over ``--smooth`` metres of path (0.5: a steady sweep of about 7°/s at 0.3 m/s), with the
generator's hand roll and shake per frame. That gives about 3 keyframes per second at 0.3 m/s, as a real
handheld capture (2.5 per second). The same walk at k x 0.3 m/s is every k-th frame, still at 30 fps, so every
speed sees nearly the same keyframes, only sooner. Each speed is replayed through
:class:`simplerecon.pipeline.realtime.RealtimeReplay` (frames arrive on the clock; when depth is busy the
newest keyframe is taken and older waiting ones are dropped) with the shipped model, after a warm-up.

Columns: camera speed (m/s) and turn rate (°/s, mean), frames, stream seconds, keyframes per second asked,
kept and dropped keyframes, keyframe lag p50 / p95 / max (arrival to fused, seconds), the depth step's p50
(milliseconds per keyframe on one worker: it shows the load the machine was under) and whether it keeps up
(p95 lag under 1 s, no keyframe dropped). ``--repeats N``: the cases take turns N times and each row is the run
with the median p95 lag. ``--scan DIR`` adds a row for a real capture at its own clock (its
timestamps, else ``--fps``), for example the DeepVideoMVS HoloLens sample, and lists its dropped keyframes.

``--memory N``: N frames (e.g. 10,000) at 0.3 m/s, walking the rendered frames forwards and backwards
(unique frame ids), with the RSS before the replay (model loaded) and every ``--every`` frames; flat means no growth.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/live_realtime.py [--frames 300] [--speeds 0.3,0.6,0.9,1.2,1.5]
        [--workers 2 --threads 2] [--repeats 3] [--scan sample-data/hololens-dataset/000] [--memory 10000]

The rendered walk is cached in ``--cache`` (default ``~/.cache/simplerecon/bench/live_realtime``).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch: busy-waiting threads are 10-30x slower under load

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.ndimage import gaussian_filter1d

from simplerecon import load_scan
from simplerecon.core.paths import user_cache_dir
from simplerecon.core.runtime import tune_cpu_allocator
from simplerecon.core.tables import format_table
from simplerecon.pipeline.live import LiveReconstructor
from simplerecon.pipeline.realtime import RealtimeReplay, ReplayFrame, replay_frames
from simplerecon.pipeline.weights import load_pipeline_model

STEP_M = 0.01  # camera path per frame of the rendered walk (m): 0.3 m/s at 30 fps
SHOW_DROPPED = 20  # dropped keyframe ids printed for a real capture


def rss_mb() -> float:
    """Current resident set size of this process, MB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def walk_poses(base_44: np.ndarray, n_frames: int, step_m: float, smooth_m: float, seed: int) -> np.ndarray:
    """``world_T_cam`` [n_frames, 4, 4]: the walk ``base_44`` resampled to ``step_m`` metres per frame, its
    view direction smoothed over ``smooth_m`` metres of path, with the generator's hand roll and shake."""
    from simplerecon.data.synthetic.trajectory import _handheld_poses  # the walk's own roll and shake

    pos = base_44[:, :3, 3]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))])
    if arc[-1] < (n_frames - 1) * step_m:
        raise SystemExit(f"the rendered walk is {arc[-1]:.1f} m, {n_frames} frames of {step_m} m need more")
    s = np.arange(n_frames) * step_m
    P = np.stack([np.interp(s, arc, pos[:, k]) for k in range(3)], 1)
    F = np.stack([np.interp(s, arc, base_44[:, k, 2]) for k in range(3)], 1)  # camera z = view direction
    if smooth_m > 0:
        F = gaussian_filter1d(F, smooth_m / step_m, axis=0, mode="nearest")
    F /= np.linalg.norm(F, axis=1, keepdims=True)
    return _handheld_poses(P, F, np.random.default_rng([seed, 21]))


def render_walk(root: Path, n_frames: int, seed: int, size: tuple[int, int], smooth_m: float) -> Path:
    """Render the walk (cached: a folder with the same settings is reused); returns the scan folder."""
    from simplerecon.data.synthetic import SynthConfig, _Scene  # the generator's scene, with our own poses
    from simplerecon.data.synthetic.writer import frame_done, write_frame, write_intrinsics, write_metadata

    settings = {"n_frames": n_frames, "seed": seed, "size": list(size), "smooth_m": smooth_m, "step_m": STEP_M}
    scene_dir = root / f"walk_{seed}_{size[0]}x{size[1]}_{n_frames}_{smooth_m:g}"
    stamp = scene_dir / "walk.json"
    if stamp.is_file() and json.loads(stamp.read_text()) == settings:
        return scene_dir
    # the generator's walk covers 1-3 cm a frame; 2x the frames leaves room for any 1 cm resampling
    sc = _Scene(SynthConfig(seed, 2 * n_frames, size[0], size[1]).validate())
    sc.poses = walk_poses(sc.poses, n_frames, STEP_M, smooth_m, seed)
    (scene_dir / "sensor_data").mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    for i in range(n_frames):
        if not frame_done(scene_dir, i):
            colour, depth, pose = sc.frame(i)
            write_frame(scene_dir, i, colour, depth, pose, sc.jpeg_quality(i))
        if (i + 1) % 50 == 0:
            print(f"  rendered {i + 1}/{n_frames} frames ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    sc.renderer.close()
    write_intrinsics(scene_dir, sc.K)
    write_metadata(scene_dir, sc.K, size[0], size[1], n_frames, "synthetic walk")
    stamp.write_text(json.dumps(settings))
    return scene_dir


def motion(poses: list[np.ndarray], stream_s: float) -> tuple[float, float]:
    """Mean camera speed (m/s) and turn rate (°/s) of consecutive poses over ``stream_s`` seconds."""
    T = np.asarray([p for p in poses if p is not None], np.float64)
    if len(T) < 2 or stream_s <= 0:
        return math.nan, math.nan
    dist = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1).sum()
    R = np.einsum("nji,njk->nik", T[:-1, :3, :3], T[1:, :3, :3])  # relative rotations
    ang = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))).sum()
    return float(dist / stream_s), float(ang / stream_s)


def replay(model, frames: list[ReplayFrame], clock: str, workers: int, threads: int, on_frame=None):
    """One real-time replay after a warm-up; returns (stats, live)."""
    torch.set_num_threads(max(1, threads // workers))  # each worker its share of the cores, as the CLI does
    live = LiveReconstructor(model, workers=workers)
    stats = RealtimeReplay(live, on_frame=on_frame).run(frames, clock, warm_up=True)
    live.finish()
    return stats, live


def row(label: str, stats, live, speed: float, turn: float) -> dict:
    s = stats.summary()
    depth = live.latency()["depth"]
    lag = s["lag_s"]
    fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    keeps = lag["n"] > 0 and lag["p95"] < 1.0 and not s["dropped"]
    return {
        "replay": label,
        "camera m/s": f"{speed:.2f}",
        "turn °/s": f"{turn:.0f}",
        "frames": s["frames"],
        "stream s": f"{s['stream_s']:.1f}",
        "keyframes/s asked": fmt(s["keyframes_per_s"]),
        "kept": s["kept"],
        "dropped": s["dropped"],
        "lag p50 s": fmt(lag["p50"]),
        "lag p95 s": fmt(lag["p95"]),
        "lag max s": fmt(lag["max"]),
        "depth p50 ms": "-" if depth["p50_ms"] is None else f"{depth['p50_ms']:.0f}",
        "keeps up": "yes" if keeps else "no",
    }


def speed_cases(model, scan, speeds: list[float], fps: float) -> list[tuple[str, list[ReplayFrame], str]]:
    """(label, frames, clock) per camera speed: every k-th rendered frame (k = speed / 0.3 m/s) at ``fps``."""
    all_frames, _ = replay_frames(scan, model.image_size, fps)
    cases = []
    for v in speeds:
        k = round(v / (STEP_M * fps))
        if k < 1 or abs(k * STEP_M * fps - v) > 1e-6:
            raise SystemExit(
                f"--speeds: {v} m/s is not a multiple of {STEP_M * fps:g} m/s (1 cm a frame at {fps:g} fps)"
            )
        frames = [
            ReplayFrame(j / fps, f.image, f.K, f.world_T_cam, f"{j}", 1, f.resample)
            for j, f in enumerate(all_frames[::k])
        ]
        cases.append((f"walk {v:g} m/s", frames, f"{fps:g} fps"))
    return cases


def table(model, cases, workers: int, threads: int, repeats: int) -> tuple[list[dict], dict]:
    """One row per case, the run with the median p95 lag of ``repeats`` (cases take turns, so a burst of
    load hits all of them); also {label: that run's stats}."""
    runs: dict[str, list] = {label: [] for label, _, _ in cases}
    for _ in range(repeats):
        for label, frames, clock in cases:
            stats, live = replay(model, frames, clock, workers, threads)
            speed, turn = motion([f.world_T_cam for f in frames], stats.stream_s)
            p95 = stats.summary()["lag_s"]["p95"]
            runs[label].append((math.inf if p95 is None else p95, row(label, stats, live, speed, turn), stats))
            print(f"  {runs[label][-1][1]}", file=sys.stderr, flush=True)
    picked = {label: sorted(rs, key=lambda r: r[0])[len(rs) // 2] for label, rs in runs.items()}
    return [r[1] for r in picked.values()], {label: r[2] for label, r in picked.items()}


def memory(model, scan, n: int, fps: float, workers: int, threads: int, every: int) -> list[dict]:
    """RSS every ``every`` frames over ``n`` frames (at ``fps``) walking the rendered frames back and forth."""
    base, _ = replay_frames(scan, model.image_size, fps)
    order = list(range(len(base))) + list(range(len(base) - 2, 0, -1))
    frames = (
        ReplayFrame(i / fps, base[j].image, base[j].K, base[j].world_T_cam, f"{i}:{j}", 1, base[j].resample)
        for i, j in ((i, order[i % len(order)]) for i in range(n))
    )
    rows, count = [{"frames": 0, "RSS MB": f"{rss_mb():.0f}"}], [0]

    def sample(_r) -> None:
        count[0] += 1
        if count[0] % every == 0:
            rows.append({"frames": count[0], "RSS MB": f"{rss_mb():.0f}"})
            print(f"  {rows[-1]}", file=sys.stderr, flush=True)

    stats, _ = replay(model, frames, f"{fps:g} fps", workers, threads, on_frame=sample)
    s = stats.summary()
    print(f"  {s['keyframes']} keyframes, {s['kept']} kept, {s['dropped']} dropped, lag {s['lag_s']}", file=sys.stderr)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None, help="weights (default: the shipped model)")
    ap.add_argument("--frames", type=int, default=300, help="rendered frames: 1 cm each (300: 10 s at 0.3 m/s)")
    ap.add_argument("--speeds", default="0.3,0.6,0.9,1.2,1.5", help="camera speeds, m/s (multiples of 0.3)")
    ap.add_argument("--fps", type=float, default=30.0, help="camera frame rate (a scan without timestamps too)")
    ap.add_argument("--smooth", type=float, default=0.5, help="view direction smoothed over this much path (m)")
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--workers", type=int, default=2, help="depth workers (--threads are split between them)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=1, help="runs per row (the median by p95 lag is shown)")
    ap.add_argument("--scan", default=None, help="also replay this capture at its own clock")
    ap.add_argument("--memory", type=int, default=0, metavar="N", help="stream N frames and report RSS instead")
    ap.add_argument("--every", type=int, default=1000, help="memory run: RSS every N frames")
    ap.add_argument("--cache", default=None, help="folder of the rendered walk")
    args = ap.parse_args(argv)
    tune_cpu_allocator()
    model = load_pipeline_model(args.weights, "cpu")
    size = tuple(int(v) for v in args.size.split("x"))
    root = Path(args.cache) if args.cache else user_cache_dir("bench", "live_realtime")
    scan = load_scan(render_walk(root, args.frames, 3, size, args.smooth))
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), "CPU")
    load = os.getloadavg()
    if args.memory:
        rows = memory(model, scan, args.memory, args.fps, args.workers, args.threads, args.every)
        title = f"{args.memory} frames at {STEP_M * args.fps:g} m/s"
    else:
        cases = speed_cases(model, scan, [float(v) for v in args.speeds.split(",")], args.fps)
        if args.scan:
            real = load_scan(args.scan)
            frames, clock = replay_frames(real, model.image_size, args.fps)
            cases.append((f"{real.name} ({clock})", frames, clock))
        rows, stats = table(model, cases, args.workers, args.threads, args.repeats)
        title = f"{args.frames}-frame walk at {args.fps:g} fps, median of {args.repeats} by p95 lag"
        if args.scan:
            dropped = stats[cases[-1][0]].dropped
            ids = ", ".join(map(str, dropped[:SHOW_DROPPED])) + (" ..." if len(dropped) > SHOW_DROPPED else "")
            print(f"{real.name}: {len(dropped)} keyframes dropped: {ids or 'none'}\n")
    print(
        f"live --realtime, {model.config.name} {model.image_size[0]}x{model.image_size[1]}, {title}, {size[0]}x{size[1]}, "
        f"{args.workers} workers x {max(1, args.threads // args.workers)} threads; {cpu}, {os.cpu_count()} cores; "
        f"load average before {load[0]:.1f}, after {os.getloadavg()[0]:.1f}\n"
    )
    print(format_table(rows, markdown=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
