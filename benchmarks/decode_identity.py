"""Decoded-mesh identity hashes: a refactor must leave every decoded mesh bit-identical.

    python -m benchmarks.decode_identity --write benchmarks/results/decode_identity_cpu.json
    python -m benchmarks.decode_identity --check benchmarks/results/decode_identity_cpu.json

Meshes: the bundled assets and 6 meshes of ``../shared/meshes`` (when present) at 512^3, CPU,
with the exact field and with Gaussian BDF noise (sigma 0.05, seed 0). The hash is SHA-256 over
the decoded vertices (float32), triangles and quads (int64) bytes. ``--check`` exits 1 and
names every mesh whose hash changed. ``--dump DIR`` also saves each decoded mesh; ``--moved DIR``
(with ``--check``) says, for a change meant to move vertices by rounding only, how far each
changed mesh's vertices moved against those saved meshes (in voxels) and whether its faces are the same.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys

import numpy as np
import torch

SHARED = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "meshes")
# six that the bundled assets do not already cover (those are the Fox, Bob, coin block and flag)
SHARED_SIX = ["c3d_cow.obj", "c3d_fandisk.obj", "khronos_Duck.glb", "quat_King.glb", "pyvista_ant.ply",
              "igl_camelhead.off"]
NOISE = 0.05


def mesh_hash(mesh) -> str:
    h = hashlib.sha256()
    h.update(mesh.vertices.detach().cpu().numpy().astype(np.float32).tobytes())
    h.update(mesh.triangles.detach().cpu().numpy().astype(np.int64).tobytes())
    h.update(mesh.quads.detach().cpu().numpy().astype(np.int64).tobytes())
    return h.hexdigest()


def sources(res: int) -> list[tuple[str, str]]:
    from bdf_warp import assets
    out = [(f"assets/{n}", assets.path(n)) for n in ("fox", "spaceship_bob", "block_coin", "flag")]
    out += [(f"shared/{n}", os.path.join(SHARED, n)) for n in SHARED_SIX if os.path.exists(os.path.join(SHARED, n))]
    return out


def compute(res: int, device: str = "cpu", encode_device: str = "cpu", dump: str | None = None) -> dict:
    """Hashes of the meshes decoded on ``device`` from grids encoded on ``encode_device`` (the CPU:
    one grid for both; a machine whose Warp has no CPU compiler encodes on CUDA, and the check then
    covers the encoder's half too)."""
    import bdf_warp
    from bdf_warp.evaluate import add_bdf_noise
    from bdf_warp.io import load_mesh
    result = {}
    for name, path in sources(res):
        v, f = load_mesh(path)
        grid = bdf_warp.encode(torch.from_numpy(v), torch.from_numpy(f), resolution=res, device=encode_device)
        for label, g in (("exact", grid), (f"noise{NOISE}", add_bdf_noise(grid, NOISE, seed=0))):
            m = bdf_warp.decode(g.to(device))
            if dump:
                os.makedirs(dump, exist_ok=True)
                np.savez(os.path.join(dump, _dump_name(f"{name}@{res}/{label}")), voxel=float(g.voxel_size.max()),
                         **{k: getattr(m, k).detach().cpu().numpy() for k in ("vertices", "triangles", "quads")})
            result[f"{name}@{res}/{label}"] = {"hash": mesh_hash(m), "vertices": int(len(m.vertices)),
                                               "triangles": int(len(m.triangles)), "quads": int(len(m.quads))}
            print(f"{name}@{res}/{label}: {result[f'{name}@{res}/{label}']['hash'][:16]}", file=sys.stderr, flush=True)
    return result


def _dump_name(key: str) -> str:
    return key.replace("/", "_").replace("@", "_") + ".npz"


def moved(key: str, before_dir: str, after_dir: str) -> str:
    """How far the vertices of mesh ``key`` moved from ``before_dir``'s dump to ``after_dir``'s."""
    a, b = (np.load(os.path.join(d, _dump_name(key))) for d in (before_dir, after_dir))
    same = all(a[k].shape == b[k].shape and np.array_equal(a[k], b[k]) for k in ("triangles", "quads"))
    if a["vertices"].shape != b["vertices"].shape:
        return f"{len(a['vertices'])} -> {len(b['vertices'])} vertices"
    d = np.linalg.norm(a["vertices"].astype(np.float64) - b["vertices"], axis=1) / float(a["voxel"])
    return (f"faces {'same' if same else 'DIFFER'}, {int((d > 0).sum())} of {len(d)} vertices moved, "
            f"max {d.max():.2e} voxels, median of those moved {np.median(d[d > 0]) if (d > 0).any() else 0:.2e}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--res", type=int, default=512)
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--write")
    g.add_argument("--check")
    ap.add_argument("--device", default="cpu", help="decode here (the grids are encoded on the CPU): "
                    "--device cuda --check the CPU file checks that CUDA decodes the same meshes")
    ap.add_argument("--encode-device", default="cpu", help="encode here (cuda where Warp has no CPU compiler)")
    ap.add_argument("--shared", help="the folder of ../shared/meshes' files (default: that folder)")
    ap.add_argument("--dump", help="save each decoded mesh here (npz)")
    ap.add_argument("--moved", help="with --check and --dump: the dump of the meshes the hashes were written from")
    a = ap.parse_args(argv)
    if a.moved and not (a.check and a.dump):
        ap.error("--moved needs --check and --dump")
    if a.shared:
        global SHARED
        SHARED = a.shared
    got = compute(a.res, a.device, a.encode_device, a.dump)
    if a.write:
        import warp
        with open(a.write, "w") as fh:
            json.dump({"device": a.device, "warp": warp.__version__, "torch": torch.__version__, "meshes": got}, fh,
                      indent=1)
        print(f"wrote {len(got)} hashes to {a.write}")
        return 0
    want = json.load(open(a.check))["meshes"]
    changed = [k for k in want if k in got and got[k]["hash"] != want[k]["hash"]]
    missing = [k for k in want if k not in got]
    for k in changed:
        print(f"CHANGED {k}: {want[k]} -> {got[k]}" + (f"; {moved(k, a.moved, a.dump)}" if a.moved else ""))
    for k in missing:
        print(f"not run (mesh absent here): {k}")
    print(f"{len(want) - len(changed) - len(missing)} identical, {len(changed)} changed, {len(missing)} not run")
    return 1 if changed else 0


if __name__ == "__main__":
    sys.exit(main())
