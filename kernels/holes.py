"""Decoder stage "holes": every hole filling of the decoder, in one module.

* ``fill_holes3`` / ``fill_holes4`` (before the placement): a hole of 3 edges is one missing
  triangle; a hole of 4 edges gets two triangles, its diagonal chosen later by
  ``choose_fill_diagonals`` (after the placement, from the BDF samples).
* ``fill_holes_k`` (after the placement): holes of 5 to 8 edges, closed by the triangulation the
  BDF samples prefer (below).

Why the k-gons: where several thin triangles meet without junction nodes, the faces stage leaves a hole
whose boundary edges were all recovered (igl_camelhead at 512: 23 holes of 5 edges, 27 of 6, 8
of 7-8, most of them original faces). A hole of 3 or 4 edges has at most two triangulations
(``fill_holes3`` / ``fill_holes4`` here); a k-gon has many (14 for a hexagon), so they are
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
   (one thread per chunk of the hole's samples and triangle, ``holes_chunk_fit_kernel``, the
   chunks added in order); then per hole, the dynamic programme over those fits (objective: squared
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

from .faces import (_boundary, faces_compact_rows_kernel, faces_copy_tris_kernel, faces_has_edge, faces_pair_key,
                    faces_traverses)
from .flips import FILL_MAX_MSR, FILL_MIN_AREA, FILL_MIN_DENSITY, flips_bary, flips_run_total, quad_fits
from .launch import launch
from .owners import owner_inputs
from .primitives import LOW32, PerSample, exclusive_total, exclusive_totals, per_sample, voxel_scaled
from .sparse_hash import find_key, find_segment, sort_pairs

# no FMA contraction, so CUDA rounds as the CPU backend does (the same mesh on both), and no
# adjoints (forward-only kernels), which halves compile time
wp.set_module_options({"fuse_fp": False, "enable_backward": False})

MAX_K = 8
MIN_K = 5
PAD_KEY = wp.constant(wp.int64(0x7FFFFFFFFFFFFFFF))   # above every (a << 32 | b) key, a < 2^31 - 1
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


# samples one thread of a hole's triangle fits adds: a hole whose vertices own at most this many is
# summed as one running sum, a larger one in chunks added in order
HOLE_CHUNK_N = 256
HOLE_CHUNK = wp.constant(HOLE_CHUNK_N)


@wp.func
def holes_degenerate(u: wp.vec3, v: wp.vec3, w: wp.vec3) -> int:
    """1 for a triangle too thin to fit (it would cover no sample at no cost)."""
    e = wp.max(wp.length_sq(v - u), wp.max(wp.length_sq(w - v), wp.length_sq(u - w)))
    if wp.length_sq(wp.cross(v - u, w - u)) <= 1.0e-12 * e * e:
        return 1
    return 0


@wp.func
def holes_triangle_sums(u: wp.vec3, v: wp.vec3, w: wp.vec3, hole: int, k: int, holes: wp.array2d(dtype=wp.int32),
                        ocross: wp.array(dtype=wp.vec3), of: wp.array(dtype=wp.float32),
                        orow: wp.array(dtype=wp.int32), max_dist: float, lo: int, hi: int) -> wp.vec2:
    """(sum of squared residuals, samples) of the hole's samples lo..hi-1 that lie in triangle
    u v w; the hole's samples are its vertices' runs one after another (ocross, of: sample
    positions and BDF in owner order, owners.owner_samples)."""
    ssr = float(0.0)
    cnt = float(0.0)
    at = int(0)        # where vertex t's run starts in the hole's samples
    for t in range(k):
        o = holes[hole, t]
        n = orow[o + 1] - orow[o]
        for j in range(orow[o] + wp.max(lo - at, 0), orow[o] + wp.min(hi - at, n)):
            b = flips_bary(ocross[j], u, v, w)
            if wp.min(b[0], wp.min(b[1], b[2])) < -1.0e-3 or b[3] > max_dist:
                continue
            r = float(of[j]) - wp.max(b[0], wp.max(b[1], b[2]))
            ssr += r * r
            cnt += 1.0
        at += n
    return wp.vec2(ssr, cnt)


@wp.kernel
def holes_chunk_count_kernel(holes: wp.array2d(dtype=wp.int32), sizes: wp.array(dtype=wp.int32),
                             orow: wp.array(dtype=wp.int32), chunks: wp.array(dtype=wp.int32)):
    """chunks[h] = HOLE_CHUNK-sample chunks of hole h's samples (0 for an empty row)."""
    h = wp.tid()
    total = int(0)
    for t in range(sizes[h]):
        o = holes[h, t]
        total += orow[o + 1] - orow[o]
    chunks[h] = (total + HOLE_CHUNK - 1) / HOLE_CHUNK


@wp.kernel
def holes_chunk_fit_kernel(holes: wp.array2d(dtype=wp.int32), sizes: wp.array(dtype=wp.int32),
                           triples: wp.array(dtype=wp.vec3i), pos: wp.array(dtype=wp.vec3),
                           ocross: wp.array(dtype=wp.vec3), of: wp.array(dtype=wp.float32),
                           orow: wp.array(dtype=wp.int32), max_dist: float, scale: PerSample,
                           coffsets: wp.array(dtype=wp.int32), nb: int, partial: wp.array2d(dtype=wp.vec2)):
    """partial[g, r] = the sums of chunk g (of its hole h) for triangle triples[r] of h. One thread
    per (chunk, triangle): a low-poly asset's holes have thousands of samples a vertex, and one
    thread per (hole, triangle) looping over all of them took 14.5 ms on an H100
    (kenney_city_building at 512^3)."""
    g, r = wp.tid()
    h = find_segment(coffsets, nb, g)     # the last hole starting at or before chunk g: its own
    t = triples[r]
    k = sizes[h]
    if t[2] >= k:
        partial[g, r] = wp.vec2(0.0, 0.0)
        return
    lo = (g - coffsets[h]) * HOLE_CHUNK
    partial[g, r] = holes_triangle_sums(pos[holes[h, t[0]]], pos[holes[h, t[1]]], pos[holes[h, t[2]]], h, k, holes,
                                        ocross, of, orow, per_sample(max_dist, scale, holes[h, 0], 0), lo,
                                        lo + HOLE_CHUNK)


@wp.kernel
def holes_fit_kernel(holes: wp.array2d(dtype=wp.int32), sizes: wp.array(dtype=wp.int32),
                     triples: wp.array(dtype=wp.vec3i), pos: wp.array(dtype=wp.vec3),
                     chunks: wp.array(dtype=wp.int32), coffsets: wp.array(dtype=wp.int32),
                     partial: wp.array2d(dtype=wp.vec2), fits: wp.array2d(dtype=wp.vec3)):
    """fits[h, r] = (sum of squared residuals, samples, 1) of hole h's samples in triangle
    triples[r] = (i, m, j) of it, its chunks' sums added in order; zero when j is past the hole's
    size or the triangle is degenerate."""
    h, r = wp.tid()
    t = triples[r]
    k = sizes[h]
    fits[h, r] = wp.vec3(0.0, 0.0, 0.0)
    if t[2] >= k:
        return
    if holes_degenerate(pos[holes[h, t[0]]], pos[holes[h, t[1]]], pos[holes[h, t[2]]]) == 1:
        return
    acc = wp.vec2(0.0, 0.0)
    for c in range(chunks[h]):
        if c == 0:
            acc = partial[coffsets[h], r]
        else:
            acc = acc + partial[coffsets[h] + c, r]
    fits[h, r] = wp.vec3(acc[0], acc[1], 1.0)


@wp.kernel
def holes_triangulate_kernel(holes: wp.array2d(dtype=wp.int32), sizes: wp.array(dtype=wp.int32),
                             pos: wp.array(dtype=wp.vec3), fits: wp.array2d(dtype=wp.vec3),
                             triple_rank: wp.array(dtype=wp.int32), edges: wp.array(dtype=wp.int64), ne: int,
                             max_msr: float, voxel_area: float, scale: PerSample,
                             out: wp.array3d(dtype=wp.int32), ntri: wp.array(dtype=wp.int32)):
    """out[h, 0..k-3] = the triangles of the best triangulation of hole h; ntri[h] = k - 2, or 0
    when it stays open. fits[h, triple_rank[64 i + 8 m + j]]: holes_fit_kernel's triangle fits."""
    h = wp.tid()
    k = sizes[h]
    ntri[h] = 0
    if k == 0:
        return      # a row past the hole count (fill_holes_k lays them out for every boundary edge)
    voxel_area = per_sample(voxel_area, scale, holes[h, 0], 1)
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
        voxel: voxel size (world); ``max_dist`` is in voxels (a ``primitives.SampleVoxels`` in a
            batched decode).
        max_k: the largest hole filled (MIN_K..MAX_K).
        owner_rows: optional owners.owner_csr of ``owner``, when the caller already has it;
            samples: optional owners.owner_samples of it, likewise.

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
    launch(holes_count_kernel, nb, [bkeys, bface, vrow, vcol, int(max_k), counts], device=dev)
    wp.utils.array_scan(counts, hoffs, inclusive=False)
    # at most one hole an edge: the holes are laid out for nb, and the rows past the hole count
    # keep size 0 (no fit, no triangle), so the count is read once, with the added triangles
    holes = wp.empty((nb, MAX_K), dtype=wp.int32, device=dev)
    sizes = wp.zeros(nb, dtype=wp.int32, device=dev)
    launch(holes_write_kernel, nb, [bkeys, bface, vrow, vcol, int(max_k), tris, nt, quads, hoffs, holes, sizes],
           device=dev)
    orow, ocross, of = owner_inputs(owner_rows, samples, owner, crossing, f, nq, nv)
    triples, triple_rank = _triple_tables(dev)
    fits = wp.empty((nb, len(TRIPLES)), dtype=wp.vec3, device=dev)
    (dist_w, area_w), scale = voxel_scaled(voxel, lambda v: max_dist * v, lambda v: v * v)
    # count -> scan -> one read of the chunk total -> (chunk, triangle) sums -> (hole, triangle) fits
    chunks = wp.empty(nb, dtype=wp.int32, device=dev)
    coffsets = wp.empty(nb, dtype=wp.int32, device=dev)
    launch(holes_chunk_count_kernel, nb, [holes, sizes, orow, chunks], device=dev)
    total = exclusive_total(chunks, coffsets, nb)
    partial = wp.empty((max(total, 1), len(TRIPLES)), dtype=wp.vec2, device=dev)
    if total:
        launch(holes_chunk_fit_kernel, (total, len(TRIPLES)), [holes, sizes, triples, pos, ocross, of, orow,
                                                               dist_w, scale, coffsets, nb, partial], device=dev)
    launch(holes_fit_kernel, (nb, len(TRIPLES)), [holes, sizes, triples, pos, chunks, coffsets, partial, fits],
           device=dev)
    new = wp.empty((nb, MAX_K - 2, 3), dtype=wp.int32, device=dev)
    ntri = wp.empty(nb, dtype=wp.int32, device=dev)
    launch(holes_triangulate_kernel, nb, [holes, sizes, pos, fits, triple_rank, bd["edges"], bd["ne"],
                                          float(max_msr), area_w, scale, new, ntri], device=dev)
    filled = wp.zeros(1, dtype=wp.int32, device=dev)
    launch(holes_filled_kernel, nb, [ntri, filled], device=dev)
    toffs = wp.empty(nb, dtype=wp.int32, device=dev)
    (added,), st = exclusive_totals((ntri, toffs, nb), extra=[(hoffs, nb - 1, 1), (counts, nb - 1, 1), (filled, 0, 1)])
    nh = int(st[0]) + int(st[1])
    if added == 0:
        return tris, nt, 0, nh
    out = wp.empty((nt + added, 3), dtype=wp.int32, device=dev)
    if nt:
        launch(faces_copy_tris_kernel, nt, [tris, out], device=dev)
    launch(holes_append_kernel, nb, [new, ntri, toffs, nt, out], device=dev)
    return out, nt + added, int(st[2]), nh


@wp.kernel
def holes_filled_kernel(ntri: wp.array(dtype=wp.int32), filled: wp.array(dtype=wp.int32)):
    """filled[0] += 1 for every hole that got triangles."""
    h = wp.tid()
    if ntri[h] > 0:
        wp.atomic_add(filled, 0, 1)


# -- 3- and 4-edge holes (filled before the placement) --------------------------------------------
@wp.func
def holes_hole3(bkeys: wp.array(dtype=wp.int64), bface: wp.array(dtype=wp.int32), nb: int,
                vrow: wp.array(dtype=wp.int32), vcol: wp.array(dtype=wp.int32), i: int, j: int) -> int:
    """For boundary edge i = (a, b) and boundary edge j at a: the third vertex c when (a, c) = j
    and (b, c) are boundary edges closing a 3-edge hole owned by three different faces and i is
    the smallest of the three keys (one emitter per hole); else -1."""
    k = bkeys[i]
    a = int(k >> wp.int64(32))
    b = int(k & LOW32)
    kj = bkeys[j]
    c = int(kj >> wp.int64(32))
    if c == a:
        c = int(kj & LOW32)
    if c == b or j == i:
        return -1
    kbc = faces_pair_key(b, c)
    m = find_key(bkeys, nb, kbc)
    if m < 0 or kj < k or kbc < k:
        return -1
    if bface[i] == bface[j] or bface[i] == bface[m] or bface[j] == bface[m]:
        return -1
    return c


@wp.kernel
def holes_hole3_count_kernel(bkeys: wp.array(dtype=wp.int64), bface: wp.array(dtype=wp.int32), nb: int,
                             vrow: wp.array(dtype=wp.int32), vcol: wp.array(dtype=wp.int32),
                             counts: wp.array(dtype=wp.int32)):
    """counts[i] = 3-edge holes emitted by boundary edge i."""
    i = wp.tid()
    a = int(bkeys[i] >> wp.int64(32))
    n = int(0)
    for t in range(vrow[a], vrow[a + 1]):
        if holes_hole3(bkeys, bface, nb, vrow, vcol, i, vcol[t]) >= 0:
            n += 1
    counts[i] = n


@wp.kernel
def holes_hole3_write_kernel(bkeys: wp.array(dtype=wp.int64), bface: wp.array(dtype=wp.int32), nb: int,
                             vrow: wp.array(dtype=wp.int32), vcol: wp.array(dtype=wp.int32),
                             tris: wp.array2d(dtype=wp.int32), nt: int, quads: wp.array2d(dtype=wp.int32),
                             offsets: wp.array(dtype=wp.int32), holes: wp.array2d(dtype=wp.int32),
                             hole_edges: wp.array2d(dtype=wp.int32), edge_use: wp.array(dtype=wp.int32)):
    """Write each 3-edge hole as a triangle that walks edge (a, b) against the face beside it, its
    three boundary edges, and count per boundary edge the holes that would close it (nothing at
    rows past those of ``holes``: the caller lays them out again)."""
    i = wp.tid()
    k = bkeys[i]
    a = int(k >> wp.int64(32))
    b = int(k & LOW32)
    o = offsets[i]
    if o >= holes.shape[0]:
        return
    for t in range(vrow[a], vrow[a + 1]):
        j = vcol[t]
        c = holes_hole3(bkeys, bface, nb, vrow, vcol, i, j)
        if c >= 0:
            if faces_traverses(tris, nt, quads, bface[i], a, b) == 1:
                holes[o, 0] = b
                holes[o, 1] = a
            else:
                holes[o, 0] = a
                holes[o, 1] = b
            holes[o, 2] = c
            m = find_key(bkeys, nb, faces_pair_key(b, c))
            hole_edges[o, 0] = i
            hole_edges[o, 1] = j
            hole_edges[o, 2] = m
            wp.atomic_add(edge_use, i, 1)
            wp.atomic_add(edge_use, j, 1)
            wp.atomic_add(edge_use, m, 1)
            o += 1


@wp.kernel
def holes_hole_keep_kernel(hole_edges: wp.array2d(dtype=wp.int32), edge_use: wp.array(dtype=wp.int32),
                           n_holes: wp.array(dtype=wp.int32), at: int, keep: wp.array(dtype=wp.int32)):
    """keep[h] = 1 when none of hole h's edges closes another hole too (filling both would give
    that edge three faces); 0 for rows past the hole count n_holes[at]."""
    h = wp.tid()
    keep[h] = 0
    if h >= n_holes[at]:
        return
    k = int(1)
    for c in range(hole_edges.shape[1]):
        if edge_use[hole_edges[h, c]] != 1:
            k = 0
    keep[h] = k


def _hole_rows(counts, nb: int):
    """Each boundary edge's first hole row: (nb + 1,) int32, the exclusive scan of ``counts`` (nb)
    followed by their total, the hole count, left on the device."""
    hoffs = wp.zeros(nb + 1, dtype=wp.int32, device=counts.device)
    wp.utils.array_scan(counts, hoffs[1:], inclusive=True)
    return hoffs


def _append_kept(tris, nt: int, nb: int, per_hole: int, write):
    """tris followed by ``per_hole`` triangles for each kept candidate hole.

    The hole count stays on the device (``_hole_rows``, its ``hoffs[nb]``): the candidates are laid
    out for ``nb`` rows (in practice a boundary edge starts at most one), ``write(cap)`` writes
    them and returns ``(keep, emit, parts)``: (cap,) int32 flags (0 past the count), the emitter
    and the int32 slices to read with the kept total, the hole count's first; only if that count
    exceeds ``nb`` are they written again at that size. ``emit(koffs, out)`` writes the kept
    holes' triangles at rows nt + per_hole * koffs[h] of ``out``. Returns (tris, T', kept, the
    values of ``parts`` after the hole count)."""
    dev = tris.device
    cap = nb
    while True:
        keep, emit, parts = write(cap)
        koffs = wp.empty(cap, dtype=wp.int32, device=dev)
        (nk,), vals = exclusive_totals((keep, koffs, cap), extra=parts)
        if int(vals[0]) <= cap:
            break
        cap = int(vals[0])
    if nk == 0:
        return tris, nt, 0, vals[1:]
    out = wp.empty((nt + per_hole * nk, 3), dtype=wp.int32, device=dev)
    if nt:
        launch(faces_copy_tris_kernel, nt, [tris, out], device=dev)
    emit(koffs, out)
    return out, nt + per_hole * nk, nk, vals[1:]


@wp.kernel
def holes_close_edges_kernel(hole_edges: wp.array2d(dtype=wp.int32), keep: wp.array(dtype=wp.int32),
                             alive: wp.array(dtype=wp.int32)):
    """alive[e] = 0 for the boundary edges of every kept hole (its new face makes them interior)."""
    h = wp.tid()
    if keep[h] == 1:
        for c in range(hole_edges.shape[1]):
            alive[hole_edges[h, c]] = 0


@wp.kernel
def holes_entry_alive_kernel(vcol: wp.array(dtype=wp.int32), alive: wp.array(dtype=wp.int32),
                             entry: wp.array(dtype=wp.int32)):
    """entry[t] = alive[vcol[t]]: the boundary CSR entries that stay."""
    t = wp.tid()
    entry[t] = alive[vcol[t]]


@wp.kernel
def holes_boundary_shrink_kernel(bkeys: wp.array(dtype=wp.int64), bface: wp.array(dtype=wp.int32),
                                 alive: wp.array(dtype=wp.int32), aoffs: wp.array(dtype=wp.int32), nt: int,
                                 shift: int, bkeys2: wp.array(dtype=wp.int64), bface2: wp.array(dtype=wp.int32)):
    """The boundary edges that stay, in order; a quad's face id moves up by the ``shift`` triangles
    added before the quads (ids: triangles first)."""
    i = wp.tid()
    if alive[i] == 0:
        return
    o = aoffs[i]
    bkeys2[o] = bkeys[i]
    f = bface[i]
    if f >= nt:
        f += shift
    bface2[o] = f


@wp.kernel
def holes_csr_shrink_kernel(vcol: wp.array(dtype=wp.int32), entry: wp.array(dtype=wp.int32),
                            eoffs: wp.array(dtype=wp.int32), aoffs: wp.array(dtype=wp.int32),
                            vcol2: wp.array(dtype=wp.int32)):
    """The CSR entries that stay, renumbered (the renumbering keeps each row's order)."""
    t = wp.tid()
    if entry[t] == 1:
        vcol2[eoffs[t]] = aoffs[vcol[t]]


@wp.kernel
def holes_row_shrink_kernel(vrow: wp.array(dtype=wp.int32), eoffs: wp.array(dtype=wp.int32),
                            vrow2: wp.array(dtype=wp.int32)):
    """vrow2[v] = the entries that stay before row v."""
    v = wp.tid()
    vrow2[v] = eoffs[vrow[v]]


def _closed_boundary(bd: dict, hole_edges, keep, cap: int):
    """The boundary left once the kept holes are filled: their edges become interior and no edge
    joins (a hole's new triangle has exactly its boundary edges), so it is ``bd`` less those edges,
    without sorting the faces' edges again. Returns ``(finish, part)``: ``part`` is the int32 slice
    of the count that stays, read with the caller's counts, and ``finish(nb2, nt, shift)`` the
    boundary of the new faces in ``_boundary``'s form (triangles nt .. nt + shift - 1 added;
    ``dict(nb=nb2)`` when fewer than 3 stay, as ``_boundary`` returns None)."""
    dev = keep.device
    nb, nv = bd["nb"], bd["vrow"].shape[0] - 1
    alive = wp.ones(nb, dtype=wp.int32, device=dev)
    launch(holes_close_edges_kernel, cap, [hole_edges, keep, alive], device=dev)
    aoffs = _hole_rows(alive, nb)

    def finish(nb2: int, nt: int, shift: int) -> dict:
        if nb2 < 3:
            return dict(nb=nb2)
        entry = wp.empty(2 * nb, dtype=wp.int32, device=dev)
        launch(holes_entry_alive_kernel, 2 * nb, [bd["vcol"], alive, entry], device=dev)
        eoffs = _hole_rows(entry, 2 * nb)
        bkeys = wp.empty(nb2, dtype=wp.int64, device=dev)
        bface = wp.empty(nb2, dtype=wp.int32, device=dev)
        launch(holes_boundary_shrink_kernel, nb, [bd["bkeys"], bd["bface"], alive, aoffs, nt, shift, bkeys,
                                                  bface], device=dev)
        vcol = wp.empty(2 * nb2, dtype=wp.int32, device=dev)
        launch(holes_csr_shrink_kernel, 2 * nb, [bd["vcol"], entry, eoffs, aoffs, vcol], device=dev)
        vrow = wp.empty(nv + 1, dtype=wp.int32, device=dev)
        launch(holes_row_shrink_kernel, nv + 1, [bd["vrow"], eoffs, vrow], device=dev)
        return dict(bkeys=bkeys, bface=bface, nb=nb2, vrow=vrow, vcol=vcol, edges=bd["edges"], ne=bd["ne"])

    return finish, (aoffs, nb, 1)


def fill_holes3(tris, nt: int, quads, nquads: int, nv: int, next_boundary: bool = False):
    """Close every hole bounded by exactly 3 boundary edges with a triangle.

    Why: the three vertex regions of a small or thin triangle can miss a common junction node
    (the fronts meet in two nearby points instead of one) although all three of its edges were
    recovered; the hole left behind has exactly those three edges. A boundary 3-cycle whose
    edges belong to three different faces is such a face (measured on clean fields: 60 of 70
    on c3d_cow, 109 of 114 on c3d_cheburashka were original triangles). The new triangle walks
    each edge against the face beside it (consistent orientation). Two candidate holes that share
    a boundary edge are both left open: filling both would make that edge non-manifold.

    Returns:
        (tris (T + H, 3) int32, T + H, H), and with ``next_boundary`` a fourth: the boundary of the
        new faces for ``fill_holes4`` (its ``boundary``), derived here without a sort or a read of
        its own.
    """
    dev = tris.device
    bd = _boundary(tris, nt, quads, nquads, nv)
    if bd is None:
        return (tris, nt, 0, dict(nb=0)) if next_boundary else (tris, nt, 0)
    bkeys, bface, nb, vrow, vcol = bd["bkeys"], bd["bface"], bd["nb"], bd["vrow"], bd["vcol"]
    counts = wp.empty(nb, dtype=wp.int32, device=dev)
    launch(holes_hole3_count_kernel, nb, [bkeys, bface, nb, vrow, vcol, counts], device=dev)
    hoffs = _hole_rows(counts, nb)

    def write(cap):
        holes = wp.empty((cap, 3), dtype=wp.int32, device=dev)
        hole_edges = wp.empty((cap, 3), dtype=wp.int32, device=dev)
        edge_use = wp.zeros(nb, dtype=wp.int32, device=dev)
        launch(holes_hole3_write_kernel, nb,
               [bkeys, bface, nb, vrow, vcol, tris, nt, quads, hoffs, holes, hole_edges, edge_use], device=dev)
        keep = wp.empty(cap, dtype=wp.int32, device=dev)
        launch(holes_hole_keep_kernel, cap, [hole_edges, edge_use, hoffs, nb, keep], device=dev)
        parts = [(hoffs, nb, 1)]
        if next_boundary:
            finish[0], part = _closed_boundary(bd, hole_edges, keep, cap)
            parts.append(part)

        def emit(koffs, out):
            launch(faces_compact_rows_kernel, cap, [holes, keep, koffs, 0, nt, out], device=dev)

        return keep, emit, parts

    finish = [None]
    out, nt2, nk, vals = _append_kept(tris, nt, nb, 1, write)
    if not next_boundary:
        return out, nt2, nk
    return out, nt2, nk, (finish[0](int(vals[0]), nt, nk) if nk else bd)


@wp.func
def holes_hole4(bkeys: wp.array(dtype=wp.int64), bface: wp.array(dtype=wp.int32), nb: int,
                edges: wp.array(dtype=wp.int64), ne: int, i: int, j: int, l: int) -> wp.vec3i:
    """For boundary edge i = (a, b), boundary edge j at a and boundary edge l at b: (c, d, m)
    when j = (a, d), l = (b, c) and m = (c, d) close a 4-edge hole a-b-c-d owned by four
    different faces, neither diagonal a-c nor b-d is already an edge, and i is the smallest of
    the four keys (one emitter per hole); else (-1, -1, -1)."""
    none = wp.vec3i(-1, -1, -1)
    k = bkeys[i]
    a = int(k >> wp.int64(32))
    b = int(k & LOW32)
    kj = bkeys[j]
    kl = bkeys[l]
    if j == i or l == i or j == l or kj < k or kl < k:
        return none
    d = int(kj >> wp.int64(32))
    if d == a:
        d = int(kj & LOW32)
    c = int(kl >> wp.int64(32))
    if c == b:
        c = int(kl & LOW32)
    if d == b or c == a or c == d:
        return none
    kcd = faces_pair_key(c, d)
    m = find_key(bkeys, nb, kcd)
    if m < 0 or kcd < k:
        return none
    fi = bface[i]
    fj = bface[j]
    fl = bface[l]
    fm = bface[m]
    if fi == fj or fi == fl or fi == fm or fj == fl or fj == fm or fl == fm:
        return none
    if faces_has_edge(edges, ne, a, c) == 1 or faces_has_edge(edges, ne, b, d) == 1:
        return none
    return wp.vec3i(c, d, m)


@wp.kernel
def holes_hole4_count_kernel(bkeys: wp.array(dtype=wp.int64), bface: wp.array(dtype=wp.int32), nb: int,
                             edges: wp.array(dtype=wp.int64), ne: int, vrow: wp.array(dtype=wp.int32),
                             vcol: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32)):
    """counts[i] = 4-edge holes emitted by boundary edge i."""
    i = wp.tid()
    k = bkeys[i]
    a = int(k >> wp.int64(32))
    b = int(k & LOW32)
    n = int(0)
    for t in range(vrow[a], vrow[a + 1]):
        for u in range(vrow[b], vrow[b + 1]):
            if holes_hole4(bkeys, bface, nb, edges, ne, i, vcol[t], vcol[u])[0] >= 0:
                n += 1
    counts[i] = n


@wp.kernel
def holes_hole4_write_kernel(bkeys: wp.array(dtype=wp.int64), bface: wp.array(dtype=wp.int32), nb: int,
                             edges: wp.array(dtype=wp.int64), ne: int, vrow: wp.array(dtype=wp.int32),
                             vcol: wp.array(dtype=wp.int32), tris: wp.array2d(dtype=wp.int32), nt: int,
                             quads: wp.array2d(dtype=wp.int32), offsets: wp.array(dtype=wp.int32),
                             holes: wp.array2d(dtype=wp.int32), hole_edges: wp.array2d(dtype=wp.int32),
                             edge_use: wp.array(dtype=wp.int32)):
    """Write each 4-edge hole as a polygon that walks edge (a, b) against the face beside it, its
    four boundary edges, and count per boundary edge the holes that would close it (nothing at
    rows past those of ``holes``: the caller lays them out again)."""
    i = wp.tid()
    k = bkeys[i]
    a = int(k >> wp.int64(32))
    b = int(k & LOW32)
    o = offsets[i]
    for t in range(vrow[a], vrow[a + 1]):
        for u in range(vrow[b], vrow[b + 1]):
            j = vcol[t]
            l = vcol[u]
            r = holes_hole4(bkeys, bface, nb, edges, ne, i, j, l)
            if r[0] >= 0 and o < holes.shape[0]:
                if faces_traverses(tris, nt, quads, bface[i], a, b) == 1:
                    holes[o, 0] = b
                    holes[o, 1] = a
                    holes[o, 2] = r[1]
                    holes[o, 3] = r[0]
                else:
                    holes[o, 0] = a
                    holes[o, 1] = b
                    holes[o, 2] = r[0]
                    holes[o, 3] = r[1]
                hole_edges[o, 0] = i
                hole_edges[o, 1] = j
                hole_edges[o, 2] = l
                hole_edges[o, 3] = r[2]
                wp.atomic_add(edge_use, i, 1)
                wp.atomic_add(edge_use, j, 1)
                wp.atomic_add(edge_use, l, 1)
                wp.atomic_add(edge_use, r[2], 1)
                o += 1


@wp.kernel
def holes_hole4_diagonal_keys_kernel(holes: wp.array2d(dtype=wp.int32), n_holes: wp.array(dtype=wp.int32),
                                     at: int, keys: wp.array(dtype=wp.int64), vals: wp.array(dtype=wp.int32)):
    """Both diagonal keys of every candidate hole (h < n_holes[at]); past the count, distinct keys
    above any diagonal's."""
    h = wp.tid()
    vals[2 * h] = h
    vals[2 * h + 1] = h
    if h >= n_holes[at]:
        keys[2 * h] = PAD_KEY - wp.int64(2 * h)
        keys[2 * h + 1] = PAD_KEY - wp.int64(2 * h + 1)
        return
    keys[2 * h] = faces_pair_key(holes[h, 0], holes[h, 2])
    keys[2 * h + 1] = faces_pair_key(holes[h, 1], holes[h, 3])


@wp.kernel
def holes_hole4_shared_diagonal_kernel(keys: wp.array(dtype=wp.int64), vals: wp.array(dtype=wp.int32), n: int,
                                       keep: wp.array(dtype=wp.int32)):
    """keep[h] = 0 when a diagonal of hole h is a diagonal of another candidate too (two holes on
    the same opposite corners: filling both would put that diagonal on more than two faces)."""
    i = wp.tid()
    k = keys[i]
    if (i > 0 and keys[i - 1] == k) or (i + 1 < n and keys[i + 1] == k):
        keep[vals[i]] = 0


@wp.kernel
def holes_hole4_emit_kernel(holes: wp.array2d(dtype=wp.int32), keep: wp.array(dtype=wp.int32),
                            offsets: wp.array(dtype=wp.int32), nt: int, pos: wp.array(dtype=wp.vec3),
                            out: wp.array2d(dtype=wp.int32)):
    """Two triangles per kept 4-edge hole (p0, p1, p2, p3), split along the shorter diagonal
    (kernels/flips.py re-decides it later from the BDF samples)."""
    h = wp.tid()
    if keep[h] == 0:
        return
    r = nt + 2 * offsets[h]
    s = int(0)
    if wp.length(pos[holes[h, 1]] - pos[holes[h, 3]]) < wp.length(pos[holes[h, 0]] - pos[holes[h, 2]]):
        s = 1
    p0 = holes[h, s]
    p1 = holes[h, s + 1]
    p2 = holes[h, s + 2]
    p3 = holes[h, (s + 3) % 4]
    out[r, 0] = p0
    out[r, 1] = p1
    out[r, 2] = p2
    out[r + 1, 0] = p0
    out[r + 1, 1] = p2
    out[r + 1, 2] = p3


def fill_holes4(tris, nt: int, quads, nquads: int, nv: int, pos, boundary=None):
    """Close every hole bounded by exactly 4 boundary edges with two triangles.

    Why: like a 3-edge hole (fill_holes3), the four regions of two thin triangles that share an
    edge can meet without a junction node of either triangle although the quad's four sides were
    recovered (c3d_cow at 512: 12 such holes, every one two original triangles). A boundary
    4-cycle a-b-c-d whose edges belong to four different faces and whose diagonals are not mesh
    edges is filled, split along the shorter diagonal (``pos`` (V,) vec3, the current vertex
    positions); the edge flips re-decide the diagonal from the BDF. Candidates that share a
    boundary edge or a diagonal (the same two opposite corners) stay open.

    boundary: the boundary of these faces, when the caller has it (``fill_holes3``'s
    ``next_boundary``); else found here.

    Returns:
        (tris (T + 2H, 3) int32, T + 2H, H).
    """
    dev = tris.device
    bd = _boundary(tris, nt, quads, nquads, nv) if boundary is None else boundary
    if bd is None or bd["nb"] < 4:
        return tris, nt, 0
    bkeys, bface, nb, vrow, vcol, edges, ne = (bd[k] for k in ("bkeys", "bface", "nb", "vrow", "vcol", "edges",
                                                               "ne"))
    counts = wp.empty(nb, dtype=wp.int32, device=dev)
    launch(holes_hole4_count_kernel, nb, [bkeys, bface, nb, edges, ne, vrow, vcol, counts], device=dev)
    hoffs = _hole_rows(counts, nb)

    def write(cap):
        holes = wp.empty((cap, 4), dtype=wp.int32, device=dev)
        hole_edges = wp.empty((cap, 4), dtype=wp.int32, device=dev)
        edge_use = wp.zeros(nb, dtype=wp.int32, device=dev)
        launch(holes_hole4_write_kernel, nb, [bkeys, bface, nb, edges, ne, vrow, vcol, tris, nt, quads, hoffs,
                                              holes, hole_edges, edge_use], device=dev)
        keep = wp.empty(cap, dtype=wp.int32, device=dev)
        launch(holes_hole_keep_kernel, cap, [hole_edges, edge_use, hoffs, nb, keep], device=dev)
        # and none of its diagonals is another candidate's (both would add that diagonal); the rows
        # past the count get distinct keys above every diagonal's, so they sort last and meet none
        dkeys = wp.empty(4 * cap, dtype=wp.int64, device=dev)
        dvals = wp.empty(4 * cap, dtype=wp.int32, device=dev)
        launch(holes_hole4_diagonal_keys_kernel, cap, [holes, hoffs, nb, dkeys, dvals], device=dev)
        sort_pairs(dkeys, dvals, 2 * cap, key_bits=63)
        launch(holes_hole4_shared_diagonal_kernel, 2 * cap, [dkeys, dvals, 2 * cap, keep], device=dev)

        def emit(koffs, out):
            launch(holes_hole4_emit_kernel, cap, [holes, keep, koffs, nt, pos, out], device=dev)

        return keep, emit, [(hoffs, nb, 1)]

    return _append_kept(tris, nt, nb, 2, write)[:3]


# -- the 4-edge holes' diagonals (chosen after the placement) ---------------------------------------
@wp.kernel
def holes_fill_quads_kernel(tris: wp.array2d(dtype=wp.int32), first: int, orow: wp.array(dtype=wp.int32),
                            quads: wp.array(dtype=wp.vec4i), nsamp: wp.array(dtype=wp.int32)):
    """Filled hole h = rows (first + 2h, first + 2h + 1) = (p0, p1, p2), (p0, p2, p3): quads[h] =
    (p0, p1, p2, p3) (owners and corners of its quad fit) and its samples, or nsamp 0 when the
    rows are not a pair as fill_holes4 writes it."""
    h = wp.tid()
    r = first + 2 * h
    nsamp[h] = 0
    q = wp.vec4i(tris[r, 0], tris[r, 1], tris[r, 2], tris[r + 1, 2])
    quads[h] = q
    if tris[r + 1, 0] != q[0] or tris[r + 1, 1] != q[2]:
        return
    nsamp[h] = flips_run_total(q, orow)


@wp.kernel
def holes_fill_diagonal_kernel(tris: wp.array2d(dtype=wp.int32), first: int, pos: wp.array(dtype=wp.vec3),
                               quads: wp.array(dtype=wp.vec4i), fits: wp.array(dtype=wp.vec4),
                               min_samples: int, max_msr: float, voxel_area: float, scale: PerSample,
                               changed: wp.array(dtype=wp.int32), keep: wp.array(dtype=wp.int32)):
    """Filled hole h = (p0, p1, p2), (p0, p2, p3) with its quad fit ``fits[h]``: switch to
    (p1, p2, p3), (p1, p3, p0) when that explains the quad's samples with a smaller sum of squared
    residuals (no margin: neither diagonal had a junction); keep[row] = 0 for both rows when the
    better one still leaves a mean squared residual above ``max_msr`` (not two triangles), or when
    a quad of at least FILL_MIN_AREA voxels^2 holds fewer than FILL_MIN_DENSITY samples per
    voxel^2 (no surface there: a real hole)."""
    h = wp.tid()
    r = first + 2 * h
    keep[r] = 1
    keep[r + 1] = 1
    q = quads[h]
    voxel_area = per_sample(voxel_area, scale, q[0], 1)
    p0 = q[0]
    p1 = q[1]
    p2 = q[2]
    p3 = q[3]
    if tris[r + 1, 0] != p0 or tris[r + 1, 1] != p2:
        return      # not a pair as fill_holes4 writes it
    a = pos[p0]
    b = pos[p1]
    c = pos[p2]
    d = pos[p3]
    fit = fits[h]
    ssr_cur = fit[0]
    ssr_alt = fit[1]
    cnt = int(fit[3])
    area = 0.5 * (wp.length(wp.cross(b - a, c - a)) + wp.length(wp.cross(c - a, d - a))) / voxel_area
    if area >= FILL_MIN_AREA and float(cnt) < FILL_MIN_DENSITY * area:
        keep[r] = 0
        keep[r + 1] = 0
    elif cnt >= min_samples and wp.min(ssr_cur, ssr_alt) > max_msr * float(cnt):
        keep[r] = 0
        keep[r + 1] = 0
    elif cnt >= min_samples and ssr_alt < ssr_cur:
        tris[r, 0] = p1
        tris[r, 1] = p2
        tris[r, 2] = p3
        tris[r + 1, 0] = p1
        tris[r + 1, 1] = p3
        tris[r + 1, 2] = p0
        wp.atomic_add(changed, 0, 1)


def choose_fill_diagonals(tris, nt: int, first: int, n_holes: int, pos, crossing, f, owner, nq: int, ns: int,
                          voxel: float, max_dist: float = 2.0, min_samples: int = 3,
                          max_msr: float = FILL_MAX_MSR, owner_rows=None, samples=None) -> tuple:
    """Split each 4-edge hole that kernels/faces.py ``fill_holes4`` closed (rows ``first`` ..
    ``first + 2 n_holes`` of ``tris``, the last ones) along the diagonal whose triangles predict
    the BDF of the quad's samples better, and reopen it when neither predicts them (mean squared
    residual above ``max_msr``: the hole is not two triangles but several faces, or holds the
    samples of another sheet), or when it covers no surface (too few samples for its area: a real
    hole, which on a noisy field no off-surface test reopens).
    Same samples and prediction as the flips, without their significance test: no junction
    favours either diagonal.

    Returns:
        (tris, T', holes switched to the other diagonal, holes reopened).
    """
    dev = tris.device
    if n_holes == 0 or nq == 0:
        return tris, nt, 0, 0
    changed = wp.zeros(1, dtype=wp.int32, device=dev)
    keep = wp.ones(nt, dtype=wp.int32, device=dev)
    orow, ocross, of = owner_inputs(owner_rows, samples, owner, crossing, f, nq, ns)
    quads = wp.empty(n_holes, dtype=wp.vec4i, device=dev)
    nsamp = wp.empty(n_holes, dtype=wp.int32, device=dev)
    launch(holes_fill_quads_kernel, n_holes, [tris, first, orow, quads, nsamp], device=dev)
    (dist_w, area_w), scale = voxel_scaled(voxel, lambda v: max_dist * v, lambda v: v * v)
    fits = quad_fits(quads, quads, nsamp, n_holes, pos, ocross, of, orow, dist_w, scale)
    launch(holes_fill_diagonal_kernel, n_holes, [tris, first, pos, quads, fits, int(min_samples), float(max_msr),
                                                 area_w, scale, changed, keep], device=dev)
    offsets = wp.empty(nt, dtype=wp.int32, device=dev)
    (kept,), (switched,) = exclusive_totals((keep, offsets, nt), extra=[(changed, 0, 1)])   # one read
    switched = int(switched)
    if kept == nt:
        return tris, nt, switched, 0
    out = wp.empty((max(kept, 1), 3), dtype=wp.int32, device=dev)
    launch(faces_compact_rows_kernel, nt, [tris, keep, offsets, 0, 0, out], device=dev)
    return out, kept, switched, (nt - kept) // 2
