"""Decode many BDF grids in one pass: ``decode_batch(grids)`` gives what ``[decode(g) for g in grids]``
gives, bit for bit, with one set of kernel launches and host reads for the batch.

Why: a low-poly grid decodes in a few milliseconds of GPU work behind ~350 launches and ~55 host
reads, so a loop over grids is bound by launches and syncs, not by the GPU. Here the grids of a
batch are laid side by side on one lattice (sample b's voxel (i, j, k) at (i, j, k) + b (R + 2),
kernels/primitives.frame_of_index) and decoded as one grid:

- The samples never meet: the lattice blocks are two voxels apart, so no voxel lookup, DC line
  or dual-graph edge crosses from one to the next, and every stage after the quads works on the
  graph, whose components are the samples'.
- Every float is the one the grid alone gives: the kernels that go between voxel indices and world
  coordinates (quad geometry, the off-surface test) read each sample's own frame and use its own
  indices; the graph stages are per node, their sorts stable and their loops run to a fixed point.
- The per-grid decisions stay per grid: the noisy verdict (a batch that mixes noisy and clean
  fields under ``noisy="auto"`` is decoded as two batches), the noise sigma of the smoothed
  persistence test (one bar per sample) and the voxel size (each vertex's thresholds in world
  units come from its own sample's, primitives.PerSample). Grids are batched by resolution.

The outputs are then cut apart per sample. Checked against ``decode`` on every sample by
tests/test_decode_batch.py; throughput: benchmarks/decode_latency.py ``--batch``.
"""
from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
import torch
import warp as wp

from ._wp import on_device, warp_device
from .decode_options import DecodeOptions
from .decoder import (BDFMesh, MixedNoiseVerdicts, _check_grid, _empty_mesh, _frame, _new_report, _StageClock,
                      _run_stages_timed, _Union, estimate_decode_bytes)
from .grid import BDFGrid, GridBatch
from .kernels import dc_quads as K_quads

#: The counts a sample's report gets from a batched decode (the rest of ``decode``'s report, the
#: stage counts of the whole pass, is under ``report["batch"]``).
SAMPLE_REPORT_KEYS = ("voxels", "quads", "nodes", "seeds", "out_of_range", "noisy", "faces", "triangles",
                      "quads_out", "vertices", "isolated_seeds", "boundary_edges", "nonmanifold_edges", "holes")


def decode_batch(grids, options: "DecodeOptions | dict | None" = None, **overrides) -> list:
    """Decode a batch of BDF grids in one pass; the same meshes as ``[decode(g, options) for g in grids]``.

    Args:
        grids: a sequence of :class:`BDFGrid` (all on one device; frames may differ, and grids of
            different resolutions are decoded as one pass per resolution) or a :class:`GridBatch`.
        options, **overrides: as :func:`bdf_warp.decode`, shared by every grid.

    Returns:
        list of :class:`BDFMesh`, one a grid in order: ``vertices`` (V, 3) float32, ``triangles``
        (T, 3) int64, ``quads`` (U, 4) int64, bit-identical to ``decode``'s, and ``vertex_material``
        when the grid has materials. ``report`` holds the per-sample counts of
        :data:`SAMPLE_REPORT_KEYS`, ``noise_sigma`` where the smoothed persistence test ran, and
        ``batch``: the whole pass's report (stage counts summed over its samples, and ``times``) with
        ``samples`` (grids in the pass) and ``passes`` (the passes this call made).

    Raises:
        TypeError: not a sequence of BDFGrids / a GridBatch; an unknown option.
        ValueError: grids on several devices, or any grid ``decode`` would refuse (named by index).
        InsufficientMemoryError: one grid alone exceeds the device's free memory.
    """
    grids = _as_grids(grids)
    opt = DecodeOptions.from_mapping(options, **overrides).as_dict()
    if not grids:
        return []
    devices = {g.device for g in grids}
    if len(devices) > 1:
        raise ValueError(f"decode_batch: the grids are on several devices ({sorted(map(str, devices))}); "
                         f"move them to one")
    intersected = _check_grids(grids)
    device = grids[0].device
    meshes = [None] * len(grids)
    groups = defaultdict(list)       # one pass needs one resolution (one lattice stride)
    for i, g in enumerate(grids):
        if len(g) == 0:
            meshes[i] = _empty_mesh(device, _new_report(0))
        else:
            groups[g.resolution].append(i)
    passes = [0]
    with on_device(device):
        for res, idx in groups.items():
            for chunk in _chunks(grids, idx, res, intersected):
                _decode_pass(grids, chunk, res, opt, meshes, passes)
    for m in meshes:
        if "batch" in m.report:
            m.report["batch"]["passes"] = passes[0]
    for i, g in enumerate(grids):
        if g.material is not None:        # as decode: (V, 6), also for an empty mesh
            from .materials import material_at
            meshes[i].vertex_material = material_at(g, meshes[i].vertices)
    return meshes


def _as_grids(grids) -> list:
    if isinstance(grids, GridBatch):
        return grids.grids()
    if isinstance(grids, BDFGrid) or not hasattr(grids, "__len__"):
        raise TypeError(f"decode_batch expects a sequence of BDFGrid or a GridBatch, got {type(grids).__name__}")
    out = list(grids)
    for i, g in enumerate(out):
        if not isinstance(g, BDFGrid):
            raise TypeError(f"decode_batch: grids[{i}] is a {type(g).__name__}, not a BDFGrid")
    return out


def _check_grids(grids) -> list:
    """``decode``'s input checks for every grid, with one device read for all (a grid's own
    checks read its values several times, and each read is a sync on CUDA): the shapes first, then
    the value checks of all grids at once; the first grid that fails is checked again alone, for
    ``decode``'s message. Returns each grid's intersected-edge count (the memory estimate's)."""
    flags = []
    for i, g in enumerate(grids):
        try:
            g.validate(values=False)
        except (TypeError, ValueError) as e:
            raise type(e)(f"grids[{i}]: {e}") from None
        if g.resolution > K_quads.MAX_LINE_RES:
            raise ValueError(f"grids[{i}]: decode supports resolution <= {K_quads.MAX_LINE_RES}, got {g.resolution}")
        if len(g) == 0:
            flags.append(torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0], dtype=torch.float64, device=g.device))
            continue
        # a few reductions a grid (each a kernel launch): the coordinate range, a sum that is not
        # finite if any value is not (or, rarely, if huge values overflow it: then the grid is only
        # checked again alone), the smallest split, the intersected edges
        cmin, cmax = torch.aminmax(g.coords)
        flags.append(torch.stack([cmin.double(), cmax.double(), (g.bdf.sum() + g.dual.sum() + g.split.sum()).double(),
                                  g.split.min().double(), g.intersected.sum().double()]))
    rows = torch.stack(flags).tolist()
    intersected = [int(r[4]) for r in rows]
    for i, (cmin, cmax, total, smin, _) in enumerate(rows):
        if cmin < 0 or cmax >= grids[i].resolution or not math.isfinite(total) or smin <= 0:
            try:
                _check_grid(grids[i])
            except (TypeError, ValueError) as e:
                raise type(e)(f"grids[{i}]: {e}") from None
    return intersected


def _chunks(grids, idx, res, intersected):
    """Runs of ``idx`` that fit one lattice (line keys hold 20 bits an axis) and the free memory
    (``decoder.estimate_decode_bytes`` from the intersected-edge counts).

    The free memory is read once a chunk, and again only when a grid would not fit what was read:
    nothing is allocated between two grids of a chunk, and a read (``cudaMemGetInfo``) is a driver
    call that cost more than the checks it guards when made twice a grid."""
    from .encoder import InsufficientMemoryError, free_bytes_for
    most = max(1, K_quads.MAX_LINE_RES // (res + 2) - 1)
    device = grids[idx[0]].device
    chunk, need, have = [], 0, None

    def fits(total: int) -> bool:
        nonlocal have
        if have is None or total > have:
            have = free_bytes_for(device, total)
        return total <= have

    for i in idx:
        n = estimate_decode_bytes(grids[i], intersected[i])
        if chunk and (len(chunk) == most or not fits(need + n)):
            yield chunk
            chunk, need, have = [], 0, None    # the pass just run freed its memory: read again
        if not fits(n):
            raise InsufficientMemoryError(
                f"decode_batch: grids[{i}] ({len(grids[i])} voxels) needs about {n / 2**30:.2f} GiB on {device}, "
                f"more than is free")
        chunk.append(i)
        need += n
    if chunk:
        yield chunk


def _union_grid(grids, idx, res):
    """The grids ``idx`` side by side on one lattice, and their :class:`_Union` frames."""
    stride = res + 2
    parts = [grids[i] for i in idx]
    offs = torch.arange(len(parts), dtype=torch.int32, device=parts[0].device) * stride
    coords = torch.cat([g.coords + offs[b] for b, g in enumerate(parts)])
    frames = np.array([[np.float32(x) for x in _frame_values(g)] for g in parts], dtype=np.float32)
    wdev = warp_device(parts[0].device)
    union = _Union(lo=wp.array(frames[:, 0:3].copy(), dtype=wp.vec3, device=wdev),
                   h=wp.array(frames[:, 3:6].copy(), dtype=wp.vec3, device=wdev), stride=stride, count=len(parts),
                   voxels=[float(g.voxel_size.max()) for g in parts], device=parts[0].device)
    grid = BDFGrid(coords=coords, dual=torch.cat([g.dual for g in parts]),
                   intersected=torch.cat([g.intersected for g in parts]), bdf=torch.cat([g.bdf for g in parts]),
                   split=torch.cat([g.split for g in parts]), resolution=len(parts) * stride,
                   aabb=torch.tensor([[0.0] * 3, [1.0] * 3]))
    return grid, union


def _frame_values(g):
    """(lo, h) of ``decoder._frame`` as six floats (float32 conversion happens once, in numpy)."""
    lo, h = _frame(g)
    return [lo[0], lo[1], lo[2], h[0], h[1], h[2]]


def _decode_pass(grids, idx, res, opt, meshes, passes):
    grid, union = _union_grid(grids, idx, res)
    try:
        st = _run_union(grid, opt, union)
    except MixedNoiseVerdicts as mixed:      # decode the noisy and the clean samples apart
        for flag in (True, False):
            part = [i for i, v in zip(idx, mixed.verdicts) if v == flag]
            if part:
                _decode_pass(grids, part, res, opt, meshes, passes)
        return
    passes[0] += 1
    for b, mesh in enumerate(_split_meshes(st, union, [len(grids[i]) for i in idx], opt["keep_isolated"])):
        meshes[idx[b]] = mesh


def _run_union(grid, opt, union):
    clock = _StageClock(grid.device)
    out = _run_stages_timed(grid, opt, clock, union)
    out["report"]["times"].update(clock.times())
    return out


def _split_meshes(st, union, voxels, keep_isolated):
    """Cut the union's output apart: one BDFMesh a sample, as ``mesh_from_stages`` builds it alone."""
    B, dev = union.count, union.device
    report = st["report"]
    nodes = (union.node_starts().diff() if union.node_sample is not None
             else torch.zeros(B, dtype=torch.long, device=dev))
    empty = "faces" not in st
    if empty:
        seed_sample = torch.zeros(0, dtype=torch.long, device=dev)
        tris = torch.zeros((0, 3), dtype=torch.long, device=dev)
        quads = torch.zeros((0, 4), dtype=torch.long, device=dev)
        pos = torch.zeros((0, 3), dtype=torch.float32, device=dev)
    else:
        fc, ns = st["faces"], st["ns"]
        seed_nodes = wp.to_torch(st["seeds"]["seeds"])[:ns].long()
        seed_sample = union.node_sample[seed_nodes]
        tris = wp.to_torch(fc["tris"])[:fc["nt"]].long()
        quads = wp.to_torch(fc["quads"])[:fc["nquads"]].long()
        pos = wp.to_torch(st["pos"])[:ns]
    ns = seed_sample.shape[0]
    used = torch.zeros(ns, dtype=torch.bool, device=dev)
    used[tris.reshape(-1)] = True
    used[quads.reshape(-1)] = True
    isolated = torch.bincount(seed_sample[~used], minlength=B)
    if keep_isolated:
        used[:] = True
    tri_sample, quad_sample = seed_sample[tris[:, 0]], seed_sample[quads[:, 0]]
    tri_order = torch.sort(tri_sample, stable=True).indices
    quad_order = torch.sort(quad_sample, stable=True).indices
    # a vertex's index within its sample: used seeds before it, less those of the samples before
    used_sample = seed_sample[used]
    remap = torch.cumsum(used.long(), 0) - 1
    used_per = torch.bincount(used_sample, minlength=B)
    first_used = torch.cumsum(used_per, 0) - used_per
    local = remap - first_used[seed_sample] if ns else remap
    counts = torch.stack([torch.bincount(tri_sample, minlength=B), torch.bincount(quad_sample, minlength=B),
                          used_per, torch.bincount(seed_sample, minlength=B), isolated, nodes]).tolist()
    nt_b, nq_b, nv_b, ns_b, iso_b, nodes_b = counts
    # the stats stage counted the edges per sample (faces.face_edge_stats with vertex_sample)
    bnd_b, nm_b, holes_b = (report[k] if isinstance(report.get(k), list) else [0] * B
                            for k in ("boundary_edges", "nonmanifold_edges", "holes"))
    verts = pos[used]
    tris_sorted, quads_sorted = local[tris[tri_order]], local[quads[quad_order]]
    batch_report = dict(report, samples=B, boundary_edges=sum(bnd_b), nonmanifold_edges=sum(nm_b), holes=sum(holes_b))
    out, t0, q0, v0 = [], 0, 0, 0
    for b in range(B):
        t1, q1, v1 = t0 + nt_b[b], q0 + nq_b[b], v0 + nv_b[b]
        rep = dict(voxels=voxels[b], quads=nodes_b[b], nodes=nodes_b[b], seeds=ns_b[b],
                   out_of_range=union.out_of_range[b] if union.out_of_range else 0.0,
                   noisy=report["noisy"] if nodes_b[b] else 0, faces=nt_b[b] + nq_b[b], triangles=nt_b[b],
                   quads_out=nq_b[b], vertices=nv_b[b], isolated_seeds=iso_b[b], boundary_edges=bnd_b[b],
                   nonmanifold_edges=nm_b[b], holes=holes_b[b], batch=batch_report)
        if union.noise_sigma is not None and nodes_b[b]:
            rep["noise_sigma"] = union.noise_sigma[b]
        out.append(BDFMesh(verts[v0:v1].contiguous(), tris_sorted[t0:t1].contiguous(),
                           quads_sorted[q0:q1].contiguous(), rep))
        t0, q0, v0 = t1, q1, v1
    return out
