"""Evaluation over mesh folders: encode -> (noise) -> decode -> metrics, beside the dense DC mesh
and the dense-DC-then-decimate baseline. Markdown, CSV and JSON reports; a mesh that fails is a
row with its error, never the end of the run.

    bdf-warp eval ../shared/meshes --res 256 512 --noise 0 0.05 --baseline decimate --out report.md
"""
from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
import traceback
from pathlib import Path

import numpy as np
import torch

from .io import MESH_SUFFIXES
SUMMARY_KEYS = ("face_recall", "face_precision", "f@0.5v", "f@1v", "f@2v", "f@3v", "cd", "hd", "nc")


def find_meshes(sources) -> list[Path]:
    """Mesh files in the given files/folders (recursively), sorted."""
    out = []
    for s in sources:
        p = Path(s)
        if p.is_dir():
            out += sorted(q for q in p.rglob("*") if q.suffix.lower() in MESH_SUFFIXES)
        elif p.exists():
            out.append(p)
        else:
            raise FileNotFoundError(f"no such file or folder: {s}")
    return out


def load_normalized(path) -> tuple[np.ndarray, np.ndarray]:
    """Welded mesh, normalised by :func:`bdf_warp.normalize` (as preprocessing normalises):
    (vertices (V,3) float32, faces (F,3) int64)."""
    from .io import load_mesh
    return load_mesh(path, weld=True, normalize=True)


def add_bdf_noise(grid, sigma: float, seed: int = 0, clamp: bool = True):
    """Copy of ``grid`` with N(0, sigma) added to the BDF of intersected edges (CPU generator
    seeded ``seed``), clamped to [0, 1] unless ``clamp`` is False (benchmarks.eval_decode's
    convention, which leaves the decoder values above 1 to rank)."""
    if sigma <= 0:
        return grid
    g = torch.Generator(device="cpu").manual_seed(seed)
    noise = (torch.randn(grid.bdf.shape, generator=g) * sigma).to(grid.device)
    noisy = grid.bdf + noise
    if clamp:
        noisy = noisy.clamp(0.0, 1.0)
    bdf = torch.where(grid.intersected, noisy, torch.zeros_like(grid.bdf))
    from .grid import BDFGrid
    return BDFGrid(grid.coords, grid.dual, grid.intersected, bdf, grid.split, grid.resolution, grid.aabb,
                   dict(grid.report))


def drop_intersected(grid, share: float, seed: int = 0):
    """Copy of ``grid`` with a random ``share`` of its intersected flags cleared (and their BDF
    zeroed), the flags a model might miss; CPU generator seeded ``seed``. Returns the grid and
    the (K, 2) int64 (voxel row, axis) pairs dropped, on the CPU."""
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"share must be in [0, 1], got {share!r}")
    on = grid.intersected.nonzero().cpu()
    g = torch.Generator(device="cpu").manual_seed(seed)
    dropped = on[torch.randperm(len(on), generator=g)[:int(share * len(on))]]
    inter = grid.intersected.clone()
    idx = dropped.to(grid.device)
    inter[idx[:, 0], idx[:, 1]] = False
    bdf = torch.where(inter, grid.bdf, torch.zeros_like(grid.bdf))
    from .grid import BDFGrid
    return BDFGrid(grid.coords, grid.dual, inter, bdf, grid.split, grid.resolution, grid.aabb,
                   dict(grid.report)), dropped


def decimate(vertices: np.ndarray, triangles: np.ndarray, target_faces: int):
    """Quadric decimation (VTK through pyvista) of a triangle mesh to about ``target_faces``."""
    import pyvista as pv
    if len(triangles) <= target_faces or target_faces <= 0:
        return vertices, triangles
    cells = np.hstack([np.full((len(triangles), 1), 3), triangles]).ravel()
    mesh = pv.PolyData(vertices.astype(np.float64), cells)
    out = mesh.decimate(1.0 - target_faces / len(triangles))
    faces = out.faces.reshape(-1, 4)[:, 1:]
    return np.asarray(out.points, np.float32), np.asarray(faces, np.int64)


def _decimate_child(conn, vertices, triangles, target_faces):
    try:
        conn.send(("ok", decimate(vertices, triangles, target_faces)))
    except BaseException as e:  # reported to the parent, which records it in the row
        conn.send(("error", f"{type(e).__name__}: {e}"))
    conn.close()


def decimate_bounded(vertices: np.ndarray, triangles: np.ndarray, target_faces: int, timeout_s: float = 120.0):
    """``decimate`` in a child process that is stopped after ``timeout_s``.

    VTK 9.7's quadric decimation of a dense DC mesh full of non-manifold edges stalls: at 512^3
    tm_joined_tetrahedra's (1.34M triangles, target 7) took about 9 minutes, tm_soup's ran for
    over 10 minutes and 8 GB without finishing. The baseline must not stall a whole evaluation.
    Returns ``(vertices, triangles, None)`` or ``(None, None, reason)``.
    """
    import multiprocessing as mp
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_decimate_child, args=(child, vertices, triangles, target_faces), daemon=True)
    proc.start()
    child.close()
    try:
        if parent.poll(timeout_s):
            status, payload = parent.recv()
            proc.join(5)
            if status == "ok":
                return payload[0], payload[1], None
            return None, None, f"decimation failed: {payload}"
        return None, None, f"decimation stopped after {timeout_s:g} s"
    finally:
        if proc.is_alive():
            proc.kill()
            proc.join()
        parent.close()


def diagnose(vertices: np.ndarray, faces: np.ndarray, voxel: float, report: dict, device="cpu") -> str:
    """Why a mesh may fall short: sub-voxel and thin faces, faces lying on another part, vertices no
    grid edge reaches, crowded edges. ``device`` runs the part-proximity queries."""
    p = vertices[faces]
    longest = np.max(np.linalg.norm(p - p[:, [1, 2, 0]], axis=2), axis=1)
    small = float((longest < voxel).mean())
    # faces under 2 voxels wide: their vertices' regions meet along less than a voxel (23 meshes at
    # 512: recall 0.09 under 1 voxel, 0.53 at 1-2, 0.85 at 2-4; benchmarks/why_missed.py)
    from .metrics import min_altitudes
    thin = float((min_altitudes(vertices, faces) < 2.0 * voxel).mean())
    why = []
    if small > 0.01:
        why.append(f"{small:.0%} of faces smaller than a voxel")
    if thin > 0.01:
        why.append(f"{thin:.0%} of faces narrower than 2 voxels")
    # faces lying on another part: where both surfaces cross the same grid edges the grid holds
    # one of them (benchmarks/why_missed.py, the same test); 16 samples a face, ~10 s on the CPU
    # for a million faces
    from .metrics import coincident_share
    on_part = float((coincident_share(vertices, faces, 0.75 * voxel, device=device) >= 0.5).mean())
    if on_part > 0.01:
        why.append(f"{on_part:.0%} of faces within 0.75 voxel of another part")
    if report.get("lost_vertices"):
        why.append(f"{report['lost_vertices']} vertices > 1 voxel from any crossing")
    if report.get("shared_peaks"):
        why.append(f"{report['shared_peaks']} vertices share a peak edge")
    if report.get("multi_crossed_edges", 0) > 0.01 * max(report.get("edges", 1), 1):
        why.append(f"{report['multi_crossed_edges']} edges crossed by several faces (thin parts / self-intersections)")
    return "; ".join(why)


def evaluate_mesh(path, resolution: int, noise: float = 0.0, device=None, baseline: str | None = None,
                  seed: int = 0, n_points: int = 30000) -> dict:
    """One evaluation row (see module docstring). Raises on failure; :func:`run` catches."""
    return evaluate_group(path, resolution, (noise,), device, baseline, seed, n_points)[0]


def evaluate_group(path, resolution: int, noises=(0.0,), device=None, baseline: str | None = None,
                   seed: int = 0, n_points: int = 30000, baseline_timeout_s: float = 120.0) -> list[dict]:
    """Rows for one mesh and resolution, one per noise level: the mesh is encoded once and the
    dense-DC and decimation baselines (which do not depend on the BDF noise) are scored once."""
    import bdf_warp
    from . import metrics
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    v, f = load_normalized(path)
    vt, ft = torch.from_numpy(v).to(device), torch.from_numpy(f).to(device)
    t0 = time.perf_counter()
    grid = bdf_warp.encode(vt, ft, resolution=resolution)
    if device.type == "cuda":
        torch.cuda.synchronize()
    t_enc = time.perf_counter() - t0
    voxel = float(grid.voxel_size.max())
    dc = bdf_warp.decode_dc(grid)
    dcm = metrics.compare(v, f, dc.vertices, dc.triangles, None, voxel_size=voxel, n_points=n_points)
    base = {f"dc_{k}": dcm[k] for k in ("cd", "hd", "nc", "faces_out")}
    why = diagnose(v, f, voxel, grid.report, device=device)
    rows = []
    for noise in noises:
        noisy = add_bdf_noise(grid, noise, seed)
        t0 = time.perf_counter()
        mesh = bdf_warp.decode(noisy)
        if device.type == "cuda":
            torch.cuda.synchronize()
        t_dec = time.perf_counter() - t0
        row = {"mesh": str(path), "faces": int(len(f)), "resolution": resolution, "noise": noise,
               "device": str(device), "voxels": len(grid), "encode_ms": t_enc * 1e3, "decode_ms": t_dec * 1e3}
        row.update(metrics.compare(v, f, mesh.vertices, mesh.triangles, mesh.quads, voxel_size=voxel,
                                   n_points=n_points))
        row.update(base)
        if baseline == "decimate":
            # the decimated dense mesh gets the same face budget as the BDF result (quads count twice)
            target = len(mesh.triangles) + 2 * len(mesh.quads)
            key = ("dec", target)
            if key not in base:
                dv, df, failed = decimate_bounded(dc.vertices.cpu().numpy(), dc.triangles.cpu().numpy(),
                                                  max(target, 4), baseline_timeout_s)
                if failed:
                    base[key] = {"dec_note": failed}
                else:
                    dm = metrics.compare(v, f, dv, df, None, voxel_size=voxel, n_points=n_points)
                    base[key] = {f"dec_{k}": dm[k] for k in ("cd", "hd", "nc", "faces_out", "boundary_edges",
                                                             "nonmanifold_edges", "components", "inconsistent_edges",
                                                             "face_recall")}
            row.update(base[key])
        row["why"] = why
        row["lost_vertices"] = grid.report.get("lost_vertices", 0)
        rows.append({k: val for k, val in row.items() if not isinstance(k, tuple)})
    return rows


class Progress:
    """A small progress bar with ETA on stderr (no dependency)."""

    def __init__(self, total: int, label: str = "", stream=sys.stderr):
        self.total, self.label, self.stream, self.done, self.t0 = total, label, stream, 0, time.perf_counter()

    def step(self, note: str = "") -> None:
        self.done += 1
        el = time.perf_counter() - self.t0
        eta = el / self.done * (self.total - self.done)
        width = 28
        fill = int(width * self.done / max(self.total, 1))
        self.stream.write(f"\r{self.label} [{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} "
                          f"{el:5.0f}s eta {eta:5.0f}s {note[:40]:<40}")
        if self.done == self.total:
            self.stream.write("\n")
        self.stream.flush()


def run(sources, resolutions=(256,), noises=(0.0,), out: str | None = None, device=None,
        baseline: str | None = None, n_points: int = 30000, baseline_timeout_s: float = 120.0) -> list[dict]:
    """Evaluate every mesh x resolution x noise; write ``out`` (.md) plus .csv and .json beside it."""
    paths = find_meshes(sources)
    jobs = [(p, r) for p in paths for r in resolutions]
    bar = Progress(len(jobs), "eval")
    rows = []
    for p, r in jobs:
        try:
            rows += evaluate_group(p, r, tuple(noises), device, baseline, n_points=n_points,
                                   baseline_timeout_s=baseline_timeout_s)
        except Exception as e:  # a failing mesh is a row with its error, never the end of the run
            rows += [{"mesh": str(p), "resolution": r, "noise": s, "error": f"{type(e).__name__}: {e}"}
                     for s in noises]
            if os.environ.get("BDF_WARP_DEBUG"):
                traceback.print_exc()
        bar.step(f"{Path(p).name} @{r}")
        if out:
            write_reports(rows, out)   # after every mesh: an interrupted run keeps what it measured
    if out:
        write_reports(rows, out)
    return rows


def summarize(rows: list[dict]) -> list[dict]:
    """Mean of the summary metrics per (resolution, noise) over rows without errors."""
    groups = {}
    for r in rows:
        if "error" in r:
            continue
        groups.setdefault((r["resolution"], r["noise"]), []).append(r)
    out = []
    for (res, noise), rs in sorted(groups.items()):
        s = {"resolution": res, "noise": noise, "meshes": len(rs)}
        for k in SUMMARY_KEYS + ("dc_cd", "dec_cd", "dec_hd", "dec_nc", "dec_face_recall"):
            vals = [r[k] for r in rs if k in r and r[k] is not None and math.isfinite(r[k])]
            if vals:
                s[k] = float(np.mean(vals))
        out.append(s)
    return out


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def write_reports(rows: list[dict], out: str) -> None:
    base = os.path.splitext(out)[0]
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    summary = summarize(rows)
    with open(base + ".json", "w") as fh:
        json.dump({"rows": rows, "summary": summary}, fh, indent=1, default=float)
    keys = sorted({k for r in rows for k in r})
    with open(base + ".csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    cols = ["mesh", "faces", "resolution", "noise", "face_recall", "face_precision", "f@0.5v", "f@1v", "cd",
            "dc_cd", "hd", "nc", "dec_cd", "dec_hd", "dec_nc", "decode_ms", "why"]
    cols = [c for c in cols if any(c in r for r in rows)]
    lines = ["# bdf_warp evaluation", "", "## Summary (mean over meshes without errors)", ""]
    scols = ["resolution", "noise", "meshes"] + [k for k in SUMMARY_KEYS + ("dc_cd", "dec_cd", "dec_hd", "dec_nc")
                                                if any(k in s for s in summary)]
    lines += ["| " + " | ".join(scols) + " |", "|" + "---|" * len(scols)]
    lines += ["| " + " | ".join(_fmt(s.get(c, "")) for c in scols) + " |" for s in summary]
    lines += ["", "## Per mesh", "", "| " + " | ".join(cols) + " | error |", "|" + "---|" * (len(cols) + 1)]
    for r in rows:
        cells = [_fmt(os.path.relpath(r[c]) if c == "mesh" and c in r else r.get(c, "")) for c in cols]
        lines.append("| " + " | ".join(cells) + f" | {r.get('error', '')} |")
    with open(out, "w") as fh:
        fh.write("\n".join(lines) + "\n")
