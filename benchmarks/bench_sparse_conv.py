"""Sparse 3^3 convolution throughput on real grids, gather -> GEMM against per-offset scatter,
beside a dense ``conv3d`` of equal work and the card's bf16 matrix peak.

    python -m benchmarks.bench_sparse_conv --pack .device_data/val.npz --res 512 --out sparse_conv.json

A batch of real grids (the first meshes of a pack, encoded at ``--res``, collated until
``--voxels`` voxels) is the structure. For each channel width C it times, median of ``--reps``
after warm-up, a forward and a forward + backward of ``SparseConv3d(C, C)`` under bf16 autocast
(fp32 on the CPU), for both implementations; the kernel maps' build (Warp) is timed apart.
Effective TFLOP/s count 2 * 27 * C^2 per active voxel (a dense conv's work on the active voxels);
the dense ``conv3d`` runs on a D^3 grid with D^3 close to the voxel count, so both do equal work.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time

import torch
import torch.nn.functional as F


def _sync(dev):
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def _median_time(fn, dev, reps: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    _sync(dev)
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        _sync(dev)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def bf16_peak(dev, n: int = 8192, reps: int = 10) -> float:
    a = torch.randn(n, n, device=dev, dtype=torch.bfloat16)
    b = torch.randn(n, n, device=dev, dtype=torch.bfloat16)
    t = _median_time(lambda: a @ b, dev, reps)
    return 2 * n ** 3 / t / 1e12


def main(argv=None) -> int:
    import bdf_warp
    from bdf_warp.data import collate
    from bdf_warp.meshpack import MeshPack
    from bdf_warp.models.sparse import SparseConv3d, SparseStructure, SparseTensor
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pack", required=True)
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--voxels", type=int, default=2_000_000)
    ap.add_argument("--channels", type=int, nargs="+", default=[16, 32, 64])
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--device")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    dev = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    pack = MeshPack(args.pack)
    grids, total, names = [], 0, []
    for i in range(len(pack)):
        v, f = pack.mesh(i)
        g = bdf_warp.encode(torch.from_numpy(v).to(dev), torch.from_numpy(f).to(dev), resolution=args.res,
                            aabb=[[-0.5] * 3, [0.5] * 3])
        grids.append(g)
        names.append(pack.names[i])
        total += len(g)
        if total >= args.voxels:
            break
    batch = collate(grids)
    n = batch.num_voxels

    def build():
        s = SparseStructure(batch.coords, batch.resolution, batch.batch_size)
        s.neighbors(3)
        return s
    t_map = _median_time(build, dev, max(3, args.reps // 2))
    s = build()
    valid = float((s.neighbors(3) >= 0).float().mean()) * 27
    amp = dev.type == "cuda"
    rows = []
    for C in args.channels:
        x = torch.randn(n, C, device=dev)
        flops = 2 * 27 * C * C * n
        row = {"channels": C}
        for impl in ("gather", "scatter"):
            conv = SparseConv3d(C, C, impl=impl).to(dev)

            def fwd():
                with torch.autocast("cuda", dtype=torch.bfloat16, enabled=amp):
                    return conv(SparseTensor(x, s)).feats

            def fwd_bwd():
                xx = x.detach().requires_grad_(True)
                with torch.autocast("cuda", dtype=torch.bfloat16, enabled=amp):
                    y = conv(SparseTensor(xx, s)).feats
                y.float().sum().backward()
            try:
                tf = _median_time(fwd, dev, args.reps)
                tb = _median_time(fwd_bwd, dev, args.reps)
                row[impl] = {"forward_ms": tf * 1e3, "forward_backward_ms": tb * 1e3,
                             "voxels_per_s_forward": n / tf, "tflops_forward": flops / tf / 1e12,
                             "tflops_forward_backward": 3 * flops / tb / 1e12}
            except torch.OutOfMemoryError as e:
                row[impl] = {"error": f"out of memory: {e}"[:200]}
            if dev.type == "cuda":
                torch.cuda.empty_cache()
        D = round(n ** (1 / 3))
        dense = torch.randn(1, C, D, D, D, device=dev, dtype=torch.bfloat16 if amp else torch.float32)
        w = torch.randn(C, C, 3, 3, 3, device=dev, dtype=dense.dtype)
        try:
            td = _median_time(lambda: F.conv3d(dense, w, padding=1), dev, args.reps)
            row["dense_conv3d"] = {"grid": D, "voxels": D ** 3, "forward_ms": td * 1e3,
                                   "tflops_forward": 2 * 27 * C * C * D ** 3 / td / 1e12}
        except (torch.OutOfMemoryError, RuntimeError) as e:
            row["dense_conv3d"] = {"error": str(e)[:200]}
        del dense, w
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    out = {"device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else platform.processor() or "cpu",
           "torch": torch.__version__, "warp": __import__("warp").__version__, "resolution": args.res,
           "voxels": n, "meshes": names, "neighbours_per_voxel": valid, "kernel_map_ms": t_map * 1e3,
           "bf16_peak_tflops": bf16_peak(dev) if dev.type == "cuda" else None, "rows": rows}
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
