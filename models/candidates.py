"""``remesh``'s choice among several samples: the one closest to the input it was made from.

The flow's samples of one shape differ a lot from seed to seed: on the H100 outputs of val16 with seeds
0 and 1, the Hausdorff distance to the original differs by about 0.01 or more on 7 of 16 meshes (0.094
on Dart), and neither seed is the better one on most meshes (``benchmarks/results/models/remesh.md``). ``remesh`` has the input, and the (sampled, symmetric)
Hausdorff distance to it ranks the candidates almost as the distance to the hidden original does:
the dense DC mesh that ``model_eval`` gives as input lies within a voxel of the original. So with
``candidates=N`` it makes N samples (seeds ``seed`` .. ``seed + N - 1``) and keeps the one with the
smallest distance to the input.
"""
from __future__ import annotations

import numpy as np
import torch


def sample_surface_torch(vertices: torch.Tensor, faces: torch.Tensor, n: int, seed: int) -> np.ndarray:
    """(n, 3) float64 points uniform by area on a triangle mesh, drawn where the mesh is (a dense input
    stays on its device; only the n points come to the host). vertices (V, 3) float, faces (F, 3) int."""
    g = torch.Generator(device=vertices.device).manual_seed(int(seed))
    v = vertices.float()
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    area = torch.linalg.cross(b - a, c - a, dim=1).norm(dim=1)
    if len(faces) == 0 or not bool(area.sum() > 0):
        return np.zeros((0, 3))
    idx = torch.multinomial(area, n, replacement=True, generator=g)
    r1 = torch.rand(n, generator=g, device=v.device)
    r2 = torch.rand(n, generator=g, device=v.device)
    s = r1.sqrt()
    w = torch.stack([1 - s, s * (1 - r2), s * r2], 1)
    pts = w[:, :1] * a[idx] + w[:, 1:2] * b[idx] + w[:, 2:] * c[idx]
    return pts.double().cpu().numpy()


def hausdorff_to_input(mesh, vertices: torch.Tensor | None = None, faces: torch.Tensor | None = None,
                       n: int = 30000, seed: int = 0, input_points: np.ndarray | None = None) -> float:
    """The symmetric Hausdorff distance (in the input's units), estimated from n area-uniform samples
    a side, between a ``BDFMesh`` (its triangles and quads) and the input mesh (vertices (V, 3),
    faces (F, 3) tensors). inf for an empty mesh. ``input_points``: the input's samples
    (``sample_surface_torch(vertices, faces, n, seed)``) when the caller scores several meshes
    against one input: drawing them gathers every input face."""
    from scipy.spatial import cKDTree
    tris = mesh.all_triangles()
    if len(tris) == 0:
        return float("inf")
    pa = sample_surface_torch(vertices, faces, n, seed) if input_points is None else input_points
    pb = sample_surface_torch(mesh.vertices, tris.to(mesh.vertices.device), n, seed)
    if len(pa) == 0 or len(pb) == 0:
        return float("inf")
    da, _ = cKDTree(pb).query(pa)
    db, _ = cKDTree(pa).query(pb)
    return float(max(da.max(), db.max()))
