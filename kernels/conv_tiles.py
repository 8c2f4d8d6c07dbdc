"""Submanifold convolution as a Warp tile kernel: implicit GEMM on gathered tiles.

One block per ``TILE_N`` output voxels: for each of the K^3 offsets it loads that offset's table
column as an index tile, gathers the neighbours' rows with ``tile_load_indexed`` (an index of -1
reads as zeros) and accumulates ``tile_matmul(rows, W[o])`` into an fp32 tile, stored once.

This is the Warp-language counterpart of the Triton kernel in ``models/sparse/conv_triton.py``,
kept for the side-by-side benchmark (``benchmarks/bench_sparse_conv.py``, ``impl="warp_tiles"``)
that decided which one the models use; forward only.
"""
import warp as wp

_KERNELS = {}


def conv_tiles_kernel(ci: int, co: int, taps: int, tile_n: int, dtype, block_dim: int = 128):
    """The tile kernel for ``ci -> co`` channels and ``dtype`` operands (built once per shape).

    Launch with ``wp.launch_tiled(kernel, dim=[ceil(N / tile_n)], block_dim=block_dim)`` and inputs
    ``x (N, ci) dtype``, ``table_t (taps, N) int32`` (the table transposed), ``w (taps, ci, co)
    dtype``, ``out (N, co) float32``.
    """
    key = (ci, co, taps, tile_n, dtype, block_dim)
    if key in _KERNELS:
        return _KERNELS[key]
    CI, CO, TAPS, TN = wp.constant(ci), wp.constant(co), wp.constant(taps), wp.constant(tile_n)

    @wp.kernel(enable_backward=False, module="unique")
    def conv_tiles_fwd_kernel(x: wp.array2d(dtype=dtype), table_t: wp.array2d(dtype=wp.int32),
                              w: wp.array3d(dtype=dtype), out: wp.array2d(dtype=wp.float32)):
        """out[t] = sum_o x[table[t, o]] @ w[o] for one tile of TILE_N voxels."""
        i = wp.tid()
        acc = wp.tile_zeros(shape=(TN, CO), dtype=wp.float32)
        for o in range(TAPS):
            idx = wp.tile_load(table_t[o], shape=TN, offset=i * TN)
            a = wp.tile_load_indexed(x, indices=idx, shape=(TN, CI), offset=(0, 0), axis=0)
            b = wp.tile_load(w[o], shape=(CI, CO))
            wp.tile_matmul(a, b, acc)
        wp.tile_store(out, acc, offset=(i * TN, 0))

    conv_tiles_fwd_kernel.module.options["block_dim"] = block_dim   # what ahead-of-time builds compile for
    _KERNELS[key] = conv_tiles_fwd_kernel
    return conv_tiles_fwd_kernel
