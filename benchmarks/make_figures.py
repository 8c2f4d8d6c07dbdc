"""The README's pictures: docs/demo.png (round trip, as `bdf-warp demo`) and docs/compare.png
(BDF decode vs the dense DC mesh decimated to the same face count).

    python -m benchmarks.make_figures [--mesh fox] [--res 512]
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
    args = ap.parse_args(argv)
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


if __name__ == "__main__":
    main()
