"""Losses of the BDF VAE (the paper's weighted BCE over intersected edges, an MSE variant, KL)."""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import torch
import torch.nn.functional as F

#: An edge whose target BDF is above this is a mesh vertex's own edge (the encoder writes 1.0 there).
POINT_THRESHOLD = 0.999


@dataclass(frozen=True)
class LossConfig:
    """The VAE loss ``L = lambda_field L_field + lambda_kl KL`` (a config file's ``"loss"`` section).

    Attributes:
        kind: "bce" (the paper's) or "mse" (its ablation).
        lambda_point: weight of the edges whose target is above 0.999 (the vertices), others 1.
        lambda_field: weight of the field term.
        lambda_kl: weight of the KL term (mean over latent elements).
    """

    kind: str = "bce"
    lambda_point: float = 10.0
    lambda_field: float = 1.0
    lambda_kl: float = 1e-5

    def __post_init__(self):
        if self.kind not in ("bce", "mse"):
            raise ValueError(f"loss kind must be 'bce' or 'mse', got {self.kind!r}")
        for name in ("lambda_point", "lambda_field", "lambda_kl"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0:
                raise ValueError(f"{name} must be a non-negative number, got {v!r}")

    @classmethod
    def from_dict(cls, d: dict) -> "LossConfig":
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"unknown loss options {unknown}")
        return cls(**d)

    def to_dict(self) -> dict:
        return asdict(self)


def field_loss(logits: torch.Tensor, target: torch.Tensor, intersected: torch.Tensor, kind: str = "bce",
               lambda_point: float = 10.0) -> torch.Tensor:
    """Weighted reconstruction loss over the intersected edges only.

    Args:
        logits: Tensor (N, 3) float: predicted BDF logits.
        target: Tensor (N, 3) float: the grid's BDF (in [1/3, 1] where intersected).
        intersected: Tensor (N, 3) bool: the edges that count.
        kind: "bce" (binary cross-entropy with the BDF as a soft label) or "mse" (on sigmoid(logits)).
        lambda_point: weight of edges with target > 0.999.

    Returns:
        scalar Tensor: ``sum(w l) / sum(w)`` over intersected edges (0 when there are none).
    """
    logits = logits.float()
    target = target.float()
    w = torch.where(target > POINT_THRESHOLD, float(lambda_point), 1.0) * intersected.float()
    if kind == "bce":
        per = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    elif kind == "mse":
        per = (torch.sigmoid(logits) - target) ** 2
    else:
        raise ValueError(f"kind must be 'bce' or 'mse', got {kind!r}")
    return (per * w).sum() / w.sum().clamp_min(1.0)


def kl_divergence(mean: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(mean, exp(logvar)) || N(0, 1)), mean over elements (scalar)."""
    if mean.numel() == 0:
        return mean.sum()
    return 0.5 * (mean.float() ** 2 + logvar.float().exp() - 1.0 - logvar.float()).mean()


def target_entropy(target: torch.Tensor, intersected: torch.Tensor, lambda_point: float) -> torch.Tensor:
    """The floor of the weighted BCE: the soft labels' own entropy, weighted as in :func:`field_loss`."""
    t = target.float().clamp(1e-6, 1 - 1e-6)
    w = torch.where(target > POINT_THRESHOLD, float(lambda_point), 1.0) * intersected.float()
    h = -(t * t.log() + (1 - t) * (1 - t).log())
    return (h * w).sum() / w.sum().clamp_min(1.0)


def vae_loss(logits, mean, logvar, target, intersected, cfg: LossConfig) -> dict:
    """``{"loss", "field", "kl", "excess"}`` scalars of the VAE objective; ``excess`` is the BCE
    above its floor (the targets' entropy), which goes to 0 for a perfect reconstruction."""
    rec = field_loss(logits, target, intersected, cfg.kind, cfg.lambda_point)
    kl = kl_divergence(mean, logvar)
    out = {"loss": cfg.lambda_field * rec + cfg.lambda_kl * kl, "field": rec, "kl": kl}
    if cfg.kind == "bce":
        with torch.no_grad():
            out["excess"] = rec.detach() - target_entropy(target, intersected, cfg.lambda_point)
    return out
