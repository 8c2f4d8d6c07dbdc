"""``remesh``: any dense mesh in, an artist-style native mesh out.

    import bdf_warp.models as bm
    mesh = bm.remesh(vertices, faces, resolution=512, steps=25, seed=0)     # -> bdf_warp.BDFMesh
    mesh.report["times"]                                                   # seconds per stage

Stages: normalise into TRELLIS.2's cube -> ``bdf_warp.encode`` (the input's shape: its voxels, dual
vertices and intersection flags; its own BDF is ignored) -> the flow's shape encoder -> sample a
BDF latent (rectified flow, Euler/Heun, seeded) -> the VAE decoder on the input's voxels ->
``bdf_warp.decode`` -> refined against the input (``models.refine``) -> back to the input's frame.

Checkpoints default to the shipped ``checkpoints/vae_512.safetensors`` and
``checkpoints/flow_512.safetensors`` (``BDF_WARP_CHECKPOINTS`` names another folder).
"""
from __future__ import annotations

import contextlib
import os
import time
import warnings
from typing import Any

import numpy as np
import torch

from .candidates import hausdorff_to_input, sample_surface_torch
from .checkpoint import load_checkpoint
from .flow import BDFFlow, FlowConfig, sample
from .face_budget import fit_face_budget
from .refine import refine_to_surface
from .sparse import SparseTensor
from .vae import REMESH_DECODE_OPTIONS, SHAPE_COLUMNS, BDFVAE, VAEConfig, estimate_vae_bytes

HOW_TO_GET = ("the shipped checkpoints live in the repository's checkpoints/ folder (a clone of the "
              "repository has them; a wheel does not): set BDF_WARP_CHECKPOINTS to that folder, or train "
              "your own with `bdf-warp train-vae` / `bdf-warp train-flow` and pass its release.safetensors")


def checkpoint_dir() -> str:
    """Where the shipped checkpoints are looked for: ``$BDF_WARP_CHECKPOINTS``, else the
    repository's ``checkpoints/`` beside ``models/``."""
    env = os.environ.get("BDF_WARP_CHECKPOINTS")
    if env:
        return env
    return os.path.join(os.path.dirname(os.path.dirname(os.path.realpath(__file__))), "checkpoints")


def default_checkpoint(kind: str) -> str:
    """Path of the shipped ``vae_512`` / ``flow_512`` checkpoint."""
    return os.path.join(checkpoint_dir(), f"{kind}_512.safetensors")


def _device(device: Any) -> torch.device:
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def load_vae(path: str | None = None, device: Any = None, use_ema: bool = True) -> BDFVAE:
    """The VAE of a checkpoint (EMA weights by default), in eval mode on ``device``."""
    path = path or default_checkpoint("vae")
    ck = load_checkpoint(path, "vae", hint=HOW_TO_GET)
    vae = BDFVAE(VAEConfig.from_dict(ck.config.get("model", {})))
    ck.load_model(vae, use_ema=use_ema)
    vae.checkpoint_path, vae.checkpoint_step = path, ck.step
    return vae.to(_device(device)).eval()


# A flow checkpoint carries the frozen VAE it was trained on (its latents are that VAE's), so a
# later VAE checkpoint cannot silently pair with an old flow: tensors "extra/vae/<name>" (EMA
# weights) and config["vae"]["model"] (the VAE's model config).
BUNDLED_VAE = "vae/"


def vae_bundle_tensors(vae: BDFVAE) -> dict:
    """name -> Tensor of ``vae``'s weights for a flow checkpoint's extras (``BUNDLED_VAE`` prefix).
    bf16 when every weight is exactly a bf16 value (a VAE loaded from a release), else float32."""
    out = {}
    for name, t in vae.state_dict().items():
        t = t.detach().cpu()
        if t.is_floating_point():
            t = t.float()
            b = t.to(torch.bfloat16)
            t = b if torch.equal(b.float(), t) else t
        out[BUNDLED_VAE + name] = t.contiguous()
    return out


def same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    """Whether two modules hold the same parameter and buffer names with equal values."""
    mine, theirs = a.state_dict(), b.state_dict()
    return set(mine) == set(theirs) and all(torch.equal(mine[k], theirs[k].to(mine[k].device)) for k in mine)


def trained_on_another_vae(ck, vae: BDFVAE) -> bool:
    """Whether the flow checkpoint ``ck`` (a loaded ``Checkpoint``) learnt other latents than ``vae``'s: told
    by the encoder weights it carries (the latents are the encoder's: a VAE whose decoder was trained on with
    the encoder frozen still fits the flow), or, for a flow that carries none, by its VAE's step."""
    carried = bundled_vae(ck, next(vae.parameters()).device)
    if carried is not None:
        return not same_weights(vae.encoder, carried.encoder)
    return ck.config.get("vae", {}).get("step") not in (None, vae.checkpoint_step)


def bundled_vae(ck, device: Any = None) -> BDFVAE | None:
    """The VAE a flow checkpoint (a loaded ``Checkpoint``) carries, or None for one without."""
    from .checkpoint import CheckpointError
    weights = {k[len(BUNDLED_VAE):]: v for k, v in ck.extra.items() if k.startswith(BUNDLED_VAE)}
    if not weights:
        return None
    model_cfg = ck.config.get("vae", {}).get("model")
    if model_cfg is None:
        raise CheckpointError(f"{ck.path}: it carries VAE weights but no config['vae']['model']")
    vae = BDFVAE(VAEConfig.from_dict(model_cfg))
    own = vae.state_dict()
    if set(own) != set(weights):
        raise CheckpointError(f"{ck.path}: its VAE weights do not fit its config['vae']['model']")
    vae.load_state_dict({k: weights[k].to(own[k].dtype) for k in own})
    vae.checkpoint_path = f"{ck.path} (bundled: {ck.config['vae'].get('checkpoint', '?')})"
    vae.checkpoint_step = ck.config["vae"].get("step")
    return vae.to(_device(device)).eval()


def _flow_from_checkpoint(ck, device: torch.device):
    from .checkpoint import CheckpointError
    flow = BDFFlow(FlowConfig.from_dict(ck.config.get("model", {})))
    ck.load_model(flow, use_ema=True)
    if "latent_mean" not in ck.extra or "latent_std" not in ck.extra:
        raise CheckpointError(f"{ck.path}: a flow checkpoint without latent statistics (latent_mean/latent_std)")
    flow.checkpoint_path, flow.checkpoint_step = ck.path, ck.step
    return flow.to(device).eval(), ck.extra["latent_mean"].float().to(device), ck.extra["latent_std"].float().to(device)


def load_flow(path: str | None = None, device: Any = None, use_ema: bool = True):
    """``(flow model, latent_mean (C,), latent_std (C,), config dict)`` of a flow checkpoint."""
    path = path or default_checkpoint("flow")
    ck = load_checkpoint(path, "flow", hint=HOW_TO_GET)
    if not use_ema:
        ck.ema = {}
    flow, mean, std = _flow_from_checkpoint(ck, _device(device))
    return flow, mean, std, ck.config


def attach_vae(flow_path: str, vae_path: str, out: str) -> int:
    """Write ``out``: the flow checkpoint ``flow_path`` with the VAE of ``vae_path`` (EMA weights)
    bundled in, for a flow trained before checkpoints carried their VAE, or in place of the VAE it
    carries when the two share the encoder (a decoder trained on with the encoder frozen). Returns the
    file's size. Raises ValueError for a VAE whose encoder differs from the carried one's."""
    from .checkpoint import save_checkpoint
    ck = load_checkpoint(flow_path, "flow", hint=HOW_TO_GET)
    vae = load_vae(vae_path, "cpu")
    carries_one = any(k.startswith(BUNDLED_VAE) for k in ck.extra)     # (without building it twice)
    if carries_one and trained_on_another_vae(ck, vae):
        raise ValueError(f"{flow_path} was trained on another encoder's latents than {vae_path}'s; a flow pairs "
                         f"only with a VAE of the same encoder (train the flow on the new VAE instead)")
    flow = BDFFlow(FlowConfig.from_dict(ck.config.get("model", {})))
    ck.load_model(flow)
    config = dict(ck.config)
    config["vae"] = dict(config.get("vae", {}), checkpoint=os.path.basename(vae_path), model=vae.config.to_dict(),
                         step=vae.checkpoint_step)
    extra = {k: v for k, v in ck.extra.items() if not k.startswith(BUNDLED_VAE) and not k.startswith("rng_")}
    extra.update(vae_bundle_tensors(vae))
    return save_checkpoint(out, kind="flow", config=config, model=flow, ema=ck.ema, step=ck.step, state=ck.state,
                           extra_tensors=extra, precision=ck.precision)


class RemeshPipeline:
    """A VAE and a flow model with the flow's latent statistics, on one device.

    Args:
        vae: BDFVAE. flow: BDFFlow. latent_mean, latent_std: Tensor (C,) (the flow's normalisation).
    """

    def __init__(self, vae: BDFVAE, flow: BDFFlow, latent_mean: torch.Tensor, latent_std: torch.Tensor):
        if vae.config.latent_channels != flow.config.latent_channels:
            raise ValueError(f"the VAE's latent has {vae.config.latent_channels} channels but the flow's "
                             f"{flow.config.latent_channels}")
        if vae.config.levels != flow.config.levels:
            raise ValueError(f"the VAE has {vae.config.levels} stride-2 levels but the flow's shape encoder "
                             f"{flow.config.levels}")
        self.vae, self.flow = vae.eval(), flow.eval()
        self.latent_mean, self.latent_std = latent_mean, latent_std

    @classmethod
    def from_checkpoints(cls, vae: str | None = None, flow: str | None = None, device: Any = None):
        """The flow of ``flow`` (default: the shipped one) with the VAE it carries; ``vae`` (a
        checkpoint path) replaces that VAE, and is the VAE of a flow that carries none (default:
        the shipped VAE)."""
        dev = _device(device)
        ck = load_checkpoint(flow or default_checkpoint("flow"), "flow", hint=HOW_TO_GET)
        f, mu, sd = _flow_from_checkpoint(ck, dev)
        if vae is None:
            return cls(bundled_vae(ck, dev) or load_vae(None, dev), f, mu, sd)
        v = load_vae(vae, dev)
        # the flow's latents are its VAE's: another VAE decodes them into noise-like fields
        if trained_on_another_vae(ck, v):
            warnings.warn(f"{ck.path} was trained on the latents of a step-{ck.config.get('vae', {}).get('step')} "
                          f"VAE, and {vae} (step {v.checkpoint_step}) is another one; leave the VAE out to use the "
                          f"one the flow carries", stacklevel=2)
        return cls(v, f, mu, sd)

    @property
    def device(self) -> torch.device:
        return next(self.vae.parameters()).device

    def _autocast(self):
        if self.device.type == "cuda":
            return torch.autocast("cuda", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    @torch.no_grad()
    def generate(self, grid, *, steps: int = 25, sampler: str = "euler", seed: int = 0,
                 faces_target: float | None = None, guidance: float = 1.0, shift: float = 1.0,
                 times: dict | None = None, on_step=None):
        """A generated BDF on a shape's grid: the grid with its BDF replaced (bdf (N, 3) float32).

        Args:
            grid: BDFGrid on the pipeline's device (its ``bdf`` is not read).
            faces_target: desired face count (the density condition), or None.
            shift: the sampler's timestep shift (``models.flow.sample``; 1: a uniform grid).
            times: optional dict that receives the stage times in seconds.
            on_step: optional ``on_step(done, steps)`` after each sampler step.
        """
        from ..data import collate
        from ..grid import BDFGrid
        times = {} if times is None else times
        sync = (lambda: torch.cuda.synchronize(self.device)) if self.device.type == "cuda" else (lambda: None)
        t0 = time.perf_counter()
        batch = collate([grid])
        x = SparseTensor.from_batch(batch)
        shape = x.feats[:, SHAPE_COLUMNS]
        with self._autocast():
            cond = self.flow.encode_shape(shape, x.structure)
        sync()
        times["shape_encoder"] = time.perf_counter() - t0
        density = None
        if faces_target is not None:
            if not np.isfinite(faces_target) or faces_target < 1:
                raise ValueError(f"faces_target must be a number >= 1, got {faces_target!r}")
            density = torch.tensor([float(np.log(faces_target))], device=self.device)
        t0 = time.perf_counter()
        with self._autocast():
            z = sample(self.flow, cond.structure, cond, steps=steps, sampler=sampler, guidance=guidance,
                       density=density, seed=seed, shift=shift, on_step=on_step)
        z = z * self.latent_std + self.latent_mean
        sync()
        times["sample"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        with self._autocast():
            logits = self.vae.decode(z, shape, x.structure)
        prob = torch.sigmoid(logits.float())
        bdf = torch.where(grid.intersected, prob, torch.zeros((), device=prob.device)).contiguous()
        sync()
        times["vae_decoder"] = time.perf_counter() - t0
        return BDFGrid(grid.coords, grid.dual, grid.intersected, bdf, grid.split, grid.resolution,
                       grid.aabb.clone(), dict(grid.report)), len(cond.structure)


def remesh_units(steps: int, refine: bool = True, candidates: int = 1) -> int:
    """How many times ``remesh`` advances its ``progress`` bar: encode, then for each candidate each
    sampler step, decode, refine."""
    return 1 + int(candidates) * (int(steps) + 1 + int(bool(refine)))


def refine_output(mesh, vertices: torch.Tensor, faces: torch.Tensor, resolution: int,
                  faces_target: float | None = None, faces_tolerance: float = 0.15, surface=None) -> dict:
    """``remesh``'s refinement of its decoded mesh (in the input's frame) against the input, in place:
    also what refines an output made with ``refine=False`` into the one ``remesh`` would return.

    Args:
        mesh: bdf_warp.BDFMesh in the input's frame; vertices: Tensor (V, 3) float, faces: (F, 3) int,
        the input mesh; resolution: the grid resolution the output was made at.
        faces_target: when given, the refined mesh is then brought to within ``faces_tolerance`` of
            it (``models.face_budget.fit_face_budget``: decimated or split, on the input's surface).
        surface: the input's ``bdf_warp.metrics.SurfaceIndex`` when the caller refines several
            outputs against one input (else built here).
    Returns:
        the refinement's report (``RefineReport.as_dict()``), with ``face_budget``
        (``FaceBudgetReport.as_dict()``, or None without a target).
    """
    from bdf_warp.metrics import SurfaceIndex
    v = vertices.float()
    extent = float((v.max(0).values - v.min(0).values).max())
    if surface is None:                                          # the input's BVH, for both stages
        surface = SurfaceIndex(v, faces, mesh.vertices.device)
    report = refine_to_surface(mesh, v, faces, extent / (0.99999 * resolution), surface=surface).as_dict()
    report["face_budget"] = None
    if faces_target is not None:
        report["face_budget"] = fit_face_budget(mesh, surface, faces_target, tolerance=faces_tolerance).as_dict()
    return report


def remesh(vertices: Any, faces: Any, *, resolution: int = 512, steps: int = 25, seed: int = 0,
           faces_target: float | None = None, sampler: str = "euler", guidance: float = 1.0, shift: float = 1.0,
           device: Any = None,
           vae_checkpoint: str | None = None, flow_checkpoint: str | None = None,
           pipeline: RemeshPipeline | None = None, decode_options: dict | None = None, refine: bool = True,
           faces_tolerance: float | None = 0.15, candidates: int = 1, progress=None):
    """Remesh any mesh into an artist-style native mesh.

    Args:
        vertices: Tensor or ndarray (V, 3) float; faces: (F, 3) int.
        resolution: grid resolution R (512: the models' training resolution).
        steps: flow integration steps. seed: the latent noise's seed (same seed, same mesh).
        faces_target: ask for about this many faces (the density condition), or None.
        sampler: "euler" or "heun". guidance: CFG scale on the density (1: none).
        shift: timestep shift of the sampler (1: uniform steps; above 1: more of them near the noise).
        device: torch device (default: CUDA when present).
        vae_checkpoint, flow_checkpoint: checkpoint files (default: the shipped ones).
        pipeline: a loaded :class:`RemeshPipeline` (skips loading the checkpoints).
        decode_options: options for ``bdf_warp.decode``, over ``vae.REMESH_DECODE_OPTIONS``.
        refine: refine the decoded mesh against the input (``models.refine.refine_to_surface``:
            vertices projected onto it, fins removed, holes of up to 16 edges filled, diagonals flipped),
            then, with ``faces_target``, bring it to within ``faces_tolerance`` of that count
            (``models.face_budget``: decimated, or edges split on the input's surface; the flow's
            density condition alone lands within +-30 % on 2 of 6 low/mid runs).
        faces_tolerance: the fraction of ``faces_target`` the output may be off by before it is
            decimated or split (refined outputs only); None: the flow's count as it comes.
        candidates: make this many samples (seeds ``seed`` .. ``seed + candidates - 1``) and return
            the one with the smallest Hausdorff distance to the input (``models.candidates``); each
            costs a whole sample, decode and refinement.
        progress: optional bar (``bdf_warp.progress.ProgressBar``: ``update(n, note)``), advanced
            ``remesh_units(steps, refine, candidates)`` times: once a stage, once a sampler step.

    Returns:
        bdf_warp.BDFMesh in the input's frame, with ``report["remesh"]``: stage times (s, summed over the
        candidates), counts (voxels, latent tokens, input and output faces), the seed kept, ``candidates``
        (each one's seed, distance to the input and faces; None for one) and ``refine`` (what the
        refinement did).

    Raises:
        ValueError / TypeError: bad mesh (empty, NaN, out-of-range faces), bad options.
        bdf_warp.InsufficientMemoryError: the estimate exceeds the free memory (nothing runs).
        FileNotFoundError / CheckpointError: a missing or unusable checkpoint (names the file).
    """
    import bdf_warp
    from ..encoder import InsufficientMemoryError, free_bytes_for
    from ..validate import as_tensor, check_faces, check_vertices
    dev = _device(device)
    times: dict = {}
    v = as_tensor(vertices, "vertices", dev).float()
    f = as_tensor(faces, "faces", dev)
    check_vertices(v)
    if f.dim() != 2 or f.shape[1] != 3 or f.shape[0] == 0:
        raise ValueError(f"faces must be a non-empty (F, 3) integer array, got shape {tuple(f.shape)}")
    check_faces(f, v.shape[0])
    if not (np.isfinite(shift) and shift > 0):
        raise ValueError(f"shift must be a positive number, got {shift!r}")
    if faces_tolerance is not None and not (np.isfinite(faces_tolerance) and 0 <= faces_tolerance < 1):
        raise ValueError(f"faces_tolerance must be None or in [0, 1), got {faces_tolerance!r}")
    if isinstance(candidates, bool) or not isinstance(candidates, (int, np.integer)) or candidates < 1:
        raise ValueError(f"candidates must be an integer >= 1, got {candidates!r}")
    pipeline = pipeline or RemeshPipeline.from_checkpoints(vae_checkpoint, flow_checkpoint, dev)
    lo, hi = v.min(0).values, v.max(0).values
    centre, extent = (lo + hi) / 2, float((hi - lo).max())
    if not extent > 0:
        raise ValueError("the mesh has a zero-size bounding box")
    vn = bdf_warp.normalize(v)
    t0 = time.perf_counter()
    grid = bdf_warp.encode(vn, f, resolution=resolution, aabb=[[-0.5] * 3, [0.5] * 3], device=dev)
    times["encode"] = time.perf_counter() - t0
    tick = progress.update if progress is not None else (lambda n, note="": None)
    tick(1, "encoded")
    need = estimate_vae_bytes(pipeline.vae.config, len(grid), dtype_bytes=2 if dev.type == "cuda" else 4)
    have = free_bytes_for(dev, need)
    if need > have:
        raise InsufficientMemoryError(f"remeshing {len(grid)} voxels at resolution {resolution} needs about "
                                      f"{need / 2**30:.2f} GiB on {dev} but {have / 2**30:.2f} GiB is free; "
                                      f"lower the resolution")
    # built once for all candidates: the input's BVH (refinement) and its samples (the choice)
    surface, input_points = None, None
    if refine:
        from bdf_warp.metrics import SurfaceIndex
        t0 = time.perf_counter()
        surface = SurfaceIndex(v, f, dev)
        times["refine"] = time.perf_counter() - t0
    if candidates > 1:
        t0 = time.perf_counter()
        input_points = sample_surface_torch(v, f, 30000, seed)
        times["choose"] = time.perf_counter() - t0

    def candidate(seed_c: int):
        """One sample decoded (and refined) in the input's frame, with its stage times."""
        t_c: dict = {}
        gen, n_tokens = pipeline.generate(grid, steps=steps, sampler=sampler, seed=seed_c, faces_target=faces_target,
                                          guidance=guidance, shift=shift, times=t_c,
                                          on_step=lambda i, n: tick(1, f"sampled {i}/{n}"))
        t0 = time.perf_counter()
        out = bdf_warp.decode(gen, {**REMESH_DECODE_OPTIONS, **(decode_options or {})})
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        t_c["decode"] = time.perf_counter() - t0
        tick(1, "decoded")
        out.vertices = out.vertices / (0.99999 / extent) + centre.to(out.vertices.device)
        rep = None
        if refine:
            t0 = time.perf_counter()
            rep = refine_output(out, v, f, resolution, None if faces_tolerance is None else faces_target,
                                faces_tolerance or 0.0, surface=surface)
            t_c["refine"] = time.perf_counter() - t0
            tick(1, "refined")
        return out, n_tokens, rep, t_c

    chosen, scores = None, []
    for c in range(candidates):
        out, tokens, rep, t_c = candidate(seed + c)
        for k, x in t_c.items():
            times[k] = times.get(k, 0.0) + x
        d = None
        if candidates > 1:          # keep the sample closest to the input (models/candidates.py)
            t0 = time.perf_counter()
            d = hausdorff_to_input(out, seed=seed, input_points=input_points)
            times["choose"] = times.get("choose", 0.0) + time.perf_counter() - t0
            scores.append({"seed": seed + c, "hd_to_input": d,
                           "faces": int(out.triangles.shape[0] + out.quads.shape[0])})
        if chosen is None or d < chosen[0]:
            chosen = (d, out, rep, seed + c)
    _, mesh, refined, chosen_seed = chosen
    mesh.report["remesh"] = {"times": times, "total_s": sum(times.values()), "voxels": len(grid),
                             "latent_tokens": tokens, "faces_in": int(f.shape[0]),
                             "faces_out": int(mesh.triangles.shape[0] + mesh.quads.shape[0]),
                             "steps": steps, "sampler": sampler, "shift": shift, "seed": chosen_seed,
                             "candidates": scores or None, "faces_target": faces_target, "refine": refined}
    return mesh
