"""Edge intersection, BVH variant: one thread per lattice line, candidates from ``wp.Mesh``.

Each lattice line inside the mesh's bounding box asks the BVH for the faces whose boxes it
passes through (``mesh_query_aabb`` on the line's thin box), then applies the same exact
float64 test as the scan (``intersect.evaluate_candidate``), so both variants produce the same
crossings. Count -> scan -> write, like the scan.
"""
import warp as wp

from .intersect import evaluate_candidate, face_points, inside_weights, lattice, proj

# float64 predicates must round the same way on CPU and CUDA: no FMA contraction
# forward-only kernels: no adjoints to generate, which halves compile time
wp.set_module_options({"fuse_fp": False, "enable_backward": False})


@wp.func
def line_of(t: int, lines_per_axis: wp.vec3i, nx: wp.vec3i, x0: wp.vec3i, y0: wp.vec3i) -> wp.vec3i:
    """(axis, x_idx, y_idx) of flat line index t."""
    a = int(0)
    r = t
    if r >= lines_per_axis[0]:
        r -= lines_per_axis[0]
        a = 1
        if r >= lines_per_axis[1]:
            r -= lines_per_axis[1]
            a = 2
    return wp.vec3i(a, x0[a] + r % nx[a], y0[a] + r // nx[a])


@wp.func
def line_box(a: int, x: wp.float64, y: wp.float64, zmax: wp.float64, pad: wp.float64, lower: bool) -> wp.vec3f:
    """Corner of the thin box around lattice line (x, y) along axis a."""
    p = wp.vec3d()
    s = wp.where(lower, -pad, pad)
    p[(a + 1) % 3] = x + s
    p[(a + 2) % 3] = y + s
    p[a] = wp.where(lower, -pad, zmax + pad)
    return wp.vec3f(wp.float32(p[0]), wp.float32(p[1]), wp.float32(p[2]))


@wp.kernel
def intersect_bvh_count_kernel(mesh: wp.uint64, points: wp.array(dtype=wp.vec3f), faces: wp.array2d(dtype=wp.int32),
                               degenerate: wp.array(dtype=wp.int32), h: wp.vec3d, resolution: int,
                               lines_per_axis: wp.vec3i, nx: wp.vec3i, x0: wp.vec3i, y0: wp.vec3i,
                               extent: wp.vec3d, counts: wp.array(dtype=wp.int32)):
    """Crossings on each lattice line."""
    t = wp.tid()
    line = line_of(t, lines_per_axis, nx, x0, y0)
    a = line[0]
    x = lattice(line[1] + 1, h[(a + 1) % 3])
    y = lattice(line[2] + 1, h[(a + 2) % 3])
    pad = wp.float64(1e-3) * h[a]
    query = wp.mesh_query_aabb(mesh, line_box(a, x, y, extent[a], pad, True), line_box(a, x, y, extent[a], pad, False))
    f = int(0)
    n = int(0)
    while wp.mesh_query_aabb_next(query, f):
        if degenerate[f] == 0:
            res = evaluate_candidate(points, faces, h, resolution, f * 3 + a, line[2], line[1])
            if res[3] > wp.float64(0.0):
                n += 1
    counts[t] = n


@wp.kernel
def intersect_bvh_write_kernel(mesh: wp.uint64, points: wp.array(dtype=wp.vec3f), faces: wp.array2d(dtype=wp.int32),
                               degenerate: wp.array(dtype=wp.int32), h: wp.vec3d, resolution: int,
                               lines_per_axis: wp.vec3i, nx: wp.vec3i, x0: wp.vec3i, y0: wp.vec3i,
                               extent: wp.vec3d, offsets: wp.array(dtype=wp.int32),
                               cross_face: wp.array(dtype=wp.int32), cross_axis: wp.array(dtype=wp.int32),
                               cross_voxel: wp.array(dtype=wp.vec3i), cross_point: wp.array(dtype=wp.vec3d),
                               cross_weights: wp.array(dtype=wp.vec3d), cross_bdf: wp.array(dtype=wp.float32),
                               cross_edge_key: wp.array(dtype=wp.int64)):
    """Write the crossing records of each lattice line at its scanned offset."""
    t = wp.tid()
    line = line_of(t, lines_per_axis, nx, x0, y0)
    a = line[0]
    b = (a + 1) % 3
    c = (a + 2) % 3
    x = lattice(line[1] + 1, h[b])
    y = lattice(line[2] + 1, h[c])
    pad = wp.float64(1e-3) * h[a]
    query = wp.mesh_query_aabb(mesh, line_box(a, x, y, extent[a], pad, True), line_box(a, x, y, extent[a], pad, False))
    f = int(0)
    o = offsets[t]
    rr = wp.int64(resolution)
    while wp.mesh_query_aabb_next(query, f):
        if degenerate[f] == 0:
            res = evaluate_candidate(points, faces, h, resolution, f * 3 + a, line[2], line[1])
            if res[3] > wp.float64(0.0):
                p0 = proj(face_points(points, faces, f, 0), a)
                p1 = proj(face_points(points, faces, f, 1), a)
                p2 = proj(face_points(points, faces, f, 2), a)
                w = inside_weights(p0, p1, p2, x, y)
                voxel = wp.vec3i()
                voxel[a] = int(res[1])
                voxel[b] = line[1]
                voxel[c] = line[2]
                point = wp.vec3d()
                point[a] = res[0]
                point[b] = x
                point[c] = y
                cross_face[o] = f
                cross_axis[o] = a
                cross_voxel[o] = voxel
                cross_point[o] = point
                cross_weights[o] = wp.vec3d(w[0], w[1], w[2])
                cross_bdf[o] = wp.float32(res[2])
                cross_edge_key[o] = ((wp.int64(voxel[0]) * rr + wp.int64(voxel[1])) * rr + wp.int64(voxel[2])) * wp.int64(3) + wp.int64(a)
                o += 1
