"""Quality metrics of a decoded mesh against the original (docs/design.md "Measuring").

Surface: Chamfer distance (sum of the mean squared nearest distances both ways), Hausdorff
distance and |normal consistency| over 30 000 area-sampled points per mesh. Vertices: F-score
at 0.5/1/2/3 voxel lengths. Topology: face recall/precision after snapping output vertices to
original ones within 1.5 voxels. Both meshes are welded by position first and put in the unit
cube of the *original* mesh, so an offset in the output is measured, not normalised away.

Inputs are torch tensors or numpy arrays on any device; nearest-neighbour queries run on the
CPU with scipy's cKDTree (exact, and fast enough for 30k points).
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

F_SCORE_VOXELS = (0.5, 1.0, 2.0, 3.0)


def _np(x: Any, dtype=None) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    return x.astype(dtype) if dtype is not None else x


def weld(vertices: Any, faces: Any) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices at identical positions; drop faces that become degenerate by index.

    Args:
        vertices: (V, 3) float. faces: (F, k) int (k = 3 or 4).
    Returns:
        (vertices (W, 3) float64, faces (F', k) int64) with W <= V.
    """
    v = _np(vertices, np.float64)
    f = _np(faces, np.int64)
    if len(v) == 0:
        return v.reshape(0, 3), f.reshape(0, f.shape[1] if f.ndim == 2 else 3)
    uniq, inv = np.unique(v, axis=0, return_inverse=True)
    f = inv.reshape(-1)[f] if len(f) else f
    if len(f):
        ok = np.ones(len(f), bool)
        for a in range(f.shape[1]):
            for b in range(a + 1, f.shape[1]):
                ok &= f[:, a] != f[:, b]
        f = f[ok]
    return uniq, f


def unit_cube_transform(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    """(centre, scale) mapping the bounding box of ``vertices`` into the unit cube."""
    lo, hi = vertices.min(0), vertices.max(0)
    extent = float((hi - lo).max())
    return (lo + hi) / 2, 1.0 / extent if extent > 0 else 1.0


def sample_surface(vertices: np.ndarray, triangles: np.ndarray, n: int, seed: int = 0):
    """(points (n, 3), normals (n, 3)) sampled uniformly by area."""
    rng = np.random.default_rng(seed)
    p = vertices[triangles]
    cross = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    area = np.linalg.norm(cross, axis=1)
    if len(triangles) == 0 or area.sum() <= 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    idx = rng.choice(len(triangles), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    pts = np.einsum("nk,nkd->nd", w, p[idx])
    nrm = cross[idx] / np.maximum(area[idx, None], 1e-30)
    return pts, nrm


def triangulate(triangles: np.ndarray, quads: np.ndarray | None) -> np.ndarray:
    if quads is None or len(quads) == 0:
        return triangles.reshape(-1, 3)
    q = quads.reshape(-1, 4)
    return np.concatenate([triangles.reshape(-1, 3), q[:, [0, 1, 2]], q[:, [0, 2, 3]]])


def surface_metrics(ref_v, ref_f, out_v, out_f, n_points: int = 30000, seed: int = 0) -> dict:
    """Chamfer (sum of mean squared nearest distances both ways), Hausdorff and |NC|.

    Both vertex sets must already be in the same (unit-cube) frame.
    """
    from scipy.spatial import cKDTree
    pa, na = sample_surface(ref_v, ref_f, n_points, seed)
    pb, nb = sample_surface(out_v, out_f, n_points, seed)   # same stream: identical meshes give 0
    if len(pa) == 0 or len(pb) == 0:
        return {"cd": float("inf"), "hd": float("inf"), "nc": 0.0}
    da, ia = cKDTree(pb).query(pa)
    db, ib = cKDTree(pa).query(pb)
    nc = 0.5 * (np.abs((na * nb[ia]).sum(1)).mean() + np.abs((nb * na[ib]).sum(1)).mean())
    return {"cd": float((da ** 2).mean() + (db ** 2).mean()), "hd": float(max(da.max(), db.max())), "nc": float(nc)}


def vertex_fscores(ref_v, out_v, voxel: float, taus=F_SCORE_VOXELS) -> dict:
    """F-score of output vertices against original vertices at ``tau * voxel`` for each tau."""
    from scipy.spatial import cKDTree
    out = {}
    if len(out_v) == 0 or len(ref_v) == 0:
        return {f"f@{t:g}v": 0.0 for t in taus}
    d_out, _ = cKDTree(ref_v).query(out_v)
    d_ref, _ = cKDTree(out_v).query(ref_v)
    for t in taus:
        p = float((d_out <= t * voxel).mean())
        r = float((d_ref <= t * voxel).mean())
        out[f"f@{t:g}v"] = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return out


def face_metrics(ref_v, ref_f, out_v, out_tris, out_quads, voxel: float, snap_voxels: float = 1.5) -> dict:
    """Face recall and precision (docs/design.md): snap output vertices to original ones within
    ``snap_voxels``; a quad counts when one of its diagonals gives two original triangles."""
    from scipy.spatial import cKDTree
    gt = {tuple(t) for t in np.sort(ref_f, axis=1)}
    n_out = len(out_tris) + (0 if out_quads is None else len(out_quads))
    if len(out_v) == 0 or not gt:
        return {"face_recall": 0.0, "face_precision": 0.0 if n_out else 1.0, "faces_out": n_out, "faces_ref": len(gt)}
    d, idx = cKDTree(ref_v).query(out_v)
    snapped = np.where(d <= snap_voxels * voxel, idx, -1)
    hit, good = set(), 0
    for t in out_tris:
        s = snapped[t]
        key = tuple(sorted(s))
        if (s >= 0).all() and key in gt:
            hit.add(key)
            good += 1
    if out_quads is not None:
        for q in out_quads:
            s = snapped[q]
            if (s < 0).any():
                continue
            for a, b in (((0, 1, 2), (0, 2, 3)), ((0, 1, 3), (1, 2, 3))):
                ka, kb = tuple(sorted(s[list(a)])), tuple(sorted(s[list(b)]))
                if ka in gt and kb in gt:
                    hit.update((ka, kb))
                    good += 1
                    break
    return {"face_recall": len(hit) / len(gt), "face_precision": good / n_out if n_out else 1.0,
            "faces_out": n_out, "faces_ref": len(gt)}


def min_altitudes(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Smallest altitude of each triangle (twice its area over its longest edge).

    Args:
        vertices: (V, 3) float; faces: (F, 3) int.

    Returns:
        (F,) float64 in the units of ``vertices``; 0 for degenerate triangles.
    """
    p = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]
    longest = np.max([np.linalg.norm(p[:, (i + 1) % 3] - p[:, i], axis=1) for i in range(3)], axis=0)
    area2 = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    return np.where(longest > 0, area2 / np.maximum(longest, 1e-30), 0.0)


def component_labels(n_vertices: int, triangles: np.ndarray) -> np.ndarray:
    """(V,) int64 connected-component label per vertex (vertices joined by triangle edges).

    Vertices no triangle uses get labels of their own.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    t = np.asarray(triangles, np.int64).reshape(-1, 3)
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]]])
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    return connected_components(g, directed=False)[1].astype(np.int64)


# points per batch (coincident_share, dominant_vertices): bounds the temporary arrays (12 bytes a
# point) on meshes of millions of faces
_QUERY_BATCH = 1 << 22


def subtriangle_centroids(n: int) -> np.ndarray:
    """(n*n, 3) float64 barycentric weights of the centroids of the n*n equal sub-triangles of a
    triangle split n times along each edge: equal-area samples, all inside the face (an edge shared
    with a touching part gets none), so a share of them is a share of the face's area."""
    if n < 1:
        raise ValueError(f"samples_per_edge must be >= 1, got {n}")
    up = [(i + 1.0 / 3.0, j + 1.0 / 3.0) for i in range(n) for j in range(n - i)]
    down = [(i + 2.0 / 3.0, j + 2.0 / 3.0) for i in range(n - 1) for j in range(n - 1 - i)]
    ij = np.array(up + down, np.float64) / n
    return np.c_[ij, 1.0 - ij.sum(1)]


def coincident_share(vertices: Any, faces: Any, distance: float, samples_per_edge: int = 4,
                     device: str | torch.device = "cpu") -> np.ndarray:
    """Per face, the share of its area that lies within ``distance`` of *another* part's surface.

    A part is a connected component (vertices joined by triangle edges, ``component_labels``).
    Where two parts' surfaces are closer than about a voxel (overlapping walls, a plank lying on
    a floor, one box sunk into another), a grid edge crossed by both holds one crossing and one
    BDF value, so the grid cannot carry both faces there: ``benchmarks.why_missed`` counts such
    faces apart. Each face is sampled at the centroids of its n*n equal sub-triangles
    (``subtriangle_centroids``, equal areas, none on an edge); each
    sample asks the mesh BVH for faces of other parts within ``distance`` (Warp kernel
    ``proximity_other_part_kernel``, exact point-triangle distances in float32).

    Args:
        vertices: (V, 3) float (numpy or torch); faces: (F, 3) int; distance: in the units of
            ``vertices`` (> 0); samples_per_edge: n (n*n samples a face);
            device: where the queries run ("cpu", "cuda", a torch.device).

    Returns:
        (F,) float64 in [0, 1]: the share of each face's samples near another part, about the
        share of its area (0 when the mesh has one part).
    """
    import warp as wp

    from ._wp import warp_device
    from .kernels.proximity import proximity_other_part_kernel

    v = _np(vertices, np.float32).reshape(-1, 3)
    f = _np(faces, np.int64).reshape(-1, 3)
    if not (np.isfinite(distance) and distance > 0):
        raise ValueError(f"distance must be a positive finite number, got {distance}")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        bad = int(np.nonzero((f < 0) | (f >= len(v)))[0][0])
        raise ValueError(f"faces[{bad}] references a vertex outside 0..{len(v) - 1}")
    out = np.zeros(len(f), np.float64)
    if len(f) == 0:
        return out
    part = component_labels(len(v), f)[f[:, 0]].astype(np.int32)
    if part.min() == part.max():
        return out
    device = warp_device(torch.device(device))
    w = subtriangle_centroids(samples_per_edge)
    s = len(w)
    verts = wp.array(v, dtype=wp.vec3, device=device)
    tri = wp.array(f.astype(np.int32), dtype=wp.int32, device=device)
    mesh = wp.Mesh(points=verts, indices=wp.array(f.reshape(-1).astype(np.int32), dtype=wp.int32, device=device))
    face_part = wp.array(part, dtype=wp.int32, device=device)
    per = max(1, _QUERY_BATCH // s)
    vd = v.astype(np.float64)
    for lo in range(0, len(f), per):
        hi = min(lo + per, len(f))
        pts = np.einsum("sk,fkd->fsd", w, vd[f[lo:hi]]).reshape(-1, 3).astype(np.float32)
        n = len(pts)
        near = wp.empty(n, dtype=wp.int32, device=device)
        wp.launch(proximity_other_part_kernel, n,
                  [mesh.id, verts, tri, wp.array(pts, dtype=wp.vec3, device=device), face_part,
                   wp.array(np.repeat(part[lo:hi], s), dtype=wp.int32, device=device), float(distance), near],
                  device=device)
        out[lo:hi] = near.numpy().reshape(-1, s).mean(1)
    return out


def dominant_vertices(vertices: Any, faces: Any, points: Any, device: str | torch.device = "cpu") -> np.ndarray:
    """The vertex whose BDF region holds each point's nearest surface point.

    For each point, the nearest point of the mesh (Warp BVH, ``proximity_dominant_vertex_kernel``)
    and, of its face, the vertex with the largest barycentric weight there: the vertex that
    dominates it (B = max barycentric, docs/design.md). On the grid's crossings this is the owner
    partition a perfect flood fill would find (``benchmarks.oracle_partition``).

    Args:
        vertices: (V, 3) float; faces: (F, 3) int (F >= 1); points: (P, 3) float;
        device: where the queries run ("cpu", "cuda", a torch.device).

    Returns:
        (P,) int64 vertex ids.
    """
    import warp as wp

    from ._wp import warp_device
    from .kernels.proximity import proximity_dominant_vertex_kernel

    v, f, p = _checked_query(vertices, faces, points, "dominant_vertices")
    out = np.zeros(len(p), np.int64)
    if len(p) == 0:
        return out
    device = warp_device(torch.device(device))
    mesh = _warp_mesh(v, f, device)
    tri = wp.array(f.astype(np.int32), dtype=wp.int32, device=device)
    for lo in range(0, len(p), _QUERY_BATCH):
        pts = wp.array(p[lo:lo + _QUERY_BATCH], dtype=wp.vec3, device=device)
        dom = wp.empty(len(pts), dtype=wp.int32, device=device)
        wp.launch(proximity_dominant_vertex_kernel, len(pts), [mesh.id, tri, pts, dom], device=device)
        out[lo:lo + len(pts)] = dom.numpy()
    return out


class SurfaceIndex:
    """A triangle mesh's BVH (Warp ``wp.Mesh``), built once for many nearest-point queries.

    Args:
        vertices: (V, 3) float; faces: (F, 3) int (F >= 1), numpy or torch. Torch tensors already on
            ``device`` are used where they are (no host copy of a dense mesh on CUDA).
        device: where the BVH lives and the queries run ("cpu", "cuda", a torch.device).
    """

    def __init__(self, vertices: Any, faces: Any, device: str | torch.device = "cpu"):
        import warp as wp

        from ._wp import on_device, wa, warp_device
        dev = torch.device(device)
        self.device = warp_device(dev)
        v = torch.as_tensor(vertices).detach().to(dev, torch.float32).reshape(-1, 3).contiguous()
        f = torch.as_tensor(faces).detach().to(dev).reshape(-1, 3)
        if len(f) == 0:
            raise ValueError("SurfaceIndex needs at least one face")
        if f.is_floating_point() or f.dtype == torch.bool:
            raise TypeError(f"faces must be integers, got {f.dtype}")
        bad = (f < 0) | (f >= len(v))
        if bool(bad.any()):                          # one read-back for the whole check
            i = int(torch.nonzero(bad.any(1))[0, 0])
            raise ValueError(f"faces[{i}] references a vertex outside 0..{len(v) - 1}")
        self._v, self._f = v, f.to(torch.int32).contiguous()     # the BVH's arrays view these: kept alive
        with on_device(dev):
            self._mesh = wp.Mesh(points=wa(self._v, wp.vec3), indices=wa(self._f.reshape(-1), wp.int32))

    def normals(self, faces: Any) -> np.ndarray:
        """(K, 3) float64 unit normals of the given faces (K,) int (zero for degenerate ones), from the
        float32 vertices as the BVH has them; only these faces' corners come to the host."""
        ids = torch.as_tensor(np.asarray(faces, np.int64).reshape(-1), device=self._f.device)
        corners = self._v[self._f[ids].long()].cpu().numpy()            # (K, 3, 3) float32
        n = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]).astype(np.float64)
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)

    def closest(self, points: Any, max_distance: float = float("inf"), return_faces: bool = False):
        """Each point's nearest surface point: closest (P, 3) float32 and distance (P,) float32, and with
        ``return_faces`` the face it lies on (P,) int32; a point with none within ``max_distance`` keeps
        its place, with distance -1 (face -1)."""
        import warp as wp

        from .kernels.proximity import proximity_closest_point_kernel
        if not max_distance > 0:
            raise ValueError(f"max_distance must be positive, got {max_distance}")
        p = _np(points, np.float32).reshape(-1, 3)
        closest, dist, face = p.copy(), np.full(len(p), -1.0, np.float32), np.full(len(p), -1, np.int32)
        reach = float(min(max_distance, 1.0e30))
        for lo in range(0, len(p), _QUERY_BATCH):
            n = len(p[lo:lo + _QUERY_BATCH])
            pts = wp.array(p[lo:lo + n], dtype=wp.vec3, device=self.device)
            c = wp.empty(n, dtype=wp.vec3, device=self.device)
            d = wp.empty(n, dtype=float, device=self.device)
            fi = wp.empty(n, dtype=wp.int32, device=self.device)
            wp.launch(proximity_closest_point_kernel, n, [self._mesh.id, pts, reach, c, d, fi], device=self.device)
            closest[lo:lo + n], dist[lo:lo + n], face[lo:lo + n] = c.numpy(), d.numpy(), fi.numpy()
        return (closest, dist, face) if return_faces else (closest, dist)


def closest_points(vertices: Any, faces: Any, points: Any, max_distance: float = float("inf"),
                   device: str | torch.device = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Each point's nearest point on a triangle mesh (Warp BVH, ``proximity_closest_point_kernel``).

    Args:
        vertices: (V, 3) float; faces: (F, 3) int (F >= 1); points: (P, 3) float;
        max_distance: points farther than this from the mesh are left where they are;
        device: where the queries run ("cpu", "cuda", a torch.device).

    Returns:
        closest (P, 3) float32 and distance (P,) float32 (-1 where none lies within max_distance).
        For many queries on one mesh, build a ``SurfaceIndex`` once.
    """
    return SurfaceIndex(vertices, faces, device).closest(points, max_distance)


def _checked_query(vertices, faces, points, what):
    """(V,3) float32, (F,3) int64, (P,3) float32 with the mesh's faces checked."""
    v = _np(vertices, np.float32).reshape(-1, 3)
    f = _np(faces, np.int64).reshape(-1, 3)
    p = _np(points, np.float32).reshape(-1, 3)
    if len(f) == 0:
        raise ValueError(f"{what} needs at least one face")
    if f.min() < 0 or f.max() >= len(v):
        bad = int(np.nonzero((f < 0) | (f >= len(v)))[0][0])
        raise ValueError(f"faces[{bad}] references a vertex outside 0..{len(v) - 1}")
    return v, f, p


def _warp_mesh(v, f, device):
    import warp as wp
    return wp.Mesh(points=wp.array(v, dtype=wp.vec3, device=device),
                   indices=wp.array(f.reshape(-1).astype(np.int32), dtype=wp.int32, device=device))


def topology_metrics(vertices: np.ndarray, triangles: np.ndarray) -> dict:
    """Counts of boundary edges, non-manifold edges, connected components, and inconsistent edges:
    edges of exactly two triangles that both walk them the same way (a face oriented against its
    neighbour)."""
    if len(triangles) == 0:
        return {"boundary_edges": 0, "nonmanifold_edges": 0, "components": 0, "inconsistent_edges": 0}
    d = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    e = np.sort(d, axis=1)
    _, inv, counts = np.unique(e, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    forward = np.bincount(inv, weights=(d[:, 0] < d[:, 1]), minlength=len(counts))
    inconsistent = (counts == 2) & (forward != 1)
    labels = component_labels(len(vertices), triangles)
    return {"boundary_edges": int((counts == 1).sum()), "nonmanifold_edges": int((counts > 2).sum()),
            "components": int(len(np.unique(labels[np.unique(triangles)]))),
            "inconsistent_edges": int(inconsistent.sum())}


def compare(ref_vertices, ref_faces, out_vertices, out_triangles, out_quads=None, voxel_size: float | None = None,
            n_points: int = 30000, seed: int = 0) -> dict:
    """All metrics of an output mesh against the original, as a flat dict of floats.

    Args:
        ref_vertices: (V, 3) float, ref_faces: (F, 3) int — the original mesh (world units).
        out_vertices: (V', 3) float, out_triangles: (T, 3) int, out_quads: optional (Q, 4) int.
        voxel_size: the grid's voxel length in world units (for F-scores and face snapping).
    Returns:
        dict with cd, hd, nc, f@0.5v ... f@3v, face_recall, face_precision, faces_out, faces_ref,
        vertices_out, vertices_ref, quad_share, boundary_edges, nonmanifold_edges, components,
        inconsistent_edges.
    """
    rv, rf = weld(ref_vertices, ref_faces)
    ov, ot = weld(out_vertices, _np(out_triangles, np.int64).reshape(-1, 3))
    # the quads must use the same welded indexing as the triangles
    oq = None
    if out_quads is not None and len(out_quads):
        ov_all = _np(out_vertices, np.float64)
        uniq, inv = np.unique(ov_all, axis=0, return_inverse=True)
        ov = uniq
        ot = inv.reshape(-1)[_np(out_triangles, np.int64).reshape(-1, 3)] if len(out_triangles) else ot
        oq = inv.reshape(-1)[_np(out_quads, np.int64).reshape(-1, 4)]
    centre, scale = unit_cube_transform(rv)
    rv_n = (rv - centre) * scale
    ov_n = (ov - centre) * scale
    voxel = (voxel_size or 1.0) * scale
    res = surface_metrics(rv_n, rf, ov_n, triangulate(ot, oq), n_points, seed)
    res.update(vertex_fscores(rv_n, ov_n, voxel))
    res.update(face_metrics(rv_n, rf, ov_n, ot, oq, voxel))
    res.update(topology_metrics(ov_n, triangulate(ot, oq)))
    n_faces = len(ot) + (0 if oq is None else len(oq))
    res.update(vertices_out=int(len(ov)), vertices_ref=int(len(rv)),
               quad_share=(0.0 if oq is None else len(oq) / max(n_faces, 1)),
               face_count_ratio=n_faces / max(len(rf), 1))
    return res
