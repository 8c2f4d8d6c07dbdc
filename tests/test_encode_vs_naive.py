"""The fast Warp encoder against the naive numpy reference (docs/encoding.md).

``bdf_warp.encode`` / ``bdf_warp.crossings`` (torch tensors on the test device) are compared
field by field with ``bdf_warp._naive`` (numpy, float64):

* exact: voxel coords, intersected flags, the crossing set (voxel, axis, face), the
  degenerate-face mask, the vertex peaks (``bdf == 1``) and the report counts;
* within 1e-5: BDF values, crossing points (in voxels) and barycentric weights (measured:
  bit-identical on the CPU);
* dual vertices: identical to ~1e-7 voxel (the face/box test and the boundary voxel sets
  use the same formulas in the same order on both sides; exact touches count, closed boxes);
* split weights: the kernels' preferences use a float32 BVH closest-point query, the naive
  exact float64 distances, so quads within float32 noise (up to ~4e-4 voxel measured) of
  the 1e-4 voxel tie threshold may prefer differently, and the vote rounds spread a flip to
  neighbouring voxels. Fed the kernels' float32 distances, the naive votes reproduce the
  fast split weights bit for bit (``test_split_votes_match_given_float32_distances``).

All float64 kernel modules are compiled without FMA contraction (``fuse_fp=False``), so
CUDA evaluates the contract's formulas exactly like the CPU and the naive reference.
"""
import numpy as np
import pytest
import torch
import warp as wp

import bdf_warp
from bdf_warp import _naive
from bdf_warp.encoder import default_aabb
from bdf_warp.kernels import split as K_split
from bdf_warp.testing import load_bundled, nonmanifold_fan, square_patch, tetrahedron, unit_cube

# the float32 distance kernel below must compile like kernels/split.py (FMA contraction on CUDA)
wp.set_module_options({"fuse_fp": wp.get_module_options(K_split)["fuse_fp"],
                       "fast_math": wp.get_module_options(K_split)["fast_math"]})

UNIT = np.array([[-0.5] * 3, [0.5] * 3], np.float32)
BOX01 = np.array([[0.0] * 3, [1.0] * 3], np.float32)
REPORT_KEYS = ("degenerate_faces", "multi_crossed_edges", "lost_vertices", "shared_peaks",
               "unused_vertices", "voxels", "crossings")

# bounds set from measurements (see the module docstring)
DUAL_TOL = 1e-5               # voxels; beyond it only voxels that a face touches exactly
SPLIT_VOXEL_SHARE = 0.95      # voxels with identical split weight (measured >= 0.9686)
SPLIT_QUAD_SHARE = 0.98       # quads with the identical final diagonal (measured >= 0.9864)
SPLIT_AGREEMENT_TOL = 0.005   # |report split_agreement difference| (measured <= 0.0015)


# ----------------------------------------------------------------------------------------
# cases: name -> (vertices float32, faces int64, resolution, aabb float32)
# ----------------------------------------------------------------------------------------
def _bundled(name, R, box):
    v, f = load_bundled(name)
    if box == "unit":
        return bdf_warp.normalize(v), f, R, UNIT
    return v, f, R, default_aabb(v.min(0), v.max(0), R)


def _lattice_tetrahedron():
    # every vertex on a lattice point of R = 16 (h = 1/16 exactly): faces through lattice
    # points and along lattice lines
    h = 1.0 / 16
    v = np.array([[2, 2, 2], [12, 2, 2], [2, 12, 2], [2, 2, 12]], np.float32) * np.float32(h)
    f = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]], np.int64)
    return v, f, 16, BOX01


def _small_triangles(R=40, n=300, seed=0):
    # triangles smaller than a voxel anywhere in the box (most cross no lattice line, some
    # straddle one or two), plus one strictly inside a voxel and one straddling a z-line
    rng = np.random.default_rng(seed)
    h = 1.0 / R
    c = rng.uniform(2 * h, 1 - 2 * h, (n, 1, 3))
    v = (c + rng.uniform(-0.35 * h, 0.35 * h, (n, 3, 3))).reshape(-1, 3)
    v = np.concatenate([v, np.array([[5.2, 5.3, 5.4], [5.6, 5.3, 5.5], [5.3, 5.7, 5.6],
                                     [5.8, 5.8, 3.3], [6.3, 5.9, 3.4], [5.9, 6.3, 3.6]]) * h])
    f = np.arange(len(v), dtype=np.int64).reshape(-1, 3)
    return v.astype(np.float32), f, R, BOX01


def _inside_one_voxel():
    h = 1.0 / 16
    v = np.array([[5.2, 5.3, 5.4], [5.6, 5.3, 5.5], [5.3, 5.7, 5.6]], np.float32) * np.float32(h)
    return v, np.array([[0, 1, 2]], np.int64), 16, BOX01


def _patch_with_degenerate_faces():
    # square_patch's first row of vertices 0, 1, 2 is collinear; a repeated index too. The
    # degenerate faces have no crossings but still count for boundary edges (contract §1/§5):
    # they make the patch edges {0, 1} and {1, 2} interior and add {0, 2}, {5, 5}, {0, 5}...
    v, f = square_patch()
    f = np.concatenate([f, [[0, 1, 2], [0, 5, 5]]]).astype(np.int64)
    return v, f, 16, BOX01


CASES = {
    # the four bundled meshes, default aabb (h no power of two) and unit box
    "spaceship_bob-64": lambda: _bundled("spaceship_bob", 64, "default"),
    "spaceship_bob-96": lambda: _bundled("spaceship_bob", 96, "default"),
    "fox-48": lambda: _bundled("fox", 48, "default"),
    "block_coin-32": lambda: _bundled("block_coin", 32, "default"),
    "flag-96": lambda: _bundled("flag", 96, "default"),
    # unit box with R = 40: float32(idx) * h != idx * h in float64 (contract §2)
    "spaceship_bob-unit-40": lambda: _bundled("spaceship_bob", 40, "unit"),
    "block_coin-unit-40": lambda: _bundled("block_coin", 40, "unit"),
    # synthetic edge cases
    "unit_cube-on-voxel-boundaries-8": lambda: (*unit_cube(), 8, BOX01),
    "lattice_tetrahedron-16": _lattice_tetrahedron,
    "tetrahedron-16": lambda: (*tetrahedron(), 16, BOX01),
    "tetrahedron-40": lambda: (*tetrahedron(), 40, BOX01),
    "small_triangles-40": _small_triangles,
    "inside_one_voxel-16": _inside_one_voxel,
    "square_patch-16": lambda: (*square_patch(), 16, BOX01),
    "square_patch-40": lambda: (*square_patch(4), 40, BOX01),
    "patch_with_degenerate_faces-16": _patch_with_degenerate_faces,
    "nonmanifold_fan-16": lambda: (*nonmanifold_fan(), 16, BOX01),
}

def _mark_known(request, name, device, boundary=True):
    """Hook for known deviations; there are none at present (kept so cases can be marked)."""


_NAIVE = {}


def _case(name):
    """(v, f, R, aabb, naive encode, naive degenerate mask); the naive part is computed once."""
    if name not in _NAIVE:
        v, f, R, aabb = CASES[name]()
        v = np.asarray(v, np.float32)
        f = np.asarray(f, np.int64)
        aabb = np.asarray(aabb, np.float32)
        deg = _naive.degenerate_faces_naive(_naive.frame_naive(v, aabb, R)["Q"], f)
        _NAIVE[name] = (v, f, R, aabb, _naive.encode_naive(v, f, R, aabb), deg)
    return _NAIVE[name]


def _fast(v, f, R, aabb, device, **kw):
    tv, tf = torch.from_numpy(v).to(device), torch.from_numpy(f).to(device)
    grid = bdf_warp.encode(tv, tf, resolution=R, aabb=aabb, **kw)
    assert grid.coords.device.type == torch.device(device).type
    cr = bdf_warp.crossings(tv, tf, resolution=R, aabb=aabb)
    return grid, {k: (t.cpu().numpy() if isinstance(t, torch.Tensor) else t) for k, t in cr.items()}


def _np(t):
    return t.cpu().numpy()


def _touched_exactly(v, f, R, aabb, deg, voxel):
    """Does a face touch this voxel's closed box only on its boundary (naive float64 test)?

    A candidate face (contract §5 range) that overlaps the closed box but not the box shrunk
    by 1e-9 voxel on every side. These are the pairs the kernels' face term rounds either way.
    """
    fr = _naive.frame_naive(v, aabb, R)
    Q, H, q32, h32 = fr["Q"], fr["H"], fr["q"], fr["h"]
    T32 = q32[f]
    vlo = np.trunc(T32.min(axis=1) / h32).astype(np.int64)
    vhi = np.trunc(T32.max(axis=1) / h32 + np.float32(1.0)).astype(np.int64)
    cand = np.nonzero(~deg & np.all((vlo <= voxel) & (voxel < vhi), axis=1))[0]
    lo, hi = (voxel * H)[None], ((voxel + 1) * H)[None]
    eps = 1e-9 * H
    return any(_naive._tri_box_overlap(Q[f[c]], lo, hi)[0] and not _naive._tri_box_overlap(Q[f[c]], lo + eps, hi - eps)[0]
               for c in cand)


def _quad_choice(split, quads):
    w = split[:, 0].astype(np.float64)
    return w[quads[:, 0]] * w[quads[:, 2]] > w[quads[:, 1]] * w[quads[:, 3]]


# ----------------------------------------------------------------------------------------
# the comparison
# ----------------------------------------------------------------------------------------
def _check_dual(name, device, v, f, R, aabb, deg, coords, fast_dual, naive_dual):
    """Dual vertices equal to DUAL_TOL except in voxels that a face touches exactly."""
    dd = np.abs(fast_dual - naive_dual).max(axis=1)
    out = np.nonzero(dd > DUAL_TOL)[0]
    print(f"; dual |d| max {dd.max():.2e} p99 {np.percentile(dd, 99):.2e} "
          f"beyond {DUAL_TOL:g}: {len(out)}", end="")
    if len(out):
        print(f" (max {dd[out].max():.2e}; elsewhere max {np.delete(dd, out).max(initial=0):.2e})", end="")
    unexplained = [tuple(coords[i]) for i in out if not _touched_exactly(v, f, R, aabb, deg, coords[i].astype(np.int64))]
    assert not unexplained, f"dual differs beyond {DUAL_TOL} voxel without an exact face/box touch at {unexplained[:5]}"


@pytest.mark.parametrize("name", list(CASES))
def test_encode_matches_naive(name, device, request):
    _mark_known(request, name, device, boundary=False)
    v, f, R, aabb, nv, deg = _case(name)
    grid, cr = _fast(v, f, R, aabb, device)
    hmax = float(_naive.frame_naive(v, aabb, R)["H"].max())

    # -- crossings (Hermite data before dedup): the same set, the same values ------------
    ncr = nv["crossings"]
    assert np.array_equal(cr["degenerate"].astype(bool), deg)
    fk = cr["edge_key"].astype(np.int64)
    ff = cr["face"].astype(np.int64)
    of = np.lexsort((ff, fk))
    nk = _naive.edge_keys_naive(ncr["voxel"], ncr["axis"], R)
    assert len(fk) == len(nk), f"{len(fk)} crossings, naive {len(nk)}"
    assert np.array_equal(fk[of], nk) and np.array_equal(ff[of], ncr["face"]), "crossing sets differ"
    assert np.array_equal(cr["voxel"][of], ncr["voxel"])
    assert np.array_equal(cr["axis"][of], ncr["axis"].astype(np.int64))
    if len(nk):
        assert np.abs(cr["point"][of] - ncr["point"]).max() / hmax <= 1e-5
        assert np.abs(cr["weights"][of] - ncr["weights"]).max() <= 1e-5
        assert np.abs(cr["bdf"][of] - ncr["bdf"]).max() <= 1e-5

    # -- grid: voxels, flags, BDF, peaks ---------------------------------------------------
    coords = _np(grid.coords)
    assert np.array_equal(coords, nv["coords"]), "voxel sets differ"
    assert np.array_equal(_np(grid.intersected), nv["intersected"])
    bdf = _np(grid.bdf)
    assert np.abs(bdf - nv["bdf"]).max(initial=0.0) <= 1e-5
    assert np.array_equal(bdf == 1.0, nv["bdf"] == 1.0), "vertex peaks differ"

    # -- report counts -----------------------------------------------------------------------
    assert {k: grid.report[k] for k in REPORT_KEYS} == {k: nv["report"][k] for k in REPORT_KEYS}

    N = len(coords)
    if N == 0:
        return
    # -- split weights (the naive split of the fast dual vertices, so that this compares the
    #    split stage alone; identical to the naive encode's wherever the duals are) ----------------
    split = _np(grid.split)
    vi, ax = np.nonzero(nv["intersected"])
    quads = _naive.quads_naive(coords, coords[vi], ax, R)
    if np.array_equal(_np(grid.dual), nv["dual"]):
        nsplit, nagree = nv["split"], nv["report"]["split_agreement"]
    else:
        nsplit, nagree = _naive.split_naive(v, f, R, aabb, coords, _np(grid.dual), coords[vi], ax, degenerate=deg)
    same_voxel = float(np.mean(split == nsplit))
    same_quad = float(np.mean(_quad_choice(split, quads) == _quad_choice(nsplit, quads)))
    print(f"\n{name} [{device}] N={N} split identical on {same_voxel:.4f} of voxels, diagonal on {same_quad:.4f} of quads, "
          f"agreement {grid.report['split_agreement']:.4f} vs {nagree:.4f}", end="")
    assert same_voxel >= SPLIT_VOXEL_SHARE
    assert same_quad >= SPLIT_QUAD_SHARE
    assert abs(grid.report["split_agreement"] - nagree) <= SPLIT_AGREEMENT_TOL

    # -- dual vertices ------------------------------------------------------------------------------
    _check_dual(name, device, v, f, R, aabb, deg, coords, _np(grid.dual), nv["dual"])


@pytest.mark.parametrize("name", ["spaceship_bob-64", "block_coin-32", "nonmanifold_fan-16"])
def test_encode_matches_naive_without_boundary_term(name, device, request):
    """Open meshes also match with the boundary term off (isolates the other QEF terms)."""
    _mark_known(request, name, device, boundary=False)
    v, f, R, aabb, _, deg = _case(name)
    grid, _ = _fast(v, f, R, aabb, device, boundary_weight=0.0, split_rounds=0)
    nv = _naive.encode_naive(v, f, R, aabb, boundary_weight=0.0, split_rounds=0)
    coords = _np(grid.coords)
    assert np.array_equal(coords, nv["coords"])
    _check_dual(name, device, v, f, R, aabb, deg, coords, _np(grid.dual), nv["dual"])


def test_lattice_tetrahedron_without_face_term(device, request):
    """The lattice-aligned tetrahedron (exact touches everywhere) also agrees with the face term off."""
    _mark_known(request, "lattice_tetrahedron-16", device)
    v, f, R, aabb, _, _ = _case("lattice_tetrahedron-16")
    grid, _ = _fast(v, f, R, aabb, device, face_weight=0.0, split_rounds=0)
    nv = _naive.encode_naive(v, f, R, aabb, face_weight=0.0, split_rounds=0)
    assert np.array_equal(_np(grid.coords), nv["coords"])
    assert np.abs(_np(grid.dual) - nv["dual"]).max() <= DUAL_TOL


def _diagonal_boundary_triangle():
    h = 1.0 / 16
    return (np.array([[4.3, 4.3, 7.3], [9.6, 9.6, 7.8], [9.2, 3.1, 8.9]]) * h).astype(np.float32), \
        np.array([[0, 1, 2]], np.int64)


@pytest.mark.parametrize("mesh", [_diagonal_boundary_triangle, nonmanifold_fan], ids=["along-x==y", "ends-on-plane"])
def test_boundary_term_at_lattice_ties(mesh, device):
    """Contract §5 at its tie cases: a boundary edge running along x == y (crosses the x and
    y planes together) and one ending exactly on a lattice plane while moving down."""
    v, f = mesh()
    grid, _ = _fast(v, f, 16, BOX01, device)
    nv = _naive.encode_naive(v, f, 16, BOX01)
    assert np.array_equal(_np(grid.coords), nv["coords"])
    assert np.abs(_np(grid.dual) - nv["dual"]).max() <= DUAL_TOL


def test_face_touching_a_voxel_exactly(device):
    """Closed boxes: a face that only touches a voxel box still adds its plane."""
    # a vertical quad on the plane x = y touches the boxes beside the diagonal along their
    # vertical edge (x, y) = ((i+1) h, (i+1) h); a flat face at z = 0.4567 makes those voxels
    # carry a second plane, so the missing face term moves their dual vertex (up to 0.04 voxel)
    a, b, z, z0, z1 = 0.13, 0.87, 0.4567, 0.3, 0.6
    v = np.array([[b, b, z], [a, a, z], [b, a, z], [a, a, z0], [b, b, z0], [b, b, z1], [a, a, z1]], np.float32)
    f = np.array([[0, 1, 2], [3, 4, 5], [3, 5, 6]], np.int64)
    R = 16
    grid, _ = _fast(v, f, R, BOX01, device)
    nv = _naive.encode_naive(v, f, R, BOX01)
    assert np.array_equal(_np(grid.coords), nv["coords"])
    assert np.abs(_np(grid.dual) - nv["dual"]).max() <= DUAL_TOL


# ----------------------------------------------------------------------------------------
# split weights: the vote rounds are exact given the kernels' float32 distances
# ----------------------------------------------------------------------------------------
@wp.func
def _dual_world(coords: wp.array2d(dtype=wp.int32), dual: wp.array2d(dtype=wp.float32), i: int, h: wp.vec3f):
    return wp.cw_mul(wp.vec3f(float(coords[i, 0]) + dual[i, 0], float(coords[i, 1]) + dual[i, 1],
                              float(coords[i, 2]) + dual[i, 2]), h)


@wp.func
def _surface_distance(mesh: wp.uint64, m: wp.vec3f, max_dist: float):
    d = float(1.0e30)
    r = wp.mesh_query_point_no_sign(mesh, m, max_dist)
    if r.result:
        d = wp.length(wp.mesh_eval_position(mesh, r.face, r.u, r.v) - m)
    return d


@wp.kernel
def _midpoint_distances_kernel(coords: wp.array2d(dtype=wp.int32), dual: wp.array2d(dtype=wp.float32),
                               quads: wp.array2d(dtype=wp.int32), h: wp.vec3f, mesh: wp.uint64,
                               max_dist: float, d02: wp.array(dtype=wp.float32), d13: wp.array(dtype=wp.float32)):
    # what kernels/split.py computes: float32 world positions of the dual vertices, diagonal
    # midpoints, unsigned BVH closest-point distance (1e30 when nothing is within max_dist)
    u = wp.tid()
    p0 = _dual_world(coords, dual, quads[u, 0], h)
    p1 = _dual_world(coords, dual, quads[u, 1], h)
    p2 = _dual_world(coords, dual, quads[u, 2], h)
    p3 = _dual_world(coords, dual, quads[u, 3], h)
    d02[u] = _surface_distance(mesh, 0.5 * (p0 + p2), max_dist)
    d13[u] = _surface_distance(mesh, 0.5 * (p1 + p3), max_dist)


@pytest.mark.parametrize("name", ["spaceship_bob-96", "flag-96"])
def test_split_votes_match_given_float32_distances(name, device, request):
    _mark_known(request, name, device, boundary=False)
    v, f, R, aabb, nv, deg = _case(name)
    grid, _ = _fast(v, f, R, aabb, device)
    coords = _np(grid.coords)
    assert np.array_equal(coords, nv["coords"])
    vi, ax = np.nonzero(nv["intersected"])
    quads = _naive.quads_naive(coords, coords[vi], ax, R)
    fr = _naive.frame_naive(v, aabb, R)
    wdev = "cpu" if torch.device(device).type == "cpu" else f"cuda:{torch.device(device).index or 0}"
    with wp.ScopedDevice(wdev):
        mesh = wp.Mesh(points=wp.array(fr["q"], dtype=wp.vec3f),
                       indices=wp.array(f.astype(np.int32).reshape(-1), dtype=wp.int32))
        d02 = wp.empty(len(quads), dtype=wp.float32)
        d13 = wp.empty(len(quads), dtype=wp.float32)
        wp.launch(_midpoint_distances_kernel, len(quads),
                  [wp.array(coords, dtype=wp.int32), wp.array(_np(grid.dual), dtype=wp.float32),
                   wp.array(quads.astype(np.int32), dtype=wp.int32), wp.vec3f(*fr["h"].tolist()), mesh.id,
                   3.0 * float(fr["h"].max()), d02, d13])
        d02, d13 = d02.numpy(), d13.numpy()
    # the float32 distances are what separates the two: up to ~4e-4 voxel from the exact ones
    split, agreement, det = _naive.split_naive(v, f, R, aabb, coords, _np(grid.dual), coords[vi], ax,
                                               degenerate=deg, return_details=True, distances=(d02, d13))
    exact = _naive.split_naive(v, f, R, aabb, coords, _np(grid.dual), coords[vi], ax, degenerate=deg,
                               return_details=True)[2]
    flips = int((det["preference"] != exact["preference"]).sum())
    print(f"\n{name} [{device}] preferences changed by float32 distances: {flips} of {len(quads)}", end="")
    assert np.array_equal(split, _np(grid.split))
    assert agreement == pytest.approx(grid.report["split_agreement"], abs=1e-6)
