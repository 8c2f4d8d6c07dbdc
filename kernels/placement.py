"""Decoder stage "placement": each vertex at sub-voxel accuracy from its region's BDF samples.

Runs after the faces stage: ``place_vertices`` fits every seed from the BDF samples of its
region and its decoded faces ("fit" / "regress"), ``anchor_nodes`` gives noisy fields smoothed
starting nodes, ``fitted_vertices`` marks the vertices whose fit succeeded (the output refit
keeps them fixed). Kernels are prefixed ``place_``.
"""
import math

import warp as wp

from .launch import launch
from .primitives import PerSample, csr_col_kernel, csr_row_kernel, no_per_sample, per_sample, voxel_scaled
from .seeds import nms_pack
from .sparse_hash import find_segment, sort_group_keys

# no FMA contraction, so CUDA rounds as the CPU backend does (the same mesh on both), and no
# adjoints (forward-only kernels), which halves compile time
wp.set_module_options({"fuse_fp": False, "enable_backward": False})

# Regression placement: a sample joins a face's fit only when its DC normal is within ~18 degrees
# of the face's normal. Across a sharp edge the samples of the next face lie on another plane and
# follow another linear BDF; while the vertices are still off (a noisy field), they fall inside
# the face and tilt its plane (khronos_BoxTextured at noise 0.05: corners 2 voxels off, recall
# 0 -> corners exact, recall 1). Swept on 10 meshes at noise 0.05: cos 0.7 / 0.8 / 0.9 / 0.95 /
# 0.98 / 0.995 gave recall 0.617 / 0.633 / 0.634 / 0.639 / 0.636 / 0.638.
NORMAL_AGREE = wp.constant(0.95)
# How far a noisy field's regression may move a vertex from its seed, in noise sigmas of the
# predicted BDF change at the seed (place_regress_kernel). 10 meshes at noise 0.05, mean recall:
# 3 / 5 / 8 / 12 / 20 -> 0.631 / 0.638 / 0.644 / 0.643 / 0.643 (0.624 without this rule).
SEED_NOISE_SIGMAS = wp.constant(8.0)

@wp.kernel
def place_group_keys_kernel(group: wp.array(dtype=wp.int32), keys: wp.array(dtype=wp.int64),
                          vals: wp.array(dtype=wp.int32)):
    """keys[i] = group[i] << 32 | i (groups < 0 sort last), for a CSR of items by group."""
    i = wp.tid()
    gi = group[i]
    if gi < 0:
        gi = 2147483647
    keys[i] = (wp.int64(gi) << wp.int64(32)) | wp.int64(i)
    vals[i] = i


@wp.kernel
def place_face_keys_kernel(tris: wp.array2d(dtype=wp.int32), keys: wp.array(dtype=wp.int64),
                         vals: wp.array(dtype=wp.int32)):
    """keys[3t+c] = vertex << 32 | t: a CSR of faces by vertex."""
    t = wp.tid()
    for c in range(3):
        keys[3 * t + c] = (wp.int64(tris[t, c]) << wp.int64(32)) | wp.int64(t)
        vals[3 * t + c] = t


@wp.kernel
def place_init_pos_kernel(seeds: wp.array(dtype=wp.int32), crossing: wp.array(dtype=wp.vec3),
                        out: wp.array(dtype=wp.vec3)):
    """Initial vertex position: the seed's crossing point (within ~1 voxel of the vertex)."""
    s = wp.tid()
    out[s] = crossing[seeds[s]]


@wp.kernel
def place_fix_kernel(mask: wp.array(dtype=wp.int32), fixed_pos: wp.array(dtype=wp.vec3), x: wp.array(dtype=wp.vec3)):
    """x[s] = fixed_pos[s] for the fixed vertices (mask[s] != 0)."""
    s = wp.tid()
    if mask[s] != 0:
        x[s] = fixed_pos[s]


@wp.kernel
def place_fitted_kernel(x: wp.array(dtype=wp.vec3), seeds: wp.array(dtype=wp.int32), anchors: wp.array(dtype=wp.int32),
                      crossing: wp.array(dtype=wp.vec3), fitted: wp.array(dtype=wp.int32)):
    """fitted[s] = 1 unless vertex s sits exactly at its seed's crossing or at its anchor's."""
    s = wp.tid()
    p = x[s]
    a = crossing[seeds[s]]
    b = crossing[anchors[s]]
    at_seed = p[0] == a[0] and p[1] == a[1] and p[2] == a[2]
    at_anchor = p[0] == b[0] and p[1] == b[1] and p[2] == b[2]
    fitted[s] = wp.where(at_seed or at_anchor, 0, 1)


def fitted_vertices(x, seeds, ns: int, crossing, start=None) -> wp.array:
    """(S,) int32: 1 for the vertices ``place_vertices`` fitted, 0 for those its fit left where it
    starts or falls back (the seed's crossing, or ``start``'s: a reset, or fewer than two usable faces)."""
    out = wp.empty(max(ns, 1), dtype=wp.int32, device=x.device)
    if ns:
        launch(place_fitted_kernel, ns, [x, seeds, seeds if start is None else start, crossing, out], device=x.device)
    return out


vec5 = wp.types.vector(length=5, dtype=wp.float32)


@wp.func
def place_face_others(tris: wp.array2d(dtype=wp.int32), t: int, s: int) -> wp.vec2i:
    """The two vertices of face t other than s, in the face's order."""
    a = tris[t, 0]
    b = tris[t, 1]
    if a == s:
        a = tris[t, 2]
    elif b == s:
        b = tris[t, 2]
    return wp.vec2i(a, b)


@wp.func
def place_fan_frame(x_in: wp.array(dtype=wp.vec3), tris: wp.array2d(dtype=wp.int32), t: int, s: int) -> wp.vec4:
    """(unit normal n, |(p_a - x_s) x (p_b - x_s)|) of face t seen from its vertex s; all zero
    when the face is degenerate (no plane, or its edge opposite s has no length)."""
    o = place_face_others(tris, t, s)
    v = x_in[s]
    pa = x_in[o[0]]
    pb = x_in[o[1]]
    n = wp.cross(pa - v, pb - v)
    nl = wp.length(n)
    if nl < 1.0e-20 or wp.length(pb - pa) < 1.0e-20:
        return wp.vec4(0.0, 0.0, 0.0, 0.0)
    n = n / nl
    return wp.vec4(n[0], n[1], n[2], nl)


@wp.func
def place_barycentrics_framed(x_in: wp.array(dtype=wp.vec3), tris: wp.array2d(dtype=wp.int32), t: int, s: int,
                            p: wp.vec3, frame: wp.vec4) -> wp.vec4:
    """``place_barycentrics`` with the face's ``place_fan_frame`` computed by the caller (once per
    face, not once per sample)."""
    nl = frame[3]
    if nl == 0.0:
        return wp.vec4(0.0, 0.0, 0.0, 0.0)
    n = wp.vec3(frame[0], frame[1], frame[2])
    o = place_face_others(tris, t, s)
    v = x_in[s]
    pa = x_in[o[0]]
    pb = x_in[o[1]]
    q = p - n * wp.dot(p - v, n)
    wv = wp.dot(wp.cross(pa - q, pb - q), n) / nl
    wa_ = wp.dot(wp.cross(pb - q, v - q), n) / nl
    return wp.vec4(wv, wa_, 1.0 - wv - wa_, 1.0)


@wp.func
def place_barycentrics(x_in: wp.array(dtype=wp.vec3), tris: wp.array2d(dtype=wp.int32), t: int, s: int,
                     p: wp.vec3) -> wp.vec4:
    """(w_s, w_a, w_b, 1) of p projected on face t (s first); (0, 0, 0, 0) when the face is
    degenerate (no plane, or its edge opposite s has no length)."""
    return place_barycentrics_framed(x_in, tris, t, s, p, place_fan_frame(x_in, tris, t, s))


@wp.func
def place_fan_score_framed(x_in: wp.array(dtype=wp.vec3), tris: wp.array2d(dtype=wp.int32), t: int, s: int,
                         p: wp.vec3, frame: wp.vec4) -> float:
    """``place_fan_score`` with the face's ``place_fan_frame`` given."""
    w = place_barycentrics_framed(x_in, tris, t, s, p, frame)
    if w[3] == 0.0:
        return -1.0e9
    return wp.min(w[0], wp.min(w[1], w[2]))


@wp.func
def place_fan_score(x_in: wp.array(dtype=wp.vec3), tris: wp.array2d(dtype=wp.int32), t: int, s: int,
                  p: wp.vec3) -> float:
    """The smallest barycentric of p in face t of s; -1e9 when t is degenerate."""
    return place_fan_score_framed(x_in, tris, t, s, p, place_fan_frame(x_in, tris, t, s))


@wp.func
def place_fan_constraint(x_in: wp.array(dtype=wp.vec3), tris: wp.array2d(dtype=wp.int32), t: int, s: int,
                       p: wp.vec3) -> vec5:
    """For sample p and face t of vertex s: (m, m . p_a, score): m is the unit in-plane normal of
    the edge (p_a, p_b) opposite s, pointing to s; score is ``place_fan_score``."""
    score = place_fan_score(x_in, tris, t, s, p)
    if score <= -1.0e9:
        return vec5(0.0, 0.0, 0.0, 0.0, -1.0e9)
    o = place_face_others(tris, t, s)
    v = x_in[s]
    pa = x_in[o[0]]
    pb = x_in[o[1]]
    n = wp.cross(pa - v, pb - v)
    n = n / wp.length(n)
    e = pb - pa
    m = wp.cross(n, e / wp.length(e))
    if wp.dot(m, v - pa) < 0.0:
        m = -m
    return vec5(m[0], m[1], m[2], wp.dot(m, pa), score)


@wp.kernel
def place_refine_kernel(x_in: wp.array(dtype=wp.vec3), x_out: wp.array(dtype=wp.vec3),
                      anchor: wp.array(dtype=wp.vec3), seeds: wp.array(dtype=wp.int32),
                      node_pos: wp.array(dtype=wp.vec3), f: wp.array(dtype=wp.float32),
                      nrow: wp.array(dtype=wp.int32), ncol: wp.array(dtype=wp.int32),
                      frow: wp.array(dtype=wp.int32), fcol: wp.array(dtype=wp.int32),
                      tris: wp.array2d(dtype=wp.int32), min_f: wp.float32, min_bary: wp.float32,
                      reg: wp.float32, radius: wp.float32, scale: PerSample):
    """One Jacobi step of the fan least-squares placement of vertex s (see place_vertices); ``scale``
    column 1: the radius per sample (voxel_scaled)."""
    s = wp.tid()
    radius = per_sample(radius, scale, s, 1)
    x = x_in[s]
    A = wp.mat33(reg, 0.0, 0.0, 0.0, reg, 0.0, 0.0, 0.0, reg)
    b = reg * x
    used = int(0)
    for i in range(nrow[s], nrow[s + 1]):
        u = ncol[i]
        fu = f[u]
        if u == seeds[s] or fu < min_f or fu > 1.0:
            continue
        p = node_pos[u]
        best = vec5(0.0, 0.0, 0.0, 0.0, -1.0e9)
        for j in range(frow[s], frow[s + 1]):
            c = place_fan_constraint(x_in, tris, fcol[j], s, p)
            if c[4] > best[4]:
                best = c
        if best[4] < min_bary:
            continue
        m = wp.vec3(best[0], best[1], best[2])
        # In the face the BDF is dist(p, opposite edge) / dist(x_s, opposite edge), so
        # m . (x_s - p_a) = m . (p - p_a) / f: one linear equation in x_s per sample.
        rhs = best[3] + (wp.dot(m, p) - best[3]) / fu
        wgt = fu * fu   # samples near the vertex (f ~ 1) amplify errors least
        A = A + wgt * wp.outer(m, m)
        used += 1
        b = b + wgt * m * rhs
    xn = x
    if used >= 3:
        xn = wp.inverse(A) * b
    if wp.length(xn - anchor[s]) > radius:
        xn = anchor[s]
    x_out[s] = xn


@wp.kernel
def place_sample_face_kernel(x_in: wp.array(dtype=wp.vec3), owner: wp.array(dtype=wp.int32),
                           node_pos: wp.array(dtype=wp.vec3), frow: wp.array(dtype=wp.int32),
                           fcol: wp.array(dtype=wp.int32), frames: wp.array(dtype=wp.vec4),
                           tris: wp.array2d(dtype=wp.int32),
                           min_bary: wp.float32, face_of: wp.array(dtype=wp.int32)):
    """face_of[u] = the face of u's owner that contains sample u best (largest smallest
    barycentric), -1 when none reaches ``min_bary``."""
    u = wp.tid()
    face_of[u] = -1
    s = owner[u]
    if s < 0:
        return
    p = node_pos[u]
    best = float(-1.0e9)
    bt = int(-1)
    for j in range(frow[s], frow[s + 1]):
        c = place_fan_score_framed(x_in, tris, fcol[j], s, p, frames[j])
        if c > best:
            best = c
            bt = j
    if best >= min_bary and bt >= 0:
        # keep only samples geometrically in the corner region of s (w_s the largest
        # barycentric), where the BDF is w_s: ragged flood-fill owners (noise) do not leak
        # the neighbours' values into the regression, and no threshold on f biases it
        w = place_barycentrics_framed(x_in, tris, fcol[bt], s, p, frames[bt])
        if w[0] >= w[1] and w[0] >= w[2]:
            face_of[u] = fcol[bt]


vec12 = wp.types.vector(length=12, dtype=wp.float32)
# the running sums of one face fit: M (9, row-major), r (3), sum f^2, normal sum (3), offset sum (3), count
vec20 = wp.types.vector(length=20, dtype=wp.float32)
# samples one thread of a face fit adds (``face_fits``): a pair with at most this many samples
# is summed as one running float32 sum, a larger one in chunks added in order. A launch argument,
# read at each call, so a benchmark can compare sizes in one process (benchmarks/chunk_sweep --place)
PLACE_CHUNK = 128


@wp.func
def place_face_axes(x_in: wp.array(dtype=wp.vec3), tris: wp.array2d(dtype=wp.int32), s: int, t: int) -> wp.mat33:
    """Rows: the unit normal n of face t, its in-plane axes e1 (toward its next vertex after s) and
    e2 = n x e1, all seen from its vertex s; all zero when the face or that edge is degenerate."""
    x0 = x_in[s]
    o = place_face_others(tris, t, s)
    a = o[0]
    c = o[1]
    n = wp.cross(x_in[a] - x0, x_in[c] - x0)
    nl = wp.length(n)
    el = wp.length(x_in[a] - x0)
    if nl < 1.0e-20 or el < 1.0e-20:
        return wp.mat33(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    n = n / nl
    e1 = (x_in[a] - x0) / el
    e2 = wp.cross(n, e1)
    return wp.mat33(n[0], n[1], n[2], e1[0], e1[1], e1[2], e2[0], e2[1], e2[2])


@wp.func
def place_face_sums(x_in: wp.array(dtype=wp.vec3), seeds: wp.array(dtype=wp.int32),
                    opos: wp.array(dtype=wp.vec3), of: wp.array(dtype=wp.float32),
                    plist: wp.array(dtype=wp.int32), lo: int, hi: int, ncol: wp.array(dtype=wp.int32),
                    tris: wp.array2d(dtype=wp.int32), oface: wp.array(dtype=wp.int32),
                    onormal: wp.array(dtype=wp.vec3), min_f: wp.float32, reach: wp.float32,
                    s: int, t: int) -> vec20:
    """The regression sums of vertex s in face t over the candidate samples plist[lo:hi], in their
    order (see place_face_solve); zeros for a degenerate face. The sample arrays are in owner order
    (entry i is node ncol[i], ``owner_ordered_samples``); plist[lo:hi] lists candidate samples of
    the pair in that order (``pair_samples``)."""
    x0 = x_in[s]
    ax = place_face_axes(x_in, tris, s, t)
    n = wp.vec3(ax[0, 0], ax[0, 1], ax[0, 2])
    e1 = wp.vec3(ax[1, 0], ax[1, 1], ax[1, 2])
    e2 = wp.vec3(ax[2, 0], ax[2, 1], ax[2, 2])
    # least squares f ~ g1 (d . e1) + g2 (d . e2) + g0: in the corner region of s the BDF is w_s,
    # linear in the face plane, and the noise is in f only, so ordinary least squares is
    # unbiased (the "fit" rule divides by a noisy f instead)
    M = wp.mat33(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    r = wp.vec3(0.0, 0.0, 0.0)
    ff = float(0.0)
    nsum = wp.vec3(0.0, 0.0, 0.0)
    psum = wp.vec3(0.0, 0.0, 0.0)
    cnt = int(0)
    if wp.length(n) == 0.0:
        return vec20()
    for k in range(lo, hi):
        i = plist[k]
        if oface[i] != t or of[i] < min_f or ncol[i] == seeds[s]:
            continue
        nu = onormal[i]
        if wp.abs(wp.dot(nu, n)) < NORMAL_AGREE * wp.length(nu):
            continue
        d = opos[i] - x0
        if wp.length(d) > reach:
            continue
        fu = of[i]
        z = wp.vec3(wp.dot(d, e1), wp.dot(d, e2), 1.0)
        M = M + wp.outer(z, z)
        r = r + fu * z
        ff += fu * fu
        if wp.dot(nu, n) < 0.0:
            nu = -nu
        nsum = nsum + nu
        psum = psum + d
        cnt += 1
    return vec20(M[0, 0], M[0, 1], M[0, 2], M[1, 0], M[1, 1], M[1, 2], M[2, 0], M[2, 1], M[2, 2],
                 r[0], r[1], r[2], ff, nsum[0], nsum[1], nsum[2], psum[0], psum[1], psum[2], float(cnt))


@wp.func
def place_face_solve(x_in: wp.array(dtype=wp.vec3), tris: wp.array2d(dtype=wp.int32), s: int, t: int,
                     sums: vec20, min_samples: int) -> vec12:
    """Regression of the BDF over the samples of vertex s in face t (offsets from x_s), from their
    sums (``place_face_sums``, or its chunks added in order): (m (3), level offset, level weight,
    plane normal (3), plane offset, samples, residual variance, |gradient| (0: no fit)). The vertex
    lies on the level line f = 1, ``m . d = offset``, and on the face plane, ``n . d = plane offset``."""
    out = vec12()
    ax = place_face_axes(x_in, tris, s, t)
    if wp.length(wp.vec3(ax[0, 0], ax[0, 1], ax[0, 2])) == 0.0:
        return out
    e1 = wp.vec3(ax[1, 0], ax[1, 1], ax[1, 2])
    e2 = wp.vec3(ax[2, 0], ax[2, 1], ax[2, 2])
    M = wp.mat33(sums[0], sums[1], sums[2], sums[3], sums[4], sums[5], sums[6], sums[7], sums[8])
    r = wp.vec3(sums[9], sums[10], sums[11])
    ff = sums[12]
    nsum = wp.vec3(sums[13], sums[14], sums[15])
    psum = wp.vec3(sums[16], sums[17], sums[18])
    cnt = int(sums[19])
    if cnt < min_samples:
        return out
    if wp.abs(wp.determinant(M)) < 1.0e-30:
        return out
    Mi = wp.inverse(M)
    sol = Mi * r
    g = sol[0] * e1 + sol[1] * e2
    gl = wp.length(g)
    nsl = wp.length(nsum)
    if gl < 1.0e-12 or Mi[2, 2] <= 0.0 or nsl <= 0.0:
        return out
    m = g / gl
    # residual variance (the field's noise plus any misfit), floored so exact fields stay finite
    var = wp.max((ff - wp.dot(sol, r)) / wp.float32(wp.max(cnt - 3, 1)), 1.0e-6)
    pn = nsum / nsl
    out = vec12(m[0], m[1], m[2], (1.0 - sol[2]) / gl, gl * gl / (Mi[2, 2] * var),
                pn[0], pn[1], pn[2], wp.dot(pn, psum / wp.float32(cnt)), wp.float32(cnt), var, gl)
    return out


@wp.kernel
def place_owner_samples_kernel(ncol: wp.array(dtype=wp.int32), node_pos: wp.array(dtype=wp.vec3),
                             f: wp.array(dtype=wp.float32), node_normal: wp.array(dtype=wp.vec3),
                             opos: wp.array(dtype=wp.vec3), of: wp.array(dtype=wp.float32),
                             onormal: wp.array(dtype=wp.vec3)):
    """The samples' position, BDF and normal in owner order: entry i is node ncol[i]."""
    i = wp.tid()
    u = ncol[i]
    opos[i] = node_pos[u]
    of[i] = f[u]
    onormal[i] = node_normal[u]


@wp.kernel
def place_owner_faces_kernel(ncol: wp.array(dtype=wp.int32), face_of: wp.array(dtype=wp.int32),
                           oface: wp.array(dtype=wp.int32)):
    """The samples' face (``sample_faces``) in owner order."""
    i = wp.tid()
    oface[i] = face_of[ncol[i]]


def owner_ordered_samples(ncol, crossing, f, normal, nq: int) -> tuple:
    """(position (Q,) vec3, BDF (Q,) float32, normal (Q,) vec3) of the samples in owner order
    (entry i is node ncol[i]), for ``face_fits``; they do not change between placement rounds."""
    dev = crossing.device
    opos = wp.empty(max(nq, 1), dtype=wp.vec3, device=dev)
    of = wp.empty(max(nq, 1), dtype=wp.float32, device=dev)
    onormal = wp.empty(max(nq, 1), dtype=wp.vec3, device=dev)
    if nq:
        launch(place_owner_samples_kernel, nq, [ncol, crossing, f, normal, opos, of, onormal], device=dev)
    return opos, of, onormal


@wp.func
def place_pair_of(frow: wp.array(dtype=wp.int32), fcol: wp.array(dtype=wp.int32), s: int, t: int) -> int:
    """The first pair of vertex s with face t in the faces-by-vertex CSR (-1: none). A face that
    lists s twice (degenerate) makes two equal pairs; both read the first one's samples."""
    for j in range(frow[s], frow[s + 1]):
        if fcol[j] == t:
            return j
    return -1


@wp.kernel
def place_sample_pair_kernel(nrow: wp.array(dtype=wp.int32), ns: int, ncol: wp.array(dtype=wp.int32),
                           seeds: wp.array(dtype=wp.int32), x_in: wp.array(dtype=wp.vec3),
                           opos: wp.array(dtype=wp.vec3), of: wp.array(dtype=wp.float32),
                           oface: wp.array(dtype=wp.int32), frow: wp.array(dtype=wp.int32),
                           fcol: wp.array(dtype=wp.int32), fixed: wp.array(dtype=wp.int32),
                           min_f: wp.float32, reach: wp.float32, scale: PerSample, none_key: int,
                           keys: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.int32)):
    """keys[i] = the (vertex, face) pair whose fit may use sample i (owner order), none_key when
    no fit can: the sample's face and the tests of place_face_sums that need no face frame (BDF,
    not the seed, within reach). vals[i] = i."""
    i = wp.tid()
    vals[i] = i
    keys[i] = none_key
    t = oface[i]
    if t < 0 or i >= nrow[ns]:
        return
    lo = int(0)         # the seed whose run holds i: the first s with nrow[s + 1] > i
    hi = ns - 1
    while lo < hi:
        mid = (lo + hi) // 2
        if nrow[mid + 1] <= i:
            lo = mid + 1
        else:
            hi = mid
    s = lo
    if fixed[s] != 0 or of[i] < min_f or ncol[i] == seeds[s]:
        return
    d = opos[i] - x_in[s]
    if wp.length(d) > per_sample(reach, scale, s, 0):
        return
    j = place_pair_of(frow, fcol, s, t)
    if j >= 0:
        keys[i] = j


@wp.kernel
def place_key_starts_kernel(keys: wp.array(dtype=wp.int32), n: int, start: wp.array(dtype=wp.int32)):
    """start[j] = the first position of the sorted keys[0:n] whose key is >= j (launch over j)."""
    j = wp.tid()
    lo = int(0)
    hi = n
    while lo < hi:
        mid = (lo + hi) // 2
        if keys[mid] < j:
            lo = mid + 1
        else:
            hi = mid
    start[j] = lo


@wp.kernel
def place_pair_chunks_kernel(fkeys: wp.array(dtype=wp.int64), frow: wp.array(dtype=wp.int32),
                             fcol: wp.array(dtype=wp.int32), pstart: wp.array(dtype=wp.int32),
                             fixed: wp.array(dtype=wp.int32), chunk: int, chunks: wp.array(dtype=wp.int32)):
    """chunks[j] = chunks of ``chunk`` samples that pair j's samples take; 0 for a fixed vertex and for a
    repeat of a (vertex, face) pair (a degenerate face), whose fit is its first entry's."""
    j = wp.tid()
    s = wp.int32(fkeys[j] >> wp.int64(32))
    jf = place_pair_of(frow, fcol, s, fcol[j])
    chunks[j] = 0
    if fixed[s] == 0 and jf == j:
        chunks[j] = (pstart[j + 1] - pstart[j] + chunk - 1) / chunk


@wp.kernel
def place_chunk_sums_kernel(x_in: wp.array(dtype=wp.vec3), seeds: wp.array(dtype=wp.int32),
                            opos: wp.array(dtype=wp.vec3), of: wp.array(dtype=wp.float32),
                            ncol: wp.array(dtype=wp.int32), plist: wp.array(dtype=wp.int32),
                            pstart: wp.array(dtype=wp.int32), fkeys: wp.array(dtype=wp.int64),
                            fcol: wp.array(dtype=wp.int32), tris: wp.array2d(dtype=wp.int32),
                            oface: wp.array(dtype=wp.int32), onormal: wp.array(dtype=wp.vec3),
                            min_f: wp.float32, reach: wp.float32, scale: PerSample,
                            chunk: int, chunks: wp.array(dtype=wp.int32), coffsets: wp.array(dtype=wp.int32),
                            npairs: int, partial: wp.array(dtype=vec20)):
    """partial[i] = the sums of chunk i (launched over an upper bound of the chunks: threads past
    the last chunk return)."""
    i = wp.tid()
    if i >= coffsets[npairs - 1] + chunks[npairs - 1]:
        return
    j = find_segment(coffsets, npairs, i)     # the last pair starting at or before i: it has chunk i
    s = wp.int32(fkeys[j] >> wp.int64(32))
    lo = pstart[j] + (i - coffsets[j]) * chunk
    hi = wp.min(lo + chunk, pstart[j + 1])
    partial[i] = place_face_sums(x_in, seeds, opos, of, plist, lo, hi, ncol, tris, oface, onormal, min_f,
                                 per_sample(reach, scale, s, 0), s, fcol[j])


@wp.kernel
def place_pair_solve_kernel(x_in: wp.array(dtype=wp.vec3), fkeys: wp.array(dtype=wp.int64),
                            frow: wp.array(dtype=wp.int32), fcol: wp.array(dtype=wp.int32),
                            tris: wp.array2d(dtype=wp.int32), fixed: wp.array(dtype=wp.int32), min_samples: int,
                            chunks: wp.array(dtype=wp.int32), coffsets: wp.array(dtype=wp.int32),
                            partial: wp.array(dtype=vec20), fits: wp.array(dtype=vec12)):
    """fits[j] = the face fit of pair j from its chunks' sums, added in order (one chunk: exactly
    the running sum over its samples); no fit (zeros) for a fixed vertex."""
    j = wp.tid()
    s = wp.int32(fkeys[j] >> wp.int64(32))
    if fixed[s] != 0:
        fits[j] = vec12()
        return
    t = fcol[j]
    jf = place_pair_of(frow, fcol, s, t)
    acc = vec20()
    for c in range(chunks[jf]):
        if c == 0:
            acc = partial[coffsets[jf]]
        else:
            acc = acc + partial[coffsets[jf] + c]
    fits[j] = place_face_solve(x_in, tris, s, t, acc, min_samples)


@wp.kernel
def place_regress_kernel(x_in: wp.array(dtype=wp.vec3), x_out: wp.array(dtype=wp.vec3),
                       anchor: wp.array(dtype=wp.vec3), seeds: wp.array(dtype=wp.int32),
                       node_pos: wp.array(dtype=wp.vec3), frow: wp.array(dtype=wp.int32),
                       fits: wp.array(dtype=vec12), plane_sigma: wp.float32, outlier: wp.float32,
                       reg: wp.float32, radius: wp.float32, noise_radius: wp.float32,
                       fixed: wp.array(dtype=wp.int32), scale: PerSample):
    """One round of the regression placement of vertex s (see place_vertices, mode "regress"),
    from the face fits of ``face_fits``; a fixed vertex keeps its position. ``scale``
    columns 1, 2: the radius and plane_sigma per sample (voxel_scaled)."""
    s = wp.tid()
    radius = per_sample(radius, scale, s, 1)
    plane_sigma = per_sample(plane_sigma, scale, s, 2)
    x0 = x_in[s]
    if fixed[s] != 0:
        x_out[s] = x0
        return
    # pass 1: the smallest residual variance over the faces of s ~ the field's noise
    vmin = float(1.0e30)
    for j in range(frow[s], frow[s + 1]):
        c = fits[j]
        if c[11] > 0.0:
            vmin = wp.min(vmin, c[10])
    A = wp.mat33(reg, 0.0, 0.0, 0.0, reg, 0.0, 0.0, 0.0, reg)
    b = wp.vec3(0.0, 0.0, 0.0)
    used = int(0)
    slope = float(0.0)
    min_slope = float(1.0e30)
    G = wp.mat33(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    for j in range(frow[s], frow[s + 1]):
        c = fits[j]
        # a face whose samples do not follow one linear BDF (a wrong face, samples of another
        # sheet) fits much worse than the noise: leave it out
        if c[11] <= 0.0 or c[10] > outlier * vmin + 1.0e-5:
            continue
        m = wp.vec3(c[0], c[1], c[2])
        A = A + c[4] * wp.outer(m, m)
        b = b + c[4] * m * c[3]
        # the plane, which the crossings pin down far better than the noisy level line pins m:
        # without it the normal direction is ill-conditioned where the faces of s are nearly
        # coplanar (normal = mean DC normal of the samples)
        pn = wp.vec3(c[5], c[6], c[7])
        wpl = c[9] / (plane_sigma * plane_sigma)
        A = A + wpl * wp.outer(pn, pn)
        b = b + wpl * pn * c[8]
        slope += c[11]
        min_slope = wp.min(min_slope, c[11])
        G = G + (c[11] * c[11]) * wp.outer(m, m)
        used += 1
    xn = x0
    if used >= 2:
        xn = x0 + wp.inverse(A) * b
    delta = xn - node_pos[seeds[s]]
    dist = wp.length(delta)
    ok = dist <= radius      # also false for NaN (singular system)
    if used >= 2 and noise_radius > 0.0 and not ok and dist == dist:
        # On a noisy field the seed is the node where the noise peaked among those near 1, so
        # it is off by up to ~noise / slope along each face's gradient: far along a gently
        # sloped face (long edges), little along a steep one. Besides the isotropic radius
        # (noise / mean slope), accept a move whose predicted BDF changes at the seed,
        # g_t . delta over the faces, have a root sum of squares within SEED_NOISE_SIGMAS
        # noise sigmas, up to noise_radius x noise / (the gentlest slope).
        var = vmin
        sigma = wp.sqrt(var)
        ok = dist <= noise_radius * sigma * wp.float32(used) / slope or (
            dist <= noise_radius * sigma / min_slope and
            wp.dot(delta, G * delta) <= SEED_NOISE_SIGMAS * SEED_NOISE_SIGMAS * var)
    if not ok:
        xn = anchor[s]
    x_out[s] = xn


def _csr(keys, vals, count: int, n_groups: int, max_group: int = 2147483647):
    """Sort (group << 32 | item) keys, written in item order, group <= max_group; return
    (row (n_groups+1,), col (count,)) int32."""
    dev = keys.device
    sort_group_keys(keys, vals, count, max_group)
    row = wp.empty(n_groups + 1, dtype=wp.int32, device=dev)
    col = wp.empty(max(count, 1), dtype=wp.int32, device=dev)
    launch(csr_row_kernel, n_groups + 1, [keys, count, row], device=dev)
    if count:
        launch(csr_col_kernel, count, [keys, col], device=dev)
    return row, col


def faces_by_vertex(tris, nt: int, ns: int):
    """CSR of the faces of each vertex: (row (ns+1,), col (3 nt,) face ids, keys (3 nt,) int64
    vertex << 32 | face, sorted). Pair j of the CSR is (keys[j] >> 32, col[j])."""
    dev = tris.device
    fkeys = wp.empty(6 * nt, dtype=wp.int64, device=dev)
    fvals = wp.empty(6 * nt, dtype=wp.int32, device=dev)
    launch(place_face_keys_kernel, nt, [tris, fkeys, fvals], device=dev)
    frow, fcol = _csr(fkeys, fvals, 3 * nt, ns, max_group=ns)      # keys[3t+c]: in face order
    return frow, fcol, fkeys


@wp.kernel
def place_fan_frames_kernel(x_in: wp.array(dtype=wp.vec3), frow: wp.array(dtype=wp.int32),
                          fcol: wp.array(dtype=wp.int32), tris: wp.array2d(dtype=wp.int32),
                          frames: wp.array(dtype=wp.vec4)):
    s = wp.tid()
    for j in range(frow[s], frow[s + 1]):
        frames[j] = place_fan_frame(x_in, tris, fcol[j], s)


def sample_faces(x, owner, crossing, nq: int, frow, fcol, tris, min_bary: float, face_of) -> None:
    """face_of[u] (Q,) int32 = the face of u's owner whose corner region of the owner holds sample u
    (``place_sample_face_kernel``), -1 for none. x: (S,) vec3 vertex positions.
    The faces' frames are computed once per call, not once per (sample, face)."""
    dev = x.device
    frames = wp.empty(max(fcol.shape[0], 1), dtype=wp.vec4, device=dev)
    # one thread per vertex of the CSR (x may hold a placeholder row when there are none)
    launch(place_fan_frames_kernel, frow.shape[0] - 1, [x, frow, fcol, tris, frames], device=dev)
    launch(place_sample_face_kernel, nq, [x, owner, crossing, frow, fcol, frames, tris, float(min_bary), face_of],
           device=dev)


def face_fits(x, seeds, crossing, f, nrow, ncol, fkeys, fcol, tris, nt: int, face_of, normal, min_f: float,
              min_samples: int, reach: float, fits, ordered=None, fixed=None, frow=None, scale=None) -> None:
    """fits (3 nt,) vec12: the BDF regression of every (vertex, face) pair of ``faces_by_vertex``
    over its samples (``place_face_sums`` / ``place_face_solve``; reach in world units). nrow, ncol: the nodes of each seed;
    ordered: ``owner_ordered_samples`` when the caller keeps it across rounds.

    The samples are read in owner order, and each pair's sums run over its own candidate samples
    only (``pair_samples``), in chunks of PLACE_CHUNK, one thread a chunk (see the comment below).
    Why its own: a loop over every node of the vertex made the few
    vertices with many nodes set the kernel's time on a GPU: ~1.5k nodes on Nefertiti at 1024^3
    (2.3 ms a round on an H100 when each step also gathered through ncol), and 10^4-10^5 on
    low-poly assets, whose large faces give one vertex a whole corner of samples. fixed: optional
    (S,) int32, nonzero for vertices whose fits are not needed (``place_vertices``' ``fixed``).
    frow: the row starts of ``faces_by_vertex`` when the caller has them (else rebuilt from fkeys).
    scale: a ``PerSample`` whose column 0 is the reach of each sample (a batched decode)."""
    dev = x.device
    if scale is None:
        scale = no_per_sample()
    if fixed is None:
        fixed = wp.zeros(max(x.shape[0], 1), dtype=wp.int32, device=dev)
    nq = face_of.shape[0]     # (Q,), as the nodes
    if ordered is None:
        ordered = owner_ordered_samples(ncol, crossing, f, normal, nq)
    opos, of, onormal = ordered
    oface = wp.empty(max(nq, 1), dtype=wp.int32, device=dev)
    if nq:
        launch(place_owner_faces_kernel, nq, [ncol, face_of, oface], device=dev)
    if frow is None:
        frow = wp.empty(nrow.shape[0], dtype=wp.int32, device=dev)     # the faces of each vertex
        launch(csr_row_kernel, nrow.shape[0], [fkeys, 3 * nt, frow], device=dev)
    plist, pstart = pair_samples(x, seeds, nrow, ncol, opos, of, oface, frow, fcol, nt, fixed, min_f, reach, scale)
    # Each pair's samples in chunks of PLACE_CHUNK, one thread a chunk, then one thread a pair adds
    # its chunks in order and solves. Why: one thread per pair left a low-poly asset's few pairs
    # with 10^3-10^5 samples setting the kernel's time (kenney_city_building at 512^3: 3.8 ms a
    # round on an H100, 2.4k pairs). The chunk count is bounded without a host read: each
    # candidate sample is in one pair's run, so chunks <= nq / PLACE_CHUNK + pairs.
    npairs = 3 * nt
    if npairs == 0:
        return
    chunk = int(PLACE_CHUNK)
    if chunk < 1:
        raise ValueError(f"placement.PLACE_CHUNK must be a positive int, got {PLACE_CHUNK!r}")
    chunks = wp.empty(npairs, dtype=wp.int32, device=dev)
    coffsets = wp.empty(npairs, dtype=wp.int32, device=dev)
    launch(place_pair_chunks_kernel, npairs, [fkeys, frow, fcol, pstart, fixed, chunk, chunks], device=dev)
    wp.utils.array_scan(chunks, coffsets, inclusive=False)
    bound = nq // chunk + npairs
    partial = wp.empty(max(bound, 1), dtype=vec20, device=dev)
    launch(place_chunk_sums_kernel, bound, [x, seeds, opos, of, ncol, plist, pstart, fkeys, fcol, tris, oface,
                                            onormal, float(min_f), float(reach), scale, chunk, chunks, coffsets,
                                            npairs, partial], device=dev)
    launch(place_pair_solve_kernel, npairs, [x, fkeys, frow, fcol, tris, fixed, int(min_samples), chunks, coffsets,
                                             partial, fits], device=dev)


def pair_samples(x, seeds, nrow, ncol, opos, of, oface, frow, fcol, nt: int, fixed, min_f: float, reach: float,
                 scale=None):
    """The candidate samples of every (vertex, face) pair, each pair's in owner order:
    (plist (2 Q,) int32 owner-order sample indices, pstart (3 nt + 1,) int32 run starts by pair).
    A stable sort of the samples by pair (``place_sample_pair_kernel``'s keys) keeps owner order
    within a pair, so the fits add the same terms in the same order as before, bit for bit.
    scale: as :func:`face_fits`."""
    dev = x.device
    if scale is None:
        scale = no_per_sample()
    nq = oface.shape[0]
    ns = nrow.shape[0] - 1
    npairs = 3 * nt
    keys = wp.empty(2 * max(nq, 1), dtype=wp.int32, device=dev)
    plist = wp.empty(2 * max(nq, 1), dtype=wp.int32, device=dev)
    pstart = wp.empty(npairs + 1, dtype=wp.int32, device=dev)
    if nq == 0 or ns == 0:
        pstart.zero_()
        return plist, pstart
    launch(place_sample_pair_kernel, nq, [nrow, ns, ncol, seeds, x, opos, of, oface, frow, fcol, fixed,
                                        float(min_f), float(reach), scale, npairs, keys, plist], device=dev)
    wp.utils.radix_sort_pairs(keys, plist, nq, 0, max(npairs.bit_length(), 1))
    launch(place_key_starts_kernel, npairs + 1, [keys, nq, pstart], device=dev)
    return plist, pstart


# "regress": a face fit whose residual variance exceeds this many times the smallest of its vertex's
# faces is left out (samples of another sheet, a wrong face). 23 low/mid meshes at 512, recall /
# precision / F@0.5: 3 (the earlier default) exact 0.8593 / 0.8692 / 0.9037, noise 0.05 0.7522 /
# 0.7741 / 0.7864; 8: 0.8598 / 0.8698 / 0.9076 and 0.7561 / 0.7781 / 0.8001; 15: 0.8591 / 0.8691 /
# 0.9104 and 0.7560 / 0.7778 / 0.8013. On exact fields the float32 variance is mostly rounding
# (tests/test_decode_stages.py::test_regression_steps_match_naive), so a tight factor there drops
# good faces at random.
FIT_OUTLIER = 8.0


def place_vertices(seeds, ns: int, crossing, f, owner, nq: int, tris, nt: int, voxel: float,
                   iterations: int = 3, min_f: float | None = None, min_bary: float | None = None,
                   radius_voxels: float = 1.0, reg: float = 1e-2, mode: str = "fit",
                   min_samples: int = 6, normal=None, outlier: float = FIT_OUTLIER,
                   noise_radius: float = 0.0, start=None, owner_rows=None,
                   reach_voxels: float = None, fixed=None) -> wp.array:
    """Sub-voxel vertex positions from the BDF samples of each vertex's region and its faces.

    Inside a face (s, a, b) the BDF of a point p that s dominates is
    dist(p, line ab) / dist(x_s, line ab). With the face's other vertices fixed, every sample
    (crossing point p, value f) owned by s therefore gives one linear equation
    m . x_s = m . p_a + m . (p - p_a) / f (m: the unit in-plane normal of ab). Samples are
    assigned to the face of s that contains them best; the normal equations (weighted by f^2,
    regularised toward the current position) are solved per vertex, all vertices at once
    (Jacobi), ``iterations`` times. A vertex starts at its seed's crossing point (within about a
    voxel of the true vertex, by the encoder's peak rule) and is reset there when the solution
    moves more than ``radius_voxels`` away or has fewer than 3 samples.

    ``mode="regress"`` (kernels ``place_sample_face_kernel``, ``place_chunk_sums_kernel``, ``place_regress_kernel``) fits,
    per face of s, f ~ g . (p - x_s) + g0 by ordinary least squares over the samples that lie in
    the face and in the corner region of s (where f = w_s is linear), and puts x_s where the
    level lines f = 1 of its faces meet, on the faces' planes (mean DC normal of the samples).
    A sample counts for a face only when its DC normal is within ~18 degrees of the face's
    (``NORMAL_AGREE``), so a face's plane is not tilted by the next face's samples. Faces with a
    residual variance above ``outlier`` x the vertex's smallest are dropped; on a noisy field the
    reset radius grows to ``noise_radius`` x noise / slope, and further along gently sloped faces
    while the BDF predicted at the seed changes by at most ``SEED_NOISE_SIGMAS`` noise sigmas.

    Args:
        seeds: (S,) int32 seed node ids; ns = S.
        crossing: (Q,) vec3 node positions (crossing estimates).
        f: (Q,) float32 node BDF.
        owner: (Q,) int32 seed index per node.
        nq: Q.
        tris: (T, 3) int32 faces over seed indices; nt = T.
        voxel: voxel size (world units) for the radius; a ``primitives.SampleVoxels`` in a batched
            decode (each vertex's sample's).
        mode: "fit" or "regress"; normal: (Q,) vec3 DC quad normals (needed by "regress").
        start: optional (S,) int32 nodes whose crossings replace the reset target (the radius is
            still measured from the seed's crossing in "regress").
        owner_rows: optional (row (S+1,), nodes) int32 CSR of the nodes of each seed, sorted by
            node (kernels/owners.py ``owner_csr``), when the caller already has it.
        reach_voxels: "regress" only: samples farther than this from the vertex are left out of
            its face fits (None: all). The corner of a face hundreds of voxels wide owns 10^5-10^6
            samples, and the float32 normal equations summed over them drift by up to a voxel.
        fixed: "regress" only: optional (positions (S,) vec3, mask (S,) int32). Vertices with a
            nonzero mask keep those positions (bit for bit) and get no face fits; the others are
            placed as usual, their faces' frames reading the fixed neighbours' positions.

    Returns:
        (S,) vec3 positions.
    """
    dev = crossing.device
    regress = mode == "regress"
    if reach_voxels is None:
        reach_voxels = math.inf
    reach_voxels = min(float(reach_voxels), 1.0e30)     # a float32 kernel argument
    # the world-unit thresholds: scale columns 0 reach, 1 radius, 2 plane sigma
    (reach, radius, plane_sigma), scale = voxel_scaled(voxel, lambda v: reach_voxels * v,
                                                       lambda v: radius_voxels * v, lambda v: 0.1 * v)
    if min_f is None:
        min_f = 0.0 if regress else 0.7
    if min_bary is None:
        min_bary = -0.02 if regress else -0.3
    x = wp.empty(max(ns, 1), dtype=wp.vec3, device=dev)
    if ns == 0:
        return x
    # the fallback (``anchor``) is the crossing of ``start`` when given (noisy fields: a seed moved
    # uphill on a smoothed field), else the seed's own; the fit always starts at the seed
    launch(place_init_pos_kernel, ns, [seeds if start is None else start, crossing, x], device=dev)
    if iterations <= 0 or nt == 0 or nq == 0:
        return x
    anchor = wp.clone(x)
    if start is not None:
        launch(place_init_pos_kernel, ns, [seeds, crossing, x], device=dev)
    if owner_rows is None:
        keys = wp.empty(2 * nq, dtype=wp.int64, device=dev)
        vals = wp.empty(2 * nq, dtype=wp.int32, device=dev)
        launch(place_group_keys_kernel, nq, [owner, keys, vals], device=dev)
        nrow, ncol = _csr(keys, vals, nq, ns)
    else:
        nrow, ncol = owner_rows
    frow, fcol, fkeys = faces_by_vertex(tris, nt, ns)
    y = wp.empty_like(x)
    if regress:
        if fixed is None:
            mask = wp.zeros(ns, dtype=wp.int32, device=dev)
        else:
            fixed_pos, mask = fixed
            launch(place_fix_kernel, ns, [mask, fixed_pos, x], device=dev)
        face_of = wp.empty(nq, dtype=wp.int32, device=dev)
        fits = wp.empty(3 * nt, dtype=vec12, device=dev)
        ordered = owner_ordered_samples(ncol, crossing, f, normal, nq)
        for _ in range(iterations):
            sample_faces(x, owner, crossing, nq, frow, fcol, tris, min_bary, face_of)
            face_fits(x, seeds, crossing, f, nrow, ncol, fkeys, fcol, tris, nt, face_of, normal, min_f, min_samples,
                      reach, fits, ordered, fixed=mask, frow=frow, scale=scale)
            launch(place_regress_kernel, ns, [x, y, anchor, seeds, crossing, frow, fits, plane_sigma,
                                            float(outlier), float(reg), radius,
                                            float(noise_radius), mask, scale], device=dev)
            x, y = y, x
        return x
    for _ in range(iterations):
        launch(place_refine_kernel, ns, [x, y, anchor, seeds, crossing, f, nrow, ncol, frow, fcol, tris,
                                       float(min_f), float(min_bary), float(reg), radius, scale], device=dev)
        x, y = y, x
    return x



@wp.kernel
def place_anchor_climb_kernel(row: wp.array(dtype=wp.int32), col: wp.array(dtype=wp.int32),
                            f: wp.array(dtype=wp.float32), owner: wp.array(dtype=wp.int32),
                            seeds: wp.array(dtype=wp.int32), hops: int, anchor: wp.array(dtype=wp.int32)):
    """anchor[s] = the node reached from seed s by steepest ascent on f (at most ``hops`` hops),
    staying inside the region that s owns."""
    s = wp.tid()
    u = seeds[s]
    for _ in range(hops):
        best = u
        bk = nms_pack(f[u], u)
        for e in range(row[u], row[u + 1]):
            v = col[e]
            if owner[v] == s:
                kv = nms_pack(f[v], v)
                if kv > bk:
                    bk = kv
                    best = v
        if best == u:
            break
        u = best
    anchor[s] = u


def anchor_nodes(row, col, f_smooth, owner, seeds, ns: int, hops: int) -> wp.array:
    """Seed nodes moved uphill on a smoothed field inside their own regions, (S,) int32.

    Why: on a noisy field the raw maximum near a vertex lies wherever the noise peaks among the
    nodes whose BDF is within ~2 sigma of 1, i.e. about noise / slope voxels away (several voxels
    on large faces); the smoothed field's maximum is closer to the apex of the BDF cone. The
    seeds themselves stay (smoothing before the seed search merges close vertices).
    """
    out = wp.empty(max(ns, 1), dtype=wp.int32, device=seeds.device)
    if ns:
        launch(place_anchor_climb_kernel, ns, [row, col, f_smooth, owner, seeds, int(hops), out],
               device=seeds.device)
    return out
