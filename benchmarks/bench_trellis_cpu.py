"""Same-host baseline: TRELLIS.2's CPU encoder (built here from ``../shared/ovoxel/src``) against
``bdf_warp.encode`` / ``encode_batch`` on the same machine, with the edge sets compared.

    python -m benchmarks.bench_trellis_cpu [--res 256 512] [--meshes 16] [--devices cpu cuda]
        [--repeats 3] [--out benchmarks/results]

TRELLIS.2's encoder is the unmodified upstream C++ (``mesh_to_flexible_dual_grid_cpu``),
compiled with torch's extension loader and ``-O3`` against Eigen's headers (Debian
``libeigen3-dev``, or ``EIGEN_DIR``); it runs single-threaded on the host CPU. Both get TRELLIS.2's
normalised vertices and its aabb ``[-0.5, 0.5]^3``. Meshes: the four meshes with TRELLIS.2
reference outputs (``../shared/ovoxel``) and ``--meshes`` corpus train meshes (<= 10k faces). Per
mesh: the median of ``--repeats`` runs after a warm-up, and whether both give the same set of
intersected (voxel, axis) edges. The batch row times ``encode_batch`` over all corpus meshes.
Writes ``trellis_cpu_<host>.{json,md}`` where host is ``cpu`` or the GPU's short name.
"""
from __future__ import annotations

import argparse
import os
import re
import sys
import time

import numpy as np
import torch

import bdf_warp
from bdf_warp.testing import SHARED
from benchmarks.bench_encode_batch import corpus_meshes
from benchmarks.common import machine_info, time_call, write_results

SRC = SHARED / "ovoxel" / "src"
TRELLIS = torch.tensor([[-0.5] * 3, [0.5] * 3])
WEIGHTS = (1.0, 0.2, 1e-2)         # face, boundary, regularisation: TRELLIS.2's data toolkit


def build_trellis():
    """The compiled TRELLIS.2 CPU encoder module (cached by torch under its build dir)."""
    from torch.utils.cpp_extension import load
    eigen = os.environ.get("EIGEN_DIR", "/usr/include/eigen3")
    if not os.path.isdir(os.path.join(eigen, "Eigen")):
        raise SystemExit(f"Eigen headers not found in {eigen}: apt-get install libeigen3-dev or set EIGEN_DIR")
    return load("ovox_cpu", [str(SRC / "bind.cpp"), str(SRC / "flexible_dual_grid.cpp")],
                extra_include_paths=[eigen, str(SRC)], extra_cflags=["-O3"], verbose=False)


def trellis_encode(C, v: torch.Tensor, f: torch.Tensor, res: int):
    """(coords (N, 3) int, intersected (N, 3) bool) from TRELLIS.2's encoder."""
    voxel = ((TRELLIS[1] - TRELLIS[0]) / res).float()
    grid_range = torch.tensor([[0, 0, 0], [res, res, res]], dtype=torch.int32)
    coords, _dual, inter = C.mesh_to_flexible_dual_grid_cpu((v - TRELLIS[0]).float().contiguous(),
                                                            f.int().contiguous(), voxel, grid_range, *WEIGHTS,
                                                            False)
    return coords, inter


def edge_set(coords, inter) -> set:
    c = np.asarray(coords).astype(np.int64)
    m = np.asarray(inter).astype(bool)
    rows, axes = np.nonzero(m)
    return set(zip(c[rows, 0].tolist(), c[rows, 1].tolist(), c[rows, 2].tolist(), axes.tolist()))


def reference_meshes() -> list:
    out = []
    for name in ("c3d_cow", "igl_halftunnel", "khronos_Duck", "quat_spaceship_Bob"):
        p = SHARED / "ovoxel" / f"{name}_256.npz"
        if p.exists():
            z = np.load(p)
            out.append((name, z["vertices"].astype(np.float32), z["faces"].astype(np.int64)))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=int, nargs="+", default=[256, 512])
    ap.add_argument("--meshes", type=int, default=16)
    ap.add_argument("--devices", nargs="+", default=["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--pack", default=None, help="draw the corpus meshes from this bdf_warp.meshpack file")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    C = build_trellis()
    print(f"built TRELLIS.2's encoder in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    corpus, source = corpus_meshes(args.meshes, args.pack)
    meshes = reference_meshes() + [(f"corpus{i:02d}", v, f) for i, (v, f) in enumerate(corpus)]
    devices = [torch.device(d) for d in args.devices]
    cpu = torch.device("cpu")
    rows = []
    for res in args.res:
        for name, v, f in meshes:
            vt, ft = torch.from_numpy(v), torch.from_numpy(f)
            t_ref = time_call(lambda: trellis_encode(C, vt, ft, res), cpu, args.repeats)["median_s"]
            ref = edge_set(*trellis_encode(C, vt, ft, res))
            row = {"mesh": name, "faces": int(f.shape[0]), "res": res, "trellis_s": t_ref, "edges": len(ref)}
            for dev in devices:
                vd, fd = vt.to(dev), ft.to(dev)
                enc = lambda: bdf_warp.encode(vd, fd, resolution=res, aabb=TRELLIS, device=dev)
                row[f"{dev.type}_s"] = time_call(enc, dev, args.repeats)["median_s"]
                g = enc()
                row[f"{dev.type}_identical_edges"] = edge_set(g.coords.cpu(), g.intersected.cpu()) == ref
                row[f"{dev.type}_speedup"] = t_ref / row[f"{dev.type}_s"]
            rows.append(row)
            print(f"{res} {name:22s} {row['faces']:6d} faces: TRELLIS.2 {t_ref * 1e3:8.1f} ms, " +
                  ", ".join(f"{d.type} {row[d.type + '_s'] * 1e3:8.1f} ms (x{row[d.type + '_speedup']:.1f}, "
                            f"edges {'=' if row[d.type + '_identical_edges'] else 'DIFFER'})" for d in devices),
                  file=sys.stderr)
    batch_rows = []
    for res in args.res:
        ts = [(torch.from_numpy(v), torch.from_numpy(f)) for v, f in corpus]
        t_ref = sum(r["trellis_s"] for r in rows if r["res"] == res and r["mesh"].startswith("corpus"))
        brow = {"res": res, "meshes": len(ts), "trellis_meshes_per_s": len(ts) / t_ref}
        for dev in devices:
            td = [(v.to(dev), f.to(dev)) for v, f in ts]
            t = time_call(lambda: bdf_warp.encode_batch(td, res, aabb=TRELLIS, device=dev), dev, args.repeats)
            brow[f"{dev.type}_batch_meshes_per_s"] = len(ts) / t["median_s"]
        batch_rows.append(brow)
    info = machine_info()
    # the GPU's model (H100, H200, A100...), not its memory kind, names the host
    model = re.search(r"\b[A-Z]+\d{2,4}\b", info.get("gpu", ""))
    host = model.group(0).lower() if model else ("gpu" if "gpu" in info else "cpu")
    md = [f"# TRELLIS.2's CPU encoder against bdf_warp on the same host ({info.get('cpu')} x{info.get('cpu_count')}"
          + (f", {info['gpu']}" if "gpu" in info else "") + ")", "",
          "TRELLIS.2: its unmodified C++ encoder, single-threaded, `-O3`. bdf_warp: `encode` on each device "
          "(the CPU backend is single-threaded too). Median of "
          f"{args.repeats} after a warm-up; TRELLIS.2's normalisation and aabb; corpus: {source}. bdf_warp's time "
          "includes what TRELLIS.2 does not compute: the BDF, the vertex peaks and the split weights.", "",
          f"    python -m benchmarks.bench_trellis_cpu --res {' '.join(map(str, args.res))} --meshes {args.meshes} "
          f"--devices {' '.join(args.devices)} --repeats {args.repeats}", "",
          "| R | mesh | faces | edges | TRELLIS.2 ms | " + " | ".join(f"{d.type} ms | x | same edges" for d in devices)
          + " |", "|" + "---|" * (5 + 3 * len(devices))]
    for r in rows:
        md.append(f"| {r['res']} | {r['mesh']} | {r['faces']} | {r['edges']:,} | {r['trellis_s'] * 1e3:.1f} | " +
                  " | ".join(f"{r[d.type + '_s'] * 1e3:.1f} | {r[d.type + '_speedup']:.1f} | "
                             f"{'yes' if r[d.type + '_identical_edges'] else 'NO'}" for d in devices) + " |")
    md += ["", "Whole corpus draw, meshes/s (TRELLIS.2: one after another; bdf_warp: one `encode_batch`):", "",
           "| R | meshes | TRELLIS.2 | " + " | ".join(f"{d.type} encode_batch" for d in devices) + " |",
           "|" + "---|" * (3 + len(devices))]
    for b in batch_rows:
        md.append(f"| {b['res']} | {b['meshes']} | {b['trellis_meshes_per_s']:.2f} | " +
                  " | ".join(f"{b[d.type + '_batch_meshes_per_s']:.2f}" for d in devices) + " |")
    payload = {"benchmark": "trellis_cpu_same_host", "rows": rows, "batch": batch_rows, "source": source,
               "machine": info}
    path = write_results(f"trellis_cpu_{host}", payload, "\n".join(md) + "\n", args.out)
    print(f"wrote {path}", file=sys.stderr)
    same = all(r[f"{d.type}_identical_edges"] for r in rows for d in devices)
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
