"""The sample chunk sizes of the flip fits and the face fits against decode time, in one process.

    python -m benchmarks.chunk_sweep --device cuda --pack meshes_lowmid.npz --index INDEX.tsv \
        --fit 256 64 32 --place 128 32 --out chunk_sweep_h100.json

Why: ``flips_chunk_fit`` and ``place_chunk_sums`` are the two costliest kernels of a low-poly decode
on a GPU (31 % and 17 % of the flag's GPU time at 512^3, decode_stage_profile_h200_lowpoly_kernels.md):
one thread sums a chunk of samples in order, so the chunk size trades the longest thread against
the threads and partial sums. Both sizes are launch arguments (``flips.FIT_CHUNK``,
``placement.PLACE_CHUNK``), so every size runs on the kernels compiled once; ``--configs`` also
sets ``flips.INSIDE_PASS`` (the flip fits' inside test in a pass of its own).

Per (fit, place) pair: ``decode_batch`` of ``--batch`` low-poly grids at ``--res`` (grids/s, median of
``--repeats``), and ``decode`` of each ``--single`` mesh at ``--single-res`` (ms); the place, flips and
refit stage times of each; and ``same_as_first``: the outputs equal to the first pair's bit for
bit (a chunk boundary moves the float32 rounding of a sum over more samples than the smaller
size, so a near-tie can decide otherwise: the count says how often).
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys

import torch

import bdf_warp
from benchmarks.common import MESHES, machine_info
from benchmarks.decode_batch_throughput import categories, same, timed
from benchmarks.decode_latency import mesh_sources
from bdf_warp.kernels import flips as K_flips
from bdf_warp.kernels import placement as K_place


# the stages whose face fits (place, refit) and quad fits (flips) the chunk sizes split
STAGES_SHOWN = ("place", "flips", "refit")


def set_chunks(fit: int, place: int, inside=None) -> None:
    K_flips.FIT_CHUNK = fit
    K_place.PLACE_CHUNK = place
    K_flips.INSIDE_PASS = inside


def _config(text: str):
    """FIT:PLACE:INSIDE -> (fit, place, INSIDE_PASS value)."""
    parts = text.split(":")
    if len(parts) != 3 or parts[2] not in ("0", "1", "a"):
        raise ValueError(f"--configs entries are FIT:PLACE:INSIDE with INSIDE 0, 1 or a, got {text!r}")
    return int(parts[0]), int(parts[1]), {"0": False, "1": True, "a": None}[parts[2]]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--pack", help="a mesh pack of the low/mid meshes (default: read ../shared/meshes)")
    ap.add_argument("--index", default=str(MESHES / "INDEX.tsv"), help="the INDEX.tsv whose 'low' meshes batch")
    ap.add_argument("--fit", type=int, nargs="+", default=[256, 64, 32], help="flips.FIT_CHUNK sizes")
    ap.add_argument("--place", type=int, nargs="+", default=[128, 32], help="placement.PLACE_CHUNK sizes")
    ap.add_argument("--configs", nargs="+", metavar="FIT:PLACE:INSIDE",
                    help="explicit configurations instead of --fit x --place (INSIDE: 1 = flips.INSIDE_PASS on, "
                         "0 = off, a = the default)")
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--single", nargs="*", default=["kenney/kenney_plat_flag.glb", "quat_spaceship_Bob.glb",
                                                    "c3d_cow.obj"])
    ap.add_argument("--single-res", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    configs = ([_config(c) for c in args.configs] if args.configs
               else [(fit, place, None) for fit, place in itertools.product(args.fit, args.place)])
    for fit, place, _ in configs:
        if fit < 1 or place < 1:
            raise ValueError(f"chunk sizes must be positive, got {fit}, {place}")
    device = torch.device(args.device)
    cat = categories(args.index)
    sources = sorted(mesh_sources(args.pack), key=lambda s: s[2].shape[0])
    low = [s for s in sources if cat.get(s[0]) == "low"]
    if not low:
        raise ValueError(f"no mesh that {args.index} calls low in the pack")
    pool = [bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=args.res)
            for _, v, f in low]
    grids = [pool[i % len(pool)] for i in range(args.batch)]
    by_name = {s[0]: s for s in sources}
    missing = [n for n in args.single if n not in by_name]
    if missing:
        raise ValueError(f"--single meshes not in the pack: {missing}")
    singles = [(n, bdf_warp.encode(torch.from_numpy(by_name[n][1]).to(device), torch.from_numpy(by_name[n][2]).to(device),
                                   resolution=args.single_res)) for n in args.single]
    rows, first = [], None
    payload = {"gpu": machine_info().get("gpu") if device.type == "cuda" else None, "device": device.type,
               "command": "python -m benchmarks.chunk_sweep " + " ".join(argv if argv is not None else sys.argv[1:]),
               "batch_meshes": [s[0] for s in low], "rows": rows}
    default = (K_flips.FIT_CHUNK, K_place.PLACE_CHUNK, K_flips.INSIDE_PASS)
    try:
        for fit, place, inside in configs:
            set_chunks(fit, place, inside)
            t_batch = timed(lambda: bdf_warp.decode_batch(grids), device, args.repeats)
            batched = bdf_warp.decode_batch(grids)
            times = batched[0].report["batch"]["times"]
            row = {"fit_chunk": fit, "place_chunk": place, "inside_pass": inside, "res": args.res, "batch": args.batch,
                   "grids_per_s": args.batch / t_batch, "ms_batch": 1e3 * t_batch,
                   "stage_ms_batch": {k: 1e3 * float(times[k]) for k in STAGES_SHOWN}, "singles": []}
            outs = list(batched)
            for name, g in singles:
                t = timed(lambda: bdf_warp.decode(g), device, args.repeats)
                m = bdf_warp.decode(g)
                outs.append(m)
                st = m.report.get("times", {})
                row["singles"].append({"mesh": name, "res": args.single_res, "ms": 1e3 * t,
                                       "stage_ms": {k: 1e3 * float(st.get(k, 0.0)) for k in STAGES_SHOWN}})
            if first is None:
                first = outs
            row["same_as_first"] = sum(same(a, b) for a, b in zip(first, outs))
            row["outputs"] = len(outs)
            rows.append(row)
            with open(args.out, "w") as fh:
                json.dump(payload, fh, indent=1)
            sb = row["stage_ms_batch"]
            print(f"fit {fit} place {place} inside {inside}: {row['grids_per_s']:.1f} grids/s (place {sb['place']:.1f} ms, flips "
                  f"{sb['flips']:.1f} ms, refit {sb['refit']:.1f} ms); singles "
                  + ", ".join(f"{s['mesh'].split('/')[-1]} {s['ms']:.1f} ms" for s in row["singles"])
                  + f"; same as first {row['same_as_first']}/{row['outputs']}", file=sys.stderr, flush=True)
    finally:
        set_chunks(*default)
    return 0


if __name__ == "__main__":
    sys.exit(main())
