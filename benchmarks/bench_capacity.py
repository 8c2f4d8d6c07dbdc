"""The largest resolution and face count that encode and decode handle on one device.

    python -m benchmarks.bench_capacity [--device cuda] [--res 1024 2048 4096] [--subdiv 7 8 9]

Resolution sweep on the Stanford bunny (bundled fox without ../shared), face sweep on icospheres
at 1024^3. For each case the encoder's memory estimate is compared with the device's free memory
first (``bdf_warp.estimate_encode_bytes``); a case the estimate rejects is recorded as such,
otherwise it runs and its time, voxel count and peak device memory are recorded. A case that
fails anyway (a real out-of-memory error) is recorded with its error, and the sweep goes on.
"""
from __future__ import annotations

import argparse
import time

import torch

import bdf_warp

from .common import MESHES, RESULTS, load_mesh, machine_info, sync, write_results
from .__main__ import sphere


def free_bytes(dev: torch.device) -> int:
    if dev.type == "cuda":
        return int(torch.cuda.mem_get_info(dev)[0])
    import os
    return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))


def device_peak_bytes(dev: torch.device) -> dict:
    """torch's peak since the last reset and Warp's mempool high-water mark (process-wide: the
    sweeps grow, so it is the largest case's peak so far)."""
    if dev.type != "cuda":
        return {}
    import warp as wp
    out = {"peak_torch_bytes": int(torch.cuda.max_memory_allocated(dev))}
    try:
        out["peak_warp_mempool_bytes"] = int(wp.get_mempool_used_mem_high(f"cuda:{dev.index or 0}"))
    except Exception:
        pass
    return out


def attempt(name: str, v, f, R: int, dev: torch.device) -> dict:
    vt, ft = torch.from_numpy(v).to(dev), torch.from_numpy(f).to(dev)
    h = 1.0 / R
    est = bdf_warp.estimate_encode_bytes(vt, ft, R, h)
    row = dict(mesh=name, faces=len(f), resolution=R, estimate_bytes=est, free_bytes=free_bytes(dev))
    if dev.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(dev)
    try:
        sync(dev)
        t0 = time.perf_counter()
        g = bdf_warp.encode(vt, ft, resolution=R)
        sync(dev)
        row.update(encode_s=time.perf_counter() - t0, voxels=len(g), status="encoded")
        row.update(device_peak_bytes(dev))
        t0 = time.perf_counter()
        m = bdf_warp.decode(g)
        sync(dev)
        row.update(decode_s=time.perf_counter() - t0, out_vertices=int(len(m.vertices)),
                   out_triangles=int(len(m.triangles)), status="ok", **device_peak_bytes(dev))
        del g, m
    except bdf_warp.InsufficientMemoryError as e:
        row.update(status="rejected by estimate", error=str(e)[:300])
    except (RuntimeError, MemoryError) as e:   # a real OOM: record it, go on
        row.update(status="failed", error=f"{type(e).__name__}: {str(e)[:300]}")
    print(f"{name:14s} faces {len(f):>8} R={R:<5} est {est / 2**30:6.2f} GiB free {row['free_bytes'] / 2**30:6.1f} GiB "
          f"-> {row['status']} {row.get('encode_s', 0) * 1e3:.0f} ms enc {row.get('decode_s', 0) * 1e3:.0f} ms dec "
          f"voxels {row.get('voxels', '-')}", flush=True)
    if dev.type == "cuda":
        torch.cuda.empty_cache()
    return row


def write_tables(rows: list, out: str, tag: str) -> list[str]:
    md = ["| mesh | faces | R | estimate GiB | free GiB | status | encode ms | decode ms | voxels | peak GiB (torch / Warp pool) |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['mesh']} | {r['faces']} | {r['resolution']} | {r['estimate_bytes'] / 2**30:.2f} | "
                  f"{r['free_bytes'] / 2**30:.1f} | {r['status']} | {r.get('encode_s', 0) * 1e3:.0f} | "
                  f"{r.get('decode_s', 0) * 1e3:.0f} | {r.get('voxels', '-')} | "
                  f"{r.get('peak_torch_bytes', 0) / 2**30:.2f} / {r.get('peak_warp_mempool_bytes', 0) / 2**30:.2f} |")
    write_results(f"capacity_{tag}", dict(machine=machine_info(), rows=rows), "\n".join(md) + "\n", out)
    return md


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--res", nargs="+", type=int, default=[1024, 2048, 4096])
    ap.add_argument("--subdiv", nargs="+", type=int, default=[7, 8, 9])
    ap.add_argument("--face-res", type=int, default=1024)
    ap.add_argument("--out", default=str(RESULTS))
    a = ap.parse_args(argv)
    dev = torch.device(a.device)
    from bdf_warp import assets
    path = MESHES / "c3d_stanford-bunny.obj"
    if path.exists():
        name, (v, f) = "bunny", load_mesh(path)
    else:
        name, (v, f) = "fox", load_mesh(assets.path("fox"))
    fv, ff = load_mesh(assets.path("flag"))
    attempt("warm-up", fv, ff, 64, dev)   # compile every kernel before anything is timed
    rows = []
    cases = [(name, v, f, R) for R in a.res] + [(f"icosphere{s}", *sphere(s), a.face_res) for s in a.subdiv]
    # smallest estimate first, so a timeout cuts off only the largest cases
    cases.sort(key=lambda c: bdf_warp.estimate_encode_bytes(torch.from_numpy(c[1]), torch.from_numpy(c[2]),
                                                            c[3], 1.0 / c[3]))
    for case, cv, cf, R in cases:
        rows.append(attempt(case, cv, cf, R, dev))
        md = write_tables(rows, a.out, dev.type)       # after every case: a timeout keeps what ran
    print("\n".join(md))


if __name__ == "__main__":
    main()
