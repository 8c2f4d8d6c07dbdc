"""Speed of the learned models per mesh: the VAE round trip (encode + decode passes of the network)
and ``remesh`` end to end, median over repeats after a warm-up, on one device.

    python -m benchmarks.bench_models --vae checkpoints/vae_512.safetensors --flow checkpoints/flow_512.safetensors \
        --pack .device_data/val16.npz --meshes 8 --res 512 --out vae_speed.json
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time

import torch


def _time(fn, dev, reps):
    fn()
    ts = []
    for _ in range(reps):
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        t0 = time.perf_counter()
        fn()
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main(argv=None) -> int:
    import bdf_warp
    from bdf_warp.meshpack import MeshPack
    from bdf_warp.models.remesh import RemeshPipeline, load_vae, remesh
    from bdf_warp.models.vae import MODEL_DECODE_OPTIONS, reconstruct
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vae", required=True)
    ap.add_argument("--flow")
    ap.add_argument("--pack", required=True)
    ap.add_argument("--meshes", type=int, default=8)
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--steps", type=int, default=25)
    ap.add_argument("--device")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    dev = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    vae = load_vae(args.vae, dev)
    pipe = RemeshPipeline.from_checkpoints(args.vae, args.flow, dev) if args.flow else None
    pack = MeshPack(args.pack)
    rows = []
    for i in range(min(args.meshes, len(pack))):
        v, f = pack.mesh(i)
        vt, ft = torch.from_numpy(v).to(dev), torch.from_numpy(f).to(dev)
        grid = bdf_warp.encode(vt, ft, resolution=args.res, aabb=[[-0.5] * 3, [0.5] * 3])
        row = {"mesh": pack.names[i], "faces": int(len(f)), "voxels": len(grid)}
        row["encode_ms"] = 1e3 * _time(lambda: bdf_warp.encode(vt, ft, resolution=args.res, aabb=[[-0.5] * 3, [0.5] * 3]),
                                       dev, args.reps)
        row["vae_ms"] = 1e3 * _time(lambda: reconstruct(vae, [grid]), dev, args.reps)
        rec = reconstruct(vae, [grid])[0]
        row["decode_ms"] = 1e3 * _time(lambda: bdf_warp.decode(rec, MODEL_DECODE_OPTIONS), dev, args.reps)
        if pipe is not None:
            dense = bdf_warp.decode_dc(grid)
            row["remesh_ms"] = 1e3 * _time(lambda: remesh(dense.vertices, dense.triangles, resolution=args.res,
                                                          steps=args.steps, pipeline=pipe, device=dev), dev,
                                           max(1, args.reps // 2))
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0] if k.endswith("_ms")}
    out = {"device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else (platform.processor() or "cpu"),
           "torch": torch.__version__, "warp": __import__("warp").__version__, "resolution": args.res,
           "steps": args.steps, "median_ms": med, "rows": rows, "vae": args.vae, "flow": args.flow}
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
