"""Flood-fill SSSP on synthetic torus graphs against scipy's Dijkstra (issue 3's 300x target).

    python -m benchmarks.bench_sssp [--nodes 1000000 4000000] [--devices cpu cuda] [--out DIR]

Graph: a side x side periodic grid (degree 4, both directions), N/200 seeds at random nodes
(seed 0), node values f = a smooth field with bumps at the seeds, and the decoder's weights
w(u, v) = exp(alpha (f(v) - f(u))) with alpha = 100 ("bdf") or alpha = 1 on uniform noise
("uniform"). Warp is timed after one warm-up run (CUDA events; the CUDA graph is captured inside
every call, so capture cost is included); scipy runs once on this machine's CPU. Owners are
compared with scipy's (ties aside) and the distances' max relative error is reported.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from bdf_warp._naive_decode import flood_fill_naive

from .common import RESULTS, machine_info, time_call, write_results


def torus(side: int):
    """Undirected edges (E, 2) int64 of a side x side torus grid, each edge once."""
    idx = np.arange(side * side, dtype=np.int64).reshape(side, side)
    right = np.stack([idx.ravel(), np.roll(idx, -1, axis=1).ravel()], 1)
    down = np.stack([idx.ravel(), np.roll(idx, -1, axis=0).ravel()], 1)
    return np.concatenate([right, down])


def field(side: int, seeds: np.ndarray, mode: str, rng) -> tuple[np.ndarray, float]:
    if mode == "uniform":
        return rng.random(side * side).astype(np.float32), 1.0
    # distance (periodic) to the nearest seed on a coarse scale: peaks of 1 at the seeds,
    # like the BDF around a vertex; approximated by a blurred indicator
    f = np.zeros((side, side), np.float32)
    f.ravel()[seeds] = 1.0
    for _ in range(6):   # six box blurs ~ a Gaussian of a few nodes
        f = (f + np.roll(f, 1, 0) + np.roll(f, -1, 0) + np.roll(f, 1, 1) + np.roll(f, -1, 1)) / 5
    f = f / max(float(f.max()), 1e-12)
    return f.ravel().astype(np.float32), 100.0


def csr(n: int, edges: np.ndarray):
    u = np.concatenate([edges[:, 0], edges[:, 1]])
    v = np.concatenate([edges[:, 1], edges[:, 0]])
    order = np.lexsort((v, u))
    u, v = u[order], v[order]
    row = np.zeros(n + 1, np.int32)
    np.cumsum(np.bincount(u, minlength=n), out=row[1:])
    return row, v.astype(np.int32)


def bench(n_target: int, mode: str, devices, repeats: int) -> dict:
    import warp as wp
    from bdf_warp.kernels import sssp as K

    side = int(round(n_target ** 0.5))
    n = side * side
    rng = np.random.default_rng(0)
    seeds = np.sort(rng.choice(n, size=max(n // 200, 1), replace=False)).astype(np.int32)
    f, alpha = field(side, seeds, mode, rng)
    edges = torus(side)
    row, col = csr(n, edges)
    t0 = time.perf_counter()
    d_ref, o_ref = flood_fill_naive(n, edges, f, seeds, alpha)
    scipy_s = time.perf_counter() - t0
    out = dict(nodes=n, seeds=len(seeds), mode=mode, alpha=alpha, scipy_dijkstra_s=scipy_s, devices={})
    for d in devices:
        dev = torch.device(d)
        wd = "cpu" if d == "cpu" else "cuda:0"
        wrow, wcol = wp.array(row, device=wd), wp.array(col, device=wd)
        wf, wseeds = wp.array(f, device=wd), wp.array(seeds, device=wd)
        w = K.edge_weights(wrow, wcol, wf, n, len(col), alpha)

        def run():
            return K.flood_fill(wrow, wcol, w, wseeds, n, len(seeds))
        r = run()
        t = time_call(run, dev, repeats=repeats)
        dist = r["dist"].numpy()
        owner = r["owner"].numpy()
        rel = np.abs(dist - d_ref) / np.maximum(np.abs(d_ref), 1e-12)
        out["devices"][d] = dict(time=t, iterations=r["iterations"], relaxations_per_node=r["relaxations"] / n,
                                 graph=r["graph"], max_rel_dist_err=float(rel.max()),
                                 owners_equal_frac=float((owner == o_ref).mean()),
                                 speedup_vs_scipy=scipy_s / t["median_s"])
        print(f"torus {mode:7s} N={n:>9} {d:4s} {t['median_s'] * 1e3:9.2f} ms  scipy {scipy_s * 1e3:8.1f} ms "
              f"x{scipy_s / t['median_s']:.0f}  it={r['iterations']} relax/node={r['relaxations'] / n:.2f} "
              f"owners= {100 * (owner == o_ref).mean():.3f}% maxrel={rel.max():.1e}", flush=True)
    return out


def write_tables(rows: list, out: str, tag: str) -> list[str]:
    md = ["| graph | nodes | seeds | device | Warp ms | scipy ms | speedup | iterations | relax/node | owners = scipy |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        for d, x in r["devices"].items():
            md.append(f"| torus {r['mode']} | {r['nodes']} | {r['seeds']} | {d} | {x['time']['median_s'] * 1e3:.2f} | "
                      f"{r['scipy_dijkstra_s'] * 1e3:.0f} | {x['speedup_vs_scipy']:.0f}x | {x['iterations']} | "
                      f"{x['relaxations_per_node']:.2f} | {100 * x['owners_equal_frac']:.3f}% |")
    write_results(f"sssp_{tag}", dict(machine=machine_info(), rows=rows), "\n".join(md) + "\n", out)
    return md


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", nargs="+", type=int, default=[1_000_000, 4_000_000])
    ap.add_argument("--modes", nargs="+", default=["uniform", "bdf"], choices=["uniform", "bdf"])
    ap.add_argument("--devices", nargs="+", default=["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=str(RESULTS))
    a = ap.parse_args(argv)
    tag = "cuda" if any(d.startswith("cuda") for d in a.devices) else "cpu"
    rows = []
    for n in a.nodes:
        for m in a.modes:
            rows.append(bench(n, m, a.devices, a.repeats))
            md = write_tables(rows, a.out, tag)      # after every row: a timeout keeps what ran
    print("\n".join(md))


if __name__ == "__main__":
    main()
