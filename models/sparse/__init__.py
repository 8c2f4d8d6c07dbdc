"""Sparse voxel tensors and their convolutions, in torch (autograd) on Warp-built kernel maps.

    from bdf_warp.models.sparse import SparseTensor, SparseConv3d
    x = SparseTensor.from_batch(batch)          # a collate()d SparseBatch, no copy
    y = SparseConv3d(9, 32)(x)                  # 3x3x3 submanifold convolution
    z = SparseDownsample(32, 64)(y)             # stride 2: the parents [b, i>>1, j>>1, k>>1]
    w = SparseUpsample(64, 32)(z, y.structure)  # back onto the known finer structure

The maps come from :mod:`bdf_warp.sparse` (Warp kernels) and are cached on the
:class:`SparseStructure`, which every tensor of the same voxels shares.
"""
from .conv import SparseConv3d, SparseDownsample, SparseUpsample, sparse_conv3d
from .tensor import SparseStructure, SparseTensor

__all__ = ["SparseConv3d", "SparseDownsample", "SparseStructure", "SparseTensor", "SparseUpsample", "sparse_conv3d"]
