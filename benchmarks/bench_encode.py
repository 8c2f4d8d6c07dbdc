"""Encode benchmark: per-stage and total time, Warp CPU vs CUDA, beside the numpy reference.

    python -m benchmarks.bench_encode [--quick] [--out DIR] [--devices cpu cuda]

Meshes from ../shared/meshes (1k / 10k / 100k faces; bundled meshes when it is absent) at
resolutions 256, 512, 1024. Median of repeated runs after a warm-up; Warp's kernel compile
(first call in the process) is timed separately. Writes encode.json and encode.md.
"""
from __future__ import annotations

import argparse
import os
import time

import torch

os.environ.setdefault("WARP_CACHE_PATH", os.path.join(os.path.dirname(__file__), "..", ".warp_cache"))

import bdf_warp  # noqa: E402
from benchmarks.common import MESHES, load_mesh, machine_info, time_call, write_results  # noqa: E402

TIERS = [("1k", "quat_spaceship_Bob.glb"), ("10k", "bunny10k_textured/bunny10k_textured.obj"),
         ("100k", "c3d_nefertiti.obj"), ("69k bunny", "c3d_stanford-bunny.obj"),
         ("121k CAD", "khronos_2CylinderEngine.glb")]


def pick_meshes(quick: bool):
    if MESHES.is_dir():
        tiers = TIERS[:2] if quick else TIERS
        return [(t, str(MESHES / p)) for t, p in tiers if (MESHES / p).exists()]
    from bdf_warp import assets as data
    return [("1k", data.path("spaceship_bob")), ("2k", data.path("fox"))]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small meshes and resolutions (CI smoke run)")
    ap.add_argument("--out", default=None, help="results folder (default benchmarks/results)")
    ap.add_argument("--devices", nargs="+", default=None)
    ap.add_argument("--resolutions", nargs="+", type=int, default=None)
    ap.add_argument("--naive", action="store_true", help="also time the numpy reference (slow)")
    ap.add_argument("--name", default="encode")
    ap.add_argument("--no-bvh", action="store_true", help="skip the BVH intersection variant")
    ap.add_argument("--cpu-max-res", type=int, default=None, help="skip Warp-CPU runs above this resolution")
    args = ap.parse_args(argv)
    devices = args.devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    resolutions = args.resolutions or ([64, 128] if args.quick else [256, 512, 1024])
    meshes = pick_meshes(args.quick)
    rows, compile_s = [], {}
    for dev_name in devices:
        dev = torch.device(dev_name)
        v, f = load_mesh(meshes[0][1])
        t0 = time.perf_counter()
        bdf_warp.encode(torch.from_numpy(v).to(dev), torch.from_numpy(f).to(dev), resolution=32)
        torch.cuda.synchronize() if dev.type == "cuda" else None
        compile_s[dev_name] = time.perf_counter() - t0     # first call: module load/compile
    for tier, path in meshes:
        v_np, f_np = load_mesh(path)
        for R in resolutions:
            row = {"mesh": os.path.basename(path), "tier": tier, "faces": int(len(f_np)), "resolution": R}
            for dev_name in devices:
                dev = torch.device(dev_name)
                if dev.type == "cpu" and args.cpu_max_res and R > args.cpu_max_res:
                    continue
                v = torch.from_numpy(v_np).to(dev)
                f = torch.from_numpy(f_np).to(dev)
                big = dev.type == "cpu" and len(f_np) * R > 30_000 * 1024
                reps = 1 if big else (3 if dev.type == "cpu" else 10)
                t = time_call(lambda: bdf_warp.encode(v, f, resolution=R), dev, repeats=reps)
                stages = {}
                grid = bdf_warp.encode(v, f, resolution=R, timings=stages)
                row[dev_name] = {**t, "stages": stages, "voxels": len(grid), "crossings": grid.report["crossings"]}
                if not args.no_bvh:
                    tb = time_call(lambda: bdf_warp.encode(v, f, resolution=R, method="bvh"), dev, repeats=reps)
                    sb = {}
                    bdf_warp.encode(v, f, resolution=R, method="bvh", timings=sb)
                    row[dev_name]["bvh"] = {**tb, "stages": sb}
                print(f"{tier:>10} R={R:<5} {dev_name:<5} {t['median_s'] * 1e3:9.2f} ms  voxels={len(grid)}"
                      + ("" if args.no_bvh else f"  bvh {row[dev_name]['bvh']['median_s'] * 1e3:9.2f} ms"), flush=True)
            if args.naive:
                from bdf_warp import _naive
                aabb = bdf_warp.encoder.default_aabb(v_np.min(0), v_np.max(0), R)
                t0 = time.perf_counter()
                _naive.encode_naive(v_np, f_np, R, aabb)
                row["numpy_reference_s"] = time.perf_counter() - t0
                print(f"{'':>10} numpy reference {row['numpy_reference_s']:.2f} s", flush=True)
            if any(d in row for d in devices):
                rows.append(row)
    payload = {"machine": machine_info(), "compile_first_call_s": compile_s, "rows": rows,
               "command": "python -m benchmarks.bench_encode " + " ".join(argv or [])}
    cols = [f"{d} ms" for d in devices] + ([] if args.no_bvh else [f"{d} bvh ms" for d in devices])
    md = ["| mesh | faces | R | voxels | " + " | ".join(cols) +
          (" | CPU/CUDA |" if "cuda" in devices and "cpu" in devices else " |") +
          (" numpy ref s | ref/fastest |" if args.naive else "")]
    md.append("|" + "---|" * (md[0].count("|") - 1))
    for r in rows:
        first = next(d for d in devices if d in r)
        cells = [r["mesh"], str(r["faces"]), str(r["resolution"]), str(r[first]["voxels"])]
        def ms(d, bvh=False):
            if d not in r:
                return "-"
            return f"{(r[d]['bvh'] if bvh else r[d])['median_s'] * 1e3:.2f}"
        cells += [ms(d) for d in devices]
        if not args.no_bvh:
            cells += [ms(d, True) for d in devices]
        if "cuda" in devices and "cpu" in devices:
            cells.append(f"{r['cpu']['median_s'] / r['cuda']['median_s']:.0f}x" if "cpu" in r else "-")
        if args.naive:
            best = min(r[d]["median_s"] for d in devices if d in r)
            cells += [f"{r['numpy_reference_s']:.2f}", f"{r['numpy_reference_s'] / best:.0f}x"]
        md.append("| " + " | ".join(cells) + " |")
    info = payload["machine"]
    header = (f"# Encode benchmark\n\nMachine: {info.get('gpu', 'no GPU')}, {info.get('cpu_count')} CPU cores; "
              f"warp {info['warp']}, torch {info['torch']}. First-call compile/load: "
              + ", ".join(f"{k} {v:.2f} s" for k, v in compile_s.items()) + "\n\n")
    path = write_results(args.name, payload, header + "\n".join(md) + "\n", args.out)
    print(header + "\n".join(md))
    print("wrote", path)


if __name__ == "__main__":
    main()
