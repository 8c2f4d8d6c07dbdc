"""Evaluate the learned models on meshes never trained on: generate on the GPU, score on the CPU.

    # 1. on the GPU machine: decode every mesh exactly, through the VAE(s), and through remesh
    python -m benchmarks.model_eval vae --checkpoint bce=runs/vae/release.safetensors \
        --pack val=.device_data/val.npz --pack meshes=.device_data/shared_lowmid.npz --out vae_eval.npz
    python -m benchmarks.model_eval remesh --flow F --pack ... --out remesh_eval.npz   # [--vae V]: not the carried VAE
    # 2. here: metrics (CD, HD, |NC|, F-scores, face recall, topology) and the decimation baseline
    python -m benchmarks.model_eval score --bundle vae_eval.npz --bundle remesh_eval.npz --pack ... \
        --out benchmarks/results/models_512.md

Meshes come from mesh packs (``bdf_warp.meshpack``): the validation split of the corpus and the
low/mid meshes of ``../shared/meshes``, normalised and quantised once, so that the GPU run and
the scoring read identical vertices. Generation keys are ``<variant>/<set>/<mesh>``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

from .mesh_bundle import MeshBundleWriter, read_bundle

TRELLIS_BOX = [[-0.5] * 3, [0.5] * 3]


def _packs(specs):
    from bdf_warp.meshpack import MeshPack
    out = []
    for s in specs:
        name, _, path = s.partition("=")
        out.append((name, MeshPack(path)))
    return out


def _sync(dev):
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def _timed(dev, fn):
    _sync(dev)
    t0 = time.perf_counter()
    out = fn()
    _sync(dev)
    return out, time.perf_counter() - t0


def cmd_vae(args) -> int:
    import bdf_warp
    from bdf_warp.models.remesh import load_vae
    from bdf_warp.models.vae import MODEL_DECODE_OPTIONS, reconstruct
    dev = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    vaes = []
    for spec in args.checkpoint:
        label, _, path = spec.partition("=")
        raw = path.endswith(":raw")            # label=path:raw decodes with the raw (non-EMA) weights
        vaes.append((label, load_vae(path[:-4] if raw else path, dev, use_ema=not raw)))
    w = MeshBundleWriter()
    for set_name, pack in _packs(args.pack):
        for i in range(len(pack)):
            name = pack.names[i]
            v, f = pack.mesh(i)
            vt, ft = torch.from_numpy(v).to(dev), torch.from_numpy(f).to(dev)
            try:
                grid, t_enc = _timed(dev, lambda: bdf_warp.encode(vt, ft, resolution=args.res, aabb=TRELLIS_BOX))
                m, t_dec = _timed(dev, lambda: bdf_warp.decode(grid))
                w.add(f"exact/{set_name}/{name}", m.vertices, m.triangles, m.quads, encode_s=t_enc, decode_s=t_dec,
                      voxels=len(grid))
                for label, vae in vaes:
                    rec, t_vae = _timed(dev, lambda: reconstruct(vae, [grid], symmetries=args.symmetries)[0])
                    m, t_dec = _timed(dev, lambda: bdf_warp.decode(rec, MODEL_DECODE_OPTIONS))
                    w.add(f"{label}/{set_name}/{name}", m.vertices, m.triangles, m.quads, vae_s=t_vae, decode_s=t_dec,
                          voxels=len(grid))
            except Exception as e:                     # a failing mesh is a row with its error
                w.add(f"error/{set_name}/{name}", np.zeros((0, 3)), np.zeros((0, 3)), error=str(e)[:300])
            print(f"{set_name} {i + 1}/{len(pack)} {name}", file=sys.stderr, flush=True)
    w.save(args.out)
    return 0


def cmd_remesh(args) -> int:
    import bdf_warp
    from bdf_warp.models.remesh import RemeshPipeline, remesh
    dev = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    pipe = RemeshPipeline.from_checkpoints(args.vae, args.flow, dev)
    w = MeshBundleWriter()
    for set_name, pack in _packs(args.pack):
        for i in range(len(pack)):
            name = pack.names[i]
            v, f = pack.mesh(i)
            try:
                grid = bdf_warp.encode(torch.from_numpy(v).to(dev), torch.from_numpy(f).to(dev), resolution=args.res,
                                       aabb=TRELLIS_BOX)
                dense = bdf_warp.decode_dc(grid)                # the dense input: no artist topology visible
                runs = [("remesh", None)]
                if i < args.density_meshes:
                    runs += [(f"remesh_x{r:g}", r * len(f)) for r in args.density_ratios]
                for label, target in runs:
                    # warm once (kernel compilation, allocator) so that the time is a steady-state one
                    if i == 0 and label == "remesh":
                        remesh(dense.vertices, dense.triangles, resolution=args.res, steps=args.steps,
                               pipeline=pipe, device=dev)
                    out, t = _timed(dev, lambda: remesh(dense.vertices, dense.triangles, resolution=args.res,
                                                        steps=args.steps, seed=args.seed, faces_target=target,
                                                        sampler=args.sampler, pipeline=pipe, device=dev))
                    rep = out.report["remesh"]
                    w.add(f"{label}/{set_name}/{name}", out.vertices, out.triangles, out.quads, total_s=t,
                          times=rep["times"], faces_target=target, dense_faces=int(dense.triangles.shape[0]),
                          latent_tokens=rep["latent_tokens"])
            except Exception as e:
                w.add(f"error/{set_name}/{name}", np.zeros((0, 3)), np.zeros((0, 3)), error=str(e)[:300])
            print(f"{set_name} {i + 1}/{len(pack)} {name}", file=sys.stderr, flush=True)
    w.save(args.out)
    return 0


# -- scoring (CPU) -------------------------------------------------------------------------------------
SURFACE = ("cd", "hd", "nc")
VERTEX = ("f@0.5v", "f@1v", "f@2v", "f@3v")
FACES = ("face_recall", "face_precision")


def _score_one(ref_v, ref_f, entry, voxel):
    from bdf_warp import metrics
    c = metrics.compare(ref_v, ref_f, entry["vertices"], entry["triangles"], entry["quads"], voxel_size=voxel)
    edges = max(1.0, 1.5 * (len(entry["triangles"]) + 2 * len(entry["quads"])))
    c["boundary_share"] = c["boundary_edges"] / edges
    return c


def _decimation_baseline(v, f, target_faces, res):
    """The dense DC mesh of the original, decimated (VTK quadric) to ``target_faces``."""
    import bdf_warp
    from bdf_warp.evaluate import decimate_bounded
    grid = bdf_warp.encode(torch.from_numpy(v), torch.from_numpy(f), resolution=res, aabb=TRELLIS_BOX)
    dc = bdf_warp.decode_dc(grid)
    dv, df, failed = decimate_bounded(dc.vertices.numpy(), dc.triangles.numpy(), max(int(target_faces), 4), 120.0)
    return (None, failed) if failed else ({"vertices": dv, "triangles": np.asarray(df), "quads": np.zeros((0, 4))},
                                          None)


def cmd_score(args) -> int:
    packs = dict(_packs(args.pack))
    entries = {}
    for b in args.bundle:
        entries.update(read_bundle(b))
    voxel = 1.0 / args.res
    rows = []
    variants = sorted({k.split("/", 1)[0] for k in entries} - {"error"})
    todo = sorted({tuple(k.split("/", 2)[1:]) for k in entries})
    for n, (set_name, name) in enumerate(todo):
        pack = packs[set_name]
        ref_v, ref_f = pack.mesh(pack.names.index(name))
        row = {"set": set_name, "mesh": name, "faces_ref": int(len(ref_f))}
        if f"error/{set_name}/{name}" in entries:
            row["error"] = entries[f"error/{set_name}/{name}"]["info"].get("error")
        for var in variants:
            e = entries.get(f"{var}/{set_name}/{name}")
            if e is None:
                continue
            c = _score_one(ref_v, ref_f, e, voxel)
            for k in SURFACE + VERTEX + FACES + ("faces_out", "face_count_ratio", "boundary_share",
                                                   "nonmanifold_edges", "components"):
                row[f"{var}:{k}"] = c[k]
            for k, val in e["info"].items():
                if isinstance(val, (int, float)):
                    row[f"{var}:{k}"] = val
                elif k == "times":
                    for tk, tv in val.items():
                        row[f"{var}:t_{tk}"] = tv
        if args.decimate and "remesh" in variants and f"remesh/{set_name}/{name}" in entries:
            base, failed = _decimation_baseline(ref_v, ref_f, row["remesh:faces_out"], args.res)
            if base is not None:
                c = _score_one(ref_v, ref_f, base, voxel)
                for k in SURFACE + ("faces_out", "boundary_share", "nonmanifold_edges", "components"):
                    row[f"decimate:{k}"] = c[k]
            else:
                row["decimate:error"] = failed
        rows.append(row)
        print(f"scored {n + 1}/{len(todo)} {set_name}/{name}", file=sys.stderr, flush=True)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(os.path.splitext(args.out)[0] + ".json", "w") as fh:
        json.dump({"rows": rows, "res": args.res, "bundles": args.bundle}, fh, indent=1, default=float)
    with open(args.out, "w") as fh:
        fh.write(summary_markdown(rows, args.res, args.title))
    print(open(args.out).read())
    return 0


def _mean(rows, key):
    vals = [r[key] for r in rows if key in r and r[key] is not None and np.isfinite(r[key])]
    return (float(np.mean(vals)), len(vals)) if vals else (float("nan"), 0)


def summary_markdown(rows, res, title="") -> str:
    sets = sorted({r["set"] for r in rows})
    variants = sorted({k.split(":", 1)[0] for r in rows for k in r if ":" in k})
    cols = [("cd", "CD", 1e3), ("hd", "HD", 1), ("nc", "\\|NC\\|", 1), ("f@0.5v", "F@0.5V", 1), ("f@1v", "F@1V", 1),
            ("f@2v", "F@2V", 1), ("f@3v", "F@3V", 1), ("face_recall", "recall", 1), ("face_precision", "precision", 1),
            ("face_count_ratio", "faces/orig", 1), ("boundary_share", "boundary", 1), ("components", "components", 1)]
    out = [f"# {title or f'Learned-model evaluation at {res}^3'}", "",
           "Means over the meshes of each set (CD x 1e-3; boundary = boundary edges / all edges). "
           "n: meshes generated; empty: of those, outputs with no face (their F-scores, recall and "
           "|NC| count as 0; CD and HD are infinite there and are averaged over the others). "
           "Generated by `python -m benchmarks.model_eval vae` or `remesh` (on a GPU or the CPU), scored on the CPU by `python -m benchmarks.model_eval score`.", ""]
    for s in sets:
        rs = [r for r in rows if r["set"] == s]
        out += [f"## {s} ({len(rs)} meshes)", "", "| variant | n | empty | " + " | ".join(c[1] for c in cols) + " | time/mesh |",
                "|" + "---|" * (len(cols) + 4)]
        for var in variants:
            n = sum(1 for r in rs if f"{var}:faces_out" in r)
            if not n:
                continue
            empty = sum(1 for r in rs if r.get(f"{var}:faces_out") == 0)
            cells = []
            for key, _, scale in cols:
                m, k = _mean(rs, f"{var}:{key}")
                cells.append("" if not k else f"{m * scale:.4f}" if scale != 1 or key in ("hd", "cd") else f"{m:.3f}")
            t = _mean(rs, f"{var}:total_s")[0]
            if not np.isfinite(t):
                t = _mean(rs, f"{var}:vae_s")[0] + _mean(rs, f"{var}:decode_s")[0] if var != "exact" \
                    else _mean(rs, f"{var}:decode_s")[0]
            head = f"| {var} | {n} | {empty} | "
            out.append(head + " | ".join(cells) + (f" | {t * 1e3:.0f} ms |" if np.isfinite(t) else " | |"))
        errors = [r for r in rs if "error" in r]
        if errors:
            out += ["", f"{len(errors)} meshes failed: " + "; ".join(f"{r['mesh']}: {r['error']}" for r in errors[:5])]
        out.append("")
    return "\n".join(out)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("vae", help="exact and VAE round trips of every mesh (GPU)")
    a.add_argument("--checkpoint", action="append", required=True, help="label=path or label=path:raw (raw weights, not the EMA); repeatable")
    a.add_argument("--symmetries", default="none",
                   help="test-time symmetrisation of the VAE pass: none, perm (6 passes), flip (8) or all (48)")
    b = sub.add_parser("remesh", help="remesh the dense DC mesh of every mesh (GPU)")
    b.add_argument("--vae", default=None,
                   help="a VAE checkpoint to pair with the flow instead of the one it carries (default: that one)")
    b.add_argument("--flow", required=True)
    b.add_argument("--steps", type=int, default=25)
    b.add_argument("--sampler", default="euler")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--density-meshes", type=int, default=12, help="meshes of each set also run with faces_target")
    b.add_argument("--density-ratios", type=float, nargs="+", default=[0.5, 2.0])
    for p in (a, b):
        p.add_argument("--pack", action="append", required=True, help="set=meshpack.npz (repeatable)")
        p.add_argument("--res", type=int, default=512)
        p.add_argument("--device")
        p.add_argument("--out", required=True)
    c = sub.add_parser("score", help="metrics tables from bundles (CPU)")
    c.add_argument("--bundle", action="append", required=True)
    c.add_argument("--pack", action="append", required=True)
    c.add_argument("--res", type=int, default=512)
    c.add_argument("--decimate", action="store_true", help="add the decimated dense-DC baseline")
    c.add_argument("--title", default="")
    c.add_argument("--out", required=True)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return {"vae": cmd_vae, "remesh": cmd_remesh, "score": cmd_score}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
