"""Why a low-poly asset decodes slower than a dense scan: per-stage decode time beside the work
each stage does (nodes, seeds, flood rounds, samples per seed) and the launches and host reads.

    python -m benchmarks.decode_stage_profile [--meshes quat_spaceship_Challenger.glb ...] [--pack PACK]
        [--res 512 1024] [--device cpu|cuda] [--kernels N] [--out benchmarks/results]

Each decode runs twice (the second is reported; Warp's kernels are compiled by then). Launches
and host reads (``wp.array.numpy``) are counted in a third call. The flood fill is a sequence
of relaxation rounds, so its time grows with the rounds it needs, which grow with how many
dual-graph nodes lie between a region's seed and its far edge; a large flat face of a low-poly
asset covers many voxels per vertex. Writes ``decode_stage_profile_<device>.{json,md}``.

``--kernels N`` (CUDA): one more decode under ``torch.profiler`` (CUPTI sees Warp's kernels too) lists the
N kernels with the most GPU time and the GPU's busy share of the wall time: a decode whose kernels keep the
GPU busy a small part of its wall time is bound by launches and host reads, one whose time sits in a few
kernels is bound by their work.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import torch

import bdf_warp
from benchmarks.common import MESHES, counted, host_read_sites, load_mesh, machine_info, sync, write_results

DEFAULT_MESHES = ["quat_spaceship_Challenger.glb", "quat_spaceship_Bob.glb", "c3d_nefertiti.obj"]


def _meshes(names, pack: str | None):
    """(name, vertices, faces) of each name found in ../shared/meshes, or in ``pack`` and the bundled assets."""
    if pack:
        from benchmarks.decode_latency import mesh_sources
        found = {n: (v, f) for n, v, f in mesh_sources(pack) if n in names}
    for name in names:
        if pack and name not in found:
            print(f"skipping {name}: not in {pack} nor the bundled assets", file=sys.stderr)
        elif pack:
            yield (name, *found[name])
        elif not (MESHES / name).exists():
            print(f"skipping {name}: not in {MESHES}", file=sys.stderr)
        else:
            yield (name, *load_mesh(MESHES / name))


def kernel_profile(fn, top: int) -> dict:
    """GPU time by kernel of one call of ``fn`` (CUDA only): {"wall_s", "busy_s", "kernels": [{"name",
    "calls", "gpu_s"}, ...] (the ``top`` with the most GPU time)}. busy_s sums every kernel's and copy's time."""
    from torch.profiler import ProfilerActivity, profile
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        t0 = time.perf_counter()
        fn()
        torch.cuda.synchronize()
        wall = time.perf_counter() - t0
    acc = {}
    for e in prof.key_averages():
        us = getattr(e, "device_time_total", None)
        us = e.cuda_time_total if us is None else us
        if us > 0:
            acc[e.key] = (acc.get(e.key, (0, 0.0))[0] + e.count, acc.get(e.key, (0, 0.0))[1] + us * 1e-6)
    ranked = sorted(acc.items(), key=lambda kv: -kv[1][1])
    return {"wall_s": wall, "busy_s": sum(t for _, t in acc.values()),
            "kernels": [{"name": k, "calls": n, "gpu_s": t} for k, (n, t) in ranked[:top]]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", nargs="+", default=DEFAULT_MESHES)
    ap.add_argument("--pack", help="take --meshes by name from this mesh pack (and the bundled assets, as "
                    "assets/NAME) instead of ../shared/meshes")
    ap.add_argument("--res", type=int, nargs="+", default=[512, 1024])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--out", default=None)
    ap.add_argument("--kernels", type=int, default=0, metavar="N",
                    help="CUDA: list the N kernels with the most GPU time per decode (torch.profiler)")
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    if args.kernels and device.type != "cuda":
        raise ValueError("--kernels needs --device cuda (it reads CUDA kernel times)")
    rows = []
    for name, v, f in _meshes(args.meshes, args.pack):
        vt, ft = torch.from_numpy(v).to(device), torch.from_numpy(f).to(device)
        for res in args.res:
            grid = bdf_warp.encode(vt, ft, resolution=res)
            bdf_warp.decode(grid)
            sync(device)
            t0 = time.perf_counter()
            mesh = bdf_warp.decode(grid)
            sync(device)
            wall = time.perf_counter() - t0
            c = counted(lambda: bdf_warp.decode(grid))
            sites = host_read_sites(lambda: bdf_warp.decode(grid))
            rep = mesh.report
            times = rep["times"]
            row = {"mesh": name, "faces": int(f.shape[0]), "res": res, "voxels": len(grid), "nodes": rep["nodes"],
                   "seeds": rep["seeds"], "nodes_per_seed": rep["nodes"] / max(rep["seeds"], 1),
                   "flood_rounds": rep["iterations"], "relaxations": rep["relaxations"], "wall_s": wall,
                   "launches": c["launches"], "host_reads": c["host_reads"],
                   "times_s": {k: float(x) for k, x in times.items()}, "host_read_sites": sites}
            if args.kernels:
                row["kernel_profile"] = kernel_profile(lambda: bdf_warp.decode(grid), args.kernels)
            rows.append(row)
            top = sorted(times.items(), key=lambda kv: -kv[1])[:3]
            print(f"{name} @{res}: {wall * 1e3:.0f} ms, {row['nodes']} nodes, {row['nodes_per_seed']:.0f} nodes/seed, "
                  f"{row['flood_rounds']} flood rounds, {c['launches']} launches, {c['host_reads']} host reads; "
                  + ", ".join(f"{k} {x * 1e3:.0f} ms" for k, x in top), file=sys.stderr)
    stages = list(rows[0]["times_s"]) if rows else []
    info = machine_info()
    card = info.get("gpu") if device.type == "cuda" else f"{info.get('cpu')} x{info.get('cpu_count')}"
    md = [f"# Decode time by stage against the work it does ({device.type}: {card})", "",
          f"    python -m benchmarks.decode_stage_profile "
          + (f"--pack {os.path.basename(args.pack)} " if args.pack else "") + f"--meshes {' '.join(args.meshes)} "
          f"--res {' '.join(map(str, args.res))} --device {device.type}"
          + (f" --kernels {args.kernels}" if args.kernels else ""), "",
          "| mesh | faces | R | nodes | nodes/seed | flood rounds | launches | host reads | decode ms | "
          + " | ".join(f"{s} ms" for s in stages) + " |",
          "|" + "---|" * (9 + len(stages))]
    for r in rows:
        md.append(f"| {r['mesh']} | {r['faces']} | {r['res']} | {r['nodes']:,} | {r['nodes_per_seed']:.0f} | "
                  f"{r['flood_rounds']} | {r['launches']} | {r['host_reads']} | {r['wall_s'] * 1e3:.0f} | "
                  + " | ".join(f"{r['times_s'].get(s, 0.0) * 1e3:.0f}" for s in stages) + " |")
    if rows:      # where one decode reads back to the host (each read a sync on CUDA), for the first row
        r = rows[0]
        md += ["", f"Where the host reads of {r['mesh']} @{r['res']} are (`benchmarks.common.host_read_sites`; "
               "every row's are in the JSON):", "", "| reads | where |", "|---|---|"]
        md += [f"| {n} | `{k}` |" for k, n in r["host_read_sites"].items()]
    for r in rows:      # where the GPU time goes (--kernels)
        kp = r.get("kernel_profile")
        if not kp:
            continue
        md += ["", f"### {r['mesh']} @{r['res']}: GPU busy {kp['busy_s'] * 1e3:.1f} ms of {kp['wall_s'] * 1e3:.1f} ms "
               f"wall under the profiler ({kp['busy_s'] / max(kp['wall_s'], 1e-12):.0%})", "",
               "| kernel | calls | GPU ms | share of busy |", "|---|---|---|---|"]
        md += [f"| `{k['name'][:90]}` | {k['calls']} | {k['gpu_s'] * 1e3:.2f} | {k['gpu_s'] / max(kp['busy_s'], 1e-12):.0%} |"
               for k in kp["kernels"]]
    payload = {"benchmark": "decode_stage_profile", "device": device.type, "rows": rows, "machine": info}
    path = write_results(f"decode_stage_profile_{device.type}", payload, "\n".join(md) + "\n", args.out)
    print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
