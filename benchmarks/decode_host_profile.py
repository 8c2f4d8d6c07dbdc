"""Where the host's time goes in one decode: the driver calls, Python by module, and the GPU's idle time.

    python -m benchmarks.decode_host_profile --device cuda --pack meshes_lowmid.npz \
        --meshes kenney/kenney_plat_flag.glb quat_spaceship_Bob.glb --res 512 1024 --out decode_host_h100.json

Why: a low-poly decode on an H200 takes 39-55 ms of wall time for 6-12 ms of GPU work
(decode_stage_profile_h200_lowpoly_kernels.md), so the host sets its latency, and the ~16 us a
launch that the CPU backend shows cannot account for it all. Per mesh and resolution:

- ``wall_ms``: median of ``--repeats`` decodes (device synchronised before and after);
- ``driver``: under torch.profiler (CPU and CUDA activities), the host time inside each CUDA
  runtime / driver call (``cuLaunchKernel``, ``cuMemAllocAsync``, the synchronising copies...): calls
  and self time, the calls that block on the GPU named apart (``blocking_ms``);
- ``busy_ms``: the GPU's kernel and copy time in the same decode;
- ``syncs`` / ``launches`` / ``allocations`` of one decode (``decode_latency.count_syncs``);
- a row per ``--host-rounds`` value (``device_loop.HOST_ROUNDS``: a device loop's first rounds on
  the host, the rest captured), the same decode each;
- ``python``: cProfile own time by source file (Warp's, torch's, bdf_warp's modules), and the
  functions with the most own time.
The CPU backend gives the Python part only (its kernels run inline on the host).
"""
from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import statistics
import sys
import time

import torch

import bdf_warp
from benchmarks.common import machine_info, sync
from benchmarks.decode_latency import count_syncs
from benchmarks.decode_stage_profile import _meshes
from bdf_warp.kernels import device_loop

# CUDA API calls that wait for the GPU (or for a copy to the host's pageable memory)
BLOCKING = ("Synchronize", "cudaMemcpy", "cuMemcpyDtoH", "cuMemcpyDtoH_v2", "cuMemcpy_v2", "cuEventSynchronize")


def _is_api(name: str) -> bool:
    return name.startswith("cu") and not name.startswith("cub::")


def driver_profile(fn, top: int) -> dict:
    """One ``fn()`` under torch.profiler: host time in the CUDA runtime / driver calls, and the GPU's busy time."""
    from torch.profiler import ProfilerActivity, profile
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        t0 = time.perf_counter()
        fn()
        torch.cuda.synchronize()
        wall = time.perf_counter() - t0
    api, busy = {}, 0.0
    for e in prof.key_averages():
        dev_us = getattr(e, "device_time_total", None)
        dev_us = e.cuda_time_total if dev_us is None else dev_us
        if _is_api(e.key):
            n, us = api.get(e.key, (0, 0.0))
            api[e.key] = (n + e.count, us + e.self_cpu_time_total)
        elif dev_us > 0 and e.self_cpu_time_total == 0:     # a kernel / copy on the GPU's timeline
            busy += dev_us
    ranked = sorted(api.items(), key=lambda kv: -kv[1][1])
    return {"profiled_wall_ms": 1e3 * wall, "busy_ms": busy / 1e3,
            "api_ms": sum(us for _, us in api.values()) / 1e3,
            "blocking_ms": sum(us for k, (_, us) in api.items() if any(b in k for b in BLOCKING)) / 1e3,
            "api_calls": sum(n for n, _ in api.values()),
            "api": [{"call": k, "calls": n, "host_ms": us / 1e3} for k, (n, us) in ranked[:top]]}


def _area(path: str) -> str:
    """A source file's part of the stack: warp/<file>, torch, bdf_warp/<file>, or other."""
    p = path.replace(os.sep, "/")
    for key, name in (("/warp/", "warp"), ("/torch/", "torch"), ("/bdf_warp/", "bdf_warp"), ("/kernels/", "bdf_warp")):
        if key in p:
            return f"{name}/{os.path.basename(p)}" if name != "torch" else "torch"
    return "builtins" if p.startswith("~") or p == "" else "other"


def python_profile(fn, device, top: int) -> dict:
    """Own time of one ``fn()`` under cProfile, by source file, and the top functions."""
    prof = cProfile.Profile()
    sync(device)
    prof.enable()
    fn()
    sync(device)
    prof.disable()
    stats = pstats.Stats(prof, stream=io.StringIO())
    by_area = {}
    for (path, line, func), (_, calls, own, cum, _) in stats.stats.items():
        a = _area(path)
        by_area[a] = by_area.get(a, 0.0) + own
    total = sum(by_area.values())
    rows = sorted(stats.stats.items(), key=lambda kv: -kv[1][2])[:top]
    return {"total_ms": 1e3 * total,
            "by_file_ms": {k: 1e3 * v for k, v in sorted(by_area.items(), key=lambda kv: -kv[1])[:top]},
            "top_own": [{"function": f"{os.path.basename(k[0])}:{k[1]}({k[2]})", "calls": v[1],
                         "own_ms": 1e3 * v[2]} for k, v in rows]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", nargs="+", default=["assets/flag", "assets/spaceship_bob"])
    ap.add_argument("--pack", help="take --meshes by name from this mesh pack (and the bundled assets, as assets/NAME)")
    ap.add_argument("--res", type=int, nargs="+", default=[512, 1024])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--host-rounds", type=int, nargs="+", default=[device_loop.HOST_ROUNDS],
                    help="device_loop.HOST_ROUNDS values to compare (a row each)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    rows = []
    default = device_loop.HOST_ROUNDS
    payload = {"gpu": machine_info().get("gpu") if device.type == "cuda" else None, "device": device.type,
               "command": "python -m benchmarks.decode_host_profile " + " ".join(argv if argv is not None else sys.argv[1:]),
               "rows": rows}
    for name, v, f in _meshes(args.meshes, args.pack):
        vt, ft = torch.from_numpy(v).to(device), torch.from_numpy(f).to(device)
        for res in args.res:
            grid = bdf_warp.encode(vt, ft, resolution=res)
            fn = lambda: bdf_warp.decode(grid)
            for rounds in args.host_rounds:
                try:
                    device_loop.HOST_ROUNDS = rounds
                    rows.append(_row(name, int(f.shape[0]), res, rounds, fn, device, args))
                finally:
                    device_loop.HOST_ROUNDS = default
                with open(args.out, "w") as fh:
                    json.dump(payload, fh, indent=1)
    return 0


def _row(name, faces, res, rounds, fn, device, args) -> dict:
    fn()
    walls = []
    for _ in range(args.repeats):
        sync(device)
        t0 = time.perf_counter()
        fn()
        sync(device)
        walls.append(time.perf_counter() - t0)
    row = {"mesh": name, "faces": faces, "res": res, "host_rounds": rounds, "wall_ms": 1e3 * statistics.median(walls),
           **count_syncs(fn, device), "python": python_profile(fn, device, args.top)}
    if device.type == "cuda":
        row["driver"] = driver_profile(fn, args.top)
    d = row.get("driver", {})
    print(f"{name} @{res} host rounds {rounds}: wall {row['wall_ms']:.1f} ms, {row['syncs']} syncs, "
          f"python {row['python']['total_ms']:.1f} ms (profiled)"
          + (f", driver calls {d['api_calls']} taking {d['api_ms']:.1f} ms host ({d['blocking_ms']:.1f} blocking), "
             f"GPU busy {d['busy_ms']:.1f} ms" if d else ""), file=sys.stderr, flush=True)
    return row


if __name__ == "__main__":
    sys.exit(main())
