"""Decoder stage 2: the dual graph of the DC quads (node = quad, edge = shared quad side).

A quad side is a pair of face-adjacent voxels (p, p + e_d). The quads that contain that pair as
adjacent corners are exactly the intersected edges of the square face between the two voxels:
with b = d+1, c = d+2 (mod 3) those are the b-edges of p and p - e_c and the c-edges of p and
p - e_b. A manifold surface crosses a square face 0 or 2 times, so a side is shared by 0 or 2
quads; 1 means an open boundary and 3-4 a non-manifold side (surfaces touching or crossing,
thin parts), which is counted and either fully connected or resolved by sheet continuity:
along one sheet the BDF is continuous and the quads' planes turn slowly, so the matching
prefers pairs with a small BDF jump plus a weighted bend (``dual_pair_cost``). Two distinct quads
share at most one side, so no edge repeats.
The matching can leave a quad with no edge at all; with ``rescue`` such a quad joins its
cheapest partner at each of its non-manifold sides. Each side's pairs are chosen once
(``dual_graph_pairs_kernel``, which also counts degrees), patched by the rescue, then written.

The graph is stored in CSR form, rows sorted by (node, neighbour), the layout deterministic on
every device: the edges are counted per node, scattered into their rows and each row sorted
(``primitives.csr_from_degrees``; a radix sort of the 64-bit (u << 32 | v) keys gave the same
layout in 8 passes over all the edges).
"""
import warp as wp

from .launch import launch
from .primitives import csr_from_degrees, read_slices
from .sparse_hash import KeyTable, key_table, table_find_voxel

# no FMA contraction, so CUDA rounds as the CPU backend does (the same mesh on both), and no
# adjoints (forward-only kernels), which halves compile time
wp.set_module_options({"fuse_fp": False, "enable_backward": False})

# stats slots
STAT_BOUNDARY = 0       # sides used by exactly one quad
STAT_NONMANIFOLD = 1    # sides used by 3 or 4 quads
STAT_SLOTS = 2

# pairs[side] holds the connected slot pairs in bits 0-5 and the side's quad count above
PAIR_BITS = wp.constant(63)
SIDE_COUNT_SHIFT = wp.constant(8)


@wp.func
def dual_side_quads(coords: wp.array2d(dtype=wp.int32), keys: wp.array(dtype=wp.int64), table: KeyTable,
                    resolution: wp.int32, quad_of_edge: wp.array(dtype=wp.int32), p: int, d: int) -> wp.vec4i:
    """Quads (or -1) on the 4 edges of the square face between voxel p and p + e_d."""
    b = (d + 1) % 3
    c = (d + 2) % 3
    out = wp.vec4i(-1, -1, -1, -1)
    i = coords[p, 0]
    j = coords[p, 1]
    k = coords[p, 2]
    out[0] = quad_of_edge[3 * p + b]
    out[1] = quad_of_edge[3 * p + c]
    ob = wp.vec3i(0, 0, 0)
    ob[b] = 1
    oc = wp.vec3i(0, 0, 0)
    oc[c] = 1
    pc = table_find_voxel(keys, table, i - oc[0], j - oc[1], k - oc[2], resolution)
    if pc >= 0:
        out[2] = quad_of_edge[3 * pc + b]
    pb = table_find_voxel(keys, table, i - ob[0], j - ob[1], k - ob[2], resolution)
    if pb >= 0:
        out[3] = quad_of_edge[3 * pb + c]
    return out


@wp.func
def dual_side_at(coords: wp.array2d(dtype=wp.int32), keys: wp.array(dtype=wp.int64), table: KeyTable,
                 resolution: wp.int32, quad_of_edge: wp.array(dtype=wp.int32), t: int) -> wp.vec4i:
    """Quads on side t = 3p + d (voxel p and p + e_d); all -1 when p + e_d is not a voxel."""
    p = t // 3
    d = t - 3 * p
    o = wp.vec3i(0, 0, 0)
    o[d] = 1
    if table_find_voxel(keys, table, coords[p, 0] + o[0], coords[p, 1] + o[1], coords[p, 2] + o[2], resolution) < 0:
        return wp.vec4i(-1, -1, -1, -1)
    return dual_side_quads(coords, keys, table, resolution, quad_of_edge, p, d)


@wp.func
def dual_side_count(s: wp.vec4i) -> int:
    """Number of quads on a side."""
    m = int(0)
    for t in range(4):
        if s[t] >= 0:
            m += 1
    return m


@wp.func
def dual_pair_cost(f: wp.array(dtype=wp.float32), nrm: wp.array(dtype=wp.vec3), u: int, v: int,
                   bend: float) -> float:
    """How unlikely quads u and v are to lie on one sheet: the BDF jump plus ``bend`` times the
    bend between their planes (1 - |cos|: corner order does not fix a normal's sign)."""
    c = wp.abs(f[u] - f[v])
    if bend > 0.0:
        a = nrm[u]
        b = nrm[v]
        den = wp.sqrt(wp.dot(a, a) * wp.dot(b, b))
        if den > 1.0e-30:
            c += bend * (1.0 - wp.abs(wp.dot(a, b)) / den)
    return c


@wp.func
def dual_side_pairs(s: wp.vec4i, f: wp.array(dtype=wp.float32), nrm: wp.array(dtype=wp.vec3), match: int,
                    bend3: float, bend4: float) -> int:
    """Bit mask over the 6 slot pairs (0,1),(0,2),(0,3),(1,2),(1,3),(2,3) of a side to connect.

    match == 0 connects every pair. match == 1 resolves non-manifold sides by sheet continuity
    (``dual_pair_cost`` with weight bend3 / bend4): 4 quads -> the perfect matching with the
    smallest summed cost, 3 quads -> the cheapest pair only. Ties: first in slot order.
    """
    m = dual_side_count(s)
    mask = int(0)
    bit = int(0)
    for x in range(4):
        for y in range(x + 1, 4):
            if s[x] >= 0 and s[y] >= 0:
                mask = mask | (1 << bit)
            bit += 1
    if match == 0 or m <= 2:
        return mask
    if m == 4:
        c0 = dual_pair_cost(f, nrm, s[0], s[1], bend4) + dual_pair_cost(f, nrm, s[2], s[3], bend4)
        c1 = dual_pair_cost(f, nrm, s[0], s[2], bend4) + dual_pair_cost(f, nrm, s[1], s[3], bend4)
        c2 = dual_pair_cost(f, nrm, s[0], s[3], bend4) + dual_pair_cost(f, nrm, s[1], s[2], bend4)
        if c0 <= c1 and c0 <= c2:
            return (1 << 0) | (1 << 5)
        if c1 <= c2:
            return (1 << 1) | (1 << 4)
        return (1 << 2) | (1 << 3)
    # m == 3: the closest present pair (ties: first in slot order)
    best = int(-1)
    best_d = float(1.0e30)
    bit = int(0)
    for x in range(4):
        for y in range(x + 1, 4):
            if s[x] >= 0 and s[y] >= 0:
                d = dual_pair_cost(f, nrm, s[x], s[y], bend3)
                if d < best_d:
                    best_d = d
                    best = bit
            bit += 1
    return 1 << best


@wp.func
def dual_popcount6(mask: int) -> int:
    """Set bits among the low 6."""
    c = int(0)
    for i in range(6):
        if (mask >> i) & 1 == 1:
            c += 1
    return c


@wp.kernel
def dual_graph_pairs_kernel(coords: wp.array2d(dtype=wp.int32), keys: wp.array(dtype=wp.int64), table: KeyTable,
                            resolution: wp.int32, quad_of_edge: wp.array(dtype=wp.int32),
                            f: wp.array(dtype=wp.float32), nrm: wp.array(dtype=wp.vec3), match: int,
                            bend3: float, bend4: float, count_degree: int,
                            pairs: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32),
                            stats: wp.array(dtype=wp.int32), degree: wp.array(dtype=wp.int32)):
    """Side t = 3p + d (voxel p and p + e_d): pairs[t] = its connected slot pairs (``dual_side_pairs``,
    bits 0-5) | its number of quads << SIDE_COUNT_SHIFT, counts[t] = directed graph edges (2 per
    pair); with count_degree, degree[q] += 1 per pair of q."""
    t = wp.tid()
    sq = dual_side_at(coords, keys, table, resolution, quad_of_edge, t)
    m = dual_side_count(sq)
    mask = dual_side_pairs(sq, f, nrm, match, bend3, bend4)
    pairs[t] = mask | (m << SIDE_COUNT_SHIFT)
    counts[t] = 2 * dual_popcount6(mask)
    if m == 1:
        wp.atomic_add(stats, STAT_BOUNDARY, 1)
    elif m > 2:
        wp.atomic_add(stats, STAT_NONMANIFOLD, 1)
    if count_degree == 1:
        bit = int(0)
        for x in range(4):
            for y in range(x + 1, 4):
                if (mask >> bit) & 1 == 1:
                    wp.atomic_add(degree, sq[x], 1)
                    wp.atomic_add(degree, sq[y], 1)
                bit += 1


@wp.kernel
def dual_graph_rescue_kernel(coords: wp.array2d(dtype=wp.int32), keys: wp.array(dtype=wp.int64), table: KeyTable,
                             resolution: wp.int32, quad_of_edge: wp.array(dtype=wp.int32),
                             f: wp.array(dtype=wp.float32), nrm: wp.array(dtype=wp.vec3), bend: float,
                             degree: wp.array(dtype=wp.int32),
                             pairs: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32)):
    """At a non-manifold side, a quad the matching left with no edge anywhere joins its cheapest
    partner (``dual_pair_cost`` with the 3-quad weight)."""
    t = wp.tid()
    if pairs[t] >> SIDE_COUNT_SHIFT <= 2:     # the side's quad count, from the pairs kernel
        return
    sq = dual_side_at(coords, keys, table, resolution, quad_of_edge, t)
    e = int(0)
    for x in range(4):
        if sq[x] >= 0 and degree[sq[x]] == 0:
            best = int(-1)
            best_d = float(1.0e30)
            for y in range(4):
                if y != x and sq[y] >= 0:
                    dd = dual_pair_cost(f, nrm, sq[x], sq[y], bend)
                    if dd < best_d:
                        best_d = dd
                        best = y
            a = wp.min(x, best)
            b = wp.max(x, best)
            # bit of slot pair (a, b) in the order (0,1),(0,2),(0,3),(1,2),(1,3),(2,3)
            e = e | (1 << (a * (7 - a) // 2 + b - a - 1))
    if e != 0:
        pairs[t] = pairs[t] | e
        counts[t] = 2 * dual_popcount6(pairs[t] & PAIR_BITS)


@wp.kernel
def dual_graph_write_kernel(coords: wp.array2d(dtype=wp.int32), keys: wp.array(dtype=wp.int64), table: KeyTable,
                            resolution: wp.int32, quad_of_edge: wp.array(dtype=wp.int32),
                            pairs: wp.array(dtype=wp.int32), offsets: wp.array(dtype=wp.int32),
                            edge_keys: wp.array(dtype=wp.int64), degree: wp.array(dtype=wp.int32)):
    """Write both directions of every connected quad pair on a side as (u << 32 | v) keys, and
    count each quad's edges."""
    t = wp.tid()
    mask = pairs[t] & PAIR_BITS
    if mask == 0:
        return
    p = t // 3
    d = t - 3 * p
    s = dual_side_quads(coords, keys, table, resolution, quad_of_edge, p, d)
    o = offsets[t]
    bit = int(0)
    for x in range(4):
        for y in range(x + 1, 4):
            if (mask >> bit) & 1 == 1:
                edge_keys[o] = (wp.int64(s[x]) << wp.int64(32)) | wp.int64(s[y])
                edge_keys[o + 1] = (wp.int64(s[y]) << wp.int64(32)) | wp.int64(s[x])
                wp.atomic_add(degree, s[x], 1)
                wp.atomic_add(degree, s[y], 1)
                o += 2
            bit += 1


def build_dual_graph(coords, keys, quad_of_edge, resolution: int, nq: int, f=None, match: bool = False,
                     rescue: bool = True, normal=None, bend=(0.0, 0.0), table=None) -> dict:
    """Dual graph of the quads in CSR form.

    Args:
        coords: wp.array2d (N, 3) int32, sorted voxel coords.
        keys: wp.array (N,) int64 sorted voxel keys.
        quad_of_edge: wp.array (3N,) int32 quad id per (voxel, axis) or -1.
        resolution: R.
        nq: number of quads (nodes).
        f: (nq,) float32 node BDF, needed when ``match`` is set.
        match: resolve non-manifold sides by sheet continuity (see ``dual_side_pairs``) instead of
            connecting every pair.
        normal: (nq,) vec3 quad area normals (``build_quads``); None ignores ``bend``.
        bend: (w3, w4) weights of the bend term at sides of 3 and 4 quads (0, 0: BDF alone).
        rescue: with ``match``, reconnect the quads the matching left with no edge
            (``dual_graph_rescue_kernel``).
        table: the keys' ``sparse_hash.key_table`` when the caller has it (else built here).

    Returns:
        dict with ``row`` (nq+1,) int32, ``col`` (E,) int32 (both directions of every edge,
        sorted by (row, col)), ``ne`` (host int, directed edges), ``boundary_sides`` and
        ``nonmanifold_sides`` (host ints).
    """
    n = coords.shape[0]
    dev = coords.device
    m = 3 * n
    stats = wp.zeros(STAT_SLOTS, dtype=wp.int32, device=dev)
    ne = 0
    mode = 1 if match else 0
    if f is None:
        if match:
            raise ValueError("match=True needs the node BDF values f")
        f = wp.zeros(1, dtype=wp.float32, device=dev)
    w3, w4 = (float(x) for x in bend) if normal is not None else (0.0, 0.0)
    if normal is None:
        normal = wp.zeros(1, dtype=wp.vec3, device=dev)
    pairs = wp.zeros(max(m, 1), dtype=wp.int32, device=dev)
    if m and nq:
        if table is None:
            table = key_table(keys, n)
        rescue = bool(rescue and mode == 1)
        degree = wp.zeros(nq if rescue else 1, dtype=wp.int32, device=dev)
        counts = wp.empty(m, dtype=wp.int32, device=dev)
        offsets = wp.empty(m, dtype=wp.int32, device=dev)
        launch(dual_graph_pairs_kernel, m, [coords, keys, table, resolution, quad_of_edge, f, normal, mode, w3, w4,
                                            int(rescue), pairs, counts, stats, degree], device=dev)
        if rescue:
            launch(dual_graph_rescue_kernel, m, [coords, keys, table, resolution, quad_of_edge, f, normal, w3, degree,
                                                 pairs, counts], device=dev)
        wp.utils.array_scan(counts, offsets, inclusive=False)
        # the edge total and the side statistics in one host read
        host = read_slices((offsets, m - 1, 1), (counts, m - 1, 1), (stats, 0, STAT_SLOTS))
        ne, st = int(host[0]) + int(host[1]), host[2:]
    else:
        st = stats.numpy()
    edge_keys = wp.empty(max(ne, 1), dtype=wp.int64, device=dev)
    degree = wp.zeros(nq + 1, dtype=wp.int32, device=dev)
    if ne:
        launch(dual_graph_write_kernel, m, [coords, keys, table, resolution, quad_of_edge, pairs, offsets, edge_keys,
                                            degree], device=dev)
    row, col = csr_from_degrees(edge_keys, ne, degree)
    return dict(row=row, col=col, ne=ne, boundary_sides=int(st[STAT_BOUNDARY]),
                nonmanifold_sides=int(st[STAT_NONMANIFOLD]))
