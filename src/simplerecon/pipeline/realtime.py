"""Real-time replay: a capture's frames arrive on a clock, and the live reconstructor keeps up or drops keyframes.

>>> frames = replay_frames(scan, live.size, fps=30)          # arrival times from the capture
>>> stats = RealtimeReplay(live).run(frames)                  # sleeps until each arrival
>>> stats.summary()["lag_s"]                                  # {"n", "p50", "p95", "max"} seconds

**Clock.** Frame i arrives ``t_i - t_0`` seconds after the start: ``t_i`` is the capture's own timestamp where
the format has one per frame (TUM RGB-D and ARKitScenes name frames by their timestamp in seconds), else
``index_i / fps``, where ``index`` counts the frames missing from the capture too (ScanNet frame numbers), so a
gap keeps its time. Nothing arrives early; the loop sleeps (``time.sleep``, no busy wait) until the next
arrival, or waits on the depth worker in flight.

**Loop** (:class:`RealtimeReplay`). Every frame that has arrived gets the keyframe decision, in capture order,
as a camera thread would (pose only, microseconds, so it never falls behind): the keyframes, and their sources,
are exactly those of ``live`` without a clock. A keyframe with sources then waits in a queue of one: when the
reconstructor is free (one worker: it has returned; ``workers`` N: fewer than N in flight) it takes the newest
waiting keyframe; a keyframe still waiting when a newer one arrives is **dropped** (counted, its id kept).

**Definitions.** A *dropped keyframe* is a keyframe the selector chose from the poses whose depth was never
predicted because a newer keyframe arrived first; its image still arrived, so it stays a possible source of
later keyframes (a kept keyframe gets the same sources, and so the same depth, as without a clock). A *kept*
keyframe is predicted and fused; the mesh is made from the kept ones only. *Keyframe lag* is the time from a
kept keyframe's arrival to the reconstructor handing it back fused into the TSDF (seconds): time waiting for
the reconstructor, decoding, depth, fusion and a mesh update that falls to it. The first keyframe (no sources,
so no depth in any mode) is neither kept nor dropped.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Hashable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from simplerecon.core.errors import ScanError, UserError

if TYPE_CHECKING:  # the live reconstructor and scans load torch; this module is imported by the CLI before it
    from simplerecon.data.scan import Scan
    from simplerecon.pipeline.live import LiveFrameResult, LiveReconstructor

__all__ = [
    "DEFAULT_FPS",
    "TIMESTAMP_FORMATS",
    "RealtimeReplay",
    "RealtimeStats",
    "ReplayFrame",
    "arrival_times",
    "check_fps",
    "replay_frames",
]

#: Frame rate of a capture without timestamps (frames per second).
DEFAULT_FPS = 30.0
#: Formats whose frame ids are capture timestamps in seconds.
TIMESTAMP_FORMATS = ("tum", "arkitscenes")


def check_fps(fps: float) -> float:
    """``fps`` as a float; :class:`UserError` unless it is a finite number > 0 (frames per second)."""
    try:
        v = float(fps)
    except (TypeError, ValueError):
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise UserError(f"--realtime FPS must be a positive number of frames per second, got {fps!r}")
    return v


def arrival_times(scan: Scan, fps: float = DEFAULT_FPS) -> tuple[np.ndarray, str]:
    """Arrival time of each frame of ``scan`` (float64 [N] seconds from the first) and the clock used:
    ``"timestamps"`` (the capture's own, :data:`TIMESTAMP_FORMATS`) or ``"<fps> fps"`` (``index / fps``)."""
    fps = check_fps(fps)
    if scan.format in TIMESTAMP_FORMATS and scan.frames:
        try:
            t = np.array([float(f.frame_id) for f in scan.frames], np.float64)
        except ValueError:
            t = None
        if t is not None and np.isfinite(t).all() and (np.diff(t) >= 0).all():
            return t - t[0], "timestamps"
    idx = np.array([i if f.index is None else f.index for i, f in enumerate(scan.frames)], np.float64)
    if len(idx) and not (np.diff(idx) >= 0).all():  # indices out of order say nothing about time
        idx = np.arange(len(idx), dtype=np.float64)
    return (idx - (idx[0] if len(idx) else 0.0)) / fps, f"{fps:g} fps"


@dataclass
class ReplayFrame:
    """One frame of a replay: when it arrives (seconds from the start) and what
    :meth:`LiveReconstructor.decide` takes (image or a function returning it, K [3, 3] at that size,
    4×4 camera-to-world or None, id, capture frames since the previous one, resize filter)."""

    arrival_s: float
    image: np.ndarray | Callable[[], np.ndarray]
    K: np.ndarray
    world_T_cam: np.ndarray | None
    frame_id: Hashable
    gap: int = 1
    resample: str = "bilinear"


def replay_frames(scan: Scan, size: tuple[int, int], fps: float = DEFAULT_FPS) -> tuple[list[ReplayFrame], str]:
    """The frames of ``scan`` with their arrival times (:func:`arrival_times`) and the clock's name. Images
    are loaded at the network input ``size`` = (width, height) with the scan's own filter, only when used."""
    times, clock = arrival_times(scan, fps)
    frames, prev = [], None
    for i, (t, f) in enumerate(zip(times, scan.frames)):
        idx = f.index if f.index is not None else i
        gap = 1 if prev is None else max(1, idx - prev)
        prev = idx
        load = lambda f=f: f.load_color(size)[0]  # noqa: E731 - one closure per frame, bound now
        frames.append(ReplayFrame(float(t), load, f.K_at(size), f.world_T_cam, f.frame_id, gap, f.color_resample))
    return frames, clock


def _lag_summary(lags_s: Sequence[float]) -> dict[str, Any]:
    a = np.asarray(lags_s, np.float64)
    if not a.size:
        return {"n": 0, "p50": None, "p95": None, "max": None}
    return {
        "n": int(a.size),
        "p50": float(np.percentile(a, 50)),
        "p95": float(np.percentile(a, 95)),
        "max": float(a.max()),
    }


@dataclass
class RealtimeStats:
    """What a real-time replay did (times in seconds; see the module docstring for the definitions)."""

    clock: str = ""
    frames: int = 0
    stream_s: float = 0.0  # arrival time of the last frame
    wall_s: float = 0.0  # from the start to the last keyframe fused
    keyframes: int = 0  # keyframes with sources: those that ask for depth
    kept: list[Hashable] = field(default_factory=list)
    dropped: list[Hashable] = field(default_factory=list)
    lag_s: list[float] = field(default_factory=list)  # of the kept keyframes, in the order fused
    unreadable: int = 0  # keyframes skipped because their image could not be read
    warm_up_s: float = 0.0  # the throw-away prediction before the clock started (not in the lag)

    @property
    def keyframes_per_s(self) -> float | None:
        """Keyframes per second the stream asks for (keyframes with sources / stream length)."""
        return self.keyframes / self.stream_s if self.stream_s > 0 else None

    def summary(self) -> dict[str, Any]:
        """JSON-ready: clock, counts, keyframes/s asked, lag p50 / p95 / max and the dropped keyframes' ids."""
        return {
            "clock": self.clock,
            "frames": self.frames,
            "stream_s": self.stream_s,
            "wall_s": self.wall_s,
            "keyframes": self.keyframes,
            "keyframes_per_s": self.keyframes_per_s,
            "kept": len(self.kept),
            "dropped": len(self.dropped),
            "unreadable": self.unreadable,
            "warm_up_s": self.warm_up_s,
            "lag_s": _lag_summary(self.lag_s),
            "dropped_ids": [str(i) for i in self.dropped],
        }

    def line(self) -> str:
        """One line for the end of a run."""
        lag = _lag_summary(self.lag_s)
        rate = self.keyframes_per_s
        asked = f"{rate:.2f} keyframes/s asked" if rate is not None else "no keyframes asked"
        lags = (
            "no keyframe fused"
            if not lag["n"]
            else f"lag p50 {lag['p50']:.2f} s, p95 {lag['p95']:.2f} s, max {lag['max']:.2f} s"
        )
        return (
            f"real time ({self.clock}): {self.stream_s:.1f} s of stream, {asked}; {len(self.kept)} kept, "
            f"{len(self.dropped)} dropped; keyframe {lags}"
        )


class RealtimeReplay:
    """Feeds :class:`ReplayFrame` objects to a :class:`~simplerecon.pipeline.live.LiveReconstructor` on a clock
    (see the module docstring for the loop and the definitions).

    Args:
        live: the reconstructor (any number of ``workers``); :meth:`run` leaves it open (call ``finish``).
        clock: monotonic seconds (``time.perf_counter``); a test may pass a virtual clock.
        sleep: waits that many seconds (``time.sleep``); with a virtual clock it advances it.
        on_frame: called with each frame's result after its keyframe decision (a progress bar).
    """

    def __init__(
        self,
        live: LiveReconstructor,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
        on_frame: Callable[[LiveFrameResult], None] | None = None,
    ) -> None:
        self.live = live
        self.clock = clock
        self.sleep = sleep
        self.on_frame = on_frame
        self._start = 0.0
        self._arrival: dict[int, float] = {}  # id(result) -> arrival (s) of the keyframes submitted, not fused

    def _now(self) -> float:
        return self.clock() - self._start

    def run(self, frames: Iterable[ReplayFrame], clock_name: str = "", warm_up: bool = False) -> RealtimeStats:
        """Replay ``frames`` (in arrival order) in real time; returns once the last kept keyframe is fused.
        ``warm_up``: first a throw-away prediction on the first frame (:meth:`LiveReconstructor.warm_up`),
        before the clock starts, as an app warms its network before its camera runs."""
        stats = RealtimeStats(clock=clock_name)
        it = iter(frames)
        nxt = next(it, None)
        if warm_up and nxt is not None and nxt.world_T_cam is not None and np.isfinite(nxt.world_T_cam).all():
            stats.warm_up_s = self.live.warm_up(nxt.image, nxt.K, nxt.world_T_cam, nxt.resample)
        self._start, self._arrival = self.clock(), {}
        waiting: tuple[LiveFrameResult, float] | None = None  # the newest keyframe not yet taken
        while True:
            nxt, waiting = self._decide_arrived(nxt, it, waiting, stats)
            if self.live.in_flight:
                self._record(self.live.wait(0), stats)  # fuse what the workers finished meanwhile
            if waiting is not None and not self.live.busy:
                self._submit(*waiting, stats)
                waiting = None
                continue  # frames arrived while it was predicted (one worker): decide them first
            if nxt is None and waiting is None and not self.live.in_flight:
                break
            # nothing to do before the next arrival or the oldest worker finishing: wait for either
            timeout = None if nxt is None else max(0.0, nxt.arrival_s - self._now())
            if self.live.in_flight:
                self._record(self.live.wait(timeout), stats)
            elif timeout:
                self.sleep(timeout)
        stats.wall_s = self._now()
        self.live.realtime = stats.summary()  # goes into the reconstructor's latency.json
        return stats

    def _decide_arrived(
        self, nxt: ReplayFrame | None, it, waiting: tuple[LiveFrameResult, float] | None, stats: RealtimeStats
    ) -> tuple[ReplayFrame | None, tuple[LiveFrameResult, float] | None]:
        """The keyframe decision for every frame arrived by now; a newer keyframe replaces (drops) the one
        waiting. Returns the next frame still to arrive and the keyframe waiting."""
        now = self._now()
        while nxt is not None and nxt.arrival_s <= now:
            r = self.live.decide(nxt.image, nxt.K, nxt.world_T_cam, nxt.frame_id, nxt.gap, nxt.resample)
            stats.frames += 1
            stats.stream_s = nxt.arrival_s
            if r.needs_depth:
                stats.keyframes += 1
                if waiting is not None:
                    self.live.drop(waiting[0])
                    stats.dropped.append(waiting[0].frame_id)
                waiting = (r, nxt.arrival_s)
            if self.on_frame is not None:
                self.on_frame(r)
            nxt = next(it, None)
        return nxt, waiting

    def _submit(self, r: LiveFrameResult, arrival_s: float, stats: RealtimeStats) -> None:
        """Hand the waiting keyframe to the reconstructor; one whose image cannot be read is skipped."""
        self._arrival[id(r)] = arrival_s
        try:
            done = self.live.submit(r)
        except ScanError as e:
            done = []
            warnings.warn(f"frame {r.frame_id} skipped: {e}", stacklevel=3)
        if not r.pending and r.depth is None:  # unreadable, or no readable source
            self._arrival.pop(id(r), None)
            stats.unreadable += 1
        self._record(done, stats)

    def _record(self, done: list[LiveFrameResult], stats: RealtimeStats) -> None:
        """Note the lag of keyframes just fused (now minus their arrival)."""
        now = self._now()
        for r in done:
            stats.kept.append(r.frame_id)
            stats.lag_s.append(now - self._arrival.pop(id(r)))
