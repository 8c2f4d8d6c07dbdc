"""Fill a Warp kernel cache with CUDA builds of every bdf_warp kernel module, without a GPU.

A short GPU run should spend its minutes measuring, not in NVRTC. Warp compiles CUDA
through NVRTC, which needs no driver, so the cache can be built here and shipped:

    WARP_CACHE_PATH=/tmp/wc python -m benchmarks.precompile_cuda --arch 90
    tar -C /tmp/wc -cJf cache.tar.xz .      # unpack into the GPU machine's WARP_CACHE_PATH

Which artefact a device loads depends on its driver (CUBIN for the exact arch, else PTX for
an older one), so both are written. A module whose hash differs on the device (another Warp
version, other config) simply compiles there as usual: the cache can only save time.
"""
from __future__ import annotations

import argparse
import importlib
import time

import warp as wp

from bdf_warp.kernels import MODULES


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", type=int, nargs="+", default=[90], help="CUBIN architectures (90 = H100/H200)")
    ap.add_argument("--ptx-arch", type=int, nargs="+", default=[75, 90], help="PTX architectures")
    ap.add_argument("--modules", nargs="+", default=MODULES)
    ap.add_argument("--conv-tiles", type=int, nargs="*", default=[16, 32, 64, 96],
                    help="channel counts of the benchmark's Warp tile convolutions to build")
    args = ap.parse_args(argv)
    wp.init()
    for name in args.modules:
        mod = importlib.import_module(f"bdf_warp.kernels.{name}")
        t0 = time.perf_counter()
        wp.compile_aot_module(mod, device=None, arch=args.arch, use_ptx=False)
        wp.compile_aot_module(mod, device=None, arch=args.ptx_arch, use_ptx=True)
        print(f"{name:14s} {time.perf_counter() - t0:6.1f} s", flush=True)
    if args.conv_tiles:
        # the Warp tile convolutions that benchmarks/bench_sparse_conv.py times (cuBLASDx builds are slow)
        from bdf_warp.kernels.conv_tiles import conv_tiles_kernel
        for c in args.conv_tiles:
            t0 = time.perf_counter()
            try:
                k = conv_tiles_kernel(c, c, 27, 64, wp.bfloat16)
                wp.compile_aot_module(k.module, device=None, arch=args.arch, use_ptx=False)
            except Exception as e:      # a failed tile build must not cost the rest of the cache
                print(f"conv_tiles {c}: {e}", flush=True)
            print(f"conv_tiles {c:3d}   {time.perf_counter() - t0:6.1f} s", flush=True)
    print(f"cache: {wp.config.kernel_cache_dir}")


if __name__ == "__main__":
    main()
