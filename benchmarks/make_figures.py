"""The README's pictures: docs/demo.png (round trip, as `bdf-warp demo`) and docs/compare.png
(BDF decode vs the dense DC mesh decimated to the same face count); with ``--remesh PACK``,
docs/remesh_val.png instead: three meshes of a val pack given to ``remesh`` as their dense DC
mesh (the artist topology hidden), beside the output and the original.

    python -m benchmarks.make_figures [--mesh fox] [--res 512]
    python -m benchmarks.make_figures --remesh .device_data/val16.npz [--remesh-meshes 0 5 9]
"""
import argparse
from pathlib import Path

import bdf_warp
from bdf_warp import assets, evaluate, render
from bdf_warp.io import load_mesh

DOCS = Path(__file__).resolve().parents[1] / "docs"


def shrink_png(path: Path) -> None:
    """256-colour palette PNG: a tenth of the size, which keeps the repository small."""
    from PIL import Image
    Image.open(path).convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", default="fox")
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--remesh", metavar="PACK", help="a val mesh pack: write docs/remesh_val.png only")
    ap.add_argument("--remesh-meshes", type=int, nargs="+", default=[0, 5, 9], help="which meshes of the pack")
    ap.add_argument("--flow", default=None, help="flow checkpoint (default: the shipped one)")
    ap.add_argument("--device", default=None)
    args = ap.parse_args(argv)
    if args.remesh:
        return remesh_figure(args)
    v, f = load_mesh(assets.path(args.mesh), weld=False)
    grid = bdf_warp.encode(v, f, resolution=args.res)
    mesh = bdf_warp.decode(grid)
    dense = bdf_warp.decode_dc(grid)
    title = f"{args.mesh} @ {args.res}^3"
    render.render_roundtrip(v, f, grid, mesh, str(DOCS / "demo.png"), title=title, dense=dense)
    target = len(mesh.triangles) + 2 * len(mesh.quads)
    dv, df = evaluate.decimate(dense.vertices.cpu().numpy(), dense.triangles.cpu().numpy(), target)
    render.render_comparison(v, f, mesh, dv, df, str(DOCS / "compare.png"),
                             title=f"{title}: BDF decode vs dense DC + quadric decimation")
    for p in ("demo.png", "compare.png"):
        shrink_png(DOCS / p)
        print("wrote", DOCS / p)


def remesh_figure(args) -> None:
    """docs/remesh_val.png: dense input, remesh output and original for a few val meshes."""
    import torch

    from bdf_warp.meshpack import MeshPack
    from bdf_warp.models.remesh import remesh
    dev = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    pack, rows = MeshPack(args.remesh), []
    for i in args.remesh_meshes:
        v, f = pack.mesh(i)
        grid = bdf_warp.encode(torch.from_numpy(v).to(dev), torch.from_numpy(f).to(dev), resolution=args.res,
                               aabb=[[-0.5] * 3, [0.5] * 3])
        dense = bdf_warp.decode_dc(grid)
        out = remesh(dense.vertices, dense.triangles, resolution=args.res, device=dev, flow_checkpoint=args.flow)
        dv, df = dense.vertices.cpu().numpy(), dense.triangles.cpu().numpy()
        rows.append((pack.names[i].split("/")[-1][:28], (dv, df), out, (v, f)))
        print(f"{pack.names[i]}: {len(f)} faces, dense {len(df)}, remeshed {out.report['faces']}")
    path = DOCS / "remesh_val.png"
    render.render_remesh_rows(rows, str(path), title=f"remesh at {args.res}^3: dense DC input, output, original")
    shrink_png(path)
    print("wrote", path)


if __name__ == "__main__":
    main()
