"""Where training and validation meshes come from (a config's ``data.train`` / ``data.val``).

A source is one of

- ``{"index": ".../INDEX.tsv", "split": "train", "max_faces": 10000}``: a corpus index;
- ``{"pack": "train.meshpack.npz"}``: a mesh pack (``bdf_warp.meshpack``), for machines that
  cannot read the corpus folder;
- ``{"paths": ["a.glb", "b.ply"]}``: files or folders;

with an optional ``"limit": n`` (the first n meshes). Training never reads a validation split:
:func:`training_source` refuses ``split: "val"`` and any mesh name shared with the validation
source.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import torch

from ..data import Augment, MeshDataset, SparseBatch, VoxelBudgetBatches, collate
from ..meshpack import MeshPack, mesh_source_names, read_corpus_index


def open_source(spec: dict, section: str) -> Any:
    """A MeshPack or a list of paths for a source spec (see the module docstring)."""
    if not isinstance(spec, dict):
        raise TypeError(f"data.{section} must be an object with 'index', 'pack' or 'paths', got {spec!r}")
    limit = spec.get("limit")
    if "pack" in spec:
        src: Any = MeshPack(spec["pack"])
        if limit is not None:
            raise ValueError(f"data.{section}: 'limit' applies to 'index' and 'paths' sources, not packs")
        return src
    if "index" in spec:
        rows = read_corpus_index(spec["index"], spec.get("split"), spec.get("max_faces"), spec.get("min_faces", 0))
        paths = [r["path"] for r in rows]
    elif "paths" in spec:
        from ..preprocess import discover
        paths = [a.path for a in discover(spec["paths"])]
    else:
        raise ValueError(f"data.{section} needs one of 'index', 'pack' or 'paths', got keys {sorted(spec)}")
    if limit is not None:
        paths = paths[:int(limit)]
    if not paths:
        raise ValueError(f"data.{section} selects no meshes ({spec})")
    return paths


def training_source(train_spec: dict, val_spec: dict | None) -> Any:
    """The training source, checked against the validation one (no split 'val', no shared names)."""
    if train_spec.get("split") == "val":
        raise ValueError("data.train selects the 'val' split: the validation split is never trained on")
    src = open_source(train_spec, "train")
    names = mesh_source_names(src)
    if any("shared/meshes" in os.fspath(p).replace(os.sep, "/") for p in (src if isinstance(src, list) else [])):
        raise ValueError("data.train reads ../shared/meshes: those are evaluation meshes, never trained on")
    if val_spec:
        val_names = set(mesh_source_names(open_source(val_spec, "val")))
        both = sorted(set(names) & val_names)
        if both:
            raise ValueError(f"{len(both)} meshes are in both data.train and data.val (e.g. {both[:3]}); "
                             f"the validation split is never trained on")
    return src


@dataclass
class TrainBatch:
    """A collated batch, the names of its meshes (for logs and error messages) and their face counts."""

    sparse: SparseBatch
    names: list
    faces: list


class CollatedBatches:
    """``VoxelBudgetBatches`` -> :class:`TrainBatch` (collate's 9 features), with its position."""

    def __init__(self, budget: VoxelBudgetBatches, names: list[str]):
        self.budget, self.names = budget, names

    def state_dict(self) -> dict:
        return self.budget.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.budget.load_state_dict(state)

    def __iter__(self):
        for grids, idx in self.budget:
            yield TrainBatch(collate(grids), [self.names[i] for i in idx],
                             [int(g.report.get("faces", 0)) for g in grids])


def make_augment(spec) -> Augment | None:
    """An :class:`Augment` from a config value (false/None: none; true: the defaults; a dict)."""
    if spec in (None, False):
        return None
    if spec is True:
        return Augment()
    d = dict(spec)
    if "scale" in d:
        d["scale"] = tuple(d["scale"])
    return Augment(**d)


def build_batches(cfg: dict, device: torch.device, rank: int, world: int) -> CollatedBatches:
    """The training batches of a config (each rank its own shard of the corpus)."""
    d = cfg["data"]
    src = training_source(d["train"], d.get("val"))
    ds = MeshDataset(src, d["resolution"], augment=make_augment(d.get("augment", True)), device=device,
                     seed=int(d.get("seed", 0)), cache=True, shard=world > 1, rank=rank, world_size=world)
    names = [ds.paths[i].replace("\\", "/").split("/")[-1] for i in range(len(ds))]
    budget = VoxelBudgetBatches(ds, int(d.get("batch_size", 8)), d.get("max_voxels"), seed=int(d.get("seed", 0)))
    return CollatedBatches(budget, names)
