"""Decoder robustness: bad input raises clear errors; degenerate fields give empty meshes, never a crash."""
import math

import numpy as np
import pytest
import torch

import bdf_warp
from bdf_warp.decoder import BDFMesh, decode, decode_dc
from bdf_warp.grid import BDFGrid
from bdf_warp.testing import devices, load_bundled, tetrahedron


DEVICES = devices()


def make_grid(coords, intersected, bdf, dual=None, split=None, resolution=16, device="cpu"):
    coords = torch.as_tensor(np.asarray(coords, np.int32).reshape(-1, 3))
    n = coords.shape[0]
    dual = torch.full((n, 3), 0.5) if dual is None else torch.as_tensor(dual, dtype=torch.float32)
    split = torch.ones((n, 1)) if split is None else torch.as_tensor(split, dtype=torch.float32)
    g = BDFGrid(coords, dual, torch.as_tensor(np.asarray(intersected, bool).reshape(-1, 3)),
                torch.as_tensor(np.asarray(bdf, np.float32).reshape(-1, 3)), split, resolution,
                torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]))
    return g.to(device)


def check_mesh(m, device):
    assert isinstance(m, BDFMesh)
    assert m.vertices.dtype == torch.float32 and m.vertices.dim() == 2 and m.vertices.shape[1] == 3
    assert m.triangles.dtype == torch.int64 and m.triangles.shape[1] == 3
    assert m.quads.dtype == torch.int64 and m.quads.shape[1] == 4
    for t in (m.vertices, m.triangles, m.quads):
        assert t.device.type == torch.device(device).type
    nv = m.vertices.shape[0]
    for faces in (m.triangles, m.quads):
        if faces.numel():
            assert int(faces.min()) >= 0 and int(faces.max()) < nv
    assert torch.isfinite(m.vertices).all()
    m.to_trimesh()


def fox_grid(device, resolution=48):
    v, f = load_bundled("fox")
    return bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=resolution)


@pytest.mark.parametrize("device", DEVICES)
def test_empty_grid(device):
    g = make_grid(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), device=device)
    for fn in (decode, decode_dc):
        m = fn(g)
        check_mesh(m, device)
        assert m.vertices.shape[0] == 0 and m.triangles.shape[0] == 0


@pytest.mark.parametrize("device", DEVICES)
def test_single_voxel(device):
    # one voxel, intersected edges but no neighbours: no complete quad, so nothing to decode
    g = make_grid([[3, 4, 5]], [[True, True, False]], [[1.0, 0.5, 0.0]], device=device)
    for fn in (decode, decode_dc):
        m = fn(g)
        check_mesh(m, device)
        assert m.triangles.shape[0] == 0
        assert m.report["missing_quads"] == 2


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("value", [0.0, 1.0])
def test_constant_fields(device, value):
    g = fox_grid(device)
    g.bdf = torch.where(g.intersected, torch.full_like(g.bdf, value), torch.zeros_like(g.bdf))
    m = decode(g)
    check_mesh(m, device)
    assert m.report["capped"] == 0


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("seed", [0, 1])
def test_random_fields(device, seed):
    g = fox_grid(device)
    gen = torch.Generator().manual_seed(seed)
    rnd = torch.rand(g.bdf.shape, generator=gen).to(device)
    g.bdf = torch.where(g.intersected, rnd * 1.5 - 0.25, torch.zeros_like(g.bdf))   # also out of [1/3, 1]
    m = decode(g, delta=0.05)
    check_mesh(m, device)
    assert m.report["capped"] == 0
    # random geometry and flags too
    g.dual = torch.rand(g.dual.shape, generator=gen).to(device)
    g.intersected = torch.rand(g.intersected.shape, generator=gen).to(device) < 0.5
    g.split = torch.rand(g.split.shape, generator=gen).to(device) + 0.1
    check_mesh(decode(g), device)
    check_mesh(decode_dc(g), device)


@pytest.mark.parametrize("device", DEVICES)
def test_iteration_cap_is_reported_not_hung(device):
    # owners="seeds": from the seed nodes alone the flood needs many rounds (from the basins a few)
    m = decode(fox_grid(device), max_iterations=2, owners="seeds")
    check_mesh(m, device)
    assert m.report["capped"] == 1 and m.report["iterations"] == 2


def test_bad_input_types_and_values():
    g = fox_grid("cpu", 24)
    with pytest.raises(TypeError, match="BDFGrid"):
        decode({"coords": g.coords})
    with pytest.raises(TypeError, match="unknown decode option"):
        decode(g, alpah=3.0)
    with pytest.raises(ValueError, match="nms_hops"):
        decode(g, nms_hops=0)
    with pytest.raises(ValueError, match="noisy must be"):
        decode(g, noisy="yes")
    with pytest.raises(ValueError, match="delta"):
        decode(g, delta=0.0)
    with pytest.raises(ValueError, match="delta"):
        decode(g, delta=-1.0)
    with pytest.raises(ValueError, match="alpha"):
        decode(g, alpha=math.nan)
    with pytest.raises(ValueError, match="alpha"):
        decode(g, alpha=-1.0)
    with pytest.raises(ValueError, match="placement"):
        decode(g, placement="magic")
    with pytest.raises(ValueError, match="nonmanifold"):
        decode(g, nonmanifold="maybe")
    for bad_bend in ("yes", (0.1,), (0.1, -1.0), (0.1, math.inf), (True, 0.1), 0.5):
        with pytest.raises(ValueError, match="nonmanifold_bend"):
            decode(g, nonmanifold_bend=bad_bend)
    for bad_fill in (2, 9, "yes", 4.0):
        with pytest.raises(ValueError, match="fill_holes"):
            decode(g, fill_holes=bad_fill)
    bad = g.to("cpu")
    bad.bdf = bad.bdf.clone()
    bad.bdf[5, 1] = math.nan
    with pytest.raises(ValueError, match=r"bdf\[5\]"):
        decode(bad)
    bad = g.to("cpu")
    bad.split = bad.split.clone()
    bad.split[3, 0] = 0.0
    with pytest.raises(ValueError, match=r"split\[3\]"):
        decode_dc(bad)
    bad = g.to("cpu")
    bad.coords = bad.coords.flip(0).contiguous()
    with pytest.raises(ValueError, match="lexicographic"):
        decode(bad)
    bad = g.to("cpu")
    bad.dual = bad.dual[:-1]
    with pytest.raises(ValueError):
        decode(bad)
    bad = g.to("cpu")
    bad.coords = bad.coords.long()
    with pytest.raises(ValueError):
        decode(bad)


@pytest.mark.parametrize("device", DEVICES)
def test_deterministic(device):
    g = fox_grid(device)
    a, b = decode(g), decode(g)
    assert torch.equal(a.vertices, b.vertices) and torch.equal(a.triangles, b.triangles)
    assert torch.equal(a.quads, b.quads)
    if device == "cuda" and "cpu" in DEVICES:   # the same mesh on both backends
        c = decode(g.to("cpu"))
        assert torch.equal(a.triangles.cpu(), c.triangles)
        torch.testing.assert_close(a.vertices.cpu(), c.vertices, rtol=0, atol=1e-6)


@pytest.mark.parametrize("device", DEVICES)
def test_report_counts(device):
    v, f = tetrahedron()
    g = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=32)
    m = decode(g)
    r = m.report
    for key in ("nodes", "seeds", "edges", "faces", "nonmanifold_sides", "nonmanifold_edges", "boundary_edges",
                "holes", "iterations", "relaxations", "times"):
        assert key in r, key
    assert r["nodes"] == int(g.intersected.sum()) + r["restored_crossings"] - r["missing_quads"]
    assert r["faces"] == m.triangles.shape[0] + m.quads.shape[0]
    assert r["relaxations"] > 0 and r["iterations"] > 0


def test_memory_estimate_fails_before_allocating(monkeypatch):
    import bdf_warp.encoder as enc
    v, f = load_bundled("flag")
    grid = bdf_warp.encode(v, f, resolution=64)
    need = bdf_warp.estimate_decode_bytes(grid)
    assert need >= int(grid.intersected.sum()) * 200        # above the ~200 B/edge measured peak
    monkeypatch.setattr(enc, "available_bytes", lambda device: need - 1)
    with pytest.raises(bdf_warp.InsufficientMemoryError, match=r"decoding .* needs about .* GiB"):
        decode(grid)
    monkeypatch.setattr(enc, "available_bytes", lambda device: need)
    assert len(decode(grid).triangles) > 0


def test_fill_holes_limits_the_hole_sizes_closed():
    """fill_holes=False closes nothing, 3 / 4 stop at 3- / 4-edge holes, True (= 8) closes the
    most; each step only adds faces."""
    g = fox_grid("cpu", 96)
    runs = {k: decode(g, fill_holes=k, flip_edges=False, drop_off_surface=False).report for k in (False, 3, 4, True)}
    assert runs[False]["filled_holes"] == runs[False]["filled_holes4"] == runs[False]["filled_holes_k"] == 0
    assert runs[3]["filled_holes"] > 0 and runs[3]["filled_holes4"] == 0
    assert runs[4]["filled_holes4"] > 0 and runs[4]["filled_holes_k"] == 0
    assert runs[True]["filled_holes_k"] > 0
    faces = [runs[k]["faces"] for k in (False, 3, 4, True)]
    assert faces == sorted(faces) and len(set(faces)) == 4


@pytest.mark.parametrize("device", DEVICES)
def test_noisy_option_forces_the_defaults(device):
    """``noisy`` True / False override the field's own verdict (report["noisy"]); "auto" keeps it,
    and forcing the verdict the field already has changes nothing."""
    g = fox_grid(device, 48)
    auto = decode(g)
    assert auto.report["noisy"] == 0
    forced = decode(g, noisy=True)
    assert forced.report["noisy"] == 1
    same = decode(g, noisy=False)
    assert torch.equal(same.vertices, auto.vertices) and torch.equal(same.triangles, auto.triangles)
