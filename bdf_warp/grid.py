"""The sparse BDF voxel grid (TRELLIS.2 O-Voxel layout plus three BDF values)."""
from __future__ import annotations

import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

GRID_FIELDS = ("coords", "dual", "intersected", "bdf", "split")
GRID_FORMAT_VERSION = 1


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# read once at import: os.umask can only be read by setting it, which would race writer threads
_UMASK = _read_umask()


def new_file_mode() -> int:
    """The mode ``open(path, "w")`` gives a new file (0o666 less the umask at import): mkstemp's
    temp files are 0o600, and a grid renamed from one should not stay private."""
    return 0o666 & ~_UMASK


@dataclass
class BDFGrid:
    """A sparse voxel grid in TRELLIS.2's flexible-dual-grid convention with BDF values.

    All per-voxel tensors share the first dimension ``N`` and live on one device.

    Attributes:
        coords: Tensor (N, 3) int32. Voxel indices ``(i, j, k)``, lexicographically sorted.
        dual: Tensor (N, 3) float32. Dual vertex as an offset inside the voxel, in [0, 1].
        intersected: Tensor (N, 3) bool. The x/y/z grid edge at the voxel's max corner
            ``(i+1, j+1, k+1)`` is crossed by the surface.
        bdf: Tensor (N, 3) float32. BDF at the crossing of each owned edge: in [1/3, 1]
            where intersected, 0 elsewhere; exactly 1.0 on the edge matched to each vertex.
        split: Tensor (N, 1) float32. Positive quad-split weights: a DC quad over voxels
            ``(v0, v1, v2, v3)`` uses diagonal 0-2 when ``w0*w2 > w1*w3``.
        resolution: int. Voxels per axis ``R``.
        aabb: Tensor (2, 3) float32 (CPU). The cube ``[lo, hi]`` that is split into ``R^3`` voxels.
        report: dict. Counts from the encoder (see ``bdf_warp.encode``).
        material: optional Tensor (N, 6) float32 in [0, 1]: TRELLIS.2's material channels (base
            colour RGB, metallic, roughness, alpha; ``bdf_warp.encode_materials``). Saved,
            loaded and moved with the grid; ``decode`` gives the mesh vertex attributes from it.
    """

    coords: torch.Tensor
    dual: torch.Tensor
    intersected: torch.Tensor
    bdf: torch.Tensor
    split: torch.Tensor
    resolution: int
    aabb: torch.Tensor
    report: dict = field(default_factory=dict)
    material: torch.Tensor | None = None

    # -- basic protocol -----------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.coords.shape[0])

    def __repr__(self) -> str:
        return (f"BDFGrid(N={len(self)}, resolution={self.resolution}, device={self.device}, "
                f"intersected_edges={int(self.intersected.sum())})")

    @property
    def device(self) -> torch.device:
        return self.coords.device

    @property
    def voxel_size(self) -> torch.Tensor:
        """Tensor (3,) float32 on the CPU: ``(hi - lo) / R`` per axis."""
        return (self.aabb[1] - self.aabb[0]) / self.resolution

    def to(self, device: Any) -> "BDFGrid":
        """Return a copy with every per-voxel tensor on ``device`` (aabb stays on the CPU)."""
        device = torch.device(device)
        return BDFGrid(*(getattr(self, f).to(device) for f in GRID_FIELDS),
                       resolution=self.resolution, aabb=self.aabb.clone(), report=dict(self.report),
                       material=None if self.material is None else self.material.to(device))

    def dual_world(self) -> torch.Tensor:
        """Tensor (N, 3) float32: dual vertices in world coordinates (aabb applied)."""
        lo = self.aabb[0].to(self.device)
        return lo + (self.coords.float() + self.dual) * self.voxel_size.to(self.device)

    def validate(self, values: bool = True) -> None:
        """Raise ``ValueError`` if the fields are inconsistent (shapes, dtypes, ranges); ``values``
        False checks shapes, dtypes and devices only (no read of the data, no device sync)."""
        n = len(self)
        expect = {"coords": (torch.int32, 3), "dual": (torch.float32, 3),
                  "intersected": (torch.bool, 3), "bdf": (torch.float32, 3), "split": (torch.float32, 1)}
        for name, (dtype, width) in expect.items():
            t = getattr(self, name)
            if not isinstance(t, torch.Tensor):
                raise TypeError(f"BDFGrid.{name} must be a torch.Tensor, got {type(t).__name__}")
            if t.dtype != dtype or t.dim() != 2 or t.shape[1] != width or t.shape[0] != n:
                raise ValueError(f"BDFGrid.{name} must be ({n}, {width}) {dtype}, "
                                 f"got {tuple(t.shape)} {t.dtype}")
            if t.device != self.device:
                raise ValueError(f"BDFGrid.{name} is on {t.device} but coords are on {self.device}")
        if self.material is not None:
            m = self.material
            if not isinstance(m, torch.Tensor) or m.dtype != torch.float32 or tuple(m.shape) != (n, 6):
                raise ValueError(f"BDFGrid.material must be ({n}, 6) torch.float32, got "
                                 f"{tuple(getattr(m, 'shape', ()))} {getattr(m, 'dtype', type(m).__name__)}")
            if m.device != self.device:
                raise ValueError(f"BDFGrid.material is on {m.device} but coords are on {self.device}")
        if not isinstance(self.resolution, int) or self.resolution < 1:
            raise ValueError(f"BDFGrid.resolution must be a positive int, got {self.resolution!r}")
        if tuple(self.aabb.shape) != (2, 3):
            raise ValueError(f"BDFGrid.aabb must be (2, 3), got {tuple(self.aabb.shape)}")
        if values and n and (int(self.coords.min()) < 0 or int(self.coords.max()) >= self.resolution):
            raise ValueError(f"BDFGrid.coords must lie in [0, {self.resolution}), "
                             f"got [{int(self.coords.min())}, {int(self.coords.max())}]")

    # -- persistence ----------------------------------------------------------------------
    def save(self, path: str | os.PathLike, compress_level: int = 1) -> None:
        """Write the grid to ``path`` (.npz, readable by ``np.load``). Atomic: temp file + rename.

        Args:
            compress_level: zlib level 0-9 (0 stores). 1 is the default because preprocessing
                writes one file per asset and a GPU encodes far faster than zlib compresses:
                bunny10k at 512^3 (886k voxels, 38 MB raw) takes 0.63 s for 16.5 MB at level 1
                and 1.62 s for 15.3 MB at numpy's level 6.
        Member dates are fixed, so equal grids give byte-identical files.
        """
        if not isinstance(compress_level, int) or isinstance(compress_level, bool) or not 0 <= compress_level <= 9:
            raise ValueError(f"compress_level must be an int in [0, 9], got {compress_level!r}")
        path = os.fspath(path)
        arrays = {f: getattr(self, f).detach().cpu().numpy() for f in GRID_FIELDS}
        if self.material is not None:
            arrays["material"] = self.material.detach().cpu().numpy()
        arrays["resolution"] = np.int64(self.resolution)
        arrays["aabb"] = self.aabb.detach().cpu().numpy().astype(np.float32)
        arrays["format_version"] = np.int64(GRID_FORMAT_VERSION)
        arrays["report_keys"] = np.array(list(self.report.keys()), dtype=str)
        arrays["report_values"] = np.array([float(v) for v in self.report.values()], dtype=np.float64)
        directory = os.path.dirname(os.path.abspath(path))
        fd, tmp = tempfile.mkstemp(suffix=".npz", dir=directory)
        try:
            with os.fdopen(fd, "wb") as fh, zipfile.ZipFile(fh, "w") as z:
                write_npz_members(z, arrays, compress_level)
            os.chmod(tmp, new_file_mode())
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise

    @classmethod
    def load(cls, path: str | os.PathLike, device: Any = "cpu") -> "BDFGrid":
        """Read a grid written by :meth:`save` onto ``device``."""
        path = os.fspath(path)
        if not os.path.exists(path):
            raise FileNotFoundError(f"no grid file at {path!r}")
        with np.load(path, allow_pickle=False) as z:
            missing = [f for f in GRID_FIELDS + ("resolution", "aabb") if f not in z]
            if missing:
                raise ValueError(f"{path!r} is not a BDFGrid file: missing {missing}")
            tensors = [torch.from_numpy(np.ascontiguousarray(z[f])).to(device) for f in GRID_FIELDS]
            report = {}
            if "report_keys" in z:
                report = {str(k): (int(v) if float(v).is_integer() else float(v))
                          for k, v in zip(z["report_keys"], z["report_values"])}
            material = torch.from_numpy(np.ascontiguousarray(z["material"])).to(device) if "material" in z else None
            grid = cls(*tensors, resolution=int(z["resolution"]),
                       aabb=torch.from_numpy(z["aabb"].astype(np.float32)), report=report, material=material)
        grid.validate()
        return grid


@dataclass
class GridBatch:
    """The grids of several meshes encoded together (``bdf_warp.encode_batch``), concatenated
    along voxels in batch order: sample ``b`` owns rows ``offsets[b]:offsets[b+1]``.

    Attributes:
        coords: Tensor (N, 4) int32. ``[batch index, i, j, k]`` per voxel; each sample's rows
            are sorted lexicographically, as a ``BDFGrid``'s.
        dual, intersected, bdf, split: Tensors (N, 3) float32, (N, 3) bool, (N, 3) float32,
            (N, 1) float32: the ``BDFGrid`` fields of every voxel.
        offsets: Tensor (B+1,) int64 on the CPU. Row offsets of the samples.
        resolution: int. Voxels per axis R, shared by every sample.
        aabbs: Tensor (B, 2, 3) float32 on the CPU. Each sample's grid cube.
        reports: list of B dicts. Each sample's encoder report (as ``BDFGrid.report``).
        report: dict. The batch: ``meshes``, ``chunks`` (launch sets it ran as), ``path``
            (``"eager"``), ``estimated_bytes`` and, when split, ``split_reason``.
    """

    coords: torch.Tensor
    dual: torch.Tensor
    intersected: torch.Tensor
    bdf: torch.Tensor
    split: torch.Tensor
    offsets: torch.Tensor
    resolution: int
    aabbs: torch.Tensor
    reports: list
    report: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.offsets.shape[0]) - 1

    @property
    def counts(self) -> tuple:
        """Voxels per sample (host ints)."""
        return tuple(self.offsets.diff().tolist())

    @property
    def device(self) -> torch.device:
        return self.coords.device

    def grid(self, b: int) -> BDFGrid:
        """Sample ``b`` as a ``BDFGrid`` (field views; coords copied to (n, 3) contiguous)."""
        if isinstance(b, bool) or not isinstance(b, (int, np.integer)):
            raise TypeError(f"sample index must be an int, got {type(b).__name__}")
        if not -len(self) <= b < len(self):
            raise IndexError(f"sample {b} out of range for a batch of {len(self)}")
        b = int(b) % len(self)
        lo, hi = int(self.offsets[b]), int(self.offsets[b + 1])
        return BDFGrid(coords=self.coords[lo:hi, 1:].contiguous(), dual=self.dual[lo:hi],
                       intersected=self.intersected[lo:hi], bdf=self.bdf[lo:hi], split=self.split[lo:hi],
                       resolution=self.resolution, aabb=self.aabbs[b].clone(), report=dict(self.reports[b]))

    def grids(self) -> list:
        """Every sample as a ``BDFGrid`` (see :meth:`grid`)."""
        return [self.grid(b) for b in range(len(self))]


_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def write_npz_members(z: zipfile.ZipFile, arrays: dict, compress_level: int = 1) -> None:
    """Add ``name.npy`` members to an open zip (an .npz), deflated at ``compress_level``
    (0 = stored), with fixed dates so that the bytes depend on the arrays only."""
    for name, value in arrays.items():
        info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
        info.compress_type = zipfile.ZIP_DEFLATED if compress_level else zipfile.ZIP_STORED
        if compress_level:
            # ZipFile.open(ZipInfo) takes the level from the ZipInfo (named so on Python <= 3.12)
            for attr in ("compress_level", "_compresslevel"):
                try:
                    setattr(info, attr, compress_level)
                    break
                except AttributeError:
                    continue
        with z.open(info, "w", force_zip64=True) as fh:
            np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)
