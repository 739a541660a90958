"""Joining the fragments an incremental mapper leaves: each is placed onto a scaffold model by a similarity.

COLMAP's incremental mapper is accurate inside each model it builds but splits a hand-held video where a
few frames blur or turn fast; the global mapper registers every frame in one model, less accurately
(bent over a long walk). The join keeps each fragment's own poses, places it by the frames it shares with
the others, and takes from the scaffold only the fragments' relative scale (and the poses of frames no
fragment holds), unless the caller knows each fragment's scale (the network's estimate,
:mod:`simplerecon.pipeline.posing`). On the HoloLens walk: global alone ATE 31 cm / 10.7 degrees; the two
incremental fragments joined this way 9.6 cm / 1.6 degrees, all 373 frames (docs/experiments.md).

Poses here are ``world_T_cam`` [4, 4] (camera-to-world) keyed by image name.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Placement", "fit_similarity", "apply_similarity", "join_fragments", "mean_rotation", "poses_of"]


def poses_of(rec) -> dict[str, np.ndarray]:
    """``{image name: world_T_cam [4, 4]}`` of the registered images of a pycolmap Reconstruction."""
    out = {}
    for im in rec.images.values():
        if im.has_pose:
            T = np.eye(4)
            T[:3] = im.cam_from_world().matrix()
            out[im.name] = np.linalg.inv(T)
    return out


def mean_rotation(Rs: list[np.ndarray]) -> np.ndarray:
    """The rotation nearest (chordal L2) to the sum of the 3x3 rotations ``Rs``."""
    U, _, Vt = np.linalg.svd(sum(Rs))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    return U @ D @ Vt


def _centres(poses: dict[str, np.ndarray], names: list[str]) -> np.ndarray:
    return np.stack([poses[n][:3, 3] for n in names])


def _umeyama(x_n3: np.ndarray, y_n3: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    mx, my = x_n3.mean(0), y_n3.mean(0)
    xc, yc = x_n3 - mx, y_n3 - my
    U, S, Vt = np.linalg.svd(yc.T @ xc / len(x_n3))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    var = (xc**2).sum(1).mean()
    s = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
    return s, R, my - s * R @ mx


def fit_similarity(
    src_n3: np.ndarray, tgt_n3: np.ndarray, trim: float = 3.0, rounds: int = 3
) -> tuple[float, np.ndarray, np.ndarray]:
    """``(s, R [3, 3], t [3])`` with ``tgt ≈ s R src + t`` (least squares, Umeyama 1991), refitted
    ``rounds`` times without the points farther than ``trim`` times the median residual."""
    src, tgt = np.asarray(src_n3, np.float64), np.asarray(tgt_n3, np.float64)
    if len(src) < 3:
        raise ValueError(f"a similarity needs at least 3 point pairs, got {len(src)}")
    keep = np.ones(len(src), bool)
    for _ in range(rounds):
        s, R, t = _umeyama(src[keep], tgt[keep])  # refit without the outliers of the last fit
        r = np.linalg.norm(s * src @ R.T + t - tgt, axis=1)
        new = r <= trim * max(np.median(r[keep]), 1e-12)
        if new.sum() < 3 or (new == keep).all():
            break
        keep = new
    return _umeyama(src[keep], tgt[keep])


def apply_similarity(world_T_cam: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """A camera-to-world pose moved by the similarity (rotation applied, centre scaled and moved)."""
    out = np.eye(4)
    out[:3, :3] = R @ world_T_cam[:3, :3]
    out[:3, 3] = s * R @ world_T_cam[:3, 3] + t
    return out


def _scale_on(frag: dict[str, np.ndarray], scaffold: dict[str, np.ndarray], min_common: int) -> float | None:
    common = [n for n in frag if n in scaffold]
    if len(common) < min_common:
        return None
    return fit_similarity(_centres(frag, common), _centres(scaffold, common))[0]


@dataclass
class Placement:
    """How :func:`join_fragments` placed one fragment: its index in the list given, its size, the scale
    from its units to the joined (largest fragment's) units, and what that scale came from: ``"largest"``
    (the reference itself), ``"shared"`` (the similarity of >= ``min_common`` shared frames), ``"scaffold"``
    (the global model's relative scale) or ``"given"`` (the caller's ``scales``)."""

    index: int
    frames: int
    scale: float
    tie: str


def join_fragments(
    fragments: list[dict[str, np.ndarray]],
    scaffold: dict[str, np.ndarray] | None = None,
    min_common: int = 5,
    scales: list[float | None] | None = None,
) -> tuple[dict[str, np.ndarray], list[Placement]]:
    """Fragments joined in the largest one's frame and units, every frame of ``scaffold`` posed.

    Repeatedly the fragment sharing most frames with what is joined is moved onto it: by the similarity
    of the shared camera centres when it shares at least ``min_common`` frames (COLMAP's incremental
    models share up to ``max_model_overlap``); with fewer, rotation and translation from the shared
    frames' poses and the scale relative to the joined part from both fitted onto the scaffold
    (:func:`fit_similarity` of camera centres; two shared frames a few cm apart cannot give it). A
    fragment sharing no frame is placed through the scaffold alone; frames in no fragment take the
    scaffold's pose.

    ``scales`` (metres, or any common unit, per unit of each fragment, in the order given; None where
    unknown) replace the scaffold's relative scale where fewer than ``min_common`` frames are shared: a
    walk splits where the camera turns fast, with almost no baseline, so there the scaffold's scale is
    poorly constrained (HoloLens walk: 13 % off, docs/experiments.md). Returns the poses and the
    :class:`Placement` of each fragment used, in joining order.
    """
    order = sorted(range(len(fragments)), key=lambda i: len(fragments[i]), reverse=True)
    if not order:
        return dict(scaffold or {}), []
    given = list(scales) if scales is not None else [None] * len(fragments)
    first = order[0]
    joined = dict(fragments[first])
    placed = [Placement(first, len(joined), 1.0, "largest")]
    s0 = None if scaffold is None else _scale_on(joined, scaffold, min_common)
    to_base = None  # scaffold -> the largest fragment's frame
    if s0 is not None:
        common = [n for n in joined if n in scaffold]
        to_base = fit_similarity(_centres(scaffold, common), _centres(joined, common))
    rest = order[1:]
    while rest:
        shared = [[n for n in fragments[i] if n in joined] for i in rest]
        k = int(np.argmax([len(x) for x in shared]))
        i, sh = rest.pop(k), shared[k]
        frag = fragments[i]
        sk = None if s0 is None else _scale_on(frag, scaffold, min_common)
        rel = given[i] / given[first] if given[i] and given[first] else None  # fragment -> joined units
        if len(sh) >= min_common:  # enough shared frames to fit the whole similarity on them
            s, R, t = fit_similarity(_centres(frag, sh), _centres(joined, sh))
            tie = "shared"
        elif sh and (rel is not None or sk is not None):
            s, tie = (rel, "given") if rel is not None else (sk / s0, "scaffold")
            R = mean_rotation([joined[n][:3, :3] @ frag[n][:3, :3].T for n in sh])
            t = np.mean([joined[n][:3, 3] - s * R @ frag[n][:3, 3] for n in sh], axis=0)
        elif sk is not None and to_base is not None:
            common = [n for n in frag if n in scaffold]
            base_scaffold = {n: apply_similarity(scaffold[n], *to_base) for n in common}
            src, tgt = _centres(frag, common), _centres(base_scaffold, common)
            s, R, t = fit_similarity(src, tgt)
            tie = "scaffold"
            if rel is not None:  # keep the given scale, place by the scaffold's positions
                s, tie = rel, "given"
                t = tgt.mean(0) - s * R @ src.mean(0)
        else:
            continue
        for n, T in frag.items():
            joined.setdefault(n, apply_similarity(T, s, R, t))
        placed.append(Placement(i, len(frag), float(s), tie))
    if to_base is not None:
        for n, T in scaffold.items():
            joined.setdefault(n, apply_similarity(T, *to_base))
    return joined, placed
