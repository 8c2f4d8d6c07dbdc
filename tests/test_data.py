"""Training-loop data: GridDataset, MeshDataset + augmentation, collate, bucketing sampler."""
import os
import shutil

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

import bdf_warp
from bdf_warp import data as D
from bdf_warp import preprocess as P
from bdf_warp.assets import BUNDLED
from bdf_warp.assets import path as asset_path
from bdf_warp.grid import BDFGrid
from bdf_warp.testing import devices

DEVICES = devices()      # "cpu" first where Warp can build CPU kernels

RES = 32
NAMES = sorted(BUNDLED)
FIELDS = ("coords", "dual", "intersected", "bdf", "split")


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """The bundled meshes preprocessed at 32 and 40."""
    root = tmp_path_factory.mktemp("data")
    src = root / "src"
    src.mkdir()
    for name in NAMES:
        shutil.copy(asset_path(name), src)
    P.preprocess(src, root / "out", [RES, 40], device=DEVICES[0], progress=False)
    return src, root / "out"


def grids_on(device, res=RES):
    out = []
    for name in NAMES:
        v, f = P.load_mesh(asset_path(name))
        out.append(bdf_warp.encode(torch.from_numpy(bdf_warp.normalize(v)).to(device),
                                   torch.from_numpy(f).to(device), resolution=res,
                                   aabb=[[-0.5] * 3, [0.5] * 3]))
    return out


def empty_grid(device, res=RES):
    z = lambda w, dt: torch.zeros((0, w), dtype=dt, device=device)  # noqa: E731
    return BDFGrid(z(3, torch.int32), z(3, torch.float32), z(3, torch.bool), z(3, torch.float32),
                   z(1, torch.float32), res, torch.tensor([[-0.5] * 3, [0.5] * 3]))


# -- collate -------------------------------------------------------------------------------------
def test_collate_layout(device):
    grids = grids_on(device) + [empty_grid(device)]
    b = D.collate(grids)
    counts = [len(g) for g in grids]
    n = sum(counts)
    assert b.coords.shape == (n, 4) and b.coords.dtype == torch.int32
    assert b.features.shape == (n, 9) and b.features.dtype == torch.float32
    assert b.offsets.dtype == torch.int64 and b.offsets.tolist() == [0] + np.cumsum(counts).tolist()
    assert b.counts == tuple(counts) and len(b) == b.batch_size == len(grids) and b.num_voxels == n
    assert b.resolution == RES and b.channels == D.DEFAULT_FEATURES
    for t in (b.coords, b.features, b.offsets):
        assert t.device == grids[0].device and t.is_contiguous()
    for i, g in enumerate(grids):
        a, e = b.offsets[i].item(), b.offsets[i + 1].item()
        assert (b.coords[a:e, 0] == i).all()
        assert torch.equal(b.coords[a:e, 1:], g.coords)
        assert torch.equal(b.features[a:e, 0:3], g.dual - 0.5)                 # TRELLIS.2 shape-VAE input
        assert torch.equal(b.features[a:e, 3:6], g.intersected.float() - 0.5)
        assert torch.equal(b.features[a:e, 6:9], g.bdf)
        c, f = b.sample(i)
        assert torch.equal(c, g.coords) and torch.equal(f, b.features[a:e])
    assert b.channel_slice("bdf") == slice(6, 9)
    six = D.collate(grids, features=D.SHAPE_VAE_FEATURES)
    assert six.features.shape == (n, 6) and torch.equal(six.features, b.features[:, :6])
    ten = D.collate(grids, features=("bdf", "split"))
    assert ten.features.shape == (n, 4) and torch.equal(ten.features[:, 3:], torch.cat([g.split for g in grids]))


def test_collate_no_copies(device):
    """Outputs stay on the grids' device; per-sample access and same-device moves are views."""
    grids = grids_on(device)
    b = D.collate(grids)
    assert b.features.device == b.coords.device == b.offsets.device == grids[0].device
    row_f = b.features.stride(0) * b.features.element_size()
    row_c = b.coords.stride(0) * b.coords.element_size()
    for i in range(len(grids)):
        c, f = b.sample(i)
        a = sum(b.counts[:i])
        assert f.data_ptr() == b.features.data_ptr() + a * row_f              # a view, not a copy
        assert c.data_ptr() == b.coords.data_ptr() + a * row_c + 4            # skips the batch column
    assert b.to(device) is b
    single = D.collate(grids[:1])
    c, f = single.sample(0)
    assert f.data_ptr() == single.features.data_ptr() and c.data_ptr() == single.coords.data_ptr() + 4
    if grids[0].device.type == "cpu":
        # grids read by GridDataset on the CPU are used in place (no copy in .to("cpu"))
        g = grids[0]
        assert all(getattr(g.to("cpu"), k).data_ptr() == getattr(g, k).data_ptr() for k in FIELDS)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_mesh_to_features_without_host_round_trip():
    """CUDA mesh tensors -> encode -> collate -> features: every tensor stays on the GPU, and
    collate neither synchronises nor copies through the host (sync debug mode raises on both)."""
    dev = torch.device("cuda")
    grids = grids_on(dev)
    assert all(getattr(g, k).is_cuda for g in grids for k in FIELDS)
    torch.cuda.synchronize()
    before = torch.cuda.memory_allocated(dev)
    torch.cuda.set_sync_debug_mode("error")
    try:
        b = D.collate(grids)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert b.features.is_cuda and b.coords.is_cuda and b.offsets.is_cuda
    n = b.num_voxels
    out_bytes = n * 4 * 4 + n * 9 * 4 + (len(grids) + 1) * 8
    assert torch.cuda.memory_allocated(dev) - before <= out_bytes + 3 * 512      # only the outputs
    cpu = D.collate([g.to("cpu") for g in grids])
    assert torch.equal(b.features.cpu(), cpu.features) and torch.equal(b.coords.cpu(), cpu.coords)


def test_collate_errors(device):
    g = grids_on(device)[:2]
    with pytest.raises(ValueError, match="empty"):
        D.collate([])
    with pytest.raises(TypeError, match="BDFGrid"):
        D.collate([g[0], "x"])
    with pytest.raises(ValueError, match="resolution"):
        D.collate([g[0], empty_grid(device, res=64)])
    with pytest.raises(ValueError, match="unknown feature"):
        D.collate(g, features=("dual", "normals"))
    with pytest.raises(ValueError, match="twice"):
        D.collate(g, features=("bdf", "bdf"))
    if device.type == "cuda":
        with pytest.raises(ValueError, match="on"):
            D.collate([g[0], g[1].to("cpu")])


def test_batch_grids_inverts_collate(device):
    """batch.grids() gives back the collated grids (dual to the rounding of the -0.5 centring),
    each in its own frame, with the empty sample kept."""
    grids = grids_on(device)
    moved = bdf_warp.encode(torch.from_numpy(np.array([[0, 0, 0], [2, 0, 0], [0, 3, 0]], np.float32)).to(device),
                            torch.tensor([[0, 1, 2]], device=device), resolution=RES)     # another aabb
    grids = grids + [moved, empty_grid(device)]
    b = D.collate(grids, features=("dual", "intersected", "bdf", "split"))
    back = b.grids()
    assert len(back) == len(grids)
    for g, r in zip(grids, back):
        assert r.device == g.device and r.resolution == g.resolution and torch.equal(r.aabb, g.aabb)
        for k in ("coords", "intersected", "bdf", "split"):
            assert torch.equal(getattr(r, k), getattr(g, k)), k
        torch.testing.assert_close(r.dual, g.dual, rtol=0, atol=6e-8)
        r.validate()
    # a batch without split or bdf channels: neutral values, and decode_dc still works on it
    b6 = D.collate(grids[:1], features=D.SHAPE_VAE_FEATURES)
    r = b6.grids()[0]
    assert bool((r.split == 1).all()) and bool((r.bdf == 0).all())
    assert torch.equal(r.intersected, grids[0].intersected)
    assert len(bdf_warp.decode_dc(r).triangles) == len(bdf_warp.decode_dc(grids[0]).triangles)


def test_batch_grids_from_a_prediction(device):
    """A model's output over the batch's voxels: thresholded flags, clamped duals, BDF only on
    intersected edges, voxels re-sorted, the default frame when the batch has no boxes."""
    g = grids_on(device)[0]
    b = D.collate([g], features=("dual", "intersected", "bdf", "split"))
    n = b.num_voxels
    gen = torch.Generator().manual_seed(0)
    pred = (b.features.cpu() + 0.3 * torch.randn(b.features.shape, generator=gen)).to(device)
    pred.requires_grad_(True)                  # a live model's output: the grids must not keep its graph
    r = b.grids(pred, intersected_threshold=0.1)[0]
    assert not any(getattr(r, k).requires_grad for k in ("dual", "bdf", "split"))
    pred = pred.detach()
    x = pred[:, b.channel_slice("intersected")]
    assert torch.equal(r.intersected, x > 0.1)
    assert float(r.dual.min()) >= 0.0 and float(r.dual.max()) <= 1.0
    assert bool((r.bdf[~r.intersected] == 0).all())
    assert torch.equal(r.bdf[r.intersected], pred[:, b.channel_slice("bdf")][r.intersected])
    assert float(r.split.min()) > 0 and bool((r.split == pred[:, -1:].clamp_min(1e-6)).all())
    m = bdf_warp.decode(r)                     # a noisy field decodes (no crash, a mesh)
    assert m.vertices.device == g.device
    # voxels a model emits out of order come back sorted, their features with them
    perm = torch.randperm(n, generator=gen).to(device)
    shuffled = D.SparseBatch(b.coords[perm], b.features[perm], b.offsets, b.counts, b.resolution, b.channels)
    s = shuffled.grids()[0]
    assert torch.equal(s.coords, g.coords) and torch.equal(s.bdf, g.bdf)
    assert torch.equal(s.aabb, torch.tensor(P.TRELLIS_AABB, dtype=torch.float32))   # no boxes: TRELLIS.2's
    assert torch.equal(b.grids(aabb=[[0, 0, 0], [2, 2, 2]])[0].aabb, torch.tensor([[0.0] * 3, [2.0] * 3]))
    with pytest.raises(ValueError, match="must be"):
        b.grids(pred[:, :4])
    with pytest.raises(ValueError, match="intersected"):
        D.collate([g], features=("dual", "bdf")).grids()
    with pytest.raises(ValueError, match="aabb"):
        b.grids(aabb=[[0, 0, 0], [0, 1, 1]])
    with pytest.raises(TypeError, match="torch.Tensor"):
        b.grids(pred.cpu().numpy())
    bad = D.SparseBatch(b.coords, b.features, b.offsets, b.counts, b.resolution, b.channels, b.aabbs[0])
    with pytest.raises(ValueError, match="aabbs"):
        bad.grids()


# -- GridDataset ---------------------------------------------------------------------------------
def test_grid_dataset(prepared):
    src, out = prepared
    with pytest.raises(ValueError, match="resolution"):
        D.GridDataset(out)                          # two resolutions there: pick one
    ds = D.GridDataset(out, resolution=RES)
    assert len(ds) == len(NAMES) and ds.resolution == RES
    keys = [r["asset"] for r in ds.records]
    assert keys == sorted(keys)
    for i in range(len(ds)):
        g = ds[i]
        assert isinstance(g, BDFGrid) and g.resolution == RES and len(g) == ds.sizes[i]
        m = ds.meta(i)
        assert len(m["norm_centre"]) == 3 and m["norm_scale"] > 0 and m["status"] == "ok"
    direct = grids_on("cpu")
    by_key = {r["asset"]: ds[i] for i, r in enumerate(ds.records)}
    for name, g in zip(NAMES, direct):
        loaded = by_key[BUNDLED[name]]
        assert all(torch.equal(getattr(loaded, k), getattr(g, k)) for k in FIELDS)
    # a manifest file works like its folder; a folder without a manifest is scanned
    assert [r["id"] for r in D.GridDataset(out / P.MANIFEST, resolution=40).records] == \
        [r["id"] for r in D.GridDataset(out, resolution=40).records]
    scan = D.GridDataset(out / "r40")
    assert len(scan) == len(NAMES) and scan.resolution == 40 and all(s > 0 for s in scan.sizes)
    with pytest.raises(ValueError, match="no grids at resolution"):
        D.GridDataset(out, resolution=64)
    with pytest.raises(ValueError, match="no preprocessed data"):
        D.GridDataset(out / "missing")
    with pytest.raises(TypeError):
        D.GridDataset(3)
    # sharding: the ranks' slices partition the items
    parts = [D.GridDataset(out, resolution=RES, shard=True, rank=r, world_size=3) for r in range(3)]
    assert sorted(i for p in parts for i in (r["id"] for r in p.records)) == sorted(r["id"] for r in ds.records)
    assert all(p.sharded for p in parts) and not ds.sharded
    with pytest.raises(ValueError, match="rank"):
        D.GridDataset(out, resolution=RES, shard=True, rank=3, world_size=3)


def test_dataloader_end_to_end(prepared):
    _, out = prepared
    ds = D.GridDataset(out, resolution=RES)
    sampler = D.BucketBatchSampler(ds, batch_size=2, seed=1)
    seen = []
    for batch in DataLoader(ds, batch_sampler=sampler, collate_fn=D.collate):
        assert isinstance(batch, D.SparseBatch) and batch.features.shape[1] == 9
        seen.append(batch.batch_size)
    assert sum(seen) == len(ds) and max(seen) <= 2


# -- MeshDataset and augmentation ----------------------------------------------------------------
def signed_volume(v, f):
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)


def test_augment():
    v, f = P.load_mesh(asset_path("fox"))           # watertight after welding
    v = bdf_warp.normalize(v)
    vol = signed_volume(v.astype(np.float64), f)
    aug = D.Augment(rotate="so3", stretch=0.2, flip=True, scale=(0.6, 0.9))
    flips_seen = set()
    for seed in range(8):
        va, fa = aug(v, f, np.random.default_rng(seed))
        assert va.dtype == np.float32 and fa.dtype == np.int64 and va.shape == v.shape
        assert np.abs(va).max() <= 0.5 * 0.9 + 1e-6 and np.abs(va).max() >= 0.5 * 0.6 - 1e-3
        assert signed_volume(va.astype(np.float64), fa) * vol > 0       # mirrors keep normals outward
        flips_seen.add(bool((fa[:, 1] == f[:, 2]).all()))
        again = aug(v, f, np.random.default_rng(seed))
        assert np.array_equal(again[0], va) and np.array_equal(again[1], fa)
    assert flips_seen == {True, False}
    # 24 axis-aligned rotations keep an axis-aligned box axis-aligned
    box, bf = bdf_warp.testing.unit_cube(-0.3, 0.3)
    vb, _ = D.Augment(rotate="axis24", stretch=0.0, flip=False, scale=(1.0, 1.0))(box, bf, np.random.default_rng(3))
    assert np.allclose(np.sort(np.unique(np.round(vb, 5))), [-0.5 * 0.99999, 0.5 * 0.99999], atol=1e-5)
    for bad in (dict(rotate="spin"), dict(stretch=1.5), dict(scale=(0.5, 1.2)), dict(scale=(0.0, 1.0))):
        with pytest.raises(ValueError):
            D.Augment(**bad)
    with pytest.raises(TypeError):
        D.Augment(scale=3)


def test_mesh_dataset(prepared, device):
    src, out = prepared
    plain = D.MeshDataset(src, RES, augment=False, device=device)
    assert len(plain) == len(NAMES) and plain.sizes is None
    pre = D.GridDataset(out, resolution=RES)
    for i in range(len(plain)):
        g = plain[i]
        assert g.device.type == torch.device(device).type
        ref = pre[i]                                           # same sorted order, same encode
        assert all(torch.equal(getattr(g, k).cpu(), getattr(ref, k)) for k in FIELDS)
    ds = D.MeshDataset(src, RES, augment=True, device=device, seed=7, cache=True)
    a0, a1 = ds[0], ds[0]
    assert all(torch.equal(getattr(a0, k), getattr(a1, k)) for k in FIELDS)   # seeded: reproducible
    ds.set_epoch(1)
    b0 = ds[0]
    assert len(b0) != len(a0) or not torch.equal(b0.coords, a0.coords)           # a new draw
    batch = D.collate([ds[i] for i in range(len(ds))])
    assert batch.features.device.type == torch.device(device).type
    parts = [D.MeshDataset(src, RES, device=device, shard=True, rank=r, world_size=2) for r in range(2)]
    assert sorted(parts[0].paths + parts[1].paths) == plain.paths
    with pytest.raises(TypeError):
        D.MeshDataset(src, "32")
    with pytest.raises(ValueError):
        D.MeshDataset(src, 1)
    with pytest.raises(TypeError, match="augment"):
        D.MeshDataset(src, RES, augment="yes")
    with pytest.raises(ValueError, match="sizes"):
        D.MeshDataset(src, RES, sizes=[1, 2])
    with pytest.raises(IndexError):
        plain[len(plain)]


# -- bucketing sampler ---------------------------------------------------------------------------
def test_bucket_sampler():
    rng = np.random.default_rng(0)
    sizes = rng.integers(100, 100_000, size=1000).tolist()
    s = D.BucketBatchSampler(sizes, batch_size=16, seed=3, pool_batches=8)
    batches = list(s)
    assert len(batches) == len(s) == 63
    flat = sorted(i for b in batches for i in b)
    assert flat == list(range(1000))                          # every sample exactly once
    assert all(len(b) <= 16 for b in batches)
    # similar sizes inside a batch: far less spread than random batches
    spread = np.mean([np.ptp([sizes[i] for i in b]) for b in batches])
    random_spread = np.mean([np.ptp(rng.choice(sizes, 16)) for _ in range(200)])
    assert spread < 0.2 * random_spread
    assert list(D.BucketBatchSampler(sizes, batch_size=16, seed=3, pool_batches=8)) == batches   # seeded
    s.set_epoch(1)
    assert list(s) != batches and sorted(i for b in s for i in b) == list(range(1000))
    # a voxel budget
    budget = D.BucketBatchSampler(sizes, max_voxels=300_000, seed=0)
    for b in budget:
        assert sum(sizes[i] for i in b) <= 300_000 or len(b) == 1
    assert sorted(i for b in budget for i in b) == list(range(1000))
    huge = D.BucketBatchSampler([10, 5_000_000, 20], max_voxels=1000, shuffle=False)
    assert sorted(map(sorted, huge)) == [[0, 2], [1]]
    # drop_last keeps full batches only
    assert all(len(b) == 16 for b in D.BucketBatchSampler(sizes, batch_size=16, drop_last=True))


def test_bucket_sampler_sharding():
    sizes = list(range(1, 102))
    ranks = [D.BucketBatchSampler(sizes, batch_size=4, seed=5, num_replicas=3, rank=r) for r in range(3)]
    lengths = [len(r) for r in ranks]
    assert len(set(lengths)) == 1                               # same number of steps on every rank
    everything = [i for r in ranks for b in r for i in b]
    assert set(everything) == set(range(101))                  # padding repeats, never loses, samples
    assert sum(lengths) == -(-26 // 3) * 3
    mine = [set(i for b in r for i in b) for r in ranks]
    assert len(mine[0] & mine[1]) <= 4 * 2                      # only the padding overlaps
    dropped = [D.BucketBatchSampler(sizes, batch_size=4, seed=5, num_replicas=3, rank=r, drop_last=True)
               for r in range(3)]
    assert all(len(d) == 8 for d in dropped)

    class Sharded:
        sizes = [1, 2, 3]
        sharded = True
    assert D.BucketBatchSampler(Sharded(), batch_size=1).num_replicas == 1   # not sharded twice
    for bad in (dict(), dict(batch_size=0), dict(batch_size=2, num_replicas=2, rank=2)):
        with pytest.raises(ValueError):
            D.BucketBatchSampler(sizes, **bad)
    with pytest.raises(TypeError):
        D.BucketBatchSampler(["a"], batch_size=2)
    with pytest.raises(ValueError, match="sizes"):
        D.BucketBatchSampler(D.MeshDataset(os.path.dirname(asset_path("fox")), RES, device="cpu"), batch_size=2)
