"""Mesh I/O through trimesh: any format it reads, scenes merged, exact weld, optional normalisation."""
from __future__ import annotations

import threading

import numpy as np

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")


class LoadError(ValueError):
    """A mesh file could not be turned into an encodable mesh.

    Attributes:
        kind: str. ``"unreadable"``, ``"empty"``, ``"non-finite"`` or ``"degenerate"``.
    """

    def __init__(self, kind: str, message: str):
        super().__init__(f"{kind}: {message}")
        self.kind = kind


_RETRY_LOCK = threading.Lock()
LOAD_RETRIES = 3


def _trimesh_load(path: str):
    """trimesh.load as one merged mesh, retried on SystemError: that is an interpreter fault, not
    a broken file. CPython 3.11 raised "AST constructor recursion depth mismatch" when two of
    preprocess's loader threads parsed at once (a PLY in tests/test_preprocess.py, once in many
    runs); the retries run one at a time."""
    import trimesh
    try:
        return trimesh.load(path, force="mesh", process=False)
    except SystemError:
        with _RETRY_LOCK:
            for attempt in range(LOAD_RETRIES):
                try:
                    return trimesh.load(path, force="mesh", process=False)
                except SystemError:
                    if attempt == LOAD_RETRIES - 1:
                        raise


def read_welded(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Read a mesh file and weld its vertices by exact position.

    Scenes (GLB/GLTF, multi-object OBJ) are merged into one mesh with their transforms applied
    (trimesh ``force="mesh"``). Welding merges vertices with identical float32 positions
    (``-0.0`` counts as ``0.0``): game assets split vertices along UV and normal seams, and a
    split vertex is one vertex to the codec.

    Args:
        path: str. A file with one of ``MESH_SUFFIXES``.

    Returns:
        (vertices (V, 3) float32, faces (F, 3) int64): welded; unreferenced vertices are kept.

    Raises:
        LoadError (a ValueError): the file cannot be read, holds no triangles, or has NaN/Inf
            vertices.
    """
    try:
        m = _trimesh_load(path)
    except Exception as e:  # trimesh raises many types for broken files
        raise LoadError("unreadable", f"trimesh could not read {path}: {type(e).__name__}: {e}") from e
    faces = getattr(m, "faces", None)
    verts = getattr(m, "vertices", None)
    if faces is None or verts is None or len(faces) == 0 or len(verts) == 0:
        raise LoadError("empty", f"{path} contains no triangles")
    v = np.asarray(verts, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise LoadError("unreadable", f"{path}: faces have shape {tuple(f.shape)}, expected (F, 3)")
    if f.size and (int(f.min()) < 0 or int(f.max()) >= len(v)):
        worst = int(f.min()) if int(f.min()) < 0 else int(f.max())
        raise LoadError("unreadable", f"{path}: faces reference vertex {worst} but there are {len(v)} vertices")
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise LoadError("non-finite", f"{path}: vertices[{int(np.flatnonzero(bad)[0])}] is NaN or Inf "
                                      f"({int(bad.sum())} such vertices)")
    if np.abs(v).max() > np.finfo(np.float32).max:
        raise LoadError("non-finite", f"{path}: vertex coordinates overflow float32")
    v32 = v.astype(np.float32) + np.float32(0.0)        # -0.0 -> 0.0, so the weld sees one key
    uniq, inverse = np.unique(v32, axis=0, return_inverse=True)
    return np.ascontiguousarray(uniq, dtype=np.float32), inverse.reshape(-1)[f].astype(np.int64)


def load_mesh(path, weld: bool = True, normalize: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh (validated as :func:`read_welded`), optionally unwelded or normalised.

    Args:
        path: OBJ/PLY/STL/OFF/GLB/GLTF file (scenes are merged into one mesh).
        weld: merge vertices at identical float32 positions (UV/normal seams become one vertex).
        normalize: :func:`bdf_warp.normalize` (TRELLIS.2's: bounding box centred at 0, largest
            side scaled to 0.99999), the library's one mesh normalisation.

    Returns:
        (vertices (V, 3) float32, faces (F, 3) int64).

    Raises:
        LoadError (a ValueError): unreadable, empty, out-of-range faces, non-finite coordinates.
    """
    v, f = read_welded(str(path))
    if not weld:
        m = _trimesh_load(str(path))
        v, f = np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int64)
    if normalize:
        from .encoder import normalize as trellis_normalize
        lo, hi = v.min(axis=0), v.max(axis=0)
        if float((hi - lo).max()) == 0.0:
            raise LoadError("degenerate", f"{path}: the bounding box has zero extent")
        v = trellis_normalize(v)
    return v, f
