"""Material round trip quality: textured mesh -> grid attributes -> decoded mesh with baked textures.

    python -m benchmarks.material_quality --res 256 512 --out benchmarks/results/materials/quality_cpu.md

For each textured mesh of ``../shared/meshes`` (INDEX.tsv's has_texture_uv), 30k surface points
are drawn (area-weighted, seeded) and the original material is evaluated there with the numpy
reference sampler. It is compared with (a) the grid: trilinear lookup of the voxel attributes at
the same points, and (b) the round trip: the decoded mesh's baked textures at the closest point
of the decoded mesh. Metrics: base-colour PSNR (dB, RGB in [0, 1]), mean CIE76 Delta E (sRGB ->
Lab), metallic and roughness MAE; times of material encode and texture bake.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import sys
import time

import numpy as np
import torch

SHARED = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "meshes")


def srgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    c = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
    m = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]])
    xyz = c @ m.T / np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > 216 / 24389, np.cbrt(xyz), (24389 / 27 * xyz + 16) / 116)
    return np.column_stack([116 * f[:, 1] - 16, 500 * (f[:, 0] - f[:, 1]), 200 * (f[:, 1] - f[:, 2])])


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a - b) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(1.0 / mse)


def surface_points(src, n: int, seed: int = 0):
    v = src.vertices.astype(np.float64)[src.faces]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    rng = np.random.default_rng(seed)
    f = rng.choice(len(area), n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    bary = np.column_stack([1 - s, s * (1 - r2), s * r2])
    return f, bary, np.einsum("pk,pkd->pd", bary, v[f])


def metrics(ref: np.ndarray, got: np.ndarray) -> dict:
    de = np.linalg.norm(srgb_to_lab(np.clip(ref[:, :3], 0, 1)) - srgb_to_lab(np.clip(got[:, :3], 0, 1)), axis=1)
    return {"psnr": psnr(ref[:, :3], got[:, :3]), "delta_e": float(de.mean()),
            "metallic_mae": float(np.abs(ref[:, 3] - got[:, 3]).mean()),
            "roughness_mae": float(np.abs(ref[:, 4] - got[:, 4]).mean())}


def baked_at(baked, points: np.ndarray, device: str = "cpu") -> np.ndarray:
    """Baked texture values (P, 6) at the closest points of the textured mesh."""
    from bdf_warp._naive_materials import bilinear
    from bdf_warp.materials import closest_surface
    tri, bary = closest_surface(baked.vertices, baked.faces, points, device)
    uv = np.einsum("pk,pkd->pd", bary, baked.uvs[baked.faces[tri]].astype(np.float64))
    base = bilinear(baked.base_color.astype(np.float64) / 255.0, uv, ("clamp", "clamp"))
    mr = bilinear(np.concatenate([baked.metallic_roughness, np.full(baked.metallic_roughness.shape[:2] + (1,), 255,
                                                                    np.uint8)], 2).astype(np.float64) / 255.0,
                  uv, ("clamp", "clamp"))
    return np.column_stack([base[:, :3], mr[:, 2], mr[:, 1], base[:, 3]])


def run(path: str, res: int, n_points: int, size: int, device: str, root: str = SHARED) -> dict:
    import bdf_warp
    from bdf_warp._naive_materials import attributes_at
    from bdf_warp.io import load_mesh
    from bdf_warp.materials import bake_textures, encode_materials, material_source
    src = material_source(path)
    v, f = load_mesh(path)
    grid = bdf_warp.encode(torch.from_numpy(v), torch.from_numpy(f), resolution=res, device=device)
    encode_materials(src, grid)           # warm-up (kernel load), then timed
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    t0 = time.perf_counter()
    grid.material = encode_materials(src, grid)
    sync()
    t_enc = time.perf_counter() - t0
    faces, bary, pts = surface_points(src, n_points)
    ref = attributes_at(src, faces, bary)
    on_grid = bdf_warp.material_at(grid, pts).cpu().numpy()
    mesh = bdf_warp.decode(grid)
    t0 = time.perf_counter()
    baked = bake_textures(mesh, grid, size=size)
    sync()
    t_bake = time.perf_counter() - t0
    rt = baked_at(baked, pts, device)
    row = {"mesh": os.path.relpath(path, root), "res": res, "voxels": len(grid), "faces_in": int(len(src.faces)),
           "faces_out": int(len(baked.faces)), "encode_materials_s": t_enc, "bake_s": t_bake,
           "texture": size, "coverage": baked.coverage, "filled": grid.report.get("material_filled"),
           "fallbacks": {k: v for k, v in src.report.items()}}
    row.update({f"grid_{k}": x for k, x in metrics(ref, on_grid).items()})
    row.update({f"roundtrip_{k}": x for k, x in metrics(ref, rt).items()})
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--res", type=int, nargs="+", default=[256, 512])
    ap.add_argument("--points", type=int, default=30000)
    ap.add_argument("--texture", type=int, default=1024)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--meshes", nargs="*", help="paths (default: the textured meshes of ../shared/meshes)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    paths = a.meshes
    if not paths:
        index = os.path.join(SHARED, "INDEX.tsv")
        if not os.path.exists(index):
            print(f"no {index}: pass --meshes", file=sys.stderr)
            return 2
        rows = list(csv.DictReader(open(index), delimiter="\t"))
        paths = [os.path.join(SHARED, r["file"]) for r in rows
                 if r["has_texture_uv"].startswith("texture") and not r["category"].startswith("bad")]
    # rows name meshes by their path under ../shared/meshes, or under the folder the given ones share
    absp = [os.path.abspath(p) for p in paths]
    shared = os.path.abspath(SHARED)
    root = shared if all(p.startswith(shared + os.sep) for p in absp) else os.path.commonpath(
        [os.path.dirname(p) for p in absp])
    out = []
    for res in a.res:
        for i, p in enumerate(paths):
            try:
                r = run(p, res, a.points, a.texture, a.device, root)
            except Exception as e:          # a failure is a row, not a silent gap
                import traceback
                at = traceback.extract_tb(e.__traceback__)[-1]
                r = {"mesh": os.path.relpath(p, root), "res": res,
                     "error": f"{type(e).__name__}: {e} ({os.path.basename(at.filename)}:{at.lineno})"}
            out.append(r)
            print(f"{res}^3 {i + 1}/{len(paths)} {r['mesh']}: " +
                  (f"grid {r['grid_psnr']:.2f} dB, round trip {r['roundtrip_psnr']:.2f} dB" if "error" not in r
                   else r["error"]), file=sys.stderr, flush=True)
    import warp
    meta = {"device": a.device if a.device == "cpu" else torch.cuda.get_device_name(0),
            "cpu": platform.processor() or platform.machine(), "torch": torch.__version__, "warp": warp.__version__,
            "points": a.points, "texture": a.texture}
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(os.path.splitext(a.out)[0] + ".json", "w") as fh:
        json.dump({"meta": meta, "rows": out}, fh, indent=1)
    lines = [f"# Material round trip ({meta['device']}, torch {meta['torch']}, warp {meta['warp']})", "",
             f"Base-colour PSNR (dB) and mean CIE76 Delta E at {a.points} surface points; grid = voxel attributes "
             f"(trilinear), round trip = decoded mesh with {a.texture}^2 baked textures (xatlas). "
             "Command: `python -m benchmarks.material_quality`.", "",
             "| mesh | res | voxels | grid PSNR | grid dE | round-trip PSNR | round-trip dE | metallic MAE | "
             "roughness MAE | faces in/out | encode | bake |", "|" + "---|" * 12]
    for r in out:
        if "error" in r:
            lines.append(f"| {r['mesh']} | {r['res']} | failed: {r['error']} |" + " |" * 9)
            continue
        lines.append(f"| {r['mesh']} | {r['res']} | {r['voxels']} | {r['grid_psnr']:.2f} | {r['grid_delta_e']:.2f} | "
                     f"{r['roundtrip_psnr']:.2f} | {r['roundtrip_delta_e']:.2f} | {r['roundtrip_metallic_mae']:.3f} | "
                     f"{r['roundtrip_roughness_mae']:.3f} | {r['faces_in']}/{r['faces_out']} | "
                     f"{r['encode_materials_s'] * 1e3:.0f} ms | {r['bake_s'] * 1e3:.0f} ms |")
    open(os.path.splitext(a.out)[0] + ".md", "w").write("\n".join(lines) + "\n")     # --out X.md or X.json: both
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
