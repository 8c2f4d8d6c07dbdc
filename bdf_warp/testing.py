"""Small meshes and helpers for tests and examples (bundled CC0 meshes, synthetic solids)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

import os

#: ``../shared`` beside the repository, when present (benchmarks and optional tests use it);
#: ``BDF_WARP_SHARED`` overrides the location.
SHARED = Path(os.environ.get("BDF_WARP_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))


def devices() -> list[str]:
    """Devices to test on: "cpu" when Warp can compile CPU kernels (always, but for Warp
    installs without its CPU compiler, like the staged GPU payload), "cuda" when both torch and
    Warp see a GPU."""
    import warp as wp

    from ._wp import init_warp
    init_warp()
    out = ["cpu"] if cpu_jit_available() else []
    if torch.cuda.is_available() and wp.is_cuda_available():
        out.append("cuda")
    return out


def cpu_jit_available() -> bool:
    """Whether Warp can build CPU kernels here. ``wp.is_cpu_available()`` is True even when
    Warp's CPU compiler library (warp-clang) is missing, so look for that library itself."""
    import warp as wp

    from ._wp import init_warp
    init_warp()
    if not wp.is_cpu_available():
        return False
    runtime = getattr(getattr(getattr(wp, "_src", None), "context", None), "runtime", None)
    return runtime is None or getattr(runtime, "llvm", True) is not None


def load_bundled(name: str):
    """(vertices (V, 3) float32, faces (F, 3) int64) of a bundled CC0 mesh (see ``bdf_warp.assets``)."""
    import trimesh

    from . import assets as data
    m = trimesh.load(data.path(name), process=False, force="mesh")
    return np.asarray(m.vertices, dtype=np.float32), np.asarray(m.faces, dtype=np.int64)


def unit_cube(lo: float = 0.0, hi: float = 1.0):
    """Closed axis-aligned cube: 8 vertices (float32), 12 outward-oriented triangles (int64)."""
    v = np.array([[x, y, z] for x in (lo, hi) for y in (lo, hi) for z in (lo, hi)], dtype=np.float32)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], dtype=np.int64)
    return v, f


def tetrahedron():
    """Closed, outward-oriented tetrahedron inside the unit cube."""
    v = np.array([[0.1, 0.1, 0.1], [0.9, 0.2, 0.15], [0.3, 0.85, 0.2], [0.4, 0.35, 0.9]], dtype=np.float32)
    f = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]], dtype=np.int64)
    return v, f


def square_patch(n: int = 3, z: float = 0.43):
    """Open (n x n quads -> 2 n^2 triangles) square patch in the plane z, inside the unit cube."""
    t = np.linspace(0.12, 0.88, n + 1)
    v = np.array([[x, y, z] for y in t for x in t], dtype=np.float32)
    f = []
    for j in range(n):
        for i in range(n):
            a = j * (n + 1) + i
            f += [[a, a + 1, a + n + 2], [a, a + n + 2, a + n + 1]]
    return v, np.array(f, dtype=np.int64)


def crossing_sheets(n: int = 5):
    """Two tilted n x n-quad sheets (2 n^2 triangles each) that cross along a line, inside the unit cube.

    Their crossing puts 4 quads on many dual-graph sides, where only the quads' planes tell
    the two sheets apart (the BDF of both can be alike): the case ``nonmanifold_bend`` is for.
    """
    t = np.linspace(0.05, 0.95, n + 1)
    u, w = (x.ravel() for x in np.meshgrid(t, t, indexing="ij"))
    va = np.stack([u, w, 0.513 + 0.1 * (u - 0.5) + 0.05 * (w - 0.5)], 1)
    vb = np.stack([u, 0.521 - 0.1 * (u - 0.5) + 0.03 * (w - 0.5), w], 1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return (np.concatenate([va, vb]).astype(np.float32),
            np.concatenate([f, f + len(va)]).astype(np.int64))


def nonmanifold_fan():
    """Three triangles sharing one edge (a non-manifold edge)."""
    v = np.array([[0.2, 0.5, 0.2], [0.2, 0.5, 0.8], [0.85, 0.55, 0.5], [0.15, 0.9, 0.45], [0.3, 0.1, 0.55]],
                 dtype=np.float32)
    f = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]], dtype=np.int64)
    return v, f
