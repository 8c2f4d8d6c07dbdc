"""Kernel maps (Warp) against naive references; sparse convolutions against dense torch ops."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from bdf_warp import sparse
from bdf_warp._naive_sparse import downsample_naive, neighbor_map_naive
from bdf_warp.models.sparse import (SparseConv3d, SparseDownsample, SparseStructure, SparseTensor,
                                    SparseUpsample)


def random_structure(resolution=9, batch=3, density=0.25, seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    for b in range(batch):
        ijk = np.argwhere(rng.random((resolution,) * 3) < density)
        rows.append(np.concatenate([np.full((len(ijk), 1), b), ijk], 1))
    return np.concatenate(rows).astype(np.int32)


@pytest.mark.parametrize("kernel_size", [3, 5])
def test_neighbor_map_matches_naive(device, kernel_size):
    c = random_structure(resolution=9, batch=3)
    got = sparse.neighbor_map(torch.from_numpy(c).to(device), 9, kernel_size).cpu().numpy()
    np.testing.assert_array_equal(got, neighbor_map_naive(c, kernel_size))


@pytest.mark.parametrize("resolution", [8, 9])
def test_downsample_and_parent_maps_match_naive(device, resolution):
    c = random_structure(resolution=resolution, batch=2, density=0.3, seed=1)
    ct = torch.from_numpy(c).to(device)
    m = sparse.downsample_map(ct, resolution)
    parents, parent, children = downsample_naive(c)
    np.testing.assert_array_equal(m.coords.cpu().numpy(), parents)
    np.testing.assert_array_equal(m.parent.cpu().numpy(), parent)
    np.testing.assert_array_equal(m.children.cpu().numpy(), children)
    assert m.resolution == (resolution + 1) // 2
    np.testing.assert_array_equal(sparse.parent_map(ct, resolution, m.coords).cpu().numpy(), parent)
    # a structure already validated: no check and the batch size given, the same maps
    t = sparse.downsample_map(ct, resolution, check=False, batch_size=2)
    for a, b in ((t.coords, m.coords), (t.parent, m.parent), (t.children, m.children)):
        assert torch.equal(a, b)


def test_maps_refuse_bad_structures(device):
    c = torch.from_numpy(random_structure()).to(device)
    with pytest.raises(ValueError, match="not sorted"):
        sparse.neighbor_map(c.flip(0).contiguous(), 9)
    with pytest.raises(ValueError, match="not sorted"):
        sparse.neighbor_map(torch.cat([c[:1], c]).contiguous(), 9)      # a duplicate voxel
    with pytest.raises(ValueError, match="int32"):
        sparse.neighbor_map(c.long(), 9)
    with pytest.raises(ValueError, match="resolution 4"):
        sparse.neighbor_map(c, 4)
    with pytest.raises(TypeError):
        sparse.neighbor_map(c.cpu().numpy(), 9)
    with pytest.raises(ValueError, match="no parent"):
        sparse.parent_map(c, 9, sparse.downsample_map(c, 9).coords[1:].contiguous())
    sorted_c, order = sparse.sort_coords(c.flip(0).contiguous(), 9)
    assert torch.equal(sorted_c, c)
    assert torch.equal(c.flip(0)[order], c)


def test_empty_structure(device):
    c = torch.zeros((0, 4), dtype=torch.int32, device=device)
    assert sparse.neighbor_map(c, 8).shape == (0, 27)
    m = sparse.downsample_map(c, 8)
    assert m.coords.shape == (0, 4) and m.children.shape == (0, 8)


def _dense(coords, feats, batch, resolution):
    cl = coords.long()
    d = torch.zeros((batch, resolution, resolution, resolution, feats.shape[1]), dtype=feats.dtype,
                    device=feats.device)
    d = d.index_put((cl[:, 0], cl[:, 1], cl[:, 2], cl[:, 3]), feats)
    return d.permute(0, 4, 1, 2, 3)


def _at(dense, coords):
    cl = coords.long()
    return dense.permute(0, 2, 3, 4, 1)[cl[:, 0], cl[:, 1], cl[:, 2], cl[:, 3]]


@pytest.mark.parametrize("impl", ["gather", "scatter"])
def test_conv_matches_dense_conv3d_forward_and_gradients(device, impl):
    torch.manual_seed(0)
    R, B = 8, 2
    c = torch.from_numpy(random_structure(R, B, 0.3, seed=2)).to(device)
    s = SparseStructure(c, R, B)
    x = torch.randn(len(s), 5, dtype=torch.float64, device=device, requires_grad=True)
    conv = SparseConv3d(5, 4, impl=impl).double().to(device)
    y = conv(SparseTensor(x, s)).feats
    xd = x.detach().clone().requires_grad_(True)
    yd = _at(F.conv3d(_dense(c, xd, B, R), conv.weight.permute(0, 4, 1, 2, 3), conv.bias, padding=1), c)
    torch.testing.assert_close(y, yd, rtol=1e-10, atol=1e-10)
    g = torch.randn_like(y)
    gx, gw, gb = torch.autograd.grad((y * g).sum(), [x, conv.weight, conv.bias])
    gxd, gwd, gbd = torch.autograd.grad((yd * g).sum(), [xd, conv.weight, conv.bias])
    torch.testing.assert_close(gx, gxd, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(gw, gwd, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(gb, gbd, rtol=1e-10, atol=1e-10)


def test_down_and_up_match_dense_strided_convolutions(device):
    torch.manual_seed(1)
    R, B = 8, 2
    c = torch.from_numpy(random_structure(R, B, 0.3, seed=3)).to(device)
    s = SparseStructure(c, R, B)
    x = torch.randn(len(s), 5, dtype=torch.float64, device=device, requires_grad=True)
    down = SparseDownsample(5, 6).double().to(device)
    z = down(SparseTensor(x, s))
    assert z.structure is s.down()[1]
    dense = _dense(c, x, B, R)
    zd = F.conv3d(dense, down.weight.permute(0, 4, 1, 2, 3), down.bias, stride=2)
    torch.testing.assert_close(z.feats, _at(zd, z.coords), rtol=1e-10, atol=1e-10)
    up = SparseUpsample(6, 3).double().to(device)
    u = up(z, s)
    ud = F.conv_transpose3d(_dense(z.coords, z.feats, B, R // 2), up.weight.permute(4, 0, 1, 2, 3), up.bias, stride=2)
    torch.testing.assert_close(u.feats, _at(ud, c), rtol=1e-10, atol=1e-10)
    # gradients flow through both to the input, as through the dense pair
    g = torch.randn_like(u.feats)
    gx = torch.autograd.grad((u.feats * g).sum(), x, retain_graph=True)[0]
    gxd = torch.autograd.grad((_at(ud, c) * g).sum(), x)[0]
    torch.testing.assert_close(gx, gxd, rtol=1e-10, atol=1e-10)


def test_sparse_tensor_from_batch_shares_storage(device):
    from bdf_warp import encode
    from bdf_warp.data import collate
    from bdf_warp.testing import load_bundled
    v, f = load_bundled("block_coin")
    g = encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=24)
    batch = collate([g, g])
    x = SparseTensor.from_batch(batch)
    assert x.feats.data_ptr() == batch.features.data_ptr()
    assert x.coords.data_ptr() == batch.coords.data_ptr()
    assert x.structure.counts() == (len(g), len(g))
    levels = x.structure.levels(2)
    assert [s.resolution for s in levels] == [24, 12, 6]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="bf16 autocast is checked on CUDA")
def test_conv_under_bf16_autocast_on_cuda():
    torch.manual_seed(0)
    c = torch.from_numpy(random_structure(12, 2, 0.3, seed=4)).cuda()
    s = SparseStructure(c, 12, 2)
    x = torch.randn(len(s), 16, device="cuda")
    conv = SparseConv3d(16, 16).cuda()
    ref = conv(SparseTensor(x, s)).feats
    with torch.autocast("cuda", dtype=torch.bfloat16):
        y = conv(SparseTensor(x, s)).feats
    assert y.dtype == torch.bfloat16
    torch.testing.assert_close(y.float(), ref, rtol=5e-2, atol=5e-2)


def test_down_and_up_gradients_match_plain_autograd(device):
    """The gather-only backwards of the stride-2 maps (no index-add) give plain autograd's gradients."""
    from bdf_warp.models.sparse.conv import gather_rows
    torch.manual_seed(2)
    R, B = 8, 2
    c = torch.from_numpy(random_structure(R, B, 0.35, seed=5)).to(device)
    s = SparseStructure(c, R, B)
    m, coarse = s.down()
    x = torch.randn(len(s), 3, dtype=torch.float64, device=device, requires_grad=True)
    h = torch.randn(len(coarse), 4, dtype=torch.float64, device=device, requires_grad=True)
    down = SparseDownsample(3, 4).double().to(device)
    up = SparseUpsample(4, 3).double().to(device)
    gd = torch.randn(len(coarse), 4, dtype=torch.float64, device=device)
    gu = torch.randn(len(s), 3, dtype=torch.float64, device=device)
    got = torch.autograd.grad((down(SparseTensor(x, s)).feats * gd).sum() + (up(SparseTensor(h, coarse), s).feats * gu).sum(),
                              [x, h, down.weight, up.weight])
    # the same layers through index_select (whose backward is autograd's index-add)
    zr = gather_rows(x, m.children).reshape(len(coarse), -1) @ down.weight.reshape(4, -1).t() + down.bias
    y = (h.index_select(0, m.parent.long()) @ up.weight.reshape(3 * 8, 4).t()).view(-1, 3, 8)
    ur = torch.gather(y, 2, s.octant().view(-1, 1, 1).expand(-1, 3, 1)).squeeze(2) + up.bias
    ref = torch.autograd.grad((zr * gd).sum() + (ur * gu).sum(), [x, h, down.weight, up.weight])
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
