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


def last_sum(offsets: wp.array, counts: wp.array, i: int) -> int:
    """offsets[i] + counts[i] (the total of an exclusive scan when i is the last entry), in one
    host read: both entries are copied on the device into one pair first (two reads cost two syncs)."""
    pair = wp.empty(2, dtype=counts.dtype, device=counts.device)
    wp.copy(pair, offsets, 0, i, 1)
    wp.copy(pair, counts, 1, i, 1)
    a, b = pair.numpy()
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
