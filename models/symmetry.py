"""The 48 symmetries of the voxel cube acting on a BDF grid, for test-time symmetrisation.

A symmetry is an axis permutation followed by axis flips: new axis ``a`` is old axis ``perm[a]``,
mirrored (``c -> R - 1 - c``) where ``flips[a]``. On a grid it moves

* voxels: ``(i, j, k) -> (c[perm[0]], c[perm[1]], c[perm[2]])``, flipped axes mirrored, and the
  dual vertex offset with it (``d -> 1 - d`` on flipped axes);
* owned edges: an edge is named by its axis and its max corner ``K`` (the owner voxel's
  ``c + 1``). A flip mirrors the corner, ``K -> R - K``, except along the edge's own axis, where
  the mirrored edge's max corner is ``R - K + 1``. The new owner is the new corner minus one;

so permutations keep every edge with its voxel, and a flip hands the edges across the flipped
axis to the neighbour voxel. An intersected edge's new owner is always in the grid (the grid holds
the four voxels around every intersected edge); an edge whose new owner is not is empty and stays
empty. Exact: the BDF, the dual vertices and the intersection flags are geometric, so the
transformed grid is the grid of the transformed mesh (up to the encoder's float rounding).

    sym = Symmetry((1, 0, 2), (True, False, False))
    t = apply_symmetry(grid, sym)                  # TransformedGrid: .grid and the index maps back
    logits_back = t.edges_back(logits_of_t_grid)   # (N, 3) in the input grid's voxels and axes
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Symmetry:
    """An element of the cube's symmetry group: new axis ``a`` is old axis ``perm[a]``, mirrored
    where ``flips[a]``."""
    perm: tuple[int, int, int] = (0, 1, 2)
    flips: tuple[bool, bool, bool] = (False, False, False)

    def __post_init__(self):
        if sorted(self.perm) != [0, 1, 2]:
            raise ValueError(f"perm must be a permutation of (0, 1, 2), got {self.perm!r}")
        if len(self.flips) != 3:
            raise ValueError(f"flips must be 3 bools, got {self.flips!r}")

    @property
    def is_identity(self) -> bool:
        return self.perm == (0, 1, 2) and not any(self.flips)


def symmetry_set(name: str | int) -> list[Symmetry]:
    """A named set of symmetries, the identity first.

    Args:
        name: ``"none"`` or 1 (the identity), ``"perm"`` or 6 (the axis permutations), ``"flip"``
            or 8 (the axis flips), ``"all"`` or 48 (the full group).
    """
    perms = list(itertools.permutations(range(3)))
    flips = list(itertools.product((False, True), repeat=3))
    sets = {"none": [Symmetry()], "perm": [Symmetry(p) for p in perms],
            "flip": [Symmetry((0, 1, 2), f) for f in flips],
            "all": [Symmetry(p, f) for p in perms for f in flips]}
    by_count = {1: "none", 6: "perm", 8: "flip", 48: "all"}
    key = by_count.get(name, name) if isinstance(name, int) and not isinstance(name, bool) else name
    if key not in sets:
        raise ValueError(f"unknown symmetry set {name!r}: use one of {sorted(sets)} or 1, 6, 8, 48")
    return sets[key]


@dataclass
class TransformedGrid:
    """A grid moved by a symmetry, with what maps its per-edge values back.

    Attributes:
        grid: BDFGrid, the transformed grid (sorted coords; its ``split`` is not transformed: the
            quad diagonal weights are not a per-edge quantity the VAE reads).
        edge_index: (N, 3) int64. For the input grid's voxel ``n`` and axis ``b``: the row of the
            transformed grid that owns the edge, or -1 where that voxel is not in it.
        edge_axis: (3,) int64. The transformed axis of input axis ``b``.
    """
    grid: object
    edge_index: torch.Tensor
    edge_axis: torch.Tensor

    def edges_back(self, values: torch.Tensor, fill: float = 0.0) -> torch.Tensor:
        """(M, 3) per-edge values of the transformed grid -> (N, 3) on the input grid's edges;
        ``fill`` where the edge has no owner there (never an intersected edge)."""
        found = self.edge_index >= 0
        gathered = values[self.edge_index.clamp_min(0), self.edge_axis.expand_as(self.edge_index)]
        return torch.where(found, gathered, torch.full_like(gathered, fill))


def _keys(c: torch.Tensor, r: int) -> torch.Tensor:
    return (c[:, 0] * r + c[:, 1]) * r + c[:, 2]


def apply_symmetry(grid, sym: Symmetry) -> TransformedGrid:
    """Move a BDFGrid by a cube symmetry (see the module docstring).

    Args:
        grid: BDFGrid with N voxels.
        sym: Symmetry.

    Returns:
        TransformedGrid whose ``grid`` has the same N voxels, moved and sorted.
    """
    from bdf_warp.grid import BDFGrid
    r = grid.resolution
    dev = grid.coords.device
    perm = torch.tensor(sym.perm, device=dev)
    flip = torch.tensor(sym.flips, device=dev)
    c = grid.coords.long()
    moved = torch.where(flip, r - 1 - c[:, perm], c[:, perm])
    keys = _keys(moved, r)
    keys_sorted, order = torch.sort(keys)                 # keys are unique: one voxel per cell
    dual = grid.dual[:, perm]
    dual = torch.where(flip, 1.0 - dual, dual)[order].contiguous()
    # edge axis b of every voxel: its max corner, moved; the owner is the moved corner minus one
    corner = (c + 1)[:, perm]
    new_axis = [sym.perm.index(b) for b in range(3)]      # the new axis of old axis b (host ints)
    n = len(c)
    index = torch.empty((n, 3), dtype=torch.long, device=dev)
    for b in range(3):
        own_axis = (torch.arange(3, device=dev) == new_axis[b]).long()
        owner = torch.where(flip, r - corner + own_axis, corner) - 1
        k = _keys(owner, r)
        pos = torch.searchsorted(keys_sorted, k).clamp_max(max(n - 1, 0))
        inside = (owner >= 0).all(1) & (owner < r).all(1)
        hit = inside & (keys_sorted[pos] == k) if n else inside
        index[:, b] = torch.where(hit, pos, torch.full_like(pos, -1))
    if bool((grid.intersected & (index < 0)).any()):     # the one host read
        raise ValueError("an intersected edge's owner is missing from the grid: the grid does not hold the "
                         "four voxels around every intersected edge")
    dest = torch.where(index >= 0, index, torch.full_like(index, n))   # ownerless (empty) edges: a spare row
    inter = torch.zeros((n + 1, 3), dtype=grid.intersected.dtype, device=dev)
    bdf = torch.zeros((n + 1, 3), dtype=grid.bdf.dtype, device=dev)
    for b in range(3):
        inter[dest[:, b], new_axis[b]] = grid.intersected[:, b]
        bdf[dest[:, b], new_axis[b]] = grid.bdf[:, b]
    inter, bdf = inter[:n].contiguous(), bdf[:n].contiguous()
    moved_grid = BDFGrid(moved[order].to(grid.coords.dtype).contiguous(), dual, inter, bdf, grid.split[order],
                         r, grid.aabb.clone(), dict(grid.report))
    return TransformedGrid(moved_grid, index, torch.tensor(new_axis, device=dev))
