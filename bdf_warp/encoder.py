"""Encode orchestration: mesh tensors -> BDFGrid, stage by stage (docs/encoding.md).

    validate -> frame (float32 shift, as TRELLIS.2) -> crossings (kernels.intersect)
      -> edges + voxels (kernels.hermite) -> vertex peaks (kernels.peaks)
      -> QEF dual vertices (kernels.qef) -> split weights (kernels.split)

Torch owns every output buffer; Warp kernels write into zero-copy views on torch's current
stream, so CUDA inputs never visit the host (only a handful of scalar sizes do).
"""
from __future__ import annotations

import os
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
import warp as wp

from . import validate as V
from ._wp import init_warp, on_device, release_pool, wa
from .grid import BDFGrid, GridBatch
from .kernels import hermite as K_hermite
from .kernels import intersect as K_intersect
from .kernels import intersect_bvh as K_bvh
from .kernels import peaks as K_peaks
from .kernels.launch import launch
from .kernels.primitives import scan_with_total
from .kernels import qef as K_qef
from .kernels import sparse_hash as K_hash
from .kernels import split as K_split

# Conservative budget: crossing records + sort scratch + voxel keys. Measured on the Stanford bunny
# at 1024^3 (CPU, 3.58M crossings): peak +0.89 GiB against an estimate of 2.26 GiB.
BYTES_PER_CROSSING = 300
BYTES_PER_FACE = 96
BYTES_PER_VERTEX = 48
SPLIT_TIE_VOXELS = 1e-4      # |d02 - d13| below this: no diagonal preference (docs/encoding.md §6)
SPLIT_QUERY_VOXELS = 1.8     # diagonal midpoints lie in the 2x2x1 voxels of the edge: <= sqrt(3) voxels from its crossing


class InsufficientMemoryError(ValueError):
    """The encode would not fit in the device's free memory; the message gives the estimate."""


def normalize(vertices: Any) -> Any:
    """TRELLIS.2's normalisation: ``(v - bbox_centre) * 0.99999 / max_extent``, in float32.

    Args:
        vertices: Tensor or ndarray (V, 3) float. Same type and device are returned, float32.

    Returns:
        Normalised vertices (V, 3) float32, inside ``[-0.5, 0.5]^3``; pair them with
        ``aabb = [[-0.5]*3, [0.5]*3]`` to reproduce TRELLIS.2's grids exactly.
    """
    is_numpy = isinstance(vertices, np.ndarray)
    v = V.as_tensor(vertices, "vertices", None).float()
    V.check_vertices(v)
    lo = v.min(dim=0).values
    hi = v.max(dim=0).values
    centre = (lo + hi) / 2
    extent = (hi - lo).max()
    if float(extent) == 0.0:
        raise ValueError("cannot normalise a mesh whose bounding box has zero extent")
    out = (v - centre) * 0.99999 / extent
    return out.cpu().numpy() if is_numpy else out


#: Margin of the default aabb, in voxels per side. A whole number would put the mesh's extreme
#: faces on lattice planes: every axis-aligned box or CAD part then has faces lying in the
#: lattice and corners on lattice points, whose crossings are all degenerate (khronos_BoxTextured
#: at 512: 8 of 8 vertices lost, vertex F-score 0; with 1.5 none lost, F@1 1.0). Half a voxel
#: off puts them on voxel-centre planes. Over the 23 low/mid meshes at 512 the change from 1 to
#: 1.5 moved mean face recall 0.753 -> 0.759 and F@1 0.931 -> 0.976 on exact fields; at noise
#: 0.05 recall 0.502 -> 0.494 (per-mesh changes both ways: the lattice phase moved).
DEFAULT_PAD_VOXELS = 1.5


def default_aabb(lo: np.ndarray, hi: np.ndarray, resolution: int) -> np.ndarray:
    """Smallest cube around [lo, hi], centred, grown by ``DEFAULT_PAD_VOXELS`` voxels on each side."""
    extent = float((hi - lo).max())
    if extent <= 0.0:
        extent = 1.0
    pad = 2 * DEFAULT_PAD_VOXELS
    side = extent * resolution / (resolution - pad) if resolution > pad + 1 else extent * 3.0
    centre = (lo.astype(np.float64) + hi.astype(np.float64)) / 2
    return np.stack([centre - side / 2, centre + side / 2]).astype(np.float32)


def estimate_crossings(v: torch.Tensor, f: torch.Tensor, h: float) -> float:
    """Expected number of lattice-line crossings: projected face areas / h^2, plus row ends."""
    p = v.double()[f.long()]
    cross = torch.linalg.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    area_proj = 0.5 * cross.abs().sum()
    span = (p.max(dim=1).values - p.min(dim=1).values).sum()
    area, length = torch.stack([area_proj, span]).tolist()          # one device read
    return area / (h * h) + 3.0 * length / h + 3.0 * f.shape[0]


def available_bytes(device: torch.device) -> int:
    """Free memory on ``device`` (CUDA: driver free; CPU: MemAvailable)."""
    if device.type == "cuda":
        free, _total = torch.cuda.mem_get_info(device)
        return int(free)
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))


def free_bytes_for(device: torch.device, need: int) -> int:
    """Free bytes on ``device``; on CUDA, when short of ``need``, first hands torch's cached blocks
    and the blocks Warp's memory pool keeps back to the driver.

    The driver counts both as taken: torch's caching allocator holds blocks it does not use (a
    training step before the call leaves many of them), which Warp's allocations cannot use, and
    Warp's pool keeps up to ``_wp.POOL_KEEP_BYTES`` of freed blocks, which torch cannot use and
    which a read of the driver's free memory does not show as free.
    """
    have = available_bytes(device)
    if need > have and device.type == "cuda":
        if torch.cuda.memory_reserved(device) > 0:
            torch.cuda.empty_cache()
        release_pool(device)
        have = available_bytes(device)
    return have


def estimate_encode_bytes(v: torch.Tensor, f: torch.Tensor, resolution: int, h: float) -> int:
    """Peak bytes the encoder will allocate on the device for this mesh and resolution."""
    c = estimate_crossings(v, f, h)
    return int(c * BYTES_PER_CROSSING + f.shape[0] * BYTES_PER_FACE + v.shape[0] * BYTES_PER_VERTEX)


class _Timer:
    """Per-stage wall time with device sync; a no-op unless a dict is given."""

    def __init__(self, out: dict | None, device: torch.device):
        self.out = out
        self.device = device

    @contextmanager
    def __call__(self, name: str):
        if self.out is None:
            yield
            return
        self._sync()
        t0 = time.perf_counter()
        yield
        self._sync()
        self.out[name] = self.out.get(name, 0.0) + time.perf_counter() - t0

    def _sync(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        else:
            wp.synchronize_device("cpu")


def encode(vertices: Any, faces: Any, resolution: int = 512, aabb: Any = None, device: Any = None, *,
           face_weight: float = 1.0, boundary_weight: float = 0.2, regularization_weight: float = 1e-2,
           split_rounds: int = 8, method: str = "scan", timings: dict | None = None,
           materials: Any = None) -> BDFGrid:
    """Encode a triangle mesh as a sparse BDF voxel grid (TRELLIS.2 O-Voxel layout + BDF).

    Args:
        vertices: Tensor or ndarray (V, 3) float32/float64. Torch tensors are read in place on
            their device (no host round trip on CUDA).
        faces: Tensor or ndarray (F, 3) int32/int64, indices into ``vertices``.
        resolution: int R in [2, 1048575]: the grid has R^3 voxels.
        aabb: None (the smallest cube around the mesh, centred, grown by 1.5 voxels per side) or
            (2, 3) ``[lo, hi]``; it must contain the mesh. ``grid.aabb`` records the cube used.
        device: Optional torch device to run on; defaults to the device of ``vertices``
            (numpy input runs on the CPU).
        face_weight, boundary_weight, regularization_weight: QEF weights (TRELLIS.2's data
            toolkit values by default).
        split_rounds: voting rounds for the split weights (0 disables: all weights 1).
        method: ``"scan"`` (row-split triangle scan, the default: faster, see benchmarks) or
            ``"bvh"`` (one thread per lattice line, candidates from a ``wp.Mesh`` BVH). Both
            apply the same exact test and give identical grids.
        timings: optional dict that receives per-stage seconds (with device syncs).
        materials: optional textured mesh in the same coordinates (a path, trimesh object or
            ``bdf_warp.materials.MaterialSource``): ``grid.material`` gets its (N, 6) PBR
            attributes (``bdf_warp.encode_materials``).

    Returns:
        BDFGrid on the chosen device: coords (N, 3) int32 sorted lexicographically, dual (N, 3)
        float32, intersected (N, 3) bool, bdf (N, 3) float32, split (N, 1) float32, and a
        ``report`` dict: faces, vertices, welded_vertices, degenerate_faces, crossings, edges,
        multi_crossed_edges, voxels, lost_vertices, shared_peaks, unused_vertices,
        boundary_segments, split_agreement.

    Raises:
        TypeError / ValueError: bad input, naming the problem and the offending index.
        InsufficientMemoryError: the estimated memory exceeds what the device has free.
    """
    if method not in ("scan", "bvh"):
        raise ValueError(f"method must be 'scan' or 'bvh', got {method!r}")
    v32, f32, R, box, h32, device = _prepare(vertices, faces, resolution, aabb, device)
    need = estimate_encode_bytes(v32, f32, R, float(h32.min()))
    have = free_bytes_for(device, need)
    if need > have:
        raise InsufficientMemoryError(
            f"encoding {f32.shape[0]} faces at resolution {R} needs about {need / 2**30:.2f} GiB on "
            f"{device} but only {have / 2**30:.2f} GiB is free; lower the resolution or split the mesh")
    timer = _Timer(timings, device)
    pk = _Packed.one(v32, f32, R, box, h32, device)
    with on_device(device):
        out = _encode_packed(pk, timer, face_weight, boundary_weight, regularization_weight, split_rounds, method)
    grid = BDFGrid(coords=out.coords, dual=out.dual, intersected=out.intersected, bdf=out.bdf,
                   split=out.split, resolution=R, aabb=box.clone(), report=out.reports[0])
    if materials is not None:
        from .materials import encode_materials
        grid.material = encode_materials(materials, grid)
    return grid


def encode_batch(meshes: Sequence, resolution: int = 512, aabb: Any = None, device: Any = None, *,
                 face_weight: float = 1.0, boundary_weight: float = 0.2, regularization_weight: float = 1e-2,
                 split_rounds: int = 8, timings: dict | None = None) -> GridBatch:
    """Encode several meshes with one set of kernel launches (no Python loop over meshes).

    Each sample's grid is bit-identical to ``encode`` of that mesh alone, with the same
    arguments: the meshes share one lattice (mesh m's x offset by m*R), so every sort and
    scan runs once for the batch and orders the results mesh by mesh. The only per-mesh host
    work is validation and one BVH build per mesh (``wp.Mesh``).

    Args:
        meshes: non-empty sequence of ``(vertices (V_b, 3) float, faces (F_b, 3) int)`` pairs,
            tensors or ndarrays, as ``encode`` takes them.
        resolution: int R shared by every grid.
        aabb: None (each mesh its default cube, as ``encode``), one (2, 3) cube for all, or
            (B, 2, 3) / a list of B cubes (None entries allowed).
        device: torch device; defaults to the device of the first mesh's vertices.
        face_weight, boundary_weight, regularization_weight, split_rounds: as ``encode``.
        timings: optional dict that receives per-stage seconds summed over chunks.

    Returns:
        GridBatch: coords (N, 4) int32 ``[b, i, j, k]`` and the per-voxel fields, ``offsets``
        (B+1,), ``aabbs`` (B, 2, 3), one report per sample and a batch ``report``. A batch whose
        estimated memory exceeds the device's free memory (or whose B*R exceeds the 21-bit
        key axis) runs as several chunks, each one set of launches; ``report["chunks"]``
        and ``report["split_reason"]`` say so.

    Raises:
        TypeError / ValueError: bad input, naming the sample (``meshes[3]: ...``); nothing is
            encoded then.
        InsufficientMemoryError: one mesh alone does not fit in free memory.
    """
    if isinstance(meshes, (str, bytes)) or not isinstance(meshes, Sequence):
        raise TypeError(f"meshes must be a list of (vertices, faces) pairs, got {type(meshes).__name__}")
    if len(meshes) == 0:
        raise ValueError("encode_batch got an empty list of meshes")
    R = V.check_resolution(resolution)
    boxes = _batch_aabbs(aabb, len(meshes))
    if device is None:
        first = meshes[0][0] if isinstance(meshes[0], (tuple, list)) and len(meshes[0]) == 2 else None
        device = first.device if isinstance(first, torch.Tensor) else torch.device("cpu")
    prepared, needs = [], []
    for b, item in enumerate(meshes):
        try:
            if not isinstance(item, (tuple, list)) or len(item) != 2:
                raise TypeError(f"expected a (vertices, faces) pair, got {type(item).__name__}")
            v32, f32, _R, box, h32, dev = _prepare(item[0], item[1], R, boxes[b], device)
        except (TypeError, ValueError) as e:
            raise type(e)(f"meshes[{b}]: {e}") from e
        prepared.append((v32, f32, box, h32))
        needs.append(estimate_encode_bytes(v32, f32, R, float(h32.min())))
    device = dev
    have = free_bytes_for(device, sum(needs))
    chunks, reason = _chunks(needs, have, AXIS_LIMIT // R, device, R)
    timer = _Timer(timings, device)
    parts = []
    with on_device(device):
        for lo, hi in chunks:
            pk = _Packed.many(prepared[lo:hi], R, device)
            parts.append(_encode_packed(pk, timer, face_weight, boundary_weight, regularization_weight,
                                        split_rounds))
    batch = [(p.mesh if p.mesh is not None else torch.zeros_like(p.coords[:, 0])) + lo
             for (lo, _hi), p in zip(chunks, parts)]
    coords = torch.cat([torch.cat(batch)[:, None]] + [torch.cat([p.coords for p in parts])], dim=1)
    fields = [torch.cat([getattr(p, f) for p in parts]) if len(parts) > 1 else getattr(parts[0], f)
              for f in ("dual", "intersected", "bdf", "split")]
    counts = [n for p in parts for n in p.counts]
    offsets = torch.zeros(len(meshes) + 1, dtype=torch.int64)
    offsets[1:] = torch.tensor(counts, dtype=torch.int64).cumsum(0)
    report = {"meshes": len(meshes), "chunks": len(chunks), "path": "eager", "estimated_bytes": int(sum(needs))}
    if reason:
        report["split_reason"] = reason
    return GridBatch(coords, *fields, offsets=offsets, resolution=R,
                     aabbs=torch.stack([p[2] for p in prepared]), reports=[r for p in parts for r in p.reports],
                     report=report)


#: Meshes of one launch set share the packed key's 21-bit x axis: B * R must stay below this.
AXIS_LIMIT = K_hash.AXIS_MASK


def _batch_aabbs(aabb: Any, n: int) -> list:
    """One aabb (or None) per mesh from encode_batch's ``aabb`` argument."""
    if aabb is None:
        return [None] * n
    if isinstance(aabb, (list, tuple)) and len(aabb) == n and all(
            a is None or np.asarray(a if not isinstance(a, torch.Tensor) else a.cpu()).shape == (2, 3) for a in aabb):
        return list(aabb)
    arr = aabb.detach().cpu().numpy() if isinstance(aabb, torch.Tensor) else np.asarray(aabb, dtype=np.float64)
    if arr.shape == (2, 3):
        return [arr] * n
    if arr.shape == (n, 2, 3):
        return [arr[b] for b in range(n)]
    raise ValueError(f"aabb must be None, (2, 3) or ({n}, 2, 3) for {n} meshes, got shape {arr.shape}")


def _chunks(needs: list, have: int, max_meshes: int, device: torch.device, R: int) -> tuple[list, str]:
    """Consecutive [lo, hi) runs of meshes whose summed estimate fits ``have`` bytes."""
    for b, need in enumerate(needs):
        if need > have:
            raise InsufficientMemoryError(
                f"meshes[{b}] alone needs about {need / 2**30:.2f} GiB at resolution {R} on {device} but "
                f"only {have / 2**30:.2f} GiB is free; lower the resolution or split the mesh")
    out, lo, total = [], 0, 0
    reasons = set()
    for b, need in enumerate(needs):
        full_mem = total + need > have
        full_axis = b - lo >= max_meshes
        if b > lo and (full_mem or full_axis):
            reasons.add("memory" if full_mem else "key axis")
            out.append((lo, b))
            lo, total = b, 0
        total += need
    out.append((lo, len(needs)))
    reason = ""
    if len(out) > 1:
        reason = (f"split into {len(out)} chunks ({' and '.join(sorted(reasons))}: "
                  f"{sum(needs) / 2**30:.2f} GiB estimated, {have / 2**30:.2f} GiB free, at most {max_meshes} "
                  f"meshes of R={R} per chunk)")
    return out, reason


def _prepare(vertices, faces, resolution, aabb, device):
    """Validate and move inputs: (v32 (V,3) f32, f32 (F,3) i32, R, aabb (2,3) CPU f32, h (3,) f32, device)."""
    if device is None:
        device = vertices.device if isinstance(vertices, torch.Tensor) else torch.device("cpu")
    device = torch.device(device)
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", torch.cuda.current_device())
    v_in = V.as_tensor(vertices, "vertices", device)
    f_in = V.as_tensor(faces, "faces", device)
    lo_mesh, hi_mesh = V.check_mesh_tensors(v_in, f_in)      # the checks and the bounds: one device read
    R = V.check_resolution(resolution)
    v32 = v_in.float().contiguous()
    f32 = f_in.int().contiguous()
    if aabb is None:
        aabb = default_aabb(lo_mesh, hi_mesh, R)
    box = V.check_aabb(aabb, lo_mesh, hi_mesh)
    h32 = (box[1] - box[0]) / R                      # float32, as TRELLIS.2
    init_warp()
    return v32, f32, R, box, h32, device


@dataclass
class _Packed:
    """Meshes packed for one set of launches: mesh m owns vertex rows ``v_offsets[m]:v_offsets[m+1]``
    and face rows ``f_offsets[m]:f_offsets[m+1]``; ``faces`` index the packed vertices and
    ``local_faces`` the mesh's own (the per-mesh BVHs are built from those)."""

    vertices: torch.Tensor          # (V, 3) float32
    faces: torch.Tensor             # (F, 3) int32, packed vertex ids
    local_faces: torch.Tensor       # (F, 3) int32, each mesh's own vertex ids
    vertex_mesh: torch.Tensor       # (V,) int64
    face_mesh: torch.Tensor         # (F,) int32
    v_offsets: list                 # B+1 host ints
    f_offsets: list                 # B+1 host ints
    boxes: torch.Tensor             # (B, 2, 3) float32, CPU
    h32: torch.Tensor               # (B, 3) float32, CPU: voxel size of each mesh's grid
    resolution: int
    device: torch.device

    @property
    def size(self) -> int:
        return len(self.v_offsets) - 1

    @staticmethod
    def one(v32, f32, R, box, h32, device) -> "_Packed":
        nv, nf = int(v32.shape[0]), int(f32.shape[0])
        return _Packed(v32, f32, f32, torch.zeros(nv, dtype=torch.int64, device=device),
                       torch.zeros(nf, dtype=torch.int32, device=device), [0, nv], [0, nf], box[None], h32[None],
                       R, device)

    @staticmethod
    def many(prepared: list, R: int, device: torch.device) -> "_Packed":
        """Pack ``[(v32, f32, box, h32), ...]`` (each from :func:`_prepare`)."""
        if len(prepared) == 1:
            v32, f32, box, h32 = prepared[0]
            return _Packed.one(v32, f32, R, box, h32, device)
        nv = [int(p[0].shape[0]) for p in prepared]
        nf = [int(p[1].shape[0]) for p in prepared]
        v_off = [0] + np.cumsum(nv).tolist()
        f_off = [0] + np.cumsum(nf).tolist()
        ids = torch.arange(len(prepared), device=device)
        vertex_mesh = torch.repeat_interleave(ids, torch.tensor(nv, device=device))
        face_mesh = torch.repeat_interleave(ids.int(), torch.tensor(nf, device=device))
        local = torch.cat([p[1] for p in prepared])
        shift = torch.tensor(v_off[:-1], dtype=torch.int32, device=device)[face_mesh.long()]
        return _Packed(torch.cat([p[0] for p in prepared]), (local + shift[:, None]).contiguous(), local.contiguous(),
                       vertex_mesh, face_mesh.contiguous(), v_off, f_off,
                       torch.stack([p[2] for p in prepared]), torch.stack([p[3] for p in prepared]), R, device)


@dataclass
class _PackedGrids:
    """Encoder output over a pack, per-voxel tensors in batch order: ``coords`` (N, 3) int32 in each
    mesh's own lattice and ``mesh`` (N,) int32, the voxel's mesh (None for a pack of one)."""

    coords: torch.Tensor
    mesh: torch.Tensor | None
    dual: torch.Tensor
    intersected: torch.Tensor
    bdf: torch.Tensor
    split: torch.Tensor
    counts: list            # voxels per mesh (host ints)
    reports: list           # one report dict per mesh


def _run_bounds(sorted_values: torch.Tensor, starts) -> torch.Tensor:
    """(B+1,) int64 row bounds of the B runs of a non-decreasing array, run m holding the values
    from ``starts[m]`` on (the packed arrays are ordered mesh by mesh, so no pass over them)."""
    first = torch.searchsorted(sorted_values.contiguous(),
                               torch.as_tensor(starts, dtype=sorted_values.dtype, device=sorted_values.device))
    return torch.cat([first, first.new_tensor([sorted_values.numel()])])


def _run_sums(values: torch.Tensor, bounds: torch.Tensor) -> torch.Tensor:
    """(B,) int64 sums of ``values`` over the runs ``bounds`` (:func:`_run_bounds`)."""
    cs = torch.zeros(values.numel() + 1, dtype=torch.int64, device=values.device)
    cs[1:] = torch.cumsum(values.reshape(-1).long(), 0)
    return cs[bounds[1:]] - cs[bounds[:-1]]


def _encode_packed(pk: _Packed, timer: "_Timer", face_weight: float, boundary_weight: float,
                   regularization_weight: float, split_rounds: int, method: str = "scan") -> _PackedGrids:
    """The encoder's stages over every mesh of ``pk`` at once (one set of launches).

    Meshes share one lattice along x (mesh m's voxel (i, j, k) is keyed as (m*R + i, j, k)), so
    one sort orders every mesh's edges and voxels, mesh by mesh, each in its own single-mesh
    order: the result of each mesh is bit-identical to encoding it alone. Per-mesh voxel sizes
    and BVHs are read from small arrays indexed by mesh.
    """
    device, R, B = pk.device, pk.resolution, pk.size
    v32, f32 = pk.vertices, pk.faces
    wdev = wa(v32).device
    n_faces = int(f32.shape[0])
    hs = wa(pk.h32.double().to(device).contiguous(), dtype=wp.vec3d)
    face_mesh_w = wa(pk.face_mesh)
    with timer("frame"):
        lo = pk.boxes[:, 0].to(device)
        q = (v32 - (lo[0] if B == 1 else lo[pk.vertex_mesh])).contiguous()   # float32 shift, as TRELLIS.2
        points = wa(q, dtype=wp.vec3f)
        faces_w = wa(f32)
        # weld by exact float32 position within each mesh: UV/normal seams are one vertex to the codec
        if B == 1:
            _uniq, weld = torch.unique(v32, dim=0, return_inverse=True)
            weld_mesh = torch.zeros(int(_uniq.shape[0]), dtype=torch.int32, device=device)
        else:
            rows = torch.cat([pk.vertex_mesh[:, None].float(), v32], dim=1)   # mesh id first: sorts mesh by mesh
            _uniq, weld = torch.unique(rows, dim=0, return_inverse=True)
            weld_mesh = _uniq[:, 0].int().contiguous()
        n_welded = int(_uniq.shape[0])
        weld = weld.int().contiguous()

    # -- crossings -----------------------------------------------------------------------
    with timer("intersect"):
        if method == "bvh":
            cr = _crossings_bvh(q, points, faces_w, face_mesh_w, hs, pk.h32[0], R, n_faces, device)
        else:
            cr = _crossings(points, faces_w, face_mesh_w, hs, R, n_faces, device)
    degenerate = cr["degenerate"]
    n_cross = int(cr["face"].shape[0])
    cr_face, cr_axis, cr_voxel, cr_point, cr_bdf = cr["face"], cr["axis"], cr["voxel"], cr["point"], cr["bdf"]
    cr_key = torch.empty(2 * max(n_cross, 1), dtype=torch.int64, device=device)
    cr_key[:n_cross] = cr["edge_key"]

    used = _used_welded(f32, degenerate, weld, n_welded)
    f_bounds = torch.tensor(pk.f_offsets, dtype=torch.int64, device=device)
    w_bounds = _run_bounds(weld_mesh, list(range(B)))
    base = torch.stack([
        f_bounds.diff(), torch.tensor(pk.v_offsets, dtype=torch.int64, device=device).diff(), w_bounds.diff(),
        _run_sums(degenerate, f_bounds), _run_bounds(cr_face, pk.f_offsets[:-1]).diff(),   # crossings come face by face
        _run_sums(used, w_bounds)])
    if n_cross == 0:
        rows = base.tolist()
        reports = [{"faces": rows[0][m], "vertices": rows[1][m], "welded_vertices": rows[2][m],
                    "degenerate_faces": rows[3][m], "crossings": 0, "edges": 0, "multi_crossed_edges": 0,
                    "voxels": 0, "lost_vertices": rows[5][m], "shared_peaks": 0,
                    "unused_vertices": rows[2][m] - rows[5][m], "boundary_segments": 0, "split_agreement": 1.0}
                   for m in range(B)]
        e = _empty_grid(R, pk.boxes[0], device)
        return _PackedGrids(e.coords, None if B == 1 else e.coords[:, 0], e.dual, e.intersected, e.bdf, e.split,
                            [0] * B, reports)

    # -- edges and voxels ----------------------------------------------------------------
    with timer("hermite"):
        order = torch.arange(2 * n_cross, dtype=torch.int32, device=device)
        key_bits = int(np.ceil(np.log2(3.0 * R ** 3 * B + 1)))
        K_hash.sort_pairs(wa(cr_key), wa(order), n_cross, key_bits)
        edge_keys, edge_run, n_edges = K_hash.unique_sorted(wa(cr_key), n_cross)
        edge_kept = torch.empty(n_edges, dtype=torch.int32, device=device)
        edge_multi = torch.empty(n_edges, dtype=torch.int32, device=device)
        cr_edge = torch.empty(n_cross, dtype=torch.int32, device=device)
        launch(K_hermite.hermite_pick_kernel, n_edges,
               [edge_run, wa(order), wa(cr_bdf), wa(cr_face), wa(edge_kept), wa(edge_multi), wa(cr_edge)])
        # the four voxels of every edge's quad; values 4*edge + d survive the sort, so each
        # voxel's run lists the quads it belongs to (used by QEF and split, no lookups)
        vkeys = torch.empty(8 * n_edges, dtype=torch.int64, device=device)
        launch(K_hermite.hermite_voxel_keys_kernel, n_edges,
               [wa(edge_kept), wa(cr_voxel, wp.vec3i), wa(cr_axis), R, wa(vkeys)])
        entries = torch.arange(8 * n_edges, dtype=torch.int32, device=device)
        K_hash.sort_pairs(wa(vkeys), wa(entries), 4 * n_edges, int(np.ceil(np.log2(float(R) ** 3 * B + 1))))
        linear_keys, voxel_run, n_vox = K_hash.unique_sorted(wa(vkeys), 4 * n_edges)
        del vkeys
        voxel_keys = wp.empty(n_vox, dtype=wp.int64, device=wdev)
        launch(K_hermite.hermite_pack_keys_kernel, n_vox, [linear_keys, R, voxel_keys])
        del linear_keys
        coords = torch.empty((n_vox, 3), dtype=torch.int32, device=device)
        launch(K_hash.sparse_coords_from_keys_kernel, n_vox, [voxel_keys, wa(coords)])
        quads = torch.empty((n_edges, 4), dtype=torch.int32, device=device)
        launch(K_hermite.hermite_voxel_runs_kernel, n_vox, [voxel_run, wa(entries), wa(quads)])
        intersected = torch.zeros((n_vox, 3), dtype=torch.bool, device=device)
        bdf = torch.zeros((n_vox, 3), dtype=torch.float32, device=device)
        edge_voxel = torch.empty(n_edges, dtype=torch.int32, device=device)
        edge_axis = torch.empty(n_edges, dtype=torch.int32, device=device)
        launch(K_hermite.hermite_write_edges_kernel, n_edges,
               [wa(edge_kept), wa(cr_axis), wa(cr_bdf), wa(quads), wa(intersected), wa(bdf), wa(edge_voxel),
                wa(edge_axis)])

    # -- vertex peaks ----------------------------------------------------------------------
    with timer("peaks"):
        best = torch.full((n_welded,), K_peaks.NO_PEAK, dtype=torch.int64, device=device)
        inv_voxel = torch.tensor([1.0 / float(h.max()) for h in pk.h32], dtype=torch.float64, device=device)
        launch(K_peaks.peaks_candidates_kernel, n_cross,
               [wa(cr_face), wa(cr_point, wp.vec3d), wa(cr_edge), faces_w, points, wa(weld), face_mesh_w,
                wa(inv_voxel), wa(best)])
        votes = torch.zeros(n_edges, dtype=torch.int32, device=device)
        launch(K_peaks.peaks_count_kernel, n_welded, [wa(best), wa(votes)])
        counts = torch.zeros((B, 3), dtype=torch.int32, device=device)
        launch(K_peaks.peaks_write_kernel, n_welded,
               [wa(best), wa(votes), wa(edge_voxel), wa(edge_axis), wa(used), wa(weld_mesh), wa(bdf), wa(counts)])

    # -- QEF dual vertices -------------------------------------------------------------------
    with timer("qef"):
        # one BVH per mesh, over its own faces: the face term then sums in the single-mesh order
        bvhs = _mesh_bvhs(pk, points)
        bvh_ids = wp.array([m.id for m in bvhs], dtype=wp.uint64, device=wdev)
        face_offset = torch.tensor(pk.f_offsets[:-1], dtype=torch.int32, device=device)
        seg_a, seg_b, seg_v = _boundary_segments(q, f32)
        seg_mesh = pk.vertex_mesh[seg_v].int().contiguous()
        n_seg = int(seg_a.shape[0])
        rec_voxel = torch.empty(0, dtype=torch.int32, device=device)
        rec_seg = torch.empty(0, dtype=torch.int32, device=device)
        n_rec = 0
        if boundary_weight > 0 and n_seg:
            seg_counts = torch.empty(n_seg, dtype=torch.int32, device=device)
            launch(K_qef.qef_boundary_count_kernel, n_seg,
                   [wa(seg_a, wp.vec3d), wa(seg_b, wp.vec3d), wa(seg_mesh), hs, wa(seg_counts)])
            seg_offsets = torch.zeros(n_seg + 1, dtype=torch.int32, device=device)
            n_rec = scan_with_total(wa(seg_counts), wa(seg_offsets))
            rec_voxel = torch.empty(2 * max(n_rec, 1), dtype=torch.int32, device=device)
            rec_seg = torch.empty(2 * max(n_rec, 1), dtype=torch.int32, device=device)
            if n_rec:
                launch(K_qef.qef_boundary_write_kernel, n_rec,
                       [wa(seg_a, wp.vec3d), wa(seg_b, wp.vec3d), wa(seg_mesh), hs, voxel_keys, n_vox, R,
                        wa(seg_offsets), n_seg, wa(rec_voxel), wa(rec_seg)])
                # stable sort by voxel: each voxel's boundary records in segment order (-1 first)
                K_hash.sort_pairs(wa(rec_voxel), wa(rec_seg), n_rec, 32)
        planes = wp.empty(max(n_faces, 1), dtype=wp.vec4d, device=wdev)
        launch(K_qef.qef_face_planes_kernel, n_faces, [points, faces_w, planes])
        dual = torch.empty((n_vox, 3), dtype=torch.float32, device=device)
        launch(K_qef.qef_solve_kernel, n_vox,
               [voxel_keys, n_vox, R, hs, voxel_run, wa(entries), edge_run, wa(order), wa(cr_face),
                wa(cr_point, wp.vec3d), points, faces_w, wa(degenerate), planes, bvh_ids, wa(face_offset),
                wa(rec_voxel), wa(rec_seg), n_rec, wa(seg_a, wp.vec3d), wa(seg_b, wp.vec3d),
                float(face_weight), float(boundary_weight), float(regularization_weight), wa(dual)])

    # -- split weights ---------------------------------------------------------------------
    with timer("split"):
        split = torch.ones((n_vox, 1), dtype=torch.float32, device=device)
        agree = torch.zeros(B, dtype=torch.int32, device=device)
        if split_rounds > 0:
            pref = torch.empty(n_edges, dtype=torch.int32, device=device)
            hmax = pk.h32.max(dim=1).values.double()
            launch(K_split.split_preference_kernel, n_edges,
                   [wa(quads, wp.vec4i), wa(coords), wa(dual), R, wa(pk.h32.to(device).contiguous(), wp.vec3f),
                    bvh_ids, wa((SPLIT_QUERY_VOXELS * hmax).float().to(device)),
                    wa((SPLIT_TIE_VOXELS * hmax).float().to(device)), wa(pref)])
            nvotes = torch.zeros(n_vox, dtype=torch.int32, device=device)
            for _ in range(split_rounds):
                nxt = nvotes.clone()
                launch(K_split.split_vote_kernel, n_edges, [wa(quads, wp.vec4i), wa(pref), wa(nvotes), wa(nxt)])
                nvotes = nxt
            launch(K_split.split_agreement_kernel, n_edges,
                   [wa(quads, wp.vec4i), wa(pref), wa(nvotes), wa(coords), R, wa(agree)])
            launch(K_split.split_write_kernel, n_vox, [wa(nvotes), wa(split)])
        del bvhs

    # -- reports: one host read for every mesh's counts ------------------------------------
    e_bounds = _run_bounds(wp.to_torch(edge_keys), [3 * R ** 3 * m for m in range(B)])
    rows = torch.cat([base, torch.stack([
        e_bounds.diff(), _run_sums(edge_multi, e_bounds), _run_bounds(coords[:, 0], [R * m for m in range(B)]).diff(),
        _run_bounds(seg_v, pk.v_offsets[:-1]).diff(), agree.long()]), counts.long().T]).tolist()
    reports = []
    for m in range(B):
        faces_m, verts_m, welded_m, degen_m, cross_m, _used_m, edges_m, multi_m, vox_m, seg_m, agree_m = \
            (rows[k][m] for k in range(11))
        lost, shared, unused_v = rows[11][m], rows[12][m], rows[13][m]
        rep = {"faces": faces_m, "vertices": verts_m, "welded_vertices": welded_m, "degenerate_faces": degen_m,
               "crossings": cross_m}
        if cross_m == 0:        # as the single-mesh early exit reports it
            rep.update(edges=0, multi_crossed_edges=0, voxels=0, lost_vertices=lost, shared_peaks=0,
                       unused_vertices=unused_v, boundary_segments=0, split_agreement=1.0)
        else:
            agreement = float(agree_m) / edges_m if split_rounds > 0 else 1.0
            rep.update(edges=edges_m, multi_crossed_edges=multi_m, voxels=vox_m, lost_vertices=lost,
                       shared_peaks=shared, unused_vertices=unused_v, boundary_segments=seg_m,
                       split_agreement=round(agreement, 6))
        reports.append(rep)
    voxel_mesh = None
    if B > 1:                   # back to each mesh's own lattice
        voxel_mesh = coords[:, 0] // R
        coords[:, 0] -= voxel_mesh * R
    return _PackedGrids(coords, voxel_mesh, dual, intersected, bdf, split, rows[8], reports)


def _mesh_bvhs(pk: _Packed, points: wp.array) -> list:
    """One ``wp.Mesh`` per packed mesh, over views of the packed points and its own face indices."""
    if pk.size == 1:
        return [wp.Mesh(points=points, indices=wa(pk.local_faces).flatten())]
    flat = wa(pk.local_faces).flatten()
    return [wp.Mesh(points=points[pk.v_offsets[m]:pk.v_offsets[m + 1]],
                    indices=flat[3 * pk.f_offsets[m]:3 * pk.f_offsets[m + 1]]) for m in range(pk.size)]


def _crossings(points, faces_w, face_mesh, hs, R: int, n_faces: int, device: torch.device) -> dict:
    """Run kernels.intersect: count rows -> scan -> rows -> scan -> test -> scan -> write.

    ``face_mesh`` (F,) int32 and ``hs`` (B,) vec3d give each face its mesh's voxel size."""
    degenerate = torch.empty(n_faces, dtype=torch.int32, device=device)
    row_counts = torch.empty(3 * n_faces, dtype=torch.int32, device=device)
    launch(K_intersect.intersect_count_rows_kernel, n_faces,
           [points, faces_w, face_mesh, hs, R, wa(degenerate), wa(row_counts)])
    row_offsets = torch.zeros(3 * n_faces + 1, dtype=torch.int32, device=device)
    n_rows = scan_with_total(wa(row_counts), wa(row_offsets))
    row_pair = torch.empty(n_rows, dtype=torch.int32, device=device)
    row_y = torch.empty_like(row_pair)
    row_col0 = torch.empty_like(row_pair)
    row_ncols = torch.empty_like(row_pair)
    if n_rows:
        launch(K_intersect.intersect_write_rows_kernel, 3 * n_faces,
               [points, faces_w, face_mesh, hs, R, wa(row_offsets), wa(row_pair), wa(row_y), wa(row_col0), wa(row_ncols)])
    col_offsets = torch.zeros(n_rows + 1, dtype=torch.int32, device=device)
    n_cand = scan_with_total(wa(row_ncols), wa(col_offsets)) if n_rows else 0
    hits = torch.empty(n_cand, dtype=torch.int32, device=device)
    row_args = [points, faces_w, face_mesh, hs, R, n_rows, wa(col_offsets), wa(row_pair), wa(row_y), wa(row_col0)]
    if n_cand:
        launch(K_intersect.intersect_test_kernel, n_cand, row_args + [wa(hits)])
    hit_offsets = torch.zeros(n_cand + 1, dtype=torch.int32, device=device)
    n_cross = scan_with_total(wa(hits), wa(hit_offsets)) if n_cand else 0
    out = _crossing_buffers(n_cross, degenerate, device)
    out.update(rows=n_rows, candidates=n_cand)
    if n_cross:
        launch(K_intersect.intersect_write_kernel, n_cand,
               row_args + [wa(hits), wa(hit_offsets), wa(out["face"]), wa(out["axis"]),
                           wa(out["voxel"], wp.vec3i), wa(out["point"], wp.vec3d), wa(out["weights"], wp.vec3d),
                           wa(out["bdf"]), wa(out["edge_key"])])
    return out


def _crossings_bvh(q, points, faces_w, face_mesh, hs, h32, R: int, n_faces: int, device: torch.device) -> dict:
    """Run kernels.intersect_bvh (one mesh): one thread per lattice line in its box, BVH candidates."""
    degenerate = torch.empty(n_faces, dtype=torch.int32, device=device)
    row_counts = torch.empty(3 * n_faces, dtype=torch.int32, device=device)
    launch(K_intersect.intersect_count_rows_kernel, n_faces,
           [points, faces_w, face_mesh, hs, R, wa(degenerate), wa(row_counts)])
    h = wp.vec3d(*[float(x) for x in h32.tolist()])
    del row_counts
    qmin = q.min(dim=0).values.double().cpu().numpy()
    qmax = q.max(dim=0).values.double().cpu().numpy()
    hv = np.array([h[0], h[1], h[2]], dtype=np.float64)
    x0, y0, nx, ny = [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]
    for a in range(3):
        for first, count, ax in ((x0, nx, (a + 1) % 3), (y0, ny, (a + 2) % 3)):
            lo = max(int(np.floor(qmin[ax] / hv[ax])) - 1, 0)
            hi = min(int(np.ceil(qmax[ax] / hv[ax])), R - 2)
            first[a], count[a] = lo, max(hi - lo + 1, 0)
    per_axis = [nx[a] * ny[a] for a in range(3)]
    n_lines = sum(per_axis)
    mesh = wp.Mesh(points=points, indices=faces_w.flatten())
    extent = wp.vec3d(*[float(x) for x in qmax])
    geom = [mesh.id, points, faces_w, wa(degenerate), h, R, wp.vec3i(*per_axis), wp.vec3i(*nx), wp.vec3i(*x0),
            wp.vec3i(*y0), extent]
    counts = torch.empty(n_lines, dtype=torch.int32, device=device)
    if n_lines:
        launch(K_bvh.intersect_bvh_count_kernel, n_lines, geom + [wa(counts)])
    offsets = torch.zeros(n_lines + 1, dtype=torch.int32, device=device)
    n_cross = scan_with_total(wa(counts), wa(offsets)) if n_lines else 0
    out = _crossing_buffers(n_cross, degenerate, device)
    if n_cross:
        launch(K_bvh.intersect_bvh_write_kernel, n_lines,
               geom + [wa(offsets), wa(out["face"]), wa(out["axis"]), wa(out["voxel"], wp.vec3i),
                       wa(out["point"], wp.vec3d), wa(out["weights"], wp.vec3d), wa(out["bdf"]), wa(out["edge_key"])])
        # the scan emits crossings face by face; match its order so both variants are bit-identical
        order = torch.sort(out["face"], stable=True).indices
        for k in ("face", "axis", "voxel", "point", "weights", "bdf", "edge_key"):
            out[k] = out[k][order].contiguous()
    out["lines"] = n_lines
    return out


def _crossing_buffers(n_cross: int, degenerate: torch.Tensor, device: torch.device) -> dict:
    """Empty crossing records (see :func:`crossings`)."""
    return {
        "degenerate": degenerate,
        "face": torch.empty(n_cross, dtype=torch.int32, device=device),
        "axis": torch.empty(n_cross, dtype=torch.int32, device=device),
        "voxel": torch.empty((n_cross, 3), dtype=torch.int32, device=device),
        "point": torch.empty((n_cross, 3), dtype=torch.float64, device=device),
        "weights": torch.empty((n_cross, 3), dtype=torch.float64, device=device),
        "bdf": torch.empty(n_cross, dtype=torch.float32, device=device),
        "edge_key": torch.empty(n_cross, dtype=torch.int64, device=device),
    }


def crossings(vertices: Any, faces: Any, resolution: int = 512, aabb: Any = None, device: Any = None) -> dict:
    """The Hermite data of the encoder: every (lattice line, face) crossing, before dedup.

    Same arguments as :func:`encode`. Returns a dict of tensors on the device, one row per
    crossing, sorted by (edge key, face): ``face`` (C,) int32, ``axis`` (C,) int32,
    ``voxel`` (C, 3) int32 (the voxel owning the crossed edge), ``point`` (C, 3) float64
    (world-relative, add ``aabb[0]`` for world), ``weights`` (C, 3) float64 barycentrics,
    ``bdf`` (C,) float32, ``edge_key`` (C,) int64; plus ``aabb`` (2, 3) and ``degenerate`` (F,).
    """
    v32, f32, R, box, h32, device = _prepare(vertices, faces, resolution, aabb, device)
    with on_device(device):
        q = (v32 - box[0].to(device)).contiguous()
        hs = wa(h32.double()[None].to(device).contiguous(), dtype=wp.vec3d)
        face_mesh = wa(torch.zeros(f32.shape[0], dtype=torch.int32, device=device))
        cr = _crossings(wa(q, dtype=wp.vec3f), wa(f32), face_mesh, hs, R, f32.shape[0], device)
        order = torch.sort(cr["edge_key"], stable=True).indices
    out = {k: (t[order] if isinstance(t, torch.Tensor) and k != "degenerate" else t) for k, t in cr.items()}
    out["aabb"] = box
    return out


def _used_welded(f32: torch.Tensor, degenerate: torch.Tensor, weld: torch.Tensor, n_welded: int) -> torch.Tensor:
    """(W,) int32: 1 for welded vertices referenced by a non-degenerate face."""
    used = torch.zeros(n_welded, dtype=torch.int32, device=f32.device)
    ok = f32[degenerate == 0].long()
    if ok.numel():
        used[weld.long()[ok.reshape(-1)]] = 1
    return used


def _boundary_segments(q: torch.Tensor, f32: torch.Tensor):
    """Face edges used by exactly one face (by index, as TRELLIS.2): endpoints (S, 3) float64
    and the first endpoint's vertex id (S,) int64 (packed meshes share no vertex ids)."""
    f = f32.long()
    e = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], dim=0)
    e = torch.sort(e, dim=1).values
    n = q.shape[0]
    key = e[:, 0] * n + e[:, 1]
    uniq, counts = torch.unique(key, return_counts=True)
    b = uniq[counts == 1]
    i, j = b // n, b % n
    qd = q.double()
    return qd[i].contiguous(), qd[j].contiguous(), i


def _empty_grid(R: int, box: torch.Tensor, device: torch.device) -> BDFGrid:
    return BDFGrid(coords=torch.empty((0, 3), dtype=torch.int32, device=device),
                   dual=torch.empty((0, 3), dtype=torch.float32, device=device),
                   intersected=torch.empty((0, 3), dtype=torch.bool, device=device),
                   bdf=torch.empty((0, 3), dtype=torch.float32, device=device),
                   split=torch.empty((0, 1), dtype=torch.float32, device=device),
                   resolution=R, aabb=box.clone())
