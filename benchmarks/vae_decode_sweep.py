"""Decoder options on a VAE's predicted fields: tune on training meshes, report on held-out ones.

    python -m benchmarks.vae_decode_sweep predict --pack tune=.device_data/train.npz --every 60 \
        --pack val16=.device_data/val16.npz --out /tmp/vae_pred      # VAE fields, saved as grids
    python -m benchmarks.vae_decode_sweep sweep --pred /tmp/vae_pred --set tune \
        --options '{"persistence": 0.1}' '{"threshold": 0.4}' ... --out benchmarks/results/models

A VAE's field is not the exact one nor Gaussian noise on it: it is smooth and its peaks are low,
so the decoder's defaults (tuned on exact and noisy fields) may keep too few vertices. ``predict``
runs the VAE (``checkpoints/vae_512.safetensors`` by default) once per mesh and saves the
predicted grids; ``sweep`` decodes them under each option set and scores them against the
original meshes (F@0.5V, F@1V, face recall and precision, faces out / in). Option sets are
chosen on the ``tune`` set (training-split meshes) and then scored once on the held-out one.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

TRELLIS_BOX = [[-0.5] * 3, [0.5] * 3]


def cmd_predict(args) -> int:
    import bdf_warp
    from bdf_warp.meshpack import MeshPack
    from bdf_warp.models.remesh import load_vae
    from bdf_warp.models.vae import reconstruct
    dev = torch.device(args.device)
    vae = load_vae(args.checkpoint, dev)
    os.makedirs(args.out, exist_ok=True)
    for spec in args.pack:
        name, _, path = spec.partition("=")
        pack = MeshPack(path)
        pick = list(range(0, len(pack), args.every if name != "val16" else 1))
        os.makedirs(os.path.join(args.out, name), exist_ok=True)
        for k, i in enumerate(pick):
            v, f = pack.mesh(i)
            t0 = time.perf_counter()
            grid = bdf_warp.encode(torch.from_numpy(v).to(dev), torch.from_numpy(f).to(dev), resolution=args.res,
                                   aabb=TRELLIS_BOX)
            with torch.no_grad():
                rec = reconstruct(vae, [grid], symmetries=args.symmetries)[0]
            stem = os.path.join(args.out, name, f"{i:04d}")
            rec.to("cpu").save(stem + ".npz")
            np.savez(stem + "_mesh.npz", vertices=v, faces=f, name=pack.names[i])
            print(f"{name} {k + 1}/{len(pick)} {pack.names[i]}: {len(grid)} voxels, {time.perf_counter() - t0:.1f} s",
                  file=sys.stderr, flush=True)
    return 0


def _score(ref_v, ref_f, mesh, res: int) -> dict:
    from bdf_warp import metrics
    c = metrics.compare(ref_v, ref_f, mesh.vertices.cpu().numpy(), mesh.triangles.cpu().numpy(),
                        mesh.quads.cpu().numpy(), voxel_size=1.0 / res)
    return {k: float(c[k]) for k in ("f@0.5v", "f@1v", "face_recall", "face_precision", "faces_out", "faces_ref")}


def cmd_sweep(args) -> int:
    import bdf_warp
    from bdf_warp.grid import BDFGrid
    from benchmarks.common import machine_info, write_results
    folder = os.path.join(args.pred, args.set)
    stems = sorted(p[:-4] for p in os.listdir(folder) if p.endswith(".npz") and not p.endswith("_mesh.npz"))
    option_sets = [{}] + [json.loads(o) for o in args.options]
    rows = []
    for opts in option_sets:
        scores, empty = [], 0
        for stem in stems:
            grid = BDFGrid.load(os.path.join(folder, stem + ".npz"))
            ref = np.load(os.path.join(folder, stem + "_mesh.npz"))
            mesh = bdf_warp.decode(grid, opts)
            if mesh.triangles.shape[0] + mesh.quads.shape[0] == 0:
                empty += 1
                scores.append({"f@0.5v": 0.0, "f@1v": 0.0, "face_recall": 0.0, "face_precision": 0.0,
                               "faces_out": 0.0, "faces_ref": float(len(ref["faces"]))})
                continue
            scores.append(_score(ref["vertices"], ref["faces"], mesh, grid.resolution))
        mean = {k: float(np.mean([s[k] for s in scores])) for k in scores[0]}
        ratio = float(np.mean([s["faces_out"] / max(s["faces_ref"], 1.0) for s in scores]))
        rows.append({"options": opts, "meshes": len(stems), "empty": empty, "faces_ratio": ratio, **mean})
        print(f"{json.dumps(opts):60s} F@0.5V {mean['f@0.5v']:.3f} F@1V {mean['f@1v']:.3f} recall "
              f"{mean['face_recall']:.3f} precision {mean['face_precision']:.3f} faces/orig {ratio:.3f} "
              f"empty {empty}", file=sys.stderr, flush=True)
    md = [f"# Decoder options on the shipped VAE's fields: set `{args.set}` ({len(stems)} meshes, 512^3, CPU)", "",
          f"    python -m benchmarks.vae_decode_sweep sweep --pred PRED --set {args.set} --options ...", "",
          "Row 1 is the default decoder. Means over the meshes (an empty output scores 0).", "",
          "| options | F@0.5V | F@1V | face recall | face precision | faces out / in | empty |",
          "|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| `{json.dumps(r['options'])}` | {r['f@0.5v']:.3f} | {r['f@1v']:.3f} | {r['face_recall']:.3f} | "
                  f"{r['face_precision']:.3f} | {r['faces_ratio']:.3f} | {r['empty']} |")
    if args.out:
        write_results(f"vae_decode_sweep_{args.set}", {"set": args.set, "rows": rows, "machine": machine_info()},
                      "\n".join(md) + "\n", args.out)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("predict")
    p.add_argument("--pack", action="append", required=True, help="name=path of a mesh pack")
    p.add_argument("--every", type=int, default=1, help="every k-th mesh of packs not named val16")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--res", type=int, default=512)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--out", required=True)
    p.add_argument("--symmetries", default="none", help="test-time symmetrisation: none, perm, flip or all")
    p.set_defaults(func=cmd_predict)
    s = sub.add_parser("sweep")
    s.add_argument("--pred", required=True)
    s.add_argument("--set", required=True)
    s.add_argument("--options", nargs="*", default=[], help="JSON option sets (the default decoder comes first)")
    s.add_argument("--out", default=None)
    s.set_defaults(func=cmd_sweep)
    args = ap.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
