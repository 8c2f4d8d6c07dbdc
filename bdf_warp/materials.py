"""PBR materials on the grid: textured mesh -> per-voxel attributes -> textured native mesh.

The attribute is TRELLIS.2's 6 material channels per voxel, ``(N, 6)`` float32 in [0, 1]:
base colour RGB (as stored in the texture: sRGB-encoded), metallic, roughness, alpha.

Data flow::

    material_source(mesh or path) -> MaterialSource   (vertices with UVs/colours, materials, textures)
    encode_materials(source, grid) -> (N, 6)           (Warp: area-weighted surface samples per voxel)
    material_at(grid, points)      -> (P, 6)           (Warp: trilinear over the sparse voxel centres)
    bake_textures(mesh, grid)      -> BakedMaterial    (xatlas atlas; Warp: texel raster + lookup)
    textured_trimesh(...)          -> trimesh.Trimesh  (glTF metallic-roughness, or vertex colours)

Encoding: each triangle is cut into ``k^2`` congruent sub-triangles (``k`` = its longest edge /
``spacing`` voxels, rounded up); the sample at each centroid is weighted by the sub-triangle's
area and added into the voxel that contains it. A voxel that no sample reached (a surface that
only grazes it) takes the attributes of the surface point nearest its centre, so every voxel
has a value; these are counted in the report (``material_filled``), as are samples that fall in
no grid voxel (``material_samples_outside``).

Fallbacks, each counted in :attr:`MaterialSource.report`, never silent: a texture that is
missing or cannot be decoded, or UVs that are missing or non-finite, use the material's factor
colour; a mesh without any material gets opaque white (``no_material_faces``).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import torch
import warp as wp

from ._wp import warp_device

MATERIAL_CHANNELS = ("base_r", "base_g", "base_b", "metallic", "roughness", "alpha")
WRAP_MODES = {"repeat": 0, "clamp": 1, "mirror": 2}
_GL_WRAP = {10497: "repeat", 33071: "clamp", 33648: "mirror"}


@dataclass
class Material:
    """One glTF-style metallic-roughness material.

    Attributes:
        base_color: (4,) float32 RGBA factor in [0, 1].
        metallic, roughness: float factors in [0, 1].
        base_texture: optional (H, W, 4) float32 in [0, 1] (RGBA; multiplied by the factor).
        mr_texture: optional (H, W, 4) float32 in [0, 1]; glTF packing: G roughness, B metallic.
        wrap: (s, t) wrap modes, each "repeat", "clamp" or "mirror" (glTF's default is repeat).
        alpha_mode: "OPAQUE", "MASK" or "BLEND" (kept for export).
        name: str.
    """

    base_color: np.ndarray = field(default_factory=lambda: np.ones(4, np.float32))
    metallic: float = 0.0
    roughness: float = 1.0
    base_texture: np.ndarray | None = None
    mr_texture: np.ndarray | None = None
    wrap: tuple = ("repeat", "repeat")
    alpha_mode: str = "OPAQUE"
    name: str = ""


@dataclass
class MaterialSource:
    """A textured mesh in arrays, ready for :func:`encode_materials`.

    Attributes:
        vertices: (V, 3) float32 (not welded: UV seams keep their split vertices).
        faces: (F, 3) int32.
        uvs: (V, 2) float32 (trimesh's convention: v up; zeros where a mesh has none).
        colors: (V, 4) float32 vertex colours in [0, 1] (ones where a mesh has none).
        face_material: (F,) int32 index into ``materials``.
        materials: list of :class:`Material`.
        report: dict of counted fallbacks (see the module docstring).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray
    colors: np.ndarray
    face_material: np.ndarray
    materials: list
    report: dict = field(default_factory=dict)

    def validate(self) -> None:
        v, f = self.vertices, self.faces
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"MaterialSource.vertices must be (V, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ValueError(f"MaterialSource.faces must be (F, 3) with F > 0, got {f.shape}")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"MaterialSource.faces reference vertex {int(f.max())} but there are {len(v)}")
        if not np.isfinite(v).all():
            raise ValueError("MaterialSource.vertices contain NaN or Inf")
        for name, arr, width in (("uvs", self.uvs, 2), ("colors", self.colors, 4)):
            if arr.shape != (len(v), width):
                raise ValueError(f"MaterialSource.{name} must be ({len(v)}, {width}), got {arr.shape}")
        if self.face_material.shape != (len(f),):
            raise ValueError(f"MaterialSource.face_material must be ({len(f)},), got {self.face_material.shape}")
        if len(self.materials) == 0 or self.face_material.min() < 0 or self.face_material.max() >= len(self.materials):
            raise ValueError(f"MaterialSource.face_material must index the {len(self.materials)} materials")


# -- reading materials from trimesh ----------------------------------------------------------------
def _count(report: dict, key: str, n: int = 1) -> None:
    report[key] = report.get(key, 0) + int(n)


def _image_array(img, report: dict, what: str) -> np.ndarray | None:
    """PIL image / array -> (H, W, 4) float32 in [0, 1], or None (counted) when unusable."""
    if img is None:
        return None
    try:
        if hasattr(img, "convert"):
            mode = img.mode
            if mode in ("I;16", "I;16B", "I;16L", "I"):
                a = np.asarray(img, dtype=np.float32) / 65535.0
                a = np.repeat(a[..., None], 3, axis=2)
            elif mode == "F":
                a = np.repeat(np.asarray(img, dtype=np.float32)[..., None], 3, axis=2)
            else:
                a = np.asarray(img.convert("RGBA"), dtype=np.float32) / 255.0
        else:
            a = np.asarray(img)
            a = a.astype(np.float32) / (255.0 if a.dtype == np.uint8 else 1.0)
            if a.ndim == 2:
                a = a[..., None]
            if a.shape[2] == 1:
                a = np.repeat(a, 3, axis=2)
        if a.ndim != 3 or a.shape[0] == 0 or a.shape[1] == 0:
            raise ValueError(f"shape {a.shape}")
        if a.shape[2] == 3:
            a = np.concatenate([a, np.ones(a.shape[:2] + (1,), np.float32)], axis=2)
        a = np.nan_to_num(a[..., :4], nan=0.0).clip(0.0, 1.0)
        return np.ascontiguousarray(a, dtype=np.float32)
    except Exception:
        _count(report, f"unreadable_{what}_textures")
        return None


def _color01(c, default=(1.0, 1.0, 1.0, 1.0)) -> np.ndarray:
    if c is None:
        return np.asarray(default, np.float32)
    c = np.asarray(c, dtype=np.float64).reshape(-1)
    if c.size == 3:
        c = np.append(c, 1.0 if c.max() <= 1.0 else 255.0)
    if c.max() > 1.0:
        c = c / 255.0
    return np.asarray(c[:4], np.float32).clip(0.0, 1.0)


def _material_from_trimesh(mat, report: dict) -> Material:
    import trimesh.visual.material as tm
    if isinstance(mat, tm.PBRMaterial):
        m = Material(base_color=_color01(mat.baseColorFactor),
                     metallic=float(1.0 if mat.metallicFactor is None else mat.metallicFactor),
                     roughness=float(1.0 if mat.roughnessFactor is None else mat.roughnessFactor),
                     alpha_mode=str(mat.alphaMode or "OPAQUE"), name=str(mat.name or ""))
        m.base_texture = _image_array(mat.baseColorTexture, report, "base_color")
        m.mr_texture = _image_array(mat.metallicRoughnessTexture, report, "metallic_roughness")
        return m
    if isinstance(mat, tm.SimpleMaterial):          # OBJ/MTL: diffuse colour and map_Kd
        m = Material(base_color=_color01(mat.diffuse), metallic=0.0, roughness=1.0, name=str(mat.name or ""))
        m.base_texture = _image_array(getattr(mat, "image", None), report, "base_color")
        if getattr(mat, "image", None) is None:
            _count(report, "untextured_simple_materials")
        return m
    _count(report, "unknown_material_types")
    return Material()


def _geometry_part(geom, transform, report: dict, materials: list, cache: dict):
    import trimesh
    v = np.asarray(geom.vertices, dtype=np.float64)
    if transform is not None:
        v = trimesh.transformations.transform_points(v, transform)
    f = np.asarray(geom.faces, dtype=np.int64)
    nv = len(v)
    uvs = np.zeros((nv, 2), np.float32)
    colors = np.ones((nv, 4), np.float32)
    vis = getattr(geom, "visual", None)
    kind = getattr(vis, "kind", None)
    mat_index = None
    if kind == "texture":
        mat = vis.material
        key = id(mat)
        if key not in cache:
            cache[key] = len(materials)
            materials.append(_material_from_trimesh(mat, report))
        mat_index = cache[key]
        uv = getattr(vis, "uv", None)
        m = materials[mat_index]
        has_tex = m.base_texture is not None or m.mr_texture is not None
        if uv is None or len(uv) != nv:
            if has_tex:
                _count(report, "faces_without_uv", len(f))
                mat_index = _factor_only(materials, mat_index, cache)
        else:
            uv = np.asarray(uv, dtype=np.float64)
            bad_v = ~np.isfinite(uv).all(axis=1)
            if bad_v.any():
                bad_f = bad_v[f].any(axis=1)
                _count(report, "faces_with_nonfinite_uv", int(bad_f.sum()))
                uv = np.where(bad_v[:, None], 0.0, uv)
                uvs[:] = uv
                fm = np.full(len(f), mat_index, np.int32)
                fm[bad_f] = _factor_only(materials, mat_index, cache)
                return v, f, uvs, colors, fm
            uvs[:] = uv
    elif kind == "vertex":
        colors[:] = np.asarray(vis.vertex_colors, dtype=np.float32)[:, :4] / 255.0
    elif kind == "face":
        fc = np.asarray(vis.face_colors, dtype=np.float32)[:, :4] / 255.0
        v = v[f].reshape(-1, 3)                       # unshare: each face keeps its own colour
        f = np.arange(len(v)).reshape(-1, 3)
        uvs = np.zeros((len(v), 2), np.float32)
        colors = np.repeat(fc, 3, axis=0)
    else:
        _count(report, "no_material_faces", len(f))
    if mat_index is None:
        if "__default__" not in cache:
            cache["__default__"] = len(materials)
            materials.append(Material(name="default"))
        mat_index = cache["__default__"]
    return v, f, uvs, colors, np.full(len(f), mat_index, np.int32)


def _factor_only(materials: list, index: int, cache: dict) -> int:
    """A copy of material ``index`` without textures (the documented fallback colour)."""
    key = ("factor", index)
    if key not in cache:
        m = materials[index]
        cache[key] = len(materials)
        materials.append(Material(base_color=m.base_color, metallic=m.metallic, roughness=m.roughness,
                                  alpha_mode=m.alpha_mode, name=(m.name or "material") + "/factor"))
    return cache[key]


def material_source(mesh: Any) -> MaterialSource:
    """Read a textured mesh's materials into arrays.

    Args:
        mesh: a path (GLB/glTF, OBJ+MTL, PLY with colours, ...), a ``trimesh.Trimesh``, a
            ``trimesh.Scene`` (transforms applied, several materials kept apart), or a
            :class:`MaterialSource` (returned as is).

    Returns:
        MaterialSource with counted fallbacks in ``report``.

    Raises:
        FileNotFoundError: no such file. ValueError: no triangles, or unreadable.
        TypeError: an unsupported object.
    """
    import trimesh
    if isinstance(mesh, MaterialSource):
        mesh.validate()
        return mesh
    if isinstance(mesh, (str, os.PathLike)):
        path = os.fspath(mesh)
        if not os.path.exists(path):
            raise FileNotFoundError(f"no such mesh file: {path}")
        try:
            mesh = trimesh.load(path, force="scene", process=False)
        except Exception as e:
            raise ValueError(f"trimesh could not read {path}: {type(e).__name__}: {e}") from e
    parts = []
    report: dict = {}
    materials: list = []
    cache: dict = {}
    if isinstance(mesh, trimesh.Scene):
        for node in mesh.graph.nodes_geometry:
            transform, name = mesh.graph[node]
            geom = mesh.geometry[name]
            if isinstance(geom, trimesh.Trimesh) and len(geom.faces):
                parts.append(_geometry_part(geom, transform, report, materials, cache))
    elif isinstance(mesh, trimesh.Trimesh):
        parts.append(_geometry_part(mesh, None, report, materials, cache))
    else:
        raise TypeError(f"material_source takes a path, trimesh.Trimesh/Scene or MaterialSource, "
                        f"got {type(mesh).__name__}")
    if not parts:
        raise ValueError("the mesh holds no triangles")
    offs = np.cumsum([0] + [len(p[0]) for p in parts])
    src = MaterialSource(
        vertices=np.concatenate([p[0] for p in parts]).astype(np.float32),
        faces=np.concatenate([p[1] + o for p, o in zip(parts, offs)]).astype(np.int32),
        uvs=np.concatenate([p[2] for p in parts]).astype(np.float32),
        colors=np.concatenate([p[3] for p in parts]).astype(np.float32),
        face_material=np.concatenate([p[4] for p in parts]).astype(np.int32),
        materials=materials, report=report)
    src.validate()
    return src


# -- device tables ---------------------------------------------------------------------------------
def _texture_tables(materials: Sequence[Material]):
    """Pack every texture into one (sum HW, 4) array; tables of offsets/sizes/wraps and factors."""
    pixels, tex, mat_tex, factors = [], [], [], []
    off = 0
    for m in materials:
        ids = []
        for img in (m.base_texture, m.mr_texture):
            if img is None:
                ids.append(-1)
                continue
            h, w = img.shape[:2]
            ws, wt = (WRAP_MODES[m.wrap[0]], WRAP_MODES[m.wrap[1]])
            tex.append((off, w, h, ws, wt))
            pixels.append(img.reshape(-1, 4))
            ids.append(len(tex) - 1)
            off += h * w
        mat_tex.append(ids)
        factors.append(list(np.asarray(m.base_color, np.float32)[:4]) + [m.metallic, m.roughness])
    if not pixels:
        pixels = [np.ones((1, 4), np.float32)]
        tex = [(0, 1, 1, 0, 0)]
    return (np.ascontiguousarray(np.concatenate(pixels), np.float32), np.asarray(tex, np.int32),
            np.asarray(mat_tex, np.int32).reshape(-1, 2), np.asarray(factors, np.float32).reshape(-1, 6))


def _grid_keys(grid, dev: str):
    c = grid.coords.to(torch.int64)
    keys = (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]     # sparse_hash.voxel_key; coords are sorted
    return wp.from_torch(keys.contiguous().to(grid.device), dtype=wp.int64)


def estimate_material_samples(source: MaterialSource, grid, spacing: float = 0.5, max_k: int = 256) -> int:
    """The number of surface samples :func:`encode_materials` will take (host arithmetic)."""
    h = float(grid.voxel_size[0])
    v = source.vertices.astype(np.float64)[source.faces]
    e = np.max(np.linalg.norm(v - np.roll(v, 1, axis=1), axis=2), axis=1)
    k = np.clip(np.ceil(e / (spacing * h)), 1, max_k)
    return int((k * k).sum())


def encode_materials(mesh: Any, grid, *, spacing: float = 0.5, max_k: int = 256) -> torch.Tensor:
    """Per-voxel PBR attributes of a textured mesh on an encoded grid's voxels.

    Args:
        mesh: anything :func:`material_source` takes, in the same coordinates as the vertices
            the grid was encoded from.
        grid: BDFGrid (its device runs the kernels).
        spacing: sample spacing in voxels (0.5: about 4+ samples per voxel a surface crosses).
        max_k: cap on the subdivisions of one triangle edge (a triangle longer than
            ``max_k * spacing`` voxels is sampled more sparsely).

    Returns:
        Tensor (N, 6) float32 on the grid's device, in [0, 1]: base colour RGB, metallic,
        roughness, alpha. Counts (samples, samples outside the grid, voxels filled from the
        nearest surface point, and the source's fallbacks) are added to ``grid.report`` under
        ``material_*`` keys.

    Raises:
        ValueError: bad spacing / max_k, a source that does not validate, or more samples than
            one launch can index (2^31; raise ``spacing``).
    """
    from .grid import BDFGrid
    if not isinstance(grid, BDFGrid):
        raise TypeError(f"encode_materials needs a BDFGrid, got {type(grid).__name__}")
    if not (isinstance(spacing, (int, float)) and spacing > 0):
        raise ValueError(f"spacing must be a positive number of voxels, got {spacing!r}")
    if not (isinstance(max_k, int) and max_k >= 1):
        raise ValueError(f"max_k must be a positive int, got {max_k!r}")
    src = material_source(mesh)
    n = len(grid)
    out = torch.zeros((n, 6), dtype=torch.float32, device=grid.device)
    total = estimate_material_samples(src, grid, spacing, max_k)
    if total >= 2 ** 31:
        raise ValueError(f"{total} material samples exceed one launch (2^31); raise spacing above {spacing}")
    dev = warp_device(grid.device)
    h = float(grid.voxel_size[0])
    lo = wp.vec3(*[float(x) for x in grid.aabb[0]])
    pixels, tex, mat_tex, factors = _texture_tables(src.materials)
    from .kernels import materials as K
    with wp.ScopedDevice(dev):
        verts = wp.array(src.vertices, dtype=wp.vec3)
        faces = wp.array(src.faces, dtype=wp.int32)
        uvs = wp.array(src.uvs, dtype=wp.vec2)
        colors = wp.array(src.colors, dtype=wp.vec4)
        fmat = wp.array(src.face_material, dtype=wp.int32)
        wfac = wp.array(factors, dtype=wp.float32)
        wmt = wp.array(mat_tex, dtype=wp.int32)
        wpix = wp.array(pixels, dtype=wp.vec4)
        wtex = wp.array(tex, dtype=wp.int32)
        nf = len(src.faces)
        k_of = wp.empty(nf, dtype=wp.int32)
        counts = wp.empty(nf, dtype=wp.int32)
        wp.launch(K.triangle_sample_counts_kernel, nf, [verts, faces, float(spacing * h), max_k, k_of, counts])
        offsets = wp.empty(nf, dtype=wp.int32)
        wp.utils.array_scan(counts, offsets, inclusive=False)
        keys = _grid_keys(grid, dev)
        sums = wp.zeros((n, 6), dtype=wp.float32)
        weights = wp.zeros(n, dtype=wp.float32)
        outside = wp.zeros(1, dtype=wp.int32)
        filled = wp.zeros(1, dtype=wp.int32)
        if n and total:
            wp.launch(K.sample_to_voxels_kernel, total,
                      [verts, faces, k_of, offsets, nf, uvs, colors, fmat, wfac, wmt, wpix, wtex,
                       keys, n, lo, 1.0 / h, int(grid.resolution), sums, weights, outside])
            bvh = wp.Mesh(points=verts, indices=wp.array(src.faces.reshape(-1), dtype=wp.int32))
            coords = wp.from_torch(grid.coords.contiguous(), dtype=wp.int32)
            wp.launch(K.fill_unsampled_kernel, n, [bvh.id, coords, lo, h, faces, uvs, colors, fmat, wfac, wmt,
                                                   wpix, wtex, sums, weights, filled])
        wp.launch(K.normalize_attributes_kernel, n, [sums, weights, wp.from_torch(out, dtype=wp.float32)])
        counts_host = (int(outside.numpy()[0]), int(filled.numpy()[0]))
    grid.report["material_samples"] = total
    grid.report["material_samples_outside"] = counts_host[0]
    grid.report["material_filled"] = counts_host[1]
    for k, v in src.report.items():
        grid.report[f"material_{k}"] = v
    return out


def material_at(grid, points: Any, attribute: torch.Tensor | None = None) -> torch.Tensor:
    """Attributes at world-space points: trilinear over the voxel centres present.

    Args:
        grid: BDFGrid with ``grid.material`` set (or pass ``attribute``).
        points: (P, 3) float (tensor or array), world coordinates.
        attribute: optional (N, C) float32 per-voxel attribute instead of ``grid.material``.

    Returns:
        Tensor (P, C) float32 on the grid's device. A point whose 8 neighbouring centres are all
        absent takes the nearest voxel of its 3^3 block; a point with none there gets 0 and is
        counted in ``grid.report["material_points_missing"]``.
    """
    attr = grid.material if attribute is None else attribute
    if attr is None:
        raise ValueError("the grid has no material attribute (encode with materials=, or pass attribute=)")
    if attr.dim() != 2 or attr.shape[0] != len(grid):
        raise ValueError(f"the attribute must be ({len(grid)}, C), got {tuple(attr.shape)}")
    pts = torch.as_tensor(points, dtype=torch.float32, device=grid.device).contiguous()
    if pts.dim() != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (P, 3), got {tuple(pts.shape)}")
    out = torch.zeros((len(pts), attr.shape[1]), dtype=torch.float32, device=grid.device)
    if len(pts) == 0 or len(grid) == 0:
        return out
    dev = warp_device(grid.device)
    h = float(grid.voxel_size[0])
    from .kernels import materials as K
    with wp.ScopedDevice(dev):
        missing = wp.zeros(1, dtype=wp.int32)
        wp.launch(K.trilinear_attributes_kernel, len(pts),
                  [wp.from_torch(pts, dtype=wp.vec3), _grid_keys(grid, dev), len(grid),
                   wp.vec3(*[float(x) for x in grid.aabb[0]]), 1.0 / h, int(grid.resolution),
                   wp.from_torch(attr.float().contiguous(), dtype=wp.float32), int(attr.shape[1]),
                   wp.from_torch(out, dtype=wp.float32), missing])
        grid.report["material_points_missing"] = int(missing.numpy()[0])
    return out


def closest_surface(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray,
                    device: str | torch.device = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Closest surface point of a triangle mesh to each point (a Warp BVH on ``device``).

    Args:
        vertices: (V, 3) float; faces: (F, 3) int; points: (P, 3) float (numpy, any device runs them).

    Returns:
        (face (P,) int64, barycentrics (P, 3) float64 of that face's three corners).
    """
    from .kernels import materials as K
    with wp.ScopedDevice(warp_device(torch.device(device))):
        mesh = wp.Mesh(points=wp.array(np.asarray(vertices, np.float32), dtype=wp.vec3),
                       indices=wp.array(np.asarray(faces, np.int32).reshape(-1), dtype=wp.int32))
        face = wp.empty(len(points), dtype=wp.int32)
        bary = wp.empty(len(points), dtype=wp.vec3)
        wp.launch(K.closest_point_kernel, len(points), [mesh.id, wp.array(np.asarray(points, np.float32), dtype=wp.vec3),
                                                        face, bary])
        return face.numpy().astype(np.int64), bary.numpy().astype(np.float64)


# -- baking onto a decoded mesh --------------------------------------------------------------------
@dataclass
class BakedMaterial:
    """A decoded mesh with a UV atlas and baked glTF textures.

    Attributes:
        vertices: (V', 3) float32 (vertices split along chart seams).
        faces: (T, 3) int64.
        uvs: (V', 2) float32 in [0, 1] (v up).
        vmapping: (V',) int64: the decoded mesh's vertex of each atlas vertex.
        base_color: (S, S, 4) uint8 RGBA image (row 0 at v = 1).
        metallic_roughness: (S, S, 3) uint8 image, glTF packing (G roughness, B metallic).
        coverage: float, the share of texels inside a chart.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray
    vmapping: np.ndarray
    base_color: np.ndarray
    metallic_roughness: np.ndarray
    coverage: float


def _dilate(img: np.ndarray, mask: np.ndarray, passes: int) -> np.ndarray:
    """Grow the charts' colours into empty texels (``passes`` rings) against bilinear seams."""
    img = img.copy()
    mask = mask.copy()
    for _ in range(passes):
        acc = np.zeros_like(img)
        cnt = np.zeros(mask.shape, np.float32)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dx == 0 and dy == 0:
                    continue
                m = np.roll(np.roll(mask, dy, 0), dx, 1)
                acc += np.roll(np.roll(img * mask[..., None], dy, 0), dx, 1)
                cnt += m
        grow = (~mask) & (cnt > 0)
        if not grow.any():
            break
        img[grow] = acc[grow] / cnt[grow][:, None]
        mask = mask | grow
    return img


def bake_textures(mesh, grid, size: int = 1024, padding: int = 4) -> BakedMaterial:
    """UV-unwrap a decoded mesh (xatlas) and bake the grid's material into glTF textures.

    Args:
        mesh: BDFMesh decoded from ``grid`` (quads are split).
        grid: BDFGrid with ``grid.material``.
        size: texture side in texels.
        padding: texel rings grown outside each chart.

    Returns:
        BakedMaterial.

    Raises:
        ImportError: xatlas is not installed (``pip install xatlas``; or use vertex colours).
        ValueError: no material on the grid, an empty mesh, or a bad size.
    """
    try:
        import xatlas
    except ImportError as e:
        raise ImportError("baking textures needs xatlas (pip install xatlas); without it export "
                          "vertex colours (textured_trimesh(..., atlas=False), --no-atlas)") from e
    if grid.material is None:
        raise ValueError("the grid has no material attribute")
    if not (isinstance(size, int) and 16 <= size <= 8192):
        raise ValueError(f"size must be an int in [16, 8192], got {size!r}")
    v = mesh.vertices.detach().cpu().numpy().astype(np.float32)
    f = mesh.all_triangles().detach().cpu().numpy().astype(np.uint32)
    if len(f) == 0:
        raise ValueError("the mesh has no faces to bake onto")
    vmap, idx, uv = xatlas.parametrize(v, f)
    pos = v[vmap]
    dev = warp_device(grid.device)
    from .kernels import materials as K
    with wp.ScopedDevice(dev):
        texel_pos = wp.zeros(size * size, dtype=wp.vec3)
        texel_face = wp.full(size * size, -1, dtype=wp.int32)
        wp.launch(K.rasterize_uv_kernel, len(idx), [wp.array(uv.astype(np.float32), dtype=wp.vec2),
                                                    wp.array(pos, dtype=wp.vec3),
                                                    wp.array(idx.astype(np.int32), dtype=wp.int32),
                                                    size, texel_pos, texel_face])
        tp = texel_pos.numpy()
        tf = texel_face.numpy()
    covered = tf >= 0
    vals = np.zeros((size * size, 6), np.float32)
    if covered.any():
        vals[covered] = material_at(grid, tp[covered]).cpu().numpy()
    img = vals.reshape(size, size, 6)
    mask = covered.reshape(size, size)
    img = _dilate(img, mask, padding)
    reached = _dilate(mask[..., None].astype(np.float32), mask, padding)[..., 0] > 0
    img[~reached, 5] = 1.0        # texels no chart reaches: opaque, so they do not make the material BLEND
    base = np.concatenate([img[..., :3], img[..., 5:6]], axis=2)
    mr = np.stack([np.zeros((size, size), np.float32), img[..., 4], img[..., 3]], axis=2)
    to8 = lambda a: (np.clip(a, 0, 1) * 255.0 + 0.5).astype(np.uint8)  # noqa: E731
    return BakedMaterial(vertices=pos, faces=idx.astype(np.int64), uvs=uv.astype(np.float32),
                         vmapping=vmap.astype(np.int64), base_color=to8(base), metallic_roughness=to8(mr),
                         coverage=float(mask.mean()))


def textured_trimesh(mesh, grid, *, atlas: bool = True, size: int = 1024, padding: int = 4):
    """A ``trimesh.Trimesh`` of a decoded mesh with its material, ready for ``export("x.glb")``.

    With ``atlas`` (needs xatlas): UVs and a glTF metallic-roughness material with baked base
    colour and metallic-roughness textures. Without: per-vertex colours (base colour and alpha);
    metallic and roughness are not kept then (glTF has no per-vertex channel for them; they stay
    in ``mesh.vertex_material``).
    """
    import trimesh
    if not atlas:
        m = mesh.to_trimesh()
        att = material_at(grid, mesh.vertices).cpu().numpy()
        rgba = np.concatenate([att[:, :3], att[:, 5:6]], axis=1)
        m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=(np.clip(rgba, 0, 1) * 255 + 0.5).astype(np.uint8))
        return m
    return baked_trimesh(bake_textures(mesh, grid, size=size, padding=padding))


def baked_trimesh(baked: BakedMaterial):
    """``trimesh.Trimesh`` with UVs and a glTF metallic-roughness material from a bake."""
    import trimesh
    from PIL import Image
    mat = trimesh.visual.material.PBRMaterial(
        name="bdf_material", baseColorTexture=Image.fromarray(baked.base_color, "RGBA"),
        metallicRoughnessTexture=Image.fromarray(baked.metallic_roughness, "RGB"),
        baseColorFactor=[255, 255, 255, 255], metallicFactor=1.0, roughnessFactor=1.0,
        alphaMode="BLEND" if baked.base_color[..., 3].min() < 255 else "OPAQUE")
    out = trimesh.Trimesh(baked.vertices, baked.faces, process=False)
    out.visual = trimesh.visual.TextureVisuals(uv=baked.uvs, material=mat)
    return out


