"""Metrics against brute-force numpy computations and known values."""
import numpy as np
import pytest
import torch

from bdf_warp import metrics
from bdf_warp.testing import load_bundled, square_patch, tetrahedron


def brute_nearest(a, b):
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    return d.min(1), d.argmin(1)


def test_surface_metrics_match_brute_force():
    v, f = tetrahedron()
    w = v * 1.03 + 0.01
    res = metrics.surface_metrics(v.astype(np.float64), f, w.astype(np.float64), f, n_points=600, seed=3)
    pa, na = metrics.sample_surface(v.astype(np.float64), f, 600, 3)
    pb, nb = metrics.sample_surface(w.astype(np.float64), f, 600, 3)
    da, ia = brute_nearest(pa, pb)
    db, ib = brute_nearest(pb, pa)
    assert np.isclose(res["cd"], (da ** 2).mean() + (db ** 2).mean())
    assert np.isclose(res["hd"], max(da.max(), db.max()))
    nc = 0.5 * (np.abs((na * nb[ia]).sum(1)).mean() + np.abs((nb * na[ib]).sum(1)).mean())
    assert np.isclose(res["nc"], nc)


def test_identical_meshes():
    v, f = load_bundled("fox")
    res = metrics.compare(v, f, torch.from_numpy(v), torch.from_numpy(f), voxel_size=0.01, n_points=5000)
    assert res["cd"] < 1e-12 and res["hd"] < 1e-6 and res["nc"] > 0.999999
    assert all(res[f"f@{t:g}v"] == 1.0 for t in metrics.F_SCORE_VOXELS)
    assert res["face_recall"] == 1.0 and res["face_precision"] == 1.0


def test_shifted_patch_gives_the_exact_shift():
    v, f = square_patch(4)
    delta = 0.01
    w = v + np.array([0, 0, delta], np.float32)
    extent = (v.max(0) - v.min(0)).max()
    res = metrics.compare(v, f, w, f, voxel_size=delta * 1.5, n_points=4000)
    d = delta / extent                        # metrics live in the original's unit cube
    assert np.isclose(res["hd"], d, rtol=1e-4)
    assert np.isclose(res["cd"], 2 * d * d, rtol=1e-4)
    assert res["nc"] > 0.999999
    # the shift is 2/3 voxel: F-score 0 at 0.5 voxel, 1 from 1 voxel on
    assert res["f@0.5v"] == 0.0 and res["f@1v"] == 1.0 and res["f@3v"] == 1.0
    # within 1.5 voxels every vertex snaps back: all faces recovered
    assert res["face_recall"] == 1.0


def test_face_metrics_quads_and_misses():
    v, f = square_patch(1)                    # 4 vertices, triangles (0,1,3), (0,3,2)
    ref_v = v.astype(np.float64)
    quad = np.array([[0, 1, 3, 2]])
    res = metrics.face_metrics(ref_v, f, ref_v, np.zeros((0, 3), int), quad, voxel=0.01)
    assert res["face_recall"] == 1.0 and res["face_precision"] == 1.0
    wrong = np.array([[0, 1, 2]])
    res = metrics.face_metrics(ref_v, f, ref_v, wrong, None, voxel=0.01)
    assert res["face_recall"] == 0.0 and res["face_precision"] == 0.0


def test_topology_counts():
    v, f = square_patch(2)
    top = metrics.topology_metrics(v, f)
    assert top["boundary_edges"] == 8 and top["nonmanifold_edges"] == 0 and top["components"] == 1
    v2, f2 = tetrahedron()
    assert metrics.topology_metrics(v2, f2)["boundary_edges"] == 0
    assert top["inconsistent_edges"] == 0 and metrics.topology_metrics(v2, f2)["inconsistent_edges"] == 0
    # reversing one face of the closed tetrahedron makes its 3 edges inconsistent
    f3 = f2.copy()
    f3[0] = f3[0, [0, 2, 1]]
    assert metrics.topology_metrics(v2, f3)["inconsistent_edges"] == 3


def test_weld_merges_seams():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0]], np.float32)
    f = np.array([[0, 1, 2], [3, 4, 2]])
    wv, wf = metrics.weld(v, f)
    assert len(wv) == 4 and wf.shape == (2, 3) and len(np.unique(wf)) == 4


def test_decimation_baseline_is_time_bounded():
    """A baseline that stalls (VTK on a non-manifold dense mesh) becomes a note, not a hang."""
    import trimesh
    from bdf_warp.evaluate import decimate_bounded
    m = trimesh.creation.icosphere(4)
    v, f = np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int64)
    dv, df, why = decimate_bounded(v, f, 200, timeout_s=60)
    assert why is None and 150 <= len(df) <= 250 and dv.dtype == np.float32
    dv, df, why = decimate_bounded(v, f, 200, timeout_s=1e-4)
    assert dv is None and df is None and "stopped after" in why


def test_diagnose_names_thin_faces():
    import numpy as np
    from bdf_warp.evaluate import diagnose
    # a strip of needles 10 voxels long and 1 voxel wide, then the same strip 8 voxels wide
    x = np.arange(11, dtype=np.float64)
    for width, thin in ((1.0, True), (8.0, False)):
        v = np.concatenate([np.stack([x * 10, np.zeros(11), np.zeros(11)], 1),
                            np.stack([x * 10 + 5, np.full(11, width), np.zeros(11)], 1)])
        f = np.array([[i, i + 1, 11 + i] for i in range(10)] + [[i + 1, 12 + i, 11 + i] for i in range(10)])
        assert ("narrower than 2 voxels" in diagnose(v, f, 1.0, {})) is thin


def test_coincident_share_matches_naive(device):
    """Two interpenetrating boxes, a plank lying on one and a box far away: the BVH kernel gives
    the brute-force shares, face by face."""
    import trimesh
    from bdf_warp._naive_decode import coincident_share_naive
    parts = [trimesh.creation.box((1.0, 1.0, 1.0)),
             trimesh.creation.box((1.0, 0.6, 0.8), transform=trimesh.transformations.translation_matrix((0.7, 0.1, 0.05))),
             trimesh.creation.box((0.5, 0.5, 0.05), transform=trimesh.transformations.translation_matrix((0.0, 0.1, 0.53))),
             trimesh.creation.box((0.3, 0.3, 0.3), transform=trimesh.transformations.translation_matrix((4.0, 0.0, 0.0)))]
    m = trimesh.util.concatenate([trimesh.Trimesh(p.vertices, p.faces).subdivide() for p in parts])
    v, f = np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int64)
    v, f = metrics.weld(v, f)
    far = v[f[:, 0], 0] > 3.0
    for dist in (0.04, 0.1):
        got = metrics.coincident_share(v, f, dist, samples_per_edge=4, device=device)
        ref = coincident_share_naive(v, f, dist, samples_per_edge=4)
        # a sample within float32 rounding of the distance may fall either way
        assert np.abs(got - ref).max() <= 1.0 / 16 + 1e-9 and np.abs(got - ref).mean() < 1e-3
        # the plank's bottom (8 faces) lies 0.005 above the first box's top: coincident at either
        # distance; the far box is near nothing; the boxes' crossing faces are partly near
        assert got[far].max() == 0.0 and (got > 0.99).sum() >= 8 and ((got > 0) & (got < 1)).any()


def test_coincident_share_rejects_bad_input():
    v = np.zeros((3, 3), np.float32)
    with pytest.raises(ValueError, match="distance"):
        metrics.coincident_share(v, np.array([[0, 1, 2]]), 0.0)
    with pytest.raises(ValueError, match="faces\\[0\\]"):
        metrics.coincident_share(v, np.array([[0, 1, 5]]), 0.1)
    assert metrics.coincident_share(v, np.zeros((0, 3), np.int64), 0.1).shape == (0,)


def test_diagnose_names_faces_on_another_part():
    from bdf_warp.evaluate import diagnose
    # a 20-voxel square and a second one 0.3 voxel above it (two parts), then 5 voxels above it
    sq = np.array([[0, 0, 0], [20, 0, 0], [20, 20, 0], [0, 20, 0]], np.float64)
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    for gap, named in ((0.3, True), (5.0, False)):
        v = np.concatenate([sq, sq + [0, 0, gap]])
        assert ("of faces within 0.75 voxel of another part" in diagnose(v, f, 1.0, {})) is named


def test_dominant_vertices_match_naive(device):
    """Points near a bundled mesh's surface: the BVH kernel names the brute-force dominant vertex."""
    from bdf_warp._naive_decode import dominant_vertices_naive
    v, f = load_bundled("spaceship_bob")
    v, f = metrics.weld(v, f)
    rng = np.random.default_rng(0)
    t = rng.integers(0, len(f), 300)
    w = rng.dirichlet((1.0, 1.0, 1.0), 300)
    pts = np.einsum("pk,pkd->pd", w, v[f[t]].astype(np.float64))
    pts += rng.normal(0, 1e-3, pts.shape) * float(np.ptp(v, 0).max())
    got = metrics.dominant_vertices(v, f, pts, device=device)
    ref = dominant_vertices_naive(v, f, pts)
    # a point within float32 rounding of two faces or of a region boundary may go either way
    assert (got == ref).mean() > 0.97
    # points exactly at the faces' centres of their corners go to that corner
    corner = np.einsum("k,pkd->pd", np.array([0.6, 0.2, 0.2]), v[f[:50]].astype(np.float64))
    assert (metrics.dominant_vertices(v, f, corner, device=device) == f[:50, 0]).mean() > 0.9
    with pytest.raises(ValueError, match="at least one face"):
        metrics.dominant_vertices(v, np.zeros((0, 3), np.int64), pts)
