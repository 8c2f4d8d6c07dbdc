"""Decoder stage 5: mesh edges from the owner partition, and faces from where owners meet.

Edges. A dual-graph edge whose endpoints have different owners is a piece of the front between
two vertex regions; every such owner pair is a mesh edge (its multiplicity = front length).

Faces. In the BDF the dominance regions of a triangle's three vertices meet at its centroid
(the BDF minimum, 1/3), and nowhere else do those three regions meet. So a 3-cycle (a, b, c)
of the edge graph is accepted as a face only where the partition has a junction of a, b and c:
a dual node whose closed 1-hop neighbourhood holds exactly those three owners. A 3-cycle around
a hole or across a thin part has no such junction and is rejected. A node that sees four
owners forming a 4-cycle of mesh edges is a quad whose diagonal front was not resolved; if one
diagonal is a mesh edge, the quad is emitted as its two triangles instead.

Orientation. Every candidate votes with the oriented DC normal of its junction node (the quad
area normal times the parity sign); each face takes the sign of its votes' sum.

Ids. Triangle keys pack three sorted seed ids in 21 bits each (seeds < 2^21); quads use a pair
(smallest id, the other three packed) sorted lexicographically by two stable radix passes.
"""
import sys

import warp as wp

from .device_loop import loop_round_kernel, run_while
from .launch import launch
from .primitives import LOW32, csr_row_kernel, exclusive_total, exclusive_totals
from .sparse_hash import find_key, sort_pairs, unique_sorted, unique_sorted_on_device

# no FMA contraction, so CUDA rounds as the CPU backend does (the same mesh on both), and no
# adjoints (forward-only kernels), which halves compile time
wp.set_module_options({"fuse_fp": False, "enable_backward": False})

ID_BITS = 21
ID_MASK = wp.constant(wp.int64((1 << ID_BITS) - 1))
MAX_OWNERS = 8
owners_t = wp.types.vector(length=MAX_OWNERS, dtype=wp.int32)

# stats slots
STAT_JUNCTION3 = 0      # nodes seeing exactly 3 owners
STAT_JUNCTION4 = 1      # nodes seeing exactly 4
STAT_JUNCTION5 = 2      # nodes seeing 5 or more (ignored)
STAT_OPEN3 = 3          # 3-owner nodes whose owners are not a 3-cycle of mesh edges
STAT_K4 = 4             # 4-owner nodes with all 6 pairs adjacent (left to 3-owner nodes)
STAT_SLOTS = 5


@wp.func
def faces_pair_key(a: int, b: int) -> wp.int64:
    """Undirected edge key (min << 32 | max)."""
    return (wp.int64(wp.min(a, b)) << wp.int64(32)) | wp.int64(wp.max(a, b))


@wp.func
def faces_has_edge(edge_keys: wp.array(dtype=wp.int64), ne: int, a: int, b: int) -> int:
    """1 when (a, b) is a mesh edge."""
    if find_key(edge_keys, ne, faces_pair_key(a, b)) >= 0:
        return 1
    return 0


@wp.func
def faces_tri_key(a: int, b: int, c: int) -> wp.int64:
    """Key of a triangle from sorted ids a < b < c."""
    return (wp.int64(a) << wp.int64(42)) | (wp.int64(b) << wp.int64(21)) | wp.int64(c)


@wp.kernel
def faces_edge_count_kernel(row: wp.array(dtype=wp.int32), col: wp.array(dtype=wp.int32),
                            owner: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32)):
    """counts[u] = dual edges (u, v), u < v, whose endpoints have different valid owners."""
    u = wp.tid()
    ou = owner[u]
    c = int(0)
    if ou >= 0:
        for e in range(row[u], row[u + 1]):
            v = col[e]
            ov = owner[v]
            if v > u and ov >= 0 and ov != ou:
                c += 1
    counts[u] = c


@wp.kernel
def faces_edge_write_kernel(row: wp.array(dtype=wp.int32), col: wp.array(dtype=wp.int32),
                            owner: wp.array(dtype=wp.int32), offsets: wp.array(dtype=wp.int32),
                            keys: wp.array(dtype=wp.int64)):
    """Owner-pair key of every front edge counted by faces_edge_count_kernel."""
    u = wp.tid()
    ou = owner[u]
    if ou < 0:
        return
    o = offsets[u]
    for e in range(row[u], row[u + 1]):
        v = col[e]
        ov = owner[v]
        if v > u and ov >= 0 and ov != ou:
            keys[o] = faces_pair_key(ou, ov)
            o += 1


@wp.kernel
def faces_run_length_kernel(run_start: wp.array(dtype=wp.int32), n_runs: wp.array(dtype=wp.int32),
                            lengths: wp.array(dtype=wp.int32)):
    """lengths[r] = run_start[r+1] - run_start[r] for the runs r < n_runs[0] (launched for a bound)."""
    r = wp.tid()
    if r < n_runs[0]:
        lengths[r] = run_start[r + 1] - run_start[r]


@wp.func
def faces_gather_owners(row: wp.array(dtype=wp.int32), col: wp.array(dtype=wp.int32),
                        owner: wp.array(dtype=wp.int32), u: int) -> owners_t:
    """Distinct valid owners of u's closed 1-hop neighbourhood, sorted; -1 pads; the last slot
    holds the count (MAX_OWNERS-1 means 'that many or more')."""
    s = owners_t()
    for i in range(MAX_OWNERS):
        s[i] = -1
    cnt = int(0)
    limit = MAX_OWNERS - 1
    for t in range(row[u] - 1, row[u + 1]):
        o = owner[u]
        if t >= row[u]:
            o = owner[col[t]]
        if o < 0:
            continue
        seen = int(0)
        for i in range(limit):
            if i < cnt and s[i] == o:
                seen = 1
        if seen == 0:
            if cnt < limit:
                # insertion keeps the list sorted
                j = cnt
                while j > 0 and s[j - 1] > o:
                    s[j] = s[j - 1]
                    j -= 1
                s[j] = o
                cnt += 1
            else:
                cnt = limit
    s[MAX_OWNERS - 1] = cnt
    return s


@wp.func
def faces_vote(pos: wp.array(dtype=wp.vec3), a: int, b: int, c: int, n: wp.vec3) -> int:
    """+1 when triangle (a, b, c) faces along n, else -1."""
    fn = wp.cross(pos[b] - pos[a], pos[c] - pos[a])
    if wp.dot(fn, n) >= 0.0:
        return 1
    return -1


@wp.func
def faces_quad_order(edge_keys: wp.array(dtype=wp.int64), ne: int, s: owners_t) -> wp.vec4i:
    """For 4 sorted owners: (x, y, z, kind) where the 4-cycle is s0-x-y-z. kind: 0 = no 4-cycle
    or K4, 1 = quad without diagonal, 2 = diagonal s0-y present, 3 = diagonal x-z present."""
    a = s[0]
    b = s[1]
    c = s[2]
    d = s[3]
    ab = faces_has_edge(edge_keys, ne, a, b)
    ac = faces_has_edge(edge_keys, ne, a, c)
    ad = faces_has_edge(edge_keys, ne, a, d)
    bc = faces_has_edge(edge_keys, ne, b, c)
    bd = faces_has_edge(edge_keys, ne, b, d)
    cd = faces_has_edge(edge_keys, ne, c, d)
    out = wp.vec4i(0, 0, 0, 0)
    if ab + ac + ad + bc + bd + cd == 6:
        return out
    # the three possible 4-cycles through a, with the vertex opposite a
    if ab == 1 and bc == 1 and cd == 1 and ad == 1:
        out = wp.vec4i(b, c, d, 1)
        if ac == 1:
            out[3] = 2
        elif bd == 1:
            out[3] = 3
    elif ab == 1 and bd == 1 and cd == 1 and ac == 1:
        out = wp.vec4i(b, d, c, 1)
        if ad == 1:
            out[3] = 2
        elif bc == 1:
            out[3] = 3
    elif ac == 1 and bc == 1 and bd == 1 and ad == 1:
        out = wp.vec4i(c, b, d, 1)
        if ab == 1:
            out[3] = 2
        elif cd == 1:
            out[3] = 3
    return out


@wp.func
def faces_sorted3(a: int, b: int, c: int) -> wp.vec3i:
    """Sort three ids."""
    x = wp.min(a, wp.min(b, c))
    z = wp.max(a, wp.max(b, c))
    y = a + b + c - x - z
    return wp.vec3i(x, y, z)


@wp.kernel
def faces_candidate_count_kernel(row: wp.array(dtype=wp.int32), col: wp.array(dtype=wp.int32),
                                 owner: wp.array(dtype=wp.int32), edge_keys: wp.array(dtype=wp.int64),
                                 n_edges: wp.array(dtype=wp.int32), tri_counts: wp.array(dtype=wp.int32),
                                 quad_counts: wp.array(dtype=wp.int32), stats: wp.array(dtype=wp.int32)):
    """Triangle and quad candidates each node's owner junction yields (0-2 and 0-1); n_edges[0]:
    the mesh edges in edge_keys."""
    u = wp.tid()
    ne = n_edges[0]
    tri_counts[u] = 0
    quad_counts[u] = 0
    s = faces_gather_owners(row, col, owner, u)
    cnt = s[MAX_OWNERS - 1]
    if cnt == 3:
        wp.atomic_add(stats, STAT_JUNCTION3, 1)
        if (faces_has_edge(edge_keys, ne, s[0], s[1]) == 1 and faces_has_edge(edge_keys, ne, s[1], s[2]) == 1
                and faces_has_edge(edge_keys, ne, s[0], s[2]) == 1):
            tri_counts[u] = 1
        else:
            wp.atomic_add(stats, STAT_OPEN3, 1)
    elif cnt == 4:
        wp.atomic_add(stats, STAT_JUNCTION4, 1)
        q = faces_quad_order(edge_keys, ne, s)
        if q[3] == 1:
            quad_counts[u] = 1
        elif q[3] >= 2:
            tri_counts[u] = 2
        else:
            # K4 is left to the 3-owner nodes; a 4-set that is no 4-cycle yields nothing here
            if (faces_has_edge(edge_keys, ne, s[0], s[1]) + faces_has_edge(edge_keys, ne, s[0], s[2])
                    + faces_has_edge(edge_keys, ne, s[0], s[3]) + faces_has_edge(edge_keys, ne, s[1], s[2])
                    + faces_has_edge(edge_keys, ne, s[1], s[3]) + faces_has_edge(edge_keys, ne, s[2], s[3])) == 6:
                wp.atomic_add(stats, STAT_K4, 1)
    elif cnt > 4:
        wp.atomic_add(stats, STAT_JUNCTION5, 1)


@wp.kernel
def faces_candidate_write_kernel(row: wp.array(dtype=wp.int32), col: wp.array(dtype=wp.int32),
                                 owner: wp.array(dtype=wp.int32), edge_keys: wp.array(dtype=wp.int64),
                                 n_edges: wp.array(dtype=wp.int32), normal: wp.array(dtype=wp.vec3),
                                 sign: wp.array(dtype=wp.int32), pos: wp.array(dtype=wp.vec3),
                                 tri_counts: wp.array(dtype=wp.int32), tri_offsets: wp.array(dtype=wp.int32),
                                 quad_counts: wp.array(dtype=wp.int32), quad_offsets: wp.array(dtype=wp.int32),
                                 tri_keys: wp.array(dtype=wp.int64), tri_votes: wp.array(dtype=wp.int32),
                                 quad_hi: wp.array(dtype=wp.int64), quad_lo: wp.array(dtype=wp.int64),
                                 quad_cycle: wp.array(dtype=wp.vec4i), quad_votes: wp.array(dtype=wp.int32)):
    """Write each node's candidates: sorted-id keys plus an orientation vote from its DC normal."""
    u = wp.tid()
    ne = n_edges[0]
    nt = tri_counts[u]
    nqd = quad_counts[u]
    if nt == 0 and nqd == 0:
        return
    n = normal[u] * wp.float32(sign[u])
    s = faces_gather_owners(row, col, owner, u)
    cnt = s[MAX_OWNERS - 1]
    if cnt == 3:
        o = tri_offsets[u]
        tri_keys[o] = faces_tri_key(s[0], s[1], s[2])
        tri_votes[o] = faces_vote(pos, s[0], s[1], s[2], n)
        return
    q = faces_quad_order(edge_keys, ne, s)
    a = s[0]
    x = q[0]
    y = q[1]
    z = q[2]
    if nqd == 1:
        o = quad_offsets[u]
        # sorted ids of the other three, packed, as the low key
        t = faces_sorted3(x, y, z)
        quad_hi[o] = wp.int64(a)
        quad_lo[o] = faces_tri_key(t[0], t[1], t[2])
        quad_cycle[o] = wp.vec4i(a, x, y, z)
        fn = wp.cross(pos[y] - pos[a], pos[z] - pos[x])
        if wp.dot(fn, n) >= 0.0:
            quad_votes[o] = 1
        else:
            quad_votes[o] = -1
        return
    o = tri_offsets[u]
    # split the cycle a-x-y-z along its recovered diagonal; each half is a triangle candidate
    if q[3] == 2:
        t1 = faces_sorted3(a, x, y)
        t2 = faces_sorted3(a, y, z)
    else:
        t1 = faces_sorted3(x, y, z)
        t2 = faces_sorted3(x, z, a)
    tri_keys[o] = faces_tri_key(t1[0], t1[1], t1[2])
    tri_votes[o] = faces_vote(pos, t1[0], t1[1], t1[2], n)
    tri_keys[o + 1] = faces_tri_key(t2[0], t2[1], t2[2])
    tri_votes[o + 1] = faces_vote(pos, t2[0], t2[1], t2[2], n)


@wp.kernel
def faces_tri_emit_kernel(keys: wp.array(dtype=wp.int64), perm: wp.array(dtype=wp.int32),
                          run_start: wp.array(dtype=wp.int32), votes: wp.array(dtype=wp.int32),
                          tris: wp.array2d(dtype=wp.int32), support: wp.array(dtype=wp.int32)):
    """One oriented triangle per run of equal keys; support = number of junction nodes."""
    r = wp.tid()
    k = keys[run_start[r]]
    a = int((k >> wp.int64(42)) & ID_MASK)
    b = int((k >> wp.int64(21)) & ID_MASK)
    c = int(k & ID_MASK)
    total = int(0)
    for i in range(run_start[r], run_start[r + 1]):
        total += votes[perm[i]]
    tris[r, 0] = a
    if total >= 0:
        tris[r, 1] = b
        tris[r, 2] = c
    else:
        tris[r, 1] = c
        tris[r, 2] = b
    support[r] = run_start[r + 1] - run_start[r]


@wp.kernel
def faces_gather_i64_kernel(src: wp.array(dtype=wp.int64), perm: wp.array(dtype=wp.int32),
                            dst: wp.array(dtype=wp.int64)):
    """dst[i] = src[perm[i]]."""
    i = wp.tid()
    dst[i] = src[perm[i]]


@wp.kernel
def faces_pair_run_kernel(hi: wp.array(dtype=wp.int64), lo: wp.array(dtype=wp.int64),
                          flags: wp.array(dtype=wp.int32)):
    """flags[i] = 1 where the sorted (hi, lo) pair differs from the previous one."""
    i = wp.tid()
    flags[i] = 1
    if i > 0:
        if hi[i] == hi[i - 1] and lo[i] == lo[i - 1]:
            flags[i] = 0


@wp.kernel
def faces_pair_compact_kernel(flags: wp.array(dtype=wp.int32), offsets: wp.array(dtype=wp.int32),
                              run_start: wp.array(dtype=wp.int32)):
    """run_start[r] = first sorted position of run r."""
    i = wp.tid()
    if flags[i] == 1:
        run_start[offsets[i]] = i


@wp.kernel
def faces_quad_emit_kernel(perm: wp.array(dtype=wp.int32), run_start: wp.array(dtype=wp.int32),
                           cycle: wp.array(dtype=wp.vec4i), votes: wp.array(dtype=wp.int32),
                           quads: wp.array2d(dtype=wp.int32)):
    """One oriented quad per run of equal 4-sets."""
    r = wp.tid()
    total = int(0)
    for i in range(run_start[r], run_start[r + 1]):
        total += votes[perm[i]]
    cy = cycle[perm[run_start[r]]]
    quads[r, 0] = cy[0]
    if total >= 0:
        quads[r, 1] = cy[1]
        quads[r, 2] = cy[2]
        quads[r, 3] = cy[3]
    else:
        quads[r, 1] = cy[3]
        quads[r, 2] = cy[2]
        quads[r, 3] = cy[1]


@wp.kernel
def faces_face_edges_kernel(tris: wp.array2d(dtype=wp.int32), nt: int, quads: wp.array2d(dtype=wp.int32),
                            keys: wp.array(dtype=wp.int64), vals: wp.array(dtype=wp.int32)):
    """Undirected edge keys of every output face (3 per triangle, 4 per quad)."""
    f = wp.tid()
    if f < nt:
        for i in range(3):
            keys[3 * f + i] = faces_pair_key(tris[f, i], tris[f, (i + 1) % 3])
            vals[3 * f + i] = f
    else:
        q = f - nt
        base = 3 * nt + 4 * q
        for i in range(4):
            keys[base + i] = faces_pair_key(quads[q, i], quads[q, (i + 1) % 4])
            vals[base + i] = f


@wp.kernel
def faces_edge_use_stats_kernel(keys: wp.array(dtype=wp.int64), m: int, vertex_sample: wp.array(dtype=wp.int32),
                                per_sample: int, stats: wp.array(dtype=wp.int32), boundary: wp.array(dtype=wp.int32)):
    """Over the m sorted edge keys: stats[2 s] += boundary edges (1 face), stats[2 s + 1] +=
    non-manifold edges (> 2 faces), s the sample of the edge's first vertex (0 without
    ``per_sample``: a single mesh); boundary[i] = 1 where a boundary edge's run starts."""
    i = wp.tid()
    n = faces_run_length(keys, m, i)
    boundary[i] = 0
    if n == 0:
        return
    s = 0
    if per_sample != 0:
        s = vertex_sample[int(keys[i] >> wp.int64(32))]
    if n == 1:
        boundary[i] = 1
        wp.atomic_add(stats, 2 * s, 1)
    elif n > 2:
        wp.atomic_add(stats, 2 * s + 1, 1)


def _sort(keys: wp.array, count: int):
    """Sort keys[0:count] (buffer of 2*count); returns the permutation (2*count,) int32."""
    dev = keys.device
    perm = wp.empty(max(2 * count, 1), dtype=wp.int32, device=dev)
    if count:
        launch(faces_iota_kernel, count, [perm], device=dev)
        sort_pairs(keys, perm, count, key_bits=63)
    return perm


def _unique(keys: wp.array, count: int):
    """Sort keys[0:count] (buffer of 2*count) and find runs: (perm, unique, run_start, n_unique)."""
    perm = _sort(keys, count)
    unique, run_start, nu = unique_sorted(keys, count)
    return perm, unique, run_start, nu


@wp.kernel
def faces_iota_kernel(a: wp.array(dtype=wp.int32)):
    """a[i] = i."""
    i = wp.tid()
    a[i] = i


def mesh_edges(row, col, owner, nq: int, read_count: bool = True) -> dict:
    """Unique owner pairs across the fronts.

    Returns dict with ``keys`` (M,) int64 sorted (a << 32 | b, a < b), ``mult`` (M,) int32
    front lengths (dual edges per mesh edge), ``count`` (1,) int32 device array M and ``ne``
    (host int M; None with ``read_count`` False: ``extract_faces`` reads it with its own totals,
    and ``keys`` / ``mult`` are then laid out for the front edges, M or more).
    """
    dev = owner.device
    counts = wp.empty(max(nq, 1), dtype=wp.int32, device=dev)
    offsets = wp.empty(max(nq, 1), dtype=wp.int32, device=dev)
    total = 0
    if nq:
        launch(faces_edge_count_kernel, nq, [row, col, owner, counts], device=dev)
        total = exclusive_total(counts, offsets, nq)
    keys = wp.empty(max(2 * total, 1), dtype=wp.int64, device=dev)
    if total == 0:
        return dict(keys=wp.empty(0, dtype=wp.int64, device=dev), mult=wp.empty(1, dtype=wp.int32, device=dev),
                    count=wp.zeros(1, dtype=wp.int32, device=dev), ne=0 if read_count else None)
    launch(faces_edge_write_kernel, nq, [row, col, owner, offsets, keys], device=dev)
    _sort(keys, total)
    # the unique count stays on the device: the runs are laid out for the front edges
    unique, run_start, count = unique_sorted_on_device(keys, total)
    mult = wp.empty(total, dtype=wp.int32, device=dev)
    launch(faces_run_length_kernel, total, [run_start, count, mult], device=dev)
    return dict(keys=unique, mult=mult, count=count, ne=int(count.numpy()[0]) if read_count else None)


def extract_faces(row, col, owner, edge_keys, ne, normal, sign, pos, nq: int) -> dict:
    """Faces from owner junctions.

    Args:
        row, col: dual graph CSR.
        owner: (Q,) int32 seed index per node (-1 unreached).
        edge_keys: (M,) int64 sorted mesh edge keys; ne = M, a host int or a (1,) int32 device
            array (``mesh_edges`` ``count``, read here with the candidate totals).
        normal: (Q,) vec3 DC quad area normals; sign: (Q,) int32 parity orientation.
        pos: (S,) vec3 vertex positions.
        nq: Q.

    Returns:
        dict with ``tris`` (T, 3) int32, ``support`` (T,) int32 junction nodes per triangle,
        ``quads`` (U, 4) int32, host ints ``nt``, ``nquads``, ``ne`` (M) and the junction statistics
        ``junction3``, ``junction4``, ``junction5``, ``open3``, ``k4``.
    """
    dev = owner.device
    n_edges = ne if isinstance(ne, wp.array) else wp.full(1, int(ne), dtype=wp.int32, device=dev)
    stats = wp.zeros(STAT_SLOTS, dtype=wp.int32, device=dev)
    n = max(nq, 1)
    tri_counts = wp.zeros(n, dtype=wp.int32, device=dev)
    quad_counts = wp.zeros(n, dtype=wp.int32, device=dev)
    tri_offsets = wp.empty(n, dtype=wp.int32, device=dev)
    quad_offsets = wp.empty(n, dtype=wp.int32, device=dev)
    if nq:
        launch(faces_candidate_count_kernel, nq, [row, col, owner, edge_keys, n_edges, tri_counts, quad_counts,
                                                  stats], device=dev)
    # both totals, the junction statistics (final after the count kernel) and the edge count in one read
    (ntc, nqc), st = exclusive_totals((tri_counts, tri_offsets, nq), (quad_counts, quad_offsets, nq),
                                      extra=[(stats, 0, STAT_SLOTS), (n_edges, 0, 1)])
    tri_keys = wp.empty(max(2 * ntc, 1), dtype=wp.int64, device=dev)
    tri_votes = wp.empty(max(ntc, 1), dtype=wp.int32, device=dev)
    quad_hi = wp.empty(max(2 * nqc, 1), dtype=wp.int64, device=dev)
    quad_lo = wp.empty(max(2 * nqc, 1), dtype=wp.int64, device=dev)
    quad_cycle = wp.empty(max(nqc, 1), dtype=wp.vec4i, device=dev)
    quad_votes = wp.empty(max(nqc, 1), dtype=wp.int32, device=dev)
    if ntc or nqc:
        launch(faces_candidate_write_kernel, nq,
               [row, col, owner, edge_keys, n_edges, normal, sign, pos, tri_counts, tri_offsets, quad_counts,
                quad_offsets, tri_keys, tri_votes, quad_hi, quad_lo, quad_cycle, quad_votes], device=dev)
    # triangles: dedup by key, orientation by vote sum
    perm, unique, run_start, nt = _unique(tri_keys, ntc)
    tris = wp.empty((max(nt, 1), 3), dtype=wp.int32, device=dev)
    support = wp.empty(max(nt, 1), dtype=wp.int32, device=dev)
    if nt:
        launch(faces_tri_emit_kernel, nt, [tri_keys, perm, run_start, tri_votes, tris, support], device=dev)
    # quads: lexicographic (hi, lo) by two stable passes, low key first
    nquads = 0
    quads = wp.empty((1, 4), dtype=wp.int32, device=dev)
    if nqc:
        lo_orig = wp.clone(quad_lo)          # the first pass sorts quad_lo in place
        perm = wp.empty(2 * nqc, dtype=wp.int32, device=dev)
        launch(faces_iota_kernel, nqc, [perm], device=dev)
        sort_pairs(quad_lo, perm, nqc, key_bits=63)
        hi_sorted = wp.empty(2 * nqc, dtype=wp.int64, device=dev)
        launch(faces_gather_i64_kernel, nqc, [quad_hi, perm, hi_sorted], device=dev)
        sort_pairs(hi_sorted, perm, nqc, key_bits=63)
        lo_sorted = wp.empty(nqc, dtype=wp.int64, device=dev)
        launch(faces_gather_i64_kernel, nqc, [lo_orig, perm, lo_sorted], device=dev)
        flags = wp.empty(nqc, dtype=wp.int32, device=dev)
        offs = wp.empty(nqc, dtype=wp.int32, device=dev)
        launch(faces_pair_run_kernel, nqc, [hi_sorted, lo_sorted, flags], device=dev)
        nquads = exclusive_total(flags, offs, nqc)
        rs = wp.full(nquads + 1, nqc, dtype=wp.int32, device=dev)
        launch(faces_pair_compact_kernel, nqc, [flags, offs, rs], device=dev)
        quads = wp.empty((nquads, 4), dtype=wp.int32, device=dev)
        launch(faces_quad_emit_kernel, nquads, [perm, rs, quad_cycle, quad_votes, quads], device=dev)
    return dict(tris=tris, support=support, nt=nt, quads=quads, nquads=nquads, ne=int(st[STAT_SLOTS]),
                junction3=int(st[STAT_JUNCTION3]), junction4=int(st[STAT_JUNCTION4]),
                junction5=int(st[STAT_JUNCTION5]), open3=int(st[STAT_OPEN3]), k4=int(st[STAT_K4]))


def face_edge_stats(tris, nt: int, quads, nquads: int, nv: int, vertex_sample=None, samples: int = 1,
                    use_graph: bool = True) -> dict:
    """Boundary (1 face) and non-manifold (> 2 faces) edge counts of the output faces, and holes:
    the connected components of the boundary edges (boundary loops; nv = vertex count).

    With ``vertex_sample`` ((nv,) int32 wp.array, each vertex's sample of a batched decode, whose
    samples share no vertex) the three counts are lists of ``samples`` ints, one a sample, each
    what this function gives for that sample's faces alone. An edge's sample is its first vertex's.
    Host reads: the edge counts, then (only with boundary edges) the loop count; the labelling
    rounds run as a device loop (``device_loop.run_while``)."""
    dev = tris.device
    per = 0 if vertex_sample is None else 1
    B = samples if per else 1
    m = 3 * nt + 4 * nquads
    stats = wp.zeros(2 * B, dtype=wp.int32, device=dev)
    vs = vertex_sample if per else stats        # not read for a single mesh

    def result(st, holes):
        if per:
            return dict(boundary_edges=[int(x) for x in st[0::2]], nonmanifold_edges=[int(x) for x in st[1::2]],
                        holes=[int(x) for x in holes])
        return dict(boundary_edges=int(st[0]), nonmanifold_edges=int(st[1]), holes=int(holes[0]))

    if m == 0:
        return result([0] * (2 * B), [0] * B)
    keys = wp.empty(2 * m, dtype=wp.int64, device=dev)
    vals = wp.empty(2 * m, dtype=wp.int32, device=dev)
    launch(faces_face_edges_kernel, nt + nquads, [tris, nt, quads, keys, vals], device=dev)
    sort_pairs(keys, vals, m, key_bits=63)
    # runs measured on the sorted keys themselves: no unique count to read first
    flags = wp.empty(m, dtype=wp.int32, device=dev)
    launch(faces_edge_use_stats_kernel, m, [keys, m, vs, per, stats, flags], device=dev)
    st = stats.numpy()
    nb = int(st[0::2].sum())
    holes = [0] * B
    if nb:
        offs = wp.empty(m, dtype=wp.int32, device=dev)
        wp.utils.array_scan(flags, offs, inclusive=False)
        ea = wp.empty(nb, dtype=wp.int32, device=dev)
        eb = wp.empty(nb, dtype=wp.int32, device=dev)
        label = wp.empty(nv, dtype=wp.int32, device=dev)

        def start():
            label.fill_(-1)
            launch(faces_boundary_write_kernel, m, [keys, flags, offs, ea, eb, label], device=dev)

        start()
        changed = wp.zeros(1, dtype=wp.int32, device=dev)
        rounds = wp.zeros(1, dtype=wp.int32, device=dev)
        cond = wp.ones(1, dtype=wp.int32, device=dev)
        max_rounds = 4 * nb + 4     # hooking + jumping converges in O(log) rounds in practice

        def hook_round():
            launch(faces_loop_hook_kernel, nb, [ea, eb, label, changed], device=dev)
            for _ in range(2):
                launch(faces_loop_jump_kernel, nv, [label], device=dev)
            launch(loop_round_kernel, 1, [changed, rounds, max_rounds, cond], device=dev)

        def reset():
            start()
            changed.zero_()
            rounds.zero_()
            cond.fill_(1)

        run_while(cond, hook_round, dev, [sys.modules[__name__]], "boundary loops", use_graph, reset)
        count = wp.zeros(B, dtype=wp.int32, device=dev)
        launch(faces_loop_count_kernel, nv, [label, vs, per, count], device=dev)
        holes = count.numpy()
    return result(st, holes)


@wp.func
def faces_run_length(keys: wp.array(dtype=wp.int64), m: int, i: int) -> int:
    """Length of the run of equal sorted keys[0:m] that starts at i; 0 when none starts there."""
    k = keys[i]
    if i > 0:
        if keys[i - 1] == k:
            return 0
    j = i + 1
    while j < m:
        if keys[j] != k:
            break
        j += 1
    return j - i


@wp.kernel
def faces_boundary_write_kernel(keys: wp.array(dtype=wp.int64), boundary: wp.array(dtype=wp.int32),
                                offsets: wp.array(dtype=wp.int32), a: wp.array(dtype=wp.int32),
                                b: wp.array(dtype=wp.int32), label: wp.array(dtype=wp.int32)):
    """Endpoints of the boundary edges (sorted key i with boundary[i] = 1, at offsets[i], its
    exclusive scan); their vertices get own labels."""
    i = wp.tid()
    if boundary[i] == 0:
        return
    k = keys[i]
    o = offsets[i]
    u = int(k >> wp.int64(32))
    v = int(k & LOW32)
    a[o] = u
    b[o] = v
    label[u] = u
    label[v] = v


@wp.kernel
def faces_loop_hook_kernel(a: wp.array(dtype=wp.int32), b: wp.array(dtype=wp.int32), label: wp.array(dtype=wp.int32),
                           changed: wp.array(dtype=wp.int32)):
    """Min-label hooking across a boundary edge (connected components of the boundary)."""
    e = wp.tid()
    la = label[a[e]]
    lb = label[b[e]]
    if la < lb:
        if wp.atomic_min(label, lb, la) > la:
            changed[0] = 1
    elif lb < la:
        if wp.atomic_min(label, la, lb) > lb:
            changed[0] = 1


@wp.kernel
def faces_loop_jump_kernel(label: wp.array(dtype=wp.int32)):
    """Pointer jumping on component labels (labels always point to smaller-or-equal ids)."""
    v = wp.tid()
    l = label[v]
    if l >= 0:
        label[v] = label[l]


@wp.kernel
def faces_loop_count_kernel(label: wp.array(dtype=wp.int32), vertex_sample: wp.array(dtype=wp.int32), per_sample: int,
                            count: wp.array(dtype=wp.int32)):
    """count[s] += 1 per component root, s its sample (0 without ``per_sample``)."""
    v = wp.tid()
    if label[v] == v:
        s = 0
        if per_sample != 0:
            s = vertex_sample[v]
        wp.atomic_add(count, s, 1)


@wp.func
def faces_vertex(tris: wp.array2d(dtype=wp.int32), nt: int, quads: wp.array2d(dtype=wp.int32), face: int,
                 i: int) -> int:
    """Vertex i of output face ``face`` (triangles first, then quads)."""
    if face < nt:
        return tris[face, i]
    return quads[face - nt, i]


@wp.func
def faces_traverses(tris: wp.array2d(dtype=wp.int32), nt: int, quads: wp.array2d(dtype=wp.int32), face: int,
                    a: int, b: int) -> int:
    """1 when face ``face`` walks its edge a -> b, 0 when b -> a."""
    n = 3
    if face >= nt:
        n = 4
    for i in range(n):
        if faces_vertex(tris, nt, quads, face, i) == a and faces_vertex(tris, nt, quads, face, (i + 1) % n) == b:
            return 1
    return 0


@wp.kernel
def faces_edge_runs_kernel(keys: wp.array(dtype=wp.int64), m: int, starts: wp.array(dtype=wp.int32),
                           boundary: wp.array(dtype=wp.int32)):
    """Over the m sorted edge keys: starts[i] = 1 where a run of equal keys (an edge) starts,
    boundary[i] = 1 where that run is one face's alone."""
    i = wp.tid()
    n = faces_run_length(keys, m, i)
    starts[i] = wp.where(n > 0, 1, 0)
    boundary[i] = wp.where(n == 1, 1, 0)


@wp.kernel
def faces_boundary_compact_kernel(keys: wp.array(dtype=wp.int64), vals: wp.array(dtype=wp.int32),
                                  starts: wp.array(dtype=wp.int32), soffs: wp.array(dtype=wp.int32),
                                  boundary: wp.array(dtype=wp.int32), offsets: wp.array(dtype=wp.int32),
                                  edges: wp.array(dtype=wp.int64), bkeys: wp.array(dtype=wp.int64),
                                  bface: wp.array(dtype=wp.int32), vkeys: wp.array(dtype=wp.int64),
                                  vvals: wp.array(dtype=wp.int32)):
    """Over the m sorted edge keys: the unique keys (``starts`` and its scan ``soffs``), and the
    boundary edges (one face) in key order, their face, and (vertex << 32 | edge) keys of both
    endpoints for a CSR of boundary edges by vertex."""
    i = wp.tid()
    k = keys[i]
    if starts[i] == 1:
        edges[soffs[i]] = k
    if boundary[i] == 0:
        return
    o = offsets[i]
    bkeys[o] = k
    bface[o] = vals[i]
    u = k >> wp.int64(32)
    v = k & LOW32
    vkeys[2 * o] = (u << wp.int64(32)) | wp.int64(o)
    vkeys[2 * o + 1] = (v << wp.int64(32)) | wp.int64(o)
    vvals[2 * o] = o
    vvals[2 * o + 1] = o


@wp.kernel
def faces_compact_rows_kernel(src: wp.array2d(dtype=wp.int32), keep: wp.array(dtype=wp.int32),
                              offsets: wp.array(dtype=wp.int32), base: int, dst_base: int,
                              dst: wp.array2d(dtype=wp.int32)):
    """Kept rows of ``src`` in order: dst[dst_base + offsets[base + i] - offsets[base]] = src[i]
    (keep/offsets: flags and their exclusive scan, indexed from ``base``)."""
    i = wp.tid()
    if keep[base + i] == 1:
        for c in range(src.shape[1]):
            dst[dst_base + offsets[base + i] - offsets[base], c] = src[i, c]


@wp.kernel
def faces_copy_tris_kernel(src: wp.array2d(dtype=wp.int32), dst: wp.array2d(dtype=wp.int32)):
    """dst[t] = src[t]."""
    t = wp.tid()
    for c in range(3):
        dst[t, c] = src[t, c]


def _boundary(tris, nt: int, quads, nquads: int, nv: int):
    """The boundary edges (used by exactly one face) of the output faces, with a CSR by vertex.

    Returns None when there are fewer than 3, else a dict: ``bkeys`` (B,) int64 sorted edge keys,
    ``bface`` (B,) int32 their face (triangles first, then quads), ``nb`` = B, ``vrow`` (V+1,) /
    ``vcol`` (2B,) int32 the boundary edges at each vertex, ``edges`` / ``ne`` the unique keys of
    all face edges (for ``faces_has_edge``).
    """
    dev = tris.device
    m = 3 * nt + 4 * nquads
    if m == 0:
        return None
    keys = wp.empty(2 * m, dtype=wp.int64, device=dev)
    vals = wp.empty(2 * m, dtype=wp.int32, device=dev)
    launch(faces_face_edges_kernel, nt + nquads, [tris, nt, quads, keys, vals], device=dev)
    sort_pairs(keys, vals, m, key_bits=63)
    # the edge and boundary edge counts in one read, from flags on the sorted keys
    starts = wp.empty(m, dtype=wp.int32, device=dev)
    soffs = wp.empty(m, dtype=wp.int32, device=dev)
    flags = wp.empty(m, dtype=wp.int32, device=dev)
    offs = wp.empty(m, dtype=wp.int32, device=dev)
    launch(faces_edge_runs_kernel, m, [keys, m, starts, flags], device=dev)
    (nu, nb), _ = exclusive_totals((starts, soffs, m), (flags, offs, m))
    if nb < 3:
        return None
    edges = wp.empty(nu, dtype=wp.int64, device=dev)
    bkeys = wp.empty(nb, dtype=wp.int64, device=dev)
    bface = wp.empty(nb, dtype=wp.int32, device=dev)
    vkeys = wp.empty(4 * nb, dtype=wp.int64, device=dev)
    vvals = wp.empty(4 * nb, dtype=wp.int32, device=dev)
    launch(faces_boundary_compact_kernel, m, [keys, vals, starts, soffs, flags, offs, edges, bkeys, bface, vkeys,
                                              vvals], device=dev)
    sort_pairs(vkeys, vvals, 2 * nb, key_bits=63)
    vrow = wp.empty(nv + 1, dtype=wp.int32, device=dev)
    vcol = wp.empty(2 * nb, dtype=wp.int32, device=dev)
    launch(csr_row_kernel, nv + 1, [vkeys, 2 * nb, vrow], device=dev)
    launch(faces_csr_col_kernel, 2 * nb, [vkeys, vcol], device=dev)
    return dict(bkeys=bkeys, bface=bface, nb=nb, vrow=vrow, vcol=vcol, edges=edges, ne=nu)


@wp.kernel
def faces_csr_col_kernel(keys: wp.array(dtype=wp.int64), col: wp.array(dtype=wp.int32)):
    """col[e] = low 32 bits of sorted key e."""
    e = wp.tid()
    col[e] = wp.int32(keys[e] & LOW32)
