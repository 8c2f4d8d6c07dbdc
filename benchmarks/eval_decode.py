"""Decoder quality over ../shared/meshes: face recall / precision and vertex F-scores per mesh and mean.

    python -m benchmarks.eval_decode [--res 512] [--category low mid] [--noise 0.05] [--drop-flags 0.01]
        [--options '{"alpha": 100}'] [--device cpu] [--out FILE.jsonl]  (--out is overwritten)

Ground-truth grids come from ``bdf_warp.encode`` (default aabb) of each welded, unit-cube mesh;
``--noise`` adds Gaussian noise of that sigma to the BDF of intersected edges (seed 0);
``--drop-flags`` clears that share of the intersected flags (seed 0), as a model's misses.
Metrics follow docs/design.md (``bdf_warp._naive_decode.face_scores`` / ``vertex_fscore``).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

import bdf_warp
from bdf_warp._naive_decode import face_scores, vertex_fscore
from bdf_warp.evaluate import add_bdf_noise, drop_intersected

from .common import MESHES, load_mesh


def add_mesh_set_args(ap, res: int = 512) -> None:
    """The --res / --category / --meshes options of the benchmarks that run over ../shared/meshes."""
    ap.add_argument("--res", type=int, default=res)
    ap.add_argument("--category", nargs="+", default=["low", "mid"])
    ap.add_argument("--meshes", nargs="*", default=None, help="INDEX.tsv file names (default: by category)")


def mesh_set(args) -> list:
    """The mesh names that ``add_mesh_set_args``'s options select."""
    return args.meshes or meshes_of(args.category)


def meshes_of(categories):
    rows = [line.rstrip("\n").split("\t") for line in open(MESHES / "INDEX.tsv")][1:]
    return [r[0] for r in rows if r[3] in categories]


def evaluate(name, res, device, noise, options, drop_flags=0.0):
    v, f = load_mesh(MESHES / name)
    t0 = time.perf_counter()
    g = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=res)
    enc = time.perf_counter() - t0
    g = add_bdf_noise(g, noise, clamp=False)
    if drop_flags > 0:
        g, _ = drop_intersected(g, drop_flags)
    t0 = time.perf_counter()
    m = bdf_warp.decode(g, **options)
    dec = time.perf_counter() - t0
    h = float(g.voxel_size.max())
    pv = m.vertices.cpu().numpy()
    s = face_scores(v, f, pv, m.triangles.cpu().numpy(), m.quads.cpu().numpy(), h)
    return dict(mesh=name, resolution=res, noise=noise, drop_flags=drop_flags, options=options, recall=s["recall"],
                precision=s["precision"], f05=vertex_fscore(v, pv, 0.5 * h), f1=vertex_fscore(v, pv, h),
                f2=vertex_fscore(v, pv, 2 * h), faces=len(f), out_faces=s["out_faces"], nodes=m.report["nodes"],
                seeds=m.report["seeds"], lost_vertices=g.report.get("lost_vertices"),
                restored_crossings=m.report["restored_crossings"], encode_s=enc, decode_s=dec)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    add_mesh_set_args(ap)
    ap.add_argument("--noise", type=float, default=0.0)
    ap.add_argument("--drop-flags", type=float, default=0.0,
                    help="share of intersected flags cleared at random before decoding (a model's misses)")
    ap.add_argument("--options", default="{}", help="decode options as JSON")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    names = mesh_set(a)
    options = json.loads(a.options)
    rows = []
    out = open(a.out, "w") if a.out else None     # one run per file: a rerun replaces it
    for name in names:
        r = evaluate(name, a.res, torch.device(a.device), a.noise, options, a.drop_flags)
        rows.append(r)
        print(f"{name:42s} recall {r['recall']:.3f} precision {r['precision']:.3f} F@0.5 {r['f05']:.3f} "
              f"F@1 {r['f1']:.3f} decode {r['decode_s']:.2f}s", flush=True)
        if out:
            out.write(json.dumps(r) + "\n")
            out.flush()
    if rows:
        mean = {k: float(np.mean([r[k] for r in rows])) for k in ("recall", "precision", "f05", "f1")}
        print("mean over %d meshes: recall %.4f precision %.4f F@0.5 %.4f F@1 %.4f"
              % (len(rows), mean["recall"], mean["precision"], mean["f05"], mean["f1"]))


if __name__ == "__main__":
    main()
