"""Decoder benchmark: per-stage and total decode time, the SSSP against scipy's Dijkstra, and the
delta-stepping schedule (iterations, relaxations per node) for several bucket widths Δ, and
1-hop NMS against the torch scatter_reduce version a user would write (same graph, same seeds).

    python -m benchmarks.bench_decode [--devices cpu cuda] [--res 256 512] [--meshes fox c3d_cow.obj]
        [--repeats 3] [--out DIR]

Meshes: bundled names (fox, flag, ...) or files under ../shared/meshes. Timings are medians after
one warm-up run (kernel compilation excluded; the first-call time is reported separately).
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import warp as wp

import bdf_warp
from bdf_warp._naive_decode import face_scores, flood_fill_naive, vertex_fscore
from bdf_warp.decoder import DEFAULTS, decode, decode_stages
from bdf_warp.kernels import seeds as K_seeds
from bdf_warp.kernels import sssp as K_sssp

from .common import MESHES, RESULTS, load_mesh, machine_info, sync, time_call


def mesh_arrays(name: str):
    from bdf_warp import assets
    if name in assets.BUNDLED:
        return load_mesh(assets.path(name))
    return load_mesh(MESHES / name)


def bench_one(name, res, device, repeats, options=None):
    options = options or {}
    v, f = mesh_arrays(name)
    g = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=res)
    t0 = time.perf_counter()
    m = decode(g, **options)
    sync(device)
    first = time.perf_counter() - t0
    total = time_call(lambda: decode(g, **options), device, repeats)
    m = decode(g, **options)
    h = float(g.voxel_size.max())
    fs = face_scores(v, f, m.vertices.cpu().numpy(), m.triangles.cpu().numpy(), m.quads.cpu().numpy(), h)
    row = dict(mesh=name, faces=int(len(f)), resolution=res, device=str(device), options=options, nodes=m.report["nodes"],
               seeds=m.report["seeds"], first_call_s=first, decode=total, stages=m.report["times"],
               iterations=m.report["iterations"], relaxations_per_node=m.report["relaxations"] / max(m.report["nodes"], 1),
               recall=fs["recall"], precision=fs["precision"],
               f1=vertex_fscore(v, m.vertices.cpu().numpy(), h), f05=vertex_fscore(v, m.vertices.cpu().numpy(), h / 2))
    # SSSP alone, per delta, on the same graph; scipy on the CPU as the baseline
    st = decode_stages(g, dict(DEFAULTS))
    gr, nq, ns = st["graph"], st["nq"], st["ns"]
    deltas = {}
    for delta in (math.inf, 1.0, 0.1, 0.01):
        def run():
            return K_sssp.flood_fill(gr["row"], gr["col"], st["weights"], st["seeds"]["seeds"], nq, ns, delta=delta)
        r = run()
        t = time_call(run, device, repeats)
        deltas[str(delta)] = dict(time=t, iterations=r["iterations"], relaxations_per_node=r["relaxations"] / nq,
                                  graph=r["graph"])
    rowp = gr["row"].numpy()
    col = gr["col"].numpy()[:gr["ne"]]
    e = np.stack([np.repeat(np.arange(nq), np.diff(rowp)), col], 1)
    e = e[e[:, 0] < e[:, 1]]
    fv = st["f_flood"].numpy()[:nq]
    seeds = st["seeds"]["seeds"].numpy()[:ns]
    t0 = time.perf_counter()
    flood_fill_naive(nq, e, fv, seeds, DEFAULTS["alpha"])
    scipy_s = time.perf_counter() - t0
    row.update(sssp=deltas, scipy_dijkstra_s=scipy_s,
               sssp_speedup_vs_scipy=scipy_s / deltas[str(math.inf)]["time"]["median_s"])
    row.update(nms_baseline(st, device, repeats))
    return row


def nms_torch_scatter(src: torch.Tensor, col: torch.Tensor, f: torch.Tensor, threshold: float) -> torch.Tensor:
    """The 1-hop NMS a user would write with torch scatter ops over the edge list (src, col):
    seeds = nodes above the threshold that beat every neighbour (ties to the smaller node id)."""
    n = f.shape[0]
    # order key (f, then smaller id), as the Warp kernels pack it: float bits of max(f, 0) << 32 | ~id
    ids = torch.arange(n, device=f.device, dtype=torch.int64)
    key = (f.clamp_min(0).view(torch.int32).long() << 32) | (0xFFFFFFFF - ids)
    best = key.scatter_reduce(0, src, key[col], reduce="amax", include_self=True)
    return torch.nonzero((key == best) & (f >= threshold)).flatten()


def nms_baseline(st: dict, device: torch.device, repeats: int) -> dict:
    """1-hop NMS: torch scatter baseline vs the Warp kernel (``find_seeds`` with k = 1), same graph."""
    gr, nq = st["graph"], st["nq"]
    thr = DEFAULTS["threshold"]
    # zero-copy torch views of the Warp arrays (CPU or CUDA); the edge list is built outside the
    # timing, as the dual graph is outside the Warp kernel's
    row_ptr = wp.to_torch(gr["row"]).long()
    col = wp.to_torch(gr["col"])[:gr["ne"]].long()
    f = wp.to_torch(st["f_nms"])[:nq]
    src = torch.repeat_interleave(torch.arange(nq, device=f.device), row_ptr[1:] - row_ptr[:-1])
    t_torch = time_call(lambda: nms_torch_scatter(src, col, f, thr), device, repeats)
    t_warp = time_call(lambda: K_seeds.find_seeds(st["f_nms"], gr["row"], gr["col"], nq, 1, thr), device, repeats)
    ref = nms_torch_scatter(src, col, f, thr).cpu().numpy()
    s = K_seeds.find_seeds(st["f_nms"], gr["row"], gr["col"], nq, 1, thr)
    got = np.sort(s["seeds"].numpy()[:s["ns"]])
    return dict(nms_torch_scatter_s=t_torch["median_s"], nms_warp_1hop_s=t_warp["median_s"],
                nms_speedup_vs_torch=t_torch["median_s"] / t_warp["median_s"],
                nms_seeds_equal=bool(np.array_equal(np.sort(ref), got)))


def write_tables(rows: list, out: Path, tag: str) -> None:
    """decode_<tag>.json (machine + rows) and decode_<tag>.md."""
    out.mkdir(parents=True, exist_ok=True)
    (out / f"decode_{tag}.json").write_text(json.dumps(dict(machine=machine_info(), rows=rows), indent=1))
    md = ["| mesh | R | device | nodes | seeds | decode ms | SSSP ms | scipy ms | SSSP vs scipy | NMS torch ms | NMS Warp ms "
          "| NMS vs torch | iterations | relax/node | recall | precision |", "|" + "---|" * 16]
    for r in rows:
        md.append(f"| {r['mesh']} | {r['resolution']} | {r['device']} | {r['nodes']} | {r['seeds']} | "
                  f"{r['decode']['median_s'] * 1e3:.2f} | {r['sssp']['inf']['time']['median_s'] * 1e3:.2f} | "
                  f"{r['scipy_dijkstra_s'] * 1e3:.0f} | {r['sssp_speedup_vs_scipy']:.0f}x | "
                  f"{r['nms_torch_scatter_s'] * 1e3:.2f} | {r['nms_warp_1hop_s'] * 1e3:.2f} | "
                  f"{r['nms_speedup_vs_torch']:.1f}x | {r['iterations']} | {r['relaxations_per_node']:.2f} | "
                  f"{r['recall']:.3f} | {r['precision']:.3f} |")
    (out / f"decode_{tag}.md").write_text("\n".join(md) + "\n")



def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--devices", nargs="+", default=["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    ap.add_argument("--res", nargs="+", type=int, default=[256, 512])
    ap.add_argument("--meshes", nargs="+", default=["fox"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(RESULTS))
    ap.add_argument("--cpu-max-res", type=int, default=None, help="skip Warp-CPU runs above this resolution")
    ap.add_argument("--options", default="{}", help="decode options as JSON, e.g. '{\"refit_min_samples\": 0}'")
    ap.add_argument("--tag", default=None, help="results files decode_<tag>.json/.md (default: cpu or cuda)")
    a = ap.parse_args(argv)
    options = json.loads(a.options)
    rows = []
    tag = a.tag or ("cuda" if any(d.startswith("cuda") for d in a.devices) else "cpu")
    for name in a.meshes:
        for res in a.res:
            for dev in a.devices:
                if dev == "cpu" and a.cpu_max_res is not None and res > a.cpu_max_res:
                    continue
                r = bench_one(name, res, torch.device(dev), a.repeats, options)
                rows.append(r)
                print(f"{name:24s} R={res:5d} {dev:5s} nodes={r['nodes']:8d} decode={r['decode']['median_s']*1e3:9.2f} ms "
                      f"sssp(inf)={r['sssp']['inf']['time']['median_s']*1e3:8.2f} ms scipy={r['scipy_dijkstra_s']*1e3:8.1f} ms "
                      f"x{r['sssp_speedup_vs_scipy']:.0f} nms torch/warp x{r['nms_speedup_vs_torch']:.1f}"
                      f"{'' if r['nms_seeds_equal'] else ' (seeds differ!)'} it={r['iterations']} rec={r['recall']:.3f} prec={r['precision']:.3f}",
                      flush=True)
                write_tables(rows, Path(a.out), tag)     # after every row: a timeout keeps what ran


if __name__ == "__main__":
    main()
