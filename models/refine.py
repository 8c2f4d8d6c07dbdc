"""``remesh``'s last stage: the decoded mesh refined against the input surface it was made from.

The decoder places a vertex from the generated field alone. On generated fields a few of them (1-6 %
on val16) land far from any surface, tens of voxels off, and those set the Hausdorff distance; the
decoder also leaves fins (a face hanging off an edge of two others, non-manifold there and open on
its other edges) and holes it had no evidence to close. ``remesh`` has what the decoder lacks, the
input surface, so here, in this order:

- ``project_vertices``: every vertex moves to its nearest point of the input (Warp BVH,
  ``bdf_warp.metrics.closest_points``);
- ``remove_fins``: fins, and lone faces (every edge open), go where the rest of the mesh covers the
  surface they span;
- ``fill_holes``: every boundary loop of at most ``max_edges`` (16) edges (the shortest first where
  boundaries meet at a vertex) is closed by ear clipping (the smallest ear first), oriented
  against its neighbours, never adding an edge the mesh already has;
- ``flip_to_surface``: a pair of triangles whose shared diagonal cuts across the surface (more
  than a voxel off it) takes the other diagonal when that at least halves the distance; then
  where the other diagonal's triangles follow the surface's normals better (mean |cos| up by 0.05).

On the 15 val16 meshes the step-7754 flow remeshes on the CPU (``benchmarks/results/models/remesh.md``):
HD 0.081 -> 0.051, |NC| 0.870 -> 0.901, boundary edges 10.4 % -> 3.2 %, non-manifold edges 56 -> 24 a
mesh (the step-10429 flow, lone faces removed too: HD 0.046, |NC| 0.910, boundary 3.0 %). No vertex
is added or removed; ``RefineReport`` counts what moved, what went and what was
filled, and the boundary edges left in no short loop.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import torch


@dataclass
class RefineReport:
    """What ``refine_to_surface`` did: vertices moved (and the largest move, in the mesh's units), fins
    removed, holes filled and triangles added, what stayed open (boundary edges in no short loop,
    loops with no ear to cut), and diagonals flipped."""
    moved_vertices: int = 0
    max_move: float = 0.0
    removed_fins: int = 0
    filled_holes: int = 0
    added_triangles: int = 0
    flipped_edges: int = 0
    left_open: dict = field(default_factory=lambda: {"open_edges": 0, "no_ear": 0})

    def as_dict(self) -> dict:
        return asdict(self)


def project_vertices(vertices: np.ndarray, surface) -> tuple[np.ndarray, np.ndarray]:
    """Each vertex moved to its nearest point of the surface.

    Args:
        vertices: (V, 3) float; surface: ``bdf_warp.metrics.SurfaceIndex`` of the input.
    Returns:
        (V, 3) float32 projected vertices and (V,) float32 distances moved.
    """
    closest, dist = surface.closest(vertices)
    return closest, np.maximum(dist, 0.0)


def _polygon_edges(triangles: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """(E, 2) directed edges a -> b of every triangle and quad, in face order."""
    parts = [np.stack([p, np.roll(p, -1, axis=1)], -1).reshape(-1, 2) for p in (triangles, quads) if len(p)]
    return np.concatenate(parts) if parts else np.zeros((0, 2), np.int64)


def boundary_loops(triangles: np.ndarray, quads: np.ndarray, max_edges: int) -> tuple[list, int]:
    """Short boundary loops: each as its vertices in the order its faces walk them (edge v[i] -> v[i+1]
    belongs to a face), no vertex twice, at most ``max_edges`` edges.

    Where boundaries meet at a vertex (a pinch), a walk could go on along several edges; so each loop
    is the shortest one (breadth-first) that closes a boundary edge not used yet, over the edges not
    used yet. Returns the loops and the number of boundary edges left in none.
    """
    he = _polygon_edges(triangles, quads)
    if len(he) == 0:
        return [], 0
    _, inv, cnt = np.unique(np.sort(he, 1), axis=0, return_inverse=True, return_counts=True)
    bnd = he[cnt[inv.reshape(-1)] == 1]
    out = {}
    for k, a in enumerate(bnd[:, 0].tolist()):
        out.setdefault(a, []).append(k)
    used = np.zeros(len(bnd), bool)
    loops = []
    for k in range(len(bnd)):
        if used[k]:
            continue
        a, b = int(bnd[k, 0]), int(bnd[k, 1])
        path = _shortest_walk(bnd, out, used, b, a, max_edges - 1)
        if path is None:
            continue
        used[[k] + path] = True
        loops.append([a] + [int(bnd[j, 0]) for j in path])
    return loops, int((~used).sum())


def _shortest_walk(bnd, out, used, start: int, goal: int, max_edges: int):
    """The fewest unused boundary edges (their indices) leading from ``start`` to ``goal`` with no
    vertex twice, at most ``max_edges`` of them; None if there is none."""
    if max_edges < 1:
        return None
    came = {start: None}
    frontier = [start]
    for _ in range(max_edges):
        nxt = []
        for v in frontier:
            for k in out.get(v, ()):
                if used[k]:
                    continue
                w = int(bnd[k, 1])
                if w == goal:
                    path = [k]
                    while came[v] is not None:
                        path.append(came[v])
                        v = int(bnd[came[v], 0])
                    return path[::-1]
                if w not in came:
                    came[w] = k
                    nxt.append(w)
        frontier = nxt
        if not frontier:
            break
    return None


def _ear_clip(loop: list, pos: np.ndarray, edges: set) -> list | None:
    """Triangles closing one hole; ``loop`` in fill order (each fill triangle walks the loop's edges
    against their faces). The smallest-area ear first; an ear whose new edge the mesh already has is
    never cut. None when no ear can be cut."""
    poly, tris = list(loop), []
    while len(poly) > 3:
        best, best_area = -1, np.inf
        for i in range(len(poly)):
            p, c, n = poly[i - 1], poly[i], poly[(i + 1) % len(poly)]
            if (min(p, n), max(p, n)) in edges:
                continue
            area = np.linalg.norm(np.cross(pos[c] - pos[p], pos[n] - pos[p]))
            if area < best_area:
                best, best_area = i, area
        if best < 0:
            return None
        p, c, n = poly[best - 1], poly[best], poly[(best + 1) % len(poly)]
        tris.append((p, c, n))
        edges.add((min(p, n), max(p, n)))
        del poly[best]
    tris.append(tuple(poly))
    return tris


def fill_holes(vertices: np.ndarray, triangles: np.ndarray, quads: np.ndarray, max_edges: int = 8):
    """Close every boundary loop of 3..``max_edges`` edges (``boundary_loops``).

    Args:
        vertices: (V, 3) float; triangles: (T, 3) int; quads: (Q, 4) int.
    Returns:
        (T', 3) int64 triangles (the old ones first), the holes filled, and what stayed open:
        ``{"open_edges": boundary edges in no short loop, "no_ear": loops with no ear to cut}``.
    """
    loops, left = boundary_loops(triangles, quads, max_edges)
    skipped = {"open_edges": left, "no_ear": 0}
    if not loops:
        return triangles, 0, skipped
    edges = {(int(min(a, b)), int(max(a, b))) for a, b in _polygon_edges(triangles, quads)}
    faces = {tuple(sorted(t)) for t in triangles.tolist()}
    new, filled = [], 0
    for loop in loops:
        fill = loop[::-1]               # the faces walk v[i] -> v[i+1]; the fill walks it back
        if len(fill) == 3 and tuple(sorted(fill)) in faces:
            skipped["no_ear"] += 1       # the hole is a face already there, the other way round
            continue
        tris = _ear_clip(fill, vertices, edges)
        if tris is None:
            skipped["no_ear"] += 1
            continue
        new += tris
        filled += 1
    if not new:
        return triangles, 0, skipped
    return np.concatenate([triangles, np.asarray(new, np.int64)]), filled, skipped


def remove_fins(vertices: np.ndarray, triangles: np.ndarray, quads: np.ndarray, cover_distance: float,
                max_rounds: int = 8, device="cpu"):
    """Remove the fins: faces on an edge of three or more faces that also have a boundary edge (a
    flap hanging off the surface, which makes the edge non-manifold and leaves its own edges open),
    and lone faces (every edge open: a stray face the hole filling cannot close), where the rest of
    the mesh passes within ``cover_distance`` of the face's centroid (so a fin that is the only
    surface there, a thin plank's side, stays). Rounds until none is left (at most ``max_rounds``).

    Args:
        vertices: (V, 3) float; triangles: (T, 3) int; quads: (Q, 4) int; cover_distance: float, the
            vertices' units.
    Returns:
        the kept triangles (T', 3), the kept quads (Q', 4), and the number of faces removed.
    """
    from bdf_warp.metrics import closest_points, triangulate
    removed = 0
    for _ in range(max_rounds):
        nt = len(triangles)
        he_t = _polygon_edges(triangles, np.zeros((0, 4), np.int64))
        he_q = _polygon_edges(np.zeros((0, 3), np.int64), quads)
        he = np.concatenate([he_t, he_q])
        if len(he) == 0:
            break
        face = np.concatenate([np.repeat(np.arange(nt), 3), nt + np.repeat(np.arange(len(quads)), 4)])
        _, inv, cnt = np.unique(np.sort(he, 1), axis=0, return_inverse=True, return_counts=True)
        c = cnt[inv.reshape(-1)]
        n_faces = nt + len(quads)
        open_edges = np.bincount(face, c == 1, n_faces)
        sides = np.concatenate([np.full(nt, 3), np.full(len(quads), 4)])
        fin = ((np.bincount(face, c >= 3, n_faces) > 0) & (open_edges > 0)) | (open_edges == sides)
        if fin.any() and not fin.all():
            # a fin the rest of the mesh does not pass near is the only surface there: it stays
            polys = [triangles[fin[:nt]], quads[fin[nt:]]]
            centre = np.concatenate([vertices[p].mean(1) for p in polys])
            rest = triangulate(triangles[~fin[:nt]], quads[~fin[nt:]])
            _, d = closest_points(vertices, rest, centre, cover_distance, device=device)
            fin[np.nonzero(fin)[0][d < 0]] = False
        if not fin.any() or fin.all():
            break
        removed += int(fin.sum())
        triangles, quads = triangles[~fin[:nt]], quads[~fin[nt:]]
    return triangles, quads, removed


def _unit(n: np.ndarray) -> np.ndarray:
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-30)


def _flip_pairs(t: np.ndarray, quads: np.ndarray | None):
    """The flippable pairs of ``t``: for each edge a-b of exactly two triangles (a, b, c) and (b, a, d),
    walked both ways, with c != d: arrays a, b, c, d, the two triangles' rows f1, f2, and the set of the
    mesh's edges (quads' too)."""
    he = np.stack([t, np.roll(t, -1, 1)], -1).reshape(-1, 2)        # half-edge 3i+k: t[i,k] -> t[i,k+1]
    if quads is not None and len(quads):
        he = np.concatenate([he, _polygon_edges(np.zeros((0, 3), np.int64), np.asarray(quads, np.int64))])
    key = np.sort(he, 1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    order = np.argsort(inv, kind="stable")
    two = np.nonzero(cnt == 2)[0]
    starts = np.searchsorted(inv[order], two)
    h1, h2 = order[starts], order[starts + 1]
    ok = (he[h1, 0] == he[h2, 1]) & (he[h1, 1] == he[h2, 0]) & (h2 < 3 * len(t))  # both ways, two triangles
    h1, h2 = h1[ok], h2[ok]
    f1, f2 = h1 // 3, h2 // 3
    a, b = he[h1, 0], he[h1, 1]
    c, d = t[f1, (h1 % 3 + 2) % 3], t[f2, (h2 % 3 + 2) % 3]
    k = (c != d) & (f1 != f2)
    return a[k], b[k], c[k], d[k], f1[k], f2[k], {tuple(e) for e in key.tolist()}


def _surface_fit(p: np.ndarray, tris: list, surface) -> tuple[np.ndarray, np.ndarray]:
    """For triangle pairs given as two (x, y, z) index-array triples: the mean |cos| between each
    triangle's normal and the surface's at 4 points of it (centroid and 3 inner points), and the largest
    surface distance at those points, per pair."""
    agree, far = [], []
    for x, y, z in tris:
        n = _unit(np.cross(p[y] - p[x], p[z] - p[x]))
        pts = np.concatenate([(p[x] + p[y] + p[z]) / 3, (2 * p[x] + p[y] + p[z]) / 4,
                              (p[x] + 2 * p[y] + p[z]) / 4, (p[x] + p[y] + 2 * p[z]) / 4])
        _, dist, face = surface.closest(pts, return_faces=True)
        sn = surface.normals(np.maximum(face, 0)).reshape(4, -1, 3)
        agree.append(np.abs((sn * n[None]).sum(-1)).mean(0))
        far.append(dist.reshape(4, -1).max(0))
    return np.mean(agree, 0), np.max(far, 0)


def flip_to_surface(vertices: np.ndarray, triangles: np.ndarray, surface, min_distance: float,
                    quads: np.ndarray | None = None, normal_gain: float = 0.05, max_rounds: int = 4):
    """Flip the diagonal of triangle pairs that follow the surface worse than the other diagonal would.

    For each edge a-b of exactly two triangles (a, b, c) and (b, a, d), walked both ways, against the
    flipped pair (c, a, d), (d, b, c), in two passes of up to ``max_rounds`` rounds:

    1. distance: the surface distance at the edge's midpoint and the two centroids; a pair whose worst
       is over ``min_distance`` flips when the flip at least halves it;
    2. normals: the mean |cos| between the triangles' normals and the surface's (``_surface_fit``);
       a pair flips when that rises by more than ``normal_gain`` and its worst distance grows by at
       most ``min_distance`` (0: no such pass).

    Never onto an edge the mesh already has; the largest gains first, each triangle once a round.

    Args:
        vertices: (V, 3) float; triangles: (T, 3) int; surface: ``bdf_warp.metrics.SurfaceIndex``;
        quads: (Q, 4) int, never flipped, their edges counted.
    Returns:
        the triangles (T, 3) int64 after the flips, and the number of flips.
    """
    p = np.asarray(vertices, np.float64)
    t = np.asarray(triangles, np.int64).copy()
    flips = 0
    for by_normal in (False, True):
        if by_normal and not normal_gain > 0:
            break
        for _ in range(max_rounds):
            if len(t) < 2:
                break
            a, b, c, d, f1, f2, edges = _flip_pairs(t, quads)
            if len(a) == 0:
                break
            if by_normal:
                s_now, d_now = _surface_fit(p, [(a, b, c), (b, a, d)], surface)
                s_new, d_new = _surface_fit(p, [(c, a, d), (d, b, c)], surface)
                gain = s_new - s_now
                cand = np.nonzero((gain > normal_gain) & (d_new <= d_now + min_distance))[0]
            else:
                m = len(a)
                now = np.concatenate([(p[a] + p[b]) / 2, (p[a] + p[b] + p[c]) / 3, (p[b] + p[a] + p[d]) / 3])
                new = np.concatenate([(p[c] + p[d]) / 2, (p[c] + p[a] + p[d]) / 3, (p[d] + p[b] + p[c]) / 3])
                _, dn = surface.closest(np.concatenate([now, new]))
                d_now, d_new = dn[:3 * m].reshape(3, m).max(0), dn[3 * m:].reshape(3, m).max(0)
                gain = d_now - d_new
                cand = np.nonzero((d_now > min_distance) & (d_new <= 0.5 * d_now))[0]
            if len(cand) == 0:
                break
            touched, done = set(), 0
            for k in cand[np.argsort(-gain[cand], kind="stable")].tolist():
                e = (min(c[k], d[k]), max(c[k], d[k]))
                if f1[k] in touched or f2[k] in touched or e in edges:
                    continue
                t[f1[k]] = (c[k], a[k], d[k])
                t[f2[k]] = (d[k], b[k], c[k])
                touched.update((f1[k], f2[k]))
                edges.add(e)
                done += 1
            flips += done
            if done == 0:
                break
    return t, flips


def refine_to_surface(mesh, surface_vertices: torch.Tensor, surface_faces: torch.Tensor, voxel: float, *,
                      project: bool = True, fin_cover_voxels: float = 4.0, max_hole_edges: int = 16,
                      flip_voxels: float = 1.0, surface=None) -> RefineReport:
    """Refine a decoded mesh in place against the surface it was generated from: project its
    vertices, remove its fins, fill its small holes, flip the diagonals that cut across the surface
    (in that order; each step reads the last).

    Args:
        mesh: bdf_warp.BDFMesh (vertices (V, 3) float32, triangles (T, 3) int64, quads (Q, 4) int64),
            in the surface's frame.
        surface_vertices: (S, 3) float; surface_faces: (F, 3) int: the input surface.
        voxel: the grid's voxel size in the mesh's units.
        project: move every vertex to its nearest surface point.
        fin_cover_voxels: remove fins the rest of the mesh passes within this many voxels of (0: none).
        max_hole_edges: close boundary loops of up to this many edges (below 3: none). 16: on the val16
            outputs of the step-15200 flow (H100, seeds 0 and 1) boundary edges 3.3 -> 2.7 % and
            3.0 -> 2.3 % against 8, HD 0.0422 -> 0.0424 and 0.0473 -> 0.0469, |NC| within 0.0003.
        flip_voxels: flip triangle pairs more than this many voxels off the surface (0: none).
        surface: the input's ``bdf_warp.metrics.SurfaceIndex`` when the caller has it (else built here).
    Returns:
        RefineReport (the caller puts ``as_dict()`` in ``mesh.report``).
    """
    if not (np.isfinite(voxel) and voxel > 0):
        raise ValueError(f"voxel must be a positive number, got {voxel!r}")
    rep = RefineReport()
    if mesh.vertices.shape[0] == 0:
        return rep
    dev = mesh.vertices.device
    v = mesh.vertices.detach().cpu().numpy().astype(np.float32)
    t = mesh.triangles.detach().cpu().numpy().astype(np.int64).reshape(-1, 3)
    q = mesh.quads.detach().cpu().numpy().astype(np.int64).reshape(-1, 4)
    if surface is None and (project or flip_voxels > 0):          # the input's BVH, once for both
        from bdf_warp.metrics import SurfaceIndex
        surface = SurfaceIndex(surface_vertices, surface_faces, dev)     # built where the input is
    if project:
        v, moved = project_vertices(v, surface)
        rep.moved_vertices = int((moved > 0).sum())
        rep.max_move = float(moved.max())
    if fin_cover_voxels > 0:
        t, q, rep.removed_fins = remove_fins(v, t, q, fin_cover_voxels * voxel, device=dev)
    if max_hole_edges >= 3:
        n_before = len(t)
        t, rep.filled_holes, rep.left_open = fill_holes(v, t, q, max_hole_edges)
        rep.added_triangles = len(t) - n_before
    if flip_voxels > 0:
        t, rep.flipped_edges = flip_to_surface(v, t, surface, flip_voxels * voxel, quads=q)
    mesh.vertices = torch.from_numpy(np.ascontiguousarray(v, np.float32)).to(dev)
    mesh.triangles = torch.from_numpy(np.ascontiguousarray(t)).to(dev)
    mesh.quads = torch.from_numpy(np.ascontiguousarray(q)).to(dev)
    return rep
