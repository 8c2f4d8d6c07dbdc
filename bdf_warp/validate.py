"""Input validation for the public API: clear ValueError/TypeError before any kernel launch."""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

MAX_RESOLUTION = (1 << 20) - 1   # edge keys ((i*R + j)*R + k)*3 + a must fit in int64
MIN_RESOLUTION = 2


def as_tensor(x: Any, name: str, device: torch.device | None) -> torch.Tensor:
    """Torch view of a tensor/ndarray (zero-copy where possible) on ``device``."""
    if isinstance(x, torch.Tensor):
        t = x.detach()
    elif isinstance(x, np.ndarray):
        if x.dtype == object:
            raise TypeError(f"{name} must be a numeric array, got dtype object")
        t = torch.from_numpy(np.ascontiguousarray(x))
    else:
        raise TypeError(f"{name} must be a torch.Tensor or numpy.ndarray, got {type(x).__name__}")
    if device is not None:
        t = t.to(device)
    return t


def check_vertices(v: torch.Tensor) -> None:
    check_vertices_shape(v)
    bad = ~torch.isfinite(v).all(dim=1)
    if bool(bad.any()):
        first = int(torch.nonzero(bad)[0, 0])
        raise ValueError(f"vertices[{first}] is not finite ({v[first].tolist()}); "
                         f"{int(bad.sum())} vertices contain NaN or Inf")
    if v.dtype == torch.float64:
        big = v.abs() > float(np.finfo(np.float32).max)
        if bool(big.any()):
            first = int(torch.nonzero(big.any(dim=1))[0, 0])
            raise ValueError(f"vertices[{first}] = {v[first].tolist()} overflows float32")


def check_mesh_tensors(v: torch.Tensor, f: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """``check_vertices`` and ``check_faces`` with one device read, and the float32 bounds of the
    vertices from the same read: ``(lo (3,), hi (3,))`` numpy float32.

    The shapes and dtypes are checked first (no read); the value checks (finite, float32 range,
    index range) are flags computed on the device and read back with the bounds. Only when a flag
    is set do the detailed checks run, for their error messages."""
    check_vertices_shape(v)
    check_faces_shape(f)
    v32 = v.float()
    flags = [~torch.isfinite(v).all(), (f < 0).any(), (f >= v.shape[0]).any()]
    if v.dtype == torch.float64:
        flags.append((v.abs() > float(np.finfo(np.float32).max)).any())
    head = torch.stack(flags).double()
    vals = torch.cat([head, v32.min(dim=0).values.double(), v32.max(dim=0).values.double()]).tolist()
    if any(vals[:len(flags)]):
        check_vertices(v)
        check_faces(f, v.shape[0])
    k = len(flags)
    return np.array(vals[k:k + 3], dtype=np.float32), np.array(vals[k + 3:k + 6], dtype=np.float32)


def check_vertices_shape(v: torch.Tensor) -> None:
    if v.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"vertices must be float32 or float64, got {v.dtype}")
    if v.dim() != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {tuple(v.shape)}")
    if v.shape[0] == 0:
        raise ValueError("the mesh is empty: vertices has 0 rows")


def check_faces_shape(f: torch.Tensor) -> None:
    if f.dtype not in (torch.int32, torch.int64):
        raise TypeError(f"faces must be int32 or int64, got {f.dtype}")
    if f.dim() != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3) (triangles), got {tuple(f.shape)}")
    if f.shape[0] == 0:
        raise ValueError("the mesh is empty: faces has 0 rows")


def check_faces(f: torch.Tensor, n_vertices: int) -> None:
    check_faces_shape(f)
    neg = f < 0
    if bool(neg.any()):
        row = int(torch.nonzero(neg.any(dim=1))[0, 0])
        raise ValueError(f"faces[{row}] = {f[row].tolist()} has a negative vertex index")
    over = f >= n_vertices
    if bool(over.any()):
        row = int(torch.nonzero(over.any(dim=1))[0, 0])
        raise ValueError(f"faces[{row}] references vertex {int(f[row].max())} "
                         f"but there are {n_vertices} vertices")


def check_resolution(resolution: Any) -> int:
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)):
        raise TypeError(f"resolution must be an int, got {type(resolution).__name__} ({resolution!r})")
    r = int(resolution)
    if r < MIN_RESOLUTION or r > MAX_RESOLUTION:
        raise ValueError(f"resolution must be in [{MIN_RESOLUTION}, {MAX_RESOLUTION}], got {r}")
    return r


def check_aabb(aabb: Any, lo_mesh: np.ndarray, hi_mesh: np.ndarray) -> torch.Tensor:
    """(2, 3) float32 CPU tensor; the cube must contain the mesh's bounding box."""
    if isinstance(aabb, torch.Tensor):
        a = aabb.detach().cpu().double().numpy()
    else:
        try:
            a = np.asarray(aabb, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise TypeError(f"aabb must be a (2, 3) array of numbers, got {aabb!r}") from e
    if a.shape != (2, 3):
        raise ValueError(f"aabb must have shape (2, 3) = [lo, hi], got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"aabb must be finite, got {a.tolist()}")
    if (a[1] <= a[0]).any():
        raise ValueError(f"aabb must have hi > lo on every axis, got lo={a[0].tolist()} hi={a[1].tolist()}")
    a32 = a.astype(np.float32)
    outside = (lo_mesh < a32[0]) | (hi_mesh > a32[1])
    if outside.any():
        axis = "xyz"[int(np.nonzero(outside)[0][0])]
        raise ValueError(f"aabb {a32.tolist()} does not contain the mesh (bounding box "
                         f"{lo_mesh.tolist()} .. {hi_mesh.tolist()}, first outside on {axis})")
    return torch.from_numpy(a32)
