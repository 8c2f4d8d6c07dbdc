"""BDF decoder: sparse grid -> native triangle mesh, and the plain Dual Contouring mesh.

The pipeline is :data:`STAGES`, one function per stage, each over the Warp module named here
(``kernels/``; the contract of each: docs/decoding.md, same numbering):

1. quads        (dc_quads, repair) one DC quad per intersected edge whose four voxels exist,
                after missing crossings are restored;
2. dual_graph   (dual_graph) node = quad (its centre, carrying the edge's BDF), edge = shared side;
3. seeds        (seeds) persistent BDF maxima (or k-hop maxima) above a threshold, with basins;
4. regions      (sssp) multi-source shortest paths with w(u, v) = exp(alpha (f(v) - f(u))) from
                the seeds' basins; owners by 64-bit atomic min of (distance bits, seed id);
5. faces        (faces, holes) mesh edges = owner pairs across fronts; faces = 3-cycles (and
                4-cycles without a recovered diagonal) with a junction of their owners; holes of
                3 and 4 edges closed;
6. placement    (placement, owners) every vertex at sub-voxel accuracy from its region's samples;
7. holes, flips (holes, flips) the 4-edge holes' diagonals, holes of 5-8 edges, edge flips;
8. orientation  (orient) faces reversed where the neighbours disagree, patches made consistent;
9. refit        (placement) clean fields: failed vertex fits redone on the final faces;
10. clean-up    (offsurface) clean fields: faces that leave the surface voxels dropped;
11. stats       (faces) the report's face and edge counts.

``decode(grid, options)`` runs them and builds the mesh; ``decode_stages`` keeps every result.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import torch
import warp as wp

from ._wp import init_warp, on_device, wa
from .decode_options import DEFAULTS, PLACEMENTS, DecodeOptions  # noqa: F401  (re-exported)
from .grid import BDFGrid
from .kernels import dc_quads as K_quads
from .kernels import dual_graph as K_graph
from .kernels import faces as K_faces
from .kernels import flips as K_flips
from .kernels import holes as K_holes
from .kernels import placement as K_place
from .kernels import seeds as K_seeds
from .kernels import sparse_hash as K_hash
from .kernels import offsurface as K_offsurface
from .kernels import orient as K_orient
from .kernels import owners as K_owners
from .kernels import primitives as K_primitives
from .kernels import repair as K_repair
from .kernels import sssp as K_sssp


@dataclass
class BDFMesh:
    """A decoded mesh on the grid's device.

    Attributes:
        vertices: Tensor (V, 3) float32, world coordinates.
        triangles: Tensor (T, 3) int64.
        quads: Tensor (Q, 4) int64, faces whose diagonal was not recovered (may be empty).
        report: dict of per-stage counts and timings.
        vertex_material: optional Tensor (V, 6) float32, the grid's material at each vertex
            (base colour RGB, metallic, roughness, alpha), when the grid has one.
    """

    vertices: torch.Tensor
    triangles: torch.Tensor
    quads: torch.Tensor
    report: dict = field(default_factory=dict)
    vertex_material: torch.Tensor | None = None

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


# fit_reach="auto" (voxels): exact fields fit each vertex from the samples within this distance;
# noisy fields from all (23 meshes at 512, recall / F@0.5: exact, all samples 0.8587 / 0.8979, 32
# 0.8592 / 0.9026, 64 0.8593 / 0.9037; noisy, all 0.7522 / 0.7864, 32 0.7481 / 0.7839, 64 0.7506 /
# 0.7882: far samples average the noise down, and under noise the float32 drift is negligible).
FIT_REACH_EXACT = 64.0


# refit_min_samples="auto": on exact fields the output positions are fitted once more, on the final
# faces, from faces with at least this many corner samples (the stages before keep
# place_vertices' 6). REFIT_NOISY is the same on noisy fields (0: no refit).
REFIT_MIN_SAMPLES = 4
REFIT_NOISY = 0


def _refit_min_samples(value, noisy: bool) -> int:
    if value == "auto":
        return REFIT_NOISY if noisy else REFIT_MIN_SAMPLES
    return int(value)


def _fit_reach(reach, noisy: bool) -> float:
    if reach == "auto":
        return math.inf if noisy else FIT_REACH_EXACT
    return float(reach)


# Below this estimated noise sigma (an out-of-range field with hardly any noise, e.g. a shifted
# exact field) the smoothed persistence test is skipped: a near-zero bar would keep every sampling
# crease as a seed.
MIN_NOISE_SIGMA = 1e-3
# Share of node BDF values outside [1/3, 1] above which a field counts as noisy (report["noisy"]):
# 0 on every ground-truth grid measured, 0.1-3 % with Gaussian noise of sigma 0.01-0.05.
NOISY_SHARE = 1e-4
# Bend weights (w3, w4) of the non-manifold matching (option nonmanifold_bend). Chosen on the 23
# low/mid meshes at 512: exact fields peak near (0.2, 0.1) (recall 0.856; (2, 0.4) 0.852 with
# precision 0.857); noise 0.05 keeps rising to (2, 0.4) (recall 0.750) and is flat beyond
# ((5, 0.5) 0.749, (20, 2) 0.749). Sweep: docs/decoding-log.md, step 18.
NONMANIFOLD_BEND = (0.2, 0.1)
NONMANIFOLD_BEND_NOISY = (2.0, 0.4)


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
    init_warp()
    t = dict(coords=grid.coords.contiguous(), dual=grid.dual.contiguous(),
             intersected=grid.intersected.contiguous(), bdf=grid.bdf.contiguous(),
             split=grid.split.contiguous())
    return t, {k: wa(v) for k, v in t.items()}


class _StageClock:
    """Per-stage times without a host sync per stage. On CUDA, events on the caller's stream (the
    stream the stages run on), read once when the decode is done: the time between two stage
    boundaries on the GPU's timeline. On the CPU, whose kernels run synchronously, the host clock.

    Why: a sync after every stage only to time it drained the GPU ten times per decode and kept
    the host from launching the next stage while the GPU finished the last."""

    def __init__(self, device):
        self.cuda = torch.device(device).type == "cuda"
        self.laps = []

    def now(self):
        if self.cuda:
            e = torch.cuda.Event(enable_timing=True)
            e.record()
            return e
        return time.perf_counter()

    def lap(self, name: str, start) -> None:
        self.laps.append((name, start, self.now()))

    def times(self) -> dict:
        """{stage: seconds}; on CUDA this waits for the last stage to finish."""
        if self.cuda and self.laps:
            self.laps[-1][2].synchronize()
        return {n: (a.elapsed_time(b) / 1e3 if self.cuda else b - a) for n, a, b in self.laps}


def _empty_mesh(device, report) -> BDFMesh:
    return BDFMesh(torch.zeros((0, 3), dtype=torch.float32, device=device),
                   torch.zeros((0, 3), dtype=torch.int64, device=device),
                   torch.zeros((0, 4), dtype=torch.int64, device=device), report)


def _quads_and_keys(grid, w, repair: bool = False, union=None):
    """Sorted voxel keys and the DC quads; ``repair`` first restores dropped crossings
    (kernels/repair.py), counted in ``q["restored"]``. ``union``: a :class:`_Union` (decode_batch)."""
    keys, unsorted = K_quads.voxel_keys(w["coords"], read=False)     # read with the quad count
    table = K_hash.key_table(keys, len(grid))     # the voxel lookups of the quad, graph and off-surface stages
    lo, h, stride = (union.lo, union.h, union.stride) if union is not None else (*_frame(grid), 0)
    intersected, bdf, restored = w["intersected"], w["bdf"], 0
    if repair:
        slots = torch.nonzero(wp.to_torch(intersected).reshape(-1)).reshape(-1)
        intersected, bdf, restored = K_repair.restore_dropped_crossings(
            w["coords"], keys, len(grid), intersected, bdf, grid.resolution, wa(slots), read=False,
            stride=stride, samples=union.count if union is not None else 1)
    q = K_quads.build_quads(w["coords"], keys, intersected, bdf, w["dual"], grid.resolution, lo, h, stride,
                            unsorted=unsorted, restored=restored, table=table)    # both counts read with the quads'
    if q["unsorted"]:
        raise ValueError(f"grid.coords must be strictly increasing in lexicographic order "
                         f"(found {q['unsorted']} out-of-order or repeated rows)")
    q["key_table"] = table
    return keys, q


# Peak device bytes per intersected edge (= dual-graph node) of decode(): 176-212 B measured (host
# RSS high-water, bunny 512/1024^3, Nefertiti 1024^3); twice that, so the check errs on the safe side.
DECODE_BYTES_PER_EDGE = 420
DECODE_BYTES_PER_VOXEL = 48 + 16      # + the voxel key table (sparse_hash.key_table: <= 4 slots of 4 B a voxel)


def estimate_decode_bytes(grid: BDFGrid, n_edges: int | None = None) -> int:
    """Peak bytes ``decode(grid)`` allocates on the grid's device (an upper estimate); ``n_edges``:
    the grid's intersected-edge count when the caller has read it already (no device read)."""
    if n_edges is None:
        n_edges = int(grid.intersected.sum()) if len(grid) else 0
    return n_edges * DECODE_BYTES_PER_EDGE + len(grid) * DECODE_BYTES_PER_VOXEL


def _check_memory(grid: BDFGrid) -> None:
    """Fail before the first allocation rather than out of memory halfway through the stages."""
    from .encoder import InsufficientMemoryError, free_bytes_for
    need = estimate_decode_bytes(grid)
    have = free_bytes_for(grid.device, need)
    if need > have:
        raise InsufficientMemoryError(
            f"decoding {len(grid)} voxels needs about {need / 2**30:.2f} GiB on {grid.device} but only "
            f"{have / 2**30:.2f} GiB is free; free memory or decode on another device")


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


def _noise_sigma(fq: torch.Tensor, f_smoothed, nq: int) -> float:
    """Robust i.i.d. noise estimate: MAD of f - (one box pass of f) over the nodes.

    At a degree-4 node f - smooth(f) = 4/5 (f_u - mean of its neighbours), of variance 0.8 sigma^2
    under i.i.d. noise, while a clean BDF is piecewise linear and gives ~0 at most nodes.
    """
    d = (fq - wp.to_torch(f_smoothed)[:nq]).abs()
    return _sigma_of_mad(float(1.4826 * d.median()))


def _sigma_of_mad(scaled_mad: float) -> float:
    """The noise sigma from 1.4826 x the median |f - smooth(f)| (see ``_noise_sigma``)."""
    return scaled_mad / math.sqrt(0.8)


def _persistence_bar(sigma: float, sigmas: float, passes: int) -> float:
    """The smoothed test's bar: ``sigmas`` noise sigmas of the field smoothed ``passes`` times."""
    return sigmas * sigma / math.sqrt(1.0 + 4.0 * passes)


def _union_persistence_test(union, f, row, col, nq: int, passes: int, sigmas: float, persistence: float):
    """``_smoothed_persistence_test`` for each sample of a union: (f_test (Q,), a
    ``primitives.PerSample`` of each node's bar); a sample below MIN_NOISE_SIGMA keeps f and
    ``persistence``, as it would alone. Sets ``union.noise_sigma``."""
    fq = wp.to_torch(f)[:nq]
    d = (fq - wp.to_torch(K_seeds.smooth(f, row, col, nq, 1))[:nq]).abs()
    mad = _segment_lower_median(d, union.node_sample, union.count, union.node_starts().diff())
    sig = [_sigma_of_mad(x) for x in (1.4826 * mad).tolist()]
    union.noise_sigma = sig
    low = torch.tensor([x < MIN_NOISE_SIGMA for x in sig], device=fq.device)
    smoothed = wp.to_torch(K_seeds.smooth(f, row, col, nq, passes))[:nq]
    f_test = torch.where(low[union.node_sample], fq, smoothed).contiguous()
    node_sample = union.node_sample.to(torch.int32).contiguous()
    union.keep_alive += (f_test, node_sample)
    bars = K_primitives.per_sample_table([[persistence if x < MIN_NOISE_SIGMA else _persistence_bar(x, sigmas, passes)]
                                          for x in sig], wa(node_sample))
    return wa(f_test), bars


def _smoothed_persistence_test(f, f_nms, row, col, nq: int, passes: int, sigmas: float):
    """The noisy field's second merge test for ``persistent_seeds``: (f_test, persistence_test,
    sigma), or (None, None, sigma) when the estimated noise is below MIN_NOISE_SIGMA.

    f_test is f_nms box-smoothed ``passes`` times; one pass averages 5 nodes, so after p passes
    i.i.d. noise is ~sigma / sqrt(1 + 4p), and a merge must descend less than ``sigmas`` of that.
    """
    fq = wp.to_torch(f)[:nq]
    sigma = _noise_sigma(fq, K_seeds.smooth(f, row, col, nq, 1), nq)
    if sigma < MIN_NOISE_SIGMA:
        return None, None, sigma
    return K_seeds.smooth(f_nms, row, col, nq, passes), _persistence_bar(sigma, sigmas, passes), sigma


def decode(grid: BDFGrid, options: "DecodeOptions | dict | None" = None, **overrides) -> BDFMesh:
    """Decode a BDF grid into a native mesh.

    Args:
        grid: BDFGrid on CPU or CUDA (validated first). Outputs live on its device.
        options: a :class:`DecodeOptions`, or a mapping of option names (partial; the rest
            default). **overrides: options by keyword (``decode(grid, persistence=0.3)``).
            Every option, its default and the measurements behind it: :class:`DecodeOptions`.

    Returns:
        BDFMesh with ``vertices`` (V, 3) float32 world, ``triangles`` (T, 3) int64,
        ``quads`` (U, 4) int64 (4-cycles whose diagonal front was not recovered) and ``report``:
        counts per stage (voxels, quads, missing_quads, nodes, graph_edges, boundary_sides,
        nonmanifold_sides, local_maxima, merge_rounds, seeds, iterations, relaxations, capped,
        flood_graph (1 when the flood fill ran as one CUDA graph), unreached, edges,
        junction3/4/5, open3, k4, faces, triangles, quads_out, vertices, isolated_seeds,
        boundary_edges, nonmanifold_edges, holes, filled_holes, filled_holes4,
        switched_fill_diagonals, reopened_holes4, filled_holes_k, flipped_edges,
        reoriented_faces, inconsistent_edges, inconsistent_edges_voted, off_surface_faces,
        out_of_range (share of node BDF values outside [1/3, 1]), noisy (0/1, see
        ``protect``)) and ``times`` (s per stage;
        on CUDA the GPU-timeline time between stage boundaries, from CUDA events, without a sync per stage).

    Raises:
        TypeError: not a BDFGrid, or an unknown option.
        ValueError: an inconsistent grid (shapes, dtypes, order, non-finite values) or a bad option.
        InsufficientMemoryError (a ValueError): ``estimate_decode_bytes(grid)`` exceeds the
            device's free memory (checked before anything is allocated).
    """
    opt = DecodeOptions.from_mapping(options, **overrides).as_dict()
    _check_grid(grid)
    _check_memory(grid)
    # the intermediates are freed inside on_device, so on CUDA their memory goes back on the
    # caller's torch stream, after the torch ops of mesh_from_stages that read it
    with on_device(grid.device):
        st = _run_stages(grid, opt)
        mesh = mesh_from_stages(st, grid.device, opt["keep_isolated"])
        del st
    if grid.material is not None:
        from .materials import material_at
        mesh.vertex_material = material_at(grid, mesh.vertices)
    return mesh


# -- the public stage API ---------------------------------------------------------------------------
@dataclass(frozen=True)
class QuadStage:
    """DC quads, one dual-graph node each (``Q`` quads). Tensors are views on the decoder's arrays.

    Attributes: count (int Q); center, normal, crossing (Q, 3) float32 (world; area normal;
    estimated crossing point on the quad's edge); bdf (Q,) float32 (the edge's BDF); sign (Q,)
    int32 (parity orientation).
    """

    count: int
    center: torch.Tensor
    normal: torch.Tensor
    crossing: torch.Tensor
    bdf: torch.Tensor
    sign: torch.Tensor


@dataclass(frozen=True)
class GraphStage:
    """The dual graph in CSR form: row (Q + 1,) int32, col (E,) int32 (each edge both ways)."""

    row: torch.Tensor
    col: torch.Tensor
    edges: int


@dataclass(frozen=True)
class SeedStage:
    """Vertex seeds: count (int S) and nodes (S,) int32, the dual-graph node of each seed."""

    count: int
    nodes: torch.Tensor


@dataclass(frozen=True)
class RegionStage:
    """Vertex regions: owner (Q,) int32 (the seed owning each node, -1 unreached) and the flood's
    rounds and relaxations."""

    owner: torch.Tensor
    iterations: int
    relaxations: int


@dataclass(frozen=True)
class FaceStage:
    """The final faces over seed ids: triangles (T, 3) int32, quads (U, 4) int32."""

    triangles: torch.Tensor
    quads: torch.Tensor


@dataclass(frozen=True)
class DecodeStages:
    """Every stage's result of one decode (:func:`decode_stages`).

    Attributes:
        options: the validated :class:`DecodeOptions`.
        report: the report dict (as ``BDFMesh.report``).
        quads, graph, seeds, regions, faces: the typed stage results (None after an early stop:
            an empty grid, no quads, or no seeds).
        positions: (S, 3) float32 seed positions after placement (None when not reached).
        raw: every intermediate by name (Warp arrays and host counts); its keys follow the
            implementation and may change, the typed fields are the stable interface.
    """

    options: DecodeOptions
    report: dict
    quads: QuadStage | None
    graph: GraphStage | None
    seeds: SeedStage | None
    regions: RegionStage | None
    faces: FaceStage | None
    positions: torch.Tensor | None
    raw: dict = field(repr=False)
    device: torch.device | None = None

    def __getitem__(self, key: str):
        return self.raw[key]

    def __contains__(self, key: str) -> bool:
        return key in self.raw

    def get(self, key: str, default=None):
        return self.raw.get(key, default)

    def mesh(self) -> BDFMesh:
        """The BDFMesh these stages give (the same as :func:`decode`)."""
        return mesh_from_stages(self, self.device, self.options.keep_isolated)


def _typed_stages(raw: dict, options: DecodeOptions, device) -> DecodeStages:
    t = wp.to_torch
    nq = raw.get("nq", 0)
    quads = graph = seeds = regions = faces = positions = None
    if "quads" in raw and nq:
        q = raw["quads"]
        quads = QuadStage(nq, t(q["center"])[:nq], t(q["normal"])[:nq], t(q["crossing"])[:nq],
                          t(q["quad_bdf"])[:nq], t(q["sign"])[:nq])
    if "graph" in raw:
        g = raw["graph"]
        graph = GraphStage(t(g["row"])[:nq + 1], t(g["col"])[:g["ne"]], g["ne"] // 2)
    if "seeds" in raw:
        ns = raw["ns"]
        seeds = SeedStage(ns, t(raw["seeds"]["seeds"])[:ns])
    if "flood" in raw:
        ff = raw["flood"]
        regions = RegionStage(t(ff["owner"])[:nq], int(ff["iterations"]), int(ff["relaxations"]))
    if "faces" in raw:
        fc = raw["faces"]
        faces = FaceStage(t(fc["tris"])[:fc["nt"]], t(fc["quads"])[:fc["nquads"]])
    if "pos" in raw:
        positions = t(raw["pos"])[:raw["ns"]]
    return DecodeStages(options, raw["report"], quads, graph, seeds, regions, faces, positions, raw, device)


def decode_stages(grid: BDFGrid, options: "DecodeOptions | dict | None" = None, **overrides) -> DecodeStages:
    """Run the decoder and keep every stage's result (for tests, benchmarks and inspection).

    ``decode_stages(grid, opts).mesh()`` equals ``decode(grid, opts)`` (without the vertex
    materials). Options as :func:`decode`; the arrays live on the grid's device.
    """
    opts = DecodeOptions.from_mapping(options, **overrides)
    _check_grid(grid)
    _check_memory(grid)
    with on_device(grid.device):
        raw = _run_stages(grid, opts.as_dict())
    return _typed_stages(raw, opts, grid.device)


def mesh_from_stages(st, device, keep_isolated: bool = False) -> BDFMesh:
    """The BDFMesh of the stage results (a :class:`DecodeStages` or its ``raw`` dict): seeds
    used by a face become the vertices, renumbered."""
    if isinstance(st, DecodeStages):
        device = device or st.device
        st = st.raw
    report = st["report"]
    if "faces" not in st:
        return _empty_mesh(device, report)
    fc, ns = st["faces"], st["ns"]
    nt, nqo = fc["nt"], fc["nquads"]
    tris = wp.to_torch(fc["tris"])[:nt].long()
    quads = wp.to_torch(fc["quads"])[:nqo].long()
    verts = wp.to_torch(st["pos"])[:ns]
    used = torch.zeros(ns, dtype=torch.bool, device=device)
    used[tris.reshape(-1)] = True
    used[quads.reshape(-1)] = True
    report["isolated_seeds"] = int(ns - used.sum())
    if keep_isolated:
        used[:] = True
    remap = torch.cumsum(used.long(), 0) - 1
    mesh = BDFMesh(verts[used].contiguous(), remap[tris].contiguous(), remap[quads].contiguous(), report)
    report.update(faces=nt + nqo, triangles=nt, quads_out=nqo, vertices=int(mesh.vertices.shape[0]))
    return mesh


def _run_stages(grid: BDFGrid, opt: dict) -> dict:
    """Run the decoder stages; returns every intermediate (Warp arrays, host counts) and the report.

    Used by :func:`decode` and by the tests that check one stage at a time.
    """
    clock = _StageClock(grid.device)
    out = _run_stages_timed(grid, opt, clock)
    out["report"]["times"].update(clock.times())
    return out


@dataclass
class _Union:
    """B grids of one resolution decoded as one (``decode_batch``): sample b's voxel
    (i, j, k) sits at (i, j, k) + b * stride of one lattice (kernels/primitives.frame_of_index), so
    the samples' graphs are disjoint and every stage treats each as if it were alone.

    Attributes: lo, h (B,) wp.vec3 arrays (each sample's origin and voxel size); stride (R + 2);
    count (B); voxels (B host floats, each sample's ``voxel_size.max()``); node_sample (Q,) int64 (each node's sample, set by
    the quads stage); device (the grids' torch device); out_of_range, noise_sigma (per-sample lists, set by the stages that
    measure them)."""

    lo: wp.array
    h: wp.array
    stride: int
    count: int
    voxels: list
    device: torch.device
    node_sample: torch.Tensor | None = None
    out_of_range: list | None = None
    noise_sigma: list | None = None
    keep_alive: tuple = ()
    _vertex_voxels: object = None
    _node_starts: torch.Tensor | None = None

    def node_starts(self) -> torch.Tensor:
        """(B + 1,) int64: sample b's nodes are ``node_starts[b]:node_starts[b + 1]``. The nodes (quads)
        are in the order of their voxels, and a sample's voxels are one run of the sorted union (its
        lattice block), so ``node_sample`` does not decrease: a binary search per sample, where a
        ``bincount`` of the (Q,) samples serialised on a few bins' atomics (~0.7 ms a call at 32 grids).
        Computed once (three stages ask)."""
        if self._node_starts is None:
            want = torch.arange(self.count + 1, device=self.node_sample.device)
            self._node_starts = torch.searchsorted(self.node_sample, want)
        return self._node_starts

    def vertex_sample(self, out: dict) -> torch.Tensor:
        """(S,) int32: the sample of each vertex (its seed node's), once the seeds are found."""
        seed_nodes = wp.to_torch(out["seeds"]["seeds"])[:out["ns"]].long()
        return self.node_sample[seed_nodes].to(torch.int32).contiguous()

    def sample_voxels(self, out: dict) -> K_primitives.SampleVoxels:
        """The voxel size that the placement, hole and flip kernels read per vertex."""
        if self._vertex_voxels is None:
            vs = self.vertex_sample(out)
            self.keep_alive += (vs,)
            self._vertex_voxels = K_primitives.SampleVoxels(self.voxels, wa(vs))
        return self._vertex_voxels


class MixedNoiseVerdicts(Exception):
    """Raised inside a batched decode whose samples disagree on ``noisy="auto"``: ``decode_batch``
    then decodes the noisy and the clean samples as two batches. ``verdicts``: one bool a sample."""

    def __init__(self, verdicts):
        super().__init__("the batch mixes noisy and clean fields")
        self.verdicts = verdicts


def _segment_lower_median(values: torch.Tensor, segment: torch.Tensor, count: int, sizes=None) -> torch.Tensor:
    """(count,) the lower median of ``values`` in each segment (as ``Tensor.median``; 0 where a
    segment is empty): a stable sort by value, then by segment, then the middle of each run.
    ``sizes``: the (count,) segment sizes when the caller has them (else a bincount)."""
    order = torch.sort(values, stable=True).indices
    order = order[torch.sort(segment[order], stable=True).indices]
    if sizes is None:
        sizes = torch.bincount(segment, minlength=count)
    starts = torch.cumsum(sizes, 0) - sizes
    pick = (starts + (sizes - 1).clamp(min=0) // 2).clamp(max=max(values.numel() - 1, 0))
    med = values[order[pick]] if values.numel() else torch.zeros(count, dtype=values.dtype, device=values.device)
    return torch.where(sizes > 0, med, torch.zeros_like(med))


class _Decode:
    """What the stages hand on: the grid and options, the report, every intermediate (``out``,
    returned as :attr:`DecodeStages.raw`), and the few decisions later stages read. ``union``
    (a :class:`_Union`) when ``grid`` is the disjoint union of a batch."""

    def __init__(self, grid: BDFGrid, opt: dict, report: dict, out: dict, union: _Union | None = None):
        self.grid, self.opt, self.report, self.out, self.union = grid, opt, report, out, union
        self.noisy = False
        self.fill = 0                 # the largest hole filled (0: none)
        self.fill4_first = 0          # where the 4-edge holes' triangles start
        self.start = None             # noisy fields: smoothed starting nodes of the placement
        self.owner_rows = None        # nodes per seed (owners.owner_csr), for placement/holes/flips
        self.samples = None           # their BDF samples in that order (owners.owner_samples)

    @property
    def voxel(self):
        """The voxel size (world): a float, or per vertex in a union (``primitives.SampleVoxels``)."""
        if self.union is not None:
            return self.union.sample_voxels(self.out)
        return float(self.grid.voxel_size.max())

    def fit_positions(self, min_samples: int = 6, fixed=None):
        """The "fit" / "regress" placement over the current faces."""
        o, q, s, ff, fc = self.opt, self.out["quads"], self.out["seeds"], self.out["flood"], self.out["faces"]
        return K_place.place_vertices(s["seeds"], self.out["ns"], q["crossing"], q["quad_bdf"], ff["owner"],
                                      self.out["nq"], fc["tris"], fc["nt"], self.voxel, iterations=o["fit_iterations"],
                                      radius_voxels=o["fit_radius"], mode=o["placement"], normal=q["normal"],
                                      noise_radius=o["fit_noise_radius"] if self.noisy else 0.0, start=self.start,
                                      owner_rows=self.owner_rows, reach_voxels=_fit_reach(o["fit_reach"], self.noisy),
                                      min_samples=min_samples, fixed=fixed)


def _stage_quads(d: _Decode) -> bool:
    """DC quads over the intersected edges (missing crossings restored first); False: no quads."""
    tensors, w = _views(d.grid)
    d.out["tensors"] = tensors      # keeps the zero-copy views' storage alive
    d.out["views"] = w
    keys, q = _quads_and_keys(d.grid, w, repair=d.opt["repair_crossings"], union=d.union)
    nq = q["nq"]
    d.out.update(keys=keys, quads=q, nq=nq)
    if d.union is not None:      # every node's sample, from its first voxel's lattice block
        first_voxel = wp.to_torch(q["quad_vox"])[:nq, 0].long()
        d.union.node_sample = (tensors["coords"][first_voxel, 0] // d.union.stride).long()
    d.report.update(quads=nq, missing_quads=q["missing"], nodes=nq, restored_crossings=q["restored"])
    return nq > 0


def _stage_dual_graph(d: _Decode) -> bool:
    """The dual graph; also decides whether the field is noisy (it changes later defaults)."""
    q, nq, opt = d.out["quads"], d.out["nq"], d.opt
    # A ground-truth field lies in [1/3, 1] exactly (the encoder writes max barycentrics);
    # noise (a model's output) puts values outside it. The share outside decides "auto".
    fq = wp.to_torch(q["quad_bdf"])[:nq]
    outside = (fq > 1.0 + 1e-6) | (fq < 1.0 / 3.0 - 1e-6)
    if d.union is None:
        out_of_range = int(outside.sum()) / nq
        d.noisy = out_of_range > NOISY_SHARE if opt["noisy"] == "auto" else bool(opt["noisy"])
    else:     # the same share and verdict for each sample alone
        u = d.union
        starts = u.node_starts()
        outside_before = torch.nn.functional.pad(torch.cumsum(outside, 0), (1, 0))
        per = torch.stack([outside_before[starts[1:]] - outside_before[starts[:-1]], starts.diff()]).tolist()
        u.out_of_range = [a / b if b else 0.0 for a, b in zip(*per)]
        verdicts = {x > NOISY_SHARE for x, b in zip(u.out_of_range, per[1]) if b}
        if opt["noisy"] == "auto" and len(verdicts) > 1:
            raise MixedNoiseVerdicts([x > NOISY_SHARE for x in u.out_of_range])
        d.noisy = verdicts.pop() if opt["noisy"] == "auto" else bool(opt["noisy"])
        out_of_range = sum(per[0]) / nq
    d.report.update(out_of_range=out_of_range, noisy=int(d.noisy))
    bend = opt["nonmanifold_bend"]
    if bend == "auto":
        bend = NONMANIFOLD_BEND_NOISY if d.noisy else NONMANIFOLD_BEND
    g = K_graph.build_dual_graph(d.out["views"]["coords"], d.out["keys"], q["quad_of_edge"], d.grid.resolution, nq,
                                 f=q["quad_bdf"], match=opt["nonmanifold"] == "match", rescue=opt["rescue_isolated"],
                                 normal=q["normal"], bend=bend, table=q["key_table"])
    d.out["graph"] = g
    d.report.update(graph_edges=g["ne"] // 2, boundary_sides=g["boundary_sides"], nonmanifold_sides=g["nonmanifold_sides"])
    return True


def _stage_seeds(d: _Decode) -> bool:
    """Vertex seeds: persistence-merged BDF peaks (or k-hop NMS); False: no seeds."""
    q, g, nq, opt = d.out["quads"], d.out["graph"], d.out["nq"], d.opt
    f = q["quad_bdf"]
    protect = opt["protect"]
    if protect == "auto":
        protect = math.inf if d.noisy else 1.0
    d.out.update(f_nms=f, f_flood=f)
    if opt["persistence"] > 0:
        f_test = pers_test = pers_test_of_node = None
        if d.noisy and opt["persistence_smooth"] > 0 and d.union is None:
            f_test, pers_test, d.report["noise_sigma"] = _smoothed_persistence_test(
                f, f, g["row"], g["col"], nq, opt["persistence_smooth"], opt["persistence_sigmas"])
        elif d.noisy and opt["persistence_smooth"] > 0:
            f_test, pers_test_of_node = _union_persistence_test(d.union, f, g["row"], g["col"], nq,
                                                                opt["persistence_smooth"], opt["persistence_sigmas"],
                                                                opt["persistence"])
        s = K_seeds.persistent_seeds(f, g["row"], g["col"], nq, opt["threshold"], opt["persistence"],
                                     protect=protect, f_test=f_test, persistence_test=pers_test,
                                     persistence_test_of_node=pers_test_of_node)
        d.report.update(local_maxima=s["local_maxima"], merge_rounds=s["merge_rounds"])
    else:
        s = K_seeds.find_seeds(f, g["row"], g["col"], nq, opt["nms_hops"], opt["threshold"], f_peak=f, climb=0)
    d.out.update(seeds=s, ns=s["ns"])
    d.report["seeds"] = s["ns"]
    if s["ns"] == 0:
        return False
    d.out["pos"] = K_seeds.seed_centers(s["seeds"], s["ns"], q["center"])
    return True


def _stage_regions(d: _Decode) -> bool:
    """Vertex regions: seed basins, then the BDF-weighted multi-source shortest-path flood."""
    g, nq, ns, opt, s = d.out["graph"], d.out["nq"], d.out["ns"], d.opt, d.out["seeds"]
    wts = K_sssp.edge_weights(g["row"], g["col"], d.out["f_flood"], nq, g["ne"], opt["alpha"])
    sources = s.get("basin_seed") if opt["owners"] == "basins" else None
    ff = K_sssp.flood_fill(g["row"], g["col"], wts, s["seeds"], nq, ns, delta=float(opt["delta"]),
                           max_iters=opt["max_iterations"], use_graph=opt["use_graph"], source_owner=sources)
    d.out.update(weights=wts, flood=ff)
    d.report.update(iterations=ff["iterations"], relaxations=ff["relaxations"], capped=ff["capped"],
                    flood_graph=int(ff["graph"]))
    return True


def _stage_faces(d: _Decode) -> bool:
    """Mesh edges where regions meet, faces from their 3- and 4-cycles, 3-/4-edge holes filled."""
    g, q, nq, ns, ff = d.out["graph"], d.out["quads"], d.out["nq"], d.out["ns"], d.out["flood"]
    e = K_faces.mesh_edges(g["row"], g["col"], ff["owner"], nq, read_count=False)   # extract_faces reads it
    fc = K_faces.extract_faces(g["row"], g["col"], ff["owner"], e["keys"], e["count"], q["normal"], q["sign"],
                               d.out["pos"], nq)
    e["ne"] = fc["ne"]
    d.out["edges"] = e
    d.report["edges"] = e["ne"]
    d.fill = K_holes.MAX_K if d.opt["fill_holes"] is True else int(d.opt["fill_holes"])   # largest hole filled
    boundary = None
    if d.fill >= 3:     # the boundary left by the 3-edge fills is the 4-edge fills' (no sort, no read)
        fc["tris"], fc["nt"], d.report["filled_holes"], *rest = K_holes.fill_holes3(
            fc["tris"], fc["nt"], fc["quads"], fc["nquads"], ns, next_boundary=d.fill >= 4)
        boundary = rest[0] if rest else None
    if d.fill >= 4:
        d.fill4_first = fc["nt"]      # the 4-edge holes' triangles follow, two per hole
        fc["tris"], fc["nt"], d.report["filled_holes4"] = K_holes.fill_holes4(fc["tris"], fc["nt"], fc["quads"],
                                                                               fc["nquads"], ns, d.out["pos"],
                                                                               boundary=boundary)
    d.out["faces"] = fc
    return True


def _stage_placement(d: _Decode) -> bool:
    """Vertex positions at sub-voxel accuracy from each region's BDF samples and faces."""
    q, g, nq, ns, opt = d.out["quads"], d.out["graph"], d.out["nq"], d.out["ns"], d.opt
    ff, s, fc, f = d.out["flood"], d.out["seeds"], d.out["faces"], q["quad_bdf"]
    if d.noisy and opt["anchor_smooth"] > 0:
        f_anchor = K_seeds.smooth(f, g["row"], g["col"], nq, opt["anchor_smooth"])
        d.start = K_place.anchor_nodes(g["row"], g["col"], f_anchor, ff["owner"], s["seeds"], ns, opt["anchor_hops"])
    # the nodes of each seed, sorted once for the placement, the hole fills and the flips
    if opt["placement"] in ("fit", "regress") or d.fill >= 4 or opt["flip_edges"]:
        d.owner_rows = K_owners.owner_csr(ff["owner"], nq, ns)
    if d.fill >= 4 or opt["flip_edges"]:      # the samples in owner order, gathered once for both
        d.samples = K_owners.owner_samples(d.owner_rows[1], q["crossing"], f, nq)
    if opt["placement"] in ("fit", "regress"):
        d.out["pos"] = d.fit_positions()
    elif opt["placement"] == "crossing":
        d.out["pos"] = K_place.place_vertices(s["seeds"], ns, q["crossing"], f, ff["owner"], nq, fc["tris"], fc["nt"],
                                              d.voxel, iterations=0, start=d.start)
    return True


def _stage_holes_and_flips(d: _Decode) -> bool:
    """The 4-edge holes' diagonals and the 5-8-edge holes (need the placed vertices), then the
    edge flips the BDF samples prefer."""
    q, nq, ns, opt, ff, fc = d.out["quads"], d.out["nq"], d.out["ns"], d.opt, d.out["flood"], d.out["faces"]
    pos, f, rep = d.out["pos"], q["quad_bdf"], d.report
    if rep["filled_holes4"]:     # needs the placed vertices, before the flips see the new edges
        fc["tris"], fc["nt"], rep["switched_fill_diagonals"], rep["reopened_holes4"] = \
            K_holes.choose_fill_diagonals(fc["tris"], fc["nt"], d.fill4_first, rep["filled_holes4"], pos,
                                          q["crossing"], f, ff["owner"], nq, ns, d.voxel,
                                          owner_rows=d.owner_rows, samples=d.samples)
    if d.fill >= K_holes.MIN_K:
        fc["tris"], fc["nt"], rep["filled_holes_k"], _ = K_holes.fill_holes_k(
            fc["tris"], fc["nt"], fc["quads"], fc["nquads"], ns, pos, q["crossing"], f, ff["owner"], nq,
            d.voxel, max_k=d.fill, owner_rows=d.owner_rows, samples=d.samples)
    if opt["flip_edges"]:
        fc["tris"], rep["flipped_edges"], _ = K_flips.flip_edges(
            fc["tris"], fc["nt"], fc["quads"], fc["nquads"], pos, q["crossing"], f, ff["owner"], nq, ns,
            d.voxel, owner_rows=d.owner_rows, samples=d.samples)
    return True


def _stage_orientation(d: _Decode) -> bool:
    """Faces reversed where most neighbours disagree, then each patch oriented one way."""
    fc = d.out["faces"]
    if d.opt["repair_orientation"]:
        d.report["reoriented_faces"], d.report["inconsistent_edges"], d.report["inconsistent_edges_voted"] = \
            K_orient.repair_orientation(fc["tris"], fc["nt"], fc["quads"], fc["nquads"])
    return True


def _stage_refit(d: _Decode) -> bool:
    """Clean fields: the vertices whose fit failed fitted again on the final faces from fewer
    samples, the fitted ones kept fixed (before the off-surface test, which reads positions)."""
    refit = _refit_min_samples(d.opt["refit_min_samples"], d.noisy)
    fc = d.out["faces"]
    if refit > 0 and d.opt["placement"] == "regress" and fc["nt"] > 0:
        q, pos = d.out["quads"], d.out["pos"]
        fitted = K_place.fitted_vertices(pos, d.out["seeds"]["seeds"], d.out["ns"], q["crossing"], d.start)
        d.out["pos"] = d.fit_positions(refit, fixed=(pos, fitted))
    return True


def _stage_cleanup(d: _Decode) -> bool:
    """Clean fields: faces that leave the band of surface voxels dropped."""
    drop, fc = d.opt["drop_off_surface"], d.out["faces"]
    if drop is True or (drop == "auto" and not d.noisy):
        lo, h = _frame(d.grid) if d.union is None else (d.union.lo, d.union.h)
        vertex_sample, stride = None, 0
        if d.union is not None:
            vertex_sample, stride = d.union.sample_voxels(d.out).vertex_sample, d.union.stride
        fc["tris"], fc["nt"], fc["quads"], fc["nquads"], d.report["off_surface_faces"] = \
            K_offsurface.drop_off_surface(fc["tris"], fc["nt"], fc["quads"], fc["nquads"], d.out["pos"],
                                          d.out["keys"], len(d.grid), d.grid.resolution, lo, h, vertex_sample, stride,
                                          d.out["quads"]["key_table"])
    return True


def _stage_stats(d: _Decode) -> bool:
    """The report's face and edge counts."""
    fc = d.out["faces"]
    for key in ("junction3", "junction4", "junction5", "open3", "k4"):
        d.report[key] = fc[key]
    per_sample = {}
    if d.union is not None:     # a batch's counts are lists, one a sample (decode_batch splits them)
        per_sample = dict(vertex_sample=d.union.sample_voxels(d.out).vertex_sample, samples=d.union.count)
    d.report.update(K_faces.face_edge_stats(fc["tris"], fc["nt"], fc["quads"], fc["nquads"], d.out["ns"], **per_sample))
    return True


#: The decoder, stage by stage: (name in ``report["times"]``, function). A stage returning False
#: ends the decode early (no quads, no seeds): the mesh is then empty.
STAGES = (("quads", _stage_quads), ("dual_graph", _stage_dual_graph), ("nms", _stage_seeds),
          ("sssp", _stage_regions), ("faces", _stage_faces), ("place", _stage_placement),
          ("flips", _stage_holes_and_flips), ("orient", _stage_orientation), ("refit", _stage_refit),
          ("off_surface", _stage_cleanup), ("stats", _stage_stats))


def _new_report(n_voxels: int) -> dict:
    return dict(voxels=n_voxels, quads=0, missing_quads=0, nodes=0, graph_edges=0, boundary_sides=0,
                nonmanifold_sides=0, restored_crossings=0, seeds=0, iterations=0, relaxations=0, capped=0,
                flood_graph=0, unreached=0, edges=0, faces=0, triangles=0, quads_out=0, vertices=0, isolated_seeds=0,
                junction3=0, junction4=0, junction5=0, open3=0, k4=0, boundary_edges=0,
                nonmanifold_edges=0, holes=0, local_maxima=0, merge_rounds=0, out_of_range=0.0, noisy=0,
                filled_holes=0, filled_holes4=0, switched_fill_diagonals=0, reopened_holes4=0, filled_holes_k=0,
                flipped_edges=0, reoriented_faces=0, inconsistent_edges=0, inconsistent_edges_voted=0,
                off_surface_faces=0, times={})


def _run_stages_timed(grid: BDFGrid, opt: dict, clock: _StageClock, union: _Union | None = None) -> dict:
    report = _new_report(len(grid))
    out = dict(report=report)
    if len(grid) == 0:
        return out
    d = _Decode(grid, opt, report, out, union)
    with on_device(grid.device):
        for name, stage in STAGES:
            t0 = clock.now()
            go_on = stage(d)
            clock.lap(name, t0)
            if not go_on:
                return out
    out.pop("views", None)
    report["unreached"] = int((wp.to_torch(out["flood"]["owner"])[:out["nq"]] < 0).sum())
    return out


