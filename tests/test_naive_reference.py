"""Tests of the naive numpy reference encoder ``bdf_warp._naive`` (docs/encoding.md).

1. Compatibility with TRELLIS.2's own encoder on the reference outputs in ``../shared/ovoxel``:
   the set of intersected (voxel, axis) edges and the voxel set must be *equal*; the dual
   vertices agree closely (TRELLIS.2 accumulates and solves its QEF in float32, the
   contract in float64, so they cannot be bit-equal).
2. Synthetic edge cases: lattice-aligned cube, triangles through lattice points and along
   lattice lines, sub-voxel triangles, an open patch, a non-manifold fan; invariants of
   every stage.
"""
import importlib.util
import time
from pathlib import Path

import numpy as np
import pytest

try:
    from bdf_warp import _naive
except Exception:  # bdf_warp/__init__ may be mid-edit: load the module file directly
    _spec = importlib.util.spec_from_file_location(
        "bdf_warp_naive_direct", Path(__file__).resolve().parents[1] / "bdf_warp" / "_naive.py")
    _naive = importlib.util.module_from_spec(_spec)
    _spec.loader.exec_module(_naive)

OVOXEL = Path(__file__).resolve().parents[2] / "shared" / "ovoxel"
UNIT = [[-0.5] * 3, [0.5] * 3]


# ----------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------
def _vkey(coords, R):
    c = np.asarray(coords, np.int64)
    return (c[:, 0] * R + c[:, 1]) * R + c[:, 2]


def _edge_set(coords, intersected, R):
    k = _vkey(coords, R)
    return set(np.concatenate([k[intersected[:, a]] * 3 + a for a in range(3)]).tolist())


def check_invariants(out, vertices, faces, R, aabb):
    """Stage-independent properties every encoding must have (shapes, ranges, consistency)."""
    coords, inter, bdf = out["coords"], out["intersected"], out["bdf"]
    N = len(coords)
    assert coords.dtype == np.int32 and coords.shape == (N, 3)
    assert out["dual"].dtype == np.float32 and out["dual"].shape == (N, 3)
    assert inter.dtype == bool and inter.shape == (N, 3)
    assert bdf.dtype == np.float32 and bdf.shape == (N, 3)
    assert out["split"].dtype == np.float32 and out["split"].shape == (N, 1)
    keys = _vkey(coords, R)
    assert np.all(np.diff(keys) > 0), "coords must be unique and lexicographically sorted"
    assert np.all((coords >= 0) & (coords < R))
    # bdf in [1/3, 1] on intersected edges, 0 elsewhere
    assert np.all(bdf[~inter] == 0)
    assert np.all((bdf[inter] >= np.float32(1 / 3) - 1e-6) & (bdf[inter] <= 1))
    assert np.all((out["dual"] >= 0) & (out["dual"] <= 1))
    assert np.all(out["split"] > 0)

    cr = out["crossings"]
    C = len(cr["face"])
    assert cr["voxel"].dtype == np.int32 and cr["axis"].dtype == np.int8
    assert cr["face"].dtype == np.int64 and cr["point"].dtype == np.float64
    assert cr["weights"].dtype == np.float64 and cr["bdf"].dtype == np.float32
    ek = _naive.edge_keys_naive(cr["voxel"], cr["axis"], R)
    order = np.lexsort((cr["face"], ek))
    assert np.array_equal(order, np.arange(C)), "crossings sorted by (edge key, face)"
    assert out["report"]["crossings"] == C and out["report"]["voxels"] == N

    fr = _naive.frame_naive(vertices, aabb, R)
    Q, H = fr["Q"], fr["H"]
    if C:
        w = cr["weights"]
        assert np.all(w >= 0) and np.allclose(w.sum(1), 1.0, atol=1e-12)
        assert np.array_equal(cr["bdf"], w.max(1).astype(np.float32))
        # the crossing point lies on its lattice line, in its edge, and on its face
        a = cr["axis"].astype(np.int64)
        r = np.arange(C)
        b, c = (a + 1) % 3, (a + 2) % 3
        v = cr["voxel"].astype(np.int64)
        P = cr["point"]
        assert np.array_equal(P[r, b], _naive.lattice_naive(v[r, b] + 1, H[b]))
        assert np.array_equal(P[r, c], _naive.lattice_naive(v[r, c] + 1, H[c]))
        assert np.array_equal(np.trunc(P[r, a] / H[a]).astype(np.int64), v[r, a])
        T = Q[np.asarray(faces, np.int64)[cr["face"]]]
        bary = np.einsum("ck,ckd->cd", w, T)
        assert np.allclose(bary, P, rtol=0, atol=1e-9 * max(1.0, float(np.abs(Q).max())))
        # every crossing's edge is intersected; its bdf is the max over the edge (or a peak)
        own = _naive._lookup(keys, _vkey(v, R))
        assert np.all(own >= 0) and np.all(inter[own, a])
        ue, inv = np.unique(ek, return_inverse=True)
        emax = np.full(len(ue), -1.0, np.float32)
        np.maximum.at(emax, inv, cr["bdf"])
        eown = _naive._lookup(keys, ue // 3)
        stored = bdf[eown, ue % 3]
        assert np.all((stored == emax) | (stored == 1.0))
        assert int(inter.sum()) == len(ue)
    # every intersected edge has its 4 voxels (its DC quad is complete)
    vi, ax = np.nonzero(inter)
    quads = _naive.quads_naive(coords, coords[vi], ax, R)
    assert np.all(quads >= 0)
    # vertex peaks: a vertex within one voxel of a crossing of one of its faces gets an
    # edge with bdf exactly 1.0 (brute force over all crossings, independent of the encoder)
    faces = np.asarray(faces, np.int64)
    if C:
        _, weld = np.unique(fr["v32"] + np.float32(0), axis=0, return_inverse=True)
        weld = weld.reshape(-1)
        fv = faces[cr["face"]]
        d = (np.linalg.norm(P[:, None, :] - Q[fv], axis=2) / float(H.max())).reshape(-1)
        w = weld[fv].reshape(-1)
        dmin = np.full(weld.max() + 1, np.inf)
        np.minimum.at(dmin, w, d)
        near = d <= dmin[w] + 2e-6                     # peaks compare quantised distances
        is_peak = np.repeat(bdf[own, a] == 1.0, 3)
        has_peak = np.zeros(len(dmin), bool)
        np.logical_or.at(has_peak, w[near], is_peak[near])
        assert np.all(has_peak[dmin <= 1.0]), "a vertex within one voxel of a crossing has no peak"
    return quads


def quad_sides_even(coords, inter, R):
    """True if every DC quad side (pair of voxels) is shared by an even number of quads."""
    vi, ax = np.nonzero(inter)
    quads = _naive.quads_naive(coords, coords[vi], ax, R)
    sides = np.concatenate([np.sort(quads[:, [k, (k + 1) % 4]], axis=1) for k in range(4)])
    _, cnt = np.unique(sides, axis=0, return_counts=True)
    return bool(np.all(cnt % 2 == 0)), cnt


def _line_counts(cr):
    """Crossings per lattice line (axis, v[b], v[c])."""
    a = cr["axis"].astype(np.int64)
    r = np.arange(len(a))
    v = cr["voxel"].astype(np.int64)
    lines = np.stack([a, v[r, (a + 1) % 3], v[r, (a + 2) % 3]], 1)
    return np.unique(lines, axis=0, return_counts=True)


def cube(lo, hi):
    """Closed axis-aligned box, 12 outward-facing triangles."""
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    V = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], np.float64)
    F = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                  [2, 3, 7], [2, 7, 6], [1, 2, 6], [1, 6, 5], [0, 4, 7], [0, 7, 3]], np.int64)
    return V, F


# ----------------------------------------------------------------------------------------
# 1. TRELLIS.2 compatibility
# ----------------------------------------------------------------------------------------
def _ovoxel_cases():
    names = sorted(p.stem for p in OVOXEL.glob("*.npz")) if OVOXEL.is_dir() else []
    cases = []
    for n in names:
        marks = [pytest.mark.slow] if n.endswith("_256") else []
        cases.append(pytest.param(n, marks=marks, id=n))
    return cases or [pytest.param(None, id="ovoxel-missing")]


@pytest.mark.parametrize("name", _ovoxel_cases())
def test_trellis2_compatibility(name):
    if name is None or not OVOXEL.is_dir():
        pytest.skip(f"{OVOXEL} not present")
    d = np.load(OVOXEL / f"{name}.npz")
    R = int(d["grid"])
    V, F = d["vertices"], d["faces"]
    t = time.perf_counter()
    out = _naive.encode_naive(V, F, R, UNIT, face_weight=1.0, boundary_weight=0.2,
                              regularization_weight=1e-2)
    dt = time.perf_counter() - t
    check_invariants(out, V, F, R, UNIT)

    # exact: intersected edges and voxels
    ref_edges = _edge_set(d["coords"], d["intersected"], R)
    our_edges = _edge_set(out["coords"], out["intersected"], R)
    assert our_edges == ref_edges, (f"{len(ref_edges - our_edges)} edges missing, "
                                    f"{len(our_edges - ref_edges)} extra")
    rk = _vkey(d["coords"], R)
    o = np.argsort(rk)
    assert np.array_equal(_vkey(out["coords"], R), rk[o]), "voxel sets differ"

    # close: dual vertices (offsets in voxels), the contract (TRELLIS.2's face-term candidate
    # range) and, for comparison, every voxel whose closed box touches the face
    ref = d["offsets"][o]
    diff = np.abs(out["dual"] - ref).max(1)
    dual_c = _naive.qef_dual_naive(V, F, R, UNIT, out["coords"], out["crossings"], 1.0, 0.2, 1e-2,
                                   face_candidates="closed")
    diff_c = np.abs(dual_c - ref).max(1)
    for label, x in (("contract", diff), ("closed-boxes", diff_c)):
        print(f"\n{name} [{label}] {dt:.1f}s edges={len(ref_edges)} voxels={len(rk)} dual |d| "
              f"median {np.median(x):.2e} p90 {np.percentile(x, 90):.2e} p99 {np.percentile(x, 99):.2e} "
              f"max {x.max():.2e}; within 1e-3: {(x < 1e-3).mean():.4f}, 1e-2: {(x < 1e-2).mean():.4f}")
    # Bounds set from measurements: TRELLIS.2's float32 QEF leaves a median 2e-4 (R=128) to
    # 7e-4 (R=256) voxel of noise; at 1e-3 voxel only 64-94% agree, at 1e-2 voxel 99.1-99.8%
    # with the contract's candidate range (98.1-99.8% with closed boxes). The rest are voxels
    # where float32 energies pick another face/edge/corner of the box (TRELLIS.2's choice has
    # the higher float64 energy in every case we checked).
    assert np.median(diff) < 1e-3
    assert (diff < 1e-2).mean() > 0.99
    assert np.median(diff_c) < 1e-3
    assert (diff_c < 1e-2).mean() > 0.975


# ----------------------------------------------------------------------------------------
# 2. Synthetic edge cases
# ----------------------------------------------------------------------------------------
R16 = 16
BOX01 = [[0.0] * 3, [1.0] * 3]      # h = 1/16 exactly: lattice coordinates are exact


def test_cube_on_voxel_boundaries_is_closed():
    h = 1.0 / R16
    V, F = cube((4 * h,) * 3, (12 * h,) * 3)
    out = _naive.encode_naive(V, F, R16, BOX01)
    check_invariants(out, V, F, R16, BOX01)
    cr = out["crossings"]
    lines, cnt = _line_counts(cr)
    # half-open ownership: along each axis the lattice lines with both other coordinates
    # in (4h, 12h] are hit, each exactly twice (entry and exit), nothing is counted twice
    assert np.all(cnt == 2)
    assert len(lines) == 3 * 8 * 8
    assert np.all((lines[:, 1:] >= 4) & (lines[:, 1:] <= 11))
    assert out["report"]["multi_crossed_edges"] == 0
    # a crossing exactly on the plane x = 4h belongs to the edge [4h, 5h] (trunc)
    a = cr["axis"].astype(np.int64)
    assert set(cr["voxel"][np.arange(len(a)), a].tolist()) == {4, 12}
    ok, _ = quad_sides_even(out["coords"], out["intersected"], R16)
    assert ok, "DC surface of a closed mesh must be closed"
    # corner (12h, 12h, 12h) is itself a crossing point -> its edge is a peak
    assert out["report"]["lost_vertices"] == 1          # only (4h, 4h, 4h) is > 1 voxel away
    assert out["report"]["degenerate_faces"] == 0 and out["report"]["unused_vertices"] == 0


def _parity_closed(coords, crossings, R):
    """DC closure with flags = parity of the crossings on each edge (the watertightness of
    the crossing stage itself; boolean flags lose it where an edge is crossed twice)."""
    ed = _naive.edges_naive(crossings, R)
    odd = ed["key"][ed["count"] % 2 == 1]
    flags = np.zeros((len(coords), 3), bool)
    flags[_naive._lookup(_vkey(coords, R), odd // 3), odd % 3] = True
    return quad_sides_even(coords, flags, R)[0]


def _icosphere(n=2):
    t = (1 + 5 ** 0.5) / 2
    V = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
         [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]
    F = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
         [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
         [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    V = [np.array(v, float) / np.linalg.norm(v) for v in V]
    for _ in range(n):
        mid, F2 = {}, []
        def m(i, j):
            k = (min(i, j), max(i, j))
            if k not in mid:
                p = V[i] + V[j]
                V.append(p / np.linalg.norm(p))
                mid[k] = len(V) - 1
            return mid[k]
        for a, b, c in F:
            ab, bc, ca = m(a, b), m(b, c), m(c, a)
            F2 += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        F = F2
    return np.array(V), np.array(F)


@pytest.mark.parametrize("shift", [0.37, 0.5])
def test_closed_meshes_give_closed_dc_surface(shift):
    """Box, tetrahedron and icosphere in general position: every lattice line crosses them an
    even number of times and the DC quads are closed (parity flags always; the boolean flags
    too when no edge is crossed twice)."""
    h = 1.0 / R16
    meshes = [cube(((3 + shift) * h,) * 3, ((11 + shift) * h, (9 + shift) * h, (13 + shift) * h)),
              (np.array([[2.0, 3.0, 2.5], [12.5, 4.0, 3.0], [5.0, 13.0, 4.0], [6.0, 6.0, 12.0]]) * h + shift * h,
               np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]]))]
    sv, sf = _icosphere(2)
    meshes.append(((sv * 5.5 + 8 + shift) * h, sf))
    for v, f in meshes:
        out = _naive.encode_naive(v, f, R16, BOX01)
        check_invariants(out, v, f, R16, BOX01)
        _, cnt = _line_counts(out["crossings"])
        assert np.all(cnt % 2 == 0)
        assert _parity_closed(out["coords"], out["crossings"], R16)
        if out["report"]["multi_crossed_edges"] == 0:
            assert quad_sides_even(out["coords"], out["intersected"], R16)[0]


@pytest.mark.xfail(strict=True, reason="contract/TRELLIS.2 depth lerp: (1-a)*Z + a*Z != Z, so a crossing "
                   "on the lattice plane x = 3h can get z = 2.9999999999999996h and land in voxel 2")
def test_lattice_plane_box_depth_rounding():
    h = 1.0 / R16
    V, F = cube((3 * h,) * 3, (11 * h, 9 * h, 13 * h))
    out = _naive.encode_naive(V, F, R16, BOX01)
    cr = out["crossings"]
    a = cr["axis"].astype(np.int64)
    assert np.all(np.isin(cr["voxel"][np.arange(len(a)), a], [3, 11, 9, 13]))


@pytest.mark.xfail(strict=True, reason="contract/TRELLIS.2: a lattice point lying exactly on the surface is "
                   "put on the side each lattice line comes from (trunc), which differs between the three "
                   "axes, so the DC surface of a lattice-aligned octahedron has odd quad sides")
def test_lattice_octahedron_is_closed():
    h = 1.0 / R16
    c, r = np.array([8.0, 8, 8]), 5
    V = np.array([c + [r, 0, 0], c - [r, 0, 0], c + [0, r, 0], c - [0, r, 0], c + [0, 0, r], c - [0, 0, r]]) * h
    F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    out = _naive.encode_naive(V, F, R16, BOX01)
    _, cnt = _line_counts(out["crossings"])
    assert np.all(cnt % 2 == 0)                     # this part holds
    assert _parity_closed(out["coords"], out["crossings"], R16)


def test_triangle_along_lattice_lines():
    """A flat triangle in the lattice plane z = 5h whose legs lie on lattice lines."""
    h = 1.0 / R16
    V = np.array([[2, 2, 5], [10, 2, 5], [2, 10, 5]], np.float64) * h
    F = np.array([[0, 1, 2]])
    cr = _naive.crossings_naive(V, F, R16, BOX01)
    # projections along x and y are segments: no crossings; along z: the lattice points
    # (i, j) with i > 2, j > 2 (left and bottom edges own nothing), i + j <= 12 (the
    # hypotenuse is a right edge and owns its points)
    assert np.all(cr["axis"] == 2)
    pts = {(int(v[0]) + 1, int(v[1]) + 1) for v in cr["voxel"]}
    expect = {(i, j) for i in range(3, 10) for j in range(3, 10) if i + j <= 12}
    assert pts == expect and len(cr["face"]) == 28
    assert np.all(cr["voxel"][:, 2] == 5)
    # the second half of the square shares the hypotenuse: together every lattice point of
    # (2, 10]^2 is hit exactly once (watertight tie rule)
    V2 = np.concatenate([V, np.array([[10, 10, 5]]) * h])
    F2 = np.array([[0, 1, 2], [1, 3, 2]])
    out = _naive.encode_naive(V2, F2, R16, BOX01)
    check_invariants(out, V2, F2, R16, BOX01)
    pts = [(int(v[0]) + 1, int(v[1]) + 1) for v in out["crossings"]["voxel"]]
    assert len(pts) == len(set(pts)) == 64
    assert set(pts) == {(i, j) for i in range(3, 11) for j in range(3, 11)}
    assert out["report"]["multi_crossed_edges"] == 0


def test_quad_through_lattice_points_is_watertight_for_both_diagonals():
    """A tilted planar quad whose vertices, diagonals and interior hit lattice points."""
    h = 1.0 / R16
    # plane z = 1 + (x + y) / 2 (in voxels): vertices and both diagonals on lattice points
    V = np.array([[2, 2, 3], [10, 2, 7], [10, 10, 11], [2, 10, 7]], np.float64) * h
    sets = []
    for F in (np.array([[0, 1, 2], [0, 2, 3]]), np.array([[0, 1, 3], [1, 2, 3]])):
        out = _naive.encode_naive(V, F, R16, BOX01)
        check_invariants(out, V, F, R16, BOX01)
        lines, cnt = _line_counts(out["crossings"])
        assert np.all(cnt == 1), "a lattice line crosses a planar quad at most once"
        assert out["report"]["multi_crossed_edges"] == 0
        sets.append({tuple(x) for x in lines.tolist()})
        # z-lines: exactly the lattice points of (2, 10]^2
        zl = lines[lines[:, 0] == 2][:, 1:] + 1
        assert {tuple(x) for x in zl.tolist()} == {(i, j) for i in range(3, 11) for j in range(3, 11)}
    assert sets[0] == sets[1], "which lattice lines are hit must not depend on the diagonal"


def test_subvoxel_triangles():
    h = 1.0 / R16
    # strictly inside one voxel: nothing crosses, everything is reported lost
    V = np.array([[5.2, 5.3, 5.4], [5.6, 5.3, 5.5], [5.3, 5.7, 5.6]]) * h
    out = _naive.encode_naive(V, [[0, 1, 2]], R16, BOX01)
    assert len(out["coords"]) == 0 and len(out["crossings"]["face"]) == 0
    assert out["report"]["lost_vertices"] == 3 and out["report"]["split_agreement"] == 1.0
    # straddling one z-line (x = y = 6h): exactly one crossing, 4 voxels, all 3 vertices
    # choose that edge as their peak
    V = np.array([[5.8, 5.8, 3.3], [6.3, 5.9, 3.4], [5.9, 6.3, 3.6]]) * h
    out = _naive.encode_naive(V, [[0, 1, 2]], R16, BOX01)
    check_invariants(out, V, [[0, 1, 2]], R16, BOX01)
    cr = out["crossings"]
    assert len(cr["face"]) == 1 and int(cr["axis"][0]) == 2
    assert cr["voxel"][0].tolist() == [5, 5, 3]
    assert len(out["coords"]) == 4 and int(out["intersected"].sum()) == 1
    assert out["bdf"][out["intersected"]].tolist() == [1.0]
    assert out["report"]["shared_peaks"] == 3 and out["report"]["lost_vertices"] == 0


def test_open_square_patch():
    h = 1.0 / R16
    V = np.array([[2.3, 2.1, 3.2], [12.6, 3.4, 6.1], [11.4, 12.7, 9.9], [1.7, 11.2, 7.3]]) * h
    F = np.array([[0, 1, 2], [0, 2, 3]])
    out = _naive.encode_naive(V, F, R16, BOX01)
    check_invariants(out, V, F, R16, BOX01)
    lines, cnt = _line_counts(out["crossings"])
    assert np.all(cnt == 1)
    ok, cnt = quad_sides_even(out["coords"], out["intersected"], R16)
    assert not ok, "an open patch has a DC boundary"
    # the boundary term moves only voxels that the boundary DDA walks reach
    no_b = _naive.qef_dual_naive(V, F, R16, BOX01, out["coords"], out["crossings"], 1.0, 0.0, 1e-2)
    fr = _naive.frame_naive(V, BOX01, R16)
    walked = set()
    for i, j in ((0, 1), (1, 2), (2, 3), (0, 3)):
        walked |= set(_naive._dda_voxels(fr["Q"][i], fr["Q"][j], fr["H"]))
    moved = np.any(no_b != out["dual"], axis=1)
    assert moved.any()
    assert {tuple(c) for c in out["coords"][moved].tolist()} <= walked


def test_nonmanifold_fan_tie_rule():
    """Three triangles sharing one edge; the shared edge passes through lattice lines."""
    h = 1.0 / R16
    # the shared edge (0, 1) runs through the lattice points (4,4,4), (5,5,5), ..., (10,10,10)
    V = np.array([[4, 4, 4], [10, 10, 10], [4.5, 11.2, 6.1], [10.7, 3.9, 5.2], [5.1, 6.3, 12.4]],
                 np.float64) * h
    F = np.array([[0, 1, 2], [0, 1, 3], [1, 0, 4]])
    out = _naive.encode_naive(V, F, R16, BOX01)
    check_invariants(out, V, F, R16, BOX01)
    ed = _naive.edges_naive(out["crossings"], R16)
    assert out["report"]["multi_crossed_edges"] == ed["multi_crossed"] > 0
    cr = out["crossings"]
    key = _naive.edge_keys_naive(cr["voxel"], cr["axis"], R16)
    for k, kept_face, kept_bdf in zip(ed["key"], ed["face"], ed["bdf"]):
        m = key == k
        best = cr["bdf"][m].max()
        assert kept_bdf == best
        assert kept_face == cr["face"][m][cr["bdf"][m] == best].min(), "ties go to the smallest face"
    # the shared edge (by index) is used by 3 faces, so it is no boundary; the others are
    dual0 = _naive.qef_dual_naive(V, F, R16, BOX01, out["coords"], cr, 1.0, 0.0, 1e-2)
    assert np.any(dual0 != out["dual"])


# ----------------------------------------------------------------------------------------
# stage checks
# ----------------------------------------------------------------------------------------
def test_lattice_positions_are_float32_products():
    """Contract §2: lattice line ``idx`` lies at ``float64(float32(idx) * h)``; with R = 40 ``h``
    is no power of two and that differs from the float64 product for most ``idx``."""
    R = 40
    V = np.array([[0.1, 0.12, 0.2], [0.9, 0.3, 0.45], [0.35, 0.87, 0.7]])
    cr = _naive.crossings_naive(V, [[0, 1, 2]], R, BOX01)
    h32 = _naive.frame_naive(V, BOX01, R)["h"]
    a = cr["axis"].astype(np.int64)
    r = np.arange(len(a))
    for o in (1, 2):
        ax = (a + o) % 3
        idx = cr["voxel"][r, ax].astype(np.int64) + 1
        expect = np.array([np.float64(np.float32(i) * h32[k]) for i, k in zip(idx, ax)])
        assert np.array_equal(cr["point"][r, ax], expect)
        assert np.any(expect != idx * h32.astype(np.float64)[ax])


def test_face_term_candidates_are_trellis_range():
    """Contract §5: candidates ``int(min q / h) <= v < int(max q / h + 1)``. A flat face on the
    lattice plane z = 4h adds its plane to voxels k = 4 but not to voxels k = 3, whose closed
    boxes touch it from below (``face_candidates="closed"`` takes those too). A parallel face
    at z = 3.5h creates the k = 3 voxels."""
    h = 1.0 / R16
    xy = np.array([[2.3, 2.6], [9.4, 3.1], [4.2, 10.7]])
    V = np.concatenate([np.c_[xy, np.full(3, 4.0)], np.c_[xy, np.full(3, 3.5)]]) * h
    F = np.array([[0, 1, 2], [3, 4, 5]])
    cr = _naive.crossings_naive(V, F, R16, BOX01)
    coords = _naive.voxels_naive(cr, R16)
    assert set(coords[:, 2].tolist()) == {3, 4}
    M = {}
    for mode in ("trellis", "closed"):
        _, M[mode], _, _ = _naive.qef_dual_naive(V, F, R16, BOX01, coords, cr, 1.0, 0.0, 1e-2,
                                                 return_quadrics=True, face_candidates=mode)
    diff = M["closed"] - M["trellis"]
    P = _naive._face_planes(_naive.frame_naive(V, BOX01, R16)["Q"], F)[0]
    PP = np.outer(P, P)
    below = coords[:, 2] == 3
    assert np.all(diff[~below] == 0)
    touched = np.array([np.allclose(d, PP, rtol=0, atol=1e-12) for d in diff[below]])
    untouched = np.all(diff[below] == 0, axis=(1, 2))
    assert np.all(touched | untouched) and touched.mean() > 0.5


def test_split_tie_tolerance():
    """Contract §6: no preference when |d02 - d13| <= 1e-4 voxel, else the nearer diagonal."""
    V, F = cube((0.21, 0.26, 0.23), (0.77, 0.71, 0.74))
    out = _naive.encode_naive(V, F, R16, BOX01)
    vi, ax = np.nonzero(out["intersected"])
    E = len(vi)
    hv = float(_naive.frame_naive(V, BOX01, R16)["H"].max())
    base = np.full(E, 0.3 * hv)
    delta = np.array([-2e-4, -1e-4, -0.5e-4, 0.0, 0.5e-4, 1e-4, 2e-4]) * hv
    d02 = base + np.resize(delta, E)
    _, _, det = _naive.split_naive(V, F, R16, BOX01, out["coords"], out["dual"], out["coords"][vi], ax,
                                   return_details=True, distances=(d02, base))
    expect = np.resize(np.array([1, 0, 0, 0, 0, 0, -1]), E)
    # the +-1e-4 entries sit on the threshold up to float rounding of base + delta
    exact = np.resize(np.array([True, False, True, True, True, False, True]), E)
    assert np.array_equal(det["preference"][exact], expect[exact])
    assert np.all(np.abs(det["preference"][~exact]) <= 1)


def test_frame_is_float32():
    V = np.array([[0.1, 0.2, 0.3]], np.float64)
    aabb = [[-0.3, -0.3, -0.3], [0.7, 0.7, 0.7]]
    fr = _naive.frame_naive(V, aabb, 3)
    lo = np.float32(-0.3)
    assert fr["h"].dtype == np.float32
    assert fr["h"][0] == (np.float32(0.7) - lo) / np.float32(3)
    assert fr["q"][0, 0] == np.float32(np.float32(0.1) - lo)
    assert fr["Q"].dtype == np.float64 and fr["Q"][0, 0] == np.float64(fr["q"][0, 0])


def test_degenerate_faces_are_skipped_and_counted():
    h = 1.0 / R16
    V = np.array([[2.5, 2.5, 2.5], [9.5, 3.5, 4.5], [4.5, 10.5, 6.5], [16.5, 4.5, 6.5],
                  [1.0, 1.0, 1.0]], np.float64) * h       # vertex 3 is collinear with 0 and 1
    F = np.array([[0, 1, 2], [0, 0, 2], [0, 1, 3]])
    out = _naive.encode_naive(V, F, R16, BOX01)
    assert out["report"]["degenerate_faces"] == 2
    assert set(out["crossings"]["face"].tolist()) == {0}
    assert out["report"]["unused_vertices"] == 2      # vertex 4, and 3 (only in a degenerate face)
    ref = _naive.encode_naive(V, F[:1], R16, BOX01)
    for k in ("coords", "intersected", "bdf"):
        assert np.array_equal(out[k], ref[k])
    # without the boundary term degenerate faces change nothing at all
    out0 = _naive.encode_naive(V, F, R16, BOX01, boundary_weight=0.0)
    ref0 = _naive.encode_naive(V, F[:1], R16, BOX01, boundary_weight=0.0)
    for k in ("coords", "dual", "intersected", "bdf", "split"):
        assert np.array_equal(out0[k], ref0[k])
    # ... but they still count for boundary edges (contract §1/§5, as TRELLIS.2): face 1
    # uses {0, 2} and face 2 uses {0, 1}, so of face 0's edges only {1, 2} stays a boundary;
    # the degenerate face 2's own edges {1, 3} and {0, 3} are used once, so they are
    # boundary edges ({0, 0} has zero length and is skipped)
    fr = _naive.frame_naive(V, BOX01, R16)
    no_b = _naive.qef_dual_naive(V, F[:1], R16, BOX01, ref["coords"], ref["crossings"],
                                 boundary_weight=0.0)
    walked = set()
    for i, j in ((1, 2), (1, 3), (0, 3)):
        walked |= {tuple(x) for x in _naive._dda_voxels(fr["Q"][i], fr["Q"][j], fr["H"])}
    moved = np.any(no_b != out["dual"], axis=1)
    assert moved.any() and {tuple(c) for c in out["coords"][moved].tolist()} <= walked
    assert np.any(out["dual"] != ref["dual"])


def test_qef_single_plane_voxels_are_the_mean():
    """All faces coplanar, no boundary term: the QEF minimiser of each voxel is the mean
    of its crossing points (it lies on the plane and in the closed box)."""
    h = 1.0 / R16
    V = np.array([[2.3, 2.1, 3.2], [12.6, 3.4, 6.1], [11.4, 12.7, 9.9]]) * h
    e1, e2 = V[1] - V[0], V[2] - V[0]
    V = np.concatenate([V, (V[0] + 0.9 * e1 + 0.8 * e2)[None]])
    F = np.array([[0, 1, 2], [1, 3, 2]])
    cr = _naive.crossings_naive(V, F, R16, BOX01)
    coords = _naive.voxels_naive(cr, R16)
    dual, M, msum, cnt = _naive.qef_dual_naive(V, F, R16, BOX01, coords, cr, 1.0, 0.0, 1e-2,
                                               return_quadrics=True)
    H = _naive.frame_naive(V, BOX01, R16)["H"]
    mean = (msum / cnt[:, None]) / H - coords
    assert np.allclose(dual, np.clip(mean, 0, 1), atol=2e-6)


def test_qef_constrained_solve_is_optimal():
    """Where the free minimiser leaves the voxel, the result beats a dense sampling of the box."""
    h = 1.0 / R16
    V = np.array([[2.0, 3.0, 2.5], [12.5, 4.0, 3.0], [5.0, 13.0, 4.0], [6.0, 6.0, 12.0]]) * h + 0.37 * h
    F = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])       # sharp tetrahedron
    cr = _naive.crossings_naive(V, F, R16, BOX01)
    coords = _naive.voxels_naive(cr, R16)
    dual, M, msum, cnt = _naive.qef_dual_naive(V, F, R16, BOX01, coords, cr, 1.0, 0.2, 1e-2,
                                               return_quadrics=True)
    H = _naive.frame_naive(V, BOX01, R16)["H"]
    m = msum / cnt[:, None]
    Rg = np.zeros_like(M)
    Rg[:, [0, 1, 2], [0, 1, 2]] = 1
    Rg[:, :3, 3] = Rg[:, 3, :3] = -m
    Rg[:, 3, 3] = (m * m).sum(1)
    Mt = M + (1e-2 * cnt)[:, None, None] * Rg
    free = np.linalg.solve(Mt[:, :3, :3], -Mt[:, :3, 3][..., None])[..., 0]
    lo = coords * H
    out = np.nonzero(~np.all((free >= lo) & (free <= lo + H), axis=1))[0]
    assert len(out) > 0
    g = np.linspace(0, 1, 21)
    grid = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    for i in out[:40]:
        def energy(p):
            ph = np.concatenate([p, np.ones((len(p), 1))], 1)
            return np.einsum("ki,ij,kj->k", ph, Mt[i], ph)
        ours = energy(((coords[i] + dual[i].astype(np.float64)) * H)[None])[0]
        assert ours <= energy((coords[i] + grid) * H).min() + 1e-12


def test_dda_walk_is_a_6_connected_path():
    rng = np.random.default_rng(0)
    H = np.full(3, 1.0 / 16)
    for _ in range(50):
        p0, p1 = rng.uniform(0, 1, 3), rng.uniform(0, 1, 3)
        vis = np.array(_naive._dda_voxels(p0, p1, H))
        assert vis[0].tolist() == np.floor(p0 / H).astype(int).tolist()
        assert vis[-1].tolist() == np.floor(p1 / H).astype(int).tolist()
        assert np.all(np.abs(np.diff(vis, axis=0)).sum(1) == 1)


def test_point_triangle_distance():
    T = np.array([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]])
    P = np.array([[0.2, 0.2, 0.5],        # above the interior
                  [-1.0, -1.0, 0.0],      # beyond vertex 0
                  [0.5, -2.0, 1.0],       # beyond edge 01
                  [1.0, 1.0, 0.0]])       # beyond the hypotenuse
    d = _naive.point_triangle_distance_naive(P, T)
    assert np.allclose(d, [0.5, np.sqrt(2), np.sqrt(5), np.sqrt(0.5)])
    rng = np.random.default_rng(1)
    tris = rng.uniform(0, 1, (30, 3, 3))
    pts = rng.uniform(-0.2, 1.2, (200, 3))
    full = _naive.point_triangle_distance_naive(pts, tris)
    assert np.array_equal(full, _naive.point_triangle_distance_naive(pts, tris, hint=0.05))
    # never below a dense sample of each triangle's surface (the true min is the inf)
    u, v = np.meshgrid(np.linspace(0, 1, 41), np.linspace(0, 1, 41))
    keep = (u + v) <= 1
    u, v = u[keep], v[keep]
    samp = (tris[:, None, 0] + u[None, :, None] * (tris[:, None, 1] - tris[:, None, 0])
            + v[None, :, None] * (tris[:, None, 2] - tris[:, None, 0])).reshape(-1, 3)
    dense = np.sqrt(((pts[:, None] - samp[None]) ** 2).sum(-1)).min(1)
    assert np.all(full <= dense + 1e-12) and np.all(dense - full < 0.05)


def test_split_votes():
    V, F = cube((0.21, 0.26, 0.23), (0.77, 0.71, 0.74))
    out = _naive.encode_naive(V, F, R16, BOX01)
    vi, ax = np.nonzero(out["intersected"])
    split, agree, det = _naive.split_naive(V, F, R16, BOX01, out["coords"], out["dual"],
                                           out["coords"][vi], ax, return_details=True)
    assert np.array_equal(split, out["split"]) and agree == out["report"]["split_agreement"]
    w = split[:, 0].astype(np.float64)
    q = det["quads"]
    choice = np.where(w[q[:, 0]] * w[q[:, 2]] > w[q[:, 1]] * w[q[:, 3]], 1, -1)
    n = det["votes"]
    assert np.array_equal(choice, np.where(n[q[:, 0]] + n[q[:, 2]] > n[q[:, 1]] + n[q[:, 3]], 1, -1))
    pref = det["preference"]
    assert agree == np.mean((pref == 0) | (choice == pref))
    assert np.array_equal(pref, np.sign(det["d13"] - det["d02"]).astype(np.int64))
    # no rounds: split is all ones
    s0, _ = _naive.split_naive(V, F, R16, BOX01, out["coords"], out["dual"], out["coords"][vi], ax,
                               split_rounds=0)
    assert np.all(s0 == 1.0)


def test_deterministic():
    V, F = cube((0.21, 0.26, 0.23), (0.77, 0.71, 0.74))
    a = _naive.encode_naive(V, F, R16, BOX01)
    b = _naive.encode_naive(V.astype(np.float32), F.astype(np.int32), R16, np.array(BOX01, np.float32))
    for k in ("coords", "dual", "intersected", "bdf", "split"):
        assert np.array_equal(a[k], b[k])
