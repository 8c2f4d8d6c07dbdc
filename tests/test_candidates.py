"""remesh's choice among samples (models/candidates.py): the distance it ranks them by, and the choice."""
import numpy as np
import pytest
import torch
import trimesh

from bdf_warp.decoder import BDFMesh
from bdf_warp.models.candidates import hausdorff_to_input, sample_surface_torch


def _box(shift=0.0):
    b = trimesh.creation.box(extents=(1, 1, 1))
    return torch.tensor(np.asarray(b.vertices) + shift, dtype=torch.float32), torch.tensor(np.asarray(b.faces))


def test_samples_lie_on_the_surface_and_repeat(device):
    v, f = _box()
    p = sample_surface_torch(v.to(device), f.to(device), 5000, seed=3)
    assert p.shape == (5000, 3) and np.allclose(np.abs(p).max(1), 0.5, atol=1e-6)     # on the cube's faces
    assert np.array_equal(p, sample_surface_torch(v.to(device), f.to(device), 5000, seed=3))


def test_hausdorff_to_input_against_known_offsets(device):
    v, f = _box()
    same = BDFMesh(v.to(device), f.to(device), torch.zeros((0, 4), dtype=torch.int64, device=device))
    assert hausdorff_to_input(same, v.to(device), f.to(device), n=4000) < 0.03      # sampling error only
    moved = BDFMesh((v + torch.tensor([0.2, 0.0, 0.0])).to(device), f.to(device),
                    torch.zeros((0, 4), dtype=torch.int64, device=device))
    assert hausdorff_to_input(moved, v.to(device), f.to(device), n=4000) == pytest.approx(0.2, abs=0.03)
    empty = BDFMesh(torch.zeros((0, 3), device=device), torch.zeros((0, 3), dtype=torch.int64, device=device),
                    torch.zeros((0, 4), dtype=torch.int64, device=device))
    assert hausdorff_to_input(empty, v.to(device), f.to(device)) == float("inf")


def test_remesh_keeps_the_candidate_closest_to_the_input():
    """The shipped models at 64^3 on the fox: candidates=3 returns the sample of the seed with the
    smallest distance to the input, and that is the mesh remesh gives for that seed alone."""
    from bdf_warp.models.remesh import RemeshPipeline, remesh, remesh_units
    from bdf_warp.testing import load_bundled
    v, f = load_bundled("fox")
    pipe = RemeshPipeline.from_checkpoints(None, None, "cpu")

    class Bar:
        n = 0

        def update(self, k, note=""):
            self.n += k
    bar = Bar()
    best = remesh(v, f, resolution=64, steps=2, seed=4, pipeline=pipe, device="cpu", candidates=3, progress=bar)
    rep = best.report["remesh"]
    assert bar.n == remesh_units(2, True, 3) and [c["seed"] for c in rep["candidates"]] == [4, 5, 6]
    d = [c["hd_to_input"] for c in rep["candidates"]]
    assert rep["seed"] == 4 + int(np.argmin(d)) and "choose" in rep["times"]
    alone = remesh(v, f, resolution=64, steps=2, seed=rep["seed"], pipeline=pipe, device="cpu")
    assert alone.report["remesh"]["candidates"] is None
    assert torch.equal(alone.vertices, best.vertices) and torch.equal(alone.triangles, best.triangles)
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="candidates"):
            remesh(v, f, resolution=64, steps=1, pipeline=pipe, device="cpu", candidates=bad)
