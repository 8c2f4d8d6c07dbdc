"""Grids per second of ``decode_batch`` against a loop of ``decode`` over the same grids.

    python -m benchmarks.decode_batch_throughput --device cuda --pack meshes_lowmid.npz --res 512 \
        --batches 8 32 --out decode_batch_h100.json

The grids are the fewest-face meshes of the pack (the bundled assets without one), cycled to fill
each batch, exact and with BDF noise (sigma 0.05, decoded with the model options, as a VAE's
output is). ``--category low`` keeps the meshes that ``INDEX.tsv`` (``--index``) calls low-poly, as the
issue's target states it ("32 low-poly grids"); without it the batch cycles every low/mid mesh. Each row: ``grids_per_s`` (batch) and ``loop_grids_per_s`` (one ``decode`` a grid),
the median of ``--repeats`` after a warm-up, the host syncs and the ``wp.launch`` kernel launches of
one call of each, and
``identical``: the samples whose batched mesh equals ``decode``'s bit for bit; ``stage_ms_batch``: the
batched pass's stage times. ``--kernels N`` (CUDA) adds a kernel profile of one batched call
(``decode_stage_profile.kernel_profile``: GPU busy time against wall time, the N costliest kernels);
``--host`` a cProfile of one batched call (``profile_codec.host_profile``: where the host's time goes,
the pass's own steps by cumulative time).
Writes ``{"gpu": ..., "rows": [...]}`` after every row.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import torch

import bdf_warp
from bdf_warp.evaluate import add_bdf_noise
from benchmarks.common import MESHES, machine_info, sync
from benchmarks.decode_latency import count_syncs, mesh_sources



def timed(fn, device, repeats: int) -> float:
    fn()                                   # warm-up: kernels compiled and loaded
    times = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def categories(index) -> dict:
    """{file: category} of an ``INDEX.tsv`` (its fourth column)."""
    out = {}
    for line in open(index).read().splitlines()[1:]:
        cols = line.split("\t")
        if len(cols) > 3:
            out[cols[0]] = cols[3]
    return out


def same(a, b) -> bool:
    return torch.equal(a.vertices, b.vertices) and torch.equal(a.triangles, b.triangles) and torch.equal(a.quads, b.quads)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--pack", help="a mesh pack of the low/mid meshes (default: the bundled assets)")
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--batches", type=int, nargs="+", default=[8, 32])
    ap.add_argument("--meshes", type=int, default=32, help="distinct meshes, fewest faces first")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--category", help="only the meshes INDEX.tsv puts in this category (e.g. low)")
    ap.add_argument("--index", default=str(MESHES / "INDEX.tsv"), help="the INDEX.tsv --category reads")
    ap.add_argument("--kernels", type=int, default=0, metavar="N",
                    help="CUDA: a kernel profile of one batched call, its N costliest kernels")
    ap.add_argument("--host", action="store_true", help="a cProfile of one batched call")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    sources = sorted(mesh_sources(args.pack), key=lambda s: s[2].shape[0])
    if args.pack:
        sources = [s for s in sources if not s[0].startswith("assets/")] or sources
    if args.category:
        cat = categories(args.index)
        sources = [s for s in sources if cat.get(s[0]) == args.category]
        if not sources:
            raise ValueError(f"no mesh of category {args.category!r} in {args.index} and the pack")
    sources = sources[:args.meshes]
    exact = [bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=args.res)
             for _, v, f in sources]
    from bdf_warp.models.vae import MODEL_DECODE_OPTIONS
    kinds = {"exact": (exact, None),
             "noisy0.05_model_options": ([add_bdf_noise(g, 0.05, seed=0).to(device) for g in exact],
                                         MODEL_DECODE_OPTIONS)}
    rows = []
    payload = {"gpu": machine_info().get("gpu") if device.type == "cuda" else None, "device": device.type,
               "command": "python -m benchmarks.decode_batch_throughput " + " ".join(argv if argv is not None else sys.argv[1:]),
               "category": args.category,
               "meshes": [(n, int(f.shape[0])) for n, _, f in sources], "model_options": kinds[
                   "noisy0.05_model_options"][1], "rows": rows}
    for kind, (pool, opts) in kinds.items():
        for B in args.batches:
            grids = [pool[i % len(pool)] for i in range(B)]
            t_batch = timed(lambda: bdf_warp.decode_batch(grids, opts), device, args.repeats)
            t_loop = timed(lambda: [bdf_warp.decode(g, opts) for g in grids], device, args.repeats)
            batched = bdf_warp.decode_batch(grids, opts)
            alone = [bdf_warp.decode(g, opts) for g in grids]
            row = {"kind": kind, "batch": B, "res": args.res, "grids_per_s": B / t_batch, "loop_grids_per_s": B / t_loop,
                   "speedup": t_loop / t_batch, "ms_batch": 1e3 * t_batch, "ms_loop": 1e3 * t_loop,
                   **{f"{k}_batch": n for k, n in count_syncs(lambda: bdf_warp.decode_batch(grids, opts), device).items()},
                   **{f"{k}_loop": n for k, n in count_syncs(lambda: [bdf_warp.decode(g, opts) for g in grids],
                                                             device).items()},
                   "passes": batched[0].report["batch"]["passes"],
                   "identical": sum(same(a, b) for a, b in zip(alone, batched)),
                   "faces_out": sum(int(m.report["faces"]) for m in batched),
                   "stage_ms_batch": {k: 1e3 * float(t) for k, t in batched[0].report["batch"]["times"].items()}}
            if args.kernels:
                from benchmarks.decode_stage_profile import kernel_profile
                row["kernel_profile"] = kernel_profile(lambda: bdf_warp.decode_batch(grids, opts), args.kernels)
            if args.host:
                from benchmarks.profile_codec import host_profile
                row["host_profile"] = host_profile(lambda: bdf_warp.decode_batch(grids, opts), device)
            rows.append(row)
            with open(args.out, "w") as fh:
                json.dump(payload, fh, indent=1)
            print(f"{kind} B={B} @{args.res}: {row['grids_per_s']:.1f} grids/s batched, {row['loop_grids_per_s']:.1f} "
                  f"looped ({row['speedup']:.2f}x), syncs {row['syncs_batch']} vs {row['syncs_loop']}, launches "
                  f"{row['launches_batch']} vs {row['launches_loop']}, "
                  f"identical {row['identical']}/{B}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
