"""Why the decoder misses the faces it misses: each lost reference face in one cause, per mesh.

    python -m benchmarks.why_missed [--res 512] [--category low mid] [--meshes NAME ...] [--out FILE.md]

On a ground-truth grid, each reference face that ``decode`` did not recover (face_scores of
docs/design.md) gets the first cause that applies:

- ``peak``: a vertex of it shares its peak edge with another vertex or is lost
  (benchmarks/representable.py): the grid holds no peak of its own for it;
- ``vertex``: a vertex of it has a peak but was not decoded (no output vertex within 1.5 voxels);
- ``edge: other part``: an edge u-v is missing and the nodes along the middle of u-v (within
  0.75 voxel) are owned, besides u and v, by a vertex of *another connected component*: touching,
  overlapping or interpenetrating parts, where one field value per grid edge cannot hold both;
- ``edge: same part``: likewise, but the intruding vertex belongs to the same component (a
  thin triangle's apex near the opposite edge, vertices closer than the grid can separate);
- ``edge: other``: an edge is missing with no third owner along it;
- ``face``: all three edges were recovered but no face was built on them.

Independently of the cause, each reference face is *thin* when its smallest altitude (twice its
area over its longest edge) is under ``THIN_VOXELS`` voxels: the owner regions of its vertices
then meet along less than a voxel, about one dual node, so the grid barely separates its edges.
``thin`` counts those faces, ``thin missed`` the missed ones, and ``recall ≥ 2 vx`` is the recall
over the other faces.

Also independently of the cause, a reference face is *coincident* when at least half of its area
lies within ``COINCIDENT_VOXELS`` (0.75) voxel of the surface of another connected component
(``bdf_warp.metrics.coincident_share``): overlapping walls, a plank lying on a floor, one box
sunk into another. A grid edge that both surfaces cross holds one crossing and one BDF value, so
where they cross the same edges the grid carries one of the two faces. ``coincident`` and ``coincident missed`` count them, and
``recall, neither`` is the recall over the faces that are neither thin nor coincident.

The share of each cause is printed per mesh and summed over meshes.
"""
from __future__ import annotations

import argparse
from collections import Counter

import numpy as np
import torch
import warp as wp
from scipy.spatial import cKDTree

import bdf_warp
from bdf_warp.decoder import DEFAULTS, decode_stages, mesh_from_stages
from bdf_warp._naive_decode import face_scores
from bdf_warp.evaluate import add_bdf_noise
from bdf_warp.metrics import coincident_share, component_labels, min_altitudes

from .common import load_mesh
from .eval_decode import MESHES, add_mesh_set_args, mesh_set
from .representable import peak_flags

CAUSES = ("peak", "vertex", "edge: other part", "edge: same part", "edge: other", "face")
SNAP_VOXELS = 1.5          # face_scores' snap
ALONG = np.linspace(0.2, 0.8, 13)
NEAR_VOXELS = 0.75
THIN_VOXELS = 2.0
COINCIDENT_VOXELS = 0.75
COINCIDENT_SHARE = 0.5


def classify_missed(vertices: np.ndarray, faces: np.ndarray, resolution: int, options: dict | None = None,
                    noise: float = 0.0) -> dict:
    """Decode the grid of a welded mesh and give each missed face its cause.

    Args:
        vertices: (V, 3) float32 welded; faces: (F, 3) int64; resolution: grid size R;
        options: decode options (defaults otherwise); noise: sigma of the Gaussian noise added
            to the ground-truth BDF first (0: the exact field).

    Returns:
        dict with ``faces``, ``recall``, one count per cause in ``CAUSES``, ``thin`` and
        ``thin_missed`` (faces of smallest altitude under ``THIN_VOXELS`` voxels, all / missed),
        ``recall_resolved`` (recall over the other faces; nan when there are none),
        ``coincident`` and ``coincident_missed`` (faces at least ``COINCIDENT_SHARE`` of whose area
        lies within ``COINCIDENT_VOXELS`` of another component) and ``recall_neither`` (recall
        over the faces neither thin nor coincident).
    """
    v = torch.from_numpy(vertices)
    f = torch.from_numpy(faces)
    grid = bdf_warp.encode(v, f, resolution=resolution, device="cpu")
    grid = add_bdf_noise(grid, noise, clamp=False)      # as eval_decode --noise
    opt = {**DEFAULTS, **(options or {})}
    st = decode_stages(grid, opt)
    mesh = mesh_from_stages(st, grid.device, opt["keep_isolated"])
    h = float(grid.voxel_size.max())
    scores = face_scores(vertices, faces, mesh.vertices.numpy(), mesh.triangles.numpy(), mesh.quads.numpy(), h)
    out = dict(faces=len(faces), recall=scores["recall"], **{c: 0 for c in CAUSES})
    unique_faces = np.unique(np.sort(faces, 1), axis=0)
    thin = min_altitudes(vertices, unique_faces) < THIN_VOXELS * h
    coinc = coincident_share(vertices, unique_faces, COINCIDENT_VOXELS * h) >= COINCIDENT_SHARE
    neither = ~thin & ~coinc
    out.update(thin=int(thin.sum()), thin_missed=int(thin.sum()), recall_resolved=0.0 if (~thin).any() else float("nan"),
               coincident=int(coinc.sum()), coincident_missed=int(coinc.sum()),
               recall_neither=0.0 if neither.any() else float("nan"))
    if "flood" not in st:
        out["vertex"] = len(faces)
        return out
    nq, ns = st["nq"], st["ns"]
    center = wp.to_torch(st["quads"]["center"]).numpy()[:nq]
    owner = wp.to_torch(st["flood"]["owner"]).numpy()[:nq]
    ref_tree = cKDTree(vertices)
    # seed -> reference vertex (seed positions before placement are quad centres; use final ones)
    seed_pos = wp.to_torch(st["pos"]).numpy()[:ns]
    d, idx = ref_tree.query(seed_pos)
    seed_ref = np.where(d <= SNAP_VOXELS * h, idx, -1)
    ref_seed = np.full(len(vertices), -1, np.int64)
    ref_seed[seed_ref[seed_ref >= 0]] = np.nonzero(seed_ref >= 0)[0]
    # output vertices snapped as face_scores does; output edges in reference ids
    d, idx = ref_tree.query(mesh.vertices.numpy()) if len(mesh.vertices) else (np.zeros(0), np.zeros(0, np.int64))
    snap = np.where(d <= SNAP_VOXELS * h, idx, -1)
    decoded = np.zeros(len(vertices), bool)
    decoded[snap[snap >= 0]] = True
    out_edges = set()
    for poly in (mesh.triangles.numpy(), mesh.quads.numpy()):
        s = snap[poly]
        k = s.shape[1]
        for i in range(k):
            a, b = s[:, i], s[:, (i + 1) % k]
            out_edges.update(zip(np.minimum(a, b).tolist(), np.maximum(a, b).tolist()))
    out_faces = set()
    for t in mesh.triangles.numpy():
        out_faces.add(tuple(sorted(snap[t].tolist())))
    for q in mesh.quads.numpy():
        s = snap[q]
        for a, b in (((0, 1, 2), (0, 2, 3)), ((0, 1, 3), (1, 2, 3))):
            out_faces.update((tuple(sorted(s[list(a)].tolist())), tuple(sorted(s[list(b)].tolist()))))
    no_peak = peak_flags(vertices, faces, resolution)["no_peak"]
    comp = component_labels(len(vertices), faces)
    node_tree = cKDTree(center)
    causes = Counter()
    found = np.array([tuple(fa) in out_faces for fa in unique_faces.tolist()], bool)
    out["thin_missed"] = int((thin & ~found).sum())
    out["recall_resolved"] = float(found[~thin].mean()) if (~thin).any() else float("nan")
    out["coincident_missed"] = int((coinc & ~found).sum())
    out["recall_neither"] = float(found[neither].mean()) if neither.any() else float("nan")
    for fa in unique_faces:
        if tuple(fa.tolist()) in out_faces:
            continue
        if no_peak[fa].any():
            causes["peak"] += 1
            continue
        if not decoded[fa].all():
            causes["vertex"] += 1
            continue
        missing = [(a, b) for a, b in ((fa[0], fa[1]), (fa[1], fa[2]), (fa[0], fa[2])) if (a, b) not in out_edges]
        if not missing:
            causes["face"] += 1
            continue
        cause = "edge: other"
        for a, b in missing:
            pts = vertices[a] + ALONG[:, None] * (vertices[b] - vertices[a])
            near = set()
            for lst in node_tree.query_ball_point(pts, NEAR_VOXELS * h):
                near.update(lst)
            third = {int(s) for s in owner[list(near)]} - {int(ref_seed[a]), int(ref_seed[b]), -1}
            refs = [seed_ref[s] for s in third if seed_ref[s] >= 0]
            if any(comp[r] != comp[a] for r in refs):
                cause = "edge: other part"
                break
            if third:
                cause = "edge: same part"
        causes[cause] += 1
    out.update(causes)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_mesh_set_args(ap)
    ap.add_argument("--noise", type=float, default=0.0, help="sigma of the Gaussian BDF noise (as eval_decode)")
    ap.add_argument("--out", default=None, help="write the Markdown table here too")
    a = ap.parse_args(argv)
    names = mesh_set(a)
    head = ("| mesh | faces | recall | missed | " + " | ".join(CAUSES) + " | thin | thin missed | recall ≥ 2 vx "
            "| coincident | coincident missed | recall, neither |")
    lines = [head, "|" + "---|" * (10 + len(CAUSES))]
    total = Counter()
    resolved, neither = [], []
    for name in names:
        v, f = load_mesh(MESHES / name)
        r = classify_missed(v, f, a.res, noise=a.noise)
        missed = sum(r[c] for c in CAUSES)
        total.update({c: r[c] for c in CAUSES + ("thin", "thin_missed", "faces", "coincident", "coincident_missed")})
        resolved.append(r["recall_resolved"])
        neither.append(r["recall_neither"])
        lines.append(f"| {name} | {r['faces']} | {r['recall']:.3f} | {missed} | "
                     + " | ".join(f"{r[c]} ({r[c] / max(missed, 1):.0%})" for c in CAUSES)
                     + f" | {r['thin']} ({r['thin'] / max(r['faces'], 1):.0%}) | {r['thin_missed']} "
                     f"({r['thin_missed'] / max(missed, 1):.0%}) | {r['recall_resolved']:.3f} "
                     f"| {r['coincident']} ({r['coincident'] / max(r['faces'], 1):.0%}) | {r['coincident_missed']} "
                     f"({r['coincident_missed'] / max(missed, 1):.0%}) | {r['recall_neither']:.3f} |")
        print(lines[-1], flush=True)
    n = max(sum(total[c] for c in CAUSES), 1)
    lines.append(f"| **all {len(names)}** | | | {n} | " + " | ".join(f"{total[c]} ({total[c] / n:.0%})" for c in CAUSES)
                 + f" | {total['thin']} ({total['thin'] / max(total['faces'], 1):.0%}) | {total['thin_missed']} "
                 f"({total['thin_missed'] / n:.0%}) | {np.nanmean(resolved):.3f} (mean) "
                 f"| {total['coincident']} ({total['coincident'] / max(total['faces'], 1):.0%}) | {total['coincident_missed']} "
                 f"({total['coincident_missed'] / n:.0%}) | {np.nanmean(neither):.3f} (mean) |")
    print(lines[-1])
    if a.out:
        with open(a.out, "w") as fh:
            field = f"noisy fields (sigma {a.noise})" if a.noise else "ground-truth fields"
            flag = f" --noise {a.noise}" if a.noise else ""
            fh.write(f"# Why faces are missed at {a.res}³, {field} "
                     f"(`python -m benchmarks.why_missed{flag}`)\n\n")
            fh.write(__doc__.split("\n\n", 2)[2].split("The share")[0])
            fh.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
