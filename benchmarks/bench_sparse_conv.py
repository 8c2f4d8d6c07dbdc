"""Sparse 3^3 submanifold convolution on real grids: the fused Triton kernel beside the old
per-offset scatter, a Warp tile kernel, spconv (when importable) and a dense ``conv3d`` of equal
voxels, forward and forward + backward, in one run.

    python -m benchmarks.bench_sparse_conv --pack .device_data/val.npz --batch-pack .device_data/train.npz \
        --res 512 --out benchmarks/results/models/sparse_conv_h100.json

Structures (encoded with ``bdf_warp.encode`` at ``--res``, aabb [-0.5, 0.5]^3):
  * ``mesh``: the pack's mesh with the most voxels under ``--voxels`` (1Story_Mat.glb, 2.86M at 512^3);
  * ``batch``: the first meshes of ``--batch-pack`` collated until ``--batch-voxels`` (a training batch).

For each channel width C, ``SparseConv3d(C, C)`` under bf16 autocast (spconv in fp16, its fast
path), median of ``--reps`` after warm-up, the kernel maps built beforehand (timed apart).
Effective TFLOP/s count only the neighbours that exist: ``2 C^2`` per (voxel, existing
neighbour) pair, three times that for forward + backward (input and weight gradients); the dense
``conv3d`` runs on a D^3 grid with D^3 close to the voxel count and counts all 27 taps. ``%peak``
is against a measured 8192^3 bf16 matmul.

``--sweep`` first times tile configurations of the fused forward and weight gradient
(``BDF_WARP_CONV_FWD`` / ``BDF_WARP_CONV_WGRAD``) at each ``--sweep-channels`` width;
``--tuned-out FILE`` writes the fastest per card and shape (``models/sparse/conv_tuned.json`` is
such a file) and the rows after it use that table; ``--impls fused_untuned`` times the heuristic
tiles beside it.
"""
from __future__ import annotations

import argparse
import json
import os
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


def _structures(args, dev):
    """{"mesh": (SparseStructure, names), "batch": ...} from the packs."""
    import bdf_warp
    from bdf_warp.data import collate
    from bdf_warp.meshpack import MeshPack
    from bdf_warp.models.sparse import SparseStructure
    aabb = [[-0.5] * 3, [0.5] * 3]

    def enc(pack, i):
        v, f = pack.mesh(i)
        return bdf_warp.encode(torch.from_numpy(v).to(dev), torch.from_numpy(f).to(dev), resolution=args.res, aabb=aabb)
    out = {}
    pack = MeshPack(args.pack)
    if args.mesh:
        best = pack.names.index(args.mesh)
    else:   # the largest grid under the cap, by faces first (encoding every mesh costs time)
        order = sorted(range(len(pack)), key=lambda i: -len(pack.mesh(i)[1]))[:args.scan]
        sizes = [(len(enc(pack, i)), i) for i in order]
        best = max((s for s in sizes if s[0] <= args.voxels), default=min(sizes))[1]
    g = enc(pack, best)
    out["mesh"] = (SparseStructure(collate([g]).coords, args.res, 1), [pack.names[best]])
    if args.batch_pack:
        bp = MeshPack(args.batch_pack)
        grids, names, total = [], [], 0
        for i in range(len(bp)):
            g = enc(bp, i)
            grids.append(g)
            names.append(bp.names[i])
            total += len(g)
            if total >= args.batch_voxels:
                break
        b = collate(grids)
        out["batch"] = (SparseStructure(b.coords, b.resolution, b.batch_size), names)
    return out


def _time_module(conv_fn, x, dev, reps, amp_dtype):
    def fwd():
        with torch.no_grad(), torch.autocast("cuda", dtype=amp_dtype, enabled=dev.type == "cuda"):
            return conv_fn(x)

    def fwd_bwd():
        xx = x.detach().requires_grad_(True)
        with torch.autocast("cuda", dtype=amp_dtype, enabled=dev.type == "cuda"):
            y = conv_fn(xx)
        y.backward(torch.ones_like(y))
    return _median_time(fwd, dev, reps), _median_time(fwd_bwd, dev, reps)


def _spconv_runner(s, C, dev):
    """A callable ``feats (N, C) fp16 -> (N, C)`` through spconv's SubMConv3d with its index
    pairs built once (as our maps are), or None when spconv is not importable."""
    try:
        import spconv.pytorch as spconv
    except Exception:
        return None
    conv = spconv.SubMConv3d(C, C, 3, indice_key="subm0", bias=True).to(dev).half()
    R = s.resolution
    st = spconv.SparseConvTensor(torch.zeros(len(s), C, device=dev, dtype=torch.half), s.coords.int(), [R] * 3,
                                 s.batch_size)
    first = conv(st)                                  # builds and caches the index pairs

    def run(feats):
        return conv(first.replace_feature(feats.half())).features
    return run


def _sweep_candidates(C: int) -> tuple[list[str], list[str]]:
    """Tile configurations ``block_n,block_c,block_k,warps,stages,skip`` tried at C -> C channels:
    forward (also the input gradient) and weight gradient."""
    from bdf_warp.models.sparse import conv_triton as kt
    c = kt._pow2(C)
    ks = [k for k in (16, 32, 64) if k <= kt._pow2(C, hi=64)][-2:]          # the two largest K steps
    fwd = {f"{bn},{c},{k},{w},{st},1" for bn in (64, 128) for k in ks for w, st in ((4, 2), (4, 3), (8, 2))}
    fwd |= {f"256,{c},{ks[-1]},8,2,1", f"128,{c},{ks[-1]},4,2,0"}
    if c > 32:                        # output-channel tiles below the whole width (re-gathers rows)
        fwd |= {f"128,{bc},{ks[-1]},4,2,1" for bc in (32, 64) if bc < c}
    wg = {f"{bn},{bc},{bk},4,2,1" for bn in (64, 128) for bc in ks for bk in ks}
    wg |= {f"32,{ks[-1]},{ks[-1]},4,2,1", f"64,{ks[-1]},{ks[-1]},8,2,1", f"64,{ks[-1]},{ks[-1]},4,3,1",
           f"64,{ks[-1]},{ks[-1]},4,2,0"}
    return sorted(fwd), sorted(wg)


def _sweep(s, dev, reps, channels, tuned_out=None):
    """Tile configurations of the fused kernels at each width on structure ``s``: the forward
    (which is also the input gradient's kernel) and the weight gradient, each timed alone. The
    fastest of each goes to ``tuned_out`` (merged into that JSON under this card's architecture),
    the file ``conv_triton`` reads its tiles from."""
    from bdf_warp.models.sparse import conv_triton as kt
    rows = []
    x_all = torch.randn(len(s), max(channels), device=dev, dtype=torch.bfloat16)
    table = s.neighbors(3)
    for C in channels:
        fwd_cfgs, wg_cfgs = _sweep_candidates(C)
        x = x_all[:, :C].contiguous()
        w = (torch.randn(27, C, C, device=dev) * 0.05).to(torch.bfloat16)
        gy = torch.randn(len(s), C, device=dev, dtype=torch.bfloat16)
        for kind, cfgs, var in (("fwd", fwd_cfgs, "BDF_WARP_CONV_FWD"), ("wgrad", wg_cfgs, "BDF_WARP_CONV_WGRAD")):
            for f in cfgs:
                os.environ[var] = f
                try:
                    if kind == "fwd":
                        fn = lambda: kt.conv_forward(x, table, w, None, torch.bfloat16, False)  # noqa: E731
                    else:
                        fn = lambda: kt.conv_weight_grad(x, gy, table, False)  # noqa: E731
                    fn()
                    rows.append({"channels": C, "kernel": kind, "config": f, "ms": _median_time(fn, dev, reps) * 1e3})
                except Exception as e:   # a configuration the compiler rejects (shared memory, shapes)
                    rows.append({"channels": C, "kernel": kind, "config": f, "error": str(e)[:200]})
                print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
            os.environ.pop(var)
    if tuned_out:
        table_json = {}
        if os.path.exists(tuned_out):
            with open(tuned_out) as f:
                table_json = json.load(f)
        arch = kt._arch(dev)
        for C in channels:
            for kind in ("fwd", "wgrad"):
                ok = [r for r in rows if r["channels"] == C and r["kernel"] == kind and "ms" in r]
                if ok:
                    best = min(ok, key=lambda r: r["ms"])
                    table_json.setdefault(arch, {}).setdefault(kind, {})[f"{C},{C}"] = best["config"]
        with open(tuned_out, "w") as f:
            json.dump(table_json, f, indent=1, sort_keys=True)
        print(f"wrote {tuned_out}", file=sys.stderr)
    return rows


def main(argv=None) -> int:
    from bdf_warp.models.sparse import SparseConv3d, SparseTensor
    from bdf_warp.models.sparse.conv import fused_available
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pack", required=True, help="the pack of the one-mesh structure (val.npz)")
    ap.add_argument("--mesh", help="that mesh's name (default: the pack's largest grid under --voxels)")
    ap.add_argument("--voxels", type=int, default=3_000_000)
    ap.add_argument("--scan", type=int, default=12, help="meshes (most faces first) searched for the largest grid")
    ap.add_argument("--batch-pack", help="the pack of the training-batch structure (train.npz)")
    ap.add_argument("--batch-voxels", type=int, default=1_150_000)
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--channels", type=int, nargs="+", default=[16, 32, 64, 96])
    ap.add_argument("--impls", nargs="*", default=["fused", "scatter", "warp_tiles", "spconv", "dense"],
                    help="also fused_untuned (the heuristic tiles); none: only the --sweep")
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--sweep", action="store_true", help="also time tile configurations of the fused kernels")
    ap.add_argument("--sweep-channels", type=int, nargs="+", default=[16, 32, 64, 96])
    ap.add_argument("--sweep-reps", type=int, default=5)
    ap.add_argument("--tuned-out", help="write the sweep's fastest tiles to this JSON (conv_triton's table)")
    ap.add_argument("--device")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    dev = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    structures = _structures(args, dev)
    peak = bf16_peak(dev) if dev.type == "cuda" else None
    sweep = None
    if args.sweep:    # first, so the rows below run with the tiles it picked (``fused_untuned``: without)
        sweep = _sweep(structures["mesh"][0], dev, args.sweep_reps, args.sweep_channels, args.tuned_out)
        if args.tuned_out:
            os.environ["BDF_WARP_CONV_TUNED"] = os.path.abspath(args.tuned_out)
    rows, meta = [], {}
    for sname, (s, names) in structures.items():
        n = len(s)
        t_map = _median_time(lambda: s.__class__(s.coords, s.resolution, s.batch_size).neighbors(3), dev, 3)
        table = s.neighbors(3)
        pairs = int((table >= 0).sum())
        meta[sname] = {"voxels": n, "meshes": names, "neighbours_per_voxel": pairs / max(n, 1),
                       "kernel_map_ms": t_map * 1e3}
        print(json.dumps({"structure": sname, **meta[sname]}), file=sys.stderr, flush=True)
        for C in args.channels:
            x = torch.randn(n, C, device=dev)
            flops = 2 * C * C * pairs
            for impl in args.impls:
                row = {"structure": sname, "impl": impl, "channels": C, "voxels": n}
                try:
                    if impl in ("fused", "fused_untuned", "scatter"):
                        if impl != "scatter" and not fused_available(dev):
                            continue
                        conv = SparseConv3d(C, C, impl="scatter" if impl == "scatter" else "fused").to(dev)
                        saved = os.environ.get("BDF_WARP_CONV_TUNED")
                        if impl == "fused_untuned":      # the heuristic tiles: a table that names nothing
                            os.environ["BDF_WARP_CONV_TUNED"] = os.devnull + ".none"
                        try:
                            tf, tb = _time_module(lambda t: conv(SparseTensor(t, s)).feats, x, dev, args.reps,
                                                  torch.bfloat16)
                        finally:
                            if impl == "fused_untuned":
                                if saved is None:
                                    os.environ.pop("BDF_WARP_CONV_TUNED")
                                else:
                                    os.environ["BDF_WARP_CONV_TUNED"] = saved
                    elif impl == "warp_tiles":
                        from bdf_warp.sparse import conv_tiles
                        dt = torch.bfloat16 if dev.type == "cuda" else torch.float32
                        w = torch.randn(27, C, C, device=dev, dtype=dt)
                        xt, tt = x.to(dt), table.t().contiguous()
                        tf = _median_time(lambda: conv_tiles(xt, table, w, table_t=tt), dev, args.reps)
                        tb = None                          # forward only: it decided the language
                    elif impl == "spconv":
                        run = _spconv_runner(s, C, dev)
                        if run is None:
                            continue
                        tf, tb = _time_module(run, x.half(), dev, args.reps, torch.float16)
                    elif impl == "dense":
                        D = round(n ** (1 / 3))
                        dt = torch.bfloat16 if dev.type == "cuda" else torch.float32
                        dense = torch.randn(1, C, D, D, D, device=dev, dtype=dt)
                        wd = torch.randn(C, C, 3, 3, 3, device=dev, dtype=dt, requires_grad=True)
                        tf = _median_time(lambda: F.conv3d(dense, wd, padding=1), dev, args.reps)

                        def dense_fb():
                            xx = dense.detach().requires_grad_(True)
                            F.conv3d(xx, wd, padding=1).backward(torch.ones_like(dense))
                        tb = _median_time(dense_fb, dev, args.reps)
                        row.update(dense_grid=D, dense_voxels=D ** 3)
                        flops_d = 2 * 27 * C * C * D ** 3
                    else:
                        raise ValueError(f"unknown impl {impl}")
                except torch.OutOfMemoryError as e:
                    row["error"] = f"out of memory: {e}"[:200]
                    rows.append(row)
                    continue
                f = flops_d if impl == "dense" else flops
                row.update(fwd_ms=tf * 1e3, fwd_bwd_ms=None if tb is None else tb * 1e3,
                           fwd_tflops=f / tf / 1e12, fwd_bwd_tflops=None if tb is None else 3 * f / tb / 1e12)
                if peak:
                    row["fwd_pct_peak"] = 100 * row["fwd_tflops"] / peak
                    if tb is not None:
                        row["fwd_bwd_pct_peak"] = 100 * row["fwd_bwd_tflops"] / peak
                rows.append(row)
                print(json.dumps(row), file=sys.stderr, flush=True)
                if dev.type == "cuda":
                    torch.cuda.empty_cache()
    out = {"gpu": torch.cuda.get_device_name(dev) if dev.type == "cuda" else platform.processor() or "cpu",
           "torch": torch.__version__, "warp": __import__("warp").__version__, "resolution": args.res,
           "bf16_peak_tflops": peak, "structures": meta, "rows": rows}
    if sweep is not None:
        out["sweep"] = sweep
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
