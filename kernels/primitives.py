"""Primitives shared by the stage modules: key packing, scan totals, CSR rows from sorted keys.

Every count -> scan -> write step of the codec ends in one of the scan helpers here (its single
host sync reads the total), and every adjacency built from sorted ``(u << 32) | v`` keys gets its
row starts from :data:`csr_row_kernel` (or, from unsorted keys and row degrees, :func:`csr_from_degrees`).
"""
import threading

import warp as wp

from .launch import launch

#: Low 32 bits of a packed ``(high << 32) | low`` int64 key.
LOW32 = wp.constant(wp.int64(0xFFFFFFFF))


@wp.kernel
def csr_row_kernel(keys: wp.array(dtype=wp.int64), n: int, row: wp.array(dtype=wp.int32)):
    """CSR row starts from n sorted ``(u << 32) | v`` keys: row[u] = first key whose high 32 bits
    are >= u (binary search; launch over rows + 1)."""
    u = wp.tid()
    target = wp.int64(u) << wp.int64(32)
    lo = int(0)
    hi = n
    while lo < hi:
        mid = (lo + hi) // 2
        if keys[mid] < target:
            lo = mid + 1
        else:
            hi = mid
    row[u] = wp.int32(lo)


@wp.kernel
def csr_col_kernel(keys: wp.array(dtype=wp.int64), col: wp.array(dtype=wp.int32)):
    """col[e] = low 32 bits of the sorted ``(u << 32) | v`` key e."""
    e = wp.tid()
    col[e] = wp.int32(keys[e] & LOW32)


@wp.kernel
def csr_scatter_kernel(keys: wp.array(dtype=wp.int64), row: wp.array(dtype=wp.int32),
                       left: wp.array(dtype=wp.int32), col: wp.array(dtype=wp.int32)):
    """Each ``(u << 32) | v`` key's v into a free slot of row u (slots taken in any order, counting
    row u's ``left`` down to 0)."""
    e = wp.tid()
    k = keys[e]
    u = int(k >> wp.int64(32))
    col[row[u] + wp.atomic_sub(left, u, 1) - 1] = wp.int32(k & LOW32)


@wp.kernel
def csr_sort_rows_kernel(row: wp.array(dtype=wp.int32), col: wp.array(dtype=wp.int32)):
    """Sort each row's columns ascending (insertion sort: rows are short)."""
    u = wp.tid()
    lo = row[u]
    hi = row[u + 1]
    for i in range(lo + 1, hi):
        x = col[i]
        j = i - 1
        while j >= lo:
            y = col[j]
            if y <= x:
                break
            col[j + 1] = y
            j -= 1
        col[j + 1] = x


def csr_from_degrees(keys: wp.array, ne: int, degree: wp.array):
    """CSR of ``ne`` unsorted ``(u << 32) | v`` keys without sorting them: row starts scanned from
    ``degree`` ((rows + 1,) int32, each row's key count, 0 in the last slot), the keys scattered
    into their rows, each row sorted. The same ``row``, ``col`` as :data:`csr_row_kernel` over the
    keys sorted by a radix sort of all 64 bits, when no key repeats, in O(ne) work: no 8-pass sort
    of 64-bit keys (the dual graph's, 2.3e6 keys for 16 low-poly grids at 128^3, was a third of a
    batched decode's sort work). Returns ``(row (rows + 1,), col (max(ne, 1),))`` int32; ``degree``
    is used up (counted down to 0 as the rows fill)."""
    dev = degree.device
    rows = degree.shape[0] - 1
    row = wp.empty(rows + 1, dtype=wp.int32, device=dev)
    wp.utils.array_scan(degree, row, inclusive=False)
    col = wp.empty(max(ne, 1), dtype=wp.int32, device=dev)
    if ne:
        launch(csr_scatter_kernel, ne, [keys, row, degree, col], device=dev)
        launch(csr_sort_rows_kernel, rows, [row, col], device=dev)
    return row, col


vec8i = wp.types.vector(length=8, dtype=wp.int32)


@wp.func
def _slot_value(a0: wp.array(dtype=wp.int32), a1: wp.array(dtype=wp.int32), a2: wp.array(dtype=wp.int32),
                a3: wp.array(dtype=wp.int32), a4: wp.array(dtype=wp.int32), a5: wp.array(dtype=wp.int32),
                a6: wp.array(dtype=wp.int32), a7: wp.array(dtype=wp.int32), s: int, i: int) -> wp.int32:
    if s == 0:
        return a0[i]
    if s == 1:
        return a1[i]
    if s == 2:
        return a2[i]
    if s == 3:
        return a3[i]
    if s == 4:
        return a4[i]
    if s == 5:
        return a5[i]
    if s == 6:
        return a6[i]
    return a7[i]


@wp.kernel
def read_slices_kernel(a0: wp.array(dtype=wp.int32), a1: wp.array(dtype=wp.int32), a2: wp.array(dtype=wp.int32),
                       a3: wp.array(dtype=wp.int32), a4: wp.array(dtype=wp.int32), a5: wp.array(dtype=wp.int32),
                       a6: wp.array(dtype=wp.int32), a7: wp.array(dtype=wp.int32), start: vec8i, at: vec8i,
                       nparts: int, buf: wp.array(dtype=wp.int32)):
    """buf[i] = entry i of the concatenated slices: part s is a_s[start[s]:...], placed at at[s]."""
    i = wp.tid()
    s = int(0)
    for k in range(1, nparts):
        if i >= at[k]:
            s = k
    buf[i] = _slot_value(a0, a1, a2, a3, a4, a5, a6, a7, s, start[s] + i - at[s])


# per thread: (device alias, dtype) -> (device buffer, pinned host buffer) that read_slices reuses
_STAGING = threading.local()


def _staging(device, dtype, n: int):
    """A device buffer and a pinned host buffer of at least n entries for ``read_slices`` on a CUDA
    device, kept per thread and grown by doubling: a read is synchronous, so the next read may
    reuse them. Why: two allocations a read (~25 reads a decode), and a copy to pageable memory,
    which the driver stages through a pinned buffer of its own."""
    cache = getattr(_STAGING, "buffers", None)
    if cache is None:
        cache = _STAGING.buffers = {}
    key = (device.alias, dtype)
    got = cache.get(key)
    if got is None or got[0].shape[0] < n:
        size = max(64, 1 << (max(n, 1) - 1).bit_length())
        got = cache[key] = (wp.empty(size, dtype=dtype, device=device),
                            wp.empty(size, dtype=dtype, device="cpu", pinned=True))
    return got


def _read_back(buf, total: int, host=None):
    """buf[:total] as a numpy array of its own: through the pinned ``host`` buffer on CUDA (one
    copy and a sync of the device's stream), else ``numpy()``."""
    if host is None:
        return buf.numpy()[:total]
    if total:
        wp.copy(host, buf, 0, 0, total)
        wp.synchronize_stream(wp.get_stream(buf.device))
    return host.numpy()[:total].copy()


def read_slices(*parts):
    """The entries ``array[start:start + count]`` of every ``(array, start, count)`` of ``parts``
    (one dtype), concatenated as one numpy array, in one host read: they are gathered on the device
    into one buffer first, since every separate read costs a sync. Up to 8 int32 parts take one
    gather launch (a copy a part cost about as much host time as a launch: ~70 a decode). On CUDA
    the gather and the host copy reuse this thread's staging buffers (``_staging``)."""
    first = parts[0][0]
    total = sum(c for _, _, c in parts)
    dev = first.device
    if dev.is_cuda:
        buf, host = _staging(dev, first.dtype, total)
    else:
        buf, host = wp.empty(max(total, 1), dtype=first.dtype, device=dev), None
    if len(parts) <= 8 and all(a.dtype == wp.int32 and a.ndim == 1 for a, _, _ in parts):
        arrays = [a for a, _, _ in parts] + [first] * (8 - len(parts))
        at, starts, pos = [], [], 0
        for _, start, count in parts:
            at.append(pos)
            starts.append(start)
            pos += count
        if total:
            launch(read_slices_kernel, total, [*arrays, vec8i(*(starts + [0] * (8 - len(parts)))),
                                               vec8i(*(at + [total] * (8 - len(parts)))), len(parts), buf],
                   device=dev)
        return _read_back(buf, total, host)
    at = 0
    for a, start, count in parts:
        if count:           # wp.copy reads count 0 as "all the rest"
            wp.copy(buf, a, at, start, count)
        at += count
    return _read_back(buf, total, host)


def last_sum(offsets: wp.array, counts: wp.array, i: int) -> int:
    """offsets[i] + counts[i] (the total of an exclusive scan when i is the last entry), in one
    host read (``read_slices``)."""
    a, b = read_slices((offsets, i, 1), (counts, i, 1))
    return int(a) + int(b)


def exclusive_total(counts: wp.array, offsets: wp.array, n: int) -> int:
    """Exclusive scan of counts[0:n] into offsets; returns the total (one host sync)."""
    (total,), _ = exclusive_totals((counts, offsets, n))
    return total


def exclusive_totals(*scans, extra=()):
    """Exclusive scans of each ``(counts, offsets, n)`` of ``scans``, and their totals read in one
    host sync together with the int32 slices ``extra`` (``(array, start, count)``, final by now).

    Returns ``(totals, values)``: a list of ints (0 for n == 0) and the numpy int32 of ``extra``."""
    parts = []
    for counts, offsets, n in scans:
        if n:
            wp.utils.array_scan(counts[:n], offsets[:n], inclusive=False)
            parts += [(offsets, n - 1, 1), (counts, n - 1, 1)]
    parts += [p for p in extra if p[2]]
    vals = read_slices(*parts) if parts else []
    totals, at = [], 0
    for _, _, n in scans:
        totals.append(int(vals[at]) + int(vals[at + 1]) if n else 0)
        at += 2 if n else 0
    return totals, vals[at:]


def scan_with_total(counts: wp.array, offsets: wp.array) -> int:
    """Exclusive scan of ``counts`` (n) into ``offsets[:n]`` with the total also in ``offsets[n]``
    (``offsets`` has n + 1 entries and ``offsets[0]`` is 0); returns the total (one host sync)."""
    n = counts.shape[0]
    if n == 0:
        return 0
    wp.utils.array_scan(counts, offsets[1:], inclusive=True)
    return int(offsets[n:n + 1].numpy()[0])


# -- frames: world <-> voxel for one grid or a disjoint union of grids ------------------------------
# decode_batch lays the B grids of a batch side by side on one lattice: sample b's voxel (i, j, k)
# sits at (i, j, k) + b * stride, stride = R + 2, so the samples' keys, lines and neighbourhoods
# never meet. Kernels that turn voxel indices into world coordinates (or back) read each sample's
# frame from (B,) arrays and work in the sample's own indices, so every float is computed exactly
# as for the grid alone. A single grid is stride 0 and frame arrays of length 1.


@wp.func
def frame_of_index(i: wp.int32, stride: int) -> int:
    """The sample whose lattice block holds union index i (0 for a single grid, stride 0)."""
    if stride == 0:
        return 0
    return int(i) // stride


def frame_arrays(lo, h, device):
    """(lo, h) as Warp vec3 arrays: wp.vec3 pairs become length-1 arrays (filled on the device,
    no host transfer); arrays pass through."""
    if isinstance(lo, wp.array):
        return lo, h
    return (wp.full(1, lo, dtype=wp.vec3, device=device), wp.full(1, h, dtype=wp.vec3, device=device))


# -- per-sample scalars: a kernel's world-unit thresholds in a batched decode -------------------------
@wp.struct
class PerSample:
    """A kernel's scalar arguments per sample of a batched decode: ``value[b, k]`` replaces scalar
    k for the vertices of sample b (``vertex_sample``); ``n == 0`` (a single grid) keeps the scalars."""

    n: int
    vertex_sample: wp.array(dtype=wp.int32)
    value: wp.array2d(dtype=wp.float32)


@wp.func
def per_sample(x: float, ps: PerSample, v: int, k: int) -> float:
    """Scalar k (value ``x`` for a single grid) as vertex v's sample has it."""
    if ps.n == 0:
        return x
    return ps.value[ps.vertex_sample[v], k]


class SampleVoxels:
    """The voxel sizes of a batch's samples (host floats) and each vertex's sample ((S,) int32 on
    the device): passed where a single decode passes its voxel size."""

    def __init__(self, voxels, vertex_sample: wp.array):
        self.voxels = [float(v) for v in voxels]
        self.vertex_sample = vertex_sample


def no_per_sample() -> PerSample:
    """The PerSample of a single grid: no table, every kernel scalar stands."""
    ps = PerSample()
    ps.n = 0
    return ps


def per_sample_table(table, sample: wp.array) -> PerSample:
    """A PerSample of ``table`` (B rows of floats, converted to float32 once) over ``sample``
    ((V,) int32, the row of each thread's vertex or node)."""
    ps = PerSample()
    ps.n = len(table)
    ps.vertex_sample = sample
    ps.value = wp.array(table, dtype=wp.float32, device=sample.device)
    return ps


def voxel_scaled(voxel, *scales):
    """The kernel scalars ``scale(voxel)`` for each of ``scales`` (functions of the voxel size,
    evaluated on the host in double precision): ``(floats, PerSample)``. For a :class:`SampleVoxels`
    the floats are sample 0's and the PerSample table holds every sample's, computed the same way,
    so each sample's kernels see the float32 a single decode would pass."""
    if isinstance(voxel, SampleVoxels):
        table = [[float(s(v)) for s in scales] for v in voxel.voxels]
        return table[0], per_sample_table(table, voxel.vertex_sample)
    return [float(s(voxel)) for s in scales], no_per_sample()
