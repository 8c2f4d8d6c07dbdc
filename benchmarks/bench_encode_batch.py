"""Batched encode throughput: ``encode_batch`` + ``collate`` against the per-mesh loop, same run.

    python -m benchmarks.bench_encode_batch [--device cpu|cuda] [--res 512] [--batches 8,32,64]
        [--meshes 64] [--repeats 3] [--out benchmarks/results]

Meshes: low-poly artist meshes (``../shared/corpus`` train split, at most 10k faces, every
k-th file in name order so that the draw is fixed), welded and normalised into TRELLIS.2's cube
``[-0.5, 0.5]^3``; ``--pack`` reads them from a ``bdf_warp.meshpack`` file instead (the GPU
machine gets the corpus that way); without either the bundled assets are repeated. For each batch size
the batch is timed both ways (median of ``--repeats`` after one warm-up):

- loop: ``collate([encode(v, f) for v, f in batch])``;
- batch: ``collate(encode_batch(batch))``.

Both give bit-identical SparseBatches (checked here on every batch). Also counted: Warp
kernel launches and Warp host reads (``wp.array.numpy``) per batch; torch's own size reads
(``int(tensor)``, ``.tolist()``) are not counted. Writes ``encode_batch_<device>_<res>.{json,md}``.
"""
from __future__ import annotations

import argparse
import csv
import os
import sys

import torch

import bdf_warp
from bdf_warp.data import collate
from bdf_warp.testing import SHARED
from benchmarks.common import counted, load_mesh, machine_info, sync, time_call, write_results

CORPUS = SHARED / "corpus" / "quaternius"
MAX_FACES = 10_000
TRELLIS = torch.tensor([[-0.5] * 3, [0.5] * 3])


def corpus_meshes(n: int, pack: str | None = None) -> tuple[list, str]:
    """``n`` train-split meshes with at most MAX_FACES faces, or the bundled assets repeated."""
    if pack:
        from bdf_warp.encoder import normalize
        from bdf_warp.meshpack import MeshPack
        mp = MeshPack(pack)
        keep = [i for i in range(len(mp)) if mp.mesh(i)[1].shape[0] <= MAX_FACES]
        step = max(len(keep) // n, 1)
        out = []
        for i in keep[::step][:n]:
            v, f = mp.mesh(i)
            out.append((normalize(v).astype("float32"), f.astype("int64")))
        return out, f"mesh pack {os.path.basename(pack)}, <= {MAX_FACES} faces"
    index = CORPUS / "INDEX.tsv"
    if index.exists():
        with open(index) as fh:
            rows = [r for r in csv.DictReader(fh, delimiter="\t")
                    if r["split"] == "train" and int(r["faces"]) <= MAX_FACES]
        rows.sort(key=lambda r: r["file"])
        step = max(len(rows) // n, 1)
        pick = rows[::step][:n]
        return [load_mesh(CORPUS / r["file"]) for r in pick], f"corpus train split, <= {MAX_FACES} faces"
    from bdf_warp import assets
    base = [load_mesh(assets.path(a)) for a in ("fox", "spaceship_bob", "block_coin", "flag")]
    return [base[i % len(base)] for i in range(n)], "bundled assets, repeated"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--batches", default="8,32,64")
    ap.add_argument("--meshes", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None)
    ap.add_argument("--pack", default=None, help="a bdf_warp.meshpack file to draw the meshes from")
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    sizes = [int(x) for x in args.batches.split(",")]
    meshes, source = corpus_meshes(max(args.meshes, max(sizes)), args.pack)
    tensors = [(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device)) for v, f in meshes]
    faces = sorted(int(f.shape[0]) for _v, f in meshes)
    print(f"{len(meshes)} meshes ({source}), faces median {faces[len(faces) // 2]}, max {faces[-1]}; "
          f"R={args.res} on {device}", file=sys.stderr)
    rows = []
    for bs in sizes:
        batch = tensors[:bs]

        def loop():
            return collate([bdf_warp.encode(v, f, resolution=args.res, aabb=TRELLIS, device=device) for v, f in batch])

        def batched():
            return collate(bdf_warp.encode_batch(batch, args.res, aabb=TRELLIS, device=device))

        a, b = loop(), batched()
        identical = torch.equal(a.coords, b.coords) and torch.equal(a.features, b.features) and a.counts == b.counts
        t_loop = time_call(loop, device, args.repeats)
        t_batch = time_call(batched, device, args.repeats)
        sync(device)
        c_loop, c_batch = counted(loop), counted(batched)
        row = {"batch": bs, "voxels": int(b.num_voxels), "identical": bool(identical),
               "loop_s": t_loop["median_s"], "batch_s": t_batch["median_s"],
               "loop_meshes_per_s": bs / t_loop["median_s"], "batch_meshes_per_s": bs / t_batch["median_s"],
               "speedup": t_loop["median_s"] / t_batch["median_s"],
               "loop_launches": c_loop["launches"], "batch_launches": c_batch["launches"],
               "loop_host_reads": c_loop["host_reads"], "batch_host_reads": c_batch["host_reads"]}
        rows.append(row)
        print(f"batch {bs:4d}: loop {row['loop_meshes_per_s']:8.1f} meshes/s, batch {row['batch_meshes_per_s']:8.1f} "
              f"meshes/s (x{row['speedup']:.2f}); launches {row['loop_launches']} -> {row['batch_launches']}; "
              f"identical {identical}", file=sys.stderr)
    info = machine_info()
    card = info.get("gpu", info.get("cpu")) if device.type == "cuda" else f"{info.get('cpu')} x{info.get('cpu_count')}"
    md = [f"# Batched encode + collate, R={args.res}, {device.type} ({card})", "",
          f"{len(meshes)} meshes: {source}; faces median {faces[len(faces) // 2]}, max {faces[-1]}. "
          f"Median of {args.repeats} after a warm-up; TRELLIS.2's cube.", "",
          f"    python -m benchmarks.bench_encode_batch --device {device.type} --res {args.res} "
          f"--batches {args.batches} --meshes {args.meshes} --repeats {args.repeats}"
          + (f" --pack {os.path.basename(args.pack)}" if args.pack else ""), "",
          "| batch | voxels | loop meshes/s | encode_batch meshes/s | speed-up | launches loop -> batch | "
          "Warp host reads loop -> batch | identical |",
          "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | :---: |"]
    for r in rows:
        md.append(f"| {r['batch']} | {r['voxels']:,} | {r['loop_meshes_per_s']:.1f} | {r['batch_meshes_per_s']:.1f} | "
                  f"{r['speedup']:.2f}x | {r['loop_launches']} -> {r['batch_launches']} | "
                  f"{r['loop_host_reads']} -> {r['batch_host_reads']} | {'yes' if r['identical'] else 'NO'} |")
    payload = {"benchmark": "encode_batch", "device": device.type, "resolution": args.res, "source": source,
               "meshes": len(meshes), "faces_median": faces[len(faces) // 2], "faces_max": faces[-1],
               "rows": rows, "machine": info}
    path = write_results(f"encode_batch_{device.type}_{args.res}", payload, "\n".join(md) + "\n", args.out)
    print(f"wrote {path}", file=sys.stderr)
    return 0 if all(r["identical"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
