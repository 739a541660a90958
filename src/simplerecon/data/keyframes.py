"""DeepVideoMVS keyframe selection: the online keyframe buffer and source-frame choice.

Rules (DeepVideoMVS, as used by SimpleRecon; poses are ``world_T_cam``, camera-to-world):

* Pose distance of a candidate to a reference: relative pose T = ref⁻¹·cand,
  t = ‖t_T‖ (metres), R = √(2(1 − min(3, tr R_T)/3)), combined = √(t² + R²)
  (:func:`simplerecon.core.geometry.pose_distance`).
* **Keyframe**: the first frame (after a start or reset), then every frame whose combined
  distance to the *last keyframe* is ≥ ``keyframe_distance`` (0.1). The buffer keeps the last
  ``buffer_size`` (30) keyframes, the new one included: as in the official
  ``KeyframeBuffer`` (a ``deque(maxlen=30)``), a new keyframe is appended *before* its sources
  are chosen, so they come from the ``buffer_size − 1`` (29) previous keyframes.
* **Sources** of a new keyframe: the ``num_sources`` (SimpleRecon: 7) of those keyframes with the
  lowest penalty ``(R − 0)² + w·(t − 0.15)²``, w = 5 if t < 0.15 else 1, returned in ascending
  combined pose distance to the reference (the order the network expects). Ties keep the older
  frame first. The first keyframe has no sources.
* **Lost tracking**: when ``max_lost`` (30) or more consecutive capture frames have no valid pose
  (ScanNet writes ``-inf`` poses, or the frames were dropped), the buffer is cleared; the next
  valid frame starts it again as a first keyframe. (This is the official ``dist_to_last_valid
  > 30`` rule.)

Choices where we do not reproduce official quirks: penalties of offline/dense buffers are measured
to the reference itself (not to its first neighbour) and the reference is never evicted.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from simplerecon.core.errors import UserError
from simplerecon.core.geometry import pairwise_pose_measures

KEYFRAME_DISTANCE = 0.1
BUFFER_SIZE = 30
OFFLINE_BUFFER_SIZE = 60
OPTIMAL_TRANSLATION = 0.15  # metres
OPTIMAL_ROTATION = 0.0
SHORT_BASELINE_WEIGHT = 5.0
MAX_LOST_FRAMES = 30
NUM_SOURCES = 7

__all__ = [
    "KEYFRAME_DISTANCE",
    "BUFFER_SIZE",
    "OFFLINE_BUFFER_SIZE",
    "MAX_LOST_FRAMES",
    "NUM_SOURCES",
    "penalty",
    "select_sources",
    "gather_distinct_frames",
    "KeyframeDecision",
    "KeyframeSelector",
    "KeyframeBuffer",
]


def penalty(rotation_measure: np.ndarray, translation_measure: np.ndarray) -> np.ndarray:
    """DVMVS source penalty from pose-distance measures (any matching shapes).

    ``(R − 0)² + w·(t − 0.15)²`` with w = 5 for t < 0.15 m (too-short baselines), else 1.
    """
    R = np.asarray(rotation_measure, dtype=np.float64)
    t = np.asarray(translation_measure, dtype=np.float64)
    w = np.where(t < OPTIMAL_TRANSLATION, SHORT_BASELINE_WEIGHT, 1.0)
    return (R - OPTIMAL_ROTATION) ** 2 + w * (t - OPTIMAL_TRANSLATION) ** 2


def select_sources(ref_world_T_cam_44: np.ndarray, cand_world_T_cam_n44: np.ndarray, n: int) -> list[int]:
    """Indices (into the candidates [N, 4, 4]) of the ``n`` lowest-penalty candidates.

    Returned in ascending combined pose distance to the reference; ties (in penalty or distance)
    keep the lower index first.
    """
    cand = np.asarray(cand_world_T_cam_n44, dtype=np.float64).reshape(-1, 4, 4)
    if len(cand) == 0 or n <= 0:
        return []
    comb, R_m, t_m = (m[0] for m in pairwise_pose_measures(np.asarray(ref_world_T_cam_44)[None], cand))
    chosen = np.argsort(penalty(R_m, t_m), kind="stable")[:n]
    chosen = np.sort(chosen)
    return [int(i) for i in chosen[np.argsort(comb[chosen], kind="stable")]]


def gather_distinct_frames(
    poses_n44: np.ndarray,
    ref: int,
    order: Sequence[int],
    limit: int,
    min_distance: float = KEYFRAME_DISTANCE,
) -> list[int]:
    """The DVMVS *offline buffer*: walk ``order`` (indices into ``poses``), accepting a frame when
    its combined pose distance to the reference and to every frame accepted so far is
    ≥ ``min_distance``; stop after ``limit`` accepted frames or the end of ``order``.

    Returns the accepted indices in acceptance order (the reference excluded).
    """
    poses = np.asarray(poses_n44, dtype=np.float64)
    order = np.asarray(order, dtype=np.int64)
    if len(order) == 0 or limit <= 0:
        return []
    mind = pairwise_pose_measures(poses[ref][None], poses[order])[0][0]
    accepted: list[int] = []
    pos = 0
    while len(accepted) < limit:
        ok = np.flatnonzero(mind[pos:] >= min_distance)
        if ok.size == 0:
            break
        k = pos + int(ok[0])
        j = int(order[k])
        accepted.append(j)
        pos = k + 1
        if pos >= len(order):
            break
        mind[pos:] = np.minimum(mind[pos:], pairwise_pose_measures(poses[j][None], poses[order[pos:]])[0][0])
    return accepted


class KeyframeDecision(NamedTuple):
    """Result of :meth:`KeyframeSelector.push`; unpacks as ``(is_keyframe, source_ids)``."""

    is_keyframe: bool
    source_ids: list  # frame ids of the sources, ascending pose distance to the pushed frame


@dataclass
class _Entry:
    frame_id: Hashable
    world_T_cam: np.ndarray


class KeyframeSelector:
    """Streaming DVMVS keyframe buffer: push frames one at a time, in capture order.

    >>> sel = KeyframeSelector()
    >>> is_kf, sources = sel.push("0", world_T_cam)

    Args:
        buffer_size: keyframes kept (30), the newest included: a keyframe's sources are chosen
            among the ``buffer_size - 1`` keyframes before it (the official buffer).
        keyframe_distance: combined pose distance to the last keyframe that makes a keyframe (0.1).
        num_sources: sources returned per keyframe (SimpleRecon 7, DVMVS 2).
        max_lost: this many consecutive frames without a valid pose clear the buffer (30).
        sources_for_all: also choose sources (from the whole buffer) for frames that are not
            keyframes; otherwise they get ``[]``.
    """

    def __init__(
        self,
        buffer_size: int = BUFFER_SIZE,
        keyframe_distance: float = KEYFRAME_DISTANCE,
        num_sources: int = NUM_SOURCES,
        max_lost: int = MAX_LOST_FRAMES,
        sources_for_all: bool = False,
    ) -> None:
        if buffer_size < 1 or num_sources < 0 or max_lost < 1:
            raise UserError("buffer_size and max_lost must be >= 1 and num_sources >= 0")
        self.buffer_size = buffer_size
        self.keyframe_distance = keyframe_distance
        self.num_sources = num_sources
        self.max_lost = max_lost
        self.sources_for_all = sources_for_all
        self._buffer: deque[_Entry] = deque(maxlen=buffer_size)
        self._missing = 0  # consecutive capture frames without a valid pose
        self.resets = 0  # times the buffer was cleared because tracking was lost

    @property
    def keyframe_ids(self) -> list:
        """Frame ids in the buffer, oldest first."""
        return [e.frame_id for e in self._buffer]

    def reset(self) -> None:
        """Clear the buffer (the next valid frame becomes a first keyframe)."""
        self._buffer.clear()
        self._missing = 0

    def _sources(self, T: np.ndarray, exclude_last: bool = False) -> list:
        entries = list(self._buffer)[:-1] if exclude_last else list(self._buffer)
        if not entries or self.num_sources == 0:
            return []
        cand = np.stack([e.world_T_cam for e in entries])
        return [entries[i].frame_id for i in select_sources(T, cand, self.num_sources)]

    def push(self, frame_id: Hashable, world_T_cam_44: np.ndarray | None, gap: int = 1) -> KeyframeDecision:
        """Offer the next frame; returns ``(is_keyframe, source_ids)``.

        ``world_T_cam_44`` is the 4×4 camera-to-world pose, or None / non-finite when tracking
        failed for this frame (counted as lost). ``gap`` is the number of capture frames since
        the previously pushed frame (> 1 when frames were skipped or dropped; the skipped ones
        count as lost).
        """
        if gap < 1:
            raise UserError(f"gap must be >= 1, got {gap}")
        T = None if world_T_cam_44 is None else np.asarray(world_T_cam_44, dtype=np.float64)
        valid = T is not None and T.shape == (4, 4) and bool(np.all(np.isfinite(T)))
        self._missing += gap - 1
        if not valid:
            self._missing += 1
            if self._missing >= self.max_lost and self._buffer:
                self._buffer.clear()
                self.resets += 1
            return KeyframeDecision(False, [])
        if self._missing >= self.max_lost and self._buffer:
            self._buffer.clear()
            self.resets += 1
        self._missing = 0
        if not self._buffer:
            self._buffer.append(_Entry(frame_id, T))
            return KeyframeDecision(True, [])
        last = self._buffer[-1].world_T_cam
        dist = pairwise_pose_measures(last[None], T[None])[0][0, 0]
        if dist >= self.keyframe_distance:
            # Official order: append first (evicting the oldest of a full buffer), then choose the
            # sources among the keyframes before the new one.
            self._buffer.append(_Entry(frame_id, T))
            return KeyframeDecision(True, self._sources(T, exclude_last=True))
        return KeyframeDecision(False, self._sources(T) if self.sources_for_all else [])


#: The DVMVS name of the same object.
KeyframeBuffer = KeyframeSelector
