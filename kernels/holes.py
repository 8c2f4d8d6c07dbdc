"""Holes of 5 to 8 edges, closed after vertex placement by the triangulation the BDF samples prefer.

Why: where several thin triangles meet without junction nodes, the faces stage leaves a hole
whose boundary edges were all recovered (igl_camelhead at 512: 23 holes of 5 edges, 27 of 6, 8
of 7-8, most of them original faces). A hole of 3 or 4 edges has at most two triangulations
(kernels/faces.py fill_holes3 / fill_holes4); a k-gon has many (14 for a hexagon), so they are
chosen with the samples: under a triangulation the predicted BDF of a sample is the largest
barycentric of its projection into the triangle holding it, and a sample lies in one triangle
of any triangulation, so the sum of squared residuals splits over the triangles and the best
triangulation is a polygon dynamic programme (O(k^3) triangles per hole).

Pipeline (count -> scan -> write, one thread per boundary edge or hole):

1. boundary edges of the output faces with a CSR by vertex (faces._boundary);
2. from each boundary edge, walk the boundary while every vertex has exactly two boundary
   edges; a walk that closes after 5-8 vertices, started at the loop's smallest edge key, whose
   edges belong to as many different faces, is a hole; it is written walking its first edge
   against the face beside it (consistent orientation);
3. per (hole, triangle i < m < j), the fit of the triangle to the samples of the hole's vertices
   (one thread each, ``holes_fit_kernel``); then per hole, the dynamic programme over those fits (objective: squared
   residuals minus FILL_MAX_MSR per sample covered, so that samples left outside every triangle
   of a fold or sliver do not pay off; degenerate triangles and chords that are already mesh
   edges are not allowed); the hole stays open when no triangulation exists, when the
   best one leaves a mean squared residual above flips.FILL_MAX_MSR, or when it holds fewer
   than flips.FILL_MIN_DENSITY samples per voxel^2 (no surface there);
4. the kept holes' k - 2 triangles are appended to the triangles.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from .faces import _boundary, faces_copy_tris_kernel, faces_has_edge, faces_traverses
from .primitives import LOW32, exclusive_total
from .flips import FILL_MAX_MSR, FILL_MIN_AREA, FILL_MIN_DENSITY, flips_bary, owner_inputs

# no FMA contraction, so CUDA rounds as the CPU backend does (the same mesh on both), and no
# adjoints (forward-only kernels), which halves compile time
wp.set_module_options({"fuse_fp": False, "enable_backward": False})

MAX_K = 8
MIN_K = 5
vec8i = wp.types.vector(length=MAX_K, dtype=wp.int32)
mat88 = wp.types.matrix(shape=(MAX_K, MAX_K), dtype=wp.float32)
# the C(MAX_K, 3) = 56 triangles (i < m < j) a hole's triangulations draw from, and their rank
# by 64 i + 8 m + j
TRIPLES = [(i, m, j) for i in range(MAX_K) for m in range(i + 1, MAX_K) for j in range(m + 1, MAX_K)]
_TRIPLE_TABLES = {}


def _triple_tables(dev):
    """(triples (56,) vec3i, rank (512,) int32) on device dev, made once."""
    key = str(dev)
    if key not in _TRIPLE_TABLES:
        rank = np.full(MAX_K ** 3, -1, np.int32)
        for r, (i, m, j) in enumerate(TRIPLES):
            rank[64 * i + 8 * m + j] = r
        _TRIPLE_TABLES[key] = (wp.array(np.array(TRIPLES, np.int32), dtype=wp.vec3i, device=dev),
                               wp.array(rank, dtype=wp.int32, device=dev))
    return _TRIPLE_TABLES[key]


@wp.func
def holes_walk(bkeys: wp.array(dtype=wp.int64), bface: wp.array(dtype=wp.int32), vrow: wp.array(dtype=wp.int32),
               vcol: wp.array(dtype=wp.int32), i: int, max_k: int) -> vec8i:
    """The loop that boundary edge i = (a, b) starts, as vertices a, b, ... (unused slots -1), when
    every vertex on it has two boundary edges, it closes after MIN_K..max_k vertices, i is its
    smallest key and its edges belong to different faces; else all -1."""
    none = vec8i(-1, -1, -1, -1, -1, -1, -1, -1)
    loop = vec8i(-1, -1, -1, -1, -1, -1, -1, -1)
    faces = vec8i(-1, -1, -1, -1, -1, -1, -1, -1)
    k0 = bkeys[i]
    a = int(k0 >> wp.int64(32))
    x = int(k0 & LOW32)
    if vrow[a + 1] - vrow[a] != 2:
        return none
    loop[0] = a
    loop[1] = x
    faces[0] = bface[i]
    prev = i
    n = int(2)
    for step in range(MAX_K):
        if vrow[x + 1] - vrow[x] != 2:
            return none
        e = vcol[vrow[x]]
        if e == prev:
            e = vcol[vrow[x] + 1]
        if bkeys[e] < k0:
            return none
        for t in range(n - 1):
            if faces[t] == bface[e]:
                return none
        faces[n - 1] = bface[e]
        y = int(bkeys[e] >> wp.int64(32))
        if y == x:
            y = int(bkeys[e] & LOW32)
        if y == a:
            if n < MIN_K:
                return none
            return loop
        if n == max_k:
            return none
        loop[n] = y
        n += 1
        prev = e
        x = y
    return none


@wp.kernel
def holes_count_kernel(bkeys: wp.array(dtype=wp.int64), bface: wp.array(dtype=wp.int32),
                       vrow: wp.array(dtype=wp.int32), vcol: wp.array(dtype=wp.int32), max_k: int,
                       counts: wp.array(dtype=wp.int32)):
    """counts[i] = 1 when boundary edge i starts a hole."""
    i = wp.tid()
    counts[i] = wp.where(holes_walk(bkeys, bface, vrow, vcol, i, max_k)[0] >= 0, 1, 0)


@wp.kernel
def holes_write_kernel(bkeys: wp.array(dtype=wp.int64), bface: wp.array(dtype=wp.int32),
                       vrow: wp.array(dtype=wp.int32), vcol: wp.array(dtype=wp.int32), max_k: int,
                       tris: wp.array2d(dtype=wp.int32), nt: int, quads: wp.array2d(dtype=wp.int32),
                       offsets: wp.array(dtype=wp.int32), holes: wp.array2d(dtype=wp.int32),
                       sizes: wp.array(dtype=wp.int32)):
    """holes[o] = the loop's vertices, walking its first edge against the face beside it."""
    i = wp.tid()
    loop = holes_walk(bkeys, bface, vrow, vcol, i, max_k)
    if loop[0] < 0:
        return
    o = offsets[i]
    k = int(0)
    for t in range(MAX_K):
        if loop[t] >= 0:
            k += 1
    sizes[o] = k
    reverse = faces_traverses(tris, nt, quads, bface[i], loop[0], loop[1]) == 1
    for t in range(MAX_K):
        holes[o, t] = -1
    for t in range(k):
        if reverse:
            holes[o, t] = loop[k - 1 - t]
        else:
            holes[o, t] = loop[t]


@wp.func
def holes_triangle_fit(u: wp.vec3, v: wp.vec3, w: wp.vec3, hole: int, k: int, holes: wp.array2d(dtype=wp.int32),
                       ocross: wp.array(dtype=wp.vec3), of: wp.array(dtype=wp.float32),
                       orow: wp.array(dtype=wp.int32), max_dist: float) -> wp.vec3:
    """(sum of squared residuals, samples, 1) of the hole's samples that lie in triangle u v w;
    (0, 0, 0) for a degenerate triangle (it would cover no sample at no cost). ocross, of: sample
    positions and BDF in owner order (flips.owner_samples), read as one contiguous run per vertex."""
    e = wp.max(wp.length_sq(v - u), wp.max(wp.length_sq(w - v), wp.length_sq(u - w)))
    if wp.length_sq(wp.cross(v - u, w - u)) <= 1.0e-12 * e * e:
        return wp.vec3(0.0, 0.0, 0.0)
    ssr = float(0.0)
    cnt = float(0.0)
    for t in range(k):
        o = holes[hole, t]
        for j in range(orow[o], orow[o + 1]):
            b = flips_bary(ocross[j], u, v, w)
            if wp.min(b[0], wp.min(b[1], b[2])) < -1.0e-3 or b[3] > max_dist:
                continue
            r = float(of[j]) - wp.max(b[0], wp.max(b[1], b[2]))
            ssr += r * r
            cnt += 1.0
    return wp.vec3(ssr, cnt, 1.0)


@wp.kernel
def holes_fit_kernel(holes: wp.array2d(dtype=wp.int32), sizes: wp.array(dtype=wp.int32),
                     triples: wp.array(dtype=wp.vec3i), pos: wp.array(dtype=wp.vec3),
                     ocross: wp.array(dtype=wp.vec3), of: wp.array(dtype=wp.float32),
                     orow: wp.array(dtype=wp.int32), max_dist: float, fits: wp.array2d(dtype=wp.vec3)):
    """fits[h, r] = holes_triangle_fit of triangle triples[r] = (i, m, j) of hole h (zero when j
    is past the hole's size). One thread per (hole, triangle): a hole's fits are independent, and
    one thread per hole looping over all of them was latency-bound (99 holes took 8 ms on an
    H100 for Nefertiti at 1024^3)."""
    h, r = wp.tid()
    t = triples[r]
    k = sizes[h]
    if t[2] >= k:
        fits[h, r] = wp.vec3(0.0, 0.0, 0.0)
        return
    fits[h, r] = holes_triangle_fit(pos[holes[h, t[0]]], pos[holes[h, t[1]]], pos[holes[h, t[2]]], h, k, holes,
                                    ocross, of, orow, max_dist)


@wp.kernel
def holes_triangulate_kernel(holes: wp.array2d(dtype=wp.int32), sizes: wp.array(dtype=wp.int32),
                             pos: wp.array(dtype=wp.vec3), fits: wp.array2d(dtype=wp.vec3),
                             triple_rank: wp.array(dtype=wp.int32), edges: wp.array(dtype=wp.int64), ne: int,
                             max_msr: float, voxel_area: float,
                             out: wp.array3d(dtype=wp.int32), ntri: wp.array(dtype=wp.int32)):
    """out[h, 0..k-3] = the triangles of the best triangulation of hole h; ntri[h] = k - 2, or 0
    when it stays open. fits[h, triple_rank[64 i + 8 m + j]]: holes_fit_kernel's triangle fits."""
    h = wp.tid()
    k = sizes[h]
    ntri[h] = 0
    inf = float(1.0e30)
    # cost[i, j]: the best objective of polygon i..j, the sum over its triangles of squared
    # residuals minus max_msr per sample covered (a sample that falls in no triangle, outside a
    # fold or a sliver, must not make a triangulation look better)
    cost = mat88()
    ssr = mat88()            # its plain sum of squared residuals
    count = mat88()          # its samples
    split = mat88()          # its apex m
    area = mat88()           # its area (world units^2)
    for span in range(2, k):
        for i in range(k - span):
            j = i + span
            cost[i, j] = inf
            chord = not (i == 0 and j == k - 1)
            if chord and faces_has_edge(edges, ne, holes[h, i], holes[h, j]) == 1:
                continue      # the chord is already a mesh edge: a face on it would duplicate it
            for m in range(i + 1, j):
                if cost[i, m] >= inf or cost[m, j] >= inf:
                    continue
                fit = fits[h, triple_rank[64 * i + 8 * m + j]]
                if fit[2] == 0.0:
                    continue
                u = pos[holes[h, i]]
                v = pos[holes[h, m]]
                w = pos[holes[h, j]]
                c = cost[i, m] + cost[m, j] + fit[0] - max_msr * fit[1]
                if c < cost[i, j]:
                    cost[i, j] = c
                    ssr[i, j] = ssr[i, m] + ssr[m, j] + fit[0]
                    count[i, j] = count[i, m] + count[m, j] + fit[1]
                    split[i, j] = float(m)
                    area[i, j] = area[i, m] + area[m, j] + 0.5 * wp.length(wp.cross(v - u, w - u))
    c = ssr[0, k - 1]
    n = count[0, k - 1]
    a = area[0, k - 1] / voxel_area
    if cost[0, k - 1] >= inf or (a >= FILL_MIN_AREA and n < FILL_MIN_DENSITY * a) or (n >= 3.0 and c > max_msr * n):
        return
    # unwind the splits with an explicit stack of (i, j)
    si = vec8i()
    sj = vec8i()
    si[0] = 0
    sj[0] = k - 1
    top = int(1)
    t = int(0)
    while top > 0:
        top -= 1
        i = si[top]
        j = sj[top]
        if j - i < 2:
            continue
        m = int(split[i, j])
        out[h, t, 0] = holes[h, i]
        out[h, t, 1] = holes[h, m]
        out[h, t, 2] = holes[h, j]
        t += 1
        si[top] = i
        sj[top] = m
        si[top + 1] = m
        sj[top + 1] = j
        top += 2
    ntri[h] = k - 2


@wp.kernel
def holes_append_kernel(src: wp.array3d(dtype=wp.int32), ntri: wp.array(dtype=wp.int32),
                        offsets: wp.array(dtype=wp.int32), nt: int, dst: wp.array2d(dtype=wp.int32)):
    h = wp.tid()
    for t in range(ntri[h]):
        for c in range(3):
            dst[nt + offsets[h] + t, c] = src[h, t, c]


def fill_holes_k(tris, nt: int, quads, nquads: int, nv: int, pos, crossing, f, owner, nq: int, voxel: float,
                 max_dist: float = 2.0, max_msr: float = FILL_MAX_MSR, max_k: int = MAX_K, owner_rows=None,
                 samples=None):
    """Close the holes of MIN_K..MAX_K edges (module docstring) with the triangulation that best
    predicts their BDF samples.

    Args:
        tris: (T', 3) int32, the first ``nt`` rows are triangles; quads, nquads: (Q', 4) int32.
        nv: vertices; pos: (nv,) vec3 placed vertex positions (world).
        crossing, f, owner: (nq,) sample positions, BDF values and owning vertex of the dual nodes.
        voxel: voxel size (world); ``max_dist`` is in voxels.
        max_k: the largest hole filled (MIN_K..MAX_K).
        owner_rows: optional flips.owner_csr of ``owner``, when the caller already has it;
            samples: optional flips.owner_samples of it, likewise.

    Returns:
        (tris (T + N, 3) int32, T + N, holes filled, holes found).
    """
    dev = tris.device
    bd = _boundary(tris, nt, quads, nquads, nv)
    if not MIN_K <= max_k <= MAX_K:
        raise ValueError(f"max_k must be in {MIN_K}..{MAX_K}, got {max_k}")
    if bd is None or bd["nb"] < MIN_K or nq == 0:
        return tris, nt, 0, 0
    bkeys, bface, nb, vrow, vcol = bd["bkeys"], bd["bface"], bd["nb"], bd["vrow"], bd["vcol"]
    counts = wp.empty(nb, dtype=wp.int32, device=dev)
    hoffs = wp.empty(nb, dtype=wp.int32, device=dev)
    wp.launch(holes_count_kernel, nb, [bkeys, bface, vrow, vcol, int(max_k), counts], device=dev)
    nh = exclusive_total(counts, hoffs, nb)
    if nh == 0:
        return tris, nt, 0, 0
    holes = wp.empty((nh, MAX_K), dtype=wp.int32, device=dev)
    sizes = wp.empty(nh, dtype=wp.int32, device=dev)
    wp.launch(holes_write_kernel, nb, [bkeys, bface, vrow, vcol, int(max_k), tris, nt, quads, hoffs, holes, sizes],
              device=dev)
    orow, ocross, of = owner_inputs(owner_rows, samples, owner, crossing, f, nq, nv)
    triples, triple_rank = _triple_tables(dev)
    fits = wp.empty((nh, len(TRIPLES)), dtype=wp.vec3, device=dev)
    wp.launch(holes_fit_kernel, (nh, len(TRIPLES)), [holes, sizes, triples, pos, ocross, of, orow,
                                                     float(max_dist * voxel), fits], device=dev)
    new = wp.empty((nh, MAX_K - 2, 3), dtype=wp.int32, device=dev)
    ntri = wp.empty(nh, dtype=wp.int32, device=dev)
    wp.launch(holes_triangulate_kernel, nh, [holes, sizes, pos, fits, triple_rank, bd["edges"], bd["ne"],
                                             float(max_msr), float(voxel * voxel), new, ntri], device=dev)
    toffs = wp.empty(nh, dtype=wp.int32, device=dev)
    added = exclusive_total(ntri, toffs, nh)
    if added == 0:
        return tris, nt, 0, nh
    out = wp.empty((nt + added, 3), dtype=wp.int32, device=dev)
    if nt:
        wp.launch(faces_copy_tris_kernel, nt, [tris, out], device=dev)
    wp.launch(holes_append_kernel, nh, [new, ntri, toffs, nt, out], device=dev)
    filled = int((ntri.numpy() > 0).sum())
    return out, nt + added, filled, nh
