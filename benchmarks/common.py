"""Benchmark plumbing: mesh loading, timing (median after warm-up, CUDA-synchronised), machine info."""
from __future__ import annotations

import json
import platform
import statistics
import time
from pathlib import Path

import torch

RESULTS = Path(__file__).resolve().parent / "results"
from bdf_warp.testing import SHARED

MESHES = SHARED / "meshes"


def load_mesh(path: str | Path):
    """Welded, unit-cube-normalised (vertices (V,3) float32, faces (F,3) int64) from any trimesh format."""
    from bdf_warp.io import load_mesh as _load
    return _load(path, weld=True, normalize=True)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_once(fn, device: torch.device) -> float:
    """Seconds of one ``fn()``: CUDA events around the call (plus a sync) on CUDA, else the host clock."""
    if device.type == "cuda":
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        fn()
        end.record()
        end.synchronize()
        return start.elapsed_time(end) / 1000.0
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def time_call(fn, device: torch.device, repeats: int, warmup: int = 1) -> dict:
    """Median/min seconds of ``fn()`` over ``repeats`` runs after ``warmup`` runs (``time_once``)."""
    for _ in range(warmup):
        fn()
    sync(device)
    times = [time_once(fn, device) for _ in range(repeats)]
    return {"median_s": statistics.median(times), "min_s": min(times), "repeats": repeats}


def machine_info() -> dict:
    import warp as wp
    info = {"python": platform.python_version(), "platform": platform.platform(), "torch": torch.__version__,
            "warp": wp.__version__, "cpu": platform.processor() or platform.machine()}
    try:
        import os
        info["cpu_count"] = os.cpu_count()
    except Exception:
        pass
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
        info["cuda_runtime"] = torch.version.cuda
        try:
            import subprocess
            info["driver"] = subprocess.run(["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
                                            capture_output=True, text=True, timeout=20).stdout.strip()
        except Exception:
            pass
    return info


def write_results(name: str, payload: dict, markdown: str, out_dir: Path | None = None) -> Path:
    out_dir = Path(out_dir) if out_dir else RESULTS
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{name}.json").write_text(json.dumps(payload, indent=1, default=float))
    (out_dir / f"{name}.md").write_text(markdown)
    return out_dir / f"{name}.json"


def counted(fn) -> dict:
    """Warp kernel launches, filled allocations (``wp.zeros`` / ``wp.full``: a memset launch each
    on CUDA), allocations (those and ``wp.empty`` / ``empty_like`` / ``zeros_like`` / ``clone``: a
    host cost each) and Warp host reads (``wp.array.numpy``) of one ``fn()``; torch's own size reads
    (``int(tensor)``, ``.tolist()``) and Warp's library calls (radix sort, scan) are not counted."""
    import warp as wp
    counts = {"launches": 0, "fills": 0, "host_reads": 0, "allocations": 0}
    launch, numpy, zeros, full, replay = wp.launch, wp.array.numpy, wp.zeros, wp.full, wp.Launch.launch
    allocators = {name: getattr(wp, name) for name in ("empty", "empty_like", "zeros_like", "clone")}

    def counting(fn_, key):
        def wrapped(*a, **k):
            if not k.get("record_cmd"):       # a recorded launch counts when it is replayed
                counts[key] += 1
            return fn_(*a, **k)
        return wrapped

    # kernels/launch.py replays recorded launches (wp.Launch.launch) instead of calling wp.launch
    wp.launch, wp.array.numpy, wp.Launch.launch = (counting(launch, "launches"), counting(numpy, "host_reads"),
                                                   counting(replay, "launches"))
    wp.zeros, wp.full = counting(counting(zeros, "fills"), "allocations"), counting(counting(full, "fills"), "allocations")
    for name, f in allocators.items():
        setattr(wp, name, counting(f, "allocations"))
    try:
        fn()
    finally:
        wp.launch, wp.array.numpy, wp.zeros, wp.full, wp.Launch.launch = launch, numpy, zeros, full, replay
        for name, f in allocators.items():
            setattr(wp, name, f)
    return counts


def host_read_sites(fn, helpers=("primitives.py", "sparse_hash.py")) -> dict:
    """Where one ``fn()`` reads Warp arrays back to the host: ``{"file.py:line function": reads}``, most first.
    Each read (``wp.array.numpy``) is put on the innermost caller in ``bdf_warp`` or ``kernels`` that is not
    in one of ``helpers`` (the read and hashing helpers, whose own line says little); the total equals
    ``counted(fn)["host_reads"]``. On CUDA each read is a sync, so this is the map of what to cut."""
    import collections
    import traceback
    import warp as wp
    sites = collections.Counter()
    numpy = wp.array.numpy

    def site() -> str:
        for fr in reversed(traceback.extract_stack()[:-2]):
            name = Path(fr.filename).name
            if ("bdf_warp" in fr.filename or "kernels" in fr.filename) and name not in helpers:
                return f"{name}:{fr.lineno} {fr.name}"
        return "elsewhere"

    def reading(self, *a, **k):
        sites[site()] += 1
        return numpy(self, *a, **k)

    wp.array.numpy = reading
    try:
        fn()
    finally:
        wp.array.numpy = numpy
    return dict(sites.most_common())
