"""A VAE training step profiled, old convolution against new, and the committed checkpoint's
validation loss through both.

    python -m benchmarks.profile_vae_step --pack .device_data/train.npz --val-pack .device_data/val16.npz \
        --checkpoint checkpoints/vae_512.safetensors --res 512 --out-md train_step.md --out-json train_step.json

The batch is the first meshes of ``--pack`` encoded at ``--res`` (no augmentation) until
``--voxels`` voxels, one fixed batch so both implementations see the same work. For each
``--impls`` (the convolutions' ``impl``) it times, median of ``--reps`` steps after warm-up, the
forward with the loss, the backward and the optimiser step (each synchronised), counts the
host synchronisations of one step (``torch.cuda.set_sync_debug_mode``), and lists the top CUDA
ops of a ``torch.profiler`` trace of ``--profile-steps`` steps. The data pipeline (on-the-fly
encoding and augmentation) is not in these figures; the training log's ``voxels_per_s`` has it.

``--checkpoint``: the VAE's loss on every ``--val-pack`` mesh (no sampling, bf16 autocast)
through each implementation, and the largest difference.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import warnings

import torch


def _sync(dev):
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def _encode_batch(pack_path, res, voxels, dev):
    import bdf_warp
    from bdf_warp.data import collate
    from bdf_warp.meshpack import MeshPack
    pack = MeshPack(pack_path)
    grids, names, total = [], [], 0
    for i in range(len(pack)):
        v, f = pack.mesh(i)
        g = bdf_warp.encode(torch.from_numpy(v).to(dev), torch.from_numpy(f).to(dev), resolution=res,
                            aabb=[[-0.5] * 3, [0.5] * 3])
        grids.append(g)
        names.append(pack.names[i])
        total += len(g)
        if voxels and total >= voxels:
            break
    return grids, names


def set_impl(model, impl: str) -> None:
    from bdf_warp.models.sparse import SparseConv3d
    for m in model.modules():
        if isinstance(m, SparseConv3d):
            m.impl = impl


def _loss(model, batch, loss_cfg):
    from bdf_warp.models.losses import vae_loss
    from bdf_warp.models.sparse import SparseTensor
    from bdf_warp.models.vae import BDF_COLUMNS, INTERSECTED_COLUMNS
    x = SparseTensor.from_batch(batch)
    out = model(x)
    f = batch.features
    return vae_loss(out.logits, out.mean, out.logvar, f[:, BDF_COLUMNS], f[:, INTERSECTED_COLUMNS] > 0, loss_cfg)


def train_step(model, opt, batch, loss_cfg, dev) -> None:
    """One forward (bf16 autocast on CUDA) + backward + optimiser step."""
    with torch.autocast("cuda", dtype=torch.bfloat16, enabled=dev.type == "cuda"):
        loss = _loss(model, batch, loss_cfg)["loss"]
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def time_steps(model, opt, batch, loss_cfg, dev, reps: int, warmup: int = 3) -> dict:
    amp = torch.autocast("cuda", dtype=torch.bfloat16, enabled=dev.type == "cuda")
    ph = {"forward": [], "backward": [], "optimizer": [], "step": []}
    for i in range(warmup + reps):
        _sync(dev)
        t0 = time.perf_counter()
        with amp:
            loss = _loss(model, batch, loss_cfg)["loss"]
        _sync(dev)
        t1 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        _sync(dev)
        t2 = time.perf_counter()
        opt.step()
        _sync(dev)
        t3 = time.perf_counter()
        if i >= warmup:
            for k, v in (("forward", t1 - t0), ("backward", t2 - t1), ("optimizer", t3 - t2), ("step", t3 - t0)):
                ph[k].append(v)
    # the same steps back to back, no timing syncs: what a training loop sees
    _sync(dev)
    t0 = time.perf_counter()
    for _ in range(reps):
        train_step(model, opt, batch, loss_cfg, dev)
    _sync(dev)
    free = (time.perf_counter() - t0) / reps
    out = {f"{k}_ms": statistics.median(v) * 1e3 for k, v in ph.items()}
    out["unsynced_step_ms"] = free * 1e3
    out["voxels_per_s"] = batch.num_voxels / free
    return out


def count_syncs(model, opt, batch, loss_cfg, dev) -> int:
    """Host synchronisations in one forward + backward + optimiser step (CUDA only)."""
    if dev.type != "cuda":
        return -1
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            train_step(model, opt, batch, loss_cfg, dev)
        finally:
            torch.cuda.set_sync_debug_mode("default")
    return sum("synchroniz" in str(x.message) for x in w)


def profile_ops(model, opt, batch, loss_cfg, dev, steps: int, top: int) -> dict:
    from torch.profiler import ProfilerActivity, profile
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if dev.type == "cuda" else [])
    with profile(activities=acts) as prof:
        for _ in range(steps):
            train_step(model, opt, batch, loss_cfg, dev)
        _sync(dev)
    ev = prof.key_averages()
    key = "self_device_time_total" if dev.type == "cuda" else "self_cpu_time_total"
    total = sum(getattr(e, key, 0) for e in ev) or 1
    rows = sorted(ev, key=lambda e: -getattr(e, key, 0))[:top]
    return {"total_ms_per_step": total / 1e3 / steps,
            "ops": [{"name": e.key[:90], "calls_per_step": e.count / steps, "ms_per_step": getattr(e, key) / 1e3 / steps,
                     "share": getattr(e, key) / total} for e in rows]}


@torch.no_grad()
def checkpoint_loss(path, val_pack, res, dev, impls) -> dict:
    from bdf_warp.models.losses import LossConfig
    from bdf_warp.models.checkpoint import load_checkpoint
    from bdf_warp.data import collate
    from bdf_warp.models.remesh import load_vae
    vae = load_vae(path, dev)
    ck = load_checkpoint(path, "vae")
    loss_cfg = LossConfig.from_dict(ck.config.get("loss", {}))
    grids, names = _encode_batch(val_pack, res, 0, dev)
    out = {"checkpoint": path, "step": ck.step, "meshes": len(grids)}
    per = {}
    for impl in impls:
        set_impl(vae, impl)
        vals = []
        for g in grids:
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=dev.type == "cuda"):
                r = _loss_eval(vae, collate([g]), loss_cfg)
            vals.append(float(r["field"]))
        per[impl] = vals
        out[f"{impl}_field_loss"] = sum(vals) / len(vals)
    if len(impls) == 2:
        a, b = per[impls[0]], per[impls[1]]
        out["max_abs_diff"] = max(abs(x - y) for x, y in zip(a, b))
        out["max_rel_diff"] = max(abs(x - y) / max(abs(y), 1e-12) for x, y in zip(a, b))
    return out


def _loss_eval(vae, batch, loss_cfg):
    from bdf_warp.models.losses import vae_loss
    from bdf_warp.models.sparse import SparseTensor
    from bdf_warp.models.vae import BDF_COLUMNS, INTERSECTED_COLUMNS
    out = vae(SparseTensor.from_batch(batch), sample=False)
    f = batch.features
    return vae_loss(out.logits, out.mean, out.logvar, f[:, BDF_COLUMNS], f[:, INTERSECTED_COLUMNS] > 0, loss_cfg)


def _markdown(res: dict) -> str:
    lines = [f"# A VAE training step, old convolution against new ({res['gpu']})", "",
             f"`python -m benchmarks.profile_vae_step` at {res['resolution']}^3, config `{res['config']}` "
             f"({res['parameters'] / 1e6:.2f}M parameters), one fixed batch of {res['meshes']} training meshes, "
             f"{res['voxels']:,} voxels, bf16 autocast, AdamW. Medians of {res['reps']} steps after warm-up; "
             "`unsynced` is the same steps back to back without timing syncs (what the training loop sees). "
             "The data pipeline is not included.", "",
             "| conv impl | forward ms | backward ms | optimizer ms | step ms | unsynced step ms | voxels/s | host syncs/step |",
             "|---|---|---|---|---|---|---|---|"]
    for impl, r in res["impls"].items():
        lines.append(f"| {impl} | {r['forward_ms']:.1f} | {r['backward_ms']:.1f} | {r['optimizer_ms']:.1f} | "
                     f"{r['step_ms']:.1f} | {r['unsynced_step_ms']:.1f} | {r['voxels_per_s'] / 1e6:.1f}M | {r['syncs']} |")
    for impl, r in res["impls"].items():
        p = r["profile"]
        lines += ["", f"## Top CUDA ops, `{impl}` ({p['total_ms_per_step']:.1f} ms of kernels per step)", "",
                  "| op | calls/step | ms/step | share |", "|---|---|---|---|"]
        for o in p["ops"]:
            lines.append(f"| `{o['name']}` | {o['calls_per_step']:.0f} | {o['ms_per_step']:.2f} | {100 * o['share']:.1f}% |")
    if "checkpoint" in res:
        c = res["checkpoint"]
        lines += ["", "## The committed checkpoint through both paths", "",
                  f"`{c['checkpoint']}` (step {c['step']}), the field loss on {c['meshes']} val16 meshes, bf16 autocast:",
                  ""] + [f"- `{k[:-11]}`: {v:.6f}" for k, v in c.items() if k.endswith("_field_loss")]
        if "max_abs_diff" in c:
            lines.append(f"- largest per-mesh difference: {c['max_abs_diff']:.2e} ({100 * c['max_rel_diff']:.3f} %)")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from bdf_warp.data import collate
    from bdf_warp.models.losses import LossConfig
    from bdf_warp.models.training import load_config
    from bdf_warp.models.vae import BDFVAE, VAEConfig
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pack", required=True)
    ap.add_argument("--val-pack")
    ap.add_argument("--checkpoint")
    ap.add_argument("--config", default="vae_512")
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--voxels", type=int, default=1_150_000)
    ap.add_argument("--impls", nargs="+", default=["scatter", "fused"])
    ap.add_argument("--reps", type=int, default=8)
    ap.add_argument("--profile-steps", type=int, default=3)
    ap.add_argument("--top", type=int, default=12)
    ap.add_argument("--device")
    ap.add_argument("--out-md")
    ap.add_argument("--out-json")
    args = ap.parse_args(argv)
    dev = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    cfg = load_config(args.config)
    grids, names = _encode_batch(args.pack, args.res, args.voxels, dev)
    batch = collate(grids)
    loss_cfg = LossConfig.from_dict(cfg.get("loss", {}))
    torch.manual_seed(0)
    model = BDFVAE(VAEConfig.from_dict(cfg["model"])).to(dev)
    res = {"gpu": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu", "config": args.config,
           "resolution": args.res, "meshes": len(names), "voxels": batch.num_voxels, "reps": args.reps,
           "parameters": sum(p.numel() for p in model.parameters()), "impls": {}}
    for impl in args.impls:
        set_impl(model, impl)
        opt = torch.optim.AdamW(model.parameters(), lr=1e-5)
        r = time_steps(model, opt, batch, loss_cfg, dev, args.reps)
        r["syncs"] = count_syncs(model, opt, batch, loss_cfg, dev)
        r["profile"] = profile_ops(model, opt, batch, loss_cfg, dev, args.profile_steps, args.top)
        res["impls"][impl] = r
        print(json.dumps({impl: {k: v for k, v in r.items() if k != "profile"}}), file=sys.stderr, flush=True)
    if args.checkpoint and args.val_pack:
        res["checkpoint"] = checkpoint_loss(args.checkpoint, args.val_pack, args.res, dev, args.impls)
        print(json.dumps(res["checkpoint"]), file=sys.stderr, flush=True)
    md = _markdown(res)
    print(md)
    if args.out_md:
        open(args.out_md, "w").write(md)
    if args.out_json:
        open(args.out_json, "w").write(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
