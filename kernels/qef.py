"""QEF dual vertices (docs/encoding.md §5): intersection, face, boundary and regularisation terms.

Each voxel *gathers* its terms in a fixed order (its 12 cube edges, its BVH face candidates,
its sorted boundary records), so sums are bit-identical run to run without float atomics.
"""
import warp as wp

from .sparse_hash import find_key, find_segment, voxel_key

# float64 predicates must round the same way on CPU and CUDA: no FMA contraction
# forward-only kernels: no adjoints to generate, which halves compile time
wp.set_module_options({"fuse_fp": False, "enable_backward": False})


@wp.func
def to_d(p: wp.vec3f) -> wp.vec3d:
    return wp.vec3d(wp.float64(p[0]), wp.float64(p[1]), wp.float64(p[2]))


@wp.func
def face_plane(points: wp.array(dtype=wp.vec3f), faces: wp.array2d(dtype=wp.int32), f: int) -> wp.vec4d:
    """(n, -n.v0) of a face, n the unit normal (TRELLIS.2: n = (v1-v0) x (v2-v1))."""
    v0 = to_d(points[faces[f, 0]])
    v1 = to_d(points[faces[f, 1]])
    v2 = to_d(points[faces[f, 2]])
    n = wp.cross(v1 - v0, v2 - v1)
    ln = wp.length(n)
    if ln > wp.float64(0.0):
        n = n / ln
    return wp.vec4d(n[0], n[1], n[2], -wp.dot(n, v0))


@wp.kernel
def qef_face_planes_kernel(points: wp.array(dtype=wp.vec3f), faces: wp.array2d(dtype=wp.int32),
                           planes: wp.array(dtype=wp.vec4d)):
    """planes[f] = face_plane(f), once per face (the solve reads it for every crossing and voxel)."""
    f = wp.tid()
    planes[f] = face_plane(points, faces, f)


@wp.func
def outer4(p: wp.vec4d) -> wp.mat44d:
    return wp.outer(p, p)


@wp.func
def edge_key(i: int, j: int, k: int, a: int, resolution: int) -> wp.int64:
    rr = wp.int64(resolution)
    return ((wp.int64(i) * rr + wp.int64(j)) * rr + wp.int64(k)) * wp.int64(3) + wp.int64(a)


@wp.func
def dot3(a: wp.vec3d, b: wp.vec3d) -> wp.float64:
    """(a0 b0 + a1 b1) + a2 b2, spelled out so the reference can use the same order."""
    return (a[0] * b[0] + a[1] * b[1]) + a[2] * b[2]


@wp.func
def edge2d_max(gi: wp.float64, gj: wp.float64, c: wp.float64, lo_i: wp.float64, hi_i: wp.float64,
               lo_j: wp.float64, hi_j: wp.float64) -> wp.float64:
    """Largest value of the edge function gi x + gj y + c over the projected box."""
    zero = wp.float64(0.0)
    return (gi * wp.where(gi > zero, hi_i, lo_i) + gj * wp.where(gj > zero, hi_j, lo_j)) + c


@wp.func
def face_box_overlap(v0: wp.vec3d, v1: wp.vec3d, v2: wp.vec3d, lo: wp.vec3d, hi: wp.vec3d) -> bool:
    """Closed triangle / closed box [lo, hi] test: plane test plus the three 2D edge tests.

    No normalisation and no folded offsets: every quantity is a plain product of coordinate
    differences, so an exact touch evaluates to exactly 0 and counts (closed boxes).
    """
    zero = wp.float64(0.0)
    n = wp.cross(v1 - v0, v2 - v1)
    if n[0] == zero and n[1] == zero and n[2] == zero:
        return False
    t0 = dot3(v0, n)
    t1 = dot3(v1, n)
    t2 = dot3(v2, n)
    npos = wp.vec3d(wp.max(n[0], zero), wp.max(n[1], zero), wp.max(n[2], zero))
    nneg = wp.vec3d(wp.min(n[0], zero), wp.min(n[1], zero), wp.min(n[2], zero))
    bmin = dot3(lo, npos) + dot3(hi, nneg)
    bmax = dot3(hi, npos) + dot3(lo, nneg)
    if not (wp.min(t0, wp.min(t1, t2)) <= bmax and bmin <= wp.max(t0, wp.max(t1, t2))):
        return False
    for k in range(3):                       # the projection that drops axis k
        i = (k + 1) % 3
        j = (k + 2) % 3
        s = wp.where(n[k] < zero, wp.float64(-1.0), wp.float64(1.0))
        for u in range(3):                   # edge u -> u+1 in face order
            a = v0
            b = v1
            if u == 1:
                a = v1
                b = v2
            elif u == 2:
                a = v2
                b = v0
            gi = -s * (b[j] - a[j])
            gj = s * (b[i] - a[i])
            c = -(gi * a[i] + gj * a[j])
            if edge2d_max(gi, gj, c, lo[i], hi[i], lo[j], hi[j]) < zero:
                return False
    return True


@wp.func
def in_face_voxel_range(points: wp.array(dtype=wp.vec3f), faces: wp.array2d(dtype=wp.int32), f: int,
                        v: wp.vec3i, h: wp.vec3d) -> bool:
    """TRELLIS.2's candidate voxels of a face: int(min/h) <= v < int(max/h + 1), in float32."""
    a = points[faces[f, 0]]
    b = points[faces[f, 1]]
    c = points[faces[f, 2]]
    ok = True
    for ax in range(3):
        hf = wp.float32(h[ax])
        lo = int(wp.min(a[ax], wp.min(b[ax], c[ax])) / hf)
        hi = int(wp.max(a[ax], wp.max(b[ax], c[ax])) / hf + wp.float32(1.0))
        if v[ax] < lo or v[ax] >= hi:
            ok = False
    return ok


@wp.func
def voxel_index(voxel_keys: wp.array(dtype=wp.int64), n_voxels: int, v: wp.vec3i, resolution: int,
                mesh: int) -> int:
    """Row of mesh ``mesh``'s voxel ``v`` (its own frame) in the batch's sorted keys, or -1."""
    if v[0] < 0 or v[1] < 0 or v[2] < 0 or v[0] >= resolution or v[1] >= resolution or v[2] >= resolution:
        return -1
    return find_key(voxel_keys, n_voxels, voxel_key(v[0] + mesh * resolution, v[1], v[2]))


@wp.func
def seg_cells(seg_a: wp.vec3d, seg_b: wp.vec3d, h: wp.vec3d) -> wp.vec3i:
    """Lattice planes a boundary segment crosses along each axis."""
    n = wp.vec3i()
    for ax in range(3):
        n[ax] = wp.abs(int(wp.floor(seg_b[ax] / h[ax])) - int(wp.floor(seg_a[ax] / h[ax])))
    return n


@wp.kernel
def qef_boundary_count_kernel(seg_a: wp.array(dtype=wp.vec3d), seg_b: wp.array(dtype=wp.vec3d),
                              seg_mesh: wp.array(dtype=wp.int32), hs: wp.array(dtype=wp.vec3d),
                              counts: wp.array(dtype=wp.int32)):
    """Voxels a boundary segment passes: its start voxel plus one per lattice plane it crosses."""
    s = wp.tid()
    h = hs[seg_mesh[s]]
    a = seg_a[s]
    b = seg_b[s]
    if wp.length(b - a) < wp.float64(1e-6):
        counts[s] = 0
        return
    n = seg_cells(a, b, h)
    counts[s] = 1 + n[0] + n[1] + n[2]


@wp.kernel
def qef_boundary_write_kernel(seg_a: wp.array(dtype=wp.vec3d), seg_b: wp.array(dtype=wp.vec3d),
                              seg_mesh: wp.array(dtype=wp.int32), hs: wp.array(dtype=wp.vec3d),
                              voxel_keys: wp.array(dtype=wp.int64), n_voxels: int, resolution: int,
                              offsets: wp.array(dtype=wp.int32), n_seg: int,
                              rec_voxel: wp.array(dtype=wp.int32), rec_seg: wp.array(dtype=wp.int32)):
    """One thread per (segment, visited voxel): the voxel entered at each plane crossing.

    A DDA walk is serial in the segment's length (long CAD edges stall a GPU warp); the set
    of voxels it visits is the start voxel plus the voxel entered at each crossed plane,
    which every thread can compute on its own. Missing voxels get -1 (sorted first).
    """
    t = wp.tid()
    s = find_segment(offsets, n_seg, t)
    j = t - offsets[s]
    m = seg_mesh[s]
    h = hs[m]
    a = seg_a[s]
    b = seg_b[s]
    d = b - a
    cur = wp.vec3i(int(wp.floor(a[0] / h[0])), int(wp.floor(a[1] / h[1])), int(wp.floor(a[2] / h[2])))
    if j > 0:
        n = seg_cells(a, b, h)
        k = j - 1
        ax = int(0)
        if k >= n[0]:
            k -= n[0]
            ax = 1
            if k >= n[1]:
                k -= n[1]
                ax = 2
        plane = cur[ax] + 1 + k
        entered = plane
        if d[ax] < wp.float64(0.0):
            plane = cur[ax] - k
            entered = plane - 1
        tt = (wp.float64(plane) * h[ax] - a[ax]) / d[ax]
        p = a + tt * d
        for o in range(3):
            if o == ax:
                cur[o] = entered
            else:
                cur[o] = int(wp.floor(p[o] / h[o]))
    vi = voxel_index(voxel_keys, n_voxels, cur, resolution, m)
    rec_voxel[t] = wp.int32(vi)
    rec_seg[t] = wp.int32(s)


@wp.func
def lower_bound32(a: wp.array(dtype=wp.int32), n: int, v: int) -> int:
    lo = int(0)
    hi = n
    while lo < hi:
        mid = (lo + hi) // 2
        if int(a[mid]) < v:
            lo = mid + 1
        else:
            hi = mid
    return lo


@wp.func
def quad_err(q: wp.mat44d, p: wp.vec3d) -> wp.float64:
    x = wp.vec4d(p[0], p[1], p[2], wp.float64(1.0))
    return wp.dot(x, q * x)


@wp.func
def in_box(p: wp.vec3d, lo: wp.vec3d, hi: wp.vec3d) -> bool:
    return p[0] >= lo[0] and p[0] <= hi[0] and p[1] >= lo[1] and p[1] <= hi[1] and p[2] >= lo[2] and p[2] <= hi[2]


@wp.func
def finite3(p: wp.vec3d) -> bool:
    return wp.isfinite(p[0]) and wp.isfinite(p[1]) and wp.isfinite(p[2])


@wp.func
def solve_constrained(q: wp.mat44d, lo: wp.vec3d, hi: wp.vec3d, fallback: wp.vec3d) -> wp.vec3d:
    """TRELLIS.2's solve: free minimum if inside the box, else best of faces, edges, corners."""
    a = wp.mat33d(q[0, 0], q[0, 1], q[0, 2], q[1, 0], q[1, 1], q[1, 2], q[2, 0], q[2, 1], q[2, 2])
    b = wp.vec3d(-q[0, 3], -q[1, 3], -q[2, 3])
    x = fallback
    if wp.abs(wp.determinant(a)) > wp.float64(0.0):
        x = wp.inverse(a) * b
    if finite3(x) and in_box(x, lo, hi):
        return x
    best = wp.float64(1e300)
    res = wp.vec3d()
    found = False
    # one coordinate fixed on a box face, the other two free (2x2 solve)
    for fixed in range(3):
        a1 = (fixed + 1) % 3
        a2 = (fixed + 2) % 3
        m = wp.mat22d(q[a1, a1], q[a1, a2], q[a2, a1], q[a2, a2])
        det = wp.determinant(m)
        for side in range(2):
            val = wp.where(side == 0, lo[fixed], hi[fixed])
            rhs = wp.vec2d(-(q[a1, fixed] * val + q[a1, 3]), -(q[a2, fixed] * val + q[a2, 3]))
            if det != wp.float64(0.0):
                s = wp.inverse(m) * rhs
                if s[0] >= lo[a1] and s[0] <= hi[a1] and s[1] >= lo[a2] and s[1] <= hi[a2]:
                    p = wp.vec3d()
                    p[fixed] = val
                    p[a1] = s[0]
                    p[a2] = s[1]
                    e = quad_err(q, p)
                    if e < best:
                        best = e
                        res = p
                        found = True
    # two coordinates fixed on a box edge, one free (1D solve)
    for free in range(3):
        a1 = (free + 1) % 3
        a2 = (free + 2) % 3
        qa = q[free, free]
        for corner in range(4):
            c1 = wp.where((corner & 1) == 0, lo[a1], hi[a1])
            c2 = wp.where((corner & 2) == 0, lo[a2], hi[a2])
            if qa != wp.float64(0.0):
                t = -(q[free, a1] * c1 + q[free, a2] * c2 + q[free, 3]) / qa
                if t >= lo[free] and t <= hi[free]:
                    p = wp.vec3d()
                    p[free] = t
                    p[a1] = c1
                    p[a2] = c2
                    e = quad_err(q, p)
                    if e < best:
                        best = e
                        res = p
                        found = True
    for corner in range(8):
        p = wp.vec3d(wp.where((corner & 1) == 0, lo[0], hi[0]), wp.where((corner & 2) == 0, lo[1], hi[1]),
                     wp.where((corner & 4) == 0, lo[2], hi[2]))
        e = quad_err(q, p)
        if e < best:
            best = e
            res = p
            found = True
    if not found:
        res = wp.vec3d(wp.clamp(fallback[0], lo[0], hi[0]), wp.clamp(fallback[1], lo[1], hi[1]),
                       wp.clamp(fallback[2], lo[2], hi[2]))
    return res


@wp.kernel
def qef_solve_kernel(voxel_keys: wp.array(dtype=wp.int64), n_voxels: int, resolution: int,
                     hs: wp.array(dtype=wp.vec3d),
                     voxel_run: wp.array(dtype=wp.int32), voxel_entries: wp.array(dtype=wp.int32),
                     run_start: wp.array(dtype=wp.int32),
                     order: wp.array(dtype=wp.int32), cross_face: wp.array(dtype=wp.int32),
                     cross_point: wp.array(dtype=wp.vec3d),
                     points: wp.array(dtype=wp.vec3f), faces: wp.array2d(dtype=wp.int32),
                     degenerate: wp.array(dtype=wp.int32), planes: wp.array(dtype=wp.vec4d),
                     bvh: wp.array(dtype=wp.uint64), face_offset: wp.array(dtype=wp.int32),
                     rec_voxel: wp.array(dtype=wp.int32), rec_seg: wp.array(dtype=wp.int32), n_rec: int,
                     seg_a: wp.array(dtype=wp.vec3d), seg_b: wp.array(dtype=wp.vec3d),
                     face_weight: wp.float64, boundary_weight: wp.float64, regularization_weight: wp.float64,
                     dual: wp.array2d(dtype=wp.float32)):
    """Accumulate every QEF term of one voxel in a fixed order and solve for its dual vertex.

    Batches: the voxel's mesh m is its x key over R; ``bvh[m]`` holds that mesh's faces alone
    (the face term sums in its BVH's order, as for a single mesh), numbered from
    ``face_offset[m]`` in the packed arrays.
    """
    vi = wp.tid()
    key = voxel_keys[vi]
    v = wp.vec3i(int((key >> wp.int64(42)) & wp.int64(2097151)), int((key >> wp.int64(21)) & wp.int64(2097151)),
                 int(key & wp.int64(2097151)))
    mi = v[0] // resolution
    v[0] = v[0] - mi * resolution
    h = hs[mi]
    q = wp.mat44d()
    mean = wp.vec3d()
    cnt = wp.float64(0.0)
    # intersection term: crossings on the edges of this voxel's cube (its sorted quad entries)
    for e in range(voxel_run[vi], voxel_run[vi + 1]):
        u = voxel_entries[e] >> 2
        for p in range(run_start[u], run_start[u + 1]):
            cr = order[p]
            q += outer4(planes[cross_face[cr]])
            mean += cross_point[cr]
            cnt += wp.float64(1.0)
    lo = wp.vec3d(wp.float64(v[0]) * h[0], wp.float64(v[1]) * h[1], wp.float64(v[2]) * h[2])
    hi = wp.vec3d(wp.float64(v[0] + 1) * h[0], wp.float64(v[1] + 1) * h[1], wp.float64(v[2] + 1) * h[2])
    # face term: faces overlapping the voxel box (BVH candidates, exact float64 test)
    if face_weight > wp.float64(0.0):
        pad = wp.float64(1e-3) * h
        lo_f = wp.vec3f(wp.float32(lo[0] - pad[0]), wp.float32(lo[1] - pad[1]), wp.float32(lo[2] - pad[2]))
        hi_f = wp.vec3f(wp.float32(hi[0] + pad[0]), wp.float32(hi[1] + pad[1]), wp.float32(hi[2] + pad[2]))
        query = wp.mesh_query_aabb(bvh[mi], lo_f, hi_f)
        fl = int(0)
        first = face_offset[mi]
        while wp.mesh_query_aabb_next(query, fl):
            f = first + fl
            if degenerate[f] == 0 and in_face_voxel_range(points, faces, f, v, h):
                v0 = to_d(points[faces[f, 0]])
                v1 = to_d(points[faces[f, 1]])
                v2 = to_d(points[faces[f, 2]])
                if face_box_overlap(v0, v1, v2, lo, hi):
                    q += face_weight * outer4(planes[f])
    # boundary term: sorted (voxel, segment) records
    if n_rec > 0:
        r = lower_bound32(rec_voxel, n_rec, vi)
        while r < n_rec:
            if int(rec_voxel[r]) != vi:
                break
            s = int(rec_seg[r])
            pa = seg_a[s]
            dv = seg_b[s] - pa
            dv = dv / wp.length(dv)
            am = wp.identity(n=3, dtype=wp.float64) - wp.outer(dv, dv)
            bv = -(am * pa)
            cc = wp.dot(pa, am * pa)
            qb = wp.mat44d(am[0, 0], am[0, 1], am[0, 2], bv[0],
                           am[1, 0], am[1, 1], am[1, 2], bv[1],
                           am[2, 0], am[2, 1], am[2, 2], bv[2],
                           bv[0], bv[1], bv[2], cc)
            q += boundary_weight * qb
            r += 1
    centre = wp.float64(0.5) * (lo + hi)
    fallback = centre
    if cnt > wp.float64(0.0):
        m = mean / cnt
        fallback = m
        if regularization_weight > wp.float64(0.0):
            w = regularization_weight * cnt
            qr = wp.mat44d(wp.float64(1.0), wp.float64(0.0), wp.float64(0.0), -m[0],
                           wp.float64(0.0), wp.float64(1.0), wp.float64(0.0), -m[1],
                           wp.float64(0.0), wp.float64(0.0), wp.float64(1.0), -m[2],
                           -m[0], -m[1], -m[2], wp.dot(m, m))
            q += w * qr
    x = solve_constrained(q, lo, hi, fallback)
    for ax in range(3):
        dual[vi, ax] = wp.float32(wp.clamp((x[ax] - lo[ax]) / h[ax], wp.float64(0.0), wp.float64(1.0)))
