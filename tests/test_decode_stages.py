"""Decoder stages one at a time: DC quads, dual graph, NMS + placement, faces (vs naive numpy)."""
import math

import numpy as np
import pytest
import torch

import bdf_warp
from bdf_warp.testing import devices
from bdf_warp import testing as T
from bdf_warp._naive_decode import dc_quads_naive, dual_graph_matched_naive, dual_graph_naive, vertex_fscore
from bdf_warp.decoder import DEFAULTS, decode, decode_stages
from bdf_warp.kernels import sssp as K_sssp


DEVICES = devices()


def unit(v):
    v = v.astype(np.float64)
    lo, hi = v.min(0), v.max(0)
    return ((v - (lo + hi) / 2) / (hi - lo).max()).astype(np.float32)


def grid_of(name, res, device):
    v, f = T.load_bundled(name)
    v = unit(v)
    return v, f, bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=res)


def csr_edges(st):
    g = st["graph"]
    row = g["row"].numpy()
    col = g["col"].numpy()[:g["ne"]]
    e = np.stack([np.repeat(np.arange(st["nq"]), np.diff(row)), col], 1)
    return row, col, e


def drop_flags(g, share, seed=0):
    """Grid g on the CPU with ``share`` of its intersected flags cleared, and the set of
    (row, axis) pairs dropped."""
    from bdf_warp.evaluate import drop_intersected
    out, k = drop_intersected(g.to("cpu"), share, seed)
    return out, {(int(r), int(a)) for r, a in k}


@pytest.mark.parametrize("device", DEVICES)
def test_restore_dropped_crossings_matches_naive(device):
    """The repair stage against its numpy reference: the same flags, the same BDF; what it
    restores is among the dropped flags, and most of them come back."""
    import warp as wp

    from bdf_warp._naive_decode import restore_dropped_crossings_naive
    from bdf_warp._wp import on_device, wa
    from bdf_warp.decoder import _quads_and_keys, _views
    from bdf_warp.kernels import repair as K_repair
    _, _, g = grid_of("fox", 64, device)
    for share in (0.0, 0.05):
        cpu, dropped = drop_flags(g, share)
        d = cpu.to(device)
        ref_i, ref_b, ref_n = restore_dropped_crossings_naive(d.coords, d.intersected, d.bdf)
        t, w = _views(d)
        with on_device(d.device):
            keys, q = _quads_and_keys(d, w, repair=True)
            slots = torch.nonzero(t["intersected"].reshape(-1)).reshape(-1)
            out_i, out_b, n = K_repair.restore_dropped_crossings(w["coords"], keys, len(d), w["intersected"],
                                                                 w["bdf"], d.resolution, wa(slots))
            out_i, out_b = wp.to_torch(out_i).cpu().numpy(), wp.to_torch(out_b).cpu().numpy()
        assert n == ref_n == q["restored"]
        assert np.array_equal(out_i, ref_i)
        np.testing.assert_allclose(out_b, ref_b, rtol=1e-6, atol=0)
        new = {(int(r), int(a)) for r, a in zip(*np.nonzero(out_i & ~cpu.intersected.numpy()))}
        assert len(new) == n
        if share == 0:
            assert n <= 2                        # an exact grid has (almost) none
        else:
            assert new <= dropped and n > 0.6 * len(dropped)
            vals = np.array([out_b[r, a] for r, a in new])   # means of exact values: in [1/3, 1]
            assert vals.min() >= 1 / 3 - 1e-6 and vals.max() <= 1.0


@pytest.mark.parametrize("device", DEVICES)
def test_restore_dropped_crossings_at_the_largest_resolution(device):
    """Face keys are mixed-radix in R + 2, so the stage works up to the grid's resolution limit:
    a cube grid moved to the far corner of a (2^20 - 1)^3 grid, one flag dropped, comes back."""
    from bdf_warp.grid import BDFGrid
    from bdf_warp.validate import MAX_RESOLUTION
    v, f = T.unit_cube(0.1, 0.9)
    g = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=8,
                        aabb=[[0, 0, 0], [1, 1, 1]]).to("cpu")
    shift = MAX_RESOLUTION - 8
    big = BDFGrid(g.coords + shift, g.dual, g.intersected, g.bdf, g.split, MAX_RESOLUTION,
                  torch.tensor([[0.0] * 3, [float(MAX_RESOLUTION) / 8] * 3]))
    for grid in (g, big):
        d, dropped = drop_flags(grid, 0.0)
        r, a = grid.intersected.nonzero()[5].tolist()
        d.intersected[r, a] = False
        d.bdf[r, a] = 0.0
        m = decode(d.to(device))
        assert m.report["restored_crossings"] == 1
        assert m.report["triangles"] == decode(grid.to(device)).report["triangles"]


@pytest.mark.parametrize("device", DEVICES)
def test_repair_crossings_closes_the_holes_of_dropped_flags(device):
    v, f, g = grid_of("fox", 96, device)
    d, dropped = drop_flags(g, 0.03)
    d = d.to(device)
    off, on = decode(d, repair_crossings=False), decode(d)
    assert on.report["restored_crossings"] > 0.6 * len(dropped) and off.report["restored_crossings"] == 0
    assert on.report["boundary_edges"] < off.report["boundary_edges"]
    assert on.report["nodes"] == off.report["nodes"] + on.report["restored_crossings"]


@pytest.mark.parametrize("device", DEVICES)
def test_key_table_matches_searchsorted(device):
    """``sparse_hash.key_table`` lookups (the off-surface test's) give the sorted array's index or -1,
    as a binary search does: keys present, absent between and beyond them, a dense run of keys (the
    probes' worst case), negative keys, one key, none."""
    import warp as wp
    from bdf_warp.kernels.sparse_hash import KeyTable, key_table, table_find

    @wp.kernel
    def lookup(keys: wp.array(dtype=wp.int64), table: KeyTable, query: wp.array(dtype=wp.int64),
               out: wp.array(dtype=wp.int32)):
        t = wp.tid()
        out[t] = wp.int32(table_find(keys, table, query[t]))

    rng = np.random.default_rng(1)
    sets = [np.unique(rng.integers(0, 1 << 60, 20000)), np.arange(1000, 5000), np.array([7]), np.array([], np.int64)]
    for keys in sets:
        keys = np.sort(np.concatenate([keys, [-3]]) if len(keys) > 1 else keys).astype(np.int64)
        n = len(keys)
        query = np.concatenate([keys, keys + 1, keys - 1, [0, -1, 1 << 61, -(1 << 61)]]).astype(np.int64)
        pos = np.searchsorted(keys, query)
        want = np.where((pos < n) & (keys[np.minimum(pos, max(n - 1, 0))] == query if n else False), pos, -1)
        with wp.ScopedDevice(device):
            karr = wp.array(keys if n else np.zeros(1, np.int64), dtype=wp.int64)
            table = key_table(karr, n)
            assert (1 << table.bits) >= 2 * n
            out = wp.empty(len(query), dtype=wp.int32)
            wp.launch(lookup, len(query), [karr, table, wp.array(query), out])
            np.testing.assert_array_equal(out.numpy(), want)


@pytest.mark.parametrize("device", DEVICES)
def test_find_key_near_matches_searchsorted(device):
    """The galloping lookup of the quad and dual-graph stages, from every kind of hint (first,
    last, near, far), for keys present, absent between keys and beyond both ends."""
    import warp as wp
    from bdf_warp.kernels.sparse_hash import find_key_near

    @wp.kernel
    def lookup(keys: wp.array(dtype=wp.int64), n: int, query: wp.array(dtype=wp.int64),
               hint: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.int32)):
        t = wp.tid()
        out[t] = wp.int32(find_key_near(keys, n, query[t], int(hint[t])))

    rng = np.random.default_rng(0)
    keys = np.unique(rng.integers(0, 1 << 40, 5000)).astype(np.int64)
    n = len(keys)
    query = np.concatenate([keys, keys + 1, [-5, keys[0] - 1, keys[-1] + 1, 1 << 41]]).astype(np.int64)
    m = len(query)
    near = np.clip(np.searchsorted(keys, query) + rng.integers(-3, 4, m), 0, n - 1)
    hint = np.stack([np.zeros(m), np.full(m, n - 1), near, rng.integers(0, n, m)], 1).reshape(-1).astype(np.int32)
    query = np.repeat(query, 4)
    pos = np.searchsorted(keys, query)
    want = np.where((pos < n) & (keys[np.minimum(pos, n - 1)] == query), pos, -1)
    with wp.ScopedDevice(device):
        out = wp.empty(len(query), dtype=wp.int32)
        wp.launch(lookup, len(query), [wp.array(keys), n, wp.array(query), wp.array(hint), out])
        got = out.numpy()
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("device", DEVICES)
def test_forest_roots_match_naive(device):
    """``seeds._jump`` (path halving, then a read-only climb) against walking each pointer chain:
    random forests with long chains, stars, self-loop roots only, and a single node; on a GPU the
    two kernels are also launched directly."""
    import warp as wp
    from bdf_warp.kernels.seeds import _jump

    rng = np.random.default_rng(3)
    cases = []
    n = 4000
    order = rng.permutation(n)                      # a forest: each node points to an earlier one in order
    parent = np.arange(n)
    for i in range(1, n):
        if rng.random() > 0.01:
            parent[order[i]] = order[rng.integers(max(0, i - 3), i)]   # mostly long chains
    cases.append(parent)
    cases.append(np.r_[0, np.zeros(999, dtype=np.int64)])             # a star
    cases.append(np.arange(50))                                          # roots only
    cases.append(np.array([0]))
    chain = np.r_[0, np.arange(0, 2999)]                                 # one chain of 3000
    cases.append(chain)
    for parent in cases:
        want = parent.copy()
        for u in range(len(parent)):
            x = u
            while parent[x] != x:
                x = parent[x]
            want[u] = x
        with wp.ScopedDevice(device):
            ptr = wp.array(parent.astype(np.int32))
            tmp = wp.empty(len(parent), dtype=wp.int32)
            roots, scratch = _jump(ptr, tmp, len(parent))
            got = roots.numpy()
            np.testing.assert_array_equal(got, want)
            if device != "cpu":                          # the two kernels launched directly
                from bdf_warp.kernels.seeds import nms_halve_kernel, nms_root_kernel
                ptr = wp.array(parent.astype(np.int32))
                wp.launch(nms_halve_kernel, len(parent), [ptr])
                wp.launch(nms_root_kernel, len(parent), [ptr, tmp])
                np.testing.assert_array_equal(tmp.numpy(), want)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", ["fox", "flag"])
def test_quads_and_dual_graph_match_naive(name, device):
    _, _, g = grid_of(name, 40, device)
    st = decode_stages(g, {**DEFAULTS, "nonmanifold": "all"})
    nq = st["nq"]
    qv, qe = dc_quads_naive(g.coords, g.intersected)
    assert nq == len(qe)
    np.testing.assert_array_equal(st["quads"]["quad_vox"].numpy()[:nq], qv)
    np.testing.assert_array_equal(st["quads"]["quad_edge"].numpy()[:nq], qe)
    # node BDF = the edge's BDF; centre = mean of the 4 dual vertices
    bdf = g.bdf.cpu().numpy().reshape(-1)
    np.testing.assert_array_equal(st["quads"]["quad_bdf"].numpy()[:nq], bdf[qe])
    dw = g.dual_world().cpu().numpy()
    np.testing.assert_allclose(st["quads"]["center"].numpy()[:nq], dw[qv].mean(1), atol=1e-6)
    # dual graph: quads sharing a side, both directions, rows sorted
    row, col, e = csr_edges(st)
    ref = dual_graph_naive(qv)
    und = e[e[:, 0] < e[:, 1]]
    np.testing.assert_array_equal(und, ref)
    assert len(e) == 2 * len(ref)
    for u in range(0, nq, max(1, nq // 50)):
        assert (np.diff(col[row[u]:row[u + 1]]) > 0).all()


@pytest.mark.parametrize("device", DEVICES)
def test_nonmanifold_matching_keeps_a_subgraph(device):
    _, _, g = grid_of("spaceship_bob", 48, device)
    a = decode_stages(g, {**DEFAULTS, "nonmanifold": "all"})
    b = decode_stages(g, {**DEFAULTS, "nonmanifold": "match"})
    assert a["report"]["nonmanifold_sides"] == b["report"]["nonmanifold_sides"] > 0
    ea = {tuple(x) for x in csr_edges(a)[2]}
    eb = {tuple(x) for x in csr_edges(b)[2]}
    assert eb < ea
    # manifold sides are untouched; a 3- or 4-quad side keeps 1 or 2 of its 3 or 6 pairs
    assert len(ea) - len(eb) <= 2 * 4 * a["report"]["nonmanifold_sides"]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("bend", [(0.0, 0.0), (0.2, 0.1), (2.0, 0.4)])
@pytest.mark.parametrize("name,res", [("spaceship_bob", 48), ("flag", 40)])
def test_nonmanifold_matching_matches_naive(name, res, bend, device):
    _, _, g = grid_of(name, res, device)
    st = decode_stages(g, {**DEFAULTS, "nonmanifold_bend": bend})
    q, nq = st["quads"], st["nq"]
    ref, gaps = dual_graph_matched_naive(g.coords, q["quad_edge"].numpy()[:nq], q["quad_bdf"].numpy()[:nq],
                                         q["normal"].numpy()[:nq], bend)
    assert len(gaps) == st["report"]["nonmanifold_sides"] > 0
    e = csr_edges(st)[2]
    got = {tuple(x) for x in e[e[:, 0] < e[:, 1]]}
    # exact ties go the same way on both (slot order); only a float near-tie may differ
    near_ties = int(((gaps > 0) & (gaps < 1e-5)).sum())
    assert len(got ^ {tuple(x) for x in ref}) <= 4 * near_ties


@pytest.mark.parametrize("device", DEVICES)
def test_matching_rescues_quads_it_would_isolate(device):
    _, _, g = grid_of("spaceship_bob", 128, device)
    a = decode_stages(g, {**DEFAULTS, "nonmanifold": "all"})
    # the BDF-only matching (bend 0) isolates some of this mesh's quads; the default bend none
    bdf_only = {**DEFAULTS, "nonmanifold_bend": (0.0, 0.0)}
    b = decode_stages(g, {**bdf_only, "rescue_isolated": False})
    c = decode_stages(g, bdf_only)
    nq = a["nq"]
    ea, eb, ec = ({tuple(x) for x in csr_edges(st)[2]} for st in (a, b, c))
    deg_b = np.diff(csr_edges(b)[0])
    deg_c = np.diff(csr_edges(c)[0])
    lonely = (deg_b == 0) & (np.diff(csr_edges(a)[0]) > 0)   # isolated by the matching alone
    assert lonely.sum() > 0, "the test mesh should have quads the matching isolates"
    # the rescue only adds edges of the full graph, each at a quad the matching had isolated
    assert eb < ec <= ea
    assert all(lonely[u] or lonely[v] for u, v in ec - eb)
    assert (deg_c[lonely] > 0).all() and (deg_c >= deg_b).all()
    assert nq == b["nq"] == c["nq"]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("k", [1, 2, 3])
def test_khop_nms_seeds_are_khop_maxima(k, device):
    _, _, g = grid_of("fox", 40, device)
    st = decode_stages(g, {**DEFAULTS, "persistence": 0.0, "nms_hops": k, "threshold": 0.5})
    nq = st["nq"]
    f = st["f_nms"].numpy()[:nq]
    row, col, _ = csr_edges(st)
    seeds = set(st["seeds"]["seeds"].numpy()[:st["ns"]].tolist())
    from bdf_warp._naive_decode import khop_seeds_naive     # brute-force k-hop maxima
    assert seeds == khop_seeds_naive(row, col, f, k, 0.5)


@pytest.mark.parametrize("device", DEVICES)
def test_persistence_seeds(device):
    v, f, g = grid_of("fox", 96, device)
    st = decode_stages(g, dict(DEFAULTS))
    nq, ns = st["nq"], st["ns"]
    fq = st["f_nms"].numpy()[:nq]
    row, col, _ = csr_edges(st)
    seeds = st["seeds"]["seeds"].numpy()[:ns]
    # every seed is a local maximum above the threshold, and there are far fewer seeds than maxima
    for u in seeds:
        assert fq[u] >= DEFAULTS["threshold"]
        assert (fq[col[row[u]:row[u + 1]]] <= fq[u]).all()
    assert ns < st["report"]["local_maxima"]
    # every vertex mark (BDF exactly 1) is a seed, also one beside another mark (vertices 1-2
    # voxels apart), which a tie-break would drop
    marks = np.nonzero(fq == 1.0)[0]
    beside = [u for u in marks if (fq[col[row[u]:row[u + 1]]] == 1.0).any()]
    assert len(marks) > 0 and np.isin(marks, seeds).all()
    assert len(beside) > 0, "fox at 96^3 should have adjacent vertex marks"
    # a larger persistence never keeps more seeds
    st2 = decode_stages(g, {**DEFAULTS, "persistence": 0.45})
    assert st2["ns"] <= ns


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("case", ["exact-protect", "exact", "noisy", "noisy-test-field"])
def test_persistence_seeds_match_naive(device, case):
    """kernels.seeds.persistent_seeds against its serial reference on a decoded dual graph:
    the same seeds, basins, local-maximum count and merge rounds."""
    import warp as wp

    from bdf_warp._naive_decode import persistent_seeds_naive
    from bdf_warp.kernels import seeds as K_seeds
    _, _, g = grid_of("fox", 80, device)
    st = decode_stages(g, dict(DEFAULTS))
    nq = st["nq"]
    row, col, _ = csr_edges(st)
    f = st["f_nms"].numpy()[:nq].astype(np.float32)
    rng = np.random.default_rng(0)
    protect, f_test, pers_test = (1.0 if case == "exact-protect" else math.inf), None, None
    if case.startswith("noisy"):
        f = np.clip(f + rng.normal(0, 0.05, nq).astype(np.float32), 0, 1).astype(np.float32)
    if case == "noisy-test-field":
        # a one-round box smoothing of f, as the decoder's test field
        deg = np.diff(row)
        f_test = ((f + np.add.reduceat(f[col], row[:-1]) * (deg > 0)) / (1 + deg)).astype(np.float32)
        pers_test = 0.02
    dev = st["graph"]["row"].device
    wf = wp.array(f, dtype=wp.float32, device=dev)
    wt = None if f_test is None else wp.array(f_test, dtype=wp.float32, device=dev)
    got = K_seeds.persistent_seeds(wf, st["graph"]["row"], st["graph"]["col"], nq, 0.5, 0.1, protect=protect,
                                   f_test=wt, persistence_test=pers_test)
    ref = persistent_seeds_naive(row, col, f, 0.5, 0.1, protect=protect, f_test=f_test, persistence_test=pers_test)
    assert got["seeds"].numpy()[:got["ns"]].tolist() == ref["seeds"]
    assert np.array_equal(got["basin"].numpy()[:nq], ref["basin"])
    assert got["local_maxima"] == ref["local_maxima"] and got["merge_rounds"] == ref["merge_rounds"]
    assert ref["local_maxima"] > len(ref["seeds"]) > 0 and ref["merge_rounds"] >= 2   # merges happened


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name,res,noise", [("fox", 96, 0.0), ("fox", 128, 0.05), ("spaceship_bob", 96, 0.0)])
def test_flip_edges_match_naive(device, name, res, noise):
    """kernels.flips.flip_edges against its serial float64 reference on the decoder's own input
    (the faces before the flips, with the placed vertices and the BDF samples): the same
    triangles after both rounds, the same flip count and the same number of quads examined."""
    import warp as wp

    from bdf_warp._naive_decode import flip_edges_naive
    from bdf_warp._wp import on_device
    from bdf_warp.kernels import flips as K_flips
    _, _, g = grid_of(name, res, device)
    if noise:
        gen = torch.Generator().manual_seed(0)
        g.bdf = torch.where(g.intersected, (g.bdf + noise * torch.randn(g.bdf.shape, generator=gen).to(device))
                            .clamp(0, 1), g.bdf)
    st = decode_stages(g, dict(DEFAULTS, flip_edges=False, repair_orientation=False, drop_off_surface=False,
                               refit_min_samples=0))
    fc, q, nq, ns = st["faces"], st["quads"], st["nq"], st["ns"]
    tris = fc["tris"].numpy()[:fc["nt"]].copy()
    voxel = float(g.voxel_size.max())
    with on_device(device):
        t = wp.array(tris, dtype=wp.int32, device=fc["tris"].device)
        out, nflip, examined = K_flips.flip_edges(t, len(tris), fc["quads"], fc["nquads"], st["pos"], q["crossing"],
                                                  q["quad_bdf"], st["flood"]["owner"], nq, ns, voxel)
    ref = flip_edges_naive(tris, fc["quads"].numpy()[:fc["nquads"]], st["pos"].numpy()[:ns],
                           q["crossing"].numpy()[:nq], q["quad_bdf"].numpy()[:nq], st["flood"]["owner"].numpy()[:nq],
                           voxel)
    assert ref["flipped"] > 0
    assert nflip == ref["flipped"] and examined == ref["examined"]
    np.testing.assert_array_equal(out.numpy()[:len(tris)], ref["triangles"])


def lattice_csr(n: int):
    """CSR of an n x n 4-neighbour lattice (row (n*n+1,), col) as int32 numpy arrays."""
    idx = np.arange(n * n).reshape(n, n)
    nbrs = [[] for _ in range(n * n)]
    for a, b in ((idx[:, :-1], idx[:, 1:]), (idx[:-1, :], idx[1:, :])):
        for u, w in zip(a.ravel(), b.ravel()):
            nbrs[u].append(w)
            nbrs[w].append(u)
    row = np.concatenate([[0], np.cumsum([len(x) for x in nbrs])]).astype(np.int32)
    col = np.concatenate([sorted(x) for x in nbrs]).astype(np.int32)
    return row, col


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("clamp", [False, True])
def test_noisy_persistence_keeps_a_broad_shallow_peak(device, clamp):
    """A vertex that rises only 0.18 above the gentle slope of its neighbour's long edge (below
    the raw persistence 0.25) survives a noisy field when the merge is also tested on the
    smoothed field, while the noise bumps still merge: exactly two seeds, one at each peak
    (the gentle peak's own noisy maximum wanders several cells, as on a large face). Clamped to
    [0, 1] (as `bdf_warp.evaluate.add_bdf_noise` does) many nodes tie at 1: ties rank by the
    smoothed field, so a bump at 1 beside the peak cannot block the merge."""
    import warp as wp
    from bdf_warp.decoder import _smoothed_persistence_test
    from bdf_warp.kernels import seeds as K_seeds
    n = 64
    row, col = lattice_csr(n)
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
    a, b = np.array([32.0, 12.0]), np.array([32.0, 42.0])
    cone_a = 1.0 - 0.006 * np.hypot(yy - a[0], xx - a[1])
    cone_b = 1.0 - 0.02 * np.hypot(yy - b[0], xx - b[1])
    clean = np.maximum(cone_a, cone_b).ravel().astype(np.float32)
    noisy = clean + np.random.default_rng(0).normal(0.0, 0.05, clean.shape).astype(np.float32)
    if clamp:
        noisy = np.minimum(noisy, 1.0)
    nq = n * n
    with wp.ScopedDevice(device):
        r, c, fw = wp.array(row), wp.array(col), wp.array(noisy)
        f_test, pers_test, sigma = _smoothed_persistence_test(fw, fw, r, c, nq, DEFAULTS["persistence_smooth"],
                                                              DEFAULTS["persistence_sigmas"])
        assert abs(sigma - 0.05) < 0.01
        plain = K_seeds.persistent_seeds(fw, r, c, nq, 0.6, 0.25)
        tested = K_seeds.persistent_seeds(fw, r, c, nq, 0.6, 0.25, f_test=f_test, persistence_test=pers_test)
    def peaks(s):
        p = s["seeds"].numpy()[:s["ns"]]
        return np.stack([p // n, p % n], 1).astype(float)
    assert plain["ns"] == 1          # the shallow peak merged into the higher one
    got = peaks(tested)
    assert len(got) == 2
    d_a, d_b = np.hypot(*(got - a).T), np.hypot(*(got - b).T)
    assert d_b.min() < 4.0 and (d_a < d_b).sum() == 1


@pytest.mark.parametrize("device", DEVICES)
def test_basins_follow_steepest_ascent(device):
    v, f, g = grid_of("fox", 96, device)
    st = decode_stages(g, dict(DEFAULTS))
    nq, ns = st["nq"], st["ns"]
    fq = st["f_nms"].numpy()[:nq].astype(np.float64)
    row, col, _ = csr_edges(st)
    basin = st["seeds"]["basin"].numpy()[:nq]
    basin_seed = st["seeds"]["basin_seed"].numpy()[:nq]
    seeds = st["seeds"]["seeds"].numpy()[:ns]
    # numpy steepest ascent, the kernel's order: larger f, then smaller node id; vertex marks
    # (f = 1 = protect on a clean field) stay put
    up = np.arange(nq)
    for u in range(nq):
        if fq[u] >= 1.0:
            continue
        nb = np.r_[u, col[row[u]:row[u + 1]]]
        up[u] = nb[np.lexsort((nb, -fq[nb]))[0]]
    assert np.array_equal(basin[up], basin), "a node's basin differs from its uphill neighbour's"
    assert np.array_equal(basin_seed[seeds], np.arange(ns)), "a seed is not in its own basin"
    assert np.array_equal(basin_seed >= 0, np.isin(basin, seeds))
    # the flood starts from the basins: their nodes keep their seed, the others get one too
    owner = st["flood"]["owner"].numpy()[:nq]
    inside = basin_seed >= 0
    assert inside.mean() > 0.9 and np.array_equal(owner[inside], basin_seed[inside])
    assert (owner >= 0).all()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("noise", [0.0, 0.05])
def test_regression_steps_match_naive(noise, device):
    """The regression placement's two kernels against float64 numpy (``sample_faces_naive``,
    ``face_fit_naive``) on the fox's decoded vertices and faces: the face chosen per sample, and
    every (vertex, face) fit. A sample on the edge between two faces or a fit sample at the normal
    or reach bound can go either way in float32, so a few rows may differ."""
    from bdf_warp.evaluate import add_bdf_noise
    _, _, g = grid_of("fox", 128, device)
    _assert_regression_matches_naive(add_bdf_noise(g, noise, clamp=False))


@pytest.mark.parametrize("device", DEVICES)
def test_regression_fits_of_large_faces_match_naive(device):
    """The unit cube at 256^3: its corners' (vertex, face) pairs hold thousands of samples, so
    ``face_fits`` adds them in PLACE_CHUNK chunks (a pair within one chunk is one running sum)."""
    from bdf_warp.kernels import placement as K_place
    v, f = T.unit_cube(0.0, 1.0)
    g = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=256)
    most = _assert_regression_matches_naive(g, min_fitted=24)
    assert most > 8 * K_place.PLACE_CHUNK, most


def _assert_regression_matches_naive(g, min_fitted=100) -> int:
    """The regression placement's kernels on the decoded vertices of grid g against float64 numpy
    (see test_regression_steps_match_naive); returns the most samples a fitted pair used."""
    import warp as wp
    from bdf_warp._naive_decode import face_fit_naive, sample_faces_naive
    from bdf_warp.kernels import owners as K_owners
    from bdf_warp.kernels import placement as K_place
    # the placement's own positions (the output refit, a second placement pass, moves some)
    st = decode_stages(g, {**DEFAULTS, "refit_min_samples": 0})
    nq, ns, nt = st["nq"], st["ns"], st["faces"]["nt"]
    h = float(g.voxel_size.max())
    x, owner, tris = st["pos"], st["flood"]["owner"], st["faces"]["tris"]
    crossing, f, normal = st["quads"]["crossing"], st["quads"]["quad_bdf"], st["quads"]["normal"]
    seeds = st["seeds"]["seeds"]
    with wp.ScopedDevice(x.device):
        frow, fcol, fkeys = K_place.faces_by_vertex(tris, nt, ns)
        face_of = wp.empty(nq, dtype=wp.int32)
        K_place.sample_faces(x, owner, crossing, nq, frow, fcol, tris, -0.02, face_of)
        nrow, ncol = K_owners.owner_csr(owner, nq, ns)
        fits = wp.empty(3 * nt, dtype=K_place.vec12)
        K_place.face_fits(x, seeds, crossing, f, nrow, ncol, fkeys, fcol, tris, nt, face_of, normal, 0.0, 6,
                        64.0 * h, fits)
    np_ = lambda a, n: a.numpy()[:n]
    X, O, TR = np_(x, ns), np_(owner, nq), np_(tris, nt)
    CR, F, NRM, SEEDS = np_(crossing, nq), np_(f, nq), np_(normal, nq), np_(seeds, ns)
    got_face = np_(face_of, nq)
    want_face, margin = sample_faces_naive(X, O, CR, TR, -0.02)
    clear = margin > 1e-4
    assert (got_face >= 0).mean() > 0.5 and clear.mean() > 0.9
    assert (got_face[clear] == want_face[clear]).all(), (got_face[clear] != want_face[clear]).sum()
    keys, got = np_(fkeys, 3 * nt), np_(fits, 3 * nt)
    fitted = same = 0
    for j in range(3 * nt):
        s, t = int(keys[j] >> 32), int(keys[j] & 0xFFFFFFFF)
        want = face_fit_naive(X, s, t, TR, SEEDS, CR, F, O, got_face, NRM, 0.0, 6, 64.0 * h)
        if want[11] == 0 and got[j][11] == 0:
            continue
        fitted += 1
        if want[9] != got[j][9]:        # another sample count: a bound went the other way
            continue
        same += 1
        np.testing.assert_allclose(got[j][[0, 1, 2, 5, 6, 7, 9, 11]], want[[0, 1, 2, 5, 6, 7, 9, 11]],
                                   rtol=1e-3, atol=1e-3)
        np.testing.assert_allclose(got[j][[3, 8]], want[[3, 8]], atol=1e-2 * h)     # offsets (world)
        # weight and variance: the kernel's variance is a float32 difference of sums, good to ~2e-4
        # absolute, so on an exact field (median variance 7e-6) only that bound is testable and the
        # weight (1 / variance) not at all. Summed in float64 they match to 1e-3, but the decoder
        # came out slightly worse (23 meshes at 512: F@0.5 0.9037 -> 0.9022 exact, noisy recall
        # 0.7522 -> 0.7509): its thresholds were measured on the float32 variance.
        assert abs(got[j][10] - want[10]) < 3e-4
        if want[10] > 1e-3:
            np.testing.assert_allclose(got[j][[4, 10]], want[[4, 10]], rtol=0.1)
    assert fitted >= min_fitted and same > 0.99 * fitted, (fitted, same)
    return int(got[:, 9].max())


@pytest.mark.parametrize("device", DEVICES)
def test_fit_placement_beats_quad_centres(device):
    v, f, g = grid_of("fox", 256, device)
    h = float(g.voxel_size.max())
    scores = {}
    for placement in ("center", "crossing", "fit", "regress"):
        m = decode(g, placement=placement)
        scores[placement] = vertex_fscore(v, m.vertices.cpu().numpy(), 0.5 * h)
    assert scores["fit"] > scores["center"] + 0.03, scores
    assert scores["regress"] > scores["center"] + 0.03, scores


@pytest.mark.parametrize("device", DEVICES)
def test_refit_after_the_flips_moves_vertices_only_and_closer(device):
    """The output refit (option refit_min_samples) changes no face, and where faces are a few
    voxels wide (few corner samples: fox at 256^3) it brings more vertices within half a voxel."""
    v, f, g = grid_of("fox", 256, device)
    h = float(g.voxel_size.max())
    before, after = decode(g, refit_min_samples=0), decode(g)
    assert torch.equal(before.triangles, after.triangles) and torch.equal(before.quads, after.quads)
    f_before = vertex_fscore(v, before.vertices.cpu().numpy(), 0.5 * h)
    f_after = vertex_fscore(v, after.vertices.cpu().numpy(), 0.5 * h)
    assert f_after > f_before + 0.01, (f_before, f_after)
    # only the vertices whose fit failed (still at their seed's crossing) move; the others keep
    # their positions bit for bit
    st = decode_stages(g, {**DEFAULTS, "refit_min_samples": 0})
    ns = st["ns"]
    pos = st["pos"].numpy()[:ns]
    failed = (pos == st["quads"]["crossing"].numpy()[st["seeds"]["seeds"].numpy()[:ns]]).all(1)
    refit = decode_stages(g, dict(DEFAULTS))["pos"].numpy()[:ns]
    moved = (refit != pos).any(1)
    assert 0.05 < failed.mean() < 0.95 and moved.any() and not (moved & ~failed).any()
    for bad in (-1, 1, 2, True, 3.0):
        with pytest.raises(ValueError, match="refit_min_samples"):
            decode(g, refit_min_samples=bad)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("rotated", [False, True])
def test_regress_places_noisy_cube_corners_on_their_planes(rotated, device):
    """At noise 0.05 on a cube's large faces the BDF slope is ~1/100 per voxel, so the corners come
    from the face planes; samples of a neighbouring face (another plane) must not join a face's
    fit (without the normal test: corners 3-4 voxels off, face recall 0.33)."""
    v, f = T.unit_cube(0.15, 0.85)
    if rotated:
        a, b = 0.5, 0.3
        rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
        v = ((v - 0.5) @ (rz @ rx).T * 0.8 + 0.5).astype(np.float32)
    _assert_noisy_box_decodes_exactly(v, f, 128, 0, device, max_voxels=0.25)


@pytest.mark.parametrize("device", DEVICES)
def test_regress_places_corners_of_faces_hundreds_of_voxels_wide(device):
    """A corner of a face 500 voxels wide owns ~10^5 samples; summed in float32 the fit drifted
    (khronos_BoxTextured: a corner 0.7 voxel off at 512, 0.35-1.27 at 1024, all eight at 2048).
    Only the samples within ``fit_reach`` voxels of the vertex enter its fit."""
    from scipy.spatial import cKDTree
    v, f = T.unit_cube(0.0, 1.0)       # the default aabb: faces 509 voxels wide, 1.5 off the lattice
    g = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=512)
    h = float(g.voxel_size.max())
    d, _ = cKDTree(v).query(decode(g).vertices.cpu().numpy())
    assert len(d) == 8 and d.max() < 0.05 * h, d / h      # full reach: 0.71 voxel


def _assert_noisy_box_decodes_exactly(v, f, res, seed, device, max_voxels):
    """Decode the box (v, f) at res³ with noise 0.05 (torch seed ``seed``) on its BDF: 8 corners
    within ``max_voxels``, every face recovered and none extra."""
    from scipy.spatial import cKDTree
    from bdf_warp._naive_decode import face_scores
    g = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=res,
                        aabb=[[0.0] * 3, [1.0] * 3])
    gen = torch.Generator().manual_seed(seed)
    noise = (0.05 * torch.randn(g.bdf.shape, generator=gen)).to(g.bdf.device)
    g.bdf = torch.where(g.intersected, g.bdf + noise, g.bdf)
    m = decode(g)
    assert m.report["noisy"] == 1
    out = m.vertices.cpu().numpy()
    d, _ = cKDTree(v).query(out)
    assert len(out) == 8 and d.max() < max_voxels / res, d * res
    s = face_scores(v, f, out, m.triangles.cpu().numpy(), m.quads.cpu().numpy(), 1.0 / res)
    assert s["recall"] == 1.0 and s["precision"] == 1.0, s


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("lo, hi, seed", [((0.05, 0.35, 0.45), (0.95, 0.65, 0.55), 0),
                                          ((0.02, 0.4, 0.45), (0.98, 0.6, 0.55), 1),
                                          ((0.02, 0.4, 0.45), (0.98, 0.6, 0.55), 2)])
def test_regress_moves_noisy_seeds_far_along_gentle_faces(lo, hi, seed, device):
    """A long thin box at noise 0.05: along its long faces the BDF rises ~1/120 per voxel, so a
    corner's seed (the node where the noise peaked) sits up to ~12 voxels out along the box. The
    regression's move back must be accepted by its predicted BDF change at the seed, not capped
    by noise / the corner's mean slope (with that cap alone: one corner 11.7-12.5 voxels off,
    face recall 0.33-0.67, in each of these three cases)."""
    v, f = T.unit_cube(0.0, 1.0)
    v = (np.array(lo) + v * (np.array(hi) - np.array(lo))).astype(np.float32)
    _assert_noisy_box_decodes_exactly(v, f, 128, seed, device, max_voxels=0.5)


@pytest.mark.parametrize("device", DEVICES)
def test_faces_are_cycles_of_recovered_edges(device):
    _, _, g = grid_of("fox", 96, device)
    # flips add diagonals by design; the 5-8 edge holes (tested alone) would add chords after the
    # pairs; the orientation repair (tested alone) would reorder the pairs' rows
    st = decode_stages(g, dict(DEFAULTS, flip_edges=False, fill_holes=4, repair_orientation=False))
    e = st["edges"]
    keys = set(e["keys"].numpy()[:e["ne"]].tolist())
    fc = st["faces"]
    tris = fc["tris"].numpy()[:fc["nt"]]
    quads = fc["quads"].numpy()[:fc["nquads"]]
    assert (fc["support"].numpy()[:fc["nt"]] >= 1).all()

    def key(a, b):
        a, b = int(a), int(b)
        return (min(a, b) << 32) | max(a, b)

    # the last rows close 4-edge holes, two triangles each, whose shared diagonal is new by design
    n4 = st["report"]["filled_holes4"] - st["report"]["reopened_holes4"]
    assert n4 > 0
    head, pairs = tris[:len(tris) - 2 * n4], tris[len(tris) - 2 * n4:].reshape(-1, 2, 3)
    for t in head:
        assert len(set(t)) == 3
        assert all(key(t[i], t[(i + 1) % 3]) in keys for i in range(3))
    for t1, t2 in pairs:
        ring = [t1[0], t1[1], t1[2], t2[2]]
        assert len(set(ring)) == 4 and t2[0] == t1[0] and t2[1] == t1[2]
        assert all(key(ring[i], ring[(i + 1) % 4]) in keys for i in range(4))
        assert key(ring[0], ring[2]) not in keys and key(ring[1], ring[3]) not in keys
    for q in quads:
        assert len(set(q)) == 4
        assert all(key(q[i], q[(i + 1) % 4]) in keys for i in range(4))
        assert key(q[0], q[2]) not in keys and key(q[1], q[3]) not in keys
    # no face twice
    assert len({tuple(sorted(t)) for t in tris}) == len(tris)
    # mesh edges = owner pairs across dual-graph edges
    own = st["flood"]["owner"].numpy()[:st["nq"]]
    _, _, de = csr_edges(st)
    a, b = own[de[:, 0]], own[de[:, 1]]
    m = (a != b) & (a >= 0) & (b >= 0)
    ref = {key(x, y) for x, y in zip(a[m], b[m])}
    assert ref == keys


@pytest.mark.skipif("cuda" not in DEVICES, reason="needs CUDA")
def test_cuda_graph_loop_matches_host_loop():
    _, _, g = grid_of("fox", 64, "cuda")
    st = decode_stages(g, dict(DEFAULTS))
    # the decoder's own flood ran as a graph although torch's current stream is the legacy default
    assert st["flood"]["graph"] and st["report"]["flood_graph"] == 1
    gr = st["graph"]
    out = {}
    for use_graph in (True, False):
        for delta in (math.inf, 0.05):
            r = K_sssp.flood_fill(gr["row"], gr["col"], st["weights"], st["seeds"]["seeds"], st["nq"], st["ns"],
                                  delta=delta, use_graph=use_graph)
            out[(use_graph, delta)] = r
    for delta in (math.inf, 0.05):
        a, b = out[(True, delta)], out[(False, delta)]
        assert a["graph"] and not b["graph"]
        assert np.array_equal(a["label"].numpy(), b["label"].numpy())
        assert a["iterations"] == b["iterations"]


@pytest.mark.skipif("cuda" not in DEVICES, reason="needs CUDA")
def test_cuda_graph_failure_falls_back_to_the_host_loop(monkeypatch):
    """When the CUDA graph cannot be launched, the flood fill warns once, restores its start state
    and runs the host loop to the same labels, iterations and relaxations."""
    from bdf_warp.kernels import device_loop
    _, _, g = grid_of("fox", 64, "cuda")
    st = decode_stages(g, dict(DEFAULTS))
    gr = st["graph"]
    args = (gr["row"], gr["col"], st["weights"], st["seeds"]["seeds"], st["nq"], st["ns"])
    want = K_sssp.flood_fill(*args)

    def no_graphs(*a, **k):
        raise RuntimeError("graph launch refused")

    monkeypatch.setattr(device_loop.wp, "capture_launch", no_graphs)
    monkeypatch.setattr(device_loop, "_WARNED", set())
    with pytest.warns(RuntimeWarning, match="flood fill"):
        got = K_sssp.flood_fill(*args)
    assert want["graph"] and not got["graph"]
    assert np.array_equal(want["label"].numpy(), got["label"].numpy())
    assert (want["iterations"], want["relaxations"]) == (got["iterations"], got["relaxations"])


@pytest.mark.skipif("cuda" not in DEVICES, reason="needs CUDA")
@pytest.mark.parametrize("host_rounds", [1, 3])
def test_host_rounds_before_the_capture_give_the_same_mesh(host_rounds, monkeypatch):
    """device_loop.HOST_ROUNDS: the first rounds of each device loop as a host loop, the rest (if
    any) captured, decode Bob to the same mesh bit for bit as capturing every loop whole."""
    from bdf_warp.kernels import device_loop
    _, _, g = grid_of("spaceship_bob", 128, "cuda")
    want = bdf_warp.decode(g)
    monkeypatch.setattr(device_loop, "HOST_ROUNDS", host_rounds)
    got = bdf_warp.decode(g)
    for a, b in ((want.vertices, got.vertices), (want.triangles, got.triangles), (want.quads, got.quads)):
        assert torch.equal(a, b)


@pytest.mark.parametrize("device", DEVICES)
def test_fill_holes3_closes_three_edge_holes_only(device):
    import warp as wp
    from bdf_warp._wp import init_warp, on_device
    from bdf_warp.kernels import holes as K_holes
    init_warp()
    # octahedron: 6 vertices, 8 outward faces; remove two faces that share no edge
    oct_faces = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4],
                          [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]], np.int32)
    keep = np.delete(oct_faces, [0, 6], 0)
    with on_device(device):
        tris = wp.array(keep, dtype=wp.int32, device=device)
        quads = wp.empty((1, 4), dtype=wp.int32, device=device)
        out, nt, nh = K_holes.fill_holes3(tris, len(keep), quads, 0, 6)
        got = out.numpy()[:nt]
    assert nh == 2 and nt == 8
    # the refilled faces are the removed ones, oriented like them (cyclic rotation allowed)
    def canon(t):
        i = int(np.argmin(t))
        return tuple(np.roll(t, -i))
    assert {canon(t) for t in got[6:]} == {canon(oct_faces[0]), canon(oct_faces[6])}
    # a lone triangle (its three boundary edges belong to one face) and a 4-edge hole stay open
    with on_device(device):
        lone = wp.array(np.array([[0, 1, 2]], np.int32), dtype=wp.int32, device=device)
        _, _, nh1 = K_holes.fill_holes3(lone, 1, quads, 0, 3)
        square = np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]], np.int32)   # a pyramid without its base
        _, _, nh2 = K_holes.fill_holes3(wp.array(square, dtype=wp.int32, device=device), 4, quads, 0, 5)
    assert nh1 == 0 and nh2 == 0
    # two candidate holes (0, 1, 3) and (0, 1, 4) on one boundary edge (0, 1): filling both would
    # give (0, 1) three faces, so both stay open
    fan = np.array([[0, 1, 2], [0, 3, 5], [3, 1, 6], [4, 0, 7], [1, 4, 8]], np.int32)
    with on_device(device):
        _, nt3, nh3 = K_holes.fill_holes3(wp.array(fan, dtype=wp.int32, device=device), 5, quads, 0, 9)
    assert nh3 == 0 and nt3 == 5


def _closed_with_every_edge_twice(tris):
    """Each directed edge once and its reverse once: closed and consistently oriented."""
    half = [(int(t[i]), int(t[(i + 1) % 3])) for t in tris for i in range(3)]
    return len(set(half)) == len(half) and all((b, a) in set(half) for a, b in half)


@pytest.mark.parametrize("device", DEVICES)
def test_fill_holes4_closes_four_edge_holes_only(device):
    import warp as wp
    from bdf_warp._wp import init_warp, on_device
    from bdf_warp.kernels import holes as K_holes
    from bdf_warp._naive_decode import fill_holes4_naive
    init_warp()
    # unit cube, 12 outward triangles; remove both triangles of the top face (z = 1)
    cube_v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], np.float32)
    import trimesh
    cube = trimesh.Trimesh(cube_v, trimesh.convex.convex_hull(cube_v).faces, process=False)
    faces = np.asarray(cube.faces, np.int32)
    top = np.all(cube_v[faces][:, :, 2] == 1, axis=1)
    assert top.sum() == 2
    keep = faces[~top]

    def fill(tris, nv, pos):
        with on_device(device):
            q = wp.empty((1, 4), dtype=wp.int32, device=device)
            t = wp.array(tris, dtype=wp.int32, device=device)
            out, nt, nh = K_holes.fill_holes4(t, len(tris), q, 0, nv, wp.array(pos, dtype=wp.vec3, device=device))
            return out.numpy()[:nt], nh

    got, nh = fill(keep, 8, cube_v)
    assert nh == 1 and len(got) == 12
    assert _closed_with_every_edge_twice(got)                  # oriented like the faces around it
    canon = lambda t: tuple(int(x) for x in np.roll(t, -int(np.argmin(t))))
    assert {canon(t) for t in got[10:]} == fill_holes4_naive(keep, np.zeros((0, 4), np.int64), cube_v)
    # the cube without one triangle (a 3-edge hole) and a lone quad of two triangles (its four
    # boundary edges belong to two faces) stay open
    assert fill(faces[1:], 8, cube_v)[1] == 0
    assert fill(faces[top], 8, cube_v)[1] == 0
    # a tent triangle over the hole that already holds one of its diagonals: filling would
    # duplicate that edge
    top_ids = np.unique(faces[top])
    i, j = next((int(i), int(j)) for i in top_ids for j in top_ids
                if i < j and np.abs(cube_v[i] - cube_v[j]).sum() == 2)
    pos9 = np.concatenate([cube_v, np.array([[0.5, 0.5, 2.0]], np.float32)])
    with_diag = np.concatenate([keep, np.array([[i, j, 8]], np.int32)])
    assert fill(with_diag, 9, pos9)[1] == 0
    assert fill_holes4_naive(with_diag, np.zeros((0, 4), np.int64), pos9) == set()
    # four triangles whose boundary holds three 4-cycles through shared corners (0-1-2-3,
    # 0-4-2-5, 1-4-3-5): filling them would put diagonal 0-2 on four faces; they share
    # diagonals pairwise, so none is closed
    pinwheel = np.array([[0, 1, 4], [0, 3, 5], [1, 2, 5], [2, 3, 4]], np.int32)
    pos6 = np.array([[0, 0, 0], [2, 0, 0], [1, 0.5, 0], [0, 2, 0], [1, 2, 1], [2, 2, 1]], np.float32)
    assert fill(pinwheel, 6, pos6)[1] == 0
    assert fill_holes4_naive(pinwheel, np.zeros((0, 4), np.int64), pos6) == set()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name,res,noise", [("fox", 128, 0.0), ("fox", 128, 0.05)])
def test_fill_holes4_matches_naive_on_decoded_faces(device, name, res, noise):
    from bdf_warp.kernels import holes as K_holes
    from bdf_warp._naive_decode import fill_holes4_naive
    _, _, g = grid_of(name, res, device)
    if noise:
        gen = torch.Generator().manual_seed(0)
        g.bdf = torch.where(g.intersected, g.bdf + (torch.randn(g.bdf.shape, generator=gen) * noise).to(g.bdf.device),
                            g.bdf)
    st = decode_stages(g, dict(DEFAULTS, fill_holes=False))
    fc = st["faces"]
    t3, n3, _ = K_holes.fill_holes3(fc["tris"], fc["nt"], fc["quads"], fc["nquads"], st["ns"])
    t4, n4, h4 = K_holes.fill_holes4(t3, n3, fc["quads"], fc["nquads"], st["ns"], st["pos"])
    want = fill_holes4_naive(t3.numpy()[:n3], fc["quads"].numpy()[:fc["nquads"]], st["pos"].numpy()[:st["ns"]])
    assert h4 >= 3 and n4 == n3 + 2 * h4 and len(want) == 2 * h4
    assert {tuple(int(x) for x in np.roll(t, -int(np.argmin(t)))) for t in t4.numpy()[n3:n4]} == want


@pytest.mark.parametrize("device", DEVICES)
def test_fill_holes3_next_boundary_is_the_boundary_of_its_faces(device):
    """fill_holes3's ``next_boundary`` (the boundary less the filled holes' edges, no sort) equals
    the boundary found from its output faces, with quads beside the holes (their face ids move)."""
    import warp as wp
    from bdf_warp.kernels import faces as K_faces
    from bdf_warp.kernels import holes as K_holes
    _, _, g = grid_of("fox", 128, device)
    st = decode_stages(g, DEFAULTS)
    T = st["faces"]["tris"].numpy()[:st["faces"]["nt"]]
    edge = {(t[k], t[(k + 1) % 3]): i for i, t in enumerate(T) for k in range(3)}
    rng = np.random.default_rng(0)
    quads, used = [], set()
    for i in rng.permutation(len(T))[:60]:      # pairs of triangles merged into quads
        a, b, c = T[i]
        j = edge.get((b, a))
        if i in used or j is None or j in used:
            continue
        d = T[j][(list(T[j]).index(b) + 2) % 3]
        quads.append((a, d, b, c))
        used |= {i, j}
    drop = {int(i) for i in rng.permutation(len(T))[:60]} - used     # 3-edge holes, some beside a quad
    drop |= {edge[(d, a)] for a, d, b, c in quads if (d, a) in edge} - used
    keep = [i for i in range(len(T)) if i not in used and i not in drop]
    tris = wp.array(T[keep].astype(np.int32), dtype=wp.int32, device=device)
    qw = wp.array(np.array(quads, np.int32), dtype=wp.int32, device=device)
    out, nt, nh, bd = K_holes.fill_holes3(tris, len(keep), qw, len(quads), st["ns"], next_boundary=True)
    ref = K_faces._boundary(out, nt, qw, len(quads), st["ns"])
    assert nh > 10 and ref is not None and bd["nb"] == ref["nb"] and bd["ne"] == ref["ne"]
    assert (ref["bface"].numpy() >= nt).any()       # a boundary edge of a quad, whose id moved
    for k in ("bkeys", "bface", "vrow", "vcol", "edges"):
        assert np.array_equal(bd[k].numpy(), ref[k].numpy()), k


@pytest.mark.parametrize("device", DEVICES)
def test_choose_fill_diagonals_follows_the_samples(device):
    """A filled 4-edge hole starts on the shorter diagonal; when the BDF samples were drawn from
    the other triangulation it switches (no significance margin), it stays when they agree, and
    it is reopened when neither split explains them or no samples cover it."""
    import warp as wp
    from bdf_warp._wp import init_warp, on_device
    from bdf_warp.kernels import holes as K_holes
    init_warp()
    # kite 0-1-2-3 (counter-clockwise in z = 0): diagonal 1-3 (length 2) is shorter than 0-2 (8)
    verts = np.array([[0, 0, 0], [5, -1, 0], [8, 0, 0], [5, 1, 0], [4, -3, 0]], np.float32)
    before = np.array([[0, 4, 1]], np.int32)                     # an unrelated face before the hole
    filled = np.array([[1, 2, 3], [1, 3, 0]], np.int32)          # as fill_holes4 emits (p0 p1 p2), (p0 p2 p3)

    def run(true_tris, scramble=False, elsewhere=False):
        p, fv, own = _quad_samples(verts, true_tris)
        if elsewhere:
            own[:] = 4
        if scramble:
            fv = np.random.default_rng(0).uniform(1 / 3, 1, len(fv)).astype(np.float32)
        with on_device(device):
            t = wp.array(np.concatenate([before, filled]), dtype=wp.int32, device=device)
            out, nt, switched, reopened = K_holes.choose_fill_diagonals(
                t, 3, 1, 1, wp.array(verts, dtype=wp.vec3, device=device), wp.array(p, dtype=wp.vec3, device=device),
                wp.array(fv, dtype=wp.float32, device=device), wp.array(own, dtype=wp.int32, device=device), len(p),
                5, 1.0)
            return out.numpy()[:nt], switched, reopened

    got, switched, reopened = run(np.array([[0, 1, 2], [0, 2, 3]], np.int32))
    assert (switched, reopened, len(got)) == (1, 0, 3) and np.array_equal(got[0], before[0])
    assert {tuple(sorted(t)) for t in got[1:]} == {(0, 1, 2), (0, 2, 3)}
    assert all(np.cross(verts[t[1]] - verts[t[0]], verts[t[2]] - verts[t[0]])[2] > 0 for t in got[1:])
    got, switched, reopened = run(filled)
    assert (switched, reopened) == (0, 0) and np.array_equal(got[1:], filled)
    # samples that follow no split (values of another sheet, here random): the hole reopens
    got, switched, reopened = run(np.array([[0, 1, 2], [0, 2, 3]], np.int32), scramble=True)
    assert reopened == 1 and np.array_equal(got, before)
    # no samples of the corners inside (a real hole of 8 voxels^2): reopened as well
    got, switched, reopened = run(np.array([[0, 1, 2], [0, 2, 3]], np.int32), elsewhere=True)
    assert reopened == 1 and np.array_equal(got, before)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name,res,noise", [("fox", 128, 0.0), ("fox", 64, 0.05), ("block_coin", 128, 0.0)])
def test_fill_holes_k_matches_exhaustive_naive(device, name, res, noise):
    """The 5-8 edge holes found equal the naive loop walk's; each filled one takes a
    triangulation as good as the best of all its triangulations (the naive enumerates them) and
    walks its sides against the faces beside it; the keep / reopen rule agrees wherever the
    naive cost is not within 10 % of a threshold."""
    from bdf_warp.kernels import flips as K_flips
    from bdf_warp.kernels import holes as K_holes
    from bdf_warp._naive_decode import holes_k_naive, triangles_fit_naive
    _, _, g = grid_of(name, res, device)
    if noise:
        gen = torch.Generator().manual_seed(0)
        g.bdf = torch.where(g.intersected, g.bdf + (torch.randn(g.bdf.shape, generator=gen) * noise).to(g.bdf.device),
                            g.bdf)
    st = decode_stages(g, dict(DEFAULTS, fill_holes=4, flip_edges=False, drop_off_surface=False))
    fc, q, nq, h = st["faces"], st["quads"], st["nq"], float(g.voxel_size.max())
    out, nt2, filled, found = K_holes.fill_holes_k(fc["tris"], fc["nt"], fc["quads"], fc["nquads"], st["ns"],
                                                   st["pos"], q["crossing"], q["quad_bdf"], st["flood"]["owner"], nq, h)
    tris, quads = fc["tris"].numpy()[:fc["nt"]], fc["quads"].numpy()[:fc["nquads"]]
    pos, cross = st["pos"].numpy()[:st["ns"]], q["crossing"].numpy()[:nq]
    fv, own = q["quad_bdf"].numpy()[:nq], st["flood"]["owner"].numpy()[:nq]
    want = holes_k_naive(tris, quads, pos, cross, fv, own, h, miss_penalty=K_flips.FILL_MAX_MSR)
    assert found == len(want) and found >= 2
    added = out.numpy()[fc["nt"]:nt2]
    directed = {(int(t[i]), int(t[(i + 1) % 3])) for t in tris for i in range(3)}
    n_filled = 0
    for loop, (objective, cost, cnt, area, _) in want.items():
        mine = [tuple(int(x) for x in t) for t in added if set(int(x) for x in t) <= set(loop)]
        msr = cost / max(cnt, 1)
        reopen = (area >= 4 and cnt < 0.5 * area) or (cnt >= 3 and msr > K_flips.FILL_MAX_MSR) or objective == np.inf
        clear = abs(msr - K_flips.FILL_MAX_MSR) > 0.1 * K_flips.FILL_MAX_MSR and abs(cnt - 0.5 * area) > 0.05 * area
        if mine:
            n_filled += 1
            assert len(mine) == len(loop) - 2
            nodes = np.nonzero(np.isin(own, loop))[0]
            got_ssr, got_n, _ = triangles_fit_naive(mine, pos, cross, fv, nodes, 2.0 * h)
            got = got_ssr - K_flips.FILL_MAX_MSR * got_n
            assert got <= objective + 1e-3 * abs(objective) + 1e-6
            sides = {(loop[i], loop[(i + 1) % len(loop)]) for i in range(len(loop))}
            mine_directed = {(t[i], t[(i + 1) % 3]) for t in mine for i in range(3)}
            assert sides <= mine_directed and not (mine_directed & directed)
        if clear:
            assert bool(mine) == (not reopen)
    assert n_filled == filled


def _quad_samples(verts, tri_true, n=24):
    """Samples (position, BDF under tri_true, owner = dominant vertex) on a lattice over the quad."""
    pts, vals, own = [], [], []
    for t in tri_true:
        a, b, c = verts[t]
        for i in range(n + 1):
            for j in range(n + 1 - i):
                w = np.array([i, j, n - i - j], np.float64) / n
                if w.min() <= 0.0:
                    continue
                pts.append(w[0] * a + w[1] * b + w[2] * c)
                vals.append(w.max())
                own.append(t[int(np.argmax(w))])
    return np.array(pts, np.float32), np.array(vals, np.float32), np.array(own, np.int32)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("chunk", [None, 32])
def test_quad_fits_match_naive_across_chunks(device, chunk, monkeypatch):
    """The chunked quad fits (at most FIT_CHUNK samples a thread; the default and a smaller size,
    a launch argument) give the float64 reference's sums over quads whose owners hold from a few
    to several chunks of samples, and a quad with no samples gives zeros; the inside test in a pass
    of its own or in the sums gives the same floats."""
    import warp as wp
    from bdf_warp._naive_decode import quad_fit_naive
    from bdf_warp._wp import init_warp, on_device
    from bdf_warp.kernels import flips as K_flips
    if chunk is not None:
        monkeypatch.setattr(K_flips, "FIT_CHUNK", chunk)
    init_warp()
    rng = np.random.default_rng(7)
    nv = 12
    pos = rng.uniform(0, 20, (nv, 3)).astype(np.float32)
    pos[:, 2] = rng.normal(0, 0.3, nv)      # nearly planar, so many samples fall inside
    counts = rng.choice([3, 40, 300, 700], nv)
    counts[:4] = [0, 0, 0, 300]
    owner = np.repeat(np.arange(nv), counts).astype(np.int32)
    samples = rng.uniform(-1, 21, (len(owner), 3)).astype(np.float32)
    samples[:, 2] = rng.normal(0, 0.5, len(owner))
    f = rng.uniform(0, 1, len(owner)).astype(np.float32)
    quads = np.array([rng.permutation(nv)[:4] for _ in range(40)], np.int32)
    corners = np.roll(quads, 1, axis=1)
    corners[-1] = quads[-1]
    quads[0] = corners[0] = [0, 1, 2, 4]    # owners without samples (vertex 4 may have some)
    quads[1] = corners[1] = [0, 1, 2, 0]
    orow = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
    nsamp = counts[quads].sum(1).astype(np.int32)
    empty = np.nonzero(nsamp == 0)[0]
    assert len(empty) and nsamp.max() > 3 * K_flips.FIT_CHUNK
    with on_device(device):
        W = lambda a, t: wp.array(a, dtype=t, device=device)
        args = (W(quads, wp.vec4i), W(corners, wp.vec4i), W(nsamp, wp.int32), len(quads), W(pos, wp.vec3),
                W(samples, wp.vec3), W(f, wp.float32), W(orow, wp.int32), 2.0)
        got = K_flips.quad_fits(*args).numpy()
        # the inside test in a pass of its own (CUDA's way) or in the sums (the CPU's): the same floats
        for two_pass in (True, False):
            monkeypatch.setattr(K_flips, "INSIDE_PASS", two_pass)
            np.testing.assert_array_equal(K_flips.quad_fits(*args).numpy(), got)
    want = quad_fit_naive(quads, corners, pos, samples, owner, f, 2.0)
    assert want[:, 3].sum() > 1000
    # counts may differ where a sample sits within float32 rounding of a barycentric bound
    assert np.abs(got[:, 3] - want[:, 3]).max() <= 1
    np.testing.assert_allclose(got[:, :3], want[:, :3], rtol=2e-3, atol=1e-3)
    np.testing.assert_array_equal(got[empty], 0.0)


@pytest.mark.parametrize("device", DEVICES)
def test_flip_edges_restores_the_diagonal_the_samples_prefer(device):
    """A thin quad decoded along the wrong diagonal (the regions of the two opposite vertices met)
    is flipped back; one decoded along the right diagonal, or whose flip would duplicate an edge,
    is left alone."""
    import warp as wp
    from bdf_warp._wp import init_warp, on_device
    from bdf_warp.kernels import flips as K_flips
    init_warp()
    # thin quad 0-1-2-3 (counter-clockwise in z = 0); the true mesh splits it along 0-2
    verts = np.array([[0, 0, 0], [4, -0.6, 0], [8, 0, 0], [4, 0.6, 0]], np.float32)
    true_tris = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    wrong_tris = np.array([[1, 3, 0], [3, 1, 2]], np.int32)      # diagonal 1-3, same orientation
    p, fv, own = _quad_samples(verts, true_tris)

    def run(tris):
        with on_device(device):
            t = wp.array(tris.copy(), dtype=wp.int32, device=device)
            out, nflip, _ = K_flips.flip_edges(
                t, len(tris), wp.empty((1, 4), dtype=wp.int32, device=device), 0,
                wp.array(verts, dtype=wp.vec3, device=device), wp.array(p, dtype=wp.vec3, device=device),
                wp.array(fv, dtype=wp.float32, device=device), wp.array(own, dtype=wp.int32, device=device),
                len(p), len(verts), 0.1)
            return out.numpy()[:len(tris)], nflip

    def edges(tris):
        return {tuple(sorted((int(t[i]), int(t[(i + 1) % 3])))) for t in tris for i in range(3)}

    def normals_z(tris):
        return [np.cross(verts[t[1]] - verts[t[0]], verts[t[2]] - verts[t[0]])[2] for t in tris]

    got, nflip = run(wrong_tris)
    assert nflip == 1
    assert edges(got) == edges(true_tris)
    assert all(z > 0 for z in normals_z(got))                    # orientation kept
    got, nflip = run(true_tris)
    assert nflip == 0 and edges(got) == edges(true_tris)
    # with a fifth triangle that already holds edge 0-2, the flip would duplicate it: no flip
    verts5 = np.concatenate([verts, np.array([[4, 0, 3]], np.float32)])
    with_dup = np.concatenate([wrong_tris, np.array([[0, 2, 4]], np.int32)])
    verts_saved = verts
    verts = verts5
    got, nflip = run(with_dup)
    verts = verts_saved
    assert nflip == 0
    # a sliver whose orientation vote went wrong walks the shared edge the same way as its
    # neighbour: still flipped, and the pair takes the larger triangle's orientation
    got, nflip = run(np.array([[1, 3, 0], [1, 3, 2]], np.int32))
    assert nflip == 1 and edges(got) == edges(true_tris)
    assert all(z > 0 for z in normals_z(got))
    # a dart (vertex 2 just on vertex 0's side of the wrong diagonal 1-3): the wrong pair is folded,
    # the right one is not; the samples decide as elsewhere
    verts = np.array([[0, 0, 0], [4, -0.6, 0], [3.9, 0, 0], [4, 0.6, 0]], np.float32)
    p, fv, own = _quad_samples(verts, true_tris)
    got, nflip = run(wrong_tris)
    assert nflip == 1 and edges(got) == edges(true_tris)
    assert all(z > 0 for z in normals_z(got))


def _reverse_some(tris, rng, share):
    out = tris.copy()
    pick = rng.random(len(out)) < share
    out[pick] = out[pick][:, [0, 2, 1]]
    return out, pick


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("share,seed", [(0.05, 0), (0.2, 1), (0.45, 2)])
def test_repair_orientation_matches_naive(device, share, seed):
    """The majority-vote repair gives the numpy reference's faces exactly; on a closed sphere with
    a few isolated faces reversed it restores the outward orientation everywhere."""
    import trimesh
    import warp as wp
    from bdf_warp._naive_decode import repair_orientation_naive
    from bdf_warp._wp import init_warp, on_device
    from bdf_warp.kernels import orient as K_orient
    init_warp()
    sphere = trimesh.creation.icosphere(subdivisions=2)
    tris0 = np.asarray(sphere.faces, np.int32)
    rng = np.random.default_rng(seed)
    tris, pick = _reverse_some(tris0, rng, share)
    quads = np.zeros((0, 4), np.int32)
    want_t, want_q, want_rev, want_bad = repair_orientation_naive(tris, quads)
    with on_device(device):
        t = wp.array(tris, dtype=wp.int32, device=device)
        q = wp.empty((1, 4), dtype=wp.int32, device=device)
        rev, bad, before = K_orient.repair_orientation(t, len(tris), q, 0)
        got = t.numpy()
    np.testing.assert_array_equal(got, want_t)
    assert (rev, bad) == (want_rev, want_bad)
    # before the repair, an edge is inconsistent exactly when one of its two faces was reversed
    adj = trimesh.Trimesh(sphere.vertices, tris0, process=False).face_adjacency
    assert before == int((pick[adj[:, 0]] != pick[adj[:, 1]]).sum())
    if share <= 0.05:
        assert bad == 0
        assert trimesh.Trimesh(sphere.vertices, got, process=False).is_winding_consistent
        np.testing.assert_array_equal(np.sort(got, 1), np.sort(tris0, 1))
        assert trimesh.Trimesh(sphere.vertices, got, process=False).volume > 0


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("subdivisions", [2, 3])
def test_repair_orientation_unifies_a_reversed_cap(device, subdivisions):
    """A cap of a sphere reversed whole (its border faces agree with most neighbours, so the
    majority rounds cannot mend it) is turned back by the patch unification: every edge consistent,
    outward (the larger side wins), the same faces as the numpy reference; without it, it stays."""
    import trimesh
    import warp as wp
    from bdf_warp._naive_decode import repair_orientation_naive
    from bdf_warp._wp import init_warp, on_device
    from bdf_warp.kernels import orient as K_orient
    init_warp()
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    tris = np.asarray(sphere.faces, np.int32).copy()
    cap = sphere.triangles_center[:, 2] > 0.3
    tris[cap] = tris[cap][:, [0, 2, 1]]
    quads = np.zeros((0, 4), np.int32)

    def run(unify):
        with on_device(device):
            t = wp.array(tris, dtype=wp.int32, device=device)
            out = K_orient.repair_orientation(t, len(tris), wp.empty((1, 4), dtype=wp.int32, device=device), 0,
                                              unify=unify)
            return t.numpy(), out

    got, (rev, bad, before) = run(True)
    assert before > 0 and bad == 0
    m = trimesh.Trimesh(sphere.vertices, got, process=False)
    assert m.is_winding_consistent and m.volume > 0
    want_t, _, want_rev, want_bad = repair_orientation_naive(tris, quads)
    np.testing.assert_array_equal(got, want_t)
    assert (rev, bad) == (want_rev, want_bad)
    got0, (_, bad0, _) = run(False)
    assert bad0 > 0 and not trimesh.Trimesh(sphere.vertices, got0, process=False).is_winding_consistent


@pytest.mark.skipif("cuda" not in DEVICES, reason="needs CUDA")
@pytest.mark.parametrize("share", [0.0, 0.3])
def test_cuda_orientation_graph_matches_host_loop(share):
    """The patch labelling run as CUDA graphs gives the faces of the host loop (one read per round)
    exactly, on a sphere with a reversed cap and, with share > 0, random faces reversed too."""
    import trimesh
    import warp as wp
    from bdf_warp._wp import init_warp, on_device
    from bdf_warp.kernels import orient as K_orient
    init_warp()
    sphere = trimesh.creation.icosphere(subdivisions=4)
    tris = np.asarray(sphere.faces, np.int32).copy()
    cap = sphere.triangles_center[:, 2] > 0.3
    tris[cap] = tris[cap][:, [0, 2, 1]]
    tris, _ = _reverse_some(tris, np.random.default_rng(3), share)
    got = {}
    for use_graph in (True, False):
        with on_device("cuda"):
            t = wp.array(tris, dtype=wp.int32, device="cuda")
            out = K_orient.repair_orientation(t, len(tris), wp.empty((1, 4), dtype=wp.int32, device="cuda"), 0,
                                              use_graph=use_graph)
            got[use_graph] = (t.numpy(), out)
    from bdf_warp.kernels import device_loop
    assert "orientation patches" not in device_loop._WARNED     # the capture did not fall back
    np.testing.assert_array_equal(got[True][0], got[False][0])
    assert got[True][1] == got[False][1] and got[True][1][2] > 0


@pytest.mark.parametrize("device", DEVICES)
def test_repair_orientation_leaves_a_moebius_strip_no_worse(device):
    """A Moebius strip has no consistent orientation: whatever the hooks give, the repair never
    leaves more inconsistent edges than it found."""
    import warp as wp
    from bdf_warp._wp import init_warp, on_device
    from bdf_warp.kernels import orient as K_orient
    init_warp()
    n = 12
    # vertices i (top) and n + i (bottom) around a ring; the strip's ends join with a half twist
    tris = []
    for i in range(n):
        a, b, c, d = i, i + 1, n + i, n + i + 1
        if i == n - 1:
            b, d = n, 0          # the twist: top meets bottom
        tris += [[a, c, b], [b, c, d]]
    tris = np.array(tris, np.int32)
    with on_device(device):
        t = wp.array(tris, dtype=wp.int32, device=device)
        rev, bad, before = K_orient.repair_orientation(t, len(tris), wp.empty((1, 4), dtype=wp.int32, device=device),
                                                       0)
    assert 1 <= bad <= max(before, 1)


@pytest.mark.parametrize("device", DEVICES)
def test_repair_orientation_reverses_quads(device):
    """A quad walked against its two triangle neighbours is reversed (a, b, c, d) -> (a, d, c, b)."""
    import warp as wp
    from bdf_warp._naive_decode import repair_orientation_naive
    from bdf_warp._wp import init_warp, on_device
    from bdf_warp.kernels import orient as K_orient
    init_warp()
    # square 0-1-2-3 (a quad) between triangles (1, 0, 4) below and (3, 2, 5) above, all facing +z
    tris = np.array([[1, 0, 4], [3, 2, 5]], np.int32)
    quads = np.array([[0, 3, 2, 1]], np.int32)       # walked clockwise: against both neighbours
    with on_device(device):
        t = wp.array(tris, dtype=wp.int32, device=device)
        q = wp.array(quads, dtype=wp.int32, device=device)
        rev, bad, before = K_orient.repair_orientation(t, 2, q, 1)
        got_q = q.numpy()
    assert (rev, bad, before) == (1, 0, 2)
    np.testing.assert_array_equal(got_q, [[0, 1, 2, 3]])
    want_t, want_q, _, _ = repair_orientation_naive(tris, quads)
    np.testing.assert_array_equal(got_q, want_q)


def _decoded_faces(st):
    fc = st["faces"]
    return fc["tris"].numpy()[:fc["nt"]], fc["quads"].numpy()[:fc["nquads"]], st["pos"].numpy()[:st["ns"]]


@pytest.mark.parametrize("device", DEVICES)
def test_off_surface_flags_match_naive(device):
    from bdf_warp._naive_decode import off_surface_naive
    from bdf_warp.decoder import _frame
    from bdf_warp._wp import on_device
    from bdf_warp.kernels import offsurface as K_off
    # a self-intersecting game asset: its parts cross, so some decoded faces span empty space
    _, _, g = grid_of("spaceship_bob", 128, device)
    st = decode_stages(g, dict(DEFAULTS, drop_off_surface=False))
    tris, quads, pos = _decoded_faces(st)
    fc = st["faces"]
    lo, h = _frame(g)
    got = K_off.off_surface_flags(fc["tris"], fc["nt"], fc["quads"], fc["nquads"], st["pos"], st["keys"], len(g),
                                  g.resolution, lo, h).numpy()[:len(tris) + len(quads)]
    want = off_surface_naive(g.coords, np.array(lo), np.array(h), pos, tris, quads)
    assert want.sum() > 0 and (~want).sum() > 0
    # same float32 arithmetic; a contracted multiply-add on CUDA may floor a sample that lies
    # on a voxel plane the other way
    assert (got.astype(bool) != want).sum() <= (0 if device == "cpu" else max(1, len(want) // 500))
    # quads are read in place as (0, 1, 2) + (0, 2, 3): any four vertices make a test quad
    import warp as wp
    fake = np.concatenate([tris[0::2, :3], tris[1::2, :1][:len(tris[0::2])]], 1)[:len(tris) // 2].astype(np.int32)
    with on_device(device):
        wq = wp.array(fake, dtype=wp.int32, device=device)
        got_q = K_off.off_surface_flags(fc["tris"], fc["nt"], wq, len(fake), st["pos"], st["keys"], len(g),
                                        g.resolution, lo, h).numpy()
    want_q = off_surface_naive(g.coords, np.array(lo), np.array(h), pos, tris, fake)
    assert want_q[len(tris):].sum() > 0
    assert (got_q.astype(bool) != want_q).sum() <= (0 if device == "cpu" else max(1, len(want_q) // 500))


@pytest.mark.parametrize("device", DEVICES)
def test_drop_off_surface_removes_only_faces_across_empty_space(device):
    v, f, g = grid_of("spaceship_bob", 256, device)
    h = float(g.voxel_size.max())
    kept = decode(g)
    full = decode(g, drop_off_surface=False)
    assert kept.report["off_surface_faces"] > 0
    assert len(kept.triangles) + len(kept.quads) == len(full.triangles) + len(full.quads) - \
        kept.report["off_surface_faces"]
    from bdf_warp._naive_decode import face_scores
    s_kept = face_scores(v, f, kept.vertices.cpu().numpy(), kept.triangles.cpu().numpy(), kept.quads.cpu().numpy(), h)
    s_full = face_scores(v, f, full.vertices.cpu().numpy(), full.triangles.cpu().numpy(), full.quads.cpu().numpy(), h)
    assert s_kept["recall"] == s_full["recall"]            # no true face was removed
    assert s_kept["precision"] > s_full["precision"] + 0.015  # measured 0.555 -> 0.580 (CPU)
    # a clean closed mesh loses nothing
    assert decode(grid_of("fox", 128, device)[2]).report["off_surface_faces"] == 0
    # "auto" leaves noisy fields alone (their vertices sit voxels off, so roughly right faces would go)
    gen = torch.Generator().manual_seed(0)
    g.bdf = torch.where(g.intersected, g.bdf + 0.05 * torch.randn(g.bdf.shape, generator=gen).to(g.bdf.device),
                        g.bdf)
    auto = decode(g)
    assert auto.report["noisy"] == 1 and auto.report["off_surface_faces"] == 0
    assert decode(g, drop_off_surface=True).report["off_surface_faces"] > 0
    with pytest.raises(ValueError, match="drop_off_surface"):
        decode(g, drop_off_surface="yes")


@pytest.mark.parametrize("device", devices())
def test_public_stage_api_is_typed_and_matches_decode(device):
    v, f = T.load_bundled("flag")
    g = bdf_warp.encode(torch.from_numpy(v), torch.from_numpy(f), resolution=48, device=device)
    st = bdf_warp.decode_stages(g, {"persistence": 0.3})
    assert st.options == bdf_warp.DecodeOptions(persistence=0.3)
    q, gr, s, r, fc = st.quads, st.graph, st.seeds, st.regions, st.faces
    assert q.center.shape == q.normal.shape == q.crossing.shape == (q.count, 3) and q.bdf.shape == (q.count,)
    assert gr.row.shape == (q.count + 1,) and gr.col.shape == (2 * gr.edges,) and int(gr.row[-1]) == 2 * gr.edges
    assert s.nodes.shape == (s.count,) and st.positions.shape == (s.count, 3)
    assert r.owner.shape == (q.count,) and int(r.owner.max()) < s.count
    assert fc.triangles.shape[1] == 3 and fc.quads.shape[1] == 4 and int(fc.triangles.max()) < s.count
    a, b = st.mesh(), decode(g, persistence=0.3)
    assert torch.equal(a.vertices, b.vertices) and torch.equal(a.triangles, b.triangles)
    assert st.report["seeds"] == s.count


def test_decode_options_validate_in_one_place():
    with pytest.raises(TypeError, match="unknown decode option"):
        bdf_warp.DecodeOptions.from_mapping({"persistance": 0.3})
    with pytest.raises(ValueError, match="alpha must be >= 0"):
        bdf_warp.DecodeOptions(alpha=-1.0)
    with pytest.raises(ValueError, match="placement must be one of"):
        bdf_warp.DecodeOptions.from_mapping(None, placement="nowhere")
    with pytest.raises(TypeError, match="DecodeOptions or a mapping"):
        bdf_warp.DecodeOptions.from_mapping(3)
    assert DEFAULTS == bdf_warp.DecodeOptions().as_dict()
    assert bdf_warp.DecodeOptions.from_mapping(bdf_warp.DecodeOptions(threshold=0.5), alpha=10.0) == \
        bdf_warp.DecodeOptions(threshold=0.5, alpha=10.0)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name,res,noise", [("fox", 96, 0.0), ("spaceship_bob", 128, 0.05)])
def test_mesh_edges_and_fill_holes3_match_naive(device, name, res, noise):
    from bdf_warp._naive_decode import fill_holes3_naive, mesh_edges_naive
    from bdf_warp.evaluate import add_bdf_noise
    from bdf_warp.kernels import faces as K_faces
    from bdf_warp.kernels import holes as K_holes
    _, _, g = grid_of(name, res, device)
    st = decode_stages(add_bdf_noise(g, noise, seed=1), fill_holes=False)
    gr, owner = st.graph, st.regions.owner
    with_wp = st["graph"]
    e = K_faces.mesh_edges(with_wp["row"], with_wp["col"], st["flood"]["owner"], st.quads.count)
    keys = e["keys"].numpy()[:e["ne"]]
    got = {(int(k >> 32), int(k & 0xFFFFFFFF)): int(m) for k, m in zip(keys, e["mult"].numpy()[:e["ne"]])}
    assert got == mesh_edges_naive(gr.row.cpu().numpy(), gr.col.cpu().numpy(), owner.cpu().numpy())
    fc = st["faces"]
    out, nt, nh = K_holes.fill_holes3(fc["tris"], fc["nt"], fc["quads"], fc["nquads"], st.seeds.count)
    added = {tuple(int(x) for x in np.roll(t, -int(np.argmin(t)))) for t in out.numpy()[fc["nt"]:nt]}
    want = fill_holes3_naive(st.faces.triangles.cpu().numpy(), st.faces.quads.cpu().numpy())
    assert nh == len(added) == len(want) and added == want


@pytest.mark.parametrize("device", DEVICES)
def test_read_slices_gathers_every_part_in_order(device):
    """``primitives.read_slices`` against numpy slicing: 1-8 int32 parts (one gather launch),
    empty parts among them, and more than 8 parts or another dtype (the copy path); each result
    keeps its values after later reads (which reuse the CUDA staging buffers, grown on the way)."""
    import warp as wp
    from bdf_warp.kernels.primitives import read_slices
    rng = np.random.default_rng(0)
    kept = []
    for n in list(range(1, 9)) * 4 + [9, 12, 40]:
        parts, want = [], []
        for _ in range(n):
            a = rng.integers(-1000, 1000, size=int(rng.integers(1, 20))).astype(np.int32)
            start = int(rng.integers(0, len(a)))
            count = int(rng.integers(0, len(a) - start + 1))
            parts.append((wp.array(a, dtype=wp.int32, device=device), start, count))
            want.append(a[start:start + count])
        got = read_slices(*parts)
        assert np.array_equal(got, np.concatenate(want))
        kept.append((got, np.concatenate(want)))
    assert all(np.array_equal(g, w) for g, w in kept)
    f = wp.array(np.arange(6, dtype=np.float32), device=device)
    assert np.array_equal(read_slices((f, 1, 3), (f, 5, 1)), np.float32([1, 2, 3, 5]))


@pytest.mark.parametrize("device", DEVICES)
def test_csr_from_degrees_matches_a_sorted_csr(device):
    """``primitives.csr_from_degrees`` (count, scan, scatter, sort each row) against the CSR of the
    keys sorted with numpy: rows of 0 to 40 entries (the insertion sort's longest), empty rows,
    no keys at all."""
    import warp as wp
    from bdf_warp.kernels.primitives import csr_from_degrees
    rng = np.random.default_rng(3)
    for rows, ne in ((1, 0), (7, 0), (1, 40), (50, 300), (2000, 9000)):
        pairs = {(int(rng.integers(0, rows)), int(rng.integers(0, 10 ** 6))) for _ in range(ne)}
        pairs = np.array(sorted(pairs, key=lambda p: rng.random()), dtype=np.int64).reshape(-1, 2)
        keys = (pairs[:, 0] << 32) | pairs[:, 1]
        degree = np.bincount(pairs[:, 0], minlength=rows + 1).astype(np.int32) if len(pairs) else \
            np.zeros(rows + 1, np.int32)
        row, col = csr_from_degrees(wp.array(keys if len(keys) else np.zeros(1, np.int64), dtype=wp.int64,
                                             device=device), len(keys), wp.array(degree, device=device))
        s = np.sort(keys)
        want_row = np.searchsorted(s >> 32, np.arange(rows + 1), side="left")
        assert np.array_equal(row.numpy(), want_row)
        assert np.array_equal(col.numpy()[:len(s)], (s & 0xFFFFFFFF).astype(np.int32))
