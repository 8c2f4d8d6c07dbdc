"""Many meshes in one compact file, and the corpus index: training data that travels.

A *mesh pack* holds welded meshes normalised into ``[-0.5, 0.5]^3`` (``bdf_warp.normalize``), vertices quantised to
uint16 (1/65535 of the cube: 1/128 of a voxel at 512^3) and faces as int32, in one compressed
``.npz``. A GPU machine that cannot read the asset folder gets the whole training split as one
file (the 1,181 train meshes of the Quaternius corpus under 10k faces fit in about 20 MB).

    pack_meshes(paths, "train.meshpack.npz", names=names)
    pack = MeshPack("train.meshpack.npz")
    v, f = pack.mesh(0)                          # (V, 3) float32, (F, 3) int64
    ds = MeshDataset(pack, resolution=512)       # encodes on the fly, like a folder of files

The pack's meshes are the quantised ones: encode them, not the originals, as training targets.
"""
from __future__ import annotations

import csv
import os
import tempfile
import zipfile
from typing import Any, Sequence

import numpy as np

FORMAT = "bdf_warp.meshpack/1"
_Q = 65535.0


def quantize(vertices: np.ndarray) -> np.ndarray:
    """(V, 3) float in ``[-0.5, 0.5]`` -> (V, 3) uint16."""
    v = np.clip(np.asarray(vertices, dtype=np.float64) + 0.5, 0.0, 1.0)
    return np.round(v * _Q).astype(np.uint16)


def dequantize(q: np.ndarray) -> np.ndarray:
    """(V, 3) uint16 -> (V, 3) float32 in ``[-0.5, 0.5]``."""
    return (q.astype(np.float64) / _Q - 0.5).astype(np.float32)


def pack_meshes(paths: Sequence[str], out: str | os.PathLike, names: Sequence[str] | None = None,
                progress: bool = False) -> dict:
    """Load, weld, normalise and quantise meshes into one pack file (written atomically).

    Args:
        paths: mesh files (any format ``bdf_warp.io.load_mesh`` reads).
        out: the ``.npz`` to write.
        names: one name per mesh (default: file names).
        progress: draw a progress bar on stderr.

    Returns:
        dict: ``meshes``, ``faces``, ``vertices``, ``bytes``, and ``failed`` (list of
        ``(path, reason)``: files that could not be loaded are left out and listed, never dropped
        silently).
    """
    from .encoder import normalize
    from .io import load_mesh
    from .progress import ProgressBar
    paths = [os.fspath(p) for p in paths]
    names = [os.path.basename(p) for p in paths] if names is None else list(names)
    if len(names) != len(paths):
        raise ValueError(f"{len(names)} names for {len(paths)} paths")
    verts, faces, kept, failed = [], [], [], []
    bar = ProgressBar(len(paths), "pack", enabled=progress, unit="mesh")
    for p, name in zip(paths, names):
        try:
            v, f = load_mesh(p, weld=True)
            v = normalize(v)
        except (ValueError, OSError) as e:
            failed.append((p, str(e)))
        else:
            verts.append(quantize(v))
            faces.append(f.astype(np.int32))
            kept.append(name)
        bar.update(1)
    bar.close()
    vo = np.zeros(len(kept) + 1, dtype=np.int64)
    fo = np.zeros(len(kept) + 1, dtype=np.int64)
    vo[1:] = np.cumsum([len(v) for v in verts])
    fo[1:] = np.cumsum([len(f) for f in faces])
    arrays = {"format": np.array(FORMAT), "names": np.array(kept, dtype=str), "vertex_offsets": vo,
              "face_offsets": fo,
              "vertices": np.concatenate(verts) if verts else np.zeros((0, 3), np.uint16),
              "faces": np.concatenate(faces) if faces else np.zeros((0, 3), np.int32)}
    out = os.fspath(out)
    directory = os.path.dirname(os.path.abspath(out))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".npz", dir=directory)
    os.close(fd)
    try:
        np.savez_compressed(tmp, **arrays)
        from .grid import new_file_mode
        os.chmod(tmp, new_file_mode())          # mkstemp's files are private
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return {"meshes": len(kept), "faces": int(fo[-1]), "vertices": int(vo[-1]), "bytes": os.path.getsize(out),
            "failed": failed}


class MeshPack:
    """A pack file written by :func:`pack_meshes`, read once into memory.

    Attributes:
        path: str. names: list[str]. face_counts: ndarray (M,) int64.
    """

    def __init__(self, path: str | os.PathLike):
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"no mesh pack at {path!r} (write one with bdf_warp.meshpack.pack_meshes)")
        try:
            with np.load(path, allow_pickle=False) as z:
                fmt = str(z["format"]) if "format" in z else None
                if fmt != FORMAT:
                    raise ValueError(f"{path!r} is not a mesh pack (format {fmt!r}, expected {FORMAT!r})")
                self.names = [str(n) for n in z["names"]]
                self._vo, self._fo = z["vertex_offsets"], z["face_offsets"]
                self._v, self._f = z["vertices"], z["faces"]
        except (zipfile.BadZipFile, KeyError, OSError) as e:
            raise ValueError(f"{path!r} is not a readable mesh pack ({e})") from None
        self.path = path
        self.face_counts = np.diff(self._fo)

    def __len__(self) -> int:
        return len(self.names)

    def mesh(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Mesh ``i``: (vertices (V, 3) float32 in ``[-0.5, 0.5]^3``, faces (F, 3) int64)."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"mesh {i} out of range for a pack of {len(self)}")
        i = int(i) % len(self)
        v = dequantize(self._v[self._vo[i]:self._vo[i + 1]])
        f = self._f[self._fo[i]:self._fo[i + 1]].astype(np.int64)
        return v, f


def read_corpus_index(index: str | os.PathLike, split: str | None = None, max_faces: int | None = None,
                      min_faces: int = 0) -> list[dict]:
    """Rows of a corpus ``INDEX.tsv`` (``file``, ``faces``, ``split``, ...), filtered.

    Args:
        index: the TSV; its ``file`` column is relative to the TSV's folder (``path`` is added).
        split: keep rows of this split ("train", "val"); None keeps all.
        max_faces / min_faces: keep rows with ``min_faces <= faces <= max_faces``.
    """
    index = os.fspath(index)
    if not os.path.isfile(index):
        raise FileNotFoundError(f"no corpus index at {index!r}")
    root = os.path.dirname(os.path.abspath(index))
    with open(index, newline="") as fh:
        rows = list(csv.DictReader(fh, delimiter="\t"))
    if rows and ("file" not in rows[0] or "faces" not in rows[0]):
        raise ValueError(f"{index}: expected columns 'file' and 'faces', got {list(rows[0])}")
    if split is not None and rows and "split" not in rows[0]:
        raise ValueError(f"{index} has no 'split' column")
    out = []
    for r in rows:
        if split is not None and r["split"] != split:
            continue
        n = int(r["faces"])
        if n < min_faces or (max_faces is not None and n > max_faces):
            continue
        out.append(dict(r, path=os.path.join(root, r["file"]), faces=n))
    return out


def mesh_source_names(source: Any) -> list[str]:
    """Names of the meshes of a pack, or file names of a list of paths."""
    if isinstance(source, MeshPack):
        return list(source.names)
    return [os.path.basename(os.fspath(p)) for p in source]
