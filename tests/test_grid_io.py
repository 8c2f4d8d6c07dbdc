"""BDFGrid files: every compression level round-trips, bytes depend on the grid only."""
import os
import time
import zipfile

import numpy as np
import pytest
import torch

import bdf_warp
from bdf_warp.testing import load_bundled


@pytest.fixture(scope="module")
def grid():
    v, f = load_bundled("flag")
    return bdf_warp.encode(v, f, resolution=32)


@pytest.mark.parametrize("level", [0, 1, 6, 9])
def test_save_load_roundtrip_at_every_level(grid, tmp_path, level):
    path = tmp_path / f"g{level}.npz"
    grid.save(path, compress_level=level)
    back = bdf_warp.BDFGrid.load(path)
    for field in ("coords", "dual", "intersected", "bdf", "split", "aabb"):
        assert torch.equal(getattr(grid, field), getattr(back, field))
    assert back.report == grid.report
    with np.load(path) as z:                       # a plain .npz for numpy users too
        assert np.array_equal(z["coords"], grid.coords.numpy())
    expected = zipfile.ZIP_STORED if level == 0 else zipfile.ZIP_DEFLATED
    assert all(i.compress_type == expected for i in zipfile.ZipFile(path).infolist())


def test_level_trades_size(grid, tmp_path):
    sizes = {}
    for level in (0, 1, 9):
        grid.save(tmp_path / f"g{level}.npz", compress_level=level)
        sizes[level] = os.path.getsize(tmp_path / f"g{level}.npz")
    assert sizes[0] > sizes[1] >= sizes[9]


def test_bytes_do_not_depend_on_the_clock(grid, tmp_path):
    grid.save(tmp_path / "a.npz")
    time.sleep(2.1)                                # zip dates have a 2 s resolution
    grid.save(tmp_path / "b.npz")
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()


@pytest.mark.parametrize("bad", [-1, 10, 1.0, True, "1"])
def test_bad_compress_level_is_rejected(grid, tmp_path, bad):
    with pytest.raises(ValueError, match="compress_level"):
        grid.save(tmp_path / "x.npz", compress_level=bad)
    assert not list(tmp_path.iterdir())             # nothing written


def test_saved_grid_has_the_mode_of_a_new_file(grid, tmp_path):
    # the atomic write goes through a 0600 temp file; the grid must not stay private
    path = tmp_path / "g.npz"
    grid.save(path)
    plain = tmp_path / "plain"
    plain.write_bytes(b"")
    assert os.stat(path).st_mode & 0o777 == os.stat(plain).st_mode & 0o777
