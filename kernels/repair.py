"""Decoder stage 0: restore the crossings a prediction dropped (lattice-face parity).

A closed surface crosses the boundary of every lattice face an even number of times, so an
exact grid has an even number of intersected edges on each face, except where the surface has
a boundary or crosses one grid edge twice. A model that misses one intersected flag leaves the
four lattice faces around that edge odd, and a one-quad hole in the DC surface that the flood
fill has to route around. This stage puts such an edge back when all four of its faces are odd
and its four voxels are in the grid, with the mean BDF of the intersected edges on those faces.

Edges are ``(axis a, lattice start s)``, the segment s -> s + e_a; the voxel that owns it in the
grid layout (its ``intersected[., a]`` flag, the edge at its max corner) is ``s - 1 + e_a``, and
its four voxels are the owner plus 0/1 steps along the two other axes. Faces are ``(normal n,
min corner q)``; the edge lies on faces (n, s) and (n, s - e_p) for each axis p != a, n the third.

count -> sort -> runs: every intersected edge writes its 4 face keys, a radix sort groups them,
runs of odd length are the odd faces. Each candidate edge is examined by one thread only (from
its first face), so the writes need no atomics and the result is deterministic.
"""
import warp as wp

from .launch import launch
from .primitives import exclusive_total
from .sparse_hash import find_key, find_voxel, sort_pairs

# no FMA contraction, so CUDA rounds as the CPU backend does (the same mesh on both), and no
# adjoints (forward-only kernels), which halves compile time
wp.set_module_options({"fuse_fp": False, "enable_backward": False})

@wp.func
def face_key(n: int, qx: int, qy: int, qz: int, m: int) -> wp.int64:
    """Face (normal n, min corner q) as the mixed-radix number (((3 b + n) m + x) m + y) m + z, where
    m = R + 2 is one grid's lattice stride, b = (qx + 1) // m its sample's block on a batch's lattice
    (0 for one grid; kernels/primitives.frame_of_index) and (x, y, z) = q + 1 - b m, each in [0, m):
    non-negative, ordered by sample, then normal, and below 3 B m^3 < 2^62 for every resolution and
    batch the decoder allows. Sample-major, so a batch's keys need the bits of its sample count plus
    one grid's, not those of the batch's whole lattice (B^3 m^3)."""
    mm = wp.int64(m)
    b = (qx + 1) // m
    o = b * m
    return (((wp.int64(3 * b + n) * mm + wp.int64(qx + 1 - o)) * mm + wp.int64(qy + 1 - o)) * mm
            + wp.int64(qz + 1 - o))


@wp.func
def face_normal(key: wp.int64, m: int) -> int:
    """The normal axis of a face key."""
    mm = wp.int64(m)
    return int((key // (mm * mm * mm)) % wp.int64(3))


@wp.func
def face_corner(key: wp.int64, axis: int, m: int) -> int:
    """One axis of a face key's min corner (on the lattice the key's sample lies on)."""
    mm = wp.int64(m)
    d = wp.int64(1)
    for _ in range(2 - axis):
        d = d * mm
    b = int(key // (wp.int64(3) * mm * mm * mm))
    return int((key // d) % mm) - 1 + b * m


@wp.func
def unit(axis: int, p: int) -> int:
    """Component ``p`` of the unit vector along ``axis``."""
    return wp.where(axis == p, 1, 0)


@wp.func
def other_axes(a: int) -> wp.vec2i:
    """The two axes other than ``a``, in increasing order."""
    if a == 0:
        return wp.vec2i(1, 2)
    if a == 1:
        return wp.vec2i(0, 2)
    return wp.vec2i(0, 1)


@wp.func
def edge_face(a: int, s: wp.vec3i, k: int, m: int) -> wp.int64:
    """Face ``k`` (0..3) of edge (a, s): for p = other_axes(a)[k // 2], face (3 - a - p, s - (k % 2) e_p)."""
    p = other_axes(a)[k // 2]
    d = k % 2
    return face_key(3 - a - p, s[0] - d * unit(p, 0), s[1] - d * unit(p, 1), s[2] - d * unit(p, 2), m)


@wp.func
def edge_flag(keys: wp.array(dtype=wp.int64), n: int, intersected: wp.array2d(dtype=wp.bool),
              a: int, s: wp.vec3i, resolution: int) -> int:
    """Row of the voxel owning edge (a, s) when that edge is intersected, else -1."""
    v = find_voxel(keys, n, s[0] - 1 + unit(a, 0), s[1] - 1 + unit(a, 1), s[2] - 1 + unit(a, 2), resolution)
    if v >= 0:
        if intersected[v, a]:
            return v
    return -1


@wp.kernel
def repair_face_keys_kernel(coords: wp.array2d(dtype=wp.int32), slots: wp.array(dtype=wp.int64), m: int,
                            face_keys: wp.array(dtype=wp.int64)):
    """The 4 face keys of each intersected edge (slot = 3 * voxel row + axis)."""
    t = wp.tid()
    slot = slots[t]
    v = int(slot // wp.int64(3))
    a = int(slot % wp.int64(3))
    s = wp.vec3i(coords[v, 0] + 1 - unit(a, 0), coords[v, 1] + 1 - unit(a, 1), coords[v, 2] + 1 - unit(a, 2))
    for k in range(4):
        face_keys[4 * t + k] = edge_face(a, s, k, m)


@wp.kernel
def repair_odd_runs_kernel(keys: wp.array(dtype=wp.int64), n: int, odd: wp.array(dtype=wp.int32)):
    """Over the n sorted face keys: odd[i] = 1 where the run of a face whose edges are odd in
    number starts (runs measured on the keys: no unique count to read first)."""
    i = wp.tid()
    odd[i] = 0
    k = keys[i]
    if i > 0:
        if keys[i - 1] == k:
            return
    j = i + 1
    while j < n:
        if keys[j] != k:
            break
        j += 1
    odd[i] = (j - i) % 2


@wp.kernel
def repair_odd_write_kernel(faces: wp.array(dtype=wp.int64), odd: wp.array(dtype=wp.int32),
                            offsets: wp.array(dtype=wp.int32), odd_faces: wp.array(dtype=wp.int64)):
    """Compact the odd faces (sorted order kept; ``odd``: flags on the sorted keys ``faces``)."""
    u = wp.tid()
    if odd[u] == 1:
        odd_faces[offsets[u]] = faces[u]


@wp.kernel
def repair_restore_kernel(odd_faces: wp.array(dtype=wp.int64), n_odd: int, keys: wp.array(dtype=wp.int64),
                          n_vox: int, resolution: int, m: int, intersected: wp.array2d(dtype=wp.bool),
                          bdf: wp.array2d(dtype=wp.float32), out_intersected: wp.array2d(dtype=wp.bool),
                          out_bdf: wp.array2d(dtype=wp.float32), restored: wp.array(dtype=wp.int32)):
    """Each odd face examines the two edges that start at its min corner; an edge is handled
    from its face 0 only (so by one thread) and restored when its 4 faces are odd, it is not
    intersected and its 4 voxels exist. Reads the input flags, writes the copies."""
    u = wp.tid()
    key = odd_faces[u]
    n = face_normal(key, m)
    q = wp.vec3i(face_corner(key, 0, m), face_corner(key, 1, m), face_corner(key, 2, m))
    inplane = other_axes(n)
    for j in range(2):
        a = inplane[j]
        if edge_face(a, q, 0, m) != key:
            continue
        all_odd = int(1)
        for k in range(1, 4):
            if find_key(odd_faces, n_odd, edge_face(a, q, k, m)) < 0:
                all_odd = 0
        if all_odd == 0:
            continue
        if edge_flag(keys, n_vox, intersected, a, q, resolution) >= 0:
            continue
        pq = other_axes(a)
        ox = q[0] - 1 + unit(a, 0)
        oy = q[1] - 1 + unit(a, 1)
        oz = q[2] - 1 + unit(a, 2)
        owner = int(-1)
        present = int(1)
        for d in range(4):
            d1 = d % 2
            d2 = d // 2
            r = find_voxel(keys, n_vox, ox + d1 * unit(pq[0], 0) + d2 * unit(pq[1], 0),
                           oy + d1 * unit(pq[0], 1) + d2 * unit(pq[1], 1),
                           oz + d1 * unit(pq[0], 2) + d2 * unit(pq[1], 2), resolution)
            if r < 0:
                present = 0
            if d == 0:
                owner = r
        if present == 0:
            continue
        # BDF: the mean over the intersected edges of the 4 faces (the other 3 edges of each)
        total = float(0.0)
        count = int(0)
        for k in range(4):
            fk = edge_face(a, q, k, m)
            fn = face_normal(fk, m)
            c = wp.vec3i(face_corner(fk, 0, m), face_corner(fk, 1, m), face_corner(fk, 2, m))
            ax = other_axes(fn)
            for e in range(4):
                ea = ax[e // 2]
                shift_axis = ax[1 - e // 2]
                step = e % 2
                st = wp.vec3i(c[0] + step * unit(shift_axis, 0), c[1] + step * unit(shift_axis, 1),
                              c[2] + step * unit(shift_axis, 2))
                if ea == a and st[0] == q[0] and st[1] == q[1] and st[2] == q[2]:
                    continue
                r = edge_flag(keys, n_vox, intersected, ea, st, resolution)
                if r >= 0:
                    total += bdf[r, ea]
                    count += 1
        out_intersected[owner, a] = True
        out_bdf[owner, a] = wp.where(count > 0, total / float(wp.max(count, 1)), 0.5)
        wp.atomic_add(restored, 0, 1)


def restore_dropped_crossings(coords, keys, n_vox: int, intersected, bdf, resolution: int, slots, read: bool = True,
                              stride: int = 0, samples: int = 1):
    """Restore intersected edges whose 4 lattice faces are odd (module docstring).

    Args:
        coords: (N, 3) int32 voxel coords; keys: their sorted voxel keys (N,) int64.
        resolution: the lattice of ``coords`` and ``keys``; stride, samples: a batch's lattice
            (decode_batch: ``samples`` grids, one every ``stride`` voxels), 0 for one grid.
        intersected: (N, 3) bool, bdf: (N, 3) float32: the grid's flags and values (read only).
        slots: (E,) int64, ``3 * row + axis`` of every intersected edge.

    Returns:
        ``(intersected, bdf, restored)``: new (N, 3) arrays with the restored edges set (the inputs
        themselves when nothing was restored) and the host count of restored edges. Without
        ``read``, where an odd face was found, the count stays a (1,) int32 device array (for the
        caller to read with its own counts) and the arrays are the new ones even if none was
        restored (the same values).
    """
    device = coords.device
    ne = int(slots.shape[0])
    if ne == 0 or n_vox == 0:
        return intersected, bdf, 0
    m = stride if stride else resolution + 2      # one grid's face lattice
    fkeys = wp.empty(8 * ne, dtype=wp.int64, device=device)
    launch(repair_face_keys_kernel, ne, [coords, slots, m, fkeys], device=device)
    vals = wp.empty(8 * ne, dtype=wp.int32, device=device)
    sort_pairs(fkeys, vals, 4 * ne, int(3 * max(samples, 1) * m ** 3 - 1).bit_length())
    odd = wp.empty(4 * ne, dtype=wp.int32, device=device)
    launch(repair_odd_runs_kernel, 4 * ne, [fkeys, 4 * ne, odd], device=device)
    offsets = wp.empty(4 * ne, dtype=wp.int32, device=device)
    n_odd = exclusive_total(odd, offsets, 4 * ne)
    if n_odd == 0:
        return intersected, bdf, 0
    odd_faces = wp.empty(n_odd, dtype=wp.int64, device=device)
    launch(repair_odd_write_kernel, 4 * ne, [fkeys, odd, offsets, odd_faces], device=device)
    out_i = wp.clone(intersected)
    out_b = wp.clone(bdf)
    restored = wp.zeros(1, dtype=wp.int32, device=device)
    launch(repair_restore_kernel, n_odd,
           [odd_faces, n_odd, keys, n_vox, resolution, m, intersected, bdf, out_i, out_b, restored], device=device)
    if not read:
        return out_i, out_b, restored
    count = int(restored.numpy()[0])
    if count == 0:
        return intersected, bdf, 0
    return out_i, out_b, count
