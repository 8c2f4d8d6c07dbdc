"""A/B decode time: two sets of decode options on the same grid, interleaved, on one device.

    python -m benchmarks.ab_decode --mesh c3d_nefertiti.obj --res 1024 --a '{}' --b '{"refit_min_samples": 0}'

Why interleaved: on a shared GPU host the same decode drifts by 10-30 % between calls a minute
apart (host CPU speed), so two option sets timed one after the other can swap order. Here each
repeat times A and B back to back, in alternating order, and the medians and the median of the
per-repeat ratios are reported (CUDA timed with events around each call).
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import torch

import bdf_warp

from .common import machine_info, sync, time_once
from .bench_decode import mesh_arrays


def ab(mesh: str, res: int, device: torch.device, a: dict, b: dict, repeats: int) -> dict:
    """Median seconds of decode(grid, **a) and decode(grid, **b), timed in pairs ``repeats`` times."""
    v, f = mesh_arrays(mesh)
    g = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=res)
    for opts in (a, b):        # warm-up: compile and caches
        bdf_warp.decode(g, **opts)
    sync(device)
    ta, tb = [], []
    for i in range(repeats):      # A B, B A, A B, ...: neither set always runs second
        first, second = ((a, ta), (b, tb)) if i % 2 == 0 else ((b, tb), (a, ta))
        for opts, times in (first, second):
            times.append(time_once(lambda: bdf_warp.decode(g, **opts), device))
    ratio = np.array(ta) / np.array(tb)
    return dict(mesh=mesh, resolution=res, device=str(device), a=a, b=b, repeats=repeats,
                a_median_s=float(np.median(ta)), b_median_s=float(np.median(tb)),
                a_min_s=float(np.min(ta)), b_min_s=float(np.min(tb)), ratio_median=float(np.median(ratio)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mesh", default="c3d_nefertiti.obj")
    ap.add_argument("--res", nargs="+", type=int, default=[1024])
    ap.add_argument("--a", default="{}", help="decode options A (JSON)")
    ap.add_argument("--b", default="{}", help="decode options B (JSON)")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--out", default=None, help="JSON file for the rows (with the machine)")
    args = ap.parse_args(argv)
    rows = []
    for res in args.res:
        r = ab(args.mesh, res, torch.device(args.device), json.loads(args.a), json.loads(args.b), args.repeats)
        rows.append(r)
        print(f"{args.mesh} R={res} {args.device}: A {r['a_median_s'] * 1e3:.2f} ms, B {r['b_median_s'] * 1e3:.2f} ms "
              f"(min {r['a_min_s'] * 1e3:.2f} / {r['b_min_s'] * 1e3:.2f}), A/B {r['ratio_median']:.3f}", flush=True)
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(dict(machine=machine_info(), rows=rows), fh, indent=1)


if __name__ == "__main__":
    main()
