"""The ``bdf-warp`` command line: demo, encode, decode, roundtrip.

Exit codes: 0 success, 1 the work failed (bad mesh, decode error), 2 usage errors (missing
file, unsupported format, unwritable output).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from bdf_warp.io import MESH_SUFFIXES
OUT_MESH_SUFFIXES = (".obj", ".ply", ".glb", ".stl", ".off")


from .errors import UsageError  # noqa: E402  (re-exported: bdf_warp.cli.UsageError)


def _device(name: str | None):
    import torch
    if name in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise UsageError("--device cuda was asked for but torch sees no CUDA device")
    return torch.device(name)


def _check_input(path: str, suffixes=MESH_SUFFIXES) -> None:
    if not os.path.exists(path):
        raise UsageError(f"no such file: {path}")
    if not path.lower().endswith(suffixes):
        raise UsageError(f"unsupported format {os.path.splitext(path)[1]!r} for {path}; use one of {', '.join(suffixes)}")


def _check_output(path: str, suffixes) -> None:
    if not path.lower().endswith(suffixes):
        raise UsageError(f"unsupported output format for {path}; use one of {', '.join(suffixes)}")
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    if not os.access(folder, os.W_OK):
        raise UsageError(f"cannot write to {folder}")


def load_mesh(path: str):
    """(vertices (V,3) float32, faces (F,3) int64) of any mesh file trimesh reads (scenes are merged)."""
    from bdf_warp.io import load_mesh as _load
    return _load(path, weld=False)


def save_mesh(mesh, path: str) -> None:
    _check_output(path, OUT_MESH_SUFFIXES)
    mesh.to_trimesh().export(path)


def _print_table(rows: dict) -> None:
    width = max(len(k) for k in rows)
    for k, v in rows.items():
        print(f"  {k:<{width}}  {v:.6g}" if isinstance(v, float) else f"  {k:<{width}}  {v}")


def roundtrip(vertices, faces, resolution: int, device, out_mesh: str | None = None,
              out_png: str | None = None, title: str = "") -> dict:
    """encode -> decode -> metrics (-> mesh file, picture). Returns the metrics dict."""
    import torch

    import bdf_warp
    from bdf_warp import metrics
    v = torch.from_numpy(vertices).to(device)
    f = torch.from_numpy(faces).to(device)
    bdf_warp.encode(v, f, resolution=resolution)          # warm-up: kernel compile/load
    t0 = time.perf_counter()
    grid = bdf_warp.encode(v, f, resolution=resolution)
    if device.type == "cuda":
        torch.cuda.synchronize()
    t_enc = time.perf_counter() - t0
    bdf_warp.decode(grid)
    t0 = time.perf_counter()
    mesh = bdf_warp.decode(grid)
    if device.type == "cuda":
        torch.cuda.synchronize()
    t_dec = time.perf_counter() - t0
    res = metrics.compare(vertices, faces, mesh.vertices, mesh.triangles, mesh.quads,
                          voxel_size=float(grid.voxel_size.max()))
    res = {"device": str(device), "resolution": resolution, "voxels": len(grid), "encode_ms": t_enc * 1e3,
           "decode_ms": t_dec * 1e3, **res}
    if out_mesh:
        save_mesh(mesh, out_mesh)
    if out_png:
        from bdf_warp import render
        render.render_roundtrip(vertices, faces, grid, mesh, out_png, title=title)
    return res


def cmd_demo(args) -> int:
    from bdf_warp import assets as data
    device = _device(args.device)
    vertices, faces = load_mesh(data.path(args.mesh))
    os.makedirs(args.out, exist_ok=True)
    out_mesh = os.path.join(args.out, f"{args.mesh}_decoded.glb")
    out_png = os.path.join(args.out, f"{args.mesh}_roundtrip.png")
    print(f"bdf-warp demo: bundled CC0 mesh '{args.mesh}' ({len(faces)} faces) at {args.res}^3 on {device}")
    res = roundtrip(vertices, faces, args.res, device, out_mesh, out_png, title=f"{args.mesh} @ {args.res}^3")
    _print_table(res)
    print(f"wrote {out_mesh}\nwrote {out_png}")
    return 0


def cmd_encode(args) -> int:
    import torch

    import bdf_warp
    _check_input(args.mesh)
    _check_output(args.output, (".npz",))
    v, f = load_mesh(args.mesh)
    device = _device(args.device)
    grid = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=args.res)
    grid.save(args.output)
    print(f"{args.mesh}: {len(grid)} voxels, {grid.report['edges']} intersected edges -> {args.output}")
    _print_table(grid.report)
    return 0


def cmd_decode(args) -> int:
    import bdf_warp
    _check_input(args.grid, (".npz",))
    _check_output(args.output, OUT_MESH_SUFFIXES)
    grid = bdf_warp.BDFGrid.load(args.grid, device=_device(args.device))
    mesh = bdf_warp.decode_dc(grid) if args.dc else bdf_warp.decode(grid)
    save_mesh(mesh, args.output)
    print(f"{args.grid}: {len(mesh.vertices)} vertices, {len(mesh.triangles)} triangles, "
          f"{len(mesh.quads)} quads -> {args.output}")
    return 0


def roundtrip_materials(args) -> int:
    """``roundtrip --materials``: textured mesh -> grid with PBR attributes -> textured native mesh."""
    import time

    import torch

    import bdf_warp
    from bdf_warp import materials
    if args.output:
        _check_output(args.output, (".glb", ".gltf") if not args.no_atlas else OUT_MESH_SUFFIXES)
    if args.png:
        _check_output(args.png, (".png",))
    device = _device(args.device)
    v, f = load_mesh(args.mesh)
    src = materials.material_source(args.mesh)
    t0 = time.perf_counter()
    grid = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=args.res,
                           materials=src)
    t1 = time.perf_counter()
    mesh = bdf_warp.decode(grid)
    t2 = time.perf_counter()
    baked = None if args.no_atlas else materials.bake_textures(mesh, grid, size=args.texture)
    t3 = time.perf_counter()
    print(f"{args.mesh}: {len(f)} faces, {len(src.materials)} material(s) -> {len(grid)} voxels at {args.res}^3 "
          f"-> {len(mesh.vertices)} vertices, {len(mesh.triangles)} triangles + {len(mesh.quads)} quads")
    print(f"  encode + materials {1e3 * (t1 - t0):.0f} ms, decode {1e3 * (t2 - t1):.0f} ms"
          + ("" if baked is None else f", bake {1e3 * (t3 - t2):.0f} ms ({args.texture}^2, "
                                      f"{100 * baked.coverage:.0f}% of texels in charts)"))
    counts = {k: v for k, v in grid.report.items() if k.startswith("material_")}
    print("  " + ", ".join(f"{k[9:]}={v}" for k, v in counts.items()))
    if args.output:
        tm = materials.textured_trimesh(mesh, grid, atlas=not args.no_atlas, size=args.texture) if baked is None \
            else _baked_trimesh(baked)
        tm.export(args.output)
        print(f"wrote {args.output}")
    if args.png:
        from bdf_warp import render
        if baked is None:
            raise UsageError("--png with --materials shows the baked textures: leave out --no-atlas")
        render.render_materials(src, baked, args.png, title=f"{os.path.basename(args.mesh)} at {args.res}^3")
        print(f"wrote {args.png}")
    return 0


def _baked_trimesh(baked):
    from bdf_warp.materials import baked_trimesh
    return baked_trimesh(baked)


def cmd_roundtrip(args) -> int:
    _check_input(args.mesh)
    if args.materials:
        return roundtrip_materials(args)
    if args.output:
        _check_output(args.output, OUT_MESH_SUFFIXES)
    v, f = load_mesh(args.mesh)
    res = roundtrip(v, f, args.res, _device(args.device), args.output, args.png, title=os.path.basename(args.mesh))
    print(f"{args.mesh} ({len(f)} faces)")
    _print_table(res)
    return 0


def cmd_eval(args) -> int:
    from bdf_warp import evaluate
    for s in args.sources:
        if not os.path.exists(s):
            raise UsageError(f"no such file or folder: {s}")
    if args.out:
        _check_output(args.out, (".md",))
    rows = evaluate.run(args.sources, args.res, args.noise, args.out, _device(args.device),
                        None if args.baseline == "none" else args.baseline, n_points=args.points,
                        baseline_timeout_s=args.baseline_timeout)
    for r in rows:      # one line per mesh x resolution x noise, with the reasons for a shortfall
        name = os.path.relpath(r["mesh"]) if "mesh" in r else "?"
        if "error" in r:
            print(f"{name} res={r.get('resolution')} noise={r.get('noise')} error: {r['error']}")
            continue
        cells = " ".join(f"{k}={evaluate._fmt(r[k])}" for k in ("resolution", "noise", "face_recall",
                                                               "face_precision", "f@1v") if k in r)
        print(f"{name} {cells}" + (f"  why: {r['why']}" if r.get("why") else ""))
    for s in evaluate.summarize(rows):
        print(" ".join(f"{k}={evaluate._fmt(v)}" for k, v in s.items()))
    failed = sum("error" in r for r in rows)
    print(f"{len(rows)} rows, {failed} failed" + (f"; wrote {args.out} (+ .csv, .json)" if args.out else ""))
    return 0


def cmd_render(args) -> int:
    import torch

    import bdf_warp
    from bdf_warp import render
    _check_output(args.output, (".png",))
    device = _device(args.device)
    if args.materials:
        # the textured original beside its round trip through the grid (baked textures)
        from bdf_warp import materials
        _check_input(args.input)
        if args.input.lower().endswith(".npz"):
            raise UsageError("render --materials takes a textured mesh file (the original is drawn beside it)")
        v, f = load_mesh(args.input)
        src = materials.material_source(args.input)
        grid = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=args.res,
                               materials=src)
        baked = materials.bake_textures(bdf_warp.decode(grid), grid, size=args.texture)
        render.render_materials(src, baked, args.output, title=f"{os.path.basename(args.input)} at {args.res}^3")
        print(f"wrote {args.output}")
        return 0
    if args.input.lower().endswith(".npz"):
        _check_input(args.input, (".npz",))
        grid = bdf_warp.BDFGrid.load(args.input, device=device)
        mesh = bdf_warp.decode(grid)
        v = f = None
    else:
        _check_input(args.input)
        v, f = load_mesh(args.input)
        grid = bdf_warp.encode(torch.from_numpy(v).to(device), torch.from_numpy(f).to(device), resolution=args.res)
        mesh = bdf_warp.decode(grid)
    render.render_roundtrip(v, f, grid, mesh, args.output, title=os.path.basename(args.input))
    print(f"wrote {args.output}")
    return 0


def cmd_bench(bench_args: list[str]) -> int:
    """Run the benchmark suite (``python -m benchmarks``, in a source checkout) as a subprocess,
    so the library never imports the benchmarks."""
    import subprocess
    root = Path(__file__).resolve().parents[1]
    for base in (Path.cwd(), root):
        if (base / "benchmarks" / "__main__.py").exists():
            break
    else:
        raise UsageError("the benchmark suite lives in the repository's benchmarks/ folder: run "
                         "`bdf-warp bench` from a source checkout (or `python -m benchmarks` there)")
    return subprocess.call([sys.executable, "-m", "benchmarks", *bench_args], cwd=str(base))


def build_parser(extensions=()) -> argparse.ArgumentParser:
    """The parser; ``extensions`` are ``add(subparsers)`` callables that register more commands
    (``bdf_warp.models.cli`` adds the model commands this way, so the codec never imports them)."""
    p = argparse.ArgumentParser(prog="bdf-warp", description="Barycentric Dominance Field mesh codec (NVIDIA Warp).")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="encode and decode a bundled real mesh, print metrics, write a mesh and a picture")
    d.add_argument("--mesh", default="fox", help="bundled mesh name (fox, spaceship_bob, block_coin, flag)")
    d.add_argument("--res", type=int, default=512, help="grid resolution (default 512)")
    d.add_argument("--device", default="auto", help="cpu, cuda or auto (CUDA when present)")
    d.add_argument("--out", default="out", help="output folder (default ./out)")
    d.set_defaults(func=cmd_demo)
    e = sub.add_parser("encode", help="mesh file -> grid .npz")
    e.add_argument("mesh")
    e.add_argument("-o", "--output", required=True, help="output .npz")
    e.add_argument("--res", type=int, default=512)
    e.add_argument("--device", default="auto")
    e.set_defaults(func=cmd_encode)
    c = sub.add_parser("decode", help="grid .npz -> mesh file (.obj/.ply/.glb/.stl/.off)")
    c.add_argument("grid")
    c.add_argument("-o", "--output", required=True)
    c.add_argument("--dc", action="store_true", help="write the dense Dual Contouring mesh instead")
    c.add_argument("--device", default="auto")
    c.set_defaults(func=cmd_decode)
    r = sub.add_parser("roundtrip", help="encode + decode a mesh and print the metrics table")
    r.add_argument("mesh")
    r.add_argument("--res", type=int, default=512)
    r.add_argument("-o", "--output", default=None, help="write the decoded mesh here")
    r.add_argument("--png", default=None, help="write a picture here")
    r.add_argument("--device", default="auto")
    r.add_argument("--materials", action="store_true",
                   help="carry the PBR materials through the grid (write a textured .glb)")
    r.add_argument("--no-atlas", action="store_true", help="with --materials: vertex colours, no UV atlas")
    r.add_argument("--texture", type=int, default=1024, help="with --materials: baked texture size")
    r.set_defaults(func=cmd_roundtrip)
    ev = sub.add_parser("eval", help="evaluate meshes/folders: one row per mesh x resolution x noise, plus a summary")
    ev.add_argument("sources", nargs="+", help="mesh files or folders (searched recursively)")
    ev.add_argument("--res", nargs="+", type=int, default=[256])
    ev.add_argument("--noise", nargs="+", type=float, default=[0.0], help="Gaussian sigma added to the BDF")
    ev.add_argument("--baseline", choices=["none", "decimate"], default="none",
                    help="decimate: also score the dense DC mesh decimated to the BDF face count")
    ev.add_argument("--baseline-timeout", type=float, default=120.0,
                    help="seconds the decimation baseline may take per mesh (then noted in the row, dec_note)")
    ev.add_argument("--points", type=int, default=30000, help="surface samples per mesh for CD/HD/NC")
    ev.add_argument("--out", default=None, help="report .md (a .csv and a .json are written beside it)")
    ev.add_argument("--device", default="auto")
    ev.set_defaults(func=cmd_eval)
    rd = sub.add_parser("render", help="picture of a mesh or grid: BDF field with contours and wireframes")
    rd.add_argument("input", help="mesh file or grid .npz")
    rd.add_argument("-o", "--output", required=True, help="output .png")
    rd.add_argument("--res", type=int, default=256, help="resolution when the input is a mesh")
    rd.add_argument("--device", default="auto")
    rd.add_argument("--materials", action="store_true",
                    help="a textured mesh beside its round trip with baked PBR textures (needs xatlas)")
    rd.add_argument("--texture", type=int, default=1024, help="with --materials: baked texture size")
    rd.set_defaults(func=cmd_render)
    # listed for --help; main() forwards "bench ..." to the suite's own parser before parsing
    sub.add_parser("bench", help="the benchmark suite (source checkout): bdf-warp bench [--quick] [--out DIR] ...")
    from . import preprocess; preprocess.add_cli(sub)
    pk = sub.add_parser("pack", help="meshes (files, folders or a corpus INDEX.tsv split) -> one mesh-pack .npz")
    pk.add_argument("sources", nargs="+", help="mesh files, folders, or an INDEX.tsv")
    pk.add_argument("-o", "--output", required=True, help="output .npz")
    pk.add_argument("--split", help="with an INDEX.tsv: keep this split (train, val)")
    pk.add_argument("--max-faces", type=int, help="with an INDEX.tsv: keep meshes with at most this many faces")
    pk.add_argument("--category", nargs="+", help="with an INDEX.tsv that has a category column: keep these")
    pk.add_argument("--every", type=int, default=1, help="keep every k-th selected mesh, in order (default 1)")
    pk.add_argument("--limit", type=int, help="then keep only the first N")
    pk.set_defaults(func=cmd_pack)
    for add in extensions:
        add(sub)
    return p


def cmd_pack(args) -> int:
    from .meshpack import pack_meshes, read_corpus_index
    from .preprocess import discover
    paths, names = [], []
    for s in args.sources:
        if s.lower().endswith(".tsv"):
            rows = read_corpus_index(s, args.split, args.max_faces)
            if args.category:
                if rows and "category" not in rows[0]:
                    raise UsageError(f"{s} has no 'category' column")
                rows = [r for r in rows if r["category"] in args.category]
            paths += [r["path"] for r in rows]
            names += [r["file"] for r in rows]
        else:
            for a in discover(s):
                paths.append(a.path)
                names.append(a.key)
    if args.every < 1:
        raise UsageError(f"--every must be >= 1, got {args.every}")
    paths, names = paths[::args.every], names[::args.every]
    if args.limit is not None:
        if args.limit < 1:
            raise UsageError(f"--limit must be >= 1, got {args.limit}")
        paths, names = paths[:args.limit], names[:args.limit]
    if not paths:
        raise UsageError("no meshes selected")
    rep = pack_meshes(paths, args.output, names=names, progress=True)
    print(f"wrote {args.output}: {rep['meshes']} meshes, {rep['faces']} faces, {rep['bytes'] / 2**20:.1f} MiB")
    for path, why in rep["failed"]:
        print(f"  not packed: {path}: {why}", file=sys.stderr)
    return 1 if rep["failed"] and not rep["meshes"] else 0


def main(argv=None, extensions=()) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(extensions)
    try:
        if argv[:1] == ["bench"]:
            return cmd_bench(argv[1:])
        args = parser.parse_args(argv)
        return args.func(args)
    except UsageError as e:
        print(f"bdf-warp: error: {e}", file=sys.stderr)
        return 2
    except (ValueError, TypeError) as e:
        print(f"bdf-warp: failed: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
