"""Decoder flood fill: the Warp delta-stepping SSSP against scipy's Dijkstra (the paper's reference)."""
import math

import numpy as np
import pytest
import scipy.sparse as sp
import torch
import warp as wp
from scipy.sparse.csgraph import dijkstra

import bdf_warp
from bdf_warp import _wp
from bdf_warp._naive_decode import EXP_CLAMP, flood_fill_naive
from bdf_warp.decoder import DEFAULTS, decode_stages
from bdf_warp.kernels import sssp as K_sssp
from bdf_warp.testing import devices, load_bundled


DEVICES = devices()


def csr_from_edges(n, edges):
    """Symmetric CSR (row, col) int32, rows sorted, from undirected (E, 2) edges."""
    e = np.asarray(edges, np.int64).reshape(-1, 2)
    d = np.concatenate([e, e[:, ::-1]])
    d = d[np.lexsort((d[:, 1], d[:, 0]))]
    row = np.searchsorted(d[:, 0], np.arange(n + 1)).astype(np.int32)
    return row, d[:, 1].astype(np.int32)


def warp_flood(n, edges, f, seeds, alpha, delta, device, source_owner=None):
    row, col = csr_from_edges(n, edges)
    with _wp.on_device(torch.device(device)):
        dev = _wp.warp_device(torch.device(device))
        r = wp.array(row, dtype=wp.int32, device=dev)
        c = wp.array(col if len(col) else np.zeros(1, np.int32), dtype=wp.int32, device=dev)
        fw = wp.array(np.asarray(f, np.float32), dtype=wp.float32, device=dev)
        s = wp.array(np.asarray(seeds, np.int32) if len(seeds) else np.zeros(1, np.int32), dtype=wp.int32,
                     device=dev)
        w = K_sssp.edge_weights(r, c, fw, n, len(col), alpha)
        so = None if source_owner is None else wp.array(np.asarray(source_owner, np.int32), dtype=wp.int32, device=dev)
        out = K_sssp.flood_fill(r, c, w, s, n, len(seeds), delta=delta, source_owner=so)
        return out["dist"].numpy()[:n], out["owner"].numpy()[:n], out


def check_against_scipy(n, edges, f, seeds, alpha, dist, owner, source_owner=None):
    """Distances within 1e-5 relative; owners equal except exact ties (checked per seed)."""
    ref_d, ref_o = flood_fill_naive(n, edges, f, seeds, alpha, source_owner=source_owner)
    fin = np.isfinite(ref_d)
    assert np.array_equal(fin, np.isfinite(dist)), "reached sets differ"
    np.testing.assert_allclose(dist[fin], ref_d[fin], rtol=1e-5, atol=1e-30)
    assert (owner[~fin] == -1).all()
    diff = np.nonzero(owner != ref_o)[0]
    if len(diff):
        # a different owner is only allowed when its seed is exactly as close (a tie)
        e = np.asarray(edges, np.int64).reshape(-1, 2)
        ff = np.asarray(f, np.float32)
        a = np.float32(alpha)
        c = np.float32(EXP_CLAMP)
        w1 = np.exp(np.clip(a * (ff[e[:, 1]] - ff[e[:, 0]]), -c, c)).astype(np.float32)
        w2 = np.exp(np.clip(a * (ff[e[:, 0]] - ff[e[:, 1]]), -c, c)).astype(np.float32)
        g = sp.csr_matrix((np.r_[w1, w2].astype(np.float64), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                          shape=(n, n))
        for v in diff:
            o = owner[v]
            starts = [seeds[o]] if source_owner is None else np.nonzero(np.asarray(source_owner) == o)[0]
            d_ours = dijkstra(g, indices=starts, min_only=True)[v]
            assert d_ours == pytest.approx(ref_d[v], rel=1e-5), f"node {v}: owner {owner[v]} is not a tie"
    return len(diff)


def random_graph(rng, n, extra):
    """A connected random graph: a random spanning tree plus ``extra`` random edges."""
    parent = np.array([rng.integers(0, i) for i in range(1, n)])
    tree = np.stack([parent, np.arange(1, n)], 1)
    more = rng.integers(0, n, size=(extra, 2))
    more = more[more[:, 0] != more[:, 1]]
    e = np.sort(np.concatenate([tree, more]), 1)
    return np.unique(e, axis=0)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("delta", [math.inf, 0.5, 0.02])
def test_sssp_matches_scipy_random_graphs(device, seed, delta):
    rng = np.random.default_rng(seed)
    n = 2000
    edges = random_graph(rng, n, 3000)
    f = rng.uniform(1 / 3, 1.0, n).astype(np.float32)
    seeds = np.sort(rng.choice(n, 25, replace=False))
    alpha = float(rng.choice([1.0, 8.0, 100.0]))
    dist, owner, out = warp_flood(n, edges, f, seeds, alpha, delta, device)
    check_against_scipy(n, edges, f, seeds, alpha, dist, owner)
    assert out["capped"] == 0 and out["iterations"] > 0 and out["relaxations"] > 0


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("delta", [math.inf, 0.1])
def test_sssp_from_source_sets_matches_scipy(device, delta):
    # the decoder's owners="basins": whole node sets start owned (distance 0), the flood labels the rest
    rng = np.random.default_rng(7)
    n = 2000
    edges = random_graph(rng, n, 3000)
    f = rng.uniform(1 / 3, 1.0, n).astype(np.float32)
    seeds = np.arange(25)
    source_owner = np.where(rng.random(n) < 0.3, rng.integers(0, 25, n), -1).astype(np.int32)
    dist, owner, out = warp_flood(n, edges, f, seeds, 100.0, delta, device, source_owner=source_owner)
    src = source_owner >= 0
    assert (dist[src] == 0).all() and np.array_equal(owner[src], source_owner[src])
    check_against_scipy(n, edges, f, seeds, 100.0, dist, owner, source_owner=source_owner)
    assert out["capped"] == 0


@pytest.mark.parametrize("device", DEVICES)
def test_sssp_unreachable_components_and_no_seeds(device):
    edges = np.array([[0, 1], [1, 2], [3, 4]])
    f = np.array([1.0, 0.5, 0.4, 0.7, 0.6], np.float32)
    dist, owner, _ = warp_flood(5, edges, f, [0], 8.0, math.inf, device)
    assert np.isinf(dist[3:]).all() and (owner[3:] == -1).all()
    assert owner[:3].tolist() == [0, 0, 0] and dist[0] == 0.0
    dist, owner, _ = warp_flood(5, edges, f, [], 8.0, math.inf, device)
    assert np.isinf(dist).all() and (owner == -1).all()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("delta", [math.inf, 0.3])
def test_sssp_exact_ties_go_to_smallest_seed(device, delta):
    # a flat field on a cycle: the node opposite two seeds is an exact tie
    n = 8
    edges = np.array([[i, (i + 1) % n] for i in range(n)])
    f = np.full(n, 0.5, np.float32)
    dist, owner, _ = warp_flood(n, edges, f, [1, 5], 1.0, delta, device)
    assert dist[3] == dist[7] == 2.0
    assert owner[3] == 0 and owner[7] == 0     # seed index 0 (node 1) wins both ties
    assert owner.tolist() == [0, 0, 0, 0, 1, 1, 1, 0]


@pytest.mark.parametrize("device", DEVICES)
def test_sssp_matches_scipy_on_real_dual_graph(device):
    v, f = load_bundled("fox")
    grid = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=64)
    # with owners="basins", little merging and a high threshold leave basins without a seed to fill
    for alpha, delta, owners, thr in ((8.0, math.inf, "seeds", 0.6), (100.0, math.inf, "seeds", 0.6),
                                      (100.0, 0.05, "seeds", 0.6), (100.0, math.inf, "basins", 0.999),
                                      (100.0, 0.05, "basins", 0.999)):
        st = decode_stages(grid, {**DEFAULTS, "alpha": alpha, "delta": delta, "owners": owners, "threshold": thr,
                                "persistence": 0.25 if owners == "seeds" else 0.01})
        nq = st["nq"]
        g = st["graph"]
        row = g["row"].numpy()
        col = g["col"].numpy()[:g["ne"]]
        e = np.stack([np.repeat(np.arange(nq), np.diff(row)), col], 1)
        e = e[e[:, 0] < e[:, 1]]
        fv = st["f_flood"].numpy()[:nq]
        seeds = st["seeds"]["seeds"].numpy()[:st["ns"]]
        dist = st["flood"]["dist"].numpy()[:nq]
        owner = st["flood"]["owner"].numpy()[:nq]
        sources = st["seeds"]["basin_seed"].numpy()[:nq] if owners == "basins" else None
        if sources is not None:
            assert (sources >= 0).any() and (sources < 0).any()    # both kinds of node occur
        check_against_scipy(nq, e, fv, seeds, alpha, dist, owner, source_owner=sources)


@pytest.mark.parametrize("device", DEVICES)
def test_sssp_same_result_for_every_delta(device):
    """Delta only changes the schedule: distances agree to rounding, owners except f32 ties."""
    rng = np.random.default_rng(7)
    n = 1500
    edges = random_graph(rng, n, 2500)
    f = rng.uniform(1 / 3, 1.0, n).astype(np.float32)
    seeds = np.sort(rng.choice(n, 30, replace=False))
    ref = None
    for delta in (math.inf, 1.0, 0.1, 0.01):
        dist, owner, _ = warp_flood(n, edges, f, seeds, 100.0, delta, device)
        if ref is None:
            ref = (dist, owner)
        np.testing.assert_allclose(dist, ref[0], rtol=1e-6)
        assert (owner != ref[1]).mean() < 0.01
        # the same options give bit-identical labels (deterministic schedule)
        dist2, owner2, _ = warp_flood(n, edges, f, seeds, 100.0, delta, device)
        assert np.array_equal(dist, dist2) and np.array_equal(owner, owner2)


def test_sssp_rejects_bad_delta():
    with pytest.raises(ValueError):
        warp_flood(3, np.array([[0, 1], [1, 2]]), np.ones(3, np.float32), [0], 1.0, 0.0, "cpu")
