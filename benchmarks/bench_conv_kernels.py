"""The fused convolution's three kernels alone, on a saved grid's coordinates, tile configurations
side by side (and spconv's ``SubMConv3d`` when importable). Needs only torch and Triton: the
kernels are loaded from ``models/sparse/conv_triton.py`` by path and the neighbour table is built
in torch, so it runs where Warp is not installed.

    python -m benchmarks.bench_conv_kernels --coords coords_1story_mat_512.npz --channels 96 \\
        --fwd tuned 64,64,32,4,2,1,32 --wgrad tuned 64,64,64,4,2,0,32,32 --out conv_kernels.json

``--coords``: an ``.npz`` with ``coords`` (N, 4) int [b, i, j, k] sorted and ``resolution`` (write
one with ``--save-coords`` from a pack, which needs bdf_warp). For each width C, each forward
configuration times the forward and the input gradient (the same kernel over the mirrored taps),
each weight-gradient configuration the weight gradient; ``tuned`` is what ``conv_tuned.json``
picks. Outputs are checked against the first configuration's. Times are medians in ms (bf16).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def load_kernels():
    spec = importlib.util.spec_from_file_location("conv_triton", ROOT / "models" / "sparse" / "conv_triton.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def neighbor_table(coords: torch.Tensor, resolution: int) -> torch.Tensor:
    """(N, 27) int32, -1 where no neighbour; tap o = 9 (di+1) + 3 (dj+1) + (dk+1), so o <-> 26 - o
    are mirrored offsets (the symmetry the input gradient relies on)."""
    c = coords.long()
    R = resolution + 2                                      # a margin so offsets never wrap
    key = lambda b, i, j, k: ((b * R + i + 1) * R + j + 1) * R + k + 1  # noqa: E731
    keys = key(c[:, 0], c[:, 1], c[:, 2], c[:, 3])
    order = torch.argsort(keys)
    sk = keys[order]
    table = torch.empty((len(c), 27), dtype=torch.int32, device=c.device)
    o = 0
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            for dk in (-1, 0, 1):
                q = key(c[:, 0], c[:, 1] + di, c[:, 2] + dj, c[:, 3] + dk)
                pos = torch.searchsorted(sk, q).clamp_max(len(sk) - 1)
                hit = sk[pos] == q
                table[:, o] = torch.where(hit, order[pos], -1).int()
                o += 1
    return table


def _median_ms(fn, reps: int) -> float:
    fn()
    torch.cuda.synchronize()
    ts = []
    for _ in range(reps):
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        torch.cuda.synchronize()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1e3


def _with_env(var, value, fn):
    old = os.environ.get(var)
    if value == "tuned":
        os.environ.pop(var, None)
    else:
        os.environ[var] = value
    try:
        return fn()
    finally:
        if old is None:
            os.environ.pop(var, None)
        else:
            os.environ[var] = old


def _spconv_ms(coords, resolution, C, reps):
    try:
        import spconv.pytorch as spconv
    except Exception:
        return None
    dev = coords.device
    conv = spconv.SubMConv3d(C, C, 3, indice_key="k", bias=True).to(dev).half()
    n = len(coords)
    bs = int(coords[-1, 0]) + 1
    x = torch.randn(n, C, device=dev, dtype=torch.half)
    st = spconv.SparseConvTensor(x, coords.int(), [resolution] * 3, bs)
    first = conv(st)

    def fwd():
        return conv(first.replace_feature(x)).features

    def fwd_bwd():
        xx = x.detach().requires_grad_(True)
        y = conv(first.replace_feature(xx)).features
        y.backward(torch.ones_like(y))
    return _median_ms(fwd, reps), _median_ms(fwd_bwd, reps)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--coords", required=True)
    ap.add_argument("--save-coords", metavar="PACK:MESH:RES", help="write --coords from a pack's mesh and exit")
    ap.add_argument("--channels", type=int, nargs="+", default=[96])
    ap.add_argument("--fwd", nargs="+", default=["tuned"])
    ap.add_argument("--wgrad", nargs="+", default=["tuned"])
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--no-spconv", action="store_true")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    if args.save_coords:
        pack, mesh, res = args.save_coords.split(":")
        import bdf_warp
        from bdf_warp.meshpack import MeshPack
        p = MeshPack(pack)
        v, f = p.mesh(p.names.index(mesh))
        g = bdf_warp.encode(torch.from_numpy(v), torch.from_numpy(f), resolution=int(res),
                            aabb=[[-0.5] * 3, [0.5] * 3])
        ijk = g.coords.cpu().numpy().astype(np.int16)
        order = np.lexsort((ijk[:, 2], ijk[:, 1], ijk[:, 0]))
        np.savez_compressed(args.coords, ijk=ijk[order], resolution=int(res), mesh=mesh)
        print(f"wrote {args.coords}: {len(ijk)} voxels")
        return 0
    kt = load_kernels()
    dev = torch.device("cuda")
    z = np.load(args.coords)
    ijk = torch.from_numpy(z["ijk"].astype(np.int32))
    coords = torch.cat([torch.zeros(len(ijk), 1, dtype=torch.int32), ijk], 1).to(dev)
    R = int(z["resolution"])
    table = neighbor_table(coords, R)
    pairs = int((table >= 0).sum())
    out = {"gpu": torch.cuda.get_device_name(dev), "torch": torch.__version__, "voxels": len(coords),
           "mesh": str(z["mesh"]) if "mesh" in z else None, "resolution": R, "neighbours": pairs, "rows": []}
    print(json.dumps({k: v for k, v in out.items() if k != "rows"}), flush=True)
    bf = torch.bfloat16
    for C in args.channels:
        x = torch.randn(len(coords), C, device=dev, dtype=bf)
        gy = torch.randn(len(coords), C, device=dev, dtype=bf)
        w = (torch.randn(27, C, C, device=dev) / (27 * C) ** 0.5).to(bf)
        wm = w.flip(0).transpose(1, 2).contiguous()
        ref_y = ref_g = None
        for cfg in args.fwd:
            def run_f():
                return kt.conv_forward(x, table, w, None, bf, False)
            y = _with_env("BDF_WARP_CONV_FWD", cfg, run_f)
            ref_y = y.float() if ref_y is None else ref_y
            t_f = _with_env("BDF_WARP_CONV_FWD", cfg, lambda: _median_ms(run_f, args.reps))
            t_d = _with_env("BDF_WARP_CONV_FWD", cfg,
                            lambda: _median_ms(lambda: kt.conv_forward(gy, table, wm, None, bf, False), args.reps))
            row = {"channels": C, "kernel": "fwd", "config": cfg, "fwd_ms": t_f, "dgrad_ms": t_d,
                   "rel_diff": float((y.float() - ref_y).norm() / ref_y.norm())}
            out["rows"].append(row)
            print(json.dumps(row), flush=True)
        for cfg in args.wgrad:
            def run_w():
                return kt.conv_weight_grad(x, gy, table, False)
            g = _with_env("BDF_WARP_CONV_WGRAD", cfg, run_w)
            ref_g = g if ref_g is None else ref_g
            t_w = _with_env("BDF_WARP_CONV_WGRAD", cfg, lambda: _median_ms(run_w, args.reps))
            row = {"channels": C, "kernel": "wgrad", "config": cfg, "wgrad_ms": t_w,
                   "rel_diff": float((g - ref_g).norm() / ref_g.norm())}
            out["rows"].append(row)
            print(json.dumps(row), flush=True)
        if not args.no_spconv:
            sp = _spconv_ms(coords, R, C, args.reps)
            if sp:
                row = {"channels": C, "kernel": "spconv", "fwd_ms": sp[0], "fwd_bwd_ms": sp[1]}
                out["rows"].append(row)
                print(json.dumps(row), flush=True)
        x = gy = None                    # free before the next width
        torch.cuda.empty_cache()
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
