"""decode_batch against decode: every sample's mesh bit-identical to decoding its grid alone."""
import numpy as np
import pytest
import torch

import bdf_warp
from bdf_warp import testing as T
from bdf_warp.decode_batch import SAMPLE_REPORT_KEYS
from bdf_warp.evaluate import add_bdf_noise
from bdf_warp.testing import devices, load_bundled

DEVICES = devices()
RES = 96
# the model options (models/vae.py MODEL_DECODE_OPTIONS), written out so the test does not import torch models
MODEL_OPTIONS = {"persistence": 0.2, "noisy": True, "persistence_smooth": 0, "fit_noise_radius": 24.0,
                 "refit_min_samples": 4}


def _grids(device, res=RES):
    """The bundled meshes, each exact and with BDF noise, each grid in its own frame (encode's
    default aabb: a different voxel size per mesh)."""
    out = []
    for name in ("fox", "flag", "block_coin", "spaceship_bob"):
        v, f = load_bundled(name)
        g = bdf_warp.encode(torch.from_numpy(v), torch.from_numpy(f), resolution=res, device=device)
        out += [g, add_bdf_noise(g, 0.05, seed=1).to(device)]
    return out


def _assert_same(alone, batched):
    assert len(alone) == len(batched)
    for i, (a, b) in enumerate(zip(alone, batched)):
        assert torch.equal(a.vertices, b.vertices), f"sample {i}: vertices differ"
        assert torch.equal(a.triangles, b.triangles), f"sample {i}: triangles differ"
        assert torch.equal(a.quads, b.quads), f"sample {i}: quads differ"
        for k in SAMPLE_REPORT_KEYS:
            assert a.report[k] == b.report[k], f"sample {i}: report[{k!r}] {a.report[k]} != {b.report[k]}"
        if "noise_sigma" in a.report:
            assert a.report["noise_sigma"] == b.report["noise_sigma"]


@pytest.fixture(scope="module", params=DEVICES)
def grids(request):
    return _grids(request.param)


@pytest.mark.parametrize("options", [None, {"noisy": True}, MODEL_OPTIONS, dict(MODEL_OPTIONS, drop_off_surface=True),
                                     {"placement": "fit"}, {"persistence": 0, "fill_holes": 4}],
                         ids=["defaults", "noisy_smoothed_test", "model", "model_off_surface", "fit", "nms_fill4"])
def test_decode_batch_is_bit_identical_to_decode(grids, options):
    alone = [bdf_warp.decode(g, options) for g in grids]
    batched = bdf_warp.decode_batch(grids, options)
    _assert_same(alone, batched)
    assert sum(m.triangles.shape[0] for m in batched) > 1000      # the meshes are not trivial


def test_decode_batch_restores_dropped_crossings_as_decode(grids):
    """Grids with 2 % of their intersected flags dropped (as a model misses them): the batch's
    repair (sample-major face keys on the batch's lattice) restores the same edges as each grid
    alone, so every sample decodes to the same mesh."""
    from bdf_warp.evaluate import drop_intersected
    dropped = [drop_intersected(g, 0.02, seed=i)[0] for i, g in enumerate(grids[0::2])]
    alone = [bdf_warp.decode(g) for g in dropped]
    batched = bdf_warp.decode_batch(dropped)
    _assert_same(alone, batched)
    restored = sum(m.report["restored_crossings"] for m in alone)
    assert restored > 0 and batched[0].report["batch"]["restored_crossings"] == restored


def test_decode_batch_passes(grids):
    """One pass for fields of one kind; noisy="auto" over mixed fields: one pass for each kind."""
    clean = grids[0::2]
    assert bdf_warp.decode_batch(clean)[0].report["batch"]["passes"] == 1
    assert bdf_warp.decode_batch(grids, noisy=True)[0].report["batch"]["passes"] == 1
    mixed = bdf_warp.decode_batch(grids)
    assert mixed[0].report["batch"]["passes"] == 2
    assert [m.report["noisy"] for m in mixed] == [0, 1] * 4
    assert mixed[1].report["batch"]["samples"] == 4


@pytest.mark.parametrize("device", DEVICES)
def test_decode_batch_mixed_resolutions_empty_grids_and_grid_batches(device):
    v, f = T.unit_cube(0.1, 0.9)
    a = bdf_warp.encode(v, f, resolution=32, device=device)
    b = bdf_warp.encode(v * 0.5 + 0.2, f, resolution=48, device=device)
    empty = bdf_warp.BDFGrid(torch.zeros((0, 3), dtype=torch.int32, device=device),
                             torch.zeros((0, 3), device=device), torch.zeros((0, 3), dtype=torch.bool, device=device),
                             torch.zeros((0, 3), device=device), torch.ones((0, 1), device=device), 32,
                             torch.tensor([[0.0] * 3, [1.0] * 3]))
    got = bdf_warp.decode_batch([a, empty, b, a])
    _assert_same([bdf_warp.decode(g) for g in (a, empty, b, a)], got)
    assert got[0].report["batch"]["passes"] == 2           # one a resolution
    assert got[1].vertices.shape == (0, 3) and got[1].triangles.shape == (0, 3)
    tv, tf = T.tetrahedron()
    gb = bdf_warp.encode_batch([(v, f), (tv, tf)], resolution=32, device=device)
    _assert_same([bdf_warp.decode(g) for g in gb.grids()], bdf_warp.decode_batch(gb))
    assert bdf_warp.decode_batch([]) == []


def test_decode_batch_rejects_bad_input():
    v, f = T.unit_cube(0.1, 0.9)
    g = bdf_warp.encode(v, f, resolution=32)
    with pytest.raises(TypeError, match="sequence of BDFGrid"):
        bdf_warp.decode_batch(g)
    with pytest.raises(TypeError, match=r"grids\[1\] is a dict"):
        bdf_warp.decode_batch([g, {}])
    bad = bdf_warp.BDFGrid(g.coords, g.dual, g.intersected, g.bdf.clone(), g.split, g.resolution, g.aabb)
    bad.bdf[0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"grids\[1\]: grid.bdf\[0\] is not finite"):
        bdf_warp.decode_batch([g, bad])
    with pytest.raises(TypeError):
        bdf_warp.decode_batch([g], not_an_option=1)
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="several devices"):
            bdf_warp.decode_batch([g, g.to("cuda")])


def test_decode_batch_splits_passes_by_free_memory(monkeypatch):
    """Grids that do not fit the free memory together go in several passes (the same meshes); the free
    memory is read once a pass, and a grid that alone does not fit is refused by index."""
    from bdf_warp import encoder
    from bdf_warp.decoder import estimate_decode_bytes
    v, f = T.unit_cube(0.1, 0.9)
    grids = [bdf_warp.encode(v * s + 0.05, f, resolution=32) for s in (1.0, 0.9, 0.8, 0.7)]
    need = [estimate_decode_bytes(g) for g in grids]
    reads = []

    def free(device, n):
        reads.append(n)
        return need[0] + need[1]          # room for two of these grids at a time

    monkeypatch.setattr(encoder, "free_bytes_for", free)
    got = bdf_warp.decode_batch(grids)
    assert len(reads) == 2 + 1        # once a pass, and again where the third grid did not fit
    assert got[0].report["batch"]["passes"] == 2
    _assert_same([bdf_warp.decode(g) for g in grids], got)
    monkeypatch.setattr(encoder, "free_bytes_for", lambda device, n: need[0] // 2)
    with pytest.raises(encoder.InsufficientMemoryError, match=r"grids\[0\]"):
        bdf_warp.decode_batch(grids)


def test_decode_batch_vertex_materials():
    v, f = T.unit_cube(0.1, 0.9)
    g = bdf_warp.encode(v, f, resolution=32)
    g.material = torch.rand((len(g), 6), generator=torch.Generator().manual_seed(0))
    alone, batched = bdf_warp.decode(g), bdf_warp.decode_batch([g, g])
    for m in batched:
        assert torch.equal(m.vertex_material, alone.vertex_material)
    assert np.isfinite(batched[0].vertex_material.numpy()).all()


def _naive_edge_stats(tris, quads):
    """Boundary / non-manifold edges and boundary loops (components of the boundary edges), in Python."""
    uses = {}
    for face in [*tris, *quads]:
        for a, b in zip(face, [*face[1:], face[0]]):
            e = (min(a, b), max(a, b))
            uses[e] = uses.get(e, 0) + 1
    boundary = [e for e, n in uses.items() if n == 1]
    parent = {}

    def root(x):
        while parent.setdefault(x, x) != x:
            x = parent[x]
        return x
    for a, b in boundary:
        parent[root(a)] = root(b)
    return len(boundary), sum(n > 2 for n in uses.values()), len({root(v) for e in boundary for v in e})


@pytest.mark.parametrize("device", DEVICES)
def test_face_edge_stats_per_sample(device):
    """face_edge_stats with vertex_sample: each sample's counts as its faces give alone (naive reference)."""
    import warp as wp
    from bdf_warp.kernels import faces as K_faces
    rng = np.random.default_rng(3)
    samples = []          # per sample: triangles, quads (local vertex ids), vertex count
    for b in range(4):
        v, f = load_bundled(("fox", "flag", "block_coin", "spaceship_bob")[b])
        keep = rng.random(len(f)) > 0.2 * b             # sample 0 closed-ish, the others with holes punched
        f = f[keep]
        quads = np.zeros((0, 4), np.int64) if b % 2 == 0 else np.array([[0, 1, 2, 3], [3, 2, 1, 0], [0, 1, 2, 3]])
        samples.append((f, quads, len(v)))
    offs = np.cumsum([0] + [n for _, _, n in samples])
    tris = np.concatenate([f + o for (f, _, _), o in zip(samples, offs)]).astype(np.int32)
    quads = np.concatenate([q + o for (_, q, _), o in zip(samples, offs)]).astype(np.int32)
    vs = np.concatenate([np.full(n, b) for b, (_, _, n) in enumerate(samples)]).astype(np.int32)
    w = lambda a, t: wp.array(a, dtype=t, device=device)
    got = K_faces.face_edge_stats(w(tris, wp.int32), len(tris), w(quads, wp.int32), len(quads), int(offs[-1]),
                                  vertex_sample=w(vs, wp.int32), samples=len(samples))
    want = [_naive_edge_stats(f.tolist(), q.tolist()) for f, q, _ in samples]
    assert [w_[0] for w_ in want] == got["boundary_edges"]
    assert [w_[1] for w_ in want] == got["nonmanifold_edges"]
    assert [w_[2] for w_ in want] == got["holes"]
    assert sum(w_[2] for w_ in want) > 0 and sum(w_[1] for w_ in want) > 0     # the case has both to count
    for b, (f, q, n) in enumerate(samples):           # and the single-mesh call agrees with the reference
        one = K_faces.face_edge_stats(w(f.astype(np.int32), wp.int32), len(f), w(q.astype(np.int32), wp.int32),
                                      len(q), n)
        assert (one["boundary_edges"], one["nonmanifold_edges"], one["holes"]) == want[b]
