"""Sparse structures (voxels + cached kernel maps) and sparse tensors (a structure + features)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from ... import sparse as kmaps


class SparseStructure:
    """The voxels of a batch of sparse grids, with their kernel maps cached.

    Args:
        coords: Tensor (N, 4) int32 ``[b, i, j, k]``, sorted by (b, i, j, k), no duplicates.
        resolution: int R (coordinates in ``[0, R)``).
        batch_size: int B (samples ``0 .. B-1``; a sample may have no voxels).
        check: validate the order once (one device read); maps built later trust it.

    The maps are built on first use and kept: :meth:`neighbors` (N, 27) int32, :meth:`down`
    (the parent structure and its maps), :meth:`counts` (voxels per sample).
    """

    def __init__(self, coords: torch.Tensor, resolution: int, batch_size: int, *, check: bool = True):
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
        self.coords = coords
        self.resolution = int(resolution)
        self.batch_size = batch_size
        self._keys = kmaps.structure_keys(coords, self.resolution, check=check)
        if check and coords.shape[0] and int(coords[-1, 0]) >= batch_size:
            raise ValueError(f"coords name sample {int(coords[-1, 0])} but batch_size is {batch_size}")
        self._neighbors: dict[int, torch.Tensor] = {}
        self._down: tuple[kmaps.DownsampleMap, SparseStructure] | None = None
        self._counts: tuple[int, ...] | None = None
        self._octant: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.coords.shape[0])

    def __repr__(self) -> str:
        return f"SparseStructure(N={len(self)}, resolution={self.resolution}, batch_size={self.batch_size})"

    @property
    def device(self) -> torch.device:
        return self.coords.device

    def neighbors(self, kernel_size: int = 3) -> torch.Tensor:
        """Tensor (N, K^3) int32: the submanifold neighbour table (``bdf_warp.sparse.neighbor_map``)."""
        if kernel_size not in self._neighbors:
            self._neighbors[kernel_size] = kmaps.neighbor_map(self.coords, self.resolution, kernel_size,
                                                              keys=self._keys)
        return self._neighbors[kernel_size]

    def down(self) -> tuple[kmaps.DownsampleMap, "SparseStructure"]:
        """The stride-2 coarsening: ``(DownsampleMap, parent structure)``, built once."""
        if self._down is None:
            # validated at construction (or built by a downsample): no second check, no reads but
            # the parent count
            m = kmaps.downsample_map(self.coords, self.resolution, check=False, batch_size=self.batch_size)
            self._down = (m, SparseStructure(m.coords, m.resolution, self.batch_size, check=False))
        return self._down

    def octant(self) -> torch.Tensor:
        """Tensor (N,) int64: each voxel's octant in its parent, ``(i & 1) 4 + (j & 1) 2 + (k & 1)``."""
        if self._octant is None:
            c = self.coords.long()
            self._octant = (c[:, 1] & 1) * 4 + (c[:, 2] & 1) * 2 + (c[:, 3] & 1)
        return self._octant

    def counts(self) -> tuple[int, ...]:
        """Voxels per sample (read from the device once)."""
        if self._counts is None:
            c = torch.bincount(self.coords[:, 0].long(), minlength=self.batch_size)
            self._counts = tuple(int(x) for x in c.tolist())
        return self._counts

    def levels(self, n: int) -> list["SparseStructure"]:
        """``[self, self.down(), ..., n times down]``: the coarse-to-fine pyramid, finest first."""
        out = [self]
        for _ in range(n):
            out.append(out[-1].down()[1])
        return out


@dataclass
class SparseTensor:
    """Features on a sparse structure.

    Attributes:
        feats: Tensor (N, C), any float dtype, autograd-tracked.
        structure: SparseStructure whose voxels the rows belong to.
    """

    feats: torch.Tensor
    structure: SparseStructure
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.feats, torch.Tensor) or self.feats.dim() != 2:
            raise ValueError(f"feats must be a (N, C) tensor, got {getattr(self.feats, 'shape', type(self.feats))}")
        if self.feats.shape[0] != len(self.structure):
            raise ValueError(f"feats has {self.feats.shape[0]} rows but the structure has {len(self.structure)} voxels")

    @classmethod
    def from_batch(cls, batch: Any, features: torch.Tensor | None = None) -> "SparseTensor":
        """A tensor over a :class:`bdf_warp.data.SparseBatch`'s voxels (its own tensors, no copy).

        Args:
            batch: SparseBatch (coords (N, 4) int32 sorted as ``collate`` writes them).
            features: optional (N, C) features instead of ``batch.features``.
        """
        s = SparseStructure(batch.coords, batch.resolution, batch.batch_size)
        return cls(batch.features if features is None else features, s)

    @property
    def coords(self) -> torch.Tensor:
        return self.structure.coords

    @property
    def device(self) -> torch.device:
        return self.feats.device

    def replace(self, feats: torch.Tensor) -> "SparseTensor":
        """The same structure with new features."""
        return SparseTensor(feats, self.structure)

    def __repr__(self) -> str:
        return f"SparseTensor(N={self.feats.shape[0]}, C={self.feats.shape[1]}, {self.structure})"
