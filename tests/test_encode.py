"""Encoder: API contract, grid properties, determinism, bad input and TRELLIS.2 compatibility."""
from collections import Counter

import numpy as np
import pytest
import torch

import bdf_warp
from bdf_warp.testing import SHARED, load_bundled, tetrahedron, unit_cube

OVOXEL = SHARED / "ovoxel"


def quad_sides(grid):
    """Counter of DC quad sides (unordered voxel-index pairs) over all intersected edges."""
    coords = grid.coords.cpu().numpy()
    index = {tuple(c): i for i, c in enumerate(coords)}
    offs = {0: [(0, 0, 0), (0, 0, 1), (0, 1, 1), (0, 1, 0)],
            1: [(0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)],
            2: [(0, 0, 0), (0, 1, 0), (1, 1, 0), (1, 0, 0)]}
    sides = Counter()
    for vi, a in zip(*np.nonzero(grid.intersected.cpu().numpy())):
        corners = [index[tuple(coords[vi] + np.array(o))] for o in offs[a]]
        for k in range(4):
            sides[tuple(sorted((corners[k], corners[(k + 1) % 4])))] += 1
    return sides


def check_grid_properties(grid):
    grid.validate()
    n = len(grid)
    c = grid.coords.cpu().numpy().astype(np.int64)
    keys = (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]
    assert (np.diff(keys) > 0).all(), "coords must be unique and lexicographically sorted"
    inter = grid.intersected.cpu().numpy()
    bdf = grid.bdf.cpu().numpy()
    assert ((bdf[inter] >= 1 / 3 - 1e-6) & (bdf[inter] <= 1.0)).all()
    assert (bdf[~inter] == 0).all()
    dual = grid.dual.cpu().numpy()
    assert ((dual >= 0) & (dual <= 1)).all()
    assert (grid.split.cpu().numpy() > 0).all()
    # every intersected edge has its four voxels
    present = set(map(tuple, c))
    offs = {0: [(0, 1, 0), (0, 0, 1), (0, 1, 1)], 1: [(1, 0, 0), (0, 0, 1), (1, 0, 1)],
            2: [(1, 0, 0), (0, 1, 0), (1, 1, 0)]}
    for vi, a in zip(*np.nonzero(inter)):
        for o in offs[a]:
            assert tuple(c[vi] + np.array(o)) in present
    assert n == grid.report["voxels"]


@pytest.mark.parametrize("name", ["spaceship_bob", "fox", "block_coin", "flag"])
def test_bundled_mesh_properties(name, device):
    v, f = load_bundled(name)
    grid = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=64)
    assert grid.device.type == device.type
    check_grid_properties(grid)
    assert grid.report["edges"] == int(grid.intersected.sum())
    assert (grid.bdf == 1.0).any()


def edge_multiplicity(v, f, resolution):
    """{(start lattice point, axis): number of crossings} from the encoder's Hermite data."""
    cr = bdf_warp.crossings(v, f, resolution=resolution)
    mult = Counter()
    for vox, a in zip(cr["voxel"].numpy(), cr["axis"].numpy()):
        p = vox.copy()
        p[(a + 1) % 3] += 1
        p[(a + 2) % 3] += 1
        mult[(tuple(p), int(a))] += 1
    return mult


def odd_squares(mult):
    """Lattice squares whose four edges are crossed an odd number of times in total."""
    squares = set()
    for (p, a) in mult:
        for t in ((a + 1) % 3, (a + 2) % 3):
            for shift in (0, -1):
                s = list(p)
                s[t] += shift
                squares.add((tuple(s), a, t))
    bad = []
    for s, a, t in squares:
        ea = [0, 0, 0]; ea[a] = 1
        et = [0, 0, 0]; et[t] = 1
        s_t = tuple(np.add(s, et)); s_a = tuple(np.add(s, ea))
        total = mult[(s, a)] + mult[(s_t, a)] + mult[(s, t)] + mult[(s_a, t)]
        if total % 2:
            bad.append((s, a, t))
    return bad


@pytest.mark.parametrize("mesh", ["cube", "tetrahedron", "fox"])
def test_closed_meshes_are_watertight(mesh):
    """Every lattice square is crossed an even number of times (the tie rule is watertight),
    and DC quads close up wherever no grid edge is crossed twice."""
    v, f = {"cube": lambda: unit_cube(0.13, 0.81), "tetrahedron": tetrahedron,
            "fox": lambda: load_bundled("fox")}[mesh]()
    for resolution in (16, 48):
        mult = edge_multiplicity(v, f, resolution)
        assert not odd_squares(mult)
        grid = bdf_warp.encode(v, f, resolution=resolution)
        check_grid_properties(grid)
        if grid.report["multi_crossed_edges"] == 0:
            assert not [s for s, k in quad_sides(grid).items() if k % 2]


def line_counts(mult):
    """{(lattice line, axis): crossings on the whole line}."""
    lines = Counter()
    for (p, a), k in mult.items():
        key = list(p)
        key[a] = -1
        lines[(tuple(key), a)] += k
    return lines


@pytest.mark.parametrize("resolution", [4, 8, 16])
def test_lattice_aligned_tetrahedron_lines_have_even_crossings(resolution):
    """Vertices and edges exactly on lattice points and lines, so ties are everywhere: every
    lattice line still crosses the closed surface an even number of times (never a double
    count or a miss on a shared edge or vertex)."""
    v = np.array([[0.25, 0.25, 0.25], [0.75, 0.25, 0.25], [0.25, 0.75, 0.25], [0.25, 0.25, 0.75]], np.float32)
    f = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]], np.int64)
    cr = bdf_warp.crossings(v, f, resolution=resolution, aabb=[[0] * 3, [1] * 3])
    mult = Counter()
    for vox, a in zip(cr["voxel"].numpy(), cr["axis"].numpy()):
        p = vox.copy(); p[(a + 1) % 3] += 1; p[(a + 2) % 3] += 1
        mult[(tuple(p), int(a))] += 1
    lines = line_counts(mult)
    assert lines and all(k % 2 == 0 for k in lines.values())


def test_general_closed_meshes_lines_have_even_crossings():
    for v, f in (tetrahedron(), load_bundled("fox")):
        lines = line_counts(edge_multiplicity(v, f, 40))
        assert all(k % 2 == 0 for k in lines.values())


def test_grid_aligned_cube_exact_counts(device):
    """A cube on voxel boundaries: the documented tie rule gives exactly 2 crossings per line."""
    v, f = unit_cube(0.25, 0.75)
    grid = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=8,
                           aabb=[[0.0] * 3, [1.0] * 3])
    # lines at m*h for m in {3,4,5,6} (x in (0.25, 0.75]) in both in-plane axes, 2 faces, 3 axes
    assert grid.report["crossings"] == 16 * 2 * 3
    assert grid.report["edges"] == 96 and grid.report["multi_crossed_edges"] == 0
    assert not [s for s, k in quad_sides(grid).items() if k % 2]
    # lattice lines on the low faces (x = 0.25) are not owned, so the corner (0.25, 0.25, 0.25)
    # is sqrt(2) voxels from its nearest crossing (lost, but still peaked); the others are within 1
    assert grid.report["lost_vertices"] == 1
    assert int((grid.bdf == 1.0).sum()) >= 8   # crossings exactly at a vertex are 1.0 by themselves


@pytest.mark.parametrize("mesh", ["tetrahedron", "flag"])
def test_vertex_peaks_and_lost_count(mesh, device):
    """Each welded vertex peaks its nearest crossing; 'lost' counts those more than 1 voxel away."""
    v, f = tetrahedron() if mesh == "tetrahedron" else load_bundled("flag")
    vt, ft = torch.from_numpy(v).to(device), torch.from_numpy(f).to(device)
    grid = bdf_warp.encode(vt, ft, resolution=32)
    cr = bdf_warp.crossings(vt, ft, resolution=32)
    cr = {k: (x.cpu() if isinstance(x, torch.Tensor) else x) for k, x in cr.items()}
    h = float(grid.voxel_size.max())
    world = cr["point"].numpy() + cr["aabb"][0].numpy()
    faces_of = cr["face"].numpy()
    uniq, weld = np.unique(v, axis=0, return_inverse=True)
    weld = weld.reshape(-1)
    nearest = np.full(len(uniq), np.inf)
    for c, fc in enumerate(faces_of):
        for vid in f[fc]:
            nearest[weld[vid]] = min(nearest[weld[vid]], np.linalg.norm(world[c] - v[vid]) / h)
    used = np.zeros(len(uniq), bool)
    used[weld[f[cr["degenerate"].numpy() == 0].reshape(-1)]] = True
    assert grid.report["lost_vertices"] == int((used & ~(nearest <= 1.0)).sum())
    assert int((grid.bdf == 1.0).sum()) >= int(np.isfinite(nearest).sum()) - grid.report["shared_peaks"]


def test_deterministic_bit_identical(device):
    v, f = load_bundled("spaceship_bob")
    a = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=96)
    b = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=96)
    for field in ("coords", "dual", "intersected", "bdf", "split"):
        assert torch.equal(getattr(a, field), getattr(b, field)), field
    assert a.report == b.report


def test_numpy_and_torch_inputs_agree():
    v, f = load_bundled("flag")
    a = bdf_warp.encode(v, f, resolution=40)
    b = bdf_warp.encode(torch.from_numpy(v.astype(np.float64)), torch.from_numpy(f.astype(np.int32)), resolution=40)
    assert a.coords.device.type == "cpu"
    assert torch.equal(a.coords, b.coords) and torch.equal(a.bdf, b.bdf) and torch.equal(a.dual, b.dual)


def test_default_aabb_is_padded_cube():
    v, f = tetrahedron()
    grid = bdf_warp.encode(v, f, resolution=20)
    lo, hi = grid.aabb.numpy()
    side = hi - lo
    assert np.allclose(side, side[0])
    h = side[0] / 20
    extent = (v.max(0) - v.min(0)).max()
    assert np.isclose(side[0], extent + 2 * bdf_warp.encoder.DEFAULT_PAD_VOXELS * h, rtol=1e-5)
    assert np.allclose((lo + hi) / 2, (v.min(0) + v.max(0)) / 2, atol=1e-6)


def test_degenerate_faces_are_skipped_and_counted():
    v, f = tetrahedron()
    f_bad = np.concatenate([f, [[0, 0, 1], [1, 2, 2]]])
    v_line = np.concatenate([v, [[0.2, 0.2, 0.2], [0.3, 0.3, 0.3], [0.4, 0.4, 0.4]]]).astype(np.float32)
    f_bad = np.concatenate([f_bad, [[4, 5, 6]]])   # collinear
    clean = bdf_warp.encode(v, f, resolution=24, aabb=[[0] * 3, [1] * 3])
    grid = bdf_warp.encode(v_line, f_bad, resolution=24, aabb=[[0] * 3, [1] * 3])
    assert grid.report["degenerate_faces"] == 3
    assert torch.equal(clean.coords, grid.coords) and torch.equal(clean.intersected, grid.intersected)
    assert grid.report["unused_vertices"] == 3


def test_save_load_roundtrip(tmp_path):
    v, f = load_bundled("flag")
    grid = bdf_warp.encode(v, f, resolution=32)
    path = tmp_path / "g.npz"
    grid.save(path)
    back = bdf_warp.BDFGrid.load(path)
    for field in ("coords", "dual", "intersected", "bdf", "split", "aabb"):
        assert torch.equal(getattr(grid, field), getattr(back, field))
    assert back.resolution == grid.resolution and back.report == grid.report
    assert len(back) == len(grid)


def test_normalize_matches_trellis_formula():
    v, _ = load_bundled("fox")
    n = bdf_warp.normalize(v)
    lo, hi = v.min(0), v.max(0)
    expect = (v - (lo + hi) / 2) * 0.99999 / (hi - lo).max()
    assert n.dtype == np.float32 and np.allclose(n, expect, atol=1e-7)
    assert n.min() >= -0.5 and n.max() <= 0.5


# -- bad input ------------------------------------------------------------------------------
GOOD_V, GOOD_F = tetrahedron()


@pytest.mark.parametrize("vertices, faces, kwargs, error, match", [
    (GOOD_V * np.nan, GOOD_F, {}, ValueError, r"vertices\[0\] is not finite"),
    (np.where(np.arange(12).reshape(4, 3) == 7, np.inf, GOOD_V).astype(np.float32), GOOD_F, {}, ValueError,
     r"vertices\[2\]"),
    (GOOD_V, np.array([[0, 1, 9]]), {}, ValueError, r"faces\[0\] references vertex 9 but there are 4 vertices"),
    (GOOD_V, np.array([[0, 1, 2], [0, -1, 2]]), {}, ValueError, r"faces\[1\].*negative"),
    (GOOD_V[:, :2], GOOD_F, {}, ValueError, r"vertices must have shape \(V, 3\)"),
    (GOOD_V, GOOD_F[:, :2], {}, ValueError, r"faces must have shape \(F, 3\)"),
    (GOOD_V.astype(np.int32), GOOD_F, {}, TypeError, "vertices must be float32 or float64"),
    (GOOD_V, GOOD_F.astype(np.float32), {}, TypeError, "faces must be int32 or int64"),
    (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64), {}, ValueError, "empty"),
    (GOOD_V, np.zeros((0, 3), np.int64), {}, ValueError, "faces has 0 rows"),
    (GOOD_V.tolist(), GOOD_F, {}, TypeError, "vertices must be a torch.Tensor or numpy.ndarray"),
    (GOOD_V, GOOD_F, {"resolution": 64.0}, TypeError, "resolution must be an int"),
    (GOOD_V, GOOD_F, {"resolution": 1}, ValueError, r"resolution must be in \[2,"),
    (GOOD_V, GOOD_F, {"resolution": 1 << 21}, ValueError, "resolution must be in"),
    (GOOD_V, GOOD_F, {"aabb": [[0.2] * 3, [1.0] * 3]}, ValueError, "does not contain the mesh"),
    (GOOD_V, GOOD_F, {"aabb": [0, 0, 0, 1, 1, 1]}, ValueError, r"aabb must have shape \(2, 3\)"),
    (GOOD_V, GOOD_F, {"aabb": [[1] * 3, [0] * 3]}, ValueError, "hi > lo"),
])
def test_bad_input(vertices, faces, kwargs, error, match):
    with pytest.raises(error, match=match):
        bdf_warp.encode(vertices, faces, **kwargs)


def test_memory_estimate_fails_before_allocating(monkeypatch):
    import bdf_warp.encoder as enc
    monkeypatch.setattr(enc, "available_bytes", lambda device: 1 << 20)
    v, f = load_bundled("fox")
    with pytest.raises(bdf_warp.InsufficientMemoryError, match=r"needs about .* GiB"):
        bdf_warp.encode(v, f, resolution=1024)
    est = bdf_warp.estimate_encode_bytes(torch.from_numpy(v), torch.from_numpy(f).int(), 1024, 1.0 / 1024)
    assert est > 1 << 20


# -- TRELLIS.2 compatibility ------------------------------------------------------------------
def ovoxel_files():
    if not OVOXEL.is_dir():
        return []
    return sorted(p.name for p in OVOXEL.glob("*.npz"))


@pytest.mark.parametrize("fname", ovoxel_files() or [pytest.param("missing", marks=pytest.mark.skip(
    reason="../shared/ovoxel (TRELLIS.2 reference outputs) is not present"))])
def test_trellis2_compatibility(fname, device):
    ref = np.load(OVOXEL / fname)
    G = int(ref["grid"])
    grid = bdf_warp.encode(torch.from_numpy(ref["vertices"]).to(device), torch.from_numpy(ref["faces"]).to(device),
                           resolution=G, aabb=[[-0.5] * 3, [0.5] * 3])
    rc = ref["coords"]
    order = np.lexsort((rc[:, 2], rc[:, 1], rc[:, 0]))
    assert np.array_equal(grid.coords.cpu().numpy(), rc[order]), "voxel sets differ"
    assert np.array_equal(grid.intersected.cpu().numpy(), ref["intersected"][order]), "intersected edges differ"
    diff = np.abs(grid.dual.cpu().numpy() - ref["offsets"][order]).max(axis=1)
    # TRELLIS.2 solves its QEF in float32; ours is float64. Measured on all 8 files:
    # median <= 7.1e-4 voxel, 99th percentile <= 5.9e-3 voxel.
    assert np.median(diff) < 1e-3
    assert np.quantile(diff, 0.99) < 1e-2


@pytest.mark.parametrize("name", ["spaceship_bob", "flag"])
def test_bvh_and_scan_variants_are_identical(name, device):
    v, f = load_bundled(name)
    v, f = torch.from_numpy(v).to(device), torch.from_numpy(f).to(device)
    a = bdf_warp.encode(v, f, resolution=80, method="scan")
    b = bdf_warp.encode(v, f, resolution=80, method="bvh")
    for field in ("coords", "dual", "intersected", "bdf", "split"):
        assert torch.equal(getattr(a, field), getattr(b, field)), field
    with pytest.raises(ValueError, match="method must be"):
        bdf_warp.encode(v, f, resolution=16, method="dense")
