"""The benchmark suite: `python -m benchmarks [--quick] [--out DIR]`, from the repository root.

Sections (each also runnable on its own):
  encode  per-stage and total encode, Warp CPU vs CUDA, scan vs BVH (benchmarks/bench_encode.py)
  decode  per-stage decode, SSSP vs scipy's Dijkstra, delta-stepping schedule, NMS vs torch scatter
          (bench_decode.py); the SSSP on 1M / 4M-node torus graphs vs scipy (bench_sssp.py)
  sweeps  faces 1k -> 1M at a fixed resolution and resolution 128 -> 2048 at a fixed mesh, with
          the log-log slope of time against faces / surface voxels, peak memory and bytes per voxel
  train   encode + collate of a batch of 8 meshes (meshes per second)

Writes suite.json + suite.md (+ PNG plots when matplotlib is installed: the `[bench]` extra).
`--quick` is the CI smoke run (about a minute on 2 CPU cores).
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

os.environ.setdefault("WARP_CACHE_PATH", os.path.join(os.path.dirname(__file__), "..", ".warp_cache"))

import bdf_warp  # noqa: E402
from benchmarks.common import MESHES, RESULTS, load_mesh, machine_info, sync, time_call, write_results  # noqa: E402


def peak_host_bytes_reset() -> bool:
    """Reset the process's peak RSS (Linux: /proc/self/clear_refs 5). False where that fails."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def peak_host_bytes() -> int:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def peak_memory(fn, device: torch.device) -> dict:
    """Peak host RSS and device memory (torch + Warp mempool) during one call of ``fn``."""
    import warp as wp
    reset = peak_host_bytes_reset()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
    fn()
    sync(device)
    # without a reset the figure is the process's peak so far, not this call's
    out = {"host_peak_rss_bytes": peak_host_bytes(), "host_peak_reset": reset}
    if device.type == "cuda":
        out["device_peak_torch_bytes"] = int(torch.cuda.max_memory_allocated(device) - base)
        try:
            out["device_peak_warp_mempool_bytes"] = int(wp.get_mempool_used_mem_high(f"cuda:{device.index or 0}"))
        except Exception:
            pass
    return out


def sphere(subdivisions: int):
    import trimesh
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.45)
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int64)


def slope(xs, ys) -> float:
    """Least-squares slope of log(y) against log(x)."""
    lx, ly = np.log(np.asarray(xs, float)), np.log(np.asarray(ys, float))
    return float(np.polyfit(lx, ly, 1)[0]) if len(xs) > 1 else float("nan")


def measure(v, f, R: int, d: str) -> dict:
    """Encode and decode times, peak memory and bytes per voxel of one mesh at one resolution."""
    dev = torch.device(d)
    vt, ft = torch.from_numpy(v).to(dev), torch.from_numpy(f).to(dev)
    reps = 1 if dev.type == "cpu" else 5
    enc = lambda: bdf_warp.encode(vt, ft, resolution=R)
    t = time_call(enc, dev, repeats=reps)
    grid = enc()
    td = time_call(lambda: bdf_warp.decode(grid), dev, repeats=reps)
    nbytes = sum(getattr(grid, k).element_size() * getattr(grid, k).numel()
                 for k in ("coords", "dual", "intersected", "bdf", "split"))
    row = {"device": d, "faces": len(f), "resolution": R, "voxels": len(grid), "encode_s": t["median_s"],
           "decode_s": td["median_s"], "bytes_per_voxel": nbytes / max(len(grid), 1), **peak_memory(enc, dev)}
    print(f"sweep faces {len(f):>8} R={R:<5} {d:<4} encode {t['median_s'] * 1e3:8.2f} ms "
          f"decode {td['median_s'] * 1e3:8.2f} ms voxels {len(grid)}", flush=True)
    return row


def run_sweeps(devices, quick: bool, checkpoint=lambda sweeps: None) -> dict:
    """``checkpoint(sweeps)`` is called after every row, so a run cut off by a time limit keeps its rows."""
    out = {"faces": [], "resolution": []}
    subdivs = [2, 3, 4] if quick else [3, 4, 5, 6, 7, 8]        # 320 .. 1.3M faces
    res_faces = 64 if quick else 512
    for s in subdivs:
        v, f = sphere(s)
        for d in devices:
            if d == "cpu" and not quick and len(f) > 400_000:
                continue
            out["faces"].append(measure(v, f, res_faces, d))
            checkpoint(out)
    path = MESHES / "c3d_stanford-bunny.obj"
    if path.exists() and not quick:
        v, f = load_mesh(path)
    else:
        from bdf_warp import assets
        v, f = load_mesh(assets.path("fox"))
    resolutions = [32, 64, 128] if quick else [128, 256, 512, 1024, 2048]
    for R in resolutions:
        for d in devices:
            if d == "cpu" and R > (128 if quick else 1024):
                continue
            out["resolution"].append(measure(v, f, R, d))
            checkpoint(out)
    for key in ("faces", "resolution"):
        for d in devices:
            rows = [r for r in out[key] if r["device"] == d]
            if len(rows) > 1:
                # faces sweep: a sphere at fixed R has ~constant voxels, so the cost driver is faces;
                # resolution sweep: a fixed mesh, so the driver is surface voxels
                x = "faces" if key == "faces" else "voxels"
                out[f"{key}_slope_{d}"] = {
                    "x": x,
                    "encode": slope([r[x] for r in rows], [r["encode_s"] for r in rows]),
                    "decode": slope([r[x] for r in rows], [r["decode_s"] for r in rows])}
    return out


def run_train_view(devices, quick: bool) -> list[dict]:
    """Encode + collate a batch of 8 bundled meshes: meshes per second."""
    from bdf_warp import assets
    from bdf_warp.data import collate
    meshes = [load_mesh(assets.path(n)) for n in assets.BUNDLED]
    batch = (meshes * 2)[:8]
    R = 64 if quick else 512
    rows = []
    for d in devices:
        dev = torch.device(d)
        tensors = [(torch.from_numpy(v).to(dev), torch.from_numpy(f).to(dev)) for v, f in batch]

        def step():
            return collate([bdf_warp.encode(v, f, resolution=R) for v, f in tensors])
        t = time_call(step, dev, repeats=1 if dev.type == "cpu" else 5)
        rows.append({"device": d, "resolution": R, "batch": 8, "seconds": t["median_s"],
                     "meshes_per_s": 8 / t["median_s"]})
        print(f"train view {d:<4} R={R} batch of 8: {t['median_s'] * 1e3:.1f} ms = {8 / t['median_s']:.1f} meshes/s",
              flush=True)
    return rows


def plots(sweeps: dict, out_dir) -> list[str]:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    files = []
    for key, xlabel in (("faces", "faces"), ("resolution", "resolution")):
        fig, ax = plt.subplots(figsize=(5, 3.6))
        for d in sorted({r["device"] for r in sweeps[key]}):
            rows = [r for r in sweeps[key] if r["device"] == d]
            xs = [r[key] for r in rows]
            ax.loglog(xs, [r["encode_s"] * 1e3 for r in rows], "o-", label=f"encode {d}")
            ax.loglog(xs, [r["decode_s"] * 1e3 for r in rows], "s--", label=f"decode {d}")
        # ticks at the measured sizes, plain numbers: log-scale minor labels overlap
        ticks = sorted({r[key] for r in sweeps[key]})
        ax.set_xticks(ticks, [f"{t:,}" if key == "faces" else str(t) for t in ticks], minor=False)
        ax.set_xticks([], minor=True)
        ax.tick_params(axis="x", labelsize=7)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("ms (median)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = os.path.join(out_dir, f"sweep_{key}.png")
        fig.savefig(path, dpi=120)
        plt.close(fig)
        files.append(path)
    return files


def suite_markdown(payload: dict) -> list[str]:
    """The suite.md lines for a (possibly partial) payload."""
    md = [f"# Benchmark suite ({'quick' if payload['quick'] else 'full'})", "",
          f"Machine: {payload['machine'].get('gpu', 'no GPU')}; warp {payload['machine']['warp']}, "
          f"torch {payload['machine']['torch']}. Encode and decode tables: suite_encode.md, decode.md.", ""]
    if "sweeps" in payload:
        md += ["| sweep | device | faces | R | voxels | encode ms | decode ms | peak MiB (host RSS / device) |",
               "|---|---|---|---|---|---|---|---|"]
        for key in ("faces", "resolution"):
            for r in payload["sweeps"][key]:
                md.append(f"| {key} | {r['device']} | {r['faces']} | {r['resolution']} | {r['voxels']} | "
                          f"{r['encode_s'] * 1e3:.2f} | {r['decode_s'] * 1e3:.2f} | "
                          f"{r['host_peak_rss_bytes'] / 2**20:.0f}{'' if r['host_peak_reset'] else ' (not reset)'}"
                          f" / {r.get('device_peak_torch_bytes', 0) / 2**20:.0f} |")
        md.append("")
        for k, v in payload["sweeps"].items():
            if "slope" in k:
                md.append(f"- log-log slope of time vs {v['x']}, {k}: encode {v['encode']:.2f}, decode {v['decode']:.2f}")
    for r in payload.get("train_view", []):
        md.append(f"- training-loop view, {r['device']}: encode + collate of 8 meshes at {r['resolution']}^3 in "
                  f"{r['seconds'] * 1e3:.1f} ms ({r['meshes_per_s']:.1f} meshes/s)")
    return md


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="CI smoke run (tiny sizes, about a minute on 2 cores)")
    ap.add_argument("--out", default=None, help="results folder (default benchmarks/results)")
    ap.add_argument("--devices", nargs="+", default=None)
    ap.add_argument("--sections", nargs="+", default=["encode", "decode", "sweeps", "train"],
                    choices=["encode", "decode", "sweeps", "train"])
    ap.add_argument("--plots-from", default=None, metavar="SUITE_JSON",
                    help="only redraw the sweep plots of an earlier suite.json (e.g. one from a GPU machine "
                         "without matplotlib) into --out")
    args = ap.parse_args(argv)
    out_dir = args.out or str(RESULTS)
    if args.plots_from:
        import json
        os.makedirs(out_dir, exist_ok=True)
        for path in plots(json.load(open(args.plots_from))["sweeps"], out_dir):
            print("wrote", path)
        return
    os.makedirs(out_dir, exist_ok=True)
    devices = args.devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    t0 = time.perf_counter()
    payload = {"machine": machine_info(), "devices": devices, "quick": args.quick}
    if "encode" in args.sections:
        from benchmarks import bench_encode
        bench_encode.main((["--quick"] if args.quick else []) + ["--out", out_dir, "--devices", *devices,
                                                                  "--name", "suite_encode"])
    if "decode" in args.sections:
        from benchmarks import bench_decode
        dargs = ["--devices", *devices, "--out", out_dir]
        if args.quick:
            dargs += ["--res", "48", "--meshes", "flag", "--repeats", "1"]
        bench_decode.main(dargs)
        from benchmarks import bench_sssp
        bench_sssp.main(["--devices", *devices, "--out", out_dir]
                        + (["--nodes", "10000", "--repeats", "1"] if args.quick else []))
    if "sweeps" in args.sections:
        def checkpoint(sweeps):
            write_results("suite", {**payload, "sweeps": sweeps, "partial": True},
                          "\n".join(suite_markdown({**payload, "sweeps": sweeps})) + "\n", out_dir)
        payload["sweeps"] = run_sweeps(devices, args.quick, checkpoint)
        payload["plots"] = plots(payload["sweeps"], out_dir)
    if "train" in args.sections:
        payload["train_view"] = run_train_view(devices, args.quick)
    payload["seconds"] = time.perf_counter() - t0
    md = suite_markdown(payload)
    write_results("suite", payload, "\n".join(md) + "\n", out_dir)
    print("\n".join(md))
    print(f"suite finished in {payload['seconds']:.0f} s; results in {out_dir}")


if __name__ == "__main__":
    main()
