"""Dataset preprocessing at scale: a folder of meshes -> one grid file per asset and resolution.

    bdf-warp preprocess SRC... -o OUT_DIR --res 512 [1024 ...]
    torchrun --nproc-per-node 8 -m bdf_warp.cli preprocess SRC... -o OUT_DIR --res 512

Each mesh is read with trimesh (scenes merged), welded by position, normalised with
:func:`bdf_warp.normalize` and encoded with TRELLIS.2's aabb ``[[-0.5]*3, [0.5]*3]``.

Pipeline (one process): a thread pool parses and normalises meshes ahead of the encoder, the
encoder runs on the main thread (on the GPU when there is one) and a small writer pool
compresses and writes the files, so the device does not wait for file parsing or zlib.

Output layout of ``OUT_DIR``::

    r{R}/{id[:2]}/{asset_id}.npz   one file per asset and resolution (see below)
    manifest.jsonl                 one line per asset and resolution (status ok or failed)
    failures.jsonl                 the failed lines, each with its stage and reason
    summary.json                   counts and throughput of the last run

A grid file is a ``BDFGrid.save`` file (readable with ``BDFGrid.load``: all grid fields,
resolution, aabb, the encode report) with these entries added:

    norm_centre      (3,) float32   bounding-box centre of the welded source mesh
    norm_scale       ()   float64   ``0.99999 / max extent``: ``normalize(v) = (v - centre) * scale``
    asset            ()   str       the asset key (path relative to its source folder)
    source_faces     ()   int64     faces of the source mesh
    source_vertices  ()   int64     vertices after welding by position

The file holds nothing that depends on the run (no paths, no times), so for the same input the
bytes are identical however the work is sharded. All writes are atomic (temp file + rename), an
interrupted run leaves no partial file under a final name, and a re-run skips what is done.

Ids are deterministic: ``asset_id = sha1(asset key)[:16]`` and ``id = f"{asset_id}-r{R}"``.
With ``torchrun`` (``WORLD_SIZE > 1``) every rank takes ``assets[rank::world_size]`` of the
sorted asset list (and, on CUDA, GPU ``LOCAL_RANK``); rank 0 merges the manifests after a barrier.
"""
from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import shutil
import sys
import tempfile
import threading
import time
import zipfile
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np

from .grid import new_file_mode, write_npz_members
from .io import MESH_SUFFIXES, LoadError, load_mesh  # noqa: F401  (load_mesh re-exported)

#: TRELLIS.2's aabb: normalised meshes live in [-0.5, 0.5]^3.
TRELLIS_AABB = ((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5))
MANIFEST = "manifest.jsonl"
FAILURES = "failures.jsonl"
SUMMARY = "summary.json"
_TMP_DIR = ".tmp"            # per-rank scratch, removed at the end of a run
_RUN_DIR = ".run"            # per-rank records of the current run, merged by rank 0
#: Barrier timeout: ranks can finish their shards hours apart on a big dataset.
BARRIER_TIMEOUT = datetime.timedelta(hours=24)


def default_workers() -> int:
    """Loader threads by default: the CPU count, at most 8."""
    return max(1, min(8, os.cpu_count() or 1))


class SourceError(ValueError):
    """A source path does not exist, is not a mesh file, or holds no mesh files."""


@dataclass(frozen=True)
class Asset:
    """One mesh file to preprocess.

    Attributes:
        key: str. The path relative to the source folder (POSIX separators; the file name for
            a source that is a file). Unique in a run; the ids are hashes of it.
        path: str. Absolute path of the file.
    """

    key: str
    path: str

    @property
    def asset_id(self) -> str:
        """16 hex digits: ``sha1(key)[:16]``."""
        return hashlib.sha1(self.key.encode("utf-8")).hexdigest()[:16]

    def item_id(self, resolution: int) -> str:
        """Id of this asset at one resolution: ``f"{asset_id}-r{resolution}"``."""
        return f"{self.asset_id}-r{int(resolution)}"

    def relpath(self, resolution: int) -> str:
        """Grid file path relative to the output folder: ``r{R}/{id[:2]}/{asset_id}.npz``."""
        a = self.asset_id
        return f"r{int(resolution)}/{a[:2]}/{a}.npz"


# -- discovery ---------------------------------------------------------------------------------
def _as_path_list(sources: Any, name: str = "sources") -> list[str]:
    if isinstance(sources, (str, os.PathLike)):
        sources = [sources]
    if not isinstance(sources, Iterable):
        raise TypeError(f"{name} must be a path or a list of paths, got {type(sources).__name__}")
    out = []
    for i, s in enumerate(sources):
        if not isinstance(s, (str, os.PathLike)):
            raise TypeError(f"{name}[{i}] must be a path (str or os.PathLike), got {type(s).__name__}")
        out.append(os.fspath(s))
    if not out:
        raise ValueError(f"{name} is empty: give at least one mesh file or folder")
    return out


def is_mesh_file(path: str) -> bool:
    """True when ``path`` ends with a mesh suffix trimesh reads (``MESH_SUFFIXES``, any case)."""
    return path.lower().endswith(MESH_SUFFIXES)


def discover(sources: Any) -> list[Asset]:
    """The sorted list of mesh files under ``sources``.

    Args:
        sources: a path or a list of paths: mesh files, or folders searched recursively for
            ``MESH_SUFFIXES`` (hidden folders, whose names start with ".", are skipped).

    Returns:
        list[Asset] sorted by key. A folder's files get keys relative to that folder; a file
        given directly gets its file name as key.

    Raises:
        TypeError: ``sources`` is not a path or a list of paths.
        SourceError (a ValueError): a path does not exist, a file given directly is not a mesh
            file, a folder holds no mesh files, or two files get the same key.
    """
    found: dict[str, str] = {}
    for src in _as_path_list(sources):
        if os.path.isdir(src):
            n_before = len(found)
            root = os.path.abspath(src)
            for dirpath, dirnames, filenames in os.walk(root):
                dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
                for fn in sorted(filenames):
                    if fn.startswith(".") or not is_mesh_file(fn):
                        continue
                    full = os.path.join(dirpath, fn)
                    key = os.path.relpath(full, root).replace(os.sep, "/")
                    _add(found, key, full)
            if len(found) == n_before:
                raise SourceError(f"no mesh files ({', '.join(MESH_SUFFIXES)}) under {src}")
        elif os.path.isfile(src):
            if not is_mesh_file(src):
                raise SourceError(f"unsupported format {os.path.splitext(src)[1]!r} for {src}; "
                                  f"use one of {', '.join(MESH_SUFFIXES)}")
            _add(found, os.path.basename(src), os.path.abspath(src))
        else:
            raise SourceError(f"no such file or folder: {src}")
    return [Asset(k, found[k]) for k in sorted(found)]


def _add(found: dict, key: str, path: str) -> None:
    if key in found and found[key] != path:
        raise SourceError(f"two sources give the asset key {key!r}: {found[key]} and {path}; "
                          f"ids are hashes of the keys, so pass folders whose relative paths differ")
    found[key] = path


# -- loading -----------------------------------------------------------------------------------
@dataclass
class LoadedMesh:
    """A mesh ready to encode (output of the loader threads).

    Attributes:
        vertices: ndarray (V, 3) float32, normalised into ``[-0.5, 0.5]^3``.
        faces: ndarray (F, 3) int64.
        centre: ndarray (3,) float32. Bounding-box centre before normalisation.
        scale: float. ``0.99999 / max extent``.
        seconds: float. Time spent reading and normalising.
    """

    vertices: np.ndarray
    faces: np.ndarray
    centre: np.ndarray
    scale: float
    seconds: float


def load_normalized(path: str) -> LoadedMesh:
    """:func:`load_mesh`, then :func:`bdf_warp.normalize` (TRELLIS.2's normalisation)."""
    from .encoder import normalize
    t0 = time.perf_counter()
    v, f = load_mesh(path)
    lo, hi = v.min(axis=0), v.max(axis=0)
    extent = float((hi - lo).max())
    if extent == 0.0:
        raise LoadError("degenerate", f"{path}: the bounding box has zero extent")
    centre = ((lo + hi) / np.float32(2)).astype(np.float32)
    vn = normalize(v)       # the same as load_mesh(path, normalize=True); centre/scale kept for the manifest
    return LoadedMesh(vn, f, centre, 0.99999 / extent, time.perf_counter() - t0)


# -- small helpers -----------------------------------------------------------------------------
def _check_resolutions(resolutions: Any) -> list[int]:
    from .validate import MAX_RESOLUTION, MIN_RESOLUTION
    if isinstance(resolutions, (int, np.integer)) and not isinstance(resolutions, bool):
        resolutions = [resolutions]
    if not isinstance(resolutions, Iterable) or isinstance(resolutions, (str, bytes)):
        raise TypeError(f"resolutions must be an int or a list of ints, got {type(resolutions).__name__}")
    out = []
    for i, r in enumerate(resolutions):
        if isinstance(r, bool) or not isinstance(r, (int, np.integer)):
            raise TypeError(f"resolutions[{i}] must be an int, got {type(r).__name__} {r!r}")
        if not MIN_RESOLUTION <= int(r) <= MAX_RESOLUTION:
            raise ValueError(f"resolutions[{i}] = {int(r)} is outside [{MIN_RESOLUTION}, {MAX_RESOLUTION}]")
        out.append(int(r))
    if not out:
        raise ValueError("resolutions is empty: give at least one resolution, e.g. [512]")
    return sorted(set(out))


def _atomic_write_text(path: str, text: str) -> None:
    """Write ``text`` to ``path`` through a temp file in the same folder and a rename."""
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".", suffix=".part", dir=folder)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, new_file_mode())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _jsonl(records: Iterable[dict]) -> str:
    return "".join(json.dumps(r, sort_keys=True) + "\n" for r in records)


def read_manifest(path: str) -> list[dict]:
    """Records of a ``manifest.jsonl`` (or any JSONL file); blank and torn lines are skipped.

    Each record has: id (str), asset (str key), source (str path), resolution (int), status
    ("ok" or "failed"), file (str, relative to the manifest's folder; ok records), faces,
    vertices, voxels (int; ok records), seconds (float: encode_seconds + write_seconds; the
    write runs in a writer thread, overlapped with the next encode), load_seconds (float, in a
    loader thread), and for failures stage ("load", "encode" or "write") and reason (str).
    """
    out = []
    if not os.path.exists(path):
        return out
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:      # a torn last line of an interrupted run
                continue
            if isinstance(rec, dict) and "id" in rec:
                out.append(rec)
    return out


def _write_grid(grid, final: str, scratch: str, extra: dict) -> None:
    """``grid.save`` into ``scratch``, append the ``extra`` arrays, rename onto ``final``."""
    tmp = os.path.join(scratch, os.path.basename(final))
    try:
        grid.save(tmp)
        with zipfile.ZipFile(tmp, "a") as z:
            write_npz_members(z, extra)
        os.makedirs(os.path.dirname(final), exist_ok=True)
        os.replace(tmp, final)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _record_from_file(asset: Asset, resolution: int, out_dir: str) -> dict:
    """Manifest record of a grid file written by an earlier run whose record was lost."""
    rel = asset.relpath(resolution)
    rec = {"id": asset.item_id(resolution), "asset": asset.key, "source": asset.path,
           "resolution": resolution, "status": "ok", "file": rel, "seconds": None, "load_seconds": None}
    try:
        with np.load(os.path.join(out_dir, rel), allow_pickle=False) as z:
            report = dict(zip((str(k) for k in z["report_keys"]), (float(x) for x in z["report_values"])))
            rec["faces"] = int(z["source_faces"]) if "source_faces" in z else int(report.get("faces", 0))
            rec["vertices"] = int(z["source_vertices"]) if "source_vertices" in z else None
            rec["voxels"] = int(report.get("voxels", z["coords"].shape[0]))
    except Exception:   # unreadable old file: re-encode it
        return {}
    return rec


class _Progress:
    """A one-line progress bar with rate and ETA on stderr (a new line every 10 s if not a tty).

    Counts assets; the ok/failed/skipped grid counts are read from ``counts``.
    """

    def __init__(self, total: int, enabled: bool, counts: dict, prefix: str = "", stream=None):
        self.total, self.enabled, self.prefix, self.counts = total, enabled, prefix, counts
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.done = self.skipped_assets = 0
        self.t0 = time.perf_counter()
        self._last = 0.0

    def update(self, assets: int = 1, skipped_assets: int = 0) -> None:
        self.done += assets
        self.skipped_assets += skipped_assets
        self._draw(final=False)

    def close(self) -> None:
        self._draw(final=True)

    def _draw(self, final: bool) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not final and now - self._last < (0.2 if self.tty else 10.0):
            return
        self._last = now
        elapsed = now - self.t0
        frac = self.done / self.total if self.total else 1.0
        width = 24
        fill = int(round(frac * width))
        bar = "#" * fill + "-" * (width - fill)
        worked = self.done - self.skipped_assets          # the rate and ETA ignore skipped assets
        rate = worked / elapsed if elapsed > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        eta_s = "--:--" if eta != eta else _hms(eta)
        line = (f"{self.prefix}{self.done}/{self.total} [{bar}] {100 * frac:3.0f}% {rate:.2f} mesh/s "
                f"elapsed {_hms(elapsed)} ETA {eta_s} | grids ok {self.counts['ok']} "
                f"failed {self.counts['failed']} skipped {self.counts['skipped']}")
        if self.tty:
            self.stream.write("\r" + line + ("\n" if final else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


# -- distributed -------------------------------------------------------------------------------
def dist_env() -> tuple[int, int, int]:
    """``(rank, world_size, local_rank)`` from torchrun's ``RANK``/``WORLD_SIZE``/``LOCAL_RANK``
    (or an initialised ``torch.distributed`` process group); ``(0, 1, 0)`` otherwise."""
    import torch.distributed as dist
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0))
    try:
        return (int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)),
                int(os.environ.get("LOCAL_RANK", 0)))
    except ValueError as e:
        raise ValueError(f"RANK/WORLD_SIZE/LOCAL_RANK must be integers: {e}") from e


def _resolve_device(device: Any, world: int, local_rank: int):
    import torch
    if device is None or device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if not isinstance(device, (str, torch.device)):
        raise TypeError(f"device must be None, 'auto', a str or a torch.device, got {type(device).__name__}")
    device = torch.device(device)
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be cpu or cuda, got {device}")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {device} was asked for but torch sees no CUDA device")
        if device.index is None:
            index = local_rank if world > 1 else torch.cuda.current_device()
            if index >= torch.cuda.device_count():
                raise ValueError(f"LOCAL_RANK {local_rank} but only {torch.cuda.device_count()} GPUs are visible")
            device = torch.device("cuda", index)
        if world > 1:                     # one GPU per rank: make it the rank's current device
            torch.cuda.set_device(device)
    return device


class _Dist:
    """The process group for one run: joined (or created) when ``WORLD_SIZE > 1``."""

    def __init__(self, use: bool | None, device):
        import torch.distributed as dist
        self.dist = dist
        self.rank, self.world, self.local_rank = dist_env() if use is not False else (0, 1, 0)
        self.created = False
        self.device = device
        if self.world > 1 and not dist.is_initialized():
            if not dist.is_available():
                raise ValueError("WORLD_SIZE > 1 but torch.distributed is not available in this torch build")
            backend = "nccl" if device.type == "cuda" else "gloo"
            dist.init_process_group(backend=backend, timeout=BARRIER_TIMEOUT)
            self.created = True
        if self.world > 1:
            self.rank, self.world = dist.get_rank(), dist.get_world_size()

    def barrier(self) -> None:
        if self.world <= 1:
            return
        if self.dist.get_backend() == "nccl":
            self.dist.barrier(device_ids=[self.device.index or 0])
        else:
            self.dist.barrier()

    def close(self) -> None:
        if self.created:
            self.dist.destroy_process_group()


# -- the run -----------------------------------------------------------------------------------
def preprocess(sources: Any, out_dir: str | os.PathLike, resolutions: Any = 512, device: Any = None,
               workers: int | None = None, *, overwrite: bool = False, retry_failed: bool = True,
               progress: bool = True, prefetch: int | None = None, writers: int | None = None,
               distributed: bool | None = None, method: str = "scan") -> dict:
    """Encode every mesh under ``sources`` at every resolution into ``out_dir``.

    Args:
        sources: a path or a list of paths: mesh files (``MESH_SUFFIXES``) or folders searched
            recursively (see :func:`discover`).
        out_dir: output folder (created). Layout and file contents: see the module docstring.
        resolutions: int or list of ints R in [2, 1048575]; each asset is loaded once and
            encoded at each R.
        device: None/"auto" (CUDA when present, else the CPU), "cpu", "cuda" or "cuda:N".
            Under torchrun, "cuda" means GPU ``LOCAL_RANK``.
        workers: loader threads (trimesh parsing, welding, normalisation) that run ahead of the
            encoder; default ``min(8, cpu_count)``.
        overwrite: re-encode assets whose grid files exist (default: skip them: resume).
        retry_failed: try assets that failed in an earlier run again (default True).
        progress: draw a progress bar with rate and ETA on stderr (rank 0 only).
        prefetch: meshes loaded ahead of the encoder at most (bounds memory); default 2*workers.
        writers: threads that compress (zlib level 1) and write grid files; default the loader
            count. zlib releases the GIL, and on a GPU the writers, not the encoder, set the pace.
        distributed: None (use torchrun's env when ``WORLD_SIZE > 1``), False (ignore it).
        method: encoder intersection method, ``"scan"`` or ``"bvh"`` (same grids).

    Returns:
        dict, the summary (also written to ``summary.json`` by rank 0): ok, failed, skipped
        (grid counts of this run over all ranks), assets, grids, seconds (wall time, merge
        included), meshes_per_second (assets loaded and encoded this run, ok or failed, per
        second), grids_per_second (ok grids per second), stage_seconds (load/encode/write
        seconds summed over the ok grids: load and write run in threads, overlapped with the
        encoder, so they say which stage bounds the run), world_size, device, resolutions,
        out_dir, manifest, failures (paths). On ranks > 0 the counts are the rank's own.

    Raises:
        TypeError / ValueError: bad arguments (SourceError for missing or unsupported sources).
        Failures of single meshes are *not* raised: they are recorded and the run goes on.
    """
    t_start = time.perf_counter()
    assets = discover(sources)
    res_list = _check_resolutions(resolutions)
    if not isinstance(out_dir, (str, os.PathLike)):
        raise TypeError(f"out_dir must be a path, got {type(out_dir).__name__}")
    out_dir = os.path.abspath(os.fspath(out_dir))
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise ValueError(f"out_dir {out_dir} exists and is not a folder")
    workers = default_workers() if workers is None else workers
    writers = default_workers() if writers is None else writers
    for name, val, lo in (("workers", workers, 1), ("writers", writers, 1)):
        if isinstance(val, bool) or not isinstance(val, int):
            raise TypeError(f"{name} must be an int, got {type(val).__name__}")
        if val < lo:
            raise ValueError(f"{name} must be >= {lo}, got {val}")
    prefetch = 2 * workers if prefetch is None else prefetch
    if isinstance(prefetch, bool) or not isinstance(prefetch, int) or prefetch < 1:
        raise ValueError(f"prefetch must be a positive int, got {prefetch!r}")
    if method not in ("scan", "bvh"):
        raise ValueError(f"method must be 'scan' or 'bvh', got {method!r}")
    if distributed not in (None, True, False):
        raise TypeError(f"distributed must be None, True or False, got {distributed!r}")

    _rank, world_env, local_rank = dist_env() if distributed is not False else (0, 1, 0)
    if distributed is True and world_env <= 1:
        raise ValueError("distributed=True but WORLD_SIZE is not > 1 (launch with torchrun)")
    device = _resolve_device(device, world_env, local_rank)
    os.makedirs(out_dir, exist_ok=True)
    pg = _Dist(distributed, device)
    try:
        rank_summary = _run_shard(assets, res_list, out_dir, device, pg, workers, prefetch, writers,
                                  overwrite, retry_failed, progress, method)
        pg.barrier()                                   # every rank's records are on disk
        if pg.rank == 0:
            summary = _merge(out_dir, assets, res_list, pg.world, t_start, device)
        else:
            summary = rank_summary
        pg.barrier()                                   # the merged manifest is visible to all
    finally:
        pg.close()
    return summary


def _run_shard(assets, res_list, out_dir, device, pg, workers, prefetch, writers, overwrite,
               retry_failed, progress, method) -> dict:
    """Preprocess this rank's shard; records go to ``.run/rank{r}.jsonl``."""
    import torch

    from .encoder import InsufficientMemoryError, encode

    mine = assets[pg.rank::pg.world]
    prior = {r["id"]: r for r in read_manifest(os.path.join(out_dir, MANIFEST))}
    scratch = os.path.join(out_dir, _TMP_DIR, f"rank{pg.rank}")
    shutil.rmtree(scratch, ignore_errors=True)
    os.makedirs(scratch)
    run_dir = os.path.join(out_dir, _RUN_DIR)
    os.makedirs(run_dir, exist_ok=True)
    log = open(os.path.join(run_dir, f"rank{pg.rank}.jsonl"), "w", encoding="utf-8")
    log_lock = threading.Lock()
    counts = {"ok": 0, "failed": 0, "skipped": 0, "processed_assets": 0}

    def emit(rec: dict, outcome: str) -> None:
        with log_lock:
            log.write(json.dumps({**rec, "_run": outcome}, sort_keys=True) + "\n")
            log.flush()
            counts[outcome] += 1

    # what is left to do: an asset is skipped when all its grid files exist
    todo = []
    for a in mine:
        pending = []
        for R in res_list:
            final = os.path.join(out_dir, a.relpath(R))
            rec = None
            if not overwrite and os.path.exists(final):
                rec = prior.get(a.item_id(R))
                if rec is None or rec.get("status") != "ok":
                    rec = _record_from_file(a, R, out_dir) or None
            elif not overwrite and not retry_failed and prior.get(a.item_id(R), {}).get("status") == "failed":
                rec = prior[a.item_id(R)]
            if rec is None:
                pending.append(R)
            else:
                emit(rec, "skipped")
        if pending:
            todo.append((a, pending))

    bar = _Progress(len(mine), progress and pg.rank == 0, counts,
                    prefix=f"[rank 0/{pg.world}] " if pg.world > 1 else "")
    bar.update(assets=len(mine) - len(todo), skipped_assets=len(mine) - len(todo))

    def base(a: Asset, R: int) -> dict:
        return {"id": a.item_id(R), "asset": a.key, "source": a.path, "resolution": R}

    def fail(a: Asset, R: int, stage: str, err: BaseException, load_s=None) -> None:
        reason = str(err) if isinstance(err, LoadError) else _reason(err)
        emit({**base(a, R), "status": "failed", "stage": stage, "reason": reason,
              "seconds": None, "load_seconds": load_s}, "failed")

    def write_job(grid, a: Asset, R: int, mesh: LoadedMesh, enc_s: float) -> bool:
        t0 = time.perf_counter()
        final = os.path.join(out_dir, a.relpath(R))
        try:
            _write_grid(grid, final, scratch, {
                "norm_centre": mesh.centre.astype(np.float32),
                "norm_scale": np.float64(mesh.scale),
                "asset": np.array(a.key),
                "source_faces": np.int64(mesh.faces.shape[0]),
                "source_vertices": np.int64(mesh.vertices.shape[0])})
        except Exception as e:
            fail(a, R, "write", e, mesh.seconds)
            return False
        write_s = time.perf_counter() - t0
        emit({**base(a, R), "status": "ok", "file": a.relpath(R), "faces": int(mesh.faces.shape[0]),
              "vertices": int(mesh.vertices.shape[0]), "voxels": len(grid),
              "seconds": round(enc_s + write_s, 6), "encode_seconds": round(enc_s, 6),
              "write_seconds": round(write_s, 6), "load_seconds": round(mesh.seconds, 6)}, "ok")
        return True

    loaders = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="bdf-load")
    writer_pool = ThreadPoolExecutor(max_workers=writers, thread_name_prefix="bdf-write")
    loads: deque[tuple[Asset, list[int], Future]] = deque()
    writes: deque[Future] = deque()
    it = iter(todo)

    def refill() -> None:
        while len(loads) < prefetch:
            try:
                a, pending = next(it)
            except StopIteration:
                return
            loads.append((a, pending, loaders.submit(load_normalized, a.path)))

    try:
        refill()
        while loads:
            a, pending, fut = loads.popleft()
            refill()
            try:
                mesh = fut.result()
            except Exception as e:
                for R in pending:
                    fail(a, R, "load", e)
                counts["processed_assets"] += 1
                bar.update()
                continue
            v_dev = torch.from_numpy(mesh.vertices).to(device)
            f_dev = torch.from_numpy(mesh.faces).to(device)
            for R in pending:
                t0 = time.perf_counter()
                try:
                    grid = encode(v_dev, f_dev, resolution=R, aabb=[list(TRELLIS_AABB[0]), list(TRELLIS_AABB[1])],
                                  device=device, method=method)
                    grid = grid.to("cpu")      # device sync; the writer threads only touch host memory
                except InsufficientMemoryError as e:
                    fail(a, R, "encode", LoadError("too large", str(e)), mesh.seconds)
                    continue
                except Exception as e:        # a bad mesh must not stop the run
                    if device.type == "cuda" and isinstance(e, torch.cuda.OutOfMemoryError):
                        torch.cuda.empty_cache()
                    fail(a, R, "encode", e, mesh.seconds)
                    continue
                enc_s = time.perf_counter() - t0
                writes.append(writer_pool.submit(write_job, grid, a, R, mesh, enc_s))
                while len(writes) > 2 * writers:          # bound the grids waiting in memory
                    writes.popleft().result()
            while writes and writes[0].done():
                writes.popleft().result()
            counts["processed_assets"] += 1
            bar.update()
        while writes:
            writes.popleft().result()
    finally:
        for f in list(loads):
            f[2].cancel()
        loaders.shutdown(wait=True, cancel_futures=True)
        writer_pool.shutdown(wait=True)
        log.close()
        shutil.rmtree(scratch, ignore_errors=True)
    bar.close()
    return {"ok": counts["ok"], "failed": counts["failed"], "skipped": counts["skipped"],
            "processed_assets": counts["processed_assets"], "assets": len(mine),
            "grids": len(mine) * len(res_list), "rank": pg.rank, "world_size": pg.world,
            "device": str(device), "resolutions": res_list, "out_dir": out_dir}


def _reason(err: BaseException) -> str:
    from .encoder import InsufficientMemoryError
    if isinstance(err, InsufficientMemoryError):
        return f"too large: {err}"
    if isinstance(err, (ValueError, TypeError)):
        return f"invalid mesh: {err}"
    if type(err).__name__ == "OutOfMemoryError":
        return f"out of memory: {err}"
    return f"{type(err).__name__}: {err}"


def _merge(out_dir, assets, res_list, world, t_start, device) -> dict:
    """Rank 0: fold the ranks' run records into manifest.jsonl, failures.jsonl, summary.json."""
    records = {r["id"]: r for r in read_manifest(os.path.join(out_dir, MANIFEST))}
    totals = {"ok": 0, "failed": 0, "skipped": 0}
    processed = set()            # assets loaded (and encoded, or failed) by this run
    stage = {"load_seconds": 0.0, "encode_seconds": 0.0, "write_seconds": 0.0}   # summed over ok grids
    run_dir = os.path.join(out_dir, _RUN_DIR)
    for r in range(world):
        for rec in read_manifest(os.path.join(run_dir, f"rank{r}.jsonl")):
            outcome = rec.pop("_run", "ok")
            totals[outcome] = totals.get(outcome, 0) + 1
            if outcome != "skipped":
                processed.add(rec.get("asset"))
            if outcome == "ok":
                for k in stage:
                    stage[k] += float(rec.get(k) or 0.0)
            records[rec["id"]] = rec
    # ok records must point at an existing file; records of other runs (other sources or
    # resolutions) are kept
    merged = [r for r in records.values()
              if r.get("status") != "ok" or os.path.exists(os.path.join(out_dir, str(r.get("file", ""))))]
    merged.sort(key=lambda r: (str(r.get("asset")), int(r.get("resolution", 0)), r["id"]))
    failures = [{k: r.get(k) for k in ("id", "asset", "source", "resolution", "stage", "reason")}
                for r in merged if r.get("status") == "failed"]
    _atomic_write_text(os.path.join(out_dir, MANIFEST), _jsonl(merged))
    _atomic_write_text(os.path.join(out_dir, FAILURES), _jsonl(failures))
    shutil.rmtree(run_dir, ignore_errors=True)
    shutil.rmtree(os.path.join(out_dir, _TMP_DIR), ignore_errors=True)
    seconds = time.perf_counter() - t_start
    summary = {"ok": totals["ok"], "failed": totals["failed"], "skipped": totals["skipped"],
               "assets": len(assets), "grids": len(assets) * len(res_list),
               "processed_assets": len(processed), "seconds": round(seconds, 3),
               "meshes_per_second": round(len(processed) / seconds, 4) if seconds > 0 else None,
               "grids_per_second": round(totals["ok"] / seconds, 4) if seconds > 0 else None,
               "stage_seconds": {k[:-8]: round(v, 3) for k, v in stage.items()},
               "world_size": world, "device": str(device), "resolutions": res_list, "out_dir": out_dir,
               "manifest": os.path.join(out_dir, MANIFEST), "failures": os.path.join(out_dir, FAILURES)}
    _atomic_write_text(os.path.join(out_dir, SUMMARY), json.dumps(summary, indent=2, sort_keys=True) + "\n")
    return summary


# -- command line ------------------------------------------------------------------------------
_EPILOG = """\
output (OUT_DIR):
  r{R}/{id[:2]}/{asset_id}.npz  one grid per asset and resolution (BDFGrid.load reads it)
  manifest.jsonl               one line per asset and resolution: id, asset, source, resolution,
                               status (ok/failed), faces, vertices, voxels, seconds, file
  failures.jsonl               failed lines with stage (load/encode/write) and reason
  summary.json                 ok/failed/skipped counts and throughput of the last run

Re-running the same command resumes: finished assets are skipped, failed ones retried.

examples:
  bdf-warp preprocess meshes/ -o data/ --res 512
  bdf-warp preprocess a.glb b.obj more/ -o data/ --res 256 512 1024
  torchrun --nproc-per-node 8 -m bdf_warp.cli preprocess meshes/ -o data/ --res 512
      (one GPU per rank via LOCAL_RANK; each rank takes every WORLD_SIZE-th asset of the
       sorted list; rank 0 merges the manifests)
"""


def format_summary(summary: dict) -> str:
    """One human-readable line of a :func:`preprocess` summary."""
    mps = summary.get("meshes_per_second")
    mps = f"{mps:.3g} meshes/s" if isinstance(mps, (int, float)) else "- meshes/s"
    line = (f"{summary.get('ok', 0)} ok, {summary.get('failed', 0)} failed, {summary.get('skipped', 0)} skipped "
            f"(grids) of {summary.get('assets', 0)} assets x {len(summary.get('resolutions', []))} resolutions "
            f"in {summary.get('seconds', 0)} s: {mps} on {summary.get('device')} "
            f"x {summary.get('world_size', 1)} rank(s)")
    st = summary.get("stage_seconds")
    if st:
        line += f" [summed: load {st['load']} s, encode {st['encode']} s, write {st['write']} s]"
    return line


def cmd_preprocess(args) -> int:
    """``bdf-warp preprocess``: exit 0 when the run completed (failed meshes are recorded; 1 with
    ``--strict`` if any failed), 2 on usage errors."""
    from .errors import UsageError
    try:
        summary = preprocess(args.sources, args.out_dir, args.res,
                             device=None if args.device == "auto" else args.device, workers=args.workers,
                             overwrite=args.overwrite, retry_failed=not args.no_retry_failed,
                             progress=not args.no_progress, writers=args.writers, method=args.method)
    except SourceError as e:
        raise UsageError(str(e)) from e
    if dist_env()[0] == 0:
        print(f"bdf-warp preprocess: {format_summary(summary)}")
        if summary.get("failed"):
            print(f"failures: {summary.get('failures')}")
        print(f"manifest: {summary.get('manifest')}")
    return 1 if (args.strict and summary.get("failed")) else 0


def add_cli(subparsers) -> argparse.ArgumentParser:
    """Register ``bdf-warp preprocess`` on an argparse ``subparsers`` object; returns the parser."""
    p = subparsers.add_parser(
        "preprocess", help="encode a folder of meshes into training data (resumable, torchrun-aware)",
        description="Encode mesh files (OBJ/PLY/STL/OFF/GLB/GLTF) into one BDF grid file per asset and "
                    "resolution, normalised and in TRELLIS.2's aabb [-0.5, 0.5]^3, with a manifest, a "
                    "failures file and a summary. Loading runs in a thread pool ahead of the encoder.",
        epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sources", nargs="+", metavar="SRC", help="mesh files or folders (searched recursively)")
    p.add_argument("-o", "--out", dest="out_dir", required=True, metavar="OUT_DIR", help="output folder")
    p.add_argument("--res", type=int, nargs="+", default=[512], metavar="R",
                   help="one or more grid resolutions (default 512)")
    p.add_argument("--device", default="auto", help="cpu, cuda, cuda:N or auto (CUDA when present; "
                                                   "under torchrun GPU LOCAL_RANK)")
    p.add_argument("--workers", type=int, default=default_workers(),
                   help=f"loader threads (default {default_workers()} here: min(8, CPU count))")
    p.add_argument("--writers", type=int, default=None, help="writer threads (default: as many as loaders)")
    p.add_argument("--overwrite", action="store_true", help="re-encode assets whose files exist")
    p.add_argument("--no-retry-failed", action="store_true", help="keep earlier failures instead of retrying")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--strict", action="store_true", help="exit 1 when any mesh failed")
    p.add_argument("--method", choices=("scan", "bvh"), default="scan", help="encoder intersection method")
    p.set_defaults(func=cmd_preprocess)
    return p
