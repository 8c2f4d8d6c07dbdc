"""Split weights (docs/encoding.md §6): per-voxel weights whose products pick each DC quad's diagonal.

Each quad prefers the diagonal whose midpoint lies closer to the input surface (BVH closest
point). Integer votes then nudge the four corner weights of every quad that picks wrongly;
integer atomics are order-independent, so the result is deterministic on every device.
"""
import warp as wp

# float64 predicates must round the same way on CPU and CUDA: no FMA contraction
# forward-only kernels: no adjoints to generate, which halves compile time
wp.set_module_options({"fuse_fp": False, "enable_backward": False})



@wp.kernel
def split_preference_kernel(quads: wp.array(dtype=wp.vec4i), coords: wp.array2d(dtype=wp.int32),
                            dual: wp.array2d(dtype=wp.float32), resolution: int, hs: wp.array(dtype=wp.vec3f),
                            bvh: wp.array(dtype=wp.uint64), max_dists: wp.array(dtype=wp.float32),
                            ties: wp.array(dtype=wp.float32), preference: wp.array(dtype=wp.int32)):
    """Preferred diagonal of each DC quad (+1: 0-2, -1: 1-3, 0: no preference).

    ``coords`` are batch coordinates (mesh m's x is offset by m*R); per-mesh voxel size, BVH,
    query radius and tie tolerance come from ``hs``, ``bvh``, ``max_dists``, ``ties``.
    """
    u = wp.tid()
    q = quads[u]
    mi = coords[q[0], 0] // resolution
    h = hs[mi]
    mesh = bvh[mi]
    max_dist = max_dists[mi]
    tie = ties[mi]
    x0 = mi * resolution
    m02 = wp.vec3f()
    m13 = wp.vec3f()
    for k in range(4):
        vi = q[k]
        p = wp.cw_mul(wp.vec3f(float(coords[vi, 0] - x0) + dual[vi, 0], float(coords[vi, 1]) + dual[vi, 1],
                               float(coords[vi, 2]) + dual[vi, 2]), h)
        if k == 0 or k == 2:
            m02 += 0.5 * p
        else:
            m13 += 0.5 * p
    big = 1.0e30
    # diagonal midpoints lie within ~2 voxels of the surface; a bounded query keeps the BVH walk short
    r02 = wp.mesh_query_point_no_sign(mesh, m02, max_dist)
    r13 = wp.mesh_query_point_no_sign(mesh, m13, max_dist)
    d02 = big
    d13 = big
    if r02.result:
        d02 = wp.length(wp.mesh_eval_position(mesh, r02.face, r02.u, r02.v) - m02)
    if r13.result:
        d13 = wp.length(wp.mesh_eval_position(mesh, r13.face, r13.u, r13.v) - m13)
    # near-ties (flat regions) carry no preference: float noise would decide them
    pref = int(0)
    if d02 < d13 - tie:
        pref = 1
    elif d13 < d02 - tie:
        pref = -1
    preference[u] = pref


@wp.func
def quad_choice(votes: wp.array(dtype=wp.int32), q: wp.vec4i) -> int:
    """+1 when decode_dc takes diagonal 0-2 (w0*w2 > w1*w3), else -1."""
    s02 = votes[q[0]] + votes[q[2]]
    s13 = votes[q[1]] + votes[q[3]]
    return wp.where(s02 > s13, 1, -1)


@wp.kernel
def split_vote_kernel(quads: wp.array(dtype=wp.vec4i), preference: wp.array(dtype=wp.int32),
                      votes: wp.array(dtype=wp.int32), next_votes: wp.array(dtype=wp.int32)):
    """One voting round: wrong quads push their preferred corners up and the others down."""
    u = wp.tid()
    pref = preference[u]
    q = quads[u]
    if pref != 0 and quad_choice(votes, q) != pref:
        wp.atomic_add(next_votes, q[0], pref)
        wp.atomic_add(next_votes, q[2], pref)
        wp.atomic_add(next_votes, q[1], -pref)
        wp.atomic_add(next_votes, q[3], -pref)


@wp.kernel
def split_agreement_kernel(quads: wp.array(dtype=wp.vec4i), preference: wp.array(dtype=wp.int32),
                           votes: wp.array(dtype=wp.int32), coords: wp.array2d(dtype=wp.int32), resolution: int,
                           agree: wp.array(dtype=wp.int32)):
    """Count each mesh's quads whose final diagonal is their preference (ties count as agreeing)."""
    u = wp.tid()
    pref = preference[u]
    q = quads[u]
    if pref == 0 or quad_choice(votes, q) == pref:
        wp.atomic_add(agree, coords[q[0], 0] // resolution, 1)


@wp.kernel
def split_write_kernel(votes: wp.array(dtype=wp.int32), split: wp.array2d(dtype=wp.float32)):
    """split = 2^(votes / 4): positive, and products compare like vote sums."""
    v = wp.tid()
    split[v, 0] = wp.pow(2.0, float(votes[v]) * 0.25)
