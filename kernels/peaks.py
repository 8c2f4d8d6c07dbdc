"""Vertex peaks: every welded vertex puts BDF = 1.0 on the edge whose crossing is nearest to it.

Candidates are the crossings of the vertex's own faces. The nearest one is found with a 64-bit
atomic min over (quantised distance << 32 | edge index), which is deterministic on every device.
"""
import warp as wp

from .primitives import LOW32

# float64 predicates must round the same way on CPU and CUDA: no FMA contraction
# forward-only kernels: no adjoints to generate, which halves compile time
wp.set_module_options({"fuse_fp": False, "enable_backward": False})

DIST_SCALE = 1048576.0     # 2^20: distances are kept to 1e-6 voxel
DIST_CLAMP = 2047.0        # so that the quantised distance fits in 31 bits
NO_PEAK = 9223372036854775807                  # host side (torch.full)
# Kernels need it typed: Warp >= 1.20 reads a bare Python int constant as int32 (-1 here).
NO_PEAK_KEY = wp.constant(wp.int64(NO_PEAK))


@wp.kernel
def peaks_candidates_kernel(cross_face: wp.array(dtype=wp.int32), cross_point: wp.array(dtype=wp.vec3d),
                            cross_edge: wp.array(dtype=wp.int32), faces: wp.array2d(dtype=wp.int32),
                            points: wp.array(dtype=wp.vec3f), weld: wp.array(dtype=wp.int32),
                            face_mesh: wp.array(dtype=wp.int32), inv_voxel: wp.array(dtype=wp.float64),
                            best: wp.array(dtype=wp.int64)):
    """Offer each crossing to the three (welded) vertices of its face (``inv_voxel`` per mesh)."""
    c = wp.tid()
    f = cross_face[c]
    p = cross_point[c]
    inv = inv_voxel[face_mesh[f]]
    for k in range(3):
        vid = faces[f, k]
        q = points[vid]
        d = wp.vec3d(wp.float64(q[0]), wp.float64(q[1]), wp.float64(q[2])) - p
        dist = wp.min(wp.length(d) * inv, wp.float64(DIST_CLAMP))
        key = (wp.int64(dist * wp.float64(DIST_SCALE)) << wp.int64(32)) | wp.int64(cross_edge[c])
        wp.atomic_min(best, weld[vid], key)


@wp.kernel
def peaks_count_kernel(best: wp.array(dtype=wp.int64), edge_votes: wp.array(dtype=wp.int32)):
    """How many welded vertices chose each edge."""
    w = wp.tid()
    key = best[w]
    if key != NO_PEAK_KEY:
        wp.atomic_add(edge_votes, wp.int32(key & LOW32), 1)


@wp.kernel
def peaks_write_kernel(best: wp.array(dtype=wp.int64), edge_votes: wp.array(dtype=wp.int32),
                       edge_voxel: wp.array(dtype=wp.int32), edge_axis: wp.array(dtype=wp.int32),
                       used: wp.array(dtype=wp.int32), weld_mesh: wp.array(dtype=wp.int32),
                       bdf: wp.array2d(dtype=wp.float32), counts: wp.array2d(dtype=wp.int32)):
    """Set the peaks; counts[m] = [lost, shared, unused] welded vertices of mesh m."""
    w = wp.tid()
    m = weld_mesh[w]
    if used[w] == 0:
        wp.atomic_add(counts, m, 2, 1)
        return
    key = best[w]
    if key == NO_PEAK_KEY:
        wp.atomic_add(counts, m, 0, 1)
        return
    u = wp.int32(key & LOW32)
    dist = wp.float64(key >> wp.int64(32)) / wp.float64(DIST_SCALE)
    if dist > wp.float64(1.0):
        wp.atomic_add(counts, m, 0, 1)
    if edge_votes[u] > 1:
        wp.atomic_add(counts, m, 1, 1)
    bdf[edge_voxel[u], edge_axis[u]] = wp.float32(1.0)
