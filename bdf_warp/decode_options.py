"""Decoder options: one frozen dataclass that validates every option in one place.

``bdf_warp.decode(grid, **options)`` and ``bdf_warp.decode_stages(grid, options)`` build a
:class:`DecodeOptions` from keyword arguments or a mapping; unknown names are a ``TypeError``,
bad values a ``ValueError`` naming the option.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Mapping

from .kernels import holes as K_holes

PLACEMENTS = {"center", "crossing", "fit", "regress"}


@dataclass(frozen=True)
class DecodeOptions:
    """Options of :func:`bdf_warp.decode` (defaults chosen on ground-truth grids of
    ../shared/meshes at 512^3; the measurements behind each are quoted with it).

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
          of the vertex's region and its decoded faces (kernels/placement.py); "regress" =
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
          changes by at most 8 noise sigmas (kernels/placement.py SEED_NOISE_SIGMAS) and it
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
      noisy ("auto" | bool, "auto"): which defaults the "auto" options above take. "auto"
          decides from the field (more than NOISY_SHARE of the node values outside [1/3, 1]);
          True / False force the noisy / clean ones. A VAE's prediction is smooth and lies
          inside [1/3, 1], so "auto" reads it as clean.
    """

    repair_crossings: bool = True
    nms_hops: int = 1
    threshold: float = 0.6
    alpha: float = 100.0
    delta: float = math.inf
    placement: str = "regress"
    fit_iterations: int = 3
    fit_radius: float = 1.0
    fit_reach: float | str = "auto"
    refit_min_samples: int | str = "auto"
    fit_noise_radius: float = 8.0
    anchor_smooth: int = 2
    anchor_hops: int = 8
    nonmanifold: str = "match"
    nonmanifold_bend: str | tuple = "auto"
    rescue_isolated: bool = True
    persistence_smooth: int = 4
    persistence_sigmas: float = 5.0
    persistence: float = 0.25
    protect: float | str = "auto"
    keep_isolated: bool = False
    fill_holes: bool | int = True
    flip_edges: bool = True
    repair_orientation: bool = True
    drop_off_surface: bool | str = "auto"
    noisy: bool | str = "auto"
    owners: str = "basins"
    use_graph: bool = True
    max_iterations: int | None = None

    def __post_init__(self):
        opt = self.as_dict()
        k = opt["nms_hops"]
        if not isinstance(k, int) or isinstance(k, bool) or k < 1:
            raise ValueError(f"nms_hops must be an int >= 1, got {k!r}")
        nz = opt["noisy"]
        if nz != "auto" and not isinstance(nz, bool):
            raise ValueError(f"noisy must be 'auto', True or False, got {nz!r}")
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
        for name in ("fit_iterations", "anchor_smooth", "anchor_hops",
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

    def as_dict(self) -> dict:
        """The options as a plain dict (what the stage functions read)."""
        return asdict(self)

    @classmethod
    def from_mapping(cls, options: "DecodeOptions | Mapping | None" = None, **overrides) -> "DecodeOptions":
        """Options from a DecodeOptions, a (partial) mapping and/or keyword overrides.

        Raises:
            TypeError: an unknown option name, or ``options`` of another type.
            ValueError: a bad value (the message names the option).
        """
        if options is None:
            base = {}
        elif isinstance(options, DecodeOptions):
            base = options.as_dict()
        elif isinstance(options, Mapping):
            base = dict(options)
        else:
            raise TypeError(f"decode options must be a DecodeOptions or a mapping, got {type(options).__name__}")
        base.update(overrides)
        names = {f.name for f in fields(cls)}
        unknown = set(base) - names
        if unknown:
            raise TypeError(f"unknown decode option(s) {sorted(unknown)}; valid: {sorted(names)}")
        return cls(**base)


def _check_bend(bend):
    """``nonmanifold_bend`` is "auto" or two finite weights >= 0."""
    if isinstance(bend, str) and bend == "auto":
        return
    ok = isinstance(bend, (tuple, list)) and len(bend) == 2 and all(
        isinstance(w, (int, float)) and not isinstance(w, bool) and math.isfinite(w) and w >= 0 for w in bend)
    if not ok:
        raise ValueError(f"nonmanifold_bend must be 'auto' or two finite weights >= 0 (w3, w4), got {bend!r}")


#: The defaults as a dict (``DecodeOptions().as_dict()``).
DEFAULTS = DecodeOptions().as_dict()
