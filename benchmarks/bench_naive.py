"""Wall time of the numpy reference encoder (bdf_warp._naive), the baseline of the encode benchmark.

    python -m benchmarks.bench_naive      # writes benchmarks/results/naive_reference_cpu.json

Split weights are skipped (split_rounds=0): the reference's brute-force point-triangle
distances are O(quads x faces), hours at 1024^3, and the other stages are what it checks.
"""
import json
import time

from bdf_warp import _naive
from bdf_warp.encoder import default_aabb
from benchmarks.common import MESHES, RESULTS, load_mesh

CASES = [("quat_spaceship_Bob.glb", 256), ("bunny10k_textured/bunny10k_textured.obj", 256),
         ("quat_spaceship_Bob.glb", 1024), ("bunny10k_textured/bunny10k_textured.obj", 1024),
         ("c3d_nefertiti.obj", 1024)]


def main():
    rows = {}
    for path, R in CASES:
        v, f = load_mesh(MESHES / path)
        t0 = time.perf_counter()
        g = _naive.encode_naive(v, f, R, default_aabb(v.min(0), v.max(0), R), split_rounds=0)
        rows[f"{path}@{R}"] = {"faces": len(f), "resolution": R, "seconds": time.perf_counter() - t0,
                               "voxels": int(len(g["coords"])), "split": "skipped (split_rounds=0)"}
        print(path, R, rows[f"{path}@{R}"]["seconds"], flush=True)
    out = {"what": __doc__.splitlines()[0], "command": "python -m benchmarks.bench_naive", "rows": rows}
    (RESULTS / "naive_reference_cpu.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
