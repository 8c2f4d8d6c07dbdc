"""Orientation repair: reverse the output faces whose neighbours mostly walk their shared edges the same way.

Why: kernels/faces.py orients each face by the DC normals voting at its junction. A sliver, or a
face whose junction lies across a fold, can get the wrong sign, and then both faces of an edge
walk it in the same direction: c3d_teapot at 512 had 402 such edges among 9.5k (61 after the
repair), mostly where a pole fan's thin triangles meet the next ring. A renderer then shades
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
``rounds`` times. Where the disagreeing faces form a patch larger than its
border (a whole part the vote got wrong) nothing changes: a majority rule only mends small islands.
"""
from __future__ import annotations

import warp as wp

from .flips import flips_half_edges_kernel
from .sparse_hash import sort_pairs, unique_sorted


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
                         reversed_count: wp.array(dtype=wp.int32)):
    fi = wp.tid()
    if disagree[fi] > agree[fi] and blocked[fi] == 0:
        parity[fi] = 1 - parity[fi]
        wp.atomic_add(reversed_count, 0, 1)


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


def repair_orientation(tris, nt: int, quads, nquads: int, rounds: int = 8) -> tuple:
    """Reverse the faces most of whose two-face edges disagree with them (module docstring).

    Args:
        tris: (T', 3) int32 Warp array, the first ``nt`` rows are triangles (rewritten in place).
        quads: (Q', 4) int32 Warp array, the first ``nquads`` rows are quads (rewritten in place).
        rounds: at most this many rounds.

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
    wp.launch(flips_half_edges_kernel, nt + nquads, [tris, nt, quads, keys, vals], device=dev)
    sort_pairs(keys, vals, m, key_bits=63)
    _, run_start, nu = unique_sorted(keys, m)
    nf = nt + nquads
    agree = wp.empty(nf, dtype=wp.int32, device=dev)
    disagree = wp.empty(nf, dtype=wp.int32, device=dev)
    blocked = wp.empty(nf, dtype=wp.int32, device=dev)
    parity = wp.zeros(nf, dtype=wp.int32, device=dev)
    inconsistent = wp.zeros(1, dtype=wp.int32, device=dev)
    reversed_count = wp.zeros(1, dtype=wp.int32, device=dev)
    edge_args = [run_start, vals, tris, nt, quads, parity, agree, disagree]
    before = None
    done = 0
    while True:
        agree.zero_()
        disagree.zero_()
        inconsistent.zero_()
        wp.launch(orient_vote_kernel, nu, edge_args + [inconsistent], device=dev)
        now = int(inconsistent.numpy()[0])
        if before is None:
            before = now
        if now == 0 or done == rounds:
            break
        last = int(reversed_count.numpy()[0])
        blocked.zero_()
        wp.launch(orient_block_kernel, nu, edge_args + [blocked], device=dev)
        wp.launch(orient_toggle_kernel, nf, [agree, disagree, blocked, parity, reversed_count], device=dev)
        done += 1
        if int(reversed_count.numpy()[0]) == last:
            break
    wp.launch(orient_rewrite_kernel, nf, [tris, nt, quads, parity], device=dev)
    return int(reversed_count.numpy()[0]), now, before
