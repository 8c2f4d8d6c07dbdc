"""The cube symmetries on BDF grids (test-time symmetrisation): a moved grid equals the grid of the
moved mesh, values map back exactly, and the symmetrised reconstruction is the mean of its passes."""
import pytest
import torch

from bdf_warp import encode, normalize
from bdf_warp.models.symmetry import Symmetry, apply_symmetry, symmetry_set
from bdf_warp.models.vae import BDFVAE, VAEConfig, reconstruct
from bdf_warp.testing import load_bundled

BOX = [[-0.5] * 3, [0.5] * 3]
# off the grid planes: a mirror-symmetric asset centred on a plane has ties the encoder breaks by index
OFFSET = torch.tensor([0.00373, -0.00291, 0.00157])


def _mesh(name, device):
    v, f = load_bundled(name)
    v = torch.from_numpy(normalize(v)) * 0.9 + OFFSET
    return v.to(device), torch.from_numpy(f).to(device)


def _moved_mesh(v, sym):
    out = v[:, list(sym.perm)].clone()
    for a in range(3):
        if sym.flips[a]:
            out[:, a] = -out[:, a]
    return out


def test_symmetry_sets():
    assert [len(symmetry_set(n)) for n in ("none", "perm", "flip", "all")] == [1, 6, 8, 48]
    assert symmetry_set(48) == symmetry_set("all") and symmetry_set("all")[0].is_identity
    assert len(set(symmetry_set("all"))) == 48
    with pytest.raises(ValueError, match="unknown symmetry set"):
        symmetry_set("rot")
    with pytest.raises(ValueError, match="permutation"):
        Symmetry((0, 0, 1))


@pytest.mark.parametrize("name", ["fox", "block_coin"])
def test_moved_grid_is_the_grid_of_the_moved_mesh(device, name):
    v, f = _mesh(name, device)
    grid = encode(v, f, resolution=48, aabb=BOX)
    for sym in symmetry_set("all")[::7] + [Symmetry((2, 0, 1), (True, True, True))]:
        moved = apply_symmetry(grid, sym).grid
        ref = encode(_moved_mesh(v, sym), f, resolution=48, aabb=BOX)
        assert torch.equal(moved.coords, ref.coords), sym
        assert torch.equal(moved.intersected, ref.intersected), sym
        assert torch.allclose(moved.bdf, ref.bdf, atol=1e-4), sym      # float rounding of the encoder only
        assert torch.allclose(moved.dual, ref.dual, atol=1e-4), sym


def test_values_map_back_exactly(device):
    v, f = _mesh("spaceship_bob", device)
    grid = encode(v, f, resolution=40, aabb=BOX)
    for sym in symmetry_set("all"):
        t = apply_symmetry(grid, sym)
        back = t.edges_back(t.grid.bdf, fill=-1.0)
        assert torch.equal(back[grid.intersected], grid.bdf[grid.intersected]), sym
        assert (t.edge_index[grid.intersected] >= 0).all()


def test_symmetrised_reconstruction_is_the_mean_of_its_passes(device):
    torch.manual_seed(0)
    cfg = VAEConfig(enc_channels=(8, 16, 16), enc_blocks=(1, 1, 1), dec_channels=(8, 16, 16), dec_blocks=(1, 1, 1),
                    latent_channels=4, mlp_ratio=2)
    vae = BDFVAE(cfg).to(device)
    grids = [encode(*_mesh(n, device), resolution=32, aabb=BOX) for n in ("fox", "flag")]
    plain = reconstruct(vae, grids, amp=False)
    sym = reconstruct(vae, grids, amp=False, symmetries="flip")
    for g, p, s in zip(grids, plain, sym):
        # the naive mean: one grid at a time, each symmetry's probability field mapped back by hand
        logits = []
        for one in symmetry_set("flip"):
            t = apply_symmetry(g, one)
            rec = reconstruct(vae, [t.grid], amp=False)[0]
            logit = torch.logit(rec.bdf.clamp(1e-6, 1 - 1e-6))
            logits.append(t.edges_back(logit))
        want = torch.sigmoid(torch.stack(logits).mean(0))
        m = g.intersected
        assert torch.allclose(s.bdf[m], want[m], atol=2e-3)
        assert torch.equal(s.coords, g.coords) and (s.bdf[~m] == 0).all()
        assert not torch.allclose(s.bdf[m], p.bdf[m])          # an untrained VAE is not symmetric
    with pytest.raises(ValueError, match="unknown symmetry set"):
        reconstruct(vae, grids, symmetries="rotations")
