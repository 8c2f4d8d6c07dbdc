"""The model commands of ``bdf-warp``: train-vae, train-flow, vae-roundtrip, remesh, plot-log.

``bdf-warp`` is this module's :func:`main`: the codec's command line (``bdf_warp.cli``) with these
commands added, so that the codec itself never imports the models.
"""
from __future__ import annotations

import os
import sys
import time

from ..cli import _check_input, _check_output, _device, _print_table, load_mesh, main as codec_main
from ..cli import OUT_MESH_SUFFIXES, save_mesh


#: Commands whose arguments go straight to a module's own parser (``--help`` and every option
#: included), so ``bdf-warp train-vae ARGS`` is ``python -m bdf_warp.models.train_vae ARGS``.
PASSTHROUGH = {"train-vae": "train_vae", "train-flow": "train_flow"}
#: The validation curves ``plot-log`` draws by default (a run is judged by them: the training loss
#: is flat noise long before the F-scores stop moving).
VAL_KEYS = ("val_f@0.5v", "val_f@1v", "val_face_recall", "val_field")


def _passthrough(name: str, argv: list[str]) -> int:
    import importlib
    return importlib.import_module(f".{PASSTHROUGH[name]}", __package__).main(argv)


def cmd_train_vae(args) -> int:       # reached only through the codec parser's own help listing
    return _passthrough("train-vae", args.rest)


def cmd_train_flow(args) -> int:
    return _passthrough("train-flow", args.rest)


def cmd_vae_roundtrip(args) -> int:
    import torch

    import bdf_warp
    from bdf_warp import metrics
    from .remesh import load_vae
    from .vae import MODEL_DECODE_OPTIONS, estimate_vae_bytes, reconstruct
    _check_input(args.mesh)
    if args.output:
        _check_output(args.output, OUT_MESH_SUFFIXES)
    if args.png:
        _check_output(args.png, (".png",))
    device = _device(args.device)
    vae = load_vae(args.checkpoint, device)
    v, f = load_mesh(args.mesh)
    vn = bdf_warp.normalize(v)
    grid = bdf_warp.encode(torch.from_numpy(vn).to(device), torch.from_numpy(f).to(device), resolution=args.res,
                           aabb=[[-0.5] * 3, [0.5] * 3])
    from bdf_warp.encoder import InsufficientMemoryError, free_bytes_for
    need = estimate_vae_bytes(vae.config, len(grid), dtype_bytes=2 if device.type == "cuda" else 4)
    have = free_bytes_for(device, need)
    if need > have:
        raise InsufficientMemoryError(f"the VAE pass over {len(grid)} voxels needs about {need / 2**30:.2f} GiB on "
                                      f"{device} but {have / 2**30:.2f} GiB is free; lower --res")
    sync = (lambda: torch.cuda.synchronize(device)) if device.type == "cuda" else (lambda: None)
    exact = bdf_warp.decode(grid)
    sync()
    t0 = time.perf_counter()
    rec = reconstruct(vae, [grid])[0]
    sync()
    t_vae = time.perf_counter() - t0
    t0 = time.perf_counter()
    mesh = bdf_warp.decode(rec, MODEL_DECODE_OPTIONS)
    sync()
    t_dec = time.perf_counter() - t0
    voxel = float(grid.voxel_size.max())
    keys = ("cd", "hd", "nc", "f@0.5v", "f@1v", "f@2v", "f@3v", "face_recall", "face_precision", "faces_out")
    m_exact = metrics.compare(vn, f, exact.vertices, exact.triangles, exact.quads, voxel_size=voxel)
    m_vae = metrics.compare(vn, f, mesh.vertices, mesh.triangles, mesh.quads, voxel_size=voxel)
    print(f"{os.path.basename(args.mesh)}: {len(f)} faces, {len(grid)} voxels at {args.res}^3 on {device}; "
          f"VAE {t_vae * 1e3:.0f} ms, decode {t_dec * 1e3:.0f} ms ({vae.checkpoint_path}, step {vae.checkpoint_step})")
    print(f"  {'metric':<16}{'exact field':>14}{'VAE field':>14}")
    for k in keys:
        a, b = m_exact[k], m_vae[k]
        fmt = (lambda x: f"{x:14.6g}") if isinstance(a, float) else (lambda x: f"{x:14d}")
        print(f"  {k:<16}{fmt(a)}{fmt(b)}")
    scale = float(max(v.max(0) - v.min(0))) / 0.99999
    centre = (v.max(0) + v.min(0)) / 2
    if args.output:
        mesh.vertices = mesh.vertices * scale + torch.as_tensor(centre, device=mesh.vertices.device)
        save_mesh(mesh, args.output)
        print(f"wrote {args.output}")
    if args.png:
        from bdf_warp import render
        render.render_vae_roundtrip(vn, f, grid, rec, mesh, args.png,
                                    title=f"{os.path.basename(args.mesh)} @ {args.res}^3, VAE round trip")
        print(f"wrote {args.png}")
    return 0


def cmd_remesh(args) -> int:
    from bdf_warp.progress import ProgressBar
    from .remesh import RemeshPipeline, remesh, remesh_units
    _check_input(args.mesh)
    _check_output(args.output, OUT_MESH_SUFFIXES)
    if args.png:
        _check_output(args.png, (".png",))
    device = _device(args.device)
    bar = ProgressBar(2 + remesh_units(args.steps, not args.no_refine, args.candidates), "remesh", unit="stage")
    pipe = RemeshPipeline.from_checkpoints(args.vae, args.flow, device)
    bar.update(1, "models loaded")
    v, f = load_mesh(args.mesh)
    bar.update(1, f"{len(f)} faces read")
    mesh = remesh(v, f, resolution=args.res, steps=args.steps, seed=args.seed, faces_target=args.faces,
                  sampler=args.sampler, guidance=args.guidance, shift=args.shift, pipeline=pipe, device=device,
                  refine=not args.no_refine, progress=bar, candidates=args.candidates,
                  faces_tolerance=None if args.faces_tolerance < 0 else args.faces_tolerance)
    bar.close()
    rep = mesh.report["remesh"]
    rows = {"faces in": rep["faces_in"], "faces out": rep["faces_out"], "voxels": rep["voxels"],
            **({"seed kept": rep["seed"]} if rep["candidates"] else {}),
            "latent tokens": rep["latent_tokens"], **{f"{k} s": t for k, t in rep["times"].items()},
            "total s": rep["total_s"]}
    if rep["refine"]:
        r = rep["refine"]
        rows.update({"vertices projected": r["moved_vertices"], "fins removed": r["removed_fins"],
                     "holes filled": r["filled_holes"], "boundary edges left open": r["left_open"]["open_edges"]})
        b = r.get("face_budget")
        if b:
            rows["face budget"] = f"{b['action']}: {b['faces_before']} -> {b['faces_after']} faces" + (
                f" ({b['note']})" if b["note"] else "")
    _print_table(rows)
    save_mesh(mesh, args.output)
    print(f"wrote {args.output}")
    if args.png:
        from bdf_warp import render
        render.render_remesh(v, f, mesh, args.png, title=f"{os.path.basename(args.mesh)}: remesh, {args.steps} steps")
        print(f"wrote {args.png}")
    return 0


def cmd_plot_log(args) -> int:
    from .plots import plot_training_log
    logs = {}
    for spec in args.log:
        label, _, path = spec.rpartition("=")
        label = label or os.path.basename(os.path.dirname(os.path.abspath(path))) or path
        _check_input(path, (".jsonl", ".json"))
        logs.setdefault(label, []).append(path)
    _check_output(args.output, (".png",))
    plot_training_log(logs, args.output, train_keys=args.train, val_keys=args.val, title=args.title)
    print(f"wrote {args.output}")
    return 0


def add_model_commands(sub) -> None:
    """Register the model commands on a ``bdf-warp`` subparser set."""
    import argparse
    for name, func, hlp in (("train-vae", cmd_train_vae, "train the BDF VAE (see --help)"),
                            ("train-flow", cmd_train_flow, "train the BDF flow model (see --help)")):
        t = sub.add_parser(name, help=hlp, add_help=False)
        t.add_argument("rest", nargs=argparse.REMAINDER)
        t.set_defaults(func=func)
    r = sub.add_parser("vae-roundtrip", help="encode -> VAE -> decode a mesh: metrics table, mesh, picture")
    r.add_argument("mesh")
    r.add_argument("-o", "--output", help="write the decoded mesh here")
    r.add_argument("--res", type=int, default=512)
    r.add_argument("--checkpoint", help="VAE checkpoint (default: the shipped checkpoints/vae_512.safetensors)")
    r.add_argument("--png", help="side-by-side picture: original, field, VAE field, decoded")
    r.add_argument("--device", default="auto")
    r.set_defaults(func=cmd_vae_roundtrip)
    p = sub.add_parser("plot-log", help="training curves (PNG) from log.jsonl files")
    p.add_argument("log", nargs="+", help="[label=]path/to/log.jsonl; a label given twice joins its logs")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--train", nargs="*", default=["loss", "excess"], help="train keys, one panel each")
    p.add_argument("--val", nargs="*", default=list(VAL_KEYS),
                   help="validation keys, one panel each (those the logs hold; default: %(default)s)")
    p.add_argument("--title", default="")
    p.set_defaults(func=cmd_plot_log)
    m = sub.add_parser("remesh", help="any mesh -> an artist-style native mesh (flow model + VAE + codec)")
    m.add_argument("mesh")
    m.add_argument("-o", "--output", required=True)
    m.add_argument("--faces", type=float, help="target face count (the density condition; the refined output is "
                                               "then decimated or split to within --faces-tolerance of it)")
    m.add_argument("--faces-tolerance", type=float, default=0.15,
                   help="with --faces: how far off (a fraction) the flow's count may stay (negative: as it comes)")
    m.add_argument("--steps", type=int, default=25)
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--candidates", type=int, default=1,
                   help="make this many samples (seeds --seed, --seed + 1, ...) and keep the one closest to the input")
    m.add_argument("--sampler", choices=["euler", "heun"], default="euler")
    m.add_argument("--guidance", type=float, default=1.0, help="guidance scale on --faces (1: none)")
    m.add_argument("--shift", type=float, default=1.0, help="sampler timestep shift (1: uniform steps)")
    m.add_argument("--res", type=int, default=512)
    m.add_argument("--vae", help="VAE checkpoint (default: the shipped one)")
    m.add_argument("--flow", help="flow checkpoint (default: the shipped one)")
    m.add_argument("--no-refine", action="store_true",
                   help="keep the decoded mesh as it is (no projection onto the input, fin removal, hole filling)")
    m.add_argument("--png", help="side-by-side picture of input and output (wireframes)")
    m.add_argument("--device", default="auto")
    m.set_defaults(func=cmd_remesh)


def main(argv=None) -> int:
    """The ``bdf-warp`` console script: codec and model commands."""
    from .checkpoint import CheckpointError
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        if argv[:1] and argv[0] in PASSTHROUGH:
            # argparse's REMAINDER positional does not take arguments that start with "--"
            return _passthrough(argv[0], argv[1:])
        return codec_main(argv, extensions=(add_model_commands,))
    except (FileNotFoundError, CheckpointError) as e:
        print(f"bdf-warp: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
