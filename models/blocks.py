"""Building blocks shared by the sparse models: TRELLIS.2-style residual blocks and shape pyramids."""
from __future__ import annotations

import torch
from torch import nn

from .sparse import SparseConv3d, SparseStructure, SparseTensor
from .sparse.conv import mean_pool


class SparseResBlock(nn.Module):
    """TRELLIS.2's sparse ConvNeXt block: 3^3 conv -> LayerNorm -> MLP (SiLU) -> + input.

    The MLP's last layer starts at zero, so a fresh block is the identity.

    Shapes: SparseTensor (N, C) -> SparseTensor (N, C), same structure.
    """

    def __init__(self, channels: int, mlp_ratio: int = 4):
        super().__init__()
        self.conv = SparseConv3d(channels, channels, 3)
        self.norm = nn.LayerNorm(channels, eps=1e-6)
        self.mlp = nn.Sequential(nn.Linear(channels, channels * mlp_ratio), nn.SiLU(),
                                 nn.Linear(channels * mlp_ratio, channels))
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, x: SparseTensor) -> SparseTensor:
        h = self.conv(x).feats
        h = self.mlp(self.norm(h))
        return x.replace(x.feats + h.to(x.feats.dtype))


def shape_pyramid(shape: torch.Tensor, levels: list[SparseStructure]) -> list[torch.Tensor]:
    """Shape features on every level of a pyramid, finest first.

    Args:
        shape: Tensor (N, S) float: the fine voxels' shape features (dual - 0.5, intersected - 0.5).
        levels: ``structure.levels(L)``: the fine structure and its L coarsenings.

    Returns:
        list of L + 1 tensors (N_l, S + 1) float32: per coarse voxel the mean of its fine
        voxels' features and its occupancy (fine voxels / 8^l), which says how much surface it holds.
    """
    sums = shape.float()
    counts = torch.ones((shape.shape[0], 1), dtype=torch.float32, device=shape.device)
    out = [torch.cat([sums, counts], 1)]
    for level, s in enumerate(levels[:-1], start=1):
        both = torch.cat([sums, counts], 1)
        pooled, _ = mean_pool(both, s)
        sums, counts = pooled[:, :-1].float(), pooled[:, -1:].float()
        out.append(torch.cat([sums / counts, counts / 8.0 ** level], 1))
    return out
