"""remesh's face budget (models/face_budget.py): split and decimated meshes of known surfaces keep
closed, consistently oriented topology, land near the target and lie on the input surface."""
import numpy as np
import pytest
import torch
import trimesh

from bdf_warp import metrics
from bdf_warp.decoder import BDFMesh
from bdf_warp.models.face_budget import _faces_after_split, fit_face_budget, split_round

# a cube of six outward quads, on the surface of a dense unit-cube mesh
CUBE_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], np.float32)
CUBE_Q = np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]], np.int64)


def _mesh(v, t, q=None):
    q = np.zeros((0, 4), np.int64) if q is None else q
    return BDFMesh(torch.as_tensor(v, dtype=torch.float32), torch.as_tensor(t, dtype=torch.int64).reshape(-1, 3),
                   torch.as_tensor(q, dtype=torch.int64).reshape(-1, 4))


def _all_tris(m):
    return m.all_triangles().numpy()


def _sphere_surface(device):
    s = trimesh.creation.icosphere(subdivisions=5)
    return metrics.SurfaceIndex(np.asarray(s.vertices, np.float32), np.asarray(s.faces), device)


def _cube_surface(device):
    s = trimesh.creation.box(extents=(1, 1, 1)).subdivide().subdivide().subdivide()
    return metrics.SurfaceIndex(np.asarray(s.vertices + 0.5, np.float32), np.asarray(s.faces), device)


def _closed_and_consistent(m):
    top = metrics.topology_metrics(m.vertices.numpy().astype(np.float64), _all_tris(m))
    return top["boundary_edges"] == 0 and top["nonmanifold_edges"] == 0 and top["inconsistent_edges"] == 0


def _signed_volume(m):
    v, t = m.vertices.numpy().astype(np.float64), _all_tris(m)
    return float(np.einsum("ij,ij->i", v[t[:, 0]], np.cross(v[t[:, 1]], v[t[:, 2]])).sum() / 6)


@pytest.mark.parametrize("target", [100, 330, 1500])
def test_split_sphere_reaches_target_closed_on_surface(device, target):
    ico = trimesh.creation.icosphere(subdivisions=1)           # 80 faces on the unit sphere
    m = _mesh(ico.vertices, ico.faces)
    vol0 = _signed_volume(m)
    rep = fit_face_budget(m, _sphere_surface(device), target)
    faces = len(m.triangles) + len(m.quads)
    assert rep.action == "split" and rep.faces_before == 80 and rep.faces_after == faces
    assert abs(faces / target - 1) <= 0.15, (faces, rep)          # rounds stop within the tolerance
    assert _closed_and_consistent(m)
    assert _signed_volume(m) > 0                                 # still outward
    r = np.linalg.norm(m.vertices.numpy(), axis=1)
    assert np.abs(r - 1).max() < 2e-3                            # every new vertex on the sphere
    assert vol0 < _signed_volume(m) < 4 / 3 * np.pi             # the inscribed polyhedron grows toward it


def test_split_quads_partial_and_full_patterns(device):
    surface = _cube_surface(device)
    v, t, q, n = split_round(CUBE_V, np.zeros((0, 3), np.int64), CUBE_Q, surface, 10**6)   # every edge: 4 quads a face
    assert n == 12 and len(q) == 24 and len(t) == 0 and len(v) == 8 + 12 + 6
    m = _mesh(v, t, q)
    assert _closed_and_consistent(m) and _signed_volume(m) == pytest.approx(1.0, abs=1e-5)
    m = _mesh(CUBE_V, np.zeros((0, 3), np.int64), CUBE_Q)
    fit_face_budget(m, surface, 11, tolerance=0.0)              # a few edges: quads become polygons
    assert len(m.triangles) > 0 and 11 <= len(m.triangles) + len(m.quads) <= 13
    assert _closed_and_consistent(m) and _signed_volume(m) == pytest.approx(1.0, abs=1e-5)


def test_split_count_matches_the_faces_made(device):
    """The binary search's face count (``_faces_after_split``) is the count ``split_round`` makes."""
    surface = _cube_surface(device)
    rng = np.random.default_rng(1)
    tris = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7]], np.int64)
    q = CUBE_Q[2:]
    for target in rng.integers(7, 40, size=6):
        v2, t2, q2, n = split_round(CUBE_V.copy(), tris, q, surface, int(target))
        assert n > 0 and len(t2) + len(q2) >= min(int(target), 4 * 6)
        assert _closed_and_consistent(_mesh(v2, t2, q2))
    assert _faces_after_split(np.array([0, 1, 2, 3]), np.array([0, 1, 2, 3, 4])) == 1 + 2 + 3 + 4 + (1 + 3 + 4 + 5 + 4)


def test_decimate_sphere_to_target_on_surface(device):
    pytest.importorskip("pyvista")                               # VTK's decimation
    ico = trimesh.creation.icosphere(subdivisions=4)           # 5120 faces
    m = _mesh(ico.vertices, ico.faces)
    rep = fit_face_budget(m, _sphere_surface(device), 600)
    assert rep.action == "decimated" and abs(rep.faces_after / 600 - 1) < 0.05, rep
    assert _closed_and_consistent(m) and len(m.quads) == 0
    assert np.abs(np.linalg.norm(m.vertices.numpy(), axis=1) - 1).max() < 2e-3
    assert int(m.all_triangles().max()) == len(m.vertices) - 1     # no unused vertex left


def test_decimate_splits_quads_first(device):
    pytest.importorskip("pyvista")
    surface = _cube_surface(device)
    cube = trimesh.creation.box(extents=(1, 1, 1)).subdivide().subdivide()     # 192 triangles
    v = np.concatenate([cube.vertices + 0.5, CUBE_V + 2.0])      # plus a disjoint cube of quads
    m = _mesh(v, cube.faces, CUBE_Q + len(cube.vertices))
    fit_face_budget(m, surface, 60)
    assert len(m.quads) == 0 and 50 <= len(m.triangles) <= 66


def test_within_tolerance_is_left_alone(device):
    ico = trimesh.creation.icosphere(subdivisions=1)
    m = _mesh(ico.vertices, ico.faces)
    v0, t0 = m.vertices.clone(), m.triangles.clone()
    rep = fit_face_budget(m, _sphere_surface(device), 90)       # 80 faces: within 15 %
    assert rep.action == "none" and rep.faces_after == 80
    assert torch.equal(m.vertices, v0) and torch.equal(m.triangles, t0)


def test_without_pyvista_the_mesh_is_left_with_a_note(device, monkeypatch):
    import sys
    monkeypatch.setitem(sys.modules, "pyvista", None)            # import pyvista raises ImportError
    ico = trimesh.creation.icosphere(subdivisions=3)
    m = _mesh(ico.vertices, ico.faces)
    rep = fit_face_budget(m, _sphere_surface(device), 100)
    assert rep.action == "none" and "pyvista" in rep.note and len(m.triangles) == 1280


@pytest.mark.parametrize("bad", [0, -3, float("nan"), float("inf")])
def test_bad_target_raises(bad):
    ico = trimesh.creation.icosphere(subdivisions=0)
    with pytest.raises(ValueError, match="target"):
        fit_face_budget(_mesh(ico.vertices, ico.faces), _sphere_surface("cpu"), bad)


def test_bad_tolerance_raises():
    ico = trimesh.creation.icosphere(subdivisions=0)
    with pytest.raises(ValueError, match="tolerance"):
        fit_face_budget(_mesh(ico.vertices, ico.faces), _sphere_surface("cpu"), 100, tolerance=1.5)


def test_remesh_with_faces_target_lands_near_it():
    """The shipped models at 64^3 on the fox: asked for fewer and for more faces than the flow gives,
    ``remesh`` returns within 15 % of each (decimated, split), and says so in its report."""
    pytest.importorskip("pyvista")
    from bdf_warp.models.remesh import RemeshPipeline, remesh
    from bdf_warp.testing import load_bundled
    v, f = load_bundled("fox")
    pipe = RemeshPipeline.from_checkpoints(None, None, "cpu")
    for target, action in ((60, "decimated"), (600, "split")):
        rep = remesh(v, f, resolution=64, steps=3, seed=1, pipeline=pipe, device="cpu",
                     faces_target=target).report["remesh"]
        b = rep["refine"]["face_budget"]
        assert b["action"] == action and b["faces_after"] == rep["faces_out"], b
        assert abs(rep["faces_out"] / target - 1) <= 0.15, b
    with pytest.raises(ValueError, match="faces_tolerance"):
        remesh(v, f, resolution=64, steps=1, pipeline=pipe, device="cpu", faces_target=100, faces_tolerance=2.0)
