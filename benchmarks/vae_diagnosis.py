"""What limits the VAE: its predicted field against the exact one, node by node on the dual graph.

    python -m benchmarks.vae_diagnosis --checkpoint checkpoints/vae_512.safetensors \
        --pack val16=.device_data/val16.npz --pack val=.device_data/val.npz --res 512 \
        --out-md benchmarks/results/models/vae_diagnosis.md --out-json vae_diagnosis.json

Every crossed edge of a grid is one node of the decoder's dual graph (``decode_stages``: the
quads of the exact and the predicted grid are the same, in the same order, so nodes align).
For each field (the VAE's reconstruction, and the exact field with Gaussian noise of sigma
0.02 / 0.05 / 0.1 clipped to [1/3, 1], the decoder's tolerance) it reports:

* the error by target bin: vertex edges (t >= 0.999), t in (1/2, 0.999), t near 1/2 (|t - 1/2|
  <= 0.02), low (t < 0.48): mean absolute error and bias (prediction - target);
* peaks: a node is a peak of a field when no dual-graph neighbour is higher. Peak recall is the
  share of true vertex nodes that are peaks of the field (exactly, or within one hop); peak
  precision is the share of the field's peaks above 0.7 that are true vertex nodes (within one hop);
* the error against graph distance (hops) to the nearest true vertex node;
* per mesh: faces, nodes per vertex, MAE, peak recall, with means by face-count bin and by asset
  kind (the first word of the name).

It says in words which kind of error dominates (blurred, missing, misplaced peaks, or noise).
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from collections import defaultdict

import numpy as np
import torch

TRELLIS_BOX = [[-0.5] * 3, [0.5] * 3]
BINS = {"vertex (t>=0.999)": lambda t: t >= 0.999,
        "(1/2, 0.999)": lambda t: (t > 0.52) & (t < 0.999),
        "near 1/2": lambda t: (t - 0.5).abs() <= 0.02,
        "low (<0.48)": lambda t: t < 0.48}
HOPS = 6
PEAK_MIN = 0.7   # peaks that count for precision (a noisy field has many low local maxima)


def _neighbour_max(f: torch.Tensor, row: torch.Tensor, col: torch.Tensor) -> torch.Tensor:
    """Per node the largest value among its graph neighbours (-inf for an isolated node)."""
    q = f.shape[0]
    deg = (row[1:] - row[:-1]).long()
    src = torch.repeat_interleave(torch.arange(q, device=f.device), deg)
    out = torch.full((q,), -float("inf"), device=f.device, dtype=f.dtype)
    return out.scatter_reduce(0, src, f[col.long()], reduce="amax", include_self=True)


def _dilate(mask: torch.Tensor, row, col) -> torch.Tensor:
    """Nodes within one hop of ``mask``."""
    return mask | (_neighbour_max(mask.float(), row, col) > 0)


def _hops(mask: torch.Tensor, row, col, n: int) -> torch.Tensor:
    """Graph distance to the nearest ``mask`` node, capped at ``n``."""
    d = torch.full(mask.shape, n, dtype=torch.int64, device=mask.device)
    d[mask] = 0
    cur = mask
    for k in range(1, n):
        nxt = _dilate(cur, row, col)
        d[nxt & ~cur] = k
        cur = nxt
    return d


SHARE_BINS = [(1, 1), (2, 2), (3, 4), (5, 8), (9, 10 ** 9)]


def latent_share(crossing: torch.Tensor, true_v: torch.Tensor, res: int, stride: int) -> torch.Tensor:
    """Per node: how many true vertex nodes lie in its latent voxel (a ``stride``^3 block of fine
    voxels: 16 for 4 stride-2 levels, 8 for 3). ``crossing`` (Q, 3) world points in TRELLIS_BOX."""
    cell = ((crossing.double() + 0.5) * res).floor().long().clamp(0, res - 1) // stride
    n = res // stride
    key = (cell[:, 0] * n + cell[:, 1]) * n + cell[:, 2]
    uniq, inv = torch.unique(key, return_inverse=True)
    counts = torch.zeros(len(uniq), dtype=torch.long, device=key.device).index_add_(0, inv, true_v.long())
    return counts[inv]


def field_stats(t: torch.Tensor, p: torch.Tensor, row, col, share: torch.Tensor | None = None) -> dict:
    """The figures of one field ``p`` against the exact ``t`` (both (Q,) on the dual graph);
    with ``share`` (Q,) (``latent_share``), also peak-recall counts by vertices per latent voxel."""
    out = {"nodes": int(t.numel())}
    err = p - t
    for name, sel in BINS.items():
        m = sel(t)
        n = int(m.sum())
        out[f"{name} n"] = n
        out[f"{name} mae"] = float(err[m].abs().mean()) if n else None
        out[f"{name} bias"] = float(err[m].mean()) if n else None
    true_v = t >= 0.999
    peaks = p >= _neighbour_max(p, row, col)
    near_true = _dilate(true_v, row, col)
    near_peak = _dilate(peaks, row, col)
    nv = int(true_v.sum())
    strong = peaks & (p > PEAK_MIN)
    out["true vertices"] = nv
    out["peak recall"] = float((peaks & true_v).sum()) / max(nv, 1)
    out["peak recall 1 hop"] = float((near_peak & true_v).sum()) / max(nv, 1)
    out[f"peaks > {PEAK_MIN}"] = int(strong.sum())
    out["peak precision"] = float((strong & true_v).sum()) / max(int(strong.sum()), 1)
    out["peak precision 1 hop"] = float((strong & near_true).sum()) / max(int(strong.sum()), 1)
    out["peak height at true vertices"] = float(p[true_v].mean()) if nv else None
    if share is not None:                    # counts, pooled over meshes in the tables
        for a, b in SHARE_BINS:
            m = true_v & (share >= a) & (share <= b)
            out[f"share {a}-{b} vertices n"] = int(m.sum())
            out[f"share {a}-{b} peak n"] = int((m & peaks).sum())
            out[f"share {a}-{b} 1 hop n"] = int((m & near_peak).sum())
    d = _hops(true_v, row, col, HOPS)
    for k in range(HOPS):
        m = d == k
        out[f"mae at {k}{'+' if k == HOPS - 1 else ''} hops"] = float(err[m].abs().mean()) if bool(m.any()) else None
    return out


def _kind(name: str) -> str:
    stem = re.sub(r"\.(glb|gltf|obj|ply|fbx)$", "", name, flags=re.I)
    return re.split(r"[_\-\s\d]", stem)[0] or stem


def run(args) -> dict:
    import bdf_warp
    from bdf_warp.meshpack import MeshPack
    from bdf_warp.models.remesh import load_vae
    from bdf_warp.models.vae import reconstruct
    dev = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    vae = load_vae(args.checkpoint, dev) if args.checkpoint else None
    gen = torch.Generator(device=dev).manual_seed(0)
    res = {"checkpoint": args.checkpoint, "step": getattr(vae, "checkpoint_step", None), "resolution": args.res,
           "latent_levels": args.latent_levels, "sets": {}}
    for spec in args.pack:
        set_name, _, path = spec.partition("=")
        pack = MeshPack(path)
        idx = list(range(len(pack)))[:args.limit] if args.limit else list(range(len(pack)))
        per_mesh = []
        for i in idx:
            v, f = pack.mesh(i)
            grid = bdf_warp.encode(torch.from_numpy(v).to(dev), torch.from_numpy(f).to(dev), resolution=args.res,
                                   aabb=TRELLIS_BOX)
            st = bdf_warp.decode_stages(grid)
            t = st.quads.bdf.float().clone()
            row, col = st.graph.row, st.graph.col
            fields = {}
            if vae is not None:
                rec = reconstruct(vae, [grid])[0]
                fields["vae"] = bdf_warp.decode_stages(rec).quads.bdf.float()
            for s in args.noise:
                noisy = (t + s * torch.randn(t.shape, device=dev, generator=gen)).clamp(1 / 3, 1.0)
                fields[f"noise {s}"] = noisy
            row_ = {"mesh": pack.names[i], "faces": int(len(f)), "kind": _kind(pack.names[i])}
            true_v = t >= 0.999
            shares = {lv: latent_share(st.quads.crossing, true_v, args.res, 2 ** lv)
                      for lv in sorted({3, 4, args.latent_levels})}
            for name, p in fields.items():
                row_[name] = field_stats(t, p, row, col, shares[args.latent_levels])
            for levels in (3, 4):                 # how many vertices share a latent voxel, per compression
                sh = shares[levels][true_v]
                row_[f"share hist {levels}"] = [int(((sh >= a) & (sh <= b)).sum()) for a, b in SHARE_BINS]
            row_["nodes per vertex"] = row_[next(iter(fields))]["nodes"] / max(row_[next(iter(fields))]["true vertices"], 1)
            per_mesh.append(row_)
            print(f"{set_name} {len(per_mesh)}/{len(idx)} {pack.names[i]}", file=sys.stderr, flush=True)
        res["sets"][set_name] = per_mesh
    return res


def _mean(rows, field, key):
    vals = [r[field][key] for r in rows if r[field].get(key) is not None]
    return float(np.mean(vals)) if vals else None


def _fmt(x, nd=3):
    return "—" if x is None else (f"{x:.{nd}f}" if isinstance(x, float) else str(x))


def markdown(res: dict) -> str:
    lines = [f"# VAE diagnosis: the predicted field against the exact one on the dual graph", "",
             f"`python -m benchmarks.vae_diagnosis`, checkpoint `{res['checkpoint']}` (step {res['step']}), "
             f"{res['resolution']}^3. Means over meshes (each mesh's figure is over its nodes). "
             "See the module docstring for the definitions.", ""]
    for set_name, rows in res["sets"].items():
        fields = [k for k in rows[0] if isinstance(rows[0][k], dict)]
        lines += [f"## {set_name} ({len(rows)} meshes)", "", "| figure | " + " | ".join(fields) + " |",
                  "|---|" + "---|" * len(fields)]
        keys = [k for k in rows[0][fields[0]] if k not in ("nodes",) and not k.endswith(" n")]
        for k in keys:
            lines.append(f"| {k} | " + " | ".join(_fmt(_mean(rows, fl, k)) for fl in fields) + " |")
        main = fields[0]
        lines += ["", f"By faces per mesh (`{main}`):", "", "| faces | meshes | nodes/vertex | MAE vertex | "
                  "peak recall | recall 1 hop | precision 1 hop |", "|---|---|---|---|---|---|---|"]
        edges = [0, 500, 1000, 2000, 5000, 10 ** 9]
        for a, b in zip(edges[:-1], edges[1:]):
            sel = [r for r in rows if a <= r["faces"] < b]
            if sel:
                lines.append(f"| {a}-{b if b < 10 ** 9 else '…'} | {len(sel)} | "
                             f"{np.mean([r['nodes per vertex'] for r in sel]):.0f} | "
                             f"{_fmt(_mean(sel, main, 'vertex (t>=0.999) mae'))} | {_fmt(_mean(sel, main, 'peak recall'))} | "
                             f"{_fmt(_mean(sel, main, 'peak recall 1 hop'))} | {_fmt(_mean(sel, main, 'peak precision 1 hop'))} |")
        if f"share 1-1 vertices n" in rows[0][main]:
            lines += ["", "By true vertices per latent voxel (each true vertex node counted with the others in its "
                      f"{2 ** res.get('latent_levels', 4)}^3 latent voxel; pooled over the meshes' vertices):", "",
                      "| vertices per latent voxel | share of vertices (3 levels: 8^3) | share (4 levels: 16^3) | "
                      + " | ".join(f"peak recall `{fl}` | 1 hop `{fl}`" for fl in fields) + " |",
                      "|---|---|---|" + "---|---|" * len(fields)]
            h3 = np.sum([r["share hist 3"] for r in rows], axis=0)
            h4 = np.sum([r["share hist 4"] for r in rows], axis=0)
            for j, (a, b) in enumerate(SHARE_BINS):
                label = f"{a}" if a == b else (f"{a}-{b}" if b < 10 ** 9 else f"{a}+")
                cells = []
                for fl in fields:
                    n = sum(r[fl][f"share {a}-{b} vertices n"] for r in rows)
                    pk = sum(r[fl][f"share {a}-{b} peak n"] for r in rows)
                    hop = sum(r[fl][f"share {a}-{b} 1 hop n"] for r in rows)
                    cells += [_fmt(pk / n) if n else "—", _fmt(hop / n) if n else "—"]
                lines.append(f"| {label} | {h3[j] / max(h3.sum(), 1):.3f} | {h4[j] / max(h4.sum(), 1):.3f} | "
                             + " | ".join(cells) + " |")
        kinds = defaultdict(list)
        for r in rows:
            kinds[r["kind"]].append(r)
        lines += ["", f"By asset kind (first word of the name, kinds with 2+ meshes; `{main}`):", "",
                  "| kind | meshes | MAE vertex | peak recall 1 hop |", "|---|---|---|---|"]
        for k, sel in sorted(kinds.items(), key=lambda kv: -len(kv[1])):
            if len(sel) >= 2:
                lines.append(f"| {k} | {len(sel)} | {_fmt(_mean(sel, main, 'vertex (t>=0.999) mae'))} | "
                             f"{_fmt(_mean(sel, main, 'peak recall 1 hop'))} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", help="VAE checkpoint (none: the noisy fields only)")
    ap.add_argument("--pack", action="append", required=True, help="name=path of a mesh pack")
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--noise", type=float, nargs="*", default=[0.02, 0.05, 0.1])
    ap.add_argument("--limit", type=int, help="first N meshes of each pack")
    ap.add_argument("--latent-levels", type=int, default=4, help="stride-2 levels of the VAE (latent voxel 2^L)")
    ap.add_argument("--device")
    ap.add_argument("--out-md")
    ap.add_argument("--out-json")
    args = ap.parse_args(argv)
    res = run(args)
    md = markdown(res)
    print(md)
    if args.out_md:
        open(args.out_md, "w").write(md)
    if args.out_json:
        open(args.out_json, "w").write(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
