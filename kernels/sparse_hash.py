"""Sparse voxel hashing: 64-bit coordinate keys, sort + unique, and binary-search lookup.

Warp has no hash map, so a sparse grid is a sorted array of 64-bit keys; lookups are
binary searches (O(log N), branch-light, deterministic on every device), or, for kernels that
look up at random many times a voxel, a hash table of indices into the sorted keys
(:func:`key_table`, the same answers).
"""
import warp as wp

from .launch import launch
from .primitives import last_sum

# no FMA contraction, so CUDA rounds as the CPU backend does (the same mesh on both), and no
# adjoints (forward-only kernels), which halves compile time
wp.set_module_options({"fuse_fp": False, "enable_backward": False})

AXIS_BITS = 21                      # 21 bits an axis: R <= 2_097_151
AXIS_MASK = (1 << AXIS_BITS) - 1
KEY_BITS = 3 * AXIS_BITS            # keys use bits [0, 63)
INVALID = -1


@wp.func
def voxel_key(i: wp.int32, j: wp.int32, k: wp.int32) -> wp.int64:
    """Pack voxel indices into one key whose integer order is lexicographic (i, j, k)."""
    return (wp.int64(i) << wp.int64(42)) | (wp.int64(j) << wp.int64(21)) | wp.int64(k)


@wp.func
def key_coord(key: wp.int64, axis: int) -> wp.int32:
    """Unpack one axis of a voxel key."""
    shift = wp.int64((2 - axis) * 21)
    return wp.int32((key >> shift) & wp.int64(2097151))


@wp.func
def find_key_between(keys: wp.array(dtype=wp.int64), n: int, key: wp.int64, lo: int, hi: int) -> int:
    """Index of ``key`` in the sorted ``keys[0:n]``, or -1, given that it can only lie in
    [lo, hi] (binary search for the first key >= ``key`` in [lo, hi))."""
    while lo < hi:
        mid = (lo + hi) // 2
        if keys[mid] < key:
            lo = mid + 1
        else:
            hi = mid
    if lo < n:
        if keys[lo] == key:
            return lo
    return -1


@wp.func
def find_key(keys: wp.array(dtype=wp.int64), n: int, key: wp.int64) -> int:
    """Index of ``key`` in the sorted ``keys[0:n]``, or -1."""
    return find_key_between(keys, n, key, 0, n)


@wp.func
def find_key_near(keys: wp.array(dtype=wp.int64), n: int, key: wp.int64, hint: int) -> int:
    """``find_key`` by galloping out from index ``hint`` (0 <= hint < n): O(log distance) and
    reads near the hint. Neighbours of voxel v sit close to v in the sorted keys (the z
    neighbours next to it), so lookups from v are cheaper and cache-friendlier this way."""
    lo = int(0)
    hi = n
    if keys[hint] == key:
        return hint
    if keys[hint] < key:
        # keys[lo - 1] < key; grow until keys[hi] >= key or hi reaches n
        lo = hint + 1
        step = int(1)
        hi = hint + 1
        while hi < n:
            if keys[hi] >= key:
                break
            lo = hi + 1
            step = step * 2
            hi = hint + step
        hi = wp.min(hi, n)
    else:
        # keys[hi] > key; grow down until keys[lo] <= key or lo passes 0
        hi = hint
        step = int(1)
        lo = hint - 1
        while lo >= 0:
            if keys[lo] <= key:
                break
            hi = lo
            step = step * 2
            lo = hint - step
        lo = wp.max(lo, 0)
    return find_key_between(keys, n, key, lo, hi)


@wp.func
def in_lattice(i: wp.int32, j: wp.int32, k: wp.int32, resolution: wp.int32) -> bool:
    """Whether voxel (i, j, k) lies in the lattice [0, resolution)^3."""
    return i >= 0 and j >= 0 and k >= 0 and i < resolution and j < resolution and k < resolution


@wp.func
def find_voxel(keys: wp.array(dtype=wp.int64), n: int, i: wp.int32, j: wp.int32, k: wp.int32,
               resolution: wp.int32) -> int:
    """Index of voxel (i, j, k) in the sorted key array, or -1 (also when out of the grid)."""
    if not in_lattice(i, j, k, resolution):
        return -1
    return find_key(keys, n, voxel_key(i, j, k))


@wp.func
def find_segment(offsets: wp.array(dtype=wp.int32), n: int, t: int) -> int:
    """Segment s with offsets[s] <= t < offsets[s + 1] (an exclusive scan of n segment sizes).

    The "which work item is thread t" lookup of every count -> scan -> per-item kernel.
    """
    lo = int(0)
    hi = n
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if offsets[mid] <= t:
            lo = mid
        else:
            hi = mid
    return lo


@wp.kernel
def sparse_keys_from_coords_kernel(coords: wp.array2d(dtype=wp.int32), keys: wp.array(dtype=wp.int64)):
    """Key of every voxel row of ``coords`` (N, 3)."""
    t = wp.tid()
    keys[t] = voxel_key(coords[t, 0], coords[t, 1], coords[t, 2])


@wp.kernel
def sparse_coords_from_keys_kernel(keys: wp.array(dtype=wp.int64), coords: wp.array2d(dtype=wp.int32)):
    """Inverse of ``sparse_keys_from_coords_kernel``."""
    t = wp.tid()
    key = keys[t]
    coords[t, 0] = key_coord(key, 0)
    coords[t, 1] = key_coord(key, 1)
    coords[t, 2] = key_coord(key, 2)


@wp.kernel
def sparse_lookup_kernel(keys: wp.array(dtype=wp.int64), n: int, queries: wp.array(dtype=wp.int64),
                         out: wp.array(dtype=wp.int32)):
    """out[t] = index of queries[t] in sorted keys[0:n], or -1."""
    t = wp.tid()
    out[t] = wp.int32(find_key(keys, n, queries[t]))


@wp.kernel
def sparse_run_start_kernel(keys: wp.array(dtype=wp.int64), flags: wp.array(dtype=wp.int32)):
    """flags[t] = 1 where a run of equal sorted keys starts."""
    t = wp.tid()
    if t == 0:
        flags[t] = 1
    elif keys[t] != keys[t - 1]:
        flags[t] = 1
    else:
        flags[t] = 0


@wp.kernel
def sparse_compact_runs_kernel(keys: wp.array(dtype=wp.int64), flags: wp.array(dtype=wp.int32),
                               offsets: wp.array(dtype=wp.int32), unique: wp.array(dtype=wp.int64),
                               run_start: wp.array(dtype=wp.int32), n_unique: int, count: int):
    """Write each run's key and its first position (exclusive-scan offsets); run_start[n_unique] = count."""
    t = wp.tid()
    if t == 0:
        run_start[n_unique] = count
    if flags[t] == 1:
        o = offsets[t]
        unique[o] = keys[t]
        run_start[o] = t


@wp.kernel
def sparse_compact_runs_count_kernel(keys: wp.array(dtype=wp.int64), flags: wp.array(dtype=wp.int32),
                                     offsets: wp.array(dtype=wp.int32), unique: wp.array(dtype=wp.int64),
                                     run_start: wp.array(dtype=wp.int32), n_unique: wp.array(dtype=wp.int32),
                                     count: int):
    """``sparse_compact_runs_kernel`` with the run count left on the device: n_unique[0] = runs,
    run_start[n_unique[0]] = count."""
    t = wp.tid()
    if t == count - 1:
        n = offsets[t] + flags[t]
        n_unique[0] = n
        run_start[n] = count
    if flags[t] == 1:
        o = offsets[t]
        unique[o] = keys[t]
        run_start[o] = t


def sort_pairs(keys: wp.array, values: wp.array, count: int, key_bits: int = KEY_BITS, begin_bit: int = 0) -> None:
    """Stable radix sort of ``(keys, values)[0:count]`` on key bits begin_bit..key_bits-1; both need
    room for ``2 * count``."""
    if count > 0:
        wp.utils.radix_sort_pairs(keys, values, count, begin_bit, key_bits)


def sort_group_keys(keys: wp.array, values: wp.array, count: int, max_group: int) -> None:
    """Sort ``group << 32 | i`` keys (group <= max_group) written in the order of i, with their
    values: the same result as sorting all 64 bits, in the passes of the group's bits only. A
    stable sort by group keeps each group's entries in their order of i, which is what the low
    half would sort (the owner CSR of 1.4e7 nodes: 2 radix passes instead of 8)."""
    sort_pairs(keys, values, count, 32 + max(int(max_group).bit_length(), 1), begin_bit=32)


# -- a hash table over the sorted keys: the same answers as find_key in ~1 probe ------------------------
# Why: a kernel that looks up millions of voxels at random (the off-surface test: a search per one
# or two lattice samples of every output triangle) spends most of its time in the ~20 dependent
# reads of each binary search. The table maps a key to its index in the sorted array by open
# addressing (linear probing, at most half full); it stores indices only, and a probe compares the
# key at that index, so a lookup returns exactly ``find_key``'s index whatever order the inserts ran in.
HASH_MUL = wp.constant(wp.uint64(0x9E3779B97F4A7C15))     # Fibonacci hashing: 2^64 / golden ratio


@wp.struct
class KeyTable:
    """Slots of a hash table over a sorted key array: -1 or an index into it; ``bits``: log2 slots."""

    slots: wp.array(dtype=wp.int32)
    bits: int


@wp.func
def key_slot(key: wp.int64, bits: int) -> int:
    return int((wp.uint64(key) * HASH_MUL) >> wp.uint64(64 - bits))


@wp.kernel
def key_table_insert_kernel(keys: wp.array(dtype=wp.int64), table: KeyTable):
    t = wp.tid()
    mask = (1 << table.bits) - 1
    s = key_slot(keys[t], table.bits)
    while wp.atomic_cas(table.slots, s, -1, t) != -1:
        s = (s + 1) & mask


@wp.func
def table_find(keys: wp.array(dtype=wp.int64), table: KeyTable, key: wp.int64) -> int:
    """``find_key(keys, n, key)`` by the table: the index of ``key`` or -1."""
    mask = (1 << table.bits) - 1
    s = key_slot(key, table.bits)
    while True:
        i = table.slots[s]
        if i < 0:
            return -1
        if keys[i] == key:
            return int(i)
        s = (s + 1) & mask
    return -1


@wp.func
def table_find_voxel(keys: wp.array(dtype=wp.int64), table: KeyTable, i: wp.int32, j: wp.int32, k: wp.int32,
                     resolution: wp.int32) -> int:
    """``find_voxel`` by the table."""
    if not in_lattice(i, j, k, resolution):
        return -1
    return table_find(keys, table, voxel_key(i, j, k))


def key_table(keys: wp.array, n: int) -> KeyTable:
    """The :class:`KeyTable` of the distinct keys ``keys[0:n]``: 2^bits >= 2n slots (4 bytes each)."""
    table = KeyTable()
    table.bits = max(4, int(2 * n - 1).bit_length())
    table.slots = wp.full(1 << table.bits, -1, dtype=wp.int32, device=keys.device)
    if n:
        launch(key_table_insert_kernel, n, [keys, table], device=keys.device)
    return table


def unique_sorted(keys: wp.array, count: int):
    """Runs of equal keys in the sorted ``keys[0:count]``.

    Returns ``(unique_keys, run_start, n_unique)``: ``run_start[u]`` is the first position
    of run ``u`` (``run_start[n_unique]`` is ``count``). ``n_unique`` is a host int: the one
    host sync of a count -> scan -> write pipeline.
    """
    device = keys.device
    if count == 0:
        return wp.empty(0, dtype=wp.int64, device=device), wp.zeros(1, dtype=wp.int32, device=device), 0
    flags = wp.empty(count, dtype=wp.int32, device=device)
    offsets = wp.empty(count, dtype=wp.int32, device=device)
    launch(sparse_run_start_kernel, count, [keys, flags], device=device)
    wp.utils.array_scan(flags, offsets, inclusive=False)
    n_unique = last_sum(offsets, flags, count - 1)
    unique = wp.empty(n_unique, dtype=wp.int64, device=device)
    run_start = wp.empty(n_unique + 1, dtype=wp.int32, device=device)
    launch(sparse_compact_runs_kernel, count, [keys, flags, offsets, unique, run_start, n_unique, count],
           device=device)
    return unique, run_start, n_unique


def unique_sorted_on_device(keys: wp.array, count: int):
    """``unique_sorted`` without its host read (count > 0): ``(unique_keys, run_start, n_unique)``
    with ``unique_keys`` / ``run_start`` laid out for ``count`` / ``count + 1`` and ``n_unique`` a
    (1,) int32 device array, for a caller that reads it later together with other counts, or never:
    the rows past ``n_unique`` are empty runs (``run_start`` = count there), so a kernel that skips
    empty runs can be launched for all ``count``."""
    device = keys.device
    flags = wp.empty(count, dtype=wp.int32, device=device)
    offsets = wp.empty(count, dtype=wp.int32, device=device)
    launch(sparse_run_start_kernel, count, [keys, flags], device=device)
    wp.utils.array_scan(flags, offsets, inclusive=False)
    unique = wp.empty(count, dtype=wp.int64, device=device)
    run_start = wp.full(count + 1, count, dtype=wp.int32, device=device)
    n_unique = wp.empty(1, dtype=wp.int32, device=device)
    launch(sparse_compact_runs_count_kernel, count, [keys, flags, offsets, unique, run_start, n_unique, count],
           device=device)
    return unique, run_start, n_unique
