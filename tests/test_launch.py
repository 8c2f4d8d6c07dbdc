"""kernels/launch.py: a recorded launch replayed with new arguments gives what wp.launch gives."""
import numpy as np
import pytest
import warp as wp

from bdf_warp.kernels.launch import launch
from bdf_warp.testing import devices

DEVICES = devices()


@wp.kernel
def _affine_kernel(x: wp.array(dtype=wp.float32), scale: float, shift: int, offset: wp.vec3,
                   out: wp.array(dtype=wp.float32)):
    i = wp.tid()
    out[i] = x[i] * scale + float(shift) + offset[1]


@wp.kernel
def _grid_kernel(out: wp.array2d(dtype=wp.int32), base: int):
    i, j = wp.tid()
    out[i, j] = base + 10 * i + j


@pytest.mark.parametrize("device", DEVICES)
def test_replayed_launches_take_their_new_arguments(device):
    rng = np.random.default_rng(0)
    for n, scale, shift in [(5, 2.0, 1), (9, -0.5, 7), (9, 1.5, 0), (3, 3, -2)]:     # int for a float too
        x = rng.standard_normal(n).astype(np.float32)
        xa = wp.array(x, dtype=wp.float32, device=device)
        got = wp.zeros(n, dtype=wp.float32, device=device)
        want = wp.zeros(n, dtype=wp.float32, device=device)
        args = [xa, scale, shift, wp.vec3(0.0, 0.25 * n, 0.0)]
        launch(_affine_kernel, n, [*args, got], device=device)
        wp.launch(_affine_kernel, n, [*args, want], device=device)
        assert np.array_equal(got.numpy(), want.numpy())
    for shape, base in [((2, 3), 100), ((4, 1), -5)]:
        out = wp.zeros(shape, dtype=wp.int32, device=device)
        launch(_grid_kernel, shape, [out, base], device=device)
        i, j = np.indices(shape)
        assert np.array_equal(out.numpy(), base + 10 * i + j)
    launch(_grid_kernel, (0, 3), [out, 1], device=device)          # nothing to launch: out unchanged
    assert np.array_equal(out.numpy(), -5 + 10 * np.indices((4, 1))[0])


@pytest.mark.parametrize("device", DEVICES)
def test_mismatched_arguments_get_warps_errors(device):
    x = wp.zeros(4, dtype=wp.float32, device=device)
    out = wp.zeros(4, dtype=wp.float32, device=device)
    launch(_affine_kernel, 4, [x, 1.0, 0, wp.vec3(), out], device=device)
    with pytest.raises(RuntimeError, match="dtype"):
        launch(_affine_kernel, 4, [wp.zeros(4, dtype=wp.int32, device=device), 1.0, 0, wp.vec3(), out],
               device=device)
    with pytest.raises(RuntimeError, match="arguments"):
        launch(_affine_kernel, 4, [x, 1.0, out], device=device)


@pytest.mark.parametrize("device", DEVICES)
def test_threads_replay_their_own_launches(device):
    """Each thread fills and launches its own recorded launch (a shared one could launch another
    thread's arguments)."""
    import threading
    outs = {}

    def work(base):
        out = wp.zeros((3, 4), dtype=wp.int32, device=device)
        for _ in range(50):
            launch(_grid_kernel, (3, 4), [out, base], device=device)
        outs[base] = out.numpy()

    threads = [threading.Thread(target=work, args=(b,)) for b in (0, 1000, 2000, 3000)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    i, j = np.indices((3, 4))
    for base, got in outs.items():
        assert np.array_equal(got, base + 10 * i + j)


@pytest.mark.parametrize("device", [d for d in devices() if d.startswith("cuda")] or
                         [pytest.param("cuda", marks=pytest.mark.skip(reason="no CUDA device"))])
def test_init_warp_keeps_freed_memory_in_the_pool(device):
    """init_warp raises a CUDA device's pool release threshold from CUDA's 0 (every sync handing
    freed blocks back to the driver) to ``POOL_KEEP_BYTES``, capped at an eighth of the card."""
    from bdf_warp import _wp
    _wp.init_warp()
    d = wp.get_device(device)
    if not d.is_mempool_supported or _wp.POOL_KEEP_BYTES <= 0:
        pytest.skip("no memory pools on this device, or BDF_WARP_POOL_KEEP_BYTES=0")
    want = min(_wp.POOL_KEEP_BYTES, d.total_memory // 8)
    assert wp.get_mempool_release_threshold(d) >= want > 0


@pytest.mark.parametrize("device", [d for d in devices() if d.startswith("cuda")] or
                         [pytest.param("cuda", marks=pytest.mark.skip(reason="no CUDA device"))])
def test_memory_check_counts_what_the_pool_keeps_as_free(device):
    """A freed Warp array stays in the pool (the driver reports it taken); a memory check that
    comes up short (``free_bytes_for``) hands it back first, and the pool's threshold is restored."""
    import torch

    from bdf_warp import _wp
    from bdf_warp.encoder import available_bytes, free_bytes_for
    _wp.init_warp()
    d = wp.get_device(device)
    keep = wp.get_mempool_release_threshold(d)
    if not d.is_mempool_supported or keep < (256 << 20):
        pytest.skip("the pool keeps less than 256 MiB here")
    dev = torch.device(device)
    a = wp.empty(keep // 2 // 4, dtype=wp.float32, device=d)
    wp.synchronize_device(d)
    del a
    wp.synchronize_device(d)      # under the threshold: the pool keeps the block
    before = available_bytes(dev)
    got = free_bytes_for(dev, d.total_memory + 1)      # more than there is: a check that comes up short
    assert got >= before + keep // 2 * 9 // 10
    assert wp.get_mempool_release_threshold(d) == keep
