"""Orientation repair: reverse the output faces that walk their shared edges the same way as their neighbours.

Why: kernels/faces.py orients each face by the DC normals voting at its junction. A sliver, or a
face whose junction lies across a fold, can get the wrong sign, and then both faces of an edge
walk it in the same direction: c3d_teapot at 512 had 402 such edges among 9.5k (61 after the
majority rounds below, 0 after ``unify_patches``), mostly where a pole fan's thin triangles meet
the next ring. A renderer then shades
those faces from behind and a user's normals flip.

Each round is data-parallel and deterministic (integer votes):

1. every edge used by exactly two faces votes: +1 ``agree`` to both when they walk it in opposite
   directions, +1 ``disagree`` to both when they walk it the same way;
2. a face's score is disagree - agree; across each disagreeing edge the face with the lower score
   (ties: the larger id) is blocked for the round, so two faces that disagree with each other
   never reverse together (they would stay inconsistent, and could swap back and forth);
3. every unblocked face with a positive score reverses (triangles ``(a, b, c) -> (a, c, b)``,
   quads ``(a, b, c, d) -> (a, d, c, b)``).

Reversing a face of score s removes s inconsistent edges and the reversed faces share no
disagreeing edge, so the count falls every round and the loop ends. The edge runs are sorted
once: the rounds only toggle a parity per face (the half-edge ids keep pointing at the original
rows), and the faces are rewritten at the end. Rounds stop when no face reverses, at most
``rounds`` times.

A majority rule only mends small islands: where a whole region's vote went wrong (the thin
triangles of c3d_beetle-alt, 1498 inconsistent edges left), its border faces agree with most of
their neighbours. So ``unify_patches`` then orients each patch of faces joined by two-face edges
one way, keeping the side that holds more faces. 23 meshes at 512, share of the output's area
facing like the reference (nearest reference sample's normal): mean 0.903 -> 0.921, up on 12
(beetle-alt 0.658 -> 0.995, camelhead 0.932 -> 0.999, Challenger 0.650 -> 0.758), down on 3
where crossing or two-sided parts join into one patch (teapot 0.976 -> 0.937, House1 0.599 ->
0.530, kenney_plat_flag 0.630 -> 0.464).
"""
from __future__ import annotations

import sys

import warp as wp

from .device_loop import loop_round_kernel, run_while
from .flips import flips_half_edges_kernel
from .launch import launch
from .primitives import read_slices
from .sparse_hash import sort_pairs, unique_sorted_on_device

# no FMA contraction, so CUDA rounds as the CPU backend does (the same mesh on both), and no
# adjoints (forward-only kernels), which halves compile time
wp.set_module_options({"fuse_fp": False, "enable_backward": False})

NO_OFFER_VALUE = 0x7FFFFFFFFFFFFFFF     # "no smaller root offered" (best's fill value)
NO_OFFER = wp.constant(wp.int64(NO_OFFER_VALUE))


@wp.func
def orient_half_edge(tris: wp.array2d(dtype=wp.int32), nt: int, quads: wp.array2d(dtype=wp.int32),
                     parity: wp.array(dtype=wp.int32), h: int) -> wp.vec3i:
    """(face id over triangles then quads, from, to) of half-edge h (3 t + i, then 3 nt + 4 q + i),
    walked backwards when the face's parity says it is reversed."""
    fi = int(0)
    a = int(0)
    b = int(0)
    if h < 3 * nt:
        fi = h / 3
        i = h % 3
        a = tris[fi, i]
        b = tris[fi, (i + 1) % 3]
    else:
        k = h - 3 * nt
        q = k / 4
        i = k % 4
        fi = nt + q
        a = quads[q, i]
        b = quads[q, (i + 1) % 4]
    if parity[fi] != 0:
        return wp.vec3i(fi, b, a)
    return wp.vec3i(fi, a, b)


@wp.func
def orient_edge_pair(run_start: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.int32),
                     tris: wp.array2d(dtype=wp.int32), nt: int, quads: wp.array2d(dtype=wp.int32),
                     parity: wp.array(dtype=wp.int32), r: int) -> wp.vec3i:
    """Edge run r: (face a, face b, 1 when both walk the edge the same way, else 0); the last
    entry is -1 when the edge does not have exactly two different faces."""
    s0 = run_start[r]
    if run_start[r + 1] - s0 != 2:
        return wp.vec3i(-1, -1, -1)
    a = orient_half_edge(tris, nt, quads, parity, vals[s0])
    b = orient_half_edge(tris, nt, quads, parity, vals[s0 + 1])
    if a[0] == b[0]:
        return wp.vec3i(-1, -1, -1)
    if a[1] == b[1]:
        return wp.vec3i(a[0], b[0], 1)
    return wp.vec3i(a[0], b[0], 0)


@wp.kernel
def orient_vote_kernel(run_start: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.int32),
                       tris: wp.array2d(dtype=wp.int32), nt: int, quads: wp.array2d(dtype=wp.int32),
                       parity: wp.array(dtype=wp.int32), agree: wp.array(dtype=wp.int32),
                       disagree: wp.array(dtype=wp.int32), inconsistent: wp.array(dtype=wp.int32)):
    e = orient_edge_pair(run_start, vals, tris, nt, quads, parity, wp.tid())
    if e[2] == 1:
        wp.atomic_add(disagree, e[0], 1)
        wp.atomic_add(disagree, e[1], 1)
        wp.atomic_add(inconsistent, 0, 1)
    elif e[2] == 0:
        wp.atomic_add(agree, e[0], 1)
        wp.atomic_add(agree, e[1], 1)


# orient_round_kernel's ctrl slots
CTRL_GO = 0             # 1 while another majority round is due
CTRL_DONE = 1           # rounds done
CTRL_REVERSED = 2       # faces reversed by the rounds, in all
CTRL_BEFORE = 3         # the first vote's inconsistent edges (-1 before it)
CTRL_NOW = 4            # the last vote's
CTRL_SLOTS = 5


@wp.kernel
def orient_ctrl_init_kernel(ctrl: wp.array(dtype=wp.int32)):
    """The majority rounds' state before the first vote."""
    ctrl[CTRL_GO] = 0
    ctrl[CTRL_DONE] = 0
    ctrl[CTRL_REVERSED] = 0
    ctrl[CTRL_BEFORE] = -1
    ctrl[CTRL_NOW] = 0


@wp.kernel
def orient_round_kernel(counts: wp.array(dtype=wp.int32), step: int, rounds: int, ctrl: wp.array(dtype=wp.int32)):
    """One thread, after a vote (``step`` 1 after a majority round, 0 for the first): add the last
    toggle's reversals, keep the inconsistent edge counts, and go on unless none is left, the
    rounds ran out or the last round reversed nothing; clear counts for the next round."""
    done = ctrl[CTRL_DONE] + step
    now = counts[0]
    k = counts[1]
    ctrl[CTRL_DONE] = done
    ctrl[CTRL_REVERSED] = ctrl[CTRL_REVERSED] + k
    if ctrl[CTRL_BEFORE] < 0:
        ctrl[CTRL_BEFORE] = now
    ctrl[CTRL_NOW] = now
    ctrl[CTRL_GO] = 1
    if now == 0 or done == rounds or (done > 0 and k == 0):
        ctrl[CTRL_GO] = 0
    counts[0] = 0
    counts[1] = 0


@wp.kernel
def orient_block_kernel(run_start: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.int32),
                        tris: wp.array2d(dtype=wp.int32), nt: int, quads: wp.array2d(dtype=wp.int32),
                        parity: wp.array(dtype=wp.int32), agree: wp.array(dtype=wp.int32),
                        disagree: wp.array(dtype=wp.int32), blocked: wp.array(dtype=wp.int32)):
    """Across a disagreeing edge, block the face with the lower score (ties: the larger id)."""
    e = orient_edge_pair(run_start, vals, tris, nt, quads, parity, wp.tid())
    if e[2] != 1:
        return
    fa = e[0]
    fb = e[1]
    sa = disagree[fa] - agree[fa]
    sb = disagree[fb] - agree[fb]
    if sa > sb or (sa == sb and fa < fb):
        blocked[fb] = 1
    else:
        blocked[fa] = 1


@wp.kernel
def orient_toggle_kernel(agree: wp.array(dtype=wp.int32), disagree: wp.array(dtype=wp.int32),
                         blocked: wp.array(dtype=wp.int32), parity: wp.array(dtype=wp.int32),
                         counts: wp.array(dtype=wp.int32)):
    """Reverse the unblocked faces that most of their edges disagree with; counts[1] += reversed."""
    fi = wp.tid()
    if disagree[fi] > agree[fi] and blocked[fi] == 0:
        parity[fi] = 1 - parity[fi]
        wp.atomic_add(counts, 1, 1)


@wp.kernel
def orient_rewrite_kernel(tris: wp.array2d(dtype=wp.int32), nt: int, quads: wp.array2d(dtype=wp.int32),
                          parity: wp.array(dtype=wp.int32)):
    """Reverse the faces of parity 1: (a, b, c) -> (a, c, b), (a, b, c, d) -> (a, d, c, b)."""
    fi = wp.tid()
    if parity[fi] == 0:
        return
    if fi < nt:
        b = tris[fi, 1]
        tris[fi, 1] = tris[fi, 2]
        tris[fi, 2] = b
    else:
        q = fi - nt
        b = quads[q, 1]
        quads[q, 1] = quads[q, 3]
        quads[q, 3] = b


@wp.kernel
def orient_iota_kernel(label: wp.array(dtype=wp.int32)):
    f = wp.tid()
    label[f] = f


@wp.kernel
def orient_hook_kernel(run_start: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.int32),
                       tris: wp.array2d(dtype=wp.int32), nt: int, quads: wp.array2d(dtype=wp.int32),
                       parity: wp.array(dtype=wp.int32), label: wp.array(dtype=wp.int32),
                       rel: wp.array(dtype=wp.int32), best: wp.array(dtype=wp.int64)):
    """Across a two-face edge, offer each face the other's root with the parity the edge implies
    (the same orientation as the neighbour when they agree, the opposite when they disagree); only a
    smaller root is offered, so a face's parity changes only with its root and the labels fall."""
    e = orient_edge_pair(run_start, vals, tris, nt, quads, parity, wp.tid())
    if e[2] < 0:
        return
    fa = e[0]
    fb = e[1]
    la = label[fa]
    lb = label[fb]
    if la < lb:
        wp.atomic_min(best, fb, (wp.int64(la) << wp.int64(1)) | wp.int64(rel[fa] ^ e[2]))
    elif lb < la:
        wp.atomic_min(best, fa, (wp.int64(lb) << wp.int64(1)) | wp.int64(rel[fb] ^ e[2]))


@wp.kernel
def orient_adopt_kernel(best: wp.array(dtype=wp.int64), label: wp.array(dtype=wp.int32),
                        rel: wp.array(dtype=wp.int32), changed: wp.array(dtype=wp.int32)):
    f = wp.tid()
    k = best[f]
    if k == NO_OFFER:
        return
    best[f] = NO_OFFER      # cleared for the next round
    nl = wp.int32(k >> wp.int64(1))
    if nl < label[f]:
        label[f] = nl
        rel[f] = wp.int32(k & wp.int64(1))
        changed[0] = 1


@wp.kernel
def orient_jump_kernel(label: wp.array(dtype=wp.int32), rel: wp.array(dtype=wp.int32),
                       label_out: wp.array(dtype=wp.int32), rel_out: wp.array(dtype=wp.int32),
                       changed: wp.array(dtype=wp.int32)):
    """Pointer jumping: root of the root, parities composed; changed[0] = 1 if a label moved."""
    f = wp.tid()
    r = label[f]
    label_out[f] = label[r]
    rel_out[f] = rel[f] ^ rel[r]
    if label[r] != r:
        changed[0] = 1


@wp.kernel
def orient_count_kernel(label: wp.array(dtype=wp.int32), rel: wp.array(dtype=wp.int32),
                        opposite: wp.array(dtype=wp.int32), size: wp.array(dtype=wp.int32)):
    f = wp.tid()
    wp.atomic_add(size, label[f], 1)
    wp.atomic_add(opposite, label[f], rel[f])


@wp.kernel
def orient_patch_edges_kernel(run_start: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.int32),
                              tris: wp.array2d(dtype=wp.int32), nt: int, quads: wp.array2d(dtype=wp.int32),
                              parity: wp.array(dtype=wp.int32), label: wp.array(dtype=wp.int32),
                              bad: wp.array(dtype=wp.int32)):
    """bad[root] += the patch's edges that both faces walk the same way."""
    e = orient_edge_pair(run_start, vals, tris, nt, quads, parity, wp.tid())
    if e[2] == 1:
        wp.atomic_add(bad, label[e[0]], 1)


@wp.kernel
def orient_unify_kernel(label: wp.array(dtype=wp.int32), rel: wp.array(dtype=wp.int32),
                        opposite: wp.array(dtype=wp.int32), size: wp.array(dtype=wp.int32),
                        parity: wp.array(dtype=wp.int32), flipped: wp.array(dtype=wp.int32),
                        n_flipped: wp.array(dtype=wp.int32)):
    """Turn the patch's minority (faces opposite to the root, or the root's side if those are more)."""
    f = wp.tid()
    r = label[f]
    flip_opposite = 2 * opposite[r] <= size[r]
    if (rel[f] == 1 and flip_opposite) or (rel[f] == 0 and not flip_opposite):
        parity[f] = 1 - parity[f]
        flipped[f] = 1
        wp.atomic_add(n_flipped, 0, 1)


@wp.kernel
def orient_undo_kernel(label: wp.array(dtype=wp.int32), bad_before: wp.array(dtype=wp.int32),
                       bad_after: wp.array(dtype=wp.int32), flipped: wp.array(dtype=wp.int32),
                       parity: wp.array(dtype=wp.int32), n_flipped: wp.array(dtype=wp.int32)):
    """A patch whose edges came out worse (odd cycles: self-intersections, non-orientable
    joins) keeps its majority-rule orientation."""
    f = wp.tid()
    r = label[f]
    if flipped[f] == 1 and bad_after[r] >= bad_before[r]:
        parity[f] = 1 - parity[f]
        wp.atomic_add(n_flipped, 0, -1)


def unify_patches(run_start, vals, nu: int, tris, nt: int, quads, parity, nf: int,
                  max_rounds: int = 256, use_graph: bool = True) -> wp.array:
    """Orient each patch (faces joined by two-face edges) one way, toggling ``parity`` in place.

    Roots by min-label hooking with pointer jumping (a patch's root is its smallest face id), each
    face's parity relative to its root composed along the way; then the patch's minority side is
    reversed (ties: the side opposite the root). Where a patch holds an odd cycle (crossing parts
    joined by the DC surface, a non-orientable join) no orientation fits all its edges, and the
    parities depend on the order of the hooks; such a patch keeps the majority rule's result
    unless its inconsistent edges fall. The hooking rounds and the final jumps run as device loops
    (``device_loop.run_while``: a CUDA graph each, captured per call, no host read per round). Returns the number of faces reversed as a (1,) int32 device array,
    read by the caller with its own counts (one host read)."""
    dev = parity.device
    label = wp.empty(nf, dtype=wp.int32, device=dev)
    launch(orient_iota_kernel, nf, [label], device=dev)
    rel = wp.zeros(nf, dtype=wp.int32, device=dev)
    label2 = wp.empty_like(label)
    rel2 = wp.empty_like(rel)
    best = wp.empty(nf, dtype=wp.int64, device=dev)
    changed = wp.zeros(1, dtype=wp.int32, device=dev)
    rounds = wp.zeros(1, dtype=wp.int32, device=dev)
    cond = wp.full(1, 1 if max_rounds > 0 else 0, dtype=wp.int32, device=dev)   # no round when max_rounds <= 0
    edge_args = [run_start, vals, tris, nt, quads, parity, label]

    def jump_twice():
        # label -> label2 -> label: the body leaves the labels where it found them (a graph
        # replays the same arrays every iteration)
        launch(orient_jump_kernel, nf, [label, rel, label2, rel2, changed], device=dev)
        launch(orient_jump_kernel, nf, [label2, rel2, label, rel, changed], device=dev)

    best.fill_(NO_OFFER_VALUE)

    def hook_round():
        launch(orient_hook_kernel, nu, edge_args + [rel, best], device=dev)
        launch(orient_adopt_kernel, nf, [best, label, rel, changed], device=dev)
        jump_twice()
        launch(loop_round_kernel, 1, [changed, rounds, int(max_rounds), cond], device=dev)

    def finish_round():     # finish the jumps: every face points at its root
        jump_twice()
        launch(loop_round_kernel, 1, [changed, rounds, 2147483647, cond], device=dev)

    def reset():
        launch(orient_iota_kernel, nf, [label], device=dev)
        rel.zero_()
        rounds.zero_()
        changed.zero_()
        best.fill_(NO_OFFER_VALUE)
        cond.fill_(1 if max_rounds > 0 else 0)

    mods = [sys.modules[__name__]]
    run_while(cond, hook_round, dev, mods, "orientation patches", use_graph, reset)
    cond.fill_(1)
    run_while(cond, finish_round, dev, mods, "orientation patches", use_graph)
    edge_args[-1] = label
    opposite = wp.zeros(nf, dtype=wp.int32, device=dev)
    size = wp.zeros(nf, dtype=wp.int32, device=dev)
    launch(orient_count_kernel, nf, [label, rel, opposite, size], device=dev)
    bad_before = wp.zeros(nf, dtype=wp.int32, device=dev)
    launch(orient_patch_edges_kernel, nu, edge_args + [bad_before], device=dev)
    flipped = wp.zeros(nf, dtype=wp.int32, device=dev)
    n_flipped = wp.zeros(1, dtype=wp.int32, device=dev)
    launch(orient_unify_kernel, nf, [label, rel, opposite, size, parity, flipped, n_flipped], device=dev)
    bad_after = wp.zeros(nf, dtype=wp.int32, device=dev)
    launch(orient_patch_edges_kernel, nu, edge_args + [bad_after], device=dev)
    launch(orient_undo_kernel, nf, [label, bad_before, bad_after, flipped, parity, n_flipped], device=dev)
    return n_flipped


def repair_orientation(tris, nt: int, quads, nquads: int, rounds: int = 8, unify: bool = True,
                       use_graph: bool = True) -> tuple:
    """Reverse the faces most of whose two-face edges disagree with them, then orient each patch
    one way (module docstring).

    Args:
        tris: (T', 3) int32 Warp array, the first ``nt`` rows are triangles (rewritten in place).
        quads: (Q', 4) int32 Warp array, the first ``nquads`` rows are quads (rewritten in place).
        rounds: at most this many majority rounds.
        unify: after them, orient every patch of faces joined by two-face edges one way
            (``unify_patches``).
        use_graph: on CUDA, run the patch labelling as CUDA graphs (no host read per round).

    Returns:
        (faces reversed in all, two-face edges still walked the same way by both faces,
        the same count before the repair).
    """
    dev = tris.device
    m = 3 * nt + 4 * nquads
    if m == 0:
        return 0, 0, 0
    keys = wp.empty(2 * m, dtype=wp.int64, device=dev)
    vals = wp.empty(2 * m, dtype=wp.int32, device=dev)
    launch(flips_half_edges_kernel, nt + nquads, [tris, nt, quads, keys, vals], device=dev)
    sort_pairs(keys, vals, m, key_bits=63)
    # the edge count is never read: the edge kernels run for all m runs, the empty ones past the
    # count skipped (``orient_edge_pair`` takes runs of two faces only)
    _, run_start, _ = unique_sorted_on_device(keys, m)
    nu = m
    nf = nt + nquads
    agree = wp.empty(nf, dtype=wp.int32, device=dev)
    disagree = wp.empty(nf, dtype=wp.int32, device=dev)
    blocked = wp.empty(nf, dtype=wp.int32, device=dev)
    parity = wp.zeros(nf, dtype=wp.int32, device=dev)
    # counts[0]: edges walked the same way (the vote), counts[1]: faces the last toggle reversed;
    # orient_round_kernel folds them into ctrl after each vote, and the rounds run as a device loop
    counts = wp.zeros(2, dtype=wp.int32, device=dev)
    ctrl = wp.empty(CTRL_SLOTS, dtype=wp.int32, device=dev)
    edge_args = [run_start, vals, tris, nt, quads, parity, agree, disagree]

    def vote(step: int):
        agree.zero_()
        disagree.zero_()
        launch(orient_vote_kernel, nu, edge_args + [counts], device=dev)
        launch(orient_round_kernel, 1, [counts, step, int(rounds), ctrl], device=dev)

    def start():
        launch(orient_ctrl_init_kernel, 1, [ctrl], device=dev)
        vote(0)

    def majority_round():
        blocked.zero_()
        launch(orient_block_kernel, nu, edge_args + [blocked], device=dev)
        launch(orient_toggle_kernel, nf, [agree, disagree, blocked, parity, counts], device=dev)
        vote(1)

    def reset():
        parity.zero_()
        counts.zero_()
        start()

    start()
    run_while(ctrl[CTRL_GO:CTRL_GO + 1], majority_round, dev, [sys.modules[__name__]], "orientation rounds",
              use_graph, reset)
    total_reversed, before, now = (int(x) for x in read_slices((ctrl, CTRL_REVERSED, 3)))   # one read
    if now and unify:
        unified = unify_patches(run_start, vals, nu, tris, nt, quads, parity, nf, use_graph=use_graph)
        counts.zero_()
        agree.zero_()
        disagree.zero_()
        launch(orient_vote_kernel, nu, edge_args + [counts], device=dev)
        now, n_unified = (int(x) for x in read_slices((counts, 0, 1), (unified, 0, 1)))   # one read
    else:
        n_unified = 0
    launch(orient_rewrite_kernel, nf, [tris, nt, quads, parity], device=dev)
    return total_reversed + n_unified, now, before
