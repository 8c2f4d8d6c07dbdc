"""What ``remesh(candidates=2)`` would keep, from two scored runs that differ only in their seed.

``remesh`` with ``candidates=N`` makes N samples and keeps the one with the smallest Hausdorff distance
to its input (``models/candidates.py``). Given two ``model_eval remesh`` bundles of the same flow and
meshes (seeds s and s + 1) and their ``model_eval score`` JSONs, this applies that choice to each
mesh (the input: its dense DC mesh, as ``model_eval remesh`` gives it) and prints the scored means
of seed s, seed s + 1, the kept one and the better of the two by the true HD:

    python -m benchmarks.remesh_candidates --pack val16=.device_data/val16.npz \\
        --bundle seed0.npz seed1.npz --score seed0.json seed1.json --out choice.json
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch

from benchmarks.mesh_bundle import read_bundle
from benchmarks.model_eval import TRELLIS_BOX

KEYS = ("hd", "nc", "f@1v", "f@3v", "boundary_share", "face_count_ratio", "cd")


def main(argv=None) -> int:
    import bdf_warp
    from bdf_warp.decoder import BDFMesh
    from bdf_warp.meshpack import MeshPack
    from bdf_warp.models.candidates import hausdorff_to_input
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pack", required=True, help="set=meshpack.npz, the pack both runs read")
    ap.add_argument("--bundle", nargs=2, required=True, help="the two runs' bundles (seed s, then s + 1)")
    ap.add_argument("--score", nargs=2, required=True, help="their model_eval score JSONs, in the same order")
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    set_name, _, path = args.pack.partition("=")
    pack = MeshPack(path)
    bundles = [read_bundle(b) for b in args.bundle]
    true = [{r["mesh"]: r for r in json.load(open(j))["rows"]} for j in args.score]
    rows = []
    for name in pack.names:
        key = f"remesh/{set_name}/{name}"
        if not all(key in b for b in bundles) or any(t.get(name, {}).get("remesh:hd") is None for t in true):
            continue
        v, f = pack.mesh(pack.names.index(name))
        dense = bdf_warp.decode_dc(bdf_warp.encode(torch.from_numpy(v), torch.from_numpy(f), resolution=args.res,
                                                   aabb=TRELLIS_BOX))
        dist = []
        for b in bundles:
            e = b[key]
            m = BDFMesh(torch.from_numpy(e["vertices"]), torch.from_numpy(e["triangles"]), torch.from_numpy(e["quads"]))
            dist.append(hausdorff_to_input(m, dense.vertices, dense.triangles, seed=0))
        kept = int(dist[1] < dist[0])             # remesh keeps the first on a tie
        rows.append({"mesh": name, "hd_to_input": dist, "kept": kept,
                     **{k: [t[name][f"remesh:{k}"] for t in true] for k in KEYS}})
        print(f"{name}: to the input {dist[0]:.4f} / {dist[1]:.4f}, kept seed +{kept}", file=sys.stderr, flush=True)
    means = {k: {"first": float(np.mean([r[k][0] for r in rows])), "second": float(np.mean([r[k][1] for r in rows])),
                 "kept": float(np.mean([r[k][r["kept"]] for r in rows]))} for k in KEYS}
    means["hd"]["better_of_two"] = float(np.mean([min(r["hd"]) for r in rows]))
    for k, m in means.items():
        print(f"{k:17s} " + "  ".join(f"{a} {b:.4f}" for a, b in m.items()))
    json.dump({"meshes": len(rows), "kept_second": sum(r["kept"] for r in rows), "means": means, "rows": rows},
              open(args.out, "w"), indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
