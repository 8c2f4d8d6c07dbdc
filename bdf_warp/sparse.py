"""Kernel maps for sparse convolution on batched voxel structures (torch in, torch out, Warp inside).

A *structure* is a tensor ``coords (N, 4) int32`` of voxels ``[b, i, j, k]`` with ``0 <= i, j, k <
resolution``, sorted by ``(b, i, j, k)`` without duplicates: the order that
:func:`bdf_warp.data.collate` gives (``SparseBatch.coords``). Everything here runs on the
structure's device, on torch's current stream, with no host copy of the voxels:

    nbr = neighbor_map(coords, 512)                 # (N, 27) int32, -1 where no neighbour
    down = downsample_map(coords, 512)              # parents (P, 4), child -> parent, children (P, 8)
    parent = parent_map(fine_coords, 512, coarse)   # (N,) int32: a fine voxel's parent in ``coarse``

The maps are what ``bdf_warp.models.sparse`` turns into gather -> GEMM convolutions. Column
``o = (dx + 1) 9 + (dy + 1) 3 + (dz + 1)`` of a 3x3x3 neighbour map is the voxel at offset
``(dx, dy, dz)``, the layout of a dense ``conv3d`` weight ``[:, :, dx + 1, dy + 1, dz + 1]``; the
children of a parent are ordered by octant ``(i & 1) 4 + (j & 1) 2 + (k & 1)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import warp as wp

from ._wp import on_device, wa
from .kernels import kernel_maps as K


@dataclass(frozen=True)
class DownsampleMap:
    """The stride-2 coarsening of a structure.

    Attributes:
        coords: Tensor (P, 4) int32. The parents ``[b, i >> 1, j >> 1, k >> 1]``, sorted.
        resolution: int. The parents' resolution, ``ceil(R / 2)``.
        parent: Tensor (N,) int32. Each child's row in ``coords``.
        children: Tensor (P, 8) int32. Each parent's children by octant, -1 where absent.
    """

    coords: torch.Tensor
    resolution: int
    parent: torch.Tensor
    children: torch.Tensor


def _check_coords(coords, resolution: int, name: str = "coords") -> None:
    if not isinstance(coords, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor (N, 4) int32, got {type(coords).__name__}")
    if coords.dtype != torch.int32 or coords.dim() != 2 or coords.shape[1] != 4:
        raise ValueError(f"{name} must be (N, 4) int32 [batch, i, j, k], got {tuple(coords.shape)} {coords.dtype}")
    if isinstance(resolution, bool) or not isinstance(resolution, int) or resolution < 1:
        raise ValueError(f"resolution must be a positive int, got {resolution!r}")
    if coords.device.type not in ("cpu", "cuda"):
        raise ValueError(f"{name} must be on a cpu or cuda device, got {coords.device}")


def structure_keys(coords: torch.Tensor, resolution: int, check: bool = True) -> torch.Tensor:
    """Sort keys of a structure: Tensor (N,) int64, ``((b R + i) R + j) R + k``.

    Args:
        coords: Tensor (N, 4) int32 ``[b, i, j, k]``.
        resolution: int R (coordinates must lie in ``[0, R)``).
        check: raise ``ValueError`` unless the keys strictly increase (sorted, no duplicates) and
            the coordinates lie in range; this reads three numbers back from the device, in one read.
    """
    _check_coords(coords, resolution)
    coords = coords.contiguous()
    n = coords.shape[0]
    keys = torch.empty(n, dtype=torch.int64, device=coords.device)
    if n == 0:
        return keys
    with on_device(coords.device):
        wp.launch(K.kmap_keys_kernel, n, [wa(coords), wp.int64(resolution), wa(keys)])
        if not check:
            return keys
        bad = torch.zeros(1, dtype=torch.int32, device=coords.device)
        if n > 1:
            wp.launch(K.kmap_order_violations_kernel, n - 1, [wa(keys), wa(bad)])
    # the range and the order read back together: one device read
    lo, hi, nbad = torch.stack([coords.min().long(), coords[:, 1:].max().long(), bad[0].long()]).tolist()
    if lo < 0 or hi >= resolution:
        raise ValueError(f"coords must be non-negative with i, j, k < resolution {resolution}; "
                         f"found values in [{lo}, {hi}]")
    if nbad:
        raise ValueError(f"coords are not sorted by (batch, i, j, k) without duplicates: {nbad} of "
                         f"{n - 1} neighbouring rows are out of order or equal; sort them with "
                         f"bdf_warp.sparse.sort_coords")
    return keys


def sort_coords(coords: torch.Tensor, resolution: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Sort a structure: ``(sorted coords (N, 4) int32, order (N,) int64)`` with
    ``sorted = coords[order]``. Duplicates are kept (and then rejected by the maps)."""
    keys = structure_keys(coords, resolution, check=False)
    order = torch.argsort(keys, stable=True)
    return coords[order].contiguous(), order


def neighbor_map(coords: torch.Tensor, resolution: int, kernel_size: int = 3, *,
                 keys: torch.Tensor | None = None) -> torch.Tensor:
    """Submanifold neighbour table of a sorted structure.

    Args:
        coords: Tensor (N, 4) int32, sorted (see the module docstring).
        resolution: int R.
        kernel_size: odd int K (3 for a 3x3x3 convolution).
        keys: the structure's keys from :func:`structure_keys`, when already computed.

    Returns:
        Tensor (N, K^3) int32: column ``(dx + r) K^2 + (dy + r) K + (dz + r)`` (``r = K // 2``)
        holds the row of voxel ``(b, i + dx, j + dy, k + dz)``, or -1.
    """
    if isinstance(kernel_size, bool) or not isinstance(kernel_size, int) or kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size must be a positive odd int, got {kernel_size!r}")
    if keys is None:
        keys = structure_keys(coords, resolution)
    coords = coords.contiguous()
    n = coords.shape[0]
    table = torch.empty((n, kernel_size ** 3), dtype=torch.int32, device=coords.device)
    if n == 0:
        return table
    with on_device(coords.device):
        wp.launch(K.kmap_submanifold_kernel, (n, kernel_size ** 3),
                  [wa(coords), wa(keys), n, int(resolution), kernel_size // 2, wa(table)])
    return table


def downsample_map(coords: torch.Tensor, resolution: int, *, check: bool = True,
                   batch_size: int | None = None) -> DownsampleMap:
    """Stride-2 parents of a sorted structure, with the child -> parent and parent -> children maps.

    Args:
        coords: Tensor (N, 4) int32, sorted.
        resolution: int R of ``coords``.
        check: validate ``coords`` first (one device read); False for a structure already
            validated (as ``SparseStructure`` does for every level after the first).
        batch_size: the samples' count when known (else read from the last row: one device read).

    Returns:
        :class:`DownsampleMap` (the parents at resolution ``ceil(R / 2)``). One host read (the
        parent count) sizes the outputs.
    """
    if check:
        structure_keys(coords, resolution)
    else:
        _check_coords(coords, resolution)
    coords = coords.contiguous()
    n = coords.shape[0]
    device = coords.device
    rp = (resolution + 1) // 2
    if n == 0:
        return DownsampleMap(torch.empty((0, 4), dtype=torch.int32, device=device), rp,
                             torch.empty(0, dtype=torch.int32, device=device),
                             torch.empty((0, 8), dtype=torch.int32, device=device))
    batch = int(coords[-1, 0]) + 1 if batch_size is None else int(batch_size)
    with on_device(device):
        keys = torch.empty(2 * n, dtype=torch.int64, device=device)
        index = torch.empty(2 * n, dtype=torch.int32, device=device)
        wp.launch(K.kmap_parent_keys_kernel, n, [wa(coords), wp.int64(rp), wa(keys), wa(index)])
        unique, run_start, n_parents = K.sort_parent_keys(wa(keys), wa(index), n, K.key_bits(batch, rp))
        parent = torch.empty(n, dtype=torch.int32, device=device)
        children = torch.full((n_parents, 8), -1, dtype=torch.int32, device=device)
        parent_coords = torch.empty((n_parents, 4), dtype=torch.int32, device=device)
        wp.launch(K.kmap_children_kernel, n_parents,
                  [wa(coords), wa(index), run_start, unique, wp.int64(rp), wa(parent), wa(children),
                   wa(parent_coords)])
    return DownsampleMap(parent_coords, rp, parent, children)


def parent_map(fine_coords: torch.Tensor, fine_resolution: int, coarse_coords: torch.Tensor) -> torch.Tensor:
    """Each fine voxel's parent in a given coarse structure (up-sampling onto a known finer one).

    Args:
        fine_coords: Tensor (N, 4) int32, sorted, at ``fine_resolution``.
        fine_resolution: int R.
        coarse_coords: Tensor (P, 4) int32, sorted, at ``ceil(R / 2)``.

    Returns:
        Tensor (N,) int32: the row of ``[b, i >> 1, j >> 1, k >> 1]`` in ``coarse_coords``.

    Raises:
        ValueError: a fine voxel has no parent in ``coarse_coords`` (the structures are not nested).
    """
    rc = (fine_resolution + 1) // 2
    structure_keys(fine_coords, fine_resolution)
    coarse_keys = structure_keys(coarse_coords, rc)
    n = fine_coords.shape[0]
    out = torch.empty(n, dtype=torch.int32, device=fine_coords.device)
    if n == 0:
        return out
    if coarse_coords.device != fine_coords.device:
        raise ValueError(f"coarse_coords are on {coarse_coords.device} but fine_coords on {fine_coords.device}")
    with on_device(fine_coords.device):
        wp.launch(K.kmap_parent_lookup_kernel, n,
                  [wa(fine_coords.contiguous()), wa(coarse_keys), coarse_keys.shape[0], wp.int64(rc), wa(out)])
    missing = int((out < 0).sum())
    if missing:
        raise ValueError(f"{missing} of {n} fine voxels have no parent in coarse_coords: the coarse structure "
                         f"must hold [b, i >> 1, j >> 1, k >> 1] of every fine voxel")
    return out


def conv_tiles(feats: torch.Tensor, table: torch.Tensor, weight: torch.Tensor, tile_n: int = 64,
               block_dim: int = 128, table_t: torch.Tensor | None = None) -> torch.Tensor:
    """Submanifold convolution forward in Warp tiles (``kernels/conv_tiles.py``), for benchmarks.

    Args:
        feats: Tensor (N, Ci) float32, float16 or bfloat16, contiguous.
        table: Tensor (N, K^3) int32 neighbour map.
        weight: Tensor (K^3, Ci, Co) of ``feats``' dtype, contiguous (taps first).
        tile_n: voxels per block; block_dim: threads per block.
        table_t: the table transposed ``(K^3, N)`` contiguous, when already made.

    Returns:
        Tensor (N, Co) float32 (no bias, no autograd: the models use the Triton kernel).
    """
    from .kernels.conv_tiles import conv_tiles_kernel
    dtypes = {torch.float32: wp.float32, torch.float16: wp.float16, torch.bfloat16: wp.bfloat16}
    if feats.dtype not in dtypes or weight.dtype != feats.dtype:
        raise TypeError(f"feats and weight must share float32/float16/bfloat16, got {feats.dtype}, {weight.dtype}")
    n, ci = feats.shape
    taps, _, co = weight.shape
    out = torch.empty((n, co), dtype=torch.float32, device=feats.device)
    if n == 0:
        return out
    if table_t is None:
        table_t = table.t().contiguous()
    kernel = conv_tiles_kernel(ci, co, taps, tile_n, dtypes[feats.dtype], block_dim)
    with on_device(feats.device):
        wp.launch_tiled(kernel, dim=[(n + tile_n - 1) // tile_n], block_dim=block_dim,
                        inputs=[wa(feats, dtypes[feats.dtype]), wa(table_t), wa(weight, dtypes[feats.dtype]), wa(out)])
    return out
