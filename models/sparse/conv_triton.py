"""Fused implicit-GEMM submanifold convolution in Triton: the CUDA path of ``sparse_conv3d``.

One kernel per convolution: a program owns ``BLOCK_N`` output voxels and a ``BLOCK_CO`` slice of
the output channels, loops over the K^3 offsets inside the kernel, gathers each offset's
neighbour rows through the table straight into the MMA operands (missing neighbours are masked
loads, so they cost no memory traffic) and accumulates in fp32 on the tensor cores; the output is
written once. There is no host synchronisation, no per-offset launch and no gathered copy.

Backward:
  * input gradient: the same kernel over the mirrored taps. A submanifold table is symmetric
    (``table[t, o] = s`` exactly when ``table[s, K^3-1-o] = t``), so
    ``dX[s] = sum_o W[K^3-1-o]^T dY[table[s, o]]``: a forward pass with the weight flipped
    along the taps and transposed.
  * weight gradient: per-offset gathered GEMMs ``X[table[:, o]]^T dY`` over chunks of voxels,
    written as per-chunk partial sums (fp32) and reduced with one ``sum``: deterministic, no
    atomics.

Kernels take ``w`` as ``(TAPS, CI, CO)`` contiguous; ``models.sparse.conv`` converts the
``(Co, K, K, K, Ci)`` parameter layout. Importing this module imports Triton; it is imported
only on the CUDA path (or with ``TRITON_INTERPRET=1``, which runs the same kernels on CPU
tensors through Triton's interpreter, for tests on machines without a GPU).
"""
from __future__ import annotations

import functools
import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch
import triton
import triton.language as tl


# -- kernels -------------------------------------------------------------------------------------
@triton.jit
def _tap_product(acc, x_ptr, w_ptr, idx, o, co, cmask,
                 CI: tl.constexpr, CO: tl.constexpr, BLOCK_CI: tl.constexpr, IEEE: tl.constexpr):
    """acc += X[idx] (BLOCK_N, CI) @ W[o] (CI, BLOCK_CO), the rows with idx < 0 read as zero."""
    valid = idx >= 0
    idx64 = idx.to(tl.int64)
    for k0 in tl.static_range(0, CI, BLOCK_CI):
        ci = k0 + tl.arange(0, BLOCK_CI)
        kmask = ci < CI
        a = tl.load(x_ptr + idx64[:, None] * CI + ci[None, :], mask=valid[:, None] & kmask[None, :], other=0.0)
        b = tl.load(w_ptr + (o * CI + ci[:, None]) * CO + co[None, :], mask=kmask[:, None] & cmask[None, :],
                    other=0.0)
        if IEEE:
            acc = tl.dot(a, b, acc, input_precision="ieee")
        else:
            acc = tl.dot(a, b, acc)
    return acc


@triton.jit
def subm_conv_fwd_kernel(x_ptr, table_ptr, w_ptr, bias_ptr, out_ptr, N,
                         CI: tl.constexpr, CO: tl.constexpr, TAPS: tl.constexpr,
                         BLOCK_N: tl.constexpr, BLOCK_CO: tl.constexpr, BLOCK_CI: tl.constexpr,
                         HAS_BIAS: tl.constexpr, SKIP_EMPTY: tl.constexpr, IEEE: tl.constexpr):
    """out[t] = sum_o W[o]^T x[table[t, o]] (+ bias): one output tile, every tap, one write."""
    pid_n = tl.program_id(0)
    pid_c = tl.program_id(1)
    rows = (pid_n * BLOCK_N + tl.arange(0, BLOCK_N)).to(tl.int64)
    rmask = rows < N
    co = pid_c * BLOCK_CO + tl.arange(0, BLOCK_CO)
    cmask = co < CO
    acc = tl.zeros((BLOCK_N, BLOCK_CO), dtype=tl.float32)
    for o in range(TAPS):
        idx = tl.load(table_ptr + rows * TAPS + o, mask=rmask, other=-1)
        if SKIP_EMPTY:
            # a tile of a surface grid has no neighbour at a third to a half of the offsets
            if tl.max(idx, axis=0) >= 0:
                acc = _tap_product(acc, x_ptr, w_ptr, idx, o, co, cmask, CI, CO, BLOCK_CI, IEEE)
        else:
            acc = _tap_product(acc, x_ptr, w_ptr, idx, o, co, cmask, CI, CO, BLOCK_CI, IEEE)
    if HAS_BIAS:
        acc += tl.load(bias_ptr + co, mask=cmask, other=0.0).to(tl.float32)[None, :]
    tl.store(out_ptr + rows[:, None] * CO + co[None, :], acc.to(out_ptr.dtype.element_ty),
             mask=rmask[:, None] & cmask[None, :])


@triton.jit
def _wgrad_rows(acc, x_ptr, gy_ptr, idx, valid, rows, ci, co, kmask, cmask,
                CI: tl.constexpr, CO: tl.constexpr, IEEE: tl.constexpr):
    """acc += X[idx]^T (CI, BLOCK_N) @ gy[rows] (BLOCK_N, CO), rows without a neighbour skipped."""
    a = tl.load(x_ptr + idx.to(tl.int64)[:, None] * CI + ci[None, :], mask=valid[:, None] & kmask[None, :],
                other=0.0)
    g = tl.load(gy_ptr + rows[:, None] * CO + co[None, :], mask=valid[:, None] & cmask[None, :], other=0.0)
    if IEEE:
        acc = tl.dot(tl.trans(a), g, acc, input_precision="ieee")
    else:
        acc = tl.dot(tl.trans(a), g, acc)
    return acc


@triton.jit
def subm_conv_wgrad_kernel(x_ptr, gy_ptr, table_ptr, part_ptr, N, ITERS,
                           CI: tl.constexpr, CO: tl.constexpr, TAPS: tl.constexpr,
                           BLOCK_N: tl.constexpr, BLOCK_CI: tl.constexpr, BLOCK_CO: tl.constexpr,
                           SKIP_EMPTY: tl.constexpr, IEEE: tl.constexpr):
    """part[chunk, o] = sum over the chunk's voxels t of x[table[t, o]]^T gy[t]  (CI, CO) fp32."""
    pid = tl.program_id(0)
    chunk = pid // TAPS          # the taps of one chunk are neighbours in launch order: they share gy in L2
    o = pid % TAPS
    ci = tl.program_id(1) * BLOCK_CI + tl.arange(0, BLOCK_CI)
    co = tl.program_id(2) * BLOCK_CO + tl.arange(0, BLOCK_CO)
    kmask = ci < CI
    cmask = co < CO
    acc = tl.zeros((BLOCK_CI, BLOCK_CO), dtype=tl.float32)
    start = chunk.to(tl.int64) * ITERS * BLOCK_N
    for it in range(ITERS):
        rows = start + it * BLOCK_N + tl.arange(0, BLOCK_N)
        rmask = rows < N
        idx = tl.load(table_ptr + rows * TAPS + o, mask=rmask, other=-1)
        valid = idx >= 0
        if SKIP_EMPTY:
            if tl.max(idx, axis=0) >= 0:
                acc = _wgrad_rows(acc, x_ptr, gy_ptr, idx, valid, rows, ci, co, kmask, cmask, CI, CO, IEEE)
        else:
            acc = _wgrad_rows(acc, x_ptr, gy_ptr, idx, valid, rows, ci, co, kmask, cmask, CI, CO, IEEE)
    base = (chunk.to(tl.int64) * TAPS + o) * CI * CO
    tl.store(part_ptr + base + ci[:, None] * CO + co[None, :], acc, mask=kmask[:, None] & cmask[None, :])


@triton.jit
def _tap_product_split(acc, acc2, x_ptr, w_ptr, idx, o, co, co2, cmask2,
                       CI: tl.constexpr, CO: tl.constexpr, BLOCK_CI: tl.constexpr, IEEE: tl.constexpr):
    """As ``_tap_product`` into two output tiles (``co`` whole, ``co2`` masked) from one gathered A."""
    valid = idx >= 0
    idx64 = idx.to(tl.int64)
    for k0 in tl.static_range(0, CI, BLOCK_CI):
        ci = k0 + tl.arange(0, BLOCK_CI)
        kmask = ci < CI
        a = tl.load(x_ptr + idx64[:, None] * CI + ci[None, :], mask=valid[:, None] & kmask[None, :], other=0.0)
        wrow = w_ptr + (o * CI + ci[:, None]) * CO
        b = tl.load(wrow + co[None, :], mask=kmask[:, None], other=0.0)
        b2 = tl.load(wrow + co2[None, :], mask=kmask[:, None] & cmask2[None, :], other=0.0)
        if IEEE:
            acc = tl.dot(a, b, acc, input_precision="ieee")
            acc2 = tl.dot(a, b2, acc2, input_precision="ieee")
        else:
            acc = tl.dot(a, b, acc)
            acc2 = tl.dot(a, b2, acc2)
    return acc, acc2


@triton.jit
def subm_conv_fwd_split_kernel(x_ptr, table_ptr, w_ptr, bias_ptr, out_ptr, N,
                               CI: tl.constexpr, CO: tl.constexpr, TAPS: tl.constexpr,
                               BLOCK_N: tl.constexpr, BLOCK_CO: tl.constexpr, BLOCK_CO2: tl.constexpr,
                               BLOCK_CI: tl.constexpr, HAS_BIAS: tl.constexpr, SKIP_EMPTY: tl.constexpr,
                               IEEE: tl.constexpr):
    """``subm_conv_fwd_kernel`` for an output width that is not a power of two (96 = 64 + 32): the
    program's output row is two tiles, ``BLOCK_CO`` and ``BLOCK_CO2`` wide, fed by the same gathered
    rows, so no product is padded to the next power of two (128)."""
    pid_n = tl.program_id(0)
    rows = (pid_n * BLOCK_N + tl.arange(0, BLOCK_N)).to(tl.int64)
    rmask = rows < N
    co = tl.arange(0, BLOCK_CO)
    co2 = BLOCK_CO + tl.arange(0, BLOCK_CO2)
    cmask2 = co2 < CO
    acc = tl.zeros((BLOCK_N, BLOCK_CO), dtype=tl.float32)
    acc2 = tl.zeros((BLOCK_N, BLOCK_CO2), dtype=tl.float32)
    for o in range(TAPS):
        idx = tl.load(table_ptr + rows * TAPS + o, mask=rmask, other=-1)
        if SKIP_EMPTY:
            if tl.max(idx, axis=0) >= 0:
                acc, acc2 = _tap_product_split(acc, acc2, x_ptr, w_ptr, idx, o, co, co2, cmask2,
                                               CI, CO, BLOCK_CI, IEEE)
        else:
            acc, acc2 = _tap_product_split(acc, acc2, x_ptr, w_ptr, idx, o, co, co2, cmask2, CI, CO, BLOCK_CI, IEEE)
    if HAS_BIAS:
        acc += tl.load(bias_ptr + co).to(tl.float32)[None, :]
        acc2 += tl.load(bias_ptr + co2, mask=cmask2, other=0.0).to(tl.float32)[None, :]
    dst = out_ptr + rows[:, None] * CO
    tl.store(dst + co[None, :], acc.to(out_ptr.dtype.element_ty), mask=rmask[:, None])
    tl.store(dst + co2[None, :], acc2.to(out_ptr.dtype.element_ty), mask=rmask[:, None] & cmask2[None, :])


@triton.jit
def _wgrad_rows_split(a11, a12, a21, a22, x_ptr, gy_ptr, idx, valid, rows, ci, ci2, co, co2, kmask2, cmask2,
                      CI: tl.constexpr, CO: tl.constexpr, IEEE: tl.constexpr):
    """The four tiles of ``X[idx]^T gy[rows]`` for split widths, each row block gathered once."""
    src = x_ptr + idx.to(tl.int64)[:, None] * CI
    x1 = tl.trans(tl.load(src + ci[None, :], mask=valid[:, None], other=0.0))
    x2 = tl.trans(tl.load(src + ci2[None, :], mask=valid[:, None] & kmask2[None, :], other=0.0))
    g_src = gy_ptr + rows[:, None] * CO
    g1 = tl.load(g_src + co[None, :], mask=valid[:, None], other=0.0)
    g2 = tl.load(g_src + co2[None, :], mask=valid[:, None] & cmask2[None, :], other=0.0)
    if IEEE:
        a11 = tl.dot(x1, g1, a11, input_precision="ieee")
        a12 = tl.dot(x1, g2, a12, input_precision="ieee")
        a21 = tl.dot(x2, g1, a21, input_precision="ieee")
        a22 = tl.dot(x2, g2, a22, input_precision="ieee")
    else:
        a11 = tl.dot(x1, g1, a11)
        a12 = tl.dot(x1, g2, a12)
        a21 = tl.dot(x2, g1, a21)
        a22 = tl.dot(x2, g2, a22)
    return a11, a12, a21, a22


@triton.jit
def subm_conv_wgrad_split_kernel(x_ptr, gy_ptr, table_ptr, part_ptr, N, ITERS,
                                 CI: tl.constexpr, CO: tl.constexpr, TAPS: tl.constexpr, BLOCK_N: tl.constexpr,
                                 BLOCK_CI: tl.constexpr, BLOCK_CI2: tl.constexpr,
                                 BLOCK_CO: tl.constexpr, BLOCK_CO2: tl.constexpr,
                                 SKIP_EMPTY: tl.constexpr, IEEE: tl.constexpr):
    """``subm_conv_wgrad_kernel`` for widths that are not powers of two: one program holds the whole
    (CI, CO) gradient of its (chunk, tap) as four tiles (CI = BLOCK_CI + BLOCK_CI2 and CO = BLOCK_CO +
    BLOCK_CO2, the second of each masked), each row block gathered once."""
    pid = tl.program_id(0)
    chunk = pid // TAPS
    o = pid % TAPS
    ci = tl.arange(0, BLOCK_CI)
    ci2 = BLOCK_CI + tl.arange(0, BLOCK_CI2)
    co = tl.arange(0, BLOCK_CO)
    co2 = BLOCK_CO + tl.arange(0, BLOCK_CO2)
    kmask2 = ci2 < CI
    cmask2 = co2 < CO
    a11 = tl.zeros((BLOCK_CI, BLOCK_CO), dtype=tl.float32)
    a12 = tl.zeros((BLOCK_CI, BLOCK_CO2), dtype=tl.float32)
    a21 = tl.zeros((BLOCK_CI2, BLOCK_CO), dtype=tl.float32)
    a22 = tl.zeros((BLOCK_CI2, BLOCK_CO2), dtype=tl.float32)
    start = chunk.to(tl.int64) * ITERS * BLOCK_N
    for it in range(ITERS):
        rows = start + it * BLOCK_N + tl.arange(0, BLOCK_N)
        rmask = rows < N
        idx = tl.load(table_ptr + rows * TAPS + o, mask=rmask, other=-1)
        valid = idx >= 0
        if SKIP_EMPTY:
            if tl.max(idx, axis=0) >= 0:
                a11, a12, a21, a22 = _wgrad_rows_split(a11, a12, a21, a22, x_ptr, gy_ptr, idx, valid, rows,
                                                       ci, ci2, co, co2, kmask2, cmask2, CI, CO, IEEE)
        else:
            a11, a12, a21, a22 = _wgrad_rows_split(a11, a12, a21, a22, x_ptr, gy_ptr, idx, valid, rows,
                                                   ci, ci2, co, co2, kmask2, cmask2, CI, CO, IEEE)
    base = part_ptr + (chunk.to(tl.int64) * TAPS + o) * CI * CO
    tl.store(base + ci[:, None] * CO + co[None, :], a11)
    tl.store(base + ci[:, None] * CO + co2[None, :], a12, mask=cmask2[None, :])
    tl.store(base + ci2[:, None] * CO + co[None, :], a21, mask=kmask2[:, None])
    tl.store(base + ci2[:, None] * CO + co2[None, :], a22, mask=kmask2[:, None] & cmask2[None, :])


# -- launch configuration ------------------------------------------------------------------------
@dataclass(frozen=True)
class ConvConfig:
    """Tile sizes of one launch (``BDF_WARP_CONV_FWD`` / ``BDF_WARP_CONV_WGRAD`` override them as
    ``"block_n,block_c,block_k,warps,stages,skip[,block_c2[,block_k2]]"``, for sweeps).

    ``block_c2`` / ``block_k2`` > 0 select the split kernels for widths that are not powers of two:
    the output (forward) or the output and input channels (weight gradient) as a ``block_c`` +
    ``block_c2`` (``block_k`` + ``block_k2``) pair of tiles covering the whole width."""

    block_n: int
    block_c: int        # output channels per program (forward) / CO tile (weight gradient)
    block_k: int        # input channels per MMA step (forward) / CI tile (weight gradient)
    num_warps: int
    num_stages: int
    skip_empty: bool
    block_c2: int = 0
    block_k2: int = 0


def _pow2(c: int, lo: int = 16, hi: int = 128) -> int:
    return max(lo, min(hi, triton.next_power_of_2(int(c))))


@functools.lru_cache(maxsize=None)    # looked up on every launch: parse each string once
def _parse(v: str) -> ConvConfig:
    t = [int(x) for x in v.split(",")]
    if len(t) not in (6, 7, 8):
        raise ValueError(f"a tile configuration is 'block_n,block_c,block_k,warps,stages,skip"
                         f"[,block_c2[,block_k2]]', got {v!r}")
    return ConvConfig(t[0], t[1], t[2], t[3], t[4], bool(t[5]), *t[6:])


def _override(name: str) -> ConvConfig | None:
    v = os.environ.get(name)
    return _parse(v) if v else None


#: Measured tile choices per GPU architecture (``benchmarks/bench_sparse_conv.py --sweep
#: --tuned-out``): ``{"sm90": {"fwd": {"CI,CO": "block_n,block_c,block_k,warps,stages,skip"},
#: "wgrad": {...}}}``. ``BDF_WARP_CONV_TUNED`` names another file (a sweep's output); shapes and
#: cards the file does not name use the heuristics below.
TUNED_FILE = Path(__file__).with_name("conv_tuned.json")


@functools.lru_cache(maxsize=None)
def _tuned_table(path: str) -> dict:
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        return {}


@functools.lru_cache(maxsize=None)
def _arch(device: torch.device) -> str:
    if device.type != "cuda":
        return device.type
    major, minor = torch.cuda.get_device_capability(device)
    return f"sm{major}{minor}"


def _tuned(kind: str, ci: int, co: int, device: torch.device | None) -> ConvConfig | None:
    if device is None:
        return None
    table = _tuned_table(os.environ.get("BDF_WARP_CONV_TUNED") or str(TUNED_FILE))
    v = table.get(_arch(device), {}).get(kind, {}).get(f"{ci},{co}")
    return _parse(v) if v else None


def fwd_config(ci: int, co: int, device: torch.device | None = None) -> ConvConfig:
    """Forward / input-gradient tiles: an environment override, else the measured choice for this
    card and shape, else the whole output width per program (each gathered row is read once) and
    input channels in steps of up to 64."""
    o = _override("BDF_WARP_CONV_FWD") or _tuned("fwd", ci, co, device)
    if o is not None:
        return o
    bc = _pow2(co)
    return ConvConfig(block_n=128 if bc <= 64 else 64, block_c=bc, block_k=_pow2(ci, hi=64),
                      num_warps=4, num_stages=2, skip_empty=True)


def wgrad_config(ci: int, co: int, device: torch.device | None = None) -> ConvConfig:
    """Weight-gradient tiles: an override, else the measured choice, else a (CI, CO) accumulator
    of up to 64 x 64 per program."""
    o = _override("BDF_WARP_CONV_WGRAD") or _tuned("wgrad", ci, co, device)
    if o is not None:
        return o
    return ConvConfig(block_n=64, block_c=_pow2(co, hi=64), block_k=_pow2(ci, hi=64),
                      num_warps=4, num_stages=2, skip_empty=True)


#: Upper bound on the weight gradient's per-chunk partial sums (fp32), in bytes.
WGRAD_PARTIAL_BYTES = 64 << 20
#: Programs the weight gradient aims to launch (chunks x taps x channel tiles).
WGRAD_TARGET_PROGRAMS = 4096


# -- launchers -----------------------------------------------------------------------------------
def conv_forward(x: torch.Tensor, table: torch.Tensor, w: torch.Tensor, bias: torch.Tensor | None,
                 out_dtype: torch.dtype, ieee: bool) -> torch.Tensor:
    """Launch the fused forward.

    Args:
        x: Tensor (N, CI) contiguous, the compute dtype.
        table: Tensor (N, TAPS) int32 contiguous (-1: no neighbour).
        w: Tensor (TAPS, CI, CO) contiguous, the compute dtype.
        bias: optional Tensor (CO,).
        out_dtype: dtype of the result.
        ieee: fp32 products without TF32 (fp32 inputs).

    Returns:
        Tensor (N, CO) ``out_dtype``.
    """
    n, ci = x.shape
    taps, _, co = w.shape
    out = torch.empty((n, co), dtype=out_dtype, device=x.device)
    if n == 0:
        return out
    cfg = fwd_config(ci, co, x.device)
    if cfg.block_c2 and cfg.block_c < co <= cfg.block_c + cfg.block_c2:
        subm_conv_fwd_split_kernel[(triton.cdiv(n, cfg.block_n),)](
            x, table, w, bias if bias is not None else w, out, n, CI=ci, CO=co, TAPS=taps, BLOCK_N=cfg.block_n,
            BLOCK_CO=cfg.block_c, BLOCK_CO2=cfg.block_c2, BLOCK_CI=cfg.block_k, HAS_BIAS=bias is not None,
            SKIP_EMPTY=cfg.skip_empty, IEEE=ieee, num_warps=cfg.num_warps, num_stages=cfg.num_stages)
        return out
    grid = (triton.cdiv(n, cfg.block_n), triton.cdiv(co, cfg.block_c))
    subm_conv_fwd_kernel[grid](x, table, w, bias if bias is not None else w, out, n,
                               CI=ci, CO=co, TAPS=taps, BLOCK_N=cfg.block_n, BLOCK_CO=cfg.block_c,
                               BLOCK_CI=cfg.block_k, HAS_BIAS=bias is not None, SKIP_EMPTY=cfg.skip_empty,
                               IEEE=ieee, num_warps=cfg.num_warps, num_stages=cfg.num_stages)
    return out


def conv_weight_grad(x: torch.Tensor, gy: torch.Tensor, table: torch.Tensor, ieee: bool) -> torch.Tensor:
    """Launch the weight gradient.

    Args:
        x: Tensor (N, CI) the forward's input (compute dtype).
        gy: Tensor (N, CO) the output's gradient (compute dtype).
        table: Tensor (N, TAPS) int32.
        ieee: fp32 products without TF32.

    Returns:
        Tensor (TAPS, CI, CO) float32: ``sum_t x[table[t, o]]^T gy[t]``.
    """
    n, ci = x.shape
    co = gy.shape[1]
    taps = table.shape[1]
    if n == 0:
        return torch.zeros((taps, ci, co), dtype=torch.float32, device=x.device)
    cfg = wgrad_config(ci, co, x.device)
    split = bool(cfg.block_c2 and cfg.block_k2 and cfg.block_c < co <= cfg.block_c + cfg.block_c2
                 and cfg.block_k < ci <= cfg.block_k + cfg.block_k2)
    tiles = 1 if split else triton.cdiv(ci, cfg.block_k) * triton.cdiv(co, cfg.block_c)
    blocks = triton.cdiv(n, cfg.block_n)
    by_memory = max(1, WGRAD_PARTIAL_BYTES // (taps * ci * co * 4))
    chunks = max(1, min(blocks, by_memory, triton.cdiv(WGRAD_TARGET_PROGRAMS, taps * tiles)))
    iters = triton.cdiv(blocks, chunks)
    chunks = triton.cdiv(blocks, iters)
    part = torch.empty((chunks, taps, ci, co), dtype=torch.float32, device=x.device)
    if split:
        subm_conv_wgrad_split_kernel[(chunks * taps,)](
            x, gy, table, part, n, iters, CI=ci, CO=co, TAPS=taps, BLOCK_N=cfg.block_n, BLOCK_CI=cfg.block_k,
            BLOCK_CI2=cfg.block_k2, BLOCK_CO=cfg.block_c, BLOCK_CO2=cfg.block_c2, SKIP_EMPTY=cfg.skip_empty,
            IEEE=ieee, num_warps=cfg.num_warps, num_stages=cfg.num_stages)
        return part.sum(0) if chunks > 1 else part[0]
    grid = (chunks * taps, triton.cdiv(ci, cfg.block_k), triton.cdiv(co, cfg.block_c))
    subm_conv_wgrad_kernel[grid](x, gy, table, part, n, iters, CI=ci, CO=co, TAPS=taps,
                                 BLOCK_N=cfg.block_n, BLOCK_CI=cfg.block_k, BLOCK_CO=cfg.block_c,
                                 SKIP_EMPTY=cfg.skip_empty, IEEE=ieee,
                                 num_warps=cfg.num_warps, num_stages=cfg.num_stages)
    return part.sum(0) if chunks > 1 else part[0]
