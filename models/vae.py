"""The decoupled BDF VAE: a sparse U-Net-style VAE that compresses a grid's BDF into a sparse latent.

*Decoupled from the shape* (the paper's design, like TRELLIS.2's material VAE): the decoder is
handed the fine voxel structure and the shape features (dual vertices and intersection flags) at
every level, and predicts the BDF alone, so the latent only has to carry where the vertices are
and how they connect.

    vae = BDFVAE(VAEConfig())
    x = SparseTensor.from_batch(collate(grids))     # 9 channels: dual-0.5, intersected-0.5, bdf
    out = vae(x)                                    # VAEOutput: logits (N, 3), mean/logvar (M, 32)
    loss = bdf_vae_loss(out, x.feats[:, 6:9], x.feats[:, 3:6] > 0, LossConfig())

Layout (L = len(channels) - 1 stride-2 levels; 4 by default, so a 512^3 grid gets a 32^3 latent):

    encoder  Linear(9 -> C0), blocks, Down(C0 -> C1), blocks, ..., blocks at level L,
             LayerNorm, Linear(C_L -> 2 latent)                          (mean, log-variance)
    decoder  Linear(latent -> C_L) + shape_L, blocks, Up onto level L-1 + shape_{L-1}, blocks,
             ..., Up onto the fine voxels + shape_0, blocks, LayerNorm, Linear(C0 -> 3)  logits

where ``shape_l`` is a linear map of the level's pooled shape features (``blocks.shape_pyramid``).
"""
from __future__ import annotations

import contextlib
from dataclasses import asdict, dataclass, field, fields

import torch
from torch import nn

from .blocks import SparseResBlock, shape_pyramid
from .sparse import SparseDownsample, SparseStructure, SparseTensor, SparseUpsample

#: Columns of collate's default features (dual, intersected, bdf).
SHAPE_COLUMNS = slice(0, 6)
INTERSECTED_COLUMNS = slice(3, 6)
BDF_COLUMNS = slice(6, 9)


def _tuple_of_ints(name: str, v, n: int | None = None) -> tuple:
    try:
        t = tuple(int(x) for x in v)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a list of ints, got {v!r}") from None
    if not t or any(x < 1 for x in t) or (n is not None and len(t) != n):
        raise ValueError(f"{name} must be {'' if n is None else f'{n} '}positive ints, got {v!r}")
    return t


@dataclass(frozen=True)
class VAEConfig:
    """Architecture of :class:`BDFVAE` (a config file's ``"model"`` section).

    Attributes:
        in_channels: encoder input width (9: collate's dual, intersected, bdf).
        shape_channels: shape feature width given to the decoder (6: dual, intersected).
        out_channels: logits per voxel (3: one per owned edge).
        enc_channels / dec_channels: width at each level, finest first (len = levels + 1).
        enc_blocks / dec_blocks: residual blocks at each level.
        latent_channels: channels of the latent (32).
        mlp_ratio: hidden width of the blocks' MLP, in multiples of the channels.
    """

    in_channels: int = 9
    shape_channels: int = 6
    out_channels: int = 3
    enc_channels: tuple = (16, 32, 64, 96, 96)
    enc_blocks: tuple = (1, 1, 1, 1, 2)
    dec_channels: tuple = (32, 32, 64, 96, 96)
    dec_blocks: tuple = (1, 1, 1, 1, 2)
    latent_channels: int = 32
    mlp_ratio: int = 4

    def __post_init__(self):
        for name in ("enc_channels", "enc_blocks", "dec_channels", "dec_blocks"):
            object.__setattr__(self, name, _tuple_of_ints(name, getattr(self, name)))
        n = len(self.enc_channels)
        if n < 1:
            raise ValueError("enc_channels needs at least one level")
        for name in ("enc_blocks", "dec_channels", "dec_blocks"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} has {len(getattr(self, name))} levels but enc_channels has {n}")
        for name in ("in_channels", "shape_channels", "out_channels", "latent_channels", "mlp_ratio"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")

    @property
    def levels(self) -> int:
        """Stride-2 steps between the grid and the latent (4: 16x)."""
        return len(self.enc_channels) - 1

    @classmethod
    def from_dict(cls, d: dict) -> "VAEConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown VAE model options {unknown}; known: {sorted(known)}")
        return cls(**d)

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


@dataclass
class VAEOutput:
    """What :meth:`BDFVAE.forward` returns.

    Attributes:
        logits: Tensor (N, 3): BDF logits on the fine voxels (``sigmoid`` gives the field).
        mean, logvar: Tensor (M, latent) float32 on the latent voxels.
        latent: SparseTensor (M, latent): the sample (or the mean) that was decoded.
    """

    logits: torch.Tensor
    mean: torch.Tensor
    logvar: torch.Tensor
    latent: SparseTensor = field(repr=False)


class BDFEncoder(nn.Module):
    """Grid features (N, 9) -> latent mean and log-variance on the level-L voxels."""

    def __init__(self, cfg: VAEConfig):
        super().__init__()
        ch, nb = cfg.enc_channels, cfg.enc_blocks
        self.input = nn.Linear(cfg.in_channels, ch[0])
        self.stages = nn.ModuleList(nn.ModuleList(SparseResBlock(ch[l], cfg.mlp_ratio) for _ in range(nb[l]))
                                    for l in range(len(ch)))
        self.downs = nn.ModuleList(SparseDownsample(ch[l], ch[l + 1]) for l in range(len(ch) - 1))
        self.norm = nn.LayerNorm(ch[-1], eps=1e-6)
        self.head = nn.Linear(ch[-1], 2 * cfg.latent_channels)

    def forward(self, x: SparseTensor) -> tuple[torch.Tensor, torch.Tensor, SparseStructure]:
        h = x.replace(self.input(x.feats))
        for level, blocks in enumerate(self.stages):
            for b in blocks:
                h = b(h)
            if level < len(self.downs):
                h = self.downs[level](h)
        out = self.head(self.norm(h.feats)).float()
        mean, logvar = out.chunk(2, dim=1)
        return mean, logvar.clamp(-30.0, 20.0), h.structure


class BDFDecoder(nn.Module):
    """Latent (M, latent) on level L + the fine structure's shape features -> BDF logits (N, 3)."""

    def __init__(self, cfg: VAEConfig):
        super().__init__()
        ch, nb = cfg.dec_channels, cfg.dec_blocks
        self.levels = cfg.levels
        self.input = nn.Linear(cfg.latent_channels, ch[-1])
        self.shape_in = nn.ModuleList(nn.Linear(cfg.shape_channels + 1, ch[l]) for l in range(len(ch)))
        self.stages = nn.ModuleList(nn.ModuleList(SparseResBlock(ch[l], cfg.mlp_ratio) for _ in range(nb[l]))
                                    for l in range(len(ch)))
        self.ups = nn.ModuleList(SparseUpsample(ch[l + 1], ch[l]) for l in range(len(ch) - 1))
        self.norm = nn.LayerNorm(ch[0], eps=1e-6)
        self.head = nn.Linear(ch[0], cfg.out_channels)

    def forward(self, z: torch.Tensor, shape: torch.Tensor, fine: SparseStructure) -> torch.Tensor:
        """Args: z (M, latent) on ``fine.levels(L)[-1]``; shape (N, 6); fine: the grid's structure."""
        levels = fine.levels(self.levels)
        if z.shape[0] != len(levels[-1]):
            raise ValueError(f"the latent has {z.shape[0]} rows but the structure's level {self.levels} has "
                             f"{len(levels[-1])} voxels")
        shapes = shape_pyramid(shape, levels)
        top = self.levels
        h = SparseTensor(self.input(z) + self.shape_in[top](shapes[top]), levels[top])
        for b in self.stages[top]:
            h = b(h)
        for level in range(top - 1, -1, -1):
            h = self.ups[level](h, levels[level])
            h = h.replace(h.feats + self.shape_in[level](shapes[level]).to(h.feats.dtype))
            for b in self.stages[level]:
                h = b(h)
        return self.head(self.norm(h.feats)).float()


class BDFVAE(nn.Module):
    """The decoupled BDF VAE (see the module docstring). Runs on CPU and CUDA (bf16 autocast)."""

    def __init__(self, cfg: VAEConfig | None = None):
        super().__init__()
        self.config = cfg or VAEConfig()
        self.encoder = BDFEncoder(self.config)
        self.decoder = BDFDecoder(self.config)

    def encode(self, x: SparseTensor) -> tuple[torch.Tensor, torch.Tensor, SparseStructure]:
        """Features (N, 9) -> (mean (M, latent), logvar (M, latent), latent structure)."""
        if x.feats.shape[1] != self.config.in_channels:
            raise ValueError(f"the VAE takes {self.config.in_channels} input channels (collate's dual, "
                             f"intersected, bdf), got {x.feats.shape[1]}")
        return self.encoder(x)

    def decode(self, z: torch.Tensor, shape: torch.Tensor, fine: SparseStructure) -> torch.Tensor:
        """Latent (M, latent) + shape features (N, 6) on ``fine`` -> BDF logits (N, 3) float32."""
        if shape.shape[1] != self.config.shape_channels:
            raise ValueError(f"the decoder takes {self.config.shape_channels} shape channels, got {shape.shape[1]}")
        return self.decoder(z, shape, fine)

    def forward(self, x: SparseTensor, sample: bool = True, generator: torch.Generator | None = None) -> VAEOutput:
        mean, logvar, structure = self.encode(x)
        z = mean
        if sample:
            eps = torch.randn(mean.shape, device=mean.device, dtype=mean.dtype, generator=generator)
            z = mean + torch.exp(0.5 * logvar) * eps
        logits = self.decode(z, x.feats[:, SHAPE_COLUMNS], x.structure)
        return VAEOutput(logits, mean, logvar, SparseTensor(z, structure))


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


# -- grids in, grids out ------------------------------------------------------------------------
def estimate_vae_bytes(cfg: VAEConfig, voxels: int, training: bool = False, dtype_bytes: int = 4) -> int:
    """Peak memory of a VAE pass over ``voxels`` fine voxels, in bytes (an upper-side estimate).

    The finest level dominates: the gathered 27-neighbour rows, the block MLP's hidden layer and a
    few feature copies per voxel; coarser levels add about 1/8 each. Training keeps every level's
    activations for the backward (about 6x).
    """
    c = max(cfg.enc_channels[0], cfg.dec_channels[0])
    per_voxel = (27 * c + 2 * cfg.mlp_ratio * c + 16 * c) * dtype_bytes + 64
    total = per_voxel * voxels * 8 / 7
    return int(total * (6 if training else 1.5))


#: ``bdf_warp.decode`` options for fields a model predicts (VAE reconstructions, generated
#: latents). Such a field is smooth and stays inside [1/3, 1], so the decoder's "auto" reads it as
#: clean, but it is not: ``noisy=True`` takes the noisy-field defaults (no protected seeds,
#: regression placement with the noise radius, smoothed anchors, off-surface faces kept), and
#: ``persistence_smooth=0`` leaves out the smoothed second merge test, which merged a model's
#: low peaks away. A model's seeds sit farther from the true vertex than i.i.d. noise puts them,
#: so the regression may move a vertex ``fit_noise_radius=24`` (noisy default 8) noise-over-slope
#: units, and the vertices whose fit failed are fitted again from >= 4 samples on the final faces
#: (``refit_min_samples``; noisy default: no refit). Chosen on 20 training-split meshes with the
#: step-6422 VAE (``benchmarks/results/models/vae_decode_sweep_tune_step6422.md``, then
#: ``vae_decode_sweep_tune_step6422_radius.md``: F@1V 0.414 ({"persistence": 0.125} alone) ->
#: 0.631 (noisy, no smoothed test) -> 0.698 (these)). Checked again for the step-13401 VAE
#: (``vae_decode_sweep_tune_step13401.md``): 0.743, persistence 0.2 0.744, so unchanged; and for
#: step 18401 (``vae_decode_sweep_tune_step18401.md``): 0.761, persistence 0.2 0.767. Persistence 0.2 was
#: then checked once on the held-out meshes: val16 F@1V 0.797 -> 0.808 (``vae_decode_sweep_val16_step18401.md``),
#: val109 0.731 -> 0.741 (``vae_512_val109_step20906.md``), so it is the persistence from step 18401 on.
MODEL_DECODE_OPTIONS = {"persistence": 0.2, "noisy": True, "persistence_smooth": 0, "fit_noise_radius": 24.0,
                        "refit_min_samples": 4}
#: ``remesh`` decodes the flow's fields with the earlier persistence (0.15): on 20 training-split meshes with the
#: step-5644 flow, 0.2 gives HD 0.106 -> 0.132 and lowers |NC| on all 19 that ran (``remesh.md``).
REMESH_DECODE_OPTIONS = {**MODEL_DECODE_OPTIONS, "persistence": 0.15}


@torch.no_grad()
def reconstruct(vae: BDFVAE, grids: list, *, sample: bool = False, amp: bool = True,
                return_latents: bool = False, symmetries: str | int = "none"):
    """The VAE round trip of grids: each grid's BDF replaced by the decoded field.

    Args:
        vae: BDFVAE (eval mode is set here).
        grids: list of BDFGrid of one resolution, on the model's device.
        sample: decode a sample of the posterior instead of its mean.
        amp: bf16 autocast on CUDA.
        return_latents: also return the latent SparseTensor (mean or sample).
        symmetries: test-time symmetrisation (``models.symmetry.symmetry_set``): ``"none"``, or
            ``"perm"`` / ``"flip"`` / ``"all"`` (6 / 8 / 48 cube symmetries). The grids are moved
            by each symmetry, reconstructed, and the logits moved back and averaged: one VAE pass
            per symmetry. The latents returned are the identity's.

    Returns:
        list of BDFGrid (coords, dual, intersected, split shared with the inputs; bdf (N, 3)
        float32 = sigmoid(logits) on intersected edges, 0 elsewhere), and the latents if asked.
    """
    from ..data import collate
    from ..grid import BDFGrid
    from .symmetry import apply_symmetry, symmetry_set
    syms = symmetry_set(symmetries)            # a bad name fails before any VAE pass
    vae.eval()
    batch = collate(grids)
    ctx = torch.autocast("cuda", dtype=torch.bfloat16) if (amp and batch.device.type == "cuda") \
        else contextlib.nullcontext()
    with ctx:
        out = vae(SparseTensor.from_batch(batch), sample=sample)
    logits = out.logits.float()
    for sym in syms[1:]:                       # the identity is done
        moved = [apply_symmetry(g, sym) for g in grids]
        with ctx:
            lm = vae(SparseTensor.from_batch(collate([t.grid for t in moved])), sample=sample).logits.float()
        a = 0
        for t in moved:                        # rows of one grid stay together: a symmetry keeps N
            n = len(t.grid)
            logits[a:a + n] += t.edges_back(lm[a:a + n])
            a += n
    prob = torch.sigmoid(logits / len(syms))
    result, a = [], 0
    for g in grids:
        n = len(g)
        bdf = torch.where(g.intersected, prob[a:a + n], torch.zeros((), device=prob.device))
        result.append(BDFGrid(g.coords, g.dual, g.intersected, bdf.contiguous(), g.split, g.resolution,
                              g.aabb.clone(), dict(g.report)))
        a += n
    return (result, out.latent) if return_latents else result
