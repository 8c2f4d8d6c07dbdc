"""Sparse convolutions: a fused implicit-GEMM kernel on CUDA, gather/scatter GEMMs as the reference.

Weights use TRELLIS.2's layout ``(Co, K, K, K, Ci)``.

``impl`` of :func:`sparse_conv3d` (and :class:`SparseConv3d`):
  * ``"fused"`` (the default on CUDA, ``"auto"``): one Triton kernel per convolution
    (``conv_triton``): tiles of output voxels, the K^3 offsets looped inside the kernel, the
    neighbours gathered through the table into the tensor-core operands, one write per output.
    Its backward is the same kernel over the mirrored taps (input gradient) and per-offset
    gathered GEMMs reduced over voxel chunks (weight gradient). No host synchronisation.
    It needs a *submanifold* table (symmetric: ``table[t, o] = s`` iff ``table[s, K^3-1-o] = t``),
    which is what ``SparseStructure.neighbors`` builds.
  * ``"scatter"`` (the default on the CPU): per offset, gather the voxels that have that
    neighbour, matmul, scatter-add into the outputs.
  * ``"gather"``: one gather of ``K^3 Ci`` values per voxel and one GEMM; the naive form.

The gather and scatter paths are the reference that the tests hold the fused kernel to; the
measurements are in ``benchmarks/bench_sparse_conv.py`` and
``benchmarks/results/models/sparse_conv_h100.json``.
"""
from __future__ import annotations

import functools
import math
import os

import torch
from torch import nn

from .tensor import SparseStructure, SparseTensor


def _autocast_input(x: torch.Tensor) -> torch.Tensor:
    """Cast to the autocast dtype before gathering: the gathered copy is the big tensor."""
    dev = x.device.type
    if torch.is_autocast_enabled(dev):
        dt = torch.get_autocast_dtype(dev)
        if x.dtype != dt and x.is_floating_point():
            return x.to(dt)
    return x


def _padded_rows(table: torch.Tensor, pad_row: int) -> torch.Tensor:
    """int32 index of the same shape: -1 replaced by ``pad_row`` (a zero row appended to the input)."""
    return torch.where(table >= 0, table, torch.full_like(table, pad_row))


def gather_rows(feats: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """(M, K, C) rows ``feats[table]``, zeros where ``table`` is -1 (table: (M, K) int32)."""
    x = _autocast_input(feats)
    padded = torch.cat([x, x.new_zeros(1, x.shape[1])], 0)
    index = _padded_rows(table, x.shape[0]).reshape(-1)
    return padded.index_select(0, index).view(table.shape[0], table.shape[1], x.shape[1])


def _check_weight(weight: torch.Tensor, taps: int, ci: int) -> None:
    if weight.dim() != 5 or weight.shape[1] * weight.shape[2] * weight.shape[3] != taps or weight.shape[4] != ci:
        raise ValueError(f"weight must be (Co, K, K, K, {ci}) with K^3 = {taps}, got {tuple(weight.shape)}")


IMPLS = ("auto", "fused", "scatter", "gather")


def _compute_dtype(x: torch.Tensor) -> torch.dtype:
    dev = x.device.type
    if torch.is_autocast_enabled(dev):
        return torch.get_autocast_dtype(dev)
    return x.dtype


def fused_available(device: torch.device | str) -> bool:
    """Whether the fused kernel can run on ``device``: CUDA with Triton importable, or any device
    under Triton's interpreter (``TRITON_INTERPRET=1``, used by the CPU tests)."""
    return _fused_available(torch.device(device).type, os.environ.get("TRITON_INTERPRET") == "1")


@functools.lru_cache(maxsize=None)
def _fused_available(device_type: str, interpret: bool) -> bool:
    # called on every convolution: the import attempt is made once per (device type, interpreter)
    if device_type != "cuda" and not interpret:
        return False
    try:
        from . import conv_triton  # noqa: F401
    except ImportError:
        return False
    return True


class _FusedSubmConv(torch.autograd.Function):
    """The fused kernel under autograd (see the module docstring for the three launches)."""

    @staticmethod
    def forward(ctx, feats, table, weight, bias, dtype):
        from . import conv_triton as kt
        co, taps, ci = weight.shape[0], table.shape[1], weight.shape[4]
        x = feats.to(dtype).contiguous()
        w = weight.reshape(co, taps, ci).permute(1, 2, 0).to(dtype).contiguous()   # (taps, ci, co)
        ieee = dtype == torch.float32
        out = kt.conv_forward(x, table, w, bias, dtype, ieee)
        ctx.save_for_backward(x, table, w)
        ctx.shapes = (feats.dtype, weight.shape, weight.dtype, ieee)
        return out

    @staticmethod
    def backward(ctx, gy):
        from . import conv_triton as kt
        x, table, w = ctx.saved_tensors
        feats_dtype, wshape, wdtype, ieee = ctx.shapes
        gy = gy.to(x.dtype).contiguous()
        gx = gw = gb = None
        if ctx.needs_input_grad[0]:
            # the mirrored taps of a symmetric table, with each tap's weight transposed: (taps, co, ci)
            w_mirror = w.flip(0).transpose(1, 2).contiguous()
            gx = kt.conv_forward(gy, table, w_mirror, None, x.dtype, ieee).to(feats_dtype)
        if ctx.needs_input_grad[2]:
            g = kt.conv_weight_grad(x, gy, table, ieee)                          # (taps, ci, co) fp32
            gw = g.permute(2, 0, 1).reshape(wshape).to(wdtype)
        if ctx.needs_input_grad[3]:
            gb = gy.float().sum(0)
        return gx, None, gw, gb, None


def sparse_conv3d(feats: torch.Tensor, table: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None,
                  impl: str = "auto") -> torch.Tensor:
    """Submanifold sparse convolution over a neighbour table.

    Args:
        feats: Tensor (N, Ci) float.
        table: Tensor (N, K^3) int32 from ``bdf_warp.sparse.neighbor_map`` (-1: no neighbour).
        weight: Tensor (Co, K, K, K, Ci).
        bias: optional Tensor (Co,).
        impl: "auto" (``"fused"`` on CUDA with Triton, else ``"scatter"``), "fused",
            "scatter" or "gather" (see the module docstring).

    Returns:
        Tensor (N, Co): ``out[t] = sum_o weight[:, o] @ feats[table[t, o]] + bias``, in the
        autocast dtype under autocast, else in ``feats``' dtype.
    """
    if impl not in IMPLS:
        raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
    if not isinstance(feats, torch.Tensor) or feats.dim() != 2:
        raise ValueError(f"feats must be a (N, Ci) tensor, got {getattr(feats, 'shape', type(feats))}")
    if not isinstance(table, torch.Tensor) or table.dim() != 2 or table.shape[0] != feats.shape[0]:
        raise ValueError(f"table must be (N, K^3) with N = {feats.shape[0]} rows, got {tuple(getattr(table, 'shape', ()))}")
    n, ci = feats.shape
    taps = table.shape[1]
    _check_weight(weight, taps, ci)
    co = weight.shape[0]
    if impl == "auto":
        impl = "fused" if feats.is_cuda and _compute_dtype(feats) != torch.float64 \
            and fused_available(feats.device) else "scatter"
    if impl == "fused":
        if not fused_available(feats.device):
            raise ValueError(f"impl='fused' needs CUDA and Triton (or TRITON_INTERPRET=1 on the CPU); "
                             f"feats are on {feats.device}")
        if table.dtype != torch.int32:
            raise TypeError(f"table must be int32, got {table.dtype}")
        dtype = _compute_dtype(feats)
        if dtype not in (torch.float32, torch.float16, torch.bfloat16):
            raise TypeError(f"the fused kernel computes in float32, float16 or bfloat16, not {dtype}")
        return _FusedSubmConv.apply(feats, table.contiguous(), weight, bias, dtype)
    w = weight.reshape(co, taps, ci)
    if impl == "gather":
        g = gather_rows(feats, table)
        out = g.reshape(n, taps * ci) @ w.reshape(co, taps * ci).t().to(g.dtype)
    else:
        x = _autocast_input(feats)
        out = None
        for o in range(taps):
            rows = table[:, o]
            valid = torch.nonzero(rows >= 0).squeeze(1)
            contrib = x.index_select(0, rows.index_select(0, valid).long()) @ w[:, o].t().to(x.dtype)
            if out is None:
                out = torch.zeros((n, co), dtype=contrib.dtype, device=feats.device)
            out = out.index_add(0, valid, contrib)
        if out is None:                                   # a table with no columns
            out = torch.zeros((n, co), dtype=x.dtype, device=feats.device)
    if bias is not None:
        out = out + bias.to(out.dtype)
    return out


class _GatherChildren(torch.autograd.Function):
    """``(P, 8, C)`` children rows of each parent; the backward is a gather, not an index-add:
    every child sits at exactly one ``(parent, octant)`` slot, so its gradient is read from there
    (no atomics, deterministic)."""

    @staticmethod
    def forward(ctx, x, children, slot):
        ctx.save_for_backward(slot)
        return gather_rows(x, children)

    @staticmethod
    def backward(ctx, g):
        (slot,) = ctx.saved_tensors
        return g.reshape(-1, g.shape[-1]).index_select(0, slot), None, None


class _GatherParents(torch.autograd.Function):
    """``(N, C)`` each fine voxel's parent row; the backward sums each parent's children through
    the children table (a gather and a sum: no atomics, deterministic)."""

    @staticmethod
    def forward(ctx, h, parent, children):
        ctx.save_for_backward(children)
        return h.index_select(0, parent)

    @staticmethod
    def backward(ctx, g):
        (children,) = ctx.saved_tensors
        acc = torch.float32 if g.dtype in (torch.float16, torch.bfloat16) else g.dtype
        return gather_rows(g, children).sum(1, dtype=acc).to(g.dtype), None, None


def _child_slot(structure: SparseStructure, m) -> torch.Tensor:
    """Tensor (N,) int64: each voxel's row ``parent * 8 + octant`` in its parent's children."""
    return m.parent.long() * 8 + structure.octant()


def _init_weight(weight: torch.Tensor, fan_in: int) -> None:
    # nn.Conv3d's default (kaiming uniform with a = sqrt(5))
    bound = 1.0 / math.sqrt(fan_in)
    nn.init.uniform_(weight, -bound, bound)


class SparseConv3d(nn.Module):
    """K^3 submanifold convolution (outputs on the input's voxels).

    Args:
        in_channels, out_channels: int.
        kernel_size: odd int (3).
        bias: add a learned bias.
        impl: "auto" (fused on CUDA, scatter on the CPU), "fused", "scatter" or "gather"
            (see :func:`sparse_conv3d`).

    Shapes: SparseTensor (N, Ci) -> SparseTensor (N, Co) on the same structure.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, bias: bool = True,
                 impl: str = "auto"):
        super().__init__()
        if impl not in IMPLS:
            raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
        self.kernel_size = kernel_size
        self.impl = impl
        self.weight = nn.Parameter(torch.empty(out_channels, kernel_size, kernel_size, kernel_size, in_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        _init_weight(self.weight, in_channels * kernel_size ** 3)
        if self.bias is not None:
            _init_weight(self.bias, in_channels * kernel_size ** 3)

    def forward(self, x: SparseTensor) -> SparseTensor:
        table = x.structure.neighbors(self.kernel_size)
        return x.replace(sparse_conv3d(x.feats, table, self.weight, self.bias, self.impl))


class SparseDownsample(nn.Module):
    """Learned stride-2 convolution with a 2^3 kernel onto the parents ``[b, i>>1, j>>1, k>>1]``.

    Weight ``(Co, 2, 2, 2, Ci)``: entry ``[:, di, dj, dk]`` reads the child at octant
    ``(di, dj, dk)``, as a dense ``conv3d(kernel_size=2, stride=2)``.

    Shapes: SparseTensor (N, Ci) -> SparseTensor (P, Co) on ``x.structure.down()[1]``.
    """

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(out_channels, 2, 2, 2, in_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        _init_weight(self.weight, 8 * in_channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        m, parent = x.structure.down()
        g = _GatherChildren.apply(_autocast_input(x.feats), m.children, _child_slot(x.structure, m))   # (P, 8, Ci)
        co = self.weight.shape[0]
        out = g.reshape(g.shape[0], -1) @ self.weight.reshape(co, -1).t().to(g.dtype)
        if self.bias is not None:
            out = out + self.bias.to(out.dtype)
        return SparseTensor(out, parent)


class SparseUpsample(nn.Module):
    """Learned transposed stride-2 convolution onto a *given* finer structure.

    Each fine voxel reads its parent's features through the weight of its octant:
    ``out[t] = weight[:, octant(t)] @ x[parent(t)]`` (a dense ``conv_transpose3d(kernel_size=2,
    stride=2)`` sampled at the fine voxels). Weight ``(Co, 2, 2, 2, Ci)``.

    Shapes: SparseTensor (P, Ci) on ``fine.down()[1]``, fine structure (N voxels) -> (N, Co).
    """

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(out_channels, 2, 2, 2, in_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        _init_weight(self.weight, in_channels)

    def forward(self, x: SparseTensor, fine: SparseStructure) -> SparseTensor:
        m, coarse = fine.down()
        if coarse is not x.structure and len(coarse) != len(x.structure):
            raise ValueError(f"x lives on {x.structure} but the fine structure's parents are {coarse}")
        co, ci = self.weight.shape[0], self.weight.shape[4]
        h = _GatherParents.apply(_autocast_input(x.feats), m.parent.long(), m.children)   # (N, Ci)
        # all 8 octant outputs in one GEMM, then keep the fine voxel's own (no host sync)
        w = self.weight.reshape(co * 8, ci).to(h.dtype)                  # rows (co, octant)
        y = (h @ w.t()).view(-1, co, 8)
        out = torch.gather(y, 2, fine.octant().view(-1, 1, 1).expand(-1, co, 1)).squeeze(2)
        if self.bias is not None:
            out = out + self.bias.to(out.dtype)
        return SparseTensor(out, fine)


def mean_pool(feats: torch.Tensor, structure: SparseStructure) -> tuple[torch.Tensor, torch.Tensor]:
    """Sum-pool children into parents: ``(sums (P, C), counts (P, 1))`` on ``structure.down()[1]``."""
    m, _ = structure.down()
    g = gather_rows(feats, m.children)
    counts = (m.children >= 0).sum(1, keepdim=True).to(g.dtype)
    return g.sum(1), counts
