"""Hermite data per edge: dedup crossings per grid edge, build the voxel set, write flags and BDF.

Crossings arrive sorted by edge key, so each edge's crossings are one run; one thread per
run picks the kept crossing deterministically (largest BDF, then smallest face index).
"""
import warp as wp

from .sparse_hash import voxel_key

# no FMA contraction, so CUDA rounds as the CPU backend does (the same mesh on both), and no
# adjoints (forward-only kernels), which halves compile time
wp.set_module_options({"fuse_fp": False, "enable_backward": False})


@wp.kernel
def hermite_pick_kernel(run_start: wp.array(dtype=wp.int32), order: wp.array(dtype=wp.int32),
                        cross_bdf: wp.array(dtype=wp.float32), cross_face: wp.array(dtype=wp.int32),
                        edge_kept: wp.array(dtype=wp.int32), edge_multi: wp.array(dtype=wp.int32),
                        cross_edge: wp.array(dtype=wp.int32)):
    """Per edge: the kept crossing, whether several faces cross it, and each crossing's edge."""
    u = wp.tid()
    first = run_start[u]
    last = run_start[u + 1]
    best = order[first]
    for p in range(first, last):
        c = order[p]
        cross_edge[c] = u
        better = cross_bdf[c] > cross_bdf[best] or (cross_bdf[c] == cross_bdf[best] and cross_face[c] < cross_face[best])
        if better:
            best = c
    edge_kept[u] = best
    edge_multi[u] = wp.where(last - first > 1, 1, 0)


@wp.kernel
def hermite_voxel_keys_kernel(edge_kept: wp.array(dtype=wp.int32), cross_voxel: wp.array(dtype=wp.vec3i),
                              cross_axis: wp.array(dtype=wp.int32), resolution: int, keys: wp.array(dtype=wp.int64)):
    """Linear keys ((i*R + j)*R + k) of the four voxels around each edge (its DC quad's corners).

    Linear keys need only 3*log2(R) bits, so the radix sort makes fewer passes than with
    packed 21-bit keys; ``hermite_pack_keys_kernel`` converts the unique ones afterwards.
    """
    u = wp.tid()
    c = edge_kept[u]
    v = cross_voxel[c]
    a = cross_axis[c]
    b = (a + 1) % 3
    cc = (a + 2) % 3
    for d in range(4):
        w = v
        w[b] = w[b] + (d & 1)
        w[cc] = w[cc] + (d >> 1)
        rr = wp.int64(resolution)
        keys[4 * u + d] = (wp.int64(w[0]) * rr + wp.int64(w[1])) * rr + wp.int64(w[2])


@wp.kernel
def hermite_pack_keys_kernel(linear: wp.array(dtype=wp.int64), resolution: int, keys: wp.array(dtype=wp.int64)):
    """Linear voxel keys -> sparse_hash's packed keys (same order)."""
    t = wp.tid()
    rr = wp.int64(resolution)
    lin = linear[t]
    k = lin % rr
    j = (lin // rr) % rr
    i = lin // (rr * rr)
    keys[t] = voxel_key(wp.int32(i), wp.int32(j), wp.int32(k))


@wp.kernel
def hermite_voxel_runs_kernel(run_start: wp.array(dtype=wp.int32), entries: wp.array(dtype=wp.int32),
                              quads: wp.array2d(dtype=wp.int32)):
    """Per voxel, its sorted (edge, corner) entries give every DC quad's corner indices.

    ``entries`` holds ``4 * edge + d`` (d: bit 0 = +b, bit 1 = +c) in voxel order; TRELLIS.2's
    corner order around the edge is d = 0, 2, 3, 1, so no binary search is needed anywhere.
    """
    vi = wp.tid()
    for p in range(run_start[vi], run_start[vi + 1]):
        e = entries[p]
        d = e & 3
        corner = int(0)
        if d == 2:
            corner = 1
        elif d == 3:
            corner = 2
        elif d == 1:
            corner = 3
        quads[e >> 2, corner] = wp.int32(vi)


@wp.kernel
def hermite_write_edges_kernel(edge_kept: wp.array(dtype=wp.int32), cross_axis: wp.array(dtype=wp.int32),
                               cross_bdf: wp.array(dtype=wp.float32), quads: wp.array2d(dtype=wp.int32),
                               intersected: wp.array2d(dtype=wp.bool), bdf: wp.array2d(dtype=wp.float32),
                               edge_voxel: wp.array(dtype=wp.int32), edge_axis: wp.array(dtype=wp.int32)):
    """Flag each edge on its owning voxel (quad corner 0) and store the kept crossing's BDF."""
    u = wp.tid()
    c = edge_kept[u]
    a = cross_axis[c]
    vi = quads[u, 0]
    intersected[vi, a] = True
    bdf[vi, a] = cross_bdf[c]
    edge_voxel[u] = vi
    edge_axis[u] = a
