"""Edge intersection: which lattice lines cross which triangle, and where (docs/encoding.md §2).

Triangle-parallel scan, split into rows so that one large triangle does not serialise a whole
thread (docs/design.md "load balance"):

    faces x 3 axes --count rows--> scan --write rows (column ranges)--> scan
        --test candidates (flags)--> scan --write crossings

Every predicate is float64 and follows TRELLIS.2's scan formulas, with a watertight inside
test: a shared edge's function is evaluated in one canonical direction, so two faces that
share it compute the bit-identical value and a lattice line on it belongs to exactly one.
"""
import warp as wp

from .sparse_hash import find_segment

# float64 predicates must round the same way on CPU and CUDA: no FMA contraction
# forward-only kernels: no adjoints to generate, which halves compile time
wp.set_module_options({"fuse_fp": False, "enable_backward": False})


@wp.func
def proj(q: wp.vec3d, a: int) -> wp.vec3d:
    """(X, Y, Z) of a point for lattice lines along axis ``a``: X = q[a+1], Y = q[a+2], Z = q[a]."""
    return wp.vec3d(q[(a + 1) % 3], q[(a + 2) % 3], q[a])


@wp.func
def face_points(points: wp.array(dtype=wp.vec3f), faces: wp.array2d(dtype=wp.int32), f: int, k: int) -> wp.vec3d:
    """World-relative float64 position of vertex ``k`` of face ``f``."""
    p = points[faces[f, k]]
    return wp.vec3d(wp.float64(p[0]), wp.float64(p[1]), wp.float64(p[2]))


@wp.func
def lerp_xz(ya: wp.float64, yb: wp.float64, y: wp.float64, a: wp.vec3d, b: wp.vec3d) -> wp.vec2d:
    """TRELLIS.2's lerp of (X, Z) along an edge at height y (returns A when the edge is flat)."""
    if ya == yb:
        return wp.vec2d(a[0], a[2])
    alpha = (y - ya) / (yb - ya)
    one = wp.float64(1.0)
    return wp.vec2d((one - alpha) * a[0] + alpha * b[0], (one - alpha) * a[2] + alpha * b[2])


@wp.func
def lerp1(xa: wp.float64, xb: wp.float64, x: wp.float64, za: wp.float64, zb: wp.float64) -> wp.float64:
    """Scalar TRELLIS.2 lerp."""
    if xa == xb:
        return za
    alpha = (x - xa) / (xb - xa)
    return (wp.float64(1.0) - alpha) * za + alpha * zb


@wp.func
def lattice(idx: int, h: wp.float64) -> wp.float64:
    """Position of lattice line ``idx`` (the max corner of cell ``idx - 1``): TRELLIS.2 multiplies
    in float32 (int times float voxel size) before widening to double."""
    return wp.float64(wp.float32(idx) * wp.float32(h))


@wp.func
def clamp_index(v: wp.float64, r: int) -> int:
    """C++ ``clamp(int(v), 0, R-1)`` (truncation, as TRELLIS.2)."""
    return wp.clamp(int(v), 0, r - 1)


@wp.func
def signed_area(p0: wp.vec3d, p1: wp.vec3d, p2: wp.vec3d) -> wp.float64:
    """Twice the signed area of the projected triangle."""
    return (p1[0] - p0[0]) * (p2[1] - p0[1]) - (p1[1] - p0[1]) * (p2[0] - p0[0])


@wp.func
def edge_value(pi: wp.vec3d, pj: wp.vec3d, x: wp.float64, y: wp.float64, s: wp.float64) -> wp.float64:
    """Interior-positive edge function of the face edge i->j, evaluated in canonical direction."""
    # canonical direction: from the lexicographically smaller projected endpoint
    forward = pi[0] < pj[0] or (pi[0] == pj[0] and pi[1] < pj[1])
    u = pi
    v = pj
    sigma = s
    if not forward:
        u = pj
        v = pi
        sigma = -s
    e = (v[0] - u[0]) * (y - u[1]) - (v[1] - u[1]) * (x - u[0])
    return e * sigma


@wp.func
def edge_owns(pi: wp.vec3d, pj: wp.vec3d, s: wp.float64) -> bool:
    """Does the face edge i->j own lattice points lying exactly on it (right and top edges)?"""
    dx = pj[0] - pi[0]
    dy = pj[1] - pi[1]
    if s < wp.float64(0.0):
        dx = -dx
        dy = -dy
    return dy > wp.float64(0.0) or (dy == wp.float64(0.0) and dx < wp.float64(0.0))


@wp.func
def inside_weights(p0: wp.vec3d, p1: wp.vec3d, p2: wp.vec3d, x: wp.float64, y: wp.float64) -> wp.vec4d:
    """(w0, w1, w2, inside) barycentrics of (x, y) in the projected face, watertight ties."""
    zero = wp.float64(0.0)
    a2 = signed_area(p0, p1, p2)
    if a2 == zero:
        return wp.vec4d(zero, zero, zero, zero)
    s = wp.float64(1.0)
    if a2 < zero:
        s = wp.float64(-1.0)
    e0 = edge_value(p0, p1, x, y, s)  # opposite vertex 2
    e1 = edge_value(p1, p2, x, y, s)  # opposite vertex 0
    e2 = edge_value(p2, p0, x, y, s)  # opposite vertex 1
    ok0 = e0 > zero or (e0 == zero and edge_owns(p0, p1, s))
    ok1 = e1 > zero or (e1 == zero and edge_owns(p1, p2, s))
    ok2 = e2 > zero or (e2 == zero and edge_owns(p2, p0, s))
    if not (ok0 and ok1 and ok2):
        return wp.vec4d(zero, zero, zero, zero)
    e0 = wp.max(e0, zero)
    e1 = wp.max(e1, zero)
    e2 = wp.max(e2, zero)
    total = e0 + e1 + e2
    return wp.vec4d(e1 / total, e2 / total, e0 / total, wp.float64(1.0))


@wp.func
def sorted_by_y(p0: wp.vec3d, p1: wp.vec3d, p2: wp.vec3d) -> wp.mat33d:
    """Rows t0, t1, t2: the projected vertices sorted by Y (stable on ties)."""
    a = p0
    b = p1
    c = p2
    if a[1] > b[1]:
        t = a
        a = b
        b = t
    if b[1] > c[1]:
        t = b
        b = c
        c = t
    if a[1] > b[1]:
        t = a
        a = b
        b = t
    return wp.mat33d(a[0], a[1], a[2], b[0], b[1], b[2], c[0], c[1], c[2])


@wp.func
def row_span(t: wp.mat33d, y_idx: int, mid: int, hc: wp.float64) -> wp.vec4d:
    """(X3, Z3, X4, Z4) of the row's span, X3 <= X4, by TRELLIS.2's half-triangle lerps."""
    y = lattice(y_idx + 1, hc)
    t0 = wp.vec3d(t[0, 0], t[0, 1], t[0, 2])
    t1 = wp.vec3d(t[1, 0], t[1, 1], t[1, 2])
    t2 = wp.vec3d(t[2, 0], t[2, 1], t[2, 2])
    p3 = wp.vec2d()
    p4 = wp.vec2d()
    if y_idx < mid:
        p3 = lerp_xz(t0[1], t1[1], y, t0, t1)
        p4 = lerp_xz(t0[1], t2[1], y, t0, t2)
    else:
        p3 = lerp_xz(t2[1], t1[1], y, t2, t1)
        p4 = lerp_xz(t2[1], t0[1], y, t2, t0)
    if p3[0] > p4[0]:
        tmp = p3
        p3 = p4
        p4 = tmp
    return wp.vec4d(p3[0], p3[1], p4[0], p4[1])


@wp.kernel
def intersect_count_rows_kernel(points: wp.array(dtype=wp.vec3f), faces: wp.array2d(dtype=wp.int32),
                                face_mesh: wp.array(dtype=wp.int32), hs: wp.array(dtype=wp.vec3d), resolution: int,
                                degenerate: wp.array(dtype=wp.int32), row_counts: wp.array(dtype=wp.int32)):
    """Rows (lattice-line heights) of each (face, axis); flags degenerate faces."""
    f = wp.tid()
    h = hs[face_mesh[f]]
    q0 = face_points(points, faces, f, 0)
    q1 = face_points(points, faces, f, 1)
    q2 = face_points(points, faces, f, 2)
    n = wp.cross(q1 - q0, q2 - q0)
    zero = wp.float64(0.0)
    is_degenerate = n[0] == zero and n[1] == zero and n[2] == zero
    degenerate[f] = wp.where(is_degenerate, 1, 0)
    for a in range(3):
        count = int(0)
        if not is_degenerate:
            p0 = proj(q0, a)
            p1 = proj(q1, a)
            p2 = proj(q2, a)
            if signed_area(p0, p1, p2) != zero:
                t = sorted_by_y(p0, p1, p2)
                hc = h[(a + 2) % 3]
                start = clamp_index(t[0, 1] / hc, resolution)
                end = clamp_index(t[2, 1] / hc, resolution)
                count = end - start
        row_counts[f * 3 + a] = count


@wp.kernel
def intersect_write_rows_kernel(points: wp.array(dtype=wp.vec3f), faces: wp.array2d(dtype=wp.int32),
                                face_mesh: wp.array(dtype=wp.int32), hs: wp.array(dtype=wp.vec3d), resolution: int,
                                row_offsets: wp.array(dtype=wp.int32),
                                row_pair: wp.array(dtype=wp.int32), row_y: wp.array(dtype=wp.int32),
                                row_col0: wp.array(dtype=wp.int32), row_ncols: wp.array(dtype=wp.int32)):
    """One record per row: its (face, axis), height index and candidate column range."""
    pair = wp.tid()
    f = pair // 3
    a = pair - 3 * f
    first = row_offsets[pair]
    count = row_offsets[pair + 1] - first
    if count == 0:
        return
    h = hs[face_mesh[f]]
    p0 = proj(face_points(points, faces, f, 0), a)
    p1 = proj(face_points(points, faces, f, 1), a)
    p2 = proj(face_points(points, faces, f, 2), a)
    t = sorted_by_y(p0, p1, p2)
    hb = h[(a + 1) % 3]
    hc = h[(a + 2) % 3]
    start = clamp_index(t[0, 1] / hc, resolution)
    mid = clamp_index(t[1, 1] / hc, resolution)
    for r in range(count):
        y_idx = start + r
        span = row_span(t, y_idx, mid, hc)
        # one extra candidate column on each side: the exact test settles ties
        c0 = wp.max(clamp_index(span[0] / hb, resolution) - 1, 0)
        c1 = wp.min(clamp_index(span[2] / hb, resolution) + 1, resolution - 1)
        row_pair[first + r] = pair
        row_y[first + r] = y_idx
        row_col0[first + r] = c0
        row_ncols[first + r] = wp.max(c1 - c0, 0)


@wp.func
def evaluate_candidate(points: wp.array(dtype=wp.vec3f), faces: wp.array2d(dtype=wp.int32),
                       h: wp.vec3d, resolution: int, pair: int, y_idx: int, x_idx: int) -> wp.vec4d:
    """(z, z_idx, bdf, hit) for lattice line x_idx, y_idx against the row's face."""
    f = pair // 3
    a = pair - 3 * f
    p0 = proj(face_points(points, faces, f, 0), a)
    p1 = proj(face_points(points, faces, f, 1), a)
    p2 = proj(face_points(points, faces, f, 2), a)
    hb = h[(a + 1) % 3]
    hc = h[(a + 2) % 3]
    x = lattice(x_idx + 1, hb)
    y = lattice(y_idx + 1, hc)
    w = inside_weights(p0, p1, p2, x, y)
    zero = wp.float64(0.0)
    if w[3] == zero:
        return wp.vec4d(zero, zero, zero, zero)
    t = sorted_by_y(p0, p1, p2)
    mid = clamp_index(t[1, 1] / hc, resolution)
    span = row_span(t, y_idx, mid, hc)
    z = lerp1(span[0], span[2], x, span[1], span[3])
    z_idx = int(z / h[a])
    if z_idx < 0 or z_idx >= resolution:
        return wp.vec4d(zero, zero, zero, zero)
    bdf = wp.max(w[0], wp.max(w[1], w[2]))
    return wp.vec4d(z, wp.float64(z_idx), bdf, wp.float64(1.0))


@wp.kernel
def intersect_test_kernel(points: wp.array(dtype=wp.vec3f), faces: wp.array2d(dtype=wp.int32),
                          face_mesh: wp.array(dtype=wp.int32), hs: wp.array(dtype=wp.vec3d), resolution: int, n_rows: int, col_offsets: wp.array(dtype=wp.int32),
                          row_pair: wp.array(dtype=wp.int32), row_y: wp.array(dtype=wp.int32),
                          row_col0: wp.array(dtype=wp.int32), hits: wp.array(dtype=wp.int32)):
    """hits[t] = 1 when candidate t (a lattice line of some row) crosses the row's face."""
    t = wp.tid()
    r = find_segment(col_offsets, n_rows, t)
    x_idx = row_col0[r] + (t - col_offsets[r])
    pair = row_pair[r]
    h = hs[face_mesh[pair // 3]]
    res = evaluate_candidate(points, faces, h, resolution, pair, row_y[r], x_idx)
    hits[t] = wp.where(res[3] > wp.float64(0.0), 1, 0)


@wp.kernel
def intersect_write_kernel(points: wp.array(dtype=wp.vec3f), faces: wp.array2d(dtype=wp.int32),
                           face_mesh: wp.array(dtype=wp.int32), hs: wp.array(dtype=wp.vec3d), resolution: int, n_rows: int, col_offsets: wp.array(dtype=wp.int32),
                           row_pair: wp.array(dtype=wp.int32), row_y: wp.array(dtype=wp.int32),
                           row_col0: wp.array(dtype=wp.int32), hits: wp.array(dtype=wp.int32),
                           hit_offsets: wp.array(dtype=wp.int32),
                           cross_face: wp.array(dtype=wp.int32), cross_axis: wp.array(dtype=wp.int32),
                           cross_voxel: wp.array(dtype=wp.vec3i), cross_point: wp.array(dtype=wp.vec3d),
                           cross_weights: wp.array(dtype=wp.vec3d), cross_bdf: wp.array(dtype=wp.float32),
                           cross_edge_key: wp.array(dtype=wp.int64)):
    """Write the crossing record of every hit candidate at its scanned slot.

    A batch of meshes shares one lattice along x: mesh ``m``'s voxel (i, j, k) is written as
    (m*R + i, j, k), so the edge keys of all meshes sort mesh by mesh (one mesh: m = 0).
    """
    t = wp.tid()
    if hits[t] == 0:
        return
    r = find_segment(col_offsets, n_rows, t)
    x_idx = row_col0[r] + (t - col_offsets[r])
    pair = row_pair[r]
    y_idx = row_y[r]
    f = pair // 3
    a = pair - 3 * f
    b = (a + 1) % 3
    c = (a + 2) % 3
    m = face_mesh[f]
    h = hs[m]
    res = evaluate_candidate(points, faces, h, resolution, pair, y_idx, x_idx)
    p0 = proj(face_points(points, faces, f, 0), a)
    p1 = proj(face_points(points, faces, f, 1), a)
    p2 = proj(face_points(points, faces, f, 2), a)
    x = lattice(x_idx + 1, h[b])
    y = lattice(y_idx + 1, h[c])
    w = inside_weights(p0, p1, p2, x, y)
    z_idx = int(res[1])
    voxel = wp.vec3i()
    voxel[a] = z_idx
    voxel[b] = x_idx
    voxel[c] = y_idx
    voxel[0] = voxel[0] + m * resolution
    point = wp.vec3d()
    point[a] = res[0]
    point[b] = x
    point[c] = y
    o = hit_offsets[t]
    cross_face[o] = f
    cross_axis[o] = a
    cross_voxel[o] = voxel
    cross_point[o] = point
    cross_weights[o] = wp.vec3d(w[0], w[1], w[2])
    cross_bdf[o] = wp.float32(res[2])
    rr = wp.int64(resolution)
    cross_edge_key[o] = ((wp.int64(voxel[0]) * rr + wp.int64(voxel[1])) * rr + wp.int64(voxel[2])) * wp.int64(3) + wp.int64(a)
