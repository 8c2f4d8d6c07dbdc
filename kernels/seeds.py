"""Decoder stage "seeds": parallel non-maximum suppression on the dual graph (the vertices).

Two seed rules: ``persistent_seeds`` (the default: basins by steepest ascent + pointer jumping,
then persistence simplification) and ``find_seeds`` (plain k-hop NMS). ``seed_centers`` gives
each seed its quad's centre; ``kernels/placement.py`` then places the vertices.

A node is a seed (a mesh vertex) when its BDF reaches ``threshold`` and it beats every node
within ``k`` hops. "Beats" compares packed 64-bit keys (float bits of max(f, 0) << 32 | ~id), so
equal BDF values are ordered by node id (smaller id wins): the result is deterministic. The
k-hop maximum is k rounds of a 1-hop max dilation, which costs O(k * E) and handles any k.
"""
import math
import sys

import warp as wp

from .device_loop import loop_round_kernel, run_while
from .launch import launch
from .primitives import LOW32, PerSample, last_sum, no_per_sample, per_sample, read_slices

# no FMA contraction, so CUDA rounds as the CPU backend does (the same mesh on both), and no
# adjoints (forward-only kernels), which halves compile time
wp.set_module_options({"fuse_fp": False, "enable_backward": False})





@wp.func
def nms_pack(f: wp.float32, node: int) -> wp.int64:
    """Order key: larger BDF first, then smaller node id (ids < 2^32)."""
    fb = wp.max(f, 0.0)     # negative or -0.0 values would break the integer order of float bits
    return (wp.int64(wp.cast(fb, wp.int32)) << wp.int64(32)) | (LOW32 - wp.int64(node))


@wp.func
def best_in_neighbourhood(row: wp.array(dtype=wp.int32), col: wp.array(dtype=wp.int32),
                          f: wp.array(dtype=wp.float32), u: int) -> int:
    """The node of u's closed neighbourhood with the largest (f, node id) key."""
    best = u
    bk = nms_pack(f[u], u)
    for e in range(row[u], row[u + 1]):
        v = col[e]
        kv = nms_pack(f[v], v)
        if kv > bk:
            bk = kv
            best = v
    return best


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
def nms_smooth_kernel(row: wp.array(dtype=wp.int32), col: wp.array(dtype=wp.int32),
                      f_in: wp.array(dtype=wp.float32), f_out: wp.array(dtype=wp.float32)):
    """One round of box smoothing: f_out[u] = mean of f_in over u and its neighbours."""
    u = wp.tid()
    acc = f_in[u]
    for e in range(row[u], row[u + 1]):
        acc += f_in[col[e]]
    f_out[u] = acc / wp.float32(1 + row[u + 1] - row[u])


def smooth(f, row, col, nq: int, rounds: int):
    """``rounds`` box-smoothing passes over the dual graph (a new array; f itself is untouched).

    Why: i.i.d. noise on the BDF (a model's output) creates spurious local maxima and uphill
    steps; each pass averages ~5 nodes (noise / ~2) while the cone around a vertex keeps its apex.
    """
    if rounds <= 0 or nq == 0:
        return f
    a = wp.clone(f)
    b = wp.empty_like(f)
    for _ in range(rounds):
        launch(nms_smooth_kernel, nq, [row, col, a, b], device=f.device)
        a, b = b, a
    return a


@wp.kernel
def nms_count_kernel(f: wp.array(dtype=wp.float32), key: wp.array(dtype=wp.int64), threshold: wp.float32,
                     flags: wp.array(dtype=wp.int32)):
    """flags[u] = 1 when u is its own k-hop maximum and f[u] >= threshold."""
    u = wp.tid()
    flags[u] = 0
    if f[u] >= threshold and key[u] == nms_pack(f[u], u):
        flags[u] = 1


@wp.kernel
def nms_climb_kernel(row: wp.array(dtype=wp.int32), col: wp.array(dtype=wp.int32), f: wp.array(dtype=wp.float32),
                     flags_in: wp.array(dtype=wp.int32), flags_out: wp.array(dtype=wp.int32)):
    """Move every flagged node one hop uphill on f (to the best of its closed neighbourhood)."""
    u = wp.tid()
    if flags_in[u] == 0:
        return
    best = best_in_neighbourhood(row, col, f, u)
    flags_out[best] = 1     # several seeds may land on one node: they merge


@wp.kernel
def nms_ascend_kernel(row: wp.array(dtype=wp.int32), col: wp.array(dtype=wp.int32), f: wp.array(dtype=wp.float32),
                      protect: wp.float32, ptr: wp.array(dtype=wp.int32)):
    """ptr[u] = the best node of u's closed neighbourhood (u itself at a local maximum).

    A protected node (f >= protect) is a peak of its own even beside an equal or higher one:
    two vertices 1-2 voxels apart mark adjacent nodes with 1.0, and a tie-break would drop one."""
    u = wp.tid()
    if f[u] >= protect:
        ptr[u] = u
        return
    best = best_in_neighbourhood(row, col, f, u)
    ptr[u] = best


@wp.kernel
def nms_halve_kernel(ptr: wp.array(dtype=wp.int32)):
    """Path halving in place: along u's path to its root every visited node's pointer moves to its
    grandparent. Racing writes on a GPU are safe: each stores an ancestor of its node, so pointers
    stay on the path and paths only shorten."""
    u = wp.tid()
    x = u
    p = ptr[x]
    while p != x:
        g = ptr[p]
        ptr[x] = g
        x = g
        p = ptr[x]


@wp.kernel
def nms_root_kernel(ptr: wp.array(dtype=wp.int32), root: wp.array(dtype=wp.int32)):
    """root[u] = the root of u's path (read only, after ``nms_halve_kernel`` has shortened it)."""
    u = wp.tid()
    x = ptr[u]
    while ptr[x] != x:
        x = ptr[x]
    root[u] = x


@wp.func
def nms_peak_beats(f: wp.array(dtype=wp.float32), f_test: wp.array(dtype=wp.float32), q: int, p: int) -> bool:
    """Peak q ranks above peak p: higher f, then (ties: a noisy field clamped to [0, 1] puts many
    peaks at exactly 1) higher f_test, then the smaller node id. Ranking clamped ties by id alone
    can put a bump above the broad peak beside it, and then the test on f_test merges neither."""
    if f[q] != f[p]:
        return f[q] > f[p]
    if f_test[q] != f_test[p]:
        return f_test[q] > f_test[p]
    return q < p


@wp.kernel
def nms_saddle_kernel(row: wp.array(dtype=wp.int32), col: wp.array(dtype=wp.int32), f: wp.array(dtype=wp.float32),
                      basin: wp.array(dtype=wp.int32), persistence: wp.float32, protect: wp.float32,
                      f_test: wp.array(dtype=wp.float32), persistence_test: wp.float32,
                      test_of_node: PerSample, best: wp.array(dtype=wp.int64)):
    """For every basin P, the highest saddle (min f over a boundary edge) into a basin Q whose peak
    beats P's (on f_test), if P's peak descends less than ``persistence`` to it (and less than
    ``persistence_test`` on f_test, or P's sample's bar of ``test_of_node`` in a batch of fields,
    each with its own noise): best[P] = max (saddle, Q). Peaks with f >= protect never merge."""
    u = wp.tid()
    p = basin[u]
    fp = f[p]
    if fp >= protect:
        return
    pt = per_sample(persistence_test, test_of_node, p, 0)
    for e in range(row[u], row[u + 1]):
        v = col[e]
        q = basin[v]
        if q != p:
            if nms_peak_beats(f, f_test, q, p):
                sdl = wp.min(f[u], f[v])
                if sdl >= fp - persistence and wp.min(f_test[u], f_test[v]) >= f_test[p] - pt:
                    wp.atomic_max(best, p, (wp.int64(wp.cast(wp.max(sdl, 0.0), wp.int32)) << wp.int64(32))
                                  | wp.int64(q))


@wp.kernel
def nms_merge_kernel(best: wp.array(dtype=wp.int64), parent: wp.array(dtype=wp.int32),
                     merged: wp.array(dtype=wp.int32)):
    """Low-persistence peaks point to the basin they spill into; others to themselves."""
    u = wp.tid()
    b = best[u]
    if b >= wp.int64(0):
        parent[u] = wp.int32(b & LOW32)
        wp.atomic_add(merged, 0, 1)
    else:
        parent[u] = u
    best[u] = wp.int64(-1)


@wp.kernel
def nms_relabel_kernel(basin: wp.array(dtype=wp.int32), root: wp.array(dtype=wp.int32)):
    """basin[u] = root of its peak after the merges."""
    u = wp.tid()
    basin[u] = root[basin[u]]


@wp.kernel
def nms_root_count_kernel(f: wp.array(dtype=wp.float32), basin: wp.array(dtype=wp.int32), threshold: wp.float32,
                          flags: wp.array(dtype=wp.int32)):
    """flags[u] = 1 for surviving peaks (their own basin) with f >= threshold."""
    u = wp.tid()
    flags[u] = 0
    if basin[u] == u and f[u] >= threshold:
        flags[u] = 1


def _jump(ptr, tmp, n: int):
    """The roots of the forest ``ptr`` (acyclic up to self loops) in two launches, as
    ``(roots, scratch)``: path halving in place (on the CPU, whose threads run one after another,
    it shortens the paths of the threads still to come), then a read-only climb into ``tmp``. The
    roots are unique, so the result does not depend on how the halving raced on a GPU, nor on the
    device (was: ceil(log2 n) + 1 launches of synchronous pointer jumping)."""
    launch(nms_halve_kernel, n, [ptr], device=ptr.device)
    launch(nms_root_kernel, n, [ptr, tmp], device=ptr.device)
    return tmp, ptr


def persistent_seeds(f, row, col, nq: int, threshold: float, persistence: float, protect: float = math.inf,
                     max_rounds: int = 32, f_test=None, persistence_test: float | None = None,
                     persistence_test_of_node=None, use_graph: bool = True) -> dict:
    """Seeds = peaks of f that survive persistence simplification.

    Every node climbs to a local maximum (steepest ascent + pointer jumping): the basins of the
    field. A basin whose peak can reach a higher peak through a saddle at most ``persistence``
    below it is merged into the basin it spills into (the highest such saddle), and this repeats
    until nothing merges. On the ground-truth BDF a true vertex must descend to the edge saddle
    (1/2) to reach any other vertex, a persistence of ~1/2, while the spurious maxima of the
    sampling (on the creases near a vertex, on multi-crossed edges) are ~0.01-0.05 deep and
    i.i.d. noise of sigma makes ~2-3 sigma deep ones; ``persistence`` sits between. But two
    vertices a couple of voxels apart have a sampled saddle well above 1/2 (the BDF drops
    ~1/(edge length) per voxel), so nodes with f >= ``protect`` never merge and are peaks even
    beside another such node (no tie-break): the encoder marks every vertex it matched with
    exactly 1.0, and two vertices 1-2 voxels apart mark adjacent nodes.

    ``f_test`` / ``persistence_test`` (a noisy field): a merge must also descend less than
    ``persistence_test`` on ``f_test`` (the field smoothed) between the same nodes. A noise bump
    flattens out under smoothing; a real peak that rises only a little above a ridge beside it
    (a vertex near a long edge) has a broad region and keeps its rise. Default: f, persistence.
    ``persistence_test_of_node`` (a ``primitives.PerSample`` over the nodes), when given, replaces
    ``persistence_test`` by the peak node's sample's (a batch of fields, each with its own noise).

    Returns dict like :func:`find_seeds` plus ``merge_rounds``, ``local_maxima``, ``basin`` (Q,)
    int32 (each node's peak node after the merges) and ``basin_seed`` (Q,) int32 (the seed index of
    that peak, -1 below the threshold): on the ground-truth BDF the basins are the vertices'
    dominance regions, since max(w1, w2, w3) rises toward the dominant vertex everywhere.
    """
    dev = f.device
    seed_of_node = wp.full(max(nq, 1), -1, dtype=wp.int32, device=dev)
    if nq == 0:
        return dict(seeds=wp.empty(1, dtype=wp.int32, device=dev), seed_of_node=seed_of_node, ns=0,
                    merge_rounds=0, local_maxima=0, basin=seed_of_node, basin_seed=seed_of_node)
    protect = float(min(protect, 3.0e38))     # a float32 kernel argument: inf -> never reached
    if f_test is None:
        f_test, persistence_test = f, persistence
    test_of_node = persistence_test_of_node
    if test_of_node is None:
        test_of_node = no_per_sample()
    ptr = wp.empty(nq, dtype=wp.int32, device=dev)
    tmp = wp.empty(nq, dtype=wp.int32, device=dev)
    launch(nms_ascend_kernel, nq, [row, col, f, protect, ptr], device=dev)
    basin, tmp = _jump(ptr, tmp, nq)
    flags = wp.empty(nq, dtype=wp.int32, device=dev)
    offsets = wp.empty(nq, dtype=wp.int32, device=dev)
    launch(nms_root_count_kernel, nq, [f, basin, -1.0e30, flags], device=dev)
    wp.utils.array_scan(flags, offsets, inclusive=False)
    # the local maxima's count is read with the seeds' below (flags and offsets are reused first)
    maxima = wp.empty(2, dtype=wp.int32, device=dev)
    wp.copy(maxima, offsets, 0, nq - 1, 1)
    wp.copy(maxima, flags, 1, nq - 1, 1)
    best = wp.full(nq, -1, dtype=wp.int64, device=dev)
    parent = wp.empty(nq, dtype=wp.int32, device=dev)
    merged = wp.zeros(1, dtype=wp.int32, device=dev)
    rounds = wp.zeros(1, dtype=wp.int32, device=dev)
    cond = wp.full(1, 1 if max_rounds > 0 else 0, dtype=wp.int32, device=dev)   # no round when max_rounds <= 0

    def merge_round():
        # a round without merges leaves every peak its own parent, so its jump and relabelling
        # change nothing: the body needs no branch, and the merges run as a device loop
        launch(nms_saddle_kernel, nq, [row, col, f, basin, float(persistence), protect, f_test,
                                       float(persistence_test or 0.0), test_of_node, best],
               device=dev)
        launch(nms_merge_kernel, nq, [best, parent, merged], device=dev)
        _jump(parent, tmp, nq)      # roots into tmp: the same arrays every round (a graph replays them)
        launch(nms_relabel_kernel, nq, [basin, tmp], device=dev)
        launch(loop_round_kernel, 1, [merged, rounds, int(max_rounds), cond], device=dev)

    def reset():
        launch(nms_ascend_kernel, nq, [row, col, f, protect, tmp], device=dev)
        _jump(tmp, basin, nq)
        best.fill_(-1)
        merged.zero_()
        rounds.zero_()
        cond.fill_(1 if max_rounds > 0 else 0)

    run_while(cond, merge_round, dev, [sys.modules[__name__]], "seed merges", use_graph, reset)
    launch(nms_root_count_kernel, nq, [f, basin, float(threshold), flags], device=dev)
    wp.utils.array_scan(flags, offsets, inclusive=False)
    a, b, c, d, r = (int(x) for x in read_slices((offsets, nq - 1, 1), (flags, nq - 1, 1), (maxima, 0, 2),
                                                 (rounds, 0, 1)))
    ns, local_maxima, rounds = a + b, c + d, r
    seeds = wp.empty(max(ns, 1), dtype=wp.int32, device=dev)
    launch(nms_write_kernel, nq, [flags, offsets, seeds, seed_of_node], device=dev)
    basin_seed = wp.empty(nq, dtype=wp.int32, device=dev)
    launch(nms_basin_seed_kernel, nq, [basin, seed_of_node, basin_seed], device=dev)
    return dict(seeds=seeds, seed_of_node=seed_of_node, ns=ns, merge_rounds=rounds, local_maxima=local_maxima,
                basin=basin, basin_seed=basin_seed)


@wp.kernel
def nms_basin_seed_kernel(basin: wp.array(dtype=wp.int32), seed_of_node: wp.array(dtype=wp.int32),
                          basin_seed: wp.array(dtype=wp.int32)):
    """basin_seed[u] = the seed whose (merged) basin holds u, or -1 when its peak is below the threshold."""
    u = wp.tid()
    basin_seed[u] = seed_of_node[basin[u]]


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


def find_seeds(f, row, col, nq: int, k: int, threshold: float, f_peak=None, climb: int = 0) -> dict:
    """Seeds by k-hop NMS.

    Args:
        f: wp.array (Q,) float32 node BDF used for the suppression (possibly smoothed).
        row, col: CSR of the dual graph.
        nq: Q.
        k: hop radius (>= 1).
        threshold: minimum f of a seed.
        f_peak: optional (Q,) float32 field (the raw BDF) that each seed then climbs for
            ``climb`` hops, so smoothing (which moves the maxima) does not move the vertices.
        climb: hops of that climb.

    Returns:
        dict with ``seeds`` (S,) int32 node ids (increasing), ``seed_of_node`` (Q,) int32, ``ns``.
    """
    dev = f.device
    seed_of_node = wp.full(max(nq, 1), -1, dtype=wp.int32, device=dev)
    if nq == 0:
        return dict(seeds=wp.empty(1, dtype=wp.int32, device=dev), seed_of_node=seed_of_node, ns=0)
    a = wp.empty(nq, dtype=wp.int64, device=dev)
    b = wp.empty(nq, dtype=wp.int64, device=dev)
    launch(nms_init_kernel, nq, [f, a], device=dev)
    for _ in range(k):
        launch(nms_dilate_kernel, nq, [row, col, a, b], device=dev)
        a, b = b, a
    flags = wp.empty(nq, dtype=wp.int32, device=dev)
    offsets = wp.empty(nq, dtype=wp.int32, device=dev)
    launch(nms_count_kernel, nq, [f, a, float(threshold), flags], device=dev)
    if f_peak is not None and climb > 0:
        other = wp.empty_like(flags)
        for _ in range(climb):
            other.zero_()
            launch(nms_climb_kernel, nq, [row, col, f_peak, flags, other], device=dev)
            flags, other = other, flags
    wp.utils.array_scan(flags, offsets, inclusive=False)
    ns = last_sum(offsets, flags, nq - 1)
    seeds = wp.empty(max(ns, 1), dtype=wp.int32, device=dev)
    launch(nms_write_kernel, nq, [flags, offsets, seeds, seed_of_node], device=dev)
    return dict(seeds=seeds, seed_of_node=seed_of_node, ns=ns)


@wp.kernel
def nms_place_kernel(seeds: wp.array(dtype=wp.int32), center: wp.array(dtype=wp.vec3),
                     out: wp.array(dtype=wp.vec3)):
    """Vertex position = the seed quad's centre."""
    s = wp.tid()
    out[s] = center[seeds[s]]


def seed_centers(seeds, ns: int, center) -> wp.array:
    """Rough vertex positions (S,) vec3: the seed quads' centres (for orientation votes)."""
    dev = center.device
    out = wp.empty(max(ns, 1), dtype=wp.vec3, device=dev)
    if ns:
        launch(nms_place_kernel, ns, [seeds, center, out], device=dev)
    return out
