"""An upper bound on face recall, per mesh, for decoders that place one vertex per BDF peak.

    python -m benchmarks.representable [--res 512] [--category low mid] [--meshes NAME ...] [--out FILE.md]

A decoded vertex is a peak of the field: a node of the dual graph, one per intersected edge.
The encoder marks each welded vertex's nearest crossing edge with BDF 1.0 (docs/design.md §4). When
two vertices mark the same edge (*shared*), they have one peak between them, so a decoder that
places one vertex per marked peak (the paper's and ours) recovers at most one of them, and the
faces of the other are lost however good its flood fill is. The fraction of faces touching no
shared vertex is therefore an upper bound on face recall for such decoders.

A *lost* vertex (nearest crossing more than 1 voxel away) is reported too. It can still decode
within the metric's 1.5-voxel snap, so the column that also excludes its faces is a guide, not
a bound. The decoder's measured recall sits beside both (from
``benchmarks/results/eval-decode-512-gt.jsonl`` when present).
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from bdf_warp._naive import PEAK_DIST_SCALE, vertex_peaks_naive
from bdf_warp.encoder import crossings

from .common import RESULTS, load_mesh
from .eval_decode import MESHES, add_mesh_set_args, mesh_set


def peak_flags(vertices: np.ndarray, faces: np.ndarray, resolution: int) -> dict:
    """Per input vertex: does it lack a peak of its own in the encoded grid?

    Args:
        vertices: (V, 3) float32; faces: (F, 3) int64; resolution: grid size R.

    Returns:
        dict of (V,) bool arrays: ``lost`` (nearest crossing farther than 1 voxel), ``shared``
        (its peak edge is another vertex's too) and ``no_peak`` (either).
    """
    cr = crossings(torch.from_numpy(vertices), torch.from_numpy(faces), resolution=resolution, device="cpu")
    hermite = {k: cr[k].cpu().numpy() for k in ("face", "axis", "voxel", "point")}
    hermite["face"] = hermite["face"].astype(np.int64)
    pk = vertex_peaks_naive(vertices, faces, hermite, resolution, cr["aabb"].numpy())
    key = pk["edge_key"]
    lost = pk["used"] & ((key < 0) | (pk["qdist"] > int(PEAK_DIST_SCALE)))
    _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    shared = (key >= 0) & (cnt[inv.reshape(-1)] > 1)
    weld = pk["weld"]     # welded ids are np.unique's order, not the input's
    return dict(lost=lost[weld], shared=shared[weld], no_peak=(lost | shared)[weld])


def representable_faces(vertices: np.ndarray, faces: np.ndarray, resolution: int) -> dict:
    """Faces whose three vertices each own a peak edge.

    Args:
        vertices: (V, 3) float32; faces: (F, 3) int64; resolution: grid size R.

    Returns:
        dict with ``faces``; ``lost``, ``shared`` (vertices); ``faces_lost``, ``faces_shared``
        (faces touching one); ``bound`` (fraction of faces touching no shared vertex: strict for
        one vertex per marked edge) and ``bound_with_lost`` (lost vertices excluded too: a lost
        vertex can still decode within the 1.5-voxel snap of the metric, so this one is a
        guide, not a bound).
    """
    fl = peak_flags(vertices, faces, resolution)
    f_lost = fl["lost"][faces].any(1)
    f_shared = fl["shared"][faces].any(1)
    n = max(len(faces), 1)
    return dict(faces=len(faces), lost=int(fl["lost"].sum()), shared=int(fl["shared"].sum()),
                faces_lost=int(f_lost.sum()), faces_shared=int(f_shared.sum()),
                bound=1.0 - float(f_shared.sum()) / n, bound_with_lost=1.0 - float((f_shared | f_lost).sum()) / n)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_mesh_set_args(ap)
    ap.add_argument("--measured", default=str(RESULTS / "eval-decode-512-gt.jsonl"),
                    help="eval_decode JSONL with the decoder's recall, for the side-by-side column")
    ap.add_argument("--out", default=None, help="write the Markdown table here too")
    a = ap.parse_args(argv)
    measured = {}
    try:
        for line in open(a.measured):
            r = json.loads(line)
            if r.get("resolution") == a.res and not r.get("noise"):
                measured[r["mesh"]] = r["recall"]
    except FileNotFoundError:
        pass
    lines = ["| mesh | faces | shared vertices | faces touching one | bound | lost vertices | bound without lost "
             "| decoder recall |", "|---|---|---|---|---|---|---|---|"]
    bounds, guides, recalls = [], [], []
    for name in mesh_set(a):
        v, f = load_mesh(MESHES / name)
        r = representable_faces(v, f, a.res)
        got = measured.get(name)
        bounds.append(r["bound"])
        guides.append(r["bound_with_lost"])
        if got is not None:
            recalls.append(got)
        lines.append(f"| {name} | {r['faces']} | {r['shared']} | {r['faces_shared']} | {r['bound']:.3f} | {r['lost']} "
                     f"| {r['bound_with_lost']:.3f} | {'' if got is None else f'{got:.3f}'} |")
        print(lines[-1], flush=True)
    lines.append(f"| **mean ({len(bounds)})** | | | | **{np.mean(bounds):.3f}** | | **{np.mean(guides):.3f}** | "
                 f"{'' if not recalls else f'**{np.mean(recalls):.3f}**'} |")
    print("\n".join(lines[:2] + lines[-1:]))
    if a.out:
        with open(a.out, "w") as fh:
            fh.write(f"# Upper bound on face recall at {a.res}³ (`python -m benchmarks.representable`)\n\n")
            fh.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
