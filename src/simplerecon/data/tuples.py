"""Test and training tuples (a reference frame plus source frames), and the tuple file format.

Tuple types (DeepVideoMVS rules as SimpleRecon uses them; see :mod:`simplerecon.data.keyframes`):

* ``default``: online keyframes. One :class:`KeyframeSelector` (buffer 30) swept forward; a tuple
  for every keyframe except a first one, sources = 7 lowest-penalty keyframes among the 29 before
  it (the official buffer holds the new keyframe too).
* ``dense``: every frame. For frame i an offline buffer primed with i walks *backwards* from i−1,
  accepting frames ≥ 0.1 from all already accepted ones (and from i), until 30 are accepted.
* ``offline``: online keyframes only, each with an offline buffer of 60 filled by alternating
  steps forward and backward in time (i+1, i−1, i+2, i−2, ...).
* ``dense_offline``: the same for every frame.
* ``train``: the DVMVS crawl (chains of 8 frames with pairwise distances in
  [0.125, 0.325]·m and t ≥ 0.0625·m for ten multiplier/direction passes), shuffled.

For the test types, sources are the ``num_sources`` lowest-penalty buffered frames w.r.t. the
reference; a tuple with fewer is filled with randomly chosen unused frames among the 30 frames
before the reference, then with repeats of chosen sources (``random.Random(seed)``, seed 42, one
generator per scan so each scan's tuples do not depend on the others). A reference with no
candidate at all (the first frame) gives no tuple; in ``default`` a first keyframe (start of the
scan or after lost tracking) gives none either. Sources are always written in ascending
combined pose distance to the reference. The dense/offline buffers ignore tracking gaps (poses
on both sides of a gap are in the same world frame); only ``default`` restarts after lost tracking.

File format (official): one tuple per line, ``scan_id ref_id src_id_1 ... src_id_7``,
whitespace separated.
"""

from __future__ import annotations

import os
import random
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from simplerecon.core.errors import ScanError, UserError
from simplerecon.core.geometry import pairwise_pose_measures
from simplerecon.core.io import atomic_write_text
from simplerecon.data.keyframes import (
    BUFFER_SIZE,
    KEYFRAME_DISTANCE,
    MAX_LOST_FRAMES,
    NUM_SOURCES,
    OFFLINE_BUFFER_SIZE,
    KeyframeSelector,
    gather_distinct_frames,
    select_sources,
)
from simplerecon.data.scan import Scan, read_text_file

TUPLE_TYPES = ("default", "dense", "offline", "dense_offline", "train")
FILL_WINDOW = 30
DEFAULT_SEED = 42

# DVMVS training crawl.
TRAIN_MIN_DISTANCE = 0.125
TRAIN_MAX_DISTANCE = 0.325
TRAIN_MIN_TRANSLATION = 0.0625  # metres, times the pass multiplier
TRAIN_CRAWL_STEP = 3
#: (start offset, multiplier, direction) of the ten crawl passes.
TRAIN_PASSES = [
    (0, 1.0, 1), (1, 0.666, -1), (2, 1.5, 1), (0, 0.8, -1), (1, 1.25, 1),
    (2, 1.0, -1), (0, 0.666, 1), (1, 1.5, -1), (2, 0.8, 1), (0, 1.25, -1),
]  # fmt: skip

__all__ = [
    "TUPLE_TYPES",
    "FrameTuple",
    "make_tuples",
    "default_tuples",
    "dense_tuples",
    "offline_tuples",
    "dense_offline_tuples",
    "train_tuples",
    "read_tuples",
    "read_tuples_numbered",
    "write_tuples",
]


class FrameTuple(NamedTuple):
    """One sample: scan id, reference frame id, source frame ids (ascending pose distance)."""

    scan: str
    ref: str
    sources: tuple[str, ...]

    def line(self) -> str:
        """The official file line ``scan ref src1 ... srcN``."""
        return " ".join([self.scan, self.ref, *self.sources])


# --------------------------------------------------------------------------- helpers


def _capture_gaps(scan: Scan) -> list[int]:
    """Capture-frame steps between consecutive frames (1 = adjacent), from ``Frame.index``."""
    gaps, prev = [], None
    for pos, f in enumerate(scan.frames):
        idx = f.index if f.index is not None else pos
        gaps.append(1 if prev is None else max(1, idx - prev))
        prev = idx
    return gaps


def _sort_by_distance(poses: np.ndarray, ref: int, sources: Sequence[int]) -> list[int]:
    if not sources:
        return []
    comb = pairwise_pose_measures(poses[ref][None], poses[list(sources)])[0][0]
    return [sources[k] for k in np.argsort(comb, kind="stable")]


def _fill(sources: list[int], ref: int, num_sources: int, rng: random.Random) -> list[int]:
    """Fill a short source list: unused frames among the FILL_WINDOW before ``ref``, then repeats."""
    need = num_sources - len(sources)
    if need <= 0:
        return sources
    used = set(sources) | {ref}
    pool = [j for j in range(max(0, ref - FILL_WINDOW), ref) if j not in used]
    out = sources + rng.sample(pool, min(need, len(pool)))
    need = num_sources - len(out)
    if need > 0 and out:
        out = out + rng.choices(out, k=need)
    return out


def _finish(
    scan: Scan, poses: np.ndarray, ref: int, chosen: list[int], num_sources: int, rng: random.Random, fill: bool
) -> FrameTuple | None:
    if fill:
        chosen = _fill(chosen, ref, num_sources, rng)
    if not chosen:
        return None
    chosen = _sort_by_distance(poses, ref, chosen)
    ids = scan.frame_ids
    return FrameTuple(scan.name, ids[ref], tuple(ids[j] for j in chosen))


def _online_keyframes(scan: Scan, num_sources: int) -> list[tuple[int, list[int]]]:
    """(position, source positions) for every online keyframe, first keyframes included."""
    sel = KeyframeSelector(BUFFER_SIZE, KEYFRAME_DISTANCE, num_sources, MAX_LOST_FRAMES)
    out = []
    for pos, (f, gap) in enumerate(zip(scan.frames, _capture_gaps(scan))):
        is_kf, src = sel.push(pos, f.world_T_cam, gap=gap)
        if is_kf:
            out.append((pos, list(src)))
    return out


def _offline_sources(poses: np.ndarray, ref: int, order: Sequence[int], limit: int, num_sources: int) -> list[int]:
    buf = gather_distinct_frames(poses, ref, order, limit, KEYFRAME_DISTANCE)
    if not buf:
        return []
    picked = select_sources(poses[ref], poses[buf], num_sources)
    return [buf[k] for k in picked]


def _alternating(ref: int, n: int) -> list[int]:
    order = []
    for k in range(1, n):
        if ref + k < n:
            order.append(ref + k)
        if ref - k >= 0:
            order.append(ref - k)
    return order


# --------------------------------------------------------------------------- tuple types


def default_tuples(
    scan: Scan, num_sources: int = NUM_SOURCES, seed: int = DEFAULT_SEED, fill: bool = True
) -> list[FrameTuple]:
    """Online keyframe tuples (the SimpleRecon/DVMVS default test tuples) of ``scan``."""
    rng = random.Random(seed)
    poses = scan.poses()
    out = []
    for ref, src in _online_keyframes(scan, num_sources):
        if not src:  # first keyframe of a (re)started buffer
            continue
        t = _finish(scan, poses, ref, src, num_sources, rng, fill)
        if t is not None:
            out.append(t)
    return out


def dense_tuples(
    scan: Scan, num_sources: int = NUM_SOURCES, seed: int = DEFAULT_SEED, fill: bool = True
) -> list[FrameTuple]:
    """A tuple for every frame with an offline buffer (30) walked backwards in time."""
    rng = random.Random(seed)
    poses = scan.poses()
    out = []
    for ref in range(len(scan)):
        src = _offline_sources(poses, ref, range(ref - 1, -1, -1), BUFFER_SIZE, num_sources)
        t = _finish(scan, poses, ref, src, num_sources, rng, fill)
        if t is not None:
            out.append(t)
    return out


def _offline(scan: Scan, refs: Iterable[int], num_sources: int, seed: int, fill: bool) -> list[FrameTuple]:
    rng = random.Random(seed)
    poses = scan.poses()
    out = []
    for ref in refs:
        src = _offline_sources(poses, ref, _alternating(ref, len(scan)), OFFLINE_BUFFER_SIZE, num_sources)
        t = _finish(scan, poses, ref, src, num_sources, rng, fill)
        if t is not None:
            out.append(t)
    return out


def offline_tuples(
    scan: Scan, num_sources: int = NUM_SOURCES, seed: int = DEFAULT_SEED, fill: bool = True
) -> list[FrameTuple]:
    """Online keyframes as references, sources from past *and* future frames (buffer 60)."""
    return _offline(scan, [r for r, _ in _online_keyframes(scan, num_sources)], num_sources, seed, fill)


def dense_offline_tuples(
    scan: Scan, num_sources: int = NUM_SOURCES, seed: int = DEFAULT_SEED, fill: bool = True
) -> list[FrameTuple]:
    """Every frame as a reference, sources from past and future frames (buffer 60)."""
    return _offline(scan, range(len(scan)), num_sources, seed, fill)


def train_tuples(scan: Scan, num_views: int = NUM_SOURCES + 1, seed: int = DEFAULT_SEED) -> list[FrameTuple]:
    """DVMVS training-tuple crawl over ``scan`` (chains of ``num_views`` frames), shuffled.

    For each pass (offset, m, direction) of :data:`TRAIN_PASSES` and each start frame
    i ≡ offset (mod 3), walk from i frame by frame in the direction, appending frame j when it
    has been used at most once, the pair (previous, j) has not been used, and
    m·0.125 ≤ combined(previous, j) ≤ m·0.325 and t(previous, j) ≥ m·0.0625. A chain that
    reaches ``num_views`` frames before the end of the scan becomes a tuple (reference = the
    start) and its frames and pairs are marked used.
    """
    poses = scan.poses()
    n = len(poses)
    usage = np.zeros(n, dtype=np.int64)
    used_pairs: set[tuple[int, int]] = set()
    chains: list[list[int]] = []
    for offset, mult, direction in TRAIN_PASSES:
        lo, hi = mult * TRAIN_MIN_DISTANCE, mult * TRAIN_MAX_DISTANCE
        tmin = mult * TRAIN_MIN_TRANSLATION
        for start in range(offset, n, TRAIN_CRAWL_STEP):
            chain = [start]
            prev, j = start, start
            complete = False
            while True:
                rest = np.arange(j + direction, n if direction > 0 else -1, direction)
                if rest.size == 0:
                    break
                comb, _, t_m = (m[0] for m in pairwise_pose_measures(poses[prev][None], poses[rest]))
                ok = (usage[rest] <= 1) & (comb >= lo) & (comb <= hi) & (t_m >= tmin)
                hit = None
                for k in np.flatnonzero(ok):
                    cand = int(rest[k])
                    if (min(prev, cand), max(prev, cand)) not in used_pairs:
                        hit = cand
                        break
                if hit is None:
                    break
                chain.append(hit)
                prev = j = hit
                if len(chain) == num_views:
                    complete = True
                    break
            if complete:
                chains.append(chain)
                for a, b in zip(chain[:-1], chain[1:]):
                    used_pairs.add((min(a, b), max(a, b)))
                usage[chain] += 1
    random.Random(seed).shuffle(chains)
    ids = scan.frame_ids
    return [
        FrameTuple(scan.name, ids[c[0]], tuple(ids[j] for j in _sort_by_distance(poses, c[0], c[1:]))) for c in chains
    ]


_MAKERS = {
    "default": default_tuples,
    "dense": dense_tuples,
    "offline": offline_tuples,
    "dense_offline": dense_offline_tuples,
}


def make_tuples(
    scan: Scan, kind: str = "default", num_sources: int = NUM_SOURCES, seed: int = DEFAULT_SEED
) -> list[FrameTuple]:
    """Tuples of ``kind`` (one of :data:`TUPLE_TYPES`) for ``scan``."""
    if kind == "train":
        return train_tuples(scan, num_views=num_sources + 1, seed=seed)
    if kind not in _MAKERS:
        raise UserError(f"unknown tuple type {kind!r}; use one of {', '.join(TUPLE_TYPES)}")
    return _MAKERS[kind](scan, num_sources=num_sources, seed=seed)


# --------------------------------------------------------------------------- file I/O


def write_tuples(path: str | os.PathLike, tuples: Iterable[FrameTuple]) -> Path:
    """Write tuples in the official format (one ``scan ref src...`` line each), atomically."""
    path = Path(path)
    lines = []
    for t in tuples:
        for field in (t.scan, t.ref, *t.sources):
            if not field or any(c.isspace() for c in field):
                raise UserError(f"tuple field {field!r} is empty or holds whitespace; cannot write {path}")
        lines.append(t.line())
    atomic_write_text(path, "".join(line + "\n" for line in lines))
    return path


def read_tuples(path: str | os.PathLike, num_sources: int | None = None) -> list[FrameTuple]:
    """Read a tuple file. Blank lines and ``#`` comments are skipped.

    With ``num_sources`` every line must have exactly that many sources; otherwise lines must
    at least name a scan, a reference and one source. :class:`ScanError` names the file and line.
    """
    return [t for _, t in read_tuples_numbered(path, num_sources)]


def read_tuples_numbered(path: str | os.PathLike, num_sources: int | None = None) -> list[tuple[int, FrameTuple]]:
    """:func:`read_tuples` with the line number (from 1) of each tuple, for messages about it."""
    path = Path(path)
    text = read_text_file(path, "tuple")
    out = []
    for n, line in enumerate(text.splitlines(), 1):
        parts = line.split("#", 1)[0].split()
        if not parts:
            continue
        if len(parts) < 3:
            raise ScanError(f"{path}:{n}: expected 'scan ref src1 ...', got {line.strip()!r}")
        if num_sources is not None and len(parts) - 2 != num_sources:
            raise ScanError(f"{path}:{n}: expected {num_sources} sources, got {len(parts) - 2}")
        out.append((n, FrameTuple(parts[0], parts[1], tuple(parts[2:]))))
    return out
