"""Train the BDF VAE: ``bdf-warp train-vae --config vae_512`` or ``python -m bdf_warp.models.train_vae``.

Meshes are encoded on the fly on the training device with fresh augmentation every epoch
(``MeshDataset(device=..., augment=...)``), packed into batches under a voxel budget
(``VoxelBudgetBatches``) and collated into the 9-channel features. Under torchrun every rank
takes its own shard of the corpus, gradients are all-reduced (DDP), and rank 0 writes the log
and the checkpoints.

    python -m bdf_warp.models.train_vae --config vae_512 --out runs/vae_512
    python -m bdf_warp.models.train_vae --config vae_512 --out runs/vae_512 --resume runs/vae_512/state.safetensors
    torchrun --nproc_per_node 8 -m bdf_warp.models.train_vae --config vae_512 --out runs/vae_512

Outputs in ``--out``: ``log.jsonl`` (train and val lines), ``state.safetensors`` (training state,
resumable bit for bit), ``release.safetensors`` (bf16 weights + EMA, the file to ship).
"""
from __future__ import annotations

import argparse
import contextlib
import sys
import numpy as np
import torch

from ..data import MeshDataset, collate
from ..meshpack import mesh_source_names
from .data_sources import TrainBatch, build_batches, open_source
from .losses import LossConfig, vae_loss
from .sparse import SparseTensor
from .training import Trainer, add_time_arguments, apply_overrides, distributed_setup, load_config, run_training
from .vae import BDF_COLUMNS, INTERSECTED_COLUMNS, BDFVAE, VAEConfig, reconstruct


def vae_loss_fn(loss_cfg: LossConfig):
    """``(model, TrainBatch) -> {"loss", "field", "kl"}`` for the Trainer."""
    def fn(model, batch: TrainBatch) -> dict:
        x = SparseTensor.from_batch(batch.sparse)
        feats = batch.sparse.features
        out = model(x)
        table = x.structure.neighbors(3) if loss_cfg.lambda_peak > 0 else None
        res = vae_loss(out.logits, out.mean, out.logvar, feats[:, BDF_COLUMNS], feats[:, INTERSECTED_COLUMNS] > 0,
                       loss_cfg, table=table)
        # checked by the Trainer with the loss, in the step's one synchronisation
        return {**res, "finite": torch.isfinite(feats).all(), "finite_what": "input features"}
    return fn


def describe(batch: TrainBatch) -> tuple[list, int]:
    return batch.names, batch.sparse.num_voxels


class VAEValidator:
    """Validation on fixed, unaugmented meshes of the validation source: loss over all of them,
    and the decode metrics (vertex F-score, face recall) of the first ``decode`` of them."""

    def __init__(self, cfg: dict, device: torch.device, loss_cfg: LossConfig):
        d = cfg["data"]
        self.loss_cfg, self.device = loss_cfg, device
        self.n_decode = int(d.get("val_decode", 4))
        src = open_source(d["val"], "val")
        ds = MeshDataset(src, d["resolution"], augment=None, device=device, cache=True)
        self.names = mesh_source_names(src)
        self.meshes = [ds.mesh(i) for i in range(len(ds))]
        self.grids = [ds[i] for i in range(len(ds))]
        self.batch_size = int(d.get("batch_size", 8))

    @torch.no_grad()
    def __call__(self, model, step: int) -> dict:
        from .. import decode, metrics
        sums = {"field": 0.0, "kl": 0.0}
        n = 0
        recon = []
        for a in range(0, len(self.grids), self.batch_size):
            grids = self.grids[a:a + self.batch_size]
            batch = collate(grids)
            x = SparseTensor.from_batch(batch)
            ctx = torch.autocast("cuda", dtype=torch.bfloat16) if self.device.type == "cuda" else contextlib.nullcontext()
            with ctx:
                out = model(x, sample=False)
            f = batch.features
            table = x.structure.neighbors(3) if self.loss_cfg.lambda_peak > 0 else None
            l = vae_loss(out.logits, out.mean, out.logvar, f[:, BDF_COLUMNS], f[:, INTERSECTED_COLUMNS] > 0,
                         self.loss_cfg, table=table)
            sums["field"] += float(l["field"]) * len(grids)
            sums["kl"] += float(l["kl"]) * len(grids)
            n += len(grids)
            if len(recon) < self.n_decode:
                recon += reconstruct(model, grids[:self.n_decode - len(recon)])
        res = {"val_field": sums["field"] / n, "val_kl": sums["kl"] / n}
        scores = []
        for g, (v, fcs) in zip(recon, self.meshes):
            try:
                m = decode(g)
                scores.append(metrics.compare(v, fcs, m.vertices, m.triangles, m.quads,
                                              voxel_size=float(g.voxel_size.max()), n_points=10000))
            except Exception as e:                    # a validation failure is logged, not fatal
                res.setdefault("val_errors", []).append(str(e)[:200])
        for key in ("f@0.5v", "f@1v", "face_recall", "face_precision"):
            if scores:
                res[f"val_{key}"] = float(np.mean([s[key] for s in scores]))
        model.train()
        return res


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="bdf-warp train-vae", description="Train the BDF VAE.")
    ap.add_argument("--config", default="vae_512", help="config name (models/configs) or JSON path")
    ap.add_argument("--out", required=True, help="run folder: log.jsonl, state.safetensors, release.safetensors")
    ap.add_argument("--resume", help="a state.safetensors (exact) or release.safetensors (warm restart)")
    ap.add_argument("--grow", metavar="RELEASE",
                    help="start a deeper model (more blocks in the config) from a smaller one's release.safetensors")
    ap.add_argument("--steps", type=int, help="stop at this total step count (default: train.steps)")
    add_time_arguments(ap)
    ap.add_argument("--device", help="cpu or cuda (default: cuda when present)")
    ap.add_argument("--train-pack", help="use this mesh pack as data.train")
    ap.add_argument("--val-pack", help="use this mesh pack as data.val")
    ap.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                    help="override a config value (JSON), e.g. --set optim.lr=5e-4 --set loss.kind=mse")
    ap.add_argument("--no-progress", action="store_true")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    cfg = apply_overrides(load_config(args.config), args.set)
    if args.train_pack:
        cfg["data"]["train"] = {"pack": args.train_pack}
    if args.val_pack:
        cfg["data"]["val"] = {"pack": args.val_pack}
    rank, world, device = distributed_setup(args.device)
    seed = int(cfg.get("train", {}).get("seed", 0))
    torch.manual_seed(seed + rank)
    model_cfg = VAEConfig.from_dict(cfg.get("model", {}))
    loss_cfg = LossConfig.from_dict(cfg.get("loss", {}))
    torch.manual_seed(seed)                               # the same initial weights on every rank
    model = BDFVAE(model_cfg).to(device)
    torch.manual_seed(seed + rank)
    batches = build_batches(cfg, device, rank, world)
    validator = VAEValidator(cfg, device, loss_cfg) if cfg["data"].get("val") and rank == 0 else None
    trainer = Trainer("vae", cfg, model, batches, vae_loss_fn(loss_cfg), args.out, device, rank, world,
                      validate_fn=validator, describe_batch=describe, progress=not args.no_progress)
    return run_training(trainer, args, len(batches.names))


if __name__ == "__main__":
    sys.exit(main())
