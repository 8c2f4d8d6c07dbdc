"""Datasets, collate and a size-bucketing sampler: BDF grids in a torch training loop.

    from torch.utils.data import DataLoader
    from bdf_warp.data import GridDataset, BucketBatchSampler, collate

    ds = GridDataset("data/", resolution=512)                    # files from `bdf-warp preprocess`
    sampler = BucketBatchSampler(ds, max_voxels=2_000_000)       # similar voxel counts per batch
    for batch in DataLoader(ds, batch_sampler=sampler, collate_fn=collate, num_workers=4):
        batch = batch.to("cuda", non_blocking=True)              # SparseBatch
        batch.coords, batch.features, batch.offsets              # (N,4) int32, (N,9) f32, (B+1,) int64

``MeshDataset(paths, resolution, augment=True)`` encodes on the fly instead (random rotation,
stretch, mirror and size, applied to the mesh before encoding). With ``device="cuda"`` it
encodes on the GPU: use it with ``num_workers=0`` (CUDA does not survive ``fork``); the grids,
the batch and its features then stay on the GPU from mesh tensors to the model.

Feature layout (TRELLIS.2's): ``collate`` concatenates, per voxel,

    dual - 0.5          3 channels   TRELLIS.2 shape-VAE input, channels 0-2
    intersected - 0.5   3 channels   TRELLIS.2 shape-VAE input, channels 3-5
    bdf                 3 channels   the BDF values (0 where an edge is not intersected)

(``features=SHAPE_VAE_FEATURES`` gives TRELLIS.2's 6-channel input alone; ``"split"`` adds the
split weight as one more channel). ``batch.grids(prediction)`` goes the other way: a model's
(N, C) output over the batch's voxels back to one BDFGrid per sample, for ``decode``.

Sharding: under ``torch.distributed`` (torchrun), either give the datasets ``shard=True``
(each rank keeps ``items[rank::world_size]``) or let :class:`BucketBatchSampler` shard the
batches (``num_replicas``/``rank``, DistributedSampler-style, equal batch counts per rank) -
one of the two, not both: a sampler built on a sharded dataset does not shard again.
"""
from __future__ import annotations

import os
from collections import deque
from dataclasses import dataclass
from typing import Any, Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from .grid import BDFGrid, GridBatch
from .preprocess import MANIFEST, TRELLIS_AABB, discover, load_mesh, read_manifest

#: Channel count and transform of each grid field in the features.
FEATURE_WIDTHS = {"dual": 3, "intersected": 3, "bdf": 3, "split": 1, "material": 6}
_CENTRED = ("dual", "intersected")        # these get "- 0.5", as TRELLIS.2's shape VAE input
#: TRELLIS.2's shape-VAE input (6 channels).
SHAPE_VAE_FEATURES = ("dual", "intersected")
#: Default: TRELLIS.2's 6 channels plus the 3 BDF channels.
DEFAULT_FEATURES = ("dual", "intersected", "bdf")


# -- distributed helpers -------------------------------------------------------------------------
def rank_world() -> tuple[int, int]:
    """``(rank, world_size)`` of the initialised ``torch.distributed`` group, else torchrun's
    ``RANK``/``WORLD_SIZE`` environment, else ``(0, 1)``."""
    import torch.distributed as dist
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


def _check_rank(rank: Any, world: Any) -> tuple[int, int]:
    for name, v in (("rank", rank), ("world_size", world)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise TypeError(f"{name} must be an int, got {type(v).__name__}")
    if world < 1 or not 0 <= rank < world:
        raise ValueError(f"need 0 <= rank < world_size, got rank={rank}, world_size={world}")
    return int(rank), int(world)


def _shard_indices(n: int, shard: bool, rank: int | None, world: int | None) -> tuple[list[int], bool]:
    if not isinstance(shard, bool):
        raise TypeError(f"shard must be a bool, got {type(shard).__name__}")
    if not shard:
        return list(range(n)), False
    r, w = rank_world()
    r = r if rank is None else rank
    w = w if world is None else world
    r, w = _check_rank(r, w)
    return list(range(r, n, w)), True


# -- the batch -----------------------------------------------------------------------------------
@dataclass
class SparseBatch:
    """A batch of sparse grids, concatenated along voxels (sample ``b`` owns rows
    ``offsets[b]:offsets[b+1]``). All tensors live on one device.

    Attributes:
        coords: Tensor (N, 4) int32. ``[batch index, i, j, k]`` per voxel (TRELLIS.2's layout).
        features: Tensor (N, C) float32. Channels as named by ``channels`` (module docstring).
        offsets: Tensor (B+1,) int64. Row offsets: ``offsets[0] = 0``, ``offsets[B] = N``.
        counts: tuple[int, ...] (B,). Voxels per sample, on the host (no device sync to read).
        resolution: int. The grids' resolution R.
        channels: tuple[str, ...]. The grid fields that make up ``features``, in order.
        aabbs: Tensor (B, 2, 3) float32 on the CPU, or None. Each sample's grid box
            (``BDFGrid.aabb``), kept by ``collate`` so that :meth:`grids` can place a
            prediction back in its sample's world frame.
    """

    coords: torch.Tensor
    features: torch.Tensor
    offsets: torch.Tensor
    counts: tuple
    resolution: int
    channels: tuple = DEFAULT_FEATURES
    aabbs: torch.Tensor | None = None

    def __len__(self) -> int:
        return len(self.counts)

    @property
    def batch_size(self) -> int:
        return len(self.counts)

    @property
    def num_voxels(self) -> int:
        return int(self.coords.shape[0])

    @property
    def device(self) -> torch.device:
        return self.coords.device

    def to(self, device: Any, non_blocking: bool = False) -> "SparseBatch":
        """The batch on ``device`` (``self`` when it is already there: no copy)."""
        device = torch.device(device)
        if device.type == "cuda" and device.index is None and torch.cuda.is_available():
            device = torch.device("cuda", torch.cuda.current_device())
        if device == self.device:
            return self
        return SparseBatch(self.coords.to(device, non_blocking=non_blocking),
                           self.features.to(device, non_blocking=non_blocking),
                           self.offsets.to(device, non_blocking=non_blocking),
                           self.counts, self.resolution, self.channels, self.aabbs)

    def pin_memory(self) -> "SparseBatch":
        """Page-locked copy (``DataLoader(pin_memory=True)`` calls this)."""
        return SparseBatch(self.coords.pin_memory(), self.features.pin_memory(), self.offsets.pin_memory(),
                           self.counts, self.resolution, self.channels, self.aabbs)

    def sample(self, b: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Views (no copies) of sample ``b``: (coords (n, 3) int32, features (n, C) float32)."""
        if isinstance(b, bool) or not isinstance(b, (int, np.integer)):
            raise TypeError(f"sample index must be an int, got {type(b).__name__}")
        if not -len(self) <= b < len(self):
            raise IndexError(f"sample {b} out of range for a batch of {len(self)}")
        b = int(b) % len(self)
        a = sum(self.counts[:b])
        e = a + self.counts[b]
        return self.coords[a:e, 1:], self.features[a:e]

    def grids(self, features: torch.Tensor | None = None, *, aabb: Any = None,
              intersected_threshold: float = 0.0) -> list[BDFGrid]:
        """One BDFGrid per sample from per-voxel features (a model's prediction): ready for ``decode``.

        The inverse of :func:`collate`: ``batch.grids()`` gives back the collated grids exactly,
        and ``batch.grids(prediction)`` turns a model's output over the batch's voxels into grids.
        Per channel group (named by ``channels``):

        - ``dual``: ``x + 0.5``, clamped to [0, 1] (the offset inside the voxel);
        - ``intersected``: ``x > intersected_threshold`` (the centred flag is +0.5 / -0.5, so the
          default 0 splits it in the middle; a logit works the same way);
        - ``bdf``: ``x`` on intersected edges, 0 elsewhere (a prediction may stray outside
          [1/3, 1]: the decoder treats such a field as noisy);
        - ``split``: ``x``, clamped to >= 1e-6 (the weights must be positive).

        A group missing from ``channels`` gets its neutral value: dual 0.5 (voxel centres), bdf 0
        (``decode_dc`` still works; ``decode`` needs the BDF), split 1. ``intersected`` is required.
        Each sample's voxels are sorted into the lexicographic order grids keep. Samples are
        cut by ``counts`` (``coords[:, 0]`` is not read). Values are detached from autograd.
        Nothing here synchronises with the device.

        Args:
            features: (N, C) float tensor on the batch's device, ``C`` = this batch's channel
                width; default ``self.features``.
            aabb: (2, 3) box for every sample; default ``self.aabbs`` (from ``collate``), else
                TRELLIS.2's ``[-0.5, 0.5]^3`` (the frame of ``MeshDataset`` and a model trained on it).
            intersected_threshold: float, the cut on the intersected channels.

        Returns:
            list of ``batch_size`` BDFGrid on the batch's device (their tensors are new, not views).

        Raises:
            TypeError: ``features`` is not a tensor.
            ValueError: ``features`` of the wrong shape, dtype or device, no ``intersected``
                channels, or a bad ``aabb`` (``decode`` checks the values, e.g. NaN).
        """
        if features is None:
            features = self.features
        if not isinstance(features, torch.Tensor):
            raise TypeError(f"features must be a torch.Tensor, got {type(features).__name__}")
        width = sum(FEATURE_WIDTHS[c] for c in self.channels)
        if features.dim() != 2 or features.shape != (self.num_voxels, width):
            raise ValueError(f"features must be ({self.num_voxels}, {width}) for channels {self.channels}, "
                             f"got {tuple(features.shape)}")
        if features.device != self.device:
            raise ValueError(f"features are on {features.device} but the batch is on {self.device}")
        if not features.is_floating_point():
            raise ValueError(f"features must be floating point, got {features.dtype}")
        if "intersected" not in self.channels:
            raise ValueError(f"the batch's channels {self.channels} hold no 'intersected' flags: "
                             "nothing says where the surface crosses the grid")
        boxes = self._boxes(aabb)
        x = features.detach().float()     # grids hold values, not the model's autograd graph
        n, dev = self.num_voxels, self.device
        cols = {c: x[:, self.channel_slice(c)] for c in self.channels}
        inter = cols["intersected"] > float(intersected_threshold)
        dual = (cols["dual"] + 0.5).clamp(0.0, 1.0) if "dual" in cols else torch.full((n, 3), 0.5, device=dev)
        bdf = torch.where(inter, cols["bdf"], 0.0) if "bdf" in cols else torch.zeros((n, 3), device=dev)
        split = cols["split"].clamp_min(1e-6) if "split" in cols else torch.ones((n, 1), device=dev)
        fields = dict(dual=dual, intersected=inter, bdf=bdf, split=split)
        R = self.resolution
        out, a = [], 0
        for b, count in enumerate(self.counts):
            c = self.coords[a:a + count, 1:]
            # lexicographic order (a model may emit its voxels in any order); stable, no sync
            key = (c[:, 0].long() * R + c[:, 1].long()) * R + c[:, 2].long()
            order = torch.argsort(key, stable=True)
            out.append(BDFGrid(coords=c[order].contiguous(),
                               **{k: v[a:a + count][order].contiguous() for k, v in fields.items()},
                               resolution=R, aabb=boxes[b].clone(), report={}))
            a += count
        return out

    def _boxes(self, aabb: Any) -> torch.Tensor:
        """(B, 2, 3) float32 CPU boxes for :meth:`grids`."""
        if aabb is None:
            if self.aabbs is not None:
                boxes = torch.as_tensor(self.aabbs, dtype=torch.float32).cpu()
                if boxes.shape != (len(self), 2, 3) or not bool(torch.isfinite(boxes).all()) \
                        or not bool((boxes[:, 1] > boxes[:, 0]).all()):
                    raise ValueError(f"batch.aabbs must be finite ({len(self)}, 2, 3) boxes [lo, hi] with "
                                     f"hi > lo, got shape {tuple(boxes.shape)}")
                return boxes
            aabb = TRELLIS_AABB
        box = torch.as_tensor(np.asarray(aabb, dtype=np.float32)) if not isinstance(aabb, torch.Tensor) \
            else aabb.detach().to("cpu", torch.float32)
        if box.shape != (2, 3) or not bool(torch.isfinite(box).all()) or not bool((box[1] > box[0]).all()):
            raise ValueError(f"aabb must be a finite (2, 3) box [lo, hi] with hi > lo, got {aabb!r}")
        return box.expand(len(self), 2, 3)

    def channel_slice(self, name: str) -> slice:
        """Columns of ``features`` that hold the grid field ``name``."""
        start = 0
        for c in self.channels:
            if c == name:
                return slice(start, start + FEATURE_WIDTHS[c])
            start += FEATURE_WIDTHS[c]
        raise KeyError(f"{name!r} is not in this batch's channels {self.channels}")


def _check_features(features: Any) -> tuple:
    if isinstance(features, str):
        features = (features,)
    try:
        features = tuple(features)
    except TypeError:
        raise TypeError(f"features must be a sequence of field names, got {type(features).__name__}") from None
    if not features:
        raise ValueError("features is empty; use e.g. bdf_warp.data.DEFAULT_FEATURES")
    for f in features:
        if f not in FEATURE_WIDTHS:
            raise ValueError(f"unknown feature {f!r}; choose from {sorted(FEATURE_WIDTHS)}")
    if len(set(features)) != len(features):
        raise ValueError(f"features lists a field twice: {features}")
    return features


def collate(grids: Sequence[BDFGrid] | GridBatch, features: Sequence[str] = DEFAULT_FEATURES) -> SparseBatch:
    """Concatenate grids into one :class:`SparseBatch`, on the grids' device.

    A :class:`bdf_warp.GridBatch` (``encode_batch``'s output) is already concatenated: its
    coords are taken as they are and each feature is one copy, with the same values as
    collating its ``grids()``.

    Every output element is written once, straight from the grid tensors, by torch ops on the
    grids' device (``torch.cat`` into column views of the preallocated outputs): on CUDA nothing
    visits the host and nothing synchronises (the per-sample sizes are host metadata; the
    offsets go up through pinned memory, asynchronously).

    Args:
        grids: non-empty sequence of BDFGrid, all on one device and of one resolution (grids
            with 0 voxels are allowed), or a GridBatch.
        features: grid fields to stack as feature channels, in order (see
            ``FEATURE_WIDTHS``; "dual" and "intersected" are shifted by -0.5).

    Returns:
        SparseBatch: coords (N, 4) int32, features (N, C) float32, offsets (B+1,) int64.

    Raises:
        TypeError: an item is not a BDFGrid.
        ValueError: empty list, mixed devices or resolutions, unknown features.
    """
    if isinstance(grids, GridBatch):
        return _collate_batch(grids, _check_features(features))
    if isinstance(grids, BDFGrid):
        grids = [grids]
    if not isinstance(grids, Sequence):
        raise TypeError(f"collate needs a list of BDFGrid, got {type(grids).__name__}")
    if len(grids) == 0:
        raise ValueError("collate got an empty list of grids")
    for i, g in enumerate(grids):
        if not isinstance(g, BDFGrid):
            raise TypeError(f"grids[{i}] is a {type(g).__name__}, not a BDFGrid")
    features = _check_features(features)
    device = grids[0].device
    res = grids[0].resolution
    for i, g in enumerate(grids):
        if g.device != device:
            raise ValueError(f"grids[{i}] is on {g.device} but grids[0] is on {device}")
        if g.resolution != res:
            raise ValueError(f"grids[{i}] has resolution {g.resolution} but grids[0] has {res}; "
                             f"batch grids of one resolution")
    if "material" in features:
        lacking = [i for i, g in enumerate(grids) if g.material is None]
        if lacking:
            raise ValueError(f"collate: features include 'material' but grids {lacking[:8]} have none "
                             f"(encode with materials=)")
    counts = tuple(len(g) for g in grids)
    n = sum(counts)
    width = sum(FEATURE_WIDTHS[f] for f in features)
    coords = torch.empty((n, 4), dtype=torch.int32, device=device)
    feats = torch.empty((n, width), dtype=torch.float32, device=device)
    offsets = _offsets(counts, device)
    if n:
        torch.cat([g.coords for g in grids], dim=0, out=coords[:, 1:])
        batch_ids = torch.arange(len(grids), dtype=torch.int32, device=device)
        coords[:, 0] = torch.repeat_interleave(batch_ids, offsets.diff(), output_size=n)
        _write_features(feats, features, lambda f: [getattr(g, f) for g in grids])
    aabbs = torch.stack([g.aabb.detach().to("cpu", torch.float32) for g in grids])
    return SparseBatch(coords, feats, offsets, counts, res, features, aabbs)


def _write_features(feats: torch.Tensor, features: tuple, parts) -> None:
    """Fill the (N, C) ``feats`` column group by group from ``parts(name)`` (tensors to stack)."""
    col = 0
    for f in features:
        w = FEATURE_WIDTHS[f]
        view = feats[:, col:col + w]
        torch.cat(parts(f), dim=0, out=view)   # bool -> float in the copy
        if f in _CENTRED:
            view.sub_(0.5)
        col += w


def _collate_batch(gb: GridBatch, features: tuple) -> SparseBatch:
    """:func:`collate` of an encode_batch result: no per-sample concatenation."""
    if "material" in features:
        raise ValueError("collate: a GridBatch has no material channels (encode_materials works per grid)")
    n = int(gb.coords.shape[0])
    feats = torch.empty((n, sum(FEATURE_WIDTHS[f] for f in features)), dtype=torch.float32, device=gb.device)
    if n:
        _write_features(feats, features, lambda f: [getattr(gb, f)])
    counts = gb.counts
    return SparseBatch(gb.coords, feats, _offsets(counts, gb.device), counts, gb.resolution, features,
                       gb.aabbs.detach().to("cpu", torch.float32))


def _offsets(counts: Sequence[int], device: torch.device) -> torch.Tensor:
    host = torch.zeros(len(counts) + 1, dtype=torch.int64)
    if counts:
        host[1:] = torch.tensor(counts, dtype=torch.int64).cumsum(0)
    if device.type == "cuda":
        return host.pin_memory().to(device, non_blocking=True)
    return host if device.type == "cpu" else host.to(device)


# -- preprocessed grids ------------------------------------------------------------------------
class GridDataset(Dataset):
    """Grids written by ``bdf-warp preprocess`` (one ``BDFGrid`` per item).

    Args:
        manifest_or_dir: the output folder of ``preprocess`` (its ``manifest.jsonl`` is read) or
            a manifest file; a folder without a manifest is scanned for ``*.npz`` grid files.
        resolution: keep items of this resolution. Required when the folder holds several.
        device: where ``__getitem__`` loads grids (default CPU: DataLoader workers).
        shard: keep only this rank's items, ``items[rank::world_size]`` (torch.distributed or
            torchrun's env; or ``rank``/``world_size``).

    Attributes:
        records: list[dict]. Manifest records of the items (status "ok"), sorted by asset.
        sizes: list[int]. Voxel count of each item (for :class:`BucketBatchSampler`).
        sharded: bool. Whether ``shard`` applied.
    """

    def __init__(self, manifest_or_dir: str | os.PathLike, resolution: int | None = None, *,
                 device: Any = "cpu", shard: bool = False, rank: int | None = None,
                 world_size: int | None = None):
        if not isinstance(manifest_or_dir, (str, os.PathLike)):
            raise TypeError(f"manifest_or_dir must be a path, got {type(manifest_or_dir).__name__}")
        path = os.fspath(manifest_or_dir)
        if resolution is not None and (isinstance(resolution, bool) or not isinstance(resolution, int)):
            raise TypeError(f"resolution must be an int or None, got {type(resolution).__name__}")
        self.device = torch.device(device)
        if os.path.isdir(path):
            root = path
            manifest = os.path.join(path, MANIFEST)
            records = read_manifest(manifest) if os.path.exists(manifest) else _scan_grids(path)
        elif os.path.isfile(path):
            root = os.path.dirname(os.path.abspath(path))
            records = read_manifest(path)
        else:
            raise ValueError(f"no preprocessed data at {path!r} (expected a folder or a manifest.jsonl)")
        records = [r for r in records if r.get("status") == "ok" and r.get("file")]
        found = sorted({int(r["resolution"]) for r in records})
        if resolution is None:
            if len(found) > 1:
                raise ValueError(f"{path} holds resolutions {found}; pass resolution= to pick one")
        else:
            if resolution not in found:
                raise ValueError(f"{path} holds no grids at resolution {resolution} (found {found})")
            records = [r for r in records if int(r["resolution"]) == resolution]
        records.sort(key=lambda r: (str(r.get("asset")), r["id"]))
        self.root = root
        idx, self.sharded = _shard_indices(len(records), shard, rank, world_size)
        self.records = [records[i] for i in idx]
        self.resolution = found[0] if (resolution is None and found) else resolution
        self.sizes = [int(r.get("voxels") or 0) for r in self.records]

    def __len__(self) -> int:
        return len(self.records)

    def path(self, i: int) -> str:
        """Absolute path of item ``i``'s grid file."""
        return os.path.join(self.root, self.records[i]["file"])

    def __getitem__(self, i: int) -> BDFGrid:
        """Item ``i`` as a BDFGrid on ``self.device`` (coords (N,3) int32, dual/bdf (N,3) f32, ...)."""
        return BDFGrid.load(self.path(i), device=self.device)

    def meta(self, i: int) -> dict:
        """Manifest record of item ``i`` plus the normalisation stored in its file:
        ``norm_centre`` (3 floats) and ``norm_scale`` (``normalize(v) = (v - centre) * scale``)."""
        out = dict(self.records[i])
        with np.load(self.path(i), allow_pickle=False) as z:
            if "norm_centre" in z:
                out["norm_centre"] = [float(x) for x in z["norm_centre"]]
                out["norm_scale"] = float(z["norm_scale"])
        return out


def _scan_grids(root: str) -> list[dict]:
    """Records for the ``*.npz`` files under ``root`` (a folder without a manifest)."""
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for fn in sorted(filenames):
            if not fn.endswith(".npz") or fn.startswith("."):
                continue
            full = os.path.join(dirpath, fn)
            rel = os.path.relpath(full, root).replace(os.sep, "/")
            try:
                with np.load(full, allow_pickle=False) as z:
                    if "coords" not in z or "resolution" not in z:
                        continue
                    res = int(z["resolution"])
                    report = dict(zip((str(k) for k in z["report_keys"]), z["report_values"])) \
                        if "report_keys" in z else {}
                    voxels = int(report["voxels"]) if "voxels" in report else None
            except Exception:
                continue
            out.append({"id": rel, "asset": rel, "file": rel, "resolution": res, "status": "ok",
                        "voxels": voxels})
    return out


# -- on-the-fly encoding -------------------------------------------------------------------------
def _rotation(rng: np.random.Generator, mode: str) -> np.ndarray:
    """A random rotation matrix (3, 3) float64."""
    if mode == "so3":                       # uniform on SO(3): a normalised Gaussian quaternion
        q = rng.normal(size=4)
        w, x, y, z = q / np.linalg.norm(q)
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    if mode == "axis24":                    # one of the 24 rotations that map axes onto axes
        while True:
            m = np.eye(3)[rng.permutation(3)] * rng.choice([-1.0, 1.0], size=3)[:, None]
            if np.linalg.det(m) > 0:
                return m
    axis = "xyz".index(mode)                # about one axis, uniform angle
    t = rng.uniform(0.0, 2.0 * np.pi)
    c, s = np.cos(t), np.sin(t)
    i, j = [k for k in range(3) if k != axis]
    m = np.eye(3)
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


@dataclass(frozen=True)
class Augment:
    """Random mesh augmentation applied before encoding (seeded by the caller's generator).

    Order: rotate -> stretch -> mirror -> re-normalise into ``[-0.5, 0.5]^3`` -> scale. (A
    uniform scale before normalising would be undone by it, so size is the last step and
    shrinks the normalised mesh inside TRELLIS.2's cube.)

    Attributes:
        rotate: None, ``"so3"`` (uniform random rotation), ``"x"``/``"y"``/``"z"`` (about one
            axis, e.g. the up axis) or ``"axis24"`` (the 24 axis-aligned rotations).
        stretch: float in [0, 1): each axis scaled by a factor in ``[1 - stretch, 1 + stretch]``.
        flip: bool. Mirror each axis with probability 1/2 (face winding is reversed on an odd
            number of mirrors, so normals keep pointing outwards).
        scale: (lo, hi) with ``0 < lo <= hi <= 1``: final size relative to the unit cube.
    """

    rotate: str | None = "so3"
    stretch: float = 0.1
    flip: bool = True
    scale: tuple = (0.8, 1.0)

    def __post_init__(self):
        if self.rotate not in (None, "so3", "x", "y", "z", "axis24"):
            raise ValueError(f"rotate must be None, 'so3', 'x', 'y', 'z' or 'axis24', got {self.rotate!r}")
        if not isinstance(self.stretch, (int, float)) or not 0 <= self.stretch < 1:
            raise ValueError(f"stretch must be a float in [0, 1), got {self.stretch!r}")
        if not isinstance(self.flip, bool):
            raise TypeError(f"flip must be a bool, got {type(self.flip).__name__}")
        try:
            lo, hi = (float(x) for x in self.scale)
        except (TypeError, ValueError):
            raise TypeError(f"scale must be a pair (lo, hi), got {self.scale!r}") from None
        if not 0 < lo <= hi <= 1:
            raise ValueError(f"scale must satisfy 0 < lo <= hi <= 1 (the mesh must stay inside the "
                             f"[-0.5, 0.5]^3 aabb), got {self.scale!r}")

    def __call__(self, vertices: np.ndarray, faces: np.ndarray,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Augment a mesh.

        Args:
            vertices: ndarray (V, 3) float. Any placement (normalised or not).
            faces: ndarray (F, 3) int64.
            rng: numpy Generator that drives every random choice.

        Returns:
            (vertices (V, 3) float32 inside ``[-0.5, 0.5]^3``, faces (F, 3) int64).
        """
        from .encoder import normalize
        v = np.asarray(vertices, dtype=np.float64)
        v = v - (v.min(axis=0) + v.max(axis=0)) / 2
        if self.rotate is not None:
            v = v @ _rotation(rng, self.rotate).T
        if self.stretch > 0:
            v = v * rng.uniform(1 - self.stretch, 1 + self.stretch, size=3)
        f = faces
        if self.flip:
            signs = np.where(rng.random(3) < 0.5, -1.0, 1.0)
            v = v * signs
            if int((signs < 0).sum()) % 2 == 1:
                f = faces[:, [0, 2, 1]]
        v = normalize(v.astype(np.float32))
        lo, hi = self.scale
        s = np.float32(rng.uniform(lo, hi) if hi > lo else lo)
        return (v * s).astype(np.float32), np.ascontiguousarray(f, dtype=np.int64)


class MeshDataset(Dataset):
    """Meshes encoded on the fly (optionally augmented), one ``BDFGrid`` per item.

    Each item: read (trimesh, welded; cached with ``cache=True``) -> ``bdf_warp.normalize`` ->
    ``augment(vertices, faces, rng)`` -> ``bdf_warp.encode`` at ``resolution`` in TRELLIS.2's
    aabb ``[-0.5, 0.5]^3`` on ``device``. The generator of item ``i`` is
    ``numpy.random.default_rng([seed, epoch, i])``, so an epoch is reproducible whatever the
    worker count or order; call :meth:`set_epoch` each epoch for new augmentations.

    Args:
        paths: a path or list of paths (mesh files or folders, searched recursively, sorted),
            or a :class:`bdf_warp.meshpack.MeshPack` (meshes already welded and normalised).
        resolution: int R of the grids.
        augment: True (``Augment()``), False/None (no augmentation), an :class:`Augment`, or a
            callable ``(vertices (V,3) float32, faces (F,3) int64, rng) -> (vertices, faces)``
            that keeps the vertices inside ``[-0.5, 0.5]^3``.
        device: where to encode; None: CUDA when present, else the CPU. Tensors stay there.
        seed: int seed of the augmentation.
        cache: keep the parsed meshes in memory after the first read.
        shard: keep only this rank's meshes, ``paths[rank::world_size]``.
        sizes: optional per-mesh size estimates (e.g. voxel counts from a previous run) for
            :class:`BucketBatchSampler`; None leaves ``self.sizes`` None.
    """

    def __init__(self, paths: Any, resolution: int, augment: Any = True, *, device: Any = None,
                 seed: int = 0, cache: bool = False, shard: bool = False, rank: int | None = None,
                 world_size: int | None = None, sizes: Sequence[int] | None = None):
        from .validate import check_resolution
        if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)):
            raise TypeError(f"resolution must be an int, got {type(resolution).__name__}")
        self.resolution = check_resolution(int(resolution))
        if augment is True:
            augment = Augment()
        elif augment is False:
            augment = None
        if augment is not None and not callable(augment):
            raise TypeError(f"augment must be True/False/None, an Augment or a callable, got {type(augment).__name__}")
        self.augment = augment
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        self.seed = int(seed)
        if device is None:
            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.device = torch.device(device)
        from .meshpack import MeshPack
        self._pack = paths if isinstance(paths, MeshPack) else None
        assets = list(range(len(self._pack))) if self._pack is not None else discover(paths)
        if sizes is not None:
            sizes = [int(s) for s in sizes]
            if len(sizes) != len(assets):
                raise ValueError(f"sizes has {len(sizes)} entries but there are {len(assets)} meshes")
        idx, self.sharded = _shard_indices(len(assets), shard, rank, world_size)
        self.assets = [assets[i] for i in idx]
        # a pack's meshes are named by their pack names (there are no files)
        self.paths = [self._pack.names[a] for a in self.assets] if self._pack is not None else \
            [a.path for a in self.assets]
        self.sizes = None if sizes is None else [sizes[i] for i in idx]
        self.cache = bool(cache)
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Use the augmentations of ``epoch`` (call it at the start of every epoch)."""
        if isinstance(epoch, bool) or not isinstance(epoch, (int, np.integer)) or epoch < 0:
            raise ValueError(f"epoch must be a non-negative int, got {epoch!r}")
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.paths)

    def mesh(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Mesh ``i``, welded and normalised: (vertices (V,3) float32, faces (F,3) int64)."""
        from .encoder import normalize
        if i in self._cache:
            return self._cache[i]
        if self._pack is not None:
            v, f = self._pack.mesh(self.assets[i])        # in memory already
            return normalize(v), f
        v, f = load_mesh(self.paths[i])
        out = (normalize(v), f)
        if self.cache:
            self._cache[i] = out
        return out

    def _index(self, i: Any) -> int:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise TypeError(f"index must be an int, got {type(i).__name__}")
        if not -len(self) <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} meshes")
        return int(i) % len(self)

    def _tensors(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Mesh ``i`` (augmented with the current epoch's draw) as tensors on ``self.device``."""
        v, f = self.mesh(i)
        if self.augment is not None:
            rng = np.random.default_rng([self.seed, self.epoch, i])
            v, f = self.augment(v, f, rng)
        vt = torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32)).to(self.device)
        ft = torch.from_numpy(np.ascontiguousarray(f, dtype=np.int64)).to(self.device)
        return vt, ft

    def __getitem__(self, i: int) -> BDFGrid:
        """Item ``i`` encoded on ``self.device`` (augmented with the current epoch's draw)."""
        from .encoder import encode
        vt, ft = self._tensors(self._index(i))
        return encode(vt, ft, resolution=self.resolution, aabb=[list(TRELLIS_AABB[0]), list(TRELLIS_AABB[1])],
                      device=self.device)

    def encode_batch(self, indices: Sequence[int]) -> GridBatch:
        """Items ``indices`` encoded together (``bdf_warp.encode_batch``: one set of launches);
        sample b is bit-identical to ``self[indices[b]]``."""
        from .encoder import encode_batch
        meshes = [self._tensors(self._index(i)) for i in indices]
        return encode_batch(meshes, self.resolution, aabb=[list(TRELLIS_AABB[0]), list(TRELLIS_AABB[1])],
                            device=self.device)

    def __getitems__(self, indices: Sequence[int]) -> list[BDFGrid]:
        """What a ``DataLoader`` with a batch size asks for: the batch through :meth:`encode_batch`."""
        return self.encode_batch(list(indices)).grids()


# -- size bucketing -------------------------------------------------------------------------------
class BucketBatchSampler(Sampler):
    """Batches of indices whose sizes (voxel counts) are similar.

    Each epoch: shuffle the indices (seeded by ``seed`` and the epoch), cut them into pools of
    ``pool_batches`` batches, sort every pool by size, cut it into batches, shuffle the batches.
    Batches close at ``batch_size`` samples or before ``max_voxels`` voxels would be exceeded
    (a sample larger than ``max_voxels`` gets a batch of its own), whichever comes first.

    With ``num_replicas > 1`` every rank computes the same batch list and takes
    ``batches[rank::num_replicas]``; the list is padded with its first batches (or truncated,
    with ``drop_last``) so that every rank runs the same number of steps.

    Args:
        sizes: sequence of ints (voxels per item), or a dataset with a ``sizes`` attribute.
        batch_size: max samples per batch (None: only ``max_voxels`` limits).
        max_voxels: max total voxels per batch (None: only ``batch_size`` limits).
        shuffle: shuffle samples and batches (False: sorted pools in index order).
        seed: int seed, the same on every rank.
        pool_batches: batches per sorting pool (larger: closer sizes, less randomness).
        drop_last: drop batches with fewer than ``batch_size`` samples, and truncate instead of
            padding across ranks.
        num_replicas, rank: sharding; default ``torch.distributed``'s world size and rank (or
            torchrun's env), except for a dataset built with ``shard=True`` (not sharded twice).
    """

    def __init__(self, sizes: Any, batch_size: int | None = None, max_voxels: int | None = None, *,
                 shuffle: bool = True, seed: int = 0, pool_batches: int = 64, drop_last: bool = False,
                 num_replicas: int | None = None, rank: int | None = None):
        sharded_dataset = False
        if hasattr(sizes, "sizes") and not isinstance(sizes, (list, tuple, np.ndarray, torch.Tensor)):
            sharded_dataset = bool(getattr(sizes, "sharded", False))
            sizes = sizes.sizes
            if sizes is None:
                raise ValueError("the dataset has no sizes (MeshDataset: pass sizes=...); "
                                 "give a sequence of per-item sizes")
        if isinstance(sizes, torch.Tensor):
            sizes = sizes.tolist()
        try:
            sizes = [int(s) for s in sizes]
        except (TypeError, ValueError):
            raise TypeError("sizes must be a sequence of ints or a dataset with .sizes") from None
        if any(s < 0 for s in sizes):
            raise ValueError("sizes must be non-negative")
        if batch_size is None and max_voxels is None:
            raise ValueError("give batch_size, max_voxels or both")
        for name, v in (("batch_size", batch_size), ("max_voxels", max_voxels), ("pool_batches", pool_batches)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1):
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if num_replicas is None and rank is None:
            r, w = (0, 1) if sharded_dataset else rank_world()
        else:
            r0, w0 = rank_world()
            r = r0 if rank is None else rank
            w = w0 if num_replicas is None else num_replicas
        self.rank, self.num_replicas = _check_rank(r, w)
        self.sizes = sizes
        self.batch_size = None if batch_size is None else int(batch_size)
        self.max_voxels = None if max_voxels is None else int(max_voxels)
        self.shuffle = bool(shuffle)
        self.seed = int(seed)
        self.pool_batches = int(pool_batches)
        self.drop_last = bool(drop_last)
        self.epoch = 0
        self._cached: tuple[int, list[list[int]]] | None = None

    def set_epoch(self, epoch: int) -> None:
        """Draw the batches of ``epoch`` (call it at the start of every epoch, on every rank)."""
        self.epoch = int(epoch)

    def _pool_size(self) -> int:
        if self.batch_size is not None:
            return self.batch_size * self.pool_batches
        mean = max(1.0, float(np.mean(self.sizes)) if self.sizes else 1.0)
        return max(1, int(self.pool_batches * max(1.0, self.max_voxels / mean)))

    def all_batches(self) -> list[list[int]]:
        """The epoch's batches over all ranks (before sharding)."""
        n = len(self.sizes)
        rng = np.random.default_rng([self.seed, self.epoch])
        order = rng.permutation(n) if self.shuffle else np.arange(n)
        sizes = np.asarray(self.sizes, dtype=np.int64)
        batches: list[list[int]] = []
        pool = self._pool_size()
        for start in range(0, n, pool):
            chunk = order[start:start + pool]
            chunk = chunk[np.argsort(sizes[chunk], kind="stable")]
            cur: list[int] = []
            total = 0
            for idx in chunk.tolist():
                s = int(sizes[idx])
                full = self.batch_size is not None and len(cur) >= self.batch_size
                over = self.max_voxels is not None and cur and total + s > self.max_voxels
                if full or over:
                    batches.append(cur)
                    cur, total = [], 0
                cur.append(idx)
                total += s
            if cur:
                batches.append(cur)
        if self.drop_last and self.batch_size is not None:
            batches = [b for b in batches if len(b) == self.batch_size]
        if self.shuffle:
            perm = rng.permutation(len(batches))
            batches = [batches[i] for i in perm]
        return batches

    def _batches(self) -> list[list[int]]:
        if self._cached is not None and self._cached[0] == self.epoch:
            return self._cached[1]
        batches = self.all_batches()
        w = self.num_replicas
        if w > 1 and batches:
            if self.drop_last:
                batches = batches[:len(batches) - len(batches) % w]
            else:
                pad = (-len(batches)) % w
                batches = batches + [batches[i % len(batches)] for i in range(pad)]
            batches = batches[self.rank::w]
        self._cached = (self.epoch, batches)
        return batches

    def __iter__(self) -> Iterator[list[int]]:
        return iter([list(b) for b in self._batches()])

    def __len__(self) -> int:
        return len(self._batches())


# -- voxel-budget batches from on-the-fly encoding -------------------------------------------------
class VoxelBudgetBatches:
    """Endless batches of grids from a dataset that encodes on the fly, packed to a voxel budget.

    Each epoch visits the items in a seeded random order (``numpy.random.default_rng([seed,
    epoch])``) and calls ``dataset.set_epoch(epoch)`` (fresh augmentations). Grids join the
    current batch until it holds ``batch_size`` of them or the next one would take it past
    ``max_voxels``; that grid then opens the next batch (a grid larger than the budget gets a
    batch of its own and is counted in ``oversize``). Nothing is skipped. A dataset with
    ``encode_batch`` (MeshDataset) encodes the items it needs next together, one call per batch
    (those that do not fit wait for the next batch); the batches are the same as one by one.

    The position is ``state_dict()`` = ``{"epoch", "cursor"}``: the item the next batch starts
    with. Restoring it (``load_state_dict``) gives the same batches again, bit for bit, because
    an item's augmentation depends only on (seed, epoch, index) and encoding is deterministic.

    Args:
        dataset: a :class:`MeshDataset` (or any dataset of BDFGrid with ``set_epoch``).
        batch_size: max grids per batch.
        max_voxels: max voxels per batch (None: no budget).
        seed: int, the order's seed (the same on every rank when the dataset is sharded).
        shuffle: random order (False: index order every epoch).

    Yields:
        ``(grids: list[BDFGrid], indices: list[int])``.
    """

    def __init__(self, dataset, batch_size: int, max_voxels: int | None = None, *, seed: int = 0,
                 shuffle: bool = True):
        if len(dataset) == 0:
            raise ValueError("the dataset is empty")
        for name, v in (("batch_size", batch_size), ("max_voxels", max_voxels)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1):
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        self.dataset, self.batch_size, self.max_voxels = dataset, int(batch_size), max_voxels
        self.seed, self.shuffle = int(seed), bool(shuffle)
        self.epoch, self.cursor = 0, 0
        self.oversize = 0

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "cursor": self.cursor}

    def load_state_dict(self, state: dict) -> None:
        self.epoch, self.cursor = int(state["epoch"]), int(state["cursor"])

    def _order(self, epoch: int) -> np.ndarray:
        n = len(self.dataset)
        return np.random.default_rng([self.seed, epoch]).permutation(n) if self.shuffle else np.arange(n)

    def _ahead(self, epoch: int, cursor: int, k: int, orders: dict) -> list:
        """The next ``k`` items from position (epoch, cursor), encoded: one ``encode_batch`` per
        epoch they span when the dataset has it (MeshDataset), else one item at a time.
        Returns [(epoch, cursor, index, grid), ...] in visiting order."""
        items = []
        while len(items) < k:
            if epoch not in orders:
                orders.clear()
                orders[epoch] = self._order(epoch)
            order = orders[epoch]
            if cursor >= len(order):
                epoch, cursor = epoch + 1, 0
                continue
            items.append((epoch, cursor, int(order[cursor])))
            cursor += 1
        out = []
        for ep in sorted({e for e, _c, _i in items}):
            group = [it for it in items if it[0] == ep]
            if hasattr(self.dataset, "set_epoch"):
                self.dataset.set_epoch(ep)
            if hasattr(self.dataset, "encode_batch") and len(group) > 1:
                grids = self.dataset.encode_batch([i for _e, _c, i in group]).grids()
            else:
                grids = [self.dataset[i] for _e, _c, i in group]
            out += [(e, c, i, g) for (e, c, i), g in zip(group, grids)]
        return out

    def __iter__(self):
        # grids encoded ahead (the rest of the last encode_batch) wait here, in visiting order;
        # a batch is the same whether its grids were encoded one by one or together
        pending: deque = deque()
        orders: dict = {}
        while True:
            grids, indices, total = [], [], 0
            epoch, cursor = self.epoch, self.cursor
            while len(grids) < self.batch_size:
                if not pending:
                    pending.extend(self._ahead(epoch, cursor, self.batch_size - len(grids), orders))
                e, c, i, g = pending[0]
                if grids and self.max_voxels is not None and total + len(g) > self.max_voxels:
                    break                           # it opens the next batch
                pending.popleft()
                grids.append(g)
                indices.append(i)
                total += len(g)
                epoch, cursor = e, c + 1
            if self.max_voxels is not None and len(grids) == 1 and total > self.max_voxels:
                self.oversize += 1
            self.epoch, self.cursor = epoch, cursor
            yield grids, indices
