"""PBR materials: the Warp kernels against the numpy references, conventions, fallbacks, I/O."""
import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

import bdf_warp
from bdf_warp import materials as M
from bdf_warp._naive_materials import (attributes_at, bilinear, encode_materials_naive, subdivision_samples,
                                       trilinear_naive)
from bdf_warp.data import collate
from bdf_warp.grid import BDFGrid


def checker(h=8, w=8, seed=0):
    rng = np.random.default_rng(seed)
    return rng.random((h, w, 4)).astype(np.float32).clip(0.05, 1)


def textured_box(seed=0, mr=True):
    """A box with random UVs inside [0, 1.3] (so repeat wrapping is exercised) and a PBR material."""
    box = trimesh.creation.box(extents=(1.0, 0.8, 0.6))
    # rotated, so no face lies on a voxel plane (a sample on a boundary would pick its voxel by
    # float32 rounding in the kernel and float64 in the reference)
    box.apply_transform(trimesh.transformations.euler_matrix(0.3, 0.5, 0.7))
    v = box.vertices[box.faces].reshape(-1, 3)      # unshared corners, as UV-seamed assets are
    f = np.arange(len(v)).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    uv = rng.random((len(v), 2)) * 1.3
    mat = M.Material(base_color=np.array([0.9, 0.8, 1.0, 1.0], np.float32), metallic=0.7, roughness=0.4,
                     base_texture=checker(seed=seed), mr_texture=checker(4, 4, seed + 1) if mr else None)
    return M.MaterialSource(vertices=v.astype(np.float32), faces=f.astype(np.int32), uvs=uv.astype(np.float32),
                            colors=np.ones((len(v), 4), np.float32), face_material=np.zeros(len(f), np.int32),
                            materials=[mat])


def grid_of(src, res, device):
    v, f = src.vertices, src.faces.astype(np.int64)
    return bdf_warp.encode(torch.from_numpy(v), torch.from_numpy(f), resolution=res, device=device)


def test_subdivision_samples_tile_the_triangle():
    for k in (1, 2, 5):
        b = subdivision_samples(k)
        assert b.shape == (k * k, 3) and np.allclose(b.sum(1), 1) and (b > 0).all()
        assert np.allclose(b.mean(0), 1 / 3)           # congruent pieces: the centroids average to 1/3


def test_bilinear_reference_matches_trimesh_texel_centres():
    img = checker(6, 5)
    pil = Image.fromarray((img * 255).astype(np.uint8), "RGBA")
    h, w = img.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w]
    uv = np.column_stack([(xs.ravel() + 0.5) / w, 1 - (ys.ravel() + 0.5) / h])
    ours = bilinear((np.asarray(pil, np.float32) / 255), uv)
    theirs = trimesh.visual.color.uv_to_color(uv, pil).astype(np.float32) / 255
    assert np.allclose(ours, theirs, atol=1 / 255 + 1e-6)


@pytest.mark.parametrize("res", [16, 23])
def test_encode_materials_matches_numpy_reference(device, res):
    src = textured_box()
    grid = grid_of(src, res, device)
    got = M.encode_materials(src, grid).cpu().numpy()
    ref, w = encode_materials_naive(src, grid)
    sampled = w > 0
    assert sampled.mean() > 0.75      # DC puts all 4 voxels around a crossed edge in the grid
    assert grid.report["material_filled"] == int((~sampled).sum())
    assert grid.report["material_samples_outside"] >= 0
    # a sample within float32 rounding of a voxel plane may land in the neighbour (FMA contraction
    # differs between the kernel and numpy): allow that in at most 1 % of the voxels
    close = np.isclose(got, ref, atol=2e-5).all(axis=1)
    assert close[sampled].mean() > 0.99, np.flatnonzero(~close & sampled)
    assert got.shape == (len(grid), 6) and got.dtype == np.float32
    # the unsampled voxels take the nearest surface point's attributes: brute force over all
    # faces (trimesh's per-triangle closest point); at a tie (corners and edges of the box are
    # nearest to several faces with different UVs) any of the tied faces is right
    if (~sampled).any():
        centres = grid.aabb[0].numpy() + (grid.coords.cpu().numpy()[~sampled] + 0.5) * float(grid.voxel_size[0])
        tris = src.vertices[src.faces].astype(np.float64)
        nf = len(tris)
        cp = trimesh.triangles.closest_point(np.tile(tris, (len(centres), 1, 1)), np.repeat(centres, nf, 0))
        d = np.linalg.norm(cp - np.repeat(centres, nf, 0), axis=1).reshape(len(centres), nf)
        bary = trimesh.triangles.points_to_barycentric(np.tile(tris, (len(centres), 1, 1)), cp).reshape(-1, nf, 3)
        for i, row in enumerate(got[~sampled]):
            cands = np.flatnonzero(d[i] <= d[i].min() + 1e-5)
            atts = attributes_at(src, cands, bary[i, cands]).clip(0, 1)
            assert np.isclose(atts, row, atol=1e-3).all(axis=1).any(), (i, row, atts)


def test_wrap_modes_and_vertex_colours(device):
    src = textured_box(mr=False)
    src.colors[:] = np.random.default_rng(3).random((len(src.colors), 4)).astype(np.float32)
    for wrap in ("clamp", "mirror", "repeat"):
        src.materials[0].wrap = (wrap, wrap)
        grid = grid_of(src, 12, device)
        got = M.encode_materials(src, grid).cpu().numpy()
        ref, w = encode_materials_naive(src, grid)
        np.testing.assert_allclose(got[w > 0], ref[w > 0], atol=2e-5, err_msg=wrap)


def test_trilinear_lookup_matches_reference(device):
    src = textured_box()
    grid = grid_of(src, 16, device)
    grid.material = M.encode_materials(src, grid)
    rng = np.random.default_rng(0)
    f = rng.integers(0, len(src.faces), 300)
    b = rng.dirichlet((1, 1, 1), 300)
    pts = np.einsum("pk,pkd->pd", b, src.vertices[src.faces[f]].astype(np.float64))
    got = bdf_warp.material_at(grid, pts).cpu().numpy()
    ref = trilinear_naive(grid.coords.cpu().numpy(), grid.material.cpu().numpy(), grid.aabb[0].numpy(),
                          float(grid.voxel_size[0]), pts)
    np.testing.assert_allclose(got, ref, atol=1e-5)
    assert grid.report["material_points_missing"] == 0


def test_materials_save_load_collate_and_decode(tmp_path, device):
    src = textured_box()
    v, f = torch.from_numpy(src.vertices), torch.from_numpy(src.faces.astype(np.int64))
    grid = bdf_warp.encode(v, f, resolution=16, device=device, materials=src)
    assert grid.material.shape == (len(grid), 6) and grid.material.device == grid.device
    grid.save(tmp_path / "g.npz")
    back = BDFGrid.load(tmp_path / "g.npz", device=device)
    assert torch.equal(back.material, grid.material)
    batch = collate([grid, back], features=("dual", "material"))
    assert batch.features.shape == (2 * len(grid), 9)
    assert torch.equal(batch.features[:len(grid), 3:], grid.material)
    plain = bdf_warp.encode(v, f, resolution=16, device=device)
    with pytest.raises(ValueError, match="have none"):
        collate([grid, plain], features=("material",))
    mesh = bdf_warp.decode(grid)
    assert mesh.vertex_material.shape == (len(mesh.vertices), 6)
    assert bdf_warp.decode(plain).vertex_material is None


def test_textured_glb_export_loads_back(tmp_path):
    pytest.importorskip("xatlas")
    src = textured_box()
    grid = bdf_warp.encode(torch.from_numpy(src.vertices), torch.from_numpy(src.faces.astype(np.int64)),
                           resolution=24, materials=src)
    mesh = bdf_warp.decode(grid)
    baked = M.bake_textures(mesh, grid, size=64, padding=2)
    assert baked.base_color.shape == (64, 64, 4) and baked.metallic_roughness.shape == (64, 64, 3)
    assert 0.05 < baked.coverage <= 1 and baked.uvs.min() >= 0 and baked.uvs.max() <= 1
    tm = M.textured_trimesh(mesh, grid, size=64)
    tm.export(tmp_path / "out.glb")
    back = trimesh.load(tmp_path / "out.glb", force="mesh")
    assert back.visual.kind == "texture" and isinstance(back.visual.material, trimesh.visual.material.PBRMaterial)
    assert back.visual.material.baseColorTexture.size == (64, 64)
    # the GLB's metallic-roughness texture holds the box's metallic / roughness (B / G channels)
    mr = np.asarray(back.visual.material.metallicRoughnessTexture.convert("RGB"), np.float32) / 255
    inside = baked.metallic_roughness[..., 1] > 0
    assert abs(np.median(mr[..., 2][inside]) - np.median(grid.material[:, 3].numpy())) < 0.05
    vc = M.textured_trimesh(mesh, grid, atlas=False)
    vc.export(tmp_path / "vc.glb")
    assert trimesh.load(tmp_path / "vc.glb", force="mesh").visual.kind == "vertex"


def test_trimesh_materials_and_fallbacks_are_counted(tmp_path):
    box = trimesh.creation.box()
    # vertex colours
    box.visual = trimesh.visual.ColorVisuals(box, vertex_colors=np.tile([255, 0, 0, 255], (len(box.vertices), 1)))
    src = M.material_source(box)
    assert np.allclose(src.colors[:, 0], 1) and np.allclose(src.colors[:, 1], 0)
    # an OBJ-style material without its image: the diffuse colour, counted
    plain = trimesh.creation.box()
    plain.visual = trimesh.visual.TextureVisuals(uv=np.zeros((8, 2)), material=trimesh.visual.material.SimpleMaterial(
        diffuse=[0, 255, 0, 255]))
    src = M.material_source(plain)
    assert src.report["untextured_simple_materials"] == 1
    assert np.allclose(src.materials[0].base_color, [0, 1, 0, 1])
    # no material at all: white, counted
    src = M.material_source(trimesh.Trimesh(box.vertices, box.faces, process=False))
    assert src.report["no_material_faces"] == 12 and np.allclose(src.materials[0].base_color, 1)
    # NaN UVs: those faces use the factor colour (a textureless copy of the material), counted
    tex = trimesh.creation.box()
    uv = np.random.default_rng(0).random((8, 2))
    uv[0] = np.nan
    tex.visual = trimesh.visual.TextureVisuals(uv=uv, material=trimesh.visual.material.PBRMaterial(
        baseColorTexture=Image.fromarray((checker() * 255).astype(np.uint8), "RGBA")))
    src = M.material_source(tex)
    bad = int(np.isnan(uv[tex.faces]).any(axis=(1, 2)).sum())
    assert src.report["faces_with_nonfinite_uv"] == bad > 0
    assert (src.face_material == 1).sum() == bad and src.materials[1].base_texture is None
    # two meshes with different materials in one scene stay apart
    a = trimesh.creation.box()
    a.visual = trimesh.visual.ColorVisuals(a, vertex_colors=np.tile([0, 0, 255, 255], (8, 1)))
    scene = trimesh.Scene([a, plain])
    src = M.material_source(scene)
    assert len(src.faces) == 24 and len(src.materials) == 2
    with pytest.raises(FileNotFoundError):
        M.material_source(tmp_path / "missing.glb")
    with pytest.raises(TypeError, match="material_source"):
        M.material_source(42)


def test_bad_arguments_name_the_problem():
    src = textured_box()
    grid = grid_of(src, 8, "cpu")
    with pytest.raises(ValueError, match="spacing"):
        M.encode_materials(src, grid, spacing=0)
    with pytest.raises(TypeError, match="BDFGrid"):
        M.encode_materials(src, "grid")
    with pytest.raises(ValueError, match="no material"):
        bdf_warp.material_at(grid, np.zeros((3, 3)))
    broken = textured_box()
    broken.faces[0, 0] = 10 ** 6
    with pytest.raises(ValueError, match="reference vertex"):
        M.encode_materials(broken, grid)
    grid.material = torch.zeros((len(grid), 5))
    with pytest.raises(ValueError, match="material must be"):
        grid.validate()


def test_roundtrip_command_writes_a_textured_glb(tmp_path, capsys):
    pytest.importorskip("xatlas")
    from bdf_warp import cli
    src = textured_box()
    tm = trimesh.Trimesh(src.vertices, src.faces, process=False)
    tm.visual = trimesh.visual.TextureVisuals(uv=src.uvs, material=trimesh.visual.material.PBRMaterial(
        baseColorTexture=Image.fromarray((checker(16, 16) * 255).astype(np.uint8), "RGBA"), metallicFactor=0.2))
    tm.export(tmp_path / "in.glb")
    out = tmp_path / "out.glb"
    assert cli.main(["roundtrip", str(tmp_path / "in.glb"), "--materials", "--res", "20", "--texture", "64",
                     "--device", "cpu", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "1 material(s)" in text and "filled=" in text
    back = trimesh.load(out, force="mesh")
    assert back.visual.kind == "texture" and back.visual.material.baseColorTexture.size == (64, 64)
    png = tmp_path / "cmp.png"
    assert cli.main(["render", str(tmp_path / "in.glb"), "--materials", "--res", "20", "--texture", "64",
                     "--device", "cpu", "-o", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert cli.main(["roundtrip", str(tmp_path / "in.glb"), "--materials", "-o", str(tmp_path / "x.ply")]) == 2
    assert "use one of .glb, .gltf" in capsys.readouterr().err


def test_channel_order_and_ranges_follow_trellis2(device):
    """TRELLIS.2's volumetric attributes (ovoxel api.h ``textured_mesh_to_volumetric_attr``) are
    base colour (3), metallic, roughness, alpha in [0, 1]; its own voxel set is only the voxels
    the surface enters, so it has no unsampled voxel. Here every grid voxel gets a value: the
    ones DC adds beside a crossed edge take the nearest surface point (counted)."""
    src = textured_box()
    m = src.materials[0]
    m.base_texture = m.mr_texture = None
    m.base_color = np.array([0.9, 0.8, 0.7, 0.8], np.float32)
    m.metallic, m.roughness = 0.3, 0.6
    grid = grid_of(src, 12, device)
    att = M.encode_materials(src, grid).cpu().numpy()
    assert M.MATERIAL_CHANNELS == ("base_r", "base_g", "base_b", "metallic", "roughness", "alpha")
    np.testing.assert_allclose(att, np.tile([0.9, 0.8, 0.7, 0.3, 0.6, 0.8], (len(grid), 1)), atol=1e-6)
    assert grid.report["material_filled"] > 0
    # out-of-range inputs are clamped into [0, 1] (a factor above 1 from a broken file)
    m.base_color = np.array([2.0, -1.0, 0.5, 1.0], np.float32)
    att = M.encode_materials(src, grid).cpu().numpy()
    assert att.min() >= 0 and att.max() <= 1
