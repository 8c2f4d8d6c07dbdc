"""What a perfect flood fill would give: the decoder with its owners replaced by the exact partition.

    python -m benchmarks.oracle_partition [--res 512] [--category low mid] [--meshes NAME ...] [--out FILE.md]

The flood fill (kernels/sssp.py, from the seeds' steepest-ascent basins) estimates which vertex
dominates each dual node (B = max barycentric: the node lies in that vertex's region). On a
ground-truth grid the answer is known from the reference mesh: the vertex with the largest
barycentric weight at the surface point nearest to the node's crossing
(``bdf_warp.metrics.dominant_vertices``; the crossing as the decoder estimates it from the grid).
This benchmark decodes each mesh twice: as is, and with the flood's owners replaced by that exact
partition (a seed stands for the vertex that dominates its own node; each node goes to the seed
of its dominant vertex, and the nodes of a vertex without a seed keep the flood's owner). Everything else (seeds, face
extraction, placement, hole fills, flips) is the decoder's own, so the difference is what the
flood fill's partition costs, and the oracle's recall is what the rest of the decoder and the
grid's sampling (one node per intersected edge) leave at a perfect partition.
"""
from __future__ import annotations

import argparse
from unittest import mock

import numpy as np
import torch
import warp as wp

import bdf_warp
from bdf_warp.decoder import DEFAULTS, decode_stages, mesh_from_stages
from bdf_warp._naive_decode import face_scores
from bdf_warp.kernels import sssp as K_sssp
from bdf_warp.metrics import dominant_vertices

from .common import load_mesh
from .eval_decode import MESHES, add_mesh_set_args, mesh_set


def _scores(vertices, faces, mesh, h) -> dict:
    s = face_scores(vertices, faces, mesh.vertices.numpy(), mesh.triangles.numpy(), mesh.quads.numpy(), h)
    return dict(recall=s["recall"], precision=s["precision"])


def oracle_decode(vertices: np.ndarray, faces: np.ndarray, resolution: int) -> dict:
    """Decode the ground-truth grid of a welded mesh with the flood's owners and with the exact ones.

    Args:
        vertices: (V, 3) float32 welded; faces: (F, 3) int64; resolution: grid size R.

    Returns:
        dict with ``recall``/``precision`` (the decoder as is), ``oracle_recall``/``oracle_precision``
        (owners from the exact partition), ``relabelled`` (share of the nodes whose owner the
        oracle changed) and ``nodes``.
    """
    grid = bdf_warp.encode(torch.from_numpy(vertices), torch.from_numpy(faces), resolution=resolution, device="cpu")
    h = float(grid.voxel_size.max())
    opt = dict(DEFAULTS)
    st = decode_stages(grid, opt)
    out = dict(nodes=st.get("nq", 0), **_scores(vertices, faces, mesh_from_stages(st, grid.device), h))
    out.update(oracle_recall=out["recall"], oracle_precision=out["precision"], relabelled=0.0)
    if "flood" not in st:
        return out
    nq = st["nq"]
    crossing = wp.to_torch(st["quads"]["crossing"])[:nq].numpy()
    dominant = dominant_vertices(vertices, faces, crossing)
    flood_fill = K_sssp.flood_fill

    def exact_owners(row, col, wts, seeds, n, ns, **kw):
        ff = flood_fill(row, col, wts, seeds, n, ns, **kw)
        # a seed stands for the vertex that dominates its own node, so that node stays its own
        seed_ref = dominant[wp.to_torch(seeds)[:ns].numpy()]
        ref_seed = np.full(len(vertices), -1, np.int64)
        ref_seed[seed_ref[::-1]] = np.arange(ns)[::-1]        # two seeds on one vertex: the smaller
        owner = wp.to_torch(ff["owner"])
        flood = owner[:n].numpy()
        exact = np.where(dominant >= 0, ref_seed[np.maximum(dominant, 0)], -1)
        new = np.where(exact >= 0, exact, flood).astype(np.int32)
        out["relabelled"] = float((new != flood).mean())
        owner[:n] = torch.from_numpy(new)
        return ff

    with mock.patch.object(K_sssp, "flood_fill", exact_owners):
        st = decode_stages(grid, opt)     # the same nodes in the same order (deterministic)
    o = _scores(vertices, faces, mesh_from_stages(st, grid.device), h)
    out.update(oracle_recall=o["recall"], oracle_precision=o["precision"])
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_mesh_set_args(ap)
    ap.add_argument("--out", default=None, help="write the Markdown table here too")
    a = ap.parse_args(argv)
    names = mesh_set(a)
    lines = ["| mesh | nodes | relabelled | recall | oracle recall | precision | oracle precision |",
             "|---|---|---|---|---|---|---|"]
    rows = []
    for name in names:
        v, f = load_mesh(MESHES / name)
        r = oracle_decode(v, f, a.res)
        rows.append(r)
        lines.append(f"| {name} | {r['nodes']} | {r['relabelled']:.1%} | {r['recall']:.3f} | {r['oracle_recall']:.3f} "
                     f"| {r['precision']:.3f} | {r['oracle_precision']:.3f} |")
        print(lines[-1], flush=True)
    mean = {k: float(np.mean([r[k] for r in rows])) for k in ("relabelled", "recall", "oracle_recall", "precision",
                                                                "oracle_precision")}
    pooled = sum(r["relabelled"] * r["nodes"] for r in rows) / max(sum(r["nodes"] for r in rows), 1)
    lines.append(f"| **mean ({len(rows)})** | (pooled: {pooled:.1%}) | {mean['relabelled']:.1%} | **{mean['recall']:.3f}** | "
                 f"**{mean['oracle_recall']:.3f}** | **{mean['precision']:.3f}** | **{mean['oracle_precision']:.3f}** |")
    print(lines[-1])
    if a.out:
        with open(a.out, "w") as fh:
            fh.write(f"# The decoder with the exact owner partition, {a.res}³, ground-truth fields "
                     f"(`python -m benchmarks.oracle_partition`)\n\n")
            fh.write(__doc__.split("\n\n", 2)[2])
            fh.write("\n" + "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
