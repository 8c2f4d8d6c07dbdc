"""BDF decoder: sparse grid -> native triangle mesh, and the plain Dual Contouring mesh.

Pipeline (one Warp module per stage, see ``kernels/``):

1. ``dc_quads``   one DC quad per intersected edge whose four voxels exist;
2. ``dual_graph`` node = quad (at its centre, carrying the edge's BDF), edge = shared quad side;
3. ``nms``        seeds = k-hop BDF maxima above a threshold, then sub-voxel placement;
4. ``sssp``       multi-source delta-stepping shortest paths with w(u, v) = exp(alpha (f(v) - f(u)));
                  owners by 64-bit atomic min of (distance bits, seed id);
5. ``faces``      mesh edges = owner pairs across fronts; faces = 3-cycles (4-cycles without a
                  recovered diagonal) that have a junction of their owners, oriented by the
                  parity-oriented DC normals.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import torch
import warp as wp

from ._wp import on_device, wa
from .grid import BDFGrid
from .kernels import dc_quads as K_quads
from .kernels import dual_graph as K_graph
from .kernels import faces as K_faces
from .kernels import nms as K_nms
from .kernels import sssp as K_sssp


@dataclass
class BDFMesh:
    """A decoded mesh on the grid's device.

    Attributes:
        vertices: Tensor (V, 3) float32, world coordinates.
        triangles: Tensor (T, 3) int64.
        quads: Tensor (Q, 4) int64, faces whose diagonal was not recovered (may be empty).
        report: dict of per-stage counts and timings.
    """

    vertices: torch.Tensor
    triangles: torch.Tensor
    quads: torch.Tensor
    report: dict = field(default_factory=dict)

    @property
    def device(self) -> torch.device:
        return self.vertices.device

    def all_triangles(self) -> torch.Tensor:
        """Tensor (T + 2Q, 3) int64: triangles plus each quad split along its 0-2 diagonal."""
        if self.quads.numel() == 0:
            return self.triangles
        q = self.quads
        split = torch.cat([q[:, [0, 1, 2]], q[:, [0, 2, 3]]], 0)
        return torch.cat([self.triangles, split], 0)

    def to_trimesh(self):
        """Triangulated ``trimesh.Trimesh`` (CPU, process=False so nothing is merged or dropped)."""
        import trimesh
        return trimesh.Trimesh(self.vertices.detach().cpu().numpy(), self.all_triangles().detach().cpu().numpy(),
                               process=False)

    def __repr__(self) -> str:
        return (f"BDFMesh(V={self.vertices.shape[0]}, T={self.triangles.shape[0]}, Q={self.quads.shape[0]}, "
                f"device={self.device})")


# Defaults; see decode()'s docstring for what each trades and README/benchmarks for how
# they were measured.
DEFAULTS = dict(
    nms_hops=2,
    threshold=0.5,
    alpha=8.0,
    delta=math.inf,
    placement="center",
    keep_isolated=False,
    use_graph=True,
    max_iterations=None,
)


def _check_grid(grid) -> None:
    if not isinstance(grid, BDFGrid):
        raise TypeError(f"decode expects a bdf_warp.BDFGrid, got {type(grid).__name__}")
    grid.validate()
    if grid.resolution > K_quads.MAX_LINE_RES:
        raise ValueError(f"decode supports resolution <= {K_quads.MAX_LINE_RES}, got {grid.resolution}")
    if len(grid):
        for name in ("bdf", "dual", "split"):
            t = getattr(grid, name)
            bad = ~torch.isfinite(t)
            if bool(bad.any()):
                row = int(bad.any(dim=1).nonzero()[0, 0])
                raise ValueError(f"grid.{name}[{row}] is not finite: {t[row].tolist()}")
        if bool((grid.split <= 0).any()):
            row = int((grid.split[:, 0] <= 0).nonzero()[0, 0])
            raise ValueError(f"grid.split[{row}] = {float(grid.split[row, 0])} must be > 0")


def _frame(grid):
    lo = grid.aabb[0].double()
    h = (grid.aabb[1].double() - lo) / grid.resolution
    return wp.vec3(*[float(x) for x in lo]), wp.vec3(*[float(x) for x in h])


def _views(grid):
    """Contiguous tensors (kept alive by the caller) and their Warp views."""
    t = dict(coords=grid.coords.contiguous(), dual=grid.dual.contiguous(),
             intersected=grid.intersected.contiguous(), bdf=grid.bdf.contiguous(),
             split=grid.split.contiguous())
    return t, {k: wa(v) for k, v in t.items()}


def _sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def _empty_mesh(device, report) -> BDFMesh:
    return BDFMesh(torch.zeros((0, 3), dtype=torch.float32, device=device),
                   torch.zeros((0, 3), dtype=torch.int64, device=device),
                   torch.zeros((0, 4), dtype=torch.int64, device=device), report)


def _quads_and_keys(grid, w):
    keys, unsorted = K_quads.voxel_keys(w["coords"])
    if unsorted:
        raise ValueError(f"grid.coords must be strictly increasing in lexicographic order "
                         f"(found {unsorted} out-of-order or repeated rows)")
    lo, h = _frame(grid)
    q = K_quads.build_quads(w["coords"], keys, w["intersected"], w["bdf"], w["dual"], grid.resolution, lo, h)
    return keys, q


def decode_dc(grid: BDFGrid) -> BDFMesh:
    """The plain dense Dual Contouring mesh (TRELLIS.2-style output).

    One quad per intersected edge over the dual vertices of its four voxels, split into two
    triangles by ``grid.split`` (diagonal 0-2 when ``w0*w2 > w1*w3``) and oriented by ray parity
    (outward on watertight meshes). Voxels in no quad are dropped from the vertex list.

    Args:
        grid: BDFGrid on CPU or CUDA.

    Returns:
        BDFMesh with ``vertices`` (V, 3) float32 (world), ``triangles`` (2Q, 3) int64, empty
        ``quads``; report keys ``quads``, ``missing_quads`` (intersected edges lacking a voxel).
    """
    _check_grid(grid)
    device = grid.device
    report = dict(voxels=len(grid), quads=0, missing_quads=0)
    if len(grid) == 0:
        return _empty_mesh(device, report)
    tensors, w = _views(grid)
    with on_device(device):
        _, q = _quads_and_keys(grid, w)
        report.update(quads=q["nq"], missing_quads=q["missing"])
        if q["nq"] == 0:
            return _empty_mesh(device, report)
        tris = wp.to_torch(K_quads.triangulate(q["quad_vox"], w["split"], q["sign"], q["nq"]))
    used = torch.zeros(len(grid), dtype=torch.bool, device=device)
    used[tris.reshape(-1)] = True
    remap = torch.cumsum(used.long(), 0) - 1
    verts = grid.dual_world()[used].contiguous()
    return BDFMesh(verts, remap[tris].contiguous(), torch.zeros((0, 4), dtype=torch.int64, device=device), report)


def decode(grid: BDFGrid, **options) -> BDFMesh:
    """Decode a BDF grid into a native mesh.

    Args:
        grid: BDFGrid on CPU or CUDA (validated first).
        **options:
            nms_hops (int, 2): NMS radius k in dual-graph hops. A seed must beat every node within
                k hops. Larger k suppresses more spurious peaks (noise) but merges vertices closer
                than ~k voxels.
            threshold (float, 0.5): minimum BDF of a seed. Higher rejects noise peaks, lower keeps
                vertices whose peak value is degraded.
            alpha (float, 8.0): weight sharpness in w(u, v) = exp(alpha (f(v) - f(u))). Larger keeps
                the fronts on the BDF valleys (saddles/minima), smaller approaches plain hop distance.
            delta (float, inf): delta-stepping bucket width; inf = frontier Bellman-Ford. Smaller
                buckets do fewer redundant relaxations but more (synchronised) iterations.
            placement ("center" | "crossing" | "fit"): vertex placement (see kernels/nms.py).
            keep_isolated (bool, False): keep seeds that end up in no face as isolated vertices.
            use_graph (bool, True): on CUDA run the flood-fill loop as one CUDA graph (conditional
                while node), no host sync per iteration.
            max_iterations (int | None): flood-fill iteration cap (default 4 * nodes + 64).

    Returns:
        BDFMesh with ``vertices`` (V, 3) float32 world, ``triangles`` (T, 3) int64,
        ``quads`` (U, 4) int64 and ``report`` (counts per stage and timings in seconds).

    Raises:
        TypeError / ValueError: bad grid or option.
    """
    unknown = set(options) - set(DEFAULTS)
    if unknown:
        raise TypeError(f"unknown decode option(s) {sorted(unknown)}; valid: {sorted(DEFAULTS)}")
    opt = {**DEFAULTS, **options}
    k = opt["nms_hops"]
    if not isinstance(k, int) or isinstance(k, bool) or k < 1:
        raise ValueError(f"nms_hops must be an int >= 1, got {k!r}")
    for name in ("threshold", "alpha"):
        if not isinstance(opt[name], (int, float)) or not math.isfinite(opt[name]):
            raise ValueError(f"{name} must be a finite number, got {opt[name]!r}")
    delta = opt["delta"]
    if not isinstance(delta, (int, float)) or not (delta > 0):
        raise ValueError(f"delta must be > 0 (math.inf for Bellman-Ford), got {delta!r}")
    if opt["placement"] not in PLACEMENTS:
        raise ValueError(f"placement must be one of {sorted(PLACEMENTS)}, got {opt['placement']!r}")
    _check_grid(grid)

    device = grid.device
    report = dict(voxels=len(grid), quads=0, missing_quads=0, nodes=0, graph_edges=0, boundary_sides=0,
                  nonmanifold_sides=0, seeds=0, iterations=0, relaxations=0, capped=0, unreached=0,
                  edges=0, faces=0, triangles=0, quads_out=0, vertices=0, isolated_seeds=0,
                  junction3=0, junction4=0, junction5=0, open3=0, k4=0, boundary_edges=0,
                  nonmanifold_edges=0, holes=0)
    times = {}
    if len(grid) == 0:
        report["times"] = times
        return _empty_mesh(device, report)
    tensors, w = _views(grid)
    with on_device(device):
        t0 = time.perf_counter()
        keys, q = _quads_and_keys(grid, w)
        nq = q["nq"]
        report.update(quads=nq, missing_quads=q["missing"], nodes=nq)
        _sync(device)
        times["quads"] = time.perf_counter() - t0
        if nq == 0:
            report["times"] = times
            return _empty_mesh(device, report)

        t0 = time.perf_counter()
        g = K_graph.build_dual_graph(w["coords"], keys, q["quad_of_edge"], grid.resolution, nq)
        report.update(graph_edges=g["ne"] // 2, boundary_sides=g["boundary_sides"],
                      nonmanifold_sides=g["nonmanifold_sides"])
        _sync(device)
        times["dual_graph"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        f = q["quad_bdf"]
        s = K_nms.find_seeds(f, g["row"], g["col"], nq, k, opt["threshold"])
        ns = s["ns"]
        report["seeds"] = ns
        pos = K_nms.place_vertices(s["seeds"], ns, q["center"])
        _sync(device)
        times["nms"] = time.perf_counter() - t0
        if ns == 0:
            report["times"] = times
            return _empty_mesh(device, report)

        t0 = time.perf_counter()
        wts = K_sssp.edge_weights(g["row"], g["col"], f, nq, g["ne"], opt["alpha"])
        ff = K_sssp.flood_fill(g["row"], g["col"], wts, s["seeds"], nq, ns, delta=float(delta),
                               max_iters=opt["max_iterations"], use_graph=opt["use_graph"])
        report.update(iterations=ff["iterations"], relaxations=ff["relaxations"], capped=ff["capped"])
        _sync(device)
        times["sssp"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        e = K_faces.mesh_edges(g["row"], g["col"], ff["owner"], nq)
        report["edges"] = e["ne"]
        fc = K_faces.extract_faces(g["row"], g["col"], ff["owner"], e["keys"], e["ne"], q["normal"], q["sign"],
                                   pos, nq)
        for key in ("junction3", "junction4", "junction5", "open3", "k4"):
            report[key] = fc[key]
        st = K_faces.face_edge_stats(fc["tris"], fc["nt"], fc["quads"], fc["nquads"])
        report.update(st)
        _sync(device)
        times["faces"] = time.perf_counter() - t0

        nt, nqo = fc["nt"], fc["nquads"]
        tris = wp.to_torch(fc["tris"])[:nt].long()
        quads = wp.to_torch(fc["quads"])[:nqo].long()
        verts = wp.to_torch(pos)[:ns]
    report["unreached"] = int((wp.to_torch(ff["owner"])[:nq] < 0).sum())
    used = torch.zeros(ns, dtype=torch.bool, device=device)
    used[tris.reshape(-1)] = True
    used[quads.reshape(-1)] = True
    report["isolated_seeds"] = int(ns - used.sum())
    if opt["keep_isolated"]:
        used[:] = True
    remap = torch.cumsum(used.long(), 0) - 1
    mesh = BDFMesh(verts[used].contiguous(), remap[tris].contiguous(), remap[quads].contiguous(), report)
    report.update(faces=nt + nqo, triangles=nt, quads_out=nqo, vertices=int(mesh.vertices.shape[0]))
    report["times"] = times
    return mesh


PLACEMENTS = {"center"}
