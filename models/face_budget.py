"""``remesh``'s face budget: the refined mesh brought to within a tolerance of ``faces_target``.

The flow's density condition moves the face count only part of the way toward what was asked
(``benchmarks/results/models/remesh.md``: at 0.5x and 2x the original's faces, 2 of 6 outputs land
within +-30 % of the target; guidance 4 follows it closer at a cost in HD). A user who names a face
count wants about that many, so when ``faces_target`` is given and the refined mesh is more than
``tolerance`` off it, this stage, on the CPU after ``refine_to_surface``:

- **too many faces**: quadric decimation (VTK through pyvista) of the mesh, its quads split along
  their shorter diagonals, to the target; the kept vertices are then projected back onto the input;
- **too few**: edges are split where they help the surface most, the ones whose midpoints lie
  farthest from the input first (then the longest), each midpoint projected onto the input; every
  face with split edges is re-triangulated around them (a triangle with all three split becomes
  four, a quad with all four split four quads around its projected centre, any other face its
  polygon of corners and midpoints clipped ear by ear, the sharpest ear first), in rounds until the
  count reaches the target.

The orientation of every face is kept (its new faces walk its loop in the same direction).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch


@dataclass
class FaceBudgetReport:
    """What ``fit_face_budget`` did: the target, the faces (triangles + quads) before and after,
    ``action`` ("none" | "decimated" | "split"), the edges split and the rounds it took, and a note
    when the target could not be reached (the decimation stopped short, a split round added nothing)."""
    target: int
    faces_before: int
    faces_after: int
    action: str = "none"
    split_edges: int = 0
    rounds: int = 0
    note: str = ""

    def as_dict(self) -> dict:
        return asdict(self)


def _edge_ids(t: np.ndarray, q: np.ndarray):
    """The undirected edges of every face: (E, 2) int64 vertex pairs (a < b), and each face's edge
    ids in loop order (edge i joins corner i and corner i + 1): (T, 3) and (Q, 4) int64."""
    slots = [np.stack([p, np.roll(p, -1, axis=1)], -1) for p in (t, q)]       # (n, k, 2)
    flat = np.concatenate([s.reshape(-1, 2) for s in slots]) if len(t) + len(q) else np.zeros((0, 2), np.int64)
    edges, inv = np.unique(np.sort(flat, 1), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    return edges, inv[:3 * len(t)].reshape(-1, 3), inv[3 * len(t):].reshape(-1, 4)


def _faces_after_split(split_t: np.ndarray, split_q: np.ndarray) -> int:
    """Faces (triangles + quads) after splitting: split_t (T,), split_q (Q,) split edges per face."""
    tri = np.where(split_t == 3, 4, split_t + 1)                  # 1 -> 2, 2 -> 3, 3 -> 4 (1 -> 4 pattern)
    quad = np.where(split_q == 4, 4, np.where(split_q == 0, 1, split_q + 2))     # polygon 4 + s -> 2 + s
    return int(tri.sum() + quad.sum())


def _sharpest_ear_clip(loop: list, pos: np.ndarray) -> list:
    """Triangles (p, c, n) of a convex-ish polygon in loop order, each time at the corner with the
    smallest angle: the midpoints, at ~180 degrees, are never an ear's tip while another corner is."""
    poly, tris = list(loop), []
    while len(poly) > 3:
        best, best_cos = 0, -2.0
        for i in range(len(poly)):
            p, c, n = pos[poly[i - 1]], pos[poly[i]], pos[poly[(i + 1) % len(poly)]]
            u, w = p - c, n - c
            cos = float(np.dot(u, w) / max(np.linalg.norm(u) * np.linalg.norm(w), 1e-30))
            if cos > best_cos:
                best, best_cos = i, cos
        tris.append((poly[best - 1], poly[best], poly[(best + 1) % len(poly)]))
        del poly[best]
    tris.append(tuple(poly))
    return tris


def split_round(v: np.ndarray, t: np.ndarray, q: np.ndarray, surface, target: int):
    """One round of edge splits toward ``target`` faces (see the module's docstring).

    Args:
        v: (V, 3) float32; t: (T, 3) int64; q: (Q, 4) int64; surface: ``bdf_warp.metrics.SurfaceIndex``.
    Returns:
        (v', t', q', edges split). All edges are split when even that stays short of the target.
    """
    edges, te, qe = _edge_ids(t, q)
    if len(edges) == 0:
        return v, t, q, 0
    mid = 0.5 * (v[edges[:, 0]] + v[edges[:, 1]])
    mid_on, dev = surface.closest(mid)
    length = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    # farthest from the input first; the 5 % of the length breaks the ties of flat parts (longest first)
    order = np.argsort(-(np.maximum(dev, 0.0) + 0.05 * length), kind="stable")
    rank = np.empty(len(edges), np.int64)
    rank[order] = np.arange(len(edges))
    lo, hi = 1, len(edges)              # the fewest top-ranked edges that reach the target
    while lo < hi:
        k = (lo + hi) // 2
        if _faces_after_split((rank[te] < k).sum(1), (rank[qe] < k).sum(1)) >= target:
            hi = k
        else:
            lo = k + 1
    split = rank < lo
    mid_vertex = np.full(len(edges), -1, np.int64)
    mid_vertex[split] = len(v) + np.arange(int(split.sum()))
    pos = np.concatenate([v, mid_on[split].astype(np.float32)])
    n_v = len(pos)
    keep_t = ~split[te].any(1)
    keep_q = ~split[qe].any(1)
    out_t, out_q, centres = [t[keep_t]], [q[keep_q]], []
    extra_t, extra_q = [], []
    for face, eids in list(zip(t[~keep_t], te[~keep_t])) + list(zip(q[~keep_q], qe[~keep_q])):
        m = mid_vertex[eids]
        k = len(face)
        if k == 3 and (m >= 0).all():
            a, b, c = face
            mab, mbc, mca = m
            extra_t += [(a, mab, mca), (mab, b, mbc), (mca, mbc, c), (mab, mbc, mca)]
        elif k == 4 and (m >= 0).all():
            a, b, c, d = face
            mab, mbc, mcd, mda = m
            centres.append(pos[face].mean(0))
            ctr = n_v + len(centres) - 1
            extra_q += [(a, mab, ctr, mda), (mab, b, mbc, ctr), (ctr, mbc, c, mcd), (mda, ctr, mcd, d)]
        else:
            loop = []
            for i in range(k):
                loop.append(int(face[i]))
                if m[i] >= 0:
                    loop.append(int(m[i]))
            extra_t += _sharpest_ear_clip(loop, pos)
    if centres:
        ctr_on, _ = surface.closest(np.asarray(centres, np.float32))
        pos = np.concatenate([pos, ctr_on.astype(np.float32)])
    if extra_t:
        out_t.append(np.asarray(extra_t, np.int64).reshape(-1, 3))
    if extra_q:
        out_q.append(np.asarray(extra_q, np.int64).reshape(-1, 4))
    return pos.astype(np.float32), np.concatenate(out_t), np.concatenate(out_q), int(split.sum())


def decimate_to(v: np.ndarray, t: np.ndarray, q: np.ndarray, surface, target: int):
    """Quadric decimation (VTK) to about ``target`` triangles, the quads split along their shorter
    diagonal first, the vertices projected onto the input after. Returns (v', t', empty quads)."""
    from bdf_warp.evaluate import decimate
    if len(q):
        a, b, c, d = q.T
        short_ac = np.linalg.norm(v[a] - v[c], axis=1) <= np.linalg.norm(v[b] - v[d], axis=1)
        qt = np.where(short_ac[:, None, None], np.stack([np.stack([a, b, c], 1), np.stack([a, c, d], 1)], 1),
                      np.stack([np.stack([a, b, d], 1), np.stack([b, c, d], 1)], 1)).reshape(-1, 3)
        t = np.concatenate([t, qt])
    dv, dt = decimate(v, t, int(target))
    used = np.unique(dt)                       # VTK keeps unused points: drop them
    remap = np.full(len(dv), -1, np.int64)
    remap[used] = np.arange(len(used))
    dv, dt = dv[used], remap[dt]
    dv, _ = surface.closest(dv)
    return dv.astype(np.float32), dt.astype(np.int64), np.zeros((0, 4), np.int64)


def fit_face_budget(mesh, surface, target: float, *, tolerance: float = 0.15, max_rounds: int = 6) -> FaceBudgetReport:
    """Bring ``mesh`` (in place) to about ``target`` faces (triangles + quads) when it is more than
    ``tolerance`` (a fraction) off it.

    Args:
        mesh: bdf_warp.BDFMesh (vertices (V, 3) float32, triangles (T, 3) int64, quads (Q, 4) int64),
            in the input surface's frame.
        surface: ``bdf_warp.metrics.SurfaceIndex`` of the input.
        target: the face count asked for (>= 1).
        tolerance: leave the mesh as it is within ``target * (1 +- tolerance)``.
        max_rounds: split rounds at most (each can at most quadruple the faces).
    Returns:
        FaceBudgetReport (the caller puts ``as_dict()`` in ``mesh.report``). A mesh that changed loses
        its ``vertex_material`` (noted in the report): ``remesh``'s outputs have none.
    """
    if not (np.isfinite(target) and target >= 1):
        raise ValueError(f"target must be a number >= 1, got {target!r}")
    if not (np.isfinite(tolerance) and 0 <= tolerance < 1):
        raise ValueError(f"tolerance must be in [0, 1), got {tolerance!r}")
    target = int(round(target))
    dev = mesh.vertices.device
    v = mesh.vertices.detach().cpu().numpy().astype(np.float32)
    t = mesh.triangles.detach().cpu().numpy().astype(np.int64).reshape(-1, 3)
    q = mesh.quads.detach().cpu().numpy().astype(np.int64).reshape(-1, 4)
    n0 = len(t) + len(q)
    rep = FaceBudgetReport(target=target, faces_before=n0, faces_after=n0)
    if n0 == 0 or abs(n0 / target - 1.0) <= tolerance:
        return rep
    if n0 > target:
        try:
            import pyvista  # noqa: F401  (VTK's decimation; a dependency, but a minimal install may lack it)
        except ImportError:
            rep.note = "not decimated: pyvista (VTK) is not installed"
            return rep
        rep.action = "decimated"
        v, t, q = decimate_to(v, t, q, surface, max(target, 4))
        if len(t) > target * (1 + tolerance):
            rep.note = f"the decimation stopped at {len(t)} faces"
    else:
        rep.action = "split"
        while len(t) + len(q) < target * (1 - tolerance) and rep.rounds < max_rounds:
            before = len(t) + len(q)
            v, t, q, n = split_round(v, t, q, surface, target)
            rep.rounds += 1
            rep.split_edges += n
            if len(t) + len(q) <= before:
                rep.note = "a split round added no face"
                break
    rep.faces_after = len(t) + len(q)
    if getattr(mesh, "vertex_material", None) is not None:     # one row a vertex: no longer those vertices
        mesh.vertex_material = None
        rep.note = (rep.note + "; " if rep.note else "") + "vertex_material dropped"
    mesh.vertices = torch.from_numpy(np.ascontiguousarray(v, np.float32)).to(dev)
    mesh.triangles = torch.from_numpy(np.ascontiguousarray(t, np.int64)).to(dev)
    mesh.quads = torch.from_numpy(np.ascontiguousarray(q, np.int64)).to(dev)
    return rep
