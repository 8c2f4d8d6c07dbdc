"""Kernel maps for sparse convolution: neighbour tables, stride-2 parents and children.

A batched sparse structure is a list of voxels ``[b, i, j, k]`` (int32) sorted by the 64-bit key
``((b * R + i) * R + j) * R + k``, which is the order ``bdf_warp.data.collate`` already gives
(samples one after another, each lexicographic). Lookups are binary searches in those keys
(``sparse_hash``), so every map here is deterministic on every device.

Maps (all int32, -1 where a voxel is missing):

- submanifold ``(N, K^3)``: row ``t``, column ``(dx+r) K^2 + (dy+r) K + (dz+r)`` holds the index
  of voxel ``t + (dx, dy, dz)`` (``K = 2r + 1``), the layout of a dense ``conv3d`` weight;
- stride-2 down-sampling: the parents ``[b, i >> 1, j >> 1, k >> 1]`` (sorted), each child's
  parent ``(N,)`` and each parent's children ``(P, 8)`` by octant ``(i & 1) 4 + (j & 1) 2 + (k & 1)``;
- up-sampling onto a given finer structure: each fine voxel's parent in a coarse one ``(N,)``.
"""
import warp as wp

from .sparse_hash import find_key, find_key_near, sort_pairs, unique_sorted

wp.set_module_options({"fuse_fp": False, "enable_backward": False})


@wp.func
def batched_key(b: wp.int32, i: wp.int32, j: wp.int32, k: wp.int32, R: wp.int64) -> wp.int64:
    """The sort key of voxel (b, i, j, k) in a structure of R voxels per axis."""
    return ((wp.int64(b) * R + wp.int64(i)) * R + wp.int64(j)) * R + wp.int64(k)


@wp.kernel
def kmap_keys_kernel(coords: wp.array2d(dtype=wp.int32), R: wp.int64, keys: wp.array(dtype=wp.int64)):
    """Key of every voxel row ``[b, i, j, k]``."""
    t = wp.tid()
    keys[t] = batched_key(coords[t, 0], coords[t, 1], coords[t, 2], coords[t, 3], R)


@wp.kernel
def kmap_order_violations_kernel(keys: wp.array(dtype=wp.int64), bad: wp.array(dtype=wp.int32)):
    """Count the places where the keys do not strictly increase (unsorted or duplicate voxels)."""
    t = wp.tid()
    if keys[t] >= keys[t + 1]:
        wp.atomic_add(bad, 0, 1)


@wp.kernel
def kmap_submanifold_kernel(coords: wp.array2d(dtype=wp.int32), keys: wp.array(dtype=wp.int64), n: int,
                            R: wp.int32, radius: wp.int32, table: wp.array2d(dtype=wp.int32)):
    """table[t, o] = index of the voxel at offset o of voxel t, or -1 (2D launch over (N, K^3))."""
    t, o = wp.tid()
    size = 2 * radius + 1
    dx = o // (size * size) - radius
    dy = (o // size) % size - radius
    dz = o % size - radius
    i = coords[t, 1] + dx
    j = coords[t, 2] + dy
    k = coords[t, 3] + dz
    found = int(-1)
    if i >= 0 and j >= 0 and k >= 0 and i < R and j < R and k < R:
        # neighbours sit close to t in the sorted keys: search out from t
        found = find_key_near(keys, n, batched_key(coords[t, 0], i, j, k, wp.int64(R)), t)
    table[t, o] = wp.int32(found)


@wp.kernel
def kmap_parent_keys_kernel(coords: wp.array2d(dtype=wp.int32), R_parent: wp.int64,
                            keys: wp.array(dtype=wp.int64), index: wp.array(dtype=wp.int32)):
    """Key of each child's parent [b, i >> 1, j >> 1, k >> 1], paired with the child's index."""
    t = wp.tid()
    keys[t] = batched_key(coords[t, 0], coords[t, 1] >> 1, coords[t, 2] >> 1, coords[t, 3] >> 1, R_parent)
    index[t] = t


@wp.kernel
def kmap_children_kernel(coords: wp.array2d(dtype=wp.int32), child_index: wp.array(dtype=wp.int32),
                         run_start: wp.array(dtype=wp.int32), unique_keys: wp.array(dtype=wp.int64),
                         R_parent: wp.int64, parent_of: wp.array(dtype=wp.int32),
                         children: wp.array2d(dtype=wp.int32), parent_coords: wp.array2d(dtype=wp.int32)):
    """Per parent u: its coords, and its children by octant (run u of the sorted parent keys)."""
    u = wp.tid()
    key = unique_keys[u]
    k = wp.int32(key % R_parent)
    rest = key // R_parent
    j = wp.int32(rest % R_parent)
    rest = rest // R_parent
    i = wp.int32(rest % R_parent)
    parent_coords[u, 0] = wp.int32(rest // R_parent)
    parent_coords[u, 1] = i
    parent_coords[u, 2] = j
    parent_coords[u, 3] = k
    for p in range(run_start[u], run_start[u + 1]):
        c = child_index[p]
        parent_of[c] = wp.int32(u)
        octant = (coords[c, 1] & 1) * 4 + (coords[c, 2] & 1) * 2 + (coords[c, 3] & 1)
        children[u, octant] = c


@wp.kernel
def kmap_parent_lookup_kernel(coords: wp.array2d(dtype=wp.int32), coarse_keys: wp.array(dtype=wp.int64),
                              n_coarse: int, R_coarse: wp.int64, parent_of: wp.array(dtype=wp.int32)):
    """parent_of[t] = index of fine voxel t's parent in the sorted coarse keys, or -1."""
    t = wp.tid()
    key = batched_key(coords[t, 0], coords[t, 1] >> 1, coords[t, 2] >> 1, coords[t, 3] >> 1, R_coarse)
    parent_of[t] = wp.int32(find_key(coarse_keys, n_coarse, key))


def key_bits(batch_size: int, resolution: int) -> int:
    """Bits the keys of ``batch_size`` samples at ``resolution`` need (for the radix sort)."""
    top = int(batch_size) * int(resolution) ** 3
    return max(1, int(top - 1).bit_length())


def sort_parent_keys(keys: wp.array, index: wp.array, n: int, bits: int):
    """Sort (parent key, child index) pairs (both of room ``2 n``) and find the runs:
    ``(unique parent keys, run_start, n_parents)``; ``n_parents`` is a host int."""
    sort_pairs(keys, index, n, bits)
    return unique_sorted(keys, n)
