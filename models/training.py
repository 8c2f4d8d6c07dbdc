"""The training loop the models share: config files, AdamW + warm-up, EMA, clipping, bf16 autocast,
safetensors checkpoints with bit-for-bit resume, JSON-lines logs, a progress bar, DDP.

A model's script (``train_vae``, ``train_flow``) supplies three things: the model, an endless
iterable of batches with ``state_dict``/``load_state_dict`` (its position), and a loss function
``loss_fn(model, batch) -> {"loss": scalar, ...}``; optionally a validation function.

Config files are JSON with the sections ``model``, ``loss``, ``data``, ``optim`` and ``train``
(``models/configs/*.json``; :func:`load_config` takes a name or a path).
"""
from __future__ import annotations

import contextlib
import copy
import json
import math
import os
import time
from dataclasses import dataclass, fields
from typing import Callable

import torch
from torch import nn

from ..progress import ProgressBar
from .checkpoint import check_model_config, load_checkpoint, save_checkpoint

#: When this module was imported, at the process start (for ``--wall-limit``: a deadline counted
#: from the start, setup included).
PROCESS_START = time.perf_counter()

CONFIG_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "configs")


def scalars_to_floats(rec: dict) -> dict:
    """``rec`` with its tensor values read back as Python floats, in one device transfer."""
    keys = [k for k, v in rec.items() if isinstance(v, torch.Tensor)]
    if not keys:
        return rec
    vals = torch.stack([rec[k].float().reshape(()) for k in keys]).tolist()
    return {**rec, **dict(zip(keys, vals))}


class TrainingDiverged(RuntimeError):
    """The loss or the gradients became NaN/Inf; no checkpoint was written for that step."""


def load_config(name_or_path: str | os.PathLike) -> dict:
    """A run config: a JSON file path, or the name of a shipped one (``"vae_512"`` ->
    ``models/configs/vae_512.json``)."""
    p = os.fspath(name_or_path)
    if not os.path.isfile(p):
        shipped = os.path.join(CONFIG_DIR, p if p.endswith(".json") else p + ".json")
        if os.path.isfile(shipped):
            p = shipped
        else:
            names = sorted(f[:-5] for f in os.listdir(CONFIG_DIR) if f.endswith(".json"))
            raise FileNotFoundError(f"no config file {name_or_path!r} (shipped configs: {names})")
    with open(p) as fh:
        try:
            cfg = json.load(fh)
        except json.JSONDecodeError as e:
            raise ValueError(f"{p}: not valid JSON ({e})") from None
    if not isinstance(cfg, dict):
        raise ValueError(f"{p}: a config is a JSON object with sections model/loss/data/optim/train")
    cfg.setdefault("_path", p)
    return cfg


def apply_overrides(cfg: dict, overrides: list[str] | None) -> dict:
    """Apply ``section.key=value`` overrides (``value`` as JSON, else a string) to a config, in place:
    ``["optim.lr=5e-4", "loss.kind=mse", "data.train={\"pack\": \"t.npz\"}"]``."""
    for item in overrides or []:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"an override is section.key=value, got {item!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        node = cfg
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"cannot set {key!r}: {p!r} is not a section")
        node[parts[-1]] = value
    return cfg


def _from_dict(cls, d: dict | None, section: str):
    d = dict(d or {})
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"unknown {section} options {unknown}; known: {sorted(known)}")
    for k, v in d.items():
        if isinstance(v, list):
            d[k] = tuple(v)
    return cls(**d)


@dataclass(frozen=True)
class OptimConfig:
    """AdamW and the schedule (a config's ``"optim"`` section).

    Attributes:
        lr: peak learning rate (1e-4, the paper's). weight_decay: AdamW's (0.01, the paper's).
        betas: AdamW's. grad_clip: max gradient norm (0: off). ema_decay: EMA of the weights.
        warmup_steps: linear warm-up from 0 (also after a resume from a release checkpoint).
        min_lr_ratio: cosine decay to ``lr * min_lr_ratio`` at ``train.steps`` (1: constant).
        decay_start: the step the cosine starts from (0: the run's start). A warm start from a
            release at step W with ``decay_start=W`` decays over its own steps W..``train.steps``.
    """

    lr: float = 1e-4
    weight_decay: float = 0.01
    betas: tuple = (0.9, 0.999)
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    warmup_steps: int = 200
    min_lr_ratio: float = 1.0
    decay_start: int = 0

    def __post_init__(self):
        if self.decay_start < 0:
            raise ValueError(f"optim.decay_start must be >= 0, got {self.decay_start}")

    def lr_at(self, step: int, total: int, warm_from: int = 0) -> float:
        warm = min(1.0, (step - warm_from + 1) / self.warmup_steps) if self.warmup_steps > 0 else 1.0
        if self.min_lr_ratio >= 1.0 or total <= self.decay_start:
            return self.lr * warm
        t = min(1.0, max(0, step - self.decay_start) / (total - self.decay_start))
        return self.lr * warm * (self.min_lr_ratio + (1 - self.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t)))


@dataclass(frozen=True)
class RunConfig:
    """The loop (a config's ``"train"`` section).

    Attributes:
        steps: optimiser steps of the whole run (a resumed run continues to this total).
        log_every: steps between log lines. val_every: steps between validations (0: never).
        ckpt_every: steps between training-state checkpoints (0: only at the end).
        seed: the run's seed (model init, sampling noise; the data order has ``data.seed``).
        amp: "bf16" (autocast on CUDA; ignored on the CPU) or "none".
        freeze: module names (``"encoder"``, ``"decoder.stages.0"``) whose parameters are not
            trained: left out of the optimiser and the EMA, so they stay exactly as loaded (a VAE
            trained with a frozen encoder keeps its latents, and a flow trained on them stays valid).
    """

    steps: int = 1000
    log_every: int = 10
    val_every: int = 500
    ckpt_every: int = 500
    seed: int = 0
    amp: str = "bf16"
    freeze: tuple = ()

    def __post_init__(self):
        f = self.freeze
        if isinstance(f, str) or not all(isinstance(x, str) and x for x in f):
            raise ValueError(f"train.freeze must be a list of module names, got {f!r}")
        object.__setattr__(self, "freeze", tuple(f))


def freeze_modules(model: nn.Module, names: tuple) -> set[str]:
    """Turn off the gradients of the parameters under each module name; returns the parameters' names.
    A name that matches no parameter is an error (a typo would otherwise train everything)."""
    frozen = set()
    for prefix in names:
        hits = [n for n, _ in model.named_parameters() if n == prefix or n.startswith(prefix + ".")]
        if not hits:
            tops = sorted({n.split(".")[0] for n, _ in model.named_parameters()})
            raise ValueError(f"train.freeze: no parameters under {prefix!r} (the model's modules: {tops})")
        frozen.update(hits)
    for n, p in model.named_parameters():
        if n in frozen:
            p.requires_grad_(False)
    return frozen


class EMA:
    """Exponential moving average of a model's floating-point weights (fp32 shadow copies).

    The decay warms up as ``min(decay, (1 + n) / (10 + n))`` over the ``n`` updates so far. A plain
    0.999 average keeps 0.999^n of the initial weights: after 550 steps that is 58 %, and such an
    EMA model decodes no mesh at all while the raw weights already give a field correlation of
    0.7 (measured on a 512^3 run). With the warm-up the average covers about the last n/10 steps
    early on and the last 1/(1 - decay) steps later.
    """

    def __init__(self, model: nn.Module, decay: float, frozen: set[str] = frozenset()):
        self.decay = float(decay)
        self.updates = 0
        self.frozen = set(frozen)          # copied, never averaged: they must stay bit for bit
        self.shadow = {k: v.detach().float().clone() for k, v in model.state_dict().items()
                       if v.is_floating_point()}

    def current_decay(self) -> float:
        return min(self.decay, (1.0 + self.updates) / (10.0 + self.updates))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.current_decay()
        own = model.state_dict()
        keys = [k for k in self.shadow if k in own and k not in self.frozen]
        # one multi-tensor launch instead of two kernels a tensor: shadow += (1 - d) (v - shadow)
        torch._foreach_lerp_([self.shadow[k] for k in keys], [own[k].detach().float() for k in keys], 1.0 - d)
        self.updates += 1

    def copy_to(self, model: nn.Module) -> None:
        own = model.state_dict()
        model.load_state_dict({k: (self.shadow[k].to(v.dtype) if k in self.shadow else v) for k, v in own.items()})


def distributed_setup(device: str | None = None) -> tuple[int, int, torch.device]:
    """Initialise torch.distributed under torchrun (NCCL on CUDA, gloo on the CPU).

    Returns:
        ``(rank, world_size, device)``; ``(0, 1, device)`` outside torchrun.
    """
    import torch.distributed as dist
    world = int(os.environ.get("WORLD_SIZE", 1))
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if world <= 1:
        if dev.type == "cuda" and dev.index is None:
            dev = torch.device("cuda", torch.cuda.current_device())
        return 0, 1, dev
    local = int(os.environ.get("LOCAL_RANK", 0))
    if dev.type == "cuda":
        os.environ.setdefault("NCCL_NVLS_ENABLE", "0")   # NVLink multicast off (shared hosts)
        dev = torch.device("cuda", local)
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return dist.get_rank(), dist.get_world_size(), dev


class JsonlLog:
    """Append-only JSON-lines log (rank 0 writes; others do nothing)."""

    def __init__(self, path: str | None, enabled: bool = True):
        self.path = path if enabled else None
        if self.path:
            os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)

    def write(self, record: dict) -> None:
        if self.path:
            with open(self.path, "a") as fh:
                fh.write(json.dumps(_finite(record), sort_keys=True) + "\n")


def _finite(x):
    """JSON has no NaN/Inf: such floats are written as null."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def _describe(batch) -> tuple[list, int]:
    """(mesh names, voxels) of a batch that has ``names`` and ``sparse`` (a TrainBatch)."""
    sparse = getattr(batch, "sparse", None)
    return list(getattr(batch, "names", [])), int(getattr(sparse, "num_voxels", 0))


def _rng_tensors(device: torch.device) -> dict:
    out = {"torch_cpu": torch.get_rng_state()}
    if device.type == "cuda":
        out["torch_cuda"] = torch.cuda.get_rng_state(device)
    return out


def _set_rng(extra: dict, device: torch.device) -> None:
    if "torch_cpu" in extra:
        torch.set_rng_state(extra["torch_cpu"])
    if device.type == "cuda" and "torch_cuda" in extra:
        torch.cuda.set_rng_state(extra["torch_cuda"], device)


class Trainer:
    """One training run of a model (see the module docstring).

    Args:
        kind: "vae" or "flow" (recorded in checkpoints and checked on resume).
        config: the whole run config (dict; its ``optim``/``train`` sections are read here).
        model: the module, already on ``device``.
        batches: endless iterable of batches with ``state_dict()``/``load_state_dict()``.
        loss_fn: ``(model, batch) -> dict`` with a scalar ``"loss"`` (other scalars are logged).
        out_dir: where ``log.jsonl``, ``state.safetensors`` and ``release.safetensors`` go.
        device: torch device. rank / world: torch.distributed's (DDP when world > 1).
        validate_fn: optional ``(ema_model, step) -> dict`` of metrics, logged as ``"val"`` lines.
        describe_batch: ``batch -> (names list, voxels int)`` for logs and error messages.
        extra_tensors: tensors to store in every checkpoint (e.g. latent statistics).
    """

    def __init__(self, kind: str, config: dict, model: nn.Module, batches, loss_fn: Callable,
                 out_dir: str, device: torch.device, rank: int = 0, world: int = 1,
                 validate_fn: Callable | None = None, describe_batch: Callable | None = None,
                 extra_tensors: dict | None = None, progress: bool = True):
        self.kind, self.config, self.model, self.batches = kind, config, model, batches
        self.loss_fn, self.out_dir, self.device, self.rank, self.world = loss_fn, out_dir, device, rank, world
        self.optim_cfg = _from_dict(OptimConfig, config.get("optim"), "optim")
        self.run_cfg = _from_dict(RunConfig, config.get("train"), "train")
        if self.run_cfg.amp not in ("bf16", "none"):
            raise ValueError(f"train.amp must be 'bf16' or 'none', got {self.run_cfg.amp!r}")
        self.validate_fn, self.describe_batch = validate_fn, describe_batch or _describe
        self.extra_tensors = dict(extra_tensors or {})
        self.progress = progress and rank == 0
        self.step = 0
        self.warm_from = 0
        self.oom_skipped, self._oom_streak, self.max_oom_streak = 0, 0, 4
        self.frozen = freeze_modules(model, self.run_cfg.freeze)
        self.ema = EMA(model, self.optim_cfg.ema_decay, self.frozen)
        self.ddp = None
        if world > 1:
            from torch.nn.parallel import DistributedDataParallel
            self.ddp = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
        decay, no_decay = [], []
        for name, p in model.named_parameters():
            if p.requires_grad:
                (no_decay if p.dim() < 2 else decay).append(p)  # no decay on biases and norms
        o = self.optim_cfg
        self.optimizer = torch.optim.AdamW([{"params": decay, "weight_decay": o.weight_decay},
                                            {"params": no_decay, "weight_decay": 0.0}],
                                           lr=o.lr, betas=tuple(o.betas))
        self.log = JsonlLog(os.path.join(out_dir, "log.jsonl"), enabled=rank == 0)
        self._ema_model = None

    # -- checkpoints ----------------------------------------------------------------------------
    @property
    def state_path(self) -> str:
        return os.path.join(self.out_dir, "state.safetensors")

    @property
    def release_path(self) -> str:
        return os.path.join(self.out_dir, "release.safetensors")

    def _public_config(self) -> dict:
        return {k: v for k, v in self.config.items() if not k.startswith("_")}

    def save(self, path: str | None = None, precision: str = "fp32") -> int:
        """Write a training state (fp32, with the optimiser) or a release (bf16); rank 0 only."""
        if self.rank != 0:
            return 0
        path = path or (self.state_path if precision == "fp32" else self.release_path)
        extra = dict(self.extra_tensors)
        if precision == "fp32":
            extra.update({f"rng_{k}": v for k, v in _rng_tensors(self.device).items()})
        return save_checkpoint(path, kind=self.kind, config=self._public_config(), model=self.model,
                               ema=self.ema.shadow, optimizer=self.optimizer if precision == "fp32" else None,
                               step=self.step, state={"data": self.batches.state_dict(), "warm_from": self.warm_from,
                                      "ema_updates": self.ema.updates},
                               extra_tensors=extra, precision=precision)

    def resume(self, path: str, grow: bool = False) -> str:
        """Continue from a checkpoint. A training state continues bit for bit (weights, EMA,
        optimiser, data position, RNG); a release restores weights and EMA, and the optimiser
        starts afresh with a new warm-up. Returns "exact" or "warm".

        ``grow=True`` starts a deeper model from a smaller one's release (``Checkpoint.load_model``'s
        ``grow``): the weights and the EMA both start from the file's EMA weights, the added tensors
        from their initial values (a ``SparseResBlock`` starts as the identity, so the grown model
        first computes what the smaller one did). The step count carries on. Returns "grown"."""
        ck = load_checkpoint(path, self.kind)
        if grow:
            added = ck.load_model(self.model, use_ema=True, grow=True)
            own = self.model.state_dict()
            for k in self.ema.shadow:
                self.ema.shadow[k].copy_(own[k].float())
            self.step, self.warm_from = ck.step, ck.step
            if "data" in ck.state:
                self.batches.load_state_dict(ck.state["data"])
            self.log.write({"kind": "grown", "step": self.step, "from": path, "added": len(added),
                            "added_parameters": int(sum(own[k].numel() for k in added))})
            return "grown"
        check_model_config(ck, self.config.get("model", {}))
        ck.load_model(self.model)
        for k, v in ck.ema.items():
            if k in self.ema.shadow:
                self.ema.shadow[k].copy_(v.float())
        self.step = ck.step
        # a checkpoint from before the EMA warm-up has no count: its EMA restarts from the weights
        self.ema.updates = int(ck.state.get("ema_updates", 0))
        if "data" in ck.state:
            self.batches.load_state_dict(ck.state["data"])
        if ck.is_training_state:
            self.optimizer.load_state_dict(ck.optimizer)
            self.warm_from = int(ck.state.get("warm_from", 0))
            _set_rng({k[4:]: v for k, v in ck.extra.items() if k.startswith("rng_")}, self.device)
            return "exact"
        self.warm_from = self.step
        for k in self.frozen:              # frozen tensors stay what was released: the file's EMA
            if k in ck.ema:
                self.model.get_parameter(k).data.copy_(ck.ema[k])
                self.ema.shadow[k].copy_(ck.ema[k].float())
        return "warm"

    # -- the loop ---------------------------------------------------------------------------------
    def _autocast(self):
        if self.run_cfg.amp == "bf16" and self.device.type == "cuda":
            return torch.autocast("cuda", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def ema_model(self) -> nn.Module:
        """A copy of the model holding the EMA weights (for validation and release)."""
        if self._ema_model is None:
            self._ema_model = copy.deepcopy(self.model)
        self.ema.copy_to(self._ema_model)
        self._ema_model.eval()
        return self._ema_model

    def validate(self) -> dict:
        """Run the validation function on the EMA weights and log it. The global RNG state is
        kept (``fork_rng``), so a run's training is the same with or without validations."""
        devices = [self.device] if self.device.type == "cuda" else []
        t0 = time.perf_counter()
        with torch.random.fork_rng(devices=devices, device_type=self.device.type if devices else "cuda"):
            res = self.validate_fn(self.ema_model(), self.step)
        res = {"kind": "val", "step": self.step, "val_s": time.perf_counter() - t0, **res}
        self.log.write(res)
        return res

    def train_step(self, batch, sync_scalars: bool = True) -> dict:
        """One optimiser step; raises :class:`TrainingDiverged` before touching the weights.

        The loss, the gradient norm and the loss function's own check (an optional boolean
        tensor ``out["finite"]``, e.g. finite inputs, named by ``out["finite_what"]``) are tested together on the device, so a
        step waits for the GPU once; which of them failed is worked out only on failure.

        Returns the step's scalars (tensors still on the device with ``sync_scalars=False``; see
        :func:`scalars_to_floats`), or None when the batch ran out of CUDA memory and was skipped
        (counted in ``oom_skipped``; more than ``max_oom_streak`` in a row, or any under DDP, raise)."""
        model = self.ddp or self.model
        model.train()
        lr = self.optim_cfg.lr_at(self.step, self.run_cfg.steps, self.warm_from)
        for g in self.optimizer.param_groups:
            g["lr"] = lr
        names, voxels = self.describe_batch(batch)
        try:
            with self._autocast():
                out = self.loss_fn(model, batch)
            loss = out["loss"]
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()        # also when non-finite: under DDP every rank must reach the all-reduce
        except torch.OutOfMemoryError:
            # A batch too large for the card's free memory (other processes, fragmentation) is
            # survivable on one process: drop its gradients, count it, log it, go on. Under DDP the
            # other ranks would wait forever for this one's gradients, so there it stays an error.
            out = loss = None
            self.optimizer.zero_grad(set_to_none=True)
            if self.device.type == "cuda":
                torch.cuda.empty_cache()
            self.oom_skipped += 1
            self._oom_streak += 1
            self.log.write({"kind": "oom", "step": self.step, "voxels": voxels, "meshes": names,
                            "oom_skipped": self.oom_skipped})
            if self.ddp is not None or self._oom_streak > self.max_oom_streak:
                raise
            return None
        self._oom_streak = 0
        params = [p for p in self.model.parameters() if p.grad is not None]
        if self.optim_cfg.grad_clip > 0:
            gn = torch.nn.utils.clip_grad_norm_(params, self.optim_cfg.grad_clip)
        else:
            gn = torch.norm(torch.stack([p.grad.norm() for p in params]))
        loss = loss.detach()
        checks = [torch.isfinite(loss), torch.isfinite(gn)]
        if "finite" in out:
            checks.append(out["finite"].reshape(()))
        if not bool(torch.stack(checks).all()):            # the step's one host synchronisation
            who = f"{names[:8]}{'...' if len(names) > 8 else ''}"
            if "finite" in out and not bool(out["finite"]):
                what = out.get("finite_what", "inputs")
                raise TrainingDiverged(f"step {self.step}: non-finite {what} in the batch of {who}; no "
                                       f"checkpoint was written for this step (the last one is {self.state_path})")
            if not bool(torch.isfinite(loss)):
                raise TrainingDiverged(f"step {self.step}: the loss is {float(loss)} on the batch of {who}; no "
                                       f"checkpoint was written for this step (the last one is {self.state_path})")
            raise TrainingDiverged(f"step {self.step}: the gradient norm is {float(gn)} on the batch of "
                                   f"{who}; no checkpoint was written for this step")
        self.optimizer.step()
        self.ema.update(self.model)
        self.step += 1
        rec = {k: v.detach() for k, v in out.items()
               if k != "finite" and isinstance(v, torch.Tensor) and v.numel() == 1}
        rec["grad_norm"] = gn.detach()
        if sync_scalars:
            rec = scalars_to_floats(rec)
        rec.update(lr=lr, voxels=voxels, meshes=len(names))
        return rec

    def run(self, steps: int | None = None, time_limit: float | None = None) -> dict:
        """Train until ``steps`` (default ``train.steps``) or ``time_limit`` seconds, then write the
        training state and the release. Returns the last log record."""
        total = self.run_cfg.steps if steps is None else int(steps)
        t_start = time.perf_counter()
        bar = ProgressBar(total, self.kind, enabled=self.progress, unit="step", start=self.step)
        it = iter(self.batches)
        rec: dict = {}
        window = {"voxels": 0, "meshes": 0, "t": time.perf_counter(), "data_s": 0.0, "steps": 0}
        stopped = "steps"
        while self.step < total:
            t0 = time.perf_counter()
            batch = next(it)
            t_data = time.perf_counter() - t0
            rec = self.train_step(batch, sync_scalars=False)   # read back only on log steps
            if rec is None:                 # skipped for memory (logged as an "oom" line)
                continue
            window["voxels"] += rec["voxels"]
            window["meshes"] += rec["meshes"]
            window["data_s"] += t_data
            window["steps"] += 1
            logged = self.step % self.run_cfg.log_every == 0 or self.step == total
            if logged:
                rec = scalars_to_floats(rec)
                if self.device.type == "cuda":
                    torch.cuda.synchronize(self.device)
                now = time.perf_counter()
                dt = max(now - window["t"], 1e-9)
                rec.update(step=self.step, time=now - t_start, voxels_per_s=window["voxels"] / dt * self.world,
                           meshes_per_s=window["meshes"] / dt * self.world, step_s=dt / window["steps"],
                           data_s=window["data_s"] / window["steps"])
                if self.device.type == "cuda":
                    rec["peak_mem_gib"] = torch.cuda.max_memory_allocated(self.device) / 2 ** 30
                self.log.write({"kind": "train", **rec})
                window = {"voxels": 0, "meshes": 0, "t": now, "data_s": 0.0, "steps": 0}
            bar.update(1, f"loss {rec['loss']:.4f}" if logged else None)
            if self.validate_fn and self.run_cfg.val_every and self.step % self.run_cfg.val_every == 0 \
                    and self.rank == 0:
                self.validate()
            if self.run_cfg.ckpt_every and self.step % self.run_cfg.ckpt_every == 0:
                self.save()
                self.save(precision="bf16")     # a run killed later still leaves a usable release
            if time_limit is not None and time.perf_counter() - t_start > time_limit:
                stopped = "time"
                break
        bar.close()
        rec = scalars_to_floats(rec)
        if self.validate_fn and self.rank == 0 and (not self.run_cfg.val_every or self.step % self.run_cfg.val_every):
            self.validate()
        self.save()
        self.save(precision="bf16")
        rec["stopped"] = stopped
        rec["oom_skipped"] = self.oom_skipped
        return rec


def add_time_arguments(ap) -> None:
    """``--time-limit`` (seconds of training) and ``--wall-limit`` (a deadline for the whole
    process), shared by the training command lines."""
    ap.add_argument("--time-limit", type=float, help="stop after this many seconds of training and write the checkpoints")
    ap.add_argument("--wall-limit", type=float,
                    help="end the whole process (setup, training, the last validation and the checkpoints) "
                         "within this many seconds of its start; training stops --wall-reserve seconds before")
    ap.add_argument("--wall-reserve", type=float, default=60.0,
                    help="seconds kept for the last validation and the checkpoints under --wall-limit (60)")


def training_seconds(args) -> float | None:
    """The training time limit of ``add_time_arguments``' options, counted from now."""
    limits = []
    if getattr(args, "time_limit", None) is not None:
        limits.append(float(args.time_limit))
    if getattr(args, "wall_limit", None) is not None:
        left = float(args.wall_limit) - float(args.wall_reserve) - (time.perf_counter() - PROCESS_START)
        limits.append(max(left, 0.0))
    return min(limits) if limits else None


def run_training(trainer: "Trainer", args, meshes_per_rank: int) -> int:
    """The command lines' common tail: resume (``args.resume``), log the start, train until
    ``args.steps`` / ``args.time_limit``, report, and leave the process group. Returns 0."""
    import sys
    grow = getattr(args, "grow", None)
    if args.resume and grow:
        raise ValueError("pass --resume or --grow, not both")
    if args.resume or grow:
        how = trainer.resume(args.resume or grow, grow=bool(grow))
        if trainer.rank == 0:
            print(f"resumed from {args.resume or grow} at step {trainer.step} ({how})", file=sys.stderr)
    trainer.log.write({"kind": "start", "step": trainer.step, "world": trainer.world,
                       "meshes_per_rank": meshes_per_rank, "device": str(trainer.device),
                       "parameters": sum(p.numel() for p in trainer.model.parameters()),
                       "config": trainer._public_config()})
    t0 = time.perf_counter()
    rec = trainer.run(args.steps, training_seconds(args))
    if trainer.rank == 0:
        print(f"stopped at step {trainer.step} ({rec.get('stopped')}) after {time.perf_counter() - t0:.0f} s; "
              f"loss {rec.get('loss', float('nan')):.4f}; checkpoints in {args.out}", file=sys.stderr)
    if trainer.world > 1:
        import torch.distributed as dist
        dist.destroy_process_group()
    return 0
