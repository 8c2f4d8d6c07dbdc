"""Per-kernel GPU time of encode and decode (Warp's CUDA activity timing) plus host wall time.

    python -m benchmarks.profile_codec [MESH] [--res 1024] [--out DIR]

Answers "which stage dominates": kernel time summed by Warp kernel name, and the host wall
time of one call; the difference is launch/sync/allocation overhead. ``--host`` adds where the
host spends that call (cProfile, the functions with the most own time, and the number of kernel
launches and host reads), which is what the overhead is made of.
"""
from __future__ import annotations

import argparse
import cProfile
import io
import json
import pstats
import os
import time
from collections import defaultdict

import torch
import warp as wp

import bdf_warp
from benchmarks.common import MESHES, counted, load_mesh, machine_info


def profile(fn, device, repeats=5):
    fn()
    torch.cuda.synchronize(device) if device.type == "cuda" else None
    wall = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        wall.append(time.perf_counter() - t0)
    kernels = defaultdict(float)
    if device.type == "cuda":
        wp.timing_begin(cuda_filter=wp.TIMING_ALL)
        fn()
        torch.cuda.synchronize(device)
        for r in wp.timing_end():
            kernels[r.name] += r.elapsed / 1000.0
    return sorted(wall)[len(wall) // 2], dict(sorted(kernels.items(), key=lambda kv: -kv[1]))


def host_profile(fn, device, top=25):
    """Host view of one call: launches, host reads (``wp.array.numpy``), and the ``top`` functions by
    own time (cProfile; time blocked in a host read shows up under the read's synchronisation)."""
    counts = counted(fn)
    prof = cProfile.Profile()
    prof.enable()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    prof.disable()
    stats = pstats.Stats(prof, stream=io.StringIO())
    rows = sorted(stats.stats.items(), key=lambda kv: -kv[1][2])[:top]
    row = lambda k, v: {"function": f"{os.path.basename(k[0])}:{k[1]}({k[2]})", "calls": v[1], "own_s": v[2],
                        "cumulative_s": v[3]}
    counts["top_own_time"] = [row(k, v) for k, v in rows]
    # the cumulative view names the decoder's own steps (which stage's Python costs what)
    counts["top_cumulative"] = [row(k, v) for k, v in sorted(stats.stats.items(), key=lambda kv: -kv[1][3])[:2 * top]]
    return counts


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mesh", nargs="?", default=str(MESHES / "c3d_nefertiti.obj"))
    ap.add_argument("--res", type=int, default=1024)
    ap.add_argument("--out", default=None)
    ap.add_argument("--host", action="store_true", help="also profile the host side of one call (cProfile)")
    args = ap.parse_args(argv)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    v, f = load_mesh(args.mesh)
    vt, ft = torch.from_numpy(v).to(device), torch.from_numpy(f).to(device)
    enc = lambda: bdf_warp.encode(vt, ft, resolution=args.res)
    grid = enc()
    out = {"machine": machine_info(), "mesh": os.path.basename(args.mesh), "faces": len(f), "resolution": args.res}
    for name, fn in (("encode", enc), ("decode", lambda: bdf_warp.decode(grid))):
        wall, kernels = profile(fn, device)
        total = sum(kernels.values())
        out[name] = {"wall_s": wall, "gpu_kernel_s": total, "kernels_s": kernels}
        if args.host:
            out[name]["host"] = host_profile(fn, device)
            h = out[name]["host"]
            print(f"{name}: {h['launches']} launches, {h['host_reads']} host reads")
            for r in h["top_own_time"][:12]:
                print(f"   {r['own_s'] * 1e3:8.3f} ms own  {r['calls']:5d} calls  {r['function']}")
        print(f"{name}: wall {wall * 1e3:.2f} ms, GPU activity {total * 1e3:.2f} ms")
        for k, t in list(kernels.items())[:15]:
            print(f"   {t * 1e3:8.3f} ms  {k}")
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, f"profile_{out['mesh']}_{args.res}.json"), "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
