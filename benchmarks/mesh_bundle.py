"""Many decoded meshes (and per-mesh numbers) in one ``.npz``: what a GPU evaluation run hands back
to the CPU that scores it (metrics run on the CPU; a run returns at most a few files)."""
from __future__ import annotations

import json
import os

import numpy as np


class MeshBundleWriter:
    """Collect ``(key, vertices (V,3), triangles (T,3), quads (Q,4), info dict)`` and save them."""

    def __init__(self):
        self.keys, self.v, self.t, self.q, self.info = [], [], [], [], []

    def add(self, key: str, vertices, triangles, quads=None, **info) -> None:
        as_np = (lambda x, dt: np.asarray(x.detach().cpu().numpy() if hasattr(x, "detach") else x, dtype=dt))
        self.keys.append(key)
        self.v.append(as_np(vertices, np.float32).reshape(-1, 3))
        self.t.append(as_np(triangles, np.int32).reshape(-1, 3))
        self.q.append(np.zeros((0, 4), np.int32) if quads is None else as_np(quads, np.int32).reshape(-1, 4))
        self.info.append(info)

    def save(self, path: str) -> None:
        off = lambda parts: np.concatenate([[0], np.cumsum([len(p) for p in parts])]).astype(np.int64)
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        np.savez_compressed(path, keys=np.array(self.keys, dtype=str), info=np.array(json.dumps(self.info)),
                            v_off=off(self.v), t_off=off(self.t), q_off=off(self.q),
                            vertices=np.concatenate(self.v) if self.v else np.zeros((0, 3), np.float32),
                            triangles=np.concatenate(self.t) if self.t else np.zeros((0, 3), np.int32),
                            quads=np.concatenate(self.q) if self.q else np.zeros((0, 4), np.int32))


def read_bundle(path: str) -> dict:
    """key -> {"vertices", "triangles", "quads", "info"}."""
    with np.load(path, allow_pickle=False) as z:
        keys = [str(k) for k in z["keys"]]
        info = json.loads(str(z["info"]))
        vo, to, qo = z["v_off"], z["t_off"], z["q_off"]
        V, T, Q = z["vertices"], z["triangles"], z["quads"]
        return {k: {"vertices": V[vo[i]:vo[i + 1]], "triangles": T[to[i]:to[i + 1]].astype(np.int64),
                    "quads": Q[qo[i]:qo[i + 1]].astype(np.int64), "info": info[i]} for i, k in enumerate(keys)}
