"""Training data: a torch Dataset of multi-view tuples over :class:`~simplerecon.data.scan.Scan` s.

Each item is one tuple (reference frame + ``num_views - 1`` sources) as a dict of tensors
(V = num_views, reference first; H x W = network input, s0 = H/2 x W/2 = depth output grid):

================  ==================  ============================================================
key               shape               meaning
================  ==================  ============================================================
images_v3hw       [V, 3, H, W] f32    RGB (train: jitter, sensor effects), ImageNet-normalised
K_v44             [V, 4, 4] f32       intrinsics at the input resolution (pixels, centres +0.5)
K_s0_v44          [V, 4, 4] f32       intrinsics at s0
invK_s0_v44       [V, 4, 4] f32       inverse of K_s0_v44
world_T_cam_v44   [V, 4, 4] f32       camera -> world poses
depth_v1hw        [V, 1, H/2, W/2]    GT z-depth at s0 (m), NaN: invalid or a simulated hole
flipped           [] bool             geometric flip applied
index             [] int64            position in the dataset
================  ==================  ============================================================

The geometric flip (train only, p = ``flip_prob`` per tuple, the same for all its frames)
mirrors the images and depths horizontally and keeps the geometry consistent:
``world_T_cam <- world_T_cam @ diag(-1, 1, 1, 1)`` and ``cx <- width - cx`` (skew negated).

Resized frames are cached (:class:`FrameCache`): on disk under ``cache_dir`` (shared by
workers and runs) or in a bounded in-memory LRU per worker.

Order and augmentation are functions of (seed, epoch, position) only (:class:`ResumableSampler`
hands each item its own augmentation seed), never of a worker's RNG, so a run stopped mid-epoch
and resumed sees the same samples, in the same order, with the same flips and jitter.
"""

from __future__ import annotations

import hashlib
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torchvision.transforms as T
from PIL import Image
from torch.utils.data import Dataset, Sampler

from simplerecon.core.cache import LRUCache
from simplerecon.core.errors import ScanError
from simplerecon.core.geometry import flip_K, flip_pose
from simplerecon.core.io import atomic_path
from simplerecon.data.scan import Frame, Scan
from simplerecon.data.sensor import apply_depth_holes, apply_sensor_effects
from simplerecon.model.depth_model import normalize_images, order_sources
from simplerecon.training.config import DataConfig

__all__ = [
    "TupleSpec",
    "FrameCache",
    "TupleDataset",
    "ResumableSampler",
    "flip_K",
    "flip_pose",
]

#: (scan name, reference frame id, source frame ids)
TupleSpec = tuple[str, str, Sequence[str]]


def _nbytes(a: np.ndarray) -> int:
    return a.nbytes  # (a module function, not a lambda: a FrameCache must pickle for spawned workers)


class FrameCache:
    """Resized colour / depth frames, cached on disk (``cache_dir``) or in memory (LRU, at most
    ``max_items`` entries and ``max_bytes`` bytes per process).

    Disk entries are ``.npy`` files keyed by the source path, its modification time and the
    target size, written atomically, so several workers and processes can share one folder.
    """

    def __init__(self, cache_dir: str | os.PathLike | None = None, max_items: int = 4096, max_bytes: int = 1 << 30):
        self.dir = Path(cache_dir) if cache_dir else None
        if self.dir is not None:
            self.dir.mkdir(parents=True, exist_ok=True)
        self.max_items = max_items
        self.max_bytes = max_bytes  # per process (each DataLoader worker holds its own in-memory cache)
        self._mem: LRUCache[np.ndarray] = LRUCache(capacity=max_items, max_bytes=max_bytes, size_of=_nbytes)

    def _key(self, kind: str, path: Path, size: tuple[int, int]) -> str:
        file = getattr(path, "file", path)  # an image inside a larger file (.sens): that file's time
        try:
            mtime = os.stat(file).st_mtime_ns
        except OSError:
            mtime = 0
        where = getattr(path, "cache_key", None) or Path(path).resolve()
        h = hashlib.sha1(f"{kind}|{where}|{mtime}|{size[0]}x{size[1]}".encode()).hexdigest()
        return f"{kind}-{h}"

    def _get(self, key: str, make) -> np.ndarray:
        if self.dir is None:
            return self._mem.get_or_make(key, make)
        p = self.dir / key[:8] / f"{key}.npy"
        if p.is_file():
            try:
                return np.load(p)
            except (OSError, ValueError):
                pass  # damaged entry: rebuild it
        arr = make()
        with atomic_path(p) as tmp, open(tmp, "wb") as f:  # shared folder: readers never see a partial entry
            np.save(f, arr)
        return arr

    def color(self, frame: Frame, size: tuple[int, int]) -> np.ndarray:
        """uint8 [h, w, 3] colour of ``frame`` at ``size`` = (w, h)."""
        kind = "c" if frame.color_resample == "bilinear" else f"c{frame.color_resample}"  # keep modes apart
        return self._get(self._key(kind, frame.color_path, size), lambda: frame.load_color(size)[0])

    def depth(self, frame: Frame, size: tuple[int, int]) -> np.ndarray:
        """float32 [h, w] depth (m, NaN invalid) of ``frame`` at ``size`` = (w, h)."""
        if frame.depth_path is None:
            raise ScanError(f"frame {frame.frame_id} ({frame.color_path}): no depth, cannot train on it")
        # depth with its own camera (raw 7-Scenes) is registered to colour: key "dr" keeps such entries apart
        kind = "d" if frame.depth_K is None else "dr"
        return self._get(
            self._key(kind, frame.depth_path, size), lambda: frame.load_depth(size, in_color=True)[0].astype(np.float32)
        )


class ResumableSampler(Sampler):
    """Per-epoch shuffle seeded by ``seed + epoch``, split over ``num_replicas`` processes, that can
    start mid-epoch; yields ``(index, augmentation_seed)`` pairs for :class:`TupleDataset`.

    Like torch's ``DistributedSampler``: each process gets ``ceil(n / num_replicas)`` positions of one
    permutation (padded by repeating it), ``set_epoch`` (called by Lightning) picks the permutation.
    :meth:`start_at` makes the next pass over that epoch begin at a position, which is how a resumed
    run skips what it has already trained on. The augmentation seed depends on (seed, epoch, position
    in the epoch's permutation), so it does not depend on which worker loads the item.
    """

    def __init__(self, n: int, shuffle: bool = True, seed: int = 0, num_replicas: int = 1, rank: int = 0):
        if n <= 0:
            raise ValueError("ResumableSampler needs a non-empty dataset")
        if not 0 <= rank < num_replicas:
            raise ValueError(f"rank {rank} out of range for {num_replicas} replicas")
        self.n, self.shuffle, self.seed = int(n), bool(shuffle), int(seed)
        self.num_replicas, self.rank = int(num_replicas), int(rank)
        self.epoch = 0
        self._start: tuple[int, int] | None = None

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def start_at(self, epoch: int, position: int) -> None:
        """The next pass over ``epoch`` begins at ``position`` of this process's share (once)."""
        self._start = (int(epoch), int(position))

    def __len__(self) -> int:
        return math.ceil(self.n / self.num_replicas)

    def __iter__(self):
        if self.shuffle:
            g = torch.Generator()
            g.manual_seed(self.seed + self.epoch)
            order = torch.randperm(self.n, generator=g).tolist()
        else:
            order = list(range(self.n))
        total = len(self) * self.num_replicas
        order = (order * math.ceil(total / self.n))[:total]
        start = self._start[1] if self._start is not None and self._start[0] == self.epoch else 0
        self._start = None
        base = (self.seed * 1_000_003 + self.epoch) * 1_000_003
        for p in range(self.rank + start * self.num_replicas, total, self.num_replicas):
            yield order[p], (base + p) % (2**63)


class TupleDataset(Dataset):
    """Multi-view training / validation tuples over scans (see the module docstring for items).

    Args:
        scans: scan name -> :class:`Scan` (with depth).
        tuples: (scan name, reference id, source ids) per item (e.g. ``simplerecon.data.tuples.FrameTuple``).
        image_size: network input (width, height); depth GT is loaded at half of it.
        num_views: 1 reference + (num_views - 1) sources per item.
        train: enables colour jitter, sensor effects, depth holes and the geometric flip.
        color_jitter: ColorJitter strength (brightness, contrast, saturation, hue), per frame.
        flip_prob: probability of the geometric flip per tuple.
        few_views_prob: probability per tuple (train only) of keeping 1 to ``num_views - 2`` of its
            sources, drawn uniformly; :meth:`frames_of` then repeats the kept ones.
        sensor_effects: probability per frame (train, labelled only) of the simulated camera of
            :func:`simplerecon.data.sensor.apply_sensor_effects`, after the colour jitter.
        depth_holes: probability per frame (train, labelled only) of
            :func:`simplerecon.data.sensor.apply_depth_holes` on its GT depth, before the flip.
        sort_sources: order sources by ascending DVMVS pose distance to the reference (official).
        cache: :class:`FrameCache` for resized frames (default: in-memory).
        labelled: False for scans trained self-supervised (no depth is read: items carry NaN depth and
            ``labelled`` False; no colour jitter, which would break the photometric match between views).
    """

    def __init__(
        self,
        scans: dict[str, Scan],
        tuples: Sequence[TupleSpec],
        image_size: tuple[int, int],
        num_views: int = DataConfig.num_views,
        train: bool = True,
        color_jitter: float = DataConfig.color_jitter,
        flip_prob: float = DataConfig.flip_prob,
        few_views_prob: float = DataConfig.few_views_prob,
        sensor_effects: float = DataConfig.sensor_effects,
        depth_holes: float = DataConfig.depth_holes,
        sort_sources: bool = True,
        cache: FrameCache | None = None,
        labelled: bool = True,
    ):
        w, h = int(image_size[0]), int(image_size[1])
        if w % 2 or h % 2:
            raise ValueError(f"image size must be even, got {w}x{h}")
        self.image_size = (w, h)
        self.depth_size = (w // 2, h // 2)
        self.num_views = num_views
        self.train = train
        self.flip_prob = flip_prob if train else 0.0
        self.few_views_prob = few_views_prob if train else 0.0
        self.sort_sources = sort_sources
        self.cache = cache or FrameCache()
        self.scans = scans
        self.items: list[tuple[str, int, list[int]]] = []
        for n, (scan_name, ref, srcs) in enumerate(tuples):
            if scan_name not in scans:
                raise ScanError(f"tuple {n}: scan {scan_name!r} is not among the loaded scans")
            scan = scans[scan_name]
            try:
                idx = [scan.index_of(str(ref))] + [scan.index_of(str(s)) for s in srcs]
            except KeyError as e:
                raise ScanError(f"tuple {n}: scan {scan_name} has no (valid) frame {e.args[0]}") from None
            if len(idx) < 2:
                raise ScanError(f"tuple {n} ({scan_name} {ref}) has no source frame")
            self.items.append((scan_name, idx[0], idx[1:]))
        self.labelled = bool(labelled)
        # like the jitter: photometric changes would break the self-supervised match between views
        self.sensor_effects = float(sensor_effects) if train and self.labelled else 0.0
        self.depth_holes = float(depth_holes) if train and self.labelled else 0.0
        self._jitter = None
        if train and color_jitter > 0 and self.labelled:
            self._jitter = T.ColorJitter(color_jitter, color_jitter, color_jitter, min(color_jitter, 0.5))

    def __len__(self) -> int:
        return len(self.items)

    def frames_of(self, i: int, keep: Sequence[int] | None = None) -> list[Frame]:
        """The frames of item ``i``: reference first, then ``num_views - 1`` sources in model order.

        ``keep``: positions (in the tuple's source list, after the cut) of the only sources to use.

        A tuple with more sources than ``num_views - 1`` is cut to its first ones, as listed (the
        official loader's truncation). With ``sort_sources`` they are then ordered by
        ``simplerecon.model.depth_model.order_sources`` (ascending DVMVS pose distance; short tuples
        repeat their best sources); otherwise used as listed, repeated cyclically if short.
        """
        scan_name, ref, srcs = self.items[i]
        scan = self.scans[scan_name]
        ref_f = scan.frames[ref]
        n = self.num_views - 1
        src_f = [scan.frames[s] for s in srcs[:n]]
        if keep is not None:
            src_f = [src_f[j] for j in keep]
        if not self.sort_sources:
            return [ref_f] + [src_f[j % len(src_f)] for j in range(n)]
        order = order_sources(ref_f.world_T_cam, np.stack([f.world_T_cam for f in src_f]), n)
        return [ref_f] + [src_f[j] for j in order]

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, torch.Tensor]:
        """Item ``i``; ``key = (i, seed)`` (from :class:`ResumableSampler`) draws its flip and jitter
        from ``seed`` instead of the global torch RNG."""
        if isinstance(key, (tuple, list)):
            i, seed = int(key[0]), int(key[1])
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                return self._item(i)
        return self._item(int(key))

    def _few_views(self, i: int) -> list[int] | None:
        """Source positions to keep for item ``i`` (None: all), drawn from the torch RNG only when
        ``few_views_prob > 0`` so that runs without it see the same random stream as before."""
        n_src = min(len(self.items[i][2]), self.num_views - 1)
        if self.few_views_prob <= 0 or n_src < 2 or torch.rand(()).item() >= self.few_views_prob:
            return None
        m = int(torch.randint(1, n_src, ()).item())  # 1 .. n_src - 1 distinct sources
        return sorted(torch.randperm(n_src)[:m].tolist())

    @staticmethod
    def _draw(p: float) -> bool:
        """True with probability ``p``; draws from the torch RNG only when ``p > 0`` (so that runs
        without the augmentation see the same random stream as before)."""
        return p > 0 and torch.rand(()).item() < p

    def _item(self, i: int) -> dict[str, torch.Tensor]:
        (w, h), (dw, dh) = self.image_size, self.depth_size
        flip = bool(self.flip_prob > 0 and torch.rand(()).item() < self.flip_prob)
        frames = self.frames_of(i, self._few_views(i))
        images, depths, Ks, Ks0, poses = [], [], [], [], []
        for f in frames:
            rgb = self.cache.color(f, (w, h))
            if self._jitter is not None:  # on PIL images: several times faster than on tensors
                rgb = np.asarray(self._jitter(Image.fromarray(rgb)))
            if self._draw(self.sensor_effects):
                rgb = apply_sensor_effects(rgb, None)  # global RNG: seeded per item by __getitem__
            img = torch.from_numpy(np.array(rgb, dtype=np.float32)).permute(2, 0, 1) / 255.0
            depth = self.cache.depth(f, (dw, dh)) if self.labelled else np.full((dh, dw), np.nan, np.float32)
            if self._draw(self.depth_holes):
                depth = apply_depth_holes(depth, None)  # a copy: the cached frame stays intact
            K = np.eye(4)
            K[:3, :3] = f.K_at((w, h))
            pose = np.asarray(f.world_T_cam, dtype=np.float64)
            if flip:
                img = img.flip(-1)
                depth = depth[:, ::-1]
                K = flip_K(K, w)
                pose = flip_pose(pose)
            Ks0_ = K.copy()
            Ks0_[:2] *= 0.5
            images.append(img)
            depths.append(np.ascontiguousarray(depth))
            Ks.append(K)
            Ks0.append(Ks0_)
            poses.append(pose)
        images_v3hw = normalize_images(torch.stack(images).clamp(0, 1))
        Ks0_a = np.stack(Ks0)
        return {
            "images_v3hw": images_v3hw,
            "K_v44": torch.from_numpy(np.stack(Ks)).float(),
            "K_s0_v44": torch.from_numpy(Ks0_a).float(),
            "invK_s0_v44": torch.from_numpy(np.linalg.inv(Ks0_a)).float(),
            "world_T_cam_v44": torch.from_numpy(np.stack(poses)).float(),
            "depth_v1hw": torch.from_numpy(np.stack(depths))[:, None].float(),
            "flipped": torch.tensor(flip),
            "index": torch.tensor(i, dtype=torch.int64),
            "labelled": torch.tensor(self.labelled),
        }


class MixedDataset(Dataset):
    """Several :class:`TupleDataset` s as one (labelled and self-supervised tuples in the same batches);
    keys may be ``(i, seed)`` as :class:`ResumableSampler` gives them."""

    def __init__(self, parts: Sequence[TupleDataset]):
        self.parts = [p for p in parts if len(p)]
        self._starts = np.cumsum([0] + [len(p) for p in self.parts])

    def __len__(self) -> int:
        return int(self._starts[-1])

    def _locate(self, i: int) -> tuple[TupleDataset, int]:
        if not 0 <= i < len(self):
            raise IndexError(i)
        k = int(np.searchsorted(self._starts, i, side="right")) - 1
        return self.parts[k], i - int(self._starts[k])

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, torch.Tensor]:
        if isinstance(key, (tuple, list)):
            part, j = self._locate(int(key[0]))
            return part[(j, int(key[1]))]
        part, j = self._locate(int(key))
        return part[j]
