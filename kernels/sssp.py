"""Decoder stage 4: multi-source shortest paths (the BDF flood fill) by delta-stepping.

Directed weights w(u, v) = exp(alpha * (f(v) - f(u))): downhill is cheap, uphill expensive.
The sources are the seed nodes, or whole node sets per seed (``source_owner``: the decoder passes
the seeds' basins, so the flood only labels the nodes of basins without a seed).
Every node holds one 64-bit label ``float_bits(dist) << 32 | seed`` relaxed with atomic min:
positive float32 bit patterns order like integers, so the minimum label is the shortest
distance and, among exact ties, the smallest seed id. The labels converge to the unique least
fixed point of ``label[v] = min(label[v], min_u pack(f32(d_u + w_uv), seed_u))`` whatever the
order of the relaxations when the extension pack(f32(d + w), seed) is monotone in the label.
Float rounding can break that (two distances that round to the same f32 sum fall back on the
seed id), so each round reads the labels of the previous round and writes a copy (Jacobi
rounds): every round, and so the result, is then a deterministic function of the schedule,
bit-identical on CPU and CUDA for the same options. Different Δ may settle such f32 ties
differently; distances agree to float rounding.

Delta-stepping. Bucket ids are integers computed in one place (``sssp_bucket``) from the
float distance, so a node's bucket can never be judged two ways. The loop processes pending
nodes of the current bucket (all their edges: no light/heavy split, the trees are shallow)
until the bucket is empty, then jumps to the smallest pending bucket. ``inv_delta = 0``
(Δ = ∞) is a frontier Bellman-Ford. Pending flags are double-buffered (read one, write the
other) so no thread can clear a flag another thread has just set.

Control block ``ctrl`` (int32): [0] loop condition, [1] current bucket, [2] "the current bucket
got new work", [3] smallest pending bucket above it, [4] iterations, [5] iteration cap hit.
The one-thread ``sssp_advance_kernel`` updates it, so a CUDA graph (wp.capture_while) can run
the whole loop with no host sync.
"""
import sys

import warp as wp

from .device_loop import run_while
from .launch import launch
from .primitives import LOW32

# no FMA contraction, so CUDA rounds as the CPU backend does (the same mesh on both), and no
# adjoints (forward-only kernels), which halves compile time
wp.set_module_options({"fuse_fp": False, "enable_backward": False})

INF_LABEL = wp.constant(wp.int64(0x7FFFFFFFFFFFFFFF))
NO_BUCKET = wp.constant(2147483647)
BUCKET_CAP = wp.constant(2.0e9)
# alpha * (f(v) - f(u)) is clamped to [-EXP_CLAMP, EXP_CLAMP] so that large alphas cannot
# overflow float32 (e^40 ~ 2e17: a million such hops still fit) nor underflow to a zero weight.
EXP_CLAMP = 40.0

CTRL_COND = 0
CTRL_BUCKET = 1
CTRL_MORE = 2
CTRL_NEXT = 3
CTRL_ITERS = 4
CTRL_CAPPED = 5
CTRL_SLOTS = 6


@wp.func
def sssp_pack(d: wp.float32, seed: int) -> wp.int64:
    """Label of distance d >= 0 from seed."""
    return (wp.int64(wp.cast(d, wp.int32)) << wp.int64(32)) | wp.int64(seed)


@wp.func
def sssp_dist(label: wp.int64) -> wp.float32:
    """Distance part of a label."""
    return wp.cast(wp.int32(label >> wp.int64(32)), wp.float32)


@wp.func
def sssp_bucket(label: wp.int64, inv_delta: wp.float32) -> int:
    """Integer bucket of a label: floor(dist / Δ), capped; the only place buckets are computed."""
    return int(wp.min(sssp_dist(label) * inv_delta, BUCKET_CAP))


@wp.kernel
def sssp_weights_kernel(row: wp.array(dtype=wp.int32), col: wp.array(dtype=wp.int32),
                        f: wp.array(dtype=wp.float32), alpha: wp.float32, w: wp.array(dtype=wp.float32)):
    """w[e] = exp(clamp(alpha * (f[col[e]] - f[u]), -EXP_CLAMP, EXP_CLAMP)) for CSR entries e of row u."""
    u = wp.tid()
    fu = f[u]
    for e in range(row[u], row[u + 1]):
        # exp in float64, rounded once to float32: CUDA's expf is 2 ulp off the CPU's, which would
        # move near-tied fronts; this gives the same weights on both
        x = wp.clamp(alpha * (f[col[e]] - fu), -EXP_CLAMP, EXP_CLAMP)
        w[e] = wp.float32(wp.exp(wp.float64(x)))


@wp.kernel
def sssp_init_kernel(label: wp.array(dtype=wp.int64), pending: wp.array(dtype=wp.int32),
                     other: wp.array(dtype=wp.int32), visits: wp.array(dtype=wp.int32)):
    """Every node unreached, not pending and not yet relaxed."""
    v = wp.tid()
    label[v] = INF_LABEL
    pending[v] = 0
    other[v] = 0
    visits[v] = 0


@wp.kernel
def sssp_seed_kernel(seeds: wp.array(dtype=wp.int32), label: wp.array(dtype=wp.int64),
                     pending: wp.array(dtype=wp.int32)):
    """Seed s starts at distance 0 with owner s (the zero-weight super source)."""
    s = wp.tid()
    v = seeds[s]
    label[v] = sssp_pack(0.0, s)
    pending[v] = 1


@wp.kernel
def sssp_source_kernel(source_owner: wp.array(dtype=wp.int32), label: wp.array(dtype=wp.int64),
                       pending: wp.array(dtype=wp.int32)):
    """Every node with source_owner[v] = s >= 0 starts at distance 0 with owner s."""
    v = wp.tid()
    s = source_owner[v]
    if s >= 0:
        label[v] = sssp_pack(0.0, s)
        pending[v] = 1


@wp.kernel
def sssp_ctrl_init_kernel(ctrl: wp.array(dtype=wp.int32), cond: wp.array(dtype=wp.int32)):
    """Reset the control block; the loop runs while cond[0] == 1 (a copy of ctrl[0])."""
    cond[0] = 1
    ctrl[CTRL_COND] = 1
    ctrl[CTRL_BUCKET] = 0
    ctrl[CTRL_MORE] = 0
    ctrl[CTRL_NEXT] = NO_BUCKET
    ctrl[CTRL_ITERS] = 0
    ctrl[CTRL_CAPPED] = 0


@wp.kernel
def sssp_relax_kernel(row: wp.array(dtype=wp.int32), col: wp.array(dtype=wp.int32),
                      w: wp.array(dtype=wp.float32), label: wp.array(dtype=wp.int64),
                      label_next: wp.array(dtype=wp.int64),
                      pending_in: wp.array(dtype=wp.int32), pending_out: wp.array(dtype=wp.int32),
                      inv_delta: wp.float32, ctrl: wp.array(dtype=wp.int32),
                      visits: wp.array(dtype=wp.int32)):
    """Relax the out-edges of every pending node in the current bucket (reading ``label``, writing
    ``label_next``, a copy of it); carry the others.

    The control words are shared by every thread, so each thread touches them at most once and
    only when that changes them (a read is cheap; a write or atomic per relaxation by 10^5 threads
    on one address serialises: on an H100 that was most of a round's time). The relaxation count
    is kept per node (``visits``, written by its own thread only) and summed once at the end."""
    v = wp.tid()
    if pending_in[v] == 0:
        return
    pending_in[v] = 0       # only thread v touches pending_in[v]; this buffer is written next round
    lv = label[v]
    bv = sssp_bucket(lv, inv_delta)
    cur = ctrl[CTRL_BUCKET]
    if bv > cur:
        pending_out[v] = 1  # not this bucket's turn: keep it pending
        if bv < ctrl[CTRL_NEXT]:
            wp.atomic_min(ctrl, CTRL_NEXT, bv)
        return
    dv = sssp_dist(lv)
    seed = int(lv & LOW32)
    visits[v] = visits[v] + 1
    more = int(0)
    nxt = int(NO_BUCKET)
    for e in range(row[v], row[v + 1]):
        u = col[e]
        cand = sssp_pack(dv + w[e], seed)
        old = wp.atomic_min(label_next, u, cand)
        if cand < old:
            pending_out[u] = 1
            bu = sssp_bucket(cand, inv_delta)
            if bu <= cur:
                more = 1
            else:
                nxt = wp.min(nxt, bu)
    if more == 1 and ctrl[CTRL_MORE] == 0:
        ctrl[CTRL_MORE] = 1
    if nxt < ctrl[CTRL_NEXT]:
        wp.atomic_min(ctrl, CTRL_NEXT, nxt)


RELAX_SUM_SPAN = wp.constant(1024)


@wp.kernel
def sssp_relax_count_kernel(row: wp.array(dtype=wp.int32), visits: wp.array(dtype=wp.int32), n: int,
                            ctrl: wp.array(dtype=wp.int32), relaxations: wp.array(dtype=wp.int64)):
    """relaxations[0] += sum over nodes of visits x out-degree, one atomic per RELAX_SUM_SPAN nodes;
    relaxations[1], [2] = the loop's iterations and capped flag (so one host read gets all three)."""
    c = wp.tid()
    if c == 0:
        relaxations[1] = wp.int64(ctrl[CTRL_ITERS])
        relaxations[2] = wp.int64(ctrl[CTRL_CAPPED])
    total = wp.int64(0)
    for v in range(c * RELAX_SUM_SPAN, wp.min(n, (c + 1) * RELAX_SUM_SPAN)):
        total += wp.int64(visits[v]) * wp.int64(row[v + 1] - row[v])
    if total > wp.int64(0):
        wp.atomic_add(relaxations, 0, total)


@wp.kernel
def sssp_advance_kernel(ctrl: wp.array(dtype=wp.int32), max_iters: int, cond: wp.array(dtype=wp.int32)):
    """One thread: stay in the bucket while it got work, else jump to the next pending bucket."""
    if ctrl[CTRL_COND] == 0:
        return      # finished in the first half-step of the loop body
    ctrl[CTRL_ITERS] = ctrl[CTRL_ITERS] + 1
    if ctrl[CTRL_MORE] == 0:
        nxt = ctrl[CTRL_NEXT]
        if nxt == NO_BUCKET:
            ctrl[CTRL_COND] = 0
        else:
            ctrl[CTRL_BUCKET] = nxt
    ctrl[CTRL_MORE] = 0
    ctrl[CTRL_NEXT] = NO_BUCKET
    if ctrl[CTRL_ITERS] >= max_iters and ctrl[CTRL_COND] == 1:
        ctrl[CTRL_COND] = 0
        ctrl[CTRL_CAPPED] = 1
    cond[0] = ctrl[CTRL_COND]   # wp.capture_while needs a one-element condition array


@wp.kernel
def sssp_unpack_kernel(label: wp.array(dtype=wp.int64), dist: wp.array(dtype=wp.float32),
                       owner: wp.array(dtype=wp.int32)):
    """dist (inf where unreached) and owner seed index (-1 where unreached)."""
    v = wp.tid()
    lv = label[v]
    if lv == INF_LABEL:
        dist[v] = wp.inf
        owner[v] = -1
    else:
        dist[v] = sssp_dist(lv)
        owner[v] = wp.int32(lv & LOW32)


def edge_weights(row, col, f, nq: int, ne: int, alpha: float) -> wp.array:
    """Directed CSR weights (E,) float32."""
    w = wp.empty(max(ne, 1), dtype=wp.float32, device=f.device)
    if nq and ne:
        launch(sssp_weights_kernel, nq, [row, col, f, float(alpha), w], device=f.device)
    return w


def flood_fill(row, col, w, seeds, nq: int, ns: int, delta: float = float("inf"),
               max_iters: int | None = None, use_graph: bool = True, source_owner=None) -> dict:
    """Multi-source SSSP from all seeds at once.

    Args:
        row, col: CSR (nq+1,), (E,) int32.
        w: (E,) float32 positive weights.
        seeds: (S,) int32 node ids; seed index s owns label ... | s.
        nq, ns: node and seed counts.
        source_owner: optional (nq,) int32: every node v with source_owner[v] = s >= 0 is a source
            of seed s at distance 0 (the decoder passes the seeds' basins), used instead of
            ``seeds``; the flood then only labels the nodes outside them.
        delta: bucket width Δ (> 0; inf = frontier Bellman-Ford).
        max_iters: cap on loop iterations (default 4 * nq + 64); hitting it is reported.
        use_graph: on CUDA, run the loop as a CUDA graph with a conditional while node
            (wp.capture_while), no host sync per iteration. The CPU always uses a host loop.

    Returns:
        dict with ``label`` (nq,) int64, ``dist`` (nq,) float32, ``owner`` (nq,) int32,
        host ints ``iterations``, ``relaxations``, ``capped`` (1 if the cap stopped the loop),
        and ``graph`` (bool, whether a CUDA graph ran).
    """
    dev = w.device
    n = max(nq, 1)
    label = wp.empty(n, dtype=wp.int64, device=dev)
    label_b = wp.empty(n, dtype=wp.int64, device=dev)
    pa = wp.empty(n, dtype=wp.int32, device=dev)
    pb = wp.empty(n, dtype=wp.int32, device=dev)
    ctrl = wp.zeros(CTRL_SLOTS, dtype=wp.int32, device=dev)
    cond = wp.zeros(1, dtype=wp.int32, device=dev)
    relax = wp.zeros(3, dtype=wp.int64, device=dev)     # relaxations, iterations, capped
    visits = wp.empty(n, dtype=wp.int32, device=dev)
    dist = wp.empty(n, dtype=wp.float32, device=dev)
    owner = wp.empty(n, dtype=wp.int32, device=dev)
    if delta is None or delta <= 0 or delta != delta:
        raise ValueError(f"delta must be > 0 (inf for Bellman-Ford), got {delta!r}")
    inv_delta = 0.0 if delta == float("inf") else 1.0 / float(delta)
    cap = int(max_iters) if max_iters is not None else 4 * nq + 64
    ran_graph = False

    def start_sources():
        if source_owner is None:
            launch(sssp_seed_kernel, ns, [seeds, label, pa], device=dev)
        else:
            launch(sssp_source_kernel, nq, [source_owner, label, pa], device=dev)

    if nq:
        launch(sssp_init_kernel, nq, [label, pa, pb, visits], device=dev)
        if ns:
            start_sources()
            launch(sssp_ctrl_init_kernel, 1, [ctrl, cond], device=dev)

            def body():
                # two half-steps so the label and pending buffers swap back inside one body;
                # the final labels are in ``label`` whichever half-step finished
                wp.copy(label_b, label)
                launch(sssp_relax_kernel, nq, [row, col, w, label, label_b, pa, pb, inv_delta, ctrl, visits],
                       device=dev)
                launch(sssp_advance_kernel, 1, [ctrl, cap, cond], device=dev)
                wp.copy(label, label_b)
                launch(sssp_relax_kernel, nq, [row, col, w, label_b, label, pb, pa, inv_delta, ctrl, visits],
                       device=dev)
                launch(sssp_advance_kernel, 1, [ctrl, cap, cond], device=dev)

            def reset():
                launch(sssp_init_kernel, nq, [label, pa, pb, visits], device=dev)
                start_sources()
                launch(sssp_ctrl_init_kernel, 1, [ctrl, cond], device=dev)

            ran_graph = run_while(cond, body, dev, [sys.modules[__name__]], "flood fill", use_graph, reset)
        launch(sssp_unpack_kernel, nq, [label, dist, owner], device=dev)
        launch(sssp_relax_count_kernel, (nq + RELAX_SUM_SPAN - 1) // RELAX_SUM_SPAN,
               [row, visits, nq, ctrl, relax], device=dev)
    r = relax.numpy()
    return dict(label=label, dist=dist, owner=owner, iterations=int(r[1]), relaxations=int(r[0]),
                capped=int(r[2]), graph=ran_graph)
