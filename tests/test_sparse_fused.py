"""The fused implicit-GEMM convolution (Triton) against the gather/scatter reference, forward and
every gradient: random structures, real grids, a batch of meshes, empty structures, channel counts
that are not a multiple of the tile.

CUDA runs the compiled kernels. Without a GPU the same kernels run on CPU tensors through Triton's
interpreter (``TRITON_INTERPRET=1``, set here before the kernels are first imported), so the CPU
suite checks the kernel's logic too. The interpreter cannot compute in bfloat16, so bfloat16 is
checked on CUDA and float16 stands in for it on the CPU.
"""
import os

import pytest
import torch

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

from bdf_warp.models.sparse import SparseConv3d, SparseStructure, SparseTensor  # noqa: E402
from bdf_warp.models.sparse.conv import fused_available, sparse_conv3d  # noqa: E402

triton = pytest.importorskip("triton")


@pytest.fixture(params=["cpu", "cuda"])
def fdevice(request):
    """The devices the fused kernel runs on here: CUDA when present, else the CPU interpreter."""
    if request.param == "cuda" and not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    if request.param == "cpu" and not fused_available("cpu"):
        pytest.skip("the CPU runs the fused kernel only under TRITON_INTERPRET=1 (set when there is no GPU)")
    return torch.device(request.param)


def _random_structure(resolution, batch, density, seed, device):
    g = torch.Generator().manual_seed(seed)
    rows = []
    for b in range(batch):
        ijk = torch.nonzero(torch.rand((resolution,) * 3, generator=g) < density)
        rows.append(torch.cat([torch.full((len(ijk), 1), b), ijk], 1))
    return SparseStructure(torch.cat(rows).to(torch.int32).to(device), resolution, batch)


def _grid_structure(device, names=("fox",), resolution=64):
    from bdf_warp import encode
    from bdf_warp.data import collate
    from bdf_warp.testing import load_bundled
    grids = []
    for name in names:
        v, f = load_bundled(name)
        grids.append(encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=resolution))
    batch = collate(grids)
    return SparseStructure(batch.coords, batch.resolution, batch.batch_size)


def _rel(a, b):
    a, b = a.detach(), b.detach()
    return float((a.double() - b.double()).norm() / b.double().norm().clamp_min(1e-30))


def _compare(s: SparseStructure, ci: int, co: int, dtype: torch.dtype, tol: float, seed: int = 0, bias=True):
    """The fused path in ``dtype`` against the float64 scatter reference: output and x/w/b gradients."""
    dev = s.device
    torch.manual_seed(seed)
    table = s.neighbors(3)
    x = torch.randn(len(s), ci, device=dev)
    w = torch.randn(co, 3, 3, 3, ci, device=dev) / (27 * ci) ** 0.5
    b = torch.randn(co, device=dev) if bias else None
    gy = torch.randn(len(s), co, device=dev)

    def run(impl, dt, x, w, b):
        x = x.detach().requires_grad_(True)
        w = w.detach().requires_grad_(True)
        b = b.detach().requires_grad_(True) if b is not None else None
        if dev.type == "cuda" and dt == torch.bfloat16:
            with torch.autocast("cuda", dtype=torch.bfloat16):
                y = sparse_conv3d(x, table, w, b, impl=impl)
        else:
            y = sparse_conv3d(x.to(dt), table, w.to(dt), b.to(dt) if b is not None else None, impl=impl)
        grads = torch.autograd.grad(y, [t for t in (x, w, b) if t is not None], gy.to(y.dtype))
        return y, grads

    y, g = run("fused", dtype, x, w, b)
    yr, gr = run("scatter", torch.float64, x.double(), w.double(), b.double() if b is not None else None)
    assert y.shape == (len(s), co)
    assert y.dtype == dtype
    errs = {"y": _rel(y, yr), **{f"g{n}": _rel(a, r) for n, a, r in zip("xwb", g, gr)}}
    assert all(e < tol for e in errs.values()), errs
    return errs


# fp32 products without TF32 (tight); reduced precision within the stated relative tolerance
FP32_TOL = 1e-5
LOW_TOL = {torch.float16: 2e-3, torch.bfloat16: 1.5e-2}


def _low(device):
    return torch.bfloat16 if device.type == "cuda" else torch.float16


@pytest.mark.parametrize("ci,co", [(16, 16), (32, 32), (5, 7), (24, 40), (6, 96), (96, 3)])
def test_fused_matches_reference_fp32_random(fdevice, ci, co):
    s = _random_structure(9, 2, 0.3, seed=ci + co, device=fdevice)
    _compare(s, ci, co, torch.float32, FP32_TOL, seed=ci)


@pytest.mark.parametrize("ci,co", [(16, 16), (24, 40)])
def test_fused_matches_reference_low_precision(fdevice, ci, co):
    s = _random_structure(9, 2, 0.3, seed=7, device=fdevice)
    dt = _low(fdevice)
    _compare(s, ci, co, dt, LOW_TOL[dt], seed=ci)


def test_fused_matches_reference_on_real_grids(fdevice):
    """One mesh's grid, and a batch of three meshes (no voxel talks across samples); small grids
    for the interpreter."""
    res = 64 if fdevice.type == "cuda" else 20
    one = _grid_structure(fdevice, ("fox",), res)
    _compare(one, 16, 32, torch.float32, FP32_TOL)
    batch = _grid_structure(fdevice, ("fox", "block_coin", "flag"), res)
    _compare(batch, 32, 16, torch.float32, FP32_TOL, bias=False)
    dt = _low(fdevice)
    _compare(batch, 32, 32, dt, LOW_TOL[dt])


def test_fused_weight_gradient_chunking(fdevice, monkeypatch):
    """One chunk of many row blocks, and many chunks of one block, give the same weight gradient."""
    from bdf_warp.models.sparse import conv_triton as kt
    s = _random_structure(10, 2, 0.35, seed=3, device=fdevice)
    monkeypatch.setattr(kt, "WGRAD_TARGET_PROGRAMS", 1)
    _compare(s, 16, 16, torch.float32, FP32_TOL)
    monkeypatch.setattr(kt, "WGRAD_TARGET_PROGRAMS", 1 << 20)
    monkeypatch.setattr(kt, "WGRAD_PARTIAL_BYTES", 27 * 16 * 16 * 4 * 3)    # three chunks at most
    _compare(s, 16, 16, torch.float32, FP32_TOL)


def test_fused_empty_structure(fdevice):
    s = SparseStructure(torch.zeros((0, 4), dtype=torch.int32, device=fdevice), 8, 1)
    conv = SparseConv3d(8, 4, impl="fused").to(fdevice)
    x = torch.zeros((0, 8), device=fdevice, requires_grad=True)
    y = conv(SparseTensor(x, s)).feats
    assert y.shape == (0, 4)
    y.sum().backward()
    assert x.grad.shape == (0, 8)
    assert torch.count_nonzero(conv.weight.grad) == 0


def test_fused_module_matches_scatter_module(fdevice):
    """SparseConv3d with the same (Co, K, K, K, Ci) parameters gives the same result either way."""
    s = _random_structure(8, 1, 0.3, seed=5, device=fdevice)
    a = SparseConv3d(12, 20, impl="fused").to(fdevice)
    b = SparseConv3d(12, 20, impl="scatter").to(fdevice)
    b.load_state_dict(a.state_dict())
    x = torch.randn(len(s), 12, device=fdevice)
    torch.testing.assert_close(a(SparseTensor(x, s)).feats, b(SparseTensor(x, s)).feats, rtol=1e-5, atol=1e-5)


def test_impl_errors():
    s = _random_structure(6, 1, 0.3, seed=1, device="cpu")
    x = torch.randn(len(s), 4)
    w = torch.randn(3, 3, 3, 3, 4)
    with pytest.raises(ValueError, match="impl must be one of"):
        sparse_conv3d(x, s.neighbors(3), w, impl="fast")
    with pytest.raises(ValueError, match="impl must be one of"):
        SparseConv3d(4, 3, impl="fast")
    with pytest.raises(ValueError, match="table must be"):
        sparse_conv3d(x, s.neighbors(3)[:-1], w)
    with pytest.raises(ValueError, match=r"weight must be \(Co, K, K, K, 4\)"):
        sparse_conv3d(x, s.neighbors(3), torch.randn(3, 3, 3, 3, 5))


def test_tuned_table_is_used_and_exact(fdevice, tmp_path, monkeypatch):
    """A tile table (``conv_tuned.json``'s format) is honoured per card and shape, shapes it does
    not name fall back to the heuristics, and the tuned tiles give the reference's numbers."""
    import json
    from bdf_warp.models.sparse import conv_triton as kt
    arch = kt._arch(fdevice)
    path = tmp_path / "tuned.json"
    path.write_text(json.dumps({arch: {"fwd": {"16,16": "32,16,16,4,2,0"}, "wgrad": {"16,16": "32,16,16,4,2,0"}}}))
    monkeypatch.setenv("BDF_WARP_CONV_TUNED", str(path))
    assert kt.fwd_config(16, 16, fdevice) == kt.ConvConfig(32, 16, 16, 4, 2, False)
    assert kt.wgrad_config(16, 16, fdevice).block_n == 32
    assert kt.fwd_config(32, 32, fdevice) == kt.fwd_config(32, 32, None)      # not in the table
    s = _random_structure(9, 2, 0.3, seed=11, device=fdevice)
    _compare(s, 16, 16, torch.float32, FP32_TOL)


def test_shipped_tuned_table_parses():
    """Every entry of the shipped table is a valid configuration of powers of two."""
    import json
    from bdf_warp.models.sparse import conv_triton as kt
    if not kt.TUNED_FILE.exists():
        pytest.skip("no tuned table shipped")
    for arch, kinds in json.loads(kt.TUNED_FILE.read_text()).items():
        for kind, shapes in kinds.items():
            assert kind in ("fwd", "wgrad"), (arch, kind)
            for shape, v in shapes.items():
                ci, co = (int(t) for t in shape.split(","))
                c = kt._parse(v)
                for n in (c.block_n, c.block_c, c.block_k):
                    assert n >= 16 and n & (n - 1) == 0, (arch, kind, shape, v)


@pytest.mark.parametrize("ci,co,fwd,wgrad", [
    (24, 40, "32,32,16,4,2,1,16", "32,32,16,4,2,1,16,16"),   # 40 = 32 + 16 out, 24 = 16 + 16 in
    (48, 48, "32,32,16,4,2,1,16", "32,32,32,4,2,1,16,16"),   # 48 = 32 + 16 both ways
])
def test_split_tiles_match_reference(fdevice, monkeypatch, ci, co, fwd, wgrad):
    """The split kernels (two output tiles per program; four weight-gradient tiles) for widths that
    are not powers of two, forward and every gradient, fp32 and reduced precision."""
    from bdf_warp.models.sparse import conv_triton as kt
    monkeypatch.setenv("BDF_WARP_CONV_FWD", fwd)
    monkeypatch.setenv("BDF_WARP_CONV_WGRAD", wgrad)
    assert kt.fwd_config(ci, co).block_c2 == 16
    s = _random_structure(9, 2, 0.3, seed=5, device=fdevice)
    _compare(s, ci, co, torch.float32, FP32_TOL, seed=1)
    dt = _low(fdevice)
    _compare(s, ci, co, dt, LOW_TOL[dt], seed=2)


def test_tile_configuration_errors():
    from bdf_warp.models.sparse import conv_triton as kt
    with pytest.raises(ValueError, match="block_n,block_c,block_k"):
        kt._parse("64,64")
