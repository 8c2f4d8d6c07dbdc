"""Surface proximity queries for the evaluation: is a point near *another* part, and which vertex
dominates the surface point nearest to it?

Why: touching and interpenetrating parts (game assets built from overlapping boxes) put two
surfaces within a voxel of each other, and one crossing and one BDF value per grid edge cannot
hold both. The evaluation (``bdf_warp.metrics.coincident_share``) asks, per sample point of a
face, whether a face of another connected component lies within a distance: one thread per
point, candidates from the mesh BVH (``mesh_query_aabb`` on the point's box), the exact
point-triangle distance for each candidate of another part.

``proximity_dominant_vertex_kernel`` gives the exact dominance partition of the reference mesh at
the grid's sample points (``bdf_warp.metrics.dominant_vertices``): what a perfect flood fill
would assign, for ``benchmarks.oracle_partition``.
"""
import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def proximity_point_triangle_dist2(p: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3) -> float:
    """Squared distance from p to the closed triangle abc: the plane projection when it falls
    inside, else the nearest of the three edges (as ``_naive._point_triangle_dist2``)."""
    ab = b - a
    ac = c - a
    n = wp.cross(ab, ac)
    nn = wp.dot(n, n)
    best = float(1.0e30)
    ap = p - a
    if nn > 0.0:
        beta = wp.dot(wp.cross(ap, ac), n) / nn
        gamma = wp.dot(wp.cross(ab, ap), n) / nn
        if beta >= 0.0 and gamma >= 0.0 and beta + gamma <= 1.0:
            dp = wp.dot(ap, n)
            best = dp * dp / nn
    for k in range(3):
        u = a
        v = b
        if k == 1:
            u = b
            v = c
        elif k == 2:
            u = c
            v = a
        e = v - u
        ee = wp.dot(e, e)
        t = float(0.0)
        if ee > 0.0:
            t = wp.clamp(wp.dot(p - u, e) / ee, 0.0, 1.0)
        d = p - (u + t * e)
        best = wp.min(best, wp.dot(d, d))
    return best


@wp.kernel
def proximity_other_part_kernel(mesh: wp.uint64, verts: wp.array(dtype=wp.vec3), faces: wp.array2d(dtype=wp.int32),
                                points: wp.array(dtype=wp.vec3),
                                face_part: wp.array(dtype=wp.int32), point_part: wp.array(dtype=wp.int32),
                                distance: float, near: wp.array(dtype=wp.int32)):
    """near[i] = 1 when a face of a part other than point_part[i] lies within distance of points[i]."""
    i = wp.tid()
    p = points[i]
    r = wp.vec3(distance, distance, distance)
    query = wp.mesh_query_aabb(mesh, p - r, p + r)
    fi = int(0)
    d2 = distance * distance
    hit = int(0)
    while wp.mesh_query_aabb_next(query, fi):
        if hit == 0 and face_part[fi] != point_part[i]:
            a = verts[faces[fi, 0]]
            b = verts[faces[fi, 1]]
            c = verts[faces[fi, 2]]
            if proximity_point_triangle_dist2(p, a, b, c) <= d2:
                hit = 1
    near[i] = hit


@wp.kernel
def proximity_dominant_vertex_kernel(mesh: wp.uint64, faces: wp.array2d(dtype=wp.int32),
                                     points: wp.array(dtype=wp.vec3), dominant: wp.array(dtype=wp.int32)):
    """dominant[i] = the vertex of the face nearest to points[i] with the largest barycentric weight
    at the nearest surface point (the vertex whose BDF region holds it), -1 for an empty mesh."""
    i = wp.tid()
    q = wp.mesh_query_point_no_sign(mesh, points[i], 1.0e30)
    dominant[i] = -1
    if q.result:
        w = wp.vec3(q.u, q.v, 1.0 - q.u - q.v)
        k = int(0)
        if w[1] > w[k]:
            k = 1
        if w[2] > w[k]:
            k = 2
        dominant[i] = faces[q.face, k]


@wp.kernel
def proximity_closest_point_kernel(mesh: wp.uint64, points: wp.array(dtype=wp.vec3), max_dist: float,
                                   closest: wp.array(dtype=wp.vec3), dist: wp.array(dtype=float),
                                   face: wp.array(dtype=wp.int32)):
    """closest[i] = the mesh's surface point nearest to points[i], dist[i] its distance and face[i] its
    face, when one lies within max_dist; else closest[i] = points[i], dist[i] = -1 and face[i] = -1."""
    i = wp.tid()
    p = points[i]
    q = wp.mesh_query_point_no_sign(mesh, p, max_dist)
    closest[i] = p
    dist[i] = -1.0
    face[i] = -1
    if q.result:
        c = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        closest[i] = c
        dist[i] = wp.length(c - p)
        face[i] = q.face
