"""Decoder stage 3: parallel non-maximum suppression on the dual graph, and vertex placement.

A node is a seed (a mesh vertex) when its BDF reaches ``threshold`` and it beats every node
within ``k`` hops. "Beats" compares packed 64-bit keys (float bits of max(f, 0) << 32 | ~id), so
equal BDF values are ordered by node id (smaller id wins): the result is deterministic. The
k-hop maximum is k rounds of a 1-hop max dilation, which costs O(k * E) and handles any k.
"""
import warp as wp

LOW32 = wp.constant(wp.int64(0xFFFFFFFF))


@wp.func
def nms_pack(f: wp.float32, node: int) -> wp.int64:
    """Order key: larger BDF first, then smaller node id (ids < 2^32)."""
    fb = wp.max(f, 0.0)     # negative or -0.0 values would break the integer order of float bits
    return (wp.int64(wp.cast(fb, wp.int32)) << wp.int64(32)) | (LOW32 - wp.int64(node))


@wp.kernel
def nms_init_kernel(f: wp.array(dtype=wp.float32), key: wp.array(dtype=wp.int64)):
    """key[u] = nms_pack(f[u], u)."""
    u = wp.tid()
    key[u] = nms_pack(f[u], u)


@wp.kernel
def nms_dilate_kernel(row: wp.array(dtype=wp.int32), col: wp.array(dtype=wp.int32),
                      key_in: wp.array(dtype=wp.int64), key_out: wp.array(dtype=wp.int64)):
    """One hop of max dilation: key_out[u] = max of key_in over u and its neighbours."""
    u = wp.tid()
    best = key_in[u]
    for e in range(row[u], row[u + 1]):
        best = wp.max(best, key_in[col[e]])
    key_out[u] = best


@wp.kernel
def nms_count_kernel(f: wp.array(dtype=wp.float32), key: wp.array(dtype=wp.int64), threshold: wp.float32,
                     flags: wp.array(dtype=wp.int32)):
    """flags[u] = 1 when u is its own k-hop maximum and f[u] >= threshold."""
    u = wp.tid()
    flags[u] = 0
    if f[u] >= threshold and key[u] == nms_pack(f[u], u):
        flags[u] = 1


@wp.kernel
def nms_write_kernel(flags: wp.array(dtype=wp.int32), offsets: wp.array(dtype=wp.int32),
                     seeds: wp.array(dtype=wp.int32), seed_of_node: wp.array(dtype=wp.int32)):
    """Compact seeds in node order; seed_of_node[u] = seed index or -1."""
    u = wp.tid()
    if flags[u] == 1:
        s = offsets[u]
        seeds[s] = u
        seed_of_node[u] = s
    else:
        seed_of_node[u] = -1


def find_seeds(f, row, col, nq: int, k: int, threshold: float) -> dict:
    """Seeds by k-hop NMS.

    Args:
        f: wp.array (Q,) float32 node BDF.
        row, col: CSR of the dual graph.
        nq: Q.
        k: hop radius (>= 1).
        threshold: minimum BDF of a seed.

    Returns:
        dict with ``seeds`` (S,) int32 node ids (increasing), ``seed_of_node`` (Q,) int32, ``ns``.
    """
    dev = f.device
    seed_of_node = wp.full(max(nq, 1), -1, dtype=wp.int32, device=dev)
    if nq == 0:
        return dict(seeds=wp.empty(1, dtype=wp.int32, device=dev), seed_of_node=seed_of_node, ns=0)
    a = wp.empty(nq, dtype=wp.int64, device=dev)
    b = wp.empty(nq, dtype=wp.int64, device=dev)
    wp.launch(nms_init_kernel, nq, [f, a], device=dev)
    for _ in range(k):
        wp.launch(nms_dilate_kernel, nq, [row, col, a, b], device=dev)
        a, b = b, a
    flags = wp.empty(nq, dtype=wp.int32, device=dev)
    offsets = wp.empty(nq, dtype=wp.int32, device=dev)
    wp.launch(nms_count_kernel, nq, [f, a, float(threshold), flags], device=dev)
    wp.utils.array_scan(flags, offsets, inclusive=False)
    ns = int(offsets[nq - 1:nq].numpy()[0]) + int(flags[nq - 1:nq].numpy()[0])
    seeds = wp.empty(max(ns, 1), dtype=wp.int32, device=dev)
    wp.launch(nms_write_kernel, nq, [flags, offsets, seeds, seed_of_node], device=dev)
    return dict(seeds=seeds, seed_of_node=seed_of_node, ns=ns)


@wp.kernel
def nms_place_kernel(seeds: wp.array(dtype=wp.int32), center: wp.array(dtype=wp.vec3),
                     out: wp.array(dtype=wp.vec3)):
    """Vertex position = the seed quad's centre."""
    s = wp.tid()
    out[s] = center[seeds[s]]


def place_vertices(seeds, ns: int, center) -> wp.array:
    """Vertex positions (S,) vec3 in world coordinates."""
    dev = center.device
    out = wp.empty(max(ns, 1), dtype=wp.vec3, device=dev)
    if ns:
        wp.launch(nms_place_kernel, ns, [seeds, center, out], device=dev)
    return out
