"""Naive numpy references for ``bdf_warp.sparse`` (dictionary lookups, one voxel at a time).

Tests compare the Warp kernel maps against these, the way pytorch3d tests its ops against
``_naive`` functions. Slow by design: small structures only.
"""
from __future__ import annotations

import numpy as np


def neighbor_map_naive(coords: np.ndarray, kernel_size: int = 3) -> np.ndarray:
    """(N, K^3) int32: row of voxel ``coords[t, 1:] + (dx, dy, dz)`` in the same sample, or -1."""
    coords = np.asarray(coords, dtype=np.int64)
    index = {tuple(c): t for t, c in enumerate(coords.tolist())}
    r = kernel_size // 2
    offsets = [(dx, dy, dz) for dx in range(-r, r + 1) for dy in range(-r, r + 1) for dz in range(-r, r + 1)]
    out = np.full((len(coords), len(offsets)), -1, dtype=np.int32)
    for t, (b, i, j, k) in enumerate(coords.tolist()):
        for o, (dx, dy, dz) in enumerate(offsets):
            out[t, o] = index.get((b, i + dx, j + dy, k + dz), -1)
    return out


def downsample_naive(coords: np.ndarray):
    """(parents (P, 4) int32 sorted, parent (N,) int32, children (P, 8) int32 by octant)."""
    coords = np.asarray(coords, dtype=np.int64)
    parents = sorted({(b, i >> 1, j >> 1, k >> 1) for b, i, j, k in coords.tolist()})
    row = {p: u for u, p in enumerate(parents)}
    parent = np.empty(len(coords), dtype=np.int32)
    children = np.full((len(parents), 8), -1, dtype=np.int32)
    for t, (b, i, j, k) in enumerate(coords.tolist()):
        u = row[(b, i >> 1, j >> 1, k >> 1)]
        parent[t] = u
        children[u, (i & 1) * 4 + (j & 1) * 2 + (k & 1)] = t
    return np.asarray(parents, dtype=np.int32).reshape(-1, 4), parent, children


def dense_from_sparse(coords: np.ndarray, feats: np.ndarray, batch: int, resolution: int) -> np.ndarray:
    """(B, C, R, R, R) dense grid holding ``feats`` at ``coords`` (zeros elsewhere)."""
    coords = np.asarray(coords, dtype=np.int64)
    out = np.zeros((batch, feats.shape[1], resolution, resolution, resolution), dtype=feats.dtype)
    out[coords[:, 0], :, coords[:, 1], coords[:, 2], coords[:, 3]] = feats
    return out
