"""The VAE ablation table from run folders: one row per run, what it changed against a base
config, what it got for its time, and its last validation.

    python -m benchmarks.vae_ablation_table runs/vae_w_base runs/vae_w_lp30 --base vae_512 \\
        --card "H100, 4 runs sharing it" --out benchmarks/results/models/vae_ablations.md

Rows compare only when the runs had the same time on the same kind of card (``--card`` is
written into every row). Columns: the config keys that differ from ``--base`` (the model,
loss, optimiser and data sections, without the data paths), the first and last step of the
log, the training minutes (the last train line's ``time`` summed over the log's starts), the
median voxels/s, and the last validation (``val_field`` over every validation mesh; the vertex
F-scores over ``data.val_decode`` of them).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys

SECTIONS = ("model", "loss", "optim", "data")
SKIP = {("data", "train"), ("data", "val")}


def _flat(cfg: dict) -> dict:
    out = {}
    for sec in SECTIONS:
        for k, v in (cfg.get(sec) or {}).items():
            if (sec, k) not in SKIP:
                out[f"{sec}.{k}"] = v
    return out


def run_row(folder: str, base: dict) -> dict:
    """The table row of one run folder (its ``log.jsonl``)."""
    path = os.path.join(folder, "log.jsonl")
    if not os.path.exists(path):
        raise ValueError(f"{folder} has no log.jsonl")
    lines = [json.loads(line) for line in open(path) if line.strip()]
    starts = [r for r in lines if r.get("kind") == "start"]
    if not starts:
        raise ValueError(f"{path} has no start line")
    cfg = _flat(starts[-1]["config"])
    ref = _flat(base)
    changed = {k: v for k, v in cfg.items() if ref.get(k) != v}
    trains = [r for r in lines if r.get("kind") == "train"]
    vals = [r for r in lines if r.get("kind") == "val"]
    # training seconds: each start's segment ends at its last train line
    minutes, seg = 0.0, None
    for r in lines:
        if r.get("kind") == "start":
            minutes += (seg or 0.0) / 60
            seg = 0.0
        elif r.get("kind") == "train" and seg is not None:
            seg = float(r.get("time", seg))
    minutes += (seg or 0.0) / 60
    last = vals[-1] if vals else {}
    return {"run": os.path.basename(os.path.normpath(folder)), "changed": changed,
            "parameters": starts[-1].get("parameters"), "first_step": starts[0].get("step", 0),
            "last_step": max([r["step"] for r in trains + vals] or [starts[0].get("step", 0)]),
            "minutes": minutes,
            "voxels_per_s": statistics.median([r["voxels_per_s"] for r in trains if "voxels_per_s" in r] or [0]),
            "val_step": last.get("step"), "val_field": last.get("val_field"),
            "f05": last.get("val_f@0.5v"), "f1": last.get("val_f@1v")}


def render(rows: list[dict], card: str, base_name: str) -> str:
    def fmt(v, spec):
        return "-" if v is None else format(v, spec)
    L = [f"# VAE ablations (against `{base_name}`)", "",
         f"Card: {card}. Same time per row; compare rows only within one card and one budget.", "",
         "| run | changed | parameters | steps | train min | voxels/s | val step | val field | F@0.5V | F@1V |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ch = ", ".join(f"`{k}={json.dumps(v)}`" for k, v in sorted(r["changed"].items())) or "(base)"
        L.append(f"| {r['run']} | {ch} | {fmt(r['parameters'], ',')} | {r['first_step']}–{r['last_step']} | "
                 f"{r['minutes']:.1f} | {r['voxels_per_s'] / 1e6:.1f}M | {r['val_step'] or '-'} | "
                 f"{fmt(r['val_field'], '.4f')} | {fmt(r['f05'], '.3f')} | {fmt(r['f1'], '.3f')} |")
    return "\n".join(L) + "\n"


def main(argv=None) -> int:
    from bdf_warp.models.training import load_config
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="run folders (each with a log.jsonl)")
    ap.add_argument("--base", default="vae_512", help="the config the changes are counted against")
    ap.add_argument("--card", default="unknown card")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    rows = [run_row(f, load_config(args.base)) for f in args.runs]
    text = render(rows, args.card, args.base)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
