"""Live mode on a clock (``live --realtime``): frames arrive at the capture's pace, the newest keyframe is
taken when depth is busy, older waiting ones are dropped and counted; lag and the mesh of the kept ones."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from simplerecon.cli import build_parser, main
from simplerecon.core.errors import UserError
from simplerecon.data.formats import load_scan
from simplerecon.model import load_model
from simplerecon.pipeline.engine import ReconstructionEngine
from simplerecon.pipeline.live import LiveReconstructor
from simplerecon.pipeline.realtime import RealtimeReplay, arrival_times, check_fps, replay_frames

COST_S = 1.0  # virtual seconds one depth prediction takes


class VirtualClock:
    """A clock that moves only when the replay sleeps or a depth prediction runs (``COST_S`` each), so
    arrivals, drops and lags are exact whatever the machine's load."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        assert dt >= 0
        self.t += dt

    def costly(self, predict):
        def run(*a, **kw):
            self.t += COST_S
            return predict(*a, **kw)

        return run


@pytest.fixture(scope="module")
def scan(tiny_scan_dir):
    return load_scan(tiny_scan_dir)


@pytest.fixture(scope="module")
def model(tiny_weights):
    return load_model(tiny_weights)


@pytest.fixture(scope="module")
def reference(scan, model):
    """Depth of every keyframe with sources when every frame is fed without a clock: {frame id: depth}."""
    live = LiveReconstructor(model, mesh_every=0)
    depth = {}
    for f in scan.frames:
        r = live.add_frame(
            lambda f=f: f.load_color(model.image_size)[0], f.K_at(model.image_size), f.world_T_cam, f.frame_id
        )
        if r.depth is not None:
            depth[r.frame_id] = r.depth
    live.finish()
    assert len(depth) >= 4
    return depth


def _virtual_replay(scan, model, fps: float):
    clock = VirtualClock()
    live = LiveReconstructor(model, mesh_every=0)
    live.engine.predict = clock.costly(live.engine.predict)
    results = {}
    frames, name = replay_frames(scan, model.image_size, fps)
    replay = RealtimeReplay(live, clock=clock, sleep=clock.sleep, on_frame=lambda r: results.setdefault(r.frame_id, r))
    stats = replay.run(frames, name)
    return live, stats, results


def test_slow_stream_keeps_every_keyframe(scan, model, reference):
    # a frame every 2 s, a prediction takes 1 s: depth is always free when a keyframe arrives
    live, stats, results = _virtual_replay(scan, model, fps=0.5)
    assert stats.clock == "0.5 fps" and stats.frames == len(scan.frames)
    assert stats.dropped == [] and stats.kept == list(reference)
    assert stats.lag_s == [COST_S] * len(reference)  # each waits only for its own prediction
    assert stats.stream_s == 2.0 * (len(scan.frames) - 1)
    assert live.n_predicted == len(reference) and live.n_dropped == 0
    live.finish()


def test_fast_stream_drops_the_older_waiting_keyframes(scan, model, reference):
    # 30 fps, 1 s per prediction: the whole stream (0.37 s) arrives during the first prediction
    live, stats, results = _virtual_replay(scan, model, fps=30)
    P = list(reference)
    assert stats.keyframes == len(P)
    assert stats.kept == [P[0], P[-1]]  # the first at once, then only the newest
    assert stats.dropped == P[1:-1] and live.n_dropped == len(P) - 2
    assert all(results[i].dropped and results[i].depth is None for i in stats.dropped)
    t = {f.frame_id: i / 30 for i, f in enumerate(scan.frames)}
    np.testing.assert_allclose(stats.lag_s, [COST_S, t[P[0]] + 2 * COST_S - t[P[-1]]])
    s = stats.summary()
    assert s["dropped"] == len(P) - 2 and s["dropped_ids"] == [str(i) for i in P[1:-1]]
    assert s["lag_s"]["p50"] <= s["lag_s"]["p95"] <= s["lag_s"]["max"] == pytest.approx(max(stats.lag_s))
    assert s["keyframes_per_s"] == pytest.approx(len(P) / stats.stream_s)
    # a kept keyframe has the same sources, hence the same depth, as without a clock
    for i in stats.kept:
        np.testing.assert_allclose(results[i].depth, reference[i], rtol=1e-4, atol=1e-4)
    mesh = live.finish()
    assert live.latency()["realtime"]["dropped"] == len(P) - 2
    # the mesh is the fusion of the kept keyframes only
    engine = ReconstructionEngine(model, live.config.fusion)
    for i in stats.kept:
        r = results[i]
        engine.fuse(i, r.depth, r.K, scan[scan.index_of(i)].world_T_cam, confidence=r.confidence)
    expected = engine.extract_mesh()
    assert len(mesh.faces) > 0
    np.testing.assert_array_equal(np.asarray(mesh.vertices), np.asarray(expected.vertices))


@pytest.mark.parametrize("workers", [1, 2])
def test_real_clock_counts_add_up(scan, model, reference, workers):
    live = LiveReconstructor(model, mesh_every=2, workers=workers)
    frames, name = replay_frames(scan, model.image_size, 1e6)  # all frames arrive within microseconds
    stats = RealtimeReplay(live).run(frames, name)
    live.finish()
    P = list(reference)
    assert stats.keyframes == len(P) and sorted(stats.kept + stats.dropped, key=P.index) == P
    assert stats.kept[-1] == P[-1]  # the newest is never dropped
    assert len(stats.dropped) >= len(P) - 1 - workers  # the rest arrived while the first ones were predicted
    assert live.n_predicted == len(stats.kept) and live.n_dropped == len(stats.dropped)
    lag = stats.summary()["lag_s"]
    assert lag["n"] == len(stats.kept)
    assert all(math.isfinite(v) and v > 0 for v in stats.lag_s)
    assert lag["p50"] <= lag["p95"] <= lag["max"]


def test_real_clock_with_waits(scan, model, reference):
    # 200 fps: frames keep arriving while two workers predict; whatever the timing, the counts add up
    live = LiveReconstructor(model, mesh_every=0, workers=2)
    frames, name = replay_frames(scan, model.image_size, 200)
    stats = RealtimeReplay(live).run(frames, name)
    live.finish()
    assert stats.frames == len(scan.frames) and len(stats.kept) + len(stats.dropped) == len(reference)
    assert stats.wall_s >= stats.stream_s == pytest.approx((len(scan.frames) - 1) / 200)


def test_arrival_times_use_timestamps_where_the_format_has_them(scan):
    t, clock = arrival_times(scan, 10)
    assert clock == "10 fps"
    np.testing.assert_allclose(t, np.arange(len(scan.frames)) / 10)
    # frames missing from the capture keep their time (index counts them)
    gappy = dataclasses.replace(scan, frames=[dataclasses.replace(f, index=2 * i) for i, f in enumerate(scan.frames)])
    np.testing.assert_allclose(arrival_times(gappy, 10)[0], 2 * np.arange(len(scan.frames)) / 10)
    stamps = [1305031102.175 + 0.05 * i + 0.01 * (i % 2) for i in range(len(scan.frames))]
    tum = dataclasses.replace(
        scan, format="tum", frames=[dataclasses.replace(f, frame_id=f"{s:.6f}") for f, s in zip(scan.frames, stamps)]
    )
    t, clock = arrival_times(tum, 10)
    assert clock == "timestamps"
    np.testing.assert_allclose(t, np.array(stamps) - stamps[0], atol=1e-6)


@pytest.mark.parametrize("bad", [0, -5, "nan", "inf", "fast"])
def test_fps_must_be_positive(bad):
    with pytest.raises(UserError, match="--realtime FPS must be a positive number"):
        check_fps(bad)


def test_live_cli_realtime(tiny_scan_dir, tiny_weights, tmp_path, capsys):
    out = tmp_path / "live"
    argv = ["live", str(tiny_scan_dir), "--out", str(out), "--weights", str(tiny_weights), "--realtime", "1e6"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "real time (1e+06 fps)" in text and "lag p50" in text and "dropped keyframes:" in text
    lat = json.loads((out / "latency.json").read_text())
    rt = lat["realtime"]
    assert rt["warm_up_s"] > 0 and lat["depth"]["n"] == lat["predicted"] == rt["kept"]  # warm-up not timed
    assert rt["dropped"] == len(rt["dropped_ids"]) > 0 and rt["kept"] + rt["dropped"] == rt["keyframes"]
    assert rt["lag_s"]["p50"] <= rt["lag_s"]["p95"] <= rt["lag_s"]["max"]
    assert (out / "mesh.ply").stat().st_size > 0


def test_live_cli_realtime_default_fps():
    assert build_parser().parse_args(["live", "scan", "--realtime"]).realtime == "30"
    assert build_parser().parse_args(["live", "scan"]).realtime is None


def test_live_cli_realtime_bad_fps_before_loading(tmp_path, capsys):
    assert main(["live", str(tmp_path / "missing"), "--realtime", "0"]) == 2
    assert "--realtime FPS must be a positive number" in capsys.readouterr().err
