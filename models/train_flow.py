"""Train the BDF flow model: ``bdf-warp train-flow --config flow_512`` or ``python -m bdf_warp.models.train_flow``.

The frozen VAE (``vae.checkpoint`` in the config, EMA weights) turns every on-the-fly encoded,
augmented grid into its latent mean; latents are normalised per channel with statistics measured
on the first batches of the run (stored in every checkpoint). The flow model learns the velocity
of the rectified flow from noise to those latents, given the grid's shape features and, with
probability ``1 - loss.cond_drop``, the mesh's log face count. The loop, checkpoints, logs and DDP
are the VAE's (``models/training.py``).

    python -m bdf_warp.models.train_flow --config flow_512 --out runs/flow_512 --vae checkpoints/vae_512.safetensors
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
from .flow import BDFFlow, FlowConfig, flow_loss
from .remesh import RemeshPipeline, bundled_vae, load_vae, trained_on_another_vae, vae_bundle_tensors
from .sparse import SparseTensor
from .training import Trainer, add_time_arguments, apply_overrides, distributed_setup, load_config, run_training
from .vae import REMESH_DECODE_OPTIONS, SHAPE_COLUMNS, BDFVAE


def _autocast(device):
    return torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else contextlib.nullcontext()


@torch.no_grad()
def vae_latents(vae: BDFVAE, batch: TrainBatch) -> tuple[SparseTensor, SparseTensor]:
    """(input SparseTensor, latent mean SparseTensor (M, C) float32) of a batch."""
    x = SparseTensor.from_batch(batch.sparse)
    mean, _, structure = vae.encode(x)
    return x, SparseTensor(mean.float(), structure)


@torch.no_grad()
def latent_statistics(vae: BDFVAE, batches, n_batches: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel mean and std of the VAE latents over ``n_batches`` batches (the batches'
    position is restored afterwards, so training sees the same data as without this)."""
    state = batches.state_dict()
    total, sq, count = None, None, 0
    it = iter(batches)
    for _ in range(n_batches):
        b = next(it)
        with _autocast(device):
            _, z = vae_latents(vae, b)
        f = z.feats.double()
        total = f.sum(0) if total is None else total + f.sum(0)
        sq = (f * f).sum(0) if sq is None else sq + (f * f).sum(0)
        count += f.shape[0]
    batches.load_state_dict(state)
    mean = total / count
    std = (sq / count - mean * mean).clamp_min(1e-8).sqrt()
    return mean.float(), std.float()


def flow_loss_fn(vae: BDFVAE, mean: torch.Tensor, std: torch.Tensor, drop_prob: float):
    """``(model, TrainBatch) -> {"loss"}`` for the Trainer (VAE frozen, no gradients through it)."""
    def fn(model, batch: TrainBatch) -> dict:
        x, z = vae_latents(vae, batch)
        finite = torch.isfinite(z.feats).all()        # checked by the Trainer with the loss, in one sync
        x0 = z.replace((z.feats - mean) / std)
        density = torch.log(torch.tensor([max(f, 1) for f in batch.faces], dtype=torch.float32, device=mean.device))
        res = flow_loss(model, x0, None, density, drop_prob, shape=(x.feats[:, SHAPE_COLUMNS], x.structure))
        return {**res, "finite": finite, "finite_what": "latents of the frozen VAE"}
    return fn


class FlowValidator:
    """Validation on fixed val meshes: the flow loss at fixed timesteps and noise (comparable from
    one validation to the next), and for the first ``val_decode`` meshes a generated mesh's
    Hausdorff distance, |normal consistency|, face count ratio and boundary-edge share. The mesh is
    decoded with ``REMESH_DECODE_OPTIONS``, as ``remesh`` does (the logs up to
    ``flow_512_vae6422_steps0-2571`` used the codec's defaults)."""

    TIMES = (0.1, 0.3, 0.5, 0.7, 0.9)

    def __init__(self, cfg: dict, device, vae: BDFVAE, mean, std, steps: int = 10):
        d = cfg["data"]
        self.device, self.vae, self.mean, self.std, self.steps = device, vae, mean, std, steps
        src = open_source(d["val"], "val")
        ds = MeshDataset(src, d["resolution"], augment=None, device=device, cache=True)
        self.names = mesh_source_names(src)
        self.meshes = [ds.mesh(i) for i in range(len(ds))]
        self.grids = [ds[i] for i in range(len(ds))]
        self.n_decode = int(d.get("val_decode", 2))
        self.batch_size = int(d.get("batch_size", 8))

    @torch.no_grad()
    def __call__(self, model, step: int) -> dict:
        from .. import decode, metrics
        losses = []
        for a in range(0, len(self.grids), self.batch_size):
            grids = self.grids[a:a + self.batch_size]
            batch = TrainBatch(collate(grids), self.names[a:a + len(grids)], [len(m[1]) for m in self.meshes[a:a + len(grids)]])
            with _autocast(self.device):
                x, z = vae_latents(self.vae, batch)
                x0 = z.replace((z.feats - self.mean) / self.std)
                dens = torch.log(torch.tensor(batch.faces, dtype=torch.float32, device=self.device))
                for t in self.TIMES:
                    tt = torch.full((len(grids),), t, device=self.device)
                    gen = torch.Generator(device=self.device).manual_seed(1000 * a + int(t * 1000))
                    losses.append(float(flow_loss(model, x0, None, dens, 0.0, generator=gen, t=tt,
                                                  shape=(x.feats[:, SHAPE_COLUMNS], x.structure))["loss"]))
        res = {"val_flow_loss": float(np.mean(losses))}
        pipe = RemeshPipeline(self.vae, model, self.mean, self.std)
        rows = []
        for grid, (v, f) in list(zip(self.grids, self.meshes))[:self.n_decode]:
            try:
                gen, _ = pipe.generate(grid, steps=self.steps, seed=0)
                m = decode(gen, REMESH_DECODE_OPTIONS)      # as remesh decodes (a model's field)
                c = metrics.compare(v, f, m.vertices, m.triangles, m.quads, voxel_size=float(grid.voxel_size.max()),
                                    n_points=10000)
                edges = 1.5 * max(c["faces_out"], 1)
                rows.append({"hd": c["hd"], "nc": c["nc"], "face_ratio": c["face_count_ratio"],
                             "boundary_share": c["boundary_edges"] / edges})
            except Exception as e:                   # logged, not fatal
                res.setdefault("val_errors", []).append(str(e)[:200])
        for k in ("hd", "nc", "face_ratio", "boundary_share"):
            if rows:
                res[f"val_{k}"] = float(np.mean([r[k] for r in rows]))
        model.train()
        return res


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="bdf-warp train-flow", description="Train the BDF flow model.")
    ap.add_argument("--config", default="flow_512", help="config name (models/configs) or JSON path")
    ap.add_argument("--out", required=True)
    ap.add_argument("--vae", help="the frozen VAE's checkpoint (default: the config's vae.checkpoint)")
    ap.add_argument("--resume")
    ap.add_argument("--steps", type=int)
    add_time_arguments(ap)
    ap.add_argument("--device")
    ap.add_argument("--train-pack")
    ap.add_argument("--val-pack")
    ap.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                    help="override a config value (JSON), e.g. --set optim.lr=5e-4 --set loss.kind=mse")
    ap.add_argument("--no-progress", action="store_true")
    return ap


def main(argv=None) -> int:
    from .checkpoint import load_checkpoint
    args = build_parser().parse_args(argv)
    cfg = apply_overrides(load_config(args.config), args.set)
    if args.train_pack:
        cfg["data"]["train"] = {"pack": args.train_pack}
    if args.val_pack:
        cfg["data"]["val"] = {"pack": args.val_pack}
    if args.vae:
        cfg.setdefault("vae", {})["checkpoint"] = args.vae
    rank, world, device = distributed_setup(args.device)
    seed = int(cfg.get("train", {}).get("seed", 0))
    resumed = load_checkpoint(args.resume, "flow") if args.resume else None
    # a resumed run keeps the VAE its checkpoint carries (the latents it learnt are that VAE's)
    vae = bundled_vae(resumed, device) if resumed is not None and not args.vae else None
    if vae is None:
        vae = load_vae(cfg["vae"]["checkpoint"], device, use_ema=cfg["vae"].get("use_ema", True))
    else:
        cfg["vae"] = dict(resumed.config["vae"])
    cfg["vae"].update(model=vae.config.to_dict(), step=vae.checkpoint_step)
    for p in vae.parameters():
        p.requires_grad_(False)
    model_cfg = FlowConfig.from_dict(cfg.get("model", {}))
    if model_cfg.latent_channels != vae.config.latent_channels or model_cfg.levels != vae.config.levels:
        raise ValueError(f"the flow config (latent {model_cfg.latent_channels}, {model_cfg.levels} levels) does not "
                         f"fit the VAE {cfg['vae']['checkpoint']} (latent {vae.config.latent_channels}, "
                         f"{vae.config.levels} levels)")
    torch.manual_seed(seed)
    model = BDFFlow(model_cfg).to(device)
    torch.manual_seed(seed + rank)
    batches = build_batches(cfg, device, rank, world)
    # a flow warm-started onto another VAE keeps its weights but normalises by the new VAE's latents
    new_vae = resumed is not None and bool(args.vae) and trained_on_another_vae(resumed, vae)
    if new_vae:
        print(f"flow: {args.resume} carries another VAE than {args.vae}; its latent statistics are recomputed",
              flush=True)
    if resumed is not None and not new_vae:
        mean, std = resumed.extra["latent_mean"].to(device), resumed.extra["latent_std"].to(device)
    else:
        mean, std = latent_statistics(vae, batches, int(cfg.get("latent_stats_batches", 16)), device)
        if world > 1:                                   # every rank normalises alike
            import torch.distributed as dist
            dist.broadcast(mean, 0)
            dist.broadcast(std, 0)
    loss_cfg = cfg.get("loss", {})
    validator = FlowValidator(cfg, device, vae, mean, std) if cfg["data"].get("val") and rank == 0 else None
    trainer = Trainer("flow", cfg, model, batches, flow_loss_fn(vae, mean, std, float(loss_cfg.get("cond_drop", 0.1))),
                      args.out, device, rank, world, validate_fn=validator,
                      describe_batch=lambda b: (b.names, b.sparse.num_voxels),
                      extra_tensors={"latent_mean": mean, "latent_std": std, **vae_bundle_tensors(vae)},
                      progress=not args.no_progress)
    return run_training(trainer, args, len(batches.names))


if __name__ == "__main__":
    sys.exit(main())
