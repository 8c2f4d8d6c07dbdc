"""The VAE training loop as ``bdf-warp train-vae`` runs it, timed and profiled where the fixed-batch
step (``profile_vae_step``) is not: on-the-fly encoding and augmentation, batching under the voxel
budget, the Trainer's checks, EMA and logging.

    python -m benchmarks.profile_train_loop --train-pack .device_data/train.npz --max-voxels 1500000 3000000 \
        --out-md train_loop.md --out-json train_loop.json

For each ``--max-voxels`` budget (``data.max_voxels``): ``--warmup`` steps, then ``--steps`` steps
timed end to end (voxels/s as the training log counts them, and the data share); then
``--profile-steps`` steps under ``torch.profiler`` (the GPU's kernel time against the wall: how
busy the card is) and under ``cProfile`` (where the host's time goes, by function); and one step
with ``torch.cuda.set_sync_debug_mode("warn")``, its synchronisations grouped by the first
bdf_warp frame of their stack. Warp's own synchronisations (``wp.synchronize``, reading arrays
back) are not torch's and show only in the cProfile table.
"""
from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import sys
import tempfile
import time
import traceback
import warnings
from collections import Counter

import torch


def _sync(dev):
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def build_trainer(config: str, train_pack: str, max_voxels: int, dev: torch.device, out_dir: str, sets=()):
    from bdf_warp.models.data_sources import build_batches
    from bdf_warp.models.losses import LossConfig
    from bdf_warp.models.train_vae import describe, vae_loss_fn
    from bdf_warp.models.training import Trainer, apply_overrides, load_config
    from bdf_warp.models.vae import BDFVAE, VAEConfig
    cfg = apply_overrides(load_config(config), [f"data.max_voxels={max_voxels}", *sets])
    cfg["data"]["train"] = {"pack": train_pack}
    cfg["data"]["val"] = None
    torch.manual_seed(0)
    model = BDFVAE(VAEConfig.from_dict(cfg["model"])).to(dev)
    loss_cfg = LossConfig.from_dict(cfg["loss"])
    batches = build_batches(cfg, dev, 0, 1)
    return Trainer("vae", cfg, model, batches, vae_loss_fn(loss_cfg), out_dir, dev, 0, 1,
                   validate_fn=None, describe_batch=describe, progress=False)


def _steps(trainer, it, n) -> dict:
    voxels, data_s = 0, 0.0
    _sync(trainer.device)
    t0 = time.perf_counter()
    for _ in range(n):
        a = time.perf_counter()
        batch = next(it)
        data_s += time.perf_counter() - a
        rec = trainer.train_step(batch, sync_scalars=False)
        if rec is not None:
            voxels += rec["voxels"]
    _sync(trainer.device)
    wall = time.perf_counter() - t0
    return {"steps": n, "wall_s": wall, "step_ms": wall / n * 1e3, "data_ms": data_s / n * 1e3,
            "voxels_per_step": voxels / n, "voxels_per_s": voxels / wall}


def _gpu_busy(trainer, it, n, dev) -> dict:
    from torch.profiler import ProfilerActivity, profile
    if dev.type != "cuda":
        return {}
    _sync(dev)
    t0 = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        for _ in range(n):
            trainer.train_step(next(it), sync_scalars=False)
        _sync(dev)
    wall = time.perf_counter() - t0
    ev = prof.key_averages()
    kernels = sum(getattr(e, "self_device_time_total", 0) for e in ev) / 1e6
    top = sorted(ev, key=lambda e: -getattr(e, "self_device_time_total", 0))[:12]
    return {"profiled_wall_ms_per_step": wall / n * 1e3, "kernel_ms_per_step": kernels / n * 1e3,
            "gpu_busy": kernels / wall,
            "top_cuda": [{"name": e.key[:90], "calls_per_step": e.count / n,
                          "ms_per_step": e.self_device_time_total / 1e3 / n} for e in top]}


def _host_profile(trainer, it, n, top=25) -> list[dict]:
    pr = cProfile.Profile()
    pr.enable()
    for _ in range(n):
        trainer.train_step(next(it), sync_scalars=False)
    _sync(trainer.device)
    pr.disable()
    st = pstats.Stats(pr, stream=io.StringIO())
    rows = []
    for (file, line, fn), (cc, nc, tt, ct, _) in st.stats.items():
        rows.append({"function": f"{os.path.basename(file)}:{line}:{fn}" if line else fn,
                     "calls_per_step": nc / n, "self_ms_per_step": tt / n * 1e3, "cum_ms_per_step": ct / n * 1e3})
    return sorted(rows, key=lambda r: -r["self_ms_per_step"])[:top]


def _sync_sources(trainer, it, dev) -> dict:
    if dev.type != "cuda":
        return {}
    sources = Counter()
    orig = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if "synchroniz" not in str(message):
            return
        frames = [f for f in traceback.extract_stack()[:-1] if "bdf_warp" in f.filename or "/models/" in f.filename]
        f = frames[-1] if frames else None
        sources[f"{os.path.basename(f.filename)}:{f.lineno} {f.line}"[:120] if f else "outside bdf_warp"] += 1

    warnings.showwarning = show
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("always")
            warnings.showwarning = show
            torch.cuda.set_sync_debug_mode("warn")
            try:
                trainer.train_step(next(it), sync_scalars=False)
            finally:
                torch.cuda.set_sync_debug_mode("default")
    finally:
        warnings.showwarning = orig
    return {"syncs_per_step": sum(sources.values()), "sources": sources.most_common()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="vae_512")
    ap.add_argument("--train-pack", required=True)
    ap.add_argument("--max-voxels", type=int, nargs="+", default=[1_500_000])
    ap.add_argument("--set", action="append", default=[], help="config overrides, as train-vae's --set")
    ap.add_argument("--warmup", type=int, default=15)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--profile-steps", type=int, default=8)
    ap.add_argument("--device")
    ap.add_argument("--out-json")
    ap.add_argument("--out-md")
    args = ap.parse_args(argv)
    dev = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    results = []
    for mv in args.max_voxels:
        with tempfile.TemporaryDirectory() as tmp:
            tr = build_trainer(args.config, args.train_pack, mv, dev, tmp, args.set)
            it = iter(tr.batches)
            _steps(tr, it, args.warmup)
            r = {"max_voxels": mv, **_steps(tr, it, args.steps)}
            r.update(_gpu_busy(tr, it, args.profile_steps, dev))
            r["host"] = _host_profile(tr, it, args.profile_steps)
            r.update(_sync_sources(tr, it, dev))
            if dev.type == "cuda":
                r["peak_mem_gib"] = torch.cuda.max_memory_allocated(dev) / 2 ** 30
                torch.cuda.reset_peak_memory_stats(dev)
            results.append(r)
            print(json.dumps({k: v for k, v in r.items() if k not in ("host", "top_cuda", "sources")}),
                  file=sys.stderr, flush=True)
            del tr, it
            if dev.type == "cuda":
                torch.cuda.empty_cache()
    out = {"gpu": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu", "config": args.config,
           "torch": torch.__version__, "rows": results}
    if args.out_json:
        with open(args.out_json, "w") as f:
            json.dump(out, f, indent=1)
    if args.out_md:
        with open(args.out_md, "w") as f:
            f.write(render_md(out))
    print(render_md(out))
    return 0


def render_md(out: dict) -> str:
    L = [f"# The VAE training loop ({out['gpu']}, `{out['config']}`)", "",
         "`python -m benchmarks.profile_train_loop`: the Trainer's own steps with on-the-fly encoding, "
         "augmentation and batching; `gpu busy` is the profiled kernel time over the wall.", "",
         "| max_voxels | voxels/step | step ms | data ms | voxels/s | gpu busy | torch syncs/step | peak GiB |",
         "|---|---|---|---|---|---|---|---|"]
    for r in out["rows"]:
        busy = f"{100 * r['gpu_busy']:.0f}%" if "gpu_busy" in r else "-"
        L.append(f"| {r['max_voxels']:,} | {r['voxels_per_step'] / 1e6:.2f}M | {r['step_ms']:.1f} | {r['data_ms']:.1f} | "
                 f"{r['voxels_per_s'] / 1e6:.1f}M | {busy} | {r.get('syncs_per_step', '-')} | "
                 f"{r.get('peak_mem_gib', 0):.1f} |")
    for r in out["rows"]:
        L += ["", f"## max_voxels {r['max_voxels']:,}: host time by function (cProfile, per step)", "",
              "| function | calls | self ms | cumulative ms |", "|---|---|---|---|"]
        L += [f"| `{h['function'][:80]}` | {h['calls_per_step']:.0f} | {h['self_ms_per_step']:.2f} | "
              f"{h['cum_ms_per_step']:.2f} |" for h in r["host"][:15]]
        if r.get("sources"):
            L += ["", "Host synchronisations of one step, by source:", ""]
            L += [f"- {n}× `{s}`" for s, n in r["sources"]]
        if r.get("top_cuda"):
            L += ["", "Top CUDA ops:", "", "| op | calls | ms |", "|---|---|---|"]
            L += [f"| `{t['name'][:80]}` | {t['calls_per_step']:.0f} | {t['ms_per_step']:.2f} |" for t in r["top_cuda"]]
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    sys.exit(main())
