"""Checkpoints as safetensors files: weights, EMA, optimiser, step and RNG state, and the config.

Two kinds, one format:

- a **training state** (``precision="fp32"``, ``optimizer`` given): everything a resumed run
  needs to continue bit for bit (weights, EMA, AdamW moments, step, data position, RNG states);
- a **release** (``precision="bf16"``, no optimiser): weights and EMA in bf16, the config and the
  step, small enough to commit (the shipped checkpoints stay under 16 MiB). A run resumed from
  a release starts a fresh optimiser (re-warmed by the schedule's warm-up).

Metadata (safetensors stores str -> str) holds ``format``, ``kind`` ("vae", "flow"), ``config``
(JSON), ``step``, ``state`` (JSON: data position, ...) and ``param_groups`` (JSON).

Every failure names the file: :class:`CheckpointError` (a ``ValueError``) for a corrupt file, a
file of another kind, or a config that does not match; ``FileNotFoundError`` for a missing one.
"""
from __future__ import annotations

import json
import os
import tempfile
from typing import Any

import torch

FORMAT = "bdf_warp.checkpoint/1"


class CheckpointError(ValueError):
    """A checkpoint file is corrupt, of another kind, or of another configuration."""


def _flatten_optimizer(state: dict) -> tuple[dict, list]:
    tensors = {}
    for idx, entry in state["state"].items():
        for key, value in entry.items():
            t = value if isinstance(value, torch.Tensor) else torch.tensor(value)
            tensors[f"optim/{idx}/{key}"] = t.detach().cpu().contiguous()
    return tensors, state["param_groups"]


def _unflatten_optimizer(tensors: dict, groups: list) -> dict:
    state: dict = {}
    for name, value in tensors.items():
        _, idx, key = name.split("/", 2)
        state.setdefault(int(idx), {})[key] = value
    return {"state": state, "param_groups": groups}


def save_checkpoint(path: str | os.PathLike, *, kind: str, config: dict, model: torch.nn.Module,
                    ema: dict | None = None, optimizer: torch.optim.Optimizer | None = None, step: int = 0,
                    state: dict | None = None, extra_tensors: dict | None = None,
                    precision: str = "fp32") -> int:
    """Write a checkpoint atomically (temp file + rename); returns its size in bytes.

    Args:
        kind: "vae" or "flow" (checked on load).
        config: the run's whole config (JSON-serialisable).
        model: the module (its ``state_dict``).
        ema: optional name -> Tensor of the EMA weights.
        optimizer: saved only at ``precision="fp32"`` (training state).
        step: optimiser steps taken.
        state: JSON-serialisable extras (data position, RNG of numpy generators, ...).
        extra_tensors: more tensors (RNG states, latent statistics), stored as they are.
        precision: "fp32" (training state) or "bf16" (release: weights and EMA cast to bf16).
    """
    from safetensors.torch import save_file
    if precision not in ("fp32", "bf16"):
        raise ValueError(f"precision must be 'fp32' or 'bf16', got {precision!r}")
    cast = (lambda t: t.to(torch.bfloat16)) if precision == "bf16" else (lambda t: t)
    tensors = {}
    for name, t in model.state_dict().items():
        t = t.detach().cpu()
        tensors[f"model/{name}"] = (cast(t) if t.is_floating_point() else t).contiguous()
    for name, t in (ema or {}).items():
        tensors[f"ema/{name}"] = cast(t.detach().cpu()).contiguous()
    groups: list = []
    if optimizer is not None and precision == "fp32":
        opt_tensors, groups = _flatten_optimizer(optimizer.state_dict())
        tensors.update(opt_tensors)
    for name, t in (extra_tensors or {}).items():
        tensors[f"extra/{name}"] = t.detach().cpu().contiguous()
    meta = {"format": FORMAT, "kind": kind, "config": json.dumps(config, sort_keys=True), "step": str(int(step)),
            "state": json.dumps(state or {}, sort_keys=True), "param_groups": json.dumps(groups),
            "precision": precision}
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".safetensors", dir=directory)
    os.close(fd)
    try:
        save_file(tensors, tmp, metadata=meta)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return os.path.getsize(path)


class Checkpoint:
    """A loaded checkpoint (all tensors on the CPU).

    Attributes:
        path: str. kind: str. config: dict. step: int. state: dict. precision: str.
        model: name -> Tensor. ema: name -> Tensor. optimizer: a ``state_dict`` or None.
        extra: name -> Tensor.
    """

    def __init__(self, path, kind, config, step, state, precision, model, ema, optimizer, extra):
        self.path, self.kind, self.config, self.step, self.state = path, kind, config, step, state
        self.precision, self.model, self.ema, self.optimizer, self.extra = precision, model, ema, optimizer, extra

    @property
    def is_training_state(self) -> bool:
        """Whether it can resume bit for bit (fp32 weights and the optimiser)."""
        return self.optimizer is not None and self.precision == "fp32"

    def load_model(self, model: torch.nn.Module, use_ema: bool = False, grow: bool = False) -> list[str]:
        """Copy the (EMA) weights into ``model`` (cast to its dtype); names must match exactly.

        With ``grow=True`` the model may be larger than the checkpoint's (more residual blocks): every
        tensor of the file must fit a tensor of the model, and the model's other tensors keep their
        initial values. Returns the names so left (empty without ``grow``)."""
        source = self.ema if use_ema and self.ema else self.model
        own = model.state_dict()
        missing = sorted(set(own) - set(source))
        unexpected = sorted(set(source) - set(own))
        if grow:
            if unexpected:
                raise CheckpointError(f"{self.path}: cannot grow from it: the model has no {unexpected[:5]}"
                                      f"{'...' if len(unexpected) > 5 else ''} (a grown model keeps every tensor "
                                      f"of the smaller one, under the same names)")
            for name in source:
                if tuple(source[name].shape) != tuple(own[name].shape):
                    raise CheckpointError(f"{self.path}: cannot grow from it: {name} is {tuple(source[name].shape)} "
                                          f"in the file but {tuple(own[name].shape)} in the model (only depth "
                                          f"grows; widths must match)")
            model.load_state_dict({k: (source[k].to(own[k].dtype) if k in source else own[k]) for k in own})
            return missing
        if missing or unexpected:
            raise CheckpointError(f"{self.path}: its weights do not fit this model (missing {missing[:5]}"
                                  f"{'...' if len(missing) > 5 else ''}, unexpected {unexpected[:5]}"
                                  f"{'...' if len(unexpected) > 5 else ''}); was it written with another config?")
        for name, t in own.items():
            if tuple(source[name].shape) != tuple(t.shape):
                raise CheckpointError(f"{self.path}: {name} is {tuple(source[name].shape)} in the file but "
                                      f"{tuple(t.shape)} in the model (another config?)")
        model.load_state_dict({k: source[k].to(own[k].dtype) for k in own})
        return []


def load_checkpoint(path: str | os.PathLike, kind: str | None = None, *, hint: str = "") -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Args:
        kind: expected kind ("vae", "flow"); None accepts any.
        hint: appended to the "missing file" message (how to get the file).

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: unreadable, not a bdf_warp checkpoint, or of another kind.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file, safe_open
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no checkpoint at {path!r}{'; ' + hint if hint else ''}")
    try:
        with safe_open(path, framework="pt") as fh:
            meta = fh.metadata() or {}
        tensors = load_file(path)
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path}: not a readable safetensors file ({e}); the file is corrupt or "
                              f"truncated, restore it or train again") from None
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a bdf_warp checkpoint (format {meta.get('format')!r}, "
                              f"expected {FORMAT!r})")
    if kind is not None and meta.get("kind") != kind:
        raise CheckpointError(f"{path}: a {meta.get('kind')!r} checkpoint, but a {kind!r} checkpoint is needed")
    try:
        config = json.loads(meta["config"])
        state = json.loads(meta.get("state", "{}"))
        groups = json.loads(meta.get("param_groups", "[]"))
        step = int(meta["step"])
    except (KeyError, ValueError) as e:
        raise CheckpointError(f"{path}: damaged metadata ({e})") from None
    model = {k[6:]: v for k, v in tensors.items() if k.startswith("model/")}
    ema = {k[4:]: v for k, v in tensors.items() if k.startswith("ema/")}
    extra = {k[6:]: v for k, v in tensors.items() if k.startswith("extra/")}
    opt_t = {k: v for k, v in tensors.items() if k.startswith("optim/")}
    optimizer = _unflatten_optimizer(opt_t, groups) if groups else None
    return Checkpoint(path, meta["kind"], config, step, state, meta.get("precision", "fp32"), model, ema,
                      optimizer, extra)


def config_mismatch(expected: dict, found: dict, prefix: str = "") -> list[str]:
    """Human-readable differences between two (nested) config dicts: ``["model.channels: a != b"]``."""
    out = []
    for k in sorted(set(expected) | set(found)):
        a, b = expected.get(k, "<missing>"), found.get(k, "<missing>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_mismatch(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: {b!r} in the checkpoint, {a!r} here")
    return out


def check_model_config(ckpt: Checkpoint, model_config: dict) -> None:
    """Raise :class:`CheckpointError` naming the file and the options where the checkpoint's
    ``config["model"]`` differs from ``model_config``."""
    diff = config_mismatch(model_config, ckpt.config.get("model", {}))
    if diff:
        raise CheckpointError(f"{ckpt.path} was written for another model config: " + "; ".join(diff[:8]))


def any_to_json(x: Any) -> Any:
    """JSON-safe copy of numpy generator states and the like (ints stay ints)."""
    if isinstance(x, dict):
        return {str(k): any_to_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [any_to_json(v) for v in x]
    if hasattr(x, "item") and not isinstance(x, (str, bytes)):
        return x.item()
    return x
