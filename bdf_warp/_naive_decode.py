"""Naive numpy/scipy references for the decoder, used by tests (like pytorch3d's ``_naive``).

* :func:`dual_graph_naive` - DC quads and their dual graph from a grid, in plain numpy.
* :func:`flood_fill_naive` - the paper's flood fill: scipy Dijkstra from a super source
  (``min_only=True``) with weights w(u, v) = exp(alpha (f(v) - f(u))), owners by predecessor
  tracking (Algorithm 1 of the paper's appendix).
* :func:`off_surface_naive` - which output faces leave the band of surface voxels
  (kernels/offsurface.py), with Python sets and loops.
* :func:`khop_seeds_naive` - the k-hop NMS seeds (kernels/seeds.py ``find_seeds``), by repeated
  max dilation in numpy.
* :func:`mesh_edges_naive` - the mesh edges (owner pairs across the fronts) and their front
  lengths (kernels/faces.py ``mesh_edges``), with a Python Counter.
* :func:`fill_holes3_naive` - the 3-edge holes that kernels/holes.py ``fill_holes3`` closes,
  with Python dicts.
* :func:`fill_holes4_naive` - the 4-edge holes that kernels/holes.py ``fill_holes4`` closes,
  with Python dicts.
* :func:`holes_k_naive` - the 5-8 edge holes of kernels/holes.py and the cost of their best
  triangulation (exhaustive over all triangulations, not the dynamic programme).
* :func:`quad_fit_naive` - the sums over a quad's samples under both of its diagonals that the
  edge flips and the 4-edge hole splits decide on (kernels/flips.py ``quad_fits``), in float64.
* :func:`sample_faces_naive` / :func:`face_fit_naive` - the regression placement's two steps
  (kernels/placement.py ``sample_faces`` / ``face_fits``): which face of its owner holds each sample,
  and the least-squares BDF plane of one (vertex, face) pair, in float64 numpy.
* :func:`face_scores` / :func:`vertex_fscore` - the quality measures of docs/design.md.
* :func:`coincident_share_naive` - per face, the share of its samples within a distance of
  another connected component (``bdf_warp.metrics.coincident_share``), by brute force.
* :func:`dominant_vertices_naive` - the vertex that dominates each point's nearest surface point
  (``bdf_warp.metrics.dominant_vertices``), by brute force.
"""
from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

EXP_CLAMP = 40.0   # same exponent clamp as kernels/sssp.py

# TRELLIS.2 corner order per edge axis (docs/encoding.md section 6)
QUAD_OFFSETS = {
    0: ((0, 0, 0), (0, 0, 1), (0, 1, 1), (0, 1, 0)),
    1: ((0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)),
    2: ((0, 0, 0), (0, 1, 0), (1, 1, 0), (1, 0, 0)),
}


def _np(x):
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def dc_quads_naive(coords, intersected):
    """Quads in the decoder's order (voxel-major, then axis).

    Returns ``(quad_vox (Q, 4) int64, quad_edge (Q,) int64 = 3 * voxel + axis)``.
    """
    coords = _np(coords).astype(np.int64)
    inter = _np(intersected).astype(bool)
    index = {tuple(c): i for i, c in enumerate(coords)}
    vox, edges = [], []
    for v, a in zip(*np.nonzero(inter)):
        ids = [index.get(tuple(coords[v] + np.array(o)), -1) for o in QUAD_OFFSETS[int(a)]]
        if min(ids) >= 0:
            vox.append(ids)
            edges.append(3 * v + a)
    return np.array(vox, np.int64).reshape(-1, 4), np.array(edges, np.int64)


def restore_dropped_crossings_naive(coords, intersected, bdf):
    """Reference of kernels/repair.py: put back every edge whose four lattice faces have an
    odd number of intersected edges, that is not intersected and whose four voxels exist; its
    BDF is the mean over the other intersected edges of those faces (float32, in face order).

    Edges are (axis a, start s) with owner voxel s - 1 + e_a; faces (normal n, min corner q).
    Returns ``(intersected (N, 3) bool, bdf (N, 3) float32, restored count)``.
    """
    coords = _np(coords).astype(np.int64)
    inter = _np(intersected).astype(bool)
    bdf = _np(bdf).astype(np.float32)
    eye = np.eye(3, dtype=np.int64)
    row = {tuple(c): i for i, c in enumerate(coords)}

    def faces_of(a, s):
        """The 4 faces holding edge (a, s), face 0 first as the kernel orders them."""
        out = []
        for p in (x for x in range(3) if x != a):
            out += [(3 - a - p, tuple(s)), (3 - a - p, tuple(s - eye[p]))]
        return out

    def edges_of(n, q):
        x1, x2 = (x for x in range(3) if x != n)
        q = np.array(q)
        return [(x1, q), (x1, q + eye[x2]), (x2, q), (x2, q + eye[x1])]

    def flag_row(a, s):
        r = row.get(tuple(s - 1 + eye[a]), -1)
        return r if r >= 0 and inter[r, a] else -1

    parity = {}
    for v, a in zip(*np.nonzero(inter)):
        for fc in faces_of(int(a), coords[v] + 1 - eye[a]):
            parity[fc] = parity.get(fc, 0) ^ 1
    odd = {fc for fc, bit in parity.items() if bit}
    out_i, out_b, restored = inter.copy(), bdf.copy(), 0
    candidates = {(a, tuple(s)) for fc in odd for a, s in edges_of(*fc)}
    for a, s in sorted(candidates):
        s = np.array(s)
        if flag_row(a, s) >= 0 or not all(fc in odd for fc in faces_of(a, s)):
            continue
        owner = s - 1 + eye[a]
        p1, p2 = (x for x in range(3) if x != a)
        rows = [row.get(tuple(owner + d1 * eye[p1] + d2 * eye[p2]), -1) for d2 in (0, 1) for d1 in (0, 1)]
        if min(rows) < 0:
            continue
        total, count = np.float32(0.0), 0
        for fc in faces_of(a, s):
            for b, t in edges_of(*fc):
                if b == a and np.array_equal(t, s):
                    continue
                r = flag_row(b, t)
                if r >= 0:
                    total = np.float32(total + bdf[r, b])
                    count += 1
        out_i[rows[0], a] = True
        out_b[rows[0], a] = np.float32(total / np.float32(count)) if count else np.float32(0.5)
        restored += 1
    return out_i, out_b, restored


def dual_graph_naive(quad_vox):
    """Undirected dual-graph edges (E, 2) int64 (u < v): quads sharing a side (adjacent corners)."""
    sides = {}
    for q, vs in enumerate(np.asarray(quad_vox)):
        for i in range(4):
            key = tuple(sorted((int(vs[i]), int(vs[(i + 1) % 4]))))
            sides.setdefault(key, []).append(q)
    edges = set()
    for qs in sides.values():
        for i in range(len(qs)):
            for j in range(i + 1, len(qs)):
                edges.add((min(qs[i], qs[j]), max(qs[i], qs[j])))
    return np.array(sorted(edges), np.int64).reshape(-1, 2)


def dual_graph_matched_naive(coords, quad_edge, f, normal, bend=(0.0, 0.0), rescue=True):
    """Undirected dual-graph edges (E, 2) int64 (u < v) with non-manifold sides matched.

    Loops over every side (voxel p, p + e_d) in Python: its 4 slots are the b- and c-edges of p,
    the b-edge of p - e_c and the c-edge of p - e_b (b = d+1, c = d+2 mod 3). Sides of <= 2 quads
    connect their pair; 4 quads -> the perfect matching of least summed cost, 3 -> the cheapest
    pair, cost = |f(u) - f(v)| + w (1 - |cos(n_u, n_v)|) with w = bend[0] (3 quads) or bend[1]
    (4); ties -> first in slot order. With ``rescue``, a quad left with no edge joins its cheapest
    partner at each of its non-manifold sides (3-quad weight).

    Returns ``(edges, gaps)``: gaps (S,) float64, per non-manifold side, the cost margin between
    the chosen and the next option (near 0 means float rounding may pick either).
    """
    coords = _np(coords).astype(np.int64)
    qe = _np(quad_edge).astype(np.int64)
    f = _np(f).astype(np.float64)
    nrm = _np(normal).astype(np.float64)
    nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-30)
    index = {tuple(c): i for i, c in enumerate(coords)}
    quad_of = {int(e): q for q, e in enumerate(qe)}

    def cost(u, v, w):
        return abs(f[u] - f[v]) + w * (1.0 - abs(float(nrm[u] @ nrm[v])))

    def slots(p, d):
        b, c = (d + 1) % 3, (d + 2) % 3
        ob, oc = np.eye(3, dtype=np.int64)[b], np.eye(3, dtype=np.int64)[c]
        pc, pb = index.get(tuple(coords[p] - oc), -1), index.get(tuple(coords[p] - ob), -1)
        cand = [3 * p + b, 3 * p + c, 3 * pc + b if pc >= 0 else -1, 3 * pb + c if pb >= 0 else -1]
        return [quad_of.get(e, -1) if e >= 0 else -1 for e in cand]

    pairs_of = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    chosen, nonmanifold, gaps = {}, [], []
    for p in range(len(coords)):
        for d in range(3):
            if tuple(coords[p] + np.eye(3, dtype=np.int64)[d]) not in index:
                continue
            s = slots(p, d)
            present = [x for x in range(4) if s[x] >= 0]
            if len(present) <= 2:
                sel = [(x, y) for x, y in pairs_of if s[x] >= 0 and s[y] >= 0]
            elif len(present) == 4:
                w = bend[1]
                opts = [((0, 1), (2, 3)), ((0, 2), (1, 3)), ((0, 3), (1, 2))]
                c = [cost(s[a], s[b], w) + cost(s[x], s[y], w) for (a, b), (x, y) in opts]
                k = int(np.argmin(c))
                sel = list(opts[k])
                gaps.append(sorted(c)[1] - c[k])
            else:
                cand = [(x, y) for x, y in pairs_of if s[x] >= 0 and s[y] >= 0]
                c = [cost(s[x], s[y], bend[0]) for x, y in cand]
                k = int(np.argmin(c))
                sel = [cand[k]]
                gaps.append(sorted(c)[1] - c[k])
            chosen[(p, d)] = {(min(s[x], s[y]), max(s[x], s[y])) for x, y in sel}
            if len(present) > 2:
                nonmanifold.append((p, d, s))
    edges = set().union(*chosen.values()) if chosen else set()
    if rescue:
        has_edge = set(u for e in edges for u in e)
        extra = set()
        for p, d, s in nonmanifold:
            for x in range(4):
                if s[x] >= 0 and s[x] not in has_edge:
                    c = [(cost(s[x], s[y], bend[0]), y) for y in range(4) if y != x and s[y] >= 0]
                    y = min(c, key=lambda t: t[0])[1]    # first minimum: smallest slot
                    extra.add((min(s[x], s[y]), max(s[x], s[y])))
        edges |= extra
    return np.array(sorted(edges), np.int64).reshape(-1, 2), np.array(gaps, np.float64)


def flood_fill_naive(n_nodes: int, edges, f, seeds, alpha: float, source_owner=None):
    """Multi-source flood fill with scipy's Dijkstra.

    Args:
        n_nodes: number of nodes Q.
        edges: (E, 2) int undirected edges.
        f: (Q,) float node BDF values.
        seeds: (S,) int seed node ids; seed index s is the owner label.
        alpha: weight sharpness.
        source_owner: optional (Q,) int: nodes with source_owner[v] = s >= 0 are sources of
            seed s (used instead of ``seeds``, as ``kernels.sssp.flood_fill`` does).

    Returns:
        ``(dist (Q,) float64, owner (Q,) int64)``; unreached nodes have inf and -1. Weights are
        computed in float32 as the Warp kernels do, distances accumulate in float64.
    """
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    f = np.asarray(f, np.float32)
    seeds = np.asarray(seeds, np.int64)
    seed_index = np.full(n_nodes, -1, np.int64)
    if source_owner is None:
        seed_index[seeds] = np.arange(len(seeds))
    else:
        seed_index = np.asarray(source_owner, np.int64).copy()
        seeds = np.nonzero(seed_index >= 0)[0]
    u, v = edges[:, 0], edges[:, 1]
    c = np.float32(EXP_CLAMP)
    w_uv = np.exp(np.clip(np.float32(alpha) * (f[v] - f[u]), -c, c)).astype(np.float32)
    w_vu = np.exp(np.clip(np.float32(alpha) * (f[u] - f[v]), -c, c)).astype(np.float32)
    rows = np.concatenate([u, v])
    cols = np.concatenate([v, u])
    data = np.concatenate([w_uv, w_vu]).astype(np.float64)
    g = sp.csr_matrix((data, (rows, cols)), shape=(n_nodes, n_nodes))
    if len(seeds) == 0:
        return np.full(n_nodes, np.inf), np.full(n_nodes, -1, np.int64)
    # min_only=True is the super source: one Dijkstra from all seeds at once
    dist, pred, sources = dijkstra(g, directed=True, indices=seeds, min_only=True,
                                   return_predecessors=True)
    # Owners by predecessor tracking (Algorithm 1). The paper walks nodes in order of distance;
    # with tiny clamped weights a node can tie its predecessor in float64, so follow the
    # predecessor chains to their seed instead (pointer jumping), which is order-free.
    root = np.where(pred >= 0, pred, np.arange(n_nodes))
    while True:
        nxt = root[root]
        if np.array_equal(nxt, root):
            break
        root = nxt
    owner = np.where(np.isfinite(dist), seed_index[root], -1)
    # scipy's own source labels must agree with the predecessor walk
    src = np.where(sources >= 0, seed_index[np.maximum(sources, 0)], -1)
    if not np.array_equal(src, owner):
        raise RuntimeError("internal error: predecessor owners disagree with scipy's sources")
    return dist, owner


def off_surface_naive(coords, lo, h, vertices, triangles, quads, max_steps: int = 1024):
    """Per face (triangles, then quads as (0, 1, 2) + (0, 2, 3)): True when a sample of the
    barycentric lattice with ``m = clip(ceil(longest edge / h), 1, max_steps)`` steps an edge has
    no grid voxel in its 3x3x3 voxel neighbourhood. ``lo``, ``h`` (3,). Float32 arithmetic in the
    kernel's order: decoded vertices often lie on voxel planes, where float64 floors differently.
    """
    occupied = set(map(tuple, _np(coords).astype(np.int64).tolist()))
    f32 = np.float32
    lo, h = np.asarray(lo, f32), np.asarray(h, f32)
    p = ((np.asarray(_np(vertices), f32) - lo) / h).astype(f32)
    around = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)]

    def off(tri):
        a, b, c = p[tri[0]], p[tri[1]], p[tri[2]]
        longest = max(np.linalg.norm(b - a), np.linalg.norm(c - b), np.linalg.norm(a - c))
        m = int(np.clip(np.ceil(longest), 1, max_steps))
        inv = f32(1.0) / f32(m)
        for u in range(m + 1):
            for v in range(m - u + 1):
                q = np.floor(a + (b - a) * (f32(u) * inv) + (c - a) * (f32(v) * inv)).astype(np.int64)
                if not any((q[0] + x, q[1] + y, q[2] + z) in occupied for x, y, z in around):
                    return True
        return False

    flags = [off(t) for t in np.asarray(_np(triangles)).reshape(-1, 3)]
    flags += [off(qd[[0, 1, 2]]) or off(qd[[0, 2, 3]]) for qd in np.asarray(_np(quads)).reshape(-1, 4)]
    return np.array(flags, dtype=bool)


def khop_seeds_naive(row, col, f, k: int, threshold: float) -> set:
    """Nodes whose (BDF, then smaller id) beats every node within k hops and whose BDF reaches
    ``threshold``; row/col: the dual graph's CSR (numpy)."""
    f = np.asarray(f, np.float64)
    n = len(f)
    order = np.lexsort((np.arange(n)[::-1], f))        # rank: larger f, then smaller id, is larger
    rank = np.empty(n, np.int64)
    rank[order] = np.arange(n)
    best = rank.copy()
    for _ in range(k):
        nb = best.copy()
        for u in range(n):
            if row[u + 1] > row[u]:
                nb[u] = max(best[u], best[col[row[u]:row[u + 1]]].max())
        best = nb
    return {u for u in range(n) if best[u] == rank[u] and f[u] >= threshold}


def persistent_seeds_naive(row, col, f, threshold: float, persistence: float, protect: float = math.inf,
                           f_test=None, persistence_test: float | None = None, max_rounds: int = 32) -> dict:
    """Serial reference of ``kernels.seeds.persistent_seeds``: steepest-ascent basins, then
    rounds of persistence merges, each basin spilling into the highest qualifying saddle.

    Nodes are ordered by (max(f, 0), smaller id); a node with f >= ``protect`` is its own peak
    and never merges. Basin P merges into a neighbouring basin Q whose peak beats P's (higher f,
    then higher f_test, then smaller id) across the edge u-v with the highest saddle
    min(f[u], f[v]) (ties: the larger Q) when f[P] - saddle <= ``persistence`` and the same
    descent on ``f_test`` is at most ``persistence_test`` (float32 arithmetic, as the kernels).

    Returns dict: seeds (sorted list), basin (Q,) int64, local_maxima, merge_rounds.
    """
    f = np.asarray(f, np.float32)
    n = len(f)
    ft = f if f_test is None else np.asarray(f_test, np.float32)
    per = np.float32(persistence)
    pt = per if f_test is None else np.float32(persistence_test)
    protect = np.float32(min(protect, 3.0e38))
    key = np.maximum(f, np.float32(0)).astype(np.float64)

    def nbrs(u):
        return col[row[u]:row[u + 1]]

    def root(ptr, u):
        while ptr[u] != u:
            u = ptr[u]
        return u

    ptr = np.arange(n)
    for u in range(n):
        if f[u] >= protect:
            continue
        best = u
        for v in nbrs(u):
            if (key[v], -v) > (key[best], -best):
                best = v
        ptr[u] = best
    basin = np.array([root(ptr, u) for u in range(n)])
    local_maxima = int((basin == np.arange(n)).sum())

    def beats(q, p):
        if f[q] != f[p]:
            return f[q] > f[p]
        if ft[q] != ft[p]:
            return ft[q] > ft[p]
        return q < p

    rounds = 0
    for rounds in range(1, max_rounds + 1):
        spill = {}
        for u in range(n):
            p = basin[u]
            if f[p] >= protect:
                continue
            for v in nbrs(u):
                q = basin[v]
                if q == p or not beats(q, p):
                    continue
                sdl = min(f[u], f[v])
                if sdl >= np.float32(f[p] - per) and min(ft[u], ft[v]) >= np.float32(ft[p] - pt):
                    cand = (max(float(sdl), 0.0), int(q))
                    if p not in spill or cand > spill[p]:
                        spill[p] = cand
        if not spill:
            break
        parent = np.arange(n)
        for p, (_s, q) in spill.items():
            parent[p] = q
        basin = np.array([root(parent, b) for b in basin])
    seeds = [u for u in range(n) if basin[u] == u and f[u] >= np.float32(threshold)]
    return dict(seeds=seeds, basin=basin, local_maxima=local_maxima, merge_rounds=rounds)


def mesh_edges_naive(row, col, owner) -> dict:
    """{(a, b): front length} over dual edges u-v whose ends have different owners >= 0 (a < b)."""
    from collections import Counter
    c = Counter()
    for u in range(len(row) - 1):
        for v in col[row[u]:row[u + 1]]:
            ou, ov = int(owner[u]), int(owner[v])
            if v > u and ou >= 0 and ov >= 0 and ou != ov:
                c[(min(ou, ov), max(ou, ov))] += 1
    return dict(c)


def _rotate_min(t):
    i = int(np.argmin(t))
    return tuple(int(x) for x in (t[i:] + t[:i]))


def fill_holes3_naive(triangles, quads) -> set:
    """The triangles ``kernels/holes.py`` ``fill_holes3`` adds, rotation-normalised.

    A hole: three boundary edges (each in exactly one face) forming a triangle a-b-c whose edges
    belong to three different faces; a hole sharing an edge with another hole stays open. The
    new triangle walks its smallest-key edge against the face beside it.
    """
    faces = [list(map(int, t)) for t in triangles] + [list(map(int, q)) for q in quads]
    use, owner_face, walks = {}, {}, {}
    for fi, fc in enumerate(faces):
        for i in range(len(fc)):
            a, b = fc[i], fc[(i + 1) % len(fc)]
            e = (min(a, b), max(a, b))
            use[e] = use.get(e, 0) + 1
            owner_face[e] = fi
            walks[e] = (a, b)
    boundary = {e for e, n in use.items() if n == 1}
    adj = {}
    for a, b in boundary:
        adj.setdefault(a, set()).add(b)
        adj.setdefault(b, set()).add(a)
    holes = set()
    for a, b in boundary:
        for c in adj[a] & adj[b]:
            tri = tuple(sorted((a, b, c)))
            es = [(tri[0], tri[1]), (tri[0], tri[2]), (tri[1], tri[2])]
            if len({owner_face[e] for e in es}) == 3:
                holes.add(tri)
    edge_holes = {}
    for h in holes:
        for e in ((h[0], h[1]), (h[0], h[2]), (h[1], h[2])):
            edge_holes[e] = edge_holes.get(e, 0) + 1
    out = set()
    for h in holes:
        es = [(h[0], h[1]), (h[0], h[2]), (h[1], h[2])]
        if any(edge_holes[e] != 1 for e in es):
            continue
        first = min(es)                                  # keys a << 32 | b order like the tuples
        a, b = walks[first]                              # the face beside it walks a -> b
        c = [x for x in h if x not in first][0]
        out.add(_rotate_min([b, a, c]))                  # so the new triangle walks b -> a
    return out


def fill_holes4_naive(triangles, quads, positions):
    """The triangles ``kernels/holes.py`` ``fill_holes4`` adds, as a set of rotation-normalised
    (a, b, c) tuples.

    A 4-cycle a-b-c-d of boundary edges (used by one face) is a hole when its four edges belong
    to four different faces and neither diagonal is an edge of any face; candidates sharing a
    boundary edge or a diagonal are dropped. The hole walks edge (a, b) against the face beside it and is split
    along the shorter diagonal (``positions`` (V, 3)).
    """
    tris = [tuple(int(x) for x in t) for t in np.asarray(_np(triangles)).reshape(-1, 3)]
    faces = tris + [tuple(int(x) for x in q) for q in np.asarray(_np(quads)).reshape(-1, 4)]
    pos = np.asarray(_np(positions), np.float32)
    users, directed = {}, {}
    for fid, fc in enumerate(faces):
        for i in range(len(fc)):
            a, b = fc[i], fc[(i + 1) % len(fc)]
            users.setdefault((min(a, b), max(a, b)), []).append(fid)
            directed[(a, b)] = fid
    boundary = {e: fs[0] for e, fs in users.items() if len(fs) == 1}
    at = {}
    for a, b in boundary:
        at.setdefault(a, []).append((a, b))
        at.setdefault(b, []).append((a, b))
    other = lambda e, x: e[1] if e[0] == x else e[0]
    holes, use = [], {}
    for (a, b) in boundary:
        for ej in at[a]:
            for el in at[b]:
                d, c = other(ej, a), other(el, b)
                if len({a, b, c, d}) < 4:
                    continue
                em = (min(c, d), max(c, d))
                cyc = [(a, b), ej, el, em]
                if em not in boundary or min(cyc) != (a, b) or len(set(cyc)) < 4:
                    continue
                if len({boundary[e] for e in cyc}) < 4:
                    continue
                if (min(a, c), max(a, c)) in users or (min(b, d), max(b, d)) in users:
                    continue
                poly = (b, a, d, c) if (a, b) in directed and directed[(a, b)] == boundary[(a, b)] else (a, b, c, d)
                holes.append((poly, cyc))
                for e in cyc:
                    use[e] = use.get(e, 0) + 1
    diagonals = {}
    for poly, _ in holes:
        for d in ((poly[0], poly[2]), (poly[1], poly[3])):
            d = (min(d), max(d))
            diagonals[d] = diagonals.get(d, 0) + 1
    out = set()
    for poly, cyc in holes:
        if any(use[e] != 1 for e in cyc):
            continue
        if any(diagonals[(min(d), max(d))] > 1 for d in ((poly[0], poly[2]), (poly[1], poly[3]))):
            continue
        s = 1 if np.linalg.norm(pos[poly[1]] - pos[poly[3]]) < np.linalg.norm(pos[poly[0]] - pos[poly[2]]) else 0
        p = [poly[(s + i) % 4] for i in range(4)]
        for t in ((p[0], p[1], p[2]), (p[0], p[2], p[3])):
            r = t.index(min(t))
            out.add(t[r:] + t[:r])
    return out


def _triangulations(i, j):
    """All triangulations of polygon vertices i..j (as lists of (i, m, j) index triples)."""
    if j - i < 2:
        return [[]]
    out = []
    for m in range(i + 1, j):
        for left in _triangulations(i, m):
            for right in _triangulations(m, j):
                out.append(left + right + [(i, m, j)])
    return out


def _face_others(tri, s):
    """The two vertices of triangle ``tri`` other than s, in the face's order (as nms_face_others)."""
    a, b, c = (int(x) for x in tri)
    return (c, b) if a == s else (a, c) if b == s else (a, b)


def _projected_barycentrics(x, tri, s, p):
    """(w_s, w_a, w_b) of points p (N, 3) projected on triangle ``tri`` of vertex s; None if degenerate."""
    a, b = _face_others(tri, s)
    v, pa, pb = x[s], x[a], x[b]
    n = np.cross(pa - v, pb - v)
    nl = np.linalg.norm(n)
    if nl < 1e-20 or np.linalg.norm(pb - pa) < 1e-20:
        return None
    n = n / nl
    q = p - np.outer((p - v) @ n, n)
    wv = np.cross(pa - q, pb - q) @ n / nl
    wa = np.cross(pb - q, v - q) @ n / nl
    return np.stack([wv, wa, 1.0 - wv - wa], 1)


def quad_fit_naive(owners, corners, positions, samples, sample_owner, f, max_dist: float):
    """Per quad r with owner vertices owners[r] (4,) and corner vertices corners[r] (4,) (ids into
    positions (V, 3)): over the samples (N, 3) owned by its 4 owners that lie in it under both
    splits (barycentrics >= -1e-3, within max_dist of the planes), (sum of squared residuals of f
    split along corner 0-2, the same along 1-3, sum of squared differences of the two
    predictions, number of samples). Returns (R, 4) float64."""
    owners, corners = np.asarray(owners), np.asarray(corners)
    X, P, F, O = (np.asarray(a, np.float64) for a in (positions, samples, f, sample_owner))
    out = np.zeros((len(owners), 4))
    by_owner = {}
    for j, own in enumerate(O.astype(np.int64).tolist()):
        by_owner.setdefault(own, []).append(j)
    for r, (o, q) in enumerate(zip(owners, corners)):
        q0, q1, q2, q3 = X[q]
        js = [j for own in o for j in by_owner.get(int(own), ())]
        if not js:
            continue
        p, fj = P[js], F[js]
        s02 = _split_pred_rows(p, q0, q1, q2, q3)
        s13 = _split_pred_rows(p, q1, q2, q3, q0)
        keep = (np.minimum(s02[1], s13[1]) >= -1e-3) & (np.maximum(s02[2], s13[2]) <= max_dist)
        out[r] = [((fj - s02[0]) ** 2)[keep].sum(), ((fj - s13[0]) ** 2)[keep].sum(),
                  ((s02[0] - s13[0]) ** 2)[keep].sum(), float(keep.sum())]
    return out


def _split_pred_rows(p, a, b, c, d):
    """Quad abcd split along a-c, for every row of p (k, 3): (predicted BDF, smallest barycentric,
    plane distance) from the triangle of the two that holds the point best (float64)."""
    def bary(a, b, c):
        n = np.cross(b - a, c - a)
        n2 = float(n @ n)
        if n2 <= 0.0:
            k = len(p)
            return np.full((k, 3), -1.0), np.full(k, 1e30)
        wa = np.cross(c - b, p - b) @ n / n2
        wb = np.cross(a - c, p - c) @ n / n2
        return np.stack([wa, wb, 1.0 - wa - wb], 1), np.abs((p - a) @ n) / np.sqrt(n2)
    w1, d1 = bary(a, b, c)
    w2, d2 = bary(a, c, d)
    first = w1.min(1) >= w2.min(1)
    w = np.where(first[:, None], w1, w2)
    return w.max(1), w.min(1), np.where(first, d1, d2)


def flip_edges_naive(triangles, quads, positions, samples, f, owner, voxel: float, rounds: int = 2,
                     max_dist: float = 2.0, rel_margin: float = 0.25, abs_margin: float = 1e-3, z: float = 2.0,
                     min_samples: int = 3, fold_tol: float = 1.0) -> dict:
    """Serial float64 reference of ``kernels.flips.flip_edges`` (module docstring there).

    Per round: every interior edge u-v of two triangles (u, v, x), (v, u, y) (the reference
    triangle walks u -> v; where both walk it one way, the larger triangle is the reference)
    whose flip would not duplicate an edge and whose quad is convex (up to ``fold_tol`` voxels
    of fold) is fitted on the samples of its four vertices (``quad_fit_naive``, corners
    (v, x, u, y)); it is a candidate when the other diagonal lowers the squared residual by
    more than ``rel_margin * ssr + abs_margin`` and by ``z`` noise deviations. A candidate whose
    gain beats (ties: the smaller edge key) every other candidate edge of its two triangles
    flips, unless a smaller edge key makes the same new edge; winners become (v, x, y), (x, u, y).

    Args: triangles (T, 3), quads (Q, 4), positions (V, 3), samples (N, 3), f (N,), owner (N,)
    (the sample's vertex, -1 none); voxel: world voxel size (``max_dist``, ``fold_tol`` in voxels).

    Returns dict: triangles (T, 3) int64 after the flips, flipped (int), examined (convex interior
    quads of the first round), and per round ``gains``: {(min, max) edge: gain} of its candidates.
    """
    tris = np.array(_np(triangles), np.int64).reshape(-1, 3)
    quads = np.asarray(_np(quads), np.int64).reshape(-1, 4)
    X = np.asarray(_np(positions), np.float64)
    nt = len(tris)
    flipped, examined, gains_per_round = 0, 0, []
    key = lambda a, b: (min(a, b), max(a, b))
    for rnd in range(rounds):
        halves = {}
        for t in range(nt):
            for i in range(3):
                halves.setdefault(key(tris[t, i], tris[t, (i + 1) % 3]), []).append(3 * t + i)
        for qd in quads:
            for i in range(4):
                halves.setdefault(key(qd[i], qd[(i + 1) % 4]), []).append(-1)
        cands, owners, corners, edges_of = {}, [], [], []
        for e, hs in halves.items():
            if len(hs) != 2 or min(hs) < 0:
                continue
            (t1, i1), (t2, i2) = divmod(hs[0], 3), divmod(hs[1], 3)
            u, v, a, b = tris[t1, i1], tris[t1, (i1 + 1) % 3], tris[t2, i2], tris[t2, (i2 + 1) % 3]
            if not (a == v and b == u):
                if a != u or b != v:
                    continue
                xa, ya = tris[t1, (i1 + 2) % 3], tris[t2, (i2 + 2) % 3]
                if np.linalg.norm(np.cross(X[v] - X[u], X[ya] - X[u])) > \
                        np.linalg.norm(np.cross(X[v] - X[u], X[xa] - X[u])):
                    (t1, i1), (t2, i2) = (t2, i2), (t1, i1)
                    u, v = tris[t1, i1], tris[t1, (i1 + 1) % 3]
            x, y = tris[t1, (i1 + 2) % 3], tris[t2, (i2 + 2) % 3]
            if x == y or key(x, y) in halves:
                continue
            pu, pv, px, py = X[u], X[v], X[x], X[y]
            n = np.cross(pv - pu, px - pu) + np.cross(pu - pv, py - pv)
            side = lambda a, b, p: np.dot(np.cross(b - a, p - a), n)
            if side(px, py, pu) * side(px, py, pv) >= 0:
                continue
            if side(pu, pv, px) * side(pu, pv, py) >= 0:
                el = np.linalg.norm(pv - pu)
                dx = np.linalg.norm(np.cross(pv - pu, px - pu))
                dy = np.linalg.norm(np.cross(pv - pu, py - pu))
                if min(dx, dy) >= fold_tol * voxel * el:
                    continue
            owners.append((u, v, x, y))
            corners.append((v, x, u, y))
            edges_of.append((e, (t1, t2), (u, v, x, y)))
        if rnd == 0:
            examined = len(edges_of)
        fits = quad_fit_naive(owners, corners, X, samples, owner, f, max_dist * voxel) if owners else []
        for (e, tt, uvxy), fit in zip(edges_of, fits):
            ssr_cur, ssr_alt, dd, cnt = fit
            if cnt < min_samples:
                continue
            g = ssr_cur - ssr_alt
            if g > rel_margin * ssr_cur + abs_margin and g > z * 2.0 * np.sqrt(ssr_alt / cnt * dd):
                cands[e] = (g, tt, uvxy)
        gains_per_round.append({e: c[0] for e, c in cands.items()})
        if not cands:
            break
        winners = {}
        for e, (g, (t1, t2), (u, v, x, y)) in cands.items():
            others = {key(tris[t, i], tris[t, (i + 1) % 3]) for t in (t1, t2) for i in range(3)} - {e}
            if all(o not in cands or g > cands[o][0] or (g == cands[o][0] and e < o) for o in others):
                nk = key(x, y)
                if nk not in winners or e < winners[nk]:
                    winners[nk] = e
        for e in winners.values():
            _g, (t1, t2), (u, v, x, y) = cands[e]
            tris[t1] = (v, x, y)
            tris[t2] = (x, u, y)
            flipped += 1
    return dict(triangles=tris, flipped=flipped, examined=examined, gains=gains_per_round)


def sample_faces_naive(positions, owner, crossing, triangles, min_bary):
    """face_of (Q,) int64 of the regression placement: among the faces of a sample's owner, the one
    whose projection holds it best (largest smallest barycentric; ties: the smaller face id) if
    that reaches ``min_bary`` and the owner's barycentric is its largest there, else -1.

    positions (S, 3) vertex positions, owner (Q,) seed per node, crossing (Q, 3), triangles (T, 3).
    Returns (face_of, margin): margin (Q,) is how far the sample is from changing its answer (the
    smallest of: best minus second-best score, |best - min_bary|, w_s minus the other two), so a
    test can leave out the near-ties float32 may decide either way (a sample at the vertex ties
    every face at 0)."""
    x = np.asarray(_np(positions), np.float64)
    own = np.asarray(_np(owner), np.int64)
    p = np.asarray(_np(crossing), np.float64)
    tri = np.asarray(_np(triangles), np.int64)
    out = np.full(len(own), -1, np.int64)
    margin = np.full(len(own), np.inf)
    faces_of = [[] for _ in range(len(x))]
    for t, face in enumerate(tri):
        for s in set(face.tolist()):
            faces_of[s].append(t)
    for s in range(len(x)):
        nodes = np.nonzero(own == s)[0]
        if len(nodes) == 0 or not faces_of[s]:
            continue
        best = np.full(len(nodes), -1e9)
        second = np.full(len(nodes), -1e9)
        best_w = np.zeros((len(nodes), 3))
        best_t = np.full(len(nodes), -1, np.int64)
        for t in sorted(faces_of[s]):
            w = _projected_barycentrics(x, tri[t], s, p[nodes])
            if w is None:
                continue
            score = w.min(1)
            better = score > best
            second = np.where(better, best, np.maximum(second, score))
            best[better], best_w[better], best_t[better] = score[better], w[better], t
        ok = (best >= min_bary) & (best_t >= 0) & (best_w[:, 0] >= best_w[:, 1]) & (best_w[:, 0] >= best_w[:, 2])
        out[nodes[ok]] = best_t[ok]
        margin[nodes] = np.minimum.reduce([best - second, np.abs(best - min_bary),
                                           best_w[:, 0] - np.maximum(best_w[:, 1], best_w[:, 2])])
    return out, np.abs(margin)


def face_fit_naive(positions, s, t, triangles, seeds, crossing, f, owner, face_of, normal, min_f, min_samples,
                   reach, normal_agree=0.95):
    """The 12 numbers of kernels/placement.py ``place_face_solve`` for vertex s in face t, in float64: ordinary
    least squares f ~ g1 (d . e1) + g2 (d . e2) + g0 over the samples of s in face t (d = sample - x_s,
    e1, e2 in the face plane) with f >= min_f, a DC normal within ``normal_agree`` of the face's and
    |d| <= reach; then (unit gradient m (3), level offset (1 - g0) / |g|, level weight, mean sample
    normal (3), plane offset, samples, residual variance, |g|). All zeros when there is no fit."""
    x = np.asarray(_np(positions), np.float64)
    tri = np.asarray(_np(triangles), np.int64)
    out = np.zeros(12)
    a, c = _face_others(tri[t], s)
    x0 = x[s]
    n = np.cross(x[a] - x0, x[c] - x0)
    nl, el = np.linalg.norm(n), np.linalg.norm(x[a] - x0)
    if nl < 1e-20 or el < 1e-20:
        return out
    n, e1 = n / nl, (x[a] - x0) / el
    e2 = np.cross(n, e1)
    nodes = np.nonzero((np.asarray(_np(owner)) == s) & (np.asarray(_np(face_of)) == t))[0]
    nodes = nodes[nodes != int(_np(seeds)[s])]
    fv = np.asarray(_np(f), np.float64)[nodes]
    nu = np.asarray(_np(normal), np.float64)[nodes]
    d = np.asarray(_np(crossing), np.float64)[nodes] - x0
    keep = (fv >= min_f) & (np.abs(nu @ n) >= normal_agree * np.linalg.norm(nu, axis=1)) & \
        (np.linalg.norm(d, axis=1) <= reach)
    fv, nu, d = fv[keep], nu[keep], d[keep]
    cnt = len(fv)
    if cnt < min_samples:
        return out
    z = np.stack([d @ e1, d @ e2, np.ones(cnt)], 1)
    M, r = z.T @ z, z.T @ fv
    if abs(np.linalg.det(M)) < 1e-30:
        return out
    Mi = np.linalg.inv(M)
    sol = Mi @ r
    g = sol[0] * e1 + sol[1] * e2
    gl = np.linalg.norm(g)
    nsum = (nu * np.where(nu @ n < 0, -1.0, 1.0)[:, None]).sum(0)
    nsl = np.linalg.norm(nsum)
    if gl < 1e-12 or Mi[2, 2] <= 0 or nsl <= 0:
        return out
    var = max((fv @ fv - sol @ r) / max(cnt - 3, 1), 1e-6)
    pn = nsum / nsl
    out[:] = [*(g / gl), (1 - sol[2]) / gl, gl * gl / (Mi[2, 2] * var), *pn, pn @ d.mean(0), cnt, var, gl]
    return out


def triangles_fit_naive(triangles, positions, crossing, f, nodes, max_dist):
    """(sum of squared residuals, samples, area) of samples ``nodes`` under ``triangles``: each
    sample counts in every triangle whose projection holds it (barycentrics >= -1e-3) within
    ``max_dist`` of its plane; residual = f - its largest barycentric there."""
    pos = np.asarray(_np(positions), np.float64)
    p = np.asarray(_np(crossing), np.float64)[nodes]
    fv = np.asarray(_np(f), np.float64)[nodes]
    ssr, cnt, area = 0.0, 0, 0.0
    for t in triangles:
        a, b, c = pos[list(t)]
        n = np.cross(b - a, c - a)
        n2 = float(n @ n)
        area += 0.5 * np.sqrt(n2)
        e = max(float((b - a) @ (b - a)), float((c - b) @ (c - b)), float((a - c) @ (a - c)))
        if n2 <= 1e-12 * e * e:
            return np.inf, 0, area
        wa = np.cross(c - b, p - b) @ n / n2
        wb = np.cross(a - c, p - c) @ n / n2
        w = np.stack([wa, wb, 1 - wa - wb], 1)
        inside = (w.min(1) >= -1e-3) & (np.abs((p - a) @ n) / np.sqrt(n2) <= max_dist)
        r = fv[inside] - w[inside].max(1)
        ssr += float(r @ r)
        cnt += int(inside.sum())
    return ssr, cnt, area


def holes_k_naive(triangles, quads, positions, crossing, f, owner, voxel, max_dist=2.0, kmin=5, kmax=8,
                  miss_penalty=0.015):
    """The holes that kernels/holes.py ``fill_holes_k`` finds, with their best triangulation.

    A hole: a boundary loop (edges of one face) of kmin..kmax vertices, each with exactly two
    boundary edges, whose edges belong to different faces; written from its smallest edge key
    (a < b) walking a -> b, reversed when the face beside (a, b) walks a -> b. The best
    triangulation minimises the sum of squared residuals minus ``miss_penalty`` per covered
    sample, over all triangulations without degenerate triangles whose chords are not mesh
    edges. Returns {loop tuple: (objective, sum of squared residuals, samples, area in
    voxels^2, triangles)} (objective inf when there is none).
    """
    tris = [tuple(int(x) for x in t) for t in np.asarray(_np(triangles)).reshape(-1, 3)]
    faces = tris + [tuple(int(x) for x in q) for q in np.asarray(_np(quads)).reshape(-1, 4)]
    users, directed = {}, set()
    for fid, fc in enumerate(faces):
        for i in range(len(fc)):
            a, b = fc[i], fc[(i + 1) % len(fc)]
            users.setdefault((min(a, b), max(a, b)), []).append(fid)
            directed.add((a, b))
    boundary = {e: fs[0] for e, fs in users.items() if len(fs) == 1}
    at = {}
    for e in boundary:
        for x in e:
            at.setdefault(x, []).append(e)
    owner = np.asarray(_np(owner))
    out, done = {}, set()
    for start in sorted(boundary):
        if start in done:
            continue
        loop, edges, x = [start[0], start[1]], [start], start[1]
        ok = len(at[start[0]]) == 2
        while ok:
            if len(at.get(x, [])) != 2:
                ok = False
                break
            e = at[x][0] if at[x][1] == edges[-1] else at[x][1]
            y = e[0] if e[1] == x else e[1]
            edges.append(e)
            if y == loop[0]:
                break
            loop.append(y)
            x = y
            if len(loop) > kmax:
                ok = False
        done.update(edges)
        if not ok or not kmin <= len(loop) <= kmax or len({boundary[e] for e in edges}) < len(edges):
            continue
        if (loop[0], loop[1]) in directed:
            loop = loop[::-1]
        k = len(loop)
        nodes = np.nonzero(np.isin(owner, loop))[0]
        best = (np.inf, np.inf, 0, 0.0, [])
        for tri_idx in _triangulations(0, k - 1):
            chords = [(i, j) for (i, m, j0) in tri_idx for (i, j) in ((i, m), (m, j0), (i, j0))
                      if j - i >= 2 and not (i == 0 and j == k - 1)]
            if any((min(loop[i], loop[j]), max(loop[i], loop[j])) in users for i, j in chords):
                continue
            tt = [(loop[i], loop[m], loop[j]) for i, m, j in tri_idx]
            c, n, area = triangles_fit_naive(tt, positions, crossing, f, nodes, max_dist * voxel)
            if c - miss_penalty * n < best[0]:
                best = (c - miss_penalty * n, c, n, area / voxel ** 2, tt)
        out[tuple(loop)] = best
    return out


def repair_orientation_naive(triangles, quads, rounds: int = 8, unify: bool = True):
    """Reference of kernels/orient.py: majority-vote orientation repair, plain Python.

    Every edge used by exactly two faces votes agree (walked both ways) or disagree (walked the
    same way) to both; across a disagreeing edge the face of lower score (disagree - agree; ties:
    larger id) is blocked; every unblocked face of positive score reverses; until none reverses or
    ``rounds`` rounds. Returns (triangles, quads, reversed, inconsistent edges left).
    """
    tris = [list(map(int, t)) for t in np.asarray(triangles).reshape(-1, 3)]
    qs = [list(map(int, q)) for q in np.asarray(quads).reshape(-1, 4)]
    faces = tris + qs
    uses = {}
    for fi, face in enumerate(faces):
        for i in range(len(face)):
            a, b = face[i], face[(i + 1) % len(face)]
            uses.setdefault((min(a, b), max(a, b)), []).append((fi, i))

    def vote():
        agree = np.zeros(len(faces), int)
        disagree = np.zeros(len(faces), int)
        bad = 0
        for lst in uses.values():
            if len(lst) != 2 or lst[0][0] == lst[1][0]:
                continue
            (f1, i1), (f2, i2) = lst
            if faces[f1][i1] == faces[f2][i2]:
                disagree[[f1, f2]] += 1
                bad += 1
            else:
                agree[[f1, f2]] += 1
        return agree, disagree, bad

    def nbrs_after(fs):
        """(walked the same way?, ...) for every two-face edge of fs."""
        u = {}
        for fi, face in enumerate(fs):
            for i in range(len(face)):
                a, b = face[i], face[(i + 1) % len(face)]
                u.setdefault((min(a, b), max(a, b)), []).append((fi, i))
        return [(fs[l[0][0]][l[0][1]] == fs[l[1][0]][l[1][1]], 0) for l in u.values()
                if len(l) == 2 and l[0][0] != l[1][0]]

    def reverse(face):
        # (a, b, c) -> (a, c, b); (a, b, c, d) -> (a, d, c, b): the first vertex stays put
        return [face[0]] + face[1:][::-1]

    reversed_count = 0
    for done in range(rounds + 1):
        agree, disagree, bad = vote()
        if bad == 0 or done == rounds:
            break
        score = disagree - agree
        blocked = np.zeros(len(faces), bool)
        for lst in uses.values():
            if len(lst) == 2 and lst[0][0] != lst[1][0] and faces[lst[0][0]][lst[0][1]] == faces[lst[1][0]][lst[1][1]]:
                fa, fb = lst[0][0], lst[1][0]
                # the lower score (ties: the larger id) waits a round
                blocked[fb if (score[fa], -fa) > (score[fb], -fb) else fa] = True
        flip = np.nonzero((score > 0) & ~blocked)[0]
        if len(flip) == 0:
            break
        for fi in flip:
            faces[fi] = reverse(faces[fi])
        # the half-edge positions move with the reversal: rebuild them
        uses = {}
        for fi, face in enumerate(faces):
            for i in range(len(face)):
                a, b = face[i], face[(i + 1) % len(face)]
                uses.setdefault((min(a, b), max(a, b)), []).append((fi, i))
        reversed_count += len(flip)
    if unify and bad:
        # each patch (faces joined by two-face edges) one way: parities by BFS from its smallest
        # face, its minority side reversed (ties: the side opposite the root); a patch whose
        # inconsistent edges would not fall (an odd cycle) is left alone. On such a patch the
        # kernel's parities depend on its hook order, so only orientable patches are compared.
        nbrs = {fi: [] for fi in range(len(faces))}
        for lst in uses.values():
            if len(lst) == 2 and lst[0][0] != lst[1][0]:
                (f1, i1), (f2, i2) = lst
                same = int(faces[f1][i1] == faces[f2][i2])
                nbrs[f1].append((f2, same))
                nbrs[f2].append((f1, same))
        seen = {}
        for root in range(len(faces)):
            if root in seen:
                continue
            seen[root] = 0
            patch, queue = [root], [root]
            while queue:
                g = queue.pop()
                for h, same in nbrs[g]:
                    if h not in seen:
                        seen[h] = seen[g] ^ same
                        patch.append(h)
                        queue.append(h)
            opposite = sum(seen[g] for g in patch)
            side = 1 if 2 * opposite <= len(patch) else 0
            bad_before = sum(1 for g in patch for h, same in nbrs[g] if same and g < h)
            bad_after = sum(1 for g in patch for h, same in nbrs[g] if (same ^ (seen[g] == side) ^ (seen[h] == side))
                            and g < h)
            if bad_after < bad_before:
                for g in patch:
                    if seen[g] == side:
                        faces[g] = reverse(faces[g])
                        reversed_count += 1
        bad = sum(1 for a, b in nbrs_after(faces) if a)
    nt = len(tris)
    return (np.array(faces[:nt], np.int64).reshape(-1, 3), np.array(faces[nt:], np.int64).reshape(-1, 4),
            reversed_count, bad)


def weld(vertices, faces):
    """Weld vertices by exact float32 position; drop faces that collapse. Returns (v, f)."""
    v = np.asarray(vertices, np.float32)
    uniq, inv = np.unique(v, axis=0, return_inverse=True)
    f = inv.reshape(-1)[np.asarray(faces, np.int64)]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    return uniq, f[keep]


def coincident_share_naive(vertices, faces, distance: float, samples_per_edge: int = 4) -> np.ndarray:
    """``bdf_warp.metrics.coincident_share`` by brute force: float64 distances from every sample
    to every face of the other components (``_naive.point_triangle_distance_naive``).

    Args:
        vertices: (V, 3) float; faces: (F, 3) int; distance: float; samples_per_edge: n.

    Returns:
        (F,) float64 share of each face's samples within ``distance`` of another component.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from ._naive import point_triangle_distance_naive

    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(v), len(v)))
    part = connected_components(g, directed=False)[1][f[:, 0]]
    n = samples_per_edge
    # the centroids of the n*n sub-triangles: "up" ones (i, j), (i+1, j), (i, j+1) and "down" ones
    up = [(3 * i + 1, 3 * j + 1) for i in range(n) for j in range(n - i)]
    down = [(3 * i + 2, 3 * j + 2) for i in range(n - 1) for j in range(n - 1 - i)]
    ij = np.array(up + down, np.float64) / (3 * n)
    w = np.c_[ij, 1.0 - ij.sum(1)]
    out = np.zeros(len(f))
    for k in range(len(f)):
        others = v[f[part != part[k]]]
        if len(others) == 0:
            continue
        pts = w @ v[f[k]]
        out[k] = float((point_triangle_distance_naive(pts, others) <= distance).mean())
    return out


def dominant_vertices_naive(vertices, faces, points) -> np.ndarray:
    """``bdf_warp.metrics.dominant_vertices`` by brute force in float64: every point against every
    face (closest point: the plane projection when inside, else the nearest edge point), then the
    largest barycentric weight of the closest point in the nearest face.

    Args:
        vertices: (V, 3) float; faces: (F, 3) int; points: (P, 3) float.

    Returns:
        (P,) int64 vertex ids.
    """
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    p = np.asarray(points, np.float64).reshape(-1, 3)
    best = np.full(len(p), np.inf)
    out = np.zeros(len(p), np.int64)
    for tri in f:
        a, b, c = v[tri]
        n = np.cross(b - a, c - a)
        nn = n @ n
        ap = p - a
        w1 = np.cross(ap, c - a) @ n / nn          # weight of b
        w2 = np.cross(b - a, ap) @ n / nn          # weight of c
        inside = (w1 >= 0) & (w2 >= 0) & (w1 + w2 <= 1)
        q = np.where(inside[:, None], a + w1[:, None] * (b - a) + w2[:, None] * (c - a), np.inf)
        for u, w in ((a, b), (b, c), (c, a)):
            e = w - u
            t = np.clip(((p - u) @ e) / (e @ e), 0.0, 1.0)
            qe = u + t[:, None] * e
            closer = ((qe - p) ** 2).sum(1) < ((q - p) ** 2).sum(1)
            q = np.where(closer[:, None], qe, q)
        d2 = ((q - p) ** 2).sum(1)
        upd = d2 < best
        if upd.any():
            best[upd] = d2[upd]
            aq = q[upd] - a
            wb = np.cross(aq, c - a) @ n / nn
            wc = np.cross(b - a, aq) @ n / nn
            w = np.stack([1.0 - wb - wc, wb, wc], 1)
            out[upd] = tri[np.argmax(w, 1)]
    return out


def face_scores(ref_vertices, ref_faces, out_vertices, out_triangles, out_quads, voxel: float):
    """Face recall and precision of docs/design.md.

    Each output vertex snaps to its nearest reference vertex within 1.5 voxels; a triangle is
    recovered when its snapped ids form a reference triangle; a quad when one of its diagonals
    splits it into two reference triangles.

    Returns:
        dict with ``recall``, ``precision``, ``ref_faces``, ``out_faces``.
    """
    rv, rf = weld(ref_vertices, ref_faces)
    gt = set(map(tuple, np.sort(rf, 1)))
    ov = np.asarray(out_vertices, np.float64).reshape(-1, 3)
    tris = np.asarray(out_triangles, np.int64).reshape(-1, 3)
    quads = np.asarray(out_quads, np.int64).reshape(-1, 4)
    if len(ov):
        d, idx = cKDTree(rv).query(ov)
    else:
        d, idx = np.zeros(0), np.zeros(0, np.int64)
    snap = np.where(d <= 1.5 * voxel, idx, -1)
    found, good = set(), 0
    for t in tris:
        s = snap[t]
        key = tuple(sorted(s))
        if (s >= 0).all() and key in gt:
            found.add(key)
            good += 1
    for qd in quads:
        s = snap[qd]
        if (s < 0).any():
            continue
        for a, b in (((0, 1, 2), (0, 2, 3)), ((0, 1, 3), (1, 2, 3))):
            k1, k2 = tuple(sorted(s[list(a)])), tuple(sorted(s[list(b)]))
            if k1 in gt and k2 in gt:
                found.update((k1, k2))
                good += 1
                break
    n_out = len(tris) + len(quads)
    return dict(recall=len(found) / max(len(gt), 1), precision=good / max(n_out, 1),
                ref_faces=len(gt), out_faces=n_out)


def vertex_fscore(ref_vertices, out_vertices, tau: float) -> float:
    """Vertex F-score at distance ``tau`` (both directions, nearest neighbours)."""
    rv = np.unique(np.asarray(ref_vertices, np.float32), axis=0).astype(np.float64)
    ov = np.asarray(out_vertices, np.float64).reshape(-1, 3)
    if len(ov) == 0 or len(rv) == 0:
        return 0.0
    d_out, _ = cKDTree(rv).query(ov)
    d_ref, _ = cKDTree(ov).query(rv)
    p = float((d_out <= tau).mean())
    r = float((d_ref <= tau).mean())
    return 0.0 if p + r == 0 else 2 * p * r / (p + r)
