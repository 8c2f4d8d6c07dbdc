"""Edge flips: re-triangulate a quad of two output triangles when the BDF samples prefer the other diagonal.

Why: in a short or thin quad ``(a, b, c), (a, c, d)`` of the original mesh the owner regions of
the two opposite vertices ``b, d`` can meet instead of ``a, c`` (the fronts cross the narrow
quad the short way), so faces.py emits ``(a, b, d), (b, c, d)``: two wrong faces per flipped
edge (3-4 % of the true edges on clean fields). The samples still know the answer: under a
triangulation the predicted BDF of a point is the largest barycentric coordinate of its
projection into the triangle holding it (the BDF definition), so the diagonal whose two
triangles explain the samples of the quad (crossings owned by its 4 vertices that project
inside it) with a clearly lower sum of squared residuals is the right one.

One round (all data-parallel, deterministic):

1. undirected edge keys of the output faces, sorted; an interior edge = a run of exactly two
   triangle half-edges. Where both walk it the same way (a sliver whose orientation vote went
   wrong), the larger triangle's orientation is the pair's (``flips_ordered``);
2. per interior edge ``(u, v)`` with opposite vertices ``x, y``: skip when ``x - y`` is already an
   edge (a flip would duplicate it) or the quad is not convex in its mean plane (a pair folded
   over ``u - v`` by less than ``fold_tol`` voxels still counts); otherwise sum
   the squared residuals of both triangulations over the samples owned by ``u, v, x, y`` that lie
   in the quad (inside under both, within ``max_dist`` of the planes). It is a candidate when the
   other diagonal is better by ``gain > rel_margin * ssr + abs_margin`` and by ``z`` standard
   deviations of the gain under the residual noise (``2 sigma sqrt(sum d^2)``, ``d`` the
   difference of the two predictions, ``sigma^2`` = the better residual per sample);
3. a candidate flips only when its gain beats (ties: the smaller edge index) every candidate among
   the other 4 edges of its two triangles, so flipped quads share no triangle; two winners that
   would create the same new edge keep the smaller index only;
4. winners rewrite their two triangles in place: ``(u, v, x), (v, u, y)`` -> ``(v, x, y), (x, u, y)``
   (the reference triangle's orientation). Every edge keeps its face count, so manifoldness is unchanged.

A later round fits again only the quads that the last round's flips changed; every other quad
keeps its sums (``flips_reuse_kernel``: the flips move no vertex and no sample).

A quad's sums run over chunks of at most FIT_CHUNK samples, one thread each, added in order
(``quad_fits``; no atomics), so the result is deterministic and the same on every device.
"""
from __future__ import annotations

import warp as wp

from .faces import faces_pair_key
from .launch import launch
from .owners import owner_inputs
from .primitives import PerSample, exclusive_totals, no_per_sample, per_sample, read_slices, voxel_scaled
from .sparse_hash import find_key, sort_pairs, unique_sorted_on_device

# no FMA contraction, so CUDA rounds as the CPU backend does (the same mesh on both), and no
# adjoints (forward-only kernels), which halves compile time
wp.set_module_options({"fuse_fp": False, "enable_backward": False})

# a filled 4-edge hole whose better split still leaves a mean squared BDF residual above this (rms
# 0.12) is reopened: 6 meshes at 512, 10 of 279 right holes and 69 of 242 wrong ones lie above it
FILL_MAX_MSR = 0.015
# the grid samples a surface about 1.8 times per voxel^2 (1 % of the right holes of 4+ voxels^2
# on King, camelhead and cow at 512 had fewer than 0.96, exact or at noise 0.05): a filled quad
# with under half a sample per voxel^2 covers no surface
FILL_MIN_AREA = wp.constant(4.0)
FILL_MIN_DENSITY = wp.constant(0.5)
NO_KEY = wp.constant(wp.int64(0x7FFFFFFFFFFFFFFF))
# the most samples one thread of ``quad_fits`` sums (a launch argument, read at each call, so a
# benchmark can compare chunk sizes in one process: benchmarks/chunk_sweep --fit)
FIT_CHUNK = 256
# whether ``quad_fits`` tests which samples lie in their quad in a pass of its own (one thread a
# sample) before the ordered sums: None = on CUDA only (a CUDA chunk thread reading 256 samples of
# its own run left neighbouring threads reading far-apart memory; on the CPU backend, one thread
# runs everything and the separate pass costs ~2.5x the flips stage). Same floats either way.
INSIDE_PASS = None


@wp.func
def flips_bary_n(p: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3, n: wp.vec3) -> wp.vec4:
    """``flips_bary`` with the triangle's normal n = (b - a) x (c - a) computed by the caller (once
    per triangle, not per sample)."""
    n2 = wp.dot(n, n)
    if n2 <= 0.0:
        return wp.vec4(-1.0, -1.0, -1.0, 1.0e30)
    wa = wp.dot(wp.cross(c - b, p - b), n) / n2
    wb = wp.dot(wp.cross(a - c, p - c), n) / n2
    wc = 1.0 - wa - wb
    d = wp.abs(wp.dot(p - a, n)) / wp.sqrt(n2)
    return wp.vec4(wa, wb, wc, d)


@wp.func
def flips_bary(p: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3) -> wp.vec4:
    """(w_a, w_b, w_c, distance to the plane) of p's projection into triangle abc; w = -1 if degenerate."""
    return flips_bary_n(p, a, b, c, wp.cross(b - a, c - a))


@wp.func
def flips_pred(p: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3, d: wp.vec3, nabc: wp.vec3, nacd: wp.vec3) -> wp.vec3:
    """Triangulation (a, b, c), (a, c, d) of quad abcd, with the two triangles' normals
    (``flips_bary_n``): (predicted BDF, min barycentric, plane distance)."""
    w1 = flips_bary_n(p, a, b, c, nabc)
    w2 = flips_bary_n(p, a, c, d, nacd)
    m1 = wp.min(w1[0], wp.min(w1[1], w1[2]))
    m2 = wp.min(w2[0], wp.min(w2[1], w2[2]))
    if m1 >= m2:
        return wp.vec3(wp.max(w1[0], wp.max(w1[1], w1[2])), m1, w1[3])
    return wp.vec3(wp.max(w2[0], wp.max(w2[1], w2[2])), m2, w2[3])


@wp.func
def flips_side(a: wp.vec3, b: wp.vec3, p: wp.vec3, n: wp.vec3) -> float:
    return wp.dot(wp.cross(b - a, p - a), n)


@wp.struct
class QuadFrame:
    """What every sample test of one quad q0 q1 q2 q3 shares: its bounding box grown by the
    plane distance and 1e-2 of its extent, and its four triangles' normals (both splits)."""
    bmin: wp.vec3
    bmax: wp.vec3
    n012: wp.vec3
    n023: wp.vec3
    n123: wp.vec3
    n130: wp.vec3


@wp.func
def flips_quad_frame(q0: wp.vec3, q1: wp.vec3, q2: wp.vec3, q3: wp.vec3, max_dist: float) -> QuadFrame:
    fr = QuadFrame()
    # a sample that passes both tests of flips_in_quad lies in the quad's bounding box grown by
    # max_dist (the plane distance) and 1e-2 of its extent (more than the barycentric tolerance): most
    # samples of the four seeds lie in their other faces, and this cheap test skips them (~3x faster)
    bmin = wp.min(wp.min(q0, q1), wp.min(q2, q3))
    bmax = wp.max(wp.max(q0, q1), wp.max(q2, q3))
    ext = bmax - bmin
    pad = max_dist + 1.0e-2 * wp.max(ext[0], wp.max(ext[1], ext[2]))
    fr.bmin = bmin - wp.vec3(pad, pad, pad)
    fr.bmax = bmax + wp.vec3(pad, pad, pad)
    fr.n012 = wp.cross(q1 - q0, q2 - q0)
    fr.n023 = wp.cross(q2 - q0, q3 - q0)
    fr.n123 = wp.cross(q2 - q1, q3 - q1)
    fr.n130 = wp.cross(q3 - q1, q0 - q1)
    return fr


@wp.func
def flips_in_quad(p: wp.vec3, q0: wp.vec3, q1: wp.vec3, q2: wp.vec3, q3: wp.vec3, fr: QuadFrame,
                  max_dist: float) -> wp.vec3:
    """(1, predicted BDF split along q0-q2, the same along q1-q3) when sample p lies in the quad
    under both splits (min barycentric >= -1e-3, within max_dist of the planes), else (0, 0, 0)."""
    if p[0] < fr.bmin[0] or p[1] < fr.bmin[1] or p[2] < fr.bmin[2] or p[0] > fr.bmax[0] or p[1] > fr.bmax[1] or (
            p[2] > fr.bmax[2]):
        return wp.vec3(0.0, 0.0, 0.0)
    s02 = flips_pred(p, q0, q1, q2, q3, fr.n012, fr.n023)
    if s02[1] < -1.0e-3 or s02[2] > max_dist:
        return wp.vec3(0.0, 0.0, 0.0)    # outside under the first split: the second needs no test
    s13 = flips_pred(p, q1, q2, q3, q0, fr.n123, fr.n130)
    if s13[1] < -1.0e-3 or s13[2] > max_dist:
        return wp.vec3(0.0, 0.0, 0.0)
    return wp.vec3(1.0, s02[0], s13[0])


@wp.func
def flips_quad_fit(o: wp.vec4i, q0: wp.vec3, q1: wp.vec3, q2: wp.vec3, q3: wp.vec3,
                   ocross: wp.array(dtype=wp.vec3), of: wp.array(dtype=wp.float32),
                   orow: wp.array(dtype=wp.int32), max_dist: float, lo: int, hi: int,
                   inside: wp.array(dtype=wp.uint8), at: int) -> wp.vec4:
    """Over the samples of seeds o[0..3] that lie in quad q0 q1 q2 q3 (``flips_in_quad``): (sum of
    squared residuals split along q0-q2, the same along q1-q3, sum of squared differences of the two
    predictions, number of samples). Only samples lo..hi-1 of the four seeds' runs, taken one after
    the other, are summed (one chunk of ``quad_fits``), in order. at >= 0: ``inside[at:]`` holds the
    test's answers for the quad's samples (``flips_inside_kernel``); at < 0: the test runs here.
    ocross, of: sample positions and BDF in owner order (``owner_samples``)."""
    ssr02 = float(0.0)
    ssr13 = float(0.0)
    dd = float(0.0)
    cnt = float(0.0)
    fr = flips_quad_frame(q0, q1, q2, q3, max_dist)
    base = int(0)
    for k in range(4):
        r0 = orow[o[k]]
        n = orow[o[k] + 1] - r0
        for jj in range(wp.max(lo - base, 0), wp.min(hi - base, n)):
            if at >= 0:
                if inside[at + base + jj] == wp.uint8(0):
                    continue
            j = r0 + jj
            # (after the mask: the test again, for its two predictions; the same answer)
            t = flips_in_quad(ocross[j], q0, q1, q2, q3, fr, max_dist)
            if t[0] == 0.0:
                continue
            fv = float(of[j])
            e02 = fv - t[1]
            e13 = fv - t[2]
            ssr02 += e02 * e02
            ssr13 += e13 * e13
            dp = t[1] - t[2]
            dd += dp * dp
            cnt += 1.0
        base += n
    return wp.vec4(ssr02, ssr13, dd, cnt)


@wp.func
def flips_run_total(o: wp.vec4i, orow: wp.array(dtype=wp.int32)) -> int:
    """Samples of seeds o[0..3] together."""
    return (orow[o[0] + 1] - orow[o[0]]) + (orow[o[1] + 1] - orow[o[1]]) + (orow[o[2] + 1] - orow[o[2]]) + (
        orow[o[3] + 1] - orow[o[3]])


@wp.kernel
def flips_chunk_count_kernel(nsamp: wp.array(dtype=wp.int32), chunk: int, chunks: wp.array(dtype=wp.int32)):
    """chunks[r] = how many chunks of ``chunk`` samples quad r's samples take."""
    r = wp.tid()
    chunks[r] = (nsamp[r] + chunk - 1) / chunk


@wp.kernel
def flips_chunk_map_kernel(chunks: wp.array(dtype=wp.int32), offsets: wp.array(dtype=wp.int32),
                           item: wp.array(dtype=wp.int32)):
    """item[offsets[r] + c] = r for each chunk c of quad r."""
    r = wp.tid()
    for c in range(chunks[r]):
        item[offsets[r] + c] = r


@wp.kernel
def flips_inside_kernel(soff: wp.array(dtype=wp.int32), n: int, owners: wp.array(dtype=wp.vec4i),
                        corners: wp.array(dtype=wp.vec4i), pos: wp.array(dtype=wp.vec3),
                        ocross: wp.array(dtype=wp.vec3), orow: wp.array(dtype=wp.int32), max_dist: float,
                        scale: PerSample, inside: wp.array(dtype=wp.uint8)):
    """inside[t] = ``flips_in_quad`` of slot t: sample t - soff[r] of quad r's four owner runs
    taken one after the other, r the last quad with soff[r] <= t (soff: the exclusive scan of the
    quads' sample counts). One thread a sample, so neighbouring threads read neighbouring samples."""
    t = wp.tid()
    lo = int(0)
    hi = n
    while hi - lo > 1:       # the last r with soff[r] <= t
        mid = (lo + hi) // 2
        if soff[mid] <= t:
            lo = mid
        else:
            hi = mid
    r = lo
    k = t - soff[r]
    o = owners[r]
    j = int(-1)
    base = int(0)
    for c in range(4):
        r0 = orow[o[c]]
        m = orow[o[c] + 1] - r0
        if j < 0 and k < base + m:
            j = r0 + k - base
        base += m
    q = corners[r]
    d = per_sample(max_dist, scale, q[0], 0)
    q0 = pos[q[0]]
    q1 = pos[q[1]]
    q2 = pos[q[2]]
    q3 = pos[q[3]]
    inside[t] = wp.uint8(int(flips_in_quad(ocross[j], q0, q1, q2, q3, flips_quad_frame(q0, q1, q2, q3, d), d)[0]))


@wp.kernel
def flips_chunk_fit_kernel(item: wp.array(dtype=wp.int32), offsets: wp.array(dtype=wp.int32),
                           owners: wp.array(dtype=wp.vec4i), corners: wp.array(dtype=wp.vec4i),
                           pos: wp.array(dtype=wp.vec3), ocross: wp.array(dtype=wp.vec3),
                           of: wp.array(dtype=wp.float32), orow: wp.array(dtype=wp.int32), max_dist: float,
                           scale: PerSample, chunk: int, inside: wp.array(dtype=wp.uint8),
                           soff: wp.array(dtype=wp.int32), partial: wp.array(dtype=wp.vec4)):
    """partial[i] = the quad fit of chunk i's samples (its quad's samples c chunk .. (c + 1) chunk - 1);
    ``scale`` column 0: max_dist per sample (a batched decode); ``inside``: flips_inside_kernel's, or
    empty (the test runs in the sum)."""
    i = wp.tid()
    r = item[i]
    lo = (i - offsets[r]) * chunk
    q = corners[r]
    at = int(-1)
    if inside.shape[0] > 0:
        at = soff[r]
    partial[i] = flips_quad_fit(owners[r], pos[q[0]], pos[q[1]], pos[q[2]], pos[q[3]], ocross, of, orow,
                                per_sample(max_dist, scale, q[0], 0), lo, lo + chunk, inside, at)


@wp.kernel
def flips_chunk_sum_kernel(chunks: wp.array(dtype=wp.int32), offsets: wp.array(dtype=wp.int32),
                           partial: wp.array(dtype=wp.vec4), fits: wp.array(dtype=wp.vec4)):
    """fits[r] = its chunks' partial sums, added in order (one chunk: exactly its sum)."""
    r = wp.tid()
    acc = wp.vec4(0.0, 0.0, 0.0, 0.0)
    for c in range(chunks[r]):
        if c == 0:
            acc = partial[offsets[r]]
        else:
            acc = acc + partial[offsets[r] + c]
    fits[r] = acc


def quad_fits(owners, corners, nsamp, n: int, pos, ocross, of, orow, max_dist: float, scale=None,
              extra=None) -> wp.array:
    """``flips_quad_fit`` of n quads, (n,) vec4: quad r has owner seeds owners[r] and corner vertices
    corners[r] (vec4i), and nsamp[r] samples in its owners' runs (0: skip it, fit zero).

    Why chunks: summed in one thread per quad, the few quads with thousands of samples (large
    faces at 1024^3: up to 7.5k on Nefertiti, against a median of 214) set the kernel's time on a
    GPU, one slow thread each (the flip gain took 4.7 ms a round on an H100). Each thread now sums
    at most FIT_CHUNK samples (count -> scan -> write), and the partial sums are added in order,
    so the result is deterministic and the same on every device. For a quad whose owners hold
    at most FIT_CHUNK samples it is the plain sum; a larger one rounds differently from one
    running float32 sum (relative 1e-6), which can move a decision at a near-tie.
    scale: a ``PerSample`` with max_dist per sample (column 0) in a batched decode.
    extra: optional int32 slices ``(array, start, count)`` read with the chunk total (its one host
    read); then returns ``(fits, their values)``."""
    dev = pos.device
    if scale is None:
        scale = no_per_sample()
    fits = wp.empty(max(n, 1), dtype=wp.vec4, device=dev)
    if n == 0:
        return fits if extra is None else (fits, read_slices(*extra))
    chunks = wp.empty(n, dtype=wp.int32, device=dev)
    offsets = wp.empty(n, dtype=wp.int32, device=dev)
    chunk = int(FIT_CHUNK)
    if chunk < 1:
        raise ValueError(f"flips.FIT_CHUNK must be a positive int, got {FIT_CHUNK!r}")
    launch(flips_chunk_count_kernel, n, [nsamp, chunk, chunks], device=dev)
    # which samples lie in their quad, one thread a sample, then the ordered sums over them, one
    # thread a chunk: the same terms in the same order as testing inside the sum, so the same
    # floats. Only where threads run side by side: on the CPU backend the test in the sum is cheaper.
    two_pass = dev.is_cuda if INSIDE_PASS is None else bool(INSIDE_PASS)
    soff = wp.empty(n if two_pass else 1, dtype=wp.int32, device=dev)     # the quads' first samples
    scans = ((chunks, offsets, n), (nsamp, soff, n)) if two_pass else ((chunks, offsets, n),)
    (total, *samples), vals = exclusive_totals(*scans, extra=extra or ())
    partial = wp.empty(max(total, 1), dtype=wp.vec4, device=dev)
    if total:
        # the samples' int32 scan (soff) holds at most total * chunk; past 2^31 the sums test inline
        two_pass = two_pass and total * chunk < 2 ** 31
        inside = wp.empty(samples[0] if two_pass else 0, dtype=wp.uint8, device=dev)
        if two_pass:
            launch(flips_inside_kernel, samples, [soff, n, owners, corners, pos, ocross, orow, float(max_dist),
                                                  scale, inside], device=dev)
        item = wp.empty(total, dtype=wp.int32, device=dev)
        launch(flips_chunk_map_kernel, n, [chunks, offsets, item], device=dev)
        launch(flips_chunk_fit_kernel, total, [item, offsets, owners, corners, pos, ocross, of, orow,
                                               float(max_dist), scale, chunk, inside, soff, partial], device=dev)
    launch(flips_chunk_sum_kernel, n, [chunks, offsets, partial, fits], device=dev)
    return fits if extra is None else (fits, vals)


@wp.func
def flips_ordered(tris: wp.array2d(dtype=wp.int32), pos: wp.array(dtype=wp.vec3), h1: int, h2: int) -> wp.vec2i:
    """The two half-edges (3 t + i) of an interior edge u-v, the reference triangle first: the one
    that walks u -> v while the other walks v -> u (consistent orientation), or, where both walk
    it the same way (a sliver the orientation vote got wrong), the larger one, whose orientation
    the flipped pair takes. (-1, -1) when the two triangles do not share the edge."""
    t1 = h1 / 3
    i1 = h1 % 3
    t2 = h2 / 3
    i2 = h2 % 3
    u = tris[t1, i1]
    v = tris[t1, (i1 + 1) % 3]
    a = tris[t2, i2]
    b = tris[t2, (i2 + 1) % 3]
    if a == v and b == u:
        return wp.vec2i(h1, h2)
    if a != u or b != v:
        return wp.vec2i(-1, -1)
    x = tris[t1, (i1 + 2) % 3]
    y = tris[t2, (i2 + 2) % 3]
    area1 = wp.length(wp.cross(pos[v] - pos[u], pos[x] - pos[u]))
    area2 = wp.length(wp.cross(pos[v] - pos[u], pos[y] - pos[u]))
    if area2 > area1:
        return wp.vec2i(h2, h1)
    return wp.vec2i(h1, h2)


@wp.kernel
def flips_candidate_kernel(run_start: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.int32),
                           unique: wp.array(dtype=wp.int64), n_unique: wp.array(dtype=wp.int32),
                           tris: wp.array2d(dtype=wp.int32), nt: int, pos: wp.array(dtype=wp.vec3),
                           orow: wp.array(dtype=wp.int32), fold_tol: float, scale: PerSample,
                           owners: wp.array(dtype=wp.vec4i), corners: wp.array(dtype=wp.vec4i),
                           nsamp: wp.array(dtype=wp.int32), status: wp.array(dtype=wp.int32)):
    """status[r] = 1 when interior edge r = (u, v) with opposite vertices x, y is a convex quad
    worth testing (its quad fit then gets owners (u, v, x, y), corners (v, x, u, y) and nsamp
    samples), else 0. Launched for a bound on the edge count n_unique[0] (threads past it: 0)."""
    r = wp.tid()
    status[r] = 0
    nsamp[r] = 0
    nu = n_unique[0]
    if r >= nu:
        return
    s0 = run_start[r]
    if run_start[r + 1] - s0 != 2:
        return
    if vals[s0] >= 3 * nt or vals[s0 + 1] >= 3 * nt:
        return
    hh = flips_ordered(tris, pos, vals[s0], vals[s0 + 1])
    if hh[0] < 0:
        return
    t1 = hh[0] / 3
    i1 = hh[0] % 3
    t2 = hh[1] / 3
    i2 = hh[1] % 3
    u = tris[t1, i1]
    v = tris[t1, (i1 + 1) % 3]
    x = tris[t1, (i1 + 2) % 3]
    y = tris[t2, (i2 + 2) % 3]
    if x == y:
        return
    if find_key(unique, nu, faces_pair_key(x, y)) >= 0:
        return
    pu = pos[u]
    pv = pos[v]
    px = pos[x]
    py = pos[y]
    n = wp.cross(pv - pu, px - pu) + wp.cross(pu - pv, py - pv)
    # convex in the mean plane: u, v on opposite sides of x-y (the new pair does not fold), and x, y
    # on opposite sides of u-v unless one of them lies within fold_tol of the line u-v: a sliver
    # laid over its neighbour by the vertices' placement error (the pole fans of c3d_teapot). A
    # genuine sharp ridge folds too, but with its apex far from the edge.
    if flips_side(px, py, pu, n) * flips_side(px, py, pv, n) >= 0.0:
        return
    if flips_side(pu, pv, px, n) * flips_side(pu, pv, py, n) >= 0.0:
        e = pv - pu
        el = wp.length(e)
        dx = wp.length(wp.cross(e, px - pu))
        dy = wp.length(wp.cross(e, py - pu))
        if wp.min(dx, dy) >= per_sample(fold_tol, scale, u, 1) * el:
            return
    # current: (u, v, x), (v, u, y) = quad (v, x, u, y) split along v-u;
    # alternative: (v, x, y), (x, u, y), the same quad split along x-y
    o = wp.vec4i(u, v, x, y)
    owners[r] = o
    corners[r] = wp.vec4i(v, x, u, y)
    nsamp[r] = flips_run_total(o, orow)
    status[r] = 1


@wp.kernel
def flips_gain_kernel(status: wp.array(dtype=wp.int32), fits: wp.array(dtype=wp.vec4),
                      rel_margin: float, abs_margin: float, z: float, min_samples: int,
                      gain: wp.array(dtype=wp.float32)):
    """gain[r] = how much better the other diagonal explains quad r's samples, when significant
    (status[r] = 2), else -1."""
    r = wp.tid()
    gain[r] = -1.0
    if status[r] == 0:
        return
    fit = fits[r]
    ssr_cur = fit[0]
    ssr_alt = fit[1]
    dd = fit[2]
    cnt = int(fit[3])
    if cnt < min_samples:
        return
    g = ssr_cur - ssr_alt
    sigma2 = ssr_alt / float(cnt)
    if g > rel_margin * ssr_cur + abs_margin and g > z * 2.0 * wp.sqrt(sigma2 * dd):
        gain[r] = g
        status[r] = 2


@wp.kernel
def flips_reuse_kernel(unique: wp.array(dtype=wp.int64), status: wp.array(dtype=wp.int32),
                       owners: wp.array(dtype=wp.vec4i), corners: wp.array(dtype=wp.vec4i),
                       nsamp: wp.array(dtype=wp.int32), prev_unique: wp.array(dtype=wp.int64), prev_nu: int,
                       prev_status: wp.array(dtype=wp.int32), prev_owners: wp.array(dtype=wp.vec4i),
                       prev_corners: wp.array(dtype=wp.vec4i), reuse: wp.array(dtype=wp.int32)):
    """reuse[r] = the previous round's index of candidate edge r when that round fitted the same
    quad (same owner seeds and corners; the flips move no vertex and no sample), else -1. A
    reused quad is not fitted again (nsamp[r] = 0)."""
    r = wp.tid()
    reuse[r] = -1
    if status[r] == 0:
        return
    pr = find_key(prev_unique, prev_nu, unique[r])
    if pr < 0:
        return
    if prev_status[pr] == 0:
        return
    o = owners[r]
    po = prev_owners[pr]
    c = corners[r]
    pc = prev_corners[pr]
    for k in range(4):
        if o[k] != po[k] or c[k] != pc[k]:
            return
    reuse[r] = pr
    nsamp[r] = 0


@wp.kernel
def flips_reuse_fits_kernel(reuse: wp.array(dtype=wp.int32), prev_fits: wp.array(dtype=wp.vec4),
                            fits: wp.array(dtype=wp.vec4)):
    r = wp.tid()
    pr = reuse[r]
    if pr >= 0:
        fits[r] = prev_fits[pr]


STATUS_SPAN = wp.constant(1024)


@wp.kernel
def flips_status_count_kernel(status: wp.array(dtype=wp.int32), n: int, stats: wp.array(dtype=wp.int32)):
    """stats[0] += edges with status >= 1 (examined), stats[1] += status 2 (candidates); one
    atomic per STATUS_SPAN edges, not one per edge on a single address."""
    c = wp.tid()
    examined = int(0)
    cand = int(0)
    for r in range(c * STATUS_SPAN, wp.min(n, (c + 1) * STATUS_SPAN)):
        st = status[r]
        if st >= 1:
            examined += 1
        if st == 2:
            cand += 1
    if examined > 0:
        wp.atomic_add(stats, 0, examined)
    if cand > 0:
        wp.atomic_add(stats, 1, cand)


@wp.func
def flips_beats(gain: wp.array(dtype=wp.float32), r: int, other: int) -> int:
    """1 when candidate r beats edge other (higher gain, ties to the smaller index)."""
    if other < 0 or other == r:
        return 1
    go = gain[other]
    if go < 0.0:
        return 1
    gr = gain[r]
    if gr > go:
        return 1
    if gr == go and r < other:
        return 1
    return 0


@wp.kernel
def flips_select_kernel(run_start: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.int32),
                        unique: wp.array(dtype=wp.int64), nu: int, tris: wp.array2d(dtype=wp.int32),
                        gain: wp.array(dtype=wp.float32), new_keys: wp.array(dtype=wp.int64),
                        order: wp.array(dtype=wp.int32)):
    r = wp.tid()
    new_keys[r] = NO_KEY
    order[r] = r
    if gain[r] < 0.0:
        return
    s0 = run_start[r]
    win = int(1)
    for s in range(2):
        h = vals[s0 + s]
        t = h / 3
        for i in range(3):
            e = find_key(unique, nu, faces_pair_key(tris[t, i], tris[t, (i + 1) % 3]))
            if flips_beats(gain, r, e) == 0:
                win = 0
    if win == 1:
        h1 = vals[s0]
        t1 = h1 / 3
        i1 = h1 % 3
        x = tris[t1, (i1 + 2) % 3]
        h2 = vals[s0 + 1]
        y = tris[h2 / 3, (h2 % 3 + 2) % 3]
        new_keys[r] = faces_pair_key(x, y)


@wp.kernel
def flips_apply_kernel(sorted_new: wp.array(dtype=wp.int64), sorted_edge: wp.array(dtype=wp.int32),
                       run_start: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.int32),
                       tris: wp.array2d(dtype=wp.int32), pos: wp.array(dtype=wp.vec3),
                       flipped: wp.array(dtype=wp.int32)):
    i = wp.tid()
    k = sorted_new[i]
    if k == NO_KEY:
        return
    if i > 0:
        if sorted_new[i - 1] == k:
            return      # the same new edge from two quads: the first (smaller index) only
    r = sorted_edge[i]
    s0 = run_start[r]
    hh = flips_ordered(tris, pos, vals[s0], vals[s0 + 1])
    t1 = hh[0] / 3
    i1 = hh[0] % 3
    t2 = hh[1] / 3
    i2 = hh[1] % 3
    u = tris[t1, i1]
    v = tris[t1, (i1 + 1) % 3]
    x = tris[t1, (i1 + 2) % 3]
    y = tris[t2, (i2 + 2) % 3]
    tris[t1, 0] = v
    tris[t1, 1] = x
    tris[t1, 2] = y
    tris[t2, 0] = x
    tris[t2, 1] = u
    tris[t2, 2] = y
    wp.atomic_add(flipped, 0, 1)


def flip_edges(tris, nt: int, quads, nquads: int, pos, crossing, f, owner, nq: int, ns: int, voxel: float,
               rounds: int = 2, max_dist: float = 2.0, rel_margin: float = 0.25, abs_margin: float = 1e-3,
               z: float = 2.0, min_samples: int = 3, fold_tol: float = 1.0, owner_rows=None,
               samples=None) -> tuple:
    """Flip interior edges whose quad's samples prefer the other diagonal (see the module docstring).

    Args:
        tris: (T', 3) int32 Warp array, the first ``nt`` rows are triangles (rewritten in place).
        quads, nquads: the 4-cycle faces (their edges count for duplicates; they are not flipped).
        pos: (ns,) vec3 vertex positions; crossing, f, owner: per dual node sample position, BDF, owner seed.
        voxel: voxel size (world); ``max_dist`` is in voxels. A ``primitives.SampleVoxels`` in a
            batched decode.
        z: significance of the gain in noise standard deviations. 2 rather than 3 (23 meshes
            at 512): recall 0.837 -> 0.839 on exact fields, 0.565 -> 0.566 at noise 0.05,
            precision up as well; rel_margin 0.1, more rounds or max_dist 3 gained nothing.
        fold_tol: a pair folded over its edge (x, y on one side of u-v) is still a candidate when x or
            y lies within this many voxels of the line u-v (6 game/scan meshes at 512,
            recall: 0 / 0.5 / 1 / 2 / unlimited -> 0.7730 / 0.7761 / 0.7772 / 0.7774 / 0.7778, but
            unlimited flipped c3d_suzanne's sharp ridges: 0.966 -> 0.941; 1 keeps it).

    Returns:
        (tris, number of flips, number of convex interior quads examined in the first round).
    """
    dev = tris.device
    if nt < 2:
        return tris, 0, 0
    orow, ocross, of = owner_inputs(owner_rows, samples, owner, crossing, f, nq, ns)
    (dist_w, fold_w), scale = voxel_scaled(voxel, lambda v: max_dist * v, lambda v: fold_tol * v)
    m = 3 * nt + 4 * nquads
    flipped = wp.zeros(1, dtype=wp.int32, device=dev)
    examined, n_flipped = 0, 0
    prev = None     # the previous round's edges, quads and fits
    for rnd in range(rounds):
        keys = wp.empty(2 * m, dtype=wp.int64, device=dev)
        vals = wp.empty(2 * m, dtype=wp.int32, device=dev)
        launch(flips_half_edges_kernel, nt + nquads, [tris, nt, quads, keys, vals], device=dev)
        sort_pairs(keys, vals, m, key_bits=63)
        # the edge count stays on the device until the fits read their chunk total: the candidate
        # arrays are laid out for the m half-edges, and the count comes back with that total
        unique, run_start, n_unique = unique_sorted_on_device(keys, m)
        owners = wp.empty(m, dtype=wp.vec4i, device=dev)
        corners = wp.empty(m, dtype=wp.vec4i, device=dev)
        nsamp = wp.empty(m, dtype=wp.int32, device=dev)
        status = wp.empty(m, dtype=wp.int32, device=dev)
        launch(flips_candidate_kernel, m, [run_start, vals, unique, n_unique, tris, nt, pos, orow,
                                           fold_w, scale, owners, corners, nsamp, status], device=dev)
        reuse = None
        if prev is not None:
            # only the quads around the last round's flips changed: the others keep their fits
            # (same values, so the same decisions; the fits are most of the stage's time)
            reuse = wp.empty(m, dtype=wp.int32, device=dev)
            launch(flips_reuse_kernel, m, [unique, status, owners, corners, nsamp, prev["unique"], prev["nu"],
                                           prev["status"], prev["owners"], prev["corners"], reuse], device=dev)
        fits, (nu,) = quad_fits(owners, corners, nsamp, m, pos, ocross, of, orow, dist_w, scale,
                                extra=[(n_unique, 0, 1)])
        nu = int(nu)
        if reuse is not None:
            launch(flips_reuse_fits_kernel, nu, [reuse, prev["fits"], fits], device=dev)
        gain = wp.empty(nu, dtype=wp.float32, device=dev)
        launch(flips_gain_kernel, nu, [status, fits, float(rel_margin), float(abs_margin), float(z),
                                       int(min_samples), gain], device=dev)
        stats = wp.zeros(2, dtype=wp.int32, device=dev)
        launch(flips_status_count_kernel, (nu + STATUS_SPAN - 1) // STATUS_SPAN, [status, nu, stats], device=dev)
        # flip before reading whether there is any candidate (without one, no edge wins and nothing
        # flips): the read then has this round's flips too, and no read is left after the last round
        new_keys = wp.empty(2 * nu, dtype=wp.int64, device=dev)
        order = wp.empty(2 * nu, dtype=wp.int32, device=dev)
        launch(flips_select_kernel, nu, [run_start, vals, unique, nu, tris, gain, new_keys, order], device=dev)
        sort_pairs(new_keys, order, nu, key_bits=63)
        launch(flips_apply_kernel, nu, [new_keys, order, run_start, vals, tris, pos, flipped], device=dev)
        st = read_slices((stats, 0, 2), (flipped, 0, 1))
        if rnd == 0:
            examined = int(st[0])
        n_flipped = int(st[2])
        if int(st[1]) == 0:
            break
        prev = dict(unique=unique, nu=nu, status=status, owners=owners, corners=corners, fits=fits)
    return tris, n_flipped, examined


@wp.kernel
def flips_half_edges_kernel(tris: wp.array2d(dtype=wp.int32), nt: int, quads: wp.array2d(dtype=wp.int32),
                            keys: wp.array(dtype=wp.int64), vals: wp.array(dtype=wp.int32)):
    """Undirected edge keys of every output face; vals = half-edge id 3 t + i (quads: 3 nt + 4 q + i)."""
    fi = wp.tid()
    if fi < nt:
        for i in range(3):
            keys[3 * fi + i] = faces_pair_key(tris[fi, i], tris[fi, (i + 1) % 3])
            vals[3 * fi + i] = 3 * fi + i
    else:
        q = fi - nt
        base = 3 * nt + 4 * q
        for i in range(4):
            keys[base + i] = faces_pair_key(quads[q, i], quads[q, (i + 1) % 4])
            vals[base + i] = base + i
