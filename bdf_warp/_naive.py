"""Naive numpy reference of the encoder contract in ``docs/encoding.md``.

This module is the slow, obviously-right twin of the Warp kernels (pytorch3d ``_naive``
style). It is numpy only (no torch, no warp) and follows the contract to the letter, so
tests can compare the fast path field by field:

* float32 frame: ``lo, hi, h`` and ``q = float32(v - lo)`` in float32 arithmetic;
* float64 everything else, evaluated on ``Q = float64(q)``, ``H = float64(h)``, except
  TRELLIS.2's two float32 spots: lattice line positions ``float64(float32(idx) * h)`` and
  the face term's candidate range ``int(min q / h) <= v < int(max q / h + 1)``;
* TRELLIS.2's row / column scan with its exact ``lerp`` formula and clamps, plus the
  watertight inside test with canonical edge functions and top-right ownership;
* BDF dedup (largest BDF, ties to smallest face), vertex peaks, QEF with intersection /
  face / boundary / regularisation terms and TRELLIS.2's constrained solve, split votes.

Stage functions (all numpy in, numpy out; every one can be called on its own):

* :func:`frame_naive` -- the float32 frame and float64 working copies (contract §1).
* :func:`degenerate_faces_naive` -- mask of degenerate faces: no crossings, face term or
  vertex candidates, but still counted for boundary edges (§1).
* :func:`lattice_naive` -- lattice line positions (§2).
* :func:`crossings_naive` -- every crossing of a lattice line with a face (§2).
* :func:`edges_naive` -- per-edge dedup of the crossings (§3).
* :func:`voxels_naive` -- the sorted voxel set (§3).
* :func:`vertex_peaks_naive` -- welded vertices and the edge each one puts BDF 1.0 on (§4).
* :func:`qef_dual_naive` -- dual vertices (§5).
* :func:`quads_naive` -- DC quads (voxel indices, TRELLIS.2 order) of the intersected edges (§6).
* :func:`point_triangle_distance_naive` -- exact distance from points to a triangle soup.
* :func:`split_naive` -- split weights by integer votes (§6).
* :func:`encode_naive` -- everything, returning the per-voxel fields and a report.

Choices the contract leaves open are marked "Contract gap:" in the code below:
welding on float32(v); ``unused_vertices`` and ``welded_vertices`` count welded vertices;
a vertex farther than 1 voxel from every crossing still marks its nearest edge (and is
counted lost). The face term's triangle / box test is the plane test plus the three 2D
edge tests (one-sided, Schwarz-Seidel style) in float64, evaluated at the box corners
themselves; the bounding-box part is only the float32 candidate range (as the contract
says), never redone in float64. ``face_candidates="closed"`` (every voxel whose closed
box touches the face, the contract before it adopted TRELLIS.2's range) is kept to measure
the difference.

Compatibility with TRELLIS.2 (``tests/test_naive_reference.py``, ``../shared/ovoxel``, R=128
and 256, all with power-of-two ``h``): the sets of intersected edges and of voxels are
identical on all eight grids; dual offsets differ by a median of 2e-4 to 7e-4 voxel (99.1
to 99.8% within 1e-2 voxel), which is TRELLIS.2's float32 QEF (for a voxel whose planes are
all coplanar the exact minimiser is the mean crossing point; this module returns it to
1e-7, TRELLIS.2 misses it by the same 2e-4 median).

Agreement with the Warp encoder (``tests/test_encode_vs_naive.py``): crossings, voxels,
flags, BDF and report counts are identical (on CUDA only with FMA contraction off); dual
vertices are identical to ~1e-7 voxel except where a face touches a voxel box exactly (the
kernels' plane / edge tests round those either way) and, since the kernels' boundary term
stopped walking a DDA, where a boundary edge meets lattice planes in a tie; split weights
differ only through the kernels' float32 BVH distances.
"""
from __future__ import annotations

import numpy as np

__all__ = [
    "frame_naive", "degenerate_faces_naive", "crossings_naive", "edge_keys_naive",
    "edges_naive", "voxels_naive", "vertex_peaks_naive", "qef_dual_naive", "quads_naive",
    "point_triangle_distance_naive", "split_naive", "encode_naive", "QUAD_OFFSETS",
]

# Peak distances are quantised to floor(min(d, 2047) * 2^20) (contract §4).
PEAK_DIST_SCALE = 1048576.0
PEAK_DIST_CLAMP = 2047.0

# Split: diagonal distances closer than this (in voxels, max(H)) carry no preference (§6).
SPLIT_TIE_VOXELS = 1e-4

# DC quad corner offsets per edge axis, relative to the owner voxel (contract §6).
QUAD_OFFSETS = np.array([
    [(0, 0, 0), (0, 0, 1), (0, 1, 1), (0, 1, 0)],  # x-edge
    [(0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)],  # y-edge
    [(0, 0, 0), (0, 1, 0), (1, 1, 0), (1, 0, 0)],  # z-edge
], dtype=np.int64)



def _cross(u, v):
    """Cross product over the last axis (explicit components; np.cross is slow on tiny arrays)."""
    u = np.asarray(u, np.float64)
    v = np.asarray(v, np.float64)
    return np.stack([u[..., 1] * v[..., 2] - u[..., 2] * v[..., 1],
                     u[..., 2] * v[..., 0] - u[..., 0] * v[..., 2],
                     u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]], axis=-1)

# ----------------------------------------------------------------------------------------
# §1 Frame
# ----------------------------------------------------------------------------------------
def frame_naive(vertices, aabb, resolution):
    """The encoder frame (contract §1).

    Args:
        vertices: array (V, 3) float32 or float64.
        aabb: array (2, 3): ``[lo, hi]``.
        resolution: int ``R``.

    Returns:
        dict with
        ``v32`` (V, 3) float32 (the cast input), ``lo`` (3,) float32, ``h`` (3,) float32
        (``float32((hi - lo) / R)`` in float32 arithmetic), ``q`` (V, 3) float32
        (``float32(v32 - lo)``), ``Q`` (V, 3) float64 and ``H`` (3,) float64.
    """
    aabb32 = np.asarray(aabb, dtype=np.float32).reshape(2, 3)
    lo, hi = aabb32[0], aabb32[1]
    # float32 subtraction and division, as TRELLIS.2 computes voxel_size in torch float32
    h = ((hi - lo) / np.float32(resolution)).astype(np.float32)
    v32 = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
    q = (v32 - lo).astype(np.float32)
    return {"v32": v32, "lo": lo, "h": h, "q": q,
            "Q": q.astype(np.float64), "H": h.astype(np.float64)}


def degenerate_faces_naive(Q, faces):
    """Mask of degenerate faces: the float64 cross product ``(Q1-Q0) x (Q2-Q0)`` is exactly 0.

    Args:
        Q: array (V, 3) float64, world-relative vertices.
        faces: array (F, 3) int.

    Returns:
        array (F,) bool, True where the face is degenerate.
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    T = Q[faces]
    n = _cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])
    return np.all(n == 0.0, axis=1)


# ----------------------------------------------------------------------------------------
# §2 Crossings
# ----------------------------------------------------------------------------------------
def _lerp(ta, tb, t, A, B):
    """TRELLIS.2's ``lerp``: ``A`` if ``ta == tb`` else ``(1 - α) A + α B``, ``α = (t-ta)/(tb-ta)``.

    Elementwise float64; written in exactly this operation order so results are bit-identical
    to the C++ formula (numpy does not contract to FMA).
    """
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        alpha = (t - ta) / (tb - ta)
        out = (1.0 - alpha) * A + alpha * B
    return np.where(ta == tb, A, out)


def lattice_naive(idx, h):
    """Position of lattice line ``idx`` (the max corner of cell ``idx - 1``), contract §2.

    ``float64(float32(idx) * h)``: TRELLIS.2 multiplies the integer by its float32 voxel size
    in float32 before widening (equal to ``idx * H`` in float64 when ``h`` is a power of two).

    Args:
        idx: int array (lattice indices, ``< 2^24`` so ``float32(idx)`` is exact).
        h: float32 (or float64 holding a float32 value) voxel size along the axis.
    Returns:
        float64 array.
    """
    return (np.asarray(idx).astype(np.float32) * np.float32(h)).astype(np.float64)


def _clamp_floor(x, R):
    """``clamp(floor(x), 0, R-1)`` as int64 (clamped in float first so huge values are safe)."""
    return np.clip(np.floor(x), 0, R - 1).astype(np.int64)


def _crossings_axis(Q, faces, fids, R, H, a):
    """All crossings of lattice lines along axis ``a`` with the faces ``fids`` (contract §2).

    Vectorised over faces, rows and candidate columns at once; every operation is the
    elementwise float64 formula of the contract, so it equals a per-face scalar loop.

    Returns:
        dict of arrays (one row per crossing): ``voxel`` (C, 3) int64, ``face`` (C,) int64,
        ``point`` (C, 3) float64, ``weights`` (C, 3) float64.
    """
    b, c = (a + 1) % 3, (a + 2) % 3
    Hb, Hc, Ha = H[b], H[c], H[a]
    fv = faces[fids]                      # (F', 3) vertex indices in face order
    T = Q[fv]                             # (F', 3 slots, 3 coords)
    X, Y, Z = T[:, :, b], T[:, :, c], T[:, :, a]

    # Projected signed area; A2 == 0 -> no crossings along this axis.
    A2 = (X[:, 1] - X[:, 0]) * (Y[:, 2] - Y[:, 0]) - (Y[:, 1] - Y[:, 0]) * (X[:, 2] - X[:, 0])
    ok = A2 != 0.0
    fids, fv, X, Y, Z, A2 = fids[ok], fv[ok], X[ok], Y[ok], Z[ok], A2[ok]
    nf = len(fids)
    empty = {"voxel": np.zeros((0, 3), np.int64), "face": np.zeros(0, np.int64),
             "point": np.zeros((0, 3)), "weights": np.zeros((0, 3))}
    if nf == 0:
        return empty
    s = np.where(A2 > 0, 1.0, -1.0)
    ar = np.arange(nf)

    # ---- inside-test data per face and edge k (the edge opposite slot k) ---------------
    # face-order direction of edge k is slot u=(k+1)%3 -> v=(k+2)%3
    Xcu = np.empty((nf, 3)); Ycu = np.empty((nf, 3)); Xcv = np.empty((nf, 3)); Ycv = np.empty((nf, 3))
    sigma = np.empty((nf, 3)); owns = np.empty((nf, 3), bool)
    for k in range(3):
        u, v = (k + 1) % 3, (k + 2) % 3
        Xu, Yu, Xv, Yv = X[:, u], Y[:, u], X[:, v], Y[:, v]
        iu, iv = fv[:, u], fv[:, v]
        # canonical direction: lexicographically smaller (X, Y) first, vertex index last
        u_first = (Xu < Xv) | ((Xu == Xv) & (Yu < Yv)) | ((Xu == Xv) & (Yu == Yv) & (iu < iv))
        Xcu[:, k] = np.where(u_first, Xu, Xv); Ycu[:, k] = np.where(u_first, Yu, Yv)
        Xcv[:, k] = np.where(u_first, Xv, Xu); Ycv[:, k] = np.where(u_first, Yv, Yu)
        sigma[:, k] = np.where(u_first, s, -s)
        # counter-clockwise traversal direction of the edge; owned if it goes up, or is
        # horizontal and goes left (right and top edges own their points)
        dX = s * (Xv - Xu)
        dY = s * (Yv - Yu)
        owns[:, k] = (dY > 0) | ((dY == 0) & (dX < 0))

    # ---- rows ---------------------------------------------------------------------------
    order = np.argsort(Y, axis=1, kind="stable")           # stable: equal Y keeps face order
    t0, t1, t2 = order[:, 0], order[:, 1], order[:, 2]
    srow = _clamp_floor(Y[ar, t0] / Hc, R)
    mrow = _clamp_floor(Y[ar, t1] / Hc, R)
    erow = _clamp_floor(Y[ar, t2] / Hc, R)

    row_face, row_y, row_p, row_q, row_r = [], [], [], [], []
    # lower half: rows [s, m), start t0, P3 end t1, P4 end t2;
    # upper half: rows [m, e), start t2, P3 end t1, P4 end t0.
    for r0, r1, st, e3, e4 in ((srow, mrow, t0, t1, t2), (mrow, erow, t2, t1, t0)):
        cnt = np.maximum(r1 - r0, 0)
        rf = np.repeat(ar, cnt)
        first = np.repeat(np.cumsum(cnt) - cnt, cnt)
        yi = r0[rf] + (np.arange(cnt.sum()) - first)
        row_face.append(rf); row_y.append(yi)
        row_p.append(st[rf]); row_q.append(e3[rf]); row_r.append(e4[rf])
    rf = np.concatenate(row_face); yi = np.concatenate(row_y)
    st = np.concatenate(row_p); e3 = np.concatenate(row_q); e4 = np.concatenate(row_r)
    if len(rf) == 0:
        return empty
    y = lattice_naive(yi + 1, Hc)                          # float32 product, widened

    # ---- row span -------------------------------------------------------------------------
    Ys, Y3, Y4 = Y[rf, st], Y[rf, e3], Y[rf, e4]
    P3X = _lerp(Ys, Y3, y, X[rf, st], X[rf, e3]); P3Z = _lerp(Ys, Y3, y, Z[rf, st], Z[rf, e3])
    P4X = _lerp(Ys, Y4, y, X[rf, st], X[rf, e4]); P4Z = _lerp(Ys, Y4, y, Z[rf, st], Z[rf, e4])
    sw = P3X > P4X
    P3X, P4X = np.where(sw, P4X, P3X), np.where(sw, P3X, P4X)
    P3Z, P4Z = np.where(sw, P4Z, P3Z), np.where(sw, P3Z, P4Z)
    c_lo = np.maximum(_clamp_floor(P3X / Hb, R) - 1, 0)
    c_hi = np.minimum(_clamp_floor(P4X / Hb, R) + 1, R - 1)
    cnt = np.maximum(c_hi - c_lo, 0)

    # ---- candidate (row, column) pairs ---------------------------------------------------
    cr = np.repeat(np.arange(len(rf)), cnt)
    first = np.repeat(np.cumsum(cnt) - cnt, cnt)
    xi = c_lo[cr] + (np.arange(cnt.sum()) - first)
    x = lattice_naive(xi + 1, Hb)
    yy = y[cr]
    cf = rf[cr]

    # ---- watertight inside test ----------------------------------------------------------
    e = np.empty((len(cr), 3))
    inside = np.ones(len(cr), bool)
    for k in range(3):
        E = ((Xcv[cf, k] - Xcu[cf, k]) * (yy - Ycu[cf, k])
             - (Ycv[cf, k] - Ycu[cf, k]) * (x - Xcu[cf, k]))
        e[:, k] = E * sigma[cf, k]
        inside &= (e[:, k] > 0) | ((e[:, k] == 0) & owns[cf, k])

    # ---- depth -----------------------------------------------------------------------------
    z = _lerp(P3X[cr], P4X[cr], x, P3Z[cr], P4Z[cr])
    zf = np.trunc(z / Ha)                  # C++ int() truncates toward zero
    hit = inside & (zf >= 0) & (zf < R)

    cr, cf, xi, x, yy, z, zf, e = cr[hit], cf[hit], xi[hit], x[hit], yy[hit], z[hit], zf[hit], e[hit]
    vox = np.empty((len(cr), 3), np.int64)
    vox[:, b] = xi; vox[:, c] = yi[cr]; vox[:, a] = zf.astype(np.int64)
    P = np.empty((len(cr), 3))
    P[:, b] = x; P[:, c] = yy; P[:, a] = z
    ep = np.maximum(e, 0.0)
    w = ep / (ep[:, 0] + ep[:, 1] + ep[:, 2])[:, None]   # w_k from the edge opposite slot k
    return {"voxel": vox, "face": fids[cf].astype(np.int64), "point": P, "weights": w}


def edge_keys_naive(voxel, axis, resolution):
    """Edge key ``((i*R + j)*R + k)*3 + a`` as int64 (the sort / tie key of the contract)."""
    voxel = np.asarray(voxel, dtype=np.int64)
    R = int(resolution)
    return ((voxel[:, 0] * R + voxel[:, 1]) * R + voxel[:, 2]) * 3 + np.asarray(axis, np.int64)


def crossings_naive(vertices, faces, resolution, aabb, degenerate=None):
    """Every crossing of a lattice line with a non-degenerate face (contract §2).

    Args:
        vertices: array (V, 3) float32/float64.
        faces: array (F, 3) int.
        resolution: int ``R``.
        aabb: array (2, 3).
        degenerate: optional (F,) bool mask (computed if None).

    Returns:
        dict sorted by (edge key, face), one row per crossing (C rows):
        ``voxel`` (C, 3) int32, ``axis`` (C,) int8, ``face`` (C,) int64,
        ``point`` (C, 3) float64 world-relative (no ``lo``), ``weights`` (C, 3) float64
        barycentric in the face's vertex order, ``bdf`` (C,) float32 = ``max(weights)``.
    """
    R = int(resolution)
    fr = frame_naive(vertices, aabb, R)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if degenerate is None:
        degenerate = degenerate_faces_naive(fr["Q"], faces)
    fids = np.nonzero(~np.asarray(degenerate, bool))[0].astype(np.int64)
    parts = [_crossings_axis(fr["Q"], faces, fids, R, fr["H"], a) for a in range(3)]
    voxel = np.concatenate([p["voxel"] for p in parts]).reshape(-1, 3)
    axis = np.concatenate([np.full(len(p["face"]), a, np.int64) for a, p in enumerate(parts)])
    face = np.concatenate([p["face"] for p in parts])
    point = np.concatenate([p["point"] for p in parts]).reshape(-1, 3)
    weights = np.concatenate([p["weights"] for p in parts]).reshape(-1, 3)
    key = edge_keys_naive(voxel, axis, R)
    o = np.lexsort((face, key))
    return {"voxel": voxel[o].astype(np.int32), "axis": axis[o].astype(np.int8),
            "face": face[o], "point": point[o], "weights": weights[o],
            "bdf": weights[o].max(axis=1).astype(np.float32) if len(o) else np.zeros(0, np.float32)}


# ----------------------------------------------------------------------------------------
# §3 Edges and voxels
# ----------------------------------------------------------------------------------------
def edges_naive(crossings, resolution):
    """Per-edge dedup of crossings (contract §3).

    Args:
        crossings: dict from :func:`crossings_naive` (sorted by edge key, face).
        resolution: int ``R``.

    Returns:
        dict with ``key`` (E,) int64 sorted unique edge keys, ``voxel`` (E, 3) int64,
        ``axis`` (E,) int64, ``bdf`` (E,) float32 (the kept crossing's BDF),
        ``face`` (E,) int64 (the kept crossing's face: largest BDF, ties to smallest face),
        ``count`` (E,) int64 crossings per edge, ``multi_crossed`` int.
    """
    key = edge_keys_naive(crossings["voxel"], crossings["axis"], resolution)
    bdf = crossings["bdf"]
    face = crossings["face"]
    # Order within an edge: largest BDF (the stored float32 value) first, then smallest
    # face. Comparing float32 or float64 gives the same stored value; only the kept face
    # id could depend on it.
    o = np.lexsort((face, -bdf.astype(np.float64), key))
    ks = key[o]
    first = np.ones(len(ks), bool)
    first[1:] = ks[1:] != ks[:-1]
    uk, cnt = np.unique(key, return_counts=True)
    sel = o[first]
    return {"key": uk, "voxel": crossings["voxel"][sel].astype(np.int64),
            "axis": crossings["axis"][sel].astype(np.int64), "bdf": bdf[sel].astype(np.float32),
            "face": face[sel], "count": cnt, "multi_crossed": int((cnt > 1).sum())}


def _around_edge(voxel, axis):
    """The 4 voxels around each edge: ``v + d e_b + d' e_c``. Returns (C, 4, 3) int64."""
    voxel = np.asarray(voxel, np.int64)
    axis = np.asarray(axis, np.int64)
    out = np.repeat(voxel[:, None, :], 4, axis=1)
    b = (axis + 1) % 3
    c = (axis + 2) % 3
    r = np.arange(len(voxel))
    for n, (d, dd) in enumerate(((0, 0), (1, 0), (0, 1), (1, 1))):
        out[r, n, b] += d
        out[r, n, c] += dd
    return out


def _voxel_keys(coords, R):
    coords = np.asarray(coords, np.int64)
    return (coords[..., 0] * R + coords[..., 1]) * R + coords[..., 2]


def voxels_naive(crossings, resolution):
    """Sorted voxel set: the union of the 4 voxels around every crossing (contract §3).

    Returns:
        array (N, 3) int32, lexicographically sorted by (i, j, k).
    """
    R = int(resolution)
    around = _around_edge(crossings["voxel"], crossings["axis"]).reshape(-1, 3)
    keys = np.unique(_voxel_keys(around, R))
    return np.stack([keys // (R * R), (keys // R) % R, keys % R], axis=1).astype(np.int32)


def _lookup(sorted_keys, keys):
    """Index of each key in ``sorted_keys`` or -1 if absent."""
    keys = np.asarray(keys, np.int64)
    if len(sorted_keys) == 0:
        return np.full(keys.shape, -1, np.int64)
    idx = np.minimum(np.searchsorted(sorted_keys, keys), len(sorted_keys) - 1)
    return np.where(sorted_keys[idx] == keys, idx, -1)


# ----------------------------------------------------------------------------------------
# §4 Vertex peaks
# ----------------------------------------------------------------------------------------
def vertex_peaks_naive(vertices, faces, crossings, resolution, aabb, degenerate=None):
    """Welded vertices and the edge each one marks with BDF 1.0 (contract §4).

    Args:
        vertices, faces, resolution, aabb: as :func:`encode_naive`.
        crossings: dict from :func:`crossings_naive` (all crossings).
        degenerate: optional (F,) bool mask.

    Returns:
        dict with ``weld`` (V,) int64 welded id per input vertex, ``n_welded`` int (all
        distinct float32 positions), ``used`` (W,) bool welded vertex referenced by a
        non-degenerate face, ``edge_key`` (W,) int64 chosen edge key (-1 if none),
        ``qdist`` (W,) int64 quantised distance ``floor(min(d, 2047) * 2^20)`` (int64 max if
        none), ``distance`` (W,) float64 ``qdist / 2^20`` in voxels (inf if none),
        ``peak_keys`` sorted unique int64 edge keys that get BDF 1.0, ``lost``, ``shared``,
        ``unused`` ints (welded vertices).
    """
    R = int(resolution)
    fr = frame_naive(vertices, aabb, R)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if degenerate is None:
        degenerate = degenerate_faces_naive(fr["Q"], faces)
    # Weld by exact float32 input position; "+ 0.0" turns -0.0 into +0.0 (equal as numbers).
    # Contract gap: welding on float32(v) vs on q = float32(v - lo); they differ only if two
    # distinct float32 positions round to the same q. We weld on float32(v).
    pos = fr["v32"] + np.float32(0.0)
    if len(pos):
        _, weld = np.unique(pos, axis=0, return_inverse=True)
        weld = weld.reshape(-1).astype(np.int64)
        W = int(weld.max()) + 1
    else:
        weld = np.zeros(0, np.int64)
        W = 0
    good = faces[~np.asarray(degenerate, bool)]
    vused = np.zeros(len(pos), bool)
    vused[good.reshape(-1)] = True
    used = np.zeros(W, bool)
    used[weld[vused]] = True

    Q, H = fr["Q"], fr["H"]
    hmax = float(H.max())
    C = len(crossings["face"])
    key = edge_keys_naive(crossings["voxel"], crossings["axis"], R)
    best_key = np.full(W, -1, np.int64)
    best_q = np.full(W, np.iinfo(np.int64).max, np.int64)
    if C:
        fvid = faces[crossings["face"]]                         # (C, 3)
        cand_w = weld[fvid].reshape(-1)
        diff = crossings["point"][:, None, :] - Q[fvid]          # (C, 3, 3)
        d = np.sqrt(diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1]
                    + diff[..., 2] * diff[..., 2]) / hmax
        # quantised distance (the kernels pack it with the edge into a 64-bit atomic-min key)
        qd = np.floor(np.minimum(d.reshape(-1), PEAK_DIST_CLAMP) * PEAK_DIST_SCALE).astype(np.int64)
        ck = np.repeat(key, 3)
        o = np.lexsort((ck, qd, cand_w))                         # nearest, ties: smaller key
        wsorted = cand_w[o]
        first = np.ones(len(o), bool)
        first[1:] = wsorted[1:] != wsorted[:-1]
        best_key[wsorted[first]] = ck[o][first]
        best_q[wsorted[first]] = qd[o][first]
    has = best_key >= 0
    # lost: no candidate, or the (quantised) nearest candidate is farther than 1 voxel
    lost = int((used & (~has | (best_q > int(PEAK_DIST_SCALE)))).sum())
    # Contract gap: a vertex whose nearest crossing is farther than 1 voxel still marks its
    # edge (the contract says every welded vertex takes its nearest candidate); it is
    # only counted as lost.
    chosen = best_key[has]
    uk, cnt = np.unique(chosen, return_counts=True)
    shared = int(cnt[cnt > 1].sum())
    # Contract gap: "vertices referenced by no non-degenerate face" counted as welded
    # vertices (as bdf_warp.encode does), not as input indices.
    unused = int((~used).sum())
    dist = np.where(has, best_q / PEAK_DIST_SCALE, np.inf)
    return {"weld": weld, "n_welded": W, "used": used, "edge_key": best_key, "qdist": best_q,
            "distance": dist, "peak_keys": uk, "lost": lost, "shared": shared, "unused": unused}


# ----------------------------------------------------------------------------------------
# §5 QEF
# ----------------------------------------------------------------------------------------
def _face_planes(Q, faces):
    """Per face the plane ``p = (n, -n·Q0)`` with the float64 unit normal. Returns (F, 4).

    ``n`` is normalised ``(Q1 - Q0) x (Q2 - Q1)``, TRELLIS.2's form (mathematically the same
    as the degeneracy test's cross product); a zero normal stays zero.
    """
    T = Q[faces]
    n = _cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 1])
    ln = np.sqrt(n[:, 0] * n[:, 0] + n[:, 1] * n[:, 1] + n[:, 2] * n[:, 2])[:, None]
    n = n / np.where(ln > 0, ln, 1.0)
    d = -(n[:, 0] * T[:, 0, 0] + n[:, 1] * T[:, 0, 1] + n[:, 2] * T[:, 0, 2])
    return np.concatenate([n, d[:, None]], axis=1)


def _tri_box_overlap(T, lo, hi, bbox_test=False):
    """Closed triangle / closed box overlap test of the contract's face term (§5), float64.

    The plane test (the box's extent along the face normal contains the face's) plus the
    three axis-aligned 2D edge tests: in each of the xy, yz and zx projections, every edge's
    half-plane (oriented toward the projected interior by the sign of the normal's dropped
    component) must contain at least one box corner. Touching counts as overlap.

    These tests alone are exact only for boxes that also touch the triangle's bounding box.
    In the contract that is the caller's job, done by TRELLIS.2's float32 candidate range,
    *not* redone here in float64 (so a box that float32 rounding puts into the range while
    it lies 1e-7 voxel beyond the face's float64 bounding box still counts, as TRELLIS.2 and
    the kernels do). ``bbox_test=True`` adds the three box-face axes in float64 (the exact
    test, for callers with a wider candidate set).

    Args:
        T: (3, 3) triangle vertices. lo, hi: (M, 3) box corners.
        bbox_test: also require the closed float64 bounding boxes to overlap.
    Returns:
        (M,) bool.
    """
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    n = _cross(T[1] - T[0], T[2] - T[1])

    def dot3(a, b):   # (a0 b0 + a1 b1) + a2 b2: the kernels' summation order, not BLAS's
        return (a[..., 0] * b[0] + a[..., 1] * b[1]) + a[..., 2] * b[2]
    # plane: the box's extent along n (corners picked by the signs of n) meets the face's
    tp = dot3(T, n)
    npos, nneg = np.maximum(n, 0), np.minimum(n, 0)
    bmin = dot3(lo, npos) + dot3(hi, nneg)
    bmax = dot3(hi, npos) + dot3(lo, nneg)
    ok = (tp.min() <= bmax) & (bmin <= tp.max())
    for k in range(3):                                  # projection dropping axis k
        i, j = (k + 1) % 3, (k + 2) % 3
        s = -1.0 if n[k] < 0 else 1.0                   # orientation of the projected face
        for u in range(3):                              # edge u -> u+1 in face order
            a, b = T[u], T[(u + 1) % 3]
            # inward edge function E(p) = s * ((b - a) x (p - a))_k = gi * p_i + gj * p_j + c
            gi, gj = -s * (b[j] - a[j]), s * (b[i] - a[i])
            c = -(gi * a[i] + gj * a[j])
            # its largest value over the projected box (the corner picked by the gradient)
            emax = (gi * np.where(gi > 0, hi[:, i], lo[:, i]) + gj * np.where(gj > 0, hi[:, j], lo[:, j]) + c)
            ok &= emax >= 0
    if bbox_test:
        ok &= np.all((T.min(axis=0) <= hi) & (lo <= T.max(axis=0)), axis=1)
    return ok


def _plane_voxels(p0, p1, H):
    """Voxels a boundary segment passes (contract §5): the start voxel plus, for every lattice
    plane it crosses, the voxel entered there, in float64 with the kernels' formulas.

    Along axis ``k`` the segment crosses ``|floor(p1_k/H_k) - floor(p0_k/H_k)|`` planes; at the
    crossing with plane ``m`` (``t = (m H_k - p0_k) / d_k``, ``d = p1 - p0``) the entered voxel
    has index ``m`` (moving up) or ``m - 1`` (moving down) along ``k`` and ``floor(p(t)/H)``
    along the others. This is TRELLIS.2's DDA walk computed per crossing, in parallel; they
    differ only where a segment passes exactly through a lattice edge or corner.
    Returns a list of (3,) int tuples (may leave the grid; the caller filters; may repeat).
    """
    d = p1 - p0
    cur = np.floor(p0 / H).astype(np.int64)
    n = np.abs(np.floor(p1 / H).astype(np.int64) - cur)
    out = [tuple(cur)]
    for ax in range(3):
        for k in range(int(n[ax])):
            if d[ax] >= 0:
                plane, entered = cur[ax] + 1 + k, cur[ax] + 1 + k
            else:
                plane, entered = cur[ax] - k, cur[ax] - k - 1
            t = (float(plane) * H[ax] - p0[ax]) / d[ax]
            p = p0 + t * d
            v = np.floor(p / H).astype(np.int64)
            v[ax] = entered
            out.append(tuple(v))
    return out


def _dda_voxels(p0, p1, H):
    """Voxels visited by the 3D DDA walk from ``p0`` to ``p1`` (TRELLIS.2's traversal), float64.

    Start at ``floor(p0 / H)``; step along the axis with the smallest ``tMax`` (ties resolved
    x < y < z as the C++ ``if`` chain does) while ``tMax <= |p1 - p0|``.
    Returns a list of (3,) int tuples (may leave the grid; the caller filters).
    """
    d = p1 - p0
    length = float(np.sqrt(d @ d))
    d = d / length
    cur = np.floor(p0 / H).astype(np.int64)
    step = np.where(d > 0, 1, -1)
    tmax = np.full(3, np.inf)
    tdelta = np.full(3, np.inf)
    for ax in range(3):
        if d[ax] != 0.0:
            border = H[ax] * (cur[ax] + (1 if step[ax] > 0 else 0))
            tmax[ax] = (border - p0[ax]) / d[ax]
            tdelta[ax] = H[ax] / abs(d[ax])
    out = [tuple(cur)]
    while True:
        if tmax[0] < tmax[1]:
            ax = 0 if tmax[0] < tmax[2] else 2
        else:
            ax = 1 if tmax[1] < tmax[2] else 2
        if tmax[ax] > length:
            break
        cur[ax] += step[ax]
        tmax[ax] += tdelta[ax]
        out.append(tuple(cur))
    return out


def _solve_constrained(M, lo, hi):
    """TRELLIS.2's box-constrained QEF minimisation for voxels whose free optimum is outside.

    Candidates in this order (strict ``<`` keeps the first of equal energies): for fixed
    axis 0, 1, 2 the lower then upper face (2D solve, kept when inside the face); for free
    axis 0, 1, 2 the edges (ax1, ax2) at (lo, lo), (lo, hi), (hi, lo), (hi, hi) (1D solve,
    kept when inside the edge); the 8 corners with x, y, z each taking hi first, then lo
    (the C++ loop's ``c ? min : max`` order). Energy is ``[x, 1] M [x, 1]^T``.

    Args:
        M: (K, 4, 4) float64. lo, hi: (K, 3) float64 voxel boxes.
    Returns:
        (K, 3) float64 minimisers.
    """
    K = len(M)
    best = np.full(K, np.inf)
    xbest = np.zeros((K, 3))

    def consider(p, valid):
        ph = np.concatenate([p, np.ones((K, 1))], axis=1)
        err = np.einsum("ki,kij,kj->k", ph, M, ph)
        take = valid & (err < best)
        best[take] = err[take]
        xbest[take] = p[take]

    for f in range(3):                                  # face constraints (2D)
        a1, a2 = (f + 1) % 3, (f + 2) % 3
        A = np.stack([np.stack([M[:, a1, a1], M[:, a1, a2]], -1),
                      np.stack([M[:, a2, a1], M[:, a2, a2]], -1)], -2)
        for bound in (lo, hi):
            cf = bound[:, f]
            rhs = -np.stack([M[:, a1, f] * cf + M[:, a1, 3], M[:, a2, f] * cf + M[:, a2, 3]], -1)
            x = np.linalg.solve(A, rhs[..., None])[..., 0]
            p = np.empty((K, 3))
            p[:, f] = cf; p[:, a1] = x[:, 0]; p[:, a2] = x[:, 1]
            valid = ((x[:, 0] >= lo[:, a1]) & (x[:, 0] <= hi[:, a1])
                     & (x[:, 1] >= lo[:, a2]) & (x[:, 1] <= hi[:, a2]))
            consider(p, valid)
    for f in range(3):                                  # edge constraints (1D)
        a1, a2 = (f + 1) % 3, (f + 2) % 3
        for b1, b2 in ((lo, lo), (lo, hi), (hi, lo), (hi, hi)):
            c1, c2 = b1[:, a1], b2[:, a2]
            x = -(M[:, f, a1] * c1 + M[:, f, a2] * c2 + M[:, f, 3]) / M[:, f, f]
            p = np.empty((K, 3))
            p[:, f] = x; p[:, a1] = c1; p[:, a2] = c2
            consider(p, (x >= lo[:, f]) & (x <= hi[:, f]))
    for bx in (hi, lo):                                 # corners
        for by in (hi, lo):
            for bz in (hi, lo):
                p = np.stack([bx[:, 0], by[:, 1], bz[:, 2]], -1)
                consider(p, np.ones(K, bool))
    return xbest


def qef_dual_naive(vertices, faces, resolution, aabb, coords, crossings, face_weight=1.0,
                   boundary_weight=0.2, regularization_weight=1e-2, degenerate=None,
                   return_quadrics=False, face_candidates="trellis"):
    """Dual vertices by TRELLIS.2's QEF (contract §5).

    Args:
        vertices: (V, 3) float32/float64. faces: (F, 3) int. resolution: int. aabb: (2, 3).
        coords: (N, 3) int, the sorted voxel set (:func:`voxels_naive`).
        crossings: dict from :func:`crossings_naive` (all crossings).
        face_weight, boundary_weight, regularization_weight: floats.
        degenerate: optional (F,) bool mask.
        return_quadrics: also return the accumulated quadrics before regularisation.
        face_candidates: ``"trellis"`` (the contract: TRELLIS.2's float32 bounding-box range
            ``int(min q / h) <= v < int(max q / h + 1)``, which drops a voxel whose top face
            only touches the triangle's bounding box) or ``"closed"`` (every voxel whose closed
            box touches the triangle; the contract before TRELLIS.2's range was adopted, not
            the contract now, kept to measure the difference). Both then apply the closed
            triangle / box test in float64.

    Returns:
        dual (N, 3) float32 offsets in [0, 1]; with ``return_quadrics`` a tuple
        ``(dual, M (N, 4, 4) float64, mean_sum (N, 3) float64, cnt (N,) int64)``.
    """
    R = int(resolution)
    fr = frame_naive(vertices, aabb, R)
    Q, H = fr["Q"], fr["H"]
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if degenerate is None:
        degenerate = degenerate_faces_naive(Q, faces)
    degenerate = np.asarray(degenerate, bool)
    coords = np.asarray(coords, np.int64).reshape(-1, 3)
    N = len(coords)
    vkeys = _voxel_keys(coords, R)
    M = np.zeros((N, 4, 4))
    msum = np.zeros((N, 3))
    cnt = np.zeros(N, np.int64)
    planes = _face_planes(Q, faces)
    PP = planes[:, :, None] * planes[:, None, :]               # (F, 4, 4)

    # Intersection term: every crossing, all 4 voxels around its edge.
    if len(crossings["face"]):
        around = _around_edge(crossings["voxel"], crossings["axis"])     # (C, 4, 3)
        idx = _lookup(vkeys, _voxel_keys(around, R))                      # (C, 4)
        fc = np.repeat(crossings["face"], 4)
        np.add.at(M, idx.reshape(-1), PP[fc])
        np.add.at(msum, idx.reshape(-1), np.repeat(crossings["point"], 4, axis=0))
        np.add.at(cnt, idx.reshape(-1), 1)

    good = np.nonzero(~degenerate)[0]
    # Face term: candidate voxels from the face's bounding box, then the closed float64
    # triangle / box test on each existing candidate.
    if face_candidates not in ("trellis", "closed"):
        raise ValueError(f"face_candidates must be 'trellis' or 'closed', got {face_candidates!r}")
    if face_weight != 0 and N:
        q32, h32 = fr["q"], fr["h"]
        i_start = np.searchsorted(coords[:, 0], np.arange(R + 1))          # rows of each i
        for f in good:
            T = Q[faces[f]]
            if face_candidates == "trellis":
                # TRELLIS.2's range, float32 arithmetic on q and h, C++ int() truncation:
                # int(min q / h) <= v < int(max q / h + 1); vhi is inclusive.
                t32 = q32[faces[f]]
                vlo = np.trunc(t32.min(axis=0) / h32).astype(np.int64)
                vhi = np.trunc(t32.max(axis=0) / h32 + np.float32(1.0)).astype(np.int64) - 1
            else:
                # closed boxes: v's box [vH, (v+1)H] can touch [tmin, tmax] only for these v
                # (the exact closed test below then decides)
                vlo = np.floor(T.min(axis=0) / H).astype(np.int64) - 1
                vhi = np.floor(T.max(axis=0) / H).astype(np.int64) + 1
            vlo, vhi = np.maximum(vlo, 0), np.minimum(vhi, R - 1)
            if np.any(vhi < vlo):
                continue
            cand = np.arange(i_start[vlo[0]], i_start[vhi[0] + 1])
            cc = coords[cand]
            inb = np.all((cc >= vlo) & (cc <= vhi), axis=1)
            cand, cc = cand[inb], cc[inb]
            if len(cand) == 0:
                continue
            blo = cc * H
            bhi = (cc + 1) * H
            hit = _tri_box_overlap(T, blo, bhi, bbox_test=(face_candidates == "closed"))
            M[cand[hit]] += face_weight * PP[f]

    # Boundary term: face edges {i, j} (by index) used by exactly one face. Degenerate faces
    # count here too (contract §1, as TRELLIS.2): they only decide which edges are boundary.
    if boundary_weight != 0 and N and len(faces):
        ed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        ed = np.sort(ed, axis=1)
        ue, ec = np.unique(ed, axis=0, return_counts=True)
        for i, j in ue[ec == 1]:
            p0, p1 = Q[i], Q[j]
            d = p1 - p0
            if np.sqrt(d @ d) < 1e-6:
                continue
            dn = d / np.sqrt(d @ d)
            A = np.eye(3) - np.outer(dn, dn)
            Aq = A @ p0
            B = np.zeros((4, 4))
            B[:3, :3] = A
            B[:3, 3] = -Aq
            B[3, :3] = -Aq
            B[3, 3] = p0 @ Aq
            vis = np.array(_plane_voxels(p0, p1, H), np.int64)
            inside = np.all((vis >= 0) & (vis < R), axis=1)
            idx = _lookup(vkeys, _voxel_keys(vis[inside], R))
            idx = idx[idx >= 0]
            # add.at: a voxel listed twice (exact lattice-edge ties) counts twice, as in the kernel
            np.add.at(M, idx, boundary_weight * B)

    M_acc = M.copy() if return_quadrics else None
    # Regularisation toward the mean crossing point, weighted by the crossing count.
    safe = np.maximum(cnt, 1)
    m = msum / safe[:, None]
    Rg = np.zeros((N, 4, 4))
    Rg[:, [0, 1, 2], [0, 1, 2]] = 1.0
    Rg[:, :3, 3] = -m
    Rg[:, 3, :3] = -m
    Rg[:, 3, 3] = (m * m).sum(axis=1)
    M = M + (regularization_weight * cnt)[:, None, None] * Rg

    lo = coords * H
    hi = (coords + 1) * H
    x = np.zeros((N, 3))
    if N:
        A = M[:, :3, :3]
        bvec = -M[:, :3, 3]
        x = np.linalg.solve(A, bvec[..., None])[..., 0]
        out = ~np.all((x >= lo) & (x <= hi), axis=1)
        if np.any(out):
            x[out] = _solve_constrained(M[out], lo[out], hi[out])
    dual = np.clip((x - lo) / H, 0.0, 1.0).astype(np.float32)
    if return_quadrics:
        return dual, M_acc, msum, cnt
    return dual


# ----------------------------------------------------------------------------------------
# §6 Split weights
# ----------------------------------------------------------------------------------------
def quads_naive(coords, edge_voxel, edge_axis, resolution):
    """DC quads of intersected edges as voxel indices in TRELLIS.2's corner order (§6).

    Args:
        coords: (N, 3) int sorted voxel set. edge_voxel: (E, 3) int owner voxels.
        edge_axis: (E,) int. resolution: int.
    Returns:
        (E, 4) int64 indices into coords (-1 where a voxel is missing, which the encoder
        never produces).
    """
    R = int(resolution)
    edge_voxel = np.asarray(edge_voxel, np.int64).reshape(-1, 3)
    edge_axis = np.asarray(edge_axis, np.int64)
    corners = edge_voxel[:, None, :] + QUAD_OFFSETS[edge_axis]
    return _lookup(_voxel_keys(coords, R), _voxel_keys(corners, R))


def _point_triangle_dist2(p, T):
    """Squared exact distance from points ``p`` (n, 3) to one triangle ``T`` (3, 3), float64.

    The closest point is either the plane projection (when it falls inside the triangle)
    or the closest point of one of the three edges.
    """
    a, b, c = T
    ab, ac = b - a, c - a
    n = _cross(ab, ac)
    nn = n @ n
    ap = p - a
    beta = _cross(ap, ac) @ n / nn
    gamma = _cross(ab, ap) @ n / nn
    inside = (beta >= 0) & (gamma >= 0) & (beta + gamma <= 1)
    dplane = (ap @ n) ** 2 / nn
    best = np.where(inside, dplane, np.inf)
    for u, v in ((a, b), (b, c), (c, a)):
        e = v - u
        t = np.clip(((p - u) @ e) / (e @ e), 0.0, 1.0)
        q = u + t[:, None] * e
        dd = p - q
        best = np.minimum(best, (dd * dd).sum(axis=1))
    return best


def point_triangle_distance_naive(points, triangles, hint=None):
    """Exact Euclidean distance from each point to the nearest triangle, float64.

    Brute force over all triangles, but each triangle first only looks at the points
    within ``hint`` of its bounding box; points that found nothing that close are redone
    against every triangle. This is exact: if the true nearest triangle is within
    ``hint``, the point lies in that triangle's box grown by ``hint`` and was tested.

    Args:
        points: (P, 3) float64. triangles: (T, 3, 3) float64 (non-degenerate).
        hint: optional float, expected distance scale (None: pure brute force).
    Returns:
        (P,) float64 distances (inf when there are no triangles).
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    triangles = np.asarray(triangles, np.float64).reshape(-1, 3, 3)
    best = np.full(len(points), np.inf)
    if len(points) == 0 or len(triangles) == 0:
        return np.sqrt(best)
    if hint is not None:
        ox = np.argsort(points[:, 0], kind="stable")
        px = points[ox, 0]
        for T in triangles:
            tmin, tmax = T.min(axis=0) - hint, T.max(axis=0) + hint
            i0 = np.searchsorted(px, tmin[0], side="left")
            i1 = np.searchsorted(px, tmax[0], side="right")
            sel = ox[i0:i1]
            pp = points[sel]
            inb = np.all((pp >= tmin) & (pp <= tmax), axis=1)
            sel = sel[inb]
            if len(sel):
                best[sel] = np.minimum(best[sel], _point_triangle_dist2(points[sel], T))
        redo = np.nonzero(~(best <= hint * hint))[0]
    else:
        redo = np.arange(len(points))
    if len(redo):
        sub = np.full(len(redo), np.inf)
        for T in triangles:
            sub = np.minimum(sub, _point_triangle_dist2(points[redo], T))
        best[redo] = sub
    return np.sqrt(best)


def split_naive(vertices, faces, resolution, aabb, coords, dual, edge_voxel, edge_axis,
                split_rounds=8, degenerate=None, return_details=False, distances=None):
    """Split weights by integer diagonal votes (contract §6).

    Each DC quad prefers the diagonal whose midpoint (of its two dual vertices, in the
    world-relative frame, float64) is nearer to the input surface (exact point-triangle
    distance over all non-degenerate faces) by more than ``1e-4`` voxel (``max(H)``).
    Otherwise (``|d02 - d13| <= 1e-4`` voxel: flat regions) the quad has no preference: it
    never votes and counts as agreeing.

    Args:
        vertices, faces, resolution, aabb: as :func:`encode_naive`.
        coords: (N, 3) int sorted voxels. dual: (N, 3) float32 offsets.
        edge_voxel: (E, 3) int, edge_axis: (E,) int: the intersected edges.
        split_rounds: int number of vote rounds.
        degenerate: optional (F,) bool mask.
        return_details: also return a dict with ``quads`` (E, 4) int64, ``preference``
            (E,) int64 (+1: 0-2, -1: 1-3, 0: no preference), ``votes`` (N,) int64, ``d02``, ``d13``
            (E,) float64.
        distances: optional ``(d02, d13)`` (E,) arrays of midpoint-to-surface distances
            (world-relative units) to use instead of the exact float64 ones, e.g. the kernels'
            float32 BVH distances, to check the vote rounds on their own.

    Returns:
        ``(split (N, 1) float32, agreement float)`` (plus details when asked).
    """
    R = int(resolution)
    fr = frame_naive(vertices, aabb, R)
    Q, H = fr["Q"], fr["H"]
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if degenerate is None:
        degenerate = degenerate_faces_naive(Q, faces)
    coords = np.asarray(coords, np.int64).reshape(-1, 3)
    N = len(coords)
    quads = quads_naive(coords, edge_voxel, edge_axis, R)
    world = (coords + np.asarray(dual, np.float32).astype(np.float64)) * H   # world-relative
    if distances is None:
        tris = Q[faces[~np.asarray(degenerate, bool)]]
        m02 = (world[quads[:, 0]] + world[quads[:, 2]]) * 0.5
        m13 = (world[quads[:, 1]] + world[quads[:, 3]]) * 0.5
        dist = point_triangle_distance_naive(np.concatenate([m02, m13]), tris, hint=3.0 * float(H.max()))
        d02, d13 = dist[:len(quads)], dist[len(quads):]
    else:
        d02, d13 = (np.asarray(d, np.float64).reshape(len(quads)) for d in distances)
    # +1: diagonal 0-2 is nearer, -1: 1-3 is nearer, 0: within the tie tolerance.
    tie = SPLIT_TIE_VOXELS * float(H.max())
    preference = np.where(d13 - d02 > tie, 1, np.where(d02 - d13 > tie, -1, 0)).astype(np.int64)

    def choice(votes):
        """+1 where the weights pick diagonal 0-2 (``n0 + n2 > n1 + n3``), else -1."""
        return np.where(votes[quads[:, 0]] + votes[quads[:, 2]] > votes[quads[:, 1]] + votes[quads[:, 3]], 1, -1)

    votes = np.zeros(N, np.int64)
    for _ in range(int(split_rounds)):
        # Jacobi rounds: every quad reads the votes of the previous round (the kernel adds
        # into a second buffer with integer atomics).
        wrong = (preference != 0) & (choice(votes) != preference)
        if not np.any(wrong):
            break
        q, p = quads[wrong], preference[wrong]
        delta = np.zeros(N, np.int64)
        for k, sign in ((0, 1), (2, 1), (1, -1), (3, -1)):
            np.add.at(delta, q[:, k], sign * p)
        votes += delta
    agree = (preference == 0) | (choice(votes) == preference)
    agreement = float(agree.mean()) if len(quads) else 1.0
    split = np.power(2.0, votes / 4.0).astype(np.float32).reshape(N, 1)
    if return_details:
        return split, agreement, {"quads": quads, "preference": preference, "votes": votes,
                                  "d02": d02, "d13": d13}
    return split, agreement


# ----------------------------------------------------------------------------------------
# Everything
# ----------------------------------------------------------------------------------------
def encode_naive(vertices, faces, resolution, aabb, face_weight=1.0, boundary_weight=0.2,
                 regularization_weight=1e-2, split_rounds=8):
    """Encode a triangle mesh to the BDF flexible dual grid (contract ``docs/encoding.md``).

    The input is assumed valid (the public API validates it).

    Args:
        vertices: (V, 3) float32/float64. faces: (F, 3) int. resolution: int ``R``.
        aabb: (2, 3) ``[lo, hi]``.
        face_weight, boundary_weight, regularization_weight: QEF weights.
        split_rounds: int vote rounds for the split weights.

    Returns:
        dict with ``coords`` (N, 3) int32 (sorted), ``dual`` (N, 3) float32,
        ``intersected`` (N, 3) bool, ``bdf`` (N, 3) float32, ``split`` (N, 1) float32,
        ``crossings`` (all crossings, see :func:`crossings_naive`) and ``report``
        (degenerate_faces, multi_crossed_edges, lost_vertices, shared_peaks,
        unused_vertices, voxels, crossings, welded_vertices, split_agreement).
    """
    R = int(resolution)
    fr = frame_naive(vertices, aabb, R)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    degenerate = degenerate_faces_naive(fr["Q"], faces)

    cr = crossings_naive(vertices, faces, R, aabb, degenerate=degenerate)
    ed = edges_naive(cr, R)
    coords = voxels_naive(cr, R)
    N = len(coords)
    vkeys = _voxel_keys(coords, R)

    intersected = np.zeros((N, 3), bool)
    bdf = np.zeros((N, 3), np.float32)
    own = _lookup(vkeys, _voxel_keys(ed["voxel"], R))
    intersected[own, ed["axis"]] = True
    bdf[own, ed["axis"]] = ed["bdf"]

    pk = vertex_peaks_naive(vertices, faces, cr, R, aabb, degenerate=degenerate)
    if len(pk["peak_keys"]):
        a = pk["peak_keys"] % 3
        vk = pk["peak_keys"] // 3
        bdf[_lookup(vkeys, vk), a] = np.float32(1.0)

    dual = qef_dual_naive(vertices, faces, R, aabb, coords, cr, face_weight, boundary_weight,
                          regularization_weight, degenerate=degenerate)
    split, agreement = split_naive(vertices, faces, R, aabb, coords, dual, ed["voxel"], ed["axis"],
                                   split_rounds=split_rounds, degenerate=degenerate)
    report = {
        "degenerate_faces": int(degenerate.sum()),
        "multi_crossed_edges": ed["multi_crossed"],
        "lost_vertices": pk["lost"],
        "shared_peaks": pk["shared"],
        "unused_vertices": pk["unused"],
        "voxels": int(N),
        "crossings": int(len(cr["face"])),
        "edges": int(len(ed["key"])),
        # Contract gap: counted over all input vertices (distinct float32 positions).
        "welded_vertices": int(pk["n_welded"]),
        "split_agreement": agreement,
    }
    return {"coords": coords, "dual": dual, "intersected": intersected, "bdf": bdf,
            "split": split, "crossings": cr, "report": report}
