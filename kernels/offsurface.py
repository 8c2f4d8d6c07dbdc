"""Off-surface faces: drop output faces that leave the band of surface voxels.

Why: where separate parts of a mesh cross or touch (game assets, most of Quaternius'), the DC
surface joins them, the vertex regions of one part reach into the other, and faces.py emits
triangles between vertices of different parts. Those triangles span empty space. A true face
lies on the surface, and every point of the surface lies in a voxel of the grid, so a face
whose points are not all within one voxel (3x3x3 neighbourhood) of a grid voxel is wrong
(measured at 512^3: 337 of the 678 wrong triangles of quat_spaceship_Bob and 36 of the 42 of
kenney_plat_flag fail the test, and none of the correct triangles of Bob, cow, flag, House1 do,
also under noise sigma 0.05).

The test samples each triangle on a barycentric lattice of spacing at most one voxel
(``m = ceil(longest edge / voxel)`` steps an edge, capped at ``MAX_STEPS``). It is load-balanced
as count -> scan -> write: one thread per lattice row ``(triangle, u)``, which walks the row's
``m - u + 1`` samples and stops at the first one off the surface. A quad is tested as its two
triangles ``(0, 1, 2), (0, 2, 3)``, read in place (lattice triangles: the nt triangles, then two
per quad).
"""
from __future__ import annotations

import warp as wp

from .faces import faces_compact_rows_kernel
from .launch import launch
from .primitives import exclusive_total, exclusive_totals, frame_arrays
from .sparse_hash import KeyTable, find_segment, key_table, table_find_voxel

# no FMA contraction, so CUDA rounds as the CPU backend does (the same mesh on both), and no
# adjoints (forward-only kernels), which halves compile time
wp.set_module_options({"fuse_fp": False, "enable_backward": False})

MAX_STEPS = 1024     # lattice steps an edge: spacing <= 1.7 voxels up to R = 1024 (edges <= R sqrt(3))


@wp.func
def near_surface_voxel(keys: wp.array(dtype=wp.int64), table: KeyTable, resolution: int, p: wp.vec3,
                       off: int) -> wp.vec3i:
    """A grid voxel among the one holding ``p`` (voxel units of its sample, whose lattice block
    starts at ``off``) and its 26 neighbours, the holder first, in the sample's indices;
    (-2, -2, -2) when there is none (p is off the surface). Lookups by the grid's key table."""
    i = int(wp.floor(p[0]))
    j = int(wp.floor(p[1]))
    k = int(wp.floor(p[2]))
    if table_find_voxel(keys, table, wp.int32(i + off), wp.int32(j + off), wp.int32(k + off),
                        wp.int32(resolution)) >= 0:
        return wp.vec3i(i, j, k)
    for di in range(-1, 2):
        for dj in range(-1, 2):
            for dk in range(-1, 2):
                if table_find_voxel(keys, table, wp.int32(i + di + off), wp.int32(j + dj + off),
                                    wp.int32(k + dk + off), wp.int32(resolution)) >= 0:
                    return wp.vec3i(i + di, j + dj, k + dk)
    return wp.vec3i(-2, -2, -2)


@wp.func
def beside(p: wp.vec3, q: wp.vec3i) -> int:
    """1 when grid voxel q is the voxel holding p or one of its 26 neighbours."""
    if wp.abs(int(wp.floor(p[0])) - q[0]) > 1 or wp.abs(int(wp.floor(p[1])) - q[1]) > 1:
        return 0
    if wp.abs(int(wp.floor(p[2])) - q[2]) > 1:
        return 0
    return 1


@wp.func
def to_voxels(pos: wp.array(dtype=wp.vec3), v: int, lo: wp.vec3, h: wp.vec3) -> wp.vec3:
    p = pos[v]
    return wp.vec3((p[0] - lo[0]) / h[0], (p[1] - lo[1]) / h[1], (p[2] - lo[2]) / h[2])


@wp.func
def lattice_steps(a: wp.vec3, b: wp.vec3, c: wp.vec3) -> int:
    longest = wp.max(wp.max(wp.length(b - a), wp.length(c - b)), wp.length(a - c))
    return wp.clamp(int(wp.ceil(longest)), 1, MAX_STEPS)


@wp.func
def lattice_face(nt: int, t: int) -> int:
    """Output face of lattice triangle t: triangles 0..nt-1 first, then two per quad."""
    if t < nt:
        return t
    return nt + (t - nt) // 2


@wp.func
def lattice_corner(tris: wp.array2d(dtype=wp.int32), nt: int, quads: wp.array2d(dtype=wp.int32), t: int,
                   i: int) -> int:
    """Vertex i of lattice triangle t; quad q gives (0, 1, 2) and (0, 2, 3)."""
    if t < nt:
        return tris[t, i]
    q = (t - nt) // 2
    if i == 0:
        return quads[q, 0]
    return quads[q, i + (t - nt) % 2]


@wp.func
def lattice_sample(tris: wp.array2d(dtype=wp.int32), nt: int, quads: wp.array2d(dtype=wp.int32), t: int,
                   vertex_sample: wp.array(dtype=wp.int32), batched: int) -> int:
    """The sample of lattice triangle t (its first corner's; 0 for a single grid)."""
    if batched == 0:
        return 0
    return vertex_sample[lattice_corner(tris, nt, quads, t, 0)]


@wp.func
def lattice_points(tris: wp.array2d(dtype=wp.int32), nt: int, quads: wp.array2d(dtype=wp.int32), t: int,
                   pos: wp.array(dtype=wp.vec3), lo: wp.vec3, h: wp.vec3) -> wp.mat33:
    """Rows: the three corners of lattice triangle t in voxel units (of the frame lo, h)."""
    a = to_voxels(pos, lattice_corner(tris, nt, quads, t, 0), lo, h)
    b = to_voxels(pos, lattice_corner(tris, nt, quads, t, 1), lo, h)
    c = to_voxels(pos, lattice_corner(tris, nt, quads, t, 2), lo, h)
    return wp.mat33(a[0], a[1], a[2], b[0], b[1], b[2], c[0], c[1], c[2])


@wp.kernel
def offsurface_rows_kernel(tris: wp.array2d(dtype=wp.int32), nt: int, quads: wp.array2d(dtype=wp.int32),
                           pos: wp.array(dtype=wp.vec3), lo_of: wp.array(dtype=wp.vec3), h_of: wp.array(dtype=wp.vec3),
                           vertex_sample: wp.array(dtype=wp.int32), batched: int, rows: wp.array(dtype=wp.int32)):
    """rows[t] = lattice rows of lattice triangle t (m + 1)."""
    t = wp.tid()
    b = lattice_sample(tris, nt, quads, t, vertex_sample, batched)
    p = lattice_points(tris, nt, quads, t, pos, lo_of[b], h_of[b])
    rows[t] = lattice_steps(p[0], p[1], p[2]) + 1


@wp.kernel
def offsurface_test_kernel(tris: wp.array2d(dtype=wp.int32), nt: int, quads: wp.array2d(dtype=wp.int32), ntri: int,
                           row_offsets: wp.array(dtype=wp.int32), pos: wp.array(dtype=wp.vec3),
                           lo_of: wp.array(dtype=wp.vec3), h_of: wp.array(dtype=wp.vec3),
                           vertex_sample: wp.array(dtype=wp.int32), batched: int, stride: int,
                           keys: wp.array(dtype=wp.int64), table: KeyTable, resolution: int,
                           off: wp.array(dtype=wp.int32)):
    """Thread r = lattice row u of lattice triangle t; off[face] = 1 at its first sample off the surface."""
    r = wp.tid()
    t = find_segment(row_offsets, ntri, r)
    fid = lattice_face(nt, t)
    if off[fid] != 0:     # another row already failed (a benign race: it only saves work)
        return
    sb = lattice_sample(tris, nt, quads, t, vertex_sample, batched)
    p = lattice_points(tris, nt, quads, t, pos, lo_of[sb], h_of[sb])
    block = sb * stride
    a = p[0]
    b = p[1]
    c = p[2]
    m = lattice_steps(a, b, c)
    u = r - row_offsets[t]
    inv = 1.0 / float(m)
    # consecutive samples are at most ~a voxel apart: a grid voxel found for one is usually beside
    # the next too, which then needs no search (same answer, ~1 search per few samples)
    found = wp.vec3i(-2, -2, -2)
    for v in range(m - u + 1):
        x = a + (b - a) * (float(u) * inv) + (c - a) * (float(v) * inv)
        if found[0] != -2 and beside(x, found) == 1:
            continue
        found = near_surface_voxel(keys, table, resolution, x, block)
        if found[0] == -2:
            off[fid] = 1
            return


@wp.kernel
def offsurface_keep_kernel(off: wp.array(dtype=wp.int32), keep: wp.array(dtype=wp.int32)):
    i = wp.tid()
    keep[i] = 1 - off[i]


def off_surface_flags(tris, nt: int, quads, nquads: int, pos, keys, nkeys: int, resolution: int, lo, h,
                      vertex_sample=None, stride: int = 0, table=None):
    """Per output face (triangles, then quads): 1 when a lattice sample has no grid voxel within
    one voxel. ``pos`` (V,) vec3 world; ``keys`` the grid's sorted voxel keys; ``lo``, ``h``
    (wp.vec3) its origin and voxel size. For a union of grids (primitives.frame_of_index):
    ``lo``, ``h`` (B,) vec3 arrays, ``vertex_sample`` (V,) int32 each vertex's sample, ``stride``.
    ``table``: the keys' ``sparse_hash.key_table`` when the caller has it (else built here).

    Returns:
        wp.array (max(nt + nquads, 1),) int32.
    """
    dev = tris.device
    ntri = nt + 2 * nquads
    off = wp.zeros(max(nt + nquads, 1), dtype=wp.int32, device=dev)
    if ntri == 0:
        return off
    lo_of, h_of = frame_arrays(lo, h, dev)
    batched = int(vertex_sample is not None)
    if vertex_sample is None:
        vertex_sample = off     # unread (batched 0): any int32 array
    rows = wp.empty(ntri, dtype=wp.int32, device=dev)
    row_offsets = wp.empty(ntri, dtype=wp.int32, device=dev)
    launch(offsurface_rows_kernel, ntri, [tris, nt, quads, pos, lo_of, h_of, vertex_sample, batched, rows], device=dev)
    if table is None:       # ~1 probe a lookup instead of a ~20-step binary search
        table = key_table(keys, nkeys)
    total = exclusive_total(rows, row_offsets, ntri)
    launch(offsurface_test_kernel, total, [tris, nt, quads, ntri, row_offsets, pos, lo_of, h_of, vertex_sample,
                                           batched, stride, keys, table, resolution, off], device=dev)
    return off


def drop_off_surface(tris, nt: int, quads, nquads: int, pos, keys, nkeys: int, resolution: int, lo, h,
                     vertex_sample=None, stride: int = 0, table=None):
    """Remove the off-surface faces (see the module docstring); arguments as :func:`off_surface_flags`.

    Returns:
        (tris (T', 3) int32, T', quads (Q', 4) int32, Q', number of faces dropped).
    """
    dev = tris.device
    nf = nt + nquads
    if nf == 0:
        return tris, nt, quads, nquads, 0
    off = off_surface_flags(tris, nt, quads, nquads, pos, keys, nkeys, resolution, lo, h, vertex_sample, stride,
                            table)
    keep = wp.empty(nf, dtype=wp.int32, device=dev)
    offsets = wp.empty(nf, dtype=wp.int32, device=dev)
    launch(offsurface_keep_kernel, nf, [off, keep], device=dev)
    # the kept total and the kept triangles (the scan at the first quad) in one read
    (total,), at_quads = exclusive_totals((keep, offsets, nf), extra=[(offsets, nt, 1)] if nquads else ())
    if total == nf:
        return tris, nt, quads, nquads, 0
    nt2 = int(at_quads[0]) if nquads else total
    nq2 = total - nt2
    out_t = wp.empty((max(nt2, 1), 3), dtype=wp.int32, device=dev)
    out_q = wp.empty((max(nq2, 1), 4), dtype=wp.int32, device=dev)
    if nt:
        launch(faces_compact_rows_kernel, nt, [tris, keep, offsets, 0, 0, out_t], device=dev)
    if nquads:
        launch(faces_compact_rows_kernel, nquads, [quads, keep, offsets, nt, 0, out_q], device=dev)
    return out_t, nt2, out_q, nq2, nf - total
