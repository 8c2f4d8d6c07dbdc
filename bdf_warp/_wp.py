"""Warp initialisation and torch <-> Warp plumbing shared by the orchestration modules."""
from __future__ import annotations

import os
import threading

import torch
import warp as wp

_init_lock = threading.Lock()
_initialised = False

#: Bytes each CUDA device's memory pool keeps after frees (``BDF_WARP_POOL_KEEP_BYTES``; 0 keeps
#: CUDA's default). Why: Warp allocates from the device's default pool (``cudaMallocAsync``),
#: whose release threshold is 0, so every host read of a decode (a sync) hands the decode's freed
#: blocks back to the driver, and the next allocations map memory anew. A pool that keeps up to
#: this much turns the ~380 allocations of a decode into pool hits. Capped at an eighth of the card
#: (what the pool keeps is not free for torch's allocator), and set only where the threshold is
#: still CUDA's 0, so a caller's own setting stands.
def _pool_keep_bytes() -> int:
    raw = os.environ.get("BDF_WARP_POOL_KEEP_BYTES", str(2 << 30))
    try:
        return int(raw)
    except ValueError:
        raise ValueError(f"BDF_WARP_POOL_KEEP_BYTES must be a whole number of bytes, got {raw!r}") from None


POOL_KEEP_BYTES = _pool_keep_bytes()


def init_warp() -> None:
    """Initialise Warp once, quietly, honouring ``WARP_CACHE_PATH`` when it is set."""
    global _initialised
    if _initialised:
        return
    with _init_lock:
        if _initialised:
            return
        # Warp 1.19 logs its banner and module loads at INFO; keep warnings and errors
        wp.config.log_level = wp.LOG_WARNING
        cache = os.environ.get("WARP_CACHE_PATH")
        if cache:
            wp.config.kernel_cache_dir = cache
        wp.init()
        if POOL_KEEP_BYTES > 0:
            for d in wp.get_cuda_devices():
                if d.is_mempool_supported and wp.get_mempool_release_threshold(d) == 0:
                    wp.set_mempool_release_threshold(d, min(POOL_KEEP_BYTES, d.total_memory // 8))
        _initialised = True


def release_pool(device: torch.device) -> None:
    """Hand the freed blocks that Warp's memory pool on a CUDA ``device`` keeps (``POOL_KEEP_BYTES``)
    back to the driver: a sync under a release threshold of 0, then the threshold restored. A
    memory check before a large allocation calls it when short, since the driver counts what the
    pool keeps as taken and torch cannot allocate it. Nothing to do on the CPU."""
    device = torch.device(device)
    if device.type != "cuda":
        return
    init_warp()
    d = wp.get_device(warp_device(device))
    if not d.is_mempool_supported:
        return
    keep = wp.get_mempool_release_threshold(d)
    if keep == 0:
        return
    wp.set_mempool_release_threshold(d, 0)
    try:
        wp.synchronize_device(d)         # the pool trims to its threshold at a sync
    finally:
        wp.set_mempool_release_threshold(d, keep)


def warp_device(device: torch.device) -> str:
    """Map a torch device to a Warp device string (``"cpu"`` or ``"cuda:N"``)."""
    init_warp()
    device = torch.device(device)
    if device.type == "cuda":
        index = device.index if device.index is not None else torch.cuda.current_device()
        return f"cuda:{index}"
    if device.type == "cpu":
        return "cpu"
    raise ValueError(f"bdf_warp runs on 'cpu' or 'cuda' devices, got {device}")


def stream_for(device: torch.device):
    """Warp stream wrapping torch's current stream on ``device`` (None on the CPU)."""
    if torch.device(device).type != "cuda":
        return None
    return wp.stream_from_torch(torch.cuda.current_stream(device))


def wa(t: torch.Tensor, dtype=None):
    """Zero-copy Warp view of a contiguous torch tensor."""
    if not t.is_contiguous():
        raise ValueError("internal error: Warp views need contiguous tensors")
    return wp.from_torch(t, dtype=dtype) if dtype is not None else wp.from_torch(t)


class on_device:
    """Context manager: Warp's default device and (on CUDA) torch's current stream."""

    def __init__(self, device: torch.device):
        self.device = torch.device(device)
        self._ctx = []

    def __enter__(self):
        init_warp()
        self._ctx = [wp.ScopedDevice(warp_device(self.device))]
        s = stream_for(self.device)
        if s is not None:
            self._ctx.append(wp.ScopedStream(s))
        for c in self._ctx:
            c.__enter__()
        return self

    def __exit__(self, *exc):
        for c in reversed(self._ctx):
            c.__exit__(*exc)
        return False
