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
        lambda_peak: weight of :func:`peak_loss` (0: off, the paper's objective): each vertex
            edge's logit above those of the clearly lower edges around it, so the decoder's local
            maxima land on the vertices (needs the structure's neighbour table).
        peak_margin: the logit margin of that hinge.
    """

    kind: str = "bce"
    lambda_point: float = 10.0
    lambda_field: float = 1.0
    lambda_kl: float = 1e-5
    lambda_peak: float = 0.0
    peak_margin: float = 1.0

    def __post_init__(self):
        if self.kind not in ("bce", "mse"):
            raise ValueError(f"loss kind must be 'bce' or 'mse', got {self.kind!r}")
        for name in ("lambda_point", "lambda_field", "lambda_kl", "lambda_peak", "peak_margin"):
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


#: A neighbour edge competes with a vertex edge in :func:`peak_loss` when its target is at least this
#: much lower (edges next to a vertex have targets close to 1 themselves).
PEAK_GAP = 0.05


def peak_loss(logits: torch.Tensor, target: torch.Tensor, intersected: torch.Tensor, table: torch.Tensor,
              margin: float = 1.0) -> torch.Tensor:
    """Mean hinge ``relu(margin - (z_v - z_n))`` over (vertex edge v, competitor n) pairs.

    A vertex edge is an intersected edge with target > ``POINT_THRESHOLD``; its competitors are
    the intersected edges of any axis in the 3x3x3 voxels around it (``table``) whose target is
    more than ``PEAK_GAP`` lower. The decoder seeds a vertex at a local maximum of the predicted
    field; BCE alone lets a blurred prediction put that maximum one edge off (``vae_diagnosis.md``).

    Args:
        logits: Tensor (N, 3) float. target: Tensor (N, 3) float. intersected: Tensor (N, 3) bool.
        table: Tensor (N, 27) int32, the structure's submanifold neighbour table (-1: none).
        margin: logit margin.

    Returns:
        scalar Tensor (0 without pairs). Reads the vertex rows' count back from the device once.
    """
    vert = (target > POINT_THRESHOLD) & intersected
    rows = torch.nonzero(vert.any(dim=1)).squeeze(1)             # the few voxels holding a vertex edge
    if rows.numel() == 0:
        return logits.float().sum() * 0.0
    nb = table[rows].long()                                         # (M, 27)
    ok = nb >= 0
    nbc = nb.clamp_min(0)
    z = logits.float()
    zn, tn, inn = z[nbc], target.float()[nbc], intersected[nbc]    # (M, 27, 3)
    zv, tv, vv = z[rows], target.float()[rows], vert[rows]          # (M, 3)
    # pairs (vertex axis a of row m, neighbour tap o, axis b): (M, 3, 27, 3)
    pair = vv[:, :, None, None] & (ok[:, None, :, None] & inn[:, None, :, :]) \
        & (tn[:, None, :, :] < tv[:, :, None, None] - PEAK_GAP)
    h = F.relu(float(margin) - (zv[:, :, None, None] - zn[:, None, :, :]))
    w = pair.float()
    return (h * w).sum() / w.sum().clamp_min(1.0)


def vae_loss(logits, mean, logvar, target, intersected, cfg: LossConfig, table: torch.Tensor | None = None) -> dict:
    """``{"loss", "field", "kl", "excess"}`` scalars of the VAE objective (and ``"peak"`` when
    ``cfg.lambda_peak`` > 0, which needs ``table``); ``excess`` is the BCE above its floor (the
    targets' entropy), which goes to 0 for a perfect reconstruction."""
    rec = field_loss(logits, target, intersected, cfg.kind, cfg.lambda_point)
    kl = kl_divergence(mean, logvar)
    out = {"loss": cfg.lambda_field * rec + cfg.lambda_kl * kl, "field": rec, "kl": kl}
    if cfg.lambda_peak > 0:
        if table is None:
            raise ValueError("loss.lambda_peak > 0 needs the structure's neighbour table (vae_loss(..., table=))")
        out["peak"] = peak_loss(logits, target, intersected, table, cfg.peak_margin)
        out["loss"] = out["loss"] + cfg.lambda_peak * out["peak"]
    if cfg.kind == "bce":
        with torch.no_grad():
            out["excess"] = rec.detach() - target_entropy(target, intersected, cfg.lambda_point)
    return out
