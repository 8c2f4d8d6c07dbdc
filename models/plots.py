"""Training curves from the JSON-lines logs that :class:`~bdf_warp.models.training.Trainer` writes.

matplotlib is optional (imported here only); without it :func:`plot_training_log` raises an
ImportError that says so, and training itself never needs it.
"""
from __future__ import annotations

import json
import os
from typing import Mapping, Sequence


def read_log(path: str | os.PathLike) -> dict[str, list[dict]]:
    """A log's records grouped by ``kind`` ("start", "train", "val", "oom"), in file order.

    Lines that are not JSON (a run cut off mid-write) are counted under ``"bad"``, not skipped
    silently."""
    out: dict[str, list[dict]] = {}
    with open(path) as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                out.setdefault("bad", []).append({"line": line[:200]})
                continue
            out.setdefault(r.get("kind", "?"), []).append(r)
    return out


def plot_training_log(logs: Mapping[str, str | os.PathLike | Sequence[str | os.PathLike]], out: str,
                      train_keys: Sequence[str] = ("loss", "excess"), val_keys: Sequence[str] = (),
                      title: str = "") -> str:
    """Plot training (and validation) scalars against the step, one line per run.

    Args:
        logs: ``{label: log.jsonl path}``, or a list of paths per label (one run continued over
            several logs; records are joined in step order and a step seen twice keeps the later).
        out: the PNG to write.
        train_keys: ``"train"`` record keys, one panel each (missing ones are left out).
        val_keys: ``"val"`` record keys, drawn as markers in their own panels.
        title: figure title.

    Returns:
        ``out``.
    """
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("plotting training curves needs matplotlib (pip install matplotlib)") from e
    runs = {}
    for label, paths in logs.items():
        paths = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
        train, val = {}, {}
        for p in paths:
            recs = read_log(p)
            train.update({r["step"]: r for r in recs.get("train", [])})
            val.update({r["step"]: r for r in recs.get("val", [])})
        runs[label] = ([train[s] for s in sorted(train)], [val[s] for s in sorted(val)])
    panels = [("train", k) for k in train_keys if any(k in r for tr, _ in runs.values() for r in tr)]
    panels += [("val", k) for k in val_keys if any(k in r for _, va in runs.values() for r in va)]
    if not panels:
        raise ValueError(f"none of the keys {list(train_keys) + list(val_keys)} is in the logs {dict(logs)}")
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), squeeze=False)
    for ax, (kind, key) in zip(axes[0], panels):
        for label, (tr, va) in runs.items():
            recs = tr if kind == "train" else va
            pts = [(r["step"], r[key]) for r in recs if r.get(key) is not None]
            if pts:
                xs, ys = zip(*pts)
                ax.plot(xs, ys, "-" if kind == "train" else "o-", label=label, lw=1.2, ms=4)
        ax.set_xlabel("step")
        ax.set_title(f"{kind} {key}")
        ax.grid(alpha=0.3)
        if key in ("loss", "excess", "field", "flow_loss") and kind == "train":
            ax.set_yscale("log")
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
