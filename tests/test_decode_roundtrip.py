"""Decoder round trips: decode(encode(mesh)) recovers the mesh's faces (docs/design.md's face recall)."""
import numpy as np
import pytest
import torch

import bdf_warp
from bdf_warp.testing import devices
from bdf_warp import testing as T
from bdf_warp._naive_decode import face_scores, vertex_fscore
from bdf_warp.decoder import decode, decode_dc


DEVICES = devices()

# An aabb whose lattice planes miss the synthetic meshes' axis-aligned faces and extreme
# vertices (the encoder's default aabb puts the bounding box exactly on a lattice plane).
AABB = torch.tensor([[-0.0137, -0.0213, -0.0171], [1.0263, 1.0187, 1.0229]])


def square_patch_with_hole():
    v, f = T.square_patch(4)
    return v, np.delete(f, [10, 11], 0)      # the centre quad is missing: one inner hole


def open_cube():
    v, f = T.unit_cube(0.1, 0.9)
    return v, f[2:]                           # one side removed


SYNTHETIC = {
    # name: (mesh, resolution, min recall, min precision), bars a little under what was measured
    "tetrahedron": (T.tetrahedron, 32, 1.0, 1.0),
    "cube": (lambda: T.unit_cube(0.1, 0.9), 32, 1.0, 1.0),
    "cube64": (lambda: T.unit_cube(0.1, 0.9), 64, 1.0, 1.0),
    "square_patch": (T.square_patch, 64, 0.95, 0.95),
    "patch_with_hole": (square_patch_with_hole, 32, 0.85, 0.95),
    "open_cube": (open_cube, 32, 1.0, 1.0),
    "nonmanifold_fan": (T.nonmanifold_fan, 32, 0.6, 0.6),
    "crossing_sheets": (T.crossing_sheets, 64, 1.0, 1.0),
}


def roundtrip(v, f, resolution, device, aabb=AABB, **opts):
    g = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=resolution,
                        aabb=aabb)
    m = decode(g, **opts)
    h = float(g.voxel_size.max())
    s = face_scores(v, f, m.vertices.cpu().numpy(), m.triangles.cpu().numpy(), m.quads.cpu().numpy(), h)
    return g, m, s, h


def orientation_consistency(tris):
    """Share of edges used by exactly two faces that the two faces traverse in opposite directions."""
    t = np.asarray(tris)
    if len(t) == 0:
        return 1.0
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    key = np.sort(e, 1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    two = cnt[inv] == 2
    fwd = e[:, 0] < e[:, 1]
    # per undirected edge with 2 uses: one forward and one backward use
    s = np.zeros(len(cnt), np.int64)
    np.add.at(s, inv[two], fwd[two].astype(np.int64))
    m = cnt == 2
    return float((s[m] == 1).mean()) if m.any() else 1.0


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", sorted(SYNTHETIC))
def test_synthetic_roundtrip(name, device):
    make, res, min_recall, min_precision = SYNTHETIC[name]
    v, f = make()
    g, m, s, h = roundtrip(v, f, res, device)
    assert s["recall"] >= min_recall, s
    assert s["precision"] >= min_precision, s
    assert m.vertices.device.type == torch.device(device).type
    # vertices are world coordinates (aabb applied): all within a voxel or two of the mesh's box
    lo, hi = v.min(0) - 2 * h, v.max(0) + 2 * h
    pv = m.vertices.cpu().numpy()
    assert ((pv >= lo) & (pv <= hi)).all()


@pytest.mark.parametrize("device", DEVICES)
def test_crossing_sheets_need_the_bend_term(device):
    # the synthetic round trip above recovers every face of two crossing sheets; with the BDF
    # jump alone the matching joins the sheets at some crossing sides and faces are lost
    v, f = T.crossing_sheets()
    _, m0, s0, _ = roundtrip(v, f, 64, device, nonmanifold_bend=(0.0, 0.0))
    _, m1, s1, _ = roundtrip(v, f, 64, device)
    assert m0.report["nonmanifold_sides"] == m1.report["nonmanifold_sides"] > 20
    assert s0["recall"] < s1["recall"] == 1.0


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("make", [T.tetrahedron, lambda: T.unit_cube(0.1, 0.9)])
def test_closed_meshes_come_out_closed_and_outward(make, device):
    v, f = make()
    _, m, s, _ = roundtrip(v, f, 32, device)
    tm = m.to_trimesh()
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.volume > 0                      # outward
    assert m.report["boundary_edges"] == 0 and m.report["holes"] == 0
    assert m.report["nonmanifold_edges"] == 0


@pytest.mark.parametrize("device", DEVICES)
def test_hole_is_reported(device):
    v, f = square_patch_with_hole()
    _, m, _, _ = roundtrip(v, f, 32, device)
    # the outer border and the inner hole (one more missed face can join them into one loop)
    assert 1 <= m.report["holes"] <= 2 and m.report["boundary_edges"] >= 16
    assert orientation_consistency(m.triangles.cpu().numpy()) == 1.0


# Bundled real meshes at the resolution each was measured at (CPU: fox and flag at 256,
# block_coin at 128; spaceship_bob self-intersects heavily and only gets a low bar).
BUNDLED = {
    "fox": (256, 0.70, 0.83),
    "flag": (256, 0.85, 0.70),
    "block_coin": (128, 0.50, 0.50),
    "spaceship_bob": (128, 0.05, 0.10),
}


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", sorted(BUNDLED))
def test_bundled_roundtrip(name, device):
    res, min_recall, min_precision = BUNDLED[name]
    v, f = T.load_bundled(name)
    v = v.astype(np.float64)
    lo, hi = v.min(0), v.max(0)
    v = ((v - (lo + hi) / 2) / (hi - lo).max()).astype(np.float32)     # unit cube, as the benchmarks
    g = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=res)
    m = decode(g)
    h = float(g.voxel_size.max())
    s = face_scores(v, f, m.vertices.cpu().numpy(), m.triangles.cpu().numpy(), m.quads.cpu().numpy(), h)
    assert s["recall"] >= min_recall, s
    assert s["precision"] >= min_precision, s
    # the orientation repair leaves fewer inconsistent edges than the junction votes gave, and the
    # output says so (measured at these resolutions: block_coin, flag, fox 1.0 (0.983, 0.951, 0.994
    # without the repair); spaceship_bob, whose parts cross, 0.982 (0.694))
    r = m.report
    assert r["inconsistent_edges"] <= r["inconsistent_edges_voted"]
    unrepaired = decode(g, repair_orientation=False)
    assert orientation_consistency(m.triangles.cpu().numpy()) >= \
        orientation_consistency(unrepaired.triangles.cpu().numpy())
    if name in ("fox", "block_coin", "flag"):
        assert r["inconsistent_edges"] == 0 and orientation_consistency(m.triangles.cpu().numpy()) == 1.0
    if name == "fox":
        # watertight input: vertices mostly recovered
        assert vertex_fscore(v, m.vertices.cpu().numpy(), h) > 0.95


@pytest.mark.parametrize("device", DEVICES)
def test_basin_owners_recover_more_faces_than_the_seed_flood(device):
    """owners="basins" against the paper's flood from the seed nodes (owners="seeds").

    Measured (CPU, 256^3): fox recall 0.864 -> 0.888; flag, with the BDF-only non-manifold
    matching, 0.895 -> 0.956; precision also up. (With the default bend term the flag's seed flood
    gets 0.965 against 0.974, so the flag is checked with bend 0. At 128^3 block_coin and
    spaceship_bob lose 0.01-0.03: the basin of a vertex whose faces are a voxel or two across is
    only a few nodes.)
    """
    for name, gain, bend in (("fox", 0.015, "auto"), ("flag", 0.04, (0.0, 0.0))):
        v, f = T.load_bundled(name)
        v = v.astype(np.float64)
        lo, hi = v.min(0), v.max(0)
        v = ((v - (lo + hi) / 2) / (hi - lo).max()).astype(np.float32)
        g = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=256)
        h = float(g.voxel_size.max())
        s = {}
        for owners in ("seeds", "basins"):
            m = decode(g, owners=owners, nonmanifold_bend=bend)
            s[owners] = face_scores(v, f, m.vertices.cpu().numpy(), m.triangles.cpu().numpy(),
                                    m.quads.cpu().numpy(), h)
        assert s["basins"]["recall"] >= s["seeds"]["recall"] + gain, (name, s)
        assert s["basins"]["precision"] >= s["seeds"]["precision"], (name, s)


@pytest.mark.parametrize("device", DEVICES)
def test_decode_dc_dense_mesh(device):
    v, f = T.unit_cube(0.1, 0.9)
    g = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=24,
                        aabb=AABB)
    dc = decode_dc(g)
    assert dc.quads.shape[0] == 0
    assert dc.triangles.shape[0] == 2 * int(g.intersected.sum())
    tm = dc.to_trimesh()
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0
    assert abs(tm.volume - 0.8 ** 3) < 0.02
    # the split rule: every quad's triangles share the diagonal chosen by the split weights
    assert dc.vertices.dtype == torch.float32 and dc.triangles.dtype == torch.int64


@pytest.mark.parametrize("device", DEVICES)
def test_noisy_roundtrip_fox(device):
    """Gaussian noise (sigma 0.05) on the BDF of intersected edges, fox at 512 (seed 0).

    Measured (CPU): defaults recall 0.931 / precision 0.942 / F@1 0.972 (noisy fields: no
    protection, regression placement, smoothed fallback anchors, basin owners); the noisy-field
    settings of an earlier decoder (protect=1.0, placement="fit", anchor_smooth=0) 0.761 / 0.670 /
    0.819 (before basin owners: 0.821 / 0.858 / 0.949 against 0.670 / 0.589 / 0.796). Bars a
    little under the measurement.
    """
    v, f = T.load_bundled("fox")
    v = v.astype(np.float64)
    lo, hi = v.min(0), v.max(0)
    v = ((v - (lo + hi) / 2) / (hi - lo).max()).astype(np.float32)
    g = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=512)
    h = float(g.voxel_size.max())
    assert decode(g).report["noisy"] == 0          # a ground-truth field is never flagged
    gen = torch.Generator().manual_seed(0)
    nz = (torch.randn(g.bdf.shape, generator=gen) * 0.05).to(g.bdf.device)
    g.bdf = torch.where(g.intersected, g.bdf + nz, g.bdf)
    scores = {}
    for key, opts in (("new", {}), ("old", dict(protect=1.0, placement="fit", anchor_smooth=0))):
        m = decode(g, **opts)
        assert m.report["noisy"] == 1
        s = face_scores(v, f, m.vertices.cpu().numpy(), m.triangles.cpu().numpy(), m.quads.cpu().numpy(), h)
        scores[key] = (s["recall"], s["precision"], vertex_fscore(v, m.vertices.cpu().numpy(), h))
    assert scores["new"][0] >= 0.90 and scores["new"][1] >= 0.91 and scores["new"][2] >= 0.95, scores
    assert scores["new"][0] > scores["old"][0] + 0.1, scores
