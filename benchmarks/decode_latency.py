"""Decode latency per mesh, with the host syncs one decode makes: the bundled assets and the
low/mid meshes of ``../shared/meshes`` (or a mesh pack of them), at 512^3 and 1024^3.

    python -m benchmarks.decode_latency --device cuda [--pack meshes_lowmid.npz] [--res 512 1024]
        [--repeats 5] [--before decode_latency_h100_before.json] --out decode_latency_h100.json

``ms`` is the median wall time of ``bdf_warp.decode`` (host clock, the device synchronised before and
after: what a caller waits for) after one warm-up decode. ``syncs`` counts the host reads one decode
makes: Warp's ``array.numpy`` plus, on CUDA, the syncs torch reports (``set_sync_debug_mode``);
``launches`` counts Warp's kernel launches and filled allocations (a memset each on CUDA).
``--before`` puts an earlier file's ``ms`` / ``syncs`` / ``launches`` beside each row (``before_ms``,
``before_syncs``, ``before_launches``). Writes ``{"gpu": ..., "rows": [{"mesh", "faces", "res", "ms", "syncs", ...}]}``.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import warnings

import numpy as np
import torch

import bdf_warp
from benchmarks.common import MESHES, counted, load_mesh, machine_info, sync

BUNDLED = ("fox", "spaceship_bob", "block_coin", "flag")


def mesh_sources(pack: str | None):
    """(name, vertices (V, 3) float32, faces (F, 3) int64) of the bundled assets and the low/mid meshes."""
    from bdf_warp import assets
    for n in BUNDLED:
        v, f = load_mesh(assets.path(n))
        yield f"assets/{n}", v, f
    if pack:
        from bdf_warp.meshpack import MeshPack
        p = MeshPack(pack)
        for i, name in enumerate(p.names):
            v, f = p.mesh(i)
            yield name, np.asarray(v, np.float32), np.asarray(f, np.int64)
        return
    index = MESHES / "INDEX.tsv"
    if not index.exists():
        print(f"no {index}: the bundled assets only", file=sys.stderr)
        return
    for line in index.read_text().splitlines()[1:]:
        cols = line.split("\t")
        if len(cols) > 3 and cols[3] in ("low", "mid"):
            v, f = load_mesh(MESHES / cols[0])
            yield cols[0], v, f


def count_syncs(fn, device: torch.device) -> dict:
    """Of one ``fn()``: ``syncs``, the host reads (Warp's array.numpy, plus torch's syncs on
    CUDA), ``launches``, Warp's kernel launches plus its filled allocations, and ``allocations``
    (``counted``)."""
    if device.type != "cuda":
        c = counted(fn)
        return {"syncs": c["host_reads"], "launches": c["launches"] + c["fills"], "allocations": c["allocations"]}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            c = counted(fn)
        finally:
            torch.cuda.set_sync_debug_mode(0)
    torch_syncs = sum("synchroniz" in str(w.message) for w in caught)
    return {"syncs": c["host_reads"] + torch_syncs, "launches": c["launches"] + c["fills"],
            "allocations": c["allocations"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--pack", help="a mesh pack of the low/mid meshes (default: read ../shared/meshes)")
    ap.add_argument("--res", type=int, nargs="+", default=[512, 1024])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--limit", type=int, help="the first N meshes only")
    ap.add_argument("--before", help="an earlier output whose ms / syncs go beside each row")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    before = {}
    if args.before:
        for r in json.load(open(args.before))["rows"]:
            before[(r["mesh"], r["res"])] = r
    rows = []
    info = machine_info()
    payload = {"gpu": info.get("gpu") if device.type == "cuda" else None, "device": device.type,
               "command": "python -m benchmarks.decode_latency " + " ".join(argv if argv is not None else sys.argv[1:]),
               "rows": rows, "machine": info}

    def write():        # after every row: a run cut off by a time limit keeps what it measured
        with open(args.out, "w") as fh:
            json.dump(payload, fh, indent=1)

    for k, (name, v, f) in enumerate(mesh_sources(args.pack)):
        if args.limit is not None and k >= args.limit:
            break
        vt, ft = torch.from_numpy(v).to(device), torch.from_numpy(f).to(device)
        for res in args.res:
            grid = bdf_warp.encode(vt, ft, resolution=res)
            mesh = bdf_warp.decode(grid)            # warm-up: kernels compiled and loaded
            times = []
            for _ in range(args.repeats):
                sync(device)
                t0 = time.perf_counter()
                mesh = bdf_warp.decode(grid)
                sync(device)
                times.append(time.perf_counter() - t0)
            rep = mesh.report
            row = {"mesh": name, "faces": int(f.shape[0]), "res": res, "ms": 1e3 * statistics.median(times),
                   **count_syncs(lambda: bdf_warp.decode(grid), device),
                   "min_ms": 1e3 * min(times), "voxels": len(grid), "nodes": int(rep["nodes"]),
                   "seeds": int(rep["seeds"]), "faces_out": int(rep["faces"]),
                   "stage_ms": {s: 1e3 * float(x) for s, x in rep["times"].items()}}
            if (name, res) in before:
                b = before[(name, res)]
                row["before_ms"], row["before_syncs"] = b["ms"], b["syncs"]
                if "launches" in b:
                    row["before_launches"] = b["launches"]
            rows.append(row)
            write()
            top = sorted(row["stage_ms"].items(), key=lambda kv: -kv[1])[:3]
            print(f"{name} @{res}: {row['ms']:.1f} ms, {row['syncs']} syncs, {row['launches']} launches, {row['nodes'] / max(row['seeds'], 1):.0f} "
                  f"nodes/seed; " + ", ".join(f"{s} {x:.1f}" for s, x in top), file=sys.stderr, flush=True)
    write()
    worst = max(rows, key=lambda r: r["ms"]) if rows else None
    if worst:
        print(f"wrote {args.out}: {len(rows)} rows, slowest {worst['mesh']} @{worst['res']} {worst['ms']:.1f} ms",
              file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
