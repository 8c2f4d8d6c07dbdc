"""remesh's refinement (models/refine.py): the BVH closest-point query against a brute-force
reference, and hole filling / fin removal on small meshes whose answer is known."""
import numpy as np
import pytest
import torch

from bdf_warp import metrics
from bdf_warp._naive import _point_triangle_dist2
from bdf_warp.decoder import BDFMesh
from bdf_warp.models.refine import boundary_loops, fill_holes, refine_to_surface, remove_fins

# a unit cube, outward-facing triangles (consistent orientation)
CUBE_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], np.float32)
CUBE_F = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                   [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]], np.int64)
NO_QUADS = np.zeros((0, 4), np.int64)


def _topology(v, t):
    return metrics.topology_metrics(v.astype(np.float64), t)


def test_cube_is_closed_and_consistent():
    top = _topology(CUBE_V, CUBE_F)
    assert top["boundary_edges"] == 0 and top["inconsistent_edges"] == 0


def test_closest_points_match_brute_force(device):
    rng = np.random.default_rng(0)
    v = rng.normal(size=(40, 3)).astype(np.float32)
    f = rng.integers(0, 40, size=(30, 3))
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    p = rng.normal(size=(200, 3)).astype(np.float32) * 1.5
    closest, dist = metrics.closest_points(v, f, p, device=device)
    want = np.sqrt(np.min([_point_triangle_dist2(p.astype(np.float64), v[t].astype(np.float64)) for t in f], 0))
    np.testing.assert_allclose(dist, want, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(closest - p, axis=1), want, rtol=1e-4, atol=1e-5)
    # beyond max_distance a point stays where it is, with distance -1
    near, d2 = metrics.closest_points(v, f, p, max_distance=float(np.median(want)), device=device)
    far = want > np.median(want) * 1.0001
    assert (d2[far] == -1).all() and np.array_equal(near[far], p[far])
    assert (d2[want < np.median(want) * 0.9999] >= 0).all()


def test_closest_points_refuses_bad_input():
    with pytest.raises(ValueError, match="at least one face"):
        metrics.closest_points(CUBE_V, CUBE_F[:0], CUBE_V)
    with pytest.raises(ValueError, match="references a vertex"):
        metrics.closest_points(CUBE_V, CUBE_F + 8, CUBE_V)
    with pytest.raises(ValueError, match="max_distance"):
        metrics.closest_points(CUBE_V, CUBE_F, CUBE_V, max_distance=0)


@pytest.mark.parametrize("drop", [[0], [0, 1], [4, 5, 6, 7]])
def test_fill_holes_closes_a_cube_with_faces_removed(drop):
    """One face (3 edges), one side (4 edges), two sides (6 edges, not planar): closed, oriented as the rest."""
    keep = np.setdiff1d(np.arange(12), drop)
    t = CUBE_F[keep]
    assert _topology(CUBE_V, t)["boundary_edges"] > 0
    out, filled, skipped = fill_holes(CUBE_V, t, NO_QUADS, max_edges=8)
    assert filled == 1 and skipped == {"open_edges": 0, "no_ear": 0}
    assert np.array_equal(out[:len(t)], t) and len(out) == 12
    top = _topology(CUBE_V, out)
    assert top["boundary_edges"] == 0 and top["inconsistent_edges"] == 0 and top["nonmanifold_edges"] == 0


def test_fill_holes_leaves_long_loops_open():
    t = CUBE_F[np.setdiff1d(np.arange(12), [4, 5, 6, 7])]    # a 6-edge hole
    out, filled, skipped = fill_holes(CUBE_V, t, NO_QUADS, max_edges=4)
    assert filled == 0 and skipped["open_edges"] == 6 and np.array_equal(out, t)


def test_fill_holes_splits_boundaries_that_meet_at_a_vertex():
    """Two triangular holes sharing vertex 0 (faces 0 and 5 removed): a pinch; both are closed, as the
    faces that were there."""
    t = CUBE_F[np.setdiff1d(np.arange(12), [0, 5])]
    loops, left = boundary_loops(t, NO_QUADS, 8)
    assert sorted(len(x) for x in loops) == [3, 3] and left == 0
    out, filled, skipped = fill_holes(CUBE_V, t, NO_QUADS, 8)
    assert filled == 2 and skipped == {"open_edges": 0, "no_ear": 0}
    assert {tuple(sorted(x)) for x in out.tolist()} == {tuple(sorted(x)) for x in CUBE_F.tolist()}
    top = _topology(CUBE_V, out)
    assert top["boundary_edges"] == 0 and top["inconsistent_edges"] == 0


def test_fill_holes_reads_quads():
    """A cube of six quads with one removed: the hole is the quad's 4 edges, closed by 2 triangles."""
    quads = np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]], np.int64)
    out, filled, _ = fill_holes(CUBE_V, np.zeros((0, 3), np.int64), quads[1:], 8)
    assert filled == 1 and len(out) == 2
    tris = metrics.triangulate(out, quads[1:])
    top = _topology(CUBE_V, tris)
    assert top["boundary_edges"] == 0 and top["inconsistent_edges"] == 0


def _cube_with_fin(tip):
    """The cube and a fin triangle on its edge 0-1 reaching out to ``tip``: the edge gets 3 faces."""
    v = np.concatenate([CUBE_V, np.asarray([tip], np.float32)])
    return v, np.concatenate([CUBE_F, [[0, 1, 8]]])


def test_remove_fins_removes_a_covered_fin_and_keeps_a_lone_one():
    v, t = _cube_with_fin([0.5, 0.02, 0.1])          # lies along the cube's face: covered by it
    assert _topology(v, t)["nonmanifold_edges"] == 1
    kept, q, removed = remove_fins(v, t, NO_QUADS, cover_distance=0.1)
    assert removed == 1 and np.array_equal(kept, CUBE_F) and len(q) == 0
    v, t = _cube_with_fin([0.5, -2.0, 0.0])         # sticks out: the only surface there
    kept, _, removed = remove_fins(v, t, NO_QUADS, cover_distance=0.1)
    assert removed == 0 and np.array_equal(kept, t)


def test_remove_fins_removes_a_covered_stray_face_and_keeps_a_far_one():
    """A lone face (every edge open) lying on the cube's bottom is covered and goes; one far off is the only
    surface there and stays; a lone quad counts as well."""
    def with_stray(corners, quad=False):
        v = np.concatenate([CUBE_V, np.asarray(corners, np.float32)])
        if quad:
            return v, CUBE_F, np.array([[8, 9, 10, 11]])
        return v, np.concatenate([CUBE_F, [[8, 9, 10]]]), NO_QUADS
    near = [[0.2, 0.2, 0.01], [0.6, 0.2, 0.01], [0.2, 0.6, 0.01]]
    v, t, q = with_stray(near)
    kept, _, removed = remove_fins(v, t, q, cover_distance=0.1)
    assert removed == 1 and np.array_equal(kept, CUBE_F)
    v, t, q = with_stray([[3, 3, 3], [3.4, 3, 3], [3, 3.4, 3]])
    kept, _, removed = remove_fins(v, t, q, cover_distance=0.1)
    assert removed == 0 and np.array_equal(kept, t)
    v, t, q = with_stray(near + [[0.6, 0.6, 0.01]], quad=True)
    kept, kq, removed = remove_fins(v, t, q, cover_distance=0.1)
    assert removed == 1 and len(kq) == 0 and np.array_equal(kept, CUBE_F)


def test_refine_to_surface_projects_removes_and_fills(device):
    rng = np.random.default_rng(1)
    v, t = _cube_with_fin([0.5, 0.02, 0.1])
    t = np.delete(t, 2, axis=0)                        # and a hole where the top's face 2 was
    noisy = v + rng.normal(scale=0.01, size=v.shape).astype(np.float32)
    mesh = BDFMesh(torch.from_numpy(noisy).to(device), torch.from_numpy(t).to(device),
                   torch.zeros((0, 4), dtype=torch.int64, device=device), {})
    rep = refine_to_surface(mesh, torch.from_numpy(CUBE_V), torch.from_numpy(CUBE_F), voxel=0.05)
    assert mesh.vertices.device.type == mesh.triangles.device.type == torch.device(device).type   # "cuda:0" != "cuda"
    _, d = metrics.closest_points(CUBE_V, CUBE_F, mesh.vertices.cpu().numpy(), device=device)   # no CPU compiler on a GPU-only install
    assert d.max() < 1e-5 and rep.moved_vertices == 9 and rep.max_move > 0 and rep.flipped_edges >= 0
    assert rep.removed_fins == 1 and rep.filled_holes == 1 and rep.added_triangles == 1
    top = _topology(mesh.vertices.cpu().numpy(), mesh.triangles.cpu().numpy())
    assert top["boundary_edges"] == 0 and top["nonmanifold_edges"] == 0 and top["inconsistent_edges"] == 0
    with pytest.raises(ValueError, match="voxel"):
        refine_to_surface(mesh, torch.from_numpy(CUBE_V), torch.from_numpy(CUBE_F), voxel=0.0)


def test_flip_to_surface_takes_the_diagonal_the_surface_has(device):
    """A folded square: the surface folds along 1-3, the mesh's diagonal is 0-2 (0.35 off the fold's
    ridge at its midpoint): one flip, onto the surface's own triangles, oriented as before."""
    from bdf_warp.metrics import SurfaceIndex
    from bdf_warp.models.refine import flip_to_surface
    v = np.array([[0, 0, -0.5], [1, 0, 0], [1, 1, -0.5], [0, 1, 0]], np.float32)
    surface = SurfaceIndex(v, np.array([[0, 1, 3], [1, 2, 3]]), device)
    t = np.array([[0, 1, 2], [0, 2, 3]])
    out, flips = flip_to_surface(v, t, surface, min_distance=0.01)
    assert flips == 1 and {tuple(sorted(x)) for x in out.tolist()} == {(0, 1, 3), (1, 2, 3)}
    n_before = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]).sum(0)
    n_after = np.cross(v[out[:, 1]] - v[out[:, 0]], v[out[:, 2]] - v[out[:, 0]])
    assert (n_after @ n_before > 0).all()
    again, flips = flip_to_surface(v, out, surface, min_distance=0.01)
    assert flips == 0 and np.array_equal(again, out)
    # an edge a quad also has is never flipped
    _, flips = flip_to_surface(v, t, surface, min_distance=0.01, quads=np.array([[0, 2, 5, 4]]))
    assert flips == 0


def test_flip_to_surface_follows_the_surface_normals(device):
    """The same fold with a distance threshold it does not pass: only the normal pass flips it."""
    from bdf_warp.metrics import SurfaceIndex
    from bdf_warp.models.refine import flip_to_surface
    v = np.array([[0, 0, -0.5], [1, 0, 0], [1, 1, -0.5], [0, 1, 0]], np.float32)
    surface = SurfaceIndex(v, np.array([[0, 1, 3], [1, 2, 3]]), device)
    t = np.array([[0, 1, 2], [0, 2, 3]])
    out, flips = flip_to_surface(v, t, surface, min_distance=1.0, normal_gain=0.0)
    assert flips == 0 and np.array_equal(out, t)
    out, flips = flip_to_surface(v, t, surface, min_distance=1.0)
    assert flips == 1 and {tuple(sorted(x)) for x in out.tolist()} == {(0, 1, 3), (1, 2, 3)}
    _, d, face = surface.closest(v.mean(0, keepdims=True), return_faces=True)
    assert face.shape == (1,) and 0 <= face[0] < 2 and d[0] >= 0
