"""Headless pictures with pyvista (imported lazily): the BDF field and wireframes side by side."""
from __future__ import annotations

import os

import numpy as np

QUAD_OFFSETS = {0: [(0, 0, 0), (0, 0, 1), (0, 1, 1), (0, 1, 0)],
                1: [(0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)],
                2: [(0, 0, 0), (0, 1, 0), (1, 1, 0), (1, 0, 0)]}


def dc_quads_with_bdf(grid):
    """(points (N, 3), quads (Q, 4), bdf (Q,)) of the grid's DC surface, in numpy (for pictures)."""
    coords = grid.coords.cpu().numpy().astype(np.int64)
    points = grid.dual_world().cpu().numpy()
    inter = grid.intersected.cpu().numpy()
    bdf = grid.bdf.cpu().numpy()
    r = grid.resolution + 2
    keys = (coords[:, 0] * r + coords[:, 1]) * r + coords[:, 2]
    quads, values = [], []
    for a in range(3):
        rows = np.nonzero(inter[:, a])[0]
        if not len(rows):
            continue
        corners = []
        for o in QUAD_OFFSETS[a]:
            c = coords[rows] + np.array(o)
            k = (c[:, 0] * r + c[:, 1]) * r + c[:, 2]
            idx = np.searchsorted(keys, k)
            idx = np.minimum(idx, len(keys) - 1)
            ok = keys[idx] == k
            corners.append(np.where(ok, idx, -1))
        corners = np.stack(corners, 1)
        good = (corners >= 0).all(1)
        quads.append(corners[good])
        values.append(bdf[rows[good], a])
    if not quads:
        return points, np.zeros((0, 4), np.int64), np.zeros(0, np.float32)
    return points, np.concatenate(quads), np.concatenate(values)


def _pv_faces(faces: np.ndarray) -> np.ndarray:
    k = faces.shape[1]
    return np.hstack([np.full((len(faces), 1), k), faces]).astype(np.int64).ravel()


def _pyvista():
    import pyvista as pv
    pv.OFF_SCREEN = True
    return pv


def _finish(p, path: str, title: str) -> str:
    """Shared camera (isometric, linked panels), the title, and the PNG."""
    p.link_views()
    p.view_isometric()
    p.camera.zoom(1.35)
    if title:
        p.subplot(0, 0)
        p.add_text(title, position="lower_left", font_size=9)
    return _save(p, path)


def _save(p, path: str) -> str:
    """The PNG (its folder made), and the plotter closed."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    p.screenshot(path)
    p.close()
    return path


def _add_wire(p, vertices, faces_list, color, edge_color, label):
    pv = _pyvista()
    cells = [_pv_faces(np.asarray(f, np.int64)) for f in faces_list if len(f)]
    p.add_text(label, font_size=10)
    if cells:
        mesh = pv.PolyData(np.asarray(vertices, np.float64), np.concatenate(cells))
        p.add_mesh(mesh, color=color, show_edges=True, edge_color=edge_color, line_width=0.6)


def render_roundtrip(vertices, faces, grid, mesh, path: str, title: str = "", window=(2200, 620),
                     dense=None) -> str:
    """Four panels: the original wireframe, the BDF field on the DC surface (contour lines at
    0.5 and 0.75), the decoded native mesh's wireframe and the dense DC mesh (``dense``: a
    BDFMesh from ``decode_dc``; computed when None). Writes a PNG."""
    pv = _pyvista()
    pts, quads, bdf = dc_quads_with_bdf(grid)
    if vertices is None:   # a grid without its source mesh: show the dense DC surface instead
        vertices, faces = pts, np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]) if len(quads) else \
            np.zeros((0, 3), np.int64)
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    p = pv.Plotter(shape=(1, 4), off_screen=True, window_size=window, border=False)
    original = pv.PolyData(v, _pv_faces(f))
    p.subplot(0, 0)
    p.add_text(f"original: {len(f)} faces", font_size=10)
    p.add_mesh(original, color="#d8d8d8", show_edges=True, edge_color="#303030", line_width=0.6)
    p.subplot(0, 1)
    p.add_text(f"BDF field on {len(quads)} DC quads", font_size=10)
    if len(quads):
        dc = pv.PolyData(pts.astype(np.float64), _pv_faces(quads))
        dc.cell_data["BDF"] = bdf
        p.add_mesh(dc, scalars="BDF", cmap="turbo", clim=(1 / 3, 1.0), show_scalar_bar=True,
                   scalar_bar_args={"title": "BDF", "vertical": True, "position_x": 0.86, "position_y": 0.1,
                                    "height": 0.6, "width": 0.06})
        try:
            lines = dc.cell_data_to_point_data().contour(isosurfaces=[0.5, 0.75], scalars="BDF")
            if lines.n_points:
                p.add_mesh(lines, color="black", line_width=0.8)
        except Exception:   # contouring is decoration; never fail the picture for it
            pass
    p.subplot(0, 2)
    tris = mesh.triangles.cpu().numpy()
    qd = mesh.quads.cpu().numpy()
    p.add_text(f"decoded: {len(tris)} tris + {len(qd)} quads", font_size=10)
    if len(tris) or len(qd):
        cells = []
        if len(tris):
            cells.append(_pv_faces(tris))
        if len(qd):
            cells.append(_pv_faces(qd))
        out = pv.PolyData(mesh.vertices.cpu().numpy().astype(np.float64), np.concatenate(cells))
        p.add_mesh(out, color="#9cc3e6", show_edges=True, edge_color="#1b3a5c", line_width=0.6)
    if dense is None:
        import bdf_warp
        dense = bdf_warp.decode_dc(grid)
    p.subplot(0, 3)
    dt = dense.triangles.cpu().numpy()
    _add_wire(p, dense.vertices.cpu().numpy(), [dt], "#e6d3a8", "#5c4a1b", f"dense DC: {len(dt)} tris")
    return _finish(p, path, title)


def render_comparison(ref_vertices, ref_faces, mesh, dec_vertices, dec_faces, path: str, title: str = "",
                      window=(1800, 620)) -> str:
    """Three wireframes: the original, the BDF-decoded mesh, and the dense DC mesh decimated
    to the same face count (the baseline the paper argues against). Writes a PNG."""
    pv = _pyvista()
    p = pv.Plotter(shape=(1, 3), off_screen=True, window_size=window, border=False)
    p.subplot(0, 0)
    _add_wire(p, ref_vertices, [ref_faces], "#d8d8d8", "#303030", f"original: {len(ref_faces)} faces")
    p.subplot(0, 1)
    tris, quads = mesh.triangles.cpu().numpy(), mesh.quads.cpu().numpy()
    _add_wire(p, mesh.vertices.cpu().numpy(), [tris, quads], "#9cc3e6", "#1b3a5c",
              f"BDF decode: {len(tris)} tris + {len(quads)} quads")
    p.subplot(0, 2)
    _add_wire(p, dec_vertices, [dec_faces], "#e6b8a8", "#5c2a1b", f"dense DC decimated: {len(dec_faces)} tris")
    return _finish(p, path, title)


def _add_field(p, grid, label: str) -> None:
    """The grid's BDF on its DC quads (turbo, 1/3 .. 1) in the current panel."""
    pv = _pyvista()
    pts, quads, bdf = dc_quads_with_bdf(grid)
    p.add_text(label, font_size=10)
    if len(quads):
        dc = pv.PolyData(pts.astype(np.float64), _pv_faces(quads))
        dc.cell_data["BDF"] = bdf
        p.add_mesh(dc, scalars="BDF", cmap="turbo", clim=(1 / 3, 1.0), show_scalar_bar=False)


def _add_mesh(p, mesh, label: str, color="#9cc3e6", edge="#1b3a5c") -> None:
    tris, quads = mesh.triangles.cpu().numpy(), mesh.quads.cpu().numpy()
    _add_wire(p, mesh.vertices.cpu().numpy(), [tris, quads], color, edge,
              f"{label}: {len(tris)} tris + {len(quads)} quads")


def render_vae_roundtrip(vertices, faces, grid, vae_grid, mesh, path: str, title: str = "",
                         window=(2200, 620)) -> str:
    """Four panels: the original wireframe, its exact BDF field, the VAE's reconstructed field
    (same DC quads), and the mesh decoded from the VAE field. Writes a PNG."""
    pv = _pyvista()
    p = pv.Plotter(shape=(1, 4), off_screen=True, window_size=window, border=False)
    p.subplot(0, 0)
    _add_wire(p, vertices, [faces], "#d8d8d8", "#303030", f"original: {len(faces)} faces")
    p.subplot(0, 1)
    _add_field(p, grid, "exact BDF field")
    p.subplot(0, 2)
    _add_field(p, vae_grid, "VAE reconstruction")
    p.subplot(0, 3)
    _add_mesh(p, mesh, "decoded")
    return _finish(p, path, title)


def render_remesh(in_vertices, in_faces, mesh, path: str, title: str = "", window=(1400, 620)) -> str:
    """Two wireframes side by side: the input mesh and the remeshed output. Writes a PNG."""
    pv = _pyvista()
    p = pv.Plotter(shape=(1, 2), off_screen=True, window_size=window, border=False)
    p.subplot(0, 0)
    _add_wire(p, in_vertices, [in_faces], "#e6d3a8", "#5c4a1b", f"input: {len(in_faces)} faces")
    p.subplot(0, 1)
    _add_mesh(p, mesh, "remeshed")
    return _finish(p, path, title)


def render_remesh_rows(rows, path: str, title: str = "", panel=(520, 440)) -> str:
    """One row a mesh, three wireframes: the dense input, the remeshed output and the original.

    Args:
        rows: sequence of ``(name, (input_vertices, input_faces), mesh, (vertices, faces))``, the
            arrays numpy (V, 3) float / (F, 3) int, ``mesh`` a BDFMesh; all in one frame.
    Writes a PNG and returns its path."""
    pv = _pyvista()
    p = pv.Plotter(shape=(len(rows), 3), off_screen=True, window_size=(3 * panel[0], len(rows) * panel[1]),
                   border=False)
    for r, (name, (iv, if_), mesh, (ov, of)) in enumerate(rows):
        p.subplot(r, 0)
        _add_wire(p, iv, [if_], "#e6d3a8", "#5c4a1b", f"{name}: dense input, {len(if_)} faces")
        p.subplot(r, 1)
        _add_mesh(p, mesh, "remeshed")
        p.subplot(r, 2)
        _add_wire(p, ov, [of], "#d8d8d8", "#303030", f"original: {len(of)} faces")
    for r in range(len(rows)):          # one camera a row: the meshes differ in size and shape
        p.link_views([3 * r, 3 * r + 1, 3 * r + 2])
        p.subplot(r, 0)
        p.view_isometric()
        p.reset_camera()
    if title:
        p.subplot(len(rows) - 1, 0)
        p.add_text(title, position="lower_left", font_size=9)
    return _save(p, path)


def _add_textured(p, vertices, faces, uvs, image, color=None, label=""):
    """A mesh with a texture (uint8 (H, W, 3|4), row 0 at v = 1) or a flat colour."""
    pv = _pyvista()
    mesh = pv.PolyData(np.asarray(vertices, np.float64), _pv_faces(np.asarray(faces, np.int64)))
    if image is not None:
        mesh.active_texture_coordinates = np.asarray(uvs, np.float32)
        p.add_mesh(mesh, texture=pv.Texture(np.ascontiguousarray(np.asarray(image)[:, :, :3])), smooth_shading=False)
    else:
        p.add_mesh(mesh, color=color)
    if label:
        p.add_text(label, font_size=10)


def render_materials(source, baked, path: str, title: str = "", window=(1400, 620)) -> str:
    """The textured original (one textured mesh per material) beside the decoded mesh with its
    baked textures (``bdf_warp.materials.BakedMaterial``). Writes a PNG."""
    pv = _pyvista()
    p = pv.Plotter(shape=(1, 2), off_screen=True, window_size=window, border=False)
    p.subplot(0, 0)
    for m_id, mat in enumerate(source.materials):
        sel = source.face_material == m_id
        if not sel.any():
            continue
        img = None
        if mat.base_texture is not None:
            img = (np.clip(mat.base_texture * mat.base_color, 0, 1) * 255 + 0.5).astype(np.uint8)
        _add_textured(p, source.vertices, source.faces[sel], source.uvs, img, color=tuple(mat.base_color[:3]))
    p.add_text(f"original: {len(source.faces)} faces, {len(source.materials)} material(s)", font_size=10)
    p.subplot(0, 1)
    _add_textured(p, baked.vertices, baked.faces, baked.uvs, baked.base_color,
                  label=f"round trip: {len(baked.faces)} faces, baked {baked.base_color.shape[0]}^2")
    return _finish(p, path, title)
