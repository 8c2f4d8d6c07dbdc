"""Batched encoder: every sample bit-identical to the one-mesh encode, errors naming the sample,
memory chunking, collate and the dataset's batch path. CPU always, CUDA when present."""
import numpy as np
import pytest
import torch

import bdf_warp
from bdf_warp import encoder as E
from bdf_warp.data import MeshDataset, collate
from bdf_warp.testing import load_bundled, square_patch, tetrahedron, unit_cube

FIELDS = ("coords", "dual", "intersected", "bdf", "split")
TRELLIS = [[-0.5] * 3, [0.5] * 3]


def _meshes(device):
    out = []
    for name in ("fox", "block_coin", "flag", "spaceship_bob"):
        v, f = load_bundled(name)
        out.append((torch.as_tensor(bdf_warp.normalize(v), dtype=torch.float32, device=device),
                    torch.as_tensor(f, dtype=torch.int64, device=device)))
    v, f = tetrahedron()
    out.append((torch.as_tensor(v, dtype=torch.float32, device=device), torch.as_tensor(f, device=device)))
    return out


def _same(g, h):
    return all(torch.equal(getattr(g, k), getattr(h, k)) for k in FIELDS) and g.report == h.report \
        and torch.equal(g.aabb, h.aabb) and g.resolution == h.resolution


@pytest.mark.parametrize("aabb", [None, TRELLIS], ids=["own-aabb", "trellis-aabb"])
def test_batch_is_bit_identical_to_single(device, aabb):
    meshes = _meshes(device)
    if aabb is not None:
        meshes = meshes[:4]                   # the tetrahedron lies outside TRELLIS.2's cube
    gb = bdf_warp.encode_batch(meshes, 96, aabb=aabb)
    assert len(gb) == len(meshes) and gb.report["chunks"] == 1 and gb.report["path"] == "eager"
    assert gb.coords.shape[1] == 4 and gb.coords.dtype == torch.int32
    assert torch.equal(gb.coords[:, 0].cpu(), torch.repeat_interleave(torch.arange(len(meshes)),
                                                                      gb.offsets.diff()).int())
    for b, (v, f) in enumerate(meshes):
        assert _same(bdf_warp.encode(v, f, resolution=96, aabb=aabb), gb.grid(b)), f"sample {b} differs"


def test_batch_is_deterministic_and_order_free(device):
    meshes = _meshes(device)[:4]
    a = bdf_warp.encode_batch(meshes, 64)
    b = bdf_warp.encode_batch(meshes, 64)
    assert all(torch.equal(getattr(a, k), getattr(b, k)) for k in FIELDS)
    rev = bdf_warp.encode_batch(meshes[::-1], 64)
    for i in range(4):
        assert _same(a.grid(i), rev.grid(3 - i))


def test_mesh_without_crossings_inside_a_batch(device):
    """A triangle smaller than a voxel gives an empty grid and the same report as alone."""
    tiny_v = torch.tensor([[0.1, 0.1, 0.1], [0.101, 0.1, 0.1], [0.1, 0.101, 0.1]], device=device)
    tiny_f = torch.tensor([[0, 1, 2]], device=device)
    meshes = _meshes(device)[:2]
    meshes.insert(1, (tiny_v, tiny_f))
    box = torch.tensor(TRELLIS)
    gb = bdf_warp.encode_batch(meshes, 32, aabb=box)
    alone = bdf_warp.encode(tiny_v, tiny_f, resolution=32, aabb=box)
    assert len(alone) == 0 and gb.counts[1] == 0
    assert _same(alone, gb.grid(1))
    for b in (0, 2):
        assert _same(bdf_warp.encode(*meshes[b], resolution=32, aabb=box), gb.grid(b))


def test_per_mesh_aabbs(device):
    cube_v, cube_f = unit_cube()
    patch_v, patch_f = square_patch()
    meshes = [(torch.as_tensor(cube_v, device=device), torch.as_tensor(cube_f, device=device)),
              (torch.as_tensor(patch_v, device=device), torch.as_tensor(patch_f, device=device))]
    boxes = [[[-0.25] * 3, [1.25] * 3], None]
    gb = bdf_warp.encode_batch(meshes, 24, aabb=boxes)
    for b, box in enumerate(boxes):
        assert _same(bdf_warp.encode(*meshes[b], resolution=24, aabb=box), gb.grid(b))


def test_collate_of_a_batch_equals_collate_of_its_grids(device):
    gb = bdf_warp.encode_batch(_meshes(device)[:3], 64)
    a, b = collate(gb), collate(gb.grids())
    assert torch.equal(a.coords, b.coords) and torch.equal(a.features, b.features)
    assert torch.equal(a.offsets.cpu(), b.offsets.cpu()) and a.counts == b.counts
    assert torch.equal(a.aabbs, b.aabbs)


def test_bad_input_names_the_sample(device):
    good = _meshes(device)[4]
    v, f = good
    nan_v = v.clone()
    nan_v[2, 1] = float("nan")
    cases = [
        ((v, f[:0]), ValueError, r"meshes\[1\]: the mesh is empty"),
        ((nan_v, f), ValueError, r"meshes\[1\]:.*(NaN|finite)"),
        ((v, f + 10), ValueError, r"meshes\[1\]: faces\[0\].*references vertex"),
        ("not a mesh", TypeError, r"meshes\[1\]: expected a \(vertices, faces\) pair"),
    ]
    for bad, err, pattern in cases:
        with pytest.raises(err, match=pattern):
            bdf_warp.encode_batch([good, bad, good], 16)
    with pytest.raises(ValueError, match="empty list"):
        bdf_warp.encode_batch([], 16)
    with pytest.raises(ValueError, match=r"aabb must be None, \(2, 3\) or \(3, 2, 3\)"):
        bdf_warp.encode_batch([good] * 3, 16, aabb=np.zeros((2, 2, 3)))


def test_memory_splits_the_batch_into_chunks(device, monkeypatch):
    meshes = _meshes(device)[:4]
    whole = bdf_warp.encode_batch(meshes, 64)
    needs = [E.estimate_encode_bytes(*E._prepare(v, f, 64, None, device)[:2], 64,
                                     float(E._prepare(v, f, 64, None, device)[4].min())) for v, f in meshes]
    monkeypatch.setattr(E, "free_bytes_for", lambda dev, need: max(needs) + 1)
    parts = bdf_warp.encode_batch(meshes, 64)
    assert parts.report["chunks"] > 1 and "memory" in parts.report["split_reason"]
    assert all(torch.equal(getattr(whole, k), getattr(parts, k)) for k in FIELDS)
    assert parts.reports == whole.reports
    monkeypatch.setattr(E, "free_bytes_for", lambda dev, need: min(needs) - 1)
    with pytest.raises(E.InsufficientMemoryError, match=r"meshes\[\d\] alone needs"):
        bdf_warp.encode_batch(meshes, 64)


def test_key_axis_limit_splits_the_batch(device, monkeypatch):
    meshes = _meshes(device)[:3]
    whole = bdf_warp.encode_batch(meshes, 64)
    monkeypatch.setattr(E, "AXIS_LIMIT", 2 * 64)            # two meshes of R=64 per launch set
    parts = bdf_warp.encode_batch(meshes, 64)
    assert parts.report["chunks"] == 2 and "key axis" in parts.report["split_reason"]
    assert all(torch.equal(getattr(whole, k), getattr(parts, k)) for k in FIELDS)


def test_mesh_dataset_batches_through_encode_batch(device):
    from bdf_warp import assets
    paths = [assets.path(n) for n in ("fox", "block_coin", "flag")]
    ds = MeshDataset(paths, 48, augment=True, device=device, seed=3)
    ds.set_epoch(1)
    grids = ds.__getitems__([2, 0, 1])
    for g, i in zip(grids, [2, 0, 1]):
        assert _same(ds[i], g)
    loader = torch.utils.data.DataLoader(ds, batch_size=3, collate_fn=collate)
    batch = next(iter(loader))
    assert batch.batch_size == 3 and batch.counts == tuple(len(ds[i]) for i in range(3))


class _OneByOne(torch.utils.data.Dataset):
    """A MeshDataset seen without its encode_batch: the budgeted batches encode item by item."""

    def __init__(self, ds):
        self.ds = ds

    def __len__(self):
        return len(self.ds)

    def __getitem__(self, i):
        return self.ds[i]

    def set_epoch(self, e):
        self.ds.set_epoch(e)


def test_voxel_budget_batches_encode_together_and_give_the_same_batches():
    from bdf_warp import assets
    from bdf_warp.data import VoxelBudgetBatches
    paths = [assets.path(n) for n in ("fox", "block_coin", "flag", "spaceship_bob")]
    ds = MeshDataset(paths, 40, augment=True, device="cpu", seed=5)
    sizes = [len(ds[i]) for i in range(4)]
    budget = sorted(sizes)[1] + sorted(sizes)[2]          # some batches break on the budget
    together = VoxelBudgetBatches(ds, batch_size=3, max_voxels=budget, seed=2)
    alone = VoxelBudgetBatches(_OneByOne(ds), batch_size=3, max_voxels=budget, seed=2)
    calls = []
    encode_batch = ds.encode_batch
    ds.encode_batch = lambda idx: calls.append(list(idx)) or encode_batch(idx)
    a, b = iter(together), iter(alone)
    for _ in range(6):                                    # 6 batches cross epoch boundaries
        (ga, ia), (gb, ib) = next(a), next(b)
        assert ia == ib and len(ga) == len(gb)
        assert all(_same(x, y) for x, y in zip(ga, gb))
        assert together.state_dict() == alone.state_dict()
    assert calls and max(len(c) for c in calls) > 1       # encode_batch did the encoding

