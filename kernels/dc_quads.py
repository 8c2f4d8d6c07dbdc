"""Decoder stage 1: Dual Contouring quads (one per intersected edge) from the sparse grid.

A quad exists for every intersected edge whose four surrounding voxels are in the grid. Its
corners follow TRELLIS.2's order (docs/encoding.md section 6), so ``split`` picks diagonal 0-2
when ``w0*w2 > w1*w3``:

* x-edge of voxel v: v, v+(0,0,1), v+(0,1,1), v+(0,1,0)
* y-edge:            v, v+(1,0,0), v+(1,0,1), v+(0,0,1)
* z-edge:            v, v+(0,1,0), v+(1,1,0), v+(1,0,0)

Orientation. The grid stores no inside/outside signs, so each quad's side is recovered from
ray parity: along one lattice line the crossings alternate entering/leaving the solid, so the
rank of a crossing among the crossings of its line (counted from the low end, where the line
starts outside) says which way the surface faces there. This is exact on watertight meshes and
a heuristic elsewhere (open or self-intersecting surfaces, edges crossed twice).
"""
import warp as wp

from .launch import launch
from .primitives import exclusive_totals, frame_arrays, frame_of_index
from .sparse_hash import KeyTable, key_table, sort_pairs, table_find_voxel

# no FMA contraction, so CUDA rounds as the CPU backend does (the same mesh on both), and no
# adjoints (forward-only kernels), which halves compile time
wp.set_module_options({"fuse_fp": False, "enable_backward": False})

# Line keys for parity: axis (2 bits) | the two other coords | position, each coordinate in the
# bits a coordinate of the lattice needs (line_key_bits), at most 20.
LINE_BITS = 20
MAX_LINE_RES = 1 << LINE_BITS


def line_key_bits(resolution: int) -> int:
    """Bits a line key gives a coordinate of a lattice of ``resolution`` (a batch: one grid's
    lattice, its stride). The radix sort of the keys then sorts ``3 * bits + 2`` bits for one grid
    (29 at 512^3: 4 radix passes instead of 8), plus the sample count's in a batch, and orders them
    as 20-bit fields would, since every coordinate fits."""
    return max(1, int(resolution - 1).bit_length())


@wp.func
def dc_corner_offset(axis: int, corner: int) -> wp.vec3i:
    """Offset of quad corner ``corner`` (0..3) around the ``axis`` edge, in TRELLIS.2's order."""
    o = wp.vec3i(0, 0, 0)
    # spelled out per axis to stay literal to the contract (docs/encoding.md section 6)
    if axis == 0:
        if corner == 1:
            o = wp.vec3i(0, 0, 1)
        elif corner == 2:
            o = wp.vec3i(0, 1, 1)
        elif corner == 3:
            o = wp.vec3i(0, 1, 0)
    elif axis == 1:
        if corner == 1:
            o = wp.vec3i(1, 0, 0)
        elif corner == 2:
            o = wp.vec3i(1, 0, 1)
        elif corner == 3:
            o = wp.vec3i(0, 0, 1)
    else:
        if corner == 1:
            o = wp.vec3i(0, 1, 0)
        elif corner == 2:
            o = wp.vec3i(1, 1, 0)
        elif corner == 3:
            o = wp.vec3i(1, 0, 0)
    return o


@wp.kernel
def dc_quads_count_kernel(coords: wp.array2d(dtype=wp.int32), keys: wp.array(dtype=wp.int64), table: KeyTable,
                          resolution: wp.int32, intersected: wp.array2d(dtype=wp.bool),
                          flags: wp.array(dtype=wp.int32), missing: wp.array(dtype=wp.int32)):
    """flags[3v+a] = 1 where edge (v, a) is intersected and its four voxels exist."""
    t = wp.tid()
    v = t // 3
    a = t - 3 * v
    flags[t] = 0
    if not intersected[v, a]:
        return
    ok = int(1)
    for corner in range(1, 4):
        o = dc_corner_offset(a, corner)
        if table_find_voxel(keys, table, coords[v, 0] + o[0], coords[v, 1] + o[1], coords[v, 2] + o[2],
                            resolution) < 0:
            ok = 0
    if ok == 1:
        flags[t] = 1
    else:
        wp.atomic_add(missing, 0, 1)


@wp.kernel
def dc_quads_write_kernel(coords: wp.array2d(dtype=wp.int32), keys: wp.array(dtype=wp.int64), table: KeyTable,
                          resolution: wp.int32, flags: wp.array(dtype=wp.int32),
                          offsets: wp.array(dtype=wp.int32), bdf: wp.array2d(dtype=wp.float32),
                          quad_vox: wp.array2d(dtype=wp.int32), quad_edge: wp.array(dtype=wp.int32),
                          quad_bdf: wp.array(dtype=wp.float32), quad_of_edge: wp.array(dtype=wp.int32)):
    """Write quad q's 4 voxel indices, its edge id 3v+a, its BDF, and the edge -> quad map."""
    t = wp.tid()
    if flags[t] == 0:
        quad_of_edge[t] = -1
        return
    q = offsets[t]
    v = t // 3
    a = t - 3 * v
    quad_of_edge[t] = q
    quad_edge[q] = t
    quad_bdf[q] = bdf[v, a]
    quad_vox[q, 0] = v
    for corner in range(1, 4):
        o = dc_corner_offset(a, corner)
        quad_vox[q, corner] = wp.int32(table_find_voxel(keys, table, coords[v, 0] + o[0], coords[v, 1] + o[1],
                                                        coords[v, 2] + o[2], resolution))


@wp.func
def dc_dual_world(coords: wp.array2d(dtype=wp.int32), dual: wp.array2d(dtype=wp.float32), v: int,
                  lo: wp.vec3, h: wp.vec3, off: wp.int32) -> wp.vec3:
    """Dual vertex of voxel ``v`` in world coordinates (``off``: its sample's lattice offset)."""
    return wp.vec3(lo[0] + (wp.float32(coords[v, 0] - off) + dual[v, 0]) * h[0],
                   lo[1] + (wp.float32(coords[v, 1] - off) + dual[v, 1]) * h[1],
                   lo[2] + (wp.float32(coords[v, 2] - off) + dual[v, 2]) * h[2])


@wp.kernel
def dc_quads_geometry_kernel(coords: wp.array2d(dtype=wp.int32), dual: wp.array2d(dtype=wp.float32),
                             quad_vox: wp.array2d(dtype=wp.int32), quad_edge: wp.array(dtype=wp.int32),
                             lo_of: wp.array(dtype=wp.vec3), h_of: wp.array(dtype=wp.vec3), stride: int,
                             center: wp.array(dtype=wp.vec3), normal: wp.array(dtype=wp.vec3),
                             crossing: wp.array(dtype=wp.vec3)):
    """Quad centre (mean of its 4 dual vertices), area normal (corner order) and crossing estimate,
    in the frame of the quad's sample (primitives.frame_of_index)."""
    q = wp.tid()
    b = frame_of_index(coords[quad_vox[q, 0], 0], stride)
    off = wp.int32(b * stride)
    lo = lo_of[b]
    h = h_of[b]
    p0 = dc_dual_world(coords, dual, quad_vox[q, 0], lo, h, off)
    p1 = dc_dual_world(coords, dual, quad_vox[q, 1], lo, h, off)
    p2 = dc_dual_world(coords, dual, quad_vox[q, 2], lo, h, off)
    p3 = dc_dual_world(coords, dual, quad_vox[q, 3], lo, h, off)
    c = (p0 + p1 + p2 + p3) * 0.25
    n = 0.5 * wp.cross(p2 - p0, p3 - p1)
    center[q] = c
    normal[q] = n
    # Where the edge line meets the plane through the centre with the quad's (Newell) normal.
    # The BDF value is sampled at the true crossing; the dual vertices lie on the local surface,
    # so this recovers it to ~1e-2 voxel (measured), far better than the centre (~0.1-0.3).
    e = quad_edge[q]
    v = e // 3
    a = e - 3 * v
    x = wp.vec3(lo[0] + wp.float32(coords[v, 0] - off + 1) * h[0], lo[1] + wp.float32(coords[v, 1] - off + 1) * h[1],
                lo[2] + wp.float32(coords[v, 2] - off + 1) * h[2])
    amin = lo[a] + wp.float32(coords[v, a] - off) * h[a]
    t = c[a]
    if wp.abs(n[a]) > 1.0e-20:
        t = x[a] + wp.dot(n, c - x) / n[a]
    x[a] = wp.clamp(t, amin, amin + h[a])
    crossing[q] = x


@wp.kernel
def dc_quads_line_key_kernel(coords: wp.array2d(dtype=wp.int32), quad_edge: wp.array(dtype=wp.int32), bits: int,
                             stride: int, line_keys: wp.array(dtype=wp.int64), order: wp.array(dtype=wp.int32)):
    """Key (sample, axis, other two coords, position along the axis) of each quad's lattice line,
    ``bits`` a coordinate. stride: a batch's lattice (sample s's voxels at + s stride,
    primitives.frame_of_index): the coordinates are the sample's own, and a line lies in one sample's
    block, so ordering by sample first groups the same lines; 0 for one grid (sample 0)."""
    q = wp.tid()
    e = quad_edge[q]
    v = e // 3
    a = e - 3 * v
    b = (a + 1) % 3
    c = (a + 2) % 3
    smp = int(0)
    if stride > 0:
        smp = coords[v, 0] // stride
    o = smp * stride
    w = wp.int64(bits)
    line_keys[q] = ((wp.int64(3 * smp + a) << (w * wp.int64(3))) | (wp.int64(coords[v, b] - o) << (w * wp.int64(2)))
                    | (wp.int64(coords[v, c] - o) << w) | wp.int64(coords[v, a] - o))
    order[q] = q


@wp.kernel
def dc_quads_parity_kernel(line_keys: wp.array(dtype=wp.int64), order: wp.array(dtype=wp.int32), nq: int,
                           bits: int, quad_edge: wp.array(dtype=wp.int32), normal: wp.array(dtype=wp.vec3),
                           sign: wp.array(dtype=wp.int32)):
    """Orient each quad outward by ray parity; sign[q] = +1 keeps corner order 0-1-2-3, -1 flips it."""
    s = wp.tid()
    key = line_keys[s]
    start_key = key & ~((wp.int64(1) << wp.int64(bits)) - wp.int64(1))
    # lower bound of the line's first key: rank of this crossing along its line
    lo = int(0)
    hi = s
    while lo < hi:
        mid = (lo + hi) // 2
        if line_keys[mid] < start_key:
            lo = mid + 1
        else:
            hi = mid
    rank = s - lo
    q = order[s]
    a = quad_edge[q] % 3
    # an even rank enters the solid when walking +axis, so the outward normal points to -axis
    out_axis = wp.float32(1.0)
    if rank % 2 == 0:
        out_axis = wp.float32(-1.0)
    n = normal[q]
    if n[a] * out_axis < 0.0:
        sign[q] = -1
    else:
        sign[q] = 1


@wp.kernel
def dc_quads_triangulate_kernel(quad_vox: wp.array2d(dtype=wp.int32), split: wp.array2d(dtype=wp.float32),
                                sign: wp.array(dtype=wp.int32), tris: wp.array2d(dtype=wp.int64)):
    """Two oriented triangles per quad: diagonal 0-2 when w0*w2 > w1*w3, else 1-3."""
    q = wp.tid()
    v0 = quad_vox[q, 0]
    v1 = quad_vox[q, 1]
    v2 = quad_vox[q, 2]
    v3 = quad_vox[q, 3]
    if sign[q] < 0:
        # reverse the winding: 0-3-2-1 keeps the same diagonals
        t = v1
        v1 = v3
        v3 = t
    w0 = split[quad_vox[q, 0], 0]
    w1 = split[quad_vox[q, 1], 0]
    w2 = split[quad_vox[q, 2], 0]
    w3 = split[quad_vox[q, 3], 0]
    if w0 * w2 > w1 * w3:
        tris[2 * q, 0] = wp.int64(v0)
        tris[2 * q, 1] = wp.int64(v1)
        tris[2 * q, 2] = wp.int64(v2)
        tris[2 * q + 1, 0] = wp.int64(v0)
        tris[2 * q + 1, 1] = wp.int64(v2)
        tris[2 * q + 1, 2] = wp.int64(v3)
    else:
        tris[2 * q, 0] = wp.int64(v0)
        tris[2 * q, 1] = wp.int64(v1)
        tris[2 * q, 2] = wp.int64(v3)
        tris[2 * q + 1, 0] = wp.int64(v1)
        tris[2 * q + 1, 1] = wp.int64(v2)
        tris[2 * q + 1, 2] = wp.int64(v3)


@wp.kernel
def dc_quads_keys_kernel(coords: wp.array2d(dtype=wp.int32), keys: wp.array(dtype=wp.int64),
                         order: wp.array(dtype=wp.int32), bad: wp.array(dtype=wp.int32)):
    """Voxel keys; bad[0] counts places where the keys are not strictly increasing."""
    t = wp.tid()
    k = (wp.int64(coords[t, 0]) << wp.int64(42)) | (wp.int64(coords[t, 1]) << wp.int64(21)) | wp.int64(coords[t, 2])
    keys[t] = k
    order[t] = t
    if t > 0:
        kp = (wp.int64(coords[t - 1, 0]) << wp.int64(42)) | (wp.int64(coords[t - 1, 1]) << wp.int64(21)) \
            | wp.int64(coords[t - 1, 2])
        if kp >= k:
            wp.atomic_add(bad, 0, 1)


def voxel_keys(coords: wp.array, read: bool = True) -> tuple:
    """Sorted 64-bit voxel keys of ``coords`` (N, 3) int32.

    Returns ``(keys, unsorted)``: ``unsorted`` is the number of places where ``coords`` is not in
    strictly increasing lexicographic order (0 for a valid grid; callers reject the rest); without
    ``read``, a (1,) int32 device array of it, for the caller to read with other counts (the
    binary searches of the stages before stay in range on any keys).
    """
    n = coords.shape[0]
    dev = coords.device
    keys = wp.empty(max(n, 1), dtype=wp.int64, device=dev)
    order = wp.empty(max(n, 1), dtype=wp.int32, device=dev)
    bad = wp.zeros(1, dtype=wp.int32, device=dev)
    if n:
        launch(dc_quads_keys_kernel, n, [coords, keys, order, bad], device=dev)
    return keys, (int(bad.numpy()[0]) if read else bad)


def build_quads(coords, keys, intersected, bdf, dual, resolution: int, lo, h, stride: int = 0,
                unsorted=None, restored=None, table=None) -> dict:
    """All DC quads of a sorted sparse grid.

    Args:
        coords: wp.array2d (N, 3) int32, sorted lexicographically (strictly).
        keys: wp.array (N,) int64 from :func:`voxel_keys`.
        intersected: wp.array2d (N, 3) bool.
        bdf: wp.array2d (N, 3) float32.
        dual: wp.array2d (N, 3) float32, offsets in [0, 1].
        resolution: R.
        lo, h: wp.vec3 aabb minimum and voxel size; or, for a union of grids (``stride`` > 0,
            see primitives.frame_of_index), (B,) vec3 arrays of each sample's.

    Returns:
        dict with ``quad_vox`` (Q, 4) int32 voxel indices, ``quad_edge`` (Q,) int32 edge ids 3v+a,
        ``quad_bdf`` (Q,) float32, ``quad_of_edge`` (3N,) int32 (-1 where no quad),
        ``center`` (Q,) vec3 world, ``normal`` (Q,) vec3 (area normal, corner order),
        ``crossing`` (Q,) vec3 world (estimated crossing point on the edge),
        ``sign`` (Q,) int32 parity orientation, ``missing`` (host int: intersected edges lacking
        one of their four voxels), ``nq`` (host int), and ``unsorted`` / ``restored`` (host ints):
        the device counts of ``voxel_keys`` / ``repair.restore_dropped_crossings`` given as these
        arguments (a host int passes through), read here with the quad count (0 when not given).
        ``table``: the keys' ``sparse_hash.key_table`` when the caller has it (else built here).
    """
    n = coords.shape[0]
    dev = coords.device
    m = 3 * n
    if table is None:
        table = key_table(keys, n)
    flags = wp.empty(max(m, 1), dtype=wp.int32, device=dev)
    offsets = wp.empty(max(m, 1), dtype=wp.int32, device=dev)
    missing = wp.zeros(1, dtype=wp.int32, device=dev)
    quad_of_edge = wp.full(max(m, 1), -1, dtype=wp.int32, device=dev)
    if m:
        launch(dc_quads_count_kernel, m, [coords, keys, table, resolution, intersected, flags, missing], device=dev)
    later = [a for a in (unsorted, restored) if isinstance(a, wp.array)]
    (nq,), (n_missing, *rest) = exclusive_totals((flags, offsets, m), extra=[(missing, 0, 1)] +
                                                 [(a, 0, 1) for a in later])   # one read
    n_unsorted, n_restored = (int(rest.pop(0)) if isinstance(a, wp.array) else int(a or 0)
                              for a in (unsorted, restored))
    if n_unsorted:
        return dict(unsorted=n_unsorted)      # the caller rejects the grid: nothing more to build
    quad_vox = wp.empty((max(nq, 1), 4), dtype=wp.int32, device=dev)
    quad_edge = wp.empty(max(nq, 1), dtype=wp.int32, device=dev)
    quad_bdf = wp.empty(max(nq, 1), dtype=wp.float32, device=dev)
    center = wp.empty(max(nq, 1), dtype=wp.vec3, device=dev)
    normal = wp.empty(max(nq, 1), dtype=wp.vec3, device=dev)
    crossing = wp.empty(max(nq, 1), dtype=wp.vec3, device=dev)
    sign = wp.empty(max(nq, 1), dtype=wp.int32, device=dev)
    if nq:
        launch(dc_quads_write_kernel, m, [coords, keys, table, resolution, flags, offsets, bdf,
                                          quad_vox, quad_edge, quad_bdf, quad_of_edge], device=dev)
        lo_of, h_of = frame_arrays(lo, h, dev)
        launch(dc_quads_geometry_kernel, nq, [coords, dual, quad_vox, quad_edge, lo_of, h_of, stride, center, normal,
                                              crossing], device=dev)
        line_keys = wp.empty(2 * nq, dtype=wp.int64, device=dev)
        order = wp.empty(2 * nq, dtype=wp.int32, device=dev)
        # a batch's keys: one grid's coordinates and the sample (stride > 0: resolution = samples * stride)
        samples = resolution // stride if stride else 1
        bits = line_key_bits(stride if stride else resolution)
        launch(dc_quads_line_key_kernel, nq, [coords, quad_edge, bits, stride, line_keys, order], device=dev)
        sort_pairs(line_keys, order, nq, key_bits=3 * bits + max(int(3 * samples - 1).bit_length(), 2))
        launch(dc_quads_parity_kernel, nq, [line_keys, order, nq, bits, quad_edge, normal, sign], device=dev)
    return dict(quad_vox=quad_vox, quad_edge=quad_edge, quad_bdf=quad_bdf, quad_of_edge=quad_of_edge,
                center=center, normal=normal, crossing=crossing, sign=sign, missing=int(n_missing), nq=nq,
                unsorted=0, restored=n_restored)


def triangulate(quad_vox, split, sign, nq: int):
    """Dense DC mesh faces: wp.array2d (2Q, 3) int64 of voxel (= dual vertex) indices."""
    dev = quad_vox.device
    tris = wp.empty((max(2 * nq, 1), 3), dtype=wp.int64, device=dev)
    if nq:
        launch(dc_quads_triangulate_kernel, nq, [quad_vox, split, sign, tris], device=dev)
    return tris
