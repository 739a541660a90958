"""Synthetic scans: the GL frame that never finished (issue 38), the watchdog and the scan's summary."""

from __future__ import annotations

import numpy as np
import pytest

import simplerecon.data.synthetic as synth
from simplerecon import load_scan
from simplerecon.data.synthetic import SynthConfig, generate_scan
from simplerecon.data.synthetic.render import available_backends
from simplerecon.data.synthetic.writer import SUMMARY_NAME, frame_done, read_summary


def test_edge_on_board_path_renders_every_frame_in_gl(tmp_path):
    """Issue 38: seed 5, 60 frames, 640x480. The eye of frame 59 lies 3 mm from the plane of a
    bookcase board's underside, whose helper pixels sent llvmpipe's unbounded anisotropic sampler
    into a loop the watchdog cut after 120 s. With the shader's own bounded filter the path renders
    in GL: the summary lists no frame as ray cast (a stuck frame would be ray cast after ~5 s)."""
    if "gl" not in available_backends():
        pytest.skip("no EGL context")
    cfg = SynthConfig(5, 60, 640, 480)
    sc = synth._Scene(cfg, need_renderer=False)
    m, eye = sc.room.mesh, sc.poses[59][:3, 3]
    gap = np.abs(((eye - m.pos[0::3]) * m.normal[0::3]).sum(1))  # eye to the plane of every triangle (m)
    assert gap.min() < 0.005  # the degenerate, edge-on view that stalled llvmpipe

    d = generate_scan(tmp_path, seed=5, n_frames=60, width=640, height=480, workers=1, backend="gl")
    summary = read_summary(d)
    assert summary == {"frames": 60, "renderer": "gl", "renderer_note": "", "raycast_frames": []}
    assert all(frame_done(d, i) for i in range(60))
    # the edge-on frame has the exact depth of a ray cast of the same pose
    ray = synth._Scene(SynthConfig(5, 60, 640, 480, backend="raycast"))
    _, ref, _ = ray.frame(59)
    got, _ = load_scan(d)[59].load_depth()
    ok = np.isfinite(got) & np.isfinite(ref)
    assert ok.mean() > 0.99 and np.median(np.abs(got[ok] - ref[ok])) < 0.001


def test_watchdog_limit_follows_the_frames_measured():
    w = synth._Watch()
    assert w.limit() == (synth.STALL_SECONDS, 0.0)  # nothing timed yet: the start-up allowance
    w.frame_s = [0.1, 0.2, 0.3]
    assert w.limit() == (synth.MIN_STALL_SECONDS, pytest.approx(0.2))  # 20 x 0.2 s is under the floor
    w.frame_s = [1.0, 1.5, 2.0, 30.0]
    assert w.limit() == (pytest.approx(synth.STALL_FACTOR * 1.75), pytest.approx(1.75))  # median, not mean


def test_watchdog_times_frames_not_set_up_and_ignores_finished_tasks():
    w = synth._Watch(frame_s=[0.1] * 5)
    w.take((0, "start"), finished=set())
    w.take((1, "start"), finished=set())
    w.take((1, "ready", "gl", ""), finished=set())
    w.take((2, "frame", 7, 0.1), finished={2})  # arrived after task 2's result: no longer running
    assert set(w.since) == {0, 1} and w.stage == {0: "setup", 1: "frame"} and len(w.frame_s) == 5
    w.since = {k: t - 10.0 for k, t in w.since.items()}  # both have waited 10 s
    stuck = w.stuck()
    assert list(stuck) == [1]  # a frame over 5 s is stuck; a scene set-up gets STALL_SECONDS
    assert stuck[1].stage == "frame" and stuck[1].backend == "gl" and stuck[1].limit_s == synth.MIN_STALL_SECONDS
    assert 10.0 <= stuck[1].waited_s < 11.0


def test_a_stuck_frame_is_ray_cast_after_the_adaptive_limit_and_summarised(tmp_path, monkeypatch):
    """A worker that hangs on frame 2 (test hook) is stopped after max(MIN_STALL_SECONDS, 20 x the
    median frame time), not after STALL_SECONDS; the summary says which frame was ray cast and why,
    and keeps saying so when the finished scan is run again."""
    monkeypatch.setenv("_SIMPLERECON_SYNTH_STALL", "11:2")
    monkeypatch.setattr(synth, "STALL_SECONDS", 600.0)  # the old fixed limit would fail the test's timeout
    monkeypatch.setattr(synth, "MIN_STALL_SECONDS", 2.0)
    monkeypatch.setattr(synth, "IN_PROCESS_FRAMES", 0)  # use the worker processes even for 5 frames
    done = []
    d = generate_scan(tmp_path, seed=11, n_frames=5, width=64, height=48, progress=done.append)
    assert all(frame_done(d, i) for i in range(5)) and sum(done) == 5
    summary = read_summary(d)
    assert summary["frames"] == 5 and summary["renderer"] in ("gl", "raycast")
    (rec,) = summary["raycast_frames"]
    assert rec["frame"] == 2 and rec["cause"] == "frame-stall" and "did not finish within" in rec["detail"]
    assert 0 < rec["median_frame_s"] < 1.0  # frames 0 and 1 were timed
    assert rec["limit_s"] == pytest.approx(max(2.0, synth.STALL_FACTOR * rec["median_frame_s"]), abs=0.01)
    assert rec["limit_s"] <= rec["waited_s"] < rec["limit_s"] + 5.0  # stopped at the limit (0.5 s polls)
    # resume of the finished scan: nothing is rendered, the record stays
    monkeypatch.delenv("_SIMPLERECON_SYNTH_STALL")
    (d / f"{d.name}.txt").unlink()
    generate_scan(tmp_path, seed=11, n_frames=5, width=64, height=48)
    assert read_summary(d) == summary
    # the ray-cast frame has the same depth as the GL render of the same pose
    monkeypatch.setattr(synth, "IN_PROCESS_FRAMES", 32)
    ref = generate_scan(tmp_path / "ref", seed=11, n_frames=5, width=64, height=48)
    a, _ = load_scan(d)[2].load_depth()
    b, _ = load_scan(ref)[2].load_depth()
    ok = np.isfinite(a) & np.isfinite(b)
    assert ok.mean() > 0.95 and np.median(np.abs(a[ok] - b[ok])) < 0.002


def test_summary_says_why_a_scan_is_ray_cast(tmp_path):
    d = generate_scan(tmp_path, seed=4, n_frames=2, width=32, height=24, backend="raycast")
    assert read_summary(d) == {"frames": 2, "renderer": "raycast", "renderer_note": "requested", "raycast_frames": []}
    assert (d / SUMMARY_NAME).read_text().startswith("{")
