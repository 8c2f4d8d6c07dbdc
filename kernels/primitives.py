"""Primitives shared by the stage modules: key packing, scan totals, CSR rows from sorted keys.

Every count -> scan -> write step of the codec ends in one of the scan helpers here (its single
host sync reads the total), and every adjacency built from sorted ``(u << 32) | v`` keys gets its
row starts from :data:`csr_row_kernel`.
"""
import warp as wp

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


def read_slices(*parts):
    """The entries ``array[start:start + count]`` of every ``(array, start, count)`` of ``parts``
    (one dtype), concatenated as one numpy array, in one host read: they are copied on the device into one buffer
    first, since every separate read costs a sync."""
    first = parts[0][0]
    buf = wp.empty(sum(c for _, _, c in parts), dtype=first.dtype, device=first.device)
    at = 0
    for a, start, count in parts:
        wp.copy(buf, a, at, start, count)
        at += count
    return buf.numpy()


def last_sum(offsets: wp.array, counts: wp.array, i: int) -> int:
    """offsets[i] + counts[i] (the total of an exclusive scan when i is the last entry), in one
    host read (``read_slices``)."""
    a, b = read_slices((offsets, i, 1), (counts, i, 1))
    return int(a) + int(b)


def exclusive_total(counts: wp.array, offsets: wp.array, n: int) -> int:
    """Exclusive scan of counts[0:n] into offsets; returns the total (one host sync)."""
    if n == 0:
        return 0
    wp.utils.array_scan(counts[:n], offsets[:n], inclusive=False)
    return last_sum(offsets, counts, n - 1)


def scanned_total(counts: wp.array, offsets: wp.array) -> int:
    """The total of an exclusive scan already written into ``offsets`` (one host sync)."""
    n = counts.shape[0]
    if n == 0:
        return 0
    return last_sum(offsets, counts, n - 1)


def scan_with_total(counts: wp.array, offsets: wp.array) -> int:
    """Exclusive scan of ``counts`` (n) into ``offsets[:n]`` with the total also in ``offsets[n]``
    (``offsets`` has n + 1 entries and ``offsets[0]`` is 0); returns the total (one host sync)."""
    n = counts.shape[0]
    if n == 0:
        return 0
    wp.utils.array_scan(counts, offsets[1:], inclusive=True)
    return int(offsets[n:n + 1].numpy()[0])
