"""BDF decoder: sparse grid -> native triangle mesh, and the plain Dual Contouring mesh.

Pipeline (one Warp module per stage, see ``kernels/``):

1. ``dc_quads``   one DC quad per intersected edge whose four voxels exist;
2. ``dual_graph`` node = quad (at its centre, carrying the edge's BDF), edge = shared quad side;
3. ``nms``        seeds = persistent BDF maxima (or k-hop maxima) above a threshold, with their
                  steepest-ascent basins, then sub-voxel placement;
4. ``sssp``       multi-source delta-stepping shortest paths with w(u, v) = exp(alpha (f(v) - f(u)))
                  from the seeds' basins (or the seeds alone) into the nodes of unseeded basins;
                  owners by 64-bit atomic min of (distance bits, seed id);
5. ``faces``      mesh edges = owner pairs across fronts; faces = 3-cycles (4-cycles without a
                  recovered diagonal) that have a junction of their owners, oriented by the
                  parity-oriented DC normals; holes of exactly 3 boundary edges are closed.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import torch
import warp as wp

from ._wp import init_warp, on_device, wa
from .grid import BDFGrid
from .kernels import dc_quads as K_quads
from .kernels import dual_graph as K_graph
from .kernels import faces as K_faces
from .kernels import flips as K_flips
from .kernels import holes as K_holes
from .kernels import nms as K_nms
from .kernels import offsurface as K_offsurface
from .kernels import orient as K_orient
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
DEFAULTS = dict(
    repair_crossings=True,
    nms_hops=1,
    threshold=0.6,
    alpha=100.0,
    delta=math.inf,
    placement="regress",
    fit_iterations=3,
    fit_radius=1.0,
    fit_reach="auto",
    refit_min_samples="auto",
    fit_noise_radius=8.0,
    anchor_smooth=2,
    anchor_hops=8,
    nonmanifold="match",
    nonmanifold_bend="auto",
    rescue_isolated=True,
    nms_smooth=0,
    persistence_smooth=4,
    persistence_sigmas=5.0,
    persistence=0.25,
    protect="auto",
    nms_climb=2,
    flood_smooth=0,
    keep_isolated=False,
    fill_holes=True,
    flip_edges=True,
    repair_orientation=True,
    drop_off_surface="auto",
    owners="basins",
    use_graph=True,
    max_iterations=None,
)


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
# ((5, 0.5) 0.749, (20, 2) 0.749). Sweep: benchmarks/results/decode-quality-log.md, step 18.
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


def _quads_and_keys(grid, w, repair: bool = False):
    """Sorted voxel keys and the DC quads; ``repair`` first restores dropped crossings
    (kernels/repair.py), counted in ``q["restored"]``."""
    keys, unsorted = K_quads.voxel_keys(w["coords"])
    if unsorted:
        raise ValueError(f"grid.coords must be strictly increasing in lexicographic order "
                         f"(found {unsorted} out-of-order or repeated rows)")
    lo, h = _frame(grid)
    intersected, bdf, restored = w["intersected"], w["bdf"], 0
    if repair:
        slots = torch.nonzero(wp.to_torch(intersected).reshape(-1)).reshape(-1)
        intersected, bdf, restored = K_repair.restore_dropped_crossings(
            w["coords"], keys, len(grid), intersected, bdf, grid.resolution, wa(slots))
    q = K_quads.build_quads(w["coords"], keys, intersected, bdf, w["dual"], grid.resolution, lo, h)
    q["restored"] = restored
    return keys, q


# Peak device bytes per intersected edge (= dual-graph node) of decode(): 176-212 B measured (host
# RSS high-water, bunny 512/1024^3, Nefertiti 1024^3); twice that, so the check errs on the safe side.
DECODE_BYTES_PER_EDGE = 420
DECODE_BYTES_PER_VOXEL = 48


def estimate_decode_bytes(grid: BDFGrid) -> int:
    """Peak bytes ``decode(grid)`` allocates on the grid's device (an upper estimate)."""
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
    return float(1.4826 * d.median()) / math.sqrt(0.8)


def _smoothed_persistence_test(f, f_nms, row, col, nq: int, passes: int, sigmas: float):
    """The noisy field's second merge test for ``persistent_seeds``: (f_test, persistence_test,
    sigma), or (None, None, sigma) when the estimated noise is below MIN_NOISE_SIGMA.

    f_test is f_nms box-smoothed ``passes`` times; one pass averages 5 nodes, so after p passes
    i.i.d. noise is ~sigma / sqrt(1 + 4p), and a merge must descend less than ``sigmas`` of that.
    """
    fq = wp.to_torch(f)[:nq]
    sigma = _noise_sigma(fq, K_nms.smooth(f, row, col, nq, 1), nq)
    if sigma < MIN_NOISE_SIGMA:
        return None, None, sigma
    return K_nms.smooth(f_nms, row, col, nq, passes), sigmas * sigma / math.sqrt(1.0 + 4.0 * passes), sigma


def decode(grid: BDFGrid, **options) -> BDFMesh:
    """Decode a BDF grid into a native mesh.

    Args:
        grid: BDFGrid on CPU or CUDA (validated first). Outputs live on its device.
        **options: (defaults in ``DEFAULTS``, chosen on ground-truth grids of ../shared/meshes at
            512^3; see the README / benchmarks for the numbers)

            Grid
              repair_crossings (bool, True): restore an intersected flag that is missing where
                  all four lattice faces around its edge have an odd number of intersected
                  edges and its four voxels are in the grid (a flag a model dropped), with the
                  mean BDF of the intersected edges on those faces (``report["restored_crossings"]``).
                  Ground-truth grids have almost none (47 in 13M edges, 23 meshes at 512, means
                  unchanged). Flags cleared at random, 23 meshes at 512, recall without / with:
                  1 %, 0.847 / 0.853; 5 %, 0.792 / 0.822 (0.860 intact).
            Seeds (vertices)
              persistence (float, 0.25): a local BDF maximum is merged into a higher one it can
                  reach without descending more than this (0 = plain k-hop NMS). True vertices are
                  ~0.5 deep (the edge saddle is 1/2); sampling creases and noise make shallow ones.
                  Larger merges more noise but also vertices a couple of voxels apart.
              persistence_smooth (int, 4), persistence_sigmas (float, 5.0): on a noisy field only,
                  a basin merges only if its peak also descends less than ``persistence_sigmas``
                  noise sigmas of the smoothed field to the saddle on the field box-smoothed
                  ``persistence_smooth`` times (sigma estimated from the field itself,
                  ``report["noise_sigma"]``). A noise bump is one or two nodes wide and flattens
                  out; a real vertex that rises only 0.1-0.2 above a long edge passing beside it
                  (T-junctions, vertices near the end of a long edge) has a region of many nodes and
                  keeps its rise. Exact fields have ``protect`` for that. 0 = off. Measured, 23
                  meshes at sigma 0.05, recall / precision: off 0.686 / 0.700; 2 passes, 4 / 5 / 6
                  sigmas 0.702 / 0.696, 0.700 / 0.701, 0.698 / 0.703; 4 passes, 3 / 4 / 5 sigmas
                  0.699 / 0.689, 0.700 / 0.697, 0.700 / 0.702; 8 passes, 4 sigmas 0.695 / 0.693.
              protect ("auto" | float, "auto"): nodes with BDF >= protect are seeds that never
                  merge, even beside another such node (the encoder writes exactly 1.0 on every
                  matched vertex, so vertices a couple of voxels apart survive; a tie-break between
                  two adjacent marks used to drop one: Bob at 512, recall 0.710 -> 0.748).
                  "auto" = 1.0 on a clean field and math.inf (no protection) on a noisy one
                  (``report["noisy"]``: more than NOISY_SHARE of the node values lie outside
                  [1/3, 1], which a ground-truth field never does): with noise, every node near a
                  vertex whose value lands above 1 would be protected and become a seed (measured:
                  3221 seeds for 146 vertices on as_sphereWithHole at sigma 0.05). The price on
                  noisy fields is that vertices closer than ~2 voxels may merge.
              threshold (float, 0.6): minimum BDF of a seed. Higher drops weak (noisy) peaks, lower
                  keeps vertices whose peak value is degraded.
              nms_hops (int, 1): with persistence == 0, a seed must beat every node within k hops.
                  Larger k suppresses more spurious peaks but merges vertices closer than ~k voxels.
              nms_smooth (int, 0): box-smoothing passes before the seed search (for noisy fields);
                  nms_climb (int, 2): hops each smoothed k-hop seed then climbs on the raw BDF.
            Flood fill
              owners ("basins" | "seeds", "basins"): where the flood starts. "basins": every node
                  of a seed's basin (the nodes whose steepest ascent, after the persistence
                  merges, ends at that seed) starts owned by it, and the flood only labels the
                  nodes of basins below the threshold. On an exact field the basins are the
                  vertices' dominance regions (max barycentric rises toward the dominant vertex),
                  while weighted shortest paths can run downhill across a valley into a
                  neighbour's region (thin triangles, touching parts). Measured at 512 on Bob /
                  ant / cow / fandisk: recall 0.627 / 0.486 / 0.951 / 0.994 -> 0.710 / 0.688 /
                  0.968 / 1.000, at noise 0.05 0.156 / 0.192 / 0.874 / 0.990 -> 0.207 / 0.401 /
                  0.912 / 0.996. "seeds": the paper's flood from the seed nodes alone. With
                  ``persistence`` 0 (k-hop NMS, no basins) the flood always starts at the seeds.
              alpha (float >= 0, 100.0): w(u, v) = exp(alpha (f(v) - f(u))), exponent clamped to
                  [-40, 40]. Large alpha makes descending steps nearly free and ascending ones
                  costly, so fronts settle on the BDF valleys (the true edges) even on long thin
                  triangles; small alpha tends to hop-distance Voronoi cells. Noisy fields prefer less.
              delta (float, inf): delta-stepping bucket width; inf = frontier Bellman-Ford (fewest
                  rounds, the shortest trees here are tens of hops). Small buckets do less redundant
                  work but many more rounds. The result is the same up to float ties.
              flood_smooth (int, 0): box-smoothing passes of the field the flood runs on.
              max_iterations (int | None): flood-fill round cap (default 4 * nodes + 64); hitting it
                  is reported (``report["capped"]``), never a hang.
              use_graph (bool, True): on CUDA, run the flood-fill loop as one CUDA graph with a
                  conditional while node (no host sync per round); falls back to a host loop.
            Graph and faces
              nonmanifold ("match" | "all", "match"): at a quad side shared by 3-4 quads (touching or
                  crossing surfaces, thin parts) connect only the pairs most likely on one sheet
                  (a perfect matching; see nonmanifold_bend) instead of all pairs: fewer fronts
                  leak across sheets (precision) at a small recall cost on thin parts.
              nonmanifold_bend ("auto" | (w3, w4), "auto"): how much the matching also trusts
                  geometry: a pair's cost is its BDF jump plus w times the bend between the two
                  quads' planes (1 - |cos|), w3 at sides of 3 quads, w4 at sides of 4. Where two
                  surfaces cross, the quads of one sheet are nearly coplanar while the BDF of both
                  can be alike; noise in the BDF makes the jump alone a coin toss. "auto" =
                  NONMANIFOLD_BEND (exact fields) or NONMANIFOLD_BEND_NOISY (``report["noisy"]``).
                  Measured, 23 meshes at 512 (recall / precision): exact 0.847 / 0.860 ->
                  0.856 / 0.866, noise 0.05 0.706 / 0.701 -> 0.750 / 0.772; (0, 0) is the BDF alone.
              rescue_isolated (bool, True): with "match", a quad the matching leaves with no
                  edge at all (every side of it open or non-manifold) joins its cheapest
                  partner at each of its non-manifold sides. Such quads are rare (0.08 % of
                  quat_King's nodes) but often carry a vertex's peak, whose seed then had no
                  neighbours and no faces. Measured, 23 meshes at 512: recall 0.819 -> 0.823 exact,
                  0.562 -> 0.565 at noise 0.05, no mesh worse (ant 0.688 -> 0.741).
            Placement
              placement ("regress" | "fit" | "crossing" | "center", "regress"): "center" = the seed
                  quad's centre; "crossing" = the estimated crossing point of the seed's edge;
                  "fit" = least squares on m . x_s = m . p_a + m . (p - p_a) / f over the BDF samples
                  of the vertex's region and its decoded faces (kernels/nms.py); "regress" =
                  per face, ordinary least squares of f on the in-plane position of the samples in
                  the vertex's corner region (f = w_s there, linear), the vertex = where the level
                  lines f = 1 of its faces meet, on the faces' planes (from the DC normals). Both are
                  exact on clean fields; "regress" does not divide by a noisy f, needs no
                  neighbour positions, and drops faces whose samples fit much worse than the
                  others (wrong faces), so it stays sub-voxel under noise (as_sphereWithHole at
                  sigma 0.05: median 0.08 voxel against 2.3 for "fit"). ``fit_iterations`` (3)
                  rounds; a vertex is reset to its seed's crossing when the solution moves more
                  than ``fit_radius`` (1.0) voxels from it, or, on a noisy field, more than
                  ``fit_noise_radius`` (8.0) times noise / slope (the seed's own expected error,
                  noise and slope from the fit) when that is larger; a move along a gently
                  sloped face (long edges) is also kept while the BDF it predicts at the seed
                  changes by at most 8 noise sigmas (kernels/nms.py SEED_NOISE_SIGMAS) and it
                  stays within ``fit_noise_radius`` x noise / the gentlest slope. Larger radii let wrong fits
                  through; smaller ones keep noisy seeds where they are: the seed of a large face
                  sits up to ~5 voxels off at sigma 0.05 (c3d_suzanne). Measured at sigma 0.05,
                  6 clean meshes / 8 harder ones, mean recall: radius 3: 0.941 / 0.476, 8: 0.951 /
                  0.501, 16: 0.947 / 0.501.
              fit_reach ("auto" | voxels > 0, "auto"): "regress" fits a vertex from the samples
                  of its faces within this distance of it; "auto" = 64 on exact fields, every
                  sample (math.inf) on noisy ones. Why: the corner of a face hundreds of voxels
                  wide owns 10^5-10^6 samples, and the float32 sums over them drift (a cube's
                  corners at 512³: up to 0.71 voxel off, at 2048³ all eight reset to their seeds;
                  with the reach: 0.006 voxel). On noisy fields the far samples average the noise
                  down (23 meshes at 512, noise 0.05, recall: all 0.752, 64 voxels 0.751, 32
                  0.748); exact, all 0.8587, 32 0.8592, 64 0.8593, F@0.5 0.898 -> 0.904.
              refit_min_samples ("auto" | 0 | int >= 3, "auto"): "regress" only (ignored by the other
                  placements). After the flips and the orientation repair, the vertices whose fit
                  failed (left at their anchor or seed's crossing) are fitted once more on the final
                  faces, where a face counts with this many corner samples (0: no refit;
                  the placement that the hole fills and flips read keeps 6, and so do the
                  vertices it fitted). Why: a vertex of small or thin faces has few samples
                  in each face's corner, and on camelhead at 512³ 54 % of the vertices failed 6
                  and stayed at their seed's crossing (median 0.38 voxel off; fitted ones 0.003).
                  Fitting from fewer samples before the flips changed their decisions (min 3:
                  recall 0.7902 -> 0.7874 on 7 meshes); after them the faces are final and
                  better. "auto" = REFIT_MIN_SAMPLES (4) on exact fields, REFIT_NOISY (off) on
                  noisy ones. Measured, 23 meshes at 512, exact, F@0.5 / F@1: no refit 0.9076 /
                  0.9896, these vertices refitted at 4, the others fixed: 0.9184 / 0.9894 (F@0.5 up on 19 meshes,
                  down on none; recall and precision unchanged); every vertex refitted at 4:
                  0.9190 / 0.9896, at 3: 0.9220 / 0.9891, but kenney_plat_block-coin 1.000 ->
                  0.985. At noise 0.05 a refit of every vertex at 4 lowered recall 0.7561 -> 0.7550
                  and F@0.5 0.8001 -> 0.7978.
              anchor_smooth (int, 2), anchor_hops (int, 8): on a noisy field only, a vertex whose
                  fit is rejected falls back to the crossing of the node reached by climbing (at
                  most ``anchor_hops`` hops, inside the seed's own region) on the BDF box-smoothed
                  ``anchor_smooth`` times, instead of its raw seed's; 0 = the seed itself. The raw
                  maximum sits wherever the noise peaks among the nodes within ~2 sigma of 1
                  (noise / slope voxels off); the smoothed maximum is nearer the cone's apex but
                  biased on lopsided (small, uneven) faces, so the fit still starts at the seed.
                  Measured, 6 meshes at sigma 0.05: mean recall 0.655 -> 0.675, F@0.5 unchanged
                  (starting the fit there too: 0.681 but F@0.5 0.744 -> 0.715).
              keep_isolated (bool, False): keep seeds that end up in no face as isolated vertices.
              fill_holes (bool | int, True = 8): the largest hole closed (3..8 edges; False: none).
                  Close every hole bounded by exactly 3 boundary edges that
                  belong to 3 different faces with a triangle (``report["filled_holes"]``): the
                  three regions of a small or thin triangle can miss a common junction node
                  although all its edges were found (clean fields: 60 of 70 such holes on c3d_cow
                  and 109 of 114 on c3d_cheburashka were original faces); then every hole of
                  exactly 4 boundary edges of 4 faces, neither diagonal an edge yet, with two
                  triangles split along the diagonal its BDF samples prefer, reopened when
                  neither split explains them (``filled_holes4``, ``switched_fill_diagonals``,
                  ``reopened_holes4``; 23 meshes at 512, exact fields: recall 0.838 -> 0.845,
                  precision 0.861 -> 0.860); then, after placement, the holes of 5-8 edges with
                  the triangulation that best predicts their samples (kernels/holes.py,
                  ``filled_holes_k``; recall 0.845 -> 0.847). False keeps only junction-supported
                  faces (a real triangular or square hole stays open; on clean fields the
                  off-surface test also reopens a filled hole wider than about two voxels).
              flip_edges (bool, True): re-triangulate a quad of two output triangles when the
                  quad's BDF samples are clearly better explained by the other diagonal
                  (``report["flipped_edges"]``): the fronts of a thin quad's two opposite vertices
                  can meet the short way. Measured, 23 meshes at 512: recall 0.725 -> 0.753 on
                  exact fields, 0.460 -> 0.502 at noise 0.05; no mesh got worse. A flip needs a
                  gain of 2 noise standard deviations (3 gave 0.837 instead of 0.839 later).
                  Pairs whose orientation disagrees (a sliver's vote went wrong) and pairs folded
                  over their edge by less than a voxel are candidates too (measured: recall
                  0.856 -> 0.859 exact, 0.750 -> 0.752 at noise 0.05, no mesh worse).
              repair_orientation (bool, True): reverse the faces most of whose neighbours walk
                  their shared edges the same way, then orient each patch of faces joined by
                  two-face edges one way (kernels/orient.py; ``report["reoriented_faces"]``,
                  ``report["inconsistent_edges"]`` left after, ``inconsistent_edges_voted``
                  before). Face recall does not see orientation; renderers and normals do
                  (23 meshes at 512, exact: 31.1k such edges -> 344, 16 meshes fully consistent;
                  1-254 ms on the CPU).
              drop_off_surface ("auto" | bool, "auto"): remove faces that leave the surface voxels
                  (a sample of the face with no grid voxel within one voxel;
                  ``report["off_surface_faces"]``, kernels/offsurface.py). Where separate parts
                  cross or touch, vertex regions leak from one part into the other and faces span
                  the empty space between them. The removed faces leave holes, so precision rises
                  and the Chamfer distance can grow. "auto" = on for clean fields, off for noisy
                  ones (``report["noisy"]``). Measured at 512: exact fields, 23 meshes, precision
                  0.771 -> 0.809, recall unchanged, median CD over 40 meshes 3.64e-5 -> 3.72e-5;
                  at noise 0.05 vertices sat a few voxels off, so it also dropped roughly right
                  faces (Bob 1120 -> 515 faces, CD x3; 40-mesh median CD 4.8e-5 -> 5.9e-5).
                  Re-measured with today's noisy placement (sigma 0.05, 40 meshes): recall
                  unchanged, precision 0.702 -> 0.736, median CD 3.47e-5 -> 4.04e-5: pass True
                  on noisy fields to trade a closed surface for fewer wrong faces.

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
    unknown = set(options) - set(DEFAULTS)
    if unknown:
        raise TypeError(f"unknown decode option(s) {sorted(unknown)}; valid: {sorted(DEFAULTS)}")
    opt = {**DEFAULTS, **options}
    k = opt["nms_hops"]
    if not isinstance(k, int) or isinstance(k, bool) or k < 1:
        raise ValueError(f"nms_hops must be an int >= 1, got {k!r}")
    pr = opt["protect"]
    if pr != "auto" and (not isinstance(pr, (int, float)) or isinstance(pr, bool) or pr != pr):
        raise ValueError(f"protect must be 'auto' or a number (math.inf: no protection), got {pr!r}")
    for name in ("threshold", "alpha", "persistence"):
        if not isinstance(opt[name], (int, float)) or not math.isfinite(opt[name]):
            raise ValueError(f"{name} must be a finite number, got {opt[name]!r}")
    if opt["alpha"] < 0:
        # a negative alpha makes climbing cheap: the fronts would race up the peaks, not settle in valleys
        raise ValueError(f"alpha must be >= 0 (0: hop-count Voronoi cells), got {opt['alpha']!r}")
    fr = opt["fit_radius"]
    if not isinstance(fr, (int, float)) or not math.isfinite(fr) or fr <= 0:
        raise ValueError(f"fit_radius must be a finite number > 0 (voxels), got {fr!r}")
    fre = opt["fit_reach"]
    if fre != "auto" and (not isinstance(fre, (int, float)) or isinstance(fre, bool) or math.isnan(fre) or fre <= 0):
        raise ValueError(f"fit_reach must be 'auto' or a number > 0 (voxels; math.inf: every sample), got {fre!r}")
    rms = opt["refit_min_samples"]
    if rms != "auto" and (not isinstance(rms, int) or isinstance(rms, bool) or rms < 0 or rms in (1, 2)):
        raise ValueError(f"refit_min_samples must be 'auto', 0 (no refit) or an int >= 3 (a face fit has "
                         f"3 unknowns), got {rms!r}")
    fnr = opt["fit_noise_radius"]
    if not isinstance(fnr, (int, float)) or isinstance(fnr, bool) or not math.isfinite(fnr) or fnr < 0:
        raise ValueError(f"fit_noise_radius must be a finite number >= 0, got {fnr!r}")
    if opt["persistence"] < 0:
        raise ValueError(f"persistence must be >= 0, got {opt['persistence']!r}")
    ps = opt["persistence_sigmas"]
    if not isinstance(ps, (int, float)) or isinstance(ps, bool) or not math.isfinite(ps) or ps < 0:
        raise ValueError(f"persistence_sigmas must be a finite number >= 0, got {ps!r}")
    for name in ("fit_iterations", "nms_smooth", "flood_smooth", "nms_climb", "anchor_smooth", "anchor_hops",
                 "persistence_smooth"):
        if not isinstance(opt[name], int) or isinstance(opt[name], bool) or opt[name] < 0:
            raise ValueError(f"{name} must be an int >= 0, got {opt[name]!r}")
    if opt["drop_off_surface"] not in ("auto", True, False):
        raise ValueError(f"drop_off_surface must be 'auto', True or False, got {opt['drop_off_surface']!r}")
    for name in ("repair_crossings", "flip_edges", "repair_orientation", "rescue_isolated"):
        if not isinstance(opt[name], bool):
            raise ValueError(f"{name} must be a bool, got {opt[name]!r}")
    fh = opt["fill_holes"]
    if not (isinstance(fh, bool) or (isinstance(fh, int) and 3 <= fh <= K_holes.MAX_K)):
        raise ValueError(f"fill_holes must be a bool or an int 3..{K_holes.MAX_K} (the largest hole filled), "
                         f"got {fh!r}")
    if opt["owners"] not in ("basins", "seeds"):
        raise ValueError(f"owners must be 'basins' or 'seeds', got {opt['owners']!r}")
    if opt["nonmanifold"] not in ("match", "all"):
        raise ValueError(f"nonmanifold must be 'match' or 'all', got {opt['nonmanifold']!r}")
    _check_bend(opt["nonmanifold_bend"])
    mi = opt["max_iterations"]
    if mi is not None and (not isinstance(mi, int) or isinstance(mi, bool) or mi < 1):
        raise ValueError(f"max_iterations must be None or an int >= 1, got {mi!r}")
    delta = opt["delta"]
    if not isinstance(delta, (int, float)) or not (delta > 0):
        raise ValueError(f"delta must be > 0 (math.inf for Bellman-Ford), got {delta!r}")
    if opt["placement"] not in PLACEMENTS:
        raise ValueError(f"placement must be one of {sorted(PLACEMENTS)}, got {opt['placement']!r}")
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


def _check_bend(bend):
    """``nonmanifold_bend`` is "auto" or two finite weights >= 0."""
    if isinstance(bend, str) and bend == "auto":
        return
    ok = isinstance(bend, (tuple, list)) and len(bend) == 2 and all(
        isinstance(w, (int, float)) and not isinstance(w, bool) and math.isfinite(w) and w >= 0 for w in bend)
    if not ok:
        raise ValueError(f"nonmanifold_bend must be 'auto' or two finite weights >= 0 (w3, w4), got {bend!r}")


def mesh_from_stages(st: dict, device, keep_isolated: bool = False) -> BDFMesh:
    """The BDFMesh of a ``_run_stages`` result: seeds used by a face become the vertices, renumbered.

    (Benchmarks that need the intermediates and the mesh call ``_run_stages`` once and this.)
    """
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


def _run_stages_timed(grid: BDFGrid, opt: dict, clock: _StageClock) -> dict:
    device = grid.device
    report = dict(voxels=len(grid), quads=0, missing_quads=0, nodes=0, graph_edges=0, boundary_sides=0,
                  nonmanifold_sides=0, restored_crossings=0, seeds=0, iterations=0, relaxations=0, capped=0,
                  flood_graph=0,
                  unreached=0,
                  edges=0, faces=0, triangles=0, quads_out=0, vertices=0, isolated_seeds=0,
                  junction3=0, junction4=0, junction5=0, open3=0, k4=0, boundary_edges=0,
                  nonmanifold_edges=0, holes=0, local_maxima=0, merge_rounds=0, out_of_range=0.0, noisy=0,
                  filled_holes=0, filled_holes4=0, switched_fill_diagonals=0, reopened_holes4=0, filled_holes_k=0,
                  flipped_edges=0, reoriented_faces=0, inconsistent_edges=0, inconsistent_edges_voted=0,
                  off_surface_faces=0)
    times = {}
    report["times"] = times
    out = dict(report=report)
    if len(grid) == 0:
        return out
    tensors, w = _views(grid)
    out["tensors"] = tensors      # keeps the zero-copy views' storage alive
    with on_device(device):
        t0 = clock.now()
        keys, q = _quads_and_keys(grid, w, repair=opt["repair_crossings"])
        nq = q["nq"]
        out.update(keys=keys, quads=q, nq=nq)
        report.update(quads=nq, missing_quads=q["missing"], nodes=nq, restored_crossings=q["restored"])
        clock.lap("quads", t0)
        if nq == 0:
            return out

        t0 = clock.now()
        # A ground-truth field lies in [1/3, 1] exactly (the encoder writes max barycentrics);
        # noise (a model's output) puts values outside it. The share outside decides "auto".
        fq = wp.to_torch(q["quad_bdf"])[:nq]
        out_of_range = float(((fq > 1.0 + 1e-6) | (fq < 1.0 / 3.0 - 1e-6)).float().mean())
        noisy = out_of_range > NOISY_SHARE
        report.update(out_of_range=out_of_range, noisy=int(noisy))
        bend = opt["nonmanifold_bend"]
        if bend == "auto":
            bend = NONMANIFOLD_BEND_NOISY if noisy else NONMANIFOLD_BEND
        g = K_graph.build_dual_graph(w["coords"], keys, q["quad_of_edge"], grid.resolution, nq, f=q["quad_bdf"],
                                     match=opt["nonmanifold"] == "match", rescue=opt["rescue_isolated"],
                                     normal=q["normal"], bend=bend)
        out["graph"] = g
        report.update(graph_edges=g["ne"] // 2, boundary_sides=g["boundary_sides"],
                      nonmanifold_sides=g["nonmanifold_sides"])
        clock.lap("dual_graph", t0)

        t0 = clock.now()
        f = q["quad_bdf"]
        protect = opt["protect"]
        if protect == "auto":
            protect = math.inf if noisy else 1.0
        f_nms = K_nms.smooth(f, g["row"], g["col"], nq, opt["nms_smooth"])
        f_flood = K_nms.smooth(f, g["row"], g["col"], nq, opt["flood_smooth"])
        out.update(f_nms=f_nms, f_flood=f_flood)
        if opt["persistence"] > 0:
            f_test = pers_test = None
            if noisy and opt["persistence_smooth"] > 0:
                f_test, pers_test, report["noise_sigma"] = _smoothed_persistence_test(
                    f, f_nms, g["row"], g["col"], nq, opt["persistence_smooth"], opt["persistence_sigmas"])
            s = K_nms.persistent_seeds(f_nms, g["row"], g["col"], nq, opt["threshold"], opt["persistence"],
                                       protect=protect, f_test=f_test, persistence_test=pers_test)
            report.update(local_maxima=s["local_maxima"], merge_rounds=s["merge_rounds"])
        else:
            s = K_nms.find_seeds(f_nms, g["row"], g["col"], nq, opt["nms_hops"], opt["threshold"], f_peak=f,
                                 climb=opt["nms_climb"] if opt["nms_smooth"] > 0 else 0)
        ns = s["ns"]
        out.update(seeds=s, ns=ns)
        report["seeds"] = ns
        if ns == 0:
            return out
        pos = K_nms.seed_centers(s["seeds"], ns, q["center"])
        clock.lap("nms", t0)

        t0 = clock.now()
        wts = K_sssp.edge_weights(g["row"], g["col"], f_flood, nq, g["ne"], opt["alpha"])
        sources = s.get("basin_seed") if opt["owners"] == "basins" else None
        ff = K_sssp.flood_fill(g["row"], g["col"], wts, s["seeds"], nq, ns, delta=float(opt["delta"]),
                               max_iters=opt["max_iterations"], use_graph=opt["use_graph"], source_owner=sources)
        out.update(weights=wts, flood=ff)
        report.update(iterations=ff["iterations"], relaxations=ff["relaxations"], capped=ff["capped"],
                      flood_graph=int(ff["graph"]))
        clock.lap("sssp", t0)

        t0 = clock.now()
        e = K_faces.mesh_edges(g["row"], g["col"], ff["owner"], nq)
        out["edges"] = e
        report["edges"] = e["ne"]
        fc = K_faces.extract_faces(g["row"], g["col"], ff["owner"], e["keys"], e["ne"], q["normal"], q["sign"],
                                   pos, nq)
        fill = K_holes.MAX_K if opt["fill_holes"] is True else int(opt["fill_holes"])   # largest hole filled
        if fill >= 3:
            fc["tris"], fc["nt"], report["filled_holes"] = K_faces.fill_holes3(fc["tris"], fc["nt"], fc["quads"],
                                                                                fc["nquads"], ns)
        if fill >= 4:
            fill4_first = fc["nt"]      # the 4-edge holes' triangles follow, two per hole
            fc["tris"], fc["nt"], report["filled_holes4"] = K_faces.fill_holes4(fc["tris"], fc["nt"], fc["quads"],
                                                                             fc["nquads"], ns, pos)
        out["faces"] = fc
        clock.lap("faces", t0)

        t0 = clock.now()
        start = None
        if noisy and opt["anchor_smooth"] > 0:
            f_anchor = K_nms.smooth(f, g["row"], g["col"], nq, opt["anchor_smooth"])
            start = K_nms.anchor_nodes(g["row"], g["col"], f_anchor, ff["owner"], s["seeds"], ns,
                                       opt["anchor_hops"])
        # the nodes of each seed, sorted once for the placement, the hole fills and the flips
        owner_rows = samples = None
        if opt["placement"] in ("fit", "regress") or fill >= 4 or opt["flip_edges"]:
            owner_rows = K_flips.owner_csr(ff["owner"], nq, ns)
        if fill >= 4 or opt["flip_edges"]:      # the samples in owner order, gathered once for both
            samples = K_flips.owner_samples(owner_rows[1], q["crossing"], f, nq)

        def fit_positions(min_samples: int = 6, fixed=None):
            """The "fit" / "regress" placement over the current faces."""
            return K_nms.place_vertices(s["seeds"], ns, q["crossing"], f, ff["owner"], nq, fc["tris"], fc["nt"],
                                        float(grid.voxel_size.max()), iterations=opt["fit_iterations"],
                                        radius_voxels=opt["fit_radius"], mode=opt["placement"], normal=q["normal"],
                                        noise_radius=opt["fit_noise_radius"] if noisy else 0.0, start=start,
                                        owner_rows=owner_rows, reach_voxels=_fit_reach(opt["fit_reach"], noisy),
                                        min_samples=min_samples, fixed=fixed)

        if opt["placement"] in ("fit", "regress"):
            pos = fit_positions()
        elif opt["placement"] == "crossing":
            pos = K_nms.place_vertices(s["seeds"], ns, q["crossing"], f, ff["owner"], nq, fc["tris"], fc["nt"],
                                       float(grid.voxel_size.max()), iterations=0, start=start)
        out["pos"] = pos
        clock.lap("place", t0)
        t0 = clock.now()
        if report["filled_holes4"]:     # needs the placed vertices, before the flips see the new edges
            fc["tris"], fc["nt"], report["switched_fill_diagonals"], report["reopened_holes4"] = \
                K_flips.choose_fill_diagonals(fc["tris"], fc["nt"], fill4_first, report["filled_holes4"], pos,
                                              q["crossing"], f, ff["owner"], nq, ns, float(grid.voxel_size.max()),
                                              owner_rows=owner_rows, samples=samples)
        if fill >= K_holes.MIN_K:
            fc["tris"], fc["nt"], report["filled_holes_k"], _ = K_holes.fill_holes_k(
                fc["tris"], fc["nt"], fc["quads"], fc["nquads"], ns, pos, q["crossing"], f, ff["owner"], nq,
                float(grid.voxel_size.max()), max_k=fill, owner_rows=owner_rows, samples=samples)
        if opt["flip_edges"]:
            fc["tris"], report["flipped_edges"], _ = K_flips.flip_edges(
                fc["tris"], fc["nt"], fc["quads"], fc["nquads"], pos, q["crossing"], f, ff["owner"], nq, ns,
                float(grid.voxel_size.max()), owner_rows=owner_rows, samples=samples)
        clock.lap("flips", t0)
        t0 = clock.now()
        if opt["repair_orientation"]:
            report["reoriented_faces"], report["inconsistent_edges"], report["inconsistent_edges_voted"] = \
                K_orient.repair_orientation(fc["tris"], fc["nt"], fc["quads"], fc["nquads"])
        clock.lap("orient", t0)
        t0 = clock.now()
        refit = _refit_min_samples(opt["refit_min_samples"], noisy)
        if refit > 0 and opt["placement"] == "regress" and fc["nt"] > 0:
            # the vertices whose fit failed take a fit from the final faces and fewer samples a face;
            # the fitted ones stay fixed (see the option). Before the off-surface test, which reads
            # the positions.
            fitted = K_nms.fitted_vertices(pos, s["seeds"], ns, q["crossing"], start)
            pos = out["pos"] = fit_positions(refit, fixed=(pos, fitted))
        clock.lap("refit", t0)
        t0 = clock.now()
        drop = opt["drop_off_surface"]
        if drop is True or (drop == "auto" and not noisy):
            lo, h = _frame(grid)
            fc["tris"], fc["nt"], fc["quads"], fc["nquads"], report["off_surface_faces"] = \
                K_offsurface.drop_off_surface(fc["tris"], fc["nt"], fc["quads"], fc["nquads"], pos, keys, len(grid),
                                              grid.resolution, lo, h)
        clock.lap("off_surface", t0)
        for key in ("junction3", "junction4", "junction5", "open3", "k4"):
            report[key] = fc[key]
        t0 = clock.now()
        report.update(K_faces.face_edge_stats(fc["tris"], fc["nt"], fc["quads"], fc["nquads"], ns))
        clock.lap("stats", t0)
    report["unreached"] = int((wp.to_torch(ff["owner"])[:nq] < 0).sum())
    return out


PLACEMENTS = {"center", "crossing", "fit", "regress"}
