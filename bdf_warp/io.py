"""Mesh I/O through trimesh: any format it reads, scenes merged, optional weld and normalisation."""
from __future__ import annotations

import numpy as np


def load_mesh(path, weld: bool = False, normalize: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh.

    Args:
        path: OBJ/PLY/STL/OFF/GLB/GLTF file (scenes are merged into one mesh).
        weld: merge vertices at identical positions (UV/normal seams become one vertex).
        normalize: centre the bounding box at 0 and scale its largest side to 1.

    Returns:
        (vertices (V, 3) float32, faces (F, 3) int64).

    Raises:
        ValueError: unreadable file, no triangles, faces out of range, non-finite coordinates.
    """
    import trimesh
    try:
        m = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:  # trimesh raises many exception types for broken files
        raise ValueError(f"could not read {path}: {type(e).__name__}: {e}") from e
    if not hasattr(m, "faces") or len(m.faces) == 0:
        raise ValueError(f"{path} contains no triangles")
    faces = np.asarray(m.faces)
    if int(faces.max()) >= len(m.vertices) or int(faces.min()) < 0:
        raise ValueError(f"{path}: faces reference vertex {int(faces.max())} but there are {len(m.vertices)} vertices")
    if not np.isfinite(np.asarray(m.vertices)).all():
        raise ValueError(f"{path} has non-finite vertex coordinates")
    if weld:
        m.merge_vertices(merge_tex=True, merge_norm=True)
    v = np.asarray(m.vertices, dtype=np.float64)
    if normalize:
        lo, hi = v.min(0), v.max(0)
        v = (v - (lo + hi) / 2) / max(float((hi - lo).max()), 1e-30)
    return v.astype(np.float32), np.asarray(m.faces, dtype=np.int64)
