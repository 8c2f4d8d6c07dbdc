"""The BDF flow model: a sparse diffusion transformer that generates BDF latents for a given shape.

One token per latent voxel (the VAE's level-L voxels, a 32^3 lattice for a 512^3 grid), 3D rotary
positions, and torch's scaled-dot-product attention per sample over the packed tokens (variable
lengths, no padding). The shape condition is a trainable sparse-conv encoder of the grid's shape
features (dual, intersected; no BDF) down to the latent voxels; its output is concatenated with
the noisy latent, as TRELLIS.2's material flow concatenates the shape latent. The timestep and
an optional face-density condition (log target face count) modulate every block through one
shared adaLN (PixArt-alpha's adaLN-single), so the small model stays small. Optional image (or
any) feature tokens enter through cross-attention; ``context_dim = 0`` leaves it out.

Objective: rectified flow, ``x_t = (1 - t) x_0 + t eps``, the model predicts ``v = eps - x_0``;
sampling integrates from t = 1 (noise) to 0 with Euler or Heun steps and classifier-free guidance
on the density condition.

    flow = BDFFlow(FlowConfig())
    v = flow(x_t, t, shape_tokens, density)        # see BDFFlow.forward
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

from .blocks import SparseResBlock, shape_pyramid
from .sparse import SparseDownsample, SparseStructure, SparseTensor
from .vae import _tuple_of_ints

#: Log face counts are divided by this before the embedding (e^11.5 ~ 100k faces -> ~1).
DENSITY_SCALE = 11.5


@dataclass(frozen=True)
class FlowConfig:
    """Architecture of :class:`BDFFlow` (a config file's ``"model"`` section).

    Attributes:
        latent_channels: the VAE's latent width (32).
        shape_channels: shape feature width (6: dual - 0.5, intersected - 0.5).
        shape_channels_per_level / shape_blocks: the shape encoder, finest level first; its
            length - 1 is the number of stride-2 steps, which must equal the VAE's.
        width, depth, heads, mlp_ratio: the transformer.
        rope_base: base of the rotary frequencies (positions are latent voxel indices).
        context_dim: width of optional cross-attention tokens (0: no cross-attention).
        density: whether the model takes the face-density condition.
    """

    latent_channels: int = 32
    shape_channels: int = 6
    shape_channels_per_level: tuple = (8, 16, 32, 64, 96)
    shape_blocks: tuple = (0, 1, 1, 1, 1)
    width: int = 192
    depth: int = 6
    heads: int = 4
    mlp_ratio: int = 4
    rope_base: float = 100.0
    context_dim: int = 0
    density: bool = True

    def __post_init__(self):
        object.__setattr__(self, "shape_channels_per_level",
                           _tuple_of_ints("shape_channels_per_level", self.shape_channels_per_level))
        blocks = tuple(int(b) for b in self.shape_blocks)
        if len(blocks) != len(self.shape_channels_per_level) or any(b < 0 for b in blocks):
            raise ValueError(f"shape_blocks must give a non-negative count per level "
                             f"({len(self.shape_channels_per_level)}), got {self.shape_blocks!r}")
        object.__setattr__(self, "shape_blocks", blocks)
        if self.width % self.heads:
            raise ValueError(f"width {self.width} must be a multiple of heads {self.heads}")
        if (self.width // self.heads) < 6:
            raise ValueError("the head width must be at least 6 (two rotary dims per axis)")
        for name in ("latent_channels", "shape_channels", "width", "depth", "heads", "mlp_ratio"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if isinstance(self.context_dim, bool) or not isinstance(self.context_dim, int) or self.context_dim < 0:
            raise ValueError(f"context_dim must be a non-negative int, got {self.context_dim!r}")

    @property
    def levels(self) -> int:
        return len(self.shape_channels_per_level) - 1

    @classmethod
    def from_dict(cls, d: dict) -> "FlowConfig":
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"unknown flow model options {unknown}")
        return cls(**d)

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


# -- embeddings ---------------------------------------------------------------------------------------
def fourier_features(x: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """(B,) float -> (B, dim) sinusoidal features (DiT's timestep embedding)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=x.device, dtype=torch.float32) / half)
    args = x.float()[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=1)


class ScalarEmbedding(nn.Module):
    """A scalar per sample -> (B, width): Fourier features, then a 2-layer MLP."""

    def __init__(self, width: int, freq_dim: int = 256, scale: float = 1000.0):
        super().__init__()
        self.freq_dim, self.scale = freq_dim, scale
        self.mlp = nn.Sequential(nn.Linear(freq_dim, width), nn.SiLU(), nn.Linear(width, width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mlp(fourier_features(x * self.scale, self.freq_dim))


def rope_tables(positions: torch.Tensor, head_dim: int, base: float) -> tuple[torch.Tensor, torch.Tensor]:
    """3D rotary tables: positions (M, 3) float -> (cos, sin), each (M, head_dim // 2).

    The pairs ``(2p, 2p + 1)`` of a head are split over the three axes (head_dim // 6 pairs an
    axis, the rest left unrotated), each with frequencies ``base^(-f / n)``.
    """
    n = head_dim // 6
    inv = base ** (-torch.arange(n, device=positions.device, dtype=torch.float32) / max(n, 1))
    ang = torch.cat([positions[:, a:a + 1].float() * inv[None] for a in range(3)], 1)
    rest = head_dim // 2 - 3 * n
    if rest:
        ang = torch.cat([ang, ang.new_zeros(ang.shape[0], rest)], 1)
    return torch.cos(ang), torch.sin(ang)


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate (M, H, D) by the tables (M, D // 2)."""
    x1, x2 = x[..., 0::2].float(), x[..., 1::2].float()
    c, s = cos[:, None], sin[:, None]
    out = torch.stack([x1 * c - x2 * s, x1 * s + x2 * c], dim=-1).flatten(-2)
    return out.to(x.dtype)


def varlen_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, q_counts: tuple,
                     kv_counts: tuple | None = None) -> torch.Tensor:
    """Attention within each sample of packed sequences, with no padding.

    Args:
        q: (Mq, H, D); k, v: (Mk, H, D); the samples' tokens one after another.
        q_counts: tokens per sample in q; kv_counts: in k and v (default q_counts).

    Returns:
        (Mq, H, D). Each sample is one ``scaled_dot_product_attention`` call (flash or
        memory-efficient kernels on CUDA), so no token attends across samples and no compute
        goes to padding.
    """
    kv_counts = q_counts if kv_counts is None else kv_counts
    outs, a, b = [], 0, 0
    for nq, nk in zip(q_counts, kv_counts):
        if nq == 0:
            continue
        qs = q[a:a + nq].transpose(0, 1)[None]
        ks = k[b:b + nk].transpose(0, 1)[None]
        vs = v[b:b + nk].transpose(0, 1)[None]
        outs.append(F.scaled_dot_product_attention(qs, ks, vs)[0].transpose(0, 1))
        a += nq
        b += nk
    return torch.cat(outs, 0) if outs else q.new_zeros(q.shape)


# -- the transformer ----------------------------------------------------------------------------------
class DiTBlock(nn.Module):
    """Self-attention (rotary) [+ cross-attention] + MLP, modulated by the shared adaLN."""

    def __init__(self, cfg: FlowConfig):
        super().__init__()
        w, self.heads = cfg.width, cfg.heads
        self.norm1 = nn.LayerNorm(w, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(w, 3 * w)
        self.proj = nn.Linear(w, w)
        self.norm2 = nn.LayerNorm(w, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(nn.Linear(w, w * cfg.mlp_ratio), nn.GELU(approximate="tanh"),
                                 nn.Linear(w * cfg.mlp_ratio, w))
        # adaLN-single: this block's learned offsets of the shared modulation (6 x width)
        self.table = nn.Parameter(torch.randn(6, w) / w ** 0.5)
        self.cross = None
        if cfg.context_dim:
            self.norm_c = nn.LayerNorm(w, eps=1e-6)
            self.q_c = nn.Linear(w, w)
            self.kv_c = nn.Linear(cfg.context_dim, 2 * w)
            self.cross = nn.Linear(w, w)
            nn.init.zeros_(self.cross.weight)
            nn.init.zeros_(self.cross.bias)

    def forward(self, x, mod, rope, counts, context=None, context_counts=None):
        """x (M, W); mod (M, 6, W) per token; rope: (cos, sin); counts: tokens per sample."""
        m = mod + self.table[None].to(mod.dtype)
        shift1, scale1, gate1, shift2, scale2, gate2 = m.unbind(1)
        h = self.norm1(x) * (1 + scale1) + shift1
        q, k, v = self.qkv(h).view(x.shape[0], 3, self.heads, -1).unbind(1)
        q, k = apply_rope(q, *rope), apply_rope(k, *rope)
        a = varlen_attention(q, k, v, counts).reshape(x.shape[0], -1)
        x = x + gate1 * self.proj(a)
        if self.cross is not None and context is not None:
            qc = self.q_c(self.norm_c(x)).view(x.shape[0], self.heads, -1)
            kc, vc = self.kv_c(context).view(context.shape[0], 2, self.heads, -1).unbind(1)
            x = x + self.cross(varlen_attention(qc, kc, vc, counts, context_counts).reshape(x.shape[0], -1))
        h = self.norm2(x) * (1 + scale2) + shift2
        return x + gate2 * self.mlp(h)


class ShapeEncoder(nn.Module):
    """Shape features (N, 6) on the fine voxels -> (M, C) on the latent voxels (L stride-2 steps)."""

    def __init__(self, cfg: FlowConfig):
        super().__init__()
        ch, nb = cfg.shape_channels_per_level, cfg.shape_blocks
        self.levels = cfg.levels
        self.inject = nn.ModuleList(nn.Linear(cfg.shape_channels + 1, c) for c in ch)
        self.stages = nn.ModuleList(nn.ModuleList(SparseResBlock(ch[l], 2) for _ in range(nb[l]))
                                    for l in range(len(ch)))
        self.downs = nn.ModuleList(SparseDownsample(ch[l], ch[l + 1]) for l in range(len(ch) - 1))
        self.out_channels = ch[-1]

    def forward(self, shape: torch.Tensor, fine: SparseStructure) -> SparseTensor:
        levels = fine.levels(self.levels)
        pyr = shape_pyramid(shape, levels)
        h = SparseTensor(self.inject[0](pyr[0]), levels[0])
        for level in range(self.levels + 1):
            if level:
                h = self.downs[level - 1](h)
                h = h.replace(h.feats + self.inject[level](pyr[level]).to(h.feats.dtype))
            for b in self.stages[level]:
                h = b(h)
        return h


class BDFFlow(nn.Module):
    """The sparse flow transformer (see the module docstring)."""

    def __init__(self, cfg: FlowConfig | None = None):
        super().__init__()
        self.config = cfg = cfg or FlowConfig()
        w = cfg.width
        self.shape_encoder = ShapeEncoder(cfg)
        self.shape_norm = nn.LayerNorm(self.shape_encoder.out_channels, eps=1e-6)
        self.input = nn.Linear(cfg.latent_channels + self.shape_encoder.out_channels, w)
        self.t_embed = ScalarEmbedding(w)
        self.d_embed = ScalarEmbedding(w, scale=100.0) if cfg.density else None
        self.d_null = nn.Parameter(torch.zeros(w)) if cfg.density else None
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(w, 6 * w))
        self.blocks = nn.ModuleList(DiTBlock(cfg) for _ in range(cfg.depth))
        self.final_norm = nn.LayerNorm(w, elementwise_affine=False, eps=1e-6)
        self.final_mod = nn.Parameter(torch.randn(2, w) / w ** 0.5)
        self.final_ada = nn.Sequential(nn.SiLU(), nn.Linear(w, 2 * w))
        self.head = nn.Linear(w, cfg.latent_channels)
        for lin in (self.ada[-1], self.final_ada[-1], self.head):
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def encode_shape(self, shape: torch.Tensor, fine: SparseStructure) -> SparseTensor:
        """The shape condition on the latent voxels: (M, C) SparseTensor. Compute it once per
        shape and pass it to every sampling step."""
        s = self.shape_encoder(shape, fine)
        return s.replace(self.shape_norm(s.feats))

    def condition(self, t: torch.Tensor, density: torch.Tensor | None, drop: torch.Tensor | None = None):
        """(B, W) conditioning vector from t (B,) in [0, 1] and log face counts (B,) or None.

        ``drop`` (B,) bool replaces the density by the learned null (classifier-free guidance);
        a None density is the null for every sample.
        """
        c = self.t_embed(t)
        if self.d_embed is not None:
            null = self.d_null[None].expand(t.shape[0], -1)
            if density is None:
                d = null
            else:
                d = self.d_embed(density.float() / DENSITY_SCALE)
                if drop is not None:
                    d = torch.where(drop[:, None], null, d)
            c = c + d
        return c

    def forward(self, x_t: SparseTensor, t: torch.Tensor, shape_cond: SparseTensor | None,
                density: torch.Tensor | None = None, drop: torch.Tensor | None = None,
                context: torch.Tensor | None = None, context_counts: tuple | None = None,
                shape: tuple | None = None) -> torch.Tensor:
        """Velocity prediction.

        Args:
            x_t: SparseTensor (M, latent) on the latent structure (normalised latents).
            t: Tensor (B,) float in [0, 1].
            shape_cond: from :meth:`encode_shape`, on the same structure; or None with ``shape``
                = (features (N, 6), fine structure) to encode it here (training goes through
                ``forward`` so that DDP sees every parameter).
            density: optional Tensor (B,) float: log target face count per sample.
            drop: optional Tensor (B,) bool: use the null density (CFG dropout).
            context: optional (Mc, context_dim) packed condition tokens, ``context_counts`` per sample.

        Returns:
            Tensor (M, latent) float32: the predicted velocity ``eps - x_0``.
        """
        s = x_t.structure
        if shape_cond is None:
            if shape is None:
                raise ValueError("give shape_cond, or shape = (features, fine structure)")
            shape_cond = self.encode_shape(*shape)
        if len(shape_cond.structure) != len(s):
            raise ValueError("shape_cond and x_t must live on the same latent voxels")
        counts = s.counts()
        # index_select, not x[idx]: its backward (index_add) is deterministic on the CPU
        batch_idx = s.coords[:, 0].long()
        h = self.input(torch.cat([x_t.feats, shape_cond.feats.to(x_t.feats.dtype)], 1))
        c = self.condition(t, density, drop)                     # (B, W)
        mod = self.ada(c).view(-1, 6, self.config.width).index_select(0, batch_idx)
        rope = rope_tables(s.coords[:, 1:], self.config.width // self.config.heads, self.config.rope_base)
        for blk in self.blocks:
            h = blk(h, mod.to(h.dtype), rope, counts, context, context_counts)
        fm = (self.final_ada(c).view(-1, 2, self.config.width) + self.final_mod[None]).index_select(0, batch_idx)
        h = self.final_norm(h) * (1 + fm[:, 1]) + fm[:, 0]
        return self.head(h).float()


# -- rectified flow ------------------------------------------------------------------------------------
def logit_normal(n: int, device, generator: torch.Generator | None = None, mean: float = 0.0,
                 std: float = 1.0) -> torch.Tensor:
    """(n,) timesteps t = sigmoid(N(mean, std)) in (0, 1)."""
    z = torch.randn(n, device=device, generator=generator) * std + mean
    return torch.sigmoid(z)


def flow_loss(model: BDFFlow, x0: SparseTensor, shape_cond: SparseTensor | None, density: torch.Tensor | None,
              drop_prob: float = 0.1, generator: torch.Generator | None = None, shape: tuple | None = None,
              t: torch.Tensor | None = None) -> dict:
    """The rectified-flow objective on a batch of normalised latents.

    Args:
        model: BDFFlow (or a DDP wrapper of one).
        x0: SparseTensor (M, latent): normalised clean latents.
        shape_cond / shape: the shape condition, encoded or raw (see :meth:`BDFFlow.forward`).
        density: (B,) log face counts or None. drop_prob: CFG dropout of the density.
        t: (B,) timesteps (default: logit-normal draws).

    Returns ``{"loss": mean over tokens and channels of |v_pred - (eps - x0)|^2}``.
    """
    s = x0.structure
    B = s.batch_size
    dev = x0.feats.device
    t = logit_normal(B, dev, generator) if t is None else t
    eps = torch.randn(x0.feats.shape, device=dev, generator=generator)
    tb = t.index_select(0, s.coords[:, 0].long())[:, None]
    x_t = (1 - tb) * x0.feats.float() + tb * eps
    drop = (torch.rand(B, device=dev, generator=generator) < drop_prob) if density is not None else None
    v = model(x0.replace(x_t), t, shape_cond, density, drop, shape=shape)
    return {"loss": ((v - (eps - x0.feats.float())) ** 2).mean()}


@torch.no_grad()
def sample(model: BDFFlow, structure: SparseStructure, shape_cond: SparseTensor, *, steps: int = 25,
           sampler: str = "euler", guidance: float = 1.0, density: torch.Tensor | None = None,
           seed: int = 0, context=None, context_counts=None, shift: float = 1.0,
           on_step=None) -> torch.Tensor:
    """Integrate the flow from noise (t = 1) to a latent (t = 0).

    Args:
        structure: the latent voxels (the VAE's level L of the shape's grid).
        shape_cond: ``model.encode_shape(...)`` on that structure.
        steps: integration steps (Heun uses two model calls per step but the last).
        sampler: "euler" or "heun".
        guidance: classifier-free guidance scale on the density (1: none; needs ``density``).
        density: Tensor (B,) of log target face counts, or None (unconditional).
        seed: the noise's seed (CPU generator, so a seed gives the same latent on every device).
        shift: timestep shift (t' = shift t / (1 + (shift - 1) t)); 1 keeps a uniform grid.
        on_step: optional callable ``on_step(done, steps)`` after each step (a progress bar).

    Returns:
        Tensor (M, latent) float32: the sampled normalised latent.
    """
    if sampler not in ("euler", "heun"):
        raise ValueError(f"sampler must be 'euler' or 'heun', got {sampler!r}")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive int, got {steps!r}")
    if guidance != 1.0 and density is None:
        raise ValueError("guidance needs a density condition (faces_target)")
    model.eval()
    dev = shape_cond.feats.device
    g = torch.Generator(device="cpu").manual_seed(int(seed))
    x = torch.randn((len(structure), model.config.latent_channels), generator=g).to(dev)
    B = structure.batch_size
    ts = torch.linspace(1.0, 0.0, steps + 1)
    if shift != 1.0:
        ts = shift * ts / (1 + (shift - 1) * ts)

    def velocity(xc, tc):
        tt = torch.full((B,), float(tc), device=dev)
        st = SparseTensor(xc, structure)
        v = model(st, tt, shape_cond, density, None, context, context_counts)
        if guidance != 1.0:
            vu = model(st, tt, shape_cond, None, None, context, context_counts)
            v = vu + guidance * (v - vu)
        return v

    for i in range(steps):
        t0, t1 = float(ts[i]), float(ts[i + 1])
        v0 = velocity(x, t0)
        x_next = x + (t1 - t0) * v0
        if sampler == "heun" and t1 > 0:
            v1 = velocity(x_next, t1)
            x_next = x + (t1 - t0) * 0.5 * (v0 + v1)
        x = x_next
        if on_step is not None:
            on_step(i + 1, steps)
    return x
